//! LeRobot v3 dataset directories, in and out, for low-dim and image episodes; the only module
//! that touches arrow / parquet.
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
//! Each camera is a feature `observation.images.<camera>` of LeRobot's `image` dtype: per frame
//! a struct `{bytes, path}` cell holding the PNG (`foxglove::to_png` / `from_png`), as the
//! `datasets` library's `Image` feature stores an embedded image. `video` features are refused
//! by name: pacl builds no video decoder.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::{
    Array, ArrayRef, BinaryArray, BooleanArray, FixedSizeListArray, Float32Array, Float64Array, Int32Array, Int64Array,
    LargeBinaryArray, LargeStringArray, ListArray, RecordBatch, StringArray, StructArray, UInt64Array,
};
use arrow_schema::{DataType, Field, Fields, Schema};
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde::{Deserialize, Serialize};
use serde_json::json;

use super::{FormatError, Summary, bad, io_err, task_of, temp_beside};
use crate::episode::{EPISODE_SCHEMA_VERSION, Episode, EpisodeMeta, Image, Outcome, Source};
use crate::foxglove;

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
    /// Camera → (its feature, its frames' width and height).
    cameras: BTreeMap<String, (String, (u32, u32))>,
}

/// The prefix of a camera's feature name.
const IMAGES_PREFIX: &str = "observation.images.";

/// The width and height of an `image` feature's frames: shape `[H, W, 3]`, or `[3, H, W]` where
/// its names say `channels` first (LeRobot writes both).
fn image_size(feature: &Feature) -> Option<(u32, u32)> {
    let channels_first = feature
        .names
        .as_ref()
        .and_then(|n| n.as_array())
        .and_then(|n| n.first())
        .is_some_and(|first| first.as_str().is_some_and(|s| s.starts_with("channel")));
    let (h, w) = match (feature.shape.as_slice(), channels_first) {
        (&[3, h, w], true) | (&[h, w, 3], false) => (h, w),
        _ => return None,
    };
    Some((u32::try_from(w).ok()?, u32::try_from(h).ok()?))
}

fn mapping(dir: &Path, info: &Info) -> Result<Mapping, FormatError> {
    let path = dir.join("meta/info.json");
    let mut keys = BTreeMap::new();
    let mut cameras = BTreeMap::new();
    let mut action_dim = None;
    for (name, feature) in &info.features {
        let part = format!("features/{name}");
        let low_dim = matches!(feature.dtype.as_str(), "float32" | "float64");
        if feature.dtype == "video" {
            return Err(bad(
                &path,
                part,
                "dtype `video`: pacl reads LeRobot's `image` features (PNG in the parquet files), not \
                 videos: it builds no video decoder",
            ));
        }
        if feature.dtype == "image" {
            let camera = name.strip_prefix(IMAGES_PREFIX).filter(|c| !c.is_empty()).ok_or_else(|| {
                bad(&path, part.clone(), format!("an `image` feature pacl reads only as `{IMAGES_PREFIX}<camera>`"))
            })?;
            let size = image_size(feature).ok_or_else(|| {
                bad(&path, part.clone(), format!("shape {:?} is not an RGB image [height, width, 3]", feature.shape))
            })?;
            cameras.insert(camera.to_string(), (name.clone(), size));
            continue;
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
    Ok(Mapping { action_dim, keys, cameras })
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

/// A camera's column decoded, one frame per row: LeRobot's `image` cells, structs of the PNG's
/// `bytes` and a `path` (null when the bytes are embedded). Each frame must be `size` (width,
/// height); a bad cell is named by its episode, frame and row (`first_row` is the batch's first
/// row in its file).
fn images(
    path: &Path,
    batch: &RecordBatch,
    name: &str,
    size: (u32, u32),
    (episode, frame): (&[i64], &[i64]),
    first_row: usize,
) -> Result<Vec<Image>, FormatError> {
    let col = column(path, batch, name)?;
    let part = || format!("column `{name}`");
    let cells = col.as_any().downcast_ref::<StructArray>().ok_or_else(|| {
        bad(path, part(), format!("type {}, expected LeRobot's image struct {{bytes, path}}", col.data_type()))
    })?;
    let bytes = cells.column_by_name("bytes").ok_or_else(|| bad(path, part(), "an image struct without `bytes`"))?;
    let (small, large) =
        (bytes.as_any().downcast_ref::<BinaryArray>(), bytes.as_any().downcast_ref::<LargeBinaryArray>());
    if small.is_none() && large.is_none() {
        return Err(bad(path, part(), format!("`bytes` of type {}, expected binary", bytes.data_type())));
    }
    let paths = cells.column_by_name("path").and_then(|p| p.as_any().downcast_ref::<StringArray>());
    let mut out = Vec::with_capacity(batch.num_rows());
    for row in 0..batch.num_rows() {
        let at = || format!("episode {}, frame {} (row {})", episode[row], frame[row], first_row + row);
        if cells.is_null(row) || bytes.is_null(row) {
            let elsewhere = paths
                .filter(|p| p.is_valid(row))
                .map(|p| format!(" (it names `{}`: pacl reads only images embedded in the parquet file)", p.value(row)))
                .unwrap_or_default();
            return Err(bad(path, part(), format!("{}: no PNG bytes{elsewhere}", at())));
        }
        let data = small.map(|b| b.value(row)).or_else(|| large.map(|b| b.value(row))).expect("one of both");
        let image = foxglove::from_png(data).map_err(|e| bad(path, part(), format!("{}: {e}", at())))?;
        if (image.width, image.height) != size {
            return Err(bad(
                path,
                part(),
                format!(
                    "{}: a {}x{} image (width x height), info.json's shape says {}x{}",
                    at(),
                    image.width,
                    image.height,
                    size.0,
                    size.1
                ),
            ));
        }
        out.push(image);
    }
    Ok(out)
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
    images: BTreeMap<String, Vec<Image>>,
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
        let mut first_row = 0;
        for batch in read_batches(&path)? {
            let episode = ints(&path, &batch, "episode_index")?;
            let frame = ints(&path, &batch, "frame_index")?;
            let actions = vectors(&path, &batch, "action", map.action_dim)?;
            let mut keys = BTreeMap::new();
            for (key, (feature, dim)) in &map.keys {
                keys.insert(key, (vectors(&path, &batch, feature, *dim)?, *dim));
            }
            let mut cameras = Vec::with_capacity(map.cameras.len());
            for (camera, (feature, size)) in &map.cameras {
                let decoded = images(&path, &batch, feature, *size, (&episode, &frame), first_row)?;
                cameras.push((camera, decoded.into_iter()));
            }
            first_row += batch.num_rows();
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
                for (camera, frames) in &mut cameras {
                    f.images.entry((*camera).clone()).or_default().push(frames.next().expect("one frame per row"));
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
            images: f.images,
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

/// LeRobot's per-channel statistics of an `image` feature: over every pixel of `frames`, scaled
/// to [0, 1], each `[3, 1, 1]` (channel first, as LeRobot's `compute_episode_stats` keeps
/// them); `count` is the number of frames. LeRobot samples up to 10,000 frames per episode;
/// pacl takes all of them, exactly (integer sums).
fn image_stats<'a>(frames: impl Iterator<Item = &'a Image>) -> serde_json::Value {
    let (mut min, mut max) = ([u8::MAX; 3], [0u8; 3]);
    let (mut sum, mut squares) = ([0u128; 3], [0u128; 3]);
    let (mut pixels, mut count) = (0u128, 0usize);
    for frame in frames {
        count += 1;
        for pixel in frame.rgb.chunks_exact(3) {
            for c in 0..3 {
                let v = pixel[c];
                min[c] = min[c].min(v);
                max[c] = max[c].max(v);
                sum[c] += u128::from(v);
                squares[c] += u128::from(v) * u128::from(v);
            }
            pixels += 1;
        }
    }
    let n = pixels.max(1);
    let scaled = |v: [f64; 3]| json!(v.map(|x| [[x / 255.0]]));
    let mean = sum.map(|s| s as f64 / n as f64);
    // n² var = n Σx² − (Σx)², exact in integers.
    let std = [0, 1, 2].map(|c| ((n * squares[c] - sum[c] * sum[c]) as f64 / (n * n) as f64).sqrt());
    json!({
        "min": scaled(min.map(f64::from)),
        "max": scaled(max.map(f64::from)),
        "mean": scaled(mean),
        "std": scaled(std),
        "count": [count],
    })
}

/// The cameras of `episodes` and each one's frame size (width, height): every episode has one
/// frame per step of each of its cameras, every episode with steps the same cameras, all of one
/// size per camera.
fn camera_sizes(out: &Path, episodes: &[Episode]) -> Result<BTreeMap<String, (u32, u32)>, FormatError> {
    let mut sizes: Option<BTreeMap<String, (u32, u32)>> = None;
    for (i, e) in episodes.iter().enumerate() {
        let part = || format!("episode {i} ({})", e.meta.episode_id);
        for (camera, frames) in &e.images {
            if frames.len() != e.len() {
                return Err(bad(
                    out,
                    part(),
                    format!("camera `{camera}`: {} frames for {} steps", frames.len(), e.len()),
                ));
            }
        }
        if e.is_empty() {
            continue;
        }
        let names: Vec<&String> = e.images.keys().collect();
        let sizes = sizes.get_or_insert_with(|| {
            e.images.iter().map(|(camera, frames)| (camera.clone(), (frames[0].width, frames[0].height))).collect()
        });
        if !names.iter().copied().eq(sizes.keys()) {
            return Err(bad(
                out,
                part(),
                format!("cameras {names:?}, the first episode's {:?}", sizes.keys().collect::<Vec<_>>()),
            ));
        }
        for (camera, frames) in &e.images {
            let (w, h) = sizes[camera];
            for (t, frame) in frames.iter().enumerate() {
                let size = (frame.width, frame.height) == (w, h) && w > 0 && h > 0;
                if !size || frame.rgb.len() != w as usize * h as usize * 3 {
                    return Err(bad(
                        out,
                        part(),
                        format!(
                            "camera `{camera}` frame {t}: {}x{} ({} bytes), the camera's frames are {w}x{h} RGB",
                            frame.width,
                            frame.height,
                            frame.rgb.len()
                        ),
                    ));
                }
            }
        }
    }
    Ok(sizes.unwrap_or_default())
}

/// Writes `episodes` as a LeRobot v3 dataset at `out`, atomically: a temporary directory beside
/// it, then renamed. `out` must not exist. Every episode must be of one task, with one set of
/// low-dim keys and one set of cameras (each an `image` feature of one frame size).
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
    }
    let cameras = camera_sizes(out, episodes)?;
    let tmp = temp_beside(out);
    let _ = fs::remove_dir_all(&tmp);
    let result = write_to(&tmp, episodes, &cameras).and_then(|()| fs::rename(&tmp, out).map_err(io_err(out)));
    if result.is_err() {
        let _ = fs::remove_dir_all(&tmp);
    }
    result
}

fn write_to(dir: &Path, episodes: &[Episode], cameras: &BTreeMap<String, (u32, u32)>) -> Result<(), FormatError> {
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
    // Each camera as the `datasets` library's embedded `Image`: {bytes: PNG, path: null}.
    let image_fields =
        Fields::from(vec![Field::new("bytes", DataType::Binary, true), Field::new("path", DataType::Utf8, true)]);
    for (camera, &(w, h)) in cameras {
        let name = format!("{IMAGES_PREFIX}{camera}");
        let frames = || episodes.iter().flat_map(|e| e.images.get(camera).into_iter().flatten());
        let pngs: Vec<Vec<u8>> = frames().map(foxglove::to_png).collect();
        let bytes = BinaryArray::from_iter_values(pngs.iter());
        let paths = StringArray::new_null(total);
        let cells = StructArray::new(image_fields.clone(), vec![Arc::new(bytes), Arc::new(paths)], None);
        features.insert(
            name.clone(),
            json!({ "dtype": "image", "shape": [h, w, 3], "names": ["height", "width", "channels"] }),
        );
        stats_json.insert(name.clone(), image_stats(frames()));
        fields.push(Field::new(name, DataType::Struct(image_fields.clone()), true));
        columns.push(Arc::new(cells));
    }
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
    fn unknown_video_and_misplaced_image_features_are_refused_by_name() {
        for (feature, dtype, shape, expect) in [
            ("observation.label", "string", "[1]", "is not a low-dim observation"),
            ("observation.images.agentview", "video", "[84, 84, 3]", "it builds no video decoder"),
            ("observation.top_image", "image", "[84, 84, 3]", "only as `observation.images.<camera>`"),
            ("observation.images.agentview", "image", "[84, 84]", "shape [84, 84] is not an RGB image"),
            ("observation.images.agentview", "image", "[84, 84, 4]", "is not an RGB image"),
        ] {
            let dir = broken_copy("lerobot-features");
            let info_path = dir.join("meta/info.json");
            let mut info: serde_json::Value = serde_json::from_str(&fs::read_to_string(&info_path).unwrap()).unwrap();
            info["features"][feature] =
                serde_json::from_str(&format!(r#"{{"dtype": "{dtype}", "shape": {shape}, "names": null}}"#)).unwrap();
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

    /// The synthetic episodes with two cameras of different sizes, byte values spread over 0..=255.
    fn with_images(mut episodes: Vec<Episode>) -> Vec<Episode> {
        for (i, e) in episodes.iter_mut().enumerate() {
            for (c, (camera, (w, h))) in
                [("agentview", (5u32, 3u32)), ("robot0_eye_in_hand", (4, 4))].into_iter().enumerate()
            {
                let frame = |t: usize| Image {
                    width: w,
                    height: h,
                    rgb: (0..(w * h * 3) as usize).map(|k| ((k * 37 + t * 101 + i * 53 + c * 7) % 256) as u8).collect(),
                };
                e.images.insert(camera.into(), (0..e.len()).map(frame).collect());
            }
        }
        episodes
    }

    fn json_of(path: &Path) -> serde_json::Value {
        serde_json::from_str(&fs::read_to_string(path).unwrap()).unwrap()
    }

    #[test]
    fn images_round_trip_byte_for_byte_as_lerobot_image_features() {
        let dir = scratch("lerobot-images");
        let episodes = with_images(synthetic_episodes());
        let out = dir.join("ds");
        write(&out, &episodes).unwrap();
        assert_eq!(read(&out).unwrap(), episodes, "every image byte and low-dim value");
        assert_eq!(inspect(&out).unwrap().obs_keys, ["object", "robot0_eef_pos"]);

        let info = json_of(&out.join("meta/info.json"));
        assert_eq!(
            info["features"]["observation.images.agentview"],
            json!({ "dtype": "image", "shape": [3, 5, 3], "names": ["height", "width", "channels"] })
        );
        assert_eq!(info["features"]["observation.images.robot0_eye_in_hand"]["shape"], json!([4, 4, 3]));

        // The data file holds `datasets`' embedded Image: {bytes: PNG, path: null}.
        let batch = &read_batches(&out.join(DATA_FILE)).unwrap()[0];
        let cells = batch.column_by_name("observation.images.agentview").unwrap();
        let cells = cells.as_any().downcast_ref::<StructArray>().unwrap();
        assert_eq!(cells.column_names(), ["bytes", "path"]);
        let bytes = cells.column(0).as_any().downcast_ref::<BinaryArray>().unwrap();
        assert_eq!(bytes.len(), 11);
        assert!((0..11).all(|r| bytes.value(r).starts_with(b"\x89PNG\r\n\x1a\n")));
        assert_eq!(cells.column(1).null_count(), 11);
        assert_eq!(*cells.column(1).data_type(), DataType::Utf8);

        // Stats: per channel over all pixels, scaled to [0, 1], shaped [3, 1, 1].
        let stats = json_of(&out.join("meta/stats.json"));
        let agentview = &stats["observation.images.agentview"];
        assert_eq!(agentview["count"], json!([11]));
        let pixels: Vec<&[u8]> =
            episodes.iter().flat_map(|e| e.images["agentview"].iter()).flat_map(|f| f.rgb.chunks(3)).collect();
        for c in 0..3 {
            let values: Vec<f64> = pixels.iter().map(|p| p[c] as f64 / 255.0).collect();
            let mean = values.iter().sum::<f64>() / values.len() as f64;
            let std = (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / values.len() as f64).sqrt();
            let min = values.iter().copied().fold(f64::INFINITY, f64::min);
            let max = values.iter().copied().fold(0.0, f64::max);
            for (name, want) in [("mean", mean), ("std", std), ("min", min), ("max", max)] {
                let got = agentview[name][c][0][0].as_f64().unwrap();
                assert!((got - want).abs() < 1e-12, "{name}[{c}] = {got}, computed {want}");
            }
            assert_eq!(agentview["mean"][c].as_array().unwrap().len(), 1);
        }
    }

    /// The data file of an image export with one camera cell replaced by `bytes`.
    fn with_cell(name: &str, row: usize, bytes: &[u8]) -> PathBuf {
        let dir = scratch(name).join("ds");
        write(&dir, &with_images(synthetic_episodes())).unwrap();
        rewrite(&dir.join(DATA_FILE), |b| {
            let i = b.schema().index_of("observation.images.agentview").unwrap();
            let cells = b.column(i).as_any().downcast_ref::<StructArray>().unwrap();
            let old = cells.column(0).as_any().downcast_ref::<BinaryArray>().unwrap();
            let new: Vec<&[u8]> = (0..old.len()).map(|r| if r == row { bytes } else { old.value(r) }).collect();
            let new = StructArray::new(
                cells.fields().clone(),
                vec![Arc::new(BinaryArray::from_vec(new)), cells.column(1).clone()],
                None,
            );
            let mut columns = b.columns().to_vec();
            columns[i] = Arc::new(new);
            RecordBatch::try_new(b.schema(), columns).unwrap()
        });
        dir
    }

    #[test]
    fn a_corrupt_png_cell_is_named_with_its_file_feature_and_row() {
        // Row 6 is episode 1's frame 2 (episode 0 has 4 frames).
        let dir = with_cell("lerobot-corrupt-png", 6, b"\x89PNG\r\n\x1a\n truncated");
        let err = error_of(&dir);
        let data = dir.join(DATA_FILE).display().to_string();
        assert!(err.contains(&data), "{err}");
        assert!(
            err.contains("column `observation.images.agentview`: episode 1, frame 2 (row 6): bad PNG data"),
            "{err}"
        );
        let dir = with_cell("lerobot-not-png", 0, b"GIF89a");
        assert!(error_of(&dir).contains("episode 0, frame 0 (row 0): bad PNG data"), "{}", error_of(&dir));
    }

    #[test]
    fn a_frame_of_another_size_is_named_with_its_feature_and_row() {
        let other = foxglove::to_png(&Image { width: 3, height: 5, rgb: vec![7; 45] });
        let dir = with_cell("lerobot-wrong-size", 10, &other);
        let err = error_of(&dir);
        assert!(
            err.contains(&dir.join(DATA_FILE).display().to_string())
                && err.contains("column `observation.images.agentview`: episode 2, frame 0 (row 10): a 3x5 image (width x height), info.json's shape says 5x3"),
            "{err}"
        );
        // A shape in info.json that the frames do not have fails on the first frame.
        let dir = scratch("lerobot-wrong-shape").join("ds");
        write(&dir, &with_images(synthetic_episodes())).unwrap();
        let info_path = dir.join("meta/info.json");
        let mut info = json_of(&info_path);
        info["features"]["observation.images.robot0_eye_in_hand"]["shape"] = json!([8, 8, 3]);
        fs::write(&info_path, info.to_string()).unwrap();
        let err = error_of(&dir);
        assert!(
            err.contains("column `observation.images.robot0_eye_in_hand`: episode 0, frame 0 (row 0): a 4x4 image"),
            "{err}"
        );
    }

    #[test]
    fn an_export_refuses_cameras_that_differ_between_episodes() {
        let dir = scratch("lerobot-camera-mismatch");
        let mut episodes = with_images(synthetic_episodes());
        episodes[1].images.remove("agentview");
        let err = write(&dir.join("ds"), &episodes).unwrap_err().to_string();
        assert!(err.contains("episode 1 (11): cameras [\"robot0_eye_in_hand\"]"), "{err}");
        let mut episodes = with_images(synthetic_episodes());
        episodes[0].images.get_mut("agentview").unwrap().pop();
        let err = write(&dir.join("ds"), &episodes).unwrap_err().to_string();
        assert!(err.contains("episode 0 (10): camera `agentview`: 3 frames for 4 steps"), "{err}");
        let mut episodes = with_images(synthetic_episodes());
        episodes[2].images.get_mut("robot0_eye_in_hand").unwrap()[0] = Image { width: 2, height: 8, rgb: vec![0; 48] };
        let err = write(&dir.join("ds"), &episodes).unwrap_err().to_string();
        assert!(err.contains("episode 2 (12): camera `robot0_eye_in_hand` frame 0: 2x8"), "{err}");
        assert_eq!(fs::read_dir(&dir).unwrap().count(), 0, "nothing written");
    }
}
