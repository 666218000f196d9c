//! `pacl run FILE`: executes an experiment's plan (or prints it with `--dry-run`), reusing every
//! stage output that exists.

use std::path::PathBuf;

use anyhow::Context as _;
use clap::{Args, ValueEnum};

use super::{ConfigArgs, ExitStatus, Printer, load_or_report, logging};
use crate::model::BackendKind;
use crate::runner::{self, Plan, Store};

pub const HELP: &str = "Stage outputs are cached under OUT/stages/<stage>/<key>; runs are written to \
OUT/<name>/<run_id>/. An interrupted run resumes where it stopped.

Examples:
  pacl run experiments/quickstart.toml
  pacl run experiments/square_ablation.toml --dry-run
  pacl run experiments/square_ablation.toml --profile smoke --jobs 2";

/// The burn backend of `--model-backend` / `--backend`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Default)]
pub enum ModelBackend {
    /// Pure Rust on the CPU (burn-flex), the default.
    #[default]
    Flex,
    /// libtorch on the CPU (a build with `--features tch`).
    Tch,
    /// libtorch on CUDA device 0 (a build with `--features tch`).
    TchCuda,
    /// burn-cuda: reserved, not buildable offline (docs/models.md).
    Cuda,
}

impl From<ModelBackend> for BackendKind {
    fn from(backend: ModelBackend) -> BackendKind {
        match backend {
            ModelBackend::Flex => BackendKind::Flex,
            ModelBackend::Tch => BackendKind::Tch,
            ModelBackend::TchCuda => BackendKind::TchCuda,
            ModelBackend::Cuda => BackendKind::Cuda,
        }
    }
}

#[derive(Debug, Args)]
pub struct RunArgs {
    /// Experiment file.
    #[arg(value_name = "FILE")]
    pub file: PathBuf,
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Output root: runs go to OUT/<name>/<run_id>, stage outputs to OUT/stages.
    #[arg(long, value_name = "DIR", default_value = "runs")]
    pub out: PathBuf,
    /// Print the plan (every stage of every run: cached, shared or to run) and stop.
    #[arg(long)]
    pub dry_run: bool,
    /// Stage executions run in parallel (default: the number of CPUs).
    #[arg(long, short = 'j', value_name = "N")]
    pub jobs: Option<usize>,
    /// The burn backend that trains and runs the models. An execution choice like --jobs: it is
    /// not part of the stage keys.
    #[arg(long, value_enum, value_name = "BACKEND", default_value_t)]
    pub model_backend: ModelBackend,
}

pub fn run(args: &RunArgs, printer: &Printer) -> anyhow::Result<ExitStatus> {
    let expanded = match load_or_report(&args.file, &args.config) {
        Ok(expanded) => expanded,
        Err(status) => return Ok(status),
    };
    let store = Store::new(&args.out);
    let plan = Plan::new(&expanded, &store);
    if args.dry_run {
        printer.write_str(&plan.render(&args.out.display().to_string()))?;
        return Ok(ExitStatus::Success);
    }
    let jobs = args.jobs.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    // A backend this build lacks is refused before anything is written.
    let kind = BackendKind::from(args.model_backend);
    let device = kind.device().context("--model-backend")?;
    let experiment_dir = args.out.join(&plan.name);
    let log = logging::log_to_file(&experiment_dir)
        .with_context(|| format!("cannot open the log file in {}", experiment_dir.display()))?;
    tracing::debug!("logging to {}", log.display());
    tracing::info!(
        "{}: {} runs, {} stage executions to run, {} cached, {jobs} jobs",
        plan.name,
        plan.runs.len(),
        plan.pending(),
        plan.nodes.len() - plan.pending()
    );
    let executor = crate::pipeline::PaclExecutor::new(jobs).with_device(device).with_train_shards(kind.train_shards());
    let summary =
        runner::execute(&plan, &store, &executor, jobs).with_context(|| format!("running {}", args.file.display()))?;
    writeln!(
        printer,
        "{}: {} stage executions ran, {} were cached; runs in {}",
        plan.name,
        summary.count(runner::Outcome::Ran),
        summary.count(runner::Outcome::Cached),
        experiment_dir.display()
    )?;
    Ok(ExitStatus::Success)
}
