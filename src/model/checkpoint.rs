//! Versioned checkpoint directories: the weights as burn records (burnpack files), the EMA or
//! target weights, the optimiser state, the normalisers and the options that built the network,
//! with a `checkpoint.json` manifest. A directory is written under a temporary name and renamed
//! into place, so a checkpoint is never half-written. Loading checks the format version and, when
//! the caller says what it expects, the network's shape, before any weight is read; a weights file
//! whose tensors don't fit is reported with its path. Failures are [`CheckpointError`]s, which
//! keep the I/O, JSON or burn record error as their source.
//!
//! Layout of `<dir>/`: `checkpoint.json`, `model.bpk`, `ema.bpk` (policy) or `target.bpk`
//! (critic), `optim.bpk`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::store::RecordError;
use burn::tensor::Device;

use super::ModelError;
use super::critic::{Critic, CriticOptions, CriticTarget, CriticTrainer};
use super::ema::Ema;
use super::normalizer::MinMaxNormalizer;
use super::policy::{DiffusionPolicy, PolicyOptions};
use super::trainer::{PolicyTrainer, TrainOptions, adamw};

pub const CHECKPOINT_VERSION: u32 = 1;
const MANIFEST: &str = "checkpoint.json";

/// `checkpoint.json`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Manifest<C> {
    pub format_version: u32,
    /// `policy` or `critic`.
    pub kind: String,
    pub options: C,
    /// Normalisers by key (e.g. `action`, `obs`).
    pub normalizers: BTreeMap<String, MinMaxNormalizer>,
    pub steps: u64,
    /// EMA optimisation step (policy) so that the decay schedule resumes.
    pub ema_step: u64,
    /// The training options of a policy (learning rate, EMA schedule).
    #[serde(default)]
    pub train: Option<TrainOptions>,
}

/// Why a checkpoint could not be written or read. Every variant names the file or directory;
/// the cause (I/O, JSON, burn's record error) is kept as the error's source.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("io error at {}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    #[error("checkpoint {}: not a directory name", path.display())]
    NotADirectoryName { path: PathBuf },
    #[error("checkpoint {}: {source}", path.display())]
    WriteManifest { path: PathBuf, source: serde_json::Error },
    #[error("checkpoint {}: not valid JSON: {source}", path.display())]
    NotJson { path: PathBuf, source: serde_json::Error },
    #[error("checkpoint {}: checkpoint format version {found:?}, this build reads version {CHECKPOINT_VERSION}", path.display())]
    Version { path: PathBuf, found: Option<u64> },
    #[error("checkpoint {}: unreadable manifest: {source}", path.display())]
    Manifest { path: PathBuf, source: serde_json::Error },
    #[error("checkpoint {}: holds a {found}, expected a {expected}", path.display())]
    Kind { path: PathBuf, found: String, expected: String },
    /// The stored network options differ from the ones the caller expects (both as JSON).
    #[error(
        "checkpoint {}: checkpoint of another shape: it was made with options {stored}, but {expected} was expected",
        path.display()
    )]
    OtherShape { path: PathBuf, stored: String, expected: String },
    /// A weights file whose tensors do not fit the network built from the manifest.
    #[error("checkpoint {}: weights do not fit the network built from the manifest: {source}", path.display())]
    Weights { path: PathBuf, source: RecordError },
    /// Writing weights, or writing or reading an optimiser state.
    #[error("checkpoint {}: {source}", path.display())]
    Record { path: PathBuf, source: RecordError },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io { path: path.to_path_buf(), source }
}

fn record(path: &Path) -> impl FnOnce(RecordError) -> CheckpointError + '_ {
    move |source| CheckpointError::Record { path: path.to_path_buf(), source }
}

fn write_dir(dir: &Path, fill: impl FnOnce(&Path) -> Result<(), CheckpointError>) -> Result<(), CheckpointError> {
    let parent = dir.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(io(parent))?;
    let name = dir
        .file_name()
        .ok_or_else(|| CheckpointError::NotADirectoryName { path: dir.to_path_buf() })?
        .to_string_lossy()
        .to_string();
    let tmp = parent.join(format!(".{name}.tmp-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    fill(&tmp)?;
    if dir.exists() {
        let old = parent.join(format!(".{name}.old-{}", std::process::id()));
        std::fs::rename(dir, &old).map_err(io(dir))?;
        std::fs::rename(&tmp, dir).map_err(io(dir))?;
        let _ = std::fs::remove_dir_all(&old);
    } else {
        std::fs::rename(&tmp, dir).map_err(io(dir))?;
    }
    Ok(())
}

fn write_manifest<C: serde::Serialize>(dir: &Path, manifest: &Manifest<C>) -> Result<(), CheckpointError> {
    let path = dir.join(MANIFEST);
    let text = serde_json::to_string_pretty(manifest)
        .map_err(|source| CheckpointError::WriteManifest { path: path.clone(), source })?;
    std::fs::write(&path, text).map_err(io(&path))
}

fn read_manifest<C: serde::de::DeserializeOwned>(dir: &Path, kind: &str) -> Result<Manifest<C>, CheckpointError> {
    let path = dir.join(MANIFEST);
    let text = std::fs::read_to_string(&path).map_err(io(&path))?;
    let version: serde_json::Value =
        serde_json::from_str(&text).map_err(|source| CheckpointError::NotJson { path: path.clone(), source })?;
    let found = version.get("format_version").and_then(|v| v.as_u64());
    if found != Some(CHECKPOINT_VERSION as u64) {
        return Err(CheckpointError::Version { path, found });
    }
    let manifest: Manifest<C> =
        serde_json::from_str(&text).map_err(|source| CheckpointError::Manifest { path: path.clone(), source })?;
    if manifest.kind != kind {
        return Err(CheckpointError::Kind { path, found: manifest.kind, expected: kind.to_string() });
    }
    Ok(manifest)
}

fn save_module<M: Module>(module: M, path: PathBuf) -> Result<(), CheckpointError> {
    module.save_file(&path).map_err(record(&path))
}

/// burn lists the optimiser's tensors in the order of a randomly seeded hash map; a record read
/// back lists them by name, so the round trip writes the same bytes for the same state on every
/// run (stage outputs are compared byte for byte, tests/it/determinism.rs).
fn save_optimizer(optim: &burn::optim::ModuleOptimizer, path: &Path) -> Result<(), CheckpointError> {
    let bytes = optim.to_record().into_bytes().map_err(record(path))?;
    burn::optim::OptimizerRecord::from_bytes(bytes).map_err(record(path))?.save(path).map_err(record(path))
}

fn load_module<M: Module>(module: M, path: PathBuf) -> Result<M, CheckpointError> {
    module.try_load_file(&path).map_err(|source| CheckpointError::Weights { path, source })
}

fn check_shape<C: serde::Serialize + PartialEq>(
    dir: &Path,
    stored: &C,
    expected: Option<&C>,
) -> Result<(), CheckpointError> {
    match expected {
        Some(e) if e != stored => Err(CheckpointError::OtherShape {
            path: dir.to_path_buf(),
            stored: serde_json::to_string(stored).unwrap_or_default(),
            expected: serde_json::to_string(e).unwrap_or_default(),
        }),
        _ => Ok(()),
    }
}

/// Saves a policy trainer (weights, EMA, optimiser) and its normalisers.
pub fn save_policy(
    dir: &Path,
    trainer: &PolicyTrainer,
    normalizers: &BTreeMap<String, MinMaxNormalizer>,
) -> Result<(), ModelError> {
    write_dir(dir, |tmp| {
        save_module(trainer.model.valid(), tmp.join("model.bpk"))?;
        save_module(trainer.ema.model.clone(), tmp.join("ema.bpk"))?;
        save_optimizer(&trainer.optim, &tmp.join("optim.bpk"))?;
        write_manifest(
            tmp,
            &Manifest {
                format_version: CHECKPOINT_VERSION,
                kind: "policy".into(),
                options: trainer.opts.clone(),
                normalizers: normalizers.clone(),
                steps: trainer.steps,
                ema_step: trainer.ema.optimization_step,
                train: Some(trainer.train.clone()),
            },
        )
    })
    .map_err(ModelError::from)
}

/// A loaded policy checkpoint.
pub struct LoadedPolicy {
    pub trainer: PolicyTrainer,
    pub normalizers: BTreeMap<String, MinMaxNormalizer>,
}

/// Loads a policy checkpoint onto `device`; with `expected`, a checkpoint of another shape is an
/// error.
pub fn load_policy(dir: &Path, device: &Device, expected: Option<&PolicyOptions>) -> Result<LoadedPolicy, ModelError> {
    let manifest: Manifest<PolicyOptions> = read_manifest(dir, "policy")?;
    check_shape(dir, &manifest.options, expected)?;
    let model = load_module(DiffusionPolicy::new(&manifest.options, device), dir.join("model.bpk"))?;
    let ema_model = load_module(DiffusionPolicy::new(&manifest.options, device), dir.join("ema.bpk"))?;
    let train = manifest.train.clone().unwrap_or_default();
    let mut trainer = PolicyTrainer::from_model(manifest.options.clone(), train.clone(), model);
    trainer.ema = Ema { model: ema_model, schedule: train.ema.clone(), optimization_step: manifest.ema_step };
    let path = dir.join("optim.bpk");
    trainer.optim = adamw(train.weight_decay).load(&path).map_err(record(&path))?;
    trainer.steps = manifest.steps;
    Ok(LoadedPolicy { trainer, normalizers: manifest.normalizers })
}

/// Saves a critic trainer (weights, target, optimiser) and its normalisers.
pub fn save_critic(
    dir: &Path,
    trainer: &CriticTrainer,
    normalizers: &BTreeMap<String, MinMaxNormalizer>,
) -> Result<(), ModelError> {
    write_dir(dir, |tmp| {
        save_module(trainer.model.valid(), tmp.join("model.bpk"))?;
        save_module(trainer.target.valid(), tmp.join("target.bpk"))?;
        save_optimizer(&trainer.optim, &tmp.join("optim.bpk"))?;
        write_manifest(
            tmp,
            &Manifest {
                format_version: CHECKPOINT_VERSION,
                kind: "critic".into(),
                options: trainer.opts.clone(),
                normalizers: normalizers.clone(),
                steps: trainer.steps,
                ema_step: 0,
                train: None,
            },
        )
    })
    .map_err(ModelError::from)
}

pub struct LoadedCritic {
    pub trainer: CriticTrainer,
    pub normalizers: BTreeMap<String, MinMaxNormalizer>,
}

pub fn load_critic(dir: &Path, device: &Device, expected: Option<&CriticOptions>) -> Result<LoadedCritic, ModelError> {
    let manifest: Manifest<CriticOptions> = read_manifest(dir, "critic")?;
    check_shape(dir, &manifest.options, expected)?;
    let model = load_module(Critic::new(&manifest.options, device), dir.join("model.bpk"))?;
    let fresh: CriticTarget = Critic::new(&manifest.options, device).target();
    let target = load_module(fresh, dir.join("target.bpk"))?;
    let mut trainer = CriticTrainer::from_model(manifest.options.clone(), model);
    trainer.target = target.fork(&device.clone().autodiff()).no_grad();
    let path = dir.join("optim.bpk");
    trainer.optim = adamw(manifest.options.weight_decay).load(&path).map_err(record(&path))?;
    trainer.steps = manifest.steps;
    Ok(LoadedCritic { trainer, normalizers: manifest.normalizers })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::encoder::{EncoderOptions, ObsInput};
    use crate::model::tensor_to_vec;

    fn tiny(action_dim: usize) -> PolicyOptions {
        let mut o = PolicyOptions::chi(EncoderOptions::lowdim(1, 2, 8, 4), action_dim);
        o.horizon = 4;
        o.down_dims = vec![8, 16];
        o.n_groups = 4;
        o.step_embed_dim = 8;
        o
    }

    #[test]
    fn policy_checkpoint_round_trip_and_shape_errors() {
        let device = Device::flex();
        device.seed(1);
        let dir = std::env::temp_dir().join(format!("pacl-ckpt-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let trainer = PolicyTrainer::new(tiny(2), TrainOptions::default(), &device);
        let mut norms = BTreeMap::new();
        norms.insert("action".to_string(), MinMaxNormalizer::fit(&[0.0, 1.0, 2.0, 3.0], 2));
        let path = dir.join("pretrain");
        save_policy(&path, &trainer, &norms).unwrap();
        save_policy(&path, &trainer, &norms).unwrap(); // overwriting replaces the directory
        let loaded = load_policy(&path, &device, Some(&tiny(2))).unwrap();
        assert_eq!(loaded.normalizers, norms);
        let schedule = crate::model::diffusion::NoiseSchedule::squaredcos_cap_v2(100);
        let obs = ObsInput::lowdim(crate::model::tensor_from_vec(vec![0.3, -0.1], [1, 1, 2], &device));
        let noise = crate::model::diffusion::normal_tensor(&mut crate::model::rng::Rng::new(1), [2, 4, 2], &device);
        let out =
            |m: &DiffusionPolicy| tensor_to_vec(m.valid().sample_from_noise(&obs, noise.clone(), 3, &schedule, None));
        assert_eq!(out(&trainer.model), out(&loaded.trainer.model));
        assert_eq!(out(&trainer.ema.model), out(&loaded.trainer.ema.model));

        let e = load_policy(&path, &device, Some(&tiny(3))).err().expect("another shape must fail");
        let msg = e.to_string();
        assert!(msg.contains("another shape") && msg.contains("pretrain"), "{msg}");
        assert!(matches!(e, ModelError::Checkpoint(CheckpointError::OtherShape { .. })), "{e:?}");
        // A policy's manifest does not parse as a critic's: the JSON error is the typed source.
        let e = load_critic(&path, &device, None).err().expect("a policy is not a critic");
        assert!(
            matches!(&e, ModelError::Checkpoint(CheckpointError::Manifest { path: p, .. }) if p == &path.join(MANIFEST)),
            "{e:?}"
        );
        assert!(std::error::Error::source(&e).is_some_and(|s| s.is::<serde_json::Error>()));

        // A manifest of another kind.
        let manifest_path = path.join(MANIFEST);
        let original = std::fs::read_to_string(&manifest_path).unwrap();
        std::fs::write(&manifest_path, original.replacen("\"kind\": \"policy\"", "\"kind\": \"critic\"", 1)).unwrap();
        let e = load_policy(&path, &device, None).err().expect("a critic's manifest is not a policy's");
        assert_eq!(e.to_string(), format!("checkpoint {}: holds a critic, expected a policy", manifest_path.display()));
        std::fs::write(&manifest_path, &original).unwrap();

        // Weights that don't fit the manifest (a hand-edited manifest) fail with the file's name.
        let text =
            std::fs::read_to_string(&manifest_path).unwrap().replacen("\"action_dim\": 2", "\"action_dim\": 5", 1);
        std::fs::write(&manifest_path, text).unwrap();
        let e = load_policy(&path, &device, None).err().expect("mismatched weights must fail");
        let msg = e.to_string();
        assert!(msg.contains("model.bpk"), "{msg}");
        // The burn record error stays the typed source.
        let ModelError::Checkpoint(CheckpointError::Weights { path: weights, source }) = &e else {
            panic!("not a weights error: {e:?}")
        };
        assert_eq!(weights, &path.join("model.bpk"));
        assert!(std::error::Error::source(&e).is_some_and(|s| s.to_string() == source.to_string()));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
