//! `pacl inspect PATH`: an episode file or a directory of them, one line per episode and a
//! summary (or one JSON object).

use std::path::{Path, PathBuf};

use clap::Args;

use super::{ExitStatus, Printer};
use crate::episode::{Episode, Outcome};
use crate::episode_file;

pub const EXAMPLES: &str = "Examples:
  pacl inspect demos/square
  pacl inspect runs/stages/deploy/<key>/episodes --json";

#[derive(Debug, Args)]
pub struct InspectArgs {
    /// An episode file (`.mcap`) or a directory of them.
    pub path: PathBuf,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: &InspectArgs, printer: &Printer) -> anyhow::Result<ExitStatus> {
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
        writeln!(printer, "{}", serde_json::json!({ "summary": stats, "episodes": list }))?;
    } else {
        for e in &episodes {
            writeln!(
                printer,
                "{:<8} episode {:>5}  seed {:>20}  {:<7} {:<8} {:>4} steps  {:?}",
                e.meta.task,
                e.meta.episode_id,
                e.meta.seed,
                e.meta.producer,
                format!("{:?}", e.outcome).to_lowercase(),
                e.len(),
                e.obs_dims
            )?;
        }
        print_summary(printer, &episodes, &args.path)?;
    }
    Ok(ExitStatus::Success)
}

/// One line about a set of episodes: count, successes, lengths.
pub fn print_summary(printer: &Printer, episodes: &[Episode], location: &Path) -> std::io::Result<()> {
    let stats = Stats::of(episodes);
    writeln!(
        printer,
        "{} episodes in {}: {} successful ({:.1}%), length mean {:.1}, min {}, max {}",
        stats.episodes,
        location.display(),
        stats.successes,
        100.0 * stats.successes as f64 / stats.episodes.max(1) as f64,
        stats.mean_length,
        stats.min_length,
        stats.max_length
    )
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
