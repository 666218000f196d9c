//! The pipeline's stages and the ONE table that says, for each stage, which configuration fields
//! it reads, which stages feed it and which version of its code it is. A stage's key is the hash
//! of exactly those fields, its inputs' keys and its version, so two runs that agree on them
//! share the stage's output, and a change of code that changes the output (a bumped version)
//! computes it afresh.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::config::{Experiment, stable_hash};

/// Bump when the layout of every stage's output changes (the store's format), so every cached
/// output is recomputed. A change of one stage's code bumps that stage's
/// [`StageSpec::version`] instead.
pub const STAGE_FORMAT_VERSION: u32 = 1;

/// A stage of a run, in pipeline order (SPEC.md "Pipeline stages").
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum StageKind {
    /// Collect `D_h` with the scripted demonstrator (or import a recorded dataset).
    Demos,
    /// Train the Diffusion Policy `π_θ0` on `D_h`.
    Pretrain,
    /// Roll out `π_θ0` autonomously: `D_s ∪ D_f` with outcomes.
    Deploy,
    /// Train the critic on `D`.
    Critic,
    /// Turn critic values into quality conditions `c_t`.
    Label,
    /// Fine-tune the policy from `π_θ0`.
    Posttrain,
    /// Closed-loop success rate with `N` candidates.
    Evaluate,
}

impl StageKind {
    pub const ALL: [StageKind; 7] = [
        StageKind::Demos,
        StageKind::Pretrain,
        StageKind::Deploy,
        StageKind::Critic,
        StageKind::Label,
        StageKind::Posttrain,
        StageKind::Evaluate,
    ];

    pub fn name(self) -> &'static str {
        match self {
            StageKind::Demos => "demos",
            StageKind::Pretrain => "pretrain",
            StageKind::Deploy => "deploy",
            StageKind::Critic => "critic",
            StageKind::Label => "label",
            StageKind::Posttrain => "posttrain",
            StageKind::Evaluate => "evaluate",
        }
    }

    /// This stage's row of [`STAGES`].
    pub fn spec(self) -> &'static StageSpec {
        &STAGES[self as usize]
    }

    /// The version of this stage's code ([`StageSpec::version`]).
    pub fn version(self) -> u32 {
        self.spec().version
    }
}

impl std::fmt::Display for StageKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A condition on a run's configuration: when a stage runs, or when it takes an input.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum When {
    Always,
    /// A critic is trained (`N > 1`, Q-based labels, or a critic-based method).
    UsesCritic,
    /// Deployment rollouts are needed (by the critic or by post-training).
    UsesRollouts,
    /// Chunks get quality conditions (`actor.conditioning != "none"`).
    Labels,
    /// Labels are computed from critic values (`q`, `q-minus-v`).
    QLabels,
    /// The policy is post-trained (`actor.method != "dp"`).
    Posttrains,
    /// Post-training reads rollouts (every method but `dp`, `dp-posttrain`).
    PosttrainUsesRollouts,
    /// The post-training method itself reads the critic stage's output
    /// (`methods::PostTraining::posttrain_reads_critic`).
    MethodUsesQ,
    /// Candidates are ranked by the critic stage's critic at inference (`N > 1`, and a method
    /// that does not rank by its own Q: `methods::ranks_with_critic`).
    RanksCandidates,
}

impl When {
    pub fn holds(self, exp: &Experiment) -> bool {
        use crate::methods;
        match self {
            When::Always => true,
            When::UsesCritic => methods::uses_critic(exp),
            When::UsesRollouts => methods::uses_critic(exp) || methods::posttrain_uses_rollouts(exp),
            When::Labels => methods::labels(exp),
            When::QLabels => methods::labels(exp) && exp.actor.conditioning.uses_critic(),
            When::Posttrains => methods::posttrains(exp),
            When::PosttrainUsesRollouts => methods::posttrain_uses_rollouts(exp),
            When::MethodUsesQ => methods::posttrain_reads_critic(exp),
            When::RanksCandidates => methods::ranks_with_critic(exp),
        }
    }
}

/// One row of the stage table.
#[derive(Debug)]
pub struct StageSpec {
    pub kind: StageKind,
    /// The version of the stage's code; part of its key. Bump it in the same commit as any change
    /// that makes the stage write something else from the same reads and inputs (a fix, another
    /// initialisation, a simulator or encoder change it runs), so no run reuses an output of the
    /// old code; outputs that only follow from a changed input need no bump, their input's key
    /// changed. `versions_and_keys_are_pinned` fails until the pin is updated too, so every
    /// change is deliberate (docs/pipeline.md, "Stage keys and versions").
    pub version: u32,
    /// When a run has this stage.
    pub runs_when: When,
    /// The configuration fields the stage reads (dotted paths of [`Experiment`]; a section name
    /// means all of its fields). Executors must read nothing else: it is all that is guaranteed
    /// equal across the runs that share the stage.
    pub reads: &'static [&'static str],
    /// The stages whose outputs it reads, each under a condition.
    pub inputs: &'static [(StageKind, When)],
}

use StageKind as S;

/// The stage table: stage → the fields it reads → its input stages.
pub static STAGES: [StageSpec; 7] = [
    StageSpec {
        kind: S::Demos,
        version: 8,
        runs_when: When::Always,
        reads: &[
            "task",
            "backend",
            "robot",
            "max_steps",
            "data.human",
            "data.source",
            "data.profile",
            "data.seed",
            "policy.cameras",
            "policy.image_size",
        ],
        inputs: &[],
    },
    StageSpec {
        kind: S::Pretrain,
        version: 2,
        runs_when: When::Always,
        reads: &["task", "policy", "pretrain", "seed"],
        inputs: &[(S::Demos, When::Always)],
    },
    StageSpec {
        kind: S::Deploy,
        version: 8,
        runs_when: When::UsesRollouts,
        reads: &[
            "task",
            "backend",
            "robot",
            "max_steps",
            "data.rollouts",
            "inference.ddim_steps",
            // The cameras it records (pretrain's key holds them too; named for what deploy does).
            "policy.cameras",
            "policy.image_size",
            "seed",
        ],
        inputs: &[(S::Pretrain, When::Always)],
    },
    StageSpec {
        kind: S::Critic,
        version: 3,
        runs_when: When::UsesCritic,
        reads: &[
            "critic",
            "data.use_human",
            "data.use_success",
            "data.use_failure",
            "policy.obs_horizon",
            "policy.action_horizon",
            "policy.obs_keys",
            "policy.cameras",
            "policy.image_size",
            // Its image encoders' crop and width (`f_ξ`, of the policy encoder's kind).
            "policy.crop_size",
            "policy.image_encoder_width",
            "seed",
        ],
        inputs: &[(S::Demos, When::Always), (S::Deploy, When::Always)],
    },
    StageSpec {
        kind: S::Label,
        version: 1,
        runs_when: When::Labels,
        reads: &["actor.conditioning", "actor.percentiles", "data.use_human", "data.use_success", "data.use_failure"],
        inputs: &[(S::Demos, When::Always), (S::Deploy, When::Always), (S::Critic, When::QLabels)],
    },
    StageSpec {
        kind: S::Posttrain,
        version: 2,
        runs_when: When::Posttrains,
        reads: &[
            "actor.method",
            "actor.conditioning",
            "actor.epochs",
            "actor.batch_size",
            "actor.learning_rate",
            "actor.encoder_learning_rate",
            // A method's own table (`null` while it holds the defaults).
            "ssdf",
            "dql",
            "rise",
            "data.use_human",
            "data.use_success",
            "data.use_failure",
            "seed",
        ],
        inputs: &[
            (S::Demos, When::Always),
            (S::Pretrain, When::Always),
            (S::Deploy, When::PosttrainUsesRollouts),
            (S::Label, When::Labels),
            (S::Critic, When::MethodUsesQ),
        ],
    },
    StageSpec {
        kind: S::Evaluate,
        version: 6,
        runs_when: When::Always,
        // `data.source` only with `eval.starts = "dataset"`, whose starts it reads
        // ([`read_value`]).
        reads: &["task", "backend", "robot", "max_steps", "inference", "eval", "data.source"],
        // Demos and deploy for the seeds they used: evaluation refuses to reuse one.
        inputs: &[
            (S::Demos, When::Always),
            (S::Pretrain, When::Always),
            (S::Deploy, When::UsesRollouts),
            (S::Posttrain, When::Posttrains),
            (S::Critic, When::RanksCandidates),
        ],
    },
];

/// A stage's cache key (16 hex digits).
pub type StageKey = String;

/// One stage of one run, with its key.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageInstance {
    pub kind: StageKind,
    pub key: StageKey,
    /// The values of the fields it reads, by path.
    pub reads: BTreeMap<String, serde_json::Value>,
    /// Its input stages' keys.
    pub inputs: BTreeMap<StageKind, StageKey>,
    /// The version of the stage's code that computes it ([`StageSpec::version`]).
    #[serde(default)]
    pub version: u32,
    /// The digests of the labels manifests (`pacl label`) of the collections it learns outcomes
    /// from, by collection (`demos`, `deploy`): part of the key, so that a relabel runs the stage
    /// again. (A manifest beside `data.source` is in that source's contents digest already.) Empty (and absent from the key, which
    /// is then what it was before manifests existed) without a manifest.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub relabels: BTreeMap<String, String>,
}

/// The configuration as the stages read it: [`Experiment::to_json`] with `critic` replaced by the
/// critic the run's critic stage trains (`methods::critic`: the method's own settings, e.g.
/// IDQL's one-step critic with `[idql]`'s expectile, else the `[critic]` table), so that the
/// critic stage's key is the hash of what it trains and a method's own critic is shared by
/// exactly the runs that train the same one.
pub fn stage_view(exp: &Experiment) -> serde_json::Value {
    let mut json = exp.to_json();
    if let Some(critic) = crate::methods::critic(exp) {
        json["critic"] = serde_json::to_value(critic).expect("the critic settings serialise");
    }
    json
}

/// The fields of `[robot]` that say where the robot is reached and how long to wait for it, not
/// what it is or what it is asked to do: they never enter a key, so a robot at a new address (a
/// restarted server on a new port) keeps its cached stages. The robot is identified by
/// `robot.identity`, which the client checks against the robot's own capabilities.
const ROBOT_REACH: [&str; 3] = ["address", "watchdog_ms", "grace_s"];

/// Read fields that enter a key only when set: added after keys existed, unset they mean what
/// the key meant before (the image encoder's defaults), so they move no existing key.
const ENTERS_WHEN_SET: [&str; 2] = ["policy.crop_size", "policy.image_encoder_width"];

/// Whether `kind` reads `path` only in some runs, and so leaves it out of its key in the others
/// (the evaluate stage's `data.source`, read for `eval.starts = "dataset"`: added after keys
/// existed, it moved no key of a run that starts from seeds).
fn read_only_when_used(kind: StageKind, path: &str) -> bool {
    kind == StageKind::Evaluate && path == "data.source"
}

/// The value of `path` as `kind`'s key reads it from `json` (the run's [`stage_view`]): `null`
/// where the run does not use it ([`read_only_when_used`]), else [`key_value`].
fn read_value(exp: &Experiment, kind: StageKind, path: &str, json: &serde_json::Value) -> serde_json::Value {
    if read_only_when_used(kind, path) && exp.eval.starts == crate::config::EvalStarts::Seeds {
        return serde_json::Value::Null;
    }
    key_value(kind, path, crate::config::experiment::lookup(json, path))
}

/// The value of a read field as it enters `kind`'s key: `robot` without where it is reached,
/// `data.source` with a digest of what it names, and the demos stage's `backend = "robosuite"`
/// as `sim`: robosuite's bridge has no demonstrator, so its `D_h` is the native simulator's (or
/// `data.source`'s), the same episodes, and a policy pretrained on them is evaluated on both.
fn key_value(kind: StageKind, path: &str, value: serde_json::Value) -> serde_json::Value {
    match (path, value) {
        ("backend", serde_json::Value::String(backend)) if kind == StageKind::Demos && backend == "robosuite" => {
            serde_json::Value::String("sim".into())
        }
        // A task's scene revision, once it has one (`sim::TaskId::scene_revision`).
        ("task", serde_json::Value::String(name)) => {
            match name.parse::<crate::sim::TaskId>().map(crate::sim::TaskId::scene_revision) {
                Ok(revision) if revision > 0 => serde_json::json!({ "name": name, "scene_revision": revision }),
                _ => serde_json::Value::String(name),
            }
        }
        ("robot", serde_json::Value::Object(mut fields)) => {
            for field in ROBOT_REACH {
                fields.remove(field);
            }
            serde_json::Value::Object(fields)
        }
        // A recorded dataset enters by its contents too, so an edited file (or directory) is
        // never mistaken for the one an output was computed from.
        ("data.source", serde_json::Value::String(source)) => {
            let digest = crate::formats::source_digest(&source);
            serde_json::json!({ "path": source, "digest": digest })
        }
        (_, value) => value,
    }
}

/// The stages a run has, in pipeline order, with their keys.
pub fn stages_of(exp: &Experiment) -> Vec<StageInstance> {
    stages_with_labels(exp, &|_, _| None)
}

/// The stages that read outcomes from their input collections, with those collections' labels
/// manifests applied (`pipeline::read_labelled_episodes`).
const READS_RELABELS: [StageKind; 3] = [StageKind::Critic, StageKind::Label, StageKind::Posttrain];

/// [`stages_of`] with the labels manifests found in `store` in the keys of the stages that read
/// them: what a `pacl run` on that store executes. A manifest beside `data.source` needs no
/// entry: it is one of the files of the source's contents digest ([`key_value`]).
pub fn stages_in(exp: &Experiment, store: &super::Store) -> Vec<StageInstance> {
    stages_with_labels(exp, &|kind, key| {
        let dir = store.stage_dir(kind, key).join("episodes");
        let text = std::fs::read_to_string(dir.join(crate::episode_file::LABEL_MANIFEST)).ok()?;
        Some(stable_hash("labels", &serde_json::Value::String(text)))
    })
}

fn stages_with_labels(exp: &Experiment, manifest: &dyn Fn(StageKind, &str) -> Option<String>) -> Vec<StageInstance> {
    let json = stage_view(exp);
    let mut keys: BTreeMap<StageKind, StageKey> = BTreeMap::new();
    let mut out = Vec::new();
    for spec in &STAGES {
        if !spec.runs_when.holds(exp) {
            continue;
        }
        let reads: BTreeMap<String, serde_json::Value> = spec
            .reads
            .iter()
            .map(|path| (path.to_string(), read_value(exp, spec.kind, path, &json)))
            .filter(|(path, value)| {
                !(value.is_null() && (ENTERS_WHEN_SET.contains(&path.as_str()) || read_only_when_used(spec.kind, path)))
            })
            .collect();
        let inputs: BTreeMap<StageKind, StageKey> = spec
            .inputs
            .iter()
            .filter(|(_, when)| when.holds(exp))
            .map(|(kind, _)| {
                let key = keys.get(kind).unwrap_or_else(|| panic!("{} reads {kind}, which the run lacks", spec.kind));
                (*kind, key.clone())
            })
            .collect();
        let mut relabels = BTreeMap::new();
        if READS_RELABELS.contains(&spec.kind) {
            for (kind, key) in inputs.iter().filter(|(k, _)| matches!(k, StageKind::Demos | StageKind::Deploy)) {
                if let Some(digest) = manifest(*kind, key) {
                    relabels.insert(kind.name().to_string(), digest);
                }
            }
        }
        let mut hashed = serde_json::json!({ "reads": reads, "inputs": inputs, "version": spec.version });
        if !relabels.is_empty() {
            hashed["relabels"] = serde_json::to_value(&relabels).expect("digests serialise");
        }
        let key = stable_hash(&format!("stage/{}/v{STAGE_FORMAT_VERSION}", spec.kind), &hashed);
        keys.insert(spec.kind, key.clone());
        out.push(StageInstance { kind: spec.kind, key, reads, inputs, version: spec.version, relabels });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{ExperimentFile, fields};

    fn exp(extra: &str) -> Experiment {
        let file: ExperimentFile = toml::from_str(&format!("name = \"t\"\ntask = \"square\"\n{extra}")).unwrap();
        Experiment::resolve(&file, 0)
    }

    fn key(e: &Experiment, kind: StageKind) -> Option<String> {
        stages_of(e).into_iter().find(|s| s.kind == kind).map(|s| s.key)
    }

    #[test]
    fn table_rows_are_in_pipeline_order_and_read_real_fields() {
        for (i, spec) in STAGES.iter().enumerate() {
            assert_eq!(spec.kind as usize, i);
            for path in spec.reads {
                assert!(path == &"seed" || fields::get(path).is_some(), "{} reads unknown field {path}", spec.kind);
            }
            for (input, _) in spec.inputs {
                assert!(*input < spec.kind, "{} takes a later stage {input} as input", spec.kind);
            }
        }
    }

    #[test]
    fn pacl_has_every_stage_and_dp_only_three() {
        let all: Vec<StageKind> = stages_of(&exp("")).iter().map(|s| s.kind).collect();
        assert_eq!(all, StageKind::ALL);
        let dp: Vec<StageKind> =
            stages_of(&exp("[actor]\nmethod = \"dp\"\n[inference]\ncandidates = 1")).iter().map(|s| s.kind).collect();
        assert_eq!(dp, [S::Demos, S::Pretrain, S::Evaluate]);
    }

    /// Changing a version, or what enters a key, recomputes cached outputs: it must be
    /// deliberate, so both are pinned here (update the pins in the commit that bumps).
    #[test]
    fn a_labels_manifest_enters_the_keys_of_the_stages_that_read_outcomes() {
        use crate::episode::{Labeller, Outcome};
        use crate::episode_file::{EpisodeLabel, LabelManifest};
        let e = exp("");
        let root = std::env::temp_dir().join(format!("pacl-stages-relabel-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let store = crate::runner::Store::new(&root);
        let keys = |stages: Vec<StageInstance>| -> Vec<(StageKind, String)> {
            stages.into_iter().map(|s| (s.kind, s.key)).collect()
        };
        let plain = keys(stages_in(&e, &store));
        assert_eq!(plain, keys(stages_of(&e)), "no manifest: the keys of old");
        let deploy = store.stage_dir(S::Deploy, &key(&e, S::Deploy).unwrap()).join("episodes");
        std::fs::create_dir_all(&deploy).unwrap();
        let label = |outcome| {
            let labels = [(3, EpisodeLabel { seed: 9, outcome, labelled_by: Labeller::Operator })];
            LabelManifest { labels: labels.into_iter().collect() }.write(&deploy).unwrap();
            keys(stages_in(&e, &store))
        };
        let (success, failure) = (label(Outcome::Success), label(Outcome::Failure));
        for ((kind, before), ((_, s), (_, f))) in plain.iter().zip(success.iter().zip(&failure)) {
            let reads = matches!(kind, S::Critic | S::Label | S::Posttrain | S::Evaluate);
            assert_eq!(before != s, reads, "{kind}: a relabel moves the key exactly of what reads it");
            assert_eq!(s != f, reads, "{kind}: another label, another key");
        }
        let label_stage = stages_in(&e, &store).into_iter().find(|s| s.kind == S::Label).unwrap();
        assert_eq!(label_stage.relabels.keys().collect::<Vec<_>>(), ["deploy"]);
        std::fs::remove_dir_all(&root).unwrap();
    }

    /// A task's scene revision enters the keys of the stages that read `task` once it is above
    /// 0, and leaves every other task's keys as they were.
    #[test]
    fn a_tasks_scene_revision_enters_the_keys_of_its_stages() {
        let keys = |task: &str| -> Vec<StageInstance> {
            let file: ExperimentFile = toml::from_str(&format!("name = \"t\"\ntask = \"{task}\"\n")).unwrap();
            stages_of(&Experiment::resolve(&file, 0))
        };
        assert!(crate::sim::TaskId::Transport.scene_revision() > 0);
        let transport = keys("transport");
        assert!(transport.iter().any(|s| s.kind == S::Demos && s.reads.contains_key("task")));
        for stage in transport {
            if let Some(task) = stage.reads.get("task") {
                assert_eq!(task, &serde_json::json!({ "name": "transport", "scene_revision": 1 }), "{}", stage.kind);
            }
        }
        assert_eq!(crate::sim::TaskId::Square.scene_revision(), 0);
        let demos = keys("square").into_iter().find(|s| s.kind == S::Demos).unwrap();
        assert_eq!(demos.reads["task"], serde_json::json!("square"));
    }

    #[test]
    fn versions_and_keys_are_pinned() {
        let versions: Vec<(StageKind, u32)> = StageKind::ALL.iter().map(|k| (*k, k.version())).collect();
        assert_eq!(
            versions,
            [
                // 2: summary.json records every episode seed that decided the set (issue 10);
                // 3: the simulator's fidelity fixes (issue 11); 4: summary.json counts unknown
                // outcomes, robot episodes record the robot, their timing and labeller (issue 13);
                // 5: robosuite's tool centre point, gripper inertials and Lift cube (issue 11);
                // 6: episode files of schema version 2 (images as foxglove.CompressedImage),
                // `policy.cameras` rendered on every step (issue 12); 7: the cameras' frames
                // rendered with coarser curved primitives (issue 12, item 4); 8: robosuite's air
                // (density 1.2, viscosity 2e-5) and Euler integrator (issue 11).
                (S::Demos, 8),
                // 2: seeded initialisation under a lock, a fixed shard count (issue 10).
                (S::Pretrain, 2),
                // 2: summary.json records the rollout seeds (issue 10); 3: simulator fixes (issue 11);
                // 4: as demos' 4 (issue 13); 5: the parity follow-ups (issue 11); 6: episode schema
                // version 2, and the cameras of `policy.cameras` recorded on every step (issue 12);
                // 7: as demos' 7; 8: as demos' 8.
                (S::Deploy, 8),
                // 2: seeded initialisation, ordered sums; 3: Q sees zeros plus a mask channel (issue 10).
                (S::Critic, 3),
                (S::Label, 1),
                (S::Posttrain, 2),
                // 2: the simulator's fidelity fixes (issue 11); 3: unknown outcomes and aborted
                // attempts beside the rate, each episode's outcome, a robot's episodes (issue 13);
                // 4: the parity follow-ups (issue 11); 5: as demos' 7 (it renders what its
                // policy reads); 6: as demos' 8.
                (S::Evaluate, 6),
            ]
        );
        // The keys of the default Square configuration (posttrain, and evaluate through it,
        // moved when posttrain began to read `[dql]`: no output changed, so no version did;
        // all moved with the demos, deploy and evaluate versions of issue 13, again with issue
        // 11's parity follow-ups, and again with demos' and deploy's for episode schema version 2
        // in issue 12, and with deploy reading the cameras it records, and again with the coarser
        // rendering of demos 7, deploy 7 and evaluate 5, and with the air and Euler of demos 8,
        // deploy 8 and evaluate 6).
        let keys: Vec<(StageKind, String)> = stages_of(&exp("")).into_iter().map(|s| (s.kind, s.key)).collect();
        let pinned = [
            (S::Demos, "c685625ba4d5b595"),
            (S::Pretrain, "999571cc306fe5a8"),
            (S::Deploy, "52b911192535f823"),
            (S::Critic, "11c3bf266e82c277"),
            (S::Label, "988f3e90f9011291"),
            // Posttrain reads the `ssdf`, `dql` and `rise` tables since those methods exist
            // (`null` at the defaults), so its key, and evaluate's through its input, moved
            // once; the outputs did not change.
            (S::Posttrain, "f9b641f01ec997e8"),
            (S::Evaluate, "cf7a7a6ec402d18c"),
        ];
        assert_eq!(keys, pinned.map(|(k, key)| (k, key.to_string())));
        for stage in stages_of(&exp("")) {
            assert_eq!(stage.version, stage.kind.version());
        }
    }

    #[test]
    fn the_image_encoders_settings_enter_the_keys_of_the_stages_that_train_one() {
        let cameras = "[policy]\ncameras = [\"agentview\"]\n";
        let base = exp(cameras);
        for other in [exp(&format!("{cameras}crop_size = 70")), exp(&format!("{cameras}image_encoder_width = 16"))] {
            assert_ne!(key(&base, S::Pretrain), key(&other, S::Pretrain));
            assert_ne!(key(&base, S::Critic), key(&other, S::Critic));
            assert_eq!(key(&base, S::Demos), key(&other, S::Demos), "demos trains no encoder");
        }
        // Unset, they are not in the key (a low-dim run's keys stay pinned above).
        let critic = stages_of(&base).into_iter().find(|s| s.kind == S::Critic).unwrap();
        assert!(!critic.reads.contains_key("policy.crop_size"), "{:?}", critic.reads);
        // Cameras with unwritten `obs_keys` read proprioception only: not the low-dim pretrain.
        assert_eq!(base.policy.obs_keys(), ["robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"]);
        assert_ne!(key(&base, S::Pretrain), key(&exp(""), S::Pretrain));
    }

    #[test]
    fn dql_trains_its_own_q_so_its_run_has_no_critic_stage() {
        let dql = exp("[actor]\nmethod = \"dql\"\n[inference]\ncandidates = 50");
        let kinds: Vec<StageKind> = stages_of(&dql).iter().map(|s| s.kind).collect();
        assert_eq!(kinds, [S::Demos, S::Pretrain, S::Deploy, S::Posttrain, S::Evaluate]);
        let eta = exp("[actor]\nmethod = \"dql\"\n[inference]\ncandidates = 50\n[dql]\neta = 1.0");
        assert_ne!(key(&dql, S::Posttrain), key(&eta, S::Posttrain));
        assert_eq!(key(&dql, S::Deploy), key(&eta, S::Deploy));
    }

    #[test]
    fn evaluate_reads_the_seeds_of_every_collection_the_run_has() {
        let inputs = |e: &Experiment| stages_of(e).into_iter().find(|s| s.kind == S::Evaluate).unwrap().inputs;
        let pacl = inputs(&exp(""));
        assert!(pacl.contains_key(&S::Demos) && pacl.contains_key(&S::Deploy), "{pacl:?}");
        let dp = inputs(&exp("[actor]\nmethod = \"dp\"\n[inference]\ncandidates = 1"));
        assert!(dp.contains_key(&S::Demos) && !dp.contains_key(&S::Deploy), "dp deploys nothing: {dp:?}");
    }

    #[test]
    fn keys_change_exactly_with_what_a_stage_reads() {
        let base = exp("");
        let n4 = exp("[inference]\ncandidates = 4");
        for kind in [S::Demos, S::Pretrain, S::Deploy, S::Critic, S::Label, S::Posttrain] {
            assert_eq!(key(&base, kind), key(&n4, kind), "{kind} must not depend on N");
        }
        assert_ne!(key(&base, S::Evaluate), key(&n4, S::Evaluate));

        let chunk = exp("[critic]\nvariant = \"chunk\"");
        assert_eq!(key(&base, S::Deploy), key(&chunk, S::Deploy));
        assert_ne!(key(&base, S::Critic), key(&chunk, S::Critic));
        // Labels read critic values, so everything downstream of the critic changes.
        assert_ne!(key(&base, S::Label), key(&chunk, S::Label));
        assert_ne!(key(&base, S::Posttrain), key(&chunk, S::Posttrain));

        // Source labels do not read the critic.
        let source = exp("[actor]\nconditioning = \"source\"");
        let source_chunk = exp("[actor]\nconditioning = \"source\"\n[critic]\nvariant = \"chunk\"");
        assert_eq!(key(&source, S::Label), key(&source_chunk, S::Label));

        let epochs = exp("[pretrain]\nepochs = 3");
        assert_eq!(key(&base, S::Demos), key(&epochs, S::Demos));
        assert_ne!(key(&base, S::Pretrain), key(&epochs, S::Pretrain));
        assert_ne!(key(&base, S::Evaluate), key(&epochs, S::Evaluate), "inputs' keys propagate");

        // A robot's address is not part of any key; its identity is.
        let robot = |address: &str, identity: &str| {
            exp(&format!("backend = \"robot\"\n[robot]\naddress = \"{address}\"\nidentity = \"{identity}\""))
        };
        let (here, moved, other) = (
            robot("127.0.0.1:5000", "sim:square"),
            robot("127.0.0.1:6001", "sim:square"),
            robot("127.0.0.1:5000", "fr3"),
        );
        assert_eq!(
            stages_of(&here).iter().map(|s| &s.key).collect::<Vec<_>>(),
            stages_of(&moved).iter().map(|s| &s.key).collect::<Vec<_>>()
        );
        for kind in [S::Demos, S::Deploy, S::Evaluate] {
            assert_ne!(key(&here, kind), key(&other, kind), "{kind} records the robot's identity");
            assert_ne!(key(&here, kind), key(&base, kind), "{kind} records the backend");
        }

        // robosuite: the demos (native, or data.source's) and the pretrained policy are the
        // simulator's; what runs episodes records the backend; the bridges' settings no key.
        let robosuite = exp("backend = \"robosuite\"");
        let workers = exp("backend = \"robosuite\"\n[robosuite]\nworkers = 3\npython = \"/opt/py\"\nstartup_s = 9");
        assert_eq!(stages_of(&robosuite), stages_of(&workers), "[robosuite] enters no key");
        for kind in [S::Demos, S::Pretrain] {
            assert_eq!(key(&robosuite, kind), key(&base, kind), "{kind} is the simulator's");
        }
        assert_ne!(key(&robosuite, S::Evaluate), key(&base, S::Evaluate), "evaluate records the backend");
        // Recorded starts: evaluate reads data.source (its contents) then, and only then.
        let sourced = exp("backend = \"robosuite\"\n[data]\nsource = \"demos.hdf5\"");
        let started = exp("backend = \"robosuite\"\n[data]\nsource = \"demos.hdf5\"\n[eval]\nstarts = \"dataset\"");
        let other_file = exp("backend = \"robosuite\"\n[data]\nsource = \"other.hdf5\"\n[eval]\nstarts = \"dataset\"");
        let from = |e: &Experiment| stages_of(e).into_iter().find(|s| s.kind == S::Evaluate).unwrap();
        assert!(!from(&sourced).reads.contains_key("data.source"), "seeds' evaluation reads no dataset");
        assert_eq!(from(&started).reads["data.source"]["path"], "demos.hdf5");
        assert_ne!(key(&started, S::Evaluate), key(&sourced, S::Evaluate));
        assert_ne!(key(&started, S::Evaluate), key(&other_file, S::Evaluate));
        let rollouts = exp("backend = \"robosuite\"\n[actor]\nmethod = \"pacl\"");
        let rollouts_sim = exp("[actor]\nmethod = \"pacl\"");
        assert_ne!(key(&rollouts, S::Deploy), key(&rollouts_sim, S::Deploy), "deploy records the backend");

        let other_name = exp("description = \"other\"");
        assert_eq!(stages_of(&base), stages_of(&other_name), "stages never read the description");
    }
}
