//! The episode / observation / action contract where the task side (`sim`, the robot backend,
//! episode files) meets the method side (policy, critic, pipeline stages).
//!
//! Shapes, written once here so that every module agrees:
//! - an [`Observation`] is one control step: named low-dimensional vectors (`robot0_eef_pos`: 3,
//!   `robot0_eef_quat`: 4, `robot0_gripper_qpos`: 2, `object`: task-dependent) and optionally
//!   named camera images (`agentview`, `robot0_eye_in_hand`: `[H, W, 3]` u8, row-major);
//! - an action is `action_dim` floats in `[-1, 1]` (7 for one arm: 3 translation, 3 axis-angle,
//!   1 gripper; 14 for two arms);
//! - an [`Episode`] stores `T` observations and `T` actions: `actions[t]` was applied after
//!   observing `observations[t]`. Low-dim keys are stored as `[T, D]` row-major arrays.
//!
//! Nothing here knows MuJoCo, MCAP or burn.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// Version of the episode layout written into episode files; bump on incompatible change.
pub const EPISODE_SCHEMA_VERSION: u32 = 2;

/// Where an episode came from: the paper's `D_h` (human / scripted demonstrator) or a rollout of a
/// deployed policy (`D_s` or `D_f` depending on its outcome).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Source {
    Human,
    Rollout,
}

/// The outcome of an episode: task done within `T_max` or not, or not known (an operator's
/// stop, a robot without a success detector) until someone labels it (`pacl label`). An
/// `unknown` episode belongs to neither `D_s` nor `D_f`, and an evaluation reports it beside its
/// success rate, not in it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Outcome {
    Success,
    Failure,
    Unknown,
}

impl Outcome {
    pub fn name(self) -> &'static str {
        match self {
            Outcome::Success => "success",
            Outcome::Failure => "failure",
            Outcome::Unknown => "unknown",
        }
    }
}

/// Who decided an episode's outcome.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Labeller {
    /// A success detector: the robot's, or the simulator's success check.
    Detector,
    /// A person: at the robot, or later with `pacl label`.
    Operator,
    /// Nobody (the outcome is unknown).
    Nobody,
}

impl Labeller {
    pub fn name(self) -> &'static str {
        match self {
            Labeller::Detector => "detector",
            Labeller::Operator => "operator",
            Labeller::Nobody => "none",
        }
    }
}

/// What an episode run on a robot records beyond a simulated one (the `robot` metadata record
/// of its episode file).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RobotEpisode {
    /// The robot's identity from its capabilities (`sim:lift`, a serial number).
    pub identity: String,
    /// `sync` or `async`.
    pub mode: String,
    /// Why it ended on the robot (`success`, `horizon`, `stopped: ...`).
    pub reason: String,
    /// Attempts at this episode abandoned before it (the watchdog held the arm and the robot
    /// came back), each run again from the same seed.
    pub aborted_attempts: u32,
    /// Per decision: wall time from asking for a chunk to having it (the `N` candidates and the
    /// critic's choice), ms. Empty for a demonstration.
    pub inference_ms: Timing,
    /// Per control step, ms: in `sync` mode the wall time between successive observations as
    /// the client receives them; in `async` mode the time between successive executed steps on
    /// the robot's clock (their observations' timestamps), the period the robot kept.
    pub control_period_ms: Timing,
    /// Per control step: `|period − 1 / control_hz|`, ms.
    pub jitter_ms: Timing,
    pub chunks_sent: u64,
    /// Chunks sent more than one control period after their start time.
    pub chunks_late: u64,
    /// Chunks the robot did not execute (none in `sync` mode: the robot waits for each).
    pub chunks_dropped: u64,
    /// `async` mode: control steps the robot held for want of a queued action (none in `sync`
    /// mode). Absent from records written before it was added (read as 0).
    #[serde(default)]
    pub held_steps: u64,
}

/// A summary of durations, ms.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Timing {
    pub count: u64,
    pub mean: f64,
    pub p99: f64,
    pub max: f64,
}

impl Timing {
    /// The summary of `samples` (ms); the 99th percentile is the nearest rank.
    pub fn of(samples: &[f64]) -> Timing {
        if samples.is_empty() {
            return Timing::default();
        }
        let mut sorted = samples.to_vec();
        sorted.sort_by(f64::total_cmp);
        let rank = ((0.99 * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
        Timing {
            count: sorted.len() as u64,
            mean: sorted.iter().sum::<f64>() / sorted.len() as f64,
            p99: sorted[rank - 1],
            max: sorted[sorted.len() - 1],
        }
    }
}

/// A camera image, `[height, width, 3]` RGB bytes, row-major, top row first.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Image {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
}

/// One observation at one control step.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Observation {
    /// Low-dimensional keys, robomimic names (`robot0_eef_pos`, `object`, ...).
    pub low_dim: BTreeMap<String, Vec<f32>>,
    /// Camera images by camera name; empty unless rendering was asked for.
    pub images: BTreeMap<String, Image>,
}

impl Observation {
    /// Concatenates the given low-dim keys in the given order (the policy's state vector).
    /// Returns `None` if a key is missing.
    pub fn concat(&self, keys: &[impl AsRef<str>]) -> Option<Vec<f32>> {
        let mut out = Vec::new();
        for key in keys {
            out.extend_from_slice(self.low_dim.get(key.as_ref())?);
        }
        Some(out)
    }
}

/// What a step of an environment returns.
#[derive(Debug, Clone, PartialEq)]
pub struct StepResult {
    pub observation: Observation,
    /// The task's success check on the state after the step.
    pub success: bool,
    /// Success or the horizon reached: the episode is over.
    pub done: bool,
}

/// A closed-loop environment: a simulated task or the real robot. One instance per worker.
pub trait Environment: Send {
    /// Dimension of the action vector (7 per arm).
    fn action_dim(&self) -> usize;
    /// Maximum number of control steps (`T_max`).
    fn horizon(&self) -> usize;
    /// Control rate in Hz.
    fn control_hz(&self) -> f64;
    /// Resets to the initial state fully determined by `seed` and returns the first observation.
    fn reset(&mut self, seed: u64) -> Observation;
    /// Applies one action (`action_dim` values in `[-1, 1]`) for one control step.
    fn step(&mut self, action: &[f32]) -> StepResult;
    /// Resets to a recorded initial state instead of a seed's (robomimic's `states[0]` and
    /// `model_file`, restored as robomimic's `reset_to` does), the episode recorded under `seed`;
    /// its first observation. `None` for an environment that cannot restore one (the native
    /// simulator, whose scenes are pacl's own): the default.
    fn reset_to_state(&mut self, seed: u64, start: &RecordedStart) -> Option<Observation> {
        let _ = (seed, start);
        None
    }
    /// The images of the cameras the environment was built with, rendered now for its current
    /// state, by camera name: for an environment that does not render into every observation
    /// (an evaluation renders only the frames its policy reads). None by default.
    fn render(&mut self) -> BTreeMap<String, Image> {
        BTreeMap::new()
    }
    /// Why the last `reset` or `step` did not give a real observation, if it did not (a robot
    /// that stopped answering); taken once, so the caller must look after every call. A
    /// simulated environment never faults.
    fn take_fault(&mut self) -> Option<Fault> {
        None
    }
    /// What the environment knows of the episode that just ended beyond its steps: asked once,
    /// after its last step. A simulator has nothing to add (its success check is the outcome).
    fn episode_end(&mut self) -> Option<EnvironmentEnd> {
        None
    }
    /// The environment as one that runs its own control loop, if it does (a robot in `async`
    /// mode): then episodes run through that, not `reset` and `step`.
    fn realtime(&mut self) -> Option<&mut dyn RealtimeEnvironment> {
        None
    }
}

/// A recorded initial state: a flattened MuJoCo state and the MJCF model it belongs to (empty
/// where the scene does not vary), as robomimic's datasets hold them (`states[0]`, `model_file`).
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedStart {
    pub state: Vec<f64>,
    pub model: String,
}

/// An environment that executes queued actions at its control rate on its own clock, whether or
/// not the policy keeps up (a robot in `async` mode; docs/robot.md). Episodes end as with
/// [`Environment`]: [`Environment::episode_end`] after the last executed step.
pub trait RealtimeEnvironment {
    /// Starts an episode from `seed`; its first observation (control step 0).
    fn start(&mut self, seed: u64) -> Result<Observation, Fault>;
    /// Queues a chunk (`index` counts the episode's chunks from 0), its first action meant for
    /// control step `first_step`.
    fn queue_chunk(&mut self, index: u64, first_step: u64, actions: &[Vec<f32>]) -> Result<(), Fault>;
    /// The next step the environment executed, waiting for it (up to a watchdog) if `wait`;
    /// without `wait`, `None` when none has come yet.
    fn executed(&mut self, wait: bool) -> Result<Option<Executed>, Fault>;
    /// The next chunk is asked for when at most this fraction of a chunk is still queued.
    fn queue_threshold(&self) -> f64;
}

/// One control step a [`RealtimeEnvironment`] executed.
#[derive(Debug, Clone, PartialEq)]
pub struct Executed {
    /// Steps executed in the episode so far, this one included.
    pub steps: u64,
    /// The action executed (the queue's, blended, or the hold).
    pub action: Vec<f32>,
    /// The observation after it.
    pub observation: Observation,
    pub success: bool,
    /// The episode is over.
    pub done: bool,
}

/// A robot's account of an episode that ended ([`Environment::episode_end`]).
#[derive(Debug, Clone, PartialEq)]
pub struct EnvironmentEnd {
    /// The robot's verdict, which overrides the steps' success flags (`unknown` after an
    /// operator's stop).
    pub outcome: Outcome,
    pub labelled_by: Labeller,
    pub identity: String,
    pub reason: String,
    /// `sync` or `async`.
    pub mode: &'static str,
    /// Wall time between successive observations, ms.
    pub control_periods_ms: Vec<f64>,
    pub control_hz: f64,
    pub chunks_sent: u64,
    pub chunks_late: u64,
    pub chunks_dropped: u64,
    /// Steps the robot held with no action queued (`async` mode).
    pub held_steps: u64,
}

/// What went wrong with an environment's last `reset` or `step`.
#[derive(Debug)]
pub enum Fault {
    /// The episode was abandoned (the robot was held by its watchdog or stopped, and came back):
    /// the environment can run another, and the abandoned episode is run again.
    Aborted(String),
    /// The environment cannot run episodes any more.
    Failed(Box<dyn std::error::Error + Send + Sync>),
}

/// Descriptive metadata of one episode (the `episode` metadata record of an episode file).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMeta {
    /// Task name (`lift`, `can`, `square`, ...).
    pub task: String,
    pub source: Source,
    /// The seed that determined the initial state (and the demonstrator's noise).
    pub seed: u64,
    /// Index of the episode within its collection.
    pub episode_id: u64,
    pub control_hz: f64,
    pub schema_version: u32,
    /// The demonstrator profile (`better | okay | worse`) for human episodes, or the policy
    /// checkpoint id for rollouts.
    pub producer: String,
}

/// A whole episode in memory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Episode {
    pub meta: EpisodeMeta,
    pub outcome: Outcome,
    /// Dimension of each low-dim key, in key order.
    pub obs_dims: BTreeMap<String, usize>,
    /// `[T, D_key]` row-major per low-dim key.
    pub low_dim: BTreeMap<String, Vec<f32>>,
    /// Per camera: `T` images (empty map when not rendered).
    pub images: BTreeMap<String, Vec<Image>>,
    pub action_dim: usize,
    /// `[T, action_dim]` row-major.
    pub actions: Vec<f32>,
    /// Who decided [`outcome`](Self::outcome); `None` in episodes of the simulator's own
    /// stages (its success check) and in files written before it was recorded.
    pub labelled_by: Option<Labeller>,
    /// The robot's record of an episode run on one; `None` in simulation.
    pub robot: Option<RobotEpisode>,
}

impl Episode {
    /// Starts an empty episode whose low-dim keys and dimensions are taken from `first`.
    pub fn new(meta: EpisodeMeta, action_dim: usize, first: &Observation) -> Self {
        let obs_dims = first.low_dim.iter().map(|(k, v)| (k.clone(), v.len())).collect();
        Self {
            meta,
            outcome: Outcome::Failure,
            obs_dims,
            low_dim: BTreeMap::new(),
            images: BTreeMap::new(),
            action_dim,
            actions: Vec::new(),
            labelled_by: None,
            robot: None,
        }
    }

    /// Number of control steps `T`.
    pub fn len(&self) -> usize {
        self.actions.len() / self.action_dim.max(1)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Appends the observation seen at step `t` and the action taken after it.
    ///
    /// Panics if the observation's keys or dimensions differ from the episode's, or the action
    /// has the wrong length: both are programming errors.
    pub fn push(&mut self, observation: &Observation, action: &[f32]) {
        assert_eq!(action.len(), self.action_dim, "action dimension");
        for (key, dim) in &self.obs_dims {
            let value = &observation.low_dim[key];
            assert_eq!(value.len(), *dim, "dimension of observation key {key}");
            self.low_dim.entry(key.clone()).or_default().extend_from_slice(value);
        }
        for (camera, image) in &observation.images {
            self.images.entry(camera.clone()).or_default().push(image.clone());
        }
        self.actions.extend_from_slice(action);
    }

    /// The low-dim vector of `key` at step `t`.
    pub fn obs(&self, key: &str, t: usize) -> Option<&[f32]> {
        let dim = *self.obs_dims.get(key)?;
        self.low_dim.get(key).map(|v| &v[t * dim..(t + 1) * dim])
    }

    /// The action at step `t`.
    pub fn action(&self, t: usize) -> &[f32] {
        &self.actions[t * self.action_dim..(t + 1) * self.action_dim]
    }

    /// The paper's sparse terminal reward: 1 at the last step of a successful episode (human
    /// demonstrations count as successful), 0 everywhere else.
    pub fn terminal_reward(&self) -> f32 {
        match (self.meta.source, self.outcome) {
            (Source::Human, _) | (_, Outcome::Success) => 1.0,
            _ => 0.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn obs(x: f32) -> Observation {
        let mut o = Observation::default();
        o.low_dim.insert("a".into(), vec![x, x + 1.0]);
        o.low_dim.insert("b".into(), vec![-x]);
        o
    }

    fn meta(source: Source) -> EpisodeMeta {
        EpisodeMeta {
            task: "lift".into(),
            source,
            seed: 3,
            episode_id: 0,
            control_hz: 20.0,
            schema_version: EPISODE_SCHEMA_VERSION,
            producer: "okay".into(),
        }
    }

    #[test]
    fn push_and_index_round_trip() {
        let mut ep = Episode::new(meta(Source::Human), 2, &obs(0.0));
        for t in 0..3 {
            ep.push(&obs(t as f32), &[t as f32, -(t as f32)]);
        }
        assert_eq!(ep.len(), 3);
        assert_eq!(ep.obs("a", 2), Some(&[2.0, 3.0][..]));
        assert_eq!(ep.obs("b", 1), Some(&[-1.0][..]));
        assert_eq!(ep.action(1), &[1.0, -1.0]);
        assert_eq!(obs(1.0).concat(&["b", "a"]), Some(vec![-1.0, 1.0, 2.0]));
        assert_eq!(obs(1.0).concat(&["missing"]), None);
    }

    #[test]
    fn timing_summaries_take_the_nearest_rank() {
        let samples: Vec<f64> = (1..=200).map(f64::from).collect();
        let t = Timing::of(&samples);
        assert_eq!((t.count, t.mean, t.p99, t.max), (200, 100.5, 198.0, 200.0));
        assert_eq!(Timing::of(&[]), Timing::default());
        assert_eq!(Timing::of(&[3.0]).p99, 3.0);
    }

    #[test]
    fn terminal_reward_follows_source_and_outcome() {
        let mut ep = Episode::new(meta(Source::Rollout), 1, &obs(0.0));
        assert_eq!(ep.terminal_reward(), 0.0);
        ep.outcome = Outcome::Success;
        assert_eq!(ep.terminal_reward(), 1.0);
        let human = Episode::new(meta(Source::Human), 1, &obs(0.0));
        assert_eq!(human.terminal_reward(), 1.0);
    }
}
