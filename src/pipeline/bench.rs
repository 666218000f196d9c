//! `pacl bench stages`: what cameras cost the rollout stages, policy compute aside. The
//! rollouts of a deployment (every step rendered, the episodes written as MCAP with PNG frames)
//! and of an evaluation (only the frames the next decision reads rendered, nothing written)
//! are timed with the experiment's cameras and without, on the same environments, seeds and
//! threads as the stages run them (`pipeline::environments`, `rollout::run_episodes`), with a
//! policy that costs nothing: it executes its noise (scaled by 0.5, clipped to the action box),
//! so that both runs take the same trajectories and the difference is rendering, image windows
//! and, for deployment, encoding and writing the frames.

use std::time::Instant;

use super::{MAX_LIVE_ENVS, StageError, environments, recorded_cameras, rollout_spec, write_episode_files};
use crate::config::Experiment;
use crate::episode::{Episode, Source};
use crate::rollout::{self, ChunkPolicy, ObsWindows};
use crate::sim;

/// What `pacl bench stages` runs.
#[derive(Debug, Clone)]
pub struct StageBenchOptions {
    /// Episodes of each rollout.
    pub episodes: usize,
    /// Alternations of the low-dim and the camera runs (each figure is the fastest of its runs).
    pub repeats: usize,
}

/// One stage's rollouts without and with cameras.
#[derive(Debug, Clone, serde::Serialize)]
pub struct StageTimes {
    pub stage: &'static str,
    /// Wall time of the fastest run, seconds.
    pub lowdim_s: f64,
    pub cameras_s: f64,
    /// `cameras_s / lowdim_s`.
    pub ratio: f64,
}

/// The figures of `pacl bench stages`.
#[derive(Debug, Clone, serde::Serialize)]
pub struct StagesBench {
    pub task: String,
    pub cameras: Vec<String>,
    pub image_size: u32,
    pub episodes: usize,
    /// Control steps of each rollout (the same with and without cameras).
    pub steps: usize,
    /// Rayon threads the rollouts' steps ran on.
    pub threads: usize,
    pub deploy: StageTimes,
    pub evaluate: StageTimes,
    /// Bytes of the deployment's episode files with cameras and without.
    pub deploy_bytes_cameras: u64,
    pub deploy_bytes_lowdim: u64,
}

/// Executes its noise: `0.5 · ε` clipped to `[-1, 1]`, whatever it observes.
struct NoisePolicy {
    prediction_horizon: usize,
}

impl ChunkPolicy for NoisePolicy {
    fn prediction_horizon(&self) -> usize {
        self.prediction_horizon
    }

    fn propose(&self, _obs: &ObsWindows, _batch: usize, _candidates: usize, noise: &[f32]) -> Vec<f32> {
        noise.iter().map(|v| (0.5 * v).clamp(-1.0, 1.0)).collect()
    }
}

/// Times `exp`'s deployment and evaluation rollouts with its `policy.cameras` (which must be set)
/// against the same without.
pub fn bench_stages(exp: &Experiment, options: &StageBenchOptions) -> Result<StagesBench, StageError> {
    if exp.policy.cameras.is_empty() {
        return Err(StageError::Other("the experiment names no camera (`policy.cameras`, or --cameras)".into()));
    }
    let mut lowdim = exp.clone();
    lowdim.policy.cameras.clear();
    let seeds: Vec<u64> = (0..options.episodes as u64).map(|i| sim::episode_seed(0xBE4C, i)).collect();
    let policy = NoisePolicy { prediction_horizon: exp.policy.prediction_horizon.get() as usize };
    let dir = tempfile_dir()?;
    let best = |slot: &mut Option<f64>, s: f64| *slot = Some(slot.map_or(s, |b: f64| b.min(s)));
    let (mut deploy, mut evaluate) = ([None, None], [None, None]);
    let (mut steps, mut bytes) = ([0usize; 2], [0u64; 2]);
    for _ in 0..options.repeats.max(1) {
        for (k, e) in [&lowdim, exp].into_iter().enumerate() {
            // As the stages run it, one candidate a decision; its first action is `H_o − 1` into
            // the predicted sequence, as a trained policy's (`action_start`).
            let offset = e.policy.obs_horizon.get() as usize - 1;
            let spec = rollout_spec(e, offset, 1, rollout::Choice::Best, Source::Rollout, "bench".into());
            let rollouts = |cameras: &sim::Cameras| -> Result<Vec<Episode>, StageError> {
                let envs = environments(e, seeds.len().clamp(1, MAX_LIVE_ENVS), 1, cameras)?;
                let (episodes, _) = rollout::run_episodes(envs, &seeds, &policy, None, &spec, &|_| {})
                    .map_err(|failure| StageError::Other(Box::new(failure)))?;
                Ok(episodes)
            };
            // Deployment: every step rendered, the episodes written.
            let cameras = recorded_cameras(e);
            let started = Instant::now();
            let episodes = rollouts(&cameras)?;
            let out = dir.join(format!("deploy-{k}"));
            write_episode_files(&out, &episodes)?;
            best(&mut deploy[k], started.elapsed().as_secs_f64());
            steps[k] = episodes.iter().map(|e| e.len()).sum();
            bytes[k] = dir_bytes(&out.join("episodes"))?;
            std::fs::remove_dir_all(&out)?;
            // Evaluation: only the frames a decision reads rendered, nothing written.
            let started = Instant::now();
            let episodes = rollouts(&cameras.on_demand())?;
            best(&mut evaluate[k], started.elapsed().as_secs_f64());
            debug_assert_eq!(episodes.iter().map(|e| e.len()).sum::<usize>(), steps[k]);
        }
    }
    std::fs::remove_dir_all(&dir)?;
    if steps[0] != steps[1] {
        return Err(StageError::Other(
            format!(
                "the rollouts took {} steps without cameras and {} with: they should not differ",
                steps[0], steps[1]
            )
            .into(),
        ));
    }
    let times = |stage, [low, cam]: [Option<f64>; 2]| {
        let (low, cam) = (low.expect("timed"), cam.expect("timed"));
        StageTimes { stage, lowdim_s: low, cameras_s: cam, ratio: cam / low }
    };
    Ok(StagesBench {
        task: exp.task.name().to_string(),
        cameras: exp.policy.cameras.clone(),
        image_size: exp.policy.image_size(),
        episodes: seeds.len(),
        steps: steps[1],
        threads: rayon::current_num_threads(),
        deploy: times("deploy", deploy),
        evaluate: times("evaluate", evaluate),
        deploy_bytes_cameras: bytes[1],
        deploy_bytes_lowdim: bytes[0],
    })
}

fn tempfile_dir() -> Result<std::path::PathBuf, StageError> {
    let dir = std::env::temp_dir().join(format!("pacl-bench-stages-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    Ok(dir)
}

fn dir_bytes(dir: &std::path::Path) -> Result<u64, StageError> {
    let mut total = 0;
    for entry in std::fs::read_dir(dir)? {
        total += entry?.metadata()?.len();
    }
    Ok(total)
}

/// What `pacl bench backends` runs.
#[derive(Debug, Clone)]
pub struct BackendBenchOptions {
    /// Evaluation episodes on each backend.
    pub episodes: usize,
    /// Alternations of the backends (each figure is the fastest of its runs).
    pub repeats: usize,
}

/// One backend's evaluation rollouts.
#[derive(Debug, Clone, serde::Serialize)]
pub struct BackendTimes {
    pub backend: String,
    /// Wall time of making the environments (for robosuite: starting its bridges until each
    /// listens), seconds, fastest run.
    pub startup_s: f64,
    /// Wall time of the rollouts themselves, fastest run.
    pub rollouts_s: f64,
    /// Control steps of the rollouts.
    pub steps: usize,
    /// `rollouts_s` per control step, in ms of wall time (the parallel environments share it).
    pub ms_per_step: f64,
    /// `ms_per_step` over the native simulator's (the first backend's where it is not timed).
    pub ratio: f64,
}

/// The figures of `pacl bench backends`.
#[derive(Debug, Clone, serde::Serialize)]
pub struct BackendsBench {
    pub task: String,
    pub episodes: usize,
    /// Rayon threads the rollouts' steps ran on (and robosuite's default bridge count).
    pub threads: usize,
    pub backends: Vec<BackendTimes>,
}

/// Times the same evaluation rollouts (no cameras, seeded starts, the noise policy of
/// [`bench_stages`], one candidate a decision) on each of `runs`' backends, side by side, against
/// the native simulator's:
/// alternated `repeats` times, the fastest run of each kept. The runs should differ only in
/// their backend (`experiments/robosuite_lift.toml` sweeps it).
pub fn bench_backends(runs: &[Experiment], options: &BackendBenchOptions) -> Result<BackendsBench, StageError> {
    let Some(first) = runs.first() else {
        return Err(StageError::Other("no backend to time".into()));
    };
    let seeds: Vec<u64> = (0..options.episodes.max(1) as u64).map(|i| sim::episode_seed(0xBE4D, i)).collect();
    let threads = rayon::current_num_threads();
    // As the evaluate stage makes them: up to `MAX_LIVE_ENVS` environments, stepped on `threads`
    // rayon threads; robosuite's bridges are `robosuite.workers` processes (default `threads`).
    let live = seeds.len().clamp(1, MAX_LIVE_ENVS);
    let mut best = vec![(f64::INFINITY, f64::INFINITY, 0usize); runs.len()];
    for _ in 0..options.repeats.max(1) {
        for (k, e) in runs.iter().enumerate() {
            let mut e = e.clone();
            e.policy.cameras.clear();
            let policy = NoisePolicy { prediction_horizon: e.policy.prediction_horizon.get() as usize };
            let offset = e.policy.obs_horizon.get() as usize - 1;
            let spec = rollout_spec(&e, offset, 1, rollout::Choice::Best, Source::Rollout, "bench".into());
            let started = Instant::now();
            let envs = environments(&e, live, threads, &sim::Cameras::default())?;
            let startup = started.elapsed().as_secs_f64();
            let started = Instant::now();
            let (episodes, _) = rollout::run_episodes(envs, &seeds, &policy, None, &spec, &|_| {})
                .map_err(|failure| StageError::Other(Box::new(failure)))?;
            let elapsed = started.elapsed().as_secs_f64();
            let steps = episodes.iter().map(|e| e.len()).sum();
            let slot = &mut best[k];
            *slot = (slot.0.min(startup), slot.1.min(elapsed), steps);
        }
    }
    let per_step = |(_, rollouts, steps): (f64, f64, usize)| 1000.0 * rollouts / steps.max(1) as f64;
    let anchor =
        per_step(runs.iter().position(|e| e.backend == crate::config::Backend::Sim).map_or(best[0], |k| best[k]));
    Ok(BackendsBench {
        task: first.task.name().to_string(),
        episodes: seeds.len(),
        threads,
        backends: runs
            .iter()
            .zip(&best)
            .map(|(e, &b)| BackendTimes {
                backend: backend_name(e.backend).into(),
                startup_s: b.0,
                rollouts_s: b.1,
                steps: b.2,
                ms_per_step: per_step(b),
                ratio: per_step(b) / anchor,
            })
            .collect(),
    })
}

fn backend_name(backend: crate::config::Backend) -> &'static str {
    match backend {
        crate::config::Backend::Sim => "sim",
        crate::config::Backend::Robot => "robot",
        crate::config::Backend::Robosuite => "robosuite",
    }
}
