//! The predictive action-chunk critic (SPEC "The predictive action-chunk critic", paper §III-B):
//! its own observation encoder `z = f_ξ(o)`, a value head `V_ψ(z)`, twin Q heads `Q_φj(z, A)`
//! over the action chunk (or over one action), an EMA target copy of encoder and Q heads, the
//! expectile value loss, the chunk TD target with `K_t` truncation and terminals, and the latent
//! dynamics predictor `F_η(z, Ã^{(h)}, h)` with prefix masking and a horizon embedding. Both Q
//! and `F_η` see actions as zeros plus a mask channel ([`zeros_plus_mask`]): Q's mask hides the
//! padding past an episode's end, `F_η`'s the actions after the first `h`.
//!
//! The four variants of the paper's "critic design" table come from one code path: the variant
//! only chooses how many actions Q sees (`H_a` or 1), the TD horizon (chunk or one step) and
//! whether, and with which `h`, the dynamics loss is on.

use burn::module::Module;
use burn::nn::{Embedding, EmbeddingConfig, Linear, LinearConfig};
use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor};

use super::ema::blend_into;
use super::encoder::{EncoderOptions, ObsEncoder, ObsInput};
use super::layers::Mlp;
use super::rng::Rng;
use super::{tensor_from_vec, tensor_to_vec};

/// `critic.variant`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CriticVariant {
    OneStep,
    PredictiveOneStep,
    Chunk,
    Pacl,
}

impl CriticVariant {
    /// Whether Q sees the whole chunk and the TD target spans `K_t` steps.
    pub fn is_chunked(self) -> bool {
        matches!(self, Self::Chunk | Self::Pacl)
    }

    pub fn has_dynamics(self) -> bool {
        matches!(self, Self::PredictiveOneStep | Self::Pacl)
    }
}

/// Options of the critic (plain struct; the experiment schema maps onto it).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CriticOptions {
    pub variant: CriticVariant,
    pub encoder: EncoderOptions,
    pub latent_dim: usize,
    pub hidden_dim: usize,
    pub action_dim: usize,
    /// Executed chunk length `H_a`.
    pub chunk: usize,
    pub horizon_embed_dim: usize,
    pub gamma: f64,
    pub expectile: f64,
    pub lambda_v: f64,
    pub lambda_dyn: f64,
    /// Polyak rate of the target networks.
    pub target_ema: f64,
    pub lr: f64,
    pub weight_decay: f32,
}

impl CriticOptions {
    pub fn new(variant: CriticVariant, encoder: EncoderOptions, action_dim: usize, chunk: usize) -> Self {
        Self {
            variant,
            encoder,
            latent_dim: 64,
            hidden_dim: 256,
            action_dim,
            chunk,
            horizon_embed_dim: 16,
            gamma: 0.99,
            expectile: 0.9,
            lambda_v: 1.0,
            lambda_dyn: 0.5,
            target_ema: 0.005,
            lr: 3e-4,
            weight_decay: 1e-6,
        }
    }

    /// Actions Q (and the dynamics predictor) see: `H_a` for the chunked variants, else 1.
    pub fn action_slots(&self) -> usize {
        if self.variant.is_chunked() { self.chunk } else { 1 }
    }

    /// Steps one TD backup spans at most (`H_a` or 1): the `horizon` of the chunk TD target that
    /// the pipeline reads with `ChunkDataset::chunk_target`.
    pub fn td_horizon(&self) -> usize {
        self.action_slots()
    }

    /// Draws the dynamics horizon `h`: `U{1..K_t}` for `pacl`, 1 for `predictive-one-step`.
    pub fn sample_h(&self, k: usize, rng: &mut Rng) -> usize {
        match self.variant {
            CriticVariant::Pacl => 1 + rng.below(k.max(1)),
            _ => 1,
        }
    }
}

/// Expectile loss `L_τ(u) = |τ − 1(u < 0)| u²`, averaged.
pub fn expectile_loss(u: Tensor<1>, tau: f64) -> Tensor<1> {
    let negative = u.clone().lower_elem(0.0);
    let weight = u.ones_like().mul_scalar(tau).mask_fill(negative, 1.0 - tau);
    (weight * u.square()).mean()
}

/// `Y = R + (1 − d) γ^K V(z_{t+K})`, all `[B]`.
pub fn td_target(reward: Tensor<1>, done: Tensor<1>, discount: Tensor<1>, next_value: Tensor<1>) -> Tensor<1> {
    reward + (done.neg().add_scalar(1.0)) * discount * next_value
}

/// Actions `[B, slots, D_a]` and flags `[B, slots, 1]` (1 kept, 0 masked) →
/// `[B, slots, D_a + 1]`: each action times its flag, then the flag, so that a masked action
/// cannot be confused with a zero action (SPEC "The predictive action-chunk critic").
pub fn zeros_plus_mask(actions: Tensor<3>, keep: Tensor<3>) -> Tensor<3> {
    Tensor::cat(vec![actions * keep.clone(), keep], 2)
}

/// `f_ξ`: observation encoder and a projection to the latent `z`.
#[derive(Module, Debug)]
pub struct CriticEncoder {
    obs: ObsEncoder,
    project: Linear,
}

impl CriticEncoder {
    fn new(opts: &CriticOptions, device: &Device) -> Self {
        Self {
            obs: ObsEncoder::new(&opts.encoder, device),
            project: LinearConfig::new(opts.encoder.feature_dim(), opts.latent_dim).init(device),
        }
    }

    // -> [B, Z]
    pub fn forward(&self, obs: &ObsInput, rng: Option<&mut Rng>) -> Tensor<2> {
        self.project.forward(self.obs.forward(obs, rng))
    }
}

/// The twin Q heads over `[z, flatten(A)]`, `A` as [`Critic::q_input`] builds it.
#[derive(Module, Debug)]
pub struct TwinQ {
    q1: Mlp,
    q2: Mlp,
}

impl TwinQ {
    // z: [B, Z], actions: [B, slots, D_a + 1] (zeros plus mask) -> ([B], [B])
    pub fn forward(&self, z: Tensor<2>, actions: Tensor<3>) -> (Tensor<1>, Tensor<1>) {
        let [b, s, d] = actions.dims();
        let x = Tensor::cat(vec![z, actions.reshape([b, s * d])], 1);
        let q1 = self.q1.forward(x.clone()).reshape([b]);
        let q2 = self.q2.forward(x).reshape([b]);
        (q1, q2)
    }

    pub fn min(&self, z: Tensor<2>, actions: Tensor<3>) -> Tensor<1> {
        let (q1, q2) = self.forward(z, actions);
        q1.min_pair(q2)
    }
}

/// `F_η(z, Ã^{(h)}, h)`: predicts the latent change `Δz` after the first `h` actions.
#[derive(Module, Debug)]
pub struct Dynamics {
    horizon_embedding: Embedding,
    mlp: Mlp,
    slots: usize,
}

impl Dynamics {
    /// `Ã^{(h)}`: the first `h` actions kept, the rest zeroed, plus a mask channel (1 kept, 0
    /// masked) so that a masked action cannot be confused with a zero action:
    /// `[B, slots, D_a]` → `[B, slots, D_a + 1]`.
    pub fn mask_actions(actions: Tensor<3>, h: &[usize]) -> Tensor<3> {
        let [b, s, _] = actions.dims();
        let mask: Vec<f32> = h.iter().flat_map(|&hb| (0..s).map(move |j| if j < hb { 1.0 } else { 0.0 })).collect();
        let mask = tensor_from_vec(mask, [b, s, 1], &actions.device());
        zeros_plus_mask(actions, mask)
    }

    // z: [B, Z], actions: [B, slots, D_a], h: [B] -> Δẑ [B, Z]
    pub fn forward(&self, z: Tensor<2>, actions: Tensor<3>, h: &[usize]) -> Tensor<2> {
        let device = z.device();
        let masked = Self::mask_actions(actions, h);
        let [b, s, d] = masked.dims();
        let ids = super::int_tensor(h.iter().map(|&v| v as i64).collect(), &device).reshape([b, 1]);
        let emb = self.horizon_embedding.forward(ids); // [B, 1, E]
        let e = emb.dims()[2];
        self.mlp.forward(Tensor::cat(vec![z, masked.reshape([b, s * d]), emb.reshape([b, e])], 1))
    }
}

/// The online critic.
#[derive(Module, Debug)]
pub struct Critic {
    pub encoder: CriticEncoder,
    pub value: Mlp,
    pub q: TwinQ,
    pub dynamics: Option<Dynamics>,
}

/// The EMA target: encoder and Q heads.
#[derive(Module, Debug)]
pub struct CriticTarget {
    pub encoder: CriticEncoder,
    pub q: TwinQ,
}

impl Critic {
    pub fn new(opts: &CriticOptions, device: &Device) -> Self {
        let (z, hd, s) = (opts.latent_dim, opts.hidden_dim, opts.action_slots());
        // Each action with its mask channel (`q_input`).
        let q_in = z + s * (opts.action_dim + 1);
        Self {
            encoder: CriticEncoder::new(opts, device),
            value: Mlp::new(&[z, hd, hd, 1], device),
            q: TwinQ { q1: Mlp::new(&[q_in, hd, hd, 1], device), q2: Mlp::new(&[q_in, hd, hd, 1], device) },
            dynamics: opts.variant.has_dynamics().then(|| Dynamics {
                horizon_embedding: EmbeddingConfig::new(s + 1, opts.horizon_embed_dim).init(device),
                mlp: Mlp::new(&[z + s * (opts.action_dim + 1) + opts.horizon_embed_dim, hd, hd, z], device),
                slots: s,
            }),
        }
    }

    pub fn target(&self) -> CriticTarget {
        CriticTarget { encoder: self.encoder.clone(), q: self.q.clone() }
    }

    /// Keeps the actions Q sees: the whole chunk, or only its first action.
    pub fn q_actions(actions: Tensor<3>, slots: usize) -> Tensor<3> {
        if actions.dims()[1] == slots { actions } else { actions.narrow(1, 0, slots) }
    }

    /// Q's input: the actions it sees ([`Critic::q_actions`]) as zeros plus a mask channel,
    /// the mask being `valid` (1 for a real action, 0 for the padding past an episode's end, as
    /// `ChunkDataset::push_action_chunk` flags it; `None`: all real, as for sampled candidates).
    /// `actions` `[B, ≥slots, D_a]`, `valid` `[B, ≥slots]` → `[B, slots, D_a + 1]`. Without the
    /// mask, Q would score the repeated last action that pads a chunk near the end as if the
    /// robot executed it.
    pub fn q_input(actions: Tensor<3>, valid: Option<Tensor<2>>, slots: usize) -> Tensor<3> {
        let actions = Self::q_actions(actions, slots);
        let b = actions.dims()[0];
        let valid = match valid {
            Some(v) if v.dims()[1] == slots => v,
            Some(v) => v.narrow(1, 0, slots),
            None => Tensor::ones([b, slots], &actions.device()),
        };
        zeros_plus_mask(actions, valid.reshape([b, slots, 1]))
    }

    /// `min_j Q_j(z, A)` for chunks `[M, ≥slots, D_a]` of `obs` rows `[M]`, with their
    /// validity flags `[M, ≥slots]` (see [`Critic::q_input`]; a one-step critic ranks a chunk by
    /// its first action).
    pub fn score(&self, obs: &ObsInput, actions: Tensor<3>, valid: Option<Tensor<2>>, slots: usize) -> Tensor<1> {
        let z = self.encoder.forward(obs, None);
        self.q.min(z, Self::q_input(actions, valid, slots))
    }

    /// `V(f_ξ(o))`: `[B]`.
    pub fn state_value(&self, obs: &ObsInput) -> Tensor<1> {
        let z = self.encoder.forward(obs, None);
        let b = z.dims()[0];
        self.value.forward(z).reshape([b])
    }
}

/// A batch of critic training data (normalised actions).
#[derive(Debug, Clone)]
pub struct CriticBatch {
    /// `o_{t−H_o+1:t}`.
    pub obs: ObsInput,
    /// `A_t` `[B, slots, D_a]` (or longer: only the first `slots` are used).
    pub actions: Tensor<3>,
    /// `[B, slots]` (or longer, as `actions`): 1 for a real action of the episode, 0 for the
    /// padding past its end, which Q sees as zeros plus mask 0.
    pub action_valid: Tensor<2>,
    pub reward: Vec<f32>,
    pub k: Vec<usize>,
    pub done: Vec<f32>,
    /// `o` at `t + K_t`.
    pub next_obs: ObsInput,
    /// `o` at `t + h` and the `h` per row, for the variants with dynamics.
    pub dyn_obs: Option<ObsInput>,
    pub h: Vec<usize>,
}

/// The loss terms of one step.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct CriticLosses {
    pub total: f32,
    pub q: f32,
    pub v: f32,
    pub dynamics: f32,
}

/// The tensors of the critic loss, before reduction to numbers.
pub struct LossTerms {
    pub q: Tensor<1>,
    pub v: Tensor<1>,
    pub dynamics: Option<Tensor<1>>,
}

/// `L_Q`, `L_V` and `L_dyn` for one batch (SPEC equations).
pub fn critic_losses(
    critic: &Critic,
    target: &CriticTarget,
    opts: &CriticOptions,
    batch: &CriticBatch,
    rng: Option<&mut Rng>,
) -> LossTerms {
    let device = batch.actions.device();
    let slots = opts.action_slots();
    let b = batch.reward.len();
    let actions = Critic::q_actions(batch.actions.clone(), slots);
    let q_input = Critic::q_input(actions.clone(), Some(batch.action_valid.clone()), slots);

    let z = critic.encoder.forward(&batch.obs, rng); // [B, Z]
    let z_bar = target.encoder.forward(&batch.obs, None).detach(); // [B, Z]

    // L_V = E[L_τ(min_j Q̄_j(z̄, A) − V(z))]
    let q_bar = target.q.min(z_bar.clone(), q_input.clone()).detach();
    let v = critic.value.forward(z.clone()).reshape([b]);
    let loss_v = expectile_loss(q_bar - v, opts.expectile);

    // Y = R + (1 − d) γ^K V(sg(z_{t+K})), L_Q = Σ_j E[(Q_j − sg(Y))²]
    let z_next = critic.encoder.forward(&batch.next_obs, None).detach();
    let v_next = critic.value.forward(z_next).reshape([b]).detach();
    let discount: Vec<f32> = batch.k.iter().map(|&k| opts.gamma.powi(k as i32) as f32).collect();
    let y = td_target(
        tensor_from_vec(batch.reward.clone(), [b], &device),
        tensor_from_vec(batch.done.clone(), [b], &device),
        tensor_from_vec(discount, [b], &device),
        v_next,
    )
    .detach();
    let (q1, q2) = critic.q.forward(z.clone(), q_input);
    let loss_q = (q1 - y.clone()).square().mean() + (q2 - y).square().mean();

    // L_dyn = E‖F_η(z, Ã^{(h)}, h) − sg(f_ξ̄(o_{t+h}) − f_ξ̄(o_t))‖²
    let dynamics = critic.dynamics.as_ref().map(|dynamics| {
        let dyn_obs = batch.dyn_obs.as_ref().expect("a critic with dynamics needs the observations at t + h");
        let delta_bar = (target.encoder.forward(dyn_obs, None) - z_bar.clone()).detach();
        let delta_hat = dynamics.forward(z.clone(), actions.clone(), &batch.h);
        (delta_hat - delta_bar).square().sum_dim(1).mean()
    });
    LossTerms { q: loss_q, v: loss_v, dynamics }
}

/// Owns the online critic (autodiff), its EMA target, and the optimiser.
pub struct CriticTrainer {
    pub opts: CriticOptions,
    pub model: Critic,
    pub target: CriticTarget,
    pub optim: ModuleOptimizer,
    pub steps: u64,
}

impl CriticTrainer {
    pub fn new(opts: CriticOptions, device: &Device) -> Self {
        let model = Critic::new(&opts, &device.clone().autodiff());
        Self::from_model(opts, model)
    }

    pub fn from_model(opts: CriticOptions, model: Critic) -> Self {
        let device = model.devices().into_iter().next().expect("a critic has parameters").autodiff();
        let model = model.fork(&device).train();
        let target = model.target().no_grad();
        let optim = super::trainer::adamw(opts.weight_decay);
        Self { opts, model, target, optim, steps: 0 }
    }

    /// One optimiser step on `L_Q + λ_V L_V + λ_dyn L_dyn`, then the Polyak target update.
    pub fn step(&mut self, batch: &CriticBatch, lr: Option<f64>, rng: &mut Rng) -> CriticLosses {
        let terms = critic_losses(&self.model, &self.target, &self.opts, batch, Some(rng));
        let mut total = terms.q.clone() + terms.v.clone().mul_scalar(self.opts.lambda_v);
        if let Some(d) = &terms.dynamics {
            total = total + d.clone().mul_scalar(self.opts.lambda_dyn);
        }
        let read = |t: &Tensor<1>| tensor_to_vec(t.clone().detach())[0];
        let losses = CriticLosses {
            total: read(&total),
            q: read(&terms.q),
            v: read(&terms.v),
            dynamics: terms.dynamics.as_ref().map(read).unwrap_or(0.0),
        };
        let grads = GradientsParams::from_grads(total.backward(), &self.model);
        let model = self.model.clone();
        self.model = self.optim.step(lr.unwrap_or(self.opts.lr), model, grads);
        let target = self.target.clone();
        self.target = blend_into(target, &self.model.target(), 1.0 - self.opts.target_ema);
        self.steps += 1;
        losses
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::{ChunkDataset, ChunkTarget, EpisodeSpan, StepRef};
    use crate::episode::{Outcome, Source};

    fn v(t: Tensor<1>) -> Vec<f32> {
        tensor_to_vec(t)
    }

    #[test]
    fn expectile_loss_values() {
        let device = Device::flex();
        let u = tensor_from_vec(vec![2.0, -2.0], [2], &device);
        // (0.9·4 + 0.1·4) / 2 = 2.0
        assert!((v(expectile_loss(u.clone(), 0.9))[0] - 2.0).abs() < 1e-6);
        let pos = tensor_from_vec(vec![1.0], [1], &device);
        let neg = tensor_from_vec(vec![-1.0], [1], &device);
        assert!((v(expectile_loss(pos, 0.9))[0] - 0.9).abs() < 1e-6);
        assert!((v(expectile_loss(neg, 0.9))[0] - 0.1).abs() < 1e-6);
        assert!(
            (v(expectile_loss(tensor_from_vec(vec![0.5, -3.0], [2], &device), 0.5))[0]
                - (0.5 * 0.25 + 0.5 * 9.0) / 2.0)
                .abs()
                < 1e-6
        );
    }

    #[test]
    fn td_target_with_and_without_terminal() {
        let device = Device::flex();
        let t = |x: Vec<f32>| tensor_from_vec(x.clone(), [x.len()], &device);
        let y = v(td_target(
            t(vec![0.5, 0.5]),
            t(vec![0.0, 1.0]),
            t(vec![0.99f32.powi(3), 0.99f32.powi(3)]),
            t(vec![2.0, 2.0]),
        ));
        assert!((y[0] - (0.5 + 0.99f32.powi(3) * 2.0)).abs() < 1e-6);
        assert_eq!(y[1], 0.5);
    }

    fn tiny_opts(variant: CriticVariant) -> CriticOptions {
        let mut o = CriticOptions::new(variant, EncoderOptions::lowdim(1, 3, 16, 8), 2, 4);
        o.latent_dim = 6;
        o.hidden_dim = 16;
        o.horizon_embed_dim = 4;
        o
    }

    #[test]
    fn dynamics_masking_is_causal() {
        let device = Device::flex();
        device.seed(2);
        let critic = Critic::new(&tiny_opts(CriticVariant::Pacl), &device);
        let dynamics = critic.dynamics.as_ref().unwrap();
        let z = tensor_from_vec(vec![0.3; 6], [1, 6], &device);
        let base: Vec<f32> = (0..8).map(|i| i as f32 * 0.1).collect();
        let mut changed_late = base.clone();
        changed_late[4..].iter_mut().for_each(|a| *a = -5.0); // actions 2 and 3
        let mut changed_early = base.clone();
        changed_early[2] = -5.0; // action 1
        let run =
            |a: Vec<f32>| v(dynamics.forward(z.clone(), tensor_from_vec(a, [1, 4, 2], &device), &[2]).reshape([6]));
        assert_eq!(run(base.clone()), run(changed_late), "actions after h must not matter");
        assert_ne!(run(base.clone()), run(changed_early), "actions before h must matter");
        // A masked action is distinguishable from a zero action through the mask channel.
        let zeros = vec![0.0; 8];
        let h2 = v(dynamics.forward(z.clone(), tensor_from_vec(zeros.clone(), [1, 4, 2], &device), &[2]).reshape([6]));
        let h3 = v(dynamics.forward(z, tensor_from_vec(zeros, [1, 4, 2], &device), &[3]).reshape([6]));
        assert_ne!(h2, h3);
    }

    #[test]
    fn q_sees_padding_as_zeros_with_mask_zero() {
        let device = Device::flex();
        device.seed(6);
        let critic = Critic::new(&tiny_opts(CriticVariant::Pacl), &device);
        // A chunk at an episode's end: two real actions, then two padded ones [B = 1, 4, 2].
        let real = [0.3, -0.2, 0.5, 0.1];
        let chunk = |pad: f32| tensor_from_vec([&real[..], &[pad; 4]].concat(), [1, 4, 2], &device);
        let valid = || Some(tensor_from_vec(vec![1.0, 1.0, 0.0, 0.0], [1, 4], &device));
        let input = v(Critic::q_input(chunk(0.5), valid(), 4).reshape([12]));
        assert_eq!(input, [0.3, -0.2, 1.0, 0.5, 0.1, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let o = obs(vec![0.1, 0.2, 0.3], &device);
        let score = |pad: f32| v(critic.score(&o, chunk(pad), valid(), 4))[0];
        assert_eq!(score(0.5), score(-7.0), "the padding's values must not matter");
        // A real zero action and a padded step differ through the mask channel.
        let zeros = || tensor_from_vec(vec![0.0; 8], [1, 4, 2], &device);
        assert_ne!(v(critic.score(&o, zeros(), None, 4)), v(critic.score(&o, zeros(), valid(), 4)));
        // A one-step critic sees the first action, which is always real.
        assert_eq!(v(Critic::q_input(chunk(0.5), valid(), 1).reshape([3])), [0.3, -0.2, 1.0]);
    }

    fn obs(rows: Vec<f32>, device: &Device) -> ObsInput {
        let b = rows.len() / 3;
        ObsInput::lowdim(tensor_from_vec(rows, [b, 1, 3], device))
    }

    #[test]
    fn dynamics_gradients_reach_the_online_encoder_but_not_the_target() {
        let device = Device::flex().autodiff();
        device.seed(4);
        let opts = tiny_opts(CriticVariant::Pacl);
        let trainer = CriticTrainer::new(opts.clone(), &Device::flex());
        let batch = CriticBatch {
            obs: obs(vec![0.1, 0.2, 0.3, -0.5, 0.0, 0.5], &device),
            actions: tensor_from_vec(vec![0.1; 16], [2, 4, 2], &device),
            action_valid: Tensor::ones([2, 4], &device),
            reward: vec![0.0, 1.0],
            k: vec![4, 2],
            done: vec![0.0, 1.0],
            next_obs: obs(vec![0.2, 0.2, 0.3, -0.4, 0.0, 0.5], &device),
            dyn_obs: Some(obs(vec![0.9, -0.2, 0.3, -0.1, 0.7, 0.5], &device)),
            h: vec![3, 1],
        };
        let terms = critic_losses(&trainer.model, &trainer.target, &opts, &batch, None);
        let grads = terms.dynamics.expect("pacl has a dynamics loss").backward();
        let online =
            trainer.model.encoder.project.weight.val().grad(&grads).expect("online encoder gets a gradient from L_dyn");
        let norm = v(online.abs().sum())[0];
        assert!(norm > 0.0, "gradient is zero");
        assert!(
            trainer.target.encoder.project.weight.val().grad(&grads).is_none(),
            "target encoder must get no gradient"
        );
        // L_dyn leaves V and Q alone.
        assert!(trainer.model.value.layers[0].weight.val().grad(&grads).is_none());
    }

    #[test]
    fn variants_share_one_code_path() {
        let device = Device::flex();
        for (variant, slots, dynamics) in [
            (CriticVariant::OneStep, 1, false),
            (CriticVariant::PredictiveOneStep, 1, true),
            (CriticVariant::Chunk, 4, false),
            (CriticVariant::Pacl, 4, true),
        ] {
            let opts = tiny_opts(variant);
            assert_eq!(opts.action_slots(), slots);
            let critic = Critic::new(&opts, &device);
            assert_eq!(critic.dynamics.is_some(), dynamics);
            let scores =
                critic.score(&obs(vec![0.1, 0.2, 0.3], &device), Tensor::zeros([1, 4, 2], &device), None, slots);
            assert_eq!(scores.dims(), [1]);
            let mut rng = Rng::new(0);
            assert!((1..=opts.chunk).contains(&opts.sample_h(3, &mut rng)));
        }
        assert_eq!(tiny_opts(CriticVariant::PredictiveOneStep).sample_h(4, &mut Rng::new(1)), 1);
    }

    /// A chain of `T` states with one-hot observations and a reward of 1 at its last step:
    /// `V(s_t) = γ^{T−1−t}`.
    fn train_chain(variant: CriticVariant, steps: usize) -> (Vec<f32>, Vec<f32>) {
        const T: usize = 8;
        let device = Device::flex();
        device.seed(5);
        let ad = device.clone().autodiff();
        let mut opts = CriticOptions::new(variant, EncoderOptions::lowdim(1, T, 32, 16), 1, 3);
        opts.latent_dim = 16;
        opts.hidden_dim = 32;
        opts.horizon_embed_dim = 4;
        opts.gamma = 0.9;
        opts.target_ema = 0.1;
        opts.lr = 3e-3;
        let mut trainer = CriticTrainer::new(opts.clone(), &device);
        // The chain as one successful episode of the pipeline's dataset (its rows are not read:
        // the observations are the one-hot step indices below).
        let chain = ChunkDataset {
            obs_keys: Vec::new(),
            state_dim: 0,
            action_dim: 1,
            states: Vec::new(),
            actions: vec![0.0; T],
            episodes: vec![EpisodeSpan {
                start: 0,
                len: T,
                source: Source::Rollout,
                outcome: Outcome::Success,
                terminal_reward: 1.0,
                seed: 0,
                episode_id: 0,
            }],
            cameras: Vec::new(),
        };
        let one_hot = |i: usize| (0..T).map(|j| if i == j { 1.0 } else { 0.0 }).collect::<Vec<f32>>();
        // The chunks' validity flags: those of the last two steps run past the end.
        let (mut actions, mut valid) = (Vec::new(), Vec::new());
        for t in 0..T {
            chain.push_action_chunk(StepRef { episode: 0, t: t as u32 }, 3, 0, &mut actions, &mut valid);
        }
        let mut rng = Rng::new(3);
        for step in 0..steps {
            let tr: Vec<ChunkTarget> = (0..T)
                .map(|t| {
                    chain.chunk_target(StepRef { episode: 0, t: t as u32 }, opts.td_horizon(), opts.gamma as f32, true)
                })
                .collect();
            let h: Vec<usize> = tr.iter().map(|x| opts.sample_h(x.steps, &mut rng)).collect();
            let rows = |idx: Vec<usize>| {
                ObsInput::lowdim(tensor_from_vec(idx.into_iter().flat_map(one_hot).collect(), [T, 1, T], &ad))
            };
            let batch = CriticBatch {
                obs: rows((0..T).collect()),
                actions: Tensor::zeros([T, 3, 1], &ad),
                action_valid: tensor_from_vec(valid.clone(), [T, 3], &ad),
                reward: tr.iter().map(|x| x.reward).collect(),
                k: tr.iter().map(|x| x.steps).collect(),
                done: tr.iter().map(|x| if x.done { 1.0 } else { 0.0 }).collect(),
                next_obs: rows(tr.iter().map(|x| x.next_t).collect()),
                dyn_obs: Some(rows((0..T).map(|t| (t + h[t]).min(T - 1)).collect())),
                h,
            };
            // A lower rate at the end: Adam's jitter would otherwise bias the τ = 0.9 expectile up.
            let lr = if step < steps * 7 / 10 { opts.lr } else { opts.lr / 10.0 };
            trainer.step(&batch, Some(lr), &mut rng);
        }
        let critic = trainer.model.valid();
        let all = ObsInput::lowdim(tensor_from_vec((0..T).flat_map(one_hot).collect(), [T, 1, T], &device));
        let values = v(critic.state_value(&all));
        let truth = (0..T).map(|t| 0.9f32.powi((T - 1 - t) as i32)).collect();
        (values, truth)
    }

    #[test]
    fn tiny_critic_learns_a_sparse_reward_chain() {
        for (variant, steps) in [(CriticVariant::Pacl, 400), (CriticVariant::OneStep, 1000)] {
            let (values, truth) = train_chain(variant, steps);
            for (t, (v, want)) in values.iter().zip(&truth).enumerate() {
                assert!((v - want).abs() < 0.08, "{variant:?} V(s_{t}) = {v}, want {want}: {values:?}");
            }
        }
    }
}
