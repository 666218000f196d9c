//! The `pacl` command line: the clap types (here and in each subcommand's file, nowhere else in
//! the crate) and one file per subcommand (uv's `commands/`), each a `run` function that takes the
//! parsed settings and a [`Printer`] and returns an [`ExitStatus`]. Input is parsed at this edge:
//! task names become [`TaskId`](crate::sim::TaskId)s, backends [`BackendKind`](crate::model::BackendKind)s,
//! before any command runs. Adding a subcommand is a file here, a variant of [`Command`] and an arm
//! in [`run`].

use std::process::ExitCode;

use clap::{Args, Parser, Subcommand};

mod bench;
mod cancel;
mod check;
mod demos;
mod expand;
mod export;
mod inspect;
mod label;
mod logging;
mod printer;
mod replay;
mod report;
mod run;
mod schema;
mod serve;
mod stage_task;
mod status;
mod tasks;

pub use printer::{Printer, is_broken_pipe};

use crate::config::{self, Overrides};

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
    #[command(after_help = check::EXAMPLES)]
    Check(check::CheckArgs),
    /// Print the runs an experiment's sweep expands to.
    #[command(after_help = expand::HELP)]
    Expand(expand::ExpandArgs),
    /// Print the JSON Schema (draft 2020-12) of experiment files.
    #[command(after_help = schema::EXAMPLES)]
    Schema,
    /// Run an experiment's stages, reusing every stage output that already exists.
    #[command(after_help = run::HELP)]
    Run(run::RunArgs),
    /// Show where each stage execution of an experiment stands (queued, running, done, failed, ...).
    #[command(after_help = status::EXAMPLES)]
    Status(status::StatusArgs),
    /// Cancel an experiment's queued and running Slurm jobs.
    #[command(after_help = cancel::EXAMPLES)]
    Cancel(cancel::CancelArgs),
    /// Run one stage execution of a Slurm submission (what its array tasks run).
    #[command(hide = true, after_help = stage_task::EXAMPLES)]
    StageTask(stage_task::StageTaskArgs),
    /// Summarise the runs stored under a directory.
    #[command(after_help = report::EXAMPLES)]
    Report(report::ReportArgs),
    /// List the simulated tasks, or show one (`tasks show TASK [--mjcf]`).
    #[command(after_help = tasks::EXAMPLES)]
    Tasks(tasks::TasksArgs),
    /// Collect scripted demonstrations into MCAP episode files.
    #[command(after_help = demos::EXAMPLES)]
    Demos(demos::DemosArgs),
    /// Summarise an episode file or a directory of them.
    #[command(after_help = inspect::EXAMPLES)]
    Inspect(inspect::InspectArgs),
    /// Replay an episode's or a list's actions in a task and print each step's observations.
    #[command(after_help = replay::EXAMPLES)]
    Replay(replay::ReplayArgs),
    /// Write a directory's episode files as a robomimic HDF5 file or a LeRobot v3 dataset.
    #[command(after_help = export::EXAMPLES)]
    Export(export::ExportArgs),
    /// Benchmarks (`bench sim`, `bench model`, `bench robot`, `bench stages`).
    #[command(subcommand, after_help = bench::EXAMPLES)]
    Bench(bench::BenchCommand),
    /// Serve a simulated task over the robot protocol (`serve sim`).
    #[command(subcommand, after_help = serve::EXAMPLES)]
    Serve(serve::ServeCommand),
    /// Give a recorded episode its outcome (a labels manifest beside the episode files).
    #[command(after_help = label::EXAMPLES)]
    Label(label::LabelArgs),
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
    /// The overrides: these flags plus the process's `PACL_` variables.
    pub fn overrides(&self) -> Overrides {
        Overrides { sets: self.sets.clone(), profile: self.profile.clone(), env: Overrides::env_from_process() }
    }
}

/// How a command ended, as the process exit status.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExitStatus {
    /// 0: done.
    Success,
    /// 1: the command could not do its work (the error has been printed).
    Failure,
    /// 2: invalid input, such as a bad experiment file or override (the diagnostics have been
    /// printed).
    Invalid,
}

impl From<ExitStatus> for ExitCode {
    fn from(status: ExitStatus) -> ExitCode {
        match status {
            ExitStatus::Success => ExitCode::SUCCESS,
            ExitStatus::Failure => ExitCode::FAILURE,
            ExitStatus::Invalid => ExitCode::from(2),
        }
    }
}

/// Loads an experiment for a command, or prints its located diagnostics to stderr (`Err` is then
/// the exit status to end with).
fn load_or_report(file: &std::path::Path, args: &ConfigArgs) -> Result<config::Expanded, ExitStatus> {
    config::load(file, &args.overrides()).map_err(|invalid| {
        eprint!("{}", invalid.rendered);
        ExitStatus::Invalid
    })
}

/// Parses the process arguments, runs the command, and maps its end to an exit code: an error
/// is printed once, here, with its chain of causes; a closed stdout ends the program quietly
/// with status 0.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    logging::init(cli.verbose, cli.quiet);
    let printer = Printer::stdout();
    let result = run(cli.command, &printer).and_then(|status| {
        printer.flush()?;
        Ok(status)
    });
    match result {
        Ok(status) => status.into(),
        Err(err) if is_broken_pipe(&err) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            ExitCode::FAILURE
        }
    }
}

/// Runs one command.
pub fn run(command: Command, printer: &Printer) -> anyhow::Result<ExitStatus> {
    match command {
        Command::Check(args) => check::run(&args, printer),
        Command::Expand(args) => expand::run(&args, printer),
        Command::Schema => schema::run(printer),
        Command::Run(args) => run::run(&args, printer),
        Command::Status(args) => status::run(&args, printer),
        Command::Cancel(args) => cancel::run(&args, printer),
        Command::StageTask(args) => stage_task::run(&args, printer),
        Command::Report(args) => report::run(&args, printer),
        Command::Tasks(args) => tasks::run(&args, printer),
        Command::Demos(args) => demos::run(&args, printer),
        Command::Inspect(args) => inspect::run(&args, printer),
        Command::Replay(args) => replay::run(&args, printer),
        Command::Export(args) => export::run(&args, printer),
        Command::Bench(command) => bench::run(&command, printer),
        Command::Serve(command) => serve::run(&command, printer),
        Command::Label(args) => label::run(&args, printer),
    }
}

/// "s" for a count other than one.
fn plural(n: usize) -> &'static str {
    if n == 1 { "" } else { "s" }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    /// Every subcommand, nested ones included, with its path (`bench sim`).
    fn leaves(cmd: &clap::Command, path: String, out: &mut Vec<(String, clap::Command)>) {
        // clap's generated `help` subcommands are not ours.
        for sub in cmd.get_subcommands().filter(|sub| sub.get_name() != "help") {
            let name = format!("{path} {}", sub.get_name()).trim().to_string();
            out.push((name.clone(), sub.clone()));
            leaves(sub, name, out);
        }
    }

    #[test]
    fn every_subcommand_help_has_examples() {
        let mut cmd = Cli::command();
        cmd.build();
        let mut subs = Vec::new();
        leaves(&cmd, String::new(), &mut subs);
        assert!(subs.len() >= 12, "{:?}", subs.iter().map(|s| &s.0).collect::<Vec<_>>());
        for (name, mut sub) in subs {
            let help = sub.render_long_help().to_string();
            let examples = help.split_once("Examples:").map(|(_, rest)| rest).unwrap_or_default();
            let example_lines = examples.lines().filter(|l| l.trim_start().starts_with("pacl ")).count();
            assert!(example_lines > 0, "`pacl {name} --help` has no Examples section:\n{help}");
            let prefix = format!("pacl {name}");
            assert!(
                examples.lines().any(|l| l.trim_start().starts_with(&prefix)),
                "`pacl {name} --help`'s examples do not show `{prefix}`:\n{help}"
            );
        }
    }

    #[test]
    fn the_command_line_definition_is_consistent() {
        Cli::command().debug_assert();
    }
}
