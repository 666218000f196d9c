//! One fixture per class of invalid input in `tests/fixtures/invalid/`, each run through
//! `pacl check` with a snapshot (insta) of its exit status and rendered error. A fixture's
//! leading `# args:` / `# env:` comment lines give extra command-line arguments and variables;
//! `# unless: render` marks one that a build with the `render` feature accepts (cameras).

use std::path::PathBuf;

use crate::{pacl, root};

fn fixtures() -> Vec<PathBuf> {
    crate::toml_files("tests/fixtures/invalid")
}

fn directives(text: &str, name: &str) -> Vec<String> {
    let prefix = format!("# {name}:");
    text.lines()
        .take_while(|l| l.starts_with('#'))
        .filter_map(|l| l.strip_prefix(&prefix))
        .flat_map(|rest| rest.split_whitespace().map(str::to_string).collect::<Vec<_>>())
        .collect()
}

#[test]
fn at_least_fifteen_classes() {
    assert!(fixtures().len() >= 15, "only {} invalid fixtures", fixtures().len());
}

/// One snapshot per fixture (`insta::glob!` checks every file and reports all that differ, so
/// one failure does not hide the rest).
#[test]
fn check() {
    insta::glob!("../fixtures/invalid", "*.toml", |file| {
        let name = file.file_stem().unwrap().to_string_lossy().into_owned();
        let text = std::fs::read_to_string(file).unwrap();
        let relative = file.strip_prefix(root()).unwrap().to_path_buf();
        if pacl::sim::RENDER_BUILT && directives(&text, "unless").iter().any(|f| f == "render") {
            return;
        }
        let args = directives(&text, "args");
        let env = directives(&text, "env");
        let mut cmd = pacl();
        cmd.arg("check").arg(&relative).args(&args);
        for pair in &env {
            let (k, v) = pair.split_once('=').unwrap();
            cmd.env(k, v);
        }
        let out = cmd.output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{name}: expected status 2, stderr:\n{stderr}");
        assert!(stderr.contains("error: "), "{name}: no error line:\n{stderr}");
        // A file problem names FILE:LINE:COL; an override problem names the override.
        let path = relative.display().to_string();
        assert!(
            stderr.contains(&format!("{path}:"))
                || stderr.contains("--set ")
                || stderr.contains("--profile ")
                || stderr.contains("environment variable"),
            "{name}: the error is not located:\n{stderr}"
        );
        let mut report = format!(
            "command: pacl check {}\n",
            std::iter::once(path.clone()).chain(args.iter().cloned()).collect::<Vec<_>>().join(" ")
        );
        if !env.is_empty() {
            report.push_str(&format!("env: {}\n", env.join(" ")));
        }
        report.push_str(&format!("status: {}\n--- stderr ---\n{stderr}", out.status.code().unwrap()));
        insta::assert_snapshot!(report);
    });
}
