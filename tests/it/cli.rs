//! The commands as a user runs them: expand, run --dry-run, run, report, help.

use std::collections::BTreeSet;

use serde_json::Value;

use crate::{pacl, scratch};

fn stdout_of(args: &[&str]) -> String {
    let out = pacl().args(args).output().unwrap();
    assert!(out.status.success(), "pacl {args:?} failed:\n{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap()
}

#[test]
fn expand_prints_one_json_line_per_run_with_unique_ids() {
    let stdout = stdout_of(&["expand", "experiments/square_ablation.toml"]);
    let lines: Vec<Value> = stdout.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 16);
    let ids: BTreeSet<&str> = lines.iter().map(|l| l["run_id"].as_str().unwrap()).collect();
    assert_eq!(ids.len(), 16);
    let pairs: BTreeSet<(String, u64)> = lines
        .iter()
        .map(|l| {
            assert_eq!(l["axes"]["critic.variant"], l["config"]["critic"]["variant"]);
            assert_eq!(l["axes"]["inference.candidates"], l["config"]["inference"]["candidates"]);
            assert_eq!(l["axes"]["seed"], l["config"]["seed"]);
            (
                l["axes"]["critic.variant"].as_str().unwrap().to_string(),
                l["axes"]["inference.candidates"].as_u64().unwrap(),
            )
        })
        .collect();
    assert_eq!(pairs.len(), 16, "every (variant, N) pair once");
    // The resolved config is complete: defaults filled, conditioning decided.
    assert_eq!(lines[0]["config"]["actor"]["conditioning"], "q");
    assert_eq!(lines[0]["config"]["policy"]["obs_horizon"], 2);
    assert_eq!(lines[0]["config"]["max_steps"], 400);
}

#[test]
fn expand_table_and_overrides() {
    let stdout = stdout_of(&["expand", "experiments/quickstart.toml", "--format", "table"]);
    assert!(stdout.contains("2 runs"), "{stdout}");
    assert!(stdout.lines().any(|l| l.contains(" dp ")), "{stdout}");
    let stdout =
        stdout_of(&["expand", "experiments/quickstart.toml", "--set", "eval.episodes=7", "--profile", "smoke"]);
    for line in stdout.lines() {
        let v: Value = serde_json::from_str(line).unwrap();
        assert_eq!(v["config"]["eval"]["episodes"], 7, "--set wins over the profile");
        assert_eq!(v["config"]["data"]["human"], 4, "the profile wins over the file");
    }
    let out = pacl().args(["expand", "experiments/quickstart.toml"]).env("PACL_EVAL__EPISODES", "9").output().unwrap();
    let v: Value = serde_json::from_str(String::from_utf8_lossy(&out.stdout).lines().next().unwrap()).unwrap();
    assert_eq!(v["config"]["eval"]["episodes"], 9, "PACL_ variables override the file");
    let out = pacl()
        .args(["expand", "experiments/quickstart.toml", "--set", "eval.episodes=8"])
        .env("PACL_EVAL__EPISODES", "9")
        .output()
        .unwrap();
    let v: Value = serde_json::from_str(String::from_utf8_lossy(&out.stdout).lines().next().unwrap()).unwrap();
    assert_eq!(v["config"]["eval"]["episodes"], 8, "--set overrides PACL_ variables");
}

#[test]
fn dry_run_shows_pretrain_shared_by_all_runs() {
    let out = scratch("cli-dry-run");
    let stdout = stdout_of(&["run", "experiments/square_ablation.toml", "--dry-run", "--out", out.to_str().unwrap()]);
    let rows: Vec<&str> =
        stdout.lines().filter(|l| l.len() > 16 && l[..16].chars().all(|c| c.is_ascii_hexdigit())).collect();
    assert_eq!(rows.len(), 16, "{stdout}");
    for row in &rows {
        let cells: Vec<&str> = row.split_whitespace().collect();
        // run_id, variant, N, seed, then the seven stages.
        assert_eq!(&cells[4..7], ["shared×16", "shared×16", "shared×16"], "{row}");
        assert_eq!(cells[7], "shared×4", "critic is shared by the 4 values of N: {row}");
        assert_eq!(cells[10], "run", "{row}");
    }
    assert!(std::fs::read_dir(&out).unwrap().next().is_none(), "--dry-run writes nothing");
}

#[test]
fn run_then_rerun_then_report() {
    let out = scratch("cli-run");
    let out_arg = out.to_str().unwrap();
    let args = ["run", "experiments/quickstart.toml", "--profile", "smoke", "--out", out_arg, "-q"];
    let first = stdout_of(&args);
    assert!(first.contains("ran, 0 were cached"), "{first}");
    let runs: Vec<_> =
        std::fs::read_dir(out.join("quickstart")).unwrap().map(|e| e.unwrap().path()).filter(|p| p.is_dir()).collect();
    assert_eq!(runs.len(), 2);
    for run in &runs {
        for file in ["config.toml", "run.json", "timings.json"] {
            assert!(run.join(file).is_file(), "{} lacks {file}", run.display());
        }
    }
    let second = stdout_of(&args);
    assert!(second.contains(": 0 stage executions ran"), "{second}");
    // Both invocations appended to the experiment's log file, at debug level despite `-q`.
    let log = std::fs::read_to_string(out.join("quickstart").join("pacl.log")).unwrap();
    assert_eq!(log.matches("\n=== ").count(), 2, "{log}");
    assert!(log.contains("pretrain [") && log.contains("finished in"), "{log}");
    // The rerun's timings say every stage was cached, and still tell what producing it took.
    for run in &runs {
        let timings: Value = serde_json::from_str(&std::fs::read_to_string(run.join("timings.json")).unwrap()).unwrap();
        let pretrain = &timings["stages"]["pretrain"];
        assert_eq!(pretrain["outcome"], "cached", "{timings}");
        assert_eq!(pretrain["seconds"], 0.0, "{timings}");
        assert!(pretrain["compute_seconds"].as_f64().unwrap() > 0.0, "{timings}");
        assert!(timings["compute_seconds"].as_f64().unwrap() >= pretrain["compute_seconds"].as_f64().unwrap());
    }

    let dry = stdout_of(&["run", "experiments/quickstart.toml", "--profile", "smoke", "--out", out_arg, "--dry-run"]);
    assert!(dry.contains("0 stage executions to run"), "{dry}");
    assert!(dry.contains("cached"), "{dry}");

    let report = stdout_of(&["report", out.join("quickstart").to_str().unwrap()]);
    assert_eq!(report.lines().filter(|l| l.starts_with("quickstart ")).count(), 2, "{report}");
    assert!(report.contains("3/3") && report.contains("7/7"), "dp has 3 stages, pacl 7:\n{report}");
    let json = stdout_of(&["report", out_arg, "--format", "json"]);
    let report: serde_json::Value = serde_json::from_str(&json).unwrap();
    let rows: Vec<serde_json::Value> = report["runs"].as_array().unwrap().clone();
    assert_eq!(rows.len(), 2, "{json}");
    let methods: Vec<&str> = rows.iter().map(|r| r["method"].as_str().unwrap()).collect();
    assert!(methods.contains(&"dp") && methods.contains(&"pacl"), "{json}");
    for row in &rows {
        let (rate, low, high) =
            (row["success_rate"].as_f64().unwrap(), row["ci_low"].as_f64().unwrap(), row["ci_high"].as_f64().unwrap());
        assert!(low <= rate && rate <= high, "the interval contains the rate: {row}");
        assert_eq!(row["episodes"], 4);
    }
    // The report also drew the figures.
    assert!(out.join("figures").join("success_rates.png").is_file());
}

#[test]
fn invalid_input_exits_2_and_writes_nothing() {
    let out = scratch("cli-invalid");
    let status = pacl()
        .args(["run", "tests/fixtures/invalid/percentiles_order.toml", "--out", out.to_str().unwrap()])
        .output()
        .unwrap()
        .status;
    assert_eq!(status.code(), Some(2));
    assert!(std::fs::read_dir(&out).unwrap().next().is_none());
    let status = pacl().args(["check", "no/such/file.toml"]).output().unwrap().status;
    assert_eq!(status.code(), Some(2));
    // A model backend this build lacks is refused before the run store or log is touched.
    let output = pacl()
        .args(["run", "experiments/quickstart.toml", "--profile", "smoke", "--model-backend", "cuda", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(!output.status.success());
    assert!(String::from_utf8_lossy(&output.stderr).contains("--model-backend"), "{output:?}");
    assert!(std::fs::read_dir(&out).unwrap().next().is_none());
}

#[test]
fn every_command_has_help_with_examples() {
    for command in ["check", "expand", "schema", "run", "report"] {
        let help = stdout_of(&[command, "--help"]);
        assert!(help.contains("Examples:"), "pacl {command} --help has no examples");
    }
}

/// A run killed (SIGKILL, no chance to clean up) in the middle of its pretrain stage is finished
/// by the next `pacl run`: the demonstrations are reused, the half-written pretrain output is
/// discarded and redone, and every run ends evaluated.
#[test]
fn killed_mid_stage_then_rerun_completes() {
    let out = scratch("cli-kill");
    let out_arg = out.to_str().unwrap();
    // Enough pretrain epochs that the stage is still running when it is killed.
    let args = [
        "run",
        "experiments/quickstart.toml",
        "--profile",
        "smoke",
        "--set",
        "pretrain.epochs=40",
        "--out",
        out_arg,
        "-q",
    ];
    let mut child = pacl().args(args).spawn().unwrap();
    let pretrain = out.join("stages").join("pretrain");
    // Wait until the pretrain stage has written at least one epoch into its temporary output.
    let started = std::time::Instant::now();
    let mid_stage = loop {
        let temp = std::fs::read_dir(&pretrain).ok().and_then(|entries| {
            entries
                .filter_map(|e| e.ok().map(|e| e.path()))
                .find(|p| p.file_name().unwrap().to_string_lossy().starts_with(".tmp-"))
        });
        if let Some(temp) = temp
            && std::fs::read_to_string(temp.join("metrics.jsonl")).is_ok_and(|m| m.lines().count() >= 1)
        {
            break temp;
        }
        assert!(child.try_wait().unwrap().is_none(), "the run ended before it could be killed");
        assert!(started.elapsed().as_secs() < 120, "pretrain never started");
        std::thread::sleep(std::time::Duration::from_millis(20));
    };
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(mid_stage.is_dir(), "the killed stage left its temporary output behind");
    let finished = |dir: &std::path::Path| {
        std::fs::read_dir(dir)
            .map(|entries| {
                entries.filter_map(|e| e.ok()).filter(|e| !e.file_name().to_string_lossy().starts_with('.')).count()
            })
            .unwrap_or(0)
    };
    assert_eq!(finished(&pretrain), 0, "no pretrain output was committed");
    assert_eq!(finished(&out.join("stages").join("demos")), 1, "the demos finished before the kill");

    let rerun = stdout_of(&args);
    // Demos are reused; pretrain, deploy, critic, label, posttrain and two evaluations run.
    assert!(rerun.contains("7 stage executions ran, 1 were cached"), "{rerun}");
    assert!(!mid_stage.exists(), "the stale temporary output was removed");
    assert_eq!(finished(&pretrain), 1);
    let json = stdout_of(&["report", out_arg, "--format", "json", "--no-figures"]);
    let report: serde_json::Value = serde_json::from_str(&json).unwrap();
    let rows: Vec<serde_json::Value> = report["runs"].as_array().unwrap().clone();
    assert_eq!(rows.len(), 2, "both runs were evaluated after the rerun: {json}");
}
