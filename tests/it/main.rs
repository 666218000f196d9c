//! Integration tests: one binary, one module per area (ripgrep/uv style).

mod cache;
#[cfg(feature = "render")]
mod cameras;
mod cli;
mod determinism;
mod episode_file;
mod experiments;
mod formats;
mod invalid;
mod label;
mod output;
mod replay;
mod resume;
mod robosuite;
mod robot;
mod schema;
mod sim;
mod slurm;
mod sweep;

use std::path::{Path, PathBuf};
use std::process::Command;

/// The crate root: fixtures and experiments are addressed relative to it.
pub fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// The `pacl` binary, run from the crate root with no `PACL_` variables of the caller's.
pub fn pacl() -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_pacl"));
    cmd.current_dir(root());
    for (key, _) in std::env::vars() {
        if key.starts_with("PACL_") {
            cmd.env_remove(key);
        }
    }
    cmd.env_remove("RUST_LOG");
    cmd
}

/// A fresh empty directory under the target directory, unique to `name`.
pub fn scratch(name: &str) -> PathBuf {
    let dir = root().join("target").join("test-scratch").join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// The shipped experiment files.
pub fn experiment_files() -> Vec<PathBuf> {
    toml_files("experiments")
}

/// The `.toml` files of a directory of the crate, sorted.
pub fn toml_files(dir: &str) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(root().join(dir))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    files.sort();
    files
}

/// Whether the robosuite bridge's virtual environment is here (`bridges/robosuite/setup.sh`),
/// which `backend = "robosuite"` needs; `PACL_TEST_ROBOSUITE=1` (set by `.ci/run`, which makes
/// it) turns its absence into a failure, so that CI never passes without running what needs it.
pub fn robosuite_installed() -> bool {
    let here = root().join(pacl::config::DEFAULT_ROBOSUITE_PYTHON).exists();
    if std::env::var_os("PACL_TEST_ROBOSUITE").is_some() {
        assert!(
            here,
            "PACL_TEST_ROBOSUITE is set but there is no bridges/robosuite/.venv: run bridges/robosuite/setup.sh"
        );
    } else if !here {
        eprintln!(
            "no bridges/robosuite/.venv: what needs robosuite is refused (set PACL_TEST_ROBOSUITE=1 to make this an error)"
        );
    }
    here
}
