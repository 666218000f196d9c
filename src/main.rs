//! The `pacl` binary: parses the command line and maps errors to exit codes.

use clap::{Parser, Subcommand};
use pacl::sim::cli as sim_cli;

#[derive(Debug, Parser)]
#[command(name = "pacl", version, about = "Predictive Action Chunk Learning")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// List the simulated tasks, or show one (`tasks show TASK [--mjcf]`).
    Tasks(sim_cli::TasksArgs),
    /// Collect scripted demonstrations into MCAP episode files.
    Demos(sim_cli::DemosArgs),
    /// Summarise an episode file or a directory of them.
    Inspect(sim_cli::InspectArgs),
    /// Benchmarks.
    #[command(subcommand)]
    Bench(BenchCommand),
}

#[derive(Debug, Subcommand)]
enum BenchCommand {
    /// Simulation speed: control steps per second on one thread, beside bare MuJoCo stepping.
    Sim(sim_cli::BenchSimArgs),
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Tasks(args) => sim_cli::run_tasks(&args),
        Command::Demos(args) => sim_cli::run_demos(&args),
        Command::Inspect(args) => sim_cli::run_inspect(&args),
        Command::Bench(BenchCommand::Sim(args)) => sim_cli::run_bench_sim(&args),
    }
}
