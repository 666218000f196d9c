//! Seeded parameter initialisation that concurrent stages cannot disturb.
//!
//! burn draws initial weights from the backend's one process-wide generator (`Device::seed`), and
//! lazily: a parameter built by an `Initializer` takes its values on first use, e.g. in the first
//! forward pass. Stages of one kind train at once (the four critics of a sweep), so "seed the
//! device, build the model" let one stage's draws interleave with another's, and a model's
//! initial weights depended on the thread schedule. [`seeded_init`] holds one process-wide lock
//! across seeding, building and materialising every parameter, so a model's initial weights
//! depend on its seed only. Nothing else of training draws from the device's generator: the
//! step's random numbers (timesteps, noise, crops, dynamics horizons) come from each stage's own
//! [`Rng`](super::rng::Rng).
//!
//! burn also gives each parameter a random id, which checkpoints record (and name the
//! optimiser's state by); [`seeded_init`] numbers them from the seed instead, so that a stage's
//! checkpoint files, not only its weights, are the same bytes on every run.

use std::sync::{Mutex, PoisonError};

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::tensor::{Bool, Device, Int, Tensor};

use super::rng::Rng;

/// Held while the device's generator is seeded and drawn from.
static DEVICE_GENERATOR: Mutex<()> = Mutex::new(());

/// Builds a module whose random initial parameters come from the device's generator seeded with
/// `seed`, with no other thread drawing in between; every parameter is initialised before the
/// lock is released (none is left lazy, to draw later from whatever state the generator is in),
/// and gets an id drawn from `seed` in visiting order. `build` must construct the module on
/// `device`'s backend; parameters it takes from elsewhere (a loaded checkpoint) keep their
/// values and are renumbered with the rest.
pub fn seeded_init<M: Module>(device: &Device, seed: u64, build: impl FnOnce() -> M) -> M {
    // A panic while building leaves no state behind that a later caller could trip on: the next
    // caller seeds afresh.
    let _guard = DEVICE_GENERATOR.lock().unwrap_or_else(PoisonError::into_inner);
    device.seed(seed);
    let module = build();
    module.visit(&mut Materialize);
    module.map(&mut Renumber(Rng::new(seed ^ PARAM_ID_DOMAIN)))
}

/// Keeps the ids' stream apart from other streams drawn from the same seed.
const PARAM_ID_DOMAIN: u64 = 0x0001_D50F_9A7A;

/// Gives every parameter it maps the next id of its stream.
struct Renumber(Rng);

impl Renumber {
    fn next(&mut self) -> ParamId {
        ParamId::from(self.0.next_u64())
    }
}

impl ModuleMapper for Renumber {
    fn map_float<const D: usize>(&mut self, mut param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        param.id = self.next();
        param
    }
    fn map_int<const D: usize>(&mut self, mut param: Param<Tensor<D, Int>>) -> Param<Tensor<D, Int>> {
        param.id = self.next();
        param
    }
    fn map_bool<const D: usize>(&mut self, mut param: Param<Tensor<D, Bool>>) -> Param<Tensor<D, Bool>> {
        param.id = self.next();
        param
    }
}

/// Initialises every parameter it visits (`Param::val` runs a lazy parameter's initialiser).
struct Materialize;

impl ModuleVisitor for Materialize {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let _ = param.val();
    }
    fn visit_int<const D: usize>(&mut self, param: &Param<Tensor<D, Int>>) {
        let _ = param.val();
    }
    fn visit_bool<const D: usize>(&mut self, param: &Param<Tensor<D, Bool>>) {
        let _ = param.val();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::policy::{DiffusionPolicy, tests::tiny};

    /// Whether each parameter has its values (or is still lazy), and its id, in visiting order.
    fn initialised(model: &DiffusionPolicy) -> Vec<(bool, ParamId)> {
        struct Collect(Vec<(bool, ParamId)>);
        impl ModuleVisitor for Collect {
            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
                self.0.push((param.is_initialized(), param.id));
            }
        }
        let mut c = Collect(Vec::new());
        model.visit(&mut c);
        c.0
    }

    // That concurrent seeded builds do not disturb each other is tested end to end, in a process
    // of its own (tests/it/determinism.rs): other unit tests of this binary seed and draw from
    // the same generator without the lock.
    #[test]
    fn no_parameter_is_left_lazy_and_ids_follow_the_seed() {
        let device = Device::flex();
        let opts = tiny(Some(4));
        let lazy = initialised(&DiffusionPolicy::new(&opts, &device));
        assert!(lazy.iter().any(|&(i, _)| !i), "burn builds parameters lazily: {lazy:?}");
        let seeded = initialised(&seeded_init(&device, 11, || DiffusionPolicy::new(&opts, &device)));
        assert_eq!(seeded.len(), lazy.len());
        assert!(seeded.iter().all(|&(i, _)| i), "{seeded:?}");
        let ids = |params: &[(bool, ParamId)]| params.iter().map(|&(_, id)| id).collect::<Vec<_>>();
        let again = initialised(&seeded_init(&device, 11, || DiffusionPolicy::new(&opts, &device)));
        assert_eq!(ids(&again), ids(&seeded), "the same seed numbers the parameters alike");
        let distinct: std::collections::BTreeSet<ParamId> = ids(&seeded).into_iter().collect();
        assert_eq!(distinct.len(), seeded.len(), "ids are unique within a model");
        let other = initialised(&seeded_init(&device, 12, || DiffusionPolicy::new(&opts, &device)));
        assert!(ids(&other).iter().all(|id| !distinct.contains(id)), "another seed, other ids");
    }
}
