//! Simulated Franka Panda tasks in MuJoCo: the arm ([`panda`]), operational-space control
//! ([`osc`]), the robomimic tasks Lift, Can and Square ([`tasks`]) as
//! [`Environment`](crate::episode::Environment)s ([`env`]), scripted demonstrators that behave
//! like human operators of varying skill ([`demo`]), and parallel, deterministic collection of
//! demonstrations. Only [`mj`] touches the MuJoCo binding.
//!
//! Entry points for the pipeline: [`make_env`], [`compile`], [`collect_demos`].

pub mod bench;
pub mod demo;
pub mod env;
pub mod math;
pub mod mj;
pub mod osc;
pub mod panda;
pub mod rng;
pub mod tasks;

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex, OnceLock};

use rayon::prelude::*;

pub use demo::Profile;
pub use env::{CameraError, CompiledTask, SimEnv};

use crate::episode::{EPISODE_SCHEMA_VERSION, Environment, Episode, EpisodeMeta, Outcome, Source};

/// A simulated task: the typed id every function below the command line takes. Parsed from its
/// name once, at the edge (`"lift".parse::<TaskId>()`), or converted from the experiment's
/// [`config::Task`](crate::config::Task) (which also names tasks this build does not simulate).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum TaskId {
    Lift,
    Can,
    Square,
}

impl TaskId {
    /// Every task this module provides, in the order `pacl tasks` lists them.
    pub const ALL: [TaskId; 3] = [TaskId::Lift, TaskId::Can, TaskId::Square];

    /// The name used in experiment files, episode metadata and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            TaskId::Lift => "lift",
            TaskId::Can => "can",
            TaskId::Square => "square",
        }
    }

    /// A one-line description.
    pub fn description(self) -> &'static str {
        match self {
            TaskId::Lift => "Lift a ~4 cm cube until its centre is 4 cm above the table; 1 Panda, horizon 400",
            TaskId::Can => "Move a can from bin 1 into its compartment of bin 2; 1 Panda, horizon 400",
            TaskId::Square => "Fit the square nut over the square peg; 1 Panda, horizon 400",
        }
    }
}

impl std::fmt::Display for TaskId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for TaskId {
    type Err = SimError;
    fn from_str(name: &str) -> Result<Self, SimError> {
        TaskId::ALL.into_iter().find(|t| t.name() == name).ok_or_else(|| SimError::UnknownTask {
            name: name.to_string(),
            known: TaskId::ALL.map(TaskId::name).join(", "),
        })
    }
}

impl TryFrom<crate::config::Task> for TaskId {
    type Error = SimError;
    fn try_from(task: crate::config::Task) -> Result<Self, SimError> {
        use crate::config::Task;
        match task {
            Task::Lift => Ok(TaskId::Lift),
            Task::Can => Ok(TaskId::Can),
            Task::Square => Ok(TaskId::Square),
            Task::Transport | Task::ToolHang => Err(SimError::NotSimulated(task)),
        }
    }
}

/// The tasks this module provides, with a one-line description each.
pub const TASKS: [(&str, &str); 3] = [
    ("lift", "Lift a ~4 cm cube until its centre is 4 cm above the table; 1 Panda, horizon 400"),
    ("can", "Move a can from bin 1 into its compartment of bin 2; 1 Panda, horizon 400"),
    ("square", "Fit the square nut over the square peg; 1 Panda, horizon 400"),
];

/// Errors of the simulation entry points.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("unknown task `{name}` (known: {known})")]
    UnknownTask { name: String, known: String },
    #[error("task `{0:?}` is not simulated in this version (simulated: lift, can, square)")]
    NotSimulated(crate::config::Task),
    #[error(transparent)]
    MuJoCo(#[from] mj::MjError),
    #[error(transparent)]
    Camera(#[from] env::CameraError),
}

/// Camera images to record with each observation (none by default: low-dim runs render
/// nothing).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Cameras {
    pub names: Vec<String>,
    pub width: u32,
    pub height: u32,
}

impl Default for Cameras {
    fn default() -> Self {
        Self { names: Vec::new(), width: 84, height: 84 }
    }
}

impl Cameras {
    fn apply(&self, env: SimEnv) -> Result<SimEnv, env::CameraError> {
        if self.names.is_empty() {
            return Ok(env);
        }
        let names: Vec<&str> = self.names.iter().map(String::as_str).collect();
        env.with_cameras(&names, self.width, self.height)
    }
}

fn new_task(name: &str) -> Result<Box<dyn env::Task>, SimError> {
    Ok(match name {
        "lift" => Box::new(tasks::lift::Lift::default()),
        "can" => Box::new(tasks::can::Can::default()),
        "square" => Box::new(tasks::square::Square::default()),
        _ => {
            return Err(SimError::UnknownTask { name: name.to_string(), known: TASKS.map(|(n, _)| n).join(", ") });
        }
    })
}

/// The full scene MJCF of a task.
pub fn scene_mjcf(task: &str) -> Result<String, SimError> {
    Ok(env::scene_xml(new_task(task)?.as_ref()))
}

/// Compiles a task's scene once per process and shares it (cheap to clone).
pub fn compile(task: &str) -> Result<CompiledTask, SimError> {
    static CACHE: OnceLock<Mutex<BTreeMap<String, CompiledTask>>> = OnceLock::new();
    let cache = CACHE.get_or_init(Default::default);
    if let Some(found) = cache.lock().expect("cache lock").get(task) {
        return Ok(found.clone());
    }
    let compiled = CompiledTask::compile(new_task(task)?)?;
    cache.lock().expect("cache lock").insert(task.to_string(), compiled.clone());
    Ok(compiled)
}

/// A fresh environment of a task (its own simulation state over the shared scene).
pub fn make_env(task: &str) -> Result<SimEnv, SimError> {
    Ok(SimEnv::new(&compile(task)?))
}

/// The seed of episode `index` of a collection seeded with `seed`: episodes are independent of
/// each other and of how they are scheduled.
pub fn episode_seed(seed: u64, index: u64) -> u64 {
    let mut r = rng::Rng::new(seed ^ index.wrapping_mul(0x9E37_79B9_7F4A_7C15));
    r.next_u64()
}

/// Runs one scripted demonstration: reset with `seed`, act until success or the horizon.
pub fn run_demo(env: &mut SimEnv, task: &str, profile: Profile, seed: u64, episode_id: u64) -> Episode {
    let mut operator = demo::Operator::new(task, profile, seed);
    let mut observation = env.reset(seed);
    let meta = EpisodeMeta {
        task: task.to_string(),
        source: Source::Human,
        seed,
        episode_id,
        control_hz: env.control_hz(),
        schema_version: EPISODE_SCHEMA_VERSION,
        producer: profile.name().to_string(),
    };
    let mut episode = Episode::new(meta, env.action_dim(), &observation);
    for _ in 0..env.horizon() {
        let action = operator.act(&observation);
        episode.push(&observation, &action);
        let result = env.step(&action);
        observation = result.observation;
        if result.success {
            episode.outcome = Outcome::Success;
        }
        if result.done {
            break;
        }
    }
    episode
}

/// Collects `n` scripted demonstrations in parallel on `jobs` threads (0: all cores). Episode
/// `i` uses [`episode_seed`]`(seed, i)`, so the result is identical for any `jobs`.
/// `on_done` is called once per finished episode (progress reporting).
pub fn collect_demos_with(
    task: &str,
    n: usize,
    seed: u64,
    profile: Profile,
    jobs: usize,
    cameras: &Cameras,
    on_done: &(dyn Fn(&Episode) + Sync),
) -> Result<Vec<Episode>, SimError> {
    let compiled = compile(task)?;
    // Check the camera request once here, so that workers cannot fail on it.
    cameras.apply(SimEnv::new(&compiled))?;
    let pool = rayon::ThreadPoolBuilder::new().num_threads(jobs).build().expect("thread pool");
    let compiled = Arc::new(compiled);
    let episodes = pool.install(|| {
        (0..n as u64)
            .into_par_iter()
            .map_init(
                || cameras.apply(SimEnv::new(&compiled)).expect("cameras checked above"),
                |env, i| {
                    let episode = run_demo(env, task, profile, episode_seed(seed, i), i);
                    on_done(&episode);
                    episode
                },
            )
            .collect::<Vec<_>>()
    });
    Ok(episodes)
}

/// [`collect_demos_with`] without progress reporting.
pub fn collect_demos(task: &str, n: usize, seed: u64, profile: Profile, jobs: usize) -> Result<Vec<Episode>, SimError> {
    collect_demos_with(task, n, seed, profile, jobs, &Cameras::default(), &|_| {})
}
