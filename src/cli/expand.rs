//! `pacl expand FILE`: the runs an experiment's sweep expands to, as JSON lines or a table.

use std::path::PathBuf;

use clap::{Args, ValueEnum};

use super::{ConfigArgs, ExitStatus, Printer, load_or_report, plural};
use crate::runner;

pub const HELP: &str = "Output: one JSON object per line with run_id, axes (sweep values and seed) and config \
(the fully resolved configuration); --format table prints a table instead.

Examples:
  pacl expand experiments/square_ablation.toml
  pacl expand experiments/square_ablation.toml --format table";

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

pub fn run(args: &ExpandArgs, printer: &Printer) -> anyhow::Result<ExitStatus> {
    let expanded = match load_or_report(&args.file, &args.config) {
        Ok(expanded) => expanded,
        Err(status) => return Ok(status),
    };
    match args.format {
        Format::Json => {
            for run in &expanded.runs {
                let axes = serde_json::Value::Object(run.axes.clone().into_iter().collect());
                writeln!(
                    printer,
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
                writeln!(printer, "{}: {}", expanded.file.name, description.trim())?;
            }
            writeln!(printer, "{} run{}", expanded.runs.len(), plural(expanded.runs.len()))?;
            printer.write_str(&runner::plan::table(&rows))?;
        }
    }
    Ok(ExitStatus::Success)
}
