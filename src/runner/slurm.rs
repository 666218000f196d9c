//! The Slurm engine: a [`Plan`] submitted as one array job per stage level, each task one stage
//! execution. The plan is the local engine's (deduplicated, cached stages dropped); what is
//! already queued or running under another submission (its [`Submitted`] marker names a job
//! still in the queue) is not submitted again, and its dependents wait for that job. Levels
//! depend on the levels (or foreign jobs) they read with `afterany`, and a task whose inputs are
//! missing when it starts ends as skipped, so one failure stops only its dependents and nothing
//! waits forever. Every task runs [`run_stage`] under the stage's lock, as the local engine does.
//!
//! ```text
//! <out>/<name>/slurm/<submission>/manifest.json       the stage executions of each level
//! <out>/<name>/slurm/<submission>/jobs.json           each level's array job id
//! <out>/<name>/slurm/<submission>/<stage>.sbatch      the batch script of a level
//! <out>/<name>/slurm/<submission>/logs/<stage>-<i>.log      a task's output (stderr included)
//! <out>/<name>/slurm/<submission>/results/<stage>-<i>.json  a task's result (`TaskResult`)
//! ```
//!
//! Only `runner::sbatch` runs Slurm commands.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};

use crate::config::{Experiment, Slurm};
use crate::model::BackendKind;

use super::execute::{NodeResult, Outcome, StageExecutor, Summary, run_stage, with_causes};
use super::plan::{Plan, table};
use super::sbatch::{self, ArrayJob, QueueState, SlurmError};
use super::stages::{StageInstance, StageKind};
use super::store::{
    ReadError, RunRecord, StageTiming, Store, Submitted, find_run_files, host_name, read_json, write_json,
};

/// The stages that train a model and get `[slurm] gpus`.
pub const TRAINING: [StageKind; 3] = [StageKind::Pretrain, StageKind::Critic, StageKind::Posttrain];

/// Why a submission, a status or a task could not be done.
#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    #[error(transparent)]
    Slurm(#[from] SlurmError),
    #[error(transparent)]
    Read(#[from] ReadError),
    #[error(transparent)]
    Io(#[from] std::io::Error),
    #[error(
        "`slurm.gpus = {0}` trains with --model-backend tch-cuda, which this build lacks (build with --features tch, docs/models.md)"
    )]
    NoGpuBackend(u32),
    #[error("{} has no level {stage} with a task {index} (SLURM_ARRAY_TASK_ID)", manifest.display())]
    NoTask { manifest: PathBuf, stage: StageKind, index: usize },
}

/// `manifest.json`: what a submission's tasks run. Everything a task needs is here; it reads no
/// experiment file.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Manifest {
    pub name: String,
    /// The store's root, absolute.
    pub store: PathBuf,
    pub host: String,
    /// Seconds since the Unix epoch.
    pub submitted_at: f64,
    pub levels: Vec<Level>,
}

/// One array job: the executions of one stage.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Level {
    pub stage: StageKind,
    pub backend: BackendKind,
    /// Worker threads of a task (`[slurm] cpus`).
    pub threads: usize,
    /// By array index.
    pub tasks: Vec<Task>,
}

/// One stage execution.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Task {
    pub instance: StageInstance,
    /// The configuration of one of the runs that share the stage (only the fields it reads
    /// matter).
    pub experiment: Experiment,
    /// How many runs of the plan share it.
    pub runs: usize,
}

/// `jobs.json`: the array job of each submitted level, and the jobs of other submissions that
/// run stages of this plan.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Jobs {
    pub levels: BTreeMap<StageKind, String>,
    pub waits_on: BTreeSet<String>,
}

/// `results/<stage>-<i>.json`: how a task ended.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TaskResult {
    #[serde(flatten)]
    pub result: NodeResult,
    pub host: String,
    pub job: Option<String>,
    /// Seconds since the Unix epoch when the task's process started and when it ended.
    pub started_at: f64,
    pub finished_at: f64,
}

const MANIFEST: &str = "manifest.json";
const JOBS: &str = "jobs.json";

fn now() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}

fn result_path(submission: &Path, stage: StageKind, index: usize) -> PathBuf {
    submission.join("results").join(format!("{stage}-{index}.json"))
}

/// The log of a task.
pub fn log_path(submission: &Path, stage: StageKind, index: usize) -> PathBuf {
    submission.join("logs").join(format!("{stage}-{index}.log"))
}

/// The directory holding an experiment's submissions.
pub fn submissions_dir(store: &Store, name: &str) -> PathBuf {
    store.root.join(name).join("slurm")
}

/// How `pacl run --engine slurm` submits.
#[derive(Debug, Clone)]
pub struct SubmitOptions {
    pub resources: Slurm,
    /// The backend of the stages that get no GPU.
    pub backend: BackendKind,
    /// The `pacl` binary the tasks run (on the shared filesystem).
    pub exe: PathBuf,
}

/// What a submission did.
#[derive(Debug, Clone)]
pub struct Submission {
    pub dir: PathBuf,
    pub manifest: Manifest,
    pub jobs: Jobs,
    /// Stage executions already queued or running under another submission.
    pub queued_elsewhere: usize,
    /// Stage executions found finished (by the plan or since).
    pub cached: usize,
}

impl Submission {
    pub fn submitted(&self) -> usize {
        self.manifest.levels.iter().map(|l| l.tasks.len()).sum()
    }

    /// The jobs whose end `--wait` waits for.
    pub fn job_ids(&self) -> Vec<String> {
        self.jobs.levels.values().chain(&self.jobs.waits_on).cloned().collect()
    }
}

/// Submits the plan's stage executions that are not finished, queued or running. Holds the
/// store's submission lock throughout, so that concurrent submitters of overlapping sweeps
/// submit each stage once.
pub fn submit(plan: &Plan, store: &Store, options: &SubmitOptions) -> Result<Submission, EngineError> {
    let gpus = options.resources.gpus;
    let gpu_backend = (gpus > 0).then_some(BackendKind::TchCuda);
    if gpu_backend.is_some() && !cfg!(feature = "tch") {
        return Err(EngineError::NoGpuBackend(gpus));
    }
    let root = std::path::absolute(&store.root)?;
    let store = Store::new(&root);
    let _lock = store.lock_submissions()?;
    let queue = sbatch::queue()?;

    // Per stage execution: cached, queued under another submission (its job), or to submit.
    let mut cached = 0;
    let mut elsewhere: BTreeMap<(StageKind, String), String> = BTreeMap::new();
    let mut todo: Vec<usize> = Vec::new();
    for (n, node) in plan.nodes.iter().enumerate() {
        let (kind, key) = (node.instance.kind, &node.instance.key);
        if node.cached || store.is_done(kind, key) {
            cached += 1;
        } else if let Some(marker) = store.submitted(kind, key)
            && sbatch::in_queue(&queue, &marker.job).is_some()
        {
            elsewhere.insert((kind, key.clone()), marker.job);
        } else {
            todo.push(n);
        }
    }

    let submitted_at = now();
    let host = host_name();
    let stamp = format!("{}-{host}-{}", submitted_at as u64, std::process::id());
    let dir = submissions_dir(&store, &plan.name).join(stamp);
    std::fs::create_dir_all(dir.join("logs"))?;
    std::fs::create_dir_all(dir.join("results"))?;
    let threads = options.resources.cpus.get() as usize;
    let levels: Vec<Level> = StageKind::ALL
        .iter()
        .filter_map(|&stage| {
            let tasks: Vec<Task> = todo
                .iter()
                .filter(|&&n| plan.nodes[n].instance.kind == stage)
                .map(|&n| {
                    let node = &plan.nodes[n];
                    Task {
                        instance: node.instance.clone(),
                        experiment: plan.runs[node.runs[0]].run.experiment.clone(),
                        runs: node.runs.len(),
                    }
                })
                .collect();
            let backend = match gpu_backend {
                Some(gpu) if TRAINING.contains(&stage) => gpu,
                _ => options.backend,
            };
            (!tasks.is_empty()).then_some(Level { stage, backend, threads, tasks })
        })
        .collect();
    let manifest = Manifest { name: plan.name.clone(), store: root.clone(), host, submitted_at, levels };
    let manifest_path = dir.join(MANIFEST);
    write_json(&manifest_path, &manifest)?;

    // `--wait` waits for what other submissions run for this plan as well.
    let mut jobs = Jobs { levels: BTreeMap::new(), waits_on: elsewhere.values().cloned().collect() };
    for level in &manifest.levels {
        // The jobs that produce this level's inputs: earlier levels of this submission, or the
        // jobs of other submissions that will.
        let mut after = BTreeSet::new();
        for task in &level.tasks {
            for (kind, key) in &task.instance.inputs {
                if let Some(job) = jobs.levels.get(kind) {
                    after.insert(job.clone());
                } else if let Some(job) = elsewhere.get(&(*kind, key.clone())) {
                    after.insert(job.clone());
                }
            }
        }
        let script = dir.join(format!("{}.sbatch", level.stage));
        std::fs::write(&script, batch_script(&options.exe, &manifest_path, level))?;
        let options = sbatch_options(&options.resources, level.stage);
        let name = format!("pacl-{}-{}", plan.name, level.stage);
        let output = dir.join("logs").join(format!("{}-%a.log", level.stage));
        let after: Vec<String> = after.into_iter().collect();
        let job = ArrayJob {
            script: &script,
            tasks: level.tasks.len(),
            name: &name,
            output: &output,
            after: &after,
            options: &options,
        };
        let id = sbatch::submit(&job)?;
        for (index, task) in level.tasks.iter().enumerate() {
            let marker = Submitted { job: format!("{id}_{index}"), submission: dir.clone(), index, submitted_at };
            marker.write(&store, level.stage, &task.instance.key)?;
        }
        tracing::info!("{}: {} task(s) in array job {id}", level.stage, level.tasks.len());
        jobs.levels.insert(level.stage, id);
        write_json(&dir.join(JOBS), &jobs)?;
    }
    write_json(&dir.join(JOBS), &jobs)?;
    Ok(Submission { dir, manifest, jobs, queued_elsewhere: elsewhere.len(), cached })
}

fn batch_script(exe: &Path, manifest: &Path, level: &Level) -> String {
    format!(
        "#!/bin/sh\n# {} stage execution(s) of `{}`, one per array task; written by `pacl run --engine slurm`.\nexec {} stage-task {} {}\n",
        level.tasks.len(),
        level.stage,
        shell_quote(&exe.display().to_string()),
        shell_quote(&manifest.display().to_string()),
        level.stage
    )
}

fn shell_quote(text: &str) -> String {
    format!("'{}'", text.replace('\'', r"'\''"))
}

/// The resource options of a level's jobs.
pub fn sbatch_options(resources: &Slurm, stage: StageKind) -> Vec<String> {
    let mut options = vec![format!("--cpus-per-task={}", resources.cpus)];
    if let Some(partition) = &resources.partition {
        options.push(format!("--partition={partition}"));
    }
    if let Some(account) = &resources.account {
        options.push(format!("--account={account}"));
    }
    if let Some(time) = &resources.time {
        options.push(format!("--time={}", time.as_str()));
    }
    if let Some(memory) = &resources.memory {
        options.push(format!("--mem={}", memory.as_str()));
    }
    if resources.gpus > 0 && TRAINING.contains(&stage) {
        options.push(format!("--gpus={}", resources.gpus));
    }
    options
}

/// Waits until none of the submission's jobs (nor the foreign ones it waits for) is queued or
/// running, polling `squeue` every `poll`.
pub fn wait(submission: &Submission, poll: Duration) -> Result<(), EngineError> {
    let ids = submission.job_ids();
    loop {
        let queue = sbatch::queue()?;
        if ids.iter().all(|id| sbatch::in_queue(&queue, id).is_none()) {
            return Ok(());
        }
        std::thread::sleep(poll);
    }
}

/// After [`wait`]: one result per plan node, from the tasks' result records (a task that left
/// none was killed: failed), for the runs' `timings.json`.
pub fn summary(plan: &Plan, store: &Store) -> Summary {
    let results = plan
        .nodes
        .iter()
        .map(|node| {
            let (kind, key) = (node.instance.kind, &node.instance.key);
            let recorded = || StageTiming::read(&store.stage_dir(kind, key)).ok().map(|t| t.seconds);
            if node.cached {
                return NodeResult { outcome: Outcome::Cached, seconds: 0.0, compute_seconds: recorded(), error: None };
            }
            match store
                .submitted(kind, key)
                .map(|m| read_json::<TaskResult>(&result_path(&m.submission, kind, m.index)))
            {
                Some(Ok(task)) => task.result,
                _ if store.is_done(kind, key) => {
                    NodeResult { outcome: Outcome::Cached, seconds: 0.0, compute_seconds: recorded(), error: None }
                }
                _ => NodeResult {
                    outcome: Outcome::Failed,
                    seconds: 0.0,
                    compute_seconds: None,
                    error: Some("the job ended without a result (cancelled, time limit or node failure)".into()),
                },
            }
        })
        .collect();
    Summary { results }
}

/// Runs task `index` of level `stage` of a manifest (the hidden `pacl stage-task`), writes its
/// result record, and returns it.
pub fn run_task(
    manifest_path: &Path,
    manifest: &Manifest,
    stage: StageKind,
    index: usize,
    executor: &dyn StageExecutor,
) -> Result<TaskResult, EngineError> {
    let started_at = now();
    let no_task = || EngineError::NoTask { manifest: manifest_path.to_path_buf(), stage, index };
    let level = manifest.levels.iter().find(|l| l.stage == stage).ok_or_else(no_task)?;
    let task = level.tasks.get(index).ok_or_else(no_task)?;
    let store = Store::new(&manifest.store);
    // Its workers run the stages, whose rollouts may render cameras.
    let pool = crate::sim::RenderPool::new(level.threads.max(1)).map_err(std::io::Error::other)?;
    // A stage that panics is a failed stage with the panic's message (and its backtrace in the
    // log), not a task that vanished.
    let result = pool.install(|| {
        std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            run_stage(&store, executor, &task.instance, &task.experiment, task.runs)
        }))
        .unwrap_or_else(|panic| {
            let message = panic
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "unknown panic".into());
            NodeResult {
                outcome: Outcome::Failed,
                seconds: 0.0,
                compute_seconds: None,
                error: Some(format!("panicked: {message}")),
            }
        })
    });
    let job = std::env::var("SLURM_ARRAY_JOB_ID").ok().map(|job| format!("{job}_{index}"));
    let record = TaskResult { result, host: host_name(), job, started_at, finished_at: now() };
    let submission = manifest_path.parent().unwrap_or(Path::new("."));
    write_json(&result_path(submission, stage, index), &record)?;
    Ok(record)
}

impl Manifest {
    pub fn read(path: &Path) -> Result<Manifest, ReadError> {
        read_json(path)
    }
}

/// Where one stage execution of an experiment stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum State {
    /// Submitted, waiting for its inputs or for resources.
    Queued,
    Running,
    Done,
    Failed,
    /// An input was missing when it started.
    Skipped,
    /// Its job ended without a result: cancelled, past its time limit, or its node failed. The
    /// next submission runs it again.
    Killed,
    /// Neither finished nor submitted.
    NotSubmitted,
}

impl std::fmt::Display for State {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            State::Queued => "queued",
            State::Running => "running",
            State::Done => "done",
            State::Failed => "failed",
            State::Skipped => "skipped",
            State::Killed => "killed",
            State::NotSubmitted => "not submitted",
        })
    }
}

/// One row of `pacl status`.
#[derive(Debug, Clone, Serialize)]
pub struct StageStatus {
    pub stage: StageKind,
    pub key: String,
    pub state: State,
    /// How many of the experiment's runs use it.
    pub runs: usize,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub job: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub log: Option<PathBuf>,
    /// The task's result record, when it left one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub result: Option<TaskResult>,
}

/// The stage executions of the runs stored under `dir` (an experiment's directory), from the
/// store, the [`Submitted`] markers and the queue. `queue` is `None` when `squeue` could not be
/// asked; a submitted stage then shows what its result record says, or `queued`.
pub fn status(
    store: &Store,
    dir: &Path,
    queue: Option<&BTreeMap<String, QueueState>>,
) -> Result<Vec<StageStatus>, EngineError> {
    let mut stages: BTreeMap<(StageKind, String), usize> = BTreeMap::new();
    for path in find_run_files(dir) {
        for stage in RunRecord::read(&path)?.stages {
            *stages.entry((stage.stage, stage.key)).or_insert(0) += 1;
        }
    }
    let rows = stages
        .into_iter()
        .map(|((stage, key), runs)| {
            let mut row = StageStatus {
                stage,
                key,
                state: State::NotSubmitted,
                runs,
                job: None,
                error: None,
                log: None,
                result: None,
            };
            let marker = store.submitted(stage, &row.key);
            if let Some(marker) = &marker {
                row.job = Some(marker.job.clone());
                row.log = Some(log_path(&marker.submission, stage, marker.index));
                row.result = read_json::<TaskResult>(&result_path(&marker.submission, stage, marker.index)).ok();
            }
            row.state = if store.is_done(stage, &row.key) {
                State::Done
            } else if let Some(marker) = &marker {
                match (queue.map(|q| sbatch::in_queue(q, &marker.job)), &row.result) {
                    (Some(Some(QueueState::Pending)), _) => State::Queued,
                    (Some(Some(QueueState::Running)), _) => State::Running,
                    (_, Some(task)) => match task.result.outcome {
                        Outcome::Failed => State::Failed,
                        Outcome::Skipped => State::Skipped,
                        // It ran, but its output is gone (removed since).
                        Outcome::Ran | Outcome::Cached => State::NotSubmitted,
                    },
                    (None, None) => State::Queued,
                    (Some(None), None) => State::Killed,
                }
            } else {
                State::NotSubmitted
            };
            row.error = match row.state {
                State::Failed | State::Skipped => row.result.as_ref().and_then(|t| t.result.error.clone()),
                State::Killed => Some("the job ended without a result (cancelled, time limit or node failure)".into()),
                _ => None,
            };
            row
        })
        .collect();
    Ok(rows)
}

/// `pacl status` as a table: one row per stage execution, then the counts.
pub fn render_status(rows: &[StageStatus]) -> String {
    let mut cells = vec![["stage", "key", "state", "runs", "job", "detail"].map(String::from).to_vec()];
    for row in rows {
        let log = row
            .log
            .as_ref()
            .filter(|_| matches!(row.state, State::Failed | State::Skipped | State::Killed | State::Running));
        let detail = match (&row.error, log) {
            (Some(error), Some(log)) => format!("{error} (log: {})", log.display()),
            (Some(error), None) => error.clone(),
            (None, Some(log)) => format!("log: {}", log.display()),
            (None, None) => String::new(),
        };
        cells.push(vec![
            row.stage.to_string(),
            row.key.clone(),
            row.state.to_string(),
            row.runs.to_string(),
            row.job.clone().unwrap_or_else(|| "-".into()),
            detail,
        ]);
    }
    let mut text = table(&cells);
    let mut counts: BTreeMap<String, usize> = BTreeMap::new();
    for row in rows {
        *counts.entry(row.state.to_string()).or_insert(0) += 1;
    }
    let counts: Vec<String> = counts.iter().map(|(state, n)| format!("{n} {state}")).collect();
    text.push_str(&format!("\n{} stage executions: {}\n", rows.len(), counts.join(", ")));
    text
}

/// Cancels every job of the experiment's submissions that is still queued or running; returns
/// the cancelled job ids.
pub fn cancel(name_dir: &Path) -> Result<Vec<String>, EngineError> {
    let queue = sbatch::queue()?;
    let mut ids = BTreeSet::new();
    let dir = name_dir.join("slurm");
    if let Ok(entries) = std::fs::read_dir(&dir) {
        for entry in entries.flatten() {
            let path = entry.path().join(JOBS);
            if !path.is_file() {
                continue;
            }
            let jobs: Jobs = read_json(&path)?;
            ids.extend(jobs.levels.into_values().filter(|id| sbatch::in_queue(&queue, id).is_some()));
        }
    }
    let ids: Vec<String> = ids.into_iter().collect();
    sbatch::cancel(&ids)?;
    Ok(ids)
}

/// The queue, or `None` (logged) when `squeue` cannot be asked.
pub fn queue_if_reachable() -> Option<BTreeMap<String, QueueState>> {
    match sbatch::queue() {
        Ok(queue) => Some(queue),
        Err(err) => {
            tracing::warn!("the Slurm queue is not available, states come from the store only: {}", with_causes(&err));
            None
        }
    }
}
