//! The trainer of the Diffusion Policy, its workspace as diffusion_policy calls it: the online
//! policy on an autodiff device, the AdamW optimiser (Chi et al.'s settings, shared with the
//! critic's trainer), the EMA copy used for evaluation and sampling, and the noise schedule.
//! One step is the data-parallel backward of `shard.rs` followed by one optimiser step and one
//! EMA update.

use burn::module::Module;
use burn::optim::{AdamWConfig, ModuleOptimizer};
use burn::tensor::{Device, Tensor};

use super::adapter::Condition;
use super::diffusion::NoiseSchedule;
use super::ema::{Ema, EmaSchedule};
use super::encoder::ObsInput;
use super::policy::{DiffusionPolicy, PolicyBatch, PolicyOptions};
use super::rng::Rng;

/// Options of policy training.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrainOptions {
    pub lr: f64,
    pub weight_decay: f32,
    pub ema: EmaSchedule,
    /// Data-parallel shards of each training batch (see [`DiffusionPolicy::backward_sharded`]);
    /// 0 and 1 are one pass. A fixed number, so that the result does not depend on the thread
    /// count (the pipeline uses its backend's `BackendKind::train_shards`).
    #[serde(default)]
    pub shards: usize,
}

impl Default for TrainOptions {
    fn default() -> Self {
        // Chi et al.: AdamW lr 1e-4, betas (0.95, 0.999), eps 1e-8, weight decay 1e-6.
        Self { lr: 1e-4, weight_decay: 1e-6, ema: EmaSchedule::default(), shards: 1 }
    }
}

/// AdamW with Chi et al.'s betas and epsilon: the optimiser of the policy and of the critic.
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
        let (value, grads) = self.model.grads(batch, &self.schedule, rng, self.train.shards);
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
    use crate::model::policy::tests::tiny;
    use crate::model::{tensor_from_vec, tensor_to_vec};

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
}
