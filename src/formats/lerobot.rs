//! LeRobot v3 dataset directories, in and out, for low-dim episodes; the only module that
//! touches arrow / parquet.
//!
//! The layout (LeRobot's `CODEBASE_VERSION = "v3.0"`): `meta/info.json` (fps, the features with
//! dtype / shape / names, path templates, counts), `meta/stats.json` (per feature min, max, mean,
//! std, count), `meta/tasks.parquet` (`task_index` and the `task` string, pandas' index),
//! `meta/episodes/chunk-NNN/file-NNN.parquet` (one row per episode: `episode_index`, `tasks`,
//! `length`, where its rows are: `data/chunk_index`, `data/file_index`, `dataset_from_index`,
//! `dataset_to_index`) and `data/chunk-NNN/file-NNN.parquet` (one row per frame).
//!
//! pacl's mapping (docs/formats.md): each low-dim key is a feature `observation.<key>`, and
//! `observation.state` is their concatenation in key order; the action is `action`; rewards and
//! ends are `next.reward`, `next.done`, `next.success`; the task string is pacl's task name. The
//! episode metadata LeRobot has no field for is kept in `pacl/*` columns of the episodes table.
//! Reading a dataset without per-key features imports `observation.state` as the key `state`.
//! Image and video features are refused by name: not read or written yet.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::{
    Array, ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, Float64Array, Int32Array, Int64Array,
    LargeStringArray, ListArray, RecordBatch, StringArray, UInt64Array,
};
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde::{Deserialize, Serialize};
use serde_json::json;

use super::{FormatError, Summary, bad, io_err, task_of, temp_beside};
use crate::episode::{EPISODE_SCHEMA_VERSION, Episode, EpisodeMeta, Outcome, Source};

const CODEBASE_VERSION: &str = "v3.0";
const DATA_FILE: &str = "data/chunk-000/file-000.parquet";
const EPISODES_FILE: &str = "meta/episodes/chunk-000/file-000.parquet";
const TASKS_FILE: &str = "meta/tasks.parquet";

/// One entry of `info.json`'s `features`.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct Feature {
    dtype: String,
    shape: Vec<usize>,
    #[serde(default)]
    names: Option<serde_json::Value>,
}

/// The part of `meta/info.json` pacl reads.
#[derive(Debug, Deserialize)]
struct Info {
    codebase_version: String,
    fps: f64,
    features: BTreeMap<String, Feature>,
    #[serde(default)]
    total_episodes: Option<usize>,
}

fn read_info(dir: &Path) -> Result<Info, FormatError> {
    let path = dir.join("meta/info.json");
    let text = fs::read_to_string(&path).map_err(io_err(&path))?;
    let info: Info = serde_json::from_str(&text).map_err(|e| bad(&path, "info", e.to_string()))?;
    if !info.codebase_version.starts_with("v3") {
        return Err(bad(&path, "codebase_version", format!("`{}`; pacl reads v3 datasets", info.codebase_version)));
    }
    Ok(info)
}

/// How the features of a dataset map to pacl's episode.
struct Mapping {
    action_dim: usize,
    /// Low-dim key → (its feature, its dimension).
    keys: BTreeMap<String, (String, usize)>,
}

fn mapping(dir: &Path, info: &Info) -> Result<Mapping, FormatError> {
    let path = dir.join("meta/info.json");
    let mut keys = BTreeMap::new();
    let mut action_dim = None;
    for (name, feature) in &info.features {
        let part = format!("features/{name}");
        let low_dim = matches!(feature.dtype.as_str(), "float32" | "float64");
        if matches!(feature.dtype.as_str(), "image" | "video") {
            return Err(bad(
                &path,
                part,
                format!("dtype `{}`: pacl reads LeRobot's low-dim features only", feature.dtype),
            ));
        }
        let dim = feature.shape.iter().product::<usize>();
        if name == "action" {
            if !low_dim {
                return Err(bad(&path, part, format!("dtype `{}`, expected float32", feature.dtype)));
            }
            action_dim = Some(dim);
        } else if let Some(key) = name.strip_prefix("observation.") {
            if !low_dim || feature.shape.len() != 1 {
                return Err(bad(
                    &path,
                    part,
                    format!("dtype `{}` shape {:?} is not a low-dim observation", feature.dtype, feature.shape),
                ));
            }
            keys.insert(key.to_string(), (name.clone(), dim));
        }
    }
    // `observation.state` is the concatenation of the per-key features where those exist.
    if keys.len() > 1 {
        keys.remove("state");
    }
    let action_dim = action_dim.ok_or_else(|| bad(&path, "features/action", "missing"))?;
    Ok(Mapping { action_dim, keys })
}

fn parquet_files(dir: &Path, under: &str) -> Result<Vec<PathBuf>, FormatError> {
    let root = dir.join(under);
    let mut files = Vec::new();
    let chunks = fs::read_dir(&root).map_err(io_err(&root))?;
    for chunk in chunks {
        let chunk = chunk.map_err(io_err(&root))?.path();
        if !chunk.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("chunk-")) {
            continue;
        }
        for file in fs::read_dir(&chunk).map_err(io_err(&chunk))? {
            let file = file.map_err(io_err(&chunk))?.path();
            if file.extension().is_some_and(|x| x == "parquet") {
                files.push(file);
            }
        }
    }
    files.sort();
    if files.is_empty() {
        return Err(bad(&root, "files", "no chunk-*/file-*.parquet"));
    }
    Ok(files)
}

fn read_batches(path: &Path) -> Result<Vec<RecordBatch>, FormatError> {
    let file = fs::File::open(path).map_err(io_err(path))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .and_then(|b| b.build())
        .map_err(|e| bad(path, "file", format!("not a readable parquet file (truncated?): {e}")))?;
    reader.collect::<Result<Vec<_>, _>>().map_err(|e| bad(path, "file", e.to_string()))
}

fn column<'a>(path: &Path, batch: &'a RecordBatch, name: &str) -> Result<&'a ArrayRef, FormatError> {
    batch.column_by_name(name).ok_or_else(|| bad(path, format!("column `{name}`"), "missing"))
}

/// An integer column as `i64`s.
fn ints(path: &Path, batch: &RecordBatch, name: &str) -> Result<Vec<i64>, FormatError> {
    let col = column(path, batch, name)?;
    let any = col.as_any();
    if let Some(a) = any.downcast_ref::<Int64Array>() {
        Ok(a.values().to_vec())
    } else if let Some(a) = any.downcast_ref::<Int32Array>() {
        Ok(a.values().iter().map(|&v| v as i64).collect())
    } else {
        Err(bad(path, format!("column `{name}`"), format!("type {}, expected int64", col.data_type())))
    }
}

fn floats_of(path: &Path, name: &str, values: &ArrayRef) -> Result<Vec<f32>, FormatError> {
    let any = values.as_any();
    if let Some(a) = any.downcast_ref::<Float32Array>() {
        Ok(a.values().to_vec())
    } else if let Some(a) = any.downcast_ref::<Float64Array>() {
        Ok(a.values().iter().map(|&v| v as f32).collect())
    } else {
        Err(bad(path, format!("column `{name}`"), format!("values of type {}, expected float", values.data_type())))
    }
}

/// A column of `dim`-vectors per row (fixed-size or variable lists) as `[rows, dim]` floats.
fn vectors(path: &Path, batch: &RecordBatch, name: &str, dim: usize) -> Result<Vec<f32>, FormatError> {
    let col = column(path, batch, name)?;
    let any = col.as_any();
    let (values, offsets): (Vec<f32>, Option<Vec<usize>>) = if let Some(a) = any.downcast_ref::<FixedSizeListArray>() {
        // A sliced array's values are sliced with it: they start at its first row.
        let values = a.values().slice(0, a.len() * a.value_length() as usize);
        if a.value_length() as usize != dim {
            return Err(bad(
                path,
                format!("column `{name}`"),
                format!("rows of {} values, info.json says {dim}", a.value_length()),
            ));
        }
        (floats_of(path, name, &values)?, None)
    } else if let Some(a) = any.downcast_ref::<ListArray>() {
        let offsets = a.value_offsets().iter().map(|&o| o as usize).collect();
        (floats_of(path, name, a.values())?, Some(offsets))
    } else if dim == 1 {
        (floats_of(path, name, col)?, None)
    } else {
        return Err(bad(
            path,
            format!("column `{name}`"),
            format!("type {}, expected a list of floats", col.data_type()),
        ));
    };
    match offsets {
        None => Ok(values),
        Some(offsets) => {
            let mut out = Vec::with_capacity(batch.num_rows() * dim);
            for w in offsets.windows(2) {
                if w[1] - w[0] != dim {
                    return Err(bad(
                        path,
                        format!("column `{name}`"),
                        format!("a row of {} values, info.json says {dim}", w[1] - w[0]),
                    ));
                }
                out.extend_from_slice(&values[w[0]..w[1]]);
            }
            Ok(out)
        }
    }
}

fn strings(path: &Path, batch: &RecordBatch, name: &str) -> Result<Vec<String>, FormatError> {
    let col = column(path, batch, name)?;
    let any = col.as_any();
    if let Some(a) = any.downcast_ref::<StringArray>() {
        Ok(a.iter().map(|s| s.unwrap_or_default().to_string()).collect())
    } else if let Some(a) = any.downcast_ref::<LargeStringArray>() {
        Ok(a.iter().map(|s| s.unwrap_or_default().to_string()).collect())
    } else {
        Err(bad(path, format!("column `{name}`"), format!("type {}, expected string", col.data_type())))
    }
}

fn read_tasks(dir: &Path) -> Result<BTreeMap<i64, String>, FormatError> {
    let path = dir.join(TASKS_FILE);
    let mut tasks = BTreeMap::new();
    for batch in read_batches(&path)? {
        let index = ints(&path, &batch, "task_index")?;
        let names = strings(&path, &batch, "task")?;
        tasks.extend(index.into_iter().zip(names));
    }
    Ok(tasks)
}

/// The task, low-dim keys and episode count of a dataset (for `pacl check`).
pub fn inspect(dir: &Path) -> Result<Summary, FormatError> {
    let info = read_info(dir)?;
    let map = mapping(dir, &info)?;
    let tasks = read_tasks(dir)?;
    let names: Vec<&str> = tasks.values().map(String::as_str).collect();
    let mapped: Vec<_> = names.iter().map(|n| task_of(n)).collect();
    let task = match mapped.as_slice() {
        [first, rest @ ..] if rest.iter().all(|t| t == first) => first.clone(),
        _ => None,
    };
    Ok(Summary {
        task,
        task_name: (!names.is_empty()).then(|| names.join(", ")),
        obs_keys: map.keys.keys().cloned().collect(),
        episodes: info.total_episodes.unwrap_or(0),
    })
}

/// One row of the episodes table as pacl reads it.
struct EpisodeRow {
    index: i64,
    length: usize,
    task: String,
    pacl: Option<(EpisodeMeta, Outcome)>,
}

fn read_episode_rows(dir: &Path) -> Result<Vec<EpisodeRow>, FormatError> {
    let mut rows = Vec::new();
    for path in parquet_files(dir, "meta/episodes")? {
        for batch in read_batches(&path)? {
            let index = ints(&path, &batch, "episode_index")?;
            let length = ints(&path, &batch, "length")?;
            let task_col = column(&path, &batch, "tasks")?;
            let task_lists = task_col.as_any().downcast_ref::<ListArray>().ok_or_else(|| {
                bad(&path, "column `tasks`", format!("type {}, expected a list of strings", task_col.data_type()))
            })?;
            let has_pacl = batch.column_by_name("pacl/seed").is_some();
            let pacl = if has_pacl {
                let seeds = column(&path, &batch, "pacl/seed")?
                    .as_any()
                    .downcast_ref::<UInt64Array>()
                    .ok_or_else(|| bad(&path, "column `pacl/seed`", "expected uint64"))?
                    .values()
                    .to_vec();
                let ids = column(&path, &batch, "pacl/episode_id")?
                    .as_any()
                    .downcast_ref::<UInt64Array>()
                    .ok_or_else(|| bad(&path, "column `pacl/episode_id`", "expected uint64"))?
                    .values()
                    .to_vec();
                let hz = column(&path, &batch, "pacl/control_hz")?
                    .as_any()
                    .downcast_ref::<Float64Array>()
                    .ok_or_else(|| bad(&path, "column `pacl/control_hz`", "expected float64"))?
                    .values()
                    .to_vec();
                Some((
                    seeds,
                    ids,
                    hz,
                    strings(&path, &batch, "pacl/source")?,
                    strings(&path, &batch, "pacl/producer")?,
                    strings(&path, &batch, "pacl/outcome")?,
                ))
            } else {
                None
            };
            for row in 0..batch.num_rows() {
                let listed = task_lists.value(row);
                let first = listed
                    .as_any()
                    .downcast_ref::<StringArray>()
                    .and_then(|s| (!s.is_empty()).then(|| s.value(0).to_string()))
                    .ok_or_else(|| bad(&path, "column `tasks`", format!("episode {} names no task", index[row])))?;
                let task = task_of(&first).map(|t| t.name().to_string()).unwrap_or(first);
                let pacl = match &pacl {
                    None => None,
                    Some((seeds, ids, hz, sources, producers, outcomes)) => {
                        let part = |c: &str| format!("column `pacl/{c}`");
                        let source = match sources[row].as_str() {
                            "human" => Source::Human,
                            "rollout" => Source::Rollout,
                            other => return Err(bad(&path, part("source"), format!("`{other}`"))),
                        };
                        let outcome = match outcomes[row].as_str() {
                            "success" => Outcome::Success,
                            "failure" => Outcome::Failure,
                            "unknown" => Outcome::Unknown,
                            other => return Err(bad(&path, part("outcome"), format!("`{other}`"))),
                        };
                        let meta = EpisodeMeta {
                            task: task.clone(),
                            source,
                            seed: seeds[row],
                            episode_id: ids[row],
                            control_hz: hz[row],
                            schema_version: EPISODE_SCHEMA_VERSION,
                            producer: producers[row].clone(),
                        };
                        Some((meta, outcome))
                    }
                };
                rows.push(EpisodeRow { index: index[row], length: length[row].max(0) as usize, task, pacl });
            }
        }
    }
    Ok(rows)
}

/// The frames of one episode as read from the data files.
#[derive(Default)]
struct Frames {
    frame_index: Vec<i64>,
    actions: Vec<f32>,
    low_dim: BTreeMap<String, Vec<f32>>,
    reward: Vec<f32>,
    success: Vec<bool>,
}

/// Reads a LeRobot v3 dataset's episodes.
pub fn read(dir: &Path) -> Result<Vec<Episode>, FormatError> {
    let info = read_info(dir)?;
    let map = mapping(dir, &info)?;
    // The task strings are repeated in the episodes table; the task table must still be there.
    read_tasks(dir)?;
    let rows = read_episode_rows(dir)?;
    let mut frames: BTreeMap<i64, Frames> = BTreeMap::new();
    for path in parquet_files(dir, "data")? {
        for batch in read_batches(&path)? {
            let episode = ints(&path, &batch, "episode_index")?;
            let frame = ints(&path, &batch, "frame_index")?;
            let actions = vectors(&path, &batch, "action", map.action_dim)?;
            let mut keys = BTreeMap::new();
            for (key, (feature, dim)) in &map.keys {
                keys.insert(key, (vectors(&path, &batch, feature, *dim)?, *dim));
            }
            let reward = match batch.column_by_name("next.reward") {
                Some(_) => Some(vectors(&path, &batch, "next.reward", 1)?),
                None => None,
            };
            let success =
                batch.column_by_name("next.success").and_then(|c| c.as_any().downcast_ref::<BooleanArray>().cloned());
            for row in 0..batch.num_rows() {
                let f = frames.entry(episode[row]).or_default();
                f.frame_index.push(frame[row]);
                f.actions.extend_from_slice(&actions[row * map.action_dim..(row + 1) * map.action_dim]);
                for (key, (values, dim)) in &keys {
                    f.low_dim.entry((*key).clone()).or_default().extend_from_slice(&values[row * dim..(row + 1) * dim]);
                }
                if let Some(r) = &reward {
                    f.reward.push(r[row]);
                }
                if let Some(s) = &success {
                    f.success.push(s.value(row));
                }
            }
        }
    }
    let data_dir = dir.join("data");
    let mut episodes = Vec::with_capacity(rows.len());
    for (i, row) in rows.into_iter().enumerate() {
        let f = frames.remove(&row.index).unwrap_or_default();
        let len = f.actions.len() / map.action_dim.max(1);
        if len != row.length {
            return Err(bad(
                &data_dir,
                format!("episode {}", row.index),
                format!("{len} frames, the episodes table says {}", row.length),
            ));
        }
        if f.frame_index.iter().enumerate().any(|(t, &fi)| fi != t as i64) {
            return Err(bad(
                &data_dir,
                format!("episode {}", row.index),
                "frames are not in frame_index order 0..length",
            ));
        }
        let (meta, outcome) = row.pacl.unwrap_or_else(|| {
            let outcome = match (f.success.last(), f.reward.last()) {
                (Some(&false), _) => Outcome::Failure,
                (None, Some(&r)) if r <= 0.0 => Outcome::Failure,
                _ => Outcome::Success,
            };
            let meta = EpisodeMeta {
                task: row.task.clone(),
                source: Source::Human,
                seed: row.index as u64,
                episode_id: i as u64,
                control_hz: info.fps,
                schema_version: EPISODE_SCHEMA_VERSION,
                producer: "lerobot".into(),
            };
            (meta, outcome)
        });
        let obs_dims = map.keys.iter().map(|(k, (_, d))| (k.clone(), *d)).collect();
        episodes.push(Episode {
            meta,
            outcome,
            obs_dims,
            low_dim: f.low_dim,
            images: BTreeMap::new(),
            action_dim: map.action_dim,
            actions: f.actions,
            labelled_by: None,
            robot: None,
        });
    }
    if let Some((index, _)) = frames.first_key_value() {
        return Err(bad(&data_dir, format!("episode {index}"), "frames of an episode the episodes table lacks"));
    }
    Ok(episodes)
}

fn vector_field(name: &str, dim: usize) -> Field {
    Field::new(name, DataType::FixedSizeList(Arc::new(Field::new("item", DataType::Float32, true)), dim as i32), false)
}

fn vector_column(values: Vec<f32>, dim: usize) -> ArrayRef {
    let item = Arc::new(Field::new("item", DataType::Float32, true));
    Arc::new(FixedSizeListArray::new(item, dim as i32, Arc::new(Float32Array::from(values)), None))
}

fn write_parquet(path: &Path, batch: &RecordBatch) -> Result<(), FormatError> {
    if let Some(parent) = path.parent() {
        fs::create_dir_all(parent).map_err(io_err(parent))?;
    }
    let file = fs::File::create(path).map_err(io_err(path))?;
    let mut writer = ArrowWriter::try_new(file, batch.schema(), None).map_err(|e| bad(path, "write", e.to_string()))?;
    writer.write(batch).map_err(|e| bad(path, "write", e.to_string()))?;
    writer.close().map_err(|e| bad(path, "write", e.to_string()))?;
    Ok(())
}

/// Per feature statistics as LeRobot's `stats.json` holds them: min, max, mean, std, count.
fn stats(values: &[f32], dim: usize) -> serde_json::Value {
    let rows = values.len() / dim.max(1);
    let mut min = vec![f64::INFINITY; dim];
    let mut max = vec![f64::NEG_INFINITY; dim];
    let mut sum = vec![0.0f64; dim];
    for row in values.chunks(dim) {
        for (j, &v) in row.iter().enumerate() {
            let v = v as f64;
            min[j] = min[j].min(v);
            max[j] = max[j].max(v);
            sum[j] += v;
        }
    }
    let mean: Vec<f64> = sum.iter().map(|s| s / rows.max(1) as f64).collect();
    let mut var = vec![0.0f64; dim];
    for row in values.chunks(dim) {
        for (j, &v) in row.iter().enumerate() {
            var[j] += (v as f64 - mean[j]).powi(2);
        }
    }
    let std: Vec<f64> = var.iter().map(|v| (v / rows.max(1) as f64).sqrt()).collect();
    json!({ "min": min, "max": max, "mean": mean, "std": std, "count": [rows] })
}

/// Writes `episodes` as a LeRobot v3 dataset at `out`, atomically: a temporary directory beside
/// it, then renamed. `out` must not exist. Every episode must be of one task, with one set of
/// low-dim keys and no camera images.
pub fn write(out: &Path, episodes: &[Episode]) -> Result<(), FormatError> {
    if out.exists() {
        return Err(bad(out, "output", "already exists; pacl does not write over a dataset"));
    }
    let first = episodes.first().ok_or_else(|| bad(out, "input", "no episodes to write"))?;
    for (i, e) in episodes.iter().enumerate() {
        let part = format!("episode {i} ({})", e.meta.episode_id);
        if e.meta.task != first.meta.task || e.obs_dims != first.obs_dims || e.action_dim != first.action_dim {
            return Err(bad(
                out,
                part,
                "its task, observation keys or action dimension differ from the first episode's",
            ));
        }
        if !e.images.is_empty() {
            return Err(bad(out, part, "has camera images, which pacl's LeRobot export does not write yet"));
        }
    }
    let tmp = temp_beside(out);
    let _ = fs::remove_dir_all(&tmp);
    let result = write_to(&tmp, episodes).and_then(|()| fs::rename(&tmp, out).map_err(io_err(out)));
    if result.is_err() {
        let _ = fs::remove_dir_all(&tmp);
    }
    result
}

fn write_to(dir: &Path, episodes: &[Episode]) -> Result<(), FormatError> {
    let first = &episodes[0];
    let (a, dims) = (first.action_dim, &first.obs_dims);
    let state_dim: usize = dims.values().sum();
    let total: usize = episodes.iter().map(Episode::len).sum();
    let fps = first.meta.control_hz;

    // One row per frame.
    let mut per_key: BTreeMap<&str, Vec<f32>> = dims.keys().map(|k| (k.as_str(), Vec::new())).collect();
    let (mut state, mut action) = (Vec::with_capacity(total * state_dim), Vec::with_capacity(total * a));
    let (mut timestamp, mut frame_index, mut episode_index, mut index) = (vec![], vec![], vec![], vec![]);
    let (mut reward, mut done, mut success) = (vec![], vec![], vec![]);
    for (e, episode) in episodes.iter().enumerate() {
        let len = episode.len();
        for t in 0..len {
            for key in dims.keys() {
                let v = episode.obs(key, t).expect("the episode's own key");
                state.extend_from_slice(v);
                per_key.get_mut(key.as_str()).expect("a key").extend_from_slice(v);
            }
            action.extend_from_slice(episode.action(t));
            timestamp.push((t as f64 / fps) as f32);
            frame_index.push(t as i64);
            episode_index.push(e as i64);
            index.push(index.len() as i64);
            let last = t + 1 == len;
            reward.push(if last { episode.terminal_reward() } else { 0.0 });
            done.push(last);
            success.push(last && episode.outcome == Outcome::Success);
        }
    }
    let mut fields = Vec::new();
    let mut columns: Vec<ArrayRef> = Vec::new();
    let mut features = serde_json::Map::new();
    let mut stats_json = serde_json::Map::new();
    for (key, values) in &per_key {
        let name = format!("observation.{key}");
        fields.push(vector_field(&name, dims[*key]));
        features.insert(name.clone(), json!({ "dtype": "float32", "shape": [dims[*key]], "names": null }));
        stats_json.insert(name, stats(values, dims[*key]));
        columns.push(vector_column(values.clone(), dims[*key]));
    }
    let state_names: Vec<String> = dims.iter().flat_map(|(k, &d)| (0..d).map(move |i| format!("{k}.{i}"))).collect();
    features
        .insert("observation.state".into(), json!({ "dtype": "float32", "shape": [state_dim], "names": state_names }));
    stats_json.insert("observation.state".into(), stats(&state, state_dim));
    fields.push(vector_field("observation.state", state_dim));
    columns.push(vector_column(state, state_dim));
    features.insert("action".into(), json!({ "dtype": "float32", "shape": [a], "names": null }));
    stats_json.insert("action".into(), stats(&action, a));
    fields.push(vector_field("action", a));
    columns.push(vector_column(action, a));
    let as_f32 = |v: &[i64]| v.iter().map(|&x| x as f32).collect::<Vec<_>>();
    for (name, values) in [("timestamp", &timestamp), ("next.reward", &reward)] {
        features.insert(name.into(), json!({ "dtype": "float32", "shape": [1], "names": null }));
        stats_json.insert(name.into(), stats(values, 1));
        fields.push(Field::new(name, DataType::Float32, false));
        columns.push(Arc::new(Float32Array::from(values.clone())));
    }
    let task_index = vec![0i64; total];
    for (name, values) in [
        ("frame_index", &frame_index),
        ("episode_index", &episode_index),
        ("index", &index),
        ("task_index", &task_index),
    ] {
        features.insert(name.into(), json!({ "dtype": "int64", "shape": [1], "names": null }));
        stats_json.insert(name.into(), stats(&as_f32(values), 1));
        fields.push(Field::new(name, DataType::Int64, false));
        columns.push(Arc::new(Int64Array::from(values.clone())));
    }
    for (name, values) in [("next.done", &done), ("next.success", &success)] {
        features.insert(name.into(), json!({ "dtype": "bool", "shape": [1], "names": null }));
        fields.push(Field::new(name, DataType::Boolean, false));
        columns.push(Arc::new(BooleanArray::from(values.clone())));
    }
    let data_path = dir.join(DATA_FILE);
    let batch = RecordBatch::try_new(Arc::new(Schema::new(fields)), columns)
        .map_err(|e| bad(&data_path, "write", e.to_string()))?;
    write_parquet(&data_path, &batch)?;

    // The task table: pandas' index `task` beside `task_index`, as LeRobot writes it.
    let tasks_path = dir.join(TASKS_FILE);
    let pandas = json!({
        "index_columns": ["task"],
        "column_indexes": [],
        "columns": [
            { "name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null },
            { "name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": null }
        ],
        "creator": { "library": "pacl", "version": env!("CARGO_PKG_VERSION") },
        "pandas_version": "2.2.0"
    });
    let schema =
        Schema::new(vec![Field::new("task_index", DataType::Int64, false), Field::new("task", DataType::Utf8, false)])
            .with_metadata(std::collections::HashMap::from([("pandas".to_string(), pandas.to_string())]));
    let batch = RecordBatch::try_new(
        Arc::new(schema),
        vec![Arc::new(Int64Array::from(vec![0i64])), Arc::new(StringArray::from(vec![first.meta.task.clone()]))],
    )
    .map_err(|e| bad(&tasks_path, "write", e.to_string()))?;
    write_parquet(&tasks_path, &batch)?;

    // One row per episode.
    let episodes_path = dir.join(EPISODES_FILE);
    let n = episodes.len();
    let mut from = Vec::with_capacity(n);
    let mut offset = 0i64;
    for e in episodes {
        from.push(offset);
        offset += e.len() as i64;
    }
    let to: Vec<i64> = from.iter().zip(episodes).map(|(f, e)| f + e.len() as i64).collect();
    let zeros = vec![0i64; n];
    let task_item = Arc::new(Field::new("item", DataType::Utf8, true));
    let tasks_col = ListArray::new(
        task_item.clone(),
        arrow_buffer_offsets(n),
        Arc::new(StringArray::from(vec![first.meta.task.clone(); n])),
        None,
    );
    let int_cols: [(&str, Vec<i64>); 8] = [
        ("episode_index", (0..n as i64).collect()),
        ("length", episodes.iter().map(|e| e.len() as i64).collect()),
        ("data/chunk_index", zeros.clone()),
        ("data/file_index", zeros.clone()),
        ("dataset_from_index", from),
        ("dataset_to_index", to),
        ("meta/episodes/chunk_index", zeros.clone()),
        ("meta/episodes/file_index", zeros),
    ];
    let mut fields = vec![];
    let mut columns: Vec<ArrayRef> = vec![];
    for (i, (name, values)) in int_cols.into_iter().enumerate() {
        fields.push(Field::new(name, DataType::Int64, false));
        columns.push(Arc::new(Int64Array::from(values)));
        if i == 0 {
            fields.push(Field::new("tasks", DataType::List(task_item.clone()), false));
            columns.push(Arc::new(tasks_col.clone()));
        }
    }
    let source = |s: Source| match s {
        Source::Human => "human",
        Source::Rollout => "rollout",
    };
    let outcome = |o: Outcome| match o {
        Outcome::Success => "success",
        Outcome::Failure => "failure",
        Outcome::Unknown => "unknown",
    };
    fields.push(Field::new("pacl/seed", DataType::UInt64, false));
    columns.push(Arc::new(UInt64Array::from(episodes.iter().map(|e| e.meta.seed).collect::<Vec<_>>())));
    fields.push(Field::new("pacl/episode_id", DataType::UInt64, false));
    columns.push(Arc::new(UInt64Array::from(episodes.iter().map(|e| e.meta.episode_id).collect::<Vec<_>>())));
    fields.push(Field::new("pacl/control_hz", DataType::Float64, false));
    columns.push(Arc::new(Float64Array::from(episodes.iter().map(|e| e.meta.control_hz).collect::<Vec<_>>())));
    for (name, values) in [
        ("pacl/source", episodes.iter().map(|e| source(e.meta.source).to_string()).collect::<Vec<_>>()),
        ("pacl/producer", episodes.iter().map(|e| e.meta.producer.clone()).collect()),
        ("pacl/outcome", episodes.iter().map(|e| outcome(e.outcome).to_string()).collect()),
    ] {
        fields.push(Field::new(name, DataType::Utf8, false));
        columns.push(Arc::new(StringArray::from(values)));
    }
    let batch = RecordBatch::try_new(Arc::new(Schema::new(fields)), columns)
        .map_err(|e| bad(&episodes_path, "write", e.to_string()))?;
    write_parquet(&episodes_path, &batch)?;

    let info = json!({
        "codebase_version": CODEBASE_VERSION,
        "robot_type": "panda",
        "total_episodes": n,
        "total_frames": total,
        "total_tasks": 1,
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        // LeRobot's `fps` is an integer (its video encoder takes `Fraction(1, fps)`): a whole
        // rate is written as one; another (which LeRobot cannot state) as it is.
        "fps": if fps.fract() == 0.0 && (1.0..=1e6).contains(&fps) { json!(fps as u64) } else { json!(fps) },
        "splits": { "train": format!("0:{n}") },
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": null,
        "features": features,
    });
    for (file, value) in [("meta/info.json", info), ("meta/stats.json", serde_json::Value::Object(stats_json))] {
        let path = dir.join(file);
        fs::write(&path, serde_json::to_string_pretty(&value).expect("json serialises")).map_err(io_err(&path))?;
    }
    Ok(())
}

/// Offsets of `n` one-element lists.
fn arrow_buffer_offsets(n: usize) -> arrow_buffer::OffsetBuffer<i32> {
    arrow_buffer::OffsetBuffer::from_lengths(std::iter::repeat_n(1, n))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::formats::test_support::{fixture, fixture_value, scratch, synthetic_episodes};

    #[test]
    fn pacl_to_lerobot_to_pacl_keeps_every_value() {
        let dir = scratch("lerobot-round-trip");
        let episodes = synthetic_episodes();
        let out = dir.join("ds");
        write(&out, &episodes).unwrap();
        assert_eq!(read(&out).unwrap(), episodes);
        let summary = inspect(&out).unwrap();
        assert_eq!(summary.task, Some(crate::config::Task::Lift));
        assert_eq!(summary.obs_keys, ["object", "robot0_eef_pos"]);
        assert_eq!(summary.episodes, 3);
        // No temporary directory is left beside it; a second export does not write over it.
        assert_eq!(fs::read_dir(&dir).unwrap().count(), 1);
        let again = write(&out, &episodes).unwrap_err().to_string();
        assert!(again.contains("already exists"), "{again}");
    }

    #[test]
    fn a_dataset_written_by_pyarrow_imports() {
        let episodes = read(&fixture("lift_lerobot")).unwrap();
        assert_eq!(episodes.iter().map(Episode::len).collect::<Vec<_>>(), [5, 7, 6, 4]);
        let keys = ["object", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"];
        for (d, e) in episodes.iter().enumerate() {
            assert_eq!(e.meta.task, "lift");
            assert_eq!(e.meta.control_hz, 20.0);
            assert_eq!((e.meta.source, e.outcome), (Source::Human, Outcome::Success));
            assert_eq!(e.obs_dims.keys().collect::<Vec<_>>(), keys);
            for t in 0..e.len() {
                let action: Vec<f32> = (0..7).map(|j| fixture_value(d, t, 0, j)).collect();
                assert_eq!(e.action(t), action.as_slice());
                for (i, key) in keys.iter().enumerate() {
                    let want: Vec<f32> = (0..e.obs_dims[*key]).map(|j| fixture_value(d, t, 1 + i, j)).collect();
                    assert_eq!(e.obs(key, t).unwrap(), want.as_slice(), "{key} of {d} at {t}");
                }
            }
        }
    }

    /// The fixture copied to a scratch directory, to break.
    fn broken_copy(name: &str) -> PathBuf {
        let dir = scratch(name).join("ds");
        copy_tree(&fixture("lift_lerobot"), &dir);
        dir
    }

    fn copy_tree(from: &Path, to: &Path) {
        fs::create_dir_all(to).unwrap();
        for entry in fs::read_dir(from).unwrap() {
            let path = entry.unwrap().path();
            let target = to.join(path.file_name().unwrap());
            if path.is_dir() { copy_tree(&path, &target) } else { fs::copy(&path, &target).map(|_| ()).unwrap() }
        }
    }

    /// Rewrites a parquet file through `edit` of its one batch.
    fn rewrite(path: &Path, edit: impl Fn(RecordBatch) -> RecordBatch) {
        let batches = read_batches(path).unwrap();
        write_parquet(path, &edit(batches[0].clone())).unwrap();
    }

    fn error_of(dir: &Path) -> String {
        read(dir).unwrap_err().to_string()
    }

    #[test]
    fn a_data_file_missing_a_column_is_named_with_the_column() {
        let dir = broken_copy("lerobot-missing-column");
        let data = dir.join(DATA_FILE);
        rewrite(&data, |b| {
            let keep: Vec<usize> = (0..b.num_columns()).filter(|&i| b.schema().field(i).name() != "action").collect();
            b.project(&keep).unwrap()
        });
        let err = error_of(&dir);
        assert!(err.contains(&data.display().to_string()) && err.contains("column `action`: missing"), "{err}");
    }

    #[test]
    fn lengths_that_disagree_name_the_episode() {
        let dir = broken_copy("lerobot-lengths");
        rewrite(&dir.join(EPISODES_FILE), |b| {
            let mut columns = b.columns().to_vec();
            let i = b.schema().index_of("length").unwrap();
            columns[i] = Arc::new(Int64Array::from(vec![5i64, 8, 6, 4]));
            RecordBatch::try_new(b.schema(), columns).unwrap()
        });
        let err = error_of(&dir);
        assert!(err.contains("episode 1: 7 frames, the episodes table says 8"), "{err}");
    }

    #[test]
    fn a_truncated_parquet_file_is_named() {
        let dir = broken_copy("lerobot-truncated");
        let data = dir.join(DATA_FILE);
        let bytes = fs::read(&data).unwrap();
        fs::write(&data, &bytes[..bytes.len() / 2]).unwrap();
        let err = error_of(&dir);
        assert!(err.contains(&data.display().to_string()) && err.contains("not a readable parquet file"), "{err}");
    }

    #[test]
    fn unknown_and_image_features_are_refused_by_name() {
        for (feature, dtype, expect) in [
            ("observation.label", r#""string""#, "is not a low-dim observation"),
            ("observation.images.agentview", r#""video""#, "pacl reads LeRobot's low-dim features only"),
        ] {
            let dir = broken_copy("lerobot-features");
            let info_path = dir.join("meta/info.json");
            let mut info: serde_json::Value = serde_json::from_str(&fs::read_to_string(&info_path).unwrap()).unwrap();
            info["features"][feature] =
                serde_json::from_str(&format!(r#"{{"dtype": {dtype}, "shape": [1], "names": null}}"#)).unwrap();
            fs::write(&info_path, info.to_string()).unwrap();
            let err = error_of(&dir);
            assert!(err.contains(&format!("features/{feature}")) && err.contains(expect), "{err}");
            assert!(inspect(&dir).is_err());
        }
    }

    #[test]
    fn a_failed_export_leaves_nothing() {
        let dir = scratch("lerobot-failed-export");
        let mut episodes = synthetic_episodes();
        episodes[1].meta.task = "can".into();
        let err = write(&dir.join("ds"), &episodes).unwrap_err().to_string();
        assert!(err.contains("episode 1"), "{err}");
        assert_eq!(fs::read_dir(&dir).unwrap().count(), 0, "no directory, no temporary");
    }
}
