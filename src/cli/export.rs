//! `pacl export`: the episode files of a directory (a `pacl demos` output, or a stage output
//! directory such as `runs/stages/deploy/<key>`) as a robomimic HDF5 file or a LeRobot v3
//! dataset (`docs/formats.md`).

use std::path::{Path, PathBuf};

use clap::{Args, ValueEnum};

use super::{ExitStatus, Printer, plural};
use crate::episode::Episode;
use crate::formats;

pub const EXAMPLES: &str = "Examples:
  pacl export demos/lift --format robomimic --out lift_pacl.hdf5
  pacl export runs/stages/deploy/0123456789abcdef --format lerobot --out lift_rollouts";

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Format {
    /// robomimic's HDF5 layout (needs a build with `--features hdf5`).
    Robomimic,
    /// A LeRobot v3 dataset directory (parquet).
    Lerobot,
}

#[derive(Debug, Args)]
pub struct ExportArgs {
    /// A directory of episode files (`*.mcap`, or a stage output with `episodes/`).
    pub dir: PathBuf,
    /// The format to write.
    #[arg(long, value_enum)]
    pub format: Format,
    /// The file (robomimic) or directory (LeRobot, must not exist) to write.
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(args: &ExportArgs, printer: &Printer) -> anyhow::Result<ExitStatus> {
    let source = formats::DatasetSource::EpisodeDir(args.dir.clone());
    let episodes = formats::read_source(&source)?;
    if episodes.is_empty() {
        anyhow::bail!("{}: no episode files", formats::episode_dir(&args.dir).display());
    }
    match args.format {
        Format::Lerobot => formats::lerobot::write(&args.out, &episodes)?,
        Format::Robomimic => write_robomimic(&args.out, &episodes)?,
    }
    let frames: usize = episodes.iter().map(Episode::len).sum();
    writeln!(
        printer,
        "wrote {} episode{} ({frames} steps) to {}",
        episodes.len(),
        plural(episodes.len()),
        args.out.display()
    )?;
    Ok(ExitStatus::Success)
}

#[cfg(feature = "hdf5")]
fn write_robomimic(out: &Path, episodes: &[Episode]) -> anyhow::Result<()> {
    let states = episodes.iter().map(simulator_states).collect::<anyhow::Result<Vec<_>>>()?;
    formats::robomimic::write(out, episodes, &states)?;
    Ok(())
}

#[cfg(not(feature = "hdf5"))]
fn write_robomimic(out: &Path, _episodes: &[Episode]) -> anyhow::Result<()> {
    Err(formats::not_built(out).into())
}

/// pacl's simulator state before each step of `episode` (`[time, qpos, qvel]`, robosuite's
/// flattened-state order), from replaying its actions from its seed. The replay must reproduce
/// the recorded observations exactly, else the states would not be the episode's.
#[cfg(feature = "hdf5")]
pub fn simulator_states(episode: &Episode) -> anyhow::Result<formats::States> {
    use crate::episode::Environment as _;
    let task: crate::sim::TaskId = episode.meta.task.parse().map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut env = crate::sim::make_env(task)?;
    let mut observation = env.reset(episode.meta.seed);
    let mut values = Vec::new();
    let mut dim = 0;
    for t in 0..episode.len() {
        for (key, &d) in &episode.obs_dims {
            let recorded = episode.obs(key, t).expect("the episode's own key");
            if observation.low_dim.get(key).map(Vec::as_slice) != Some(recorded) || recorded.len() != d {
                anyhow::bail!(
                    "episode {} ({} seed {}) does not replay in pacl's simulator: `{key}` differs at step {t}, \
                     so its simulator states are unknown",
                    episode.meta.episode_id,
                    episode.meta.task,
                    episode.meta.seed
                );
            }
        }
        let sim = env.sim();
        let before = values.len();
        values.push(sim.time());
        values.extend_from_slice(sim.qpos());
        values.extend_from_slice(sim.qvel());
        dim = values.len() - before;
        observation = env.step(episode.action(t)).observation;
    }
    Ok(formats::States { dim, values })
}
