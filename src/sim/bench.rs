//! `pacl bench sim`: control steps per second of a task on one thread (scripted-operator
//! episodes: OSC at every substep, observations, success checks), beside bare MuJoCo stepping of
//! the same scene. The command line is in `cli::bench`.

use std::time::Instant;

use anyhow::bail;

use super::{Profile, TaskId, demo, env::SUBSTEPS};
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
pub fn bench_sim(task: TaskId, steps: usize) -> anyhow::Result<BenchResult> {
    if steps == 0 {
        bail!("--steps must be positive");
    }
    let mut env = super::make_env(task)?;
    let start = Instant::now();
    let cpu_start = thread_cpu_seconds();
    let mut done_steps = 0;
    let mut episode = 0u64;
    while done_steps < steps {
        let mut op = demo::Operator::new(task, Profile::Okay, episode);
        let mut obs = env.reset(episode);
        loop {
            let action = op.act(&obs);
            let r = env.step(&action);
            obs = r.observation;
            done_steps += 1;
            if r.done || done_steps >= steps {
                break;
            }
        }
        episode += 1;
    }
    let control_steps_per_s = done_steps as f64 / start.elapsed().as_secs_f64();
    let control_cpu = cpu_start.zip(thread_cpu_seconds()).map(|(a, b)| b - a);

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
    let per_cpu = |n: f64, cpu: Option<f64>| cpu.filter(|&c| c > 0.05).map(|c| n / c);
    Ok(BenchResult {
        task: task.name().to_string(),
        control_steps: done_steps,
        control_steps_per_s,
        bare_physics_steps_per_s: bare,
        bare_control_steps_per_s: bare / SUBSTEPS as f64,
        control_steps_per_cpu_s: per_cpu(done_steps as f64, control_cpu),
        bare_physics_steps_per_cpu_s: per_cpu(physics_steps as f64, bare_cpu),
        threads: 1,
    })
}
