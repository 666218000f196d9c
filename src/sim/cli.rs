//! Command-line front ends of the simulation: `pacl tasks`, `pacl tasks show`, `pacl demos`,
//! `pacl inspect` and `pacl bench sim`. The clap argument structs live here with a `run`
//! function each, so the binary only routes to them.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

use super::{Profile, TaskId, demo, env::SUBSTEPS};
use crate::episode::{Environment, Episode, Outcome};
use crate::episode_file;

/// `pacl tasks [show TASK --mjcf]`: list the simulated tasks or show one.
#[derive(Debug, Args)]
pub struct TasksArgs {
    #[command(subcommand)]
    pub command: Option<TasksCommand>,
}

#[derive(Debug, Subcommand)]
pub enum TasksCommand {
    /// Show one task: its observation keys and sizes, or its full scene MJCF.
    Show {
        /// Task name (`pacl tasks` lists them).
        task: String,
        /// Print the complete scene MJCF instead of the summary.
        #[arg(long)]
        mjcf: bool,
    },
}

pub fn run_tasks(args: &TasksArgs) -> anyhow::Result<()> {
    match &args.command {
        None => {
            for task in TaskId::ALL {
                println!("{:<8} {}", task.name(), task.description());
            }
        }
        Some(TasksCommand::Show { task, mjcf: true }) => print!("{}", super::scene_mjcf(task.parse::<TaskId>()?)),
        Some(TasksCommand::Show { task, mjcf: false }) => {
            let task = task.parse::<TaskId>()?;
            let mut env = super::make_env(task)?;
            let obs = env.reset(0);
            println!("task        {task}");
            println!(
                "horizon     {} control steps at {} Hz ({SUBSTEPS} physics steps each)",
                env.horizon(),
                env.control_hz()
            );
            println!(
                "action      {} (per arm: 3 translation × 0.05 m, 3 axis-angle × 0.5 rad, 1 gripper)",
                env.action_dim()
            );
            for (key, value) in &obs.low_dim {
                println!("obs         {key:<22} {}", value.len());
            }
        }
    }
    Ok(())
}

/// `pacl demos`: collect scripted demonstrations into MCAP files.
#[derive(Debug, Args)]
pub struct DemosArgs {
    /// Task name.
    #[arg(long)]
    pub task: String,
    /// Number of episodes.
    #[arg(long)]
    pub episodes: usize,
    /// Seed of the collection (episode i uses a seed derived from it and i).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output directory (created if needed).
    #[arg(long)]
    pub out: PathBuf,
    /// Operator skill: better, okay, worse.
    #[arg(long, default_value = "okay", value_parser = parse_profile)]
    pub profile: Profile,
    /// Worker threads (0: all cores).
    #[arg(long, default_value_t = 0)]
    pub jobs: usize,
    /// Cameras to record, comma-separated (`agentview,robot0_eye_in_hand`); needs a build with
    /// `--features render`.
    #[arg(long, value_delimiter = ',')]
    pub cameras: Vec<String>,
    /// Square image size in pixels for `--cameras`.
    #[arg(long, default_value_t = 84)]
    pub image_size: u32,
}

fn parse_profile(s: &str) -> Result<Profile, String> {
    s.parse::<Profile>().map_err(|e| e.to_string())
}

pub fn run_demos(args: &DemosArgs) -> anyhow::Result<()> {
    let task = args.task.parse::<TaskId>()?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let bar = ProgressBar::new(args.episodes as u64);
    bar.set_style(
        ProgressStyle::with_template("{spinner} {prefix} [{bar:30}] {pos}/{len} episodes, {per_sec}, eta {eta} {msg}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar.set_prefix(format!("{} ({})", args.task, args.profile));
    let write_error = std::sync::Mutex::new(None);
    let successes = std::sync::atomic::AtomicUsize::new(0);
    let out = args.out.clone();
    let on_done = |episode: &Episode| {
        if episode.outcome == Outcome::Success {
            successes.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        }
        let path = out.join(episode_file::episode_file_name(episode));
        if let Err(e) = episode_file::write_episode(&path, episode) {
            write_error.lock().expect("lock").get_or_insert(e);
        }
        bar.set_message(format!("{} successful", successes.load(std::sync::atomic::Ordering::Relaxed)));
        bar.inc(1);
    };
    let cameras = super::Cameras { names: args.cameras.clone(), width: args.image_size, height: args.image_size };
    let episodes =
        super::collect_demos_with(task, args.episodes, args.seed, args.profile, args.jobs, &cameras, &on_done)?;
    bar.finish();
    if let Some(e) = write_error.into_inner().expect("lock") {
        return Err(e.into());
    }
    print_summary(&episodes, &args.out);
    Ok(())
}

fn print_summary(episodes: &[Episode], location: &Path) {
    let stats = Stats::of(episodes);
    println!(
        "{} episodes in {}: {} successful ({:.1}%), length mean {:.1}, min {}, max {}",
        stats.episodes,
        location.display(),
        stats.successes,
        100.0 * stats.successes as f64 / stats.episodes.max(1) as f64,
        stats.mean_length,
        stats.min_length,
        stats.max_length
    );
}

#[derive(Debug, serde::Serialize)]
struct Stats {
    episodes: usize,
    successes: usize,
    mean_length: f64,
    min_length: usize,
    max_length: usize,
    mean_success_length: f64,
}

impl Stats {
    fn of(episodes: &[Episode]) -> Self {
        let lengths: Vec<usize> = episodes.iter().map(Episode::len).collect();
        let success: Vec<usize> = episodes.iter().filter(|e| e.outcome == Outcome::Success).map(Episode::len).collect();
        let mean = |v: &[usize]| if v.is_empty() { 0.0 } else { v.iter().sum::<usize>() as f64 / v.len() as f64 };
        Self {
            episodes: episodes.len(),
            successes: success.len(),
            mean_length: mean(&lengths),
            min_length: lengths.iter().copied().min().unwrap_or(0),
            max_length: lengths.iter().copied().max().unwrap_or(0),
            mean_success_length: mean(&success),
        }
    }
}

/// `pacl inspect PATH`: summarise an episode file or a directory of them.
#[derive(Debug, Args)]
pub struct InspectArgs {
    /// An episode file (`.mcap`) or a directory of them.
    pub path: PathBuf,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
}

pub fn run_inspect(args: &InspectArgs) -> anyhow::Result<()> {
    let episodes = if args.path.is_dir() {
        episode_file::read_dir(&args.path)?
    } else {
        vec![episode_file::read_episode(&args.path)?]
    };
    if args.json {
        let stats = Stats::of(&episodes);
        let list: Vec<_> = episodes
            .iter()
            .map(|e| {
                serde_json::json!({
                    "task": e.meta.task, "episode_id": e.meta.episode_id, "seed": e.meta.seed,
                    "source": e.meta.source, "producer": e.meta.producer, "outcome": e.outcome,
                    "length": e.len(),
                })
            })
            .collect();
        println!("{}", serde_json::json!({ "summary": stats, "episodes": list }));
    } else {
        for e in &episodes {
            println!(
                "{:<8} episode {:>5}  seed {:>20}  {:<7} {:<8} {:>4} steps  {:?}",
                e.meta.task,
                e.meta.episode_id,
                e.meta.seed,
                e.meta.producer,
                format!("{:?}", e.outcome).to_lowercase(),
                e.len(),
                e.obs_dims
            );
        }
        print_summary(&episodes, &args.path);
    }
    Ok(())
}

/// `pacl bench sim`: control steps per second on one thread, beside bare MuJoCo stepping.
#[derive(Debug, Args)]
pub struct BenchSimArgs {
    /// Task name.
    #[arg(long)]
    pub task: String,
    /// Control steps to time (scripted-operator episodes, repeated).
    #[arg(long, default_value_t = 2000)]
    pub steps: usize,
    /// Print JSON lines (the last one holds the result).
    #[arg(long)]
    pub json: bool,
}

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

pub fn run_bench_sim(args: &BenchSimArgs) -> anyhow::Result<()> {
    let result = bench_sim(args.task.parse::<TaskId>()?, args.steps)?;
    if args.json {
        println!("{}", serde_json::to_string(&result)?);
    } else {
        println!(
            "{}: {:.0} control steps/s (OSC + {SUBSTEPS} substeps + task, 1 thread); bare MuJoCo {:.0} physics steps/s = {:.0} control steps/s",
            result.task, result.control_steps_per_s, result.bare_physics_steps_per_s, result.bare_control_steps_per_s
        );
        if let (Some(c), Some(b)) = (result.control_steps_per_cpu_s, result.bare_physics_steps_per_cpu_s) {
            println!(
                "per CPU second: {c:.0} control steps/s; bare {b:.0} physics steps/s = {:.0} control steps/s",
                b / SUBSTEPS as f64
            );
        }
    }
    Ok(())
}
