//! `ssdf` (Wu et al. 2025, "Learning from Imperfect Demonstrations with Self-Supervision for
//! Robotic Manipulation"): self-supervised data filtering. SSDF keeps the segments of failed
//! rollouts that look like expert behaviour and imitates them beside the successes.
//! - Features: a segment encoder (`model::segment`) over windows of `[ssdf] window` steps of
//!   normalised state and action, trained on all of `D` with a masked-reconstruction loss
//!   (SSDF's masked transition prediction; an MLP instead of SSDF's multi-modal transformer,
//!   docs/methods.md says why).
//! - Scores: each segment of a failed rollout (the window starting at each step) scores the
//!   cosine similarity of its feature to the nearest demonstration segment's (`D_h`).
//! - Data: `D_h ∪ D_s` at weight 1, and the failed steps whose segment scores at least
//!   `[ssdf] threshold` (`D_f^+`) at their score; the rest of `D_f` is left out.
//! - Loss: the weighted denoising loss `Σ w ℓ / Σ w`, warm-started from `π_θ0`.
//! - Run time: the one sample, or the best of `N` by the `[critic]` table's critic.
//!
//! The stage also writes `ssdf.json`: how many failed segments were scored and kept, the score
//! distribution, and what the feature training took.

use std::num::NonZeroU32;
use std::time::Instant;

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::{PostTraining, Posttrain, Supervision, TrainingData, fine_tune};
use crate::config::validate::Problem;
use crate::config::{Experiment, Method};
use crate::dataset::{ChunkDataset, DataPart, StepRef};
use crate::model::rng::Rng;
use crate::model::segment::{SegmentModel, SegmentOptions, SegmentTrainer, unit_features};
use crate::model::{Device, Tensor, seeded_init, tensor_from_vec, tensor_to_vec};
use crate::pipeline::learn::{ACTION, STATE, fit_normalizers};
use crate::runner::StageError;
use crate::runner::store::write_json;

/// `[ssdf]`: SSDF's segment features and filter (read only when `actor.method = "ssdf"`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
#[schemars(rename = "Ssdf")]
pub struct Settings {
    /// Steps per segment (the policy's executed chunk, 8, by default).
    pub window: NonZeroU32,
    /// Width of the segment feature.
    pub feature_dim: NonZeroU32,
    /// Width of the encoder's and decoder's hidden layers.
    pub hidden_dim: NonZeroU32,
    /// Probability that a step of a segment is masked in training, in (0, 1) (BERT's 0.15; at
    /// least one step per segment is masked).
    pub mask_ratio: f64,
    /// Training epochs of the segment encoder over all segments of `D`.
    pub epochs: NonZeroU32,
    /// Segments per gradient step.
    pub batch_size: NonZeroU32,
    /// AdamW learning rate of the segment encoder.
    pub learning_rate: f64,
    /// Cosine similarity to the nearest demonstration segment at or above which a failed
    /// segment joins the post-training set (`D_f^+`), in [-1, 1].
    pub threshold: f64,
}

impl Default for Settings {
    fn default() -> Self {
        let nz = |n| NonZeroU32::new(n).expect("positive");
        Settings {
            window: nz(8),
            feature_dim: nz(64),
            hidden_dim: nz(256),
            mask_ratio: 0.15,
            epochs: nz(10),
            batch_size: nz(256),
            learning_rate: 1e-3,
            threshold: 0.9,
        }
    }
}

impl Settings {
    pub fn is_default(&self) -> bool {
        *self == Settings::default()
    }
}

/// What the filter did, written as `ssdf.json` in the posttrain output.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FilterRecord {
    /// Failed-rollout segments scored (one per step of `D_f`).
    pub scored: usize,
    /// Of them, those at or above the threshold (`D_f^+`).
    pub kept: usize,
    pub threshold: f64,
    /// Quantiles 0, 0.25, 0.5, 0.75, 1 of the failed segments' scores.
    pub score_quantiles: Vec<f32>,
    /// Mean score of the kept segments (their mean loss weight).
    pub mean_kept_score: Option<f32>,
    /// Seconds of segment-encoder training and of scoring.
    pub feature_seconds: f64,
    pub scoring_seconds: f64,
}

pub struct Ssdf;

impl PostTraining for Ssdf {
    fn method(&self) -> Method {
        Method::Ssdf
    }

    fn data(&self) -> Option<TrainingData> {
        Some(TrainingData::All)
    }

    fn problems(&self, exp: &Experiment) -> Vec<Problem> {
        let s = &exp.ssdf;
        let mut out = Vec::new();
        if !(s.mask_ratio > 0.0 && s.mask_ratio < 1.0) {
            out.push(Problem {
                path: "ssdf.mask_ratio",
                message: format!("`mask_ratio = {}` must lie strictly between 0 and 1", s.mask_ratio),
                note: None,
            });
        }
        if !(s.learning_rate.is_finite() && s.learning_rate > 0.0) {
            out.push(Problem {
                path: "ssdf.learning_rate",
                message: format!("`learning_rate` must be a positive number, got {}", s.learning_rate),
                note: None,
            });
        }
        if !(-1.0..=1.0).contains(&s.threshold) {
            out.push(Problem {
                path: "ssdf.threshold",
                message: format!("`threshold = {}` is a cosine similarity and must lie in [-1, 1]", s.threshold),
                note: None,
            });
        }
        out
    }

    fn posttrain(&self, p: &Posttrain<'_>) -> Result<(), StageError> {
        let weigh = |data: &ChunkDataset, refs: &[StepRef]| filter_weights(p, data, refs);
        fine_tune(p, Supervision { conditions: None, weights: Some(&weigh) })
    }
}

/// The segment starting at each step of `refs`, flat `[len(refs), W, D_o + D_a]`: normalised
/// state and action rows, the episode's last row repeated past its end.
fn segments(data: &ChunkDataset, states: &[f32], actions: &[f32], refs: &[StepRef], window: usize) -> Vec<f32> {
    let (d_o, d_a) = (data.state_dim, data.action_dim);
    let mut out = Vec::with_capacity(refs.len() * window * (d_o + d_a));
    for r in refs {
        let span = &data.episodes[r.episode as usize];
        for j in 0..window {
            let row = span.start + (r.t as usize + j).min(span.len - 1);
            out.extend_from_slice(&states[row * d_o..(row + 1) * d_o]);
            out.extend_from_slice(&actions[row * d_a..(row + 1) * d_a]);
        }
    }
    out
}

/// Trains the segment encoder on all of `D`, scores every failed step's segment against the
/// demonstrations', writes `ssdf.json`, and returns each step's loss weight (1 for `D_h` and
/// `D_s`, the score for a kept failed step, 0 for the others).
fn filter_weights(p: &Posttrain<'_>, data: &ChunkDataset, refs: &[StepRef]) -> Result<Vec<f32>, StageError> {
    let exp = p.experiment();
    let s = &exp.ssdf;
    let device = &p.exec.device;
    let norms = fit_normalizers(data);
    let states = norms[STATE].normalize(&data.states);
    let actions = norms[ACTION].normalize(&data.actions);
    let opts = SegmentOptions {
        window: s.window.get() as usize,
        step_dim: data.state_dim + data.action_dim,
        hidden_dim: s.hidden_dim.get() as usize,
        feature_dim: s.feature_dim.get() as usize,
    };
    let started = Instant::now();
    let model = seeded_init(device, exp.seed ^ 0x55DF, || SegmentModel::new(&opts, device));
    let mut trainer = SegmentTrainer::from_model(opts, model, device);
    let mut rng = Rng::new(exp.seed ^ 0x55DF_0001);
    p.exec.train_epochs(
        "ssdf features",
        s.epochs.get(),
        refs,
        s.batch_size.get() as usize,
        &mut rng,
        &p.ctx.output_dir.join("ssdf-metrics.jsonl"),
        |chunk, rng| {
            let batch = segments(data, &states, &actions, chunk, opts.window);
            let masked = mask(chunk.len(), opts.window, s.mask_ratio, rng);
            (trainer.step(batch, masked, s.learning_rate) as f64, None)
        },
    )?;
    let feature_seconds = started.elapsed().as_secs_f64();

    let started = Instant::now();
    let model = trainer.valid();
    let part = |r: &StepRef| data.episodes[r.episode as usize].part();
    let of = |keep: DataPart| -> Vec<StepRef> { refs.iter().copied().filter(|r| part(r) == keep).collect() };
    let (demos, failed) = (of(DataPart::Human), of(DataPart::Failure));
    let features = |rs: &[StepRef]| -> Vec<Vec<f32>> {
        rs.chunks(4096)
            .flat_map(|c| unit_features(&model, &opts, segments(data, &states, &actions, c, opts.window), device))
            .collect()
    };
    let scores = nearest_similarity(&features(&failed), &features(&demos), device);
    let scoring_seconds = started.elapsed().as_secs_f64();

    let threshold = s.threshold as f32;
    let score_of: std::collections::BTreeMap<StepRef, f32> =
        failed.iter().copied().zip(scores.iter().copied()).collect();
    let weights: Vec<f32> = refs
        .iter()
        .map(|r| match part(r) {
            DataPart::Human | DataPart::Success => 1.0,
            DataPart::Failure => score_of.get(r).copied().filter(|&v| v >= threshold).unwrap_or(0.0),
        })
        .collect();
    let kept: Vec<f32> = scores.iter().copied().filter(|&v| v >= threshold).collect();
    let record = FilterRecord {
        scored: scores.len(),
        kept: kept.len(),
        threshold: s.threshold,
        score_quantiles: quantiles(&scores),
        mean_kept_score: (!kept.is_empty()).then(|| kept.iter().sum::<f32>() / kept.len() as f32),
        feature_seconds,
        scoring_seconds,
    };
    tracing::info!(scored = record.scored, kept = record.kept, "ssdf filter");
    write_json(&p.ctx.output_dir.join("ssdf.json"), &record)?;
    Ok(weights)
}

/// Which steps of `n` segments of `window` steps are masked: each with probability `ratio`, and
/// one drawn step of a segment that got none.
fn mask(n: usize, window: usize, ratio: f64, rng: &mut Rng) -> Vec<f32> {
    let mut out = Vec::with_capacity(n * window);
    for _ in 0..n {
        let row: Vec<f32> = (0..window).map(|_| ((rng.uniform() as f64) < ratio) as u8 as f32).collect();
        let start = out.len();
        out.extend(row);
        if out[start..].iter().all(|&m| m == 0.0) {
            out[start + rng.below(window)] = 1.0;
        }
    }
    out
}

/// For each unit vector of `queries`, the largest dot product with a unit vector of `reference`
/// (its cosine similarity to the nearest one), computed as blocked matrix products.
fn nearest_similarity(queries: &[Vec<f32>], reference: &[Vec<f32>], device: &Device) -> Vec<f32> {
    if queries.is_empty() || reference.is_empty() {
        return vec![f32::NEG_INFINITY; queries.len()];
    }
    let f = reference[0].len();
    let r = tensor_from_vec(reference.concat(), [reference.len(), f], device).transpose(); // [F, R]
    let mut out = Vec::with_capacity(queries.len());
    for block in queries.chunks(1024) {
        let q: Tensor<2> = tensor_from_vec(block.concat(), [block.len(), f], device);
        out.extend(tensor_to_vec(q.matmul(r.clone()).max_dim(1)));
    }
    out
}

fn quantiles(values: &[f32]) -> Vec<f32> {
    if values.is_empty() {
        return Vec::new();
    }
    let mut sorted = values.to_vec();
    sorted.sort_by(f32::total_cmp);
    [0.0, 0.25, 0.5, 0.75, 1.0].iter().map(|q| sorted[((sorted.len() - 1) as f64 * q).round() as usize]).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::EpisodeSpan;
    use crate::episode::{Outcome, Source};

    #[test]
    fn the_nearest_reference_gives_the_score() {
        let device = Device::flex();
        let unit = |v: [f32; 2]| {
            let n = (v[0] * v[0] + v[1] * v[1]).sqrt();
            vec![v[0] / n, v[1] / n]
        };
        let reference = vec![unit([1.0, 0.0]), unit([0.0, 1.0])];
        let queries = vec![unit([1.0, 0.1]), unit([-1.0, 0.0]), unit([1.0, 1.0])];
        let s = nearest_similarity(&queries, &reference, &device);
        assert!((s[0] - unit([1.0, 0.1])[0]).abs() < 1e-6, "{s:?}");
        assert!(s[1].abs() < 1e-6, "opposite to one reference, orthogonal to the other: {s:?}");
        assert!((s[2] - std::f32::consts::FRAC_1_SQRT_2).abs() < 1e-6, "{s:?}");
        assert_eq!(nearest_similarity(&queries, &[], &device), vec![f32::NEG_INFINITY; 3]);
    }

    #[test]
    fn segments_repeat_the_last_row_past_the_episode_end() {
        let data = ChunkDataset {
            obs_keys: Vec::new(),
            state_dim: 1,
            action_dim: 1,
            states: vec![0.0, 1.0, 2.0],
            actions: vec![10.0, 11.0, 12.0],
            episodes: vec![EpisodeSpan {
                start: 0,
                len: 3,
                source: Source::Rollout,
                outcome: Outcome::Failure,
                terminal_reward: 0.0,
                seed: 0,
                episode_id: 0,
            }],
            cameras: Vec::new(),
        };
        let seg = segments(&data, &data.states, &data.actions, &[StepRef { episode: 0, t: 1 }], 3);
        assert_eq!(seg, [1.0, 11.0, 2.0, 12.0, 2.0, 12.0]);
    }

    #[test]
    fn every_segment_has_a_masked_step() {
        let mut rng = Rng::new(1);
        let m = mask(200, 4, 0.01, &mut rng);
        for row in m.chunks(4) {
            assert!(row.contains(&1.0), "{row:?}");
        }
        let dense = mask(2000, 8, 0.5, &mut Rng::new(2));
        let rate = dense.iter().sum::<f32>() / dense.len() as f32;
        assert!((rate - 0.5).abs() < 0.03, "{rate}");
    }
}
