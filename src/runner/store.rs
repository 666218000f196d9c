//! The run store on disk:
//!
//! ```text
//! <out>/stages/<stage>/<key>/          a finished stage output, shared by every run with that key
//! <out>/stages/<stage>/.tmp-<key>-<host>-<pid>-<n>/   an output being written (renamed when complete)
//! <out>/stages/<stage>/.partial-<key>/   what a failed or killed execution finished (its episodes), kept for the next
//! <out>/stages/.locks/<stage>-<key>    the stage's lock, held by whoever runs it or removes its temps
//! <out>/stages/.locks/submit           held by one Slurm submission at a time
//! <out>/stages/.submitted/<stage>-<key>.json   the Slurm job that runs it (`Submitted`)
//! <out>/<name>/<run_id>/config.toml    the run's resolved configuration
//! <out>/<name>/<run_id>/run.json       run id, sweep axis values, stage keys and output paths
//! <out>/<name>/<run_id>/timings.json   per-stage status and wall time of the last `pacl run`
//! <out>/stages/<stage>/<key>/timing.json   how long producing the output took
//! ```
//!
//! Every file is written to a temporary name and renamed, so nothing is ever half-written; a
//! stage output exists exactly when the stage finished.
//!
//! The store may be shared by several processes and hosts (a shared filesystem under a Slurm
//! cluster, concurrent `pacl run`s): a stage runs only under its lock ([`StageLock`], `flock` on
//! the lock file, which NFSv4 and Lustre mounted with `-o flock` honour across hosts), and
//! temporary directories are removed only under it, so a live writer's directory on another
//! host is never taken for a stale one. The records the runner writes and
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

    /// Takes the stage's lock, waiting while another process (on any host) holds it. Running a
    /// stage and removing its temporary directories happen only under it.
    pub fn lock_stage(&self, kind: StageKind, key: &str) -> io::Result<StageLock> {
        StageLock::acquire(&self.locks_dir()?.join(format!("{kind}-{key}")))
    }

    /// Takes the store's submission lock: one Slurm submission at a time decides what to
    /// submit and writes its [`Submitted`] markers.
    pub fn lock_submissions(&self) -> io::Result<StageLock> {
        StageLock::acquire(&self.locks_dir()?.join("submit"))
    }

    /// The lock files, apart from the outputs. They are never removed: removing a lock file
    /// while another process waits on it would let a third lock a new file beside it.
    fn locks_dir(&self) -> io::Result<PathBuf> {
        let dir = self.root.join(STAGES_DIR).join(".locks");
        std::fs::create_dir_all(&dir)?;
        Ok(dir)
    }

    /// Where the [`Submitted`] marker of a stage lives.
    pub fn submitted_path(&self, kind: StageKind, key: &str) -> PathBuf {
        self.root.join(STAGES_DIR).join(".submitted").join(format!("{kind}-{key}.json"))
    }

    /// The [`Submitted`] marker of a stage, if one was written.
    pub fn submitted(&self, kind: StageKind, key: &str) -> Option<Submitted> {
        read_json(&self.submitted_path(kind, key)).ok()
    }

    /// A fresh temporary directory for a stage output, beside its final place, after removing
    /// the stage's unfinished outputs of writers that are gone. Call it under the stage's
    /// [`StageLock`]: a writer holds the lock while its directory exists, so the directories
    /// found under it are stale, whichever host wrote them.
    pub fn temp_stage_dir(&self, _lock: &StageLock, kind: StageKind, key: &str) -> io::Result<PathBuf> {
        let parent = self.root.join(STAGES_DIR).join(kind.name());
        std::fs::create_dir_all(&parent)?;
        remove_stale_temps(&parent, key);
        let n = TMP_COUNTER.fetch_add(1, Ordering::Relaxed);
        let dir = parent.join(format!(".tmp-{key}-{}-{}-{n}", host_name(), std::process::id()));
        if dir.exists() {
            std::fs::remove_dir_all(&dir)?;
        }
        std::fs::create_dir(&dir)?;
        Ok(dir)
    }

    /// The stage's partial directory: what earlier executions of this key finished before they
    /// failed or were killed (a rollout stage's episodes, each written as it ended), so that the
    /// next execution resumes instead of starting again. Owned by the key and used only under its
    /// [`StageLock`]; unlike a temporary directory it outlives its writer, and it is removed once
    /// the output is in place ([`remove_partial_dir`](Self::remove_partial_dir)).
    pub fn partial_stage_dir(&self, _lock: &StageLock, kind: StageKind, key: &str) -> io::Result<PathBuf> {
        let dir = self.root.join(STAGES_DIR).join(kind.name()).join(format!(".partial-{key}"));
        std::fs::create_dir_all(&dir)?;
        Ok(dir)
    }

    /// Removes the stage's partial directory (its output exists: nothing there is needed).
    pub fn remove_partial_dir(&self, _lock: &StageLock, kind: StageKind, key: &str) -> io::Result<()> {
        let dir = self.root.join(STAGES_DIR).join(kind.name()).join(format!(".partial-{key}"));
        match std::fs::remove_dir_all(&dir) {
            Err(e) if e.kind() != io::ErrorKind::NotFound => Err(e),
            _ => Ok(()),
        }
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

/// An exclusive advisory lock (`flock`) on a lock file, released when dropped.
#[derive(Debug)]
pub struct StageLock {
    _file: std::fs::File,
}

impl StageLock {
    fn acquire(path: &Path) -> io::Result<StageLock> {
        let file = std::fs::OpenOptions::new().create(true).truncate(false).write(true).open(path)?;
        file.lock().map_err(|e| io::Error::new(e.kind(), format!("cannot lock {}: {e}", path.display())))?;
        Ok(StageLock { _file: file })
    }
}

/// This host's name, as temporary directories and records name it (`/proc/sys/kernel/hostname`,
/// else `$HOSTNAME`, else `localhost`).
pub fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .map(|h| h.trim().to_string())
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "localhost".to_string())
}

/// Removes temporary outputs of `key` left by writers that are gone (a killed run or job). The
/// caller holds the stage's lock, so no writer of another host is live; of this host's, only a
/// live process of this host is spared (this one, or a writer that does not lock).
fn remove_stale_temps(parent: &Path, key: &str) {
    let Ok(entries) = std::fs::read_dir(parent) else { return };
    let prefix = format!(".tmp-{key}-");
    let this_host = host_name();
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        let Some(rest) = name.strip_prefix(&prefix) else { continue };
        // `<host>-<pid>-<n>`; a host name may contain dashes, the pid and counter do not.
        let mut parts = rest.rsplitn(3, '-');
        let (_n, pid, host) = (parts.next(), parts.next(), parts.next());
        let pid = pid.and_then(|p| p.parse::<u32>().ok());
        let alive =
            host == Some(this_host.as_str()) && pid.is_some_and(|pid| pid == std::process::id() || process_alive(pid));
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
    let temp = parent.join(format!(".{file_name}.{}-{}-{n}.tmp", host_name(), std::process::id()));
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

/// `stages/.submitted/<stage>-<key>.json`: the Slurm job that was submitted to run it.
/// A later submission submits the stage again only when this job is no longer queued or
/// running and the output does not exist (it failed or was killed).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Submitted {
    /// The array task's job id, `<array job>_<index>`.
    pub job: String,
    /// The submission's directory (`<out>/<name>/slurm/<submission>`), which holds its manifest,
    /// its task logs and its task results.
    pub submission: PathBuf,
    /// The stage's position in the submission: the level (its stage) and the array index.
    pub index: usize,
    /// Seconds since the Unix epoch at submission.
    pub submitted_at: f64,
}

impl Submitted {
    pub fn write(&self, store: &Store, kind: StageKind, key: &str) -> io::Result<()> {
        write_json(&store.submitted_path(kind, key), self)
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
    fn a_stage_lock_excludes_others_and_stale_temps_of_any_host_are_removed_under_it() {
        let dir = std::env::temp_dir().join(format!("pacl-stage-lock-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let store = Store::new(&dir);
        let lock = store.lock_stage(StageKind::Demos, "k").unwrap();
        // flock conflicts between open file descriptions, in one process as across hosts.
        let other = std::fs::File::open(dir.join("stages/.locks/demos-k")).unwrap();
        assert!(matches!(other.try_lock(), Err(std::fs::TryLockError::WouldBlock)), "the lock is exclusive");

        let parent = dir.join("stages/demos");
        std::fs::create_dir_all(&parent).unwrap();
        let host = host_name();
        // Another node's writer (pid 1 is alive here, but not there), a dead writer of this
        // host, and this process's own directory.
        let other_host = parent.join(format!(".tmp-k-{host}x-1-0"));
        let dead = parent.join(format!(".tmp-k-{host}-{}-0", 4_000_000_000u32));
        let own = parent.join(format!(".tmp-k-{host}-{}-999", std::process::id()));
        let other_key = parent.join(format!(".tmp-k2-{host}x-1-0"));
        for d in [&other_host, &dead, &own, &other_key] {
            std::fs::create_dir(d).unwrap();
        }
        let fresh = store.temp_stage_dir(&lock, StageKind::Demos, "k").unwrap();
        assert!(!other_host.exists() && !dead.exists(), "stale under the lock, whichever host wrote them");
        assert!(own.exists(), "a live writer of this host is spared");
        assert!(other_key.exists(), "another stage's temporary directory is not touched");
        let name = fresh.file_name().unwrap().to_string_lossy().into_owned();
        assert!(name.starts_with(&format!(".tmp-k-{host}-{}-", std::process::id())), "{name}");

        drop(lock);
        assert!(other.try_lock().is_ok(), "released when dropped");
        std::fs::remove_dir_all(&dir).unwrap();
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
