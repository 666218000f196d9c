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

/// The binary outcome of an episode: task done within `T_max` or not.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Outcome {
    Success,
    Failure,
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
    /// Why the last `reset` or `step` did not give a real observation, if it did not (a robot
    /// that stopped answering); taken once, so the caller must look after every call. A
    /// simulated environment never faults.
    fn take_fault(&mut self) -> Option<Fault> {
        None
    }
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
    fn terminal_reward_follows_source_and_outcome() {
        let mut ep = Episode::new(meta(Source::Rollout), 1, &obs(0.0));
        assert_eq!(ep.terminal_reward(), 0.0);
        ep.outcome = Outcome::Success;
        assert_eq!(ep.terminal_reward(), 1.0);
        let human = Episode::new(meta(Source::Human), 1, &obs(0.0));
        assert_eq!(human.terminal_reward(), 1.0);
    }
}
