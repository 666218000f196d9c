//! The stage cache: a stage shared across a sweep runs once; a second invocation runs nothing;
//! an interrupted run resumes without redoing finished stages; outputs appear only complete.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Mutex;

use pacl::config::{self, Overrides};
use pacl::runner::{
    self, Outcome, Plan, RecordingExecutor, RunError, StageContext, StageError, StageExecutor, StageKind, Status, Store,
};

use crate::{root, scratch};

/// Records every execution, delegating the output to [`RecordingExecutor`]; fails on request.
#[derive(Default)]
struct Counting {
    calls: Mutex<Vec<(StageKind, String)>>,
    fail_at: Option<StageKind>,
}

impl Counting {
    fn failing_at(kind: StageKind) -> Counting {
        Counting { fail_at: Some(kind), ..Default::default() }
    }
    fn per_kind(&self) -> BTreeMap<StageKind, usize> {
        let mut out = BTreeMap::new();
        for (kind, _) in self.calls.lock().unwrap().iter() {
            *out.entry(*kind).or_insert(0) += 1;
        }
        out
    }
    fn total(&self) -> usize {
        self.calls.lock().unwrap().len()
    }
}

impl StageExecutor for Counting {
    fn run(&self, stage: StageKind, ctx: &StageContext) -> Result<(), StageError> {
        self.calls.lock().unwrap().push((stage, ctx.stage.key.clone()));
        // Inputs are finished outputs; ours is a temporary directory, not yet in place.
        for (kind, dir) in ctx.inputs {
            assert!(dir.join("stage.json").is_file(), "{stage}: input {kind} is not finished");
        }
        assert!(ctx.output_dir.file_name().unwrap().to_string_lossy().starts_with(".tmp-"));
        std::fs::write(ctx.output_dir.join("partial"), "written before the stage ends")?;
        if self.fail_at == Some(stage) {
            return Err(StageError::Failed(format!("{stage} interrupted")));
        }
        RecordingExecutor.run(stage, ctx)
    }
}

fn square_ablation_smoke() -> config::Expanded {
    let overrides = Overrides { profile: Some("smoke".into()), ..Default::default() };
    config::load(&root().join("experiments/square_ablation.toml"), &overrides).unwrap()
}

#[test]
fn shared_stages_run_once_across_a_sweep_and_never_again() {
    let out = scratch("cache-shared");
    let store = Store::new(&out);
    let expanded = square_ablation_smoke();
    assert_eq!(expanded.runs.len(), 8, "4 critic variants x 2 values of N");

    let plan = Plan::new(&expanded, &store);
    let counting = Counting::default();
    runner::execute(&plan, &store, &counting, 2).unwrap();
    let per_kind = counting.per_kind();
    let expected: BTreeMap<StageKind, usize> = [
        (StageKind::Demos, 1),
        (StageKind::Pretrain, 1),
        (StageKind::Deploy, 1),
        (StageKind::Critic, 4),
        (StageKind::Label, 4),
        (StageKind::Posttrain, 4),
        (StageKind::Evaluate, 8),
    ]
    .into();
    assert_eq!(per_kind, expected);

    // Every run has its config, record and timings; the config reads back to the same run.
    for run in &expanded.runs {
        let dir = store.run_dir("square_ablation", &run.run_id);
        let text = std::fs::read_to_string(dir.join("config.toml")).unwrap();
        let back: config::Experiment = toml::from_str(&text).unwrap();
        assert_eq!(back, run.experiment);
        assert_eq!(config::stable_hash("run", &back.to_json()), run.run_id);
        assert!(dir.join("run.json").is_file());
        let timings: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("timings.json")).unwrap()).unwrap();
        assert_eq!(timings["stages"]["pretrain"]["shared_by_runs"], 8);
    }

    // A second invocation finds everything cached and executes nothing.
    let plan = Plan::new(&expanded, &store);
    assert_eq!(plan.pending(), 0);
    assert!(plan.runs.iter().all(|r| r.stages.iter().all(|(_, n)| plan.status(*n) == Status::Cached)));
    let again = Counting::default();
    let summary = runner::execute(&plan, &store, &again, 2).unwrap();
    assert_eq!(again.total(), 0);
    assert_eq!(summary.count(Outcome::Cached), plan.nodes.len());
}

#[test]
fn an_interrupted_run_resumes_without_redoing_finished_stages() {
    let out = scratch("cache-resume");
    let store = Store::new(&out);
    let expanded = square_ablation_smoke();

    let interrupted = Counting::failing_at(StageKind::Critic);
    let err = runner::execute(&Plan::new(&expanded, &store), &store, &interrupted, 1).unwrap_err();
    // Each failure is logged when it happens; the final error counts them without repeating them.
    assert!(!err.to_string().contains("interrupted"), "{err}");
    let RunError::StagesFailed { failed, summary, .. } = err else { panic!("unexpected error {err}") };
    assert_eq!(failed, 4, "each critic variant fails");
    let errors: Vec<&str> = summary.results.iter().filter_map(|r| r.error.as_deref()).collect();
    assert_eq!(errors, vec!["critic interrupted"; 4], "timings.json keeps each failure's message");
    assert_eq!(summary.count(Outcome::Ran), 3, "demos, pretrain, deploy finished");
    // Label, posttrain and evaluate depend on a failed critic: never started.
    assert_eq!(summary.count(Outcome::Skipped), 4 + 4 + 8);
    // A failed stage leaves no output and no temporary directory behind.
    let critic_dir = out.join("stages/critic");
    assert_eq!(std::fs::read_dir(&critic_dir).unwrap().count(), 0);

    let plan = Plan::new(&expanded, &store);
    assert_eq!(plan.pending(), 4 + 4 + 4 + 8);
    let resumed = Counting::default();
    runner::execute(&plan, &store, &resumed, 2).unwrap();
    let per_kind = resumed.per_kind();
    assert_eq!(per_kind.get(&StageKind::Demos), None);
    assert_eq!(per_kind.get(&StageKind::Pretrain), None);
    assert_eq!(per_kind.get(&StageKind::Deploy), None);
    assert_eq!(per_kind[&StageKind::Critic], 4);
    assert_eq!(per_kind[&StageKind::Evaluate], 8);
}

#[test]
fn a_killed_stage_leaves_a_temporary_directory_that_is_redone() {
    let out = scratch("cache-killed");
    let store = Store::new(&out);
    let expanded = config::load(&root().join("experiments/quickstart.toml"), &Overrides::default()).unwrap();
    let plan = Plan::new(&expanded, &store);
    let demos = &plan.nodes.iter().find(|n| n.instance.kind == StageKind::Demos).unwrap().instance;

    // What a process killed while writing the demos leaves: a temporary directory of a dead pid.
    let parent = out.join("stages/demos");
    std::fs::create_dir_all(&parent).unwrap();
    let stale = parent.join(format!(".tmp-{}-{}-0", demos.key, 4_000_000_000u32));
    std::fs::create_dir(&stale).unwrap();
    std::fs::write(stale.join("half-written"), "x").unwrap();
    assert!(!store.is_done(StageKind::Demos, &demos.key), "a temporary directory is not a finished stage");

    let counting = Counting::default();
    runner::execute(&plan, &store, &counting, 1).unwrap();
    assert_eq!(counting.per_kind()[&StageKind::Demos], 1);
    assert!(!stale.exists(), "the dead process's temporary directory is removed");
    let done = store.stage_dir(StageKind::Demos, &demos.key);
    assert!(done.join("record.json").is_file() && done.join("stage.json").is_file());
    assert!(!done.join("half-written").exists());
}

#[test]
fn parallel_execution_writes_the_same_outputs_as_serial() {
    let one = scratch("cache-jobs1");
    let two = scratch("cache-jobs2");
    let expanded = square_ablation_smoke();
    for (dir, jobs) in [(&one, 1), (&two, 2)] {
        let store = Store::new(dir.as_path());
        runner::execute(&Plan::new(&expanded, &store), &store, &RecordingExecutor, jobs).unwrap();
    }
    let listing = |dir: &Path| -> Vec<String> {
        let mut names = Vec::new();
        for kind in StageKind::ALL {
            let Ok(entries) = std::fs::read_dir(dir.join("stages").join(kind.name())) else { continue };
            for e in entries {
                let e = e.unwrap();
                let record = std::fs::read_to_string(e.path().join("record.json")).unwrap();
                names.push(format!("{kind}/{}:{record}", e.file_name().to_string_lossy()));
            }
        }
        names.sort();
        names
    };
    assert_eq!(listing(&one), listing(&two));
}
