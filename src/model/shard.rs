//! Data-parallel training of the Diffusion Policy: a batch is split into contiguous row ranges,
//! *shards*, whose forward and backward passes run at once on rayon's pool, each on a fork of the
//! model; the shards' gradients are summed before one optimiser step. Every random number of the
//! step is drawn for the whole batch first and every shard divides by the whole batch's count,
//! so the sharded step computes what one pass would (see `docs/models.md`, "The training step is
//! data-parallel"). The shard count is a fixed setting (`TrainOptions::shards`), never the pool's
//! width: it sets the order of the gradients' float additions, so the same count gives the same
//! bits on any number of threads.
//!
//! The policy itself (`policy.rs`) knows one pass over one batch; the trainers (`trainer.rs`,
//! `pipeline::learn`'s two-rate step) call the sharded backward defined here.

use burn::module::Module;
use burn::optim::{GradientsAccumulator, GradientsParams};
use burn::tensor::Gradients;

use super::diffusion::{NoiseSchedule, denoising_denominator};
use super::policy::{DiffusionPolicy, LossDraws, PolicyBatch};
use super::rng::Rng;

impl DiffusionPolicy {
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

/// Sums per-shard gradients of `module`'s parameters.
pub fn sum_grads<M: Module>(module: &M, parts: Vec<GradientsParams>) -> GradientsParams {
    let mut acc = GradientsAccumulator::<M>::new();
    for part in parts {
        acc.accumulate(module, part);
    }
    acc.grads()
}

#[cfg(test)]
mod tests {
    use burn::tensor::{Device, Tensor};

    use super::*;
    use crate::model::adapter::Condition;
    use crate::model::encoder::ObsInput;
    use crate::model::policy::tests::tiny;
    use crate::model::{tensor_from_vec, tensor_to_vec};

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
