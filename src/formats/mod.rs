//! Datasets in other projects' formats, in and out: robomimic's HDF5 files ([`robomimic`], the only
//! module that touches the HDF5 crate, built with the cargo feature `hdf5`) and LeRobot v3
//! dataset directories ([`lerobot`], the only module that touches arrow / parquet). Both convert
//! to and from the project's own [`Episode`]; this module parses what `data.source` names
//! ([`DatasetSource`]), reads any of them ([`read_source`]), summarises one for `pacl check`
//! ([`inspect`]) and digests its contents for the demos stage's key ([`source_digest`]).
//!
//! Layouts and the mapping of every field: `docs/formats.md`.

pub mod lerobot;
#[cfg(feature = "hdf5")]
pub mod robomimic;

use std::collections::BTreeMap;
use std::fs;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

use sha2::{Digest, Sha256};

use crate::config::Task;
use crate::episode::Episode;
use crate::episode_file::{self, EpisodeFileError};

/// Errors reading or writing a dataset; each names the file and the part of it.
#[derive(Debug, thiserror::Error)]
pub enum FormatError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    /// A file that is not what its format says (truncated, a part missing, lengths that do not
    /// agree), with the part (`data/demo_3/actions`, a column) that is wrong.
    #[error("{path}: {part}: {message}")]
    Bad { path: PathBuf, part: String, message: String },
    #[error(transparent)]
    Episodes(#[from] EpisodeFileError),
    /// What this build cannot do (robomimic files without the `hdf5` feature).
    #[error("{path}: {message}")]
    NotBuilt { path: PathBuf, message: String },
}

pub(crate) fn bad(path: &Path, part: impl Into<String>, message: impl Into<String>) -> FormatError {
    FormatError::Bad { path: path.to_path_buf(), part: part.into(), message: message.into() }
}

pub(crate) fn io_err(path: &Path) -> impl Fn(std::io::Error) -> FormatError + '_ {
    move |source| FormatError::Io { path: path.to_path_buf(), source }
}

/// The cargo feature that builds [`robomimic`].
pub const HDF5_FEATURE: &str = "hdf5";

/// Whether this build reads and writes robomimic HDF5 files.
pub const HDF5_BUILT: bool = cfg!(feature = "hdf5");

/// What `data.source` names, told apart by its form.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DatasetSource {
    /// A directory of pacl episode files (`*.mcap`, or a stage output with `episodes/`).
    EpisodeDir(PathBuf),
    /// A robomimic HDF5 file (`.hdf5` / `.h5`), optionally `#filter`: only the demos that its
    /// `mask/<filter>` lists.
    Robomimic { file: PathBuf, filter: Option<String> },
    /// A LeRobot v3 dataset directory (one with `meta/info.json`).
    LeRobot(PathBuf),
}

impl DatasetSource {
    pub fn parse(source: &str) -> Self {
        let (file, filter) = match source.rsplit_once('#') {
            Some((file, filter)) if is_hdf5(file) => (file, Some(filter.to_string())),
            _ => (source, None),
        };
        if is_hdf5(file) {
            return DatasetSource::Robomimic { file: PathBuf::from(file), filter };
        }
        let path = PathBuf::from(source);
        if path.join("meta").join("info.json").is_file() {
            DatasetSource::LeRobot(path)
        } else {
            DatasetSource::EpisodeDir(path)
        }
    }

    /// The file or directory whose contents it reads.
    pub fn path(&self) -> &Path {
        match self {
            DatasetSource::EpisodeDir(p) | DatasetSource::LeRobot(p) => p,
            DatasetSource::Robomimic { file, .. } => file,
        }
    }
}

fn is_hdf5(path: &str) -> bool {
    let lower = path.to_ascii_lowercase();
    lower.ends_with(".hdf5") || lower.ends_with(".h5")
}

/// The episode files of a directory: its own `*.mcap`, or those of its `episodes/` (a stage
/// output directory).
pub fn episode_dir(dir: &Path) -> PathBuf {
    let nested = dir.join("episodes");
    if nested.is_dir() { nested } else { dir.to_path_buf() }
}

/// Reads every episode `source` holds, in its own order.
pub fn read_source(source: &DatasetSource) -> Result<Vec<Episode>, FormatError> {
    match source {
        DatasetSource::EpisodeDir(dir) => {
            // With the recording's labels manifest, if it has one (`pacl label`).
            let mut episodes = episode_file::read_dir_labelled(&episode_dir(dir))?;
            episodes.sort_by_key(|e| e.meta.episode_id);
            Ok(episodes)
        }
        DatasetSource::LeRobot(dir) => lerobot::read(dir),
        DatasetSource::Robomimic { file, filter } => read_robomimic(file, filter.as_deref()),
    }
}

#[cfg(feature = "hdf5")]
fn read_robomimic(file: &Path, filter: Option<&str>) -> Result<Vec<Episode>, FormatError> {
    robomimic::read(file, filter)
}

#[cfg(not(feature = "hdf5"))]
fn read_robomimic(file: &Path, _filter: Option<&str>) -> Result<Vec<Episode>, FormatError> {
    Err(not_built(file))
}

#[cfg(not(feature = "hdf5"))]
pub(crate) fn not_built(file: &Path) -> FormatError {
    FormatError::NotBuilt {
        path: file.to_path_buf(),
        message: format!(
            "robomimic HDF5 files need the cargo feature `{HDF5_FEATURE}`, which this build lacks \
             (cargo build --features {HDF5_FEATURE}; it builds HDF5 with cmake)"
        ),
    }
}

/// Simulator states of one episode, `[T, dim]` row-major: what robomimic's `states` holds.
#[derive(Debug, Clone, PartialEq)]
pub struct States {
    pub dim: usize,
    pub values: Vec<f64>,
}

/// What `pacl check` needs to know of a dataset without reading all of it.
#[derive(Debug, Clone, PartialEq)]
pub struct Summary {
    /// The task the dataset says it records (robomimic's `env_args.env_name`, LeRobot's task),
    /// when it says one that pacl knows.
    pub task: Option<Task>,
    /// What it says, as written (`PickPlaceCan`, `lift`), when it says anything.
    pub task_name: Option<String>,
    /// The low-dim observation keys of its episodes.
    pub obs_keys: Vec<String>,
    /// How many episodes it selects (after a robomimic filter).
    pub episodes: usize,
}

/// Reads `source`'s metadata: its task, observation keys and episode count. `None` for a
/// directory of pacl episode files, which carries no dataset-wide metadata.
pub fn inspect(source: &DatasetSource) -> Result<Option<Summary>, FormatError> {
    match source {
        DatasetSource::EpisodeDir(_) => Ok(None),
        DatasetSource::LeRobot(dir) => lerobot::inspect(dir).map(Some),
        DatasetSource::Robomimic { file, filter } => inspect_robomimic(file, filter.as_deref()).map(Some),
    }
}

#[cfg(feature = "hdf5")]
fn inspect_robomimic(file: &Path, filter: Option<&str>) -> Result<Summary, FormatError> {
    robomimic::inspect(file, filter)
}

#[cfg(not(feature = "hdf5"))]
fn inspect_robomimic(file: &Path, _filter: Option<&str>) -> Result<Summary, FormatError> {
    Err(not_built(file))
}

/// The recorded initial states of the demos `source` selects, in order (`eval.starts =
/// "dataset"`): robomimic files only, the others record no simulator state.
pub fn recorded_starts(source: &DatasetSource) -> Result<Vec<crate::episode::RecordedStart>, FormatError> {
    match source {
        DatasetSource::Robomimic { file, filter } => recorded_starts_robomimic(file, filter.as_deref()),
        DatasetSource::EpisodeDir(path) | DatasetSource::LeRobot(path) => Err(FormatError::NotBuilt {
            path: path.clone(),
            message: "records no simulator states to start from (robomimic HDF5 files do)".into(),
        }),
    }
}

#[cfg(feature = "hdf5")]
fn recorded_starts_robomimic(
    file: &Path,
    filter: Option<&str>,
) -> Result<Vec<crate::episode::RecordedStart>, FormatError> {
    robomimic::recorded_starts(file, filter)
}

#[cfg(not(feature = "hdf5"))]
fn recorded_starts_robomimic(
    file: &Path,
    _filter: Option<&str>,
) -> Result<Vec<crate::episode::RecordedStart>, FormatError> {
    Err(not_built(file))
}

/// robosuite's environment name of a task (robomimic's `env_args.env_name`).
pub fn robosuite_env(task: &Task) -> Option<&'static str> {
    match task {
        Task::Lift => Some("Lift"),
        Task::Can => Some("PickPlaceCan"),
        Task::Square => Some("NutAssemblySquare"),
        Task::Transport => Some("TwoArmTransport"),
        Task::ToolHang => Some("ToolHang"),
        Task::Robot(_) => None,
    }
}

/// The task of a robosuite environment name, or of a pacl task name (a robot's own task
/// included: `pick_cup`).
pub fn task_of(name: &str) -> Option<Task> {
    Task::ROBOMIMIC.into_iter().find(|task| robosuite_env(task) == Some(name)).or_else(|| name.parse().ok())
}

/// A digest (SHA-256, hex) of the contents `data.source` names: a file's bytes, or every file
/// under a directory (relative path and bytes, in path order). `"missing"` when nothing is
/// there (`pacl check` refuses such a source). Within one process a path is read again only
/// when a file's size or modification time changed (a sweep computes the keys of many runs).
pub fn source_digest(source: &str) -> String {
    type Memo = BTreeMap<PathBuf, (Vec<(PathBuf, u64, Option<std::time::SystemTime>)>, String)>;
    static DONE: OnceLock<Mutex<Memo>> = OnceLock::new();
    let path = DatasetSource::parse(source).path().to_path_buf();
    let Ok(stamp) = fingerprint(&path) else { return "missing".to_string() };
    let done = DONE.get_or_init(Default::default);
    if let Some((seen, digest)) = done.lock().expect("digest memo").get(&path)
        && *seen == stamp
    {
        return digest.clone();
    }
    let digest = digest_path(&path).unwrap_or_else(|_| "missing".to_string());
    done.lock().expect("digest memo").insert(path, (stamp, digest.clone()));
    digest
}

/// Every file's relative path, size and modification time.
fn fingerprint(path: &Path) -> std::io::Result<Vec<(PathBuf, u64, Option<std::time::SystemTime>)>> {
    let mut files = Vec::new();
    if path.is_dir() {
        collect_files(path, path, &mut files)?;
        files.sort();
    } else {
        files.push(PathBuf::new());
    }
    files
        .into_iter()
        .map(|rel| {
            let meta = fs::metadata(under(path, &rel))?;
            Ok((rel, meta.len(), meta.modified().ok()))
        })
        .collect()
}

fn digest_path(path: &Path) -> std::io::Result<String> {
    let mut hasher = Sha256::new();
    let mut files = Vec::new();
    if path.is_dir() {
        collect_files(path, path, &mut files)?;
        files.sort();
    } else {
        fs::metadata(path)?;
        files.push(PathBuf::new());
    }
    let mut buf = vec![0u8; 1 << 20];
    for rel in files {
        let full = under(path, &rel);
        let name = rel.to_string_lossy();
        hasher.update((name.len() as u64).to_le_bytes());
        hasher.update(name.as_bytes());
        let mut file = fs::File::open(&full)?;
        let len = file.metadata()?.len();
        hasher.update(len.to_le_bytes());
        loop {
            let n = file.read(&mut buf)?;
            if n == 0 {
                break;
            }
            hasher.update(&buf[..n]);
        }
    }
    Ok(hasher.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

/// `rel` under `root`; the empty path is `root` itself (a source that is one file).
fn under(root: &Path, rel: &Path) -> PathBuf {
    if rel.as_os_str().is_empty() { root.to_path_buf() } else { root.join(rel) }
}

fn collect_files(root: &Path, dir: &Path, out: &mut Vec<PathBuf>) -> std::io::Result<()> {
    for entry in fs::read_dir(dir)? {
        let path = entry?.path();
        if path.is_dir() {
            collect_files(root, &path, out)?;
        } else {
            out.push(path.strip_prefix(root).expect("under its root").to_path_buf());
        }
    }
    Ok(())
}

/// A temporary path beside `target` for an atomic write (then renamed onto `target`).
pub(crate) fn temp_beside(target: &Path) -> PathBuf {
    let name = target.file_name().and_then(|n| n.to_str()).unwrap_or("export");
    target.with_file_name(format!(".{name}.tmp-{}", std::process::id()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sources_are_told_apart_by_form() {
        assert_eq!(
            DatasetSource::parse("data/lift_ph.hdf5#better"),
            DatasetSource::Robomimic { file: "data/lift_ph.hdf5".into(), filter: Some("better".into()) }
        );
        assert_eq!(
            DatasetSource::parse("x/low_dim.h5"),
            DatasetSource::Robomimic { file: "x/low_dim.h5".into(), filter: None }
        );
        assert_eq!(DatasetSource::parse("demos/lift"), DatasetSource::EpisodeDir("demos/lift".into()));
    }

    #[test]
    fn robosuite_names_map_both_ways() {
        for task in Task::ROBOMIMIC {
            assert_eq!(task_of(robosuite_env(&task).unwrap()), Some(task));
        }
        assert_eq!(task_of("can"), Some(Task::Can));
        assert_eq!(task_of("tool_hang"), Some(Task::ToolHang));
        assert_eq!(task_of("pick_cup"), Some(Task::Robot("pick_cup".into())));
        assert_eq!(robosuite_env(&Task::Robot("pick_cup".into())), None);
        assert_eq!(task_of("Stack"), None);
    }

    #[test]
    fn a_digest_changes_with_any_byte_and_file_name() {
        let dir = std::env::temp_dir().join(format!("pacl-digest-{}", std::process::id()));
        fs::create_dir_all(dir.join("sub")).unwrap();
        fs::write(dir.join("sub/a.bin"), b"abc").unwrap();
        let first = digest_path(&dir).unwrap();
        assert_eq!(digest_path(&dir).unwrap(), first, "stable");
        fs::write(dir.join("sub/a.bin"), b"abd").unwrap();
        let edited = digest_path(&dir).unwrap();
        assert_ne!(edited, first);
        fs::rename(dir.join("sub/a.bin"), dir.join("sub/b.bin")).unwrap();
        assert_ne!(digest_path(&dir).unwrap(), edited);
        assert_ne!(digest_path(&dir.join("sub/b.bin")).unwrap(), edited);
        assert!(digest_path(&dir.join("none")).is_err());
        fs::remove_dir_all(&dir).unwrap();
    }
}

/// Episodes and fixtures shared by the format modules' tests.
#[cfg(test)]
pub(crate) mod test_support {
    use std::path::{Path, PathBuf};

    use crate::episode::{EPISODE_SCHEMA_VERSION, Episode, EpisodeMeta, Observation, Outcome, Source};

    /// A fresh empty directory under the target directory.
    pub fn scratch(name: &str) -> PathBuf {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("target/test-scratch/formats").join(name);
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    /// A file or directory of `tests/fixtures/formats/` (written by tools/formats/make_fixtures.py).
    pub fn fixture(name: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/formats").join(name)
    }

    /// make_fixtures.py's `value(demo, t, slot, j)`.
    pub fn fixture_value(demo: usize, t: usize, slot: usize, j: usize) -> f32 {
        ((demo * 131 + t * 17 + slot * 7 + j * 3) % 64) as f32 / 32.0 - 1.0
    }

    /// Three Lift episodes of different lengths, sources, outcomes and seeds (one past
    /// `i64::MAX`), with values that are not round in any base.
    pub fn synthetic_episodes() -> Vec<Episode> {
        let mut out = Vec::new();
        for (i, (len, source, outcome, seed)) in [
            (4usize, Source::Human, Outcome::Success, 3u64),
            (6, Source::Rollout, Outcome::Failure, u64::MAX - 5),
            (1, Source::Rollout, Outcome::Success, 1 << 40),
        ]
        .into_iter()
        .enumerate()
        {
            let meta = EpisodeMeta {
                task: "lift".into(),
                source,
                seed,
                episode_id: 10 + i as u64,
                control_hz: 20.0,
                schema_version: EPISODE_SCHEMA_VERSION,
                producer: if source == Source::Human { "better".into() } else { format!("policy-{i}") },
            };
            let obs = |t: usize| {
                let mut o = Observation::default();
                let x = (i * 100 + t) as f32;
                o.low_dim.insert("robot0_eef_pos".into(), vec![x.sin(), x.cos() * 1e-7, 1.0 / (x + 3.0)]);
                o.low_dim.insert("object".into(), vec![std::f32::consts::PI * x, -x / 7.0]);
                o
            };
            let mut episode = Episode::new(meta, 7, &obs(0));
            for t in 0..len {
                let action: Vec<f32> = (0..7).map(|j| ((t * 7 + j) as f32 * 0.37).sin()).collect();
                episode.push(&obs(t), &action);
            }
            episode.outcome = outcome;
            out.push(episode);
        }
        out
    }
}
