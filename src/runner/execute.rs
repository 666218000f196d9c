//! Executing a [`Plan`]: the stage DAG runs level by level in pipeline order (every input of a
//! stage is an earlier stage), the independent executions of a level in parallel on a rayon pool
//! of `--jobs` threads. A stage writes into a temporary directory that is renamed to its final
//! place only on success, so a finished output is never partial and a killed run resumes by
//! skipping what exists. What a stage *does* is the [`StageExecutor`]'s business: the runner owns
//! keys, caching, resume and bookkeeping.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Instant;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::config::Experiment;
use crate::dataset::DatasetError;
use crate::episode_file::EpisodeFileError;
use crate::model::ModelError;
use crate::sim::SimError;

use super::plan::Plan;
use super::stages::{StageInstance, StageKind};
use super::store::{ReadError, RunRecord, RunStage, StageTiming, Store, relative, write_atomic};

/// What a stage executor gets.
pub struct StageContext<'a> {
    /// The resolved configuration of (one of) the runs sharing this stage. Only the fields in
    /// `stage.reads` are guaranteed equal across those runs: read nothing else.
    pub experiment: &'a Experiment,
    /// The stage's key, the values of the fields it reads and its inputs' keys.
    pub stage: &'a StageInstance,
    /// Where to write the output: a temporary directory, renamed into place on success.
    pub output_dir: &'a Path,
    /// The finished output directories of the stage's inputs.
    pub inputs: &'a BTreeMap<StageKind, PathBuf>,
    /// The stage key's partial directory (`Store::partial_stage_dir`): a rollout stage keeps
    /// each episode there as it ends and, run again after a failure or a kill, resumes from what
    /// it finds. It is removed once the output is in place; `None` where nobody keeps one.
    pub partial_dir: Option<&'a Path>,
}

impl StageContext<'_> {
    /// The finished output of input stage `kind`, if this stage takes it.
    pub fn input(&self, kind: StageKind) -> Option<&Path> {
        self.inputs.get(&kind).map(PathBuf::as_path)
    }
}

/// Why a stage failed: the typed error of the layer that failed, or a message of the pipeline's
/// own. Printed once, by the runner, with [`with_causes`].
#[derive(Debug, thiserror::Error)]
pub enum StageError {
    /// A failure only the pipeline can see, e.g. a demonstrator that rarely succeeds.
    #[error("{0}")]
    Failed(String),
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error(transparent)]
    EpisodeFile(#[from] EpisodeFileError),
    /// A dataset that `data.source` names (robomimic HDF5, LeRobot) could not be read.
    #[error(transparent)]
    Format(#[from] crate::formats::FormatError),
    /// An input's record (`labels.json`, …) could not be read; names the file.
    #[error(transparent)]
    Read(#[from] ReadError),
    #[error(transparent)]
    Io(#[from] std::io::Error),
    #[error(transparent)]
    Other(Box<dyn std::error::Error + Send + Sync>),
}

/// An error with its causes, `error: cause: cause`. A cause that the text already contains is
/// not repeated (some errors print their source in their own message).
pub fn with_causes(err: &(dyn std::error::Error + 'static)) -> String {
    let mut text = err.to_string();
    let mut cause = err.source();
    while let Some(c) = cause {
        let c_text = c.to_string();
        if !text.contains(&c_text) {
            text.push_str(": ");
            text.push_str(&c_text);
        }
        cause = c.source();
    }
    text
}

/// The work of the stages. A later pipeline plugs in simulation rollouts and training by
/// implementing this; caching, resume and the plan do not change.
pub trait StageExecutor: Sync {
    fn run(&self, stage: StageKind, ctx: &StageContext) -> Result<(), StageError>;
}

/// The executor of this milestone: each stage records what it would compute from (the fields it
/// read and its inputs' keys) as `record.json`. No simulation or training happens.
#[derive(Debug, Default, Clone, Copy)]
pub struct RecordingExecutor;

impl StageExecutor for RecordingExecutor {
    fn run(&self, stage: StageKind, ctx: &StageContext) -> Result<(), StageError> {
        let inputs: BTreeMap<&str, &str> =
            ctx.stage.inputs.iter().map(|(kind, key)| (kind.name(), key.as_str())).collect();
        let record = serde_json::json!({
            "stage": stage.name(),
            "key": ctx.stage.key,
            "reads": ctx.stage.reads,
            "inputs": inputs,
        });
        let text = serde_json::to_string_pretty(&record).expect("JSON");
        std::fs::write(ctx.output_dir.join("record.json"), text + "\n")?;
        Ok(())
    }
}

/// How a stage of a run was obtained in this invocation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Outcome {
    /// Executed now.
    Ran,
    /// A finished output existed before this invocation.
    Cached,
    /// The executor returned an error.
    Failed,
    /// Not executed because an input failed (or, under Slurm, is missing when the task starts).
    Skipped,
}

/// The result of one execution.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct NodeResult {
    pub outcome: Outcome,
    /// Wall time spent on the stage by this invocation (0 for a cached one).
    pub seconds: f64,
    /// Wall time it took to produce the output, whenever that was: this invocation's for a stage
    /// that ran, the recorded one (`timing.json` in the stage directory) for a cached stage.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub compute_seconds: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

/// What an invocation did.
#[derive(Debug, Clone)]
pub struct Summary {
    /// One result per plan node.
    pub results: Vec<NodeResult>,
}

impl Summary {
    pub fn count(&self, outcome: Outcome) -> usize {
        self.results.iter().filter(|r| r.outcome == outcome).count()
    }
}

/// A run that did not complete.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("cannot write the run store: {0}")]
    Io(#[from] std::io::Error),
    /// Each failure was logged when it happened (stderr and `pacl.log`), so this does not
    /// repeat them.
    #[error("{failed} stage(s) failed, {skipped} skipped (each failure is reported above)")]
    StagesFailed { failed: usize, skipped: usize, summary: Summary },
    #[error("cannot start {jobs} worker threads: {message}")]
    Pool { jobs: usize, message: String },
}

/// Writes each run's `config.toml` and `run.json`, executes the pending stages, then writes each
/// run's `timings.json`.
pub fn execute(plan: &Plan, store: &Store, executor: &dyn StageExecutor, jobs: usize) -> Result<Summary, RunError> {
    write_runs(plan, store)?;

    // Its workers run the stages, whose rollouts may render cameras.
    let pool = crate::sim::RenderPool::new(jobs.max(1)).map_err(|e| RunError::Pool { jobs, message: e.to_string() })?;

    let results: Vec<Mutex<Option<NodeResult>>> = plan
        .nodes
        .iter()
        .map(|n| {
            Mutex::new(n.cached.then(|| NodeResult {
                outcome: Outcome::Cached,
                seconds: 0.0,
                compute_seconds: recorded_seconds(store, n.instance.kind, &n.instance.key),
                error: None,
            }))
        })
        .collect();
    let outcome_of = |kind: StageKind, key: &str| -> Option<Outcome> {
        let n = plan.nodes.iter().position(|n| n.instance.kind == kind && n.instance.key == key)?;
        results[n].lock().expect("lock").as_ref().map(|r| r.outcome)
    };

    for kind in StageKind::ALL {
        let level: Vec<usize> =
            (0..plan.nodes.len()).filter(|&n| plan.nodes[n].instance.kind == kind && !plan.nodes[n].cached).collect();
        if level.is_empty() {
            continue;
        }
        // Inputs are earlier levels, so their outcomes are settled.
        let (ready, blocked): (Vec<usize>, Vec<usize>) = level.into_iter().partition(|&n| {
            plan.nodes[n]
                .instance
                .inputs
                .iter()
                .all(|(k, key)| matches!(outcome_of(*k, key), Some(Outcome::Ran | Outcome::Cached)))
        });
        for &n in &blocked {
            *results[n].lock().expect("lock") =
                Some(NodeResult { outcome: Outcome::Skipped, seconds: 0.0, compute_seconds: None, error: None });
        }
        match blocked.len() {
            0 => tracing::info!("{kind}: {} to run", ready.len()),
            skipped => tracing::info!("{kind}: {} to run, {skipped} skipped (an input failed)", ready.len()),
        }
        pool.install(|| {
            ready.par_iter().for_each(|&n| {
                let result = run_node(plan, store, executor, n);
                *results[n].lock().expect("lock") = Some(result);
            })
        });
    }

    let results: Vec<NodeResult> =
        results.into_iter().map(|m| m.into_inner().expect("lock").expect("every node settled")).collect();
    let summary = Summary { results };
    for run in &plan.runs {
        write_timings(plan, store, run, &summary)?;
    }
    let failed = summary.count(Outcome::Failed);
    if failed > 0 {
        return Err(RunError::StagesFailed { failed, skipped: summary.count(Outcome::Skipped), summary });
    }
    Ok(summary)
}

fn run_node(plan: &Plan, store: &Store, executor: &dyn StageExecutor, n: usize) -> NodeResult {
    let node = &plan.nodes[n];
    let experiment = &plan.runs[node.runs[0]].run.experiment;
    run_stage(store, executor, &node.instance, experiment, node.runs.len())
}

/// Runs one stage execution under its lock (`Store::lock_stage`), whichever engine asked: the
/// local one for each node of a level, a Slurm task for its manifest entry. An output that
/// another process finished while this one waited for the lock is `Cached`; an input whose
/// output is missing makes it `Skipped` (its producer failed or was killed); otherwise the
/// executor writes into a temporary directory that is renamed into place on success.
pub fn run_stage(
    store: &Store,
    executor: &dyn StageExecutor,
    instance: &StageInstance,
    experiment: &Experiment,
    shared_by: usize,
) -> NodeResult {
    let start = Instant::now();
    let failed = |seconds: f64, error: String| {
        tracing::error!("{} [{}] failed after {seconds:.2} s: {error}", instance.kind, instance.key);
        NodeResult { outcome: Outcome::Failed, seconds, compute_seconds: None, error: Some(error) }
    };
    let lock = match store.lock_stage(instance.kind, &instance.key) {
        Ok(lock) => lock,
        Err(err) => return failed(0.0, with_causes(&err)),
    };
    if store.is_done(instance.kind, &instance.key) {
        tracing::info!("{} [{}] was finished by another process", instance.kind, instance.key);
        let compute_seconds = recorded_seconds(store, instance.kind, &instance.key);
        return NodeResult { outcome: Outcome::Cached, seconds: 0.0, compute_seconds, error: None };
    }
    let missing: Vec<String> = instance
        .inputs
        .iter()
        .filter(|(kind, key)| !store.is_done(**kind, key))
        .map(|(kind, key)| format!("{kind} [{key}]"))
        .collect();
    if !missing.is_empty() {
        let error = format!("input output missing: {}", missing.join(", "));
        tracing::warn!("{} [{}] skipped: {error}", instance.kind, instance.key);
        return NodeResult { outcome: Outcome::Skipped, seconds: 0.0, compute_seconds: None, error: Some(error) };
    }
    tracing::info!(
        "{} [{}] started{}",
        instance.kind,
        instance.key,
        if shared_by > 1 { format!(" (shared by {shared_by} runs)") } else { String::new() }
    );
    // Returns the recorded compute time, so that this run and later cached runs report one value.
    let attempt = || -> Result<f64, StageError> {
        let temp = store.temp_stage_dir(&lock, instance.kind, &instance.key)?;
        let partial = store.partial_stage_dir(&lock, instance.kind, &instance.key)?;
        let inputs: BTreeMap<StageKind, PathBuf> =
            instance.inputs.iter().map(|(k, key)| (*k, store.stage_dir(*k, key))).collect();
        let ctx = StageContext {
            experiment,
            stage: instance,
            output_dir: &temp,
            inputs: &inputs,
            partial_dir: Some(&partial),
        };
        let result = executor.run(instance.kind, &ctx).and_then(|()| {
            let meta = serde_json::to_string_pretty(instance).expect("JSON");
            std::fs::write(temp.join("stage.json"), meta + "\n")?;
            let computed = start.elapsed().as_secs_f64();
            StageTiming { seconds: computed }.write(&temp)?;
            store.commit_stage_dir(&temp, instance.kind, &instance.key)?;
            // Only now: a kill before the rename must find the finished episodes again.
            store.remove_partial_dir(&lock, instance.kind, &instance.key)?;
            Ok(computed)
        });
        if result.is_err() {
            let _ = std::fs::remove_dir_all(&temp);
            // A partial directory that kept nothing goes too (`remove_dir` leaves a non-empty one).
            let _ = std::fs::remove_dir(partial.join("episodes"));
            let _ = std::fs::remove_dir(&partial);
        }
        result
    };
    let result = attempt();
    drop(lock);
    let seconds = start.elapsed().as_secs_f64();
    match result {
        Ok(computed) => {
            tracing::info!("{} [{}] finished in {seconds:.2} s", instance.kind, instance.key);
            NodeResult { outcome: Outcome::Ran, seconds, compute_seconds: Some(computed), error: None }
        }
        Err(err) => failed(seconds, with_causes(&err)),
    }
}

/// The recorded run time of a finished stage output (`None` for outputs written before the
/// record existed, or by an executor outside this runner).
fn recorded_seconds(store: &Store, kind: StageKind, key: &str) -> Option<f64> {
    StageTiming::read(&store.stage_dir(kind, key)).ok().map(|t| t.seconds)
}

/// Writes each run's `config.toml` and `run.json` (before any stage runs, whatever the engine).
pub fn write_runs(plan: &Plan, store: &Store) -> std::io::Result<()> {
    plan.runs.iter().try_for_each(|run| write_run_files(plan, store, run))
}

fn write_run_files(plan: &Plan, store: &Store, run: &super::plan::PlannedRun) -> std::io::Result<()> {
    let dir = store.run_dir(&plan.name, &run.run.run_id);
    std::fs::create_dir_all(&dir)?;
    let config = toml::to_string(&run.run.experiment).map_err(std::io::Error::other)?;
    let header = format!("# Resolved configuration of run {} of experiment {}.\n", run.run.run_id, plan.name);
    write_atomic(&dir.join("config.toml"), (header + &config).as_bytes())?;
    let stages = run
        .stages
        .iter()
        .map(|(kind, n)| {
            let key = plan.nodes[*n].instance.key.clone();
            RunStage { stage: *kind, dir: relative(&dir, &store.stage_dir(*kind, &key)), key }
        })
        .collect();
    let record =
        RunRecord { run_id: run.run.run_id.clone(), name: plan.name.clone(), axes: run.run.axes.clone(), stages };
    record.write(&dir)
}

/// Writes each run's `timings.json` from the results of one invocation (one per plan node).
pub fn write_all_timings(plan: &Plan, store: &Store, summary: &Summary) -> std::io::Result<()> {
    plan.runs.iter().try_for_each(|run| write_timings(plan, store, run, summary))
}

fn write_timings(plan: &Plan, store: &Store, run: &super::plan::PlannedRun, summary: &Summary) -> std::io::Result<()> {
    let dir = store.run_dir(&plan.name, &run.run.run_id);
    let mut stages = serde_json::Map::new();
    let (mut total, mut compute) = (0.0, 0.0);
    for (kind, n) in &run.stages {
        let r = &summary.results[*n];
        total += r.seconds;
        compute += r.compute_seconds.unwrap_or(0.0);
        let mut entry = serde_json::to_value(r).expect("JSON");
        entry["key"] = plan.nodes[*n].instance.key.clone().into();
        entry["shared_by_runs"] = plan.nodes[*n].runs.len().into();
        stages.insert(kind.name().to_string(), entry);
    }
    let record = serde_json::json!({
        "run_id": run.run.run_id,
        "stages": stages,
        "total_seconds": total,
        "compute_seconds": compute,
    });
    let text = serde_json::to_string_pretty(&record).expect("JSON") + "\n";
    write_atomic(&dir.join("timings.json"), text.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_stage_error_shows_its_causes_once() {
        let path = PathBuf::from("runs/stages/label/k/labels.json");
        let source = serde_json::from_str::<serde_json::Value>("{").unwrap_err();
        let cause = source.to_string();
        let err = StageError::from(ReadError::Json { path: path.clone(), source });
        assert_eq!(err.to_string(), "cannot read runs/stages/label/k/labels.json");
        assert!(std::error::Error::source(&err).is_some(), "the cause stays typed");
        assert_eq!(with_causes(&err), format!("cannot read runs/stages/label/k/labels.json: {cause}"));
        // An error that prints its source itself does not get it twice.
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "no such file");
        let err = StageError::from(EpisodeFileError::Io { path: path.clone(), source: io });
        assert_eq!(with_causes(&err), "runs/stages/label/k/labels.json: no such file");
    }
}
