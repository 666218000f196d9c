//! What an experiment file says, checked only for form: [`ExperimentFile`] is the TOML document
//! (with its `seeds` list, `[sweep]` and `[profiles.*]`), before layering, sweep expansion and
//! the semantic checks that turn it into one [`crate::config::Experiment`] per run.
//!
//! The JSON Schema (`pacl schema`, `schemas/experiment.schema.json`) is generated from these types.

use std::collections::BTreeMap;
use std::num::NonZeroU32;

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::sections::{Actor, Backend, Critic, Data, Eval, Inference, Policy, Pretrain, Robosuite, Robot, Slurm, Task};

/// A pacl experiment: one task, its data, models and evaluation, and optionally a sweep that
/// expands it into several runs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
#[schemars(title = "pacl experiment")]
pub struct ExperimentFile {
    /// Name of the experiment; its runs are stored under `runs/<name>/`.
    pub name: String,
    /// Free text shown by `pacl expand --format table` and `pacl report`.
    #[serde(default)]
    pub description: Option<String>,
    /// The manipulation task.
    pub task: Task,
    /// Where episodes are collected and evaluated.
    #[serde(default)]
    pub backend: Backend,
    /// Training seeds; every configuration of the sweep runs once per seed.
    #[serde(default = "default_seeds")]
    pub seeds: Vec<u64>,
    /// Episode horizon `T_max` in control steps; default: the task's (400 or 700).
    #[serde(default)]
    pub max_steps: Option<NonZeroU32>,
    /// Data collection and post-training composition.
    #[serde(default)]
    pub data: Data,
    /// The Diffusion Policy.
    #[serde(default)]
    pub policy: Policy,
    /// Pretraining of `π_θ0` on `D_h`.
    #[serde(default)]
    pub pretrain: Pretrain,
    /// The critic.
    #[serde(default)]
    pub critic: Critic,
    /// Post-training of the actor.
    #[serde(default)]
    pub actor: Actor,
    /// SSDF's segment features and filter (`actor.method = "ssdf"`).
    #[serde(default)]
    pub ssdf: crate::methods::ssdf::Settings,
    /// IDQL's own critic settings (`actor.method = "idql"`).
    #[serde(default)]
    pub idql: crate::methods::idql::Settings,
    /// Diffusion-QL's own settings (`actor.method = "dql"`).
    #[serde(default)]
    pub dql: crate::methods::dql::Settings,
    /// RISE's critic, augmentation and Lipschitz penalty (`actor.method = "rise"`).
    #[serde(default)]
    pub rise: crate::methods::rise::Settings,
    /// Inference-time candidate selection.
    #[serde(default)]
    pub inference: Inference,
    /// Evaluation.
    #[serde(default)]
    pub eval: Eval,
    /// The real robot; required when `backend = "robot"`.
    #[serde(default)]
    pub robot: Option<Robot>,
    /// How `backend = "robosuite"` starts its bridge processes; not part of run ids or stage
    /// keys.
    #[serde(default)]
    pub robosuite: Robosuite,
    /// Resources of each stage's job under `pacl run --engine slurm`; not part of run ids or
    /// stage keys.
    #[serde(default)]
    pub slurm: Slurm,
    /// Axes that expand this experiment into several runs.
    #[serde(default)]
    pub sweep: Sweep,
    /// Named override sets chosen with `--profile NAME`, e.g. `[profiles.smoke]` for a quick run.
    #[serde(default)]
    pub profiles: BTreeMap<String, Profile>,
}

pub(crate) fn default_seeds() -> Vec<u64> {
    vec![0]
}

/// `[sweep]`: axes are dotted field paths (`"critic.variant"`) mapped to lists of values.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct Sweep {
    /// Cartesian product: every combination of the listed values is a run.
    pub grid: BTreeMap<String, Vec<serde_json::Value>>,
    /// Lockstep: all lists have the same length and the i-th values go together; combined with
    /// `grid` as a product.
    pub zip: BTreeMap<String, Vec<serde_json::Value>>,
}

impl Sweep {
    pub fn is_empty(&self) -> bool {
        self.grid.is_empty() && self.zip.is_empty()
    }
}

/// A named override set: any field of the experiment except `name` and `profiles`; only the keys
/// written in the profile change, merged over the file.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Profile {
    /// Replaces the experiment's description.
    pub description: Option<String>,
    /// Replaces the task.
    pub task: Option<Task>,
    /// Replaces the backend.
    pub backend: Option<Backend>,
    /// Replaces the seeds.
    pub seeds: Option<Vec<u64>>,
    /// Replaces the episode horizon.
    pub max_steps: Option<NonZeroU32>,
    /// Overrides of `[data]`.
    pub data: Option<Data>,
    /// Overrides of `[policy]`.
    pub policy: Option<Policy>,
    /// Overrides of `[pretrain]`.
    pub pretrain: Option<Pretrain>,
    /// Overrides of `[critic]`.
    pub critic: Option<Critic>,
    /// Overrides of `[actor]`.
    pub actor: Option<Actor>,
    /// Overrides of `[ssdf]`.
    pub ssdf: Option<crate::methods::ssdf::Settings>,
    /// Overrides of `[idql]`.
    pub idql: Option<crate::methods::idql::Settings>,
    /// Overrides of `[dql]`.
    pub dql: Option<crate::methods::dql::Settings>,
    /// Overrides of `[rise]`.
    pub rise: Option<crate::methods::rise::Settings>,
    /// Overrides of `[inference]`.
    pub inference: Option<Inference>,
    /// Overrides of `[eval]`.
    pub eval: Option<Eval>,
    /// Overrides of `[robot]`.
    pub robot: Option<Robot>,
    /// Overrides of `[robosuite]`.
    pub robosuite: Option<Robosuite>,
    /// Overrides of `[slurm]`.
    pub slurm: Option<Slurm>,
    /// Overrides of `[sweep]` (an axis given here replaces the file's axis of the same name).
    pub sweep: Option<Sweep>,
}
