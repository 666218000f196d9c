//! The sections of an experiment file (`[data]`, `[policy]`, `[critic]`, ...) and their enums.
//!
//! These types are the schema: their doc comments become the JSON Schema descriptions, their
//! `Default` impls are the paper's values (SPEC.md), and serde checks the *form* of every value
//! (types, enum names, positive counts) with `deny_unknown_fields`. Cross-field rules live in
//! `config::validate`. Field names are fixed by issue 2; other code and users rely on them.

use std::num::NonZeroU32;

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

fn nz(n: u32) -> NonZeroU32 {
    NonZeroU32::new(n).expect("default counts are positive")
}

/// The task: a simulated manipulation task (robomimic names) or, with `backend = "robot"`, any
/// task a robot is set up for (the paper's `pick_cup`, `stack_cup`, `move_spoon`).
///
/// In experiment files a name: the five robomimic tasks by their names, any other name of
/// lower-case letters, digits and `_` (starting with a letter) a robot's task. Serialised as the
/// name, so the robomimic tasks hash as they always did.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum Task {
    /// Lift a cube (single arm, shortest horizon).
    Lift,
    /// Pick a can and place it into its bin.
    Can,
    /// Pick a square nut and insert it onto its peg.
    Square,
    /// Two arms hand over and transport an object (14-D actions).
    Transport,
    /// Assemble a hanging frame and hang a tool on it.
    ToolHang,
    /// A task only a robot knows (`backend = "robot"`): its name, as the robot's capabilities
    /// report it.
    Robot(String),
}

impl Task {
    /// The robomimic tasks, in the schema's order.
    pub const ROBOMIMIC: [Task; 5] = [Task::Lift, Task::Can, Task::Square, Task::Transport, Task::ToolHang];

    /// The name used in experiment files, episode metadata and on the command line.
    pub fn name(&self) -> &str {
        match self {
            Task::Lift => "lift",
            Task::Can => "can",
            Task::Square => "square",
            Task::Transport => "transport",
            Task::ToolHang => "tool_hang",
            Task::Robot(name) => name,
        }
    }

    /// The episode horizon `T_max` in control steps: robomimic's evaluation horizon for its
    /// proficient-human (`ph`) datasets, 400 for Lift, Can and Square and 700 for Transport and
    /// ToolHang (its multi-human `mh` datasets use 500 and 1100; set `max_steps` for those).
    /// A robot's own task has none: its experiment sets `max_steps`.
    pub fn default_max_steps(&self) -> Option<u32> {
        match self {
            Task::Lift | Task::Can | Task::Square => Some(400),
            Task::Transport | Task::ToolHang => Some(700),
            Task::Robot(_) => None,
        }
    }

    /// The side of the task's camera images in robomimic's image datasets, the default
    /// `policy.image_size`: 84, ToolHang's 240 (its `sideview` and eye-in-hand cameras).
    pub fn default_image_size(&self) -> u32 {
        match self {
            Task::ToolHang => 240,
            Task::Lift | Task::Can | Task::Square | Task::Transport | Task::Robot(_) => DEFAULT_IMAGE_SIZE,
        }
    }
}

impl std::fmt::Display for Task {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Task {
    type Err = String;

    /// A robomimic task by its name, else a robot's task when the name is one.
    fn from_str(name: &str) -> Result<Task, String> {
        if let Some(task) = Task::ROBOMIMIC.into_iter().find(|t| t.name() == name) {
            return Ok(task);
        }
        let mut chars = name.chars();
        let word = chars.next().is_some_and(|c| c.is_ascii_lowercase())
            && chars.all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_');
        if word {
            Ok(Task::Robot(name.to_string()))
        } else {
            Err(format!(
                "`{name}` is not a task name: one of {}, or a robot's task of lower-case letters, digits and `_` (`pick_cup`)",
                Task::ROBOMIMIC.map(|t| t.name().to_string()).join(", ")
            ))
        }
    }
}

impl Serialize for Task {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.serialize_str(self.name())
    }
}

impl<'de> Deserialize<'de> for Task {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Task, D::Error> {
        let name = String::deserialize(deserializer)?;
        name.parse().map_err(serde::de::Error::custom)
    }
}

impl JsonSchema for Task {
    fn schema_name() -> std::borrow::Cow<'static, str> {
        "Task".into()
    }
    fn json_schema(_: &mut schemars::SchemaGenerator) -> schemars::Schema {
        schemars::json_schema!({
            "description": "A simulated manipulation task (robomimic names) or, with `backend = \"robot\"`, any task a robot is set up for (`pick_cup`).",
            "anyOf": [
                { "const": "lift", "type": "string", "description": "Lift a cube (single arm, shortest horizon)." },
                { "const": "can", "type": "string", "description": "Pick a can and place it into its bin." },
                { "const": "square", "type": "string", "description": "Pick a square nut and insert it onto its peg." },
                { "const": "transport", "type": "string", "description": "Two arms hand over and transport an object (14-D actions)." },
                { "const": "tool_hang", "type": "string", "description": "Assemble a hanging frame and hang a tool on it." },
                {
                    "type": "string",
                    "pattern": "^[a-z][a-z0-9_]*$",
                    "description": "A robot's own task (`backend = \"robot\"`; set `max_steps`): `pick_cup`, `stack_cup`, `move_spoon`."
                }
            ]
        })
    }
}

/// Where episodes are collected and evaluated.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Backend {
    /// The built-in MuJoCo simulation of the task.
    #[default]
    Sim,
    /// A real robot, configured in `[robot]`.
    Robot,
    /// robomimic's tasks in robosuite 1.5.2 itself: pacl starts `bridges/robosuite` servers,
    /// one process per parallel environment (`[robosuite]`), and drives them through the robot
    /// protocol in `sync` mode; success is robosuite's own check (docs/robot.md).
    Robosuite,
}

/// Skill of the scripted demonstrator that stands in for the human operators of `D_h`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum DemoProfile {
    /// Smooth and fast, like robomimic's "better" operators.
    Better,
    /// Average operators: some hesitation and noise.
    #[default]
    Okay,
    /// Slow, noisy, occasionally regrasping: the hardest data to imitate.
    Worse,
}

/// A count of episodes to use, or every episode available.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Count {
    /// Every episode of that kind.
    All,
    /// At most this many episodes.
    Exactly(u32),
}

impl Count {
    /// The number used when `available` episodes exist.
    pub fn resolve(self, available: u32) -> u32 {
        match self {
            Count::All => available,
            Count::Exactly(n) => n.min(available),
        }
    }
}

impl Serialize for Count {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        match self {
            Count::All => serializer.serialize_str("all"),
            Count::Exactly(n) => serializer.serialize_u32(*n),
        }
    }
}

impl<'de> Deserialize<'de> for Count {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct Visitor;
        impl serde::de::Visitor<'_> for Visitor {
            type Value = Count;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a non-negative episode count or \"all\"")
            }
            fn visit_u64<E: serde::de::Error>(self, v: u64) -> Result<Count, E> {
                u32::try_from(v)
                    .map(Count::Exactly)
                    .map_err(|_| E::invalid_value(serde::de::Unexpected::Unsigned(v), &self))
            }
            fn visit_i64<E: serde::de::Error>(self, v: i64) -> Result<Count, E> {
                if v < 0 {
                    return Err(E::invalid_value(serde::de::Unexpected::Signed(v), &self));
                }
                self.visit_u64(v as u64)
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<Count, E> {
                if v == "all" { Ok(Count::All) } else { Err(E::invalid_value(serde::de::Unexpected::Str(v), &self)) }
            }
        }
        deserializer.deserialize_any(Visitor)
    }
}

impl JsonSchema for Count {
    fn schema_name() -> std::borrow::Cow<'static, str> {
        "Count".into()
    }
    fn json_schema(_: &mut schemars::SchemaGenerator) -> schemars::Schema {
        schemars::json_schema!({
            "description": "A number of episodes, or \"all\" of them.",
            "oneOf": [
                { "type": "integer", "minimum": 0, "maximum": u32::MAX },
                { "const": "all" }
            ]
        })
    }
}

/// `[data]`: how many episodes are collected and which of them post-training uses.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct Data {
    /// Number of demonstrations in `D_h` (paper: 200).
    pub human: NonZeroU32,
    /// Number of autonomous deployment rollouts of the pretrained policy, `D_s ∪ D_f` (paper: 500).
    pub rollouts: NonZeroU32,
    /// How many demonstrations of `D_h` post-training uses: a count or "all".
    pub use_human: Count,
    /// How many successful rollouts (`D_s`) post-training uses: a count or "all".
    pub use_success: Count,
    /// How many failed rollouts (`D_f`) post-training uses: a count or "all".
    pub use_failure: Count,
    /// Recorded demonstrations to use instead of the scripted demonstrator: a directory of
    /// episode files, a robomimic HDF5 file (`file.hdf5`, or `file.hdf5#better` for the demos
    /// its `mask/better` lists; needs the `hdf5` build feature) or a LeRobot v3 dataset directory
    /// (docs/formats.md).
    pub source: Option<String>,
    /// Skill of the scripted demonstrator (ignored when `source` is set).
    pub profile: DemoProfile,
    /// Seed of the scripted demonstrator, fixed across run seeds so that runs share `D_h`.
    pub seed: u64,
}

impl Default for Data {
    fn default() -> Self {
        Data {
            human: nz(200),
            rollouts: nz(500),
            use_human: Count::All,
            use_success: Count::All,
            use_failure: Count::All,
            source: None,
            profile: DemoProfile::Okay,
            seed: 0,
        }
    }
}

/// `[policy]`: the Diffusion Policy (Chi et al.), its horizons, U-Net and observations.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct Policy {
    /// Observation horizon `H_o`: frames the policy conditions on (paper: 2).
    pub obs_horizon: NonZeroU32,
    /// Executed action chunk `H_a`: actions run before observing again (paper: 8).
    pub action_horizon: NonZeroU32,
    /// Actions the DP predicts per sample (Chi et al.: 16); the executed chunk starts at the
    /// current frame, so `obs_horizon - 1 + action_horizon <= prediction_horizon`.
    pub prediction_horizon: NonZeroU32,
    /// Denoising steps of the DDPM noise schedule used in training (paper: 100).
    pub diffusion_steps: NonZeroU32,
    /// Channel widths of the 1-D conditional U-Net's down path (Chi et al.: [512, 1024, 2048]).
    pub down_dims: Vec<NonZeroU32>,
    /// Temporal convolution kernel size of the U-Net (Chi et al.: 5).
    pub kernel_size: NonZeroU32,
    /// Groups of the U-Net's GroupNorm; must divide every entry of `down_dims` (Chi et al.: 8).
    pub n_groups: NonZeroU32,
    /// Width of the sinusoidal diffusion-step embedding (Chi et al.: 128).
    pub diffusion_step_embed_dim: NonZeroU32,
    /// Low-dimensional observation keys, concatenated in this order (robomimic names). Unset:
    /// proprioception of every arm of the task and the object state (`robot0_eef_pos`,
    /// `robot0_eef_quat`, `robot0_gripper_qpos`, `object`; Transport adds its `robot1_` keys), or
    /// proprioception only when `cameras` are set (the images stand for the object, as in
    /// robomimic's image datasets); list `object` to keep it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub obs_keys: Option<Vec<String>>,
    /// Cameras rendered and fed to the image encoder; empty means a low-dim policy and no rendering.
    pub cameras: Vec<String>,
    /// Side length in pixels of the square camera images; unset: the task's robomimic size, 84
    /// (ToolHang's 240).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub image_size: Option<NonZeroU32>,
    /// Side length of the square random crop in training (a centre crop at run time); unset:
    /// Diffusion Policy's ratio, 76 of 84, of `image_size`, rounded.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub crop_size: Option<NonZeroU32>,
    /// Channels of the first ResNet stage of each camera's encoder (the later stages double it);
    /// unset: 64, ResNet-18's. 8 or a multiple of 16 (GroupNorm's groups of 16 channels).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub image_encoder_width: Option<NonZeroU32>,
}

/// robomimic's camera image size for every task but ToolHang (and pacl's for a robot's own).
pub const DEFAULT_IMAGE_SIZE: u32 = 84;

/// Proprioception of the one-arm tasks: what an image policy observes besides its cameras.
pub const PROPRIOCEPTION: [&str; 3] = ["robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"];

impl Policy {
    /// The observation keys the policy reads: `obs_keys` as written, else the default for its
    /// cameras (see the field).
    pub fn obs_keys(&self) -> &[String] {
        static LOW_DIM: std::sync::LazyLock<Vec<String>> =
            std::sync::LazyLock::new(|| PROPRIOCEPTION.iter().chain(&["object"]).map(|k| k.to_string()).collect());
        static WITH_CAMERAS: std::sync::LazyLock<Vec<String>> =
            std::sync::LazyLock::new(|| PROPRIOCEPTION.iter().map(|k| k.to_string()).collect());
        match &self.obs_keys {
            Some(keys) => keys,
            None if self.cameras.is_empty() => &LOW_DIM,
            None => &WITH_CAMERAS,
        }
    }

    /// The policy with its default observation keys written out: what a run's resolved
    /// configuration holds, so that the keys it reads enter its id and its stage keys.
    /// `task_keys`: the low-dim keys of the run's simulated task (every arm's proprioception,
    /// then `object`), whose arms the default observes; `None` (a robot's own task) keeps the
    /// one-arm default of [`obs_keys`](Self::obs_keys).
    /// `task`: the run's task, whose image size is the default.
    pub fn resolved(&self, task_keys: Option<&[String]>, task: &Task) -> Policy {
        let keys = match (&self.obs_keys, task_keys) {
            (None, Some(task_keys)) => {
                task_keys.iter().filter(|k| self.cameras.is_empty() || k.as_str() != "object").cloned().collect()
            }
            _ => self.obs_keys().to_vec(),
        };
        let image_size = Some(self.image_size.unwrap_or(nz(task.default_image_size())));
        Policy { obs_keys: Some(keys), image_size, ..self.clone() }
    }

    /// The camera images' side length: `image_size`, else 84 (a resolved run's policy always
    /// holds its task's, [`resolved`](Self::resolved)).
    pub fn image_size(&self) -> u32 {
        self.image_size.map_or(DEFAULT_IMAGE_SIZE, NonZeroU32::get)
    }

    /// The training crop's side length: `crop_size`, else 76/84 of `image_size` (76 at 84).
    pub fn crop(&self) -> u32 {
        self.crop_size.map_or_else(|| (self.image_size() as f64 * 76.0 / 84.0).round() as u32, NonZeroU32::get)
    }

    /// The first ResNet stage's width of the image encoders (64 unless set).
    pub fn encoder_width(&self) -> u32 {
        self.image_encoder_width.map_or(64, NonZeroU32::get)
    }
}

impl Default for Policy {
    fn default() -> Self {
        Policy {
            obs_horizon: nz(2),
            action_horizon: nz(8),
            prediction_horizon: nz(16),
            diffusion_steps: nz(100),
            down_dims: vec![nz(512), nz(1024), nz(2048)],
            kernel_size: nz(5),
            n_groups: nz(8),
            diffusion_step_embed_dim: nz(128),
            obs_keys: None,
            cameras: Vec::new(),
            image_size: None,
            crop_size: None,
            image_encoder_width: None,
        }
    }
}

/// `[pretrain]`: imitation learning of `π_θ0` on `D_h`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct Pretrain {
    /// Training epochs over `D_h` (paper: 200; 50 on Can).
    pub epochs: NonZeroU32,
    /// Chunks per gradient step (paper: 100 per GPU).
    pub batch_size: NonZeroU32,
    /// AdamW learning rate, cosine-decayed (Chi et al.: 1e-4).
    pub learning_rate: f64,
    /// AdamW weight decay (Chi et al.: 1e-6).
    pub weight_decay: f64,
}

impl Default for Pretrain {
    fn default() -> Self {
        Pretrain { epochs: nz(200), batch_size: nz(100), learning_rate: 1e-4, weight_decay: 1e-6 }
    }
}

/// Which critic is trained (Table "critic design").
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum CriticVariant {
    /// Q over the single action `a_t`, one-step TD, no dynamics loss.
    OneStep,
    /// Q over `a_t`, one-step TD, next-frame latent prediction (`h = 1`).
    PredictiveOneStep,
    /// Q over the chunk `A_t`, chunk TD (`K_t` steps), no dynamics loss.
    Chunk,
    /// Q over the chunk, chunk TD, latent prediction after a random prefix `h ∈ {1..K_t}`.
    #[default]
    Pacl,
}

/// `[critic]`: the predictive action-chunk critic (paper §III-B).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct Critic {
    /// Critic design: one-step, predictive-one-step, chunk or pacl.
    pub variant: CriticVariant,
    /// IQL expectile `τ` of the value loss `L_V`, in (0, 1) (paper: 0.9).
    pub expectile: f64,
    /// Weight `λ_V` of the value loss (paper: 1.0).
    pub lambda_v: f64,
    /// Weight `λ_dyn` of the latent dynamics loss (paper: 0.5).
    pub lambda_dyn: f64,
    /// Discount `γ` per control step, in (0, 1] (paper: 0.99).
    pub gamma: f64,
    /// Polyak rate of the target encoder and Q heads, in (0, 1] (SPEC: 0.005).
    pub target_ema: f64,
    /// Training epochs over `D` (the paper does not say; 50 like post-training).
    pub epochs: NonZeroU32,
    /// Chunks per gradient step.
    pub batch_size: NonZeroU32,
    /// Adam learning rate.
    pub learning_rate: f64,
    /// Whether a failure that hits `T_max` is terminal (`d = 1`), as SPEC.md defaults.
    pub timeout_is_terminal: bool,
    /// Where the rewards are: `terminal` (SPEC.md: 1 at the last step of `D_h` and `D_s`
    /// episodes) or `demonstrations` (RISE: 1 on every step of `D_h`, 0 elsewhere). Left out of
    /// the configuration's JSON while it is `terminal`, so no existing run id or stage key moves.
    #[serde(skip_serializing_if = "RewardScheme::is_terminal")]
    pub rewards: RewardScheme,
}

/// Which steps of `D` the critic's TD targets reward (`critic.rewards`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum RewardScheme {
    /// The sparse terminal reward: 1 at the last step of demonstrations and successful rollouts,
    /// 0 elsewhere (SPEC.md "Rewards").
    #[default]
    Terminal,
    /// RISE's rewards: 1 on every step of a demonstration, 0 on every step of a rollout.
    Demonstrations,
}

impl RewardScheme {
    pub fn is_terminal(&self) -> bool {
        *self == RewardScheme::Terminal
    }
}

impl Default for Critic {
    fn default() -> Self {
        Critic {
            variant: CriticVariant::Pacl,
            expectile: 0.9,
            lambda_v: 1.0,
            lambda_dyn: 0.5,
            gamma: 0.99,
            target_ema: 0.005,
            epochs: nz(50),
            batch_size: nz(100),
            learning_rate: 1e-4,
            timeout_is_terminal: true,
            rewards: RewardScheme::Terminal,
        }
    }
}

/// The post-training method (Table "main results").
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// The pretrained policy `π_θ0` itself, not post-trained.
    Dp,
    /// More imitation epochs on `D_h` only.
    DpPosttrain,
    /// Fine-tune on all of `D` without quality distinction (SUB).
    Sub,
    /// Fine-tune on `D_h ∪ D_s`.
    SelfImitation,
    /// Self-supervised segment scoring of failed rollouts, weighted imitation (SSDF).
    Ssdf,
    /// Diffusion-QL: denoising loss plus Q-maximisation through the sampled chunk.
    Dql,
    /// IDQL: sample from the fine-tuned DP and pick by a one-step IQL critic (needs N > 1).
    Idql,
    /// RISE: offline RL with a Lipschitz-regularised critic and action augmentation.
    Rise,
    /// PACL: the Q-conditioned actor (paper §III-C).
    #[default]
    Pacl,
}

impl Method {
    /// The conditioning a method implies when `actor.conditioning` is not given.
    pub fn default_conditioning(self) -> Conditioning {
        match self {
            Method::Pacl => Conditioning::Q,
            _ => Conditioning::None,
        }
    }
}

/// How chunks are labelled good / bad / null for the conditioned actor (paper §III-C).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum Conditioning {
    /// No condition adapter: a plain fine-tune.
    None,
    /// Good = `D_h`, bad = every deployment chunk.
    Source,
    /// Good = `D_h ∪ D_s`, bad = `D_f`.
    Outcome,
    /// By the advantage `q − V` against the percentile thresholds.
    QMinusV,
    /// By the chunk Q value `q` against the percentile thresholds; `D_h` is always good.
    Q,
}

impl Conditioning {
    /// Whether labels need the critic's values.
    pub fn uses_critic(self) -> bool {
        matches!(self, Conditioning::QMinusV | Conditioning::Q)
    }
}

/// `[actor]`: post-training of the policy, warm-started from `π_θ0`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct Actor {
    /// Post-training method (`dp` means no post-training).
    pub method: Method,
    /// Quality conditioning; defaults to `q` for `pacl` and `none` for every other method.
    pub conditioning: Option<Conditioning>,
    /// Lower and upper percentiles `δ_l, δ_u` of deployment-chunk values, `0 < l ≤ u < 100`
    /// (paper: [40, 60]).
    pub percentiles: [f64; 2],
    /// Post-training epochs (paper: 50).
    pub epochs: NonZeroU32,
    /// Chunks per gradient step (paper: 100 per GPU).
    pub batch_size: NonZeroU32,
    /// Learning rate of the U-Net and condition adapter, cosine-decayed to zero (paper: 1e-4).
    pub learning_rate: f64,
    /// Learning rate of the observation encoder (paper: 1e-5).
    pub encoder_learning_rate: f64,
}

impl Default for Actor {
    fn default() -> Self {
        Actor {
            method: Method::Pacl,
            conditioning: None,
            percentiles: [40.0, 60.0],
            epochs: nz(50),
            batch_size: nz(100),
            learning_rate: 1e-4,
            encoder_learning_rate: 1e-5,
        }
    }
}

/// `[inference]`: how the deployed policy picks its chunk.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct Inference {
    /// Candidate chunks `N` sampled per decision and ranked by the critic; 1 means no critic
    /// (paper: 12).
    pub candidates: NonZeroU32,
    /// DDIM denoising steps per sample, at most `policy.diffusion_steps` (paper: 100).
    pub ddim_steps: NonZeroU32,
}

impl Default for Inference {
    fn default() -> Self {
        Inference { candidates: nz(12), ddim_steps: nz(100) }
    }
}

/// `[eval]`: closed-loop evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct Eval {
    /// Evaluation episodes (paper: 250 in simulation, 25 on the robot).
    pub episodes: NonZeroU32,
    /// Seed of the evaluation initial states, shared by every method so comparisons are paired.
    pub seed: u64,
    /// Where evaluation episodes start: `seeds` (drawn from `eval.seed`) or `dataset` (the
    /// recorded initial states of `data.source`'s robomimic demos, in order; robosuite only).
    #[serde(skip_serializing_if = "EvalStarts::is_seeds")]
    pub starts: EvalStarts,
}

impl Default for Eval {
    fn default() -> Self {
        Eval { episodes: nz(250), seed: 100_000, starts: EvalStarts::Seeds }
    }
}

/// Where evaluation episodes start.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum EvalStarts {
    /// Initial states drawn from `eval.seed` (episode `i` from its own seed).
    #[default]
    Seeds,
    /// The recorded initial states (`states[0]` and `model_file`) of `data.source`'s robomimic
    /// demos, episode `i` from demo `i` of the file (its filter applied): robomimic's starts,
    /// restored by robosuite (`backend = "robosuite"`).
    Dataset,
}

impl EvalStarts {
    // Left out of run ids at the default, so adding it moved no id or key.
    fn is_seeds(&self) -> bool {
        *self == EvalStarts::Seeds
    }
}

/// Where a robot listens: one `host:port`, or several (robots or robot servers used in parallel).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(untagged)]
pub enum Addresses {
    /// One robot, `host:port`.
    One(String),
    /// Several robots or servers, each `host:port`; episodes are spread over them.
    Many(Vec<String>),
}

impl Addresses {
    /// The addresses, in order.
    pub fn list(&self) -> Vec<&str> {
        match self {
            Addresses::One(a) => vec![a.as_str()],
            Addresses::Many(list) => list.iter().map(String::as_str).collect(),
        }
    }
}

/// How chunks are executed on the robot.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum RobotMode {
    /// One action per message and one observation back, the robot waiting for the policy:
    /// steps exactly like the simulator (the numbers equal `backend = "sim"` for the same seeds).
    #[default]
    Sync,
    /// The next chunk is computed while the current one executes at the control rate
    /// (LeRobot's asynchronous inference).
    Async,
}

/// How an async chunk joins the actions still queued on the robot (LeRobot's aggregation).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum ChunkBlending {
    /// The new chunk replaces the queued actions from its first step on.
    #[default]
    Switch,
    /// Where the chunks overlap, each executed action is their mean; then the new chunk's own.
    Average,
}

/// The default async queue threshold: half a chunk (LeRobot's default `chunk_size_threshold`).
pub const DEFAULT_QUEUE_THRESHOLD: f64 = 0.5;

// Kept out of run ids while they hold their defaults, so that adding them changed no id.
fn is_default_queue_threshold(x: &f64) -> bool {
    *x == DEFAULT_QUEUE_THRESHOLD
}
fn is_default_blending(b: &ChunkBlending) -> bool {
    *b == ChunkBlending::Switch
}

/// `[robot]`: the real-robot backend; required and validated only when `backend = "robot"`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct Robot {
    /// Where the robot listens, `host:port` or a list of them (required); never part of a stage
    /// key, so a robot at a new address keeps its cached stages.
    pub address: Addresses,
    /// The robot's identity as its capabilities report it (`sim:lift` for
    /// `pacl serve sim --task lift`; required): stage keys record it, and a robot that reports
    /// another identity is refused.
    pub identity: String,
    /// `sync` (steps like the simulator) or `async` (chunks computed while the last executes).
    pub mode: RobotMode,
    /// Async mode: the next chunk is asked for when the robot's queue holds at most this
    /// fraction of a chunk (`H_a`) of actions (LeRobot's `chunk_size_threshold`), in [0, 1].
    #[serde(skip_serializing_if = "is_default_queue_threshold")]
    pub queue_threshold: f64,
    /// Async mode: how a new chunk joins the actions still queued on the robot.
    #[serde(skip_serializing_if = "is_default_blending")]
    pub blending: ChunkBlending,
    /// Control rate in Hz (SPEC: 20); a robot with another rate is refused.
    pub control_rate_hz: f64,
    /// Largest end-effector speed in m/s; faster commands are clipped.
    pub max_linear_speed: f64,
    /// Largest end-effector angular speed in rad/s; faster commands are clipped.
    pub max_angular_speed: f64,
    /// Lower corner `[x, y, z]` of the allowed end-effector box in metres (base frame).
    pub workspace_min: Option<[f64; 3]>,
    /// Upper corner `[x, y, z]` of the allowed end-effector box in metres (base frame).
    pub workspace_max: Option<[f64; 3]>,
    /// Milliseconds an observation may take to arrive after an action; past it the arm is held
    /// and the episode aborted.
    pub watchdog_ms: u64,
    /// Seconds a robot that stopped answering gets to come back before the stage fails.
    pub grace_s: f64,
}

impl Default for Robot {
    fn default() -> Self {
        Robot {
            address: Addresses::One(String::new()),
            identity: String::new(),
            mode: RobotMode::Sync,
            queue_threshold: DEFAULT_QUEUE_THRESHOLD,
            blending: ChunkBlending::Switch,
            control_rate_hz: 20.0,
            max_linear_speed: 0.25,
            max_angular_speed: 1.0,
            workspace_min: None,
            workspace_max: None,
            watchdog_ms: 1000,
            grace_s: 30.0,
        }
    }
}

/// `[robosuite]`: how `backend = "robosuite"` starts its environments: the bridge processes
/// (`python -m pacl_robosuite`, one robosuite environment each) that a rollout stage starts when
/// it runs and stops when it ends. How episodes are run, not what they compute: not part of run
/// ids or stage keys (the backend is).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct Robosuite {
    /// The Python that has the bridge installed (`bridges/robosuite/setup.sh` makes
    /// `bridges/robosuite/.venv`); a relative path is taken from the current directory.
    pub python: String,
    /// Bridge processes (environments run at once) per rollout stage; default: `pacl run
    /// --jobs`, at most one per episode.
    pub workers: Option<NonZeroU32>,
    /// Seconds a bridge may take to start serving (robosuite builds its scene and compiles its
    /// controllers first: 10 to 25 s on a loaded 2-core machine).
    pub startup_s: f64,
    /// Milliseconds one robosuite step may take to answer before the episode is abandoned and
    /// run again (the bridge then gets `grace_s` to answer again).
    pub watchdog_ms: u64,
}

/// Where `bridges/robosuite/setup.sh` puts the bridge's Python, from the project's root.
pub const DEFAULT_ROBOSUITE_PYTHON: &str = "bridges/robosuite/.venv/bin/python";

impl Default for Robosuite {
    fn default() -> Self {
        Robosuite { python: DEFAULT_ROBOSUITE_PYTHON.into(), workers: None, startup_s: 120.0, watchdog_ms: 10_000 }
    }
}

/// `[slurm]`: what each stage execution asks of a Slurm cluster under `pacl run --engine slurm`
/// (docs/cluster.md). How a sweep is executed, not what it computes: neither this table nor the
/// engine enters run ids or stage keys, and the local engine ignores it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct Slurm {
    /// Partition of every job (`sbatch --partition`); default: the cluster's default partition.
    pub partition: Option<String>,
    /// Account charged (`sbatch --account`); default: the user's default account.
    pub account: Option<String>,
    /// Time limit of one stage execution (`sbatch --time`) in Slurm's format: `MINUTES`,
    /// `HH:MM:SS`, `D-HH`, `D-HH:MM:SS`, ...; default: the partition's limit. A stage killed at
    /// its limit leaves no output and is submitted again by the next `pacl run`.
    #[schemars(with = "Option<String>")]
    pub time: Option<SlurmTime>,
    /// Memory of one stage execution (`sbatch --mem`), a count of megabytes with an optional
    /// unit `K`, `M`, `G` or `T` (`"16G"`); default: the partition's memory per CPU.
    #[schemars(with = "Option<String>")]
    pub memory: Option<SlurmMemory>,
    /// CPUs of one stage execution (`sbatch --cpus-per-task`), also its worker threads.
    pub cpus: NonZeroU32,
    /// GPUs of each training stage (`pretrain`, `critic`, `posttrain`; `sbatch --gpus`), which
    /// then run with `--model-backend tch-cuda` (a build with `--features tch`); 0 trains on
    /// the CPU with the backend `pacl run` was given. Other stages get no GPU.
    pub gpus: u32,
}

impl Default for Slurm {
    fn default() -> Self {
        Slurm { partition: None, account: None, time: None, memory: None, cpus: nz(2), gpus: 0 }
    }
}

/// A Slurm time limit, checked for Slurm's forms (`MM`, `MM:SS`, `HH:MM:SS`, `D-HH`, `D-HH:MM`,
/// `D-HH:MM:SS`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct SlurmTime(String);

impl SlurmTime {
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl TryFrom<String> for SlurmTime {
    type Error = String;
    fn try_from(text: String) -> Result<Self, String> {
        let numbers = |s: &str, most: usize| {
            let parts: Vec<&str> = s.split(':').collect();
            parts.len() <= most && parts.iter().all(|p| !p.is_empty() && p.bytes().all(|b| b.is_ascii_digit()))
        };
        let valid = match text.split_once('-') {
            Some((days, rest)) => numbers(days, 1) && numbers(rest, 3),
            None => numbers(&text, 3),
        };
        if valid {
            Ok(SlurmTime(text))
        } else {
            Err(format!("invalid time limit `{text}`: expected MINUTES, HH:MM:SS or D-HH:MM:SS (e.g. \"04:00:00\")"))
        }
    }
}

impl From<SlurmTime> for String {
    fn from(time: SlurmTime) -> String {
        time.0
    }
}

/// A Slurm memory size: megabytes, or a count with a unit `K`, `M`, `G`, `T`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct SlurmMemory(String);

impl SlurmMemory {
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl TryFrom<String> for SlurmMemory {
    type Error = String;
    fn try_from(text: String) -> Result<Self, String> {
        let digits = text.trim_end_matches(['K', 'M', 'G', 'T', 'k', 'm', 'g', 't']);
        let unit_len = text.len() - digits.len();
        if unit_len <= 1 && !digits.is_empty() && digits.bytes().all(|b| b.is_ascii_digit()) && digits != "0" {
            Ok(SlurmMemory(text))
        } else {
            Err(format!("invalid memory `{text}`: expected megabytes or a count with K, M, G or T (e.g. \"16G\")"))
        }
    }
}

impl From<SlurmMemory> for String {
    fn from(memory: SlurmMemory) -> String {
        memory.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slurm_times_and_memory_take_slurms_forms_only() {
        for ok in ["30", "30:00", "04:00:00", "1-00", "2-12:00", "1-00:00:00"] {
            assert!(SlurmTime::try_from(ok.to_string()).is_ok(), "{ok}");
        }
        for bad in ["", "4h", "1:2:3:4", "-1", "1-", "a-00:00", "1-2-3", "01::00"] {
            assert!(SlurmTime::try_from(bad.to_string()).is_err(), "{bad}");
        }
        for ok in ["512", "16G", "500M", "1T", "64g"] {
            assert!(SlurmMemory::try_from(ok.to_string()).is_ok(), "{ok}");
        }
        for bad in ["", "G", "16GB", "0", "1.5G", "-4G"] {
            assert!(SlurmMemory::try_from(bad.to_string()).is_err(), "{bad}");
        }
    }
}
