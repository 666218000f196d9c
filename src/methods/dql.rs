//! `dql` (Wang, Hunt and Zhou, "Diffusion Policies as an Expressive Policy Class for Offline
//! Reinforcement Learning", 2022; its code `agents/ql_diffusion.py`, class `Diffusion_QL`):
//! Diffusion-QL. The diffusion policy is trained with its denoising loss plus a term that
//! maximises Q of the chunks it samples, through the sampling chain.
//! - Critic: twin Q heads over the executed chunk (`model::critic`'s chunk critic: the
//!   observation encoder, the Q heads over `[z, A]` with Q's zeros-plus-mask input, and the
//!   target copy), trained *inside* post-training, one critic step before each actor step (the
//!   `critic` stage does not run). TD target `Y = R + (1 − d) γ^K min_j Q̄_j(s', â')` over the
//!   chunk's `K_t` steps with the dataset's terminals, the next chunk `â'` sampled (no gradient)
//!   from DQL's EMA actor; `L_Q = Σ_j E[(Q_j − Y)²]`; Polyak target update.
//! - Actor: `π_θ0` fine-tuned on all of `D` with `L = L_denoise + η · L_q`, where
//!   `L_q = −mean Q_i(s, â) / sg(mean |Q_k(s, â)|)` with `(i, k)` = (1, 2) or (2, 1) by a fair
//!   coin per step (DQL's code), and `â` sampled from the online policy by `[dql]
//!   gradient_steps` DDIM steps *with* gradients (DQL's reverse chain of T = 5 steps).
//! - Both gradients are clipped to a global norm (`[dql] grad_norm`, DQL's `clip_grad_norm_`).
//! - Run time: `N` chunks from the online actor (DQL samples `self.actor`), one of them drawn
//!   from `softmax(min_j Q̄_j / temperature)` of the target twin Q (DQL's `sample_action`).
//!
//! The posttrain output holds `policy/` (the evaluated weights are the online actor's), `critic/`
//! (DQL's Q, read by `evaluate`), `metrics.jsonl` (the actor loss per epoch) and `dql.json` (the
//! loss terms per epoch and what each part of a step took). `docs/methods.md` ("DQL") records
//! every choice.

use std::num::NonZeroU32;
use std::path::Path;
use std::time::Instant;

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::{AdamWConfig, GradientsParams, ModuleOptimizer};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::{PostTraining, Posttrain, Selection, TrainingData};
use crate::config::validate::Problem;
use crate::config::{Experiment, Method};
use crate::dataset::{RewardScheme, TdRules};
use crate::model::checkpoint::{load_critic, load_policy, save_critic, save_policy};
use crate::model::critic::{Critic, CriticBatch, CriticOptions, CriticTarget, CriticTrainer, CriticVariant, td_target};
use crate::model::diffusion::{NoiseSchedule, denoising_denominator, normal_tensor};
use crate::model::ema::{Ema, blend_into};
use crate::model::encoder::ObsInput;
use crate::model::policy::{DiffusionPolicy, PolicyBatch, PolicyOptions};
use crate::model::rng::Rng;
use crate::model::shard::{shard_ranges, sum_grads};
use crate::model::trainer::{PolicyTrainer, TrainOptions, adamw};
use crate::model::{Device, Tensor, seeded_init, tensor_from_vec, tensor_to_vec};
use crate::pipeline::learn::{self, CriticChunkScorer, cosine_lr};
use crate::runner::store::write_json;
use crate::runner::{StageError, StageKind};

/// `[dql]`: Diffusion-QL's own settings (read only when `actor.method = "dql"`). The defaults
/// are DQL's code's for its Franka Kitchen tasks (`kitchen-partial-v0`, `kitchen-mixed-v0`):
/// human teleoperation of a Franka arm with sparse task rewards, the closest of its tasks to
/// these (docs/methods.md, "DQL").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
#[schemars(rename = "Dql")]
pub struct Settings {
    /// Weight `η` of the Q term in the actor loss, ≥ 0 (DQL on Kitchen: 0.005; on Adroit pen
    /// 0.1–0.15, on the locomotion tasks 1.0).
    pub eta: f64,
    /// DDIM steps of the reverse chain that the actor's gradient flows through, also the steps
    /// of the EMA actor's next chunk in the TD target; at most `policy.diffusion_steps` (DQL:
    /// its whole chain of T = 5 steps).
    pub gradient_steps: NonZeroU32,
    /// Discount `γ` per control step, in (0, 1] (DQL: 0.99).
    pub discount: f64,
    /// Polyak rate `τ` of the target twin Q, in (0, 1] (DQL: 0.005).
    pub target_ema: f64,
    /// Learning rate of the twin Q's Adam, cosine-decayed to zero like the actor's (DQL: 3e-4,
    /// with `--lr_decay`).
    pub critic_learning_rate: f64,
    /// Global L2 norm the actor's and the critic's gradients are clipped to; 0 turns clipping
    /// off (DQL on Kitchen: 10).
    pub grad_norm: f64,
    /// Temperature of the run-time softmax over `min_j Q̄_j`, > 0 (DQL's `F.softmax(q_value)`
    /// has none: 1).
    pub temperature: f64,
}

impl Default for Settings {
    fn default() -> Self {
        Settings {
            eta: 0.005,
            gradient_steps: NonZeroU32::new(5).expect("positive"),
            discount: 0.99,
            target_ema: 0.005,
            critic_learning_rate: 3e-4,
            grad_norm: 10.0,
            temperature: 1.0,
        }
    }
}

impl Settings {
    pub fn is_default(&self) -> bool {
        *self == Settings::default()
    }
}

/// DQL's EMA actor (`agents/helpers.py` `EMA`, `Diffusion_QL.step_ema`): decay 0.995, blended
/// every 5 steps from step 1,000 on; before that it stays the initial actor (here `π_θ0`).
const EMA_DECAY: f64 = 0.995;
const EMA_START: u64 = 1000;
const EMA_EVERY: u64 = 5;

/// Seed domains of the stage's draws.
const CRITIC_INIT: u64 = 0xD91C;
const STEP_DRAWS: u64 = 0xD91_5EED;

pub struct Dql;

impl PostTraining for Dql {
    fn method(&self) -> Method {
        Method::Dql
    }

    fn data(&self) -> Option<TrainingData> {
        Some(TrainingData::All)
    }

    fn selection(&self) -> Selection {
        Selection::SoftmaxMinQ
    }

    fn problems(&self, exp: &Experiment) -> Vec<Problem> {
        let s = &exp.dql;
        let mut out = Vec::new();
        let mut push =
            |path, message: String, note: &str| out.push(Problem { path, message, note: Some(note.to_string()) });
        if !(s.eta.is_finite() && s.eta >= 0.0) {
            push("dql.eta", format!("`eta = {}` must be a number ≥ 0", s.eta), "DQL uses 0.005 on Kitchen");
        }
        let chain = s.gradient_steps.get();
        let diffusion = exp.policy.diffusion_steps.get();
        if chain > diffusion {
            push(
                "dql.gradient_steps",
                format!("`gradient_steps = {chain}` exceeds the policy's `diffusion_steps = {diffusion}`"),
                "DDIM takes at most one step per diffusion step; DQL uses 5",
            );
        }
        if !(s.discount > 0.0 && s.discount <= 1.0) {
            push("dql.discount", format!("`discount = {}` must lie in (0, 1]", s.discount), "DQL uses 0.99");
        }
        if !(s.target_ema > 0.0 && s.target_ema <= 1.0) {
            push("dql.target_ema", format!("`target_ema = {}` must lie in (0, 1]", s.target_ema), "DQL uses 0.005");
        }
        if !(s.critic_learning_rate.is_finite() && s.critic_learning_rate > 0.0) {
            push(
                "dql.critic_learning_rate",
                format!("`critic_learning_rate` must be a positive number, got {}", s.critic_learning_rate),
                "DQL uses 3e-4",
            );
        }
        if !(s.grad_norm.is_finite() && s.grad_norm >= 0.0) {
            push(
                "dql.grad_norm",
                format!("`grad_norm = {}` must be a number ≥ 0 (0: no clipping)", s.grad_norm),
                "DQL uses 10 on Kitchen",
            );
        }
        if !(s.temperature.is_finite() && s.temperature > 0.0) {
            push("dql.temperature", format!("`temperature = {}` must be positive", s.temperature), "DQL's is 1");
        }
        out
    }

    fn posttrain(&self, p: &Posttrain<'_>) -> Result<(), StageError> {
        posttrain(p)
    }
}

/// Where DQL's twin Q is saved in the posttrain output.
pub const CRITIC_DIR: &str = "critic";

/// The run-time scorer of a DQL posttrain output `dir`: its *target* twin Q's `min_j Q̄_j`
/// (DQL's `sample_action` scores with `critic_target.q_min`).
pub fn load_scorer(dir: &Path, device: &Device) -> Result<CriticChunkScorer, StageError> {
    let loaded = load_critic(&dir.join(CRITIC_DIR), device, None)?;
    let online = loaded.trainer.model.valid();
    let target = loaded.trainer.target.valid();
    // `Critic::score` reads the encoder and the Q heads only; the value head is never trained.
    let critic = Critic { encoder: target.encoder, q: target.q, value: online.value, dynamics: None };
    Ok(CriticChunkScorer { critic, opts: loaded.trainer.opts, norms: loaded.normalizers, device: device.clone() })
}

/// The loss terms and timings of one epoch, a line of `dql.json`'s `epochs`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct EpochRecord {
    pub epoch: u32,
    pub steps: u64,
    /// Means over the epoch's steps.
    pub critic_loss: f64,
    pub bc_loss: f64,
    pub q_loss: f64,
    pub target_q: f64,
    /// Wall seconds of the TD targets (the EMA actor's next chunks), of the critic's update and
    /// of the actor's step.
    pub target_seconds: f64,
    pub critic_seconds: f64,
    pub actor_seconds: f64,
    /// CPU seconds, summed over the actor step's shards, of the denoising loss's forward and
    /// backward and of the Q term's (the sampling chain with gradients, Q, backward).
    pub bc_shard_seconds: f64,
    pub chain_shard_seconds: f64,
}

/// `dql.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DqlRecord {
    pub settings: Settings,
    pub shards: usize,
    pub epochs: Vec<EpochRecord>,
}

/// The state of DQL's training: the actor (with its optimisers), DQL's EMA actor, the twin Q
/// and its target.
struct Learner {
    actor: PolicyTrainer,
    encoder_optim: ModuleOptimizer,
    /// DQL's EMA actor, on the inference device: the TD target's sampler.
    ema: DiffusionPolicy,
    critic: CriticTrainer,
    settings: Settings,
    /// Executed chunk `[start, start + H_a)` within the predicted horizon.
    action_start: usize,
    action_steps: usize,
    device: Device,
}

/// The loss terms of one step (for the metrics).
#[derive(Debug, Clone, Copy, Default)]
struct StepTerms {
    critic: f32,
    bc: f32,
    q: f32,
    target_q: f32,
    target_seconds: f64,
    critic_seconds: f64,
    actor_seconds: f64,
    bc_shard_seconds: f64,
    chain_shard_seconds: f64,
}

/// The actor's gradients of one step, before they are combined: the denoising loss's, the
/// Q term's numerator `−Σ_b Q_i(s_b, â_b) / B` and the (detached) denominator
/// `mean_b |Q_k(s_b, â_b)|`, so that the shards' parts add up to `∇(L_denoise + η L_q)`.
struct ActorParts {
    bc: GradientsParams,
    q: GradientsParams,
    bc_loss: f32,
    /// `Σ_b Q_i / B` and `Σ_b |Q_k| / B`.
    q_mean: f32,
    q_abs_mean: f32,
    bc_seconds: f64,
    chain_seconds: f64,
}

/// The reverse chain that `â` is sampled by: `gradient_steps` DDIM steps of the policy's
/// schedule, and the executed window `[start, start + len)` of the predicted horizon.
#[derive(Clone, Copy)]
struct Chain<'a> {
    schedule: &'a NoiseSchedule,
    steps: usize,
    start: usize,
    len: usize,
}

impl Chain<'_> {
    /// `â` `[B, H_a, D_a]`: the executed part of the chunks that `policy` samples from `noise`
    /// `[B, H_p, D_a]` (with gradients when `policy` is on an autodiff device).
    fn executed(&self, policy: &DiffusionPolicy, obs: &ObsInput, noise: Tensor<3>) -> Tensor<3> {
        let chunks = policy.sample_from_noise(obs, noise, self.steps, self.schedule, None);
        chunks.narrow(1, self.start, self.len)
    }
}

impl Learner {
    fn chain(&self) -> Chain<'_> {
        Chain {
            schedule: &self.actor.schedule,
            steps: self.settings.gradient_steps.get() as usize,
            start: self.action_start,
            len: self.action_steps,
        }
    }

    /// The TD targets `Y = R + (1 − d) γ^K min_j Q̄_j(s_{t+K}, â')` of `batch` `[B]`, `â'` the
    /// EMA actor's chunk at `s_{t+K}` from `noise` `[B, H_p, D_a]`; no gradient.
    fn td_targets(&self, batch: &CriticBatch, noise: Tensor<3>) -> Tensor<1> {
        let ad = batch.actions.device();
        let b = batch.reward.len();
        let next_obs = batch.next_obs.to_device(&self.device);
        let next = self.chain().executed(&self.ema, &next_obs, noise).to_device(&ad);
        let target: &CriticTarget = &self.critic.target;
        let z_next = target.encoder.forward(&batch.next_obs, None);
        let q_next = target.q.min(z_next, Critic::q_input(next, None, self.action_steps)).detach();
        let discount: Vec<f32> = batch.k.iter().map(|&k| self.settings.discount.powi(k as i32) as f32).collect();
        td_target(
            tensor_from_vec(batch.reward.clone(), [b], &ad),
            tensor_from_vec(batch.done.clone(), [b], &ad),
            tensor_from_vec(discount, [b], &ad),
            q_next,
        )
        .detach()
    }

    /// One critic step on `L_Q = Σ_j E[(Q_j(s, A) − Y)²]`, the gradient clipped to
    /// `grad_norm`; returns `L_Q`.
    fn critic_step(&mut self, batch: &CriticBatch, y: Tensor<1>, lr: f64) -> f32 {
        let slots = self.action_steps;
        let model = &self.critic.model;
        let z = model.encoder.forward(&batch.obs, None);
        let input = Critic::q_input(batch.actions.clone(), Some(batch.action_valid.clone()), slots);
        let (q1, q2) = model.q.forward(z, input);
        let loss = (q1 - y.clone()).square().mean() + (q2 - y).square().mean();
        let value = tensor_to_vec(loss.clone().detach())[0];
        let grads = GradientsParams::from_grads(loss.backward(), model);
        let grads = clip(model, grads, self.settings.grad_norm);
        self.critic.model = self.critic.optim.step(lr, self.critic.model.clone(), grads);
        self.critic.steps += 1;
        value
    }

    /// The actor's gradient parts over `shards` data-parallel shards: each shard computes its
    /// rows' denoising loss (over the whole batch's count) and its rows' Q term (the chain with
    /// gradients through the online policy, Q of the online critic), and backpropagates both;
    /// the denominator of the Q term needs every row, so the parts are combined afterwards
    /// ([`combine`]). `use_q1`: the coin flip of which head is maximised.
    #[allow(clippy::too_many_arguments, reason = "one step's inputs, each used once")]
    fn actor_parts(
        &self,
        batch: &PolicyBatch,
        critic_obs: &ObsInput,
        noise: Tensor<3>,
        use_q1: bool,
        shards: usize,
        rng: &mut Rng,
    ) -> ActorParts {
        use rayon::prelude::*;
        let policy = &self.actor.model;
        let schedule = &self.actor.schedule;
        let draws = policy.draw(batch, schedule, rng);
        let denominator = denoising_denominator(batch.actions.dims(), batch.action_mask.as_ref());
        let b = batch.actions.dims()[0];
        let h_o = batch.obs.obs_horizon();
        // The critic only passes gradients on to the chunk: its parameters take none.
        let critic = self.critic.model.clone().no_grad();
        let device = policy.device();
        let (chain, slots) = (self.chain(), self.action_steps);
        let run = |(start, len): (usize, usize)| {
            let fork = policy.clone().fork(&device);
            let part = batch.rows(start, len);
            let started = Instant::now();
            let bc = fork.loss_part(&part, schedule, &draws.rows(start, len, h_o), denominator);
            let bc_loss = tensor_to_vec(bc.clone().detach())[0];
            let bc_grads = GradientsParams::from_grads(bc.backward(), &fork);
            let bc_seconds = started.elapsed().as_secs_f64();

            let started = Instant::now();
            let a_hat = chain.executed(&fork, &part.obs, noise.clone().narrow(0, start, len));
            let z = critic.encoder.forward(&critic_obs.rows(start, len), None);
            let (q1, q2) = critic.q.forward(z, Critic::q_input(a_hat, None, slots));
            let (maximised, other) = if use_q1 { (q1, q2) } else { (q2, q1) };
            let numerator = maximised.sum().div_scalar(b as f64).neg();
            let q_mean = -tensor_to_vec(numerator.clone().detach())[0];
            let q_abs = tensor_to_vec(other.abs().sum().detach())[0] / b as f32;
            let q_grads = GradientsParams::from_grads(numerator.backward(), &fork);
            let chain_seconds = started.elapsed().as_secs_f64();
            (bc_grads, q_grads, bc_loss, q_mean, q_abs, bc_seconds, chain_seconds)
        };
        let ranges = shard_ranges(b, shards);
        let parts: Vec<_> =
            if ranges.len() == 1 { vec![run(ranges[0])] } else { ranges.par_iter().map(|&r| run(r)).collect() };
        let mut out = ActorParts {
            bc: GradientsParams::new(),
            q: GradientsParams::new(),
            bc_loss: 0.0,
            q_mean: 0.0,
            q_abs_mean: 0.0,
            bc_seconds: 0.0,
            chain_seconds: 0.0,
        };
        let (mut bc, mut q) = (Vec::new(), Vec::new());
        for (g_bc, g_q, l, qm, qa, s_bc, s_chain) in parts {
            bc.push(g_bc);
            q.push(g_q);
            out.bc_loss += l;
            out.q_mean += qm;
            out.q_abs_mean += qa;
            out.bc_seconds += s_bc;
            out.chain_seconds += s_chain;
        }
        out.bc = sum_grads(policy, bc);
        out.q = sum_grads(policy, q);
        out
    }

    /// One DQL step on a batch: the TD targets from the EMA actor, the critic's update, the
    /// actor's (the paper's two learning rates, cosine-decayed), DQL's EMA, the Polyak target.
    #[allow(clippy::too_many_arguments, reason = "one step's inputs, each used once")]
    fn step(
        &mut self,
        policy_batch: &PolicyBatch,
        critic_batch: &CriticBatch,
        lrs: [f64; 3],
        shards: usize,
        rng: &mut Rng,
    ) -> StepTerms {
        let [actor_lr, encoder_lr, critic_lr] = lrs;
        let (b, h_p, d_a) = (policy_batch.actions.dims()[0], self.actor.opts.horizon, self.actor.opts.action_dim);
        let mut terms = StepTerms::default();

        let started = Instant::now();
        let next_noise = normal_tensor(rng, [b, h_p, d_a], &self.device);
        let y = self.td_targets(critic_batch, next_noise);
        terms.target_q = tensor_to_vec(y.clone().mean())[0];
        terms.target_seconds = started.elapsed().as_secs_f64();

        let started = Instant::now();
        terms.critic = self.critic_step(critic_batch, y, critic_lr);
        terms.critic_seconds = started.elapsed().as_secs_f64();

        let started = Instant::now();
        let noise = normal_tensor(rng, [b, h_p, d_a], &policy_batch.actions.device());
        let use_q1 = rng.uniform() > 0.5;
        let parts = self.actor_parts(policy_batch, &critic_batch.obs, noise, use_q1, shards, rng);
        let denominator = parts.q_abs_mean.max(f32::MIN_POSITIVE) as f64;
        let eta = self.settings.eta;
        let policy = &self.actor.model;
        let mut total = combine(policy, vec![(parts.bc, 1.0), (parts.q, eta / denominator)]);
        total = clip(policy, total, self.settings.grad_norm);
        // The paper's two learning rates: the encoder's gradients go to their own optimiser.
        let (encoder_grads, rest) = split(&policy.encoder, total);
        let model = self.actor.optim.step(actor_lr, self.actor.model.clone(), rest);
        self.actor.model = self.encoder_optim.step(encoder_lr, model, encoder_grads);
        self.actor.steps += 1;
        terms.bc = parts.bc_loss;
        terms.q = -(parts.q_mean as f64 / denominator) as f32;
        terms.actor_seconds = started.elapsed().as_secs_f64();
        terms.bc_shard_seconds = parts.bc_seconds;
        terms.chain_shard_seconds = parts.chain_seconds;

        // DQL steps its EMA before counting the step (`step_ema` sees `self.step` of this step).
        let step = self.actor.steps - 1;
        if step.is_multiple_of(EMA_EVERY) && step >= EMA_START {
            let ema = self.ema.clone();
            self.ema = blend_into(ema, &self.actor.model, EMA_DECAY);
        }
        let target = self.critic.target.clone();
        self.critic.target = blend_into(target, &self.critic.model.target(), 1.0 - self.settings.target_ema);
        terms
    }
}

/// Takes the gradients of `module`'s parameters out of `sources`, each times its scale, and
/// sums them parameter by parameter; returns the sum and what is left of the sources.
fn gather<M: Module>(
    module: &M,
    sources: Vec<(GradientsParams, f64)>,
) -> (GradientsParams, Vec<(GradientsParams, f64)>) {
    struct Gather {
        sources: Vec<(GradientsParams, f64)>,
        out: GradientsParams,
    }
    impl ModuleVisitor for Gather {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let mut sum: Option<Tensor<D>> = None;
            for (grads, scale) in &mut self.sources {
                if let Some(g) = grads.remove::<D>(param.id) {
                    let g = if *scale == 1.0 { g } else { g.mul_scalar(*scale) };
                    sum = Some(match sum {
                        Some(s) => s + g,
                        None => g,
                    });
                }
            }
            if let Some(s) = sum {
                self.out.register(param.id, s);
            }
        }
    }
    let mut g = Gather { sources, out: GradientsParams::new() };
    module.visit(&mut g);
    (g.out, g.sources)
}

/// `Σ_i scale_i · g_i` over `module`'s parameters.
fn combine<M: Module>(module: &M, sources: Vec<(GradientsParams, f64)>) -> GradientsParams {
    gather(module, sources).0
}

/// Splits `grads` into those of `inner`'s parameters and the others.
fn split<M: Module>(inner: &M, grads: GradientsParams) -> (GradientsParams, GradientsParams) {
    let (inner_grads, mut rest) = gather(inner, vec![(grads, 1.0)]);
    (inner_grads, rest.pop().map(|(g, _)| g).unwrap_or_default())
}

/// `grads` scaled so that their global L2 norm is at most `max_norm` (torch's
/// `clip_grad_norm_`: factor `max_norm / (norm + 1e-6)` when it is below 1); 0 leaves them.
fn clip<M: Module>(module: &M, grads: GradientsParams, max_norm: f64) -> GradientsParams {
    if max_norm <= 0.0 {
        return grads;
    }
    let norm = global_norm(module, &grads);
    let factor = max_norm / (norm + 1e-6);
    if factor >= 1.0 { grads } else { combine(module, vec![(grads, factor)]) }
}

/// `sqrt(Σ_p ‖g_p‖²)` over `module`'s parameters that have a gradient, summed in visiting order.
fn global_norm<M: Module>(module: &M, grads: &GradientsParams) -> f64 {
    struct Norm<'a> {
        grads: &'a GradientsParams,
        sum: f64,
    }
    impl ModuleVisitor for Norm<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Some(g) = self.grads.get::<D>(param.id) {
                self.sum += tensor_to_vec(g.square().sum())[0] as f64;
            }
        }
    }
    let mut n = Norm { grads, sum: 0.0 };
    module.visit(&mut n);
    n.sum.sqrt()
}

/// The twin Q's options: the chunk critic over the policy's observation encoder's shape, the
/// executed chunk, `[dql]`'s discount, Polyak rate and learning rate, no weight decay (DQL's
/// `torch.optim.Adam`).
fn critic_options(policy: &PolicyOptions, s: &Settings) -> CriticOptions {
    let mut opts =
        CriticOptions::new(CriticVariant::Chunk, policy.encoder.clone(), policy.action_dim, policy.action_steps);
    opts.gamma = s.discount;
    opts.target_ema = s.target_ema;
    opts.lr = s.critic_learning_rate;
    opts.weight_decay = 0.0;
    opts
}

/// torch's `Adam` defaults (betas 0.9, 0.999, eps 1e-8), as DQL's critic optimiser; AdamW with
/// no weight decay is Adam.
fn torch_adam() -> ModuleOptimizer {
    AdamWConfig::new().with_beta_1(0.9).with_beta_2(0.999).with_epsilon(1e-8).with_weight_decay(0.0).init()
}

/// DQL's post-training: reads `π_θ0` from the pretrain output, trains actor and twin Q together
/// on `p.episodes`, writes `policy/`, `critic/`, `metrics.jsonl` and `dql.json`.
fn posttrain(p: &Posttrain<'_>) -> Result<(), StageError> {
    let exp = p.experiment();
    let (exec, device) = (p.exec, &p.exec.device);
    let settings = exp.dql.clone();
    let data = crate::pipeline::chunk_dataset(exp, &p.episodes)?;
    let refs = data.step_refs(|_| true);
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
    let ema = loaded.trainer.ema.model;
    let actor = PolicyTrainer::from_model(opts.clone(), train, ema.clone());
    let copts = critic_options(&opts, &settings);
    let ad = device.clone().autodiff();
    let critic_model = seeded_init(device, exp.seed ^ CRITIC_INIT, || Critic::new(&copts, &ad));
    let mut critic = CriticTrainer::from_model(copts.clone(), critic_model);
    critic.optim = torch_adam();
    let mut learner = Learner {
        actor,
        encoder_optim: adamw(exp.pretrain.weight_decay as f32),
        ema,
        critic,
        settings: settings.clone(),
        action_start: opts.action_start(),
        action_steps: opts.action_steps,
        device: device.clone(),
    };
    let epochs = exp.actor.epochs.get();
    let batch = exp.actor.batch_size.get() as usize;
    let total = epochs as u64 * refs.len().div_ceil(batch) as u64;
    let mut rng = Rng::new(exp.seed ^ STEP_DRAWS);
    let mut record = DqlRecord { settings: settings.clone(), shards: exec.train_shards, epochs: Vec::new() };
    let mut epoch = EpochRecord::default();
    let steps_per_epoch = refs.len().div_ceil(batch) as u64;
    exec.train_epochs(
        "posttrain",
        epochs,
        &refs,
        batch,
        &mut rng,
        &p.ctx.output_dir.join("metrics.jsonl"),
        |chunk, rng| {
            let pb = learn::policy_batch(&data, chunk, &learner.actor.opts, &norms, None, &ad);
            // Terminals and rewards as the chunk critic's defaults: a failure that hits `T_max`
            // ends its episode, the sparse terminal reward.
            let rules = TdRules { timeout_is_terminal: true, rewards: RewardScheme::Terminal };
            let cb = learn::critic_batch(&data, chunk, &learner.critic.opts, &norms, rules, rng, &ad);
            let step = learner.actor.steps;
            let lrs = [
                cosine_lr(exp.actor.learning_rate, step, total),
                cosine_lr(exp.actor.encoder_learning_rate, step, total),
                cosine_lr(settings.critic_learning_rate, step, total),
            ];
            let t = learner.step(&pb, &cb, lrs, exec.train_shards, rng);
            accumulate(&mut epoch, &t);
            if epoch.steps == steps_per_epoch {
                record.epochs.push(finish(std::mem::take(&mut epoch), record.epochs.len() as u32));
            }
            ((t.bc + eta_times(&settings, t.q)) as f64, None)
        },
    )?;
    // DQL evaluates its online actor (`sample_action` samples `self.actor`): the checkpoint's
    // evaluated weights (its EMA slot, which `evaluate` loads) are the online ones.
    learner.actor.ema = Ema::new(&learner.actor.model, learner.actor.train.ema.clone());
    save_policy(&p.ctx.output_dir.join("policy"), &learner.actor, &norms)?;
    save_critic(&p.ctx.output_dir.join(CRITIC_DIR), &learner.critic, &norms)?;
    write_json(&p.ctx.output_dir.join("dql.json"), &record)?;
    Ok(())
}

fn eta_times(s: &Settings, q: f32) -> f32 {
    (s.eta * q as f64) as f32
}

fn accumulate(e: &mut EpochRecord, t: &StepTerms) {
    e.steps += 1;
    e.critic_loss += t.critic as f64;
    e.bc_loss += t.bc as f64;
    e.q_loss += t.q as f64;
    e.target_q += t.target_q as f64;
    e.target_seconds += t.target_seconds;
    e.critic_seconds += t.critic_seconds;
    e.actor_seconds += t.actor_seconds;
    e.bc_shard_seconds += t.bc_shard_seconds;
    e.chain_shard_seconds += t.chain_shard_seconds;
}

/// The epoch's sums turned into means (the losses; the seconds stay totals).
fn finish(mut e: EpochRecord, epoch: u32) -> EpochRecord {
    let n = e.steps.max(1) as f64;
    e.epoch = epoch;
    e.critic_loss /= n;
    e.bc_loss /= n;
    e.q_loss /= n;
    e.target_q /= n;
    e
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use super::*;
    use crate::config::ExperimentFile;
    use crate::episode::{EPISODE_SCHEMA_VERSION, Episode, EpisodeMeta, Observation, Outcome, Source};
    use crate::model::policy::tests::tiny;
    use crate::pipeline::PaclExecutor;
    use crate::pipeline::learn::fit_normalizers;
    use crate::runner::{StageContext, stages_of};

    fn tiny_critic(opts: &PolicyOptions) -> CriticOptions {
        let mut c = critic_options(opts, &Settings::default());
        c.latent_dim = 8;
        c.hidden_dim = 16;
        c
    }

    /// A learner over the tiny policy: actor from `actor_seed`, EMA actor from `ema_seed`.
    fn learner(actor_seed: u64, ema_seed: u64, settings: Settings) -> Learner {
        let device = Device::flex();
        let ad = device.clone().autodiff();
        let opts = tiny(None);
        let actor = seeded_init(&device, actor_seed, || DiffusionPolicy::new(&opts, &ad));
        let ema = seeded_init(&device, ema_seed, || DiffusionPolicy::new(&opts, &device));
        let copts = tiny_critic(&opts);
        let critic = seeded_init(&device, 7, || Critic::new(&copts, &ad));
        Learner {
            actor: PolicyTrainer::from_model(opts.clone(), TrainOptions::default(), actor),
            encoder_optim: adamw(0.0),
            ema,
            critic: CriticTrainer::from_model(copts, critic),
            settings,
            action_start: opts.action_start(),
            action_steps: opts.action_steps,
            device,
        }
    }

    fn obs(rows: Vec<f32>, device: &Device) -> ObsInput {
        let b = rows.len() / 2;
        ObsInput::lowdim(tensor_from_vec(rows, [b, 1, 2], device))
    }

    fn q1_of_sample(l: &Learner, o: &ObsInput, noise: &Tensor<3>) -> f32 {
        let critic = l.critic.model.valid();
        let policy = l.actor.model.valid();
        let o = o.to_device(&l.device);
        let a = l.chain().executed(&policy, &o, noise.clone().to_device(&l.device));
        let (q1, _) = critic.q.forward(critic.encoder.forward(&o, None), Critic::q_input(a, None, l.action_steps));
        tensor_to_vec(q1.mean())[0]
    }

    #[test]
    fn the_q_term_moves_the_sampled_chunk_towards_higher_q() {
        let settings = Settings { gradient_steps: NonZeroU32::new(3).unwrap(), ..Settings::default() };
        let mut l = learner(1, 1, settings);
        let ad = l.device.clone().autodiff();
        let b = 6;
        let mut data = Rng::new(3);
        let o = obs(data.normals(b * 2).iter().map(|v| v.clamp(-1.0, 1.0)).collect(), &ad);
        let batch = PolicyBatch {
            obs: o.clone(),
            actions: tensor_from_vec(data.normals(b * 4).iter().map(|v| v.clamp(-1.0, 1.0)).collect(), [b, 4, 1], &ad),
            conditions: None,
            action_mask: None,
        };
        let noise = normal_tensor(&mut data, [b, 4, 1], &ad);
        let parts = l.actor_parts(&batch, &o, noise.clone(), true, 1, &mut Rng::new(5));
        assert!(parts.q_abs_mean > 0.0);
        // The sharded parts add up to the single pass's.
        let sharded = l.actor_parts(&batch, &o, noise.clone(), true, 3, &mut Rng::new(5));
        assert!((sharded.q_mean - parts.q_mean).abs() < 1e-5 && (sharded.bc_loss - parts.bc_loss).abs() < 1e-5);
        let policy = l.actor.model.clone();
        let (n1, n3) = (global_norm(&policy, &parts.q), global_norm(&policy, &sharded.q));
        assert!(n1 > 0.0 && (n1 - n3).abs() < 1e-4 * n1, "{n1} vs {n3}");

        // A small plain gradient step on the Q term alone: Q1 of the chunk sampled from the same
        // noise goes up; a step the other way brings it down.
        let before = q1_of_sample(&l, &o, &noise);
        let mut sgd = burn::optim::SgdConfig::new().init();
        let lr = 0.02;
        let q_grads = |l: &Learner| l.actor_parts(&batch, &o, noise.clone(), true, 1, &mut Rng::new(5)).q;
        let up = sgd.step(lr, policy.clone(), q_grads(&l));
        let down = sgd.step(-lr, policy, q_grads(&l));
        l.actor.model = up;
        let after_up = q1_of_sample(&l, &o, &noise);
        l.actor.model = down;
        let after_down = q1_of_sample(&l, &o, &noise);
        assert!(after_up > before && after_down < before, "Q1: {before} → up {after_up}, down {after_down}");
    }

    #[test]
    fn the_td_target_samples_the_next_chunk_from_the_ema_actor() {
        let l = learner(1, 2, Settings { gradient_steps: NonZeroU32::new(2).unwrap(), ..Settings::default() });
        let ad = l.device.clone().autodiff();
        let b = 3;
        let mut data = Rng::new(8);
        let next = obs(data.normals(b * 2), &ad);
        let batch = CriticBatch {
            obs: obs(data.normals(b * 2), &ad),
            actions: tensor_from_vec(data.normals(b * 2), [b, 2, 1], &ad),
            action_valid: Tensor::ones([b, 2], &ad),
            reward: vec![0.0, 0.5, 1.0],
            k: vec![2, 2, 1],
            done: vec![0.0, 0.0, 1.0],
            next_obs: next.clone(),
            dyn_obs: None,
            h: vec![1; b],
        };
        let noise = normal_tensor(&mut data, [b, 4, 1], &l.device);
        let y = tensor_to_vec(l.td_targets(&batch, noise.clone()));
        // By hand, with a given sampler of the next chunk.
        let target = l.critic.target.clone();
        let by_hand = |sampler: &DiffusionPolicy| -> Vec<f32> {
            let a = l.chain().executed(sampler, &next.to_device(&l.device), noise.clone());
            let q = tensor_to_vec(
                target.q.min(target.encoder.forward(&next, None), Critic::q_input(a.to_device(&ad), None, 2)),
            );
            (0..b).map(|i| batch.reward[i] + (1.0 - batch.done[i]) * 0.99f32.powi(batch.k[i] as i32) * q[i]).collect()
        };
        let with_ema = by_hand(&l.ema);
        let with_online = by_hand(&l.actor.model.valid());
        for i in 0..b {
            assert!((y[i] - with_ema[i]).abs() < 1e-5, "{y:?} vs {with_ema:?}");
        }
        assert_eq!(y[2], 1.0, "a terminal chunk's target is its reward");
        assert!((0..2).all(|i| (with_online[i] - with_ema[i]).abs() > 1e-4), "{with_online:?} vs {with_ema:?}");
    }

    fn episode(id: u64, source: Source, outcome: Outcome, len: usize, rng: &mut Rng) -> Episode {
        let at = |x: f32| {
            let mut o = Observation::default();
            o.low_dim.insert("x".into(), vec![x, -x]);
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
        let mut e = Episode::new(meta, 1, &at(0.0));
        for t in 0..len {
            e.push(&at(t as f32 * 0.1), &[rng.normal().clamp(-1.0, 1.0)]);
        }
        e.outcome = outcome;
        e
    }

    #[test]
    fn a_tiny_dql_posttrain_is_deterministic_per_seed() {
        let toml = "name = \"t\"\ntask = \"lift\"\n[policy]\nobs_keys = [\"x\"]\n\
                    [actor]\nmethod = \"dql\"\nepochs = 2\nbatch_size = 8\n[dql]\ngradient_steps = 2";
        let exp = Experiment::resolve(&toml::from_str::<ExperimentFile>(toml).unwrap(), 0);
        let stages = stages_of(&exp);
        let stage = stages.iter().find(|s| s.kind == StageKind::Posttrain).unwrap();
        let root = std::env::temp_dir().join(format!("pacl-dql-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let mut rng = Rng::new(1);
        let episodes = vec![
            episode(0, Source::Human, Outcome::Success, 9, &mut rng),
            episode(1, Source::Rollout, Outcome::Success, 7, &mut rng),
            episode(2, Source::Rollout, Outcome::Failure, 8, &mut rng),
        ];
        let device = Device::flex();
        let data = crate::dataset::ChunkDataset::from_episodes(&episodes, exp.policy.obs_keys()).unwrap();
        let pretrain = root.join("pretrain");
        let trainer = PolicyTrainer::from_model(
            tiny(None),
            TrainOptions::default(),
            seeded_init(&device, 3, || DiffusionPolicy::new(&tiny(None), &device.clone().autodiff())),
        );
        save_policy(&pretrain.join("policy"), &trainer, &fit_normalizers(&data)).unwrap();
        let inputs = BTreeMap::from([(StageKind::Pretrain, pretrain.clone())]);
        let exec = PaclExecutor { progress: false, ..PaclExecutor::new(1) }.with_train_shards(2);
        let run = |name: &str| {
            let out = root.join(name);
            std::fs::create_dir_all(&out).unwrap();
            let ctx = StageContext { experiment: &exp, stage, output_dir: &out, inputs: &inputs, partial_dir: None };
            Dql.posttrain(&Posttrain { exec: &exec, ctx: &ctx, episodes: episodes.clone() }).unwrap();
            out
        };
        let (a, b) = (run("a"), run("b"));
        let bytes = |dir: &Path, file: &str| std::fs::read(dir.join(file)).unwrap();
        for file in ["policy/model.bpk", "policy/ema.bpk", "critic/model.bpk", "critic/target.bpk"] {
            assert_eq!(bytes(&a, file), bytes(&b, file), "{file}");
        }
        assert_ne!(bytes(&a, "policy/model.bpk"), bytes(&pretrain, "policy/ema.bpk"), "post-training moved the actor");
        let record: DqlRecord = serde_json::from_slice(&bytes(&a, "dql.json")).unwrap();
        assert_eq!(record.epochs.len(), 2);
        assert!(record.epochs.iter().all(|e| e.steps == 3 && e.critic_loss.is_finite() && e.chain_shard_seconds > 0.0));
        // The saved Q scores candidates at run time.
        let scorer = load_scorer(&a, &device).unwrap();
        let scores = crate::rollout::ChunkScorer::score(
            &scorer,
            &crate::rollout::ObsWindows { states: vec![0.1, -0.1], images: Vec::new() },
            1,
            3,
            &[0.0; 6],
        );
        assert_eq!(scores.len(), 3);
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn settings_are_refused_where_they_cannot_run() {
        let problems = |extra: &str| {
            let toml = format!("name = \"t\"\ntask = \"lift\"\n[actor]\nmethod = \"dql\"\n{extra}");
            let exp = Experiment::resolve(&toml::from_str::<ExperimentFile>(&toml).unwrap(), 0);
            Dql.problems(&exp).into_iter().map(|p| p.path).collect::<Vec<_>>()
        };
        assert!(problems("").is_empty());
        assert_eq!(problems("[policy]\ndiffusion_steps = 4\n[dql]\ngradient_steps = 5"), ["dql.gradient_steps"]);
        assert_eq!(
            problems(
                "[dql]\neta = -1.0\ndiscount = 0.0\ntarget_ema = 2.0\ncritic_learning_rate = 0.0\ngrad_norm = -1.0\ntemperature = 0.0"
            ),
            [
                "dql.eta",
                "dql.discount",
                "dql.target_ema",
                "dql.critic_learning_rate",
                "dql.grad_norm",
                "dql.temperature"
            ]
        );
    }

    #[test]
    fn clipping_bounds_the_global_norm() {
        let device = Device::flex().autodiff();
        let model = burn::nn::LinearConfig::new(3, 2).init(&device);
        let x = tensor_from_vec(vec![10.0, -20.0, 30.0], [1, 3], &device);
        let grads = GradientsParams::from_grads(model.forward(x).sum().backward(), &model);
        let norm = global_norm(&model, &grads);
        assert!(norm > 5.0, "{norm}");
        let clipped = clip(&model, grads, 1.0);
        assert!((global_norm(&model, &clipped) - 1.0).abs() < 1e-4);
        let kept = clip(&model, clipped, 5.0);
        assert!((global_norm(&model, &kept) - 1.0).abs() < 1e-4, "below the bound: unchanged");
    }
}
