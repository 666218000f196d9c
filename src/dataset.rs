//! Episodes decoded once into flat, memory-friendly arrays, and the per-chunk quantities the
//! method needs (SPEC.md "Notation and shapes", "Rewards", "The predictive action-chunk critic").
//!
//! Training never re-reads episode files: the stages decode every episode once into a
//! [`ChunkDataset`] (all steps of all episodes as `[N_steps, D]` rows, and per camera the frames
//! as `[N_steps, 3, H, W]` bytes) and draw batches from it.
//!
//! Conventions, the Diffusion Policy ones unless stated:
//! - the observation window of step `t` is the states `t−H_o+1 ..= t`; history before `t = 0`
//!   repeats the first frame;
//! - the action chunk of step `t` is actions `t .. t+H`; actions past the episode end repeat the
//!   last action and are marked invalid in the chunk's mask;
//! - the chunk reward is `R_t = Σ_{k<K_t} γ^k r_{t+k}` with `K_t = min(H_a, T − t)` and the
//!   sparse terminal reward (1 at the last step of `D_h` and `D_s` episodes, 0 otherwise);
//! - the chunk ends the episode when `t + K_t = T`; it is terminal (`d = 1`) if the episode
//!   succeeded, or if it failed and `timeout_is_terminal` holds;
//! - an episode stores no observation after its last action, so a bootstrap or dynamics target
//!   that would need the state at `T` uses the last stored state `T − 1` (relevant only for a
//!   non-terminal timeout, or a dynamics horizon that reaches the episode end). See
//!   `docs/pipeline.md`.

use serde::{Deserialize, Serialize};
use thiserror::Error;

pub use crate::config::RewardScheme;
use crate::episode::{Episode, Outcome, Source};

/// An episode could not enter the dataset.
#[derive(Debug, Error, PartialEq)]
pub enum DatasetError {
    #[error("episode {episode} (task {task}, seed {seed}) has no observation key '{key}' (it has: {available})")]
    MissingKey { episode: u64, task: String, seed: u64, key: String, available: String },
    #[error("episode {episode}: key '{key}' has dimension {found}, the dataset expects {expected}")]
    Dimension { episode: u64, key: String, found: usize, expected: usize },
    #[error("episode {episode}: action dimension {found}, the dataset expects {expected}")]
    ActionDimension { episode: u64, found: usize, expected: usize },
    #[error("episode {episode} is empty")]
    Empty { episode: u64 },
    /// Outcome `unknown` belongs to neither `D_s` nor `D_f`: the stages leave such episodes out
    /// (or label them first, `pacl label`), so one here is a caller's mistake.
    #[error("episode {episode} (seed {seed}) has an unknown outcome: it belongs to neither D_s nor D_f")]
    UnknownOutcome { episode: u64, seed: u64 },
    #[error("episode {episode} (task {task}, seed {seed}) has no images of camera '{camera}' (it has: {available})")]
    MissingCamera { episode: u64, task: String, seed: u64, camera: String, available: String },
    #[error("episode {episode}: {found} images of camera '{camera}' for {steps} steps")]
    ImageCount { episode: u64, camera: String, found: usize, steps: usize },
    #[error("episode {episode}: camera '{camera}' has a {found} image, the dataset expects {expected}")]
    ImageSize { episode: u64, camera: String, found: String, expected: String },
}

/// One camera's frames of every step of a dataset, in the dataset's row order, decoded once
/// from the episodes' images: `[N_steps, 3, H, W]` bytes, channel-first (the image encoder's
/// layout), so that batches are gathered without decoding or converting anything per epoch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraFrames {
    pub camera: String,
    pub height: usize,
    pub width: usize,
    /// `[N_steps, 3, H, W]` row-major, RGB.
    pub pixels: Vec<u8>,
}

impl CameraFrames {
    /// Bytes of one frame, `3 · H · W`.
    pub fn frame_len(&self) -> usize {
        3 * self.height * self.width
    }

    fn frame(&self, row: usize) -> &[u8] {
        &self.pixels[row * self.frame_len()..(row + 1) * self.frame_len()]
    }
}

/// Appends `image` (`[H, W, 3]`, as cameras give it) to `out` channel-first, `[3, H, W]`: the
/// layout of [`CameraFrames`] and of the image encoder's input.
pub fn push_channel_first(image: &crate::episode::Image, out: &mut Vec<u8>) {
    for channel in 0..3 {
        out.extend(image.rgb.iter().skip(channel).step_by(3));
    }
}

/// Where one episode's rows sit in the dataset and what is known of it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSpan {
    /// First row of the episode in the step arrays.
    pub start: usize,
    /// Number of control steps `T`.
    pub len: usize,
    pub source: Source,
    pub outcome: Outcome,
    /// The sparse reward at the last step (1 for `D_h` and `D_s`, 0 for `D_f`).
    pub terminal_reward: f32,
    pub seed: u64,
    pub episode_id: u64,
}

impl EpisodeSpan {
    /// Which part of the paper's `D = D_h ∪ D_s ∪ D_f` the episode belongs to.
    pub fn part(&self) -> DataPart {
        match (self.source, self.outcome) {
            (Source::Human, _) => DataPart::Human,
            (Source::Rollout, Outcome::Success) => DataPart::Success,
            (Source::Rollout, Outcome::Failure) => DataPart::Failure,
            (Source::Rollout, Outcome::Unknown) => {
                unreachable!("from_episodes refuses rollouts of unknown outcome")
            }
        }
    }
}

/// `D_h`, `D_s` or `D_f`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DataPart {
    Human,
    Success,
    Failure,
}

/// One step of one episode: the unit a training sample starts from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct StepRef {
    pub episode: u32,
    pub t: u32,
}

/// What the critic needs of one chunk (the chunk TD target's ingredients).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChunkTarget {
    /// `K_t = min(H, T − t)`: how many real steps the chunk covers.
    pub steps: usize,
    /// `R_t = Σ_{k<K_t} γ^k r_{t+k}`.
    pub reward: f32,
    /// `d_t`: the chunk ends the episode and the end is terminal.
    pub done: bool,
    /// The step whose state bootstraps the target, `t + K_t` clamped to the last stored step.
    pub next_t: usize,
}

/// How a chunk's TD target is formed from its episode: which steps are rewarded, and whether a
/// failure that hits the horizon is terminal (`critic.rewards`, `critic.timeout_is_terminal`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TdRules {
    pub timeout_is_terminal: bool,
    pub rewards: RewardScheme,
}

/// All steps of a set of episodes as flat arrays.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChunkDataset {
    /// The low-dim keys concatenated into the state vector, in order.
    pub obs_keys: Vec<String>,
    /// `D_o`, the length of the concatenated state.
    pub state_dim: usize,
    /// `D_a`.
    pub action_dim: usize,
    /// `[N_steps, D_o]` row-major.
    pub states: Vec<f32>,
    /// `[N_steps, D_a]` row-major.
    pub actions: Vec<f32>,
    pub episodes: Vec<EpisodeSpan>,
    /// One entry per camera the dataset was built with, in order; empty for a low-dim dataset.
    pub cameras: Vec<CameraFrames>,
}

impl ChunkDataset {
    /// Decodes `episodes` into one dataset over the state made of `obs_keys`.
    pub fn from_episodes<'a>(
        episodes: impl IntoIterator<Item = &'a Episode>,
        obs_keys: &[String],
    ) -> Result<Self, DatasetError> {
        let mut data = ChunkDataset {
            obs_keys: obs_keys.to_vec(),
            state_dim: 0,
            action_dim: 0,
            states: Vec::new(),
            actions: Vec::new(),
            episodes: Vec::new(),
            cameras: Vec::new(),
        };
        let mut dims: Option<Vec<usize>> = None;
        for episode in episodes {
            let id = episode.meta.episode_id;
            if episode.is_empty() {
                return Err(DatasetError::Empty { episode: id });
            }
            if episode.meta.source == Source::Rollout && episode.outcome == Outcome::Unknown {
                return Err(DatasetError::UnknownOutcome { episode: id, seed: episode.meta.seed });
            }
            let mut episode_dims = Vec::with_capacity(obs_keys.len());
            for key in obs_keys {
                let dim = *episode.obs_dims.get(key).ok_or_else(|| DatasetError::MissingKey {
                    episode: id,
                    task: episode.meta.task.clone(),
                    seed: episode.meta.seed,
                    key: key.clone(),
                    available: episode.obs_dims.keys().cloned().collect::<Vec<_>>().join(", "),
                })?;
                episode_dims.push(dim);
            }
            match &dims {
                None => {
                    data.state_dim = episode_dims.iter().sum();
                    data.action_dim = episode.action_dim;
                    dims = Some(episode_dims);
                }
                Some(expected) => {
                    for ((key, &found), &want) in obs_keys.iter().zip(&episode_dims).zip(expected) {
                        if found != want {
                            return Err(DatasetError::Dimension {
                                episode: id,
                                key: key.clone(),
                                found,
                                expected: want,
                            });
                        }
                    }
                    if episode.action_dim != data.action_dim {
                        return Err(DatasetError::ActionDimension {
                            episode: id,
                            found: episode.action_dim,
                            expected: data.action_dim,
                        });
                    }
                }
            }
            let start = data.steps();
            for t in 0..episode.len() {
                for key in obs_keys {
                    data.states.extend_from_slice(episode.obs(key, t).expect("key checked above"));
                }
            }
            data.actions.extend_from_slice(&episode.actions);
            data.episodes.push(EpisodeSpan {
                start,
                len: episode.len(),
                source: episode.meta.source,
                outcome: episode.outcome,
                terminal_reward: episode.terminal_reward(),
                seed: episode.meta.seed,
                episode_id: id,
            });
        }
        Ok(data)
    }

    /// [`from_episodes`](Self::from_episodes) plus the frames of `cameras`, which every episode
    /// must hold for every step at one size per camera. Consumes the episodes so that each one's
    /// images are freed once converted: the peak is the frames once, not twice.
    pub fn from_episodes_with_cameras(
        episodes: Vec<Episode>,
        obs_keys: &[String],
        cameras: &[String],
    ) -> Result<Self, DatasetError> {
        let mut data = Self::from_episodes(&episodes, obs_keys)?;
        let steps = data.steps();
        for mut episode in episodes {
            let id = episode.meta.episode_id;
            for (c, camera) in cameras.iter().enumerate() {
                let frames = episode.images.remove(camera).ok_or_else(|| DatasetError::MissingCamera {
                    episode: id,
                    task: episode.meta.task.clone(),
                    seed: episode.meta.seed,
                    camera: camera.clone(),
                    available: episode.images.keys().cloned().collect::<Vec<_>>().join(", "),
                })?;
                if frames.len() != episode.len() {
                    return Err(DatasetError::ImageCount {
                        episode: id,
                        camera: camera.clone(),
                        found: frames.len(),
                        steps: episode.len(),
                    });
                }
                if data.cameras.len() == c {
                    let (height, width) = (frames[0].height as usize, frames[0].width as usize);
                    // Reserved at its final size: growing it would copy the largest array.
                    let pixels = Vec::with_capacity(steps * 3 * height * width);
                    data.cameras.push(CameraFrames { camera: camera.clone(), height, width, pixels });
                }
                let out = &mut data.cameras[c];
                for image in &frames {
                    if (image.height as usize, image.width as usize) != (out.height, out.width) {
                        return Err(DatasetError::ImageSize {
                            episode: id,
                            camera: camera.clone(),
                            found: format!("{}×{}", image.width, image.height),
                            expected: format!("{}×{}", out.width, out.height),
                        });
                    }
                    push_channel_first(image, &mut out.pixels);
                }
            }
        }
        Ok(data)
    }

    /// Appends camera `camera`'s frames of the observation window of step `t`,
    /// `[obs_horizon, 3, H, W]`, to `out`; frames before the episode start repeat the first
    /// frame, as [`push_obs_window`](Self::push_obs_window) does for states.
    pub fn push_image_window(&self, camera: usize, step: StepRef, obs_horizon: usize, out: &mut Vec<u8>) {
        let t = step.t as usize;
        let start = self.episodes[step.episode as usize].start;
        for k in 0..obs_horizon {
            let frame = (t + k + 1).saturating_sub(obs_horizon);
            out.extend_from_slice(self.cameras[camera].frame(start + frame));
        }
    }

    /// Total number of steps over all episodes.
    pub fn steps(&self) -> usize {
        self.states.len() / self.state_dim.max(1)
    }

    /// Every step of the episodes for which `keep` holds: the starting points of samples.
    pub fn step_refs(&self, mut keep: impl FnMut(&EpisodeSpan) -> bool) -> Vec<StepRef> {
        let mut refs = Vec::new();
        for (e, span) in self.episodes.iter().enumerate() {
            if keep(span) {
                refs.extend((0..span.len).map(|t| StepRef { episode: e as u32, t: t as u32 }));
            }
        }
        refs
    }

    fn state_row(&self, episode: usize, t: usize) -> &[f32] {
        let row = self.episodes[episode].start + t;
        &self.states[row * self.state_dim..(row + 1) * self.state_dim]
    }

    fn action_row(&self, episode: usize, t: usize) -> &[f32] {
        let row = self.episodes[episode].start + t;
        &self.actions[row * self.action_dim..(row + 1) * self.action_dim]
    }

    /// Appends the observation window of step `t`, `[obs_horizon, D_o]`, to `out`; frames
    /// before the episode start repeat the first frame.
    pub fn push_obs_window(&self, step: StepRef, obs_horizon: usize, out: &mut Vec<f32>) {
        let t = step.t as usize;
        for k in 0..obs_horizon {
            // Frame t − (H_o − 1) + k, clamped at 0.
            let frame = (t + k + 1).saturating_sub(obs_horizon);
            out.extend_from_slice(self.state_row(step.episode as usize, frame));
        }
    }

    /// Appends the action chunk of step `t`, `[horizon, D_a]`, to `actions`, and one validity
    /// flag per action (1 = a real action of the episode, 0 = padding) to `mask`.
    ///
    /// The chunk starts `offset` steps before `t`: 0 for the critic's chunk `A_t = a_{t..t+H_a}`,
    /// `H_o − 1` for the Diffusion Policy's predicted sequence (Chi et al.), whose executed part
    /// then starts at index `H_o − 1`. Actions before the episode start repeat the first action,
    /// actions past its end repeat the last; both are padding.
    pub fn push_action_chunk(
        &self,
        step: StepRef,
        horizon: usize,
        offset: usize,
        actions: &mut Vec<f32>,
        mask: &mut Vec<f32>,
    ) {
        let episode = step.episode as usize;
        let len = self.episodes[episode].len as isize;
        for k in 0..horizon {
            let t = step.t as isize - offset as isize + k as isize;
            actions.extend_from_slice(self.action_row(episode, t.clamp(0, len - 1) as usize));
            mask.push(if (0..len).contains(&t) { 1.0 } else { 0.0 });
        }
    }

    /// The chunk TD target's ingredients for a chunk of `horizon` actions starting at `step`
    /// (`horizon = H_a` for the chunk critics, 1 for the one-step critics), with the sparse
    /// terminal reward.
    pub fn chunk_target(&self, step: StepRef, horizon: usize, gamma: f32, timeout_is_terminal: bool) -> ChunkTarget {
        self.chunk_target_with(step, horizon, gamma, TdRules { timeout_is_terminal, rewards: RewardScheme::Terminal })
    }

    /// [`chunk_target`](Self::chunk_target) under `rules`: with [`RewardScheme::Terminal`] the
    /// only non-zero reward is at the last step `T − 1` of a rewarded episode; with
    /// [`RewardScheme::Demonstrations`] (RISE) every step of a demonstration earns 1, so
    /// `R_t = Σ_{k<K_t} γ^k = (1 − γ^{K_t}) / (1 − γ)` there and 0 on rollouts. Whether the chunk
    /// is terminal does not depend on the scheme.
    pub fn chunk_target_with(&self, step: StepRef, horizon: usize, gamma: f32, rules: TdRules) -> ChunkTarget {
        let span = &self.episodes[step.episode as usize];
        let t = step.t as usize;
        let steps = horizon.min(span.len - t);
        let ends_episode = t + steps == span.len;
        let reward = match rules.rewards {
            // Reached after T − 1 − t steps.
            RewardScheme::Terminal if ends_episode => gamma.powi((span.len - 1 - t) as i32) * span.terminal_reward,
            RewardScheme::Terminal => 0.0,
            RewardScheme::Demonstrations if span.source == Source::Human => {
                (0..steps).map(|k| gamma.powi(k as i32)).sum()
            }
            RewardScheme::Demonstrations => 0.0,
        };
        let terminal = span.outcome == Outcome::Success || span.source == Source::Human || rules.timeout_is_terminal;
        ChunkTarget { steps, reward, done: ends_episode && terminal, next_t: (t + steps).min(span.len - 1) }
    }

    /// The step `h` steps after `step`, clamped to the episode's last stored step: where the
    /// dynamics target `f_ξ̄(o_{t+h})` is read.
    pub fn step_after(&self, step: StepRef, h: usize) -> StepRef {
        let len = self.episodes[step.episode as usize].len;
        StepRef { episode: step.episode, t: (step.t as usize + h).min(len - 1) as u32 }
    }

    /// Per-dimension minimum and maximum of the states and of the actions, for the policy's
    /// min-max normaliser: `(state_min, state_max, action_min, action_max)`.
    pub fn ranges(&self) -> (Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>) {
        fn range(rows: &[f32], dim: usize) -> (Vec<f32>, Vec<f32>) {
            let mut lo = vec![f32::INFINITY; dim];
            let mut hi = vec![f32::NEG_INFINITY; dim];
            for row in rows.chunks_exact(dim.max(1)) {
                for (j, &v) in row.iter().enumerate() {
                    lo[j] = lo[j].min(v);
                    hi[j] = hi[j].max(v);
                }
            }
            (lo, hi)
        }
        let (smin, smax) = range(&self.states, self.state_dim);
        let (amin, amax) = range(&self.actions, self.action_dim);
        (smin, smax, amin, amax)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::episode::{EPISODE_SCHEMA_VERSION, EpisodeMeta, Observation};

    /// An episode of `len` steps whose state at step t is `[t, 10 t]` and action `[t, −t]`.
    fn episode(id: u64, len: usize, source: Source, outcome: Outcome) -> Episode {
        let obs = |t: usize| {
            let mut o = Observation::default();
            o.low_dim.insert("a".into(), vec![t as f32]);
            o.low_dim.insert("b".into(), vec![10.0 * t as f32]);
            o
        };
        let meta = EpisodeMeta {
            task: "lift".into(),
            source,
            seed: id,
            episode_id: id,
            control_hz: 20.0,
            schema_version: EPISODE_SCHEMA_VERSION,
            producer: "test".into(),
        };
        let mut ep = Episode::new(meta, 2, &obs(0));
        for t in 0..len {
            ep.push(&obs(t), &[t as f32, -(t as f32)]);
        }
        ep.outcome = outcome;
        ep
    }

    fn keys() -> Vec<String> {
        vec!["b".into(), "a".into()]
    }

    fn dataset() -> ChunkDataset {
        let eps = [
            episode(0, 5, Source::Human, Outcome::Success),
            episode(1, 12, Source::Rollout, Outcome::Failure),
            episode(2, 10, Source::Rollout, Outcome::Success),
        ];
        ChunkDataset::from_episodes(&eps, &keys()).unwrap()
    }

    /// `episode` with camera `camera`'s `w × h` frames: channel `c` of pixel `(y, x)` at step `t`
    /// is `t + 10 c + 3 y + x + offset` (mod 256).
    fn with_camera(mut ep: Episode, camera: &str, w: u32, h: u32, offset: u32) -> Episode {
        let frames = (0..ep.len() as u32)
            .map(|t| {
                let mut rgb = Vec::new();
                for y in 0..h {
                    for x in 0..w {
                        rgb.extend((0..3).map(|c| (t + 10 * c + 3 * y + x + offset) as u8));
                    }
                }
                crate::episode::Image { width: w, height: h, rgb }
            })
            .collect();
        ep.images.insert(camera.into(), frames);
        ep
    }

    #[test]
    fn camera_frames_become_channel_first_rows_and_windows() {
        let eps = vec![
            with_camera(
                with_camera(episode(0, 3, Source::Human, Outcome::Success), "agentview", 2, 1, 0),
                "eye",
                1,
                1,
                100,
            ),
            with_camera(
                with_camera(episode(1, 4, Source::Rollout, Outcome::Failure), "agentview", 2, 1, 50),
                "eye",
                1,
                1,
                200,
            ),
        ];
        let cameras = ["eye".to_string(), "agentview".to_string()];
        let data = ChunkDataset::from_episodes_with_cameras(eps.clone(), &keys(), &cameras).unwrap();
        assert_eq!(
            data,
            ChunkDataset { cameras: data.cameras.clone(), ..ChunkDataset::from_episodes(&eps, &keys()).unwrap() }
        );
        let names: Vec<_> = data.cameras.iter().map(|c| (c.camera.as_str(), c.height, c.width)).collect();
        assert_eq!(names, [("eye", 1, 1), ("agentview", 1, 2)]);
        assert_eq!(data.cameras[1].pixels.len(), 7 * 6);
        // Episode 1, step 2 of agentview: [3, 1, 2] = R(x=0) R(x=1) G G B B.
        assert_eq!(data.cameras[1].frame(3 + 2), [52, 53, 62, 63, 72, 73]);
        // H_o = 3 at t = 1: frames 0, 0, 1.
        let mut out = Vec::new();
        data.push_image_window(0, StepRef { episode: 1, t: 1 }, 3, &mut out);
        assert_eq!(out, [200, 210, 220, 200, 210, 220, 201, 211, 221]);
    }

    #[test]
    fn missing_short_or_resized_camera_frames_are_refused_naming_the_episode() {
        let good = with_camera(episode(0, 3, Source::Human, Outcome::Success), "agentview", 2, 2, 0);
        let cameras = ["agentview".to_string()];
        let plain = episode(7, 3, Source::Human, Outcome::Success);
        let err = ChunkDataset::from_episodes_with_cameras(vec![good.clone(), plain], &keys(), &cameras).unwrap_err();
        assert!(
            matches!(&err, DatasetError::MissingCamera { episode: 7, camera, .. } if camera == "agentview"),
            "{err}"
        );
        let mut short = with_camera(episode(8, 3, Source::Human, Outcome::Success), "agentview", 2, 2, 0);
        short.images.get_mut("agentview").unwrap().pop();
        let err = ChunkDataset::from_episodes_with_cameras(vec![good.clone(), short], &keys(), &cameras).unwrap_err();
        assert_eq!(err.to_string(), "episode 8: 2 images of camera 'agentview' for 3 steps");
        let other = with_camera(episode(9, 3, Source::Human, Outcome::Success), "agentview", 3, 2, 0);
        let err = ChunkDataset::from_episodes_with_cameras(vec![good, other], &keys(), &cameras).unwrap_err();
        assert_eq!(err.to_string(), "episode 9: camera 'agentview' has a 3×2 image, the dataset expects 2×2");
    }

    #[test]
    fn decodes_states_in_key_order() {
        let data = dataset();
        assert_eq!((data.state_dim, data.action_dim, data.steps()), (2, 2, 27));
        assert_eq!(data.episodes[1].start, 5);
        // Key order b, a: the state of episode 1 at t = 3 is [30, 3].
        assert_eq!(data.state_row(1, 3), &[30.0, 3.0]);
        assert_eq!(data.episodes[1].part(), DataPart::Failure);
        assert_eq!(data.episodes[2].part(), DataPart::Success);
        assert_eq!(data.episodes[0].part(), DataPart::Human);
    }

    #[test]
    fn obs_window_repeats_first_frame() {
        let data = dataset();
        let mut out = Vec::new();
        data.push_obs_window(StepRef { episode: 1, t: 0 }, 2, &mut out);
        assert_eq!(out, [0.0, 0.0, 0.0, 0.0]);
        out.clear();
        data.push_obs_window(StepRef { episode: 1, t: 4 }, 3, &mut out);
        assert_eq!(out, [20.0, 2.0, 30.0, 3.0, 40.0, 4.0]);
    }

    #[test]
    fn action_chunk_pads_with_last_action_and_masks_it() {
        let data = dataset();
        let (mut actions, mut mask) = (Vec::new(), Vec::new());
        data.push_action_chunk(StepRef { episode: 0, t: 3 }, 4, 0, &mut actions, &mut mask);
        assert_eq!(actions, [3.0, -3.0, 4.0, -4.0, 4.0, -4.0, 4.0, -4.0]);
        assert_eq!(mask, [1.0, 1.0, 0.0, 0.0]);
        // The DP's sequence starts H_o − 1 = 2 steps back; before t = 0 it repeats a_0.
        let (mut actions, mut mask) = (Vec::new(), Vec::new());
        data.push_action_chunk(StepRef { episode: 0, t: 1 }, 4, 2, &mut actions, &mut mask);
        assert_eq!(actions, [0.0, -0.0, 0.0, -0.0, 1.0, -1.0, 2.0, -2.0]);
        assert_eq!(mask, [0.0, 1.0, 1.0, 1.0]);
    }

    #[test]
    fn chunk_reward_and_truncation_near_the_end() {
        let data = dataset();
        let gamma = 0.99f32;
        // Success episode of T = 10, H_a = 8. Far from the end: K = 8, no reward, not done.
        let far = data.chunk_target(StepRef { episode: 2, t: 1 }, 8, gamma, true);
        assert_eq!(far, ChunkTarget { steps: 8, reward: 0.0, done: false, next_t: 9 });
        // t = 2: the chunk covers steps 2..=9, the last one rewarded after 7 steps.
        let end = data.chunk_target(StepRef { episode: 2, t: 2 }, 8, gamma, true);
        assert_eq!((end.steps, end.done, end.next_t), (8, true, 9));
        assert!((end.reward - gamma.powi(7)).abs() < 1e-7);
        // t = 7: K = T − t = 3, reward after 2 steps.
        let short = data.chunk_target(StepRef { episode: 2, t: 7 }, 8, gamma, true);
        assert_eq!((short.steps, short.done), (3, true));
        assert!((short.reward - gamma.powi(2)).abs() < 1e-7);
        // The last step: K = 1, reward 1.
        let last = data.chunk_target(StepRef { episode: 2, t: 9 }, 8, gamma, true);
        assert_eq!((last.steps, last.reward, last.done), (1, 1.0, true));
        // One-step horizon: K = 1 everywhere, reward only at the end.
        let one = data.chunk_target(StepRef { episode: 2, t: 8 }, 1, gamma, true);
        assert_eq!(one, ChunkTarget { steps: 1, reward: 0.0, done: false, next_t: 9 });
    }

    #[test]
    fn chunk_k_terminal_and_bootstrap_step_near_the_end() {
        // T = 6 with the success reward at the last step, H = 4, γ = 0.9: the targets the critic
        // trains on.
        let eps = [episode(0, 6, Source::Rollout, Outcome::Success), episode(1, 6, Source::Rollout, Outcome::Failure)];
        let data = ChunkDataset::from_episodes(&eps, &keys()).unwrap();
        let g = 0.9;
        let at = |t: u32| data.chunk_target(StepRef { episode: 0, t }, 4, g, true);
        let mid = at(0);
        assert_eq!((mid.steps, mid.done, mid.next_t), (4, false, 4));
        assert_eq!(mid.reward, 0.0);
        let near = at(3); // K = min(4, 6 − 3) = 3
        assert_eq!((near.steps, near.done, near.next_t), (3, true, 5));
        assert!((near.reward - 0.81).abs() < 1e-6, "γ² · 1 = {}", near.reward);
        let last = at(5);
        assert_eq!((last.steps, last.done, last.reward), (1, true, 1.0));
        // A failed episode whose timeout is not terminal.
        let timeout = data.chunk_target(StepRef { episode: 1, t: 4 }, 4, g, false);
        assert_eq!((timeout.steps, timeout.done), (2, false));
        let exact = at(2); // t + K = T exactly
        assert_eq!((exact.steps, exact.done), (4, true));
        assert!((exact.reward - 0.729).abs() < 1e-6);
    }

    #[test]
    fn failures_earn_nothing_and_timeouts_follow_the_setting() {
        let data = dataset();
        let end = StepRef { episode: 1, t: 11 };
        let terminal = data.chunk_target(end, 8, 0.99, true);
        assert_eq!((terminal.reward, terminal.done), (0.0, true));
        let open = data.chunk_target(end, 8, 0.99, false);
        assert_eq!((open.reward, open.done, open.next_t), (0.0, false, 11));
        // Human demonstrations are rewarded and terminal whatever the timeout setting.
        let human = data.chunk_target(StepRef { episode: 0, t: 4 }, 8, 0.99, false);
        assert_eq!((human.reward, human.done), (1.0, true));
    }

    #[test]
    fn demonstration_rewards_reward_every_demonstration_step_and_no_rollout_step() {
        // RISE's scheme: r = 1 on each step of D_h, 0 on every rollout step, successful or not.
        let data = dataset();
        let rules = |timeout_is_terminal| TdRules { timeout_is_terminal, rewards: RewardScheme::Demonstrations };
        let g = 0.9f32;
        // One-step targets (H = 1): 1 on every demonstration step, terminal only at its end.
        for t in 0..5 {
            let one = data.chunk_target_with(StepRef { episode: 0, t }, 1, g, rules(true));
            assert_eq!(one.reward, 1.0, "t = {t}");
            assert_eq!((one.steps, one.done), (1, t == 4), "t = {t}");
        }
        // A chunk of H = 4 from t = 0 covers 4 rewarded steps: 1 + γ + γ² + γ³; from t = 3 only
        // two remain (K = 2) and it ends the (terminal) demonstration.
        let mid = data.chunk_target_with(StepRef { episode: 0, t: 0 }, 4, g, rules(true));
        assert!((mid.reward - (1.0 + 0.9 + 0.81 + 0.729)).abs() < 1e-6, "{}", mid.reward);
        assert!(!mid.done);
        let end = data.chunk_target_with(StepRef { episode: 0, t: 3 }, 4, g, rules(false));
        assert!((end.reward - 1.9).abs() < 1e-6 && end.done && end.steps == 2, "{end:?}");
        // Rollouts earn nothing, also the successful one at its last step (where the terminal
        // scheme pays 1); terminality follows the same rules as the terminal scheme's.
        let success_end = StepRef { episode: 2, t: 9 };
        let rise = data.chunk_target_with(success_end, 1, g, rules(true));
        assert_eq!((rise.reward, rise.done), (0.0, true));
        assert_eq!(data.chunk_target(success_end, 1, g, true).reward, 1.0);
        let failure = data.chunk_target_with(StepRef { episode: 1, t: 3 }, 4, g, rules(true));
        assert_eq!(failure.reward, 0.0);
        let timeout = data.chunk_target_with(StepRef { episode: 1, t: 11 }, 1, g, rules(false));
        assert_eq!((timeout.reward, timeout.done), (0.0, false));
        // The terminal scheme is what chunk_target computes.
        for t in 0..12 {
            let step = StepRef { episode: 1, t };
            let terminal = TdRules { timeout_is_terminal: true, rewards: RewardScheme::Terminal };
            assert_eq!(data.chunk_target_with(step, 8, g, terminal), data.chunk_target(step, 8, g, true));
        }
    }

    #[test]
    fn step_refs_filter_by_part_and_step_after_clamps() {
        let data = dataset();
        let rollouts = data.step_refs(|s| s.source == Source::Rollout);
        assert_eq!(rollouts.len(), 22);
        assert!(rollouts.iter().all(|r| r.episode != 0));
        assert_eq!(data.step_after(StepRef { episode: 0, t: 3 }, 5).t, 4);
        assert_eq!(data.step_after(StepRef { episode: 1, t: 3 }, 5).t, 8);
    }

    #[test]
    fn rejects_missing_keys_and_mismatched_dims() {
        let eps = [episode(0, 3, Source::Human, Outcome::Success)];
        let err = ChunkDataset::from_episodes(&eps, &["object".to_string()]).unwrap_err();
        assert!(err.to_string().contains("no observation key 'object'"), "{err}");
        let mut wide = episode(1, 3, Source::Human, Outcome::Success);
        wide.obs_dims.insert("a".into(), 2);
        let both = [episode(0, 3, Source::Human, Outcome::Success), wide];
        assert!(matches!(ChunkDataset::from_episodes(&both, &keys()), Err(DatasetError::Dimension { .. })));
    }

    #[test]
    fn ranges_cover_all_rows() {
        let (smin, smax, amin, amax) = dataset().ranges();
        assert_eq!((smin, smax), (vec![0.0, 0.0], vec![110.0, 11.0]));
        assert_eq!((amin, amax), (vec![0.0, -11.0], vec![11.0, 0.0]));
    }
}
