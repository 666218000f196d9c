//! Episode files: one [`Episode`] per MCAP file, the only module that uses `mcap`.
//!
//! Layout (schema version [`EPISODE_SCHEMA_VERSION`]):
//! - one channel per low-dim observation key, `/obs/<key>`, and one `/action` channel; every
//!   control step `t` writes one message on each, at log time `t / control_hz` seconds. Messages
//!   are JSON (`{"data": [..]}`) with a JSON Schema, so Foxglove and the official readers decode
//!   them without our code;
//! - camera images, when rendered, on `/obs/<camera>/image` as Foxglove's well-known
//!   `foxglove.CompressedImage` (protobuf, the schema a `FileDescriptorSet`, PNG data; the
//!   `foxglove` module), one message per camera and step at the step's log time;
//! - a metadata record `episode` (task, source `human | rollout`, seed, episode id, control rate,
//!   schema version, producer = profile or policy checkpoint, observation dimensions, action
//!   dimension) and a metadata record `outcome` (`label = success | failure | unknown`,
//!   `length`, and `labelled_by = detector | operator | none` where it is known);
//! - for an episode run on a robot, a metadata record `robot`: its `identity`, `mode`, the end's
//!   `reason`, `aborted_attempts`, the per-episode timing (`inference_ms_*`,
//!   `control_period_ms_*`, `jitter_ms_*` as `count`, `mean`, `p99`, `max`) and
//!   `chunks_sent`, `chunks_late`, `chunks_dropped`, `held_steps` (absent from records written
//!   before it: read as 0).
//!
//! Beside the files of a collection, never in them, its labels manifest ([`LabelManifest`],
//! `outcome-labels.json`): outcomes given after recording (`pacl label`), which the stages that
//! train on the collection apply ([`read_dir_labelled`]); relabelling rewrites no episode file.
//!
//! Schema version 1 stored images as `foxglove.RawImage` (JSON, `rgb8`, base64 data); such
//! files are still read.
//!
//! Files are written to a temporary name beside the target and renamed, so a reader never sees
//! half a file; a truncated or foreign file fails with an error naming it.

use std::collections::BTreeMap;
use std::fs;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::episode::{
    EPISODE_SCHEMA_VERSION, Episode, EpisodeMeta, Image, Labeller, Outcome, RobotEpisode, Source, Timing,
};
use crate::foxglove;

/// The oldest schema version this build reads: version 1 differs only in its images
/// (`foxglove.RawImage`).
const OLDEST_READ_SCHEMA_VERSION: u32 = 1;

/// Errors reading or writing episode files; each names the file.
#[derive(Debug, thiserror::Error)]
pub enum EpisodeFileError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: not a readable MCAP file (truncated or foreign?): {message}")]
    Mcap { path: PathBuf, message: String },
    #[error("{path}: not a pacl episode file: {message}")]
    Format { path: PathBuf, message: String },
}

const VECTOR_SCHEMA: &str = r#"{"title":"pacl.Vector","type":"object","properties":{"data":{"type":"array","items":{"type":"number"}}},"required":["data"]}"#;

#[derive(Serialize, Deserialize)]
struct VectorMsg {
    data: Vec<f32>,
}

/// An image message of schema version 1 (`foxglove.RawImage` as JSON); only read.
#[derive(Deserialize)]
struct RawImageMsg {
    width: u32,
    height: u32,
    encoding: String,
    data: String,
}

fn mcap_err(path: &Path, e: impl std::fmt::Display) -> EpisodeFileError {
    EpisodeFileError::Mcap { path: path.to_path_buf(), message: e.to_string() }
}

fn format_err(path: &Path, message: impl Into<String>) -> EpisodeFileError {
    EpisodeFileError::Format { path: path.to_path_buf(), message: message.into() }
}

fn source_name(source: Source) -> &'static str {
    match source {
        Source::Human => "human",
        Source::Rollout => "rollout",
    }
}

/// Writes `episode` to `path` atomically (temporary file, then rename).
pub fn write_episode(path: &Path, episode: &Episode) -> Result<(), EpisodeFileError> {
    let io = |e| EpisodeFileError::Io { path: path.to_path_buf(), source: e };
    let tmp = path.with_file_name(format!(
        ".{}.tmp{}",
        path.file_name().and_then(|n| n.to_str()).unwrap_or("episode"),
        std::process::id()
    ));
    let result = (|| {
        let file = fs::File::create(&tmp).map_err(io)?;
        let mut writer = mcap::WriteOptions::new()
            .compression(None)
            .profile("pacl")
            .create(BufWriter::new(file))
            .map_err(|e| mcap_err(path, e))?;
        write_contents(&mut writer, episode).map_err(|e| mcap_err(path, e))?;
        writer.finish().map_err(|e| mcap_err(path, e))?;
        let file = writer.into_inner().into_inner().map_err(|e| io(e.into_error()))?;
        file.sync_all().map_err(io)?;
        fs::rename(&tmp, path).map_err(io)
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result
}

fn write_contents<W: std::io::Write + std::io::Seek>(
    writer: &mut mcap::Writer<W>,
    episode: &Episode,
) -> Result<(), mcap::McapError> {
    let vector = writer.add_schema("pacl.Vector", "jsonschema", VECTOR_SCHEMA.as_bytes())?;
    let mut obs_channels = Vec::new();
    for (key, dim) in &episode.obs_dims {
        let meta = BTreeMap::from([("dim".to_string(), dim.to_string())]);
        obs_channels.push((key, *dim, writer.add_channel(vector, &format!("/obs/{key}"), "json", &meta)?));
    }
    let action_meta = BTreeMap::from([("dim".to_string(), episode.action_dim.to_string())]);
    let action_channel = writer.add_channel(vector, "/action", "json", &action_meta)?;
    let mut image_channels = Vec::new();
    if !episode.images.is_empty() {
        let schema = writer.add_schema(foxglove::SCHEMA_NAME, foxglove::ENCODING, foxglove::DESCRIPTOR_SET)?;
        for camera in episode.images.keys() {
            let id =
                writer.add_channel(schema, &format!("/obs/{camera}/image"), foxglove::ENCODING, &BTreeMap::new())?;
            image_channels.push((camera, id));
        }
    }

    let dt_ns = (1e9 / episode.meta.control_hz.max(1e-9)).round() as u64;
    for t in 0..episode.len() {
        let time = t as u64 * dt_ns;
        let header = |channel_id| mcap::records::MessageHeader {
            channel_id,
            sequence: t as u32,
            log_time: time,
            publish_time: time,
        };
        for (key, dim, channel) in &obs_channels {
            let data = episode.low_dim[*key][t * dim..(t + 1) * dim].to_vec();
            let bytes = serde_json::to_vec(&VectorMsg { data }).expect("vectors serialise");
            writer.write_to_known_channel(&header(*channel), &bytes)?;
        }
        let bytes = serde_json::to_vec(&VectorMsg { data: episode.action(t).to_vec() }).expect("vectors serialise");
        writer.write_to_known_channel(&header(action_channel), &bytes)?;
        for (camera, channel) in &image_channels {
            let bytes = foxglove::encode(&episode.images[*camera][t], camera, time);
            writer.write_to_known_channel(&header(*channel), &bytes)?;
        }
    }

    let m = &episode.meta;
    let producer_key = match m.source {
        Source::Human => "profile",
        Source::Rollout => "policy_checkpoint",
    };
    let meta = BTreeMap::from([
        ("task".to_string(), m.task.clone()),
        ("source".to_string(), source_name(m.source).to_string()),
        ("seed".to_string(), m.seed.to_string()),
        ("episode_id".to_string(), m.episode_id.to_string()),
        ("control_hz".to_string(), m.control_hz.to_string()),
        // The layout written is this build's, whichever version the episode was read from.
        ("schema_version".to_string(), EPISODE_SCHEMA_VERSION.to_string()),
        ("producer".to_string(), m.producer.clone()),
        (producer_key.to_string(), m.producer.clone()),
        ("obs_dims".to_string(), serde_json::to_string(&episode.obs_dims).expect("map serialises")),
        ("action_dim".to_string(), episode.action_dim.to_string()),
    ]);
    writer.write_metadata(&mcap::records::Metadata { name: "episode".into(), metadata: meta })?;
    let mut outcome = BTreeMap::from([
        ("label".to_string(), episode.outcome.name().to_string()),
        ("length".to_string(), episode.len().to_string()),
    ]);
    if let Some(by) = episode.labelled_by {
        outcome.insert("labelled_by".into(), by.name().into());
    }
    writer.write_metadata(&mcap::records::Metadata { name: "outcome".into(), metadata: outcome })?;
    if let Some(robot) = &episode.robot {
        writer.write_metadata(&mcap::records::Metadata { name: "robot".into(), metadata: robot_record(robot) })?;
    }
    Ok(())
}

fn robot_record(r: &RobotEpisode) -> BTreeMap<String, String> {
    let mut m = BTreeMap::from([
        ("identity".to_string(), r.identity.clone()),
        ("mode".to_string(), r.mode.clone()),
        ("reason".to_string(), r.reason.clone()),
        ("aborted_attempts".to_string(), r.aborted_attempts.to_string()),
        ("chunks_sent".to_string(), r.chunks_sent.to_string()),
        ("chunks_late".to_string(), r.chunks_late.to_string()),
        ("chunks_dropped".to_string(), r.chunks_dropped.to_string()),
        ("held_steps".to_string(), r.held_steps.to_string()),
    ]);
    for (name, t) in
        [("inference_ms", r.inference_ms), ("control_period_ms", r.control_period_ms), ("jitter_ms", r.jitter_ms)]
    {
        m.insert(format!("{name}_count"), t.count.to_string());
        for (stat, value) in [("mean", t.mean), ("p99", t.p99), ("max", t.max)] {
            m.insert(format!("{name}_{stat}"), value.to_string());
        }
    }
    m
}

fn parse_robot(path: &Path, m: &BTreeMap<String, String>) -> Result<RobotEpisode, EpisodeFileError> {
    let text = |k| get(path, m, "robot", k);
    let timing = |name: &str| -> Result<Timing, EpisodeFileError> {
        let num = |stat: &str| {
            let key = format!("{name}_{stat}");
            parse_num::<f64>(path, get(path, m, "robot", &key)?, &key)
        };
        let count_key = format!("{name}_count");
        Ok(Timing {
            count: parse_num(path, get(path, m, "robot", &count_key)?, &count_key)?,
            mean: num("mean")?,
            p99: num("p99")?,
            max: num("max")?,
        })
    };
    Ok(RobotEpisode {
        identity: text("identity")?.to_string(),
        mode: text("mode")?.to_string(),
        reason: text("reason")?.to_string(),
        aborted_attempts: parse_num(path, text("aborted_attempts")?, "aborted_attempts")?,
        inference_ms: timing("inference_ms")?,
        control_period_ms: timing("control_period_ms")?,
        jitter_ms: timing("jitter_ms")?,
        chunks_sent: parse_num(path, text("chunks_sent")?, "chunks_sent")?,
        chunks_late: parse_num(path, text("chunks_late")?, "chunks_late")?,
        chunks_dropped: parse_num(path, text("chunks_dropped")?, "chunks_dropped")?,
        // Records from before `held_steps` lack it.
        held_steps: m.get("held_steps").map_or(Ok(0), |v| parse_num(path, v, "held_steps"))?,
    })
}

fn parse_labeller(path: &Path, name: &str) -> Result<Labeller, EpisodeFileError> {
    match name {
        "detector" => Ok(Labeller::Detector),
        "operator" => Ok(Labeller::Operator),
        "none" => Ok(Labeller::Nobody),
        other => Err(format_err(path, format!("unknown labeller `{other}`"))),
    }
}

/// Reads one episode file back.
pub fn read_episode(path: &Path) -> Result<Episode, EpisodeFileError> {
    let bytes = fs::read(path).map_err(|e| EpisodeFileError::Io { path: path.to_path_buf(), source: e })?;
    parse_episode(path, &bytes)
}

fn get<'a>(
    path: &Path,
    map: &'a BTreeMap<String, String>,
    record: &str,
    key: &str,
) -> Result<&'a str, EpisodeFileError> {
    map.get(key).map(String::as_str).ok_or_else(|| format_err(path, format!("metadata `{record}` lacks `{key}`")))
}

fn parse_num<T: std::str::FromStr>(path: &Path, value: &str, key: &str) -> Result<T, EpisodeFileError> {
    value.parse().map_err(|_| format_err(path, format!("metadata `{key}` = `{value}` is not a number")))
}

fn parse_episode(path: &Path, bytes: &[u8]) -> Result<Episode, EpisodeFileError> {
    // Metadata first, from the records themselves (the summary is optional in MCAP).
    let mut records: BTreeMap<String, BTreeMap<String, String>> = BTreeMap::new();
    let reader = mcap::read::LinearReader::new(bytes).map_err(|e| mcap_err(path, e))?;
    for record in reader {
        if let mcap::records::Record::Metadata(m) = record.map_err(|e| mcap_err(path, e))? {
            records.insert(m.name, m.metadata);
        }
    }
    let episode_meta = records.get("episode").ok_or_else(|| format_err(path, "no `episode` metadata record"))?;
    let outcome_meta = records.get("outcome").ok_or_else(|| format_err(path, "no `outcome` metadata record"))?;
    let e = |k| get(path, episode_meta, "episode", k);
    let source = match e("source")? {
        "human" => Source::Human,
        "rollout" => Source::Rollout,
        other => return Err(format_err(path, format!("unknown source `{other}`"))),
    };
    let schema_version: u32 = parse_num(path, e("schema_version")?, "schema_version")?;
    if !(OLDEST_READ_SCHEMA_VERSION..=EPISODE_SCHEMA_VERSION).contains(&schema_version) {
        return Err(format_err(
            path,
            format!(
                "schema version {schema_version}, this build reads {OLDEST_READ_SCHEMA_VERSION} to \
                 {EPISODE_SCHEMA_VERSION}"
            ),
        ));
    }
    let meta = EpisodeMeta {
        task: e("task")?.to_string(),
        source,
        seed: parse_num(path, e("seed")?, "seed")?,
        episode_id: parse_num(path, e("episode_id")?, "episode_id")?,
        control_hz: parse_num(path, e("control_hz")?, "control_hz")?,
        schema_version,
        producer: e("producer")?.to_string(),
    };
    let obs_dims: BTreeMap<String, usize> =
        serde_json::from_str(e("obs_dims")?).map_err(|err| format_err(path, format!("metadata `obs_dims`: {err}")))?;
    let action_dim: usize = parse_num(path, e("action_dim")?, "action_dim")?;
    let outcome = match get(path, outcome_meta, "outcome", "label")? {
        "success" => Outcome::Success,
        "failure" => Outcome::Failure,
        "unknown" => Outcome::Unknown,
        other => return Err(format_err(path, format!("unknown outcome label `{other}`"))),
    };
    let labelled_by = outcome_meta.get("labelled_by").map(|by| parse_labeller(path, by)).transpose()?;
    let robot = records.get("robot").map(|m| parse_robot(path, m)).transpose()?;
    let length: usize = parse_num(path, get(path, outcome_meta, "outcome", "length")?, "length")?;

    let mut episode = Episode {
        meta,
        outcome,
        obs_dims: obs_dims.clone(),
        low_dim: BTreeMap::new(),
        images: BTreeMap::new(),
        action_dim,
        actions: Vec::with_capacity(length * action_dim),
        labelled_by,
        robot,
    };
    let stream = mcap::MessageStream::new(bytes).map_err(|e| mcap_err(path, e))?;
    for message in stream {
        let message = message.map_err(|e| mcap_err(path, e))?;
        let topic = message.channel.topic.as_str();
        if let Some(camera) = topic.strip_prefix("/obs/").and_then(|t| t.strip_suffix("/image")) {
            let image = match message.channel.schema.as_deref().map(|s| s.name.as_str()) {
                Some(foxglove::SCHEMA_NAME) => {
                    foxglove::decode(&message.data).map_err(|err| format_err(path, format!("{topic}: {err}")))?
                }
                Some("foxglove.RawImage") if schema_version == 1 => raw_image(path, topic, &message.data)?,
                other => {
                    return Err(format_err(
                        path,
                        format!("{topic}: image schema {other:?} in schema version {schema_version}"),
                    ));
                }
            };
            episode.images.entry(camera.to_string()).or_default().push(image);
            continue;
        }
        let msg: VectorMsg =
            serde_json::from_slice(&message.data).map_err(|err| format_err(path, format!("{topic}: {err}")))?;
        if topic == "/action" {
            if msg.data.len() != action_dim {
                return Err(format_err(path, format!("/action message of length {}", msg.data.len())));
            }
            episode.actions.extend_from_slice(&msg.data);
        } else if let Some(key) = topic.strip_prefix("/obs/") {
            let dim = *obs_dims.get(key).ok_or_else(|| format_err(path, format!("unexpected channel {topic}")))?;
            if msg.data.len() != dim {
                return Err(format_err(path, format!("{topic} message of length {}, expected {dim}", msg.data.len())));
            }
            episode.low_dim.entry(key.to_string()).or_default().extend_from_slice(&msg.data);
        }
    }
    if episode.len() != length {
        return Err(format_err(path, format!("{} actions, the outcome record says {length}", episode.len())));
    }
    for (key, dim) in &obs_dims {
        let got = episode.low_dim.get(key).map_or(0, Vec::len);
        if got != length * dim {
            return Err(format_err(path, format!("/obs/{key} has {} values, expected {}", got, length * dim)));
        }
    }
    Ok(episode)
}

/// Reads every `*.mcap` file of a directory, in file-name order.
pub fn read_dir(dir: &Path) -> Result<Vec<Episode>, EpisodeFileError> {
    let io = |e| EpisodeFileError::Io { path: dir.to_path_buf(), source: e };
    let mut paths: Vec<PathBuf> = fs::read_dir(dir)
        .map_err(io)?
        .filter_map(Result::ok)
        .map(|entry| entry.path())
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    paths.sort();
    paths.iter().map(|p| read_episode(p)).collect()
}

/// The labels manifest's file name, in the directory of a collection's episode files.
pub const LABEL_MANIFEST: &str = "outcome-labels.json";

/// Outcomes given to a collection's episodes after they were recorded (`pacl label`), by
/// episode id: the file beside the episode files, which it never rewrites.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LabelManifest {
    pub labels: BTreeMap<u64, EpisodeLabel>,
}

/// One episode's label in a [`LabelManifest`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeLabel {
    /// The episode's seed, checked when the label is applied (a label for another episode is
    /// an error, not a silent relabel).
    pub seed: u64,
    pub outcome: Outcome,
    pub labelled_by: Labeller,
}

impl LabelManifest {
    /// The manifest of the episode files in `dir`, if it has one.
    pub fn read(dir: &Path) -> Result<Option<LabelManifest>, EpisodeFileError> {
        let path = dir.join(LABEL_MANIFEST);
        match fs::read_to_string(&path) {
            Ok(text) => serde_json::from_str(&text).map(Some).map_err(|e| format_err(&path, e.to_string())),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(source) => Err(EpisodeFileError::Io { path, source }),
        }
    }

    /// Writes the manifest beside the episode files in `dir` (atomically).
    pub fn write(&self, dir: &Path) -> Result<(), EpisodeFileError> {
        let path = dir.join(LABEL_MANIFEST);
        let text = serde_json::to_string_pretty(self).expect("labels serialise") + "\n";
        let tmp = dir.join(format!(".{LABEL_MANIFEST}.tmp{}", std::process::id()));
        let io = |source| EpisodeFileError::Io { path: path.clone(), source };
        fs::write(&tmp, text).map_err(io)?;
        fs::rename(&tmp, &path).map_err(io)
    }

    /// Gives each labelled episode of `episodes` its label; a label whose episode is not
    /// among them, or has another seed, is an error naming the manifest.
    pub fn apply(&self, dir: &Path, episodes: &mut [Episode]) -> Result<(), EpisodeFileError> {
        let path = dir.join(LABEL_MANIFEST);
        for (id, label) in &self.labels {
            let episode = episodes.iter_mut().find(|e| e.meta.episode_id == *id).ok_or_else(|| {
                format_err(&path, format!("a label for episode {id}, which is not in {}", dir.display()))
            })?;
            if episode.meta.seed != label.seed {
                return Err(format_err(
                    &path,
                    format!(
                        "the label of episode {id} is for seed {}, the episode has seed {}",
                        label.seed, episode.meta.seed
                    ),
                ));
            }
            episode.outcome = label.outcome;
            episode.labelled_by = Some(label.labelled_by);
        }
        Ok(())
    }
}

/// [`read_dir`] with the directory's labels manifest applied, if it has one.
pub fn read_dir_labelled(dir: &Path) -> Result<Vec<Episode>, EpisodeFileError> {
    let mut episodes = read_dir(dir)?;
    if let Some(manifest) = LabelManifest::read(dir)? {
        manifest.apply(dir, &mut episodes)?;
    }
    Ok(episodes)
}

/// The conventional file name of an episode in a collection.
pub fn episode_file_name(episode: &Episode) -> String {
    format!("{}_{}_{:05}.mcap", episode.meta.task, source_name(episode.meta.source), episode.meta.episode_id)
}

/// An image of schema version 1: `foxglove.RawImage` JSON with `rgb8` base64 data.
fn raw_image(path: &Path, topic: &str, bytes: &[u8]) -> Result<Image, EpisodeFileError> {
    let msg: RawImageMsg = serde_json::from_slice(bytes).map_err(|err| format_err(path, format!("{topic}: {err}")))?;
    if msg.encoding != "rgb8" {
        return Err(format_err(path, format!("{topic}: encoding `{}`, expected `rgb8`", msg.encoding)));
    }
    let rgb = base64_decode(&msg.data).ok_or_else(|| format_err(path, format!("{topic}: bad base64")))?;
    if rgb.len() != (msg.width * msg.height * 3) as usize {
        return Err(format_err(path, format!("{topic}: image size does not match its data")));
    }
    Ok(Image { width: msg.width, height: msg.height, rgb })
}

fn base64_decode(text: &str) -> Option<Vec<u8>> {
    let mut out = Vec::with_capacity(text.len() / 4 * 3);
    let bytes = text.as_bytes();
    if !bytes.len().is_multiple_of(4) {
        return None;
    }
    for chunk in bytes.chunks(4) {
        let mut n = 0u32;
        let mut pad = 0;
        for &c in chunk {
            let v = match c {
                b'A'..=b'Z' => c - b'A',
                b'a'..=b'z' => c - b'a' + 26,
                b'0'..=b'9' => c - b'0' + 52,
                b'+' => 62,
                b'/' => 63,
                b'=' => {
                    pad += 1;
                    0
                }
                _ => return None,
            };
            n = n << 6 | v as u32;
        }
        let full = [(n >> 16) as u8, (n >> 8) as u8, n as u8];
        out.extend_from_slice(&full[..3 - pad.min(2)]);
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn robot_episode() -> Episode {
        let meta = EpisodeMeta {
            task: "pick_cup".into(),
            source: Source::Rollout,
            seed: 41,
            episode_id: 2,
            control_hz: 20.0,
            schema_version: EPISODE_SCHEMA_VERSION,
            producer: "posttrain:0123456789abcdef".into(),
        };
        let mut first = crate::episode::Observation::default();
        first.low_dim.insert("robot0_eef_pos".into(), vec![0.1, 0.2, 0.3]);
        let mut ep = Episode::new(meta, 7, &first);
        for t in 0..3 {
            ep.push(&first, &[t as f32 * 0.1; 7]);
        }
        ep.outcome = Outcome::Unknown;
        ep.labelled_by = Some(Labeller::Nobody);
        let timing = |mean| Timing { count: 3, mean, p99: 2.0 * mean, max: 3.0 * mean };
        ep.robot = Some(RobotEpisode {
            identity: "fr3-lab-1".into(),
            mode: "sync".into(),
            reason: "stopped: operator".into(),
            aborted_attempts: 1,
            inference_ms: timing(31.25),
            control_period_ms: timing(50.5),
            jitter_ms: timing(0.75),
            chunks_sent: 3,
            chunks_late: 1,
            chunks_dropped: 0,
            held_steps: 2,
        });
        ep
    }

    fn temp_dir(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("pacl-episode-file-{name}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(&dir).unwrap();
        dir
    }

    /// A robot episode's metadata (identity, checkpoint, timing, labeller, unknown outcome)
    /// comes back as it was written.
    #[test]
    fn robot_metadata_round_trips() {
        let dir = temp_dir("robot");
        let ep = robot_episode();
        let path = dir.join(episode_file_name(&ep));
        write_episode(&path, &ep).unwrap();
        assert_eq!(read_episode(&path).unwrap(), ep);
        fs::remove_dir_all(&dir).unwrap();
    }

    /// A manifest relabels on reading and leaves the file alone; a label of another seed is an
    /// error naming the manifest.
    #[test]
    fn a_labels_manifest_relabels_without_rewriting_the_file() {
        let dir = temp_dir("manifest");
        let ep = robot_episode();
        let path = dir.join(episode_file_name(&ep));
        write_episode(&path, &ep).unwrap();
        let bytes = fs::read(&path).unwrap();
        let label = EpisodeLabel { seed: 41, outcome: Outcome::Success, labelled_by: Labeller::Operator };
        LabelManifest { labels: BTreeMap::from([(2, label.clone())]) }.write(&dir).unwrap();
        let read = read_dir_labelled(&dir).unwrap();
        assert_eq!((read[0].outcome, read[0].labelled_by), (Outcome::Success, Some(Labeller::Operator)));
        assert_eq!(read_dir(&dir).unwrap()[0].outcome, Outcome::Unknown, "the file keeps its outcome");
        assert_eq!(fs::read(&path).unwrap(), bytes);
        let wrong = EpisodeLabel { seed: 40, ..label };
        LabelManifest { labels: BTreeMap::from([(2, wrong)]) }.write(&dir).unwrap();
        let err = read_dir_labelled(&dir).unwrap_err().to_string();
        assert!(err.contains(LABEL_MANIFEST) && err.contains("seed 40"), "{err}");
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn base64_decodes_all_paddings() {
        assert_eq!(base64_decode("TWFu").unwrap(), b"Man");
        assert_eq!(base64_decode("TWE=").unwrap(), b"Ma");
        assert_eq!(base64_decode("TQ==").unwrap(), b"M");
        assert_eq!(base64_decode("").unwrap(), b"");
        assert_eq!(base64_decode("TWF"), None);
        assert_eq!(base64_decode("TW!u"), None);
    }
}
