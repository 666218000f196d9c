//! `pacl bench sim`, `model`, `robot`, `stages` and `backends`: the figures that speed goals are
//! stated in. What they measure lives with what is measured (`sim::bench`, `model::bench`,
//! `robot::bench`); this file parses the flags and prints.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, Subcommand};

use super::run::ModelBackend;
use super::tasks::parse_task;
use super::{ConfigArgs, ExitStatus, Printer};
use crate::model::bench::{self as model_bench, BenchOptions};
use crate::robot::bench::{self as robot_bench, RobotBenchOptions};
use crate::sim::{self, Cameras, TaskId, env::SUBSTEPS};

pub const EXAMPLES: &str = "Examples:
  pacl bench sim --task lift --json
  pacl bench model --json --threads 2 --only train_step_b256,sample_n12_ddim10
  pacl bench model --only train_step_img_b64 --image-size 84 --crop 76
  pacl bench robot experiments/quickstart.toml --candidates 12 --json
  pacl bench backends experiments/robosuite_lift.toml --episodes 16 --json";

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Simulation speed: control steps per second on one thread, beside bare MuJoCo stepping.
    #[command(
        after_help = "Examples:\n  pacl bench sim --task lift --json\n  pacl bench sim --task square --steps 5000"
    )]
    Sim(BenchSimArgs),
    /// Time the fixed Diffusion Policy benchmark network (compare with benches/dp_bench.py).
    #[command(
        after_help = "Examples:\n  pacl bench model --json\n  pacl bench model --backend tch --threads 2 --shards 1 --only train_step_b256"
    )]
    Model(BenchModelArgs),
    /// The robot protocol on loopback against a simulated robot: the async control loop at N
    /// candidates with an experiment's networks (99th-percentile control period and inference
    /// latency), and the protocol's overhead per step.
    #[command(
        after_help = "Examples:\n  pacl bench robot experiments/quickstart.toml --json\n  pacl bench robot experiments/quickstart.toml --cameras agentview,robot0_eye_in_hand   # --features render"
    )]
    Robot(BenchRobotArgs),
    /// What cameras cost the rollout stages, policy compute aside: a deployment's and an
    /// evaluation's rollouts with the experiment's cameras against the same without.
    #[command(
        after_help = "Examples:\n  pacl bench stages experiments/quickstart.toml --cameras agentview,robot0_eye_in_hand --json   # --features render"
    )]
    Stages(BenchStagesArgs),
    /// The same evaluation rollouts on each backend an experiment sweeps (the native simulator
    /// and robosuite's bridges): wall time per control step, side by side.
    #[command(
        after_help = "Examples:\n  pacl bench backends experiments/robosuite_lift.toml --episodes 16 --threads 2 --json   # bridges/robosuite/setup.sh first"
    )]
    Backends(BenchBackendsArgs),
}

#[derive(Debug, Args)]
pub struct BenchBackendsArgs {
    /// Experiment whose task and horizon are timed: its first run on each backend it sweeps (the
    /// native simulator is the ratios' anchor).
    #[arg(value_name = "FILE", default_value = "experiments/robosuite_lift.toml")]
    pub file: PathBuf,
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Evaluation episodes on each backend.
    #[arg(long, default_value_t = 8)]
    pub episodes: usize,
    /// Alternations of the backends (each figure is its fastest run).
    #[arg(long, default_value_t = 2)]
    pub repeats: usize,
    /// Worker threads of the rollouts, and robosuite's bridges unless `robosuite.workers` says
    /// otherwise (0: the machine's cores).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Print the figures as one JSON object.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct BenchStagesArgs {
    /// Experiment whose task, horizon and policy windows are timed (its first run).
    #[arg(value_name = "FILE", default_value = "experiments/quickstart.toml")]
    pub file: PathBuf,
    #[command(flatten)]
    pub config: ConfigArgs,
    /// The cameras (comma separated; the experiment's `policy.cameras` when not given; needs
    /// `--features render`).
    #[arg(long, value_delimiter = ',')]
    pub cameras: Vec<String>,
    /// Square image size in pixels (the experiment's `policy.image_size` when not given).
    #[arg(long)]
    pub image_size: Option<u32>,
    /// Episodes of each rollout.
    #[arg(long, default_value_t = 16)]
    pub episodes: usize,
    /// Alternations of the runs without and with cameras (each figure is its fastest run).
    #[arg(long, default_value_t = 2)]
    pub repeats: usize,
    /// Worker threads of the rollouts (0: the machine's cores).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Print the figures as one JSON object.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct BenchRobotArgs {
    /// Experiment whose task, networks and DDIM steps are timed: its first run that ranks
    /// candidates with a critic (else its first run).
    #[arg(value_name = "FILE", default_value = "experiments/quickstart.toml")]
    pub file: PathBuf,
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Candidates per decision (N).
    #[arg(long, default_value_t = 12)]
    pub candidates: usize,
    /// Async episodes, one after another.
    #[arg(long, default_value_t = 3)]
    pub episodes: usize,
    /// Control steps per async episode.
    #[arg(long, default_value_t = 200)]
    pub steps: u32,
    /// Sync steps timed each way (in process and over loopback) for the protocol's overhead.
    #[arg(long, default_value_t = 400)]
    pub protocol_steps: usize,
    /// Cameras the simulated robot renders into every observation (comma separated; needs
    /// `--features render`).
    #[arg(long, value_delimiter = ',')]
    pub cameras: Vec<String>,
    /// Square image size in pixels for `--cameras`.
    #[arg(long, default_value_t = 84)]
    pub image_size: u32,
    /// Backend of the networks.
    #[arg(long, value_enum, default_value_t)]
    pub backend: ModelBackend,
    /// Worker threads of the CPU backend (0: the machine's default).
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Print the figures as one JSON object.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct BenchSimArgs {
    /// Task name.
    #[arg(long, value_parser = parse_task)]
    pub task: TaskId,
    /// Control steps to time (scripted-operator episodes, repeated).
    #[arg(long, default_value_t = 2000)]
    pub steps: usize,
    /// Print JSON lines (the last one holds the result).
    #[arg(long)]
    pub json: bool,
    /// Also time the episodes rendering these cameras (comma-separated; `--features render`).
    #[arg(long, value_delimiter = ',')]
    pub cameras: Vec<String>,
    /// Square image size in pixels for `--cameras`.
    #[arg(long, default_value_t = 84)]
    pub image_size: u32,
}

#[derive(Debug, Clone, Args)]
pub struct BenchModelArgs {
    /// Print one JSON object per figure.
    #[arg(long)]
    pub json: bool,
    /// Backend.
    #[arg(long, value_enum, default_value_t)]
    pub backend: ModelBackend,
    /// Worker threads of the CPU backend (0: the machine's default).
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Timed runs per figure (the median is reported).
    #[arg(long, default_value_t = 10)]
    pub iters: usize,
    /// Untimed runs before timing.
    #[arg(long, default_value_t = 3)]
    pub warmup: usize,
    /// Data-parallel shards of the training step's batch (0: the backend's fixed count, as
    /// `pacl run` trains, 4 on a CPU and 1 on a GPU; 1: the whole batch in one pass).
    #[arg(long, default_value_t = 0)]
    pub shards: usize,
    /// Only these figures (comma separated names); all low-dim ones by default.
    #[arg(long, value_delimiter = ',')]
    pub only: Vec<String>,
    /// Also the image figures (`train_step_img_b64`, `sample_img_n12_ddim10`): the U-Net over two
    /// cameras' ResNet encoders and proprioception.
    #[arg(long)]
    pub images: bool,
    /// Image size of the image figures (pixels, square).
    #[arg(long, default_value_t = 84)]
    pub image_size: usize,
    /// Crop of the image figures (Diffusion Policy's 76 of 84).
    #[arg(long, default_value_t = 76)]
    pub crop: usize,
    /// Width of the image encoders' first ResNet stage (64: ResNet-18).
    #[arg(long, default_value_t = 64)]
    pub encoder_width: usize,
}

pub fn run(command: &BenchCommand, printer: &Printer) -> anyhow::Result<ExitStatus> {
    match command {
        BenchCommand::Sim(args) => bench_sim(args, printer),
        BenchCommand::Model(args) => bench_model(args, printer),
        BenchCommand::Robot(args) => bench_robot(args, printer),
        BenchCommand::Stages(args) => bench_stages(args, printer),
        BenchCommand::Backends(args) => bench_backends(args, printer),
    }
}

fn bench_sim(args: &BenchSimArgs, printer: &Printer) -> anyhow::Result<ExitStatus> {
    let cameras = sim::Cameras::square(&args.cameras, args.image_size);
    let result = sim::bench::bench_sim(args.task, args.steps, &cameras)?;
    if args.json {
        writeln!(printer, "{}", serde_json::to_string(&result)?)?;
        return Ok(ExitStatus::Success);
    }
    writeln!(
        printer,
        "{}: {:.0} control steps/s (OSC + {SUBSTEPS} substeps + task, 1 thread); bare MuJoCo {:.0} physics steps/s = {:.0} control steps/s",
        result.task, result.control_steps_per_s, result.bare_physics_steps_per_s, result.bare_control_steps_per_s
    )?;
    if let (Some(c), Some(b)) = (result.control_steps_per_cpu_s, result.bare_physics_steps_per_cpu_s) {
        writeln!(
            printer,
            "per CPU second: {c:.0} control steps/s; bare {b:.0} physics steps/s = {:.0} control steps/s",
            b / SUBSTEPS as f64
        )?;
    }
    if let Some(r) = &result.rendering {
        writeln!(
            printer,
            "rendering {} at {}×{}: {:.0} control steps/s; {} frames, {:.0} frames/s{}",
            r.cameras.join(", "),
            r.width,
            r.height,
            r.control_steps_per_s,
            r.frames,
            r.frames_per_s,
            r.frames_per_cpu_s.map_or(String::new(), |f| format!(", {f:.0} per CPU second"))
        )?;
    }
    Ok(ExitStatus::Success)
}

fn bench_model(args: &BenchModelArgs, printer: &Printer) -> anyhow::Result<ExitStatus> {
    let options = BenchOptions {
        backend: args.backend.into(),
        threads: args.threads,
        iters: args.iters,
        warmup: args.warmup,
        shards: args.shards,
        only: args.only.iter().map(|s| s.trim().to_string()).filter(|s| !s.is_empty()).collect(),
        image: model_bench::ImageBench {
            image_size: args.image_size,
            crop: args.crop,
            encoder_width: args.encoder_width,
        },
        images: args.images,
    };
    for f in model_bench::measure(&options)? {
        if args.json {
            writeln!(printer, "{}", serde_json::to_string(&f)?)?;
        } else {
            let image = f.image.map_or(String::new(), |i| {
                format!("  images {0}×{0} cropped {1}×{1}, encoder width {2}", i.image_size, i.crop, i.encoder_width)
            });
            writeln!(
                printer,
                "{:<22} {:>10.2} ms  params {:>9}  backend {} ({} threads){image}",
                f.name, f.ms, f.params, f.backend, f.threads
            )?;
        }
    }
    Ok(ExitStatus::Success)
}

fn bench_stages(args: &BenchStagesArgs, printer: &Printer) -> anyhow::Result<ExitStatus> {
    let expanded = match super::load_or_report(&args.file, &args.config) {
        Ok(expanded) => expanded,
        Err(status) => return Ok(status),
    };
    let mut exp = expanded.runs.into_iter().next().map(|r| r.experiment).context("the experiment has no run")?;
    if !args.cameras.is_empty() {
        exp.policy.cameras = args.cameras.clone();
    }
    if let Some(size) = args.image_size {
        exp.policy.image_size = Some(std::num::NonZeroU32::new(size).context("--image-size must be at least 1")?);
    }
    if args.threads > 0 {
        let _ = rayon::ThreadPoolBuilder::new().num_threads(args.threads).build_global();
    }
    let options = crate::pipeline::bench::StageBenchOptions { episodes: args.episodes, repeats: args.repeats };
    let r = crate::pipeline::bench::bench_stages(&exp, &options)?;
    if args.json {
        writeln!(printer, "{}", serde_json::to_string(&r)?)?;
        return Ok(ExitStatus::Success);
    }
    writeln!(
        printer,
        "{}: {} episodes, {} control steps, {} threads; cameras {} at {}×{}",
        r.task,
        r.episodes,
        r.steps,
        r.threads,
        r.cameras.join(", "),
        r.image_size,
        r.image_size
    )?;
    for t in [&r.deploy, &r.evaluate] {
        writeln!(
            printer,
            "{:<8} {:>8.2} s low-dim, {:>8.2} s with cameras: {:.2}×",
            t.stage, t.lowdim_s, t.cameras_s, t.ratio
        )?;
    }
    writeln!(
        printer,
        "deploy's episode files: {} bytes low-dim, {} with cameras",
        r.deploy_bytes_lowdim, r.deploy_bytes_cameras
    )?;
    Ok(ExitStatus::Success)
}

fn bench_backends(args: &BenchBackendsArgs, printer: &Printer) -> anyhow::Result<ExitStatus> {
    let expanded = match super::load_or_report(&args.file, &args.config) {
        Ok(expanded) => expanded,
        Err(status) => return Ok(status),
    };
    let mut runs: Vec<crate::config::Experiment> = Vec::new();
    for run in expanded.runs {
        if !runs.iter().any(|e| e.backend == run.experiment.backend) {
            runs.push(run.experiment);
        }
    }
    if args.threads > 0 {
        let _ = rayon::ThreadPoolBuilder::new().num_threads(args.threads).build_global();
    }
    let options = crate::pipeline::bench::BackendBenchOptions { episodes: args.episodes, repeats: args.repeats };
    let r = crate::pipeline::bench::bench_backends(&runs, &options)?;
    if args.json {
        writeln!(printer, "{}", serde_json::to_string(&r)?)?;
        return Ok(ExitStatus::Success);
    }
    writeln!(
        printer,
        "{}: {} evaluation episodes on each backend, {} threads, no cameras",
        r.task, r.episodes, r.threads
    )?;
    for b in &r.backends {
        writeln!(
            printer,
            "{:<10} {:>7.2} ms per control step ({} steps in {:.2} s; environments made in {:.2} s): {:.2}×",
            b.backend, b.ms_per_step, b.steps, b.rollouts_s, b.startup_s, b.ratio
        )?;
    }
    Ok(ExitStatus::Success)
}

fn bench_robot(args: &BenchRobotArgs, printer: &Printer) -> anyhow::Result<ExitStatus> {
    let expanded = match super::load_or_report(&args.file, &args.config) {
        Ok(expanded) => expanded,
        Err(status) => return Ok(status),
    };
    let runs: Vec<_> = expanded.runs.into_iter().map(|r| r.experiment).collect();
    let exp = runs.iter().find(|e| crate::methods::critic(e).is_some()).unwrap_or(&runs[0]);
    if args.threads > 0 {
        // The CPU backend runs on rayon's global pool.
        let _ = rayon::ThreadPoolBuilder::new().num_threads(args.threads).build_global();
    }
    let device = crate::model::BackendKind::from(args.backend).device()?;
    let opts = RobotBenchOptions {
        candidates: args.candidates,
        episodes: args.episodes,
        steps: args.steps,
        protocol_steps: args.protocol_steps,
        cameras: Cameras::square(&args.cameras, args.image_size),
    };
    let r = robot_bench::bench_robot(exp, &opts, &device)?;
    if args.json {
        writeln!(printer, "{}", serde_json::to_string(&r)?)?;
        return Ok(ExitStatus::Success);
    }
    let a = &r.async_loop;
    writeln!(
        printer,
        "{} at {} Hz ({:.0} ms), N = {}, {} DDIM steps, critic {}",
        r.task, r.control_hz, r.period_ms, r.candidates, r.ddim_steps, r.critic
    )?;
    writeln!(
        printer,
        "async: {} episodes, {} steps: control period p99 {:.1} ms (mean {:.1}, max {:.1}); inference p99 {:.1} ms (mean {:.1}); chunks {} sent, {} late, {} dropped; {} steps held: {}",
        a.episodes,
        a.steps,
        a.control_period_p99_ms,
        a.control_period_mean_ms,
        a.control_period_max_ms,
        a.inference_p99_ms,
        a.inference_mean_ms,
        a.chunks_sent,
        a.chunks_late,
        a.chunks_dropped,
        a.held_steps,
        if a.holds_rate { "holds the rate" } else { "does not hold the rate" }
    )?;
    let p = &r.protocol;
    let cameras = if r.cameras.is_empty() {
        "no cameras".to_string()
    } else {
        format!("{} at {}×{}", r.cameras.join(", "), r.image_size, r.image_size)
    };
    writeln!(
        printer,
        "protocol ({cameras}, {} B per observation): step {:.3} ms over loopback, {:.3} ms in process: overhead {:.3} ms",
        p.observation_bytes, p.loopback_step_ms, p.in_process_step_ms, p.overhead_ms
    )?;
    Ok(ExitStatus::Success)
}
