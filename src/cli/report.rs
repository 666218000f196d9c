//! `pacl report DIR`: the stored runs' progress (`--format table`), or the evaluated runs' rows,
//! one row per configuration pooled over its seeds and the paper's layouts in markdown / CSV /
//! JSON / LaTeX, and the analysis figures.

use std::path::PathBuf;

use clap::{Args, ValueEnum};

use super::{ExitStatus, Printer};
use crate::report::{self as rep, ReportFormat};

pub const EXAMPLES: &str = "Examples:
  pacl report runs
  pacl report runs/square_ablation --format json
  pacl report runs/quickstart --format markdown --figures figures/";

#[derive(Debug, Args)]
pub struct ReportArgs {
    /// The output root, an experiment's directory, or one run's directory.
    #[arg(value_name = "DIR")]
    pub dir: PathBuf,
    /// Output format: `table` shows every run's progress; the others list the evaluated runs
    /// (task, method, critic, conditioning, N, composition, successes, rate, 95% interval, seed),
    /// then each configuration pooled over its seeds (summed successes and episodes with their
    /// interval, mean and standard deviation of the per-seed rates), and markdown / latex add the
    /// paper's layouts of the pooled rows (methods × tasks, critic variants × N).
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
    /// Two tables, the runs and the configurations, separated by an empty line.
    Csv,
    /// One object: `runs` (one row object per run) and `configurations` (one per configuration).
    Json,
    Latex,
}

pub fn run(args: &ReportArgs, printer: &Printer) -> anyhow::Result<ExitStatus> {
    let format = match args.format {
        ReportFormatArg::Table => {
            printer.write_str(&rep::progress::render(&rep::progress::collect(&args.dir)?))?;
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
        printer.write_str(&rep::table::render_report(&rows, format))?;
    }
    if !args.no_figures && !rows.is_empty() {
        let dir = args.figures.clone().unwrap_or_else(|| args.dir.join("figures"));
        match rep::write_figures(&runs, &rows, &dir) {
            Ok(files) => tracing::info!("{} figure files in {}", files.len(), dir.display()),
            Err(e) => tracing::warn!("figures not written: {e}"),
        }
    }
    Ok(ExitStatus::Success)
}
