//! `pacl bench sim`: control steps per second of a task on one thread (its scripted `okay`
//! operator's episodes: OSC at every substep, observations, success checks), beside bare MuJoCo
//! stepping of the same scene; with cameras, the same episodes again rendering them, and the rendered frames
//! per second that the difference gives. The command line is in `cli::bench`.

use std::time::Instant;

use anyhow::bail;

use super::{Cameras, Profile, SimEnv, TaskId, demo, env::SUBSTEPS};
use crate::episode::Environment;

/// Result of [`bench_sim`].
#[derive(Debug, Clone, serde::Serialize)]
pub struct BenchResult {
    pub task: String,
    pub control_steps: usize,
    /// Control steps per second: OSC at every substep, 25 substeps, observations, success check.
    pub control_steps_per_s: f64,
    /// Physics steps per second of the same scene with fixed controls (no controller, no task).
    pub bare_physics_steps_per_s: f64,
    /// The same, divided by the 25 substeps of a control step.
    pub bare_control_steps_per_s: f64,
    /// The same rates per second of this thread's CPU time (robust to a loaded machine).
    pub control_steps_per_cpu_s: Option<f64>,
    pub bare_physics_steps_per_cpu_s: Option<f64>,
    pub threads: usize,
    /// With cameras: what rendering them on every observation costs.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rendering: Option<RenderResult>,
}

/// The rendering part of [`BenchResult`]: the same scripted episodes with every camera rendered
/// into every observation (the first of each episode included), timed against those without.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RenderResult {
    pub cameras: Vec<String>,
    pub width: u32,
    pub height: u32,
    /// Frames rendered (cameras × observations).
    pub frames: usize,
    /// Control steps per second with the cameras rendered.
    pub control_steps_per_s: f64,
    /// Frames per second of the time rendering added (wall clock, then this thread's CPU time).
    pub frames_per_s: f64,
    pub frames_per_cpu_s: Option<f64>,
}

/// Times `steps` control steps of scripted episodes in `env`: (steps, observations, wall s,
/// CPU s of this thread).
fn time_episodes(env: &mut SimEnv, task: TaskId, steps: usize) -> anyhow::Result<(usize, usize, f64, Option<f64>)> {
    let start = Instant::now();
    let cpu_start = thread_cpu_seconds();
    let (mut done_steps, mut observations) = (0, 0);
    let mut episode = 0u64;
    while done_steps < steps {
        let mut op = demo::Operator::new(task, Profile::Okay, episode)?;
        let mut obs = env.reset(episode);
        observations += 1;
        loop {
            let action = op.act(&obs);
            let r = env.step(&action);
            obs = r.observation;
            done_steps += 1;
            observations += 1;
            if r.done || done_steps >= steps {
                break;
            }
        }
        episode += 1;
    }
    let cpu = cpu_start.zip(thread_cpu_seconds()).map(|(a, b)| b - a);
    Ok((done_steps, observations, start.elapsed().as_secs_f64(), cpu))
}

/// CPU time of this thread (s), from `/proc/thread-self/stat` (Linux; `None` elsewhere). The
/// benchmark reports rates per CPU second beside wall-clock rates so that a busy machine does
/// not hide the figure.
fn thread_cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/thread-self/stat").ok()?;
    // Fields after the parenthesised command name: state is field 3, utime 14, stime 15.
    let rest = &stat[stat.rfind(')')? + 2..];
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let utime: f64 = fields.get(11)?.parse().ok()?;
    let stime: f64 = fields.get(12)?.parse().ok()?;
    Some((utime + stime) / 100.0)
}

/// Times `steps` control steps of scripted episodes on this thread, then bare stepping.
///
/// With `cameras` named, the same episodes run again rendering them (`--features render`).
pub fn bench_sim(task: TaskId, steps: usize, cameras: &Cameras) -> anyhow::Result<BenchResult> {
    if steps == 0 {
        bail!("--steps must be positive");
    }
    let mut env = super::make_env(task)?;
    let (done_steps, _, wall, control_cpu) = time_episodes(&mut env, task, steps)?;
    let control_steps_per_s = done_steps as f64 / wall;
    let per_cpu = |n: f64, cpu: Option<f64>| cpu.filter(|&c| c > 0.05).map(|c| n / c);
    let rendering = if cameras.names.is_empty() {
        None
    } else {
        let mut rendering_env = cameras.apply(super::make_env(task)?)?;
        // Renderers are made on a thread's first frame: not part of the rate.
        rendering_env.reset(0);
        let (with_steps, observations, with_wall, with_cpu) = time_episodes(&mut rendering_env, task, steps)?;
        debug_assert_eq!(with_steps, done_steps, "the same scripted episodes");
        let frames = observations * cameras.names.len();
        Some(RenderResult {
            cameras: cameras.names.clone(),
            width: cameras.width,
            height: cameras.height,
            frames,
            control_steps_per_s: with_steps as f64 / with_wall,
            frames_per_s: frames as f64 / (with_wall - wall).max(1e-9),
            frames_per_cpu_s: per_cpu(frames as f64, with_cpu.zip(control_cpu).map(|(w, c)| w - c)),
        })
    };

    // Bare stepping: the same scene and initial state, the controls held at the first
    // controller output (the arm holds its pose), no controller or task code in the loop.
    env.reset(0);
    env.step(&vec![0.0; env.action_dim()]);
    let physics_steps = steps * SUBSTEPS;
    let sim = env.sim_mut();
    let start = Instant::now();
    let cpu_start = thread_cpu_seconds();
    for _ in 0..physics_steps {
        sim.step();
    }
    let bare = physics_steps as f64 / start.elapsed().as_secs_f64();
    let bare_cpu = cpu_start.zip(thread_cpu_seconds()).map(|(a, b)| b - a);
    Ok(BenchResult {
        task: task.name().to_string(),
        control_steps: done_steps,
        control_steps_per_s,
        bare_physics_steps_per_s: bare,
        bare_control_steps_per_s: bare / SUBSTEPS as f64,
        control_steps_per_cpu_s: per_cpu(done_steps as f64, control_cpu),
        bare_physics_steps_per_cpu_s: per_cpu(physics_steps as f64, bare_cpu),
        threads: 1,
        rendering,
    })
}
