//! `pacl bench robot`: the robot protocol's latency budget on loopback, against the simulated
//! robot that `pacl serve sim` serves (issue 13's speed goal, docs/robot.md):
//! - the async control loop deciding each chunk from `N` candidates with an experiment's own
//!   networks and DDIM steps: the control period and the inference latency at their 99th
//!   percentile, the chunks late or dropped and the steps held;
//! - the protocol's overhead per control step: a `sync` step over loopback against the same
//!   step of the same simulation in process, with the same cameras rendered on both sides.
//!
//! The networks are freshly initialised (a decision's wall time depends on their shapes, not
//! their weights), their normalisers fitted on one scripted demonstration.

use std::sync::Arc;
use std::time::Instant;

use serde::Serialize;

use super::client::{self, RobotSettings};
use super::sim_server::SimRobot;
use super::{ControlMode, Robot as _, wire};
use crate::config::{Addresses, Backend, Experiment, Robot, RobotMode};
use crate::episode::{Environment, RobotEpisode, Source, Timing};
use crate::model::Device;
use crate::rollout::{self, Choice};
use crate::sim::{self, Cameras, Profile, SimEnv, TaskId};

/// What to time.
#[derive(Debug, Clone)]
pub struct RobotBenchOptions {
    /// Candidates per decision (`N`).
    pub candidates: usize,
    /// Async episodes, run one after another (one session).
    pub episodes: usize,
    /// Control steps per async episode.
    pub steps: u32,
    /// Sync steps timed each way for the protocol's overhead.
    pub protocol_steps: usize,
    /// Cameras rendered into every observation (both loops, both sides of the comparison).
    pub cameras: Cameras,
}

/// The figures, in ms.
#[derive(Debug, Clone, Serialize)]
pub struct RobotBench {
    pub task: String,
    pub control_hz: f64,
    /// The control period the robot keeps: `1000 / control_hz`.
    pub period_ms: f64,
    pub candidates: usize,
    pub ddim_steps: usize,
    /// The critic variant that ranks the candidates (`none` where the run ranks with none).
    pub critic: String,
    pub cameras: Vec<String>,
    pub image_size: u32,
    pub async_loop: AsyncLoop,
    pub protocol: ProtocolOverhead,
}

#[derive(Debug, Clone, Serialize)]
pub struct AsyncLoop {
    pub episodes: usize,
    pub steps: u64,
    /// The periods between successive executed steps on the robot's clock (the observations'
    /// timestamps): the worst episode's 99th percentile, the mean over every step, the longest.
    pub control_period_p99_ms: f64,
    pub control_period_mean_ms: f64,
    pub control_period_max_ms: f64,
    /// A decision's wall time (`N` candidates and the critic's choice): the worst episode's
    /// 99th percentile, the mean over every decision.
    pub inference_p99_ms: f64,
    pub inference_mean_ms: f64,
    pub chunks_sent: u64,
    pub chunks_late: u64,
    pub chunks_dropped: u64,
    /// Steps the robot held with no action queued.
    pub held_steps: u64,
    /// Whether the loop held the rate: the robot's 99th-percentile period within 10% of the
    /// period, no step held and no chunk dropped. A late chunk (decided from the observation
    /// of a step the robot has since executed, its first actions skipped: any decision longer
    /// than a period) does not break the rate: the robot executed a policy action every period.
    pub holds_rate: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct ProtocolOverhead {
    pub steps: usize,
    /// The median wall time of a control step of the simulation in process.
    pub in_process_step_ms: f64,
    /// The median wall time of the same step over loopback (`sync` mode: one action sent, its
    /// observation received and decoded).
    pub loopback_step_ms: f64,
    /// The difference of the two medians.
    pub overhead_ms: f64,
    /// Bytes of one observation's payload (low-dim values as f32, RGB8 images).
    pub observation_bytes: usize,
}

#[derive(Debug, thiserror::Error)]
pub enum RobotBenchError {
    #[error(transparent)]
    Sim(#[from] sim::SimError),
    #[error(transparent)]
    Camera(#[from] sim::CameraError),
    #[error(transparent)]
    Robot(#[from] super::RobotError),
    #[error("building the networks: {0}")]
    Networks(#[from] crate::runner::StageError),
    #[error("the async episodes: {0}")]
    Rollout(#[from] rollout::RolloutFailure),
    #[error("listening on loopback: {0}")]
    Listen(#[from] std::io::Error),
}

/// Times the robot protocol with `exp`'s task, networks and DDIM steps, at `opts.candidates`.
pub fn bench_robot(exp: &Experiment, opts: &RobotBenchOptions, device: &Device) -> Result<RobotBench, RobotBenchError> {
    let task = TaskId::try_from(exp.task.clone())?;
    let compiled = sim::compile(task)?;
    let demo = sim::run_demo(&mut SimEnv::new(&compiled), task, Profile::Better, exp.seed, 0)?;
    let (policy, scorer) = crate::pipeline::untrained_decider(exp, &[demo], device)?;

    let robot = SimRobot::new(task, 2)?.with_cameras(opts.cameras.clone())?;
    let control_hz = robot.capabilities().control_hz;
    let server = wire::spawn(Arc::new(robot), std::net::TcpListener::bind("127.0.0.1:0")?)?;
    let settings = |mode: RobotMode, max_steps: u32| {
        let mut exp = exp.clone();
        exp.backend = Backend::Robot;
        exp.max_steps = max_steps;
        let robot = exp.robot.get_or_insert_with(Robot::default);
        robot.address = Addresses::One(server.address.to_string());
        robot.identity = format!("sim:{}", task.name());
        robot.control_rate_hz = control_hz;
        robot.mode = mode;
        RobotSettings::of(&exp).expect("a robot backend has robot settings")
    };

    // The async loop: one session, episodes one after another, as a robot runs them.
    let spec = crate::pipeline::rollout_spec(
        exp,
        policy.opts.action_start(),
        opts.candidates,
        Choice::Best,
        Source::Rollout,
        "bench".into(),
    );
    let envs = client::environments(&settings(RobotMode::Async, opts.steps), 1)?;
    let seeds: Vec<u64> = (0..opts.episodes as u64).collect();
    let scorer_ref = scorer.as_ref().map(|s| s as &dyn rollout::ChunkScorer);
    let (episodes, _) = rollout::run_episodes(envs, &seeds, &policy, scorer_ref, &spec, &|_| ())?;
    let records: Vec<_> = episodes.iter().filter_map(|e| e.robot.clone()).collect();
    // Each episode's record summarises its own samples: the pooled figures are the worst
    // episode's percentile and the count-weighted mean.
    let pool = |timing: fn(&RobotEpisode) -> Timing| {
        let all: Vec<Timing> = records.iter().map(timing).collect();
        let count: u64 = all.iter().map(|t| t.count).sum();
        Timing {
            count,
            mean: all.iter().map(|t| t.mean * t.count as f64).sum::<f64>() / count.max(1) as f64,
            p99: all.iter().map(|t| t.p99).fold(0.0, f64::max),
            max: all.iter().map(|t| t.max).fold(0.0, f64::max),
        }
    };
    let (period, infer) = (pool(|r| r.control_period_ms), pool(|r| r.inference_ms));
    let sum = |f: fn(&RobotEpisode) -> u64| records.iter().map(f).sum::<u64>();
    let (late, dropped, held) = (sum(|r| r.chunks_late), sum(|r| r.chunks_dropped), sum(|r| r.held_steps));
    let period_ms = 1e3 / control_hz;
    let async_loop = AsyncLoop {
        episodes: episodes.len(),
        steps: period.count,
        control_period_p99_ms: period.p99,
        control_period_mean_ms: period.mean,
        control_period_max_ms: period.max,
        inference_p99_ms: infer.p99,
        inference_mean_ms: infer.mean,
        chunks_sent: sum(|r| r.chunks_sent),
        chunks_late: late,
        chunks_dropped: dropped,
        held_steps: held,
        holds_rate: period.p99 <= 1.1 * period_ms && held == 0 && dropped == 0,
    };

    let horizon = SimEnv::new(&compiled).horizon() as u32;
    let protocol = protocol_overhead(&compiled, &settings(RobotMode::Sync, horizon), opts)?;
    Ok(RobotBench {
        task: task.name().to_string(),
        control_hz,
        period_ms,
        candidates: opts.candidates,
        ddim_steps: policy.ddim_steps,
        critic: scorer.as_ref().map_or("none".to_string(), |s| format!("{:?}", s.opts.variant)),
        cameras: opts.cameras.names.clone(),
        image_size: opts.cameras.width,
        async_loop,
        protocol,
    })
}

/// Median step times of the same simulation in process and over loopback, in alternating
/// blocks so that a noisy machine slows both alike.
fn protocol_overhead(
    compiled: &sim::CompiledTask,
    settings: &RobotSettings,
    opts: &RobotBenchOptions,
) -> Result<ProtocolOverhead, RobotBenchError> {
    const BLOCK: usize = 25;
    let mut local: Box<dyn Environment> = Box::new(opts.cameras.apply(SimEnv::new(compiled))?);
    let mut remote = client::environments(settings, 1)?.pop().expect("one robot session");
    debug_assert_eq!(settings.mode, ControlMode::Sync);
    let hold = vec![0.0f32; local.action_dim()];
    let first = local.reset(0);
    let observation_bytes = first.low_dim.values().map(|v| 4 * v.len()).sum::<usize>()
        + first.images.values().map(|i| i.rgb.len()).sum::<usize>();
    remote.reset(0);
    let (mut in_process, mut loopback) = (Vec::new(), Vec::new());
    let mut left = [0usize; 2];
    while in_process.len() < opts.protocol_steps {
        for (k, (env, times)) in [(&mut local, &mut in_process), (&mut remote, &mut loopback)].into_iter().enumerate() {
            for _ in 0..BLOCK.min(opts.protocol_steps - times.len()) {
                // A fresh episode where the last one ended (its horizon): resets are not timed.
                if left[k] == 0 {
                    env.reset(times.len() as u64);
                    left[k] = env.horizon();
                }
                let t = Instant::now();
                let step = env.step(&hold);
                times.push(t.elapsed().as_secs_f64() * 1e3);
                left[k] = if step.done || step.success { 0 } else { left[k].saturating_sub(1) };
            }
        }
    }
    let (a, b) = (median(&mut in_process), median(&mut loopback));
    Ok(ProtocolOverhead {
        steps: opts.protocol_steps,
        in_process_step_ms: a,
        loopback_step_ms: b,
        overhead_ms: b - a,
        observation_bytes,
    })
}

fn median(samples: &mut [f64]) -> f64 {
    samples.sort_by(f64::total_cmp);
    let n = samples.len();
    if n == 0 {
        0.0
    } else if n % 2 == 1 {
        samples[n / 2]
    } else {
        0.5 * (samples[n / 2 - 1] + samples[n / 2])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A tiny network over loopback: every async step and decision is counted, and the
    /// protocol's figures are of the configured observation.
    #[test]
    fn a_tiny_bench_counts_its_steps_and_decisions() {
        let text = "name = \"b\"\ntask = \"lift\"\n[policy]\ndown_dims = [8, 16]\ndiffusion_step_embed_dim = 8\n\
                    diffusion_steps = 4\n[inference]\ncandidates = 2\nddim_steps = 2\n[actor]\nmethod = \"pacl\"\n\
                    conditioning = \"q\"";
        let expanded =
            crate::config::load_str(std::path::Path::new("b.toml"), text.into(), &Default::default()).unwrap();
        let exp = &expanded.runs[0].experiment;
        let opts = RobotBenchOptions {
            candidates: 3,
            episodes: 2,
            steps: 12,
            protocol_steps: 30,
            cameras: Cameras::default(),
        };
        let device = crate::model::BackendKind::Flex.device().unwrap();
        let r = bench_robot(exp, &opts, &device).unwrap();
        assert_eq!((r.task.as_str(), r.candidates, r.ddim_steps, r.critic.as_str()), ("lift", 3, 2, "Pacl"));
        let a = &r.async_loop;
        // Both episodes ran to the step limit, one period per step.
        assert_eq!((a.episodes, a.steps), (2, 24));
        // A decision at the start of each episode at least, each one timed.
        assert!(a.chunks_sent >= 2, "{a:?}");
        assert!(a.inference_mean_ms > 0.0 && a.inference_p99_ms >= a.inference_mean_ms * 0.5, "{a:?}");
        assert!(a.control_period_max_ms >= a.control_period_p99_ms && a.control_period_mean_ms > 0.0, "{a:?}");
        let p = &r.protocol;
        let obs = sim::make_env(TaskId::Lift).unwrap().reset(0);
        assert_eq!(p.observation_bytes, obs.low_dim.values().map(|v| 4 * v.len()).sum::<usize>());
        assert_eq!(p.steps, 30);
        assert!(p.in_process_step_ms > 0.0 && p.loopback_step_ms > 0.0, "{p:?}");
        assert!((p.overhead_ms - (p.loopback_step_ms - p.in_process_step_ms)).abs() < 1e-12);
    }

    #[test]
    fn medians_of_odd_and_even_counts() {
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&mut [4.0, 1.0, 3.0, 2.0]), 2.5);
        assert_eq!(median(&mut []), 0.0);
    }
}
