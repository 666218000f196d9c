//! The run store on disk:
//!
//! ```text
//! <out>/stages/<stage>/<key>/          a finished stage output, shared by every run with that key
//! <out>/stages/<stage>/.tmp-<key>-<pid>-<n>/   an output being written (renamed when complete)
//! <out>/<name>/<run_id>/config.toml    the run's resolved configuration
//! <out>/<name>/<run_id>/run.json       run id, sweep axis values, stage keys and output paths
//! <out>/<name>/<run_id>/timings.json   per-stage status and wall time of the last `pacl run`
//! <out>/stages/<stage>/<key>/timing.json   how long producing the output took
//! ```
//!
//! Every file is written to a temporary name and renamed, so nothing is ever half-written; a
//! stage output exists exactly when the stage finished. The records the runner writes and
//! `pacl report` reads are declared once, here: [`RunRecord`] (`run.json`) and [`StageTiming`]
//! (`timing.json`); [`read_json`] and [`write_json`] read and write any such record, and the
//! stage outputs' own records (`pipeline::outputs`) use them too.

use std::collections::BTreeMap;
use std::io;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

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

/// A record of the store or of a stage output could not be read. The message names the file;
/// the cause is the error's source.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    #[error("cannot read {}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: io::Error,
    },
    #[error("cannot read {}", path.display())]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
}

/// Reads the JSON record at `path`.
pub fn read_json<T: DeserializeOwned>(path: &Path) -> Result<T, ReadError> {
    let text = std::fs::read_to_string(path).map_err(|source| ReadError::Io { path: path.to_path_buf(), source })?;
    serde_json::from_str(&text).map_err(|source| ReadError::Json { path: path.to_path_buf(), source })
}

/// Writes `value` to `path` as pretty JSON with a final newline, atomically.
pub fn write_json(path: &Path, value: &impl Serialize) -> io::Result<()> {
    let text = serde_json::to_string_pretty(value)? + "\n";
    write_atomic(path, text.as_bytes())
}

/// The file in a run directory that records the run.
pub const RUN_FILE: &str = "run.json";

/// `run.json`: which run a run directory holds and where its stage outputs are. `pacl run`
/// writes it before executing anything; `pacl report` finds runs by it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunRecord {
    pub run_id: String,
    /// The experiment's name.
    pub name: String,
    /// The run's sweep axis values and its `seed`.
    pub axes: BTreeMap<String, serde_json::Value>,
    /// The run's stages, in pipeline order.
    pub stages: Vec<RunStage>,
}

/// One stage of a run in `run.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunStage {
    pub stage: StageKind,
    pub key: String,
    /// The output directory, relative to the run directory.
    pub dir: PathBuf,
}

impl RunRecord {
    /// Writes `run.json` into the run directory `run_dir`.
    pub fn write(&self, run_dir: &Path) -> io::Result<()> {
        write_json(&run_dir.join(RUN_FILE), self)
    }

    /// Reads a `run.json`.
    pub fn read(path: &Path) -> Result<RunRecord, ReadError> {
        read_json(path)
    }
}

/// The file in a stage's output directory that records how long the stage took to run.
pub const TIMING_FILE: &str = "timing.json";

/// `timing.json`: the wall time it took to produce a stage output, so that a cached stage
/// reports what it cost when it ran.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StageTiming {
    pub seconds: f64,
}

impl StageTiming {
    /// Writes `timing.json` into the stage output directory `dir`.
    pub fn write(&self, dir: &Path) -> io::Result<()> {
        write_json(&dir.join(TIMING_FILE), self)
    }

    /// Reads the `timing.json` of the stage output directory `dir`.
    pub fn read(dir: &Path) -> Result<StageTiming, ReadError> {
        read_json(&dir.join(TIMING_FILE))
    }
}

/// The `run.json` files under `dir` (an output root, an experiment's directory or a run's), in
/// path order: `dir`'s own, or those up to two levels down, outside the stage cache and hidden
/// directories.
pub fn find_run_files(dir: &Path) -> Vec<PathBuf> {
    let mut files = Vec::new();
    find_run_files_in(dir, 0, &mut files);
    files.sort();
    files
}

fn find_run_files_in(dir: &Path, depth: usize, out: &mut Vec<PathBuf>) {
    let candidate = dir.join(RUN_FILE);
    if candidate.is_file() {
        out.push(candidate);
        return;
    }
    if depth >= 2 {
        return;
    }
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    for entry in entries.flatten() {
        let path = entry.path();
        let hidden = entry.file_name().to_string_lossy().starts_with('.');
        let is_cache = depth == 0 && entry.file_name() == STAGES_DIR;
        if path.is_dir() && !hidden && !is_cache {
            find_run_files_in(&path, depth + 1, out);
        }
    }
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

    #[test]
    fn run_json_round_trips_through_the_record() {
        let dir = std::env::temp_dir().join(format!("pacl-run-record-{}", std::process::id()));
        let record = RunRecord {
            run_id: "r1a2".into(),
            name: "exp".into(),
            axes: BTreeMap::from([("critic.variant".to_string(), "chunk".into()), ("seed".to_string(), 3.into())]),
            stages: vec![
                RunStage { stage: StageKind::Demos, key: "k1".into(), dir: "../../stages/demos/k1".into() },
                RunStage { stage: StageKind::Evaluate, key: "k2".into(), dir: "../../stages/evaluate/k2".into() },
            ],
        };
        record.write(&dir).unwrap();
        let text = std::fs::read_to_string(dir.join(RUN_FILE)).unwrap();
        assert!(text.contains("\"stage\": \"demos\""), "a stage is written as its name: {text}");
        assert_eq!(RunRecord::read(&dir.join(RUN_FILE)).unwrap(), record);
        // A file written before the record was shared (the same fields, by hand) still reads.
        let old = r#"{"run_id":"x","name":"e","axes":{"seed":0},"stages":[{"stage":"posttrain","key":"k","dir":"d"}]}"#;
        std::fs::write(dir.join(RUN_FILE), old).unwrap();
        assert_eq!(RunRecord::read(&dir.join(RUN_FILE)).unwrap().stages[0].stage, StageKind::Posttrain);
        // An unknown stage is an error that names the file.
        std::fs::write(dir.join(RUN_FILE), old.replace("posttrain", "polish")).unwrap();
        let err = RunRecord::read(&dir.join(RUN_FILE)).unwrap_err();
        assert!(matches!(err, ReadError::Json { .. }));
        assert!(err.to_string().contains(&dir.join(RUN_FILE).display().to_string()), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
