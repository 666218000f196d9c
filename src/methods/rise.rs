//! `rise` (Huang et al. 2025, "Using Non-Expert Data to Robustify Imitation Learning via Offline
//! Reinforcement Learning"; code: UWRobotLearning/RISE with its robomimic fork's `iql_diffusion`),
//! IDQL made to stitch non-expert data back to the demonstrations:
//! - Rewards: 1 on every step of a demonstration, 0 on every rollout step (`critic.rewards =
//!   "demonstrations"`), RISE's relabelled datasets.
//! - Critic: IQL with a one-step Q over the chunk's first action, trained in the `critic` stage
//!   with `[rise]`'s expectile (0.9) and Polyak rate (0.01); discount, epochs, batch and learning
//!   rate from `[critic]`.
//! - Augmentation: a rollout state (step `≥ rollout_cutoff`) borrows the action chunk of each of
//!   its `k` nearest demonstration states (step `≥ demo_cutoff`) that lies within `radius` and
//!   has the same gripper state; the distance is between the unit-normalised end-effector poses
//!   (RISE's `build_state_augmentation_data_advanced`). With `rollout_neighbors`, rollout states
//!   also borrow from the nearest states of other rollouts (RISE's `augment_play`).
//! - Actor: `π_θ0` fine-tuned on `D` and the borrowed pairs, epochs alternating between the two
//!   as RISE's sampler does, with RISE's actor loss `mean_b(w_b) · L_denoise + λ ‖W_f‖₂`:
//!   `w = min(exp((min_j Q_j(s, a_0) − V(s)) / β), 100)` and `W_f` the policy's
//!   observation-feature layer (its spectral norm, the largest singular value).
//! - Run time: sample `N` chunks (RISE's code samples 128), execute the one whose first action
//!   has the highest `min_j Q_j`.
//!
//! The stage also writes `rise.json`: the augmentation's counts and time, the mean advantage
//! weight, and the feature layer's spectral norm before and after. `docs/methods.md` ("RISE")
//! records every choice and where pacl differs from RISE's code.

use std::collections::BTreeMap;
use std::num::NonZeroU32;
use std::time::Instant;

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use rayon::prelude::*;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::{PostTraining, Posttrain, Selection, TrainingData};
use crate::config::validate::Problem;
use crate::config::{Critic, CriticVariant, Experiment, Method, RewardScheme};
use crate::dataset::{ChunkDataset, StepRef};
use crate::episode::{Episode, Source};
use crate::model::checkpoint::{load_critic, load_policy, save_policy};
use crate::model::critic::Critic as CriticModel;
use crate::model::encoder::ObsInput;
use crate::model::normalizer::MinMaxNormalizer;
use crate::model::policy::{DiffusionPolicy, PolicyBatch};
use crate::model::rng::Rng;
use crate::model::shard::sum_grads;
use crate::model::trainer::{PolicyTrainer, TrainOptions};
use crate::model::{Device, Tensor, tensor_from_vec, tensor_to_vec};
use crate::pipeline::learn::{ACTION, STATE, TwoRateStep, cosine_lr};
use crate::runner::store::write_json;
use crate::runner::{StageError, StageKind};

/// `[rise]`: RISE's critic, augmentation and Lipschitz penalty (read only when
/// `actor.method = "rise"`). The defaults are those of RISE's code for Square.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
#[schemars(rename = "Rise")]
pub struct Settings {
    /// IQL expectile `τ` of RISE's value loss, in (0, 1) (RISE: `vf_quantile` 0.9).
    pub expectile: f64,
    /// Polyak rate of RISE's target Q heads, in (0, 1] (RISE: `target_tau` 0.01).
    pub target_ema: f64,
    /// Temperature `β` of the advantage weights `exp(A / β)`, positive (RISE: `adv.beta` 1).
    pub beta: f64,
    /// Upper clip of the advantage weights, positive (RISE: 100, `adv.use_final_clip`).
    pub max_weight: f64,
    /// Weight `λ` of the spectral norm of the policy's observation-feature layer in the actor
    /// loss, non-negative (RISE's Square: `policy_bottleneck_beta` 0.1).
    pub lipschitz_weight: f64,
    /// Nearest demonstration states `k` looked up per rollout state (RISE's Square:
    /// `num_neighbors` 15).
    pub neighbors: NonZeroU32,
    /// Largest distance between the unit-normalised poses of a rollout state and a
    /// demonstration state it borrows from, positive (RISE's Square: `distance_threshold` 0.15).
    pub radius: f64,
    /// The observation keys whose concatenation, normalised to unit length, is the state the
    /// distance is measured on (RISE: `proprio_keys`, the end-effector position and orientation).
    pub distance_keys: Vec<String>,
    /// Rollout steps before this one borrow nothing (RISE: `augment_init_cutoff_thresh` 50).
    pub rollout_cutoff: u32,
    /// Demonstration steps before this one lend nothing (RISE:
    /// `augment_init_cutoff_thresh_expert` 20).
    pub demo_cutoff: u32,
    /// Whether rollout states also borrow the action chunks of the nearest states of other
    /// rollouts (RISE: `augment_play`, on).
    pub rollout_neighbors: bool,
}

impl Default for Settings {
    fn default() -> Self {
        Settings {
            expectile: 0.9,
            target_ema: 0.01,
            beta: 1.0,
            max_weight: 100.0,
            lipschitz_weight: 0.1,
            neighbors: NonZeroU32::new(15).expect("positive"),
            radius: 0.15,
            distance_keys: vec!["robot0_eef_pos".into(), "robot0_eef_quat".into()],
            rollout_cutoff: 50,
            demo_cutoff: 20,
            rollout_neighbors: true,
        }
    }
}

impl Settings {
    pub fn is_default(&self) -> bool {
        *self == Settings::default()
    }
}

/// What the post-training did, written as `rise.json` in the posttrain output.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RiseRecord {
    /// Rollout states that looked for neighbours (steps at or after `rollout_cutoff`).
    pub queried: usize,
    /// Borrowed pairs from demonstration states, and from other rollouts' states.
    pub demo_pairs: usize,
    pub rollout_pairs: usize,
    /// Rollout states that borrowed from at least one demonstration state.
    pub states_with_demo_neighbor: usize,
    /// Seconds of the neighbour search.
    pub augmentation_seconds: f64,
    /// Seconds of the critic's advantages over every sample.
    pub advantage_seconds: f64,
    /// Mean advantage weight over `D`'s samples and over the borrowed ones.
    pub mean_weight: f32,
    pub mean_weight_borrowed: Option<f32>,
    /// `‖W_f‖₂` of the observation-feature layer before and after post-training.
    pub spectral_norm_before: f32,
    pub spectral_norm_after: f32,
    /// Seconds of the actor's training, and of RISE's additions to its steps within them (the
    /// gradients' scaling by the advantage weight, the spectral norm's power iteration and
    /// backward).
    pub training_seconds: f64,
    pub penalty_seconds: f64,
}

pub struct Rise;

impl PostTraining for Rise {
    fn method(&self) -> Method {
        Method::Rise
    }

    fn data(&self) -> Option<TrainingData> {
        Some(TrainingData::All)
    }

    fn critic(&self, exp: &Experiment) -> Option<Critic> {
        Some(Critic {
            variant: CriticVariant::OneStep,
            expectile: exp.rise.expectile,
            target_ema: exp.rise.target_ema,
            rewards: RewardScheme::Demonstrations,
            ..exp.critic.clone()
        })
    }

    fn posttrain_reads_critic(&self) -> bool {
        true
    }

    fn selection(&self) -> Selection {
        Selection::ArgmaxMinQ
    }

    fn problems(&self, exp: &Experiment) -> Vec<Problem> {
        let mut out = Vec::new();
        let mut problem = |path, message: String, note: Option<&str>| {
            out.push(Problem { path, message, note: note.map(String::from) })
        };
        if exp.inference.candidates.get() == 1 {
            problem(
                "inference.candidates",
                "method `rise` picks among candidates by its critic, but `candidates = 1`".into(),
                Some("use `inference.candidates` > 1 (RISE's code samples 128)"),
            );
        }
        let s = &exp.rise;
        if !(s.expectile > 0.0 && s.expectile < 1.0) {
            problem(
                "rise.expectile",
                format!("`expectile = {}` must lie strictly between 0 and 1", s.expectile),
                Some("RISE uses 0.9"),
            );
        }
        if !(s.target_ema > 0.0 && s.target_ema <= 1.0) {
            problem(
                "rise.target_ema",
                format!("`target_ema = {}` must lie in (0, 1]", s.target_ema),
                Some("RISE uses 0.01"),
            );
        }
        let positive = |v: f64| v.is_finite() && v > 0.0;
        for (path, value) in [("rise.beta", s.beta), ("rise.max_weight", s.max_weight), ("rise.radius", s.radius)] {
            if !positive(value) {
                problem(path, format!("must be a positive number, got {value}"), None);
            }
        }
        if !(s.lipschitz_weight.is_finite() && s.lipschitz_weight >= 0.0) {
            problem(
                "rise.lipschitz_weight",
                format!("must be a non-negative number, got {}", s.lipschitz_weight),
                None,
            );
        }
        if s.distance_keys.is_empty() {
            problem(
                "rise.distance_keys",
                "the augmentation's distance needs at least one observation key".into(),
                Some("RISE measures it on the end-effector pose: [\"robot0_eef_pos\", \"robot0_eef_quat\"]"),
            );
        }
        out
    }

    fn posttrain(&self, p: &Posttrain<'_>) -> Result<(), StageError> {
        posttrain(p)
    }
}

/// One training sample of the actor: the observation window of `state` with the action sequence
/// of `action` (the same step for `D`'s own samples, a neighbour's for a borrowed one).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub struct Pair {
    pub state: StepRef,
    pub action: StepRef,
}

/// The borrowed pairs of the augmentation and what the search saw.
#[derive(Debug, Clone, PartialEq)]
pub struct Augmentation {
    pub pairs: Vec<Pair>,
    pub queried: usize,
    pub demo_pairs: usize,
    pub states_with_demo_neighbor: usize,
}

/// The distance state of every step of `episodes` (in dataset order): the concatenated
/// `keys`, normalised to unit length as RISE's `_extract_state_for_distance` does.
fn distance_states(episodes: &[Episode], keys: &[String]) -> Result<Vec<Vec<Vec<f32>>>, StageError> {
    episodes
        .iter()
        .map(|e| {
            (0..e.len())
                .map(|t| {
                    let mut v = Vec::new();
                    for key in keys {
                        let part = e.obs(key, t).ok_or_else(|| {
                            StageError::Failed(format!(
                                "rise.distance_keys: episode {} has no observation `{key}`",
                                e.meta.episode_id
                            ))
                        })?;
                        v.extend_from_slice(part);
                    }
                    let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
                    if norm > 0.0 {
                        v.iter_mut().for_each(|x| *x /= norm);
                    }
                    Ok(v)
                })
                .collect()
        })
        .collect()
}

/// Whether each arm's gripper is closed at step `t` of episode `e`: the sign of its last
/// command, the gripper component of `a_{t−1}` (the last of each arm's 7 action components,
/// `g > 0` closes); every episode starts with the fingers open (`sim::env` resets them open).
fn gripper_closed(data: &ChunkDataset, step: StepRef) -> Result<Vec<bool>, StageError> {
    const ARM: usize = 7;
    if data.action_dim == 0 || !data.action_dim.is_multiple_of(ARM) {
        return Err(StageError::Failed(format!(
            "rise compares gripper states from the actions' gripper components, which needs \
             {ARM}-D actions per arm; the data has {}-D actions",
            data.action_dim
        )));
    }
    let arms = data.action_dim / ARM;
    Ok(match step.t.checked_sub(1) {
        None => vec![false; arms],
        Some(prev) => {
            let row = data.episodes[step.episode as usize].start + prev as usize;
            let a = &data.actions[row * data.action_dim..(row + 1) * data.action_dim];
            (0..arms).map(|i| a[i * ARM + ARM - 1] > 0.0).collect()
        }
    })
}

/// The `k` entries of `candidates` nearest to `query` (squared Euclidean distance, ties to the
/// earlier candidate), nearest first, with their distances.
fn k_nearest(query: &[f32], candidates: &[(StepRef, &[f32])], k: usize) -> Vec<(f32, StepRef)> {
    let mut best: Vec<(f32, usize)> = Vec::with_capacity(k + 1);
    for (i, (_, v)) in candidates.iter().enumerate() {
        let d: f32 = query.iter().zip(v.iter()).map(|(a, b)| (a - b) * (a - b)).sum();
        if best.len() == k && d >= best[k - 1].0 {
            continue;
        }
        let at = best.partition_point(|&(bd, _)| bd <= d);
        best.insert(at, (d, i));
        best.truncate(k);
    }
    best.into_iter().map(|(d, i)| (d.sqrt(), candidates[i].0)).collect()
}

/// RISE's distance-based augmentation over `data` (decoded from `episodes`, in the same order):
/// every rollout step at or after `rollout_cutoff` borrows the action chunk of each of its `k`
/// nearest demonstration steps (at or after `demo_cutoff`) that lies within `radius` and has
/// the same gripper state; with `rollout_neighbors`, also of each of its `k + 1` nearest rollout
/// steps (itself among them, as RISE queries) that lies within `radius` in another episode.
/// Pairs come in query order, nearest first; demonstration pairs before rollout pairs.
pub fn augment(data: &ChunkDataset, episodes: &[Episode], s: &Settings) -> Result<Augmentation, StageError> {
    let states = distance_states(episodes, &s.distance_keys)?;
    let state = |r: &StepRef| states[r.episode as usize][r.t as usize].as_slice();
    let human = |r: &StepRef| data.episodes[r.episode as usize].source == Source::Human;
    let demos: Vec<(StepRef, &[f32])> = data
        .step_refs(|_| true)
        .into_iter()
        .filter(|r| human(r) && r.t >= s.demo_cutoff)
        .map(|r| (r, state(&r)))
        .collect();
    let rollouts: Vec<(StepRef, &[f32])> = data
        .step_refs(|_| true)
        .into_iter()
        .filter(|r| !human(r) && r.t >= s.rollout_cutoff)
        .map(|r| (r, state(&r)))
        .collect();
    let k = s.neighbors.get() as usize;
    let radius = s.radius as f32;
    let grippers: BTreeMap<StepRef, Vec<bool>> = demos
        .iter()
        .chain(&rollouts)
        .map(|(r, _)| gripper_closed(data, *r).map(|g| (*r, g)))
        .collect::<Result<_, _>>()?;
    // Each query's neighbours on its own; collected in query order, so the result does not
    // depend on the thread count.
    let from_demos: Vec<Vec<Pair>> = rollouts
        .par_iter()
        .map(|(q, v)| {
            k_nearest(v, &demos, k)
                .into_iter()
                .filter(|(d, n)| *d <= radius && grippers[n] == grippers[q])
                .map(|(_, n)| Pair { state: *q, action: n })
                .collect()
        })
        .collect();
    let from_rollouts: Vec<Vec<Pair>> = if s.rollout_neighbors {
        rollouts
            .par_iter()
            .map(|(q, v)| {
                k_nearest(v, &rollouts, k + 1)
                    .into_iter()
                    .filter(|(d, n)| *d <= radius && n.episode != q.episode)
                    .map(|(_, n)| Pair { state: *q, action: n })
                    .collect()
            })
            .collect()
    } else {
        Vec::new()
    };
    let states_with_demo_neighbor = from_demos.iter().filter(|p| !p.is_empty()).count();
    let demo_pairs = from_demos.iter().map(Vec::len).sum();
    let pairs = from_demos.into_iter().chain(from_rollouts).flatten().collect();
    Ok(Augmentation { pairs, queried: rollouts.len(), demo_pairs, states_with_demo_neighbor })
}

/// The normalised observation windows of the pairs' states, `[B, H_o, D_o]`.
fn obs_input(data: &ChunkDataset, pairs: &[Pair], h_o: usize, state: &MinMaxNormalizer, device: &Device) -> ObsInput {
    let mut obs = Vec::with_capacity(pairs.len() * h_o * data.state_dim);
    for p in pairs {
        data.push_obs_window(p.state, h_o, &mut obs);
    }
    ObsInput::lowdim(tensor_from_vec(state.normalize(&obs), [pairs.len(), h_o, data.state_dim], device))
}

/// The policy batch of `pairs`: each state's observation window with the action sequence
/// `[H_p, D_a]` of its action step (starting `H_o − 1` steps back, as `learn::policy_batch`).
fn pair_batch(
    data: &ChunkDataset,
    pairs: &[Pair],
    trainer: &PolicyTrainer,
    norms: &BTreeMap<String, MinMaxNormalizer>,
    device: &Device,
) -> PolicyBatch {
    let (h_o, h_p) = (trainer.opts.encoder.obs_horizon, trainer.opts.horizon);
    let (mut actions, mut mask) = (Vec::with_capacity(pairs.len() * h_p * data.action_dim), Vec::new());
    for p in pairs {
        data.push_action_chunk(p.action, h_p, trainer.opts.action_start(), &mut actions, &mut mask);
    }
    PolicyBatch {
        obs: obs_input(data, pairs, h_o, &norms[STATE], device),
        actions: tensor_from_vec(norms[ACTION].normalize(&actions), [pairs.len(), h_p, data.action_dim], device),
        conditions: None,
        action_mask: None,
    }
}

/// RISE's advantage weight of each pair, `min(exp((min_j Q_j(s, a_0) − V(s)) / β), max)`, from
/// the one-step critic (`a_0` the first action of the action step's chunk), in batches.
fn advantage_weights(
    critic: &CriticModel,
    opts: &crate::model::critic::CriticOptions,
    norms: &BTreeMap<String, MinMaxNormalizer>,
    data: &ChunkDataset,
    pairs: &[Pair],
    s: &Settings,
    device: &Device,
) -> Vec<f32> {
    let (h_o, slots) = (opts.encoder.obs_horizon, opts.action_slots());
    let mut out = Vec::with_capacity(pairs.len());
    for chunk in pairs.chunks(512) {
        let b = chunk.len();
        let obs = obs_input(data, chunk, h_o, &norms[STATE], device);
        let (mut actions, mut mask) = (Vec::new(), Vec::new());
        for p in chunk {
            data.push_action_chunk(p.action, slots, 0, &mut actions, &mut mask);
        }
        let actions = tensor_from_vec(norms[ACTION].normalize(&actions), [b, slots, data.action_dim], device);
        let valid = tensor_from_vec(mask, [b, slots], device);
        let q = tensor_to_vec(critic.score(&obs, actions, Some(valid), slots));
        let v = tensor_to_vec(critic.state_value(&obs));
        out.extend(q.iter().zip(&v).map(|(q, v)| advantage_weight(q - v, s)));
    }
    out
}

/// `min(exp(A / β), max)` (RISE's `_get_adv_weights`: no clip of `A`, a final clip of the weight).
fn advantage_weight(advantage: f32, s: &Settings) -> f32 {
    ((advantage as f64 / s.beta).exp().min(s.max_weight)) as f32
}

/// The spectral norm `σ_max(W)` of a weight matrix and its top singular vectors, by power
/// iteration from `v` (updated in place, so that successive calls start near the answer).
/// Returns `(σ, u, v)` with `W v = σ u` for `W` `[rows, cols]` row-major.
pub fn power_iteration(w: &[f32], rows: usize, cols: usize, v: &mut Vec<f32>) -> (f32, Vec<f32>, Vec<f32>) {
    assert_eq!(w.len(), rows * cols);
    if v.len() != cols || v.iter().all(|x| *x == 0.0) {
        *v = (0..cols).map(|i| 1.0 + (i as f32 * 0.618).fract()).collect();
    }
    let unit = |x: &mut Vec<f32>| {
        let n = x.iter().map(|a| (*a as f64) * (*a as f64)).sum::<f64>().sqrt() as f32;
        if n > 0.0 {
            x.iter_mut().for_each(|a| *a /= n);
        }
        n
    };
    unit(v);
    // Until the right singular vector moves less than 1e-5 in any component (f32 resolves
    // that); a warm start from the previous step's vector needs a few iterations.
    let mut u = vec![0.0f32; rows];
    for _ in 0..1000 {
        for (r, ur) in u.iter_mut().enumerate() {
            *ur = w[r * cols..(r + 1) * cols].iter().zip(v.iter()).map(|(a, b)| a * b).sum();
        }
        unit(&mut u);
        let mut next = vec![0.0f32; cols];
        for (r, ur) in u.iter().enumerate() {
            for (c, nc) in next.iter_mut().enumerate() {
                *nc += w[r * cols + c] * ur;
            }
        }
        unit(&mut next);
        let moved = next.iter().zip(v.iter()).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        *v = next;
        if moved <= 1e-5 {
            break;
        }
    }
    // u and σ = ‖W v‖ from the final v, so that W v = σ u holds exactly.
    for (r, ur) in u.iter_mut().enumerate() {
        *ur = w[r * cols..(r + 1) * cols].iter().zip(v.iter()).map(|(a, b)| a * b).sum();
    }
    let sigma = unit(&mut u);
    (sigma, u, v.clone())
}

/// `σ_max` of the policy's observation-feature layer as a differentiable scalar `[1]`:
/// `uᵀ W v` with the power iteration's (constant) singular vectors, whose gradient is `u vᵀ`,
/// the gradient of the spectral norm (RISE: `torch.linalg.matrix_norm(W, ord=2)`).
fn feature_spectral_norm(model: &DiffusionPolicy, v: &mut Vec<f32>) -> Result<Tensor<1>, StageError> {
    let layer = model.encoder.lowdim_feature_layer().ok_or_else(|| {
        StageError::Failed("rise's Lipschitz penalty needs a low-dimensional observation encoder".into())
    })?;
    let w = layer.weight.val(); // [hidden, feature]
    let [rows, cols] = w.dims();
    let (_, u, v) = power_iteration(&tensor_to_vec(w.clone().detach()), rows, cols, v);
    let device = w.device();
    let u = tensor_from_vec(u, [1, rows], &device);
    let v = tensor_from_vec(v, [cols, 1], &device);
    Ok(u.matmul(w).matmul(v).reshape([1]))
}

/// Multiplies every gradient of `module`'s parameters in `grads` by `by`.
fn scale_grads<M: Module>(module: &M, grads: &mut GradientsParams, by: f32) {
    struct Scale<'a>(&'a mut GradientsParams, f32);
    impl ModuleVisitor for Scale<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Some(g) = self.0.remove::<D>(param.id) {
                self.0.register(param.id, g.mul_scalar(self.1));
            }
        }
    }
    module.visit(&mut Scale(grads, by));
}

/// RISE's actor gradients from the denoising loss's (summed over shards, split into the
/// encoder's and the rest's): scaled by the batch's mean advantage weight `w`, plus
/// `λ ∇‖W_f‖₂` on the encoder's feature layer. Returns `‖W_f‖₂` before the step.
fn rise_gradients(
    model: &DiffusionPolicy,
    encoder: &mut GradientsParams,
    rest: &mut GradientsParams,
    w: f32,
    lambda: f32,
    singular: &mut Vec<f32>,
) -> Result<f32, StageError> {
    scale_grads(&model.encoder, encoder, w);
    scale_grads(model, rest, w);
    let norm = feature_spectral_norm(model, singular)?;
    let sigma = tensor_to_vec(norm.clone().detach())[0];
    if lambda > 0.0 {
        let penalty = GradientsParams::from_grads(norm.mul_scalar(lambda).backward(), &model.encoder);
        let own = std::mem::replace(encoder, GradientsParams::new());
        *encoder = sum_grads(&model.encoder, vec![own, penalty]);
    }
    Ok(sigma)
}

/// The samples of one actor epoch: `D`'s own steps in odd epochs (RISE counts from 1), the
/// borrowed pairs in even ones (RISE's `AugmentedRandomSampler`: each kind in its own shuffled
/// order, reshuffled when used up, so an augmented epoch continues where the last one stopped).
struct AlternatingSampler {
    borrowed: Vec<Pair>,
    order: Vec<usize>,
    next: usize,
}

impl AlternatingSampler {
    fn new(borrowed: Vec<Pair>) -> Self {
        AlternatingSampler { borrowed, order: Vec::new(), next: 0 }
    }

    fn is_augmented_epoch(&self, epoch: u64) -> bool {
        !self.borrowed.is_empty() && (epoch + 1).is_multiple_of(2)
    }

    /// The next `n` borrowed pairs.
    fn take(&mut self, n: usize, rng: &mut Rng) -> Vec<Pair> {
        (0..n)
            .map(|_| {
                if self.next == self.order.len() {
                    self.order = (0..self.borrowed.len()).collect();
                    for i in (1..self.order.len()).rev() {
                        self.order.swap(i, rng.below(i + 1));
                    }
                    self.next = 0;
                }
                self.next += 1;
                self.borrowed[self.order[self.next - 1]]
            })
            .collect()
    }
}

fn posttrain(p: &Posttrain<'_>) -> Result<(), StageError> {
    let exp = p.experiment();
    let s = &exp.rise;
    let (exec, device) = (p.exec, &p.exec.device);
    let data = crate::pipeline::chunk_dataset(exp, &p.episodes)?;
    let refs = data.step_refs(|_| true);
    if refs.is_empty() {
        return Err(StageError::Failed("post-training would see no data".into()));
    }

    let started = Instant::now();
    let augmentation = augment(&data, &p.episodes, s)?;
    let augmentation_seconds = started.elapsed().as_secs_f64();
    tracing::info!(
        queried = augmentation.queried,
        demo_pairs = augmentation.demo_pairs,
        pairs = augmentation.pairs.len(),
        "rise augmentation"
    );

    let started = Instant::now();
    let critic = load_critic(&p.input(StageKind::Critic)?.join("critic"), device, None)?;
    let critic_model = critic.trainer.model.valid();
    let own: Vec<Pair> = refs.iter().map(|&r| Pair { state: r, action: r }).collect();
    let weigh = |pairs: &[Pair]| {
        advantage_weights(&critic_model, &critic.trainer.opts, &critic.normalizers, &data, pairs, s, device)
    };
    let own_weights: BTreeMap<Pair, f32> = own.iter().copied().zip(weigh(&own)).collect();
    let borrowed_weights: Vec<f32> = weigh(&augmentation.pairs);
    let advantage_seconds = started.elapsed().as_secs_f64();
    let mean = |w: &[f32]| (!w.is_empty()).then(|| w.iter().sum::<f32>() / w.len() as f32);
    let own_list: Vec<f32> = own_weights.values().copied().collect();
    // Every pair is distinct: `D`'s own are `(r, r)`, a borrowed one lends from another episode.
    let weight_of: BTreeMap<Pair, f32> =
        augmentation.pairs.iter().copied().zip(borrowed_weights.iter().copied()).chain(own_weights).collect();

    let pretrain = p.input(StageKind::Pretrain)?;
    let loaded = load_policy(&pretrain.join("policy"), device, None)?;
    let norms = loaded.normalizers;
    let opts = loaded.trainer.opts.clone();
    let train = TrainOptions {
        lr: exp.actor.learning_rate,
        weight_decay: exp.pretrain.weight_decay as f32,
        shards: exec.train_shards,
        ..Default::default()
    };
    let mut trainer = PolicyTrainer::from_model(opts, train, loaded.trainer.ema.model);
    let mut singular = Vec::new();
    let spectral_norm_before = tensor_to_vec(feature_spectral_norm(&trainer.model, &mut singular)?.detach())[0];
    let mut two_rate = TwoRateStep::new(exp.pretrain.weight_decay as f32);
    let epochs = exp.actor.epochs.get();
    let batch = exp.actor.batch_size.get() as usize;
    let per_epoch = refs.len().div_ceil(batch) as u64;
    let total = epochs as u64 * per_epoch;
    let mut sampler = AlternatingSampler::new(augmentation.pairs.clone());
    let mut rng = Rng::new(exp.seed ^ 0x0215_E000);
    let ad = device.clone().autodiff();
    let lambda = s.lipschitz_weight as f32;
    let mut failure = None;
    let mut penalty_seconds = 0.0;
    let started = Instant::now();
    exec.train_epochs(
        "posttrain",
        epochs,
        &refs,
        batch,
        &mut rng,
        &p.ctx.output_dir.join("metrics.jsonl"),
        |chunk, rng| {
            let step = trainer.steps;
            let pairs: Vec<Pair> = if sampler.is_augmented_epoch(step / per_epoch) {
                sampler.take(chunk.len(), rng)
            } else {
                chunk.iter().map(|&r| Pair { state: r, action: r }).collect()
            };
            let b = pair_batch(&data, &pairs, &trainer, &norms, &ad);
            // RISE's `(bc_loss * weights).mean()` with `bc_loss` already the batch mean: the
            // denoising loss scaled by the batch's mean weight.
            let w = pairs.iter().map(|p| weight_of[p]).sum::<f32>() / pairs.len() as f32;
            let lr = cosine_lr(exp.actor.learning_rate, step, total);
            let encoder_lr = cosine_lr(exp.actor.encoder_learning_rate, step, total);
            let mut sigma = Ok(0.0);
            let denoise = two_rate.step_adjusted(&mut trainer, &b, lr, encoder_lr, rng, |model, encoder, rest| {
                let started = Instant::now();
                sigma = rise_gradients(model, encoder, rest, w, lambda, &mut singular);
                penalty_seconds += started.elapsed().as_secs_f64();
            });
            let sigma = match sigma {
                Ok(sigma) => sigma,
                Err(e) => {
                    failure.get_or_insert(e);
                    0.0
                }
            };
            ((w * denoise + lambda * sigma) as f64, None)
        },
    )?;
    if let Some(e) = failure {
        return Err(e);
    }
    let training_seconds = started.elapsed().as_secs_f64();
    let spectral_norm_after = tensor_to_vec(feature_spectral_norm(&trainer.model, &mut singular)?.detach())[0];
    save_policy(&p.ctx.output_dir.join("policy"), &trainer, &norms)?;
    let record = RiseRecord {
        queried: augmentation.queried,
        demo_pairs: augmentation.demo_pairs,
        rollout_pairs: augmentation.pairs.len() - augmentation.demo_pairs,
        states_with_demo_neighbor: augmentation.states_with_demo_neighbor,
        augmentation_seconds,
        advantage_seconds,
        mean_weight: mean(&own_list).unwrap_or(0.0),
        mean_weight_borrowed: mean(&borrowed_weights),
        spectral_norm_before,
        spectral_norm_after,
        training_seconds,
        penalty_seconds,
    };
    write_json(&p.ctx.output_dir.join("rise.json"), &record)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::episode::{EPISODE_SCHEMA_VERSION, EpisodeMeta, Observation, Outcome};

    /// An episode whose step `t` has the unit vector at `angles[t]` degrees as observation `p`
    /// and the gripper command `grips[t]` (±1) as the last of its 7 action components.
    fn episode(id: u64, source: Source, angles: &[f32], grips: &[f32]) -> Episode {
        let obs = |deg: f32| {
            let mut o = Observation::default();
            let r = deg.to_radians();
            o.low_dim.insert("p".into(), vec![r.cos(), r.sin()]);
            o
        };
        let meta = EpisodeMeta {
            task: "lift".into(),
            source,
            seed: id,
            episode_id: id,
            control_hz: 20.0,
            schema_version: EPISODE_SCHEMA_VERSION,
            producer: "test".into(),
        };
        let mut ep = Episode::new(meta, 7, &obs(angles[0]));
        for (t, (&a, &g)) in angles.iter().zip(grips).enumerate() {
            ep.push(&obs(a), &[t as f32, 0.0, 0.0, 0.0, 0.0, 0.0, g]);
        }
        ep.outcome = if source == Source::Human { Outcome::Success } else { Outcome::Failure };
        ep
    }

    fn settings(k: u32) -> Settings {
        Settings {
            neighbors: NonZeroU32::new(k).unwrap(),
            radius: 0.15,
            distance_keys: vec!["p".into()],
            rollout_cutoff: 0,
            demo_cutoff: 1,
            rollout_neighbors: false,
            ..Settings::default()
        }
    }

    fn step(episode: u32, t: u32) -> StepRef {
        StepRef { episode, t }
    }

    /// Two demonstrations and a rollout on the unit circle. The radius 0.15 is a chord of
    /// 8.6°; a state's gripper is closed when the previous action's command is positive.
    fn episodes() -> Vec<Episode> {
        vec![
            // Demonstration 0: 5° open, 10° closed, 40° open from t = 1 (t = 0 is before the cutoff).
            episode(0, Source::Human, &[30.0, 5.0, 10.0, 40.0], &[-1.0, 1.0, -1.0, -1.0]),
            // Rollout 1: 1° open (t = 0: the reset's open gripper), then 9.5° closed.
            episode(1, Source::Rollout, &[1.0, 9.5], &[1.0, 1.0]),
            // Demonstration 2: 1° at t = 0 (before the cutoff, the nearest of all), 3° open,
            // 7° closed, 8° open.
            episode(2, Source::Human, &[1.0, 3.0, 7.0, 8.0], &[-1.0, 1.0, -1.0, -1.0]),
        ]
    }

    #[test]
    fn rollout_states_borrow_from_the_k_nearest_demonstration_states_within_the_radius_with_their_gripper() {
        let eps = episodes();
        let data = ChunkDataset::from_episodes(&eps, &["p".to_string()]).unwrap();
        let borrowed = |k: u32| -> Vec<(StepRef, StepRef)> {
            augment(&data, &eps, &settings(k)).unwrap().pairs.iter().map(|p| (p.state, p.action)).collect()
        };
        // (1, 0) at 1°, open. Eligible demonstration states by distance: (2, 1) 2°, (0, 1) 4°,
        // (2, 2) 6° but closed, (2, 3) 7°, (0, 2) 9° beyond the radius, (0, 3) 39°; (2, 0) at 0°
        // is before the demonstration cutoff. With k = 3 the nearest three are (2, 1), (0, 1)
        // and (2, 2), and the closed one is dropped; (2, 3) is within the radius but not among them.
        // (1, 1) at 9.5°, closed: (0, 2) 0.5°, (2, 3) 1.5° open (dropped), (2, 2) 2.5°.
        assert_eq!(
            borrowed(3),
            [(step(1, 0), step(2, 1)), (step(1, 0), step(0, 1)), (step(1, 1), step(0, 2)), (step(1, 1), step(2, 2)),]
        );
        // k = 4 reaches (2, 3) for (1, 0); for (1, 1) the fourth, (0, 1) at 4.5° open, is dropped.
        assert_eq!(
            borrowed(4),
            [
                (step(1, 0), step(2, 1)),
                (step(1, 0), step(0, 1)),
                (step(1, 0), step(2, 3)),
                (step(1, 1), step(0, 2)),
                (step(1, 1), step(2, 2)),
            ]
        );
        let aug = augment(&data, &eps, &settings(3)).unwrap();
        assert_eq!((aug.queried, aug.demo_pairs, aug.states_with_demo_neighbor), (2, 4, 2));
        // A rollout cutoff of 1 leaves only (1, 1) looking.
        let late = augment(&data, &eps, &Settings { rollout_cutoff: 1, ..settings(3) }).unwrap();
        assert_eq!(late.queried, 1);
        assert!(late.pairs.iter().all(|p| p.state == step(1, 1)), "{:?}", late.pairs);
        // A smaller radius (a chord of 3°) keeps only the nearest.
        let tight = augment(&data, &eps, &Settings { radius: 0.0524, ..settings(3) }).unwrap();
        let tight: Vec<_> = tight.pairs.iter().map(|p| (p.state, p.action)).collect();
        assert_eq!(tight, [(step(1, 0), step(2, 1)), (step(1, 1), step(0, 2)), (step(1, 1), step(2, 2))]);
    }

    #[test]
    fn rollout_neighbors_come_from_other_rollouts_only() {
        let mut eps = episodes();
        // Rollout 3 at 1.5°: 0.5° from (1, 0) and 8° (within the radius) from (1, 1).
        eps.push(episode(3, Source::Rollout, &[1.5], &[-1.0]));
        let data = ChunkDataset::from_episodes(&eps, &["p".to_string()]).unwrap();
        let aug = augment(&data, &eps, &Settings { rollout_neighbors: true, ..settings(3) }).unwrap();
        let from_rollouts: Vec<_> = aug.pairs[aug.demo_pairs..].iter().map(|p| (p.state, p.action)).collect();
        // No state borrows from its own episode; RISE checks no gripper state between rollouts.
        assert_eq!(
            from_rollouts,
            [(step(1, 0), step(3, 0)), (step(1, 1), step(3, 0)), (step(3, 0), step(1, 0)), (step(3, 0), step(1, 1)),]
        );
        assert!(
            aug.pairs[..aug.demo_pairs].iter().all(|p| eps[p.action.episode as usize].meta.source == Source::Human)
        );
    }

    #[test]
    fn a_missing_distance_key_and_non_arm_actions_are_errors() {
        let eps = episodes();
        let data = ChunkDataset::from_episodes(&eps, &["p".to_string()]).unwrap();
        let err = augment(&data, &eps, &Settings { distance_keys: vec!["q".into()], ..settings(3) }).unwrap_err();
        assert!(err.to_string().contains("has no observation `q`"), "{err}");
        let mut odd = data.clone();
        odd.action_dim = 2;
        assert!(gripper_closed(&odd, step(0, 1)).unwrap_err().to_string().contains("7-D actions"));
    }

    #[test]
    fn power_iteration_finds_the_largest_singular_value() {
        // [[2, 1], [1, 2], [0, 0]]: singular values 3 and 1, top vectors (1, 1, 0)/√2 and (1, 1)/√2.
        let w = [2.0, 1.0, 1.0, 2.0, 0.0, 0.0];
        let (sigma, u, v) = power_iteration(&w, 3, 2, &mut Vec::new());
        assert!((sigma - 3.0).abs() < 1e-5, "{sigma}");
        let h = std::f32::consts::FRAC_1_SQRT_2;
        assert!((u[0] - h).abs() < 1e-4 && (u[1] - h).abs() < 1e-4 && u[2].abs() < 1e-6, "{u:?}");
        assert!((v[0] - h).abs() < 1e-4 && (v[1] - h).abs() < 1e-4, "{v:?}");
        // A random matrix: W v = σ u and Wᵀ u = σ v, and no unit vector is stretched more.
        let mut rng = Rng::new(3);
        let (rows, cols) = (16, 8);
        let w = rng.normals(rows * cols);
        let (sigma, u, v) = power_iteration(&w, rows, cols, &mut Vec::new());
        for r in 0..rows {
            let wv: f32 = (0..cols).map(|c| w[r * cols + c] * v[c]).sum();
            assert!((wv - sigma * u[r]).abs() < 1e-3, "row {r}");
        }
        for _ in 0..50 {
            let mut x = rng.normals(cols);
            let n = x.iter().map(|a| a * a).sum::<f32>().sqrt();
            x.iter_mut().for_each(|a| *a /= n);
            let stretch =
                (0..rows).map(|r| (0..cols).map(|c| w[r * cols + c] * x[c]).sum::<f32>().powi(2)).sum::<f32>().sqrt();
            assert!(stretch <= sigma * (1.0 + 1e-4), "{stretch} > {sigma}");
        }
    }

    #[test]
    fn the_penalty_is_the_feature_layers_spectral_norm_and_its_gradient_is_u_v_transposed() {
        let device = Device::flex();
        let ad = device.clone().autodiff();
        let model = crate::model::init::seeded_init(&device, 5, || {
            DiffusionPolicy::new(&crate::model::policy::tests::tiny(None), &ad)
        });
        let mut singular = Vec::new();
        let norm = feature_spectral_norm(&model, &mut singular).unwrap();
        let layer = model.encoder.lowdim_feature_layer().unwrap();
        let w = tensor_to_vec(layer.weight.val().detach());
        let [rows, cols] = layer.weight.val().dims();
        let (sigma, u, v) = power_iteration(&w, rows, cols, &mut Vec::new());
        assert!((tensor_to_vec(norm.clone().detach())[0] - sigma).abs() < 1e-5);
        let grads = GradientsParams::from_grads(norm.backward(), &model.encoder);
        let g = tensor_to_vec(grads.get::<2>(layer.weight.id).unwrap());
        for r in 0..rows {
            for c in 0..cols {
                assert!((g[r * cols + c] - u[r] * v[c]).abs() < 1e-4, "({r}, {c})");
            }
        }
    }

    #[test]
    fn the_penalty_bounds_the_feature_layers_spectral_norm() {
        // The same denoising steps with and without the penalty: with it, the feature layer's
        // spectral norm ends well below where it started and where it ends without.
        let device = Device::flex();
        let ad = device.clone().autodiff();
        let opts = crate::model::policy::tests::tiny(None);
        let mut data = Rng::new(2);
        let b = 16;
        let batch = PolicyBatch {
            obs: ObsInput::lowdim(tensor_from_vec(data.normals(b * 2), [b, 1, 2], &ad)),
            actions: tensor_from_vec(data.normals(b * 4).iter().map(|a| a.clamp(-1.0, 1.0)).collect(), [b, 4, 1], &ad),
            conditions: None,
            action_mask: None,
        };
        let train = |lambda: f32| {
            let model = crate::model::init::seeded_init(&device, 5, || DiffusionPolicy::new(&opts, &ad));
            let mut trainer = PolicyTrainer::from_model(opts.clone(), TrainOptions::default(), model);
            let mut two_rate = TwoRateStep::new(0.0);
            let (mut rng, mut singular) = (Rng::new(7), Vec::new());
            let before = tensor_to_vec(feature_spectral_norm(&trainer.model, &mut singular).unwrap().detach())[0];
            for _ in 0..60 {
                two_rate.step_adjusted(&mut trainer, &batch, 1e-3, 1e-3, &mut rng, |model, encoder, rest| {
                    rise_gradients(model, encoder, rest, 1.0, lambda, &mut singular).unwrap();
                });
            }
            let after = tensor_to_vec(feature_spectral_norm(&trainer.model, &mut singular).unwrap().detach())[0];
            (before, after)
        };
        let (before, free) = train(0.0);
        let (same_start, bounded) = train(10.0);
        assert_eq!(before, same_start);
        assert!(bounded < before - 0.1, "penalised: {before} -> {bounded}");
        assert!(bounded < free - 0.1, "penalised {bounded} vs free {free}");
    }

    #[test]
    fn weights_follow_the_advantage_and_are_clipped() {
        let s = Settings::default();
        assert!((advantage_weight(0.0, &s) - 1.0).abs() < 1e-6);
        assert!((advantage_weight(-1.0, &s) - (-1.0f32).exp()).abs() < 1e-6);
        assert_eq!(advantage_weight(10.0, &s), 100.0);
        let hot = Settings { beta: 10.0, ..Settings::default() };
        assert!((advantage_weight(10.0, &hot) - 1f32.exp()).abs() < 1e-5);
    }

    #[test]
    fn augmented_epochs_alternate_and_continue_where_they_stopped() {
        let pairs: Vec<Pair> = (0..5).map(|t| Pair { state: step(0, t), action: step(1, t) }).collect();
        let mut sampler = AlternatingSampler::new(pairs.clone());
        assert!(!sampler.is_augmented_epoch(0) && sampler.is_augmented_epoch(1) && !sampler.is_augmented_epoch(2));
        let mut rng = Rng::new(1);
        let first = sampler.take(3, &mut rng);
        let second = sampler.take(2, &mut rng);
        let mut all: Vec<Pair> = first.iter().chain(&second).copied().collect();
        all.sort();
        assert_eq!(all, pairs, "one pass over the borrowed pairs before any repeats");
        assert!(!AlternatingSampler::new(Vec::new()).is_augmented_epoch(1), "nothing borrowed: D only");
    }
}
