//! `pacl check FILE...`: validates experiment files with the same layering `run` uses; the
//! located diagnostics of every invalid file go to stderr, and the exit status is 2.

use std::path::PathBuf;

use clap::Args;

use super::{ConfigArgs, ExitStatus, Printer, plural};
use crate::config;

pub const EXAMPLES: &str = "Examples:
  pacl check experiments/*.toml
  pacl check experiments/quickstart.toml --profile smoke --set critic.variant=chunk";

#[derive(Debug, Args)]
pub struct CheckArgs {
    /// Experiment files.
    #[arg(required = true, value_name = "FILE")]
    pub files: Vec<PathBuf>,
    #[command(flatten)]
    pub config: ConfigArgs,
}

pub fn run(args: &CheckArgs, printer: &Printer) -> anyhow::Result<ExitStatus> {
    let overrides = args.config.overrides();
    let mut rendered = String::new();
    let mut bad = 0;
    for file in &args.files {
        match config::load(file, &overrides) {
            Ok(expanded) => writeln!(
                printer,
                "ok: {} ({} run{})",
                file.display(),
                expanded.runs.len(),
                plural(expanded.runs.len())
            )?,
            Err(invalid) => {
                bad += 1;
                rendered.push_str(&invalid.rendered);
            }
        }
    }
    if bad == 0 {
        return Ok(ExitStatus::Success);
    }
    let n = args.files.len();
    eprint!("{rendered}");
    eprintln!("{bad} of {n} experiment file{} invalid", if n == 1 { " is" } else { "s are" });
    Ok(ExitStatus::Invalid)
}
