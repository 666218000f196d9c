//! The Diffusion Policy: observation encoder → (condition adapter) → global condition of the
//! conditional U-Net, trained with the DDPM denoising loss and sampled with DDIM. Also the
//! trainer that owns the optimiser (AdamW) and the EMA copy used for evaluation.

use burn::module::Module;
use burn::optim::{AdamWConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor};

use super::adapter::{Condition, ConditionAdapter};
use super::diffusion::{NoiseSchedule, denoising_loss, normal_tensor};
use super::ema::{Ema, EmaSchedule};
use super::encoder::{EncoderOptions, ObsEncoder, ObsInput};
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
            adapter: opts
                .adapter_embed_dim
                .map(|e| ConditionAdapter::new(e, opts.encoder.feature_dim(), device)),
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
        let feature = self.encoder.forward(obs, rng);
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
        let device = batch.actions.device();
        let [b, h, d] = batch.actions.dims();
        let cond = self.global_condition(&batch.obs, batch.conditions.as_deref(), Some(rng));
        let timesteps: Vec<usize> = (0..b).map(|_| rng.below(schedule.train_steps())).collect();
        let noise = normal_tensor(rng, [b, h, d], &device);
        let noisy = schedule.add_noise(batch.actions.clone(), noise.clone(), &timesteps);
        let t: Vec<f32> = timesteps.iter().map(|&t| t as f32).collect();
        let pred = self.unet.forward(noisy, &t, cond);
        denoising_loss(pred, noise, batch.action_mask.clone())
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
        assert!(
            b > 0 && total % b == 0,
            "noise rows ({total}) must be a multiple of the observation rows ({b})"
        );
        let n = total / b;
        let conditions = condition.map(|c| vec![c; b]);
        let cond = self.global_condition(obs, conditions.as_deref(), None); // [B, F]
        let cond = if n == 1 { cond } else { repeat_rows(cond, n) }; // [B·N, F]
        schedule.ddim_sample(noise, ddim_steps, true, |x, t| {
            self.unet.forward(x, &vec![t as f32; total], cond.clone())
        })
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
        self.devices()
            .into_iter()
            .next()
            .expect("a policy has parameters")
    }
}

/// `[B, F]` → `[B·n, F]`, each row repeated `n` times consecutively.
pub fn repeat_rows(x: Tensor<2>, n: usize) -> Tensor<2> {
    let [b, f] = x.dims();
    x.unsqueeze_dim::<3>(1)
        .expand([b, n, f])
        .reshape([b * n, f])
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

/// Options of policy training.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrainOptions {
    pub lr: f64,
    pub weight_decay: f32,
    pub ema: EmaSchedule,
}

impl Default for TrainOptions {
    fn default() -> Self {
        // Chi et al.: AdamW lr 1e-4, betas (0.95, 0.999), eps 1e-8, weight decay 1e-6.
        Self {
            lr: 1e-4,
            weight_decay: 1e-6,
            ema: EmaSchedule::default(),
        }
    }
}

pub fn adamw(weight_decay: f32) -> ModuleOptimizer {
    AdamWConfig::new()
        .with_beta_1(0.95)
        .with_beta_2(0.999)
        .with_epsilon(1e-8)
        .with_weight_decay(weight_decay)
        .init()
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
        Self {
            opts,
            train,
            model,
            ema,
            optim,
            schedule,
            steps: 0,
        }
    }

    /// One optimiser step; returns the loss. `lr` overrides the configured rate (for schedules).
    pub fn step(&mut self, batch: &PolicyBatch, lr: Option<f64>, rng: &mut Rng) -> f32 {
        let loss = self.model.loss(batch, &self.schedule, rng);
        let value = super::tensor_to_vec(loss.clone().detach())[0];
        let grads = GradientsParams::from_grads(loss.backward(), &self.model);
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
        let obs = ObsInput::lowdim(tensor_from_vec(
            vec![0.1, -0.2, 0.3, 0.4],
            [2, 1, 2],
            &device,
        ));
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
        let obs = ObsInput::lowdim(tensor_from_vec(
            vec![0.1, -0.2, 0.3, 0.4, 0.9, -0.9],
            [3, 1, 2],
            &device,
        ));
        let noise = normal_tensor(&mut Rng::new(2), [3, 4, 1], &device);
        let base =
            tensor_to_vec(pretrained.sample_from_noise(&obs, noise.clone(), 5, &schedule, None));
        for c in [Condition::Good, Condition::Bad, Condition::Null] {
            let out = tensor_to_vec(adapted.sample_from_noise(
                &obs,
                noise.clone(),
                5,
                &schedule,
                Some(c),
            ));
            assert_eq!(out, base, "condition {c:?}");
        }
    }

    #[test]
    fn adapter_learns_to_separate_conditions() {
        // After fine-tuning with good → +0.8, bad → −0.8, the conditions give different chunks.
        let device = Device::flex();
        device.seed(3);
        let opts = tiny(Some(4));
        let mut trainer = PolicyTrainer::new(
            opts.clone(),
            TrainOptions {
                lr: 3e-3,
                ..Default::default()
            },
            &device,
        );
        let ad = device.clone().autodiff();
        let mut rng = Rng::new(9);
        let b = 32;
        for _ in 0..150 {
            let conditions: Vec<Condition> = (0..b)
                .map(|i| {
                    if i % 2 == 0 {
                        Condition::Good
                    } else {
                        Condition::Bad
                    }
                })
                .collect();
            let acts: Vec<f32> = conditions
                .iter()
                .flat_map(|c| vec![if *c == Condition::Good { 0.8 } else { -0.8 }; 4])
                .collect();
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
        assert!(
            mean(&good) > 0.4 && mean(&bad) < -0.4,
            "good {} bad {}",
            mean(&good),
            mean(&bad)
        );
    }

    #[test]
    fn tiny_policy_fits_a_bimodal_action_distribution() {
        // Actions are +0.7 or −0.7 with equal probability, independent of the observation:
        // a mean-regressing model would answer 0; the DP must sample both modes.
        let device = Device::flex();
        device.seed(7);
        let opts = tiny(None);
        let mut trainer = PolicyTrainer::new(
            opts,
            TrainOptions {
                lr: 3e-3,
                ..Default::default()
            },
            &device,
        );
        let ad = device.clone().autodiff();
        let mut rng = Rng::new(11);
        let b = 64;
        for _ in 0..300 {
            let acts: Vec<f32> = (0..b)
                .flat_map(|_| vec![if rng.uniform() < 0.5 { 0.7 } else { -0.7 }; 4])
                .collect();
            let batch = PolicyBatch {
                obs: ObsInput::lowdim(Tensor::zeros([b, 1, 2], &ad)),
                actions: tensor_from_vec(acts, [b, 4, 1], &ad),
                conditions: None,
                action_mask: None,
            };
            trainer.step(&batch, None, &mut rng);
        }
        let obs = ObsInput::lowdim(Tensor::zeros([1, 1, 2], &device));
        let samples = tensor_to_vec(trainer.model.valid().sample(
            &obs,
            64,
            10,
            &trainer.schedule,
            None,
            1,
            4,
            &mut Rng::new(4),
        ));
        let chunk_means: Vec<f32> = samples
            .chunks(4)
            .map(|c| c.iter().sum::<f32>() / 4.0)
            .collect();
        let near = |m: f32| {
            chunk_means
                .iter()
                .filter(|v| (**v - m).abs() < 0.25)
                .count()
        };
        let (pos, neg) = (near(0.7), near(-0.7));
        assert!(
            pos >= 12 && neg >= 12,
            "modes: +{pos} −{neg} of 64: {chunk_means:?}"
        );
        assert!(pos + neg >= 50, "most samples near a mode: +{pos} −{neg}");
    }
}
