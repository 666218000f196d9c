//! Exponential moving averages of a module's parameters: the EMA copy of the Diffusion Policy
//! used for evaluation (Chi et al.'s `EMAModel`: decay `1 − (1 + step)^{−0.75}`, capped at
//! 0.9999) and the Polyak-averaged critic targets (fixed rate `τ`, SPEC `critic.target_ema`).

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::Tensor;

struct Collect {
    params: Vec<Tensor<1>>,
}

impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let t = param.val().detach().inner();
        let n = t.shape().num_elements();
        self.params.push(t.reshape([n]));
    }
}

struct Blend {
    online: std::vec::IntoIter<Tensor<1>>,
    /// Weight of the old average.
    decay: f64,
}

impl ModuleMapper for Blend {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let online = self.online.next().expect("the EMA copy and the online module have the same parameters");
        let decay = self.decay;
        param.map(|avg| {
            let dims = avg.dims();
            let device = avg.device();
            let online = online.reshape(dims).to_device(&device);
            if decay == 0.0 { online } else { avg.detach().mul_scalar(decay) + online.mul_scalar(1.0 - decay) }
        })
    }
}

/// `average ← decay · average + (1 − decay) · online`, parameter by parameter. The two modules
/// must have the same structure; `online` may live on an autodiff device (its values are read
/// detached), `average` anywhere.
pub fn blend_into<M: Module>(average: M, online: &M, decay: f64) -> M {
    let mut collect = Collect { params: Vec::new() };
    online.visit(&mut collect);
    let mut blend = Blend { online: collect.params.into_iter(), decay };
    average.map(&mut blend)
}

/// Chi et al.'s EMA schedule (`diffusion_policy/model/diffusion/ema_model.py`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EmaSchedule {
    pub power: f64,
    pub inv_gamma: f64,
    pub min_value: f64,
    pub max_value: f64,
    pub update_after_step: u64,
}

impl Default for EmaSchedule {
    fn default() -> Self {
        Self { power: 0.75, inv_gamma: 1.0, min_value: 0.0, max_value: 0.9999, update_after_step: 0 }
    }
}

impl EmaSchedule {
    /// Decay at the `optimization_step`-th update (counted from 0).
    pub fn decay(&self, optimization_step: u64) -> f64 {
        let step = optimization_step as f64 - self.update_after_step as f64 - 1.0;
        if step <= 0.0 {
            return 0.0;
        }
        let value = 1.0 - (1.0 + step / self.inv_gamma).powf(-self.power);
        value.clamp(self.min_value, self.max_value)
    }
}

/// An EMA copy of a module, on an inference (non-autodiff) device.
#[derive(Debug, Clone)]
pub struct Ema<M: Module> {
    pub model: M,
    pub schedule: EmaSchedule,
    pub optimization_step: u64,
}

impl<M: Module> Ema<M> {
    /// Starts the average at the online module's values (detached).
    pub fn new(online: &M, schedule: EmaSchedule) -> Self {
        Self { model: online.valid(), schedule, optimization_step: 0 }
    }

    /// Blends in the online module after an optimiser step; returns the decay used.
    pub fn update(&mut self, online: &M) -> f64 {
        let decay = self.schedule.decay(self.optimization_step);
        let model = self.model.clone();
        self.model = blend_into(model, online, decay);
        self.optimization_step += 1;
        decay
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::{Linear, LinearConfig};
    use burn::tensor::Device;

    fn weights(l: &Linear) -> Vec<f32> {
        super::super::tensor_to_vec(l.weight.val())
    }

    #[test]
    fn ema_decay_schedule() {
        let s = EmaSchedule::default();
        assert_eq!(s.decay(0), 0.0);
        assert_eq!(s.decay(1), 0.0);
        assert!((s.decay(2) - (1.0 - 2f64.powf(-0.75))).abs() < 1e-12);
        assert_eq!(s.decay(10_000_000_000), 0.9999);
    }

    #[test]
    fn ema_update_blends_parameters() {
        let device = Device::flex();
        let a = LinearConfig::new(2, 2).init(&device);
        let b = LinearConfig::new(2, 2).init(&device);
        let (wa, wb) = (weights(&a), weights(&b));
        let mixed = blend_into(a.clone(), &b, 0.75);
        let wm = weights(&mixed);
        for i in 0..4 {
            assert!((wm[i] - (0.75 * wa[i] + 0.25 * wb[i])).abs() < 1e-6);
        }
        // Through the schedule: the first two updates copy the online weights (decay 0),
        // the third blends with decay 1 − 2^{-0.75}.
        let mut ema = Ema::new(&a, EmaSchedule::default());
        assert_eq!(ema.update(&b), 0.0);
        assert_eq!(weights(&ema.model), wb);
        ema.update(&b);
        let d = ema.update(&a);
        let we = weights(&ema.model);
        for i in 0..4 {
            assert!((we[i] as f64 - (d * wb[i] as f64 + (1.0 - d) * wa[i] as f64)).abs() < 1e-6);
        }
    }
}
