//! The bridge between the chunk dataset / rollout engine and the burn models: batches built from
//! [`ChunkDataset`] rows, and the policy and critic behind the rollout engine's
//! [`ChunkPolicy`] / [`ChunkScorer`] traits. Shapes are written at each conversion.

use std::collections::BTreeMap;

use burn::module::Module;
use burn::optim::GradientsParams;

use crate::dataset::{ChunkDataset, StepRef, TdRules};
use crate::model::adapter::Condition;
use crate::model::critic::{Critic, CriticBatch, CriticOptions};
use crate::model::diffusion::NoiseSchedule;
use crate::model::encoder::ObsInput;
use crate::model::normalizer::MinMaxNormalizer;
use crate::model::policy::{DiffusionPolicy, PolicyBatch, PolicyOptions};
use crate::model::rng::Rng;
use crate::model::shard::sum_grads;
use crate::model::trainer::{PolicyTrainer, adamw};
use crate::model::{Device, Tensor, tensor_from_vec, tensor_to_vec};
use crate::rollout::{ChunkPolicy, ChunkScorer, ObsWindows};

/// Names of the normalisers stored with every checkpoint.
pub const STATE: &str = "state";
pub const ACTION: &str = "action";

/// The state and action normalisers of a dataset (min-max to [−1, 1]).
pub fn fit_normalizers(data: &ChunkDataset) -> BTreeMap<String, MinMaxNormalizer> {
    BTreeMap::from([
        (STATE.to_string(), MinMaxNormalizer::fit(&data.states, data.state_dim)),
        (ACTION.to_string(), MinMaxNormalizer::fit(&data.actions, data.action_dim)),
    ])
}

fn obs_windows(data: &ChunkDataset, refs: &[StepRef], obs_horizon: usize, state: &MinMaxNormalizer) -> Vec<f32> {
    let mut obs = Vec::with_capacity(refs.len() * obs_horizon * data.state_dim);
    for &r in refs {
        data.push_obs_window(r, obs_horizon, &mut obs);
    }
    state.normalize(&obs)
}

/// The camera windows of `refs`, one tensor per camera: `[B, H_o, 3, H, W]`, the dataset's `u8`
/// frames scaled to `[0, 1]` (frames before an episode's start repeat its first, as states do).
/// Empty for `cameras = 0`; the encoder crops them (randomly in training).
fn image_windows(
    data: &ChunkDataset,
    refs: &[StepRef],
    obs_horizon: usize,
    cameras: usize,
    device: &Device,
) -> Vec<Tensor<5>> {
    assert_eq!(data.cameras.len(), cameras, "the dataset holds the frames of every camera the encoder reads");
    data.cameras
        .iter()
        .enumerate()
        .map(|(c, frames)| {
            let mut pixels = Vec::with_capacity(refs.len() * obs_horizon * frames.frame_len());
            for &r in refs {
                data.push_image_window(c, r, obs_horizon, &mut pixels);
            }
            image_tensor(&pixels, refs.len(), obs_horizon, frames.height, frames.width, device)
        })
        .collect()
}

/// `[B, H_o, 3, H, W]` bytes as the encoder's input, scaled to `[0, 1]`: one conversion for
/// training batches and run-time windows alike.
fn image_tensor(pixels: &[u8], batch: usize, obs_horizon: usize, h: usize, w: usize, device: &Device) -> Tensor<5> {
    let values = pixels.iter().map(|&v| v as f32 / 255.0).collect();
    tensor_from_vec(values, [batch, obs_horizon, 3, h, w], device)
}

/// The encoder's input for `batch` run-time windows: normalised states `[B, H_o, D_o]` and each
/// camera's images (the encoder centre-crops them: it draws no crop without a generator).
fn window_input(
    obs: &ObsWindows,
    batch: usize,
    encoder: &crate::model::encoder::EncoderOptions,
    state: &MinMaxNormalizer,
    device: &Device,
) -> ObsInput {
    let (h_o, d_o) = (encoder.obs_horizon, encoder.lowdim_dim);
    assert_eq!(obs.images.len(), encoder.cameras.len(), "one image window per camera the encoder reads");
    let lowdim = tensor_from_vec(state.normalize(&obs.states), [batch, h_o, d_o], device);
    let images = obs.images.iter().map(|f| image_tensor(&f.pixels, batch, h_o, f.height, f.width, device)).collect();
    ObsInput { lowdim: Some(lowdim), images }
}

/// The encoder's input for `refs`: normalised states `[B, H_o, D_o]` and, when the encoder reads
/// `cameras`, their image windows.
fn obs_input(
    data: &ChunkDataset,
    refs: &[StepRef],
    obs_horizon: usize,
    cameras: usize,
    state: &MinMaxNormalizer,
    device: &Device,
) -> ObsInput {
    let lowdim =
        tensor_from_vec(obs_windows(data, refs, obs_horizon, state), [refs.len(), obs_horizon, data.state_dim], device);
    ObsInput { lowdim: Some(lowdim), images: image_windows(data, refs, obs_horizon, cameras, device) }
}

/// A policy training batch: observations `[B, H_o, D_o]`, the predicted sequence
/// `[B, H_p, D_a]` starting `H_o − 1` steps back (Chi et al.), normalised, with optional
/// conditions. Padding is not masked: the DP convention trains on the repeated last action.
pub fn policy_batch(
    data: &ChunkDataset,
    refs: &[StepRef],
    opts: &PolicyOptions,
    norms: &BTreeMap<String, MinMaxNormalizer>,
    conditions: Option<Vec<Condition>>,
    device: &Device,
) -> PolicyBatch {
    let (b, h_o, h_p) = (refs.len(), opts.encoder.obs_horizon, opts.horizon);
    let obs = obs_input(data, refs, h_o, opts.encoder.cameras.len(), &norms[STATE], device);
    let (mut actions, mut mask) = (Vec::with_capacity(b * h_p * data.action_dim), Vec::new());
    for &r in refs {
        data.push_action_chunk(r, h_p, opts.action_start(), &mut actions, &mut mask);
    }
    let actions = norms[ACTION].normalize(&actions);
    PolicyBatch {
        obs,
        actions: tensor_from_vec(actions, [b, h_p, data.action_dim], device),
        conditions,
        action_mask: None,
    }
}

/// A critic training batch (SPEC "The predictive action-chunk critic"): `o_t`, the executed
/// chunk `A_t` `[B, slots, D_a]` with its validity flags `[B, slots]` (0 for the padding past
/// the episode's end, which Q sees as zeros plus mask 0), `R_t` (rewarded as `rules` say),
/// `K_t`, `d_t`, `o_{t+K_t}` and, for the variants with dynamics, `o_{t+h}` with
/// `h ~ U{1..K_t}` (`h = 1` for predictive-one-step).
pub fn critic_batch(
    data: &ChunkDataset,
    refs: &[StepRef],
    opts: &CriticOptions,
    norms: &BTreeMap<String, MinMaxNormalizer>,
    rules: TdRules,
    rng: &mut Rng,
    device: &Device,
) -> CriticBatch {
    let (b, h_o, slots) = (refs.len(), opts.encoder.obs_horizon, opts.action_slots());
    let mut next = Vec::with_capacity(b);
    let mut dyn_refs = Vec::with_capacity(b);
    let (mut reward, mut k, mut done, mut h) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let (mut actions, mut mask) = (Vec::new(), Vec::new());
    for &r in refs {
        let target = data.chunk_target_with(r, opts.td_horizon(), opts.gamma as f32, rules);
        reward.push(target.reward);
        k.push(target.steps);
        done.push(if target.done { 1.0 } else { 0.0 });
        next.push(StepRef { episode: r.episode, t: target.next_t as u32 });
        let step = opts.sample_h(target.steps, rng);
        h.push(step);
        dyn_refs.push(data.step_after(r, step));
        data.push_action_chunk(r, slots, 0, &mut actions, &mut mask);
    }
    let state = &norms[STATE];
    let cameras = opts.encoder.cameras.len();
    let observe = |refs: &[StepRef]| obs_input(data, refs, h_o, cameras, state, device);
    let actions = norms[ACTION].normalize(&actions);
    CriticBatch {
        obs: observe(refs),
        actions: tensor_from_vec(actions, [b, slots, data.action_dim], device),
        action_valid: tensor_from_vec(mask, [b, slots], device),
        reward,
        k,
        done,
        next_obs: observe(&next),
        dyn_obs: opts.variant.has_dynamics().then(|| observe(&dyn_refs)),
        h,
    }
}

/// `min_j Q_j(z_t, A_t)` and `V(z_t)` for every step in `refs`, in batches on an inference
/// device: the label stage's values. The padding of chunks near an episode's end is masked as
/// in training.
pub fn critic_values(
    critic: &Critic,
    opts: &CriticOptions,
    data: &ChunkDataset,
    refs: &[StepRef],
    norms: &BTreeMap<String, MinMaxNormalizer>,
    device: &Device,
) -> (Vec<f32>, Vec<f32>) {
    let (mut q, mut v) = (Vec::with_capacity(refs.len()), Vec::with_capacity(refs.len()));
    let (h_o, slots) = (opts.encoder.obs_horizon, opts.action_slots());
    for chunk in refs.chunks(512) {
        let b = chunk.len();
        let obs = obs_input(data, chunk, h_o, opts.encoder.cameras.len(), &norms[STATE], device);
        let (mut actions, mut mask) = (Vec::new(), Vec::new());
        for &r in chunk {
            data.push_action_chunk(r, slots, 0, &mut actions, &mut mask);
        }
        let actions = tensor_from_vec(norms[ACTION].normalize(&actions), [b, slots, data.action_dim], device);
        let valid = tensor_from_vec(mask, [b, slots], device);
        q.extend(tensor_to_vec(critic.score(&obs, actions, Some(valid), slots)));
        v.extend(tensor_to_vec(critic.state_value(&obs)));
    }
    (q, v)
}

/// Post-training's optimiser step with the paper's two learning rates: `encoder_lr` for the
/// observation encoder, `lr` for the U-Net and the condition adapter (SPEC "The Q-conditioned
/// actor"). The encoder's gradients are split off and applied by their own AdamW.
pub struct TwoRateStep {
    encoder_optim: burn::optim::ModuleOptimizer,
}

impl TwoRateStep {
    pub fn new(weight_decay: f32) -> Self {
        TwoRateStep { encoder_optim: adamw(weight_decay) }
    }

    pub fn step(
        &mut self,
        trainer: &mut PolicyTrainer,
        batch: &PolicyBatch,
        lr: f64,
        encoder_lr: f64,
        rng: &mut Rng,
    ) -> f32 {
        self.step_adjusted(trainer, batch, lr, encoder_lr, rng, |_, _, _| {})
    }

    /// [`step`](Self::step) with the summed gradients of the denoising loss handed to `adjust`
    /// before the optimisers apply them: the encoder's and the rest's, with the online model
    /// (for a method whose loss adds terms to the denoising loss or scales it, e.g. RISE).
    pub fn step_adjusted(
        &mut self,
        trainer: &mut PolicyTrainer,
        batch: &PolicyBatch,
        lr: f64,
        encoder_lr: f64,
        rng: &mut Rng,
        adjust: impl FnOnce(&DiffusionPolicy, &mut GradientsParams, &mut GradientsParams),
    ) -> f32 {
        let (value, parts) =
            trainer.model.backward_sharded(batch, &trainer.schedule, rng, trainer.train.shards, |model, mut grads| {
                let encoder = GradientsParams::from_module(&mut grads, &model.encoder);
                (encoder, GradientsParams::from_grads(grads, model))
            });
        let (encoder_parts, rest_parts): (Vec<_>, Vec<_>) = parts.into_iter().unzip();
        let mut encoder_grads = sum_grads(&trainer.model.encoder, encoder_parts);
        let mut rest = sum_grads(&trainer.model, rest_parts);
        adjust(&trainer.model, &mut encoder_grads, &mut rest);
        let model = trainer.optim.step(lr, trainer.model.clone(), rest);
        trainer.model = self.encoder_optim.step(encoder_lr, model, encoder_grads);
        trainer.ema.update(&trainer.model);
        trainer.steps += 1;
        value
    }
}

/// Cosine decay from `base` to zero over `total` steps (SPEC: "cosine decay to zero").
pub fn cosine_lr(base: f64, step: u64, total: u64) -> f64 {
    let progress = (step as f64 / total.max(1) as f64).min(1.0);
    base * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos())
}

/// The trained Diffusion Policy (its EMA weights) behind the rollout engine.
pub struct DiffusionChunkPolicy {
    pub model: DiffusionPolicy,
    pub opts: PolicyOptions,
    pub norms: BTreeMap<String, MinMaxNormalizer>,
    pub schedule: NoiseSchedule,
    pub ddim_steps: usize,
    /// `Some(Good)` for a conditioned policy at inference (SPEC: `c = 1`).
    pub condition: Option<Condition>,
    pub device: Device,
}

impl DiffusionChunkPolicy {
    pub fn new(
        trainer: PolicyTrainer,
        norms: BTreeMap<String, MinMaxNormalizer>,
        ddim_steps: usize,
        device: &Device,
    ) -> Self {
        let condition = trainer.opts.adapter_embed_dim.map(|_| Condition::Good);
        DiffusionChunkPolicy {
            model: trainer.ema.model.valid(),
            schedule: NoiseSchedule::squaredcos_cap_v2(trainer.opts.train_steps),
            opts: trainer.opts,
            norms,
            ddim_steps: ddim_steps.min(trainer.schedule.train_steps()),
            condition,
            device: device.clone(),
        }
    }
}

impl ChunkPolicy for DiffusionChunkPolicy {
    fn prediction_horizon(&self) -> usize {
        self.opts.horizon
    }

    fn propose(&self, obs: &ObsWindows, batch: usize, candidates: usize, noise: &[f32]) -> Vec<f32> {
        // [B, H_o, D_o] and [B, H_o, 3, H, W] per camera
        let obs = window_input(obs, batch, &self.opts.encoder, &self.norms[STATE], &self.device);
        // [B·N, H_p, D_a]
        let noise = tensor_from_vec(
            noise.to_vec(),
            [batch * candidates, self.opts.horizon, self.opts.action_dim],
            &self.device,
        );
        let chunks = self.model.sample_from_noise(&obs, noise, self.ddim_steps, &self.schedule, self.condition);
        self.norms[ACTION].unnormalize(&tensor_to_vec(chunks))
    }
}

/// The critic's `min_j Q_j` behind the rollout engine.
pub struct CriticChunkScorer {
    pub critic: Critic,
    pub opts: CriticOptions,
    pub norms: BTreeMap<String, MinMaxNormalizer>,
    pub device: Device,
}

impl ChunkScorer for CriticChunkScorer {
    fn score(&self, obs: &ObsWindows, batch: usize, candidates: usize, chunks: &[f32]) -> Vec<f32> {
        let d_a = self.opts.action_dim;
        let h_a = chunks.len() / (batch * candidates * d_a);
        let obs = window_input(obs, batch, &self.opts.encoder, &self.norms[STATE], &self.device);
        // [B·N, H_a, D_a]
        let actions =
            tensor_from_vec(self.norms[ACTION].normalize(chunks), [batch * candidates, h_a, d_a], &self.device);
        let slots = self.opts.action_slots();
        // Sampled candidates are real actions throughout: no mask.
        if obs.images.is_empty() {
            // [B, H_o, D_o] → [B·N, H_o, D_o], row b·N + i.
            return tensor_to_vec(self.critic.score(&obs.repeat_interleave(candidates), actions, None, slots));
        }
        // Images are encoded once per environment, not once per candidate: z `[B, Z]` → `[B·N, Z]`.
        let z = crate::model::policy::repeat_rows(self.critic.encoder.forward(&obs, None), candidates);
        tensor_to_vec(self.critic.q.min(z, Critic::q_input(actions, None, slots)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::critic::CriticVariant;
    use crate::model::encoder::EncoderOptions;

    #[test]
    fn cosine_schedule_starts_at_base_and_ends_at_zero() {
        assert_eq!(cosine_lr(1e-4, 0, 100), 1e-4);
        assert!((cosine_lr(1e-4, 50, 100) - 5e-5).abs() < 1e-12);
        assert!(cosine_lr(1e-4, 100, 100).abs() < 1e-18);
        assert!(cosine_lr(1e-4, 200, 100).abs() < 1e-18);
    }

    #[test]
    fn a_chunk_at_the_episode_end_gives_q_zeros_plus_mask_0_for_its_padding() {
        use crate::dataset::EpisodeSpan;
        use crate::episode::{Outcome, Source};
        let device = Device::flex();
        device.seed(9);
        let mut opts = CriticOptions::new(CriticVariant::Pacl, EncoderOptions::lowdim(2, 3, 16, 8), 2, 4);
        opts.hidden_dim = 16;
        let len = 5;
        let data = ChunkDataset {
            obs_keys: Vec::new(),
            state_dim: 3,
            action_dim: 2,
            states: (0..len * 3).map(|i| i as f32 * 0.1).collect(),
            actions: (0..len * 2).map(|i| (i as f32 * 0.7).sin()).collect(),
            episodes: vec![EpisodeSpan {
                start: 0,
                len,
                source: Source::Rollout,
                outcome: Outcome::Success,
                terminal_reward: 1.0,
                seed: 0,
                episode_id: 0,
            }],
            cameras: Vec::new(),
        };
        let norms = fit_normalizers(&data);
        // t = 3 of T = 5 with H_a = 4: actions 3 and 4 are real, the last two pad.
        let end = StepRef { episode: 0, t: 3 };
        let rules = TdRules { timeout_is_terminal: true, rewards: crate::dataset::RewardScheme::Terminal };
        let batch = critic_batch(&data, &[end], &opts, &norms, rules, &mut Rng::new(0), &device);
        assert_eq!(tensor_to_vec(batch.action_valid.clone()), [1.0, 1.0, 0.0, 0.0]);
        let input = tensor_to_vec(Critic::q_input(batch.actions.clone(), Some(batch.action_valid.clone()), 4));
        assert_eq!(input[6..], [0.0; 6], "padded steps: zeros plus mask 0");
        assert_eq!([input[2], input[5]], [1.0, 1.0], "real steps: mask 1");
        // The label stage's Q of that chunk is the Q of the chunk with any other padding.
        let critic = Critic::new(&opts, &device);
        let (q, _) = critic_values(&critic, &opts, &data, &[end], &norms, &device);
        let obs = ObsInput::lowdim(tensor_from_vec(obs_windows(&data, &[end], 2, &norms[STATE]), [1, 2, 3], &device));
        let mut actions = norms[ACTION].normalize(&data.actions[6..10]);
        actions.extend([5.0, -3.0, 0.25, 8.0]);
        let valid = tensor_from_vec(vec![1.0, 1.0, 0.0, 0.0], [1, 4], &device);
        let other = tensor_to_vec(critic.score(&obs, tensor_from_vec(actions, [1, 4, 2], &device), Some(valid), 4));
        assert!((q[0] - other[0]).abs() < 1e-6, "{} vs {}", q[0], other[0]);
    }

    /// Two episodes (3 and 2 steps) of 2-d states, 1-d actions and one 40×40 camera whose frame
    /// at dataset row `i` is `i` everywhere but pixel (0, 0) of the red channel, which is 255.
    fn camera_dataset() -> ChunkDataset {
        use crate::dataset::{CameraFrames, EpisodeSpan};
        use crate::episode::{Outcome, Source};
        let span = |start, len, episode_id| EpisodeSpan {
            start,
            len,
            source: Source::Human,
            outcome: Outcome::Success,
            terminal_reward: 1.0,
            seed: episode_id,
            episode_id,
        };
        let (steps, frame) = (5, 3 * 40 * 40);
        let mut pixels = Vec::with_capacity(steps * frame);
        for i in 0..steps {
            pixels.push(255);
            pixels.extend(std::iter::repeat_n(i as u8, frame - 1));
        }
        ChunkDataset {
            obs_keys: Vec::new(),
            state_dim: 2,
            action_dim: 1,
            states: (0..steps * 2).map(|i| i as f32).collect(),
            actions: (0..steps).map(|i| (i as f32).cos()).collect(),
            episodes: vec![span(0, 3, 0), span(3, 2, 1)],
            cameras: vec![CameraFrames { camera: "agentview".into(), height: 40, width: 40, pixels }],
        }
    }

    fn camera_options() -> crate::model::encoder::CameraOptions {
        crate::model::encoder::CameraOptions {
            channels: 3,
            height: 40,
            width: 40,
            crop: [36, 36],
            base_width: 4,
            keypoints: 4,
            feature_dim: 6,
        }
    }

    #[test]
    fn batches_carry_each_cameras_frames_scaled_to_unit_range() {
        let device = Device::flex();
        let data = camera_dataset();
        let norms = fit_normalizers(&data);
        let mut encoder = EncoderOptions::lowdim(2, 2, 8, 4);
        encoder.cameras = vec![camera_options()];
        let mut opts = PolicyOptions::chi(encoder.clone(), 1);
        opts.horizon = 4;
        // Episode 1 at t = 0 (its first frame twice) and episode 0 at t = 2 (frames 1, 2).
        let refs = [StepRef { episode: 1, t: 0 }, StepRef { episode: 0, t: 2 }];
        let batch = policy_batch(&data, &refs, &opts, &norms, None, &device);
        assert_eq!(batch.obs.images.len(), 1);
        assert_eq!(batch.obs.images[0].dims(), [2, 2, 3, 40, 40]);
        let pixels = tensor_to_vec(batch.obs.images[0].clone());
        assert!(pixels.iter().all(|v| (0.0..=1.0).contains(v)));
        let frame = 3 * 40 * 40;
        // Each frame's first value is the red 255, its second the row index over 255.
        let rows: Vec<(f32, f32)> = pixels.chunks(frame).map(|f| (f[0], f[1] * 255.0)).collect();
        let expected = [(1.0, 3.0), (1.0, 3.0), (1.0, 1.0), (1.0, 2.0)];
        for (got, want) in rows.iter().zip(expected) {
            assert!((got.0 - want.0).abs() < 1e-6 && (got.1 - want.1).abs() < 1e-4, "{rows:?}");
        }
        // The critic's o_t, o_{t+K} and o_{t+h} carry the camera as well.
        let mut copts = CriticOptions::new(CriticVariant::Pacl, encoder, 1, 2);
        copts.hidden_dim = 16;
        let rules = TdRules { timeout_is_terminal: true, rewards: crate::dataset::RewardScheme::Terminal };
        let cb = critic_batch(&data, &refs, &copts, &norms, rules, &mut Rng::new(0), &device);
        for obs in [&cb.obs, &cb.next_obs, cb.dyn_obs.as_ref().unwrap()] {
            assert_eq!(obs.images.iter().map(|t| t.dims()).collect::<Vec<_>>(), [[2, 2, 3, 40, 40]]);
        }
    }

    #[test]
    fn a_policy_and_a_critic_with_an_image_encoder_train_one_step() {
        use crate::model::critic::CriticTrainer;
        use crate::model::trainer::TrainOptions;
        let device = Device::flex();
        device.seed(5);
        let data = camera_dataset();
        let norms = fit_normalizers(&data);
        let mut encoder = EncoderOptions::lowdim(2, 2, 8, 4);
        encoder.cameras = vec![camera_options()];
        let mut opts = PolicyOptions::chi(encoder.clone(), 1);
        (opts.horizon, opts.down_dims, opts.n_groups, opts.step_embed_dim) = (4, vec![8, 16], 4, 8);
        let mut trainer = PolicyTrainer::new(opts, TrainOptions::default(), &device);
        let refs = data.step_refs(|_| true);
        let batch = policy_batch(&data, &refs, &trainer.opts, &norms, None, &device.clone().autodiff());
        let features = |t: &PolicyTrainer| tensor_to_vec(t.model.encoder.forward(&batch.obs, None));
        let before = features(&trainer);
        let loss = trainer.step(&batch, Some(1e-3), &mut Rng::new(1));
        assert!(loss.is_finite(), "{loss}");
        let after = features(&trainer);
        assert_eq!(before.len(), refs.len() * (4 + 2 * 6));
        assert!(before.iter().zip(&after).any(|(a, b)| a != b), "the encoder's weights moved");
        let mut copts = CriticOptions::new(CriticVariant::Pacl, encoder, 1, 2);
        copts.hidden_dim = 16;
        let ad = device.clone().autodiff();
        let mut critic = CriticTrainer::from_model(copts.clone(), Critic::new(&copts, &ad));
        let rules = TdRules { timeout_is_terminal: true, rewards: crate::dataset::RewardScheme::Terminal };
        let cb = critic_batch(&data, &refs, &copts, &norms, rules, &mut Rng::new(2), &ad);
        let losses = critic.step(&cb, None, &mut Rng::new(3));
        assert!(losses.total.is_finite(), "{losses:?}");
        let (q, v) = critic_values(&critic.model.valid(), &copts, &data, &refs, &norms, &device);
        assert_eq!((q.len(), v.len()), (refs.len(), refs.len()));
    }

    #[test]
    fn critic_scorer_scores_candidates_environment_major() {
        // The rollout's min-Q over N·B candidates in one call agrees with one environment at a
        // time: row b·N + i is candidate i of environment b.
        let device = Device::flex();
        device.seed(8);
        let mut opts = CriticOptions::new(CriticVariant::Pacl, EncoderOptions::lowdim(2, 3, 16, 8), 2, 4);
        opts.hidden_dim = 16;
        let norms = BTreeMap::from([
            (STATE.to_string(), MinMaxNormalizer::fit(&[0.0, 0.0, 0.0, 1.0, 1.0, 1.0], 3)),
            (ACTION.to_string(), MinMaxNormalizer::fit(&[-1.0, -1.0, 1.0, 1.0], 2)),
        ]);
        let scorer = CriticChunkScorer { critic: Critic::new(&opts, &device), opts, norms, device };
        let (b, n, chunk) = (3, 5, 4 * 2);
        let obs: Vec<f32> = (0..b * 2 * 3).map(|i| i as f32 * 0.05).collect(); // [B, H_o, D_o]
        let chunks: Vec<f32> = Rng::new(1).normals(b * n * chunk).iter().map(|v| v.clamp(-1.0, 1.0)).collect();
        let windows = |states: &[f32]| ObsWindows { states: states.to_vec(), images: Vec::new() };
        let all = scorer.score(&windows(&obs), b, n, &chunks); // [B·N]
        assert_eq!(all.len(), b * n);
        assert!(all.windows(2).any(|w| w[0] != w[1]), "candidates get different scores: {all:?}");
        for env in 0..b {
            let one = scorer.score(
                &windows(&obs[env * 6..(env + 1) * 6]),
                1,
                n,
                &chunks[env * n * chunk..(env + 1) * n * chunk],
            );
            for (a, c) in one.iter().zip(&all[env * n..(env + 1) * n]) {
                assert!((a - c).abs() < 1e-5, "environment {env}: {a} vs {c}");
            }
        }
    }

    #[test]
    fn run_time_windows_with_a_camera_reach_the_policy_and_the_critic() {
        // The critic encodes each environment's images once: its scores equal the critic's own
        // over the windows repeated per candidate. The policy's chunks depend on the images.
        let device = Device::flex();
        device.seed(9);
        let data = camera_dataset();
        let norms = fit_normalizers(&data);
        let mut encoder = EncoderOptions::lowdim(2, 2, 8, 4);
        encoder.cameras = vec![camera_options()];
        let mut copts = CriticOptions::new(CriticVariant::Pacl, encoder.clone(), 1, 2);
        copts.hidden_dim = 16;
        let scorer =
            CriticChunkScorer { critic: Critic::new(&copts, &device), opts: copts, norms: norms.clone(), device };
        let (b, n) = (2, 3);
        let frame = 3 * 40 * 40;
        let obs = ObsWindows {
            states: (0..b * 2 * 2).map(|i| i as f32 * 0.3).collect(),
            images: vec![crate::dataset::CameraFrames {
                camera: "agentview".into(),
                height: 40,
                width: 40,
                pixels: (0..b * 2 * frame).map(|i| (i * 7 % 251) as u8).collect(),
            }],
        };
        let chunks: Vec<f32> = Rng::new(4).normals(b * n * 2).iter().map(|v| v.clamp(-1.0, 1.0)).collect();
        let scores = scorer.score(&obs, b, n, &chunks);
        let input = window_input(&obs, b, &scorer.opts.encoder, &norms[STATE], &scorer.device).repeat_interleave(n);
        let actions = tensor_from_vec(norms[ACTION].normalize(&chunks), [b * n, 2, 1], &scorer.device);
        let direct = tensor_to_vec(scorer.critic.score(&input, actions, None, scorer.opts.action_slots()));
        assert_eq!(scores.len(), b * n);
        for (a, c) in scores.iter().zip(&direct) {
            assert!((a - c).abs() < 1e-5, "{scores:?} vs {direct:?}");
        }
        let mut opts = PolicyOptions::chi(encoder, 1);
        (opts.horizon, opts.down_dims, opts.n_groups, opts.step_embed_dim) = (4, vec![8, 16], 4, 8);
        let device = Device::flex();
        let trainer = PolicyTrainer::new(opts, crate::model::trainer::TrainOptions::default(), &device);
        let policy = DiffusionChunkPolicy::new(trainer, norms, 2, &device);
        let noise = Rng::new(5).normals(b * 4);
        let chunks = policy.propose(&obs, b, 1, &noise);
        assert_eq!(chunks.len(), b * 4);
        let mut dark = obs.clone();
        dark.images[0].pixels.fill(0);
        assert_ne!(chunks, policy.propose(&dark, b, 1, &noise), "the policy reads the images");
    }
}
