//! What users read: snapshots (insta) of the commands' output for people, and the commands'
//! behaviour when their reader goes away (`pacl tasks | head -1`).

use std::io::Read as _;
use std::path::Path;
use std::process::Stdio;

use crate::{pacl, root, scratch};

/// A command's stdout; it must succeed.
fn stdout_of(args: &[&str]) -> String {
    let out = pacl().args(args).output().unwrap();
    assert!(out.status.success(), "pacl {args:?} failed:\n{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap()
}

/// A path under the crate root as the commands see it (they run from the root).
fn relative(path: &Path) -> String {
    path.strip_prefix(root()).unwrap().display().to_string()
}

/// Each command whose output can be long, run into a pipe that its reader closes before reading
/// anything (as `| head -0` does; `head -1` closes after one line): no panic, no error, status 0.
#[test]
fn a_closed_pipe_ends_the_command_quietly_with_status_0() {
    let commands: [&[&str]; 5] = [
        &["tasks"],
        &["tasks", "show", "lift", "--mjcf"],
        &["expand", "experiments/square_ablation.toml"],
        &["expand", "experiments/square_ablation.toml", "--format", "table"],
        &["schema"],
    ];
    for args in commands {
        let mut child = pacl().args(args).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
        // Close the read end at once: the command's first write finds no reader.
        drop(child.stdout.take());
        let mut stderr = String::new();
        child.stderr.take().unwrap().read_to_string(&mut stderr).unwrap();
        let status = child.wait().unwrap();
        assert_eq!(status.code(), Some(0), "pacl {args:?} into a closed pipe: {status}, stderr:\n{stderr}");
        assert!(stderr.is_empty(), "pacl {args:?} into a closed pipe printed:\n{stderr}");
    }
    // `head -1` reads one line, then closes: the same through a shell pipeline.
    let script = format!("set -o pipefail; {} tasks | head -1", env!("CARGO_BIN_EXE_pacl"));
    let out = std::process::Command::new("bash").arg("-c").arg(script).output().unwrap();
    assert!(out.status.success(), "{out:?}");
    assert_eq!(String::from_utf8_lossy(&out.stdout).lines().count(), 1);
    assert!(out.stderr.is_empty(), "{}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn expand_table() {
    insta::assert_snapshot!(stdout_of(&["expand", "experiments/square_ablation.toml", "--format", "table"]));
}

#[test]
fn run_dry_run() {
    let out = relative(&scratch("output-dry-run"));
    insta::assert_snapshot!(stdout_of(&["run", "experiments/quickstart.toml", "--dry-run", "--out", &out]));
}

#[test]
fn tasks_list_and_show() {
    insta::assert_snapshot!("tasks", stdout_of(&["tasks"]));
    insta::assert_snapshot!("tasks_show_square", stdout_of(&["tasks", "show", "square"]));
}

/// A stage that fails is reported once on stderr, with its cause; its dependents are skipped and
/// the exit status is 1.
#[test]
fn stage_failure_stderr() {
    let out = relative(&scratch("output-stage-failure"));
    let missing = relative(&root().join("target").join("test-scratch").join("no-such-demos"));
    let out = pacl()
        .args(["run", "experiments/quickstart.toml", "--profile", "smoke", "--out", &out])
        .args(["--set", &format!("data.source=\"{missing}\"")])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&out.stderr);
    insta::with_settings!({ filters => vec![(r"\d+\.\d+ s\b", "[seconds] s")] }, {
        insta::assert_snapshot!(stderr);
    });
}

/// The report's markdown of a store whose evaluations wrote known numbers (no training: the
/// stages are executed by a stand-in that writes only what the report reads).
#[test]
fn report_markdown() {
    use pacl::runner::{self, Plan, StageContext, StageError, StageExecutor, StageKind, Store};

    struct KnownNumbers;
    impl StageExecutor for KnownNumbers {
        fn run(&self, stage: StageKind, ctx: &StageContext) -> Result<(), StageError> {
            if stage == StageKind::Evaluate {
                // dp succeeds in 54 of 100, pacl (N = 4) in 68 of 100.
                let successes = if ctx.experiment.inference.candidates.get() > 1 { 68 } else { 54 };
                let ci = pacl::stats::wilson_interval(successes, 100, pacl::stats::Z_95);
                let metrics = serde_json::json!({
                    "episodes": 100, "successes": successes, "success_rate": ci.rate, "ci_low": ci.low,
                    "ci_high": ci.high, "mean_length": 120.5, "candidates": ctx.experiment.inference.candidates.get(),
                    "seconds": 1.0,
                });
                std::fs::write(ctx.output_dir.join("metrics.json"), metrics.to_string())?;
            }
            Ok(())
        }
    }

    let dir = scratch("output-report");
    let overrides = pacl::config::Overrides::default();
    let expanded = pacl::config::load(&root().join("experiments/quickstart.toml"), &overrides).unwrap();
    let store = Store::new(&dir);
    let plan = Plan::new(&expanded, &store);
    runner::execute(&plan, &store, &KnownNumbers, 1).unwrap();
    let markdown = stdout_of(&["report", &relative(&dir), "--format", "markdown", "--no-figures"]);
    insta::assert_snapshot!(markdown);
}
