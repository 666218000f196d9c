//! The pipeline's stages (SPEC.md "Pipeline stages") as the runner's cacheable units: the
//! [`PaclExecutor`] implements [`StageExecutor`] with the scripted demonstrator, Diffusion
//! Policy pretraining, deployment rollouts, critic training, labelling, post-training and
//! closed-loop evaluation. Each stage reads only its declared inputs and writes into the
//! temporary directory the runner renames into place.
//!
//! Stage outputs (the records that later stages and `pacl report` read are declared in
//! [`outputs`]):
//! - `demos/`, `deploy/`: `episodes/*.mcap` and `summary.json`;
//! - `pretrain/`, `posttrain/`: `policy/` (checkpoint) and `metrics.jsonl`;
//! - `critic/`: `critic/` (checkpoint) and `metrics.jsonl` (`L_Q`, `L_V`, `L_dyn` per epoch);
//! - `label/`: `labels.json` (per chunk `q`, `V`, condition; the thresholds);
//! - `evaluate/`: `metrics.json` (success rate with its Wilson interval), `episodes.json`,
//!   `decision.json` (the first candidate ranking, for the figure).

pub mod bench;
pub mod learn;
pub mod outputs;
pub mod resume;

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;

use crate::config::{Conditioning, CriticVariant, Experiment};
use crate::dataset::{ChunkDataset, DataPart, StepRef, TdRules};
use crate::episode::{Environment, Episode, Fault, Observation, Outcome, RecordedStart, Source, StepResult};
use crate::episode_file;
use crate::formats;
use crate::methods;
use crate::model::checkpoint::{load_critic, load_policy, save_critic, save_policy};
use crate::model::critic::{self as critic_model, Critic, CriticOptions, CriticTrainer};
use crate::model::encoder::{CameraOptions, EncoderOptions};
use crate::model::labels::{self, ChunkScore, ChunkSource};
use crate::model::policy::{DiffusionPolicy, PolicyOptions};
use crate::model::rng::Rng;
use crate::model::trainer::{PolicyTrainer, TrainOptions};
use crate::model::{BackendKind, Device, seeded_init};
use crate::robot;
use crate::rollout::{self, RolloutSpec};
use crate::runner::store::write_json;
use crate::runner::{StageContext, StageError, StageExecutor, StageKind};
use crate::sim;
use crate::stats::{Z_95, wilson_interval};

use learn::{CriticChunkScorer, DiffusionChunkPolicy, cosine_lr, fit_normalizers};
use outputs::{CollectionSummary, DecisionRecord, EpisodeLabels, EvalMetrics, Labels};

/// Hidden and feature widths of the low-dim observation encoder (an MLP, as in the benchmark
/// network; the paper's image encoders are not used by low-dim runs).
const ENCODER_HIDDEN: usize = 256;
const ENCODER_FEATURE: usize = 64;

/// Seed domains: every collection draws its episode seeds from its own domain, so demonstration,
/// deployment and evaluation initial states never coincide (checked at evaluation).
const DEPLOY_DOMAIN: u64 = 0xD3_9107;
const EVAL_DOMAIN: u64 = 0xE7A1_0000;

/// The stages of PACL and its baselines.
pub struct PaclExecutor {
    /// Worker threads for rollouts (environments run at once).
    pub jobs: usize,
    pub device: Device,
    /// Show progress bars (off in tests and when stderr is not a terminal).
    pub progress: bool,
    /// Data-parallel shards of each policy training batch (`TrainOptions::shards`): a fixed
    /// number per backend (`BackendKind::train_shards`), so that outputs do not depend on `jobs`.
    pub train_shards: usize,
}

impl PaclExecutor {
    pub fn new(jobs: usize) -> Self {
        let jobs = if jobs == 0 { std::thread::available_parallelism().map_or(1, |n| n.get()) } else { jobs };
        PaclExecutor {
            jobs,
            device: Device::flex(),
            progress: std::io::IsTerminal::is_terminal(&std::io::stderr()),
            train_shards: BackendKind::Flex.train_shards(),
        }
    }

    /// The same executor training and running its models on `device` (set the shards of its
    /// backend with [`with_train_shards`](Self::with_train_shards)).
    pub fn with_device(self, device: Device) -> Self {
        PaclExecutor { device, ..self }
    }

    /// The same executor splitting training batches into `shards` (see `TrainOptions::shards`).
    pub fn with_train_shards(self, train_shards: usize) -> Self {
        PaclExecutor { train_shards, ..self }
    }
}

impl StageExecutor for PaclExecutor {
    /// The runner logs each stage's start, end and failure (once); nothing is logged here.
    fn run(&self, stage: StageKind, ctx: &StageContext) -> Result<(), StageError> {
        match stage {
            StageKind::Demos => self.demos(ctx),
            StageKind::Pretrain => self.pretrain(ctx),
            StageKind::Deploy => self.deploy(ctx),
            StageKind::Critic => self.critic(ctx),
            StageKind::Label => self.label(ctx),
            StageKind::Posttrain => self.posttrain(ctx),
            StageKind::Evaluate => self.evaluate(ctx),
        }
    }
}

/// A failure of the pipeline's own (lower layers' errors convert with `?`).
fn fail(message: impl std::fmt::Display) -> StageError {
    StageError::Failed(message.to_string())
}

fn input<'a>(ctx: &'a StageContext, kind: StageKind) -> Result<&'a Path, StageError> {
    ctx.input(kind).ok_or_else(|| fail(format!("{} needs the output of {kind}", ctx.stage.kind)))
}

/// Writes a collection's episodes and its summary, which records `seeds`, every episode seed
/// the collection used (see [`CollectionSummary::seeds`]).
fn write_episodes(dir: &Path, episodes: &[Episode], seeds: Vec<u64>) -> Result<CollectionSummary, StageError> {
    write_episode_files(dir, episodes)?;
    let summary = CollectionSummary::of(episodes, seeds);
    summary.write(dir)?;
    Ok(summary)
}

fn write_episode_files(dir: &Path, episodes: &[Episode]) -> Result<(), StageError> {
    let files = dir.join("episodes");
    std::fs::create_dir_all(&files)?;
    for episode in episodes {
        episode_file::write_episode(&files.join(episode_file::episode_file_name(episode)), episode)?;
    }
    Ok(())
}

fn read_episodes(dir: &Path) -> Result<Vec<Episode>, StageError> {
    let mut episodes = episode_file::read_dir(&dir.join("episodes"))?;
    episodes.sort_by_key(|e| e.meta.episode_id);
    Ok(episodes)
}

/// A collection's episodes as the stages that learn from outcomes see them (critic, label,
/// post-train): with its labels manifest applied (`pacl label`; its digest is in their keys),
/// and without the episodes whose outcome is still unknown, which belong to neither `D_s` nor
/// `D_f`.
fn read_labelled_episodes(dir: &Path) -> Result<Vec<Episode>, StageError> {
    let mut episodes = episode_file::read_dir_labelled(&dir.join("episodes"))?;
    episodes.sort_by_key(|e| e.meta.episode_id);
    let before = episodes.len();
    episodes.retain(|e| e.outcome != Outcome::Unknown);
    if episodes.len() < before {
        tracing::info!(dir = %dir.display(), left_out = before - episodes.len(), "episodes of unknown outcome left out");
    }
    Ok(episodes)
}

fn progress_bar(show: bool, len: u64, what: &str) -> ProgressBar {
    if !show {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template("{prefix:>10} [{bar:30}] {pos}/{len} {msg} ({elapsed}, eta {eta})")
            .expect("template")
            .progress_chars("=> "),
    );
    bar.set_prefix(what.to_string());
    bar
}

/// An environment whose horizon is the experiment's `max_steps`.
struct Limited {
    inner: sim::SimEnv,
    horizon: usize,
}

impl Environment for Limited {
    fn action_dim(&self) -> usize {
        self.inner.action_dim()
    }
    fn horizon(&self) -> usize {
        self.horizon.min(self.inner.horizon())
    }
    fn control_hz(&self) -> f64 {
        self.inner.control_hz()
    }
    fn reset(&mut self, seed: u64) -> Observation {
        self.inner.reset(seed)
    }
    fn step(&mut self, action: &[f32]) -> StepResult {
        self.inner.step(action)
    }
    fn render(&mut self) -> BTreeMap<String, crate::episode::Image> {
        self.inner.render()
    }
}

/// An environment whose episodes start from recorded states (`eval.starts = "dataset"`): the
/// episode of seed `s` from `starts[s]`, restored by the environment, which faults (the stage
/// fails) if it cannot restore one.
struct FromRecorded {
    inner: Box<dyn Environment>,
    starts: Arc<BTreeMap<u64, RecordedStart>>,
    fault: Option<Fault>,
}

impl Environment for FromRecorded {
    fn action_dim(&self) -> usize {
        self.inner.action_dim()
    }
    fn horizon(&self) -> usize {
        self.inner.horizon()
    }
    fn control_hz(&self) -> f64 {
        self.inner.control_hz()
    }
    fn reset(&mut self, seed: u64) -> Observation {
        let Some(start) = self.starts.get(&seed) else { return self.inner.reset(seed) };
        self.inner.reset_to_state(seed, start).unwrap_or_else(|| {
            self.fault = Some(Fault::Failed("this environment cannot restore a recorded state (eval.starts)".into()));
            Observation::default()
        })
    }
    fn step(&mut self, action: &[f32]) -> StepResult {
        self.inner.step(action)
    }
    fn render(&mut self) -> BTreeMap<String, crate::episode::Image> {
        self.inner.render()
    }
    fn take_fault(&mut self) -> Option<Fault> {
        self.fault.take().or_else(|| self.inner.take_fault())
    }
    fn episode_end(&mut self) -> Option<crate::episode::EnvironmentEnd> {
        self.inner.episode_end()
    }
}

/// How many episodes a rollout stage runs at once (the batch of one policy call).
const MAX_LIVE_ENVS: usize = 64;

/// What a rollout of `exp`'s policy observes, executes and records, at `candidates` per
/// decision picked by `choice` (deploy, evaluate, `pacl bench robot` and `pacl bench stages`):
/// its first executed action is `action_offset` into the predicted sequence (a loaded policy's
/// `opts.action_start()`).
pub(crate) fn rollout_spec(
    exp: &Experiment,
    action_offset: usize,
    candidates: usize,
    choice: rollout::Choice,
    source: Source,
    producer: String,
) -> RolloutSpec {
    RolloutSpec {
        obs_keys: exp.policy.obs_keys().to_vec(),
        cameras: exp.policy.cameras.clone(),
        obs_horizon: exp.policy.obs_horizon.get() as usize,
        action_horizon: exp.policy.action_horizon.get() as usize,
        action_offset,
        candidates,
        choice,
        task: exp.task.name().to_string(),
        source,
        producer,
    }
}

/// The cameras a stage that records episodes renders into every step: the policy's
/// `policy.cameras` at `policy.image_size` (none for a low-dim policy).
fn recorded_cameras(exp: &Experiment) -> sim::Cameras {
    sim::Cameras::square(&exp.policy.cameras, exp.policy.image_size())
}

/// `n` environments of the experiment's backend; simulated ones render `cameras` into every
/// observation (a robot sends what it has). robosuite's are bridges started now, `jobs` of them
/// unless `robosuite.workers` says otherwise, stopped when the environments are dropped.
fn environments(
    exp: &Experiment,
    n: usize,
    jobs: usize,
    cameras: &sim::Cameras,
) -> Result<Vec<Box<dyn Environment>>, StageError> {
    if let Some(settings) = robot::client::RobotSettings::of(exp) {
        return Ok(robot::client::environments(&settings, n)?);
    }
    if exp.backend == crate::config::Backend::Robosuite {
        return Ok(robot::robosuite::environments(exp, n, jobs)?);
    }
    let compiled = sim::compile(sim::TaskId::try_from(exp.task.clone())?)?;
    (0..n)
        .map(|_| {
            let inner = cameras.apply(sim::SimEnv::new(&compiled)).map_err(sim::SimError::from)?;
            Ok(Box::new(Limited { inner, horizon: exp.max_steps as usize }) as Box<dyn Environment>)
        })
        .collect()
}

/// Spatial-softmax keypoints of each camera's encoder and its feature width (Chi et al.: 32
/// keypoints projected to 64 features).
const IMAGE_KEYPOINTS: usize = 32;
const IMAGE_FEATURE: usize = 64;

/// The observation encoder of the experiment's policy and critic: an MLP over the `state_dim`
/// low-dimensional keys and one image encoder per camera of `policy.cameras`, in that order
/// (RGB at `image_size`, random crops of `crop()` in training).
fn encoder_options(exp: &Experiment, state_dim: usize) -> EncoderOptions {
    let p = &exp.policy;
    let mut encoder = EncoderOptions::lowdim(p.obs_horizon.get() as usize, state_dim, ENCODER_HIDDEN, ENCODER_FEATURE);
    let (size, crop) = (p.image_size() as usize, p.crop() as usize);
    encoder.cameras = p
        .cameras
        .iter()
        .map(|_| CameraOptions {
            channels: 3,
            height: size,
            width: size,
            crop: [crop, crop],
            base_width: p.encoder_width() as usize,
            keypoints: IMAGE_KEYPOINTS,
            feature_dim: IMAGE_FEATURE,
        })
        .collect();
    encoder
}

/// The chunk dataset of `episodes` over `policy.obs_keys`, with the frames of `policy.cameras`
/// decoded into `u8` arrays when the policy reads cameras.
pub(crate) fn chunk_dataset(exp: &Experiment, episodes: &[Episode]) -> Result<ChunkDataset, StageError> {
    let p = &exp.policy;
    Ok(if p.cameras.is_empty() {
        ChunkDataset::from_episodes(episodes, p.obs_keys())?
    } else {
        ChunkDataset::from_episodes_with_cameras(episodes.to_vec(), p.obs_keys(), &p.cameras)?
    })
}

fn policy_options(exp: &Experiment, state_dim: usize, action_dim: usize) -> PolicyOptions {
    let p = &exp.policy;
    PolicyOptions {
        encoder: encoder_options(exp, state_dim),
        action_dim,
        horizon: p.prediction_horizon.get() as usize,
        action_steps: p.action_horizon.get() as usize,
        down_dims: p.down_dims.iter().map(|d| d.get() as usize).collect(),
        kernel_size: p.kernel_size.get() as usize,
        n_groups: p.n_groups.get() as usize,
        step_embed_dim: p.diffusion_step_embed_dim.get() as usize,
        train_steps: p.diffusion_steps.get() as usize,
        adapter_embed_dim: None,
    }
}

fn critic_options(exp: &Experiment, c: &crate::config::Critic, state_dim: usize, action_dim: usize) -> CriticOptions {
    let variant = match c.variant {
        CriticVariant::OneStep => critic_model::CriticVariant::OneStep,
        CriticVariant::PredictiveOneStep => critic_model::CriticVariant::PredictiveOneStep,
        CriticVariant::Chunk => critic_model::CriticVariant::Chunk,
        CriticVariant::Pacl => critic_model::CriticVariant::Pacl,
    };
    // f_ξ: its own network of the policy encoder's kind (SPEC).
    let encoder = encoder_options(exp, state_dim);
    let mut opts = CriticOptions::new(variant, encoder, action_dim, exp.policy.action_horizon.get() as usize);
    opts.gamma = c.gamma;
    opts.expectile = c.expectile;
    opts.lambda_v = c.lambda_v;
    opts.lambda_dyn = c.lambda_dyn;
    opts.target_ema = c.target_ema;
    opts.lr = c.learning_rate;
    opts
}

/// The experiment's policy, and the critic that ranks its candidates (the method's, else
/// `[critic]`'s; `None` where the run ranks with none), both freshly initialised from the run's
/// seed, with normalisers fitted on `episodes`: what `pacl bench robot` decides chunks with.
/// A decision's wall time does not depend on the weights, only on the networks' shapes.
pub fn untrained_decider(
    exp: &Experiment,
    episodes: &[Episode],
    device: &Device,
) -> Result<(DiffusionChunkPolicy, Option<CriticChunkScorer>), StageError> {
    use burn::module::Module;
    let data = chunk_dataset(exp, episodes)?;
    let norms = fit_normalizers(&data);
    let opts = policy_options(exp, data.state_dim, data.action_dim);
    let ad = device.clone().autodiff();
    let model = seeded_init(device, exp.seed, || DiffusionPolicy::new(&opts, &ad));
    let trainer = PolicyTrainer::from_model(opts, TrainOptions::default(), model);
    let policy = DiffusionChunkPolicy::new(trainer, norms.clone(), exp.inference.ddim_steps.get() as usize, device);
    let scorer = methods::critic(exp).map(|settings| {
        let opts = critic_options(exp, &settings, data.state_dim, data.action_dim);
        let critic = seeded_init(device, exp.seed ^ 0xC217, || Critic::new(&opts, &ad)).valid();
        CriticChunkScorer { critic, opts, norms, device: device.clone() }
    });
    Ok((policy, scorer))
}

/// Refuses evaluation seeds that collection stage `kind` already used (`collected`, from its
/// output `dir`): the evaluation's initial states must be new, unseen by the data the policy and
/// the critic learned from.
fn refuse_seen_seeds(eval: &[u64], kind: StageKind, dir: &Path, collected: &[u64]) -> Result<(), StageError> {
    let seen: BTreeSet<u64> = collected.iter().copied().collect();
    match eval.iter().enumerate().find(|(_, s)| seen.contains(s)) {
        Some((i, seed)) => Err(fail(format!(
            "evaluation episode {i} has seed {seed}, which the {kind} stage already used to collect data \
             (recorded in {}): evaluation initial states must be new; choose another eval.seed",
            dir.join(outputs::SUMMARY_FILE).display()
        ))),
        None => Ok(()),
    }
}

fn shuffled(refs: &[StepRef], rng: &mut Rng) -> Vec<StepRef> {
    let mut out = refs.to_vec();
    for i in (1..out.len()).rev() {
        out.swap(i, rng.below(i + 1));
    }
    out
}

#[derive(Debug, Serialize)]
struct EpochMetrics {
    epoch: u32,
    steps: u64,
    loss: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    l_q: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    l_v: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    l_dyn: Option<f64>,
    seconds: f64,
}

fn append_metrics(path: &Path, metrics: &EpochMetrics) -> Result<(), StageError> {
    use std::io::Write;
    let mut file = std::fs::OpenOptions::new().create(true).append(true).open(path)?;
    writeln!(file, "{}", serde_json::to_string(metrics).map_err(std::io::Error::from)?)?;
    Ok(())
}

/// The loss terms of one optimiser step: the total, and the critic's `L_Q`, `L_V`, `L_dyn`
/// (`None` for the policy's denoising loss).
pub(crate) type StepLosses = (f64, Option<[f64; 3]>);

impl PaclExecutor {
    /// Runs `epochs` passes over `refs` in shuffled batches of `batch`, calling `step` for each;
    /// reports progress and appends one line of mean losses per epoch to `metrics`.
    #[allow(clippy::too_many_arguments, reason = "the loop's inputs from three stages; each is used once")]
    pub(crate) fn train_epochs(
        &self,
        what: &str,
        epochs: u32,
        refs: &[StepRef],
        batch: usize,
        rng: &mut Rng,
        metrics: &Path,
        mut step: impl FnMut(&[StepRef], &mut Rng) -> StepLosses,
    ) -> Result<(), StageError> {
        let bar = progress_bar(self.progress, epochs as u64, what);
        let mut steps = 0u64;
        for epoch in 0..epochs {
            let started = Instant::now();
            let (mut total, mut terms, mut n) = (0.0, None::<[f64; 3]>, 0usize);
            for chunk in shuffled(refs, rng).chunks(batch) {
                let (loss, parts) = step(chunk, rng);
                total += loss;
                if let Some(p) = parts {
                    let t = terms.get_or_insert([0.0; 3]);
                    for (a, b) in t.iter_mut().zip(p) {
                        *a += b;
                    }
                }
                n += 1;
            }
            steps += n as u64;
            let mean = |v: f64| v / n.max(1) as f64;
            let terms = terms.map(|t| t.map(mean));
            match terms {
                Some([q, v, d]) => bar.set_message(format!("L_Q {q:.4} L_V {v:.4} L_dyn {d:.4}")),
                None => bar.set_message(format!("loss {:.4}", mean(total))),
            }
            bar.inc(1);
            append_metrics(
                metrics,
                &EpochMetrics {
                    epoch,
                    steps,
                    loss: mean(total),
                    l_q: terms.map(|t| t[0]),
                    l_v: terms.map(|t| t[1]),
                    l_dyn: terms.map(|t| t[2]),
                    seconds: started.elapsed().as_secs_f64(),
                },
            )?;
        }
        bar.finish_and_clear();
        Ok(())
    }
}

/// Refuses a recording (`data.source`) that lacks a frame of a camera the policy reads on some
/// step, or holds it at another size than `policy.image_size`: found here, at the first stage,
/// rather than when pretraining decodes the frames. Names the episode (its id and seed).
fn check_recorded_cameras(source: &str, episodes: &[Episode], exp: &Experiment) -> Result<(), StageError> {
    let size = exp.policy.image_size();
    for camera in &exp.policy.cameras {
        for e in episodes {
            let which = format!("{source}: episode {} (seed {})", e.meta.episode_id, e.meta.seed);
            let frames = e.images.get(camera).map_or(&[][..], Vec::as_slice);
            if frames.is_empty() {
                let recorded: Vec<&str> = e.images.keys().map(String::as_str).collect();
                return Err(fail(format!(
                    "{which} has no frames of camera `{camera}`, which policy.cameras reads (it has {}); \
                     record the demonstrations with that camera, or remove it from policy.cameras",
                    if recorded.is_empty() { "no camera".to_string() } else { format!("`{}`", recorded.join("`, `")) }
                )));
            }
            if frames.len() != e.len() {
                return Err(fail(format!(
                    "{which} has {} frames of camera `{camera}` for its {} steps",
                    frames.len(),
                    e.len()
                )));
            }
            if let Some(f) = frames.iter().find(|f| f.width != size || f.height != size) {
                return Err(fail(format!(
                    "{which} holds camera `{camera}` at {}×{}, policy.image_size is {size}: set policy.image_size = {} \
                     or record at {size}×{size}",
                    f.width, f.height, f.width
                )));
            }
        }
    }
    Ok(())
}

/// The record of the first candidate ranking `d`, made in `first` (episode 0).
fn decision_record(d: &rollout::Decision, first: &Episode) -> DecisionRecord {
    DecisionRecord {
        step: d.step,
        eef_pos: first.obs("robot0_eef_pos", d.step).map(|p| p.to_vec()),
        candidates: d.candidates.clone(),
        scores: d.scores.clone(),
        chosen: d.chosen,
        action_dim: first.action_dim,
    }
}

impl PaclExecutor {
    fn demos(&self, ctx: &StageContext) -> Result<(), StageError> {
        let exp = ctx.experiment;
        let wanted = exp.data.human.get() as usize;
        let (episodes, seeds) = if let Some(source) = &exp.data.source {
            // A directory of episode files, a robomimic HDF5 file (`#filter`) or a LeRobot
            // dataset (crate::formats); the key holds a digest of its contents.
            let dataset = formats::DatasetSource::parse(source);
            let mut eps = formats::read_source(&dataset)?;
            if let Some(e) = eps.iter().find(|e| e.meta.task != exp.task.name()) {
                return Err(fail(format!(
                    "{source} holds episodes of task `{}`, the experiment's is `{}`",
                    e.meta.task, exp.task
                )));
            }
            if let Some(key) = exp.policy.obs_keys().iter().find(|k| eps.iter().any(|e| !e.obs_dims.contains_key(*k))) {
                return Err(fail(format!("{source} has no observation `{key}`, which policy.obs_keys reads")));
            }
            check_recorded_cameras(source, &eps, exp)?;
            // Every initial state of the recording counts as seen, also of episodes not kept.
            let seeds = eps.iter().map(|e| e.meta.seed).collect();
            eps.retain(|e| e.meta.source == Source::Human && e.outcome == Outcome::Success);
            if eps.len() < wanted {
                return Err(fail(format!(
                    "{source} holds {} successful demonstrations, data.human asks for {wanted}",
                    eps.len()
                )));
            }
            eps.truncate(wanted);
            (eps, seeds)
        } else {
            // D_h holds successful demonstrations only (as robomimic's human datasets do): the
            // first `wanted` successes in index order among at most `max_attempts` episodes, so
            // that the set, and whether there are enough, do not depend on `jobs` (the batch
            // size only decides how many episodes past the last kept one are run in vain).
            let bar = progress_bar(self.progress, wanted as u64, "demos");
            let mut kept = Vec::new();
            let mut next = 0u64;
            let max_attempts = 4 * wanted as u64 + 16;
            let robot_settings = robot::client::RobotSettings::of(exp);
            // The simulated task, its scene and cameras; none for a robot, whose own
            // demonstrator runs there (its task may be one only the robot knows). robosuite's
            // bridge has no demonstrator: under `backend = "robosuite"`, D_h without a
            // `data.source` is the native operators' (docs/robot.md).
            let simulated = match robot_settings {
                Some(_) => None,
                None => {
                    let task = sim::TaskId::try_from(exp.task.clone())?;
                    if !task.has_operator() {
                        return Err(sim::SimError::NoOperator(task).into());
                    }
                    let compiled = sim::compile(task)?;
                    let cameras = recorded_cameras(exp);
                    // Checked once here, so that workers cannot fail on it.
                    cameras.apply(sim::SimEnv::new(&compiled)).map_err(sim::SimError::from)?;
                    Some((task, compiled, cameras))
                }
            };
            let profile = sim::Profile::from(exp.data.profile);
            let pool = sim::RenderPool::new(self.jobs).map_err(|e| StageError::Other(Box::new(e)))?;
            // Attempts an earlier, interrupted execution finished: taken as they are.
            let resumed = resume::Kept::new(ctx.partial_dir);
            let mut finished = resumed.episodes(|i| (i < max_attempts).then(|| sim::episode_seed(exp.data.seed, i)))?;
            let keep = |e: &Episode| resumed.keep(e).map_err(StageError::from);
            while kept.len() < wanted && next < max_attempts {
                let batch = ((wanted - kept.len()).max(self.jobs) as u64).min(max_attempts - next);
                let missing: Vec<u64> = (next..next + batch).filter(|i| !finished.contains_key(i)).collect();
                let ran: Vec<Episode> = if missing.is_empty() {
                    Vec::new()
                } else if let Some(settings) = &robot_settings {
                    // The robot's demonstrator, from the same seeds as the simulator's.
                    let seed_of = |i| sim::episode_seed(exp.data.seed, i);
                    robot::client::demonstrations(
                        settings,
                        &missing,
                        &seed_of,
                        profile.name(),
                        exp.task.name(),
                        self.jobs,
                        &keep,
                    )?
                } else {
                    use rayon::prelude::*;
                    let (task, compiled, cameras) = simulated.as_ref().expect("a simulated task without a robot");
                    let task = *task;
                    pool.install(|| {
                        missing
                            .par_iter()
                            .map_init(
                                || cameras.apply(sim::SimEnv::new(compiled)).expect("cameras checked above"),
                                |env, &i| {
                                    let e = sim::run_demo(env, task, profile, sim::episode_seed(exp.data.seed, i), i)?;
                                    keep(&e).map(|()| e)
                                },
                            )
                            .collect::<Result<_, _>>()
                    })?
                };
                finished.extend(ran.into_iter().map(|e| (e.meta.episode_id, e)));
                let eps: Vec<Episode> = (next..next + batch).filter_map(|i| finished.remove(&i)).collect();
                next += batch;
                for e in eps {
                    if e.outcome == Outcome::Success && kept.len() < wanted {
                        kept.push(e);
                        bar.inc(1);
                    }
                }
            }
            bar.finish_and_clear();
            if kept.len() < wanted {
                return Err(fail(format!(
                    "the {:?} demonstrator succeeded only {} times in {next} episodes",
                    exp.data.profile,
                    kept.len()
                )));
            }
            // The attempts that decided D_h, the dropped failures' included, up to the last kept
            // episode (episodes past it, run only to fill a batch, depend on `jobs`).
            let decided = kept.last().map_or(next, |e| e.meta.episode_id + 1);
            tracing::info!(kept = kept.len(), attempts = decided, "demonstrations collected");
            (kept, (0..decided).map(|i| sim::episode_seed(exp.data.seed, i)).collect())
        };
        write_episodes(ctx.output_dir, &episodes, seeds)?;
        Ok(())
    }

    fn pretrain(&self, ctx: &StageContext) -> Result<(), StageError> {
        let exp = ctx.experiment;
        let demos = read_episodes(input(ctx, StageKind::Demos)?)?;
        let data = chunk_dataset(exp, &demos)?;
        let norms = fit_normalizers(&data);
        let opts = policy_options(exp, data.state_dim, data.action_dim);
        let train = TrainOptions {
            lr: exp.pretrain.learning_rate,
            weight_decay: exp.pretrain.weight_decay as f32,
            shards: self.train_shards,
            ..Default::default()
        };
        let ad = self.device.clone().autodiff();
        let model = seeded_init(&self.device, exp.seed, || DiffusionPolicy::new(&opts, &ad));
        let mut trainer = PolicyTrainer::from_model(opts, train, model);
        let refs = data.step_refs(|_| true);
        let epochs = exp.pretrain.epochs.get();
        let batch = exp.pretrain.batch_size.get() as usize;
        let total = epochs as u64 * refs.len().div_ceil(batch) as u64;
        let mut rng = Rng::new(exp.seed ^ 0x5052_4554);
        self.train_epochs(
            "pretrain",
            epochs,
            &refs,
            batch,
            &mut rng,
            &ctx.output_dir.join("metrics.jsonl"),
            |chunk, rng| {
                let b = learn::policy_batch(&data, chunk, &trainer.opts, &norms, None, &ad);
                let lr = cosine_lr(trainer.train.lr, trainer.steps, total);
                (trainer.step(&b, Some(lr), rng) as f64, None)
            },
        )?;
        save_policy(&ctx.output_dir.join("policy"), &trainer, &norms)?;
        Ok(())
    }

    fn load_chunk_policy(&self, dir: &Path, ddim_steps: usize) -> Result<DiffusionChunkPolicy, StageError> {
        let loaded = load_policy(&dir.join("policy"), &self.device, None)?;
        Ok(DiffusionChunkPolicy::new(loaded.trainer, loaded.normalizers, ddim_steps, &self.device))
    }

    /// Runs the rollout of `seeds`, resuming from the episodes kept in `kept` and keeping each
    /// one there as it ends; returns the episodes in seed order and the first candidate ranking
    /// (kept as well, since a resumed rollout may not decide episode 0 again).
    #[allow(clippy::too_many_arguments, reason = "what deploy and evaluate differ in; each is used once")]
    fn rollouts(
        &self,
        exp: &Experiment,
        seeds: &[u64],
        policy: &DiffusionChunkPolicy,
        scorer: Option<&CriticChunkScorer>,
        candidates: usize,
        source: Source,
        producer: String,
        what: &str,
        kept: resume::Kept,
        cameras: &sim::Cameras,
        starts: &Arc<BTreeMap<u64, RecordedStart>>,
    ) -> Result<(Vec<Episode>, Option<DecisionRecord>), StageError> {
        let done = kept.rollout_episodes(seeds)?;
        let left = done.iter().filter(|e| e.is_none()).count();
        // Many more environments than cores: their steps share the cores through rayon, and
        // every policy call then samples the chunks of up to `MAX_LIVE_ENVS` episodes at once.
        // Rendering is part of a step, so it runs in parallel the same way (each rayon thread
        // keeps its own renderer, `sim::mj`). A finished rollout needs no environment (nor its
        // robot).
        let mut envs =
            if left == 0 { Vec::new() } else { environments(exp, left.clamp(1, MAX_LIVE_ENVS), self.jobs, cameras)? };
        if !starts.is_empty() {
            envs = envs
                .into_iter()
                .map(|inner| {
                    Box::new(FromRecorded { inner, starts: Arc::clone(starts), fault: None }) as Box<dyn Environment>
                })
                .collect();
        }
        // Deploy samples one chunk per decision (and reads no method).
        let choice = if candidates > 1 { methods::choice(exp) } else { rollout::Choice::Best };
        let spec = rollout_spec(exp, policy.opts.action_start(), candidates, choice, source, producer);
        let bar = progress_bar(self.progress, seeds.len() as u64, what);
        let mut successes = done.iter().flatten().filter(|e| e.outcome == Outcome::Success).count();
        bar.inc((seeds.len() - left) as u64);
        let mut on_episode = |e: &Episode, decision: Option<&rollout::Decision>| {
            kept.keep(e)?;
            if let Some(d) = decision {
                kept.keep_decision(&decision_record(d, e))?;
            }
            successes += (e.outcome == Outcome::Success) as usize;
            bar.inc(1);
            bar.set_message(format!("{successes} successes"));
            Ok(())
        };
        let scorer = scorer.map(|s| s as &dyn rollout::ChunkScorer);
        let result = rollout::run_remaining(envs, seeds, done, policy, scorer, &spec, &mut on_episode);
        bar.finish_and_clear();
        let (episodes, decision) = result.map_err(|failure| StageError::Other(Box::new(failure)))?;
        let record = match (decision, episodes.first()) {
            (Some(d), Some(first)) => Some(decision_record(&d, first)),
            _ => kept.decision()?,
        };
        Ok((episodes, record))
    }

    fn deploy(&self, ctx: &StageContext) -> Result<(), StageError> {
        let exp = ctx.experiment;
        let pretrain = input(ctx, StageKind::Pretrain)?;
        let policy = self.load_chunk_policy(pretrain, exp.inference.ddim_steps.get() as usize)?;
        let n = exp.data.rollouts.get() as u64;
        let seeds: Vec<u64> = (0..n).map(|i| sim::episode_seed(exp.seed ^ DEPLOY_DOMAIN, i)).collect();
        let producer = format!("pretrain:{}", ctx.stage.inputs[&StageKind::Pretrain]);
        // D_s and D_f are recorded with the cameras the policy's experiment names, every step.
        let cameras = recorded_cameras(exp);
        let kept = resume::Kept::new(ctx.partial_dir);
        let (episodes, _) = self.rollouts(
            exp,
            &seeds,
            &policy,
            None,
            1,
            Source::Rollout,
            producer,
            "deploy",
            kept,
            &cameras,
            &Arc::default(),
        )?;
        let summary = write_episodes(ctx.output_dir, &episodes, seeds)?;
        tracing::info!(episodes = summary.episodes, successes = summary.successes, "deployment rollouts");
        Ok(())
    }

    fn critic(&self, ctx: &StageContext) -> Result<(), StageError> {
        let exp = ctx.experiment;
        let human = read_labelled_episodes(input(ctx, StageKind::Demos)?)?;
        let rollouts = read_labelled_episodes(input(ctx, StageKind::Deploy)?)?;
        let episodes = methods::compose(exp, human, rollouts);
        let data = chunk_dataset(exp, &episodes)?;
        let norms = fit_normalizers(&data);
        // The method's own critic settings, else `[critic]`'s (what the stage key hashed).
        let settings = methods::critic(exp).ok_or_else(|| fail("this run trains no critic"))?;
        let opts = critic_options(exp, &settings, data.state_dim, data.action_dim);
        let ad = self.device.clone().autodiff();
        let model = seeded_init(&self.device, exp.seed ^ 0xC217, || Critic::new(&opts, &ad));
        let mut trainer = CriticTrainer::from_model(opts, model);
        let refs = data.step_refs(|_| true);
        let epochs = settings.epochs.get();
        let batch = settings.batch_size.get() as usize;
        let mut rng = Rng::new(exp.seed ^ 0x00C2_171C);
        let rules = TdRules { timeout_is_terminal: settings.timeout_is_terminal, rewards: settings.rewards };
        self.train_epochs(
            "critic",
            epochs,
            &refs,
            batch,
            &mut rng,
            &ctx.output_dir.join("metrics.jsonl"),
            |chunk, rng| {
                let b = learn::critic_batch(&data, chunk, &trainer.opts, &norms, rules, rng, &ad);
                let l = trainer.step(&b, None, rng);
                (l.total as f64, Some([l.q as f64, l.v as f64, l.dynamics as f64]))
            },
        )?;
        save_critic(&ctx.output_dir.join("critic"), &trainer, &norms)?;
        Ok(())
    }

    fn load_scorer(&self, dir: &Path) -> Result<CriticChunkScorer, StageError> {
        use burn::module::Module;
        let loaded = load_critic(&dir.join("critic"), &self.device, None)?;
        Ok(CriticChunkScorer {
            critic: loaded.trainer.model.valid(),
            opts: loaded.trainer.opts,
            norms: loaded.normalizers,
            device: self.device.clone(),
        })
    }

    fn label(&self, ctx: &StageContext) -> Result<(), StageError> {
        let exp = ctx.experiment;
        let human = read_labelled_episodes(input(ctx, StageKind::Demos)?)?;
        let rollouts = read_labelled_episodes(input(ctx, StageKind::Deploy)?)?;
        let episodes = methods::compose(exp, human, rollouts);
        let strategy = match exp.actor.conditioning {
            Conditioning::None => return Err(fail("label runs only for a conditioning other than none")),
            Conditioning::Source => labels::Conditioning::Source,
            Conditioning::Outcome => labels::Conditioning::Outcome,
            Conditioning::QMinusV => labels::Conditioning::QMinusV,
            Conditioning::Q => labels::Conditioning::Q,
        };
        let data = chunk_dataset(exp, &episodes)?;
        let refs = data.step_refs(|_| true);
        let (q, v) = match ctx.input(StageKind::Critic) {
            Some(dir) => {
                let scorer = self.load_scorer(dir)?;
                learn::critic_values(&scorer.critic, &scorer.opts, &data, &refs, &scorer.norms, &self.device)
            }
            None => (vec![0.0; refs.len()], vec![0.0; refs.len()]),
        };
        let scores: Vec<ChunkScore> = refs
            .iter()
            .zip(q.iter().zip(&v))
            .map(|(r, (&q, &v))| ChunkScore {
                source: match data.episodes[r.episode as usize].part() {
                    DataPart::Human => ChunkSource::Human,
                    DataPart::Success => ChunkSource::DeploySuccess,
                    DataPart::Failure => ChunkSource::DeployFailure,
                },
                q,
                v,
            })
            .collect();
        let [lo, hi] = exp.actor.percentiles;
        let (conditions, thresholds) = labels::quality_conditions(strategy, &scores, (lo, hi))
            .ok_or_else(|| fail("no labels for this strategy"))?;
        let mut counts = BTreeMap::new();
        for c in &conditions {
            *counts.entry(format!("{c:?}").to_lowercase()).or_insert(0) += 1;
        }
        let mut out = Labels {
            strategy: format!("{:?}", exp.actor.conditioning).to_lowercase(),
            lower: thresholds.map(|t| t.lower),
            upper: thresholds.map(|t| t.upper),
            counts,
            episodes: Vec::new(),
        };
        let uses_critic = ctx.input(StageKind::Critic).is_some();
        // `refs` lists every step in dataset order, so an episode's rows are its span.
        for span in &data.episodes {
            let rows: Vec<usize> = (span.start..span.start + span.len).collect();
            out.episodes.push(EpisodeLabels {
                source: span.source,
                outcome: span.outcome,
                seed: span.seed,
                episode_id: span.episode_id,
                q: if uses_critic { rows.iter().map(|&i| q[i]).collect() } else { Vec::new() },
                v: if uses_critic { rows.iter().map(|&i| v[i]).collect() } else { Vec::new() },
                condition: rows.iter().map(|&i| conditions[i]).collect(),
            });
        }
        tracing::info!(counts = ?out.counts, lower = ?out.lower, upper = ?out.upper, "labels");
        out.write(ctx.output_dir)?;
        Ok(())
    }

    /// Post-training is the method's (`methods::PostTraining::posttrain`): the stage reads the
    /// collected episodes, selects the method's part of `D` and hands them over.
    fn posttrain(&self, ctx: &StageContext) -> Result<(), StageError> {
        let exp = ctx.experiment;
        let method = methods::of(exp.actor.method);
        let data = method.data().ok_or_else(|| fail(format!("method {:?} is not post-trained", exp.actor.method)))?;
        let human = read_labelled_episodes(input(ctx, StageKind::Demos)?)?;
        let rollouts = match ctx.input(StageKind::Deploy) {
            Some(dir) => read_labelled_episodes(dir)?,
            None => Vec::new(),
        };
        let episodes = data.select(exp, human, rollouts);
        method.posttrain(&methods::Posttrain { exec: self, ctx, episodes })
    }

    fn evaluate(&self, ctx: &StageContext) -> Result<(), StageError> {
        let exp = ctx.experiment;
        let started = Instant::now();
        let n = exp.eval.episodes.get() as u64;
        let seeds: Vec<u64> = (0..n).map(|i| sim::episode_seed(exp.eval.seed ^ EVAL_DOMAIN, i)).collect();
        // Evaluation initial states must be new: checked first, before anything is loaded.
        let mut collected = vec![(StageKind::Demos, input(ctx, StageKind::Demos)?)];
        collected.extend(ctx.input(StageKind::Deploy).map(|dir| (StageKind::Deploy, dir)));
        for (kind, dir) in collected {
            refuse_seen_seeds(&seeds, kind, dir, &CollectionSummary::read(dir)?.seeds)?;
        }
        let policy_dir = ctx.input(StageKind::Posttrain).map_or_else(|| input(ctx, StageKind::Pretrain), Ok)?;
        let policy = self.load_chunk_policy(policy_dir, exp.inference.ddim_steps.get() as usize)?;
        let candidates = exp.inference.candidates.get() as usize;
        let scorer = match methods::selection(exp) {
            _ if candidates == 1 => None,
            methods::Selection::ArgmaxMinQ => Some(self.load_scorer(input(ctx, StageKind::Critic)?)?),
            // DQL ranks by its own twin Q, saved with its policy.
            methods::Selection::SoftmaxMinQ => Some(methods::dql::load_scorer(policy_dir, &self.device)?),
        };
        // The checkpoint's own key (the stage that trained it).
        let checkpoint =
            if ctx.input(StageKind::Posttrain).is_some() { StageKind::Posttrain } else { StageKind::Pretrain };
        let producer = format!("{checkpoint}:{}", ctx.stage.inputs[&checkpoint]);
        let kept = resume::Kept::new(ctx.partial_dir);
        // Evaluation stores no episodes (episodes.json holds outcomes), so it renders only what
        // the policy reads: the policy's cameras for the last `H_o` frames before each decision
        // (the rollout asks), nothing for a low-dim policy.
        let rendered = recorded_cameras(exp).on_demand();
        // `eval.starts = "dataset"`: episode i from the dataset's demo i (`check` made sure it
        // has enough); its seed stays the episode's name.
        let starts: BTreeMap<u64, RecordedStart> = match exp.eval.starts {
            crate::config::EvalStarts::Seeds => BTreeMap::new(),
            crate::config::EvalStarts::Dataset => {
                let source = formats::DatasetSource::parse(exp.data.source.as_deref().unwrap_or_default());
                let recorded = formats::recorded_starts(&source)?;
                if recorded.len() < seeds.len() {
                    return Err(StageError::Other(
                        format!(
                            "`{}` records {} starts, eval.episodes is {}",
                            exp.data.source.as_deref().unwrap_or_default(),
                            recorded.len(),
                            seeds.len()
                        )
                        .into(),
                    ));
                }
                seeds.iter().copied().zip(recorded).collect()
            }
        };
        let (episodes, decision) = self.rollouts(
            exp,
            &seeds,
            &policy,
            scorer.as_ref(),
            candidates,
            Source::Rollout,
            producer,
            "evaluate",
            kept,
            &rendered,
            &Arc::new(starts),
        )?;
        let summary = CollectionSummary::of(&episodes, seeds);
        // Episodes of unknown outcome are reported beside the rate, not counted in it.
        let labelled = (summary.episodes - summary.unknown) as u64;
        let ci = wilson_interval(summary.successes as u64, labelled, Z_95);
        let metrics = EvalMetrics {
            episodes: ci.trials,
            successes: ci.successes,
            success_rate: ci.rate,
            ci_low: ci.low,
            ci_high: ci.high,
            unknown: summary.unknown as u64,
            aborted: episodes.iter().filter_map(|e| e.robot.as_ref()).map(|r| r.aborted_attempts as u64).sum(),
            mean_length: summary.mean_length,
            candidates: candidates as u32,
            seconds: started.elapsed().as_secs_f64(),
        };
        if exp.backend != crate::config::Backend::Sim {
            // A robot's evaluation episodes are data too (for `pacl label`, for analysis), and
            // robosuite's (the native simulator's can be run again from their seeds).
            write_episode_files(ctx.output_dir, &episodes)?;
        }
        tracing::info!(success_rate = ci.rate, ci_low = ci.low, ci_high = ci.high, "evaluation");
        let outcomes: Vec<serde_json::Value> = episodes
            .iter()
            .map(|e| {
                serde_json::json!({
                    "seed": e.meta.seed,
                    "success": e.outcome == Outcome::Success,
                    "outcome": e.outcome.name(),
                    "length": e.len(),
                })
            })
            .collect();
        write_json(&ctx.output_dir.join("episodes.json"), &outcomes)?;
        if let Some(record) = decision {
            record.write(ctx.output_dir)?;
        }
        metrics.write(ctx.output_dir)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ExperimentFile;
    use crate::runner::stages_of;

    fn temp_dir(name: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("pacl-pipeline-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn an_evaluation_seed_that_a_collection_used_is_refused_by_name() {
        let dir = Path::new("/store/deploy/0123");
        let err = refuse_seen_seeds(&[5, 9, 42], StageKind::Deploy, dir, &[1, 42, 7]).unwrap_err().to_string();
        assert!(err.contains("evaluation episode 2 has seed 42"), "{err}");
        assert!(err.contains("the deploy stage"), "{err}");
        assert!(err.contains("/store/deploy/0123/summary.json"), "{err}");
        assert!(refuse_seen_seeds(&[5, 9], StageKind::Deploy, dir, &[1, 42, 7]).is_ok());
    }

    /// A recording that lacks a camera the policy reads, a frame of it, or holds it at another
    /// size is refused at the demos stage, naming the episode and what to change.
    #[test]
    fn a_recording_without_the_policys_cameras_at_its_size_is_refused() {
        use crate::episode::Image;
        let toml = "name = \"t\"\ntask = \"lift\"\n[policy]\ncameras = [\"agentview\"]\nimage_size = 8";
        let exp = Experiment::resolve(&toml::from_str::<ExperimentFile>(toml).unwrap(), 0);
        let meta = crate::episode::EpisodeMeta {
            task: "lift".into(),
            source: Source::Human,
            seed: 41,
            episode_id: 3,
            control_hz: 20.0,
            schema_version: crate::episode::EPISODE_SCHEMA_VERSION,
            producer: "okay".into(),
        };
        let image = |size: u32| Image { width: size, height: size, rgb: vec![0; (size * size * 3) as usize] };
        let episode = |frames: &[u32]| {
            let mut observation = Observation::default();
            observation.low_dim.insert("robot0_eef_pos".into(), vec![0.0; 3]);
            let mut e = Episode::new(meta.clone(), 7, &observation);
            for &size in frames {
                observation.images.insert("agentview".into(), image(size));
                e.push(&observation, &[0.0; 7]);
            }
            e
        };
        let refused = |e: Episode| check_recorded_cameras("demos/", &[e], &exp).unwrap_err().to_string();
        assert!(check_recorded_cameras("demos/", &[episode(&[8, 8])], &exp).is_ok());
        let mut without = episode(&[8, 8]);
        without.images.clear();
        let message = refused(without);
        assert!(message.contains("demos/: episode 3 (seed 41) has no frames of camera `agentview`"), "{message}");
        assert!(message.contains("(it has no camera)"), "{message}");
        let mut short = episode(&[8, 8]);
        short.images.get_mut("agentview").unwrap().pop();
        assert!(refused(short).contains("has 1 frames of camera `agentview` for its 2 steps"));
        let message = refused(episode(&[8, 16]));
        assert!(message.contains("holds camera `agentview` at 16×16, policy.image_size is 8"), "{message}");
    }

    #[test]
    fn evaluate_refuses_seeds_that_the_demos_stage_recorded() {
        // data.seed chosen so that the demonstrator's seed domain is the evaluation's: the i-th
        // demonstration attempt starts where the i-th evaluation episode would.
        let eval_seed = 100_000u64;
        let toml = format!(
            "name = \"t\"\ntask = \"lift\"\n[data]\nhuman = 1\nseed = {}\n[eval]\nepisodes = 3\nseed = {eval_seed}\n\
             [actor]\nmethod = \"dp\"\n[inference]\ncandidates = 1",
            eval_seed ^ EVAL_DOMAIN
        );
        let exp = Experiment::resolve(&toml::from_str::<ExperimentFile>(&toml).unwrap(), 0);
        let stages = stages_of(&exp);
        let of = |kind| stages.iter().find(|s| s.kind == kind).unwrap();
        let executor = PaclExecutor { progress: false, ..PaclExecutor::new(1) };
        let root = temp_dir("seeds");
        let (demos, evaluate) = (root.join("demos"), root.join("evaluate"));
        std::fs::create_dir_all(&demos).unwrap();
        std::fs::create_dir_all(&evaluate).unwrap();
        let none = BTreeMap::new();
        let ctx = StageContext {
            experiment: &exp,
            stage: of(StageKind::Demos),
            output_dir: &demos,
            inputs: &none,
            partial_dir: None,
        };
        executor.run(StageKind::Demos, &ctx).unwrap();
        let recorded = CollectionSummary::read(&demos).unwrap().seeds;
        assert!(!recorded.is_empty() && recorded[0] == sim::episode_seed(exp.data.seed, 0), "{recorded:?}");

        // Evaluate takes the demos stage as an input and refuses before it loads any policy
        // (there is none here: the pretrain input is missing).
        assert!(of(StageKind::Evaluate).inputs.contains_key(&StageKind::Demos));
        let inputs = BTreeMap::from([(StageKind::Demos, demos.clone())]);
        let ctx = StageContext {
            experiment: &exp,
            stage: of(StageKind::Evaluate),
            output_dir: &evaluate,
            inputs: &inputs,
            partial_dir: None,
        };
        let err = executor.run(StageKind::Evaluate, &ctx).unwrap_err().to_string();
        let first = sim::episode_seed(eval_seed ^ EVAL_DOMAIN, 0);
        assert!(err.contains(&format!("evaluation episode 0 has seed {first}")), "{err}");
        assert!(err.contains("the demos stage"), "{err}");
        std::fs::remove_dir_all(&root).unwrap();
    }

    /// With cameras set and `obs_keys` not written, the dataset, the policy's encoder and the
    /// critic's `f_ξ` read proprioception and both cameras, no object state; writing `object`
    /// into `obs_keys` keeps it. (Images written by hand: no rendering needed.)
    #[test]
    fn with_cameras_and_unwritten_obs_keys_the_policy_and_the_critic_see_no_object_state() {
        use crate::episode::{EPISODE_SCHEMA_VERSION, EpisodeMeta, Image};
        let cameras = ["agentview", "robot0_eye_in_hand"];
        let file = |extra: &str| {
            let toml =
                format!("name = \"t\"\ntask = \"lift\"\n[policy]\ncameras = {cameras:?}\nimage_size = 24\n{extra}");
            Experiment::resolve(&toml::from_str::<ExperimentFile>(&toml).unwrap(), 0)
        };
        let mut env = sim::make_env(sim::TaskId::Lift).unwrap();
        let mut obs = env.reset(3);
        for camera in cameras {
            obs.images.insert(camera.into(), Image { width: 24, height: 24, rgb: vec![7; 24 * 24 * 3] });
        }
        let meta = EpisodeMeta {
            task: "lift".into(),
            source: Source::Human,
            seed: 3,
            episode_id: 0,
            control_hz: 20.0,
            schema_version: EPISODE_SCHEMA_VERSION,
            producer: "test".into(),
        };
        let mut episode = Episode::new(meta, 7, &obs);
        episode.push(&obs, &[0.0; 7]);
        episode.outcome = Outcome::Success;
        // Proprioception is 3 + 4 + 2 values; Lift's object state 10 more.
        let with_object = "obs_keys = [\"robot0_eef_pos\", \"robot0_eef_quat\", \"robot0_gripper_qpos\", \"object\"]";
        for (extra, dim) in [("", 9), (with_object, 19)] {
            let exp = file(extra);
            let data = chunk_dataset(&exp, std::slice::from_ref(&episode)).unwrap();
            assert_eq!((data.state_dim, data.cameras.len()), (dim, 2), "{extra}");
            let policy = policy_options(&exp, data.state_dim, data.action_dim);
            let critic = critic_options(&exp, &exp.critic, data.state_dim, data.action_dim);
            for encoder in [&policy.encoder, &critic.encoder] {
                assert_eq!((encoder.lowdim_dim, encoder.cameras.len()), (dim, 2), "{extra}");
                assert!(encoder.cameras.iter().all(|c| (c.height, c.crop) == (24, [22, 22])), "{encoder:?}");
            }
        }
        assert!(!file("").policy.obs_keys().contains(&"object".to_string()));
        assert_eq!(
            Experiment::resolve(&toml::from_str("name = \"t\"\ntask = \"lift\"").unwrap(), 0).policy.obs_keys().len(),
            4
        );
    }

    /// With `policy.cameras` set, demos and deploy record both cameras on every step of every
    /// episode they write, at `policy.image_size`.
    #[cfg(feature = "render")]
    #[test]
    fn demos_and_deploy_record_the_policy_s_cameras_on_every_step() {
        let toml = "name = \"t\"\ntask = \"lift\"\nmax_steps = 30\n[data]\nhuman = 2\nrollouts = 3\nprofile = \"better\"\n\
                    [policy]\ndiffusion_steps = 4\ndown_dims = [8, 16]\ndiffusion_step_embed_dim = 8\n\
                    cameras = [\"agentview\", \"robot0_eye_in_hand\"]\nimage_size = 32\n\
                    [pretrain]\nepochs = 1\nbatch_size = 16\n[inference]\nddim_steps = 2\n";
        let exp = Experiment::resolve(&toml::from_str::<ExperimentFile>(toml).unwrap(), 0);
        let stages = stages_of(&exp);
        let of = |kind| stages.iter().find(|s| s.kind == kind).unwrap();
        let executor = PaclExecutor { progress: false, ..PaclExecutor::new(2) };
        let root = temp_dir("cameras");
        let mut inputs = BTreeMap::new();
        for kind in [StageKind::Demos, StageKind::Pretrain, StageKind::Deploy] {
            let dir = root.join(kind.to_string());
            std::fs::create_dir_all(&dir).unwrap();
            let ctx = StageContext {
                experiment: &exp,
                stage: of(kind),
                output_dir: &dir,
                inputs: &inputs,
                partial_dir: None,
            };
            executor.run(kind, &ctx).unwrap();
            inputs.insert(kind, dir);
        }
        for (kind, count) in [(StageKind::Demos, 2), (StageKind::Deploy, 3)] {
            let episodes = read_episodes(&inputs[&kind]).unwrap();
            assert_eq!(episodes.len(), count, "{kind}");
            for e in &episodes {
                assert_eq!(e.images.keys().collect::<Vec<_>>(), ["agentview", "robot0_eye_in_hand"], "{kind}");
                for frames in e.images.values() {
                    assert_eq!(frames.len(), e.len(), "{kind}: one image per step");
                    assert!(frames.iter().all(|f| (f.width, f.height, f.rgb.len()) == (32, 32, 32 * 32 * 3)));
                }
            }
        }
        std::fs::remove_dir_all(&root).unwrap();
    }
}
