//! Simulated Franka Panda tasks in MuJoCo: the arm ([`panda`]), operational-space control
//! ([`osc`]), the robomimic tasks Lift, Can and Square ([`tasks`]) as
//! [`Environment`](crate::episode::Environment)s ([`env`]), scripted demonstrators that behave
//! like human operators of varying skill ([`demo`]), and parallel, deterministic collection of
//! demonstrations. Only [`mj`] touches the MuJoCo binding.
//!
//! A task is a [`TaskId`] everywhere below the command line: its name is parsed once, at the
//! edge, and each `TaskId` maps to its scene and success check ([`env::Task`]) and its scripted
//! operator's decisions ([`demo::Script`]), both in its module of [`tasks`]. Entry points for the
//! pipeline: [`make_env`], [`compile`], [`run_demo`], [`collect_demos`].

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

pub use demo::{Profile, UnknownProfile};
pub use env::{CameraError, CompiledTask, JointsError, SimEnv};

use crate::episode::{EPISODE_SCHEMA_VERSION, Environment, Episode, EpisodeMeta, Outcome, Source};

/// A simulated task: the typed id every function below the command line takes. Parsed from its
/// name once, at the edge (`"lift".parse::<TaskId>()`), or converted from the experiment's
/// [`config::Task`](crate::config::Task) (which also names tasks this build does not simulate).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum TaskId {
    Lift,
    Can,
    Square,
    Transport,
    ToolHang,
}

impl TaskId {
    /// Every task this module provides, in the order `pacl tasks` lists them.
    pub const ALL: [TaskId; 5] = [TaskId::Lift, TaskId::Can, TaskId::Square, TaskId::Transport, TaskId::ToolHang];

    /// The name used in experiment files, episode metadata and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            TaskId::Lift => "lift",
            TaskId::Can => "can",
            TaskId::Square => "square",
            TaskId::Transport => "transport",
            TaskId::ToolHang => "tool_hang",
        }
    }

    /// A one-line description.
    pub fn description(self) -> &'static str {
        match self {
            TaskId::Lift => "Lift a ~4 cm cube until its centre is 4 cm above the table; 1 Panda, horizon 400",
            TaskId::Can => "Move a can from bin 1 into its compartment of bin 2; 1 Panda, horizon 400",
            TaskId::Square => "Fit the square nut over the square peg; 1 Panda, horizon 400",
            TaskId::Transport => {
                "Hand a hammer from a lidded bin over into a target bin, trash out of it; 2 Pandas, horizon 700"
            }
            TaskId::ToolHang => "Put a hook frame into a stand, hang a wrench on it; 1 Panda, horizon 700",
        }
    }

    /// The task's scene, randomisation, observation and success check.
    fn definition(self) -> Box<dyn env::Task> {
        match self {
            TaskId::Lift => Box::new(tasks::lift::Lift::default()),
            TaskId::Can => Box::new(tasks::can::Can::default()),
            TaskId::Square => Box::new(tasks::square::Square::default()),
            TaskId::Transport => Box::new(tasks::transport::Transport::default()),
            TaskId::ToolHang => Box::new(tasks::tool_hang::ToolHang::default()),
        }
    }

    /// The revision of the task's episodes: bumped with any change of the task alone that
    /// changes what its episodes are (its scene, dynamics, placement, observation or success
    /// check), so that no store reuses a demonstration, rollout or anything trained on them from
    /// an earlier revision. A stage that reads `task` hashes it beside the name once it is above 0
    /// (`runner::stages`), so the other tasks' keys, and their stores, stay as they were. A change
    /// of every task bumps the stages' versions instead.
    ///
    /// Transport 1: its two arms collide with each other (session 14).
    pub fn scene_revision(self) -> u32 {
        match self {
            TaskId::Transport => 1,
            TaskId::Lift | TaskId::Can | TaskId::Square | TaskId::ToolHang => 0,
        }
    }

    /// The cameras robomimic records for the task (its image datasets' `camera_names`): what an
    /// experiment's `policy.cameras` may name.
    pub fn cameras(self) -> &'static [&'static str] {
        match self {
            TaskId::Lift | TaskId::Can | TaskId::Square => &["agentview", "robot0_eye_in_hand"],
            TaskId::Transport => &["shouldercamera0", "shouldercamera1", "robot0_eye_in_hand", "robot1_eye_in_hand"],
            TaskId::ToolHang => &["sideview", "robot0_eye_in_hand"],
        }
    }

    /// The low-dimensional observation keys of the task ([`SimEnv`]'s observation), known without
    /// building the scene: per arm `robotN_eef_pos`, `robotN_eef_quat`, `robotN_gripper_qpos`,
    /// then `object`. `config::supported` checks `policy.obs_keys` against them.
    pub fn low_dim_keys(self) -> Vec<String> {
        let mut keys: Vec<String> = self
            .definition()
            .arms()
            .iter()
            .flat_map(|m| ["eef_pos", "eef_quat", "gripper_qpos"].map(|k| format!("{}{k}", m.prefix)))
            .collect();
        keys.push("object".to_string());
        keys
    }

    /// Where the object's world pose (position, then `[x, y, z, w]` quaternion) starts in the
    /// task's `object` observation: what the scripted operator reads.
    pub fn object_pose_index(self) -> usize {
        match self {
            TaskId::Lift | TaskId::Transport => 0,
            TaskId::Can | TaskId::Square => tasks::POSE_IN_GRIPPER_OBS,
            // The wrench's pose (the third object's).
            TaskId::ToolHang => 2 * 14 + tasks::POSE_IN_GRIPPER_OBS,
        }
    }

    /// The task's decisions for the one-arm pick-and-place operator ([`demo::Operator`]);
    /// `None` for Transport, whose two arms have their own operator
    /// ([`tasks::transport::TransportOperator`]), and for ToolHang, whose frame insertion and
    /// wrench hanging have theirs ([`tasks::tool_hang::ToolHangOperator`]).
    pub fn script(self) -> Option<&'static dyn demo::Script> {
        match self {
            TaskId::Lift => Some(&tasks::lift::LiftScript),
            TaskId::Can => Some(&tasks::can::CanScript),
            TaskId::Square => Some(&tasks::square::SquareScript),
            TaskId::Transport | TaskId::ToolHang => None,
        }
    }

    /// Whether the task has a scripted operator ([`demo::Operator`]): what `pacl demos` and the
    /// `demos` stage need. Every simulated task has one; a task added without one would take its
    /// demonstrations from a dataset (`data.source`).
    pub fn has_operator(self) -> bool {
        match self {
            TaskId::Lift | TaskId::Can | TaskId::Square | TaskId::Transport | TaskId::ToolHang => true,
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
            Task::Transport => Ok(TaskId::Transport),
            Task::ToolHang => Ok(TaskId::ToolHang),
            Task::Robot(_) => Err(SimError::NotSimulated(task)),
        }
    }
}

/// Errors of the simulation entry points.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("unknown task `{name}` (known: {known})")]
    UnknownTask { name: String, known: String },
    #[error(
        "task `{}` is not simulated in this version (simulated: {})",
        .0,
        TaskId::ALL.map(TaskId::name).join(", ")
    )]
    NotSimulated(crate::config::Task),
    #[error(
        "task `{0}` has no scripted operator in this version (operated: {ops}); its demonstrations come from a \
         dataset (`data.source`, docs/formats.md)",
        ops = TaskId::ALL.into_iter().filter(|t| t.has_operator()).map(TaskId::name).collect::<Vec<_>>().join(", ")
    )]
    NoOperator(TaskId),
    #[error(transparent)]
    MuJoCo(#[from] mj::MjError),
    #[error(transparent)]
    Camera(#[from] env::CameraError),
}

/// The cargo feature that builds camera rendering (MuJoCo's offscreen context over EGL).
pub const RENDER_FEATURE: &str = "render";
/// Whether this build renders cameras ([`RENDER_FEATURE`]).
pub const RENDER_BUILT: bool = cfg!(feature = "render");

/// Camera images to record with each observation (none by default: low-dim runs render
/// nothing).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Cameras {
    pub names: Vec<String>,
    pub width: u32,
    pub height: u32,
    /// Rendered into every observation (recorded); else only when the rollout asks
    /// ([`SimEnv::on_demand`]).
    pub every_step: bool,
}

impl Default for Cameras {
    fn default() -> Self {
        Self { names: Vec::new(), width: 84, height: 84, every_step: true }
    }
}

impl Cameras {
    /// `names` at robomimic's square `size` (84 for every task pacl simulates), rendered into
    /// every observation.
    pub fn square(names: &[String], size: u32) -> Self {
        Self { names: names.to_vec(), width: size, height: size, every_step: true }
    }

    /// The same cameras rendered only when asked ([`SimEnv::on_demand`]).
    pub fn on_demand(self) -> Self {
        Self { every_step: false, ..self }
    }

    /// `env` rendering these cameras (`env` itself when there are none).
    pub fn apply(&self, env: SimEnv) -> Result<SimEnv, env::CameraError> {
        if self.names.is_empty() {
            return Ok(env);
        }
        let names: Vec<&str> = self.names.iter().map(String::as_str).collect();
        let env = env.with_cameras(&names, self.width, self.height)?;
        Ok(if self.every_step { env } else { env.on_demand() })
    }
}

/// A rayon thread pool whose workers may render camera images, and whose drop returns only when
/// every worker has exited. A worker that rendered holds EGL state (its renderers, Mesa's
/// per-thread data), which it frees when it exits; rayon's own pool lets its workers exit at
/// no set time after it is dropped, and one still exiting while the process exits runs a
/// destructor of a library `exit` has already unloaded: a segfault or "double free or
/// corruption" after all the work was done (docs/sim.md). Every pool that runs simulated
/// episodes is one of these.
pub struct RenderPool {
    pool: Option<rayon::ThreadPool>,
    workers: Arc<Mutex<Vec<std::thread::JoinHandle<()>>>>,
}

impl RenderPool {
    /// A pool of `threads` workers (0: rayon's default, one per core).
    pub fn new(threads: usize) -> Result<Self, rayon::ThreadPoolBuildError> {
        let workers: Arc<Mutex<Vec<std::thread::JoinHandle<()>>>> = Arc::default();
        let spawned = workers.clone();
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .spawn_handler(move |worker| {
                let mut builder = std::thread::Builder::new();
                if let Some(name) = worker.name() {
                    builder = builder.name(name.to_owned());
                }
                if let Some(size) = worker.stack_size() {
                    builder = builder.stack_size(size);
                }
                let handle = builder.spawn(move || worker.run())?;
                spawned.lock().expect("workers lock").push(handle);
                Ok(())
            })
            .build()?;
        Ok(Self { pool: Some(pool), workers })
    }
}

impl std::ops::Deref for RenderPool {
    type Target = rayon::ThreadPool;
    fn deref(&self) -> &rayon::ThreadPool {
        self.pool.as_ref().expect("the pool lives until drop")
    }
}

impl Drop for RenderPool {
    fn drop(&mut self) {
        // Ends the workers (nothing is queued: `install` returns when its work is done), then
        // waits until each thread has finished, its thread-local destructors included.
        drop(self.pool.take());
        let workers = std::mem::take(&mut *self.workers.lock().unwrap_or_else(|e| e.into_inner()));
        let current = std::thread::current().id();
        for worker in workers {
            if worker.thread().id() != current {
                let _ = worker.join();
            }
        }
    }
}

/// The full scene MJCF of a task.
pub fn scene_mjcf(task: TaskId) -> String {
    env::scene_xml(task.definition().as_ref())
}

/// Compiles a task's scene once per process and shares it (cheap to clone).
pub fn compile(task: TaskId) -> Result<CompiledTask, SimError> {
    static CACHE: OnceLock<Mutex<BTreeMap<TaskId, CompiledTask>>> = OnceLock::new();
    let cache = CACHE.get_or_init(Default::default);
    if let Some(found) = cache.lock().expect("cache lock").get(&task) {
        return Ok(found.clone());
    }
    let compiled = CompiledTask::compile(task.definition())?;
    cache.lock().expect("cache lock").insert(task, compiled.clone());
    Ok(compiled)
}

/// A fresh environment of a task (its own simulation state over the shared scene).
pub fn make_env(task: TaskId) -> Result<SimEnv, SimError> {
    Ok(SimEnv::new(&compile(task)?))
}

/// The seed of episode `index` of a collection seeded with `seed`: episodes are independent of
/// each other and of how they are scheduled.
pub fn episode_seed(seed: u64, index: u64) -> u64 {
    let mut r = rng::Rng::new(seed ^ index.wrapping_mul(0x9E37_79B9_7F4A_7C15));
    r.next_u64()
}

/// Runs one scripted demonstration of `task` in `env` (an environment of that task): reset
/// with `seed`, act until success or the horizon.
pub fn run_demo(
    env: &mut SimEnv,
    task: TaskId,
    profile: Profile,
    seed: u64,
    episode_id: u64,
) -> Result<Episode, SimError> {
    let mut operator = demo::Operator::new(task, profile, seed)?;
    let mut observation = env.reset(seed);
    let meta = EpisodeMeta {
        task: task.name().to_string(),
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
    Ok(episode)
}

/// Collects `n` scripted demonstrations in parallel on `jobs` threads (0: all cores). Episode
/// `i` uses [`episode_seed`]`(seed, i)`, so the result is identical for any `jobs`.
/// `on_done` is called once per finished episode (progress reporting).
pub fn collect_demos_with(
    task: TaskId,
    n: usize,
    seed: u64,
    profile: Profile,
    jobs: usize,
    cameras: &Cameras,
    on_done: &(dyn Fn(&Episode) + Sync),
) -> Result<Vec<Episode>, SimError> {
    if !task.has_operator() {
        return Err(SimError::NoOperator(task));
    }
    let compiled = compile(task)?;
    // Check the camera request once here, so that workers cannot fail on it.
    cameras.apply(SimEnv::new(&compiled))?;
    let pool = RenderPool::new(jobs).expect("thread pool");
    let compiled = Arc::new(compiled);
    let episodes = pool.install(|| {
        (0..n as u64)
            .into_par_iter()
            .map_init(
                || cameras.apply(SimEnv::new(&compiled)).expect("cameras checked above"),
                |env, i| {
                    let episode =
                        run_demo(env, task, profile, episode_seed(seed, i), i).expect("the operator checked above");
                    on_done(&episode);
                    episode
                },
            )
            .collect::<Vec<_>>()
    });
    Ok(episodes)
}

/// [`collect_demos_with`] without progress reporting.
pub fn collect_demos(
    task: TaskId,
    n: usize,
    seed: u64,
    profile: Profile,
    jobs: usize,
) -> Result<Vec<Episode>, SimError> {
    collect_demos_with(task, n, seed, profile, jobs, &Cameras::default(), &|_| {})
}

#[cfg(test)]
mod tests {

    /// Dropping a [`RenderPool`] returns after every worker has run its thread-local
    /// destructors (where a worker frees its renderers and Mesa its per-thread state), so none
    /// is still exiting when the process does.
    #[test]
    fn a_render_pool_is_dropped_when_its_workers_have_exited() {
        use std::sync::atomic::{AtomicUsize, Ordering};
        static EXITED: AtomicUsize = AtomicUsize::new(0);
        struct OnExit;
        impl Drop for OnExit {
            fn drop(&mut self) {
                // Slower than a worker's wake-up, so that a drop that did not wait would miss it.
                std::thread::sleep(std::time::Duration::from_millis(50));
                EXITED.fetch_add(1, Ordering::SeqCst);
            }
        }
        thread_local! { static GUARD: std::cell::RefCell<Option<OnExit>> = const { std::cell::RefCell::new(None) }; }
        let pool = RenderPool::new(3).unwrap();
        pool.broadcast(|_| GUARD.with(|g| *g.borrow_mut() = Some(OnExit)));
        assert_eq!(EXITED.load(Ordering::SeqCst), 0);
        drop(pool);
        assert_eq!(EXITED.load(Ordering::SeqCst), 3, "every worker has exited");
    }

    #[test]
    fn the_static_observation_keys_are_the_observed_ones() {
        use crate::episode::Environment;
        for task in TaskId::ALL {
            let mut env = SimEnv::new(&compile(task).unwrap());
            let observed: Vec<String> = env.reset(0).low_dim.keys().cloned().collect();
            let mut listed = task.low_dim_keys();
            listed.sort();
            assert_eq!(observed, listed, "{}", task.name());
        }
    }

    use super::*;
    use crate::config::{DemoProfile, Task};

    /// The serde name of a config enum value (what an experiment file says).
    fn serde_name(value: &impl serde::Serialize) -> String {
        serde_json::to_value(value).unwrap().as_str().unwrap().to_string()
    }

    #[test]
    fn task_ids_parse_from_their_names_and_convert_from_the_config() {
        for task in TaskId::ALL {
            assert_eq!(task.name().parse::<TaskId>().unwrap(), task);
            assert_eq!(task.to_string(), task.name());
        }
        let err = "stack".parse::<TaskId>().unwrap_err().to_string();
        assert_eq!(err, "unknown task `stack` (known: lift, can, square, transport, tool_hang)");
        for task in Task::ROBOMIMIC {
            assert_eq!(TaskId::try_from(task.clone()).unwrap().name(), serde_name(&task));
        }
        let err = TaskId::try_from(Task::Robot("pick_cup".into())).unwrap_err().to_string();
        assert_eq!(
            err,
            "task `pick_cup` is not simulated in this version (simulated: lift, can, square, transport, tool_hang)"
        );
    }

    /// `pacl check` refuses the tasks that `config::supported::simulated` says are not simulated;
    /// it must say so for exactly the tasks this conversion refuses.
    #[test]
    fn the_configs_list_of_simulated_tasks_is_this_conversion() {
        // Every task an experiment file can name, from the schema.
        for name in &crate::config::fields::get("task").unwrap().allowed {
            let task: Task = serde_json::from_value(serde_json::Value::String(name.clone())).unwrap();
            assert_eq!(crate::config::supported::simulated(&task), TaskId::try_from(task.clone()).is_ok(), "{name}");
            if let Ok(id) = TaskId::try_from(task.clone()) {
                assert_eq!(crate::config::supported::operated(&task), id.has_operator(), "{name}");
            }
        }
        let robots = Task::Robot("pick_cup".into());
        assert!(!crate::config::supported::simulated(&robots) && TaskId::try_from(robots).is_err());
    }

    /// The simulated task's horizon is the experiment's default `max_steps`: robomimic's `ph`
    /// horizon (docs/sim.md, "Tasks").
    #[test]
    fn task_horizons_are_the_ph_ones_the_config_defaults_to() {
        for name in &crate::config::fields::get("task").unwrap().allowed {
            let task: Task = serde_json::from_value(serde_json::Value::String(name.clone())).unwrap();
            if let Ok(id) = TaskId::try_from(task.clone()) {
                assert_eq!(Some(make_env(id).unwrap().horizon() as u32), task.default_max_steps(), "{name}");
            }
        }
    }

    #[test]
    fn profiles_parse_from_their_names_and_convert_from_the_config() {
        for profile in Profile::ALL {
            assert_eq!(profile.name().parse::<Profile>().unwrap(), profile);
        }
        assert_eq!(
            "great".parse::<Profile>().unwrap_err().to_string(),
            "unknown profile `great` (better, okay, worse)"
        );
        for profile in [DemoProfile::Better, DemoProfile::Okay, DemoProfile::Worse] {
            assert_eq!(Profile::from(profile).name(), serde_name(&profile));
        }
    }
}
