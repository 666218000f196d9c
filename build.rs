//! Build script: makes the MuJoCo 3.17.0 shared library available to the link and at run time.
//!
//! `mujoco-rs` finds MuJoCo through pkg-config, and `.cargo/config.toml` points pkg-config at the
//! committed `mujoco.pc`, which describes `.mujoco/lib` in this checkout. This script fills that
//! directory before the final link:
//! - `MUJOCO_DYNAMIC_LINK_DIR` set (read by mujoco-rs itself): nothing to fetch, only the rpath;
//! - `MUJOCO_DIR` set: the user's MuJoCo (`$MUJOCO_DIR/lib/libmujoco.so` or
//!   `$MUJOCO_DIR/libmujoco.so`) is linked and found at run time through the rpath;
//! - otherwise the PyPI wheel `mujoco==3.17.0` is fetched with pip (once; it is cached in
//!   `.mujoco/`) and its `libmujoco.so.3.17.0` extracted, with an unversioned `libmujoco.so`.
//!
//! Every binary and test binary gets an rpath to the library directory, so nothing needs
//! `LD_LIBRARY_PATH`. See docs/sim.md.
//!
//! With the `tch` feature the binaries also get an rpath to libtorch's `lib/` (burn-tch's build
//! links libtorch but leaves finding it at run time to the user): `$LIBTORCH/lib`, or with
//! `LIBTORCH_USE_PYTORCH=1` the `torch/lib` of the Python that torch-sys uses
//! (`PYTHON_SYS_EXECUTABLE`, else `python`, else `python3`).

use std::env;
use std::fs;
use std::path::{Path, PathBuf};
use std::process::Command;

const MUJOCO_VERSION: &str = "3.17.0";

fn main() {
    println!("cargo::rerun-if-changed=build.rs");
    println!("cargo::rerun-if-changed=mujoco.pc");
    println!("cargo::rerun-if-env-changed=MUJOCO_DIR");
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    compile_protocol();
    compile_foxglove_schemas();
    if env::var_os("DOCS_RS").is_some() {
        return;
    }

    let lib_dir = if let Some(dir) = env::var_os("MUJOCO_DYNAMIC_LINK_DIR") {
        PathBuf::from(dir)
    } else if let Some(dir) = env::var_os("MUJOCO_DIR") {
        user_mujoco(Path::new(&dir))
    } else {
        let manifest = PathBuf::from(env::var_os("CARGO_MANIFEST_DIR").expect("set by cargo"));
        let lib_dir = manifest.join(".mujoco").join("lib");
        if let Err(message) = ensure_wheel_library(&manifest.join(".mujoco"), &lib_dir) {
            panic!(
                "pacl could not obtain MuJoCo {MUJOCO_VERSION}: {message}\n\
                 Either make `python3 -m pip` able to reach PyPI, or point MUJOCO_DIR at a \
                 MuJoCo {MUJOCO_VERSION} installation (a directory holding lib/libmujoco.so)."
            );
        }
        println!("cargo::rerun-if-changed={}", lib_dir.join(format!("libmujoco.so.{MUJOCO_VERSION}")).display());
        lib_dir
    };

    println!("cargo::rustc-link-search=native={}", lib_dir.display());
    println!("cargo::rustc-link-arg=-Wl,-rpath,{}", lib_dir.display());

    if env::var_os("CARGO_FEATURE_TCH").is_some() {
        if let Some(dir) = libtorch_lib_dir() {
            println!("cargo::rustc-link-arg=-Wl,-rpath,{}", dir.display());
        } else {
            println!(
                "cargo::warning=feature tch: libtorch's lib/ not found (set LIBTORCH, or \
                 LIBTORCH_USE_PYTORCH=1 with torch installed); binaries will need LD_LIBRARY_PATH"
            );
        }
    }
}

/// Compiles `proto/pacl_robot.proto` with protox (pure Rust, no `protoc`) into the messages and
/// the tonic client and server that `robot::wire` includes.
fn compile_protocol() {
    const PROTO: &str = "proto/pacl_robot.proto";
    println!("cargo::rerun-if-changed={PROTO}");
    let descriptors = protox::compile([PROTO], ["proto"]).unwrap_or_else(|e| panic!("{PROTO}: {e}"));
    tonic_prost_build::configure()
        .compile_fds(descriptors)
        .unwrap_or_else(|e| panic!("generating the code of {PROTO}: {e}"));
}

/// Compiles Foxglove's `proto/foxglove/CompressedImage.proto` into its prost message (for
/// `foxglove`) and writes its schema, with the imported `google/protobuf/timestamp.proto`
/// (protox's own copy), as the serialised `FileDescriptorSet` that MCAP image channels carry.
fn compile_foxglove_schemas() {
    const PROTO: &str = "proto/foxglove/CompressedImage.proto";
    println!("cargo::rerun-if-changed={PROTO}");
    let mut compiler = protox::Compiler::new(["proto"]).unwrap_or_else(|e| panic!("{PROTO}: {e}"));
    compiler.include_imports(true).include_source_info(false);
    compiler.open_file("foxglove/CompressedImage.proto").unwrap_or_else(|e| panic!("{PROTO}: {e}"));
    let out = PathBuf::from(env::var_os("OUT_DIR").expect("set by cargo"));
    fs::write(out.join("foxglove_descriptor_set.bin"), compiler.encode_file_descriptor_set())
        .unwrap_or_else(|e| panic!("writing the descriptor set of {PROTO}: {e}"));
    tonic_prost_build::configure()
        .build_client(false)
        .build_server(false)
        .compile_fds(compiler.file_descriptor_set())
        .unwrap_or_else(|e| panic!("generating the code of {PROTO}: {e}"));
}

/// libtorch's library directory, found the way torch-sys finds libtorch.
fn libtorch_lib_dir() -> Option<PathBuf> {
    println!("cargo::rerun-if-env-changed=LIBTORCH");
    println!("cargo::rerun-if-env-changed=LIBTORCH_USE_PYTORCH");
    println!("cargo::rerun-if-env-changed=PYTHON_SYS_EXECUTABLE");
    if let Some(root) = env::var_os("LIBTORCH") {
        let dir = PathBuf::from(root).join("lib");
        return dir.is_dir().then_some(dir);
    }
    env::var_os("LIBTORCH_USE_PYTORCH")?;
    let script = "import os, torch; print(os.path.join(os.path.dirname(torch.__file__), 'lib'))";
    let pythons = env::var_os("PYTHON_SYS_EXECUTABLE")
        .map(|p| vec![p])
        .unwrap_or_else(|| vec!["python".into(), "python3".into()]);
    pythons.into_iter().find_map(|python| {
        let out = Command::new(python).args(["-c", script]).output().ok()?;
        let dir = PathBuf::from(String::from_utf8(out.stdout).ok()?.trim());
        (out.status.success() && dir.is_dir()).then_some(dir)
    })
}

/// The directory of a user-provided MuJoCo that holds `libmujoco.so`.
fn user_mujoco(root: &Path) -> PathBuf {
    for dir in [root.join("lib"), root.to_path_buf()] {
        if dir.join("libmujoco.so").is_file() {
            return dir;
        }
    }
    panic!("MUJOCO_DIR={} holds neither lib/libmujoco.so nor libmujoco.so", root.display());
}

/// Puts `libmujoco.so.<version>` and `libmujoco.so` into `lib_dir`, fetching the wheel if needed.
fn ensure_wheel_library(cache: &Path, lib_dir: &Path) -> Result<(), String> {
    let versioned = lib_dir.join(format!("libmujoco.so.{MUJOCO_VERSION}"));
    if !versioned.is_file() {
        fs::create_dir_all(lib_dir).map_err(|e| format!("creating {}: {e}", lib_dir.display()))?;
        let work = cache.join(format!("download-{}", std::process::id()));
        let _ = fs::remove_dir_all(&work);
        fs::create_dir_all(&work).map_err(|e| format!("creating {}: {e}", work.display()))?;
        let result = fetch_into(&work, &versioned);
        let _ = fs::remove_dir_all(&work);
        result?;
    }
    let unversioned = lib_dir.join("libmujoco.so");
    if !unversioned.exists() {
        let tmp = lib_dir.join(format!("libmujoco.so.tmp{}", std::process::id()));
        let _ = fs::remove_file(&tmp);
        std::os::unix::fs::symlink(format!("libmujoco.so.{MUJOCO_VERSION}"), &tmp)
            .and_then(|()| fs::rename(&tmp, &unversioned))
            .map_err(|e| format!("linking {}: {e}", unversioned.display()))?;
    }
    Ok(())
}

/// Downloads the wheel into `work` with pip and extracts the library to `dest` atomically.
fn fetch_into(work: &Path, dest: &Path) -> Result<(), String> {
    let python = ["python3", "python"]
        .into_iter()
        .find(|p| Command::new(p).arg("--version").output().is_ok_and(|o| o.status.success()))
        .ok_or("no python3 on PATH (pip is used to fetch the MuJoCo wheel from PyPI)")?;
    let status = Command::new(python)
        .args(["-m", "pip", "download", "--no-deps", "--only-binary=:all:", "--quiet"])
        .arg("--disable-pip-version-check")
        .arg(format!("mujoco=={MUJOCO_VERSION}"))
        .arg("--dest")
        .arg(work)
        .status()
        .map_err(|e| format!("running {python} -m pip: {e}"))?;
    if !status.success() {
        return Err(format!("`{python} -m pip download mujoco=={MUJOCO_VERSION}` failed ({status})"));
    }
    let wheel = fs::read_dir(work)
        .map_err(|e| e.to_string())?
        .filter_map(Result::ok)
        .map(|e| e.path())
        .find(|p| p.extension().is_some_and(|x| x == "whl"))
        .ok_or("pip downloaded no wheel")?;
    let tmp = dest.with_extension(format!("tmp{}", std::process::id()));
    // A wheel is a zip archive; Python's zipfile (always present with pip) extracts the member.
    let script = "import sys, zipfile, shutil\n\
                  with zipfile.ZipFile(sys.argv[1]) as z, z.open(sys.argv[2]) as src, \
                  open(sys.argv[3], 'wb') as dst:\n    shutil.copyfileobj(src, dst)\n";
    let status = Command::new(python)
        .arg("-c")
        .arg(script)
        .arg(&wheel)
        .arg(format!("mujoco/libmujoco.so.{MUJOCO_VERSION}"))
        .arg(&tmp)
        .status()
        .map_err(|e| format!("running {python}: {e}"))?;
    if !status.success() {
        let _ = fs::remove_file(&tmp);
        return Err(format!("extracting libmujoco from {} failed", wheel.display()));
    }
    fs::rename(&tmp, dest).map_err(|e| format!("moving the library to {}: {e}", dest.display()))
}
