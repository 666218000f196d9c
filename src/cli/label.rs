//! `pacl label DIR --episode ID --outcome success|failure`: an operator's outcome for a recorded
//! episode, written to the labels manifest beside the collection's episode files
//! (`episode_file::LabelManifest`), never into them. The stages that learn from outcomes
//! (critic, label, post-train) apply it, and its digest enters their keys: the next `pacl run`
//! runs them, and what depends on them, again.

use std::path::{Path, PathBuf};

use clap::{Args, ValueEnum};

use super::{ExitStatus, Printer};
use crate::episode::{Labeller, Outcome};
use crate::episode_file::{self, EpisodeLabel, LabelManifest};

pub const EXAMPLES: &str = "Examples:
  pacl label runs/stages/deploy/<key> --episode 3 --outcome success
  pacl label recordings/pick_cup --episode 0 --outcome failure";

#[derive(Debug, Args)]
pub struct LabelArgs {
    /// A directory of episode files, or a stage output that holds them in `episodes/`.
    pub dir: PathBuf,
    /// The episode's id (`pacl inspect DIR` lists them).
    #[arg(long)]
    pub episode: u64,
    #[arg(long)]
    pub outcome: LabelOutcome,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum LabelOutcome {
    Success,
    Failure,
}

/// The directory that holds the episode files: `dir` itself or its `episodes/`.
fn episode_dir(dir: &Path) -> PathBuf {
    let inner = dir.join("episodes");
    if inner.is_dir() { inner } else { dir.to_path_buf() }
}

pub fn run(args: &LabelArgs, printer: &Printer) -> anyhow::Result<ExitStatus> {
    let dir = episode_dir(&args.dir);
    if !dir.is_dir() {
        eprintln!("error: {} is not a directory of episode files", args.dir.display());
        return Ok(ExitStatus::Invalid);
    }
    let episodes = episode_file::read_dir(&dir)?;
    let Some(episode) = episodes.iter().find(|e| e.meta.episode_id == args.episode) else {
        let ids: Vec<String> = episodes.iter().map(|e| e.meta.episode_id.to_string()).collect();
        eprintln!(
            "error: {} has no episode {} (it has: {})",
            dir.display(),
            args.episode,
            if ids.is_empty() { "none".into() } else { ids.join(", ") }
        );
        return Ok(ExitStatus::Invalid);
    };
    let mut manifest = LabelManifest::read(&dir)?.unwrap_or_default();
    let outcome = match args.outcome {
        LabelOutcome::Success => Outcome::Success,
        LabelOutcome::Failure => Outcome::Failure,
    };
    let before = manifest.labels.get(&args.episode).map_or(episode.outcome, |l| l.outcome);
    manifest
        .labels
        .insert(args.episode, EpisodeLabel { seed: episode.meta.seed, outcome, labelled_by: Labeller::Operator });
    manifest.write(&dir)?;
    writeln!(
        printer,
        "episode {} of {}: {} (was {}), in {}",
        args.episode,
        dir.display(),
        outcome.name(),
        before.name(),
        dir.join(episode_file::LABEL_MANIFEST).display()
    )?;
    Ok(ExitStatus::Success)
}
