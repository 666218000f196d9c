//! What a rollout stage keeps in its partial directory (`StageContext::partial_dir`) so that
//! nothing finished is lost: every episode as it ends (`episodes/*.mcap`, the episode files of
//! the output) and the evaluation's first candidate ranking (`decision.json`). A rerun after a
//! failure or a kill reads them back and runs only the rest; episodes depend on their seed only,
//! so the output is the uninterrupted run's.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::outputs::DecisionRecord;
use crate::episode::Episode;
use crate::episode_file::{self, EpisodeFileError};
use crate::runner::StageError;

/// The partial directory of one stage execution; does nothing when the stage has none.
#[derive(Debug, Clone, Copy)]
pub struct Kept<'a> {
    dir: Option<&'a Path>,
}

impl<'a> Kept<'a> {
    pub fn new(dir: Option<&'a Path>) -> Self {
        Kept { dir }
    }

    fn episodes_dir(&self) -> Option<PathBuf> {
        self.dir.map(|d| d.join("episodes"))
    }

    /// The kept episodes by episode id, each checked against `seed_of` (the seed the stage gives
    /// that id): a file of another seed was not written by this stage and is an error naming it.
    pub fn episodes(&self, seed_of: impl Fn(u64) -> Option<u64>) -> Result<BTreeMap<u64, Episode>, StageError> {
        let Some(dir) = self.episodes_dir().filter(|d| d.is_dir()) else { return Ok(BTreeMap::new()) };
        let mut out = BTreeMap::new();
        for episode in episode_file::read_dir(&dir)? {
            let id = episode.meta.episode_id;
            if seed_of(id) != Some(episode.meta.seed) {
                return Err(EpisodeFileError::Format {
                    path: dir.join(episode_file::episode_file_name(&episode)),
                    message: format!(
                        "kept as episode {id} with seed {}, which is not this stage's episode {id}",
                        episode.meta.seed
                    ),
                }
                .into());
            }
            out.insert(id, episode);
        }
        if !out.is_empty() {
            tracing::info!(kept = out.len(), dir = %dir.display(), "resuming: episodes finished by an earlier attempt");
        }
        Ok(out)
    }

    /// The kept episodes as `done[i]` for the `i`-th of `seeds` (see `rollout::run_remaining`).
    pub fn rollout_episodes(&self, seeds: &[u64]) -> Result<Vec<Option<Episode>>, StageError> {
        let mut kept = self.episodes(|id| seeds.get(id as usize).copied())?;
        Ok((0..seeds.len() as u64).map(|i| kept.remove(&i)).collect())
    }

    /// Keeps `episode` (atomically: a kill leaves the file whole or absent).
    pub fn keep(&self, episode: &Episode) -> Result<(), EpisodeFileError> {
        let Some(dir) = self.episodes_dir() else { return Ok(()) };
        std::fs::create_dir_all(&dir).map_err(|source| EpisodeFileError::Io { path: dir.clone(), source })?;
        episode_file::write_episode(&dir.join(episode_file::episode_file_name(episode)), episode)
    }

    pub fn keep_decision(&self, record: &DecisionRecord) -> std::io::Result<()> {
        match self.dir {
            Some(dir) => record.write(dir),
            None => Ok(()),
        }
    }

    /// The kept first candidate ranking, if one was kept.
    pub fn decision(&self) -> Result<Option<DecisionRecord>, StageError> {
        match self.dir {
            Some(dir) if dir.join(super::outputs::DECISION_FILE).is_file() => Ok(Some(DecisionRecord::read(dir)?)),
            _ => Ok(None),
        }
    }
}
