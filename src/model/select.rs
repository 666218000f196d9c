//! Candidate selection at inference (SPEC "Inference"): sample `N` chunks for each of `B`
//! environments as one batch of `N·B`, score them all with `min_j Q_j`, and return the best
//! chunk of each environment with every score. `N = 1` skips the critic.

use burn::tensor::Tensor;

use super::adapter::Condition;
use super::critic::Critic;
use super::diffusion::NoiseSchedule;
use super::encoder::ObsInput;
use super::policy::DiffusionPolicy;
use super::rng::Rng;
use super::tensor_to_vec;

/// What the selection returns for `B` environments.
#[derive(Debug, Clone)]
pub struct Selection {
    /// The executed part of the chosen chunks, normalised: `[B, H_a, D_a]`.
    pub best: Tensor<3>,
    /// Index of the chosen candidate per environment.
    pub best_index: Vec<usize>,
    /// All scores, `[B][N]` flattened environment-major (empty when `N = 1`).
    pub scores: Vec<f32>,
    /// All candidates' executed chunks, `[B·N, H_a, D_a]`, row `b·N + i`.
    pub candidates: Tensor<3>,
}

/// Options of candidate selection.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SelectOptions {
    pub candidates: usize,
    pub ddim_steps: usize,
    pub action_dim: usize,
    pub horizon: usize,
    /// First executed action in the prediction (`H_o − 1`) and how many are executed (`H_a`).
    pub action_start: usize,
    pub action_steps: usize,
    /// Actions the critic's Q heads see (`H_a` or 1).
    pub critic_slots: usize,
    pub condition: Option<Condition>,
}

/// Index and value of the largest score in each row of `scores` (`n` per row).
pub fn argmax_rows(scores: &[f32], n: usize) -> Vec<usize> {
    scores
        .chunks(n)
        .map(|row| row.iter().enumerate().fold(0, |best, (i, &s)| if s > row[best] { i } else { best }))
        .collect()
}

/// Samples `N` candidates per environment in one batch, scores them and keeps the best.
/// `policy_obs` and `critic_obs` have one row per environment (they may differ when the policy
/// and the critic see different keys).
pub fn select_chunks(
    policy: &DiffusionPolicy,
    critic: Option<&Critic>,
    policy_obs: &ObsInput,
    critic_obs: &ObsInput,
    schedule: &NoiseSchedule,
    opts: &SelectOptions,
    rng: &mut Rng,
) -> Selection {
    let b = policy_obs.batch_size();
    let n = opts.candidates.max(1);
    let chunks =
        policy.sample(policy_obs, n, opts.ddim_steps, schedule, opts.condition, opts.action_dim, opts.horizon, rng);
    let executed = chunks.narrow(1, opts.action_start, opts.action_steps); // [B·N, H_a, D_a]
    let critic = critic.filter(|_| n > 1);
    let (best_index, scores) = match critic {
        None => (vec![0; b], Vec::new()),
        Some(critic) => {
            let scores =
                tensor_to_vec(critic.score(&critic_obs.repeat_interleave(n), executed.clone(), opts.critic_slots));
            (argmax_rows(&scores, n), scores)
        }
    };
    let device = executed.device();
    let rows: Vec<i64> = best_index.iter().enumerate().map(|(env, &i)| (env * n + i) as i64).collect();
    let best = executed.clone().select(0, super::int_tensor(rows, &device));
    Selection { best, best_index, scores, candidates: executed }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::critic::{CriticOptions, CriticVariant};
    use crate::model::encoder::EncoderOptions;
    use crate::model::policy::PolicyOptions;
    use crate::model::tensor_from_vec;
    use burn::tensor::Device;

    #[test]
    fn argmax_per_environment() {
        assert_eq!(argmax_rows(&[0.1, 0.5, 0.2, 3.0, -1.0, 2.0], 3), vec![1, 0]);
        assert_eq!(argmax_rows(&[1.0, 1.0], 2), vec![0], "ties keep the first");
    }

    #[test]
    fn selection_returns_the_best_scored_candidate() {
        let device = Device::flex();
        device.seed(8);
        let mut popts = PolicyOptions::chi(EncoderOptions::lowdim(2, 3, 16, 8), 2);
        popts.horizon = 8;
        popts.down_dims = vec![8, 16];
        popts.n_groups = 4;
        popts.step_embed_dim = 8;
        popts.action_steps = 4;
        let policy = DiffusionPolicy::new(&popts, &device);
        let mut copts = CriticOptions::new(CriticVariant::Pacl, EncoderOptions::lowdim(2, 3, 16, 8), 2, 4);
        copts.hidden_dim = 16;
        let critic = Critic::new(&copts, &device);
        let obs = ObsInput::lowdim(tensor_from_vec((0..18).map(|i| i as f32 * 0.05).collect(), [3, 2, 3], &device));
        let opts = SelectOptions {
            candidates: 5,
            ddim_steps: 4,
            action_dim: 2,
            horizon: 8,
            action_start: popts.action_start(),
            action_steps: 4,
            critic_slots: copts.action_slots(),
            condition: None,
        };
        let schedule = NoiseSchedule::squaredcos_cap_v2(100);
        let sel = select_chunks(&policy, Some(&critic), &obs, &obs, &schedule, &opts, &mut Rng::new(1));
        assert_eq!(sel.scores.len(), 15);
        assert_eq!(sel.best.dims(), [3, 4, 2]);
        assert_eq!(sel.candidates.dims(), [15, 4, 2]);
        let all = tensor_to_vec(sel.candidates.clone());
        let best = tensor_to_vec(sel.best.clone());
        for env in 0..3 {
            let row = &sel.scores[env * 5..env * 5 + 5];
            let i = sel.best_index[env];
            assert!(row.iter().all(|s| *s <= row[i]));
            assert_eq!(&best[env * 8..env * 8 + 8], &all[(env * 5 + i) * 8..(env * 5 + i) * 8 + 8]);
        }
        // Scores computed one environment at a time agree with the batched ones.
        let single_obs = ObsInput::lowdim(obs.lowdim.clone().unwrap().narrow(0, 1, 1).repeat_dim(0, 5));
        let single = tensor_to_vec(critic.score(&single_obs, sel.candidates.clone().narrow(0, 5, 5), 4));
        for (a, b) in single.iter().zip(&sel.scores[5..10]) {
            assert!((a - b).abs() < 1e-5);
        }
    }
}
