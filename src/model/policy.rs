//! The Diffusion Policy: observation encoder → (condition adapter) → global condition of the
//! conditional U-Net, trained with the DDPM denoising loss and sampled with DDIM. Also the
//! trainer that owns the optimiser (AdamW) and the EMA copy used for evaluation.

use burn::module::Module;
use burn::optim::{AdamWConfig, GradientsAccumulator, GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Gradients, Tensor};

use super::adapter::{Condition, ConditionAdapter};
use super::diffusion::{NoiseSchedule, denoising_denominator, denoising_loss_part, normal_tensor};
use super::ema::{Ema, EmaSchedule};
use super::encoder::{CropDraws, EncoderOptions, ObsEncoder, ObsInput};
use super::rng::Rng;
use super::unet::{ConditionalUnet1d, UnetOptions};

/// Everything that defines a Diffusion Policy's shapes (stored in checkpoints).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PolicyOptions {
    pub encoder: EncoderOptions,
    pub action_dim: usize,
    /// Predicted horizon `H_p` (Chi et al.: 16).
    pub horizon: usize,
    /// Executed actions `H_a` (SPEC: 8), starting at index `H_o − 1` of the prediction.
    pub action_steps: usize,
    pub down_dims: Vec<usize>,
    pub kernel_size: usize,
    pub n_groups: usize,
    pub step_embed_dim: usize,
    pub train_steps: usize,
    /// Width of the condition embedding; `None` for a policy without adapter.
    pub adapter_embed_dim: Option<usize>,
}

impl PolicyOptions {
    /// Chi et al.'s U-Net defaults over a given encoder.
    pub fn chi(encoder: EncoderOptions, action_dim: usize) -> Self {
        Self {
            encoder,
            action_dim,
            horizon: 16,
            action_steps: 8,
            down_dims: vec![256, 512, 1024],
            kernel_size: 5,
            n_groups: 8,
            step_embed_dim: 256,
            train_steps: 100,
            adapter_embed_dim: None,
        }
    }

    pub fn unet(&self) -> UnetOptions {
        UnetOptions {
            action_dim: self.action_dim,
            global_cond_dim: self.encoder.feature_dim(),
            down_dims: self.down_dims.clone(),
            kernel_size: self.kernel_size,
            n_groups: self.n_groups,
            step_embed_dim: self.step_embed_dim,
        }
    }

    /// First executed action within the predicted horizon (`H_o − 1`, as in Chi et al.).
    pub fn action_start(&self) -> usize {
        self.encoder.obs_horizon - 1
    }
}

/// The denoiser `ε_θ(x_t, t, o, c)`.
#[derive(Module, Debug)]
pub struct DiffusionPolicy {
    pub encoder: ObsEncoder,
    pub adapter: Option<ConditionAdapter>,
    pub unet: ConditionalUnet1d,
}

impl DiffusionPolicy {
    pub fn new(opts: &PolicyOptions, device: &Device) -> Self {
        Self {
            encoder: ObsEncoder::new(&opts.encoder, device),
            adapter: opts.adapter_embed_dim.map(|e| ConditionAdapter::new(e, opts.encoder.feature_dim(), device)),
            unet: ConditionalUnet1d::new(&opts.unet(), device),
        }
    }

    /// Adds a fresh (identity-initialised) condition adapter to a pretrained policy.
    pub fn with_adapter(mut self, embed_dim: usize, feature_dim: usize, device: &Device) -> Self {
        self.adapter = Some(ConditionAdapter::new(embed_dim, feature_dim, device));
        self
    }

    /// The global condition `[B, F]`: the observation feature plus the adapter's term.
    pub fn global_condition(
        &self,
        obs: &ObsInput,
        conditions: Option<&[Condition]>,
        rng: Option<&mut Rng>,
    ) -> Tensor<2> {
        self.adapt(self.encoder.forward(obs, rng), conditions)
    }

    /// The adapter's term added to an observation feature `[B, F]` (`Null` when no conditions
    /// are given); the feature itself for a policy without adapter.
    fn adapt(&self, feature: Tensor<2>, conditions: Option<&[Condition]>) -> Tensor<2> {
        match (&self.adapter, conditions) {
            (Some(adapter), Some(c)) => adapter.forward(feature, c),
            (Some(adapter), None) => {
                let b = feature.dims()[0];
                adapter.forward(feature, &vec![Condition::Null; b])
            }
            (None, _) => feature,
        }
    }

    /// DDPM loss on one batch: random `t`, random `ε`, predict `ε` from `x_t`.
    pub fn loss(&self, batch: &PolicyBatch, schedule: &NoiseSchedule, rng: &mut Rng) -> Tensor<1> {
        let draws = self.draw(batch, schedule, rng);
        let denominator = denoising_denominator(batch.actions.dims(), batch.action_mask.as_ref());
        self.loss_part(batch, schedule, &draws, denominator)
    }

    /// The random numbers of one denoising step over `batch`: the encoder's crops, then `t` and
    /// `ε` per sample (the order [`loss`](Self::loss) has always drawn them in).
    pub fn draw(&self, batch: &PolicyBatch, schedule: &NoiseSchedule, rng: &mut Rng) -> LossDraws {
        let crops = self.encoder.draw_crops(&batch.obs, rng);
        let [b, h, d] = batch.actions.dims();
        let timesteps = (0..b).map(|_| rng.below(schedule.train_steps())).collect();
        let noise = normal_tensor(rng, [b, h, d], &batch.actions.device());
        LossDraws { crops, timesteps, noise }
    }

    /// The loss terms of `batch` (a whole batch or one shard of it) over `denominator`.
    fn loss_part(
        &self,
        batch: &PolicyBatch,
        schedule: &NoiseSchedule,
        draws: &LossDraws,
        denominator: f64,
    ) -> Tensor<1> {
        let feature = self.encoder.forward_with(&batch.obs, Some(&draws.crops));
        let cond = self.adapt(feature, batch.conditions.as_deref());
        let noisy = schedule.add_noise(batch.actions.clone(), draws.noise.clone(), &draws.timesteps);
        let t: Vec<f32> = draws.timesteps.iter().map(|&t| t as f32).collect();
        let pred = self.unet.forward(noisy, &t, cond);
        denoising_loss_part(pred, draws.noise.clone(), batch.action_mask.clone(), denominator)
    }

    /// Forward and backward of the denoising loss, data-parallel: the batch is split into
    /// `shards` contiguous row ranges that run at once on rayon's pool, each on a fork of this
    /// model (its own autodiff graph over the same parameter ids). `collect` turns one shard's
    /// gradients into what the caller sums (e.g. [`GradientsParams`]); it gets the shard's fork,
    /// whose parameters carry those gradients.
    ///
    /// The random numbers are drawn for the whole batch first, and every shard divides by the
    /// whole batch's element count, so the shards' losses and gradients add up to those of one
    /// pass: the shard count changes only the order of float additions. Returns the batch loss
    /// and one `collect` result per shard, in row order.
    pub fn backward_sharded<T: Send>(
        &self,
        batch: &PolicyBatch,
        schedule: &NoiseSchedule,
        rng: &mut Rng,
        shards: usize,
        collect: impl Fn(&DiffusionPolicy, Gradients) -> T + Sync,
    ) -> (f32, Vec<T>) {
        use rayon::prelude::*;
        let draws = self.draw(batch, schedule, rng);
        let denominator = denoising_denominator(batch.actions.dims(), batch.action_mask.as_ref());
        let b = batch.actions.dims()[0];
        let ranges = shard_ranges(b, shards);
        let run = |model: &DiffusionPolicy, part: &PolicyBatch, draws: &LossDraws| {
            let loss = model.loss_part(part, schedule, draws, denominator);
            let value = super::tensor_to_vec(loss.clone().detach())[0];
            (value, collect(model, loss.backward()))
        };
        if ranges.len() == 1 {
            let (value, out) = run(self, batch, &draws);
            return (value, vec![out]);
        }
        let h_o = batch.obs.obs_horizon();
        let device = self.device();
        let parts: Vec<(f32, T)> = ranges
            .par_iter()
            .map(|&(start, len)| {
                let fork = self.clone().fork(&device);
                let part = batch.rows(start, len);
                run(&fork, &part, &draws.rows(start, len, h_o))
            })
            .collect();
        let loss = parts.iter().map(|(v, _)| v).sum();
        (loss, parts.into_iter().map(|(_, t)| t).collect())
    }

    /// The loss and its gradients for every parameter, over `shards` data-parallel shards (see
    /// [`backward_sharded`](Self::backward_sharded)).
    pub fn grads(
        &self,
        batch: &PolicyBatch,
        schedule: &NoiseSchedule,
        rng: &mut Rng,
        shards: usize,
    ) -> (f32, GradientsParams) {
        let (loss, parts) = self
            .backward_sharded(batch, schedule, rng, shards, |model, grads| GradientsParams::from_grads(grads, model));
        (loss, sum_grads(self, parts))
    }

    /// Denoises `noise` `[B·N, H_p, D_a]` with DDIM; `obs` has `B` rows and each is used for `N`
    /// consecutive chunks. Returns normalised chunks `[B·N, H_p, D_a]` in `[−1, 1]`.
    pub fn sample_from_noise(
        &self,
        obs: &ObsInput,
        noise: Tensor<3>,
        ddim_steps: usize,
        schedule: &NoiseSchedule,
        condition: Option<Condition>,
    ) -> Tensor<3> {
        let b = obs.batch_size();
        let total = noise.dims()[0];
        assert!(b > 0 && total % b == 0, "noise rows ({total}) must be a multiple of the observation rows ({b})");
        let n = total / b;
        let conditions = condition.map(|c| vec![c; b]);
        let cond = self.global_condition(obs, conditions.as_deref(), None); // [B, F]
        let cond = if n == 1 { cond } else { repeat_rows(cond, n) }; // [B·N, F]
        schedule.ddim_sample(noise, ddim_steps, true, |x, t| self.unet.forward(x, &vec![t as f32; total], cond.clone()))
    }

    /// Samples `n` chunks per observation row: `[B·N, H_p, D_a]`, row `b·N + i`.
    pub fn sample(
        &self,
        obs: &ObsInput,
        n: usize,
        ddim_steps: usize,
        schedule: &NoiseSchedule,
        condition: Option<Condition>,
        action_dim: usize,
        horizon: usize,
        rng: &mut Rng,
    ) -> Tensor<3> {
        let device = self.device();
        let noise = normal_tensor(rng, [obs.batch_size() * n, horizon, action_dim], &device);
        self.sample_from_noise(obs, noise, ddim_steps, schedule, condition)
    }

    pub fn device(&self) -> Device {
        self.devices().into_iter().next().expect("a policy has parameters")
    }
}

/// `[B, F]` → `[B·n, F]`, each row repeated `n` times consecutively.
pub fn repeat_rows(x: Tensor<2>, n: usize) -> Tensor<2> {
    let [b, f] = x.dims();
    x.unsqueeze_dim::<3>(1).expand([b, n, f]).reshape([b * n, f])
}

/// The random numbers of one denoising step over a batch (see [`DiffusionPolicy::draw`]).
#[derive(Debug, Clone)]
pub struct LossDraws {
    pub crops: CropDraws,
    pub timesteps: Vec<usize>,
    /// `ε`, `[B, H_p, D_a]`.
    pub noise: Tensor<3>,
}

impl LossDraws {
    /// The draws of samples `start..start + len`.
    pub fn rows(&self, start: usize, len: usize, obs_horizon: usize) -> Self {
        Self {
            crops: self.crops.rows(start, len, obs_horizon),
            timesteps: self.timesteps[start..start + len].to_vec(),
            noise: self.noise.clone().narrow(0, start, len),
        }
    }
}

/// `shards` contiguous `(start, len)` row ranges over `rows` rows, as even as possible (at most
/// `rows` ranges, never an empty one; 0 shards means one).
pub fn shard_ranges(rows: usize, shards: usize) -> Vec<(usize, usize)> {
    let n = shards.clamp(1, rows.max(1));
    let (base, extra) = (rows / n, rows % n);
    let mut start = 0;
    (0..n)
        .map(|i| {
            let len = base + usize::from(i < extra);
            let range = (start, len);
            start += len;
            range
        })
        .collect()
}

/// The data-parallel shard count in effect for a configured one: `shards`, or for 0 one per
/// worker thread of rayon's pool (the pool the CPU backend runs on).
pub fn shard_count(shards: usize) -> usize {
    if shards == 0 { rayon::current_num_threads().max(1) } else { shards }
}

/// Sums per-shard gradients of `module`'s parameters.
pub fn sum_grads<M: Module>(module: &M, parts: Vec<GradientsParams>) -> GradientsParams {
    let mut acc = GradientsAccumulator::<M>::new();
    for part in parts {
        acc.accumulate(module, part);
    }
    acc.grads()
}

/// One training batch of the policy.
#[derive(Debug, Clone)]
pub struct PolicyBatch {
    pub obs: ObsInput,
    /// Normalised actions `[B, H_p, D_a]`.
    pub actions: Tensor<3>,
    /// `c_t` per row, for a policy with adapter.
    pub conditions: Option<Vec<Condition>>,
    /// 1 for real actions, 0 for padding past the episode end: `[B, H_p]`.
    pub action_mask: Option<Tensor<2>>,
}

impl PolicyBatch {
    /// Samples `start..start + len`.
    pub fn rows(&self, start: usize, len: usize) -> Self {
        Self {
            obs: self.obs.rows(start, len),
            actions: self.actions.clone().narrow(0, start, len),
            conditions: self.conditions.as_ref().map(|c| c[start..start + len].to_vec()),
            action_mask: self.action_mask.as_ref().map(|m| m.clone().narrow(0, start, len)),
        }
    }
}

/// Options of policy training.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrainOptions {
    pub lr: f64,
    pub weight_decay: f32,
    pub ema: EmaSchedule,
    /// Data-parallel shards of each training batch (see [`DiffusionPolicy::backward_sharded`]);
    /// 0: one per worker thread ([`shard_count`]).
    #[serde(default)]
    pub shards: usize,
}

impl Default for TrainOptions {
    fn default() -> Self {
        // Chi et al.: AdamW lr 1e-4, betas (0.95, 0.999), eps 1e-8, weight decay 1e-6.
        Self { lr: 1e-4, weight_decay: 1e-6, ema: EmaSchedule::default(), shards: 0 }
    }
}

pub fn adamw(weight_decay: f32) -> ModuleOptimizer {
    AdamWConfig::new().with_beta_1(0.95).with_beta_2(0.999).with_epsilon(1e-8).with_weight_decay(weight_decay).init()
}

/// Owns the trained policy (on an autodiff device), its optimiser and its EMA copy.
pub struct PolicyTrainer {
    pub opts: PolicyOptions,
    pub train: TrainOptions,
    pub model: DiffusionPolicy,
    pub ema: Ema<DiffusionPolicy>,
    pub optim: ModuleOptimizer,
    pub schedule: NoiseSchedule,
    pub steps: u64,
}

impl PolicyTrainer {
    /// A fresh policy on `device` (an inference device; autodiff is enabled here).
    pub fn new(opts: PolicyOptions, train: TrainOptions, device: &Device) -> Self {
        let model = DiffusionPolicy::new(&opts, &device.clone().autodiff());
        Self::from_model(opts, train, model)
    }

    /// Continues from an existing policy (e.g. warm start for post-training).
    pub fn from_model(opts: PolicyOptions, train: TrainOptions, model: DiffusionPolicy) -> Self {
        let device = model.device().autodiff();
        let model = model.fork(&device).train();
        let ema = Ema::new(&model, train.ema.clone());
        let schedule = NoiseSchedule::squaredcos_cap_v2(opts.train_steps);
        let optim = adamw(train.weight_decay);
        Self { opts, train, model, ema, optim, schedule, steps: 0 }
    }

    /// One optimiser step; returns the loss. `lr` overrides the configured rate (for schedules).
    pub fn step(&mut self, batch: &PolicyBatch, lr: Option<f64>, rng: &mut Rng) -> f32 {
        let (value, grads) = self.model.grads(batch, &self.schedule, rng, shard_count(self.train.shards));
        let model = self.model.clone();
        self.model = self.optim.step(lr.unwrap_or(self.train.lr), model, grads);
        self.ema.update(&self.model);
        self.steps += 1;
        value
    }

    /// Draws `n` chunks per observation from the EMA policy (unnormalised by the caller).
    pub fn sample_ema(
        &self,
        obs: &ObsInput,
        n: usize,
        ddim_steps: usize,
        condition: Option<Condition>,
        rng: &mut Rng,
    ) -> Tensor<3> {
        self.ema.model.sample(
            obs,
            n,
            ddim_steps,
            &self.schedule,
            condition,
            self.opts.action_dim,
            self.opts.horizon,
            rng,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{tensor_from_vec, tensor_to_vec};

    fn tiny(adapter: Option<usize>) -> PolicyOptions {
        PolicyOptions {
            encoder: EncoderOptions::lowdim(1, 2, 16, 8),
            action_dim: 1,
            horizon: 4,
            action_steps: 2,
            down_dims: vec![16, 32],
            kernel_size: 3,
            n_groups: 4,
            step_embed_dim: 16,
            train_steps: 100,
            adapter_embed_dim: adapter,
        }
    }

    #[test]
    fn ddim_with_fixed_noise_is_deterministic() {
        let device = Device::flex();
        let opts = tiny(None);
        let policy = DiffusionPolicy::new(&opts, &device);
        let schedule = NoiseSchedule::squaredcos_cap_v2(100);
        let obs = ObsInput::lowdim(tensor_from_vec(vec![0.1, -0.2, 0.3, 0.4], [2, 1, 2], &device));
        let noise = normal_tensor(&mut Rng::new(5), [6, 4, 1], &device);
        let a = tensor_to_vec(policy.sample_from_noise(&obs, noise.clone(), 10, &schedule, None));
        let b = tensor_to_vec(policy.sample_from_noise(&obs, noise, 10, &schedule, None));
        assert_eq!(a, b);
        assert!(a.iter().all(|v| v.is_finite()));
        let other = tensor_to_vec(policy.sample_from_noise(
            &obs,
            normal_tensor(&mut Rng::new(6), [6, 4, 1], &device),
            10,
            &schedule,
            None,
        ));
        assert_ne!(a, other);
    }

    #[test]
    fn adapter_is_the_identity_at_initialisation() {
        let device = Device::flex();
        device.seed(1);
        let pretrained = DiffusionPolicy::new(&tiny(None), &device);
        let adapted = pretrained.clone().with_adapter(4, 8, &device);
        let schedule = NoiseSchedule::squaredcos_cap_v2(100);
        let obs = ObsInput::lowdim(tensor_from_vec(vec![0.1, -0.2, 0.3, 0.4, 0.9, -0.9], [3, 1, 2], &device));
        let noise = normal_tensor(&mut Rng::new(2), [3, 4, 1], &device);
        let base = tensor_to_vec(pretrained.sample_from_noise(&obs, noise.clone(), 5, &schedule, None));
        for c in [Condition::Good, Condition::Bad, Condition::Null] {
            let out = tensor_to_vec(adapted.sample_from_noise(&obs, noise.clone(), 5, &schedule, Some(c)));
            assert_eq!(out, base, "condition {c:?}");
        }
    }

    #[test]
    fn adapter_learns_to_separate_conditions() {
        // After fine-tuning with good → +0.8, bad → −0.8, the conditions give different chunks.
        let device = Device::flex();
        device.seed(3);
        let opts = tiny(Some(4));
        let mut trainer = PolicyTrainer::new(opts.clone(), TrainOptions { lr: 3e-3, ..Default::default() }, &device);
        let ad = device.clone().autodiff();
        let mut rng = Rng::new(9);
        let b = 32;
        for _ in 0..150 {
            let conditions: Vec<Condition> =
                (0..b).map(|i| if i % 2 == 0 { Condition::Good } else { Condition::Bad }).collect();
            let acts: Vec<f32> =
                conditions.iter().flat_map(|c| vec![if *c == Condition::Good { 0.8 } else { -0.8 }; 4]).collect();
            let batch = PolicyBatch {
                obs: ObsInput::lowdim(Tensor::zeros([b, 1, 2], &ad)),
                actions: tensor_from_vec(acts, [b, 4, 1], &ad),
                conditions: Some(conditions),
                action_mask: None,
            };
            trainer.step(&batch, None, &mut rng);
        }
        let obs = ObsInput::lowdim(Tensor::zeros([1, 1, 2], &device));
        let good = tensor_to_vec(trainer.model.valid().sample(
            &obs,
            8,
            10,
            &trainer.schedule,
            Some(Condition::Good),
            1,
            4,
            &mut Rng::new(1),
        ));
        let bad = tensor_to_vec(trainer.model.valid().sample(
            &obs,
            8,
            10,
            &trainer.schedule,
            Some(Condition::Bad),
            1,
            4,
            &mut Rng::new(1),
        ));
        let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
        assert!(mean(&good) > 0.4 && mean(&bad) < -0.4, "good {} bad {}", mean(&good), mean(&bad));
    }

    #[test]
    fn tiny_policy_fits_a_bimodal_action_distribution() {
        // Actions are +0.7 or −0.7 with equal probability, independent of the observation:
        // a mean-regressing model would answer 0; the DP must sample both modes.
        let device = Device::flex();
        device.seed(7);
        let opts = tiny(None);
        let mut trainer = PolicyTrainer::new(opts, TrainOptions { lr: 3e-3, ..Default::default() }, &device);
        let ad = device.clone().autodiff();
        let mut rng = Rng::new(11);
        let b = 64;
        for _ in 0..300 {
            let acts: Vec<f32> = (0..b).flat_map(|_| vec![if rng.uniform() < 0.5 { 0.7 } else { -0.7 }; 4]).collect();
            let batch = PolicyBatch {
                obs: ObsInput::lowdim(Tensor::zeros([b, 1, 2], &ad)),
                actions: tensor_from_vec(acts, [b, 4, 1], &ad),
                conditions: None,
                action_mask: None,
            };
            trainer.step(&batch, None, &mut rng);
        }
        let obs = ObsInput::lowdim(Tensor::zeros([1, 1, 2], &device));
        let samples =
            tensor_to_vec(trainer.model.valid().sample(&obs, 64, 10, &trainer.schedule, None, 1, 4, &mut Rng::new(4)));
        let chunk_means: Vec<f32> = samples.chunks(4).map(|c| c.iter().sum::<f32>() / 4.0).collect();
        let near = |m: f32| chunk_means.iter().filter(|v| (**v - m).abs() < 0.25).count();
        let (pos, neg) = (near(0.7), near(-0.7));
        assert!(pos >= 12 && neg >= 12, "modes: +{pos} −{neg} of 64: {chunk_means:?}");
        assert!(pos + neg >= 50, "most samples near a mode: +{pos} −{neg}");
    }

    /// Every parameter's gradient, flattened in visiting order.
    fn flat_grads(model: &DiffusionPolicy, grads: &GradientsParams) -> Vec<f32> {
        struct Collect<'a>(&'a GradientsParams, Vec<f32>);
        impl burn::module::ModuleVisitor for Collect<'_> {
            fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
                let g = self.0.get::<D>(param.id).expect("every parameter has a gradient");
                self.1.extend(tensor_to_vec(g));
            }
        }
        let mut c = Collect(grads, Vec::new());
        model.visit(&mut c);
        c.1
    }

    #[test]
    fn sharded_gradients_equal_one_pass() {
        // Uneven shards (5 rows into 2 and 3), an action mask with padding, adapter conditions and
        // a randomly cropped camera: the shards must see the rows' own crops, steps and noise, and
        // divide by the whole batch's count, or the sums differ from the single pass.
        let device = Device::flex();
        device.seed(4);
        let mut opts = tiny(Some(4));
        opts.encoder.cameras = vec![crate::model::encoder::CameraOptions {
            channels: 3,
            // Large enough that the last ResNet stage keeps a 2 × 2 map (a 1 × 1 map makes the
            // spatial softmax constant and the images irrelevant).
            height: 40,
            width: 40,
            crop: [36, 36],
            base_width: 4,
            keypoints: 4,
            feature_dim: 6,
        }];
        let ad = device.clone().autodiff();
        let model = DiffusionPolicy::new(&opts, &ad);
        let b = 5;
        let mut data = Rng::new(9);
        let batch = PolicyBatch {
            obs: ObsInput {
                lowdim: Some(tensor_from_vec(data.normals(b * 2), [b, 1, 2], &ad)),
                images: vec![tensor_from_vec(
                    data.normals(b * 3 * 1600).iter().map(|v| v.abs().min(1.0)).collect(),
                    [b, 1, 3, 40, 40],
                    &ad,
                )],
            },
            actions: tensor_from_vec(data.normals(b * 4), [b, 4, 1], &ad),
            conditions: Some(vec![Condition::Good, Condition::Bad, Condition::Null, Condition::Good, Condition::Bad]),
            action_mask: Some(tensor_from_vec(
                vec![1., 1., 1., 1., 1., 1., 0., 0., 1., 1., 1., 0., 1., 1., 1., 1., 1., 0., 0., 0.],
                [b, 4],
                &ad,
            )),
        };
        let schedule = NoiseSchedule::squaredcos_cap_v2(100);
        let (loss1, g1) = model.grads(&batch, &schedule, &mut Rng::new(3), 1);
        let reference = tensor_to_vec(model.loss(&batch, &schedule, &mut Rng::new(3)))[0];
        assert!((loss1 - reference).abs() < 1e-6, "{loss1} vs {reference}");
        let g1 = flat_grads(&model, &g1);
        assert!(g1.iter().any(|v| v.abs() > 1e-4));
        for shards in [2, 3, 5] {
            let (loss, g) = model.grads(&batch, &schedule, &mut Rng::new(3), shards);
            assert!((loss - loss1).abs() < 1e-5, "{shards} shards: {loss} vs {loss1}");
            let g = flat_grads(&model, &g);
            assert_eq!(g.len(), g1.len());
            for (a, c) in g.iter().zip(&g1) {
                assert!((a - c).abs() <= 1e-4 * c.abs().max(1e-2), "{shards} shards: {a} vs {c}");
            }
        }
        // Another seed draws other numbers: the comparison above is not between constants.
        let (other, _) = model.grads(&batch, &schedule, &mut Rng::new(4), 2);
        assert!((other - loss1).abs() > 1e-4);
    }

    #[test]
    fn shard_ranges_cover_the_rows_evenly() {
        assert_eq!(shard_ranges(5, 2), vec![(0, 3), (3, 2)]);
        assert_eq!(shard_ranges(4, 0), vec![(0, 4)]);
        assert_eq!(shard_ranges(2, 8), vec![(0, 1), (1, 1)]);
        assert_eq!(shard_ranges(256, 3), vec![(0, 86), (86, 85), (171, 85)]);
    }
}
