//! The `pacl` binary: parses the command line and maps errors to exit codes.

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "pacl", version, about = "Predictive Action Chunk Learning")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        what: BenchWhat,
    },
}

#[derive(Subcommand)]
enum BenchWhat {
    /// Time the fixed Diffusion Policy benchmark network (compare with benches/dp_bench.py).
    Model(pacl::model::bench::Args),
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Bench {
            what: BenchWhat::Model(args),
        } => pacl::model::bench::run(&args),
    }
}
