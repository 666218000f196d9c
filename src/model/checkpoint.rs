//! Versioned checkpoint directories: the weights as burn records (burnpack files), the EMA or
//! target weights, the optimiser state, the normalisers and the options that built the network,
//! with a `checkpoint.json` manifest. A directory is written under a temporary name and renamed
//! into place, so a checkpoint is never half-written. Loading checks the format version and, when
//! the caller says what it expects, the network's shape, before any weight is read; a weights file
//! whose tensors don't fit is reported with its path.
//!
//! Layout of `<dir>/`: `checkpoint.json`, `model.bpk`, `ema.bpk` (policy) or `target.bpk`
//! (critic), `optim.bpk`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use burn::module::Module;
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

fn err(path: &Path, message: impl Into<String>) -> ModelError {
    ModelError::Checkpoint { path: path.display().to_string(), message: message.into() }
}

fn write_dir(dir: &Path, fill: impl FnOnce(&Path) -> Result<(), ModelError>) -> Result<(), ModelError> {
    let parent = dir.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(|source| ModelError::Io { path: parent.display().to_string(), source })?;
    let name = dir.file_name().ok_or_else(|| err(dir, "not a directory name"))?.to_string_lossy().to_string();
    let tmp = parent.join(format!(".{name}.tmp-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(|source| ModelError::Io { path: tmp.display().to_string(), source })?;
    fill(&tmp)?;
    if dir.exists() {
        let old = parent.join(format!(".{name}.old-{}", std::process::id()));
        std::fs::rename(dir, &old).map_err(|source| ModelError::Io { path: dir.display().to_string(), source })?;
        std::fs::rename(&tmp, dir).map_err(|source| ModelError::Io { path: dir.display().to_string(), source })?;
        let _ = std::fs::remove_dir_all(&old);
    } else {
        std::fs::rename(&tmp, dir).map_err(|source| ModelError::Io { path: dir.display().to_string(), source })?;
    }
    Ok(())
}

fn write_manifest<C: serde::Serialize>(dir: &Path, manifest: &Manifest<C>) -> Result<(), ModelError> {
    let path = dir.join(MANIFEST);
    let text = serde_json::to_string_pretty(manifest).map_err(|e| err(&path, e.to_string()))?;
    std::fs::write(&path, text).map_err(|source| ModelError::Io { path: path.display().to_string(), source })
}

fn read_manifest<C: serde::de::DeserializeOwned>(dir: &Path, kind: &str) -> Result<Manifest<C>, ModelError> {
    let path = dir.join(MANIFEST);
    let text =
        std::fs::read_to_string(&path).map_err(|source| ModelError::Io { path: path.display().to_string(), source })?;
    let version: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| err(&path, format!("not valid JSON: {e}")))?;
    let found = version.get("format_version").and_then(|v| v.as_u64());
    if found != Some(CHECKPOINT_VERSION as u64) {
        return Err(err(
            &path,
            format!("checkpoint format version {found:?}, this build reads version {CHECKPOINT_VERSION}"),
        ));
    }
    let manifest: Manifest<C> =
        serde_json::from_str(&text).map_err(|e| err(&path, format!("unreadable manifest: {e}")))?;
    if manifest.kind != kind {
        return Err(err(&path, format!("holds a {}, expected a {kind}", manifest.kind)));
    }
    Ok(manifest)
}

fn save_module<M: Module>(module: M, path: PathBuf) -> Result<(), ModelError> {
    module.save_file(&path).map_err(|e| err(&path, e.to_string()))
}

fn load_module<M: Module>(module: M, path: PathBuf) -> Result<M, ModelError> {
    module
        .try_load_file(&path)
        .map_err(|e| err(&path, format!("weights do not fit the network built from the manifest: {e}")))
}

fn check_shape<C: serde::Serialize + PartialEq>(
    dir: &Path,
    stored: &C,
    expected: Option<&C>,
) -> Result<(), ModelError> {
    match expected {
        Some(e) if e != stored => Err(err(
            dir,
            format!(
                "checkpoint of another shape: it was made with options {}, but {} was expected",
                serde_json::to_string(stored).unwrap_or_default(),
                serde_json::to_string(e).unwrap_or_default()
            ),
        )),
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
        let path = tmp.join("optim.bpk");
        trainer.optim.save(&path).map_err(|e| err(&path, e.to_string()))?;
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
    trainer.optim = adamw(train.weight_decay).load(&path).map_err(|e| err(&path, e.to_string()))?;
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
        let path = tmp.join("optim.bpk");
        trainer.optim.save(&path).map_err(|e| err(&path, e.to_string()))?;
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
    trainer.optim = adamw(manifest.options.weight_decay).load(&path).map_err(|e| err(&path, e.to_string()))?;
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

        // Weights that don't fit the manifest (a hand-edited manifest) fail with the file's name.
        let manifest_path = path.join(MANIFEST);
        let text =
            std::fs::read_to_string(&manifest_path).unwrap().replacen("\"action_dim\": 2", "\"action_dim\": 5", 1);
        std::fs::write(&manifest_path, text).unwrap();
        let msg = load_policy(&path, &device, None).err().expect("mismatched weights must fail").to_string();
        assert!(msg.contains("model.bpk"), "{msg}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
