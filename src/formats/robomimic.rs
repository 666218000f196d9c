//! robomimic's HDF5 dataset layout, in and out; the only module that touches the HDF5 crate
//! (`hdf5-metno`, HDF5 built from its bundled C source: cargo feature `hdf5`).
//!
//! The layout (robomimic's `docs/datasets/overview`):
//! - `data` (attributes `env_args`: JSON with `env_name`, `type`, `env_kwargs`; `total`: frames)
//!   with one group `data/demo_<i>` per demonstration (attribute `num_samples` = `T`): `actions`
//!   `[T, A]`, `rewards` `[T]`, `dones` `[T]`, `states` `[T, S]` (simulator states), `obs/<key>`
//!   (`[T, D]` low-dim, or `[T, H, W, 3]` uint8 for `<camera>_image`), `next_obs/<key>`;
//! - `mask/<filter>`: a list of demo names (`train`, `valid`, `mh`'s `better / okay / worse`).
//!
//! What pacl adds, so that its own export comes back as it was: a `pacl_meta` JSON attribute on
//! each demo (its [`EpisodeMeta`] and outcome), and `mask/success` / `mask/failure`. Files
//! without them (robomimic's own) import as successful human demonstrations, `seed` = the demo's
//! number. `states` are read only to check their length: pacl resets from seeds (docs/formats.md).

use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::path::Path;
use std::str::FromStr;

use hdf5::types::{FixedAscii, TypeDescriptor, VarLenAscii, VarLenUnicode};
use serde::{Deserialize, Serialize};

use super::{FormatError, States, Summary, bad, robosuite_env, task_of, temp_beside};
use crate::episode::{EPISODE_SCHEMA_VERSION, Episode, EpisodeMeta, Image, Labeller, Outcome, Source};

/// robomimic's `EnvType.ROBOSUITE_TYPE`.
const ROBOSUITE_TYPE: u32 = 1;

/// The operator groups of robomimic's `mh` datasets, in skill order; a demo listed in one of
/// them takes its name as its producer.
const OPERATOR_GROUPS: [&str; 3] = ["better", "okay", "worse"];

/// What pacl writes beside each demo so that its export imports as it was.
#[derive(Debug, Serialize, Deserialize)]
struct PaclMeta {
    meta: EpisodeMeta,
    outcome: Outcome,
    /// Who decided the outcome (absent in files written before it was kept).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    labelled_by: Option<Labeller>,
}

fn h5<'a>(path: &'a Path, part: &str) -> impl Fn(hdf5::Error) -> FormatError + use<'a> {
    let part = part.to_string();
    move |e| bad(path, part.clone(), e.to_string())
}

fn open(path: &Path) -> Result<hdf5::File, FormatError> {
    if let Err(e) = fs::metadata(path) {
        return Err(FormatError::Io { path: path.to_path_buf(), source: e });
    }
    hdf5::File::open(path).map_err(|e| bad(path, "file", format!("not a readable HDF5 file (truncated?): {e}")))
}

/// A string attribute or scalar, whichever string type h5py or pacl wrote.
fn read_string_attr(path: &Path, loc: &hdf5::Location, name: &str, part: &str) -> Result<String, FormatError> {
    let attr = loc.attr(name).map_err(|_| bad(path, part, format!("no attribute `{name}`")))?;
    let err = h5(path, part);
    match attr.dtype().and_then(|t| t.to_descriptor()).map_err(&err)? {
        TypeDescriptor::VarLenUnicode => Ok(attr.read_scalar::<VarLenUnicode>().map_err(&err)?.as_str().to_string()),
        TypeDescriptor::VarLenAscii => Ok(attr.read_scalar::<VarLenAscii>().map_err(&err)?.as_str().to_string()),
        TypeDescriptor::FixedAscii(_) | TypeDescriptor::FixedUnicode(_) => {
            Ok(attr.read_scalar::<FixedAscii<65536>>().map_err(&err)?.as_str().to_string())
        }
        other => Err(bad(path, part, format!("attribute `{name}` is {other:?}, not a string"))),
    }
}

/// The demo names a `mask/<filter>` dataset lists.
fn read_names(path: &Path, ds: &hdf5::Dataset, part: &str) -> Result<Vec<String>, FormatError> {
    let err = h5(path, part);
    let names: Vec<String> = match ds.dtype().and_then(|t| t.to_descriptor()).map_err(&err)? {
        TypeDescriptor::VarLenUnicode => {
            ds.read_raw::<VarLenUnicode>().map_err(&err)?.iter().map(|s| s.as_str().to_string()).collect()
        }
        TypeDescriptor::VarLenAscii => {
            ds.read_raw::<VarLenAscii>().map_err(&err)?.iter().map(|s| s.as_str().to_string()).collect()
        }
        TypeDescriptor::FixedAscii(_) | TypeDescriptor::FixedUnicode(_) => {
            ds.read_raw::<FixedAscii<256>>().map_err(&err)?.iter().map(|s| s.as_str().to_string()).collect()
        }
        other => return Err(bad(path, part, format!("a list of demo names, found {other:?}"))),
    };
    Ok(names)
}

/// The demos of `data`, in robomimic's order (by number).
fn demo_names(path: &Path, data: &hdf5::Group) -> Result<Vec<String>, FormatError> {
    let mut names: Vec<(u64, String)> = data
        .member_names()
        .map_err(h5(path, "data"))?
        .into_iter()
        .filter_map(|n| n.strip_prefix("demo_").and_then(|i| i.parse().ok()).map(|i| (i, n.clone())))
        .collect();
    names.sort();
    Ok(names.into_iter().map(|(_, n)| n).collect())
}

/// Every `mask/<filter>` of a file: the demo names it lists.
type Masks = BTreeMap<String, BTreeSet<String>>;

/// The demos `filter` selects (all of them without one), and every mask of the file.
fn select(path: &Path, file: &hdf5::File, filter: Option<&str>) -> Result<(Vec<String>, Masks), FormatError> {
    let data = file.group("data").map_err(|_| bad(path, "data", "no `data` group (not a robomimic dataset)"))?;
    let all = demo_names(path, &data)?;
    let mut masks = BTreeMap::new();
    if let Ok(mask) = file.group("mask") {
        for name in mask.member_names().map_err(h5(path, "mask"))? {
            let part = format!("mask/{name}");
            let ds = mask.dataset(&name).map_err(h5(path, &part))?;
            masks.insert(name, read_names(path, &ds, &part)?.into_iter().collect::<BTreeSet<_>>());
        }
    }
    let selected = match filter {
        None => all,
        Some(filter) => {
            let listed = masks.get(filter).ok_or_else(|| {
                let known: Vec<&str> = masks.keys().map(String::as_str).collect();
                bad(path, format!("mask/{filter}"), format!("no such filter (the file has: {})", known.join(", ")))
            })?;
            for name in listed {
                if !all.contains(name) {
                    return Err(bad(path, format!("mask/{filter}"), format!("lists `{name}`, which `data` lacks")));
                }
            }
            all.into_iter().filter(|n| listed.contains(n)).collect()
        }
    };
    Ok((selected, masks))
}

#[derive(Deserialize)]
struct EnvArgs {
    env_name: String,
    #[serde(default)]
    env_kwargs: serde_json::Map<String, serde_json::Value>,
}

fn env_args(path: &Path, file: &hdf5::File) -> Result<EnvArgs, FormatError> {
    let data = file.group("data").map_err(|_| bad(path, "data", "no `data` group (not a robomimic dataset)"))?;
    let text = read_string_attr(path, &data, "env_args", "data")?;
    serde_json::from_str(&text).map_err(|e| bad(path, "data/env_args", format!("not robomimic's env_args JSON: {e}")))
}

/// The task, observation keys and demo count of a file (for `pacl check`).
pub fn inspect(path: &Path, filter: Option<&str>) -> Result<Summary, FormatError> {
    let file = open(path)?;
    let args = env_args(path, &file)?;
    let (selected, _) = select(path, &file, filter)?;
    let mut obs_keys = Vec::new();
    if let Some(first) = selected.first() {
        let part = format!("data/{first}/obs");
        let obs = file.group(&part).map_err(|_| bad(path, &part, "missing"))?;
        obs_keys = obs
            .member_names()
            .map_err(h5(path, &part))?
            .into_iter()
            .filter(|k| !k.ends_with("_image") && !k.ends_with("_depth"))
            .collect();
    }
    Ok(Summary { task: task_of(&args.env_name), task_name: Some(args.env_name), obs_keys, episodes: selected.len() })
}

/// The recorded initial state of each demo of `path` that `filter` selects, in the order
/// [`read`] gives them: `states[0]` (robosuite's flattened MuJoCo state) and the demo's
/// `model_file` attribute (its MJCF; empty when the file has none). A file of pacl's own export,
/// whose `states` are pacl's simulator's (`pacl_states` in `env_args`), is refused: robosuite
/// cannot restore them.
pub fn recorded_starts(path: &Path, filter: Option<&str>) -> Result<Vec<crate::episode::RecordedStart>, FormatError> {
    let file = open(path)?;
    let data = file.group("data").map_err(|_| bad(path, "data", "no `data` group (not a robomimic dataset)"))?;
    let text = read_string_attr(path, &data, "env_args", "data")?;
    let raw: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| bad(path, "data/env_args", format!("not robomimic's env_args JSON: {e}")))?;
    if raw.get("pacl_states").is_some() {
        return Err(bad(
            path,
            "data/env_args",
            "its `states` are pacl's own simulator's (`pacl_states`: a pacl export), which robosuite cannot restore",
        ));
    }
    let (selected, _) = select(path, &file, filter)?;
    let mut out = Vec::with_capacity(selected.len());
    for name in &selected {
        let part = format!("data/{name}/states");
        let ds = file.dataset(&part).map_err(|_| bad(path, &part, "missing: the demo has no recorded states"))?;
        let shape = ds.shape();
        if shape.len() != 2 || shape[0] == 0 {
            return Err(bad(path, &part, format!("shape {shape:?}, expected [T, state_dim] with T > 0")));
        }
        let values = ds.read_raw::<f64>().map_err(h5(path, &part))?;
        let demo = file.group(&format!("data/{name}")).map_err(h5(path, &part))?;
        let model = match demo.attr("model_file") {
            Ok(_) => read_string_attr(path, &demo, "model_file", &format!("data/{name}"))?,
            Err(_) => String::new(),
        };
        out.push(crate::episode::RecordedStart { state: values[..shape[1]].to_vec(), model });
    }
    Ok(out)
}

/// A `[T, ...]` float dataset as `f32` values and its shape.
fn read_floats(
    path: &Path,
    group: &hdf5::Group,
    name: &str,
    part: &str,
) -> Result<(Vec<f32>, Vec<usize>), FormatError> {
    let ds = group.dataset(name).map_err(|_| bad(path, part, "missing"))?;
    let shape = ds.shape();
    let values = ds.read_raw::<f32>().map_err(h5(path, part))?;
    Ok((values, shape))
}

/// Reads the demos of `path` that `filter` selects as episodes of the task its `env_args` names.
pub fn read(path: &Path, filter: Option<&str>) -> Result<Vec<Episode>, FormatError> {
    let file = open(path)?;
    let args = env_args(path, &file)?;
    let task = task_of(&args.env_name)
        .ok_or_else(|| bad(path, "data/env_args", format!("env_name `{}` is not a task pacl knows", args.env_name)))?;
    let task_name = task.name().to_string();
    let control_hz = args.env_kwargs.get("control_freq").and_then(|v| v.as_f64()).unwrap_or(20.0);
    let (selected, masks) = select(path, &file, filter)?;
    let mut episodes = Vec::with_capacity(selected.len());
    for (index, name) in selected.iter().enumerate() {
        let part = format!("data/{name}");
        let demo = file.group(&part).map_err(h5(path, &part))?;
        let actions_part = format!("{part}/actions");
        let (actions, shape) = read_floats(path, &demo, "actions", &actions_part)?;
        if shape.len() != 2 {
            return Err(bad(path, actions_part, format!("shape {shape:?}, expected [T, action_dim]")));
        }
        let (len, action_dim) = (shape[0], shape[1]);
        let check_len = |part: &str, got: usize| {
            if got == len { Ok(()) } else { Err(bad(path, part, format!("{got} steps, `actions` has {len}"))) }
        };
        if let Ok(n) = demo.attr("num_samples").and_then(|a| a.read_scalar::<u64>()) {
            check_len(&format!("{part}/num_samples"), n as usize)?;
        }
        let mut rewards = None;
        for (key, slot) in [("rewards", Some(&mut rewards)), ("dones", None), ("states", None)] {
            if demo.link_exists(key) {
                let key_part = format!("{part}/{key}");
                let ds = demo.dataset(key).map_err(h5(path, &key_part))?;
                check_len(&key_part, ds.shape().first().copied().unwrap_or(0))?;
                if let Some(slot) = slot {
                    *slot = Some(ds.read_raw::<f32>().map_err(h5(path, &key_part))?);
                }
            }
        }
        let obs_part = format!("{part}/obs");
        let obs = demo.group("obs").map_err(|_| bad(path, &obs_part, "missing"))?;
        let mut obs_dims = BTreeMap::new();
        let mut low_dim = BTreeMap::new();
        let mut images = BTreeMap::new();
        for key in obs.member_names().map_err(h5(path, &obs_part))? {
            let key_part = format!("{obs_part}/{key}");
            let ds = obs.dataset(&key).map_err(h5(path, &key_part))?;
            let shape = ds.shape();
            check_len(&key_part, shape.first().copied().unwrap_or(0))?;
            match (key.strip_suffix("_image"), shape.as_slice()) {
                (Some(camera), &[_, height, width, 3]) => {
                    let bytes = ds.read_raw::<u8>().map_err(h5(path, &key_part))?;
                    let frame = height * width * 3;
                    let frames = bytes
                        .chunks(frame.max(1))
                        .map(|rgb| Image { width: width as u32, height: height as u32, rgb: rgb.to_vec() })
                        .collect();
                    images.insert(camera.to_string(), frames);
                }
                (None, &[_]) | (None, &[_, _]) => {
                    let dim = shape.get(1).copied().unwrap_or(1);
                    obs_dims.insert(key.clone(), dim);
                    low_dim.insert(key, ds.read_raw::<f32>().map_err(h5(path, &key_part))?);
                }
                _ => {
                    return Err(bad(
                        path,
                        key_part,
                        format!("shape {shape:?} is neither low-dim [T, D] nor an image `<camera>_image` [T, H, W, 3]"),
                    ));
                }
            }
        }
        let (meta, outcome, labelled_by) =
            if demo.attr_names().map_err(h5(path, &part))?.iter().any(|a| a == "pacl_meta") {
                let text = read_string_attr(path, &demo, "pacl_meta", &part)?;
                let PaclMeta { meta, outcome, labelled_by } = serde_json::from_str(&text)
                    .map_err(|e| bad(path, format!("{part}/pacl_meta"), format!("not pacl's metadata: {e}")))?;
                (meta, outcome, labelled_by)
            } else {
                let producer = OPERATOR_GROUPS
                    .iter()
                    .find(|g| masks.get(**g).is_some_and(|m| m.contains(name)))
                    .copied()
                    .unwrap_or("robomimic");
                let seed = name.strip_prefix("demo_").and_then(|i| i.parse().ok()).unwrap_or(index as u64);
                let meta = EpisodeMeta {
                    task: task_name.clone(),
                    source: Source::Human,
                    seed,
                    episode_id: index as u64,
                    control_hz,
                    schema_version: EPISODE_SCHEMA_VERSION,
                    producer: producer.to_string(),
                };
                // robomimic's rewards are the task's success check per step: a demo that ends
                // unsuccessful says so with a zero last reward; without rewards, a human demo.
                let failed = masks.get("failure").is_some_and(|m| m.contains(name))
                    || rewards.as_ref().and_then(|r| r.last()).is_some_and(|&r| r <= 0.0);
                let outcome = if failed { Outcome::Failure } else { Outcome::Success };
                (meta, outcome, None)
            };
        if meta.task != task_name {
            return Err(bad(
                path,
                format!("{part}/pacl_meta"),
                format!("task `{}`, env_args says {}", meta.task, args.env_name),
            ));
        }
        episodes.push(Episode {
            meta,
            outcome,
            obs_dims,
            low_dim,
            images,
            action_dim,
            actions,
            labelled_by,
            robot: None,
        });
    }
    Ok(episodes)
}

fn write_f64(group: &hdf5::Group, name: &str, shape: &[usize], values: impl Iterator<Item = f64>) -> hdf5::Result<()> {
    let data: Vec<f64> = values.collect();
    group.new_dataset::<f64>().shape(shape.to_vec()).create(name)?.write_raw(&data)
}

fn write_names(group: &hdf5::Group, name: &str, names: &[String]) -> hdf5::Result<()> {
    let data = names
        .iter()
        .map(|n| FixedAscii::<32>::from_ascii(n.as_bytes()).map_err(|e| hdf5::Error::from(e.to_string())))
        .collect::<hdf5::Result<Vec<_>>>()?;
    group.new_dataset::<FixedAscii<32>>().shape([data.len()]).create(name)?.write_raw(&data)
}

fn write_string_attr(loc: &hdf5::Location, name: &str, value: &str) -> hdf5::Result<()> {
    let value = VarLenUnicode::from_str(value).map_err(|e| hdf5::Error::from(e.to_string()))?;
    loc.new_attr::<VarLenUnicode>().create(name)?.write_scalar(&value)
}

/// Writes `episodes` (each with pacl's simulator states, `states[i]`) to `path` in robomimic's
/// layout, atomically: a temporary file beside it, then renamed.
pub fn write(path: &Path, episodes: &[Episode], states: &[States]) -> Result<(), FormatError> {
    assert_eq!(episodes.len(), states.len(), "one state array per episode");
    let tmp = temp_beside(path);
    let result = write_to(&tmp, episodes, states)
        .map_err(|e| bad(path, "write", e.to_string()))
        .and_then(|()| fs::rename(&tmp, path).map_err(super::io_err(path)));
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result
}

fn write_to(tmp: &Path, episodes: &[Episode], states: &[States]) -> hdf5::Result<()> {
    let file = hdf5::File::create(tmp)?;
    let data = file.create_group("data")?;
    let task = episodes.first().map(|e| e.meta.task.clone()).unwrap_or_default();
    let env_name = task_of(&task).as_ref().and_then(robosuite_env).unwrap_or(&task);
    let control_hz = episodes.first().map_or(20.0, |e| e.meta.control_hz);
    let env_args = serde_json::json!({
        "env_name": env_name,
        "type": ROBOSUITE_TYPE,
        "env_kwargs": { "robots": ["Panda"], "control_freq": control_hz },
        "pacl_states": "pacl's simulator states (time, qpos, qvel), not robosuite's",
    });
    write_string_attr(&data, "env_args", &env_args.to_string())?;
    let total: u64 = episodes.iter().map(|e| e.len() as u64).sum();
    data.new_attr::<u64>().create("total")?.write_scalar(&total)?;
    let mut masks: BTreeMap<&str, Vec<String>> = BTreeMap::from([("success", vec![]), ("failure", vec![])]);
    for (i, (episode, states)) in episodes.iter().zip(states).enumerate() {
        if episode.meta.task != task {
            return Err(format!("episode {} is of task `{}`, the file's is `{task}`", i, episode.meta.task).into());
        }
        let name = format!("demo_{i}");
        let demo = data.create_group(&name)?;
        let len = episode.len();
        demo.new_attr::<u64>().create("num_samples")?.write_scalar(&(len as u64))?;
        let meta = PaclMeta { meta: episode.meta.clone(), outcome: episode.outcome, labelled_by: episode.labelled_by };
        write_string_attr(&demo, "pacl_meta", &serde_json::to_string(&meta).expect("metadata serialises"))?;
        write_f64(&demo, "actions", &[len, episode.action_dim], episode.actions.iter().map(|&v| v as f64))?;
        let reward = episode.terminal_reward() as f64;
        write_f64(&demo, "rewards", &[len], (0..len).map(|t| if t + 1 == len { reward } else { 0.0 }))?;
        let dones: Vec<i64> = (0..len).map(|t| i64::from(t + 1 == len)).collect();
        demo.new_dataset::<i64>().shape([len]).create("dones")?.write_raw(&dones)?;
        if states.values.len() != len * states.dim {
            return Err(
                format!("episode {i}: {} state values for {len} steps of {}", states.values.len(), states.dim).into()
            );
        }
        write_f64(&demo, "states", &[len, states.dim], states.values.iter().copied())?;
        let obs = demo.create_group("obs")?;
        let next_obs = demo.create_group("next_obs")?;
        for (key, &dim) in &episode.obs_dims {
            let values = &episode.low_dim[key];
            write_f64(&obs, key, &[len, dim], values.iter().map(|&v| v as f64))?;
            // The observation after each step: the next step's, the last one repeated (the
            // episode file does not keep the observation after the last action).
            let next = (0..len).flat_map(|t| values[(t + 1).min(len - 1) * dim..][..dim].iter().map(|&v| v as f64));
            write_f64(&next_obs, key, &[len, dim], next)?;
        }
        for (camera, frames) in &episode.images {
            let (h, w) = frames.first().map_or((0, 0), |f| (f.height as usize, f.width as usize));
            let bytes: Vec<u8> = frames.iter().flat_map(|f| f.rgb.iter().copied()).collect();
            obs.new_dataset::<u8>()
                .shape([len, h, w, 3])
                .create(format!("{camera}_image").as_str())?
                .write_raw(&bytes)?;
        }
        // An `unknown` outcome (an operator's stop) is in neither mask; pacl_meta keeps it.
        let outcome = match episode.outcome {
            Outcome::Success => Some("success"),
            Outcome::Failure => Some("failure"),
            Outcome::Unknown => None,
        };
        if let Some(outcome) = outcome {
            masks.get_mut(outcome).expect("both outcomes").push(name.clone());
        }
        if episode.meta.source == Source::Human && OPERATOR_GROUPS.contains(&episode.meta.producer.as_str()) {
            masks.entry(episode.meta.producer.as_str()).or_default().push(name);
        }
    }
    let mask = file.create_group("mask")?;
    for (name, demos) in &masks {
        write_names(&mask, name, demos)?;
    }
    file.flush()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::formats::test_support::{fixture, fixture_value, scratch, synthetic_episodes};

    fn states_of(episodes: &[Episode]) -> Vec<States> {
        episodes.iter().map(|e| States { dim: 3, values: (0..e.len() * 3).map(|i| i as f64 * 0.1).collect() }).collect()
    }

    #[test]
    fn pacl_to_hdf5_to_pacl_keeps_every_value() {
        let dir = scratch("robomimic-round-trip");
        let path = dir.join("out.hdf5");
        let episodes = synthetic_episodes();
        write(&path, &episodes, &states_of(&episodes)).unwrap();
        assert_eq!(read(&path, None).unwrap(), episodes);
        // pacl's own masks: outcomes, and the operator group of human episodes.
        let success = read(&path, Some("success")).unwrap();
        assert_eq!(success.iter().map(|e| e.meta.episode_id).collect::<Vec<_>>(), [10, 12]);
        assert_eq!(read(&path, Some("failure")).unwrap(), [episodes[1].clone()]);
        assert_eq!(read(&path, Some("better")).unwrap(), [episodes[0].clone()]);
        let summary = inspect(&path, None).unwrap();
        assert_eq!((summary.task, summary.task_name.as_deref()), (Some(crate::config::Task::Lift), Some("Lift")));
        assert_eq!(summary.episodes, 3);
        assert_eq!(fs::read_dir(&dir).unwrap().count(), 1, "no temporary file is left");
    }

    #[test]
    fn images_round_trip() {
        let dir = scratch("robomimic-images");
        let path = dir.join("out.hdf5");
        let mut episodes = synthetic_episodes();
        for e in &mut episodes {
            let frames =
                (0..e.len()).map(|t| Image { width: 3, height: 2, rgb: (0..18).map(|b| (b * 7 + t) as u8).collect() });
            e.images.insert("agentview".into(), frames.collect());
        }
        write(&path, &episodes, &states_of(&episodes)).unwrap();
        assert_eq!(read(&path, None).unwrap(), episodes);
    }

    #[test]
    fn a_file_written_by_h5py_in_robomimics_layout_imports() {
        let path = fixture("lift_robomimic.hdf5");
        let episodes = read(&path, None).unwrap();
        assert_eq!(episodes.iter().map(Episode::len).collect::<Vec<_>>(), [5, 7, 6, 4]);
        let keys = ["object", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"];
        for (d, e) in episodes.iter().enumerate() {
            assert_eq!((e.meta.task.as_str(), e.meta.seed, e.meta.control_hz), ("lift", d as u64, 20.0));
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
            let image = &e.images["agentview"][1];
            assert_eq!((image.width, image.height), (3, 2));
            assert_eq!(image.rgb, (18..36).map(|b| b as u8 + d as u8).collect::<Vec<_>>());
        }
        let better = read(&path, Some("better")).unwrap();
        assert_eq!(
            better.iter().map(|e| (e.meta.seed, e.meta.producer.as_str())).collect::<Vec<_>>(),
            [(1, "better"), (3, "better")]
        );
        assert_eq!(read(&path, Some("train")).unwrap().len(), 3);
        let err = read(&path, Some("expert")).unwrap_err().to_string();
        assert!(err.contains("mask/expert: no such filter (the file has: better, okay, train, valid, worse)"), "{err}");
        let summary = inspect(&path, Some("valid")).unwrap();
        assert_eq!((summary.obs_keys.as_slice(), summary.episodes), (&keys.map(String::from)[..], 1));
    }

    /// The fixture copied, then changed by `edit` (opened read-write).
    fn broken(name: &str, edit: impl FnOnce(&hdf5::File)) -> std::path::PathBuf {
        let path = scratch(name).join("broken.hdf5");
        fs::copy(fixture("lift_robomimic.hdf5"), &path).unwrap();
        let file = hdf5::File::open_rw(&path).unwrap();
        edit(&file);
        file.close().unwrap();
        path
    }

    fn error_of(path: &Path) -> String {
        let err = read(path, None).unwrap_err().to_string();
        assert!(err.starts_with(&path.display().to_string()), "names the file: {err}");
        err
    }

    #[test]
    fn a_truncated_file_is_named() {
        let path = scratch("robomimic-truncated").join("cut.hdf5");
        let bytes = fs::read(fixture("lift_robomimic.hdf5")).unwrap();
        fs::write(&path, &bytes[..bytes.len() / 3]).unwrap();
        let err = read(&path, None).unwrap_err().to_string();
        assert!(err.contains(&path.display().to_string()), "{err}");
        assert!(err.contains("truncated") || err.contains("data/demo_"), "{err}");
    }

    #[test]
    fn a_demo_without_actions_is_named() {
        let path = broken("robomimic-no-actions", |f| f.group("data/demo_2").unwrap().unlink("actions").unwrap());
        assert!(error_of(&path).ends_with("data/demo_2/actions: missing"), "{}", error_of(&path));
    }

    #[test]
    fn lengths_that_disagree_name_the_part() {
        let path = broken("robomimic-lengths", |f| {
            let obs = f.group("data/demo_0/obs").unwrap();
            obs.unlink("object").unwrap();
            let short = vec![0.0f64; 4 * 10];
            obs.new_dataset::<f64>().shape([4, 10]).create("object").unwrap().write_raw(&short).unwrap();
        });
        assert!(error_of(&path).ends_with("data/demo_0/obs/object: 4 steps, `actions` has 5"), "{}", error_of(&path));
    }

    #[test]
    fn an_unknown_observation_key_is_named() {
        let path = broken("robomimic-unknown-key", |f| {
            let obs = f.group("data/demo_1/obs").unwrap();
            obs.new_dataset::<f32>().shape([7, 2, 2]).create("contact_map").unwrap().write_raw(&[0.0f32; 28]).unwrap();
        });
        let err = error_of(&path);
        assert!(err.contains("data/demo_1/obs/contact_map: shape [7, 2, 2] is neither low-dim"), "{err}");
    }

    #[test]
    fn another_robosuite_env_is_refused() {
        let path = broken("robomimic-stack", |f| {
            let data = f.group("data").unwrap();
            data.delete_attr("env_args").unwrap();
            write_string_attr(&data, "env_args", r#"{"env_name": "Stack", "type": 1, "env_kwargs": {}}"#).unwrap();
        });
        assert!(error_of(&path).contains("env_name `Stack` is not a task pacl knows"));
        assert_eq!(inspect(&path, None).unwrap().task, None);
    }

    #[test]
    fn a_failed_export_leaves_nothing() {
        let dir = scratch("robomimic-failed-export");
        let mut episodes = synthetic_episodes();
        episodes[2].meta.task = "can".into();
        let err = write(&dir.join("out.hdf5"), &episodes, &states_of(&episodes)).unwrap_err().to_string();
        assert!(err.contains("episode 2 is of task `can`"), "{err}");
        assert_eq!(fs::read_dir(&dir).unwrap().count(), 0, "no file, no temporary");
    }
}
