//! The run store on disk:
//!
//! ```text
//! <out>/stages/<stage>/<key>/          a finished stage output, shared by every run with that key
//! <out>/stages/<stage>/.tmp-<key>-<pid>-<n>/   an output being written (renamed when complete)
//! <out>/<name>/<run_id>/config.toml    the run's resolved configuration
//! <out>/<name>/<run_id>/run.json       run id, sweep axis values, stage keys and output paths
//! <out>/<name>/<run_id>/timings.json   per-stage status and wall time of the last `pacl run`
//! ```
//!
//! Every file is written to a temporary name and renamed, so nothing is ever half-written; a
//! stage output exists exactly when the stage finished.

use std::io;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use super::stages::StageKind;

/// Directory of the stage cache under the output root (an experiment may not use this name).
pub const STAGES_DIR: &str = "stages";

/// The layout of one output root (`--out`, default `runs`).
#[derive(Debug, Clone)]
pub struct Store {
    pub root: PathBuf,
}

static TMP_COUNTER: AtomicU64 = AtomicU64::new(0);

impl Store {
    pub fn new(root: impl Into<PathBuf>) -> Store {
        Store { root: root.into() }
    }

    /// Where a finished stage output lives.
    pub fn stage_dir(&self, kind: StageKind, key: &str) -> PathBuf {
        self.root.join(STAGES_DIR).join(kind.name()).join(key)
    }

    /// Whether a stage has finished (its output directory exists).
    pub fn is_done(&self, kind: StageKind, key: &str) -> bool {
        self.stage_dir(kind, key).is_dir()
    }

    /// A fresh temporary directory for a stage output, beside its final place.
    pub fn temp_stage_dir(&self, kind: StageKind, key: &str) -> io::Result<PathBuf> {
        let parent = self.root.join(STAGES_DIR).join(kind.name());
        std::fs::create_dir_all(&parent)?;
        remove_stale_temps(&parent, key);
        let n = TMP_COUNTER.fetch_add(1, Ordering::Relaxed);
        let dir = parent.join(format!(".tmp-{key}-{}-{n}", std::process::id()));
        if dir.exists() {
            std::fs::remove_dir_all(&dir)?;
        }
        std::fs::create_dir(&dir)?;
        Ok(dir)
    }

    /// Moves a completed temporary output into place. If another process finished the same stage
    /// first, its output is kept and ours is discarded (they are equal by construction).
    pub fn commit_stage_dir(&self, temp: &Path, kind: StageKind, key: &str) -> io::Result<()> {
        let target = self.stage_dir(kind, key);
        match std::fs::rename(temp, &target) {
            Ok(()) => Ok(()),
            Err(_) if target.is_dir() => std::fs::remove_dir_all(temp),
            Err(err) => Err(err),
        }
    }

    /// The directory of one run.
    pub fn run_dir(&self, name: &str, run_id: &str) -> PathBuf {
        self.root.join(name).join(run_id)
    }
}

/// Removes temporary outputs of `key` left by processes that no longer exist (a killed run).
fn remove_stale_temps(parent: &Path, key: &str) {
    let Ok(entries) = std::fs::read_dir(parent) else { return };
    let prefix = format!(".tmp-{key}-");
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        let Some(rest) = name.strip_prefix(&prefix) else { continue };
        let pid = rest.split('-').next().and_then(|p| p.parse::<u32>().ok());
        let alive = pid.is_some_and(|pid| pid == std::process::id() || process_alive(pid));
        if !alive {
            tracing::debug!("removing the unfinished output {}", entry.path().display());
            let _ = std::fs::remove_dir_all(entry.path());
        }
    }
}

fn process_alive(pid: u32) -> bool {
    if cfg!(target_os = "linux") {
        Path::new("/proc").join(pid.to_string()).exists()
    } else {
        // Without a portable check, assume alive: a stale directory costs disk, not correctness.
        true
    }
}

/// Writes `bytes` to `path` through a temporary file in the same directory and a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> io::Result<()> {
    let parent = path.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent)?;
    let n = TMP_COUNTER.fetch_add(1, Ordering::Relaxed);
    let file_name = path.file_name().map(|f| f.to_string_lossy().into_owned()).unwrap_or_default();
    let temp = parent.join(format!(".{file_name}.{}-{n}.tmp", std::process::id()));
    std::fs::write(&temp, bytes)?;
    std::fs::rename(&temp, path)
}

/// The path from directory `from` to `to`, both under the same root (for links in run.json).
pub fn relative(from: &Path, to: &Path) -> PathBuf {
    let from: Vec<_> = from.components().collect();
    let to: Vec<_> = to.components().collect();
    let common = from.iter().zip(&to).take_while(|(a, b)| a == b).count();
    let mut out = PathBuf::new();
    for _ in common..from.len() {
        out.push("..");
    }
    for c in &to[common..] {
        out.push(c);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn relative_paths_climb_to_the_common_root() {
        let rel = relative(Path::new("runs/exp/abc"), Path::new("runs/stages/demos/k"));
        assert_eq!(rel, PathBuf::from("../../stages/demos/k"));
    }
}
