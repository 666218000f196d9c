//! `pacl demos`: scripted demonstrations of a task, collected in parallel into MCAP episode
//! files, with a progress bar on stderr.

use std::path::PathBuf;
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use anyhow::Context as _;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use super::tasks::parse_task;
use super::{ExitStatus, Printer, inspect};
use crate::episode::{Episode, Outcome};
use crate::episode_file;
use crate::sim::{self, Profile, TaskId};

pub const EXAMPLES: &str = "Examples:
  pacl demos --task square --episodes 20 --seed 1 --out demos/square
  pacl demos --task lift --episodes 50 --profile worse --out demos/lift-worse";

#[derive(Debug, Args)]
pub struct DemosArgs {
    /// Task name.
    #[arg(long, value_parser = parse_task)]
    pub task: TaskId,
    /// Number of episodes.
    #[arg(long)]
    pub episodes: usize,
    /// Seed of the collection (episode i uses a seed derived from it and i).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output directory (created if needed).
    #[arg(long)]
    pub out: PathBuf,
    /// Operator skill: better, okay, worse.
    #[arg(long, default_value = "okay", value_parser = parse_profile)]
    pub profile: Profile,
    /// Worker threads (0: all cores).
    #[arg(long, default_value_t = 0)]
    pub jobs: usize,
    /// Cameras to record, comma-separated (`agentview,robot0_eye_in_hand`); needs a build with
    /// `--features render`.
    #[arg(long, value_delimiter = ',')]
    pub cameras: Vec<String>,
    /// Square image size in pixels for `--cameras`.
    #[arg(long, default_value_t = 84)]
    pub image_size: u32,
}

fn parse_profile(s: &str) -> Result<Profile, String> {
    s.parse::<Profile>().map_err(|e| e.to_string())
}

pub fn run(args: &DemosArgs, printer: &Printer) -> anyhow::Result<ExitStatus> {
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let bar = ProgressBar::new(args.episodes as u64);
    bar.set_style(
        ProgressStyle::with_template("{spinner} {prefix} [{bar:30}] {pos}/{len} episodes, {per_sec}, eta {eta} {msg}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar.set_prefix(format!("{} ({})", args.task, args.profile));
    let write_error = Mutex::new(None);
    let successes = AtomicUsize::new(0);
    let on_done = |episode: &Episode| {
        if episode.outcome == Outcome::Success {
            successes.fetch_add(1, Ordering::Relaxed);
        }
        let path = args.out.join(episode_file::episode_file_name(episode));
        if let Err(e) = episode_file::write_episode(&path, episode) {
            write_error.lock().expect("lock").get_or_insert(e);
        }
        bar.set_message(format!("{} successful", successes.load(Ordering::Relaxed)));
        bar.inc(1);
    };
    let cameras = sim::Cameras::square(&args.cameras, args.image_size);
    let episodes =
        sim::collect_demos_with(args.task, args.episodes, args.seed, args.profile, args.jobs, &cameras, &on_done)?;
    bar.finish();
    if let Some(e) = write_error.into_inner().expect("lock") {
        return Err(e.into());
    }
    inspect::print_summary(printer, &episodes, &args.out)?;
    Ok(ExitStatus::Success)
}
