//! The `pacl` command line: argument definitions (clap derive) and one function per subcommand.
//! Adding a subcommand is a variant of [`Command`] plus an arm in [`run`].

use std::io::Write as _;
use std::path::PathBuf;

use anyhow::Context as _;
use clap::{Args, Parser, Subcommand, ValueEnum};

use crate::config::{self, Overrides};
use crate::runner::{self, Plan, Store};

mod logging;

/// pacl: Predictive Action Chunk Learning, from declarative experiment files.
#[derive(Debug, Parser)]
#[command(name = "pacl", version, about, long_about = None, after_help = EXAMPLES)]
pub struct Cli {
    /// More log output (-v: debug, -vv: trace); RUST_LOG overrides.
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    pub verbose: u8,
    /// Only warnings and errors.
    #[arg(short, long, global = true, conflicts_with = "verbose")]
    pub quiet: bool,
    #[command(subcommand)]
    pub command: Command,
}

const EXAMPLES: &str = "\
Examples:
  pacl check experiments/*.toml
  pacl expand experiments/square_ablation.toml --format table
  pacl run experiments/quickstart.toml --profile smoke --dry-run
  pacl run experiments/quickstart.toml --set inference.candidates=4
  pacl report runs/quickstart";

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Validate experiment files; exits with status 2 and located errors if one is invalid.
    #[command(
        after_help = "Examples:\n  pacl check experiments/*.toml\n  pacl check experiments/quickstart.toml --profile smoke --set critic.variant=chunk"
    )]
    Check(CheckArgs),
    /// Print the runs an experiment's sweep expands to.
    #[command(after_help = "Output: one JSON object per line with run_id, axes (sweep values and seed) and config \
(the fully resolved configuration); --format table prints a table instead.\n\nExamples:\n  pacl expand experiments/square_ablation.toml\n  pacl expand experiments/square_ablation.toml --format table")]
    Expand(ExpandArgs),
    /// Print the JSON Schema (draft 2020-12) of experiment files.
    #[command(after_help = "Examples:\n  pacl schema > schemas/experiment.schema.json")]
    Schema,
    /// Run an experiment's stages, reusing every stage output that already exists.
    #[command(after_help = "Stage outputs are cached under OUT/stages/<stage>/<key>; runs are written to \
OUT/<name>/<run_id>/. An interrupted run resumes where it stopped.\n\nExamples:\n  pacl run experiments/quickstart.toml\n  pacl run experiments/square_ablation.toml --dry-run\n  pacl run experiments/square_ablation.toml --profile smoke --jobs 2")]
    Run(RunArgs),
    /// Summarise the runs stored under a directory.
    #[command(after_help = "Examples:\n  pacl report runs\n  pacl report runs/square_ablation --format json")]
    Report(ReportArgs),
    /// List the simulated tasks, or show one (`tasks show TASK [--mjcf]`).
    Tasks(crate::sim::cli::TasksArgs),
    /// Collect scripted demonstrations into MCAP episode files.
    Demos(crate::sim::cli::DemosArgs),
    /// Summarise an episode file or a directory of them.
    Inspect(crate::sim::cli::InspectArgs),
    /// Benchmarks (`bench sim`, `bench model`).
    #[command(subcommand)]
    Bench(BenchCommand),
}

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Simulation speed: control steps per second on one thread, beside bare MuJoCo stepping.
    Sim(crate::sim::cli::BenchSimArgs),
    /// Time the fixed Diffusion Policy benchmark network (compare with benches/dp_bench.py).
    Model(crate::model::bench::Args),
}

/// Overrides shared by the commands that load an experiment.
#[derive(Debug, Args, Clone, Default)]
pub struct ConfigArgs {
    /// Override a field, KEY=VALUE with a dotted key and a TOML value (repeatable; later wins).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Apply the named override set `[profiles.NAME]` of the file.
    #[arg(long, value_name = "NAME")]
    pub profile: Option<String>,
}

impl ConfigArgs {
    pub fn overrides(&self) -> Overrides {
        Overrides { sets: self.sets.clone(), profile: self.profile.clone(), env: Overrides::env_from_process() }
    }
}

#[derive(Debug, Args)]
pub struct CheckArgs {
    /// Experiment files.
    #[arg(required = true, value_name = "FILE")]
    pub files: Vec<PathBuf>,
    #[command(flatten)]
    pub config: ConfigArgs,
}

#[derive(Debug, Clone, Copy, ValueEnum, Default)]
pub enum Format {
    /// One JSON object per line.
    #[default]
    Json,
    /// Aligned columns for people.
    Table,
}

#[derive(Debug, Args)]
pub struct ExpandArgs {
    /// Experiment file.
    #[arg(value_name = "FILE")]
    pub file: PathBuf,
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Output format.
    #[arg(long, value_enum, default_value_t)]
    pub format: Format,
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
    /// The burn backend that trains and runs the models: flex (pure Rust, the default), or tch /
    /// tch-cuda (libtorch, in a build with `--features tch`). An execution choice like --jobs:
    /// it is not part of the stage keys.
    #[arg(long, value_name = "BACKEND", default_value = "flex")]
    pub model_backend: String,
}

#[derive(Debug, Args)]
pub struct ReportArgs {
    /// The output root, an experiment's directory, or one run's directory.
    #[arg(value_name = "DIR")]
    pub dir: PathBuf,
    /// Output format: `table` shows every run's progress; the others list the evaluated runs
    /// (task, method, critic, conditioning, N, composition, successes, rate, 95% interval), and
    /// markdown / latex add the paper's layouts (methods × tasks, critic variants × N).
    #[arg(long, value_enum, default_value = "table")]
    pub format: ReportFormatArg,
    /// Where the figures go (PNG and SVG); default DIR/figures.
    #[arg(long, value_name = "DIR")]
    pub figures: Option<PathBuf>,
    /// Do not write figures.
    #[arg(long)]
    pub no_figures: bool,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum ReportFormatArg {
    /// Every stored run with its sweep values and finished stages.
    Table,
    Markdown,
    Csv,
    /// A list of row objects.
    Json,
    Latex,
}

/// Invalid user input (an experiment or an override): printed as is, exit status 2.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct InvalidInput(pub String);

/// Parses the process arguments and runs the command.
pub fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    logging::init(cli.verbose, cli.quiet);
    run(cli.command)
}

/// Runs one command.
pub fn run(command: Command) -> anyhow::Result<()> {
    match command {
        Command::Check(args) => check(args),
        Command::Expand(args) => expand(args),
        Command::Schema => {
            print!("{}", config::schema_text());
            Ok(())
        }
        Command::Run(args) => run_experiment(args),
        Command::Report(args) => report(args),
        Command::Tasks(args) => crate::sim::cli::run_tasks(&args),
        Command::Demos(args) => crate::sim::cli::run_demos(&args),
        Command::Inspect(args) => crate::sim::cli::run_inspect(&args),
        Command::Bench(BenchCommand::Sim(args)) => crate::sim::cli::run_bench_sim(&args),
        Command::Bench(BenchCommand::Model(args)) => crate::model::bench::run(&args),
    }
}

fn load(file: &std::path::Path, args: &ConfigArgs) -> anyhow::Result<config::Expanded> {
    config::load(file, &args.overrides()).map_err(|invalid| InvalidInput(invalid.rendered).into())
}

fn check(args: CheckArgs) -> anyhow::Result<()> {
    let overrides = args.config.overrides();
    let mut rendered = String::new();
    let mut bad = 0;
    for file in &args.files {
        match config::load(file, &overrides) {
            Ok(expanded) => {
                println!("ok: {} ({} run{})", file.display(), expanded.runs.len(), plural(expanded.runs.len()));
            }
            Err(invalid) => {
                bad += 1;
                rendered.push_str(&invalid.rendered);
            }
        }
    }
    if bad > 0 {
        let n = args.files.len();
        rendered.push_str(&format!("{bad} of {n} experiment file{} invalid\n", if n == 1 { " is" } else { "s are" }));
        return Err(InvalidInput(rendered).into());
    }
    Ok(())
}

fn plural(n: usize) -> &'static str {
    if n == 1 { "" } else { "s" }
}

fn expand(args: ExpandArgs) -> anyhow::Result<()> {
    let expanded = load(&args.file, &args.config)?;
    let mut out = std::io::stdout().lock();
    match args.format {
        Format::Json => {
            for run in &expanded.runs {
                let axes = serde_json::Value::Object(run.axes.clone().into_iter().collect());
                writeln!(
                    out,
                    "{{\"run_id\":{},\"axes\":{},\"config\":{}}}",
                    serde_json::Value::String(run.run_id.clone()),
                    axes,
                    run.experiment.to_json()
                )?;
            }
        }
        Format::Table => {
            let mut rows = vec![std::iter::once("run_id".to_string()).chain(expanded.axes.iter().cloned()).collect()];
            for run in &expanded.runs {
                let mut row = vec![run.run_id.clone()];
                row.extend(
                    expanded.axes.iter().map(|a| run.axes.get(a).map(runner::plan::show_value).unwrap_or_default()),
                );
                rows.push(row);
            }
            if let Some(description) = &expanded.file.description {
                writeln!(out, "{}: {}", expanded.file.name, description.trim())?;
            }
            writeln!(out, "{} run{}", expanded.runs.len(), plural(expanded.runs.len()))?;
            write!(out, "{}", runner::plan::table(&rows))?;
        }
    }
    Ok(())
}

fn run_experiment(args: RunArgs) -> anyhow::Result<()> {
    let expanded = load(&args.file, &args.config)?;
    let store = Store::new(&args.out);
    let plan = Plan::new(&expanded, &store);
    if args.dry_run {
        print!("{}", plan.render(&args.out.display().to_string()));
        return Ok(());
    }
    let jobs = args.jobs.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    // A backend this build lacks is refused before anything is written.
    let kind =
        crate::model::BackendKind::parse(&args.model_backend).map_err(|e| anyhow::anyhow!("--model-backend: {e}"))?;
    let device = kind.device().map_err(|e| anyhow::anyhow!("--model-backend: {e}"))?;
    let experiment_dir = args.out.join(&plan.name);
    let log = logging::log_to_file(&experiment_dir)
        .map_err(|e| anyhow::anyhow!("cannot open the log file in {}: {e}", experiment_dir.display()))?;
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
    println!(
        "{}: {} stage executions ran, {} were cached; runs in {}",
        plan.name,
        summary.count(runner::Outcome::Ran),
        summary.count(runner::Outcome::Cached),
        args.out.join(&plan.name).display()
    );
    Ok(())
}

fn report(args: ReportArgs) -> anyhow::Result<()> {
    use crate::report::{self as rep, ReportFormat};
    let format = match args.format {
        ReportFormatArg::Table => {
            print!("{}", rep::progress::render(&rep::progress::collect(&args.dir)?));
            None
        }
        ReportFormatArg::Markdown => Some(ReportFormat::Markdown),
        ReportFormatArg::Csv => Some(ReportFormat::Csv),
        ReportFormatArg::Json => Some(ReportFormat::Json),
        ReportFormatArg::Latex => Some(ReportFormat::Latex),
    };
    let runs = rep::stored_runs(&args.dir)?;
    let rows = rep::rows(&runs)?;
    if let Some(format) = format {
        print!("{}", rep::table::render_rows(&rows, format));
        if matches!(format, ReportFormat::Markdown | ReportFormat::Latex) && !rows.is_empty() {
            println!("\nMethods × tasks:\n\n{}", rep::table::methods_by_tasks(&rows, format));
            println!("Critic variants × N:\n\n{}", rep::table::variants_by_candidates(&rows, format));
        }
    }
    if !args.no_figures && !rows.is_empty() {
        let dir = args.figures.clone().unwrap_or_else(|| args.dir.join("figures"));
        match rep::write_figures(&runs, &rows, &dir) {
            Ok(files) => tracing::info!("{} figure files in {}", files.len(), dir.display()),
            Err(e) => tracing::warn!("figures not written: {e}"),
        }
    }
    Ok(())
}
