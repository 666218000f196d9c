//! The post-training methods of the paper's comparison (`actor.method`), one file each, and the
//! trait they share (diffusion_policy's task-vs-method split: a task is a `sim::TaskId`, a method
//! is a [`PostTraining`]; adding a method is one file here and one value of `config::Method`).
//!
//! Each method says, in its own file:
//! - which part of `D = D_h ∪ D_s ∪ D_f` it post-trains on ([`PostTraining::data`]);
//! - which critic it needs and with which settings ([`PostTraining::critic`]), beside the one that
//!   `N > 1` candidate selection needs anyway ([`critic`]);
//! - its training loss ([`PostTraining::posttrain`], the `posttrain` stage's body);
//! - how it picks an action chunk at run time ([`PostTraining::selection`]);
//! - the rules of its own settings ([`PostTraining::problems`], part of `pacl check`).
//!
//! The pipeline stays the stage orchestration: which stages a run has and what they read follow
//! from these answers (`runner::stages::When`), and the `posttrain` stage hands its inputs to the
//! method. `docs/methods.md` records each method's choices.

pub mod dp;
pub mod dp_posttrain;
pub mod dql;
pub mod idql;
pub mod pacl;
pub mod rise;
pub mod self_imitation;
pub mod ssdf;
pub mod sub;

use std::collections::BTreeMap;
use std::path::Path;

use crate::config::validate::Problem;
use crate::config::{Count, Critic, Experiment, Method};
use crate::dataset::{ChunkDataset, StepRef};
use crate::episode::{Episode, Outcome};
use crate::model::adapter::Condition;
use crate::model::checkpoint::{load_policy, save_policy};
use crate::model::rng::Rng;
use crate::model::seeded_init;
use crate::model::trainer::{PolicyTrainer, TrainOptions};
use crate::pipeline::PaclExecutor;
use crate::pipeline::learn::{self, TwoRateStep, cosine_lr};
use crate::runner::{StageContext, StageError, StageKind};

/// The part of `D` a method post-trains on. Each part is further cut to the experiment's
/// `data.use_human`, `use_success` and `use_failure` (the first episodes of each, in collection
/// order).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TrainingData {
    /// `D_h`, the human demonstrations.
    Human,
    /// `D_h ∪ D_s`: demonstrations and successful rollouts.
    HumanAndSuccess,
    /// All of `D`, failed rollouts included.
    All,
}

impl TrainingData {
    /// Whether this part of `D` includes deployment rollouts.
    pub fn reads_rollouts(self) -> bool {
        self != TrainingData::Human
    }

    /// The episodes of `D` this part selects from the collected ones: the first `use_*`
    /// episodes of each part, in collection order.
    pub fn select(self, exp: &Experiment, human: Vec<Episode>, rollouts: Vec<Episode>) -> Vec<Episode> {
        let rollouts = match self {
            TrainingData::Human => Vec::new(),
            TrainingData::HumanAndSuccess => rollouts.into_iter().filter(|e| e.outcome == Outcome::Success).collect(),
            TrainingData::All => rollouts,
        };
        compose(exp, human, rollouts)
    }
}

/// Takes the composition `D_h, D_s, D_f` from collected episodes: the first `use_*` episodes of
/// each part, in collection order (also the critic's and the label stage's `D`).
pub fn compose(exp: &Experiment, human: Vec<Episode>, rollouts: Vec<Episode>) -> Vec<Episode> {
    let take = |count: Count, eps: Vec<Episode>| {
        let n = count.resolve(eps.len() as u32) as usize;
        eps.into_iter().take(n)
    };
    let (success, failure): (Vec<Episode>, Vec<Episode>) =
        rollouts.into_iter().partition(|e| e.outcome == Outcome::Success);
    take(exp.data.use_human, human)
        .chain(take(exp.data.use_success, success))
        .chain(take(exp.data.use_failure, failure))
        .collect()
}

/// How a method picks the chunk to execute among the `inference.candidates` it samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Selection {
    /// `N = 1`: the one sample. `N > 1`: the candidate of highest `min_j Q_j` of the run's critic
    /// (over the whole chunk for a chunk critic, over its first action for a one-step critic).
    ArgmaxMinQ,
    /// DQL's: `N > 1` candidates scored by `min_j Q̄_j` of the method's own twin Q, saved with
    /// its policy in the posttrain output (no `critic` stage), and one of them *drawn* from
    /// `softmax(min Q / [dql] temperature)`, by a generator seeded from the episode's seed.
    SoftmaxMinQ,
}

impl Selection {
    /// Whether `N > 1` candidates are scored by the `critic` stage's critic (else by a Q that
    /// the method trains in its own post-training).
    pub fn uses_critic_stage(self) -> bool {
        match self {
            Selection::ArgmaxMinQ => true,
            Selection::SoftmaxMinQ => false,
        }
    }

    /// How the rollout engine picks among the scored candidates of `exp`'s run.
    pub fn choice(self, exp: &Experiment) -> crate::rollout::Choice {
        match self {
            Selection::ArgmaxMinQ => crate::rollout::Choice::Best,
            Selection::SoftmaxMinQ => crate::rollout::Choice::Softmax { temperature: exp.dql.temperature as f32 },
        }
    }
}

/// What the `posttrain` stage hands a method: the executor (device, shards, progress), the
/// stage's context (inputs, output directory) and the episodes the method trains on.
pub struct Posttrain<'a> {
    pub exec: &'a PaclExecutor,
    pub ctx: &'a StageContext<'a>,
    /// The post-training set, as [`PostTraining::data`] selected it.
    pub episodes: Vec<Episode>,
}

impl Posttrain<'_> {
    pub fn experiment(&self) -> &Experiment {
        self.ctx.experiment
    }

    /// The finished output of input stage `kind`, which the stage table says this stage takes.
    pub fn input(&self, kind: StageKind) -> Result<&Path, StageError> {
        self.ctx
            .input(kind)
            .ok_or_else(|| StageError::Failed(format!("{} needs the output of {kind}", self.ctx.stage.kind)))
    }
}

/// One post-training method.
pub trait PostTraining: Sync {
    /// The `actor.method` value this is.
    fn method(&self) -> Method;

    /// What it post-trains on; `None` for a method that is not post-trained (`dp`).
    fn data(&self) -> Option<TrainingData>;

    /// The critic the method itself needs (to train or to select with), with its settings;
    /// `None` if it needs none of its own. Selection among `N > 1` candidates and Q-based labels
    /// need a critic whatever the method: [`critic`] adds that one.
    fn critic(&self, _exp: &Experiment) -> Option<Critic> {
        None
    }

    /// Whether its post-training reads the critic stage's output.
    fn posttrain_reads_critic(&self) -> bool {
        false
    }

    /// How it picks a chunk at run time.
    fn selection(&self) -> Selection {
        Selection::ArgmaxMinQ
    }

    /// What makes a run of this method meaningless (beyond the generic rules of
    /// `config::validate`), each blamed on a field.
    fn problems(&self, _exp: &Experiment) -> Vec<Problem> {
        Vec::new()
    }

    /// The post-training itself: reads `p`'s inputs, writes `policy/` and `metrics.jsonl` into
    /// the stage's output directory.
    fn posttrain(&self, p: &Posttrain<'_>) -> Result<(), StageError>;
}

/// The implementation of `method`: an exhaustive `match`, so a new `config::Method` value does not
/// compile until its file is written.
pub fn of(method: Method) -> &'static dyn PostTraining {
    match method {
        Method::Dp => &dp::Dp,
        Method::DpPosttrain => &dp_posttrain::DpPosttrain,
        Method::Sub => &sub::Sub,
        Method::SelfImitation => &self_imitation::SelfImitation,
        Method::Ssdf => &ssdf::Ssdf,
        Method::Dql => &dql::Dql,
        Method::Idql => &idql::Idql,
        Method::Rise => &rise::Rise,
        Method::Pacl => &pacl::Pacl,
    }
}

/// The implementation of `exp`'s method.
fn method_of(exp: &Experiment) -> &'static dyn PostTraining {
    of(exp.actor.method)
}

/// The critic a run trains in its `critic` stage, with the settings it is trained with: the
/// method's own ([`PostTraining::critic`]), else the `[critic]` table's when candidates are
/// ranked by it ([`ranks_with_critic`]) or labels are computed from Q; `None` when no critic
/// stage runs.
pub fn critic(exp: &Experiment) -> Option<Critic> {
    method_of(exp).critic(exp).or_else(|| {
        let needs = ranks_with_critic(exp) || (labels(exp) && exp.actor.conditioning.uses_critic());
        needs.then(|| exp.critic.clone())
    })
}

/// Whether the run ranks `N > 1` candidates by the `critic` stage's critic at evaluation
/// (DQL ranks them by its own Q, from its posttrain output).
pub fn ranks_with_critic(exp: &Experiment) -> bool {
    exp.inference.candidates.get() > 1 && method_of(exp).selection().uses_critic_stage()
}

/// How `exp`'s method selects among its candidates at run time.
pub fn selection(exp: &Experiment) -> Selection {
    method_of(exp).selection()
}

/// How `exp`'s run picks a chunk among its scored candidates.
pub fn choice(exp: &Experiment) -> crate::rollout::Choice {
    selection(exp).choice(exp)
}

/// Whether the run has a `critic` stage.
pub fn uses_critic(exp: &Experiment) -> bool {
    critic(exp).is_some()
}

/// Whether the policy is post-trained.
pub fn posttrains(exp: &Experiment) -> bool {
    method_of(exp).data().is_some()
}

/// Whether post-training reads deployment rollouts.
pub fn posttrain_uses_rollouts(exp: &Experiment) -> bool {
    method_of(exp).data().is_some_and(TrainingData::reads_rollouts)
}

/// Whether the post-training reads the critic stage's output.
pub fn posttrain_reads_critic(exp: &Experiment) -> bool {
    method_of(exp).posttrain_reads_critic()
}

/// Whether chunks are labelled with quality conditions (the label stage runs).
pub fn labels(exp: &Experiment) -> bool {
    posttrains(exp) && exp.actor.conditioning != crate::config::Conditioning::None
}

/// Width of the condition adapter's embedding.
const ADAPTER_EMBED: usize = 32;

/// Looks up the condition of each step of a post-training set (PACL's labels).
pub(crate) type StepConditions<'a> = dyn Fn(&ChunkDataset, &[StepRef]) -> Result<Vec<Condition>, StageError> + 'a;

/// Gives each step of a post-training set the weight of its loss; 0 leaves it out (SSDF).
pub(crate) type StepWeights<'a> = dyn Fn(&ChunkDataset, &[StepRef]) -> Result<Vec<f32>, StageError> + 'a;

/// What an imitation-loss method adds to plain fine-tuning: per-step conditions, per-step
/// weights, or neither.
#[derive(Default, Clone, Copy)]
pub(crate) struct Supervision<'a> {
    pub conditions: Option<&'a StepConditions<'a>>,
    pub weights: Option<&'a StepWeights<'a>>,
}

/// Fine-tunes the pretrained policy (its EMA weights) on `p.episodes` with the denoising loss,
/// at the paper's two learning rates and a cosine schedule (SPEC "The Q-conditioned actor"):
/// unconditioned unless `how.conditions` is given, else with a freshly initialised condition
/// adapter and each step's condition looked up by [`StepRef`]; every step weighs 1 in the loss
/// unless `how.weights` is given, else the loss is the weighted mean `Σ w ℓ / Σ w` over the steps
/// of weight > 0. Shared by every method whose loss is imitation.
pub(crate) fn fine_tune(p: &Posttrain<'_>, how: Supervision<'_>) -> Result<(), StageError> {
    let exp = p.experiment();
    let (exec, device) = (p.exec, &p.exec.device);
    let data = crate::pipeline::chunk_dataset(exp, &p.episodes)?;
    let mut refs = data.step_refs(|_| true);
    let weights = match how.weights {
        Some(weigh) => {
            let all = weigh(&data, &refs)?;
            let kept: Vec<(StepRef, f32)> =
                refs.iter().zip(all).filter(|(_, w)| *w > 0.0).map(|(r, w)| (*r, w)).collect();
            if kept.is_empty() {
                return Err(StageError::Failed("post-training would see no data: every step has weight 0".into()));
            }
            refs = kept.iter().map(|(r, _)| *r).collect();
            Some(kept.into_iter().map(|(_, w)| w).collect::<Vec<f32>>())
        }
        None => None,
    };
    let conditions = match how.conditions {
        Some(lookup) => Some(lookup(&data, &refs)?),
        None => None,
    };
    let pretrain = p.input(StageKind::Pretrain)?;
    let loaded = load_policy(&pretrain.join("policy"), device, None)?;
    let norms = loaded.normalizers;
    let mut opts = loaded.trainer.opts.clone();
    let model = loaded.trainer.ema.model;
    let model = if conditions.is_some() {
        opts.adapter_embed_dim = Some(ADAPTER_EMBED);
        // The adapter's embedding is the only freshly drawn parameter.
        let feature_dim = opts.encoder.feature_dim();
        seeded_init(device, exp.seed ^ 0x9057, || model.with_adapter(ADAPTER_EMBED, feature_dim, device))
    } else {
        model
    };
    let train = TrainOptions {
        lr: exp.actor.learning_rate,
        weight_decay: exp.pretrain.weight_decay as f32,
        shards: exec.train_shards,
        ..Default::default()
    };
    let mut trainer = PolicyTrainer::from_model(opts, train, model);
    let mut two_rate = TwoRateStep::new(exp.pretrain.weight_decay as f32);
    let epochs = exp.actor.epochs.get();
    let batch = exp.actor.batch_size.get() as usize;
    let total = epochs as u64 * refs.len().div_ceil(batch) as u64;
    let index: BTreeMap<StepRef, usize> = refs.iter().enumerate().map(|(i, r)| (*r, i)).collect();
    let mut rng = Rng::new(exp.seed ^ 0x9057_7241);
    let ad = device.clone().autodiff();
    exec.train_epochs(
        "posttrain",
        epochs,
        &refs,
        batch,
        &mut rng,
        &p.ctx.output_dir.join("metrics.jsonl"),
        |chunk, rng| {
            let c = conditions.as_ref().map(|all| chunk.iter().map(|r| all[index[r]]).collect());
            let mut b = learn::policy_batch(&data, chunk, &trainer.opts, &norms, c, &ad);
            if let Some(all) = &weights {
                // Each row's weight over its whole predicted sequence: the denoising loss's mask.
                let h = trainer.opts.horizon;
                let rows = chunk.iter().flat_map(|r| std::iter::repeat_n(all[index[r]], h)).collect();
                b.action_mask = Some(crate::model::tensor_from_vec(rows, [chunk.len(), h], &ad));
            }
            let step = trainer.steps;
            let lr = cosine_lr(exp.actor.learning_rate, step, total);
            let encoder_lr = cosine_lr(exp.actor.encoder_learning_rate, step, total);
            (two_rate.step(&mut trainer, &b, lr, encoder_lr, rng) as f64, None)
        },
    )?;
    save_policy(&p.ctx.output_dir.join("policy"), &trainer, &norms)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_method_is_its_own_value() {
        let all = [
            Method::Dp,
            Method::DpPosttrain,
            Method::Sub,
            Method::SelfImitation,
            Method::Ssdf,
            Method::Dql,
            Method::Idql,
            Method::Rise,
            Method::Pacl,
        ];
        for method in all {
            assert_eq!(of(method).method(), method);
        }
    }
}
