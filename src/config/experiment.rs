//! [`Experiment`]: one run's fully resolved configuration, what the runner and the stages read.
//! Built from a validated [`ExperimentFile`] and one point of its sweep; every default is filled
//! in and every implied choice (the conditioning of a method, the episode horizon) is made.

use std::num::NonZeroU32;

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::raw::ExperimentFile;
use super::sections::{
    Backend, Conditioning, Critic, Data, Eval, Inference, Method, Policy, Pretrain, Robosuite, Robot, Task,
};

/// One run's resolved configuration (written to `runs/<name>/<run_id>/config.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Experiment {
    pub name: String,
    pub description: Option<String>,
    pub task: Task,
    pub backend: Backend,
    /// This run's training seed (one of the file's `seeds`).
    pub seed: u64,
    /// Episode horizon `T_max` in control steps (`max_steps`, else the task's).
    pub max_steps: u32,
    pub data: Data,
    pub policy: Policy,
    pub pretrain: Pretrain,
    pub critic: Critic,
    pub actor: ResolvedActor,
    /// Read by `ssdf` runs only; like `idql`, left out of the JSON while it holds the defaults.
    #[serde(default, skip_serializing_if = "crate::methods::ssdf::Settings::is_default")]
    pub ssdf: crate::methods::ssdf::Settings,
    /// Read by `idql` runs only. Left out of the JSON (and so of the run id) while it holds the
    /// defaults, so that adding the table moved no existing run id.
    #[serde(default, skip_serializing_if = "crate::methods::idql::Settings::is_default")]
    pub idql: crate::methods::idql::Settings,
    /// Read by `dql` runs only; like `idql`, left out of the JSON while it holds the defaults.
    #[serde(default, skip_serializing_if = "crate::methods::dql::Settings::is_default")]
    pub dql: crate::methods::dql::Settings,
    /// Read by `rise` runs only; like `idql`, left out of the JSON while it holds the defaults.
    #[serde(default, skip_serializing_if = "crate::methods::rise::Settings::is_default")]
    pub rise: crate::methods::rise::Settings,
    pub inference: Inference,
    pub eval: Eval,
    pub robot: Option<Robot>,
    /// How `backend = "robosuite"` starts its bridges (`None` for the other backends); how the
    /// run's episodes are executed, so [`Experiment::identity_json`] leaves it out of the run id.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub robosuite: Option<Robosuite>,
}

/// `[actor]` with the conditioning decided.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ResolvedActor {
    pub method: Method,
    pub conditioning: Conditioning,
    pub percentiles: [f64; 2],
    pub epochs: NonZeroU32,
    pub batch_size: NonZeroU32,
    pub learning_rate: f64,
    pub encoder_learning_rate: f64,
}

impl Experiment {
    /// Resolves one run of `file` (whose sweep point is already applied) for `seed`.
    pub fn resolve(file: &ExperimentFile, seed: u64) -> Experiment {
        let actor = &file.actor;
        Experiment {
            name: file.name.clone(),
            description: file.description.clone(),
            task: file.task.clone(),
            backend: file.backend,
            seed,
            // 0 only for a robot's own task without `max_steps`, which `validate` refuses.
            max_steps: file.max_steps.map(NonZeroU32::get).or(file.task.default_max_steps()).unwrap_or(0),
            data: file.data.clone(),
            // The default `obs_keys` observe every arm of a simulated task (Transport's two).
            policy: file.policy.resolved(
                crate::sim::TaskId::try_from(file.task.clone()).ok().map(|t| t.low_dim_keys()).as_deref(),
                &file.task,
            ),
            pretrain: file.pretrain.clone(),
            critic: file.critic.clone(),
            actor: ResolvedActor {
                method: actor.method,
                conditioning: actor.conditioning.unwrap_or(actor.method.default_conditioning()),
                percentiles: actor.percentiles,
                epochs: actor.epochs,
                batch_size: actor.batch_size,
                learning_rate: actor.learning_rate,
                encoder_learning_rate: actor.encoder_learning_rate,
            },
            ssdf: file.ssdf.clone(),
            idql: file.idql.clone(),
            dql: file.dql.clone(),
            rise: file.rise.clone(),
            inference: file.inference.clone(),
            eval: file.eval.clone(),
            robot: file.robot.clone(),
            robosuite: (file.backend == Backend::Robosuite).then(|| file.robosuite.clone()),
        }
    }

    /// The configuration as canonical JSON (sorted keys): what hashes are computed over.
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::to_value(self).expect("an experiment serialises to JSON")
    }

    /// What the run id is the hash of: [`Experiment::to_json`] without what only says how the
    /// run is executed (`robosuite`: its bridges' Python and worker count), as `--jobs` and
    /// `[slurm]` enter no run id either.
    pub fn identity_json(&self) -> serde_json::Value {
        let mut json = self.to_json();
        if let Some(fields) = json.as_object_mut() {
            fields.remove("robosuite");
        }
        json
    }

    /// The value at a dotted field path of [`Experiment::to_json`], `null` when absent.
    pub fn field(&self, path: &str) -> serde_json::Value {
        lookup(&self.to_json(), path)
    }
}

/// The value at a dotted path of a JSON object, `null` when absent.
pub fn lookup(value: &serde_json::Value, path: &str) -> serde_json::Value {
    let mut v = value;
    for key in path.split('.') {
        match v.get(key) {
            Some(next) => v = next,
            None => return serde_json::Value::Null,
        }
    }
    v.clone()
}

/// A stable hash of a JSON value: SHA-256 over `domain` and the value's canonical text (object
/// keys sorted at every level, whatever serde_json's map order), as 16 hex digits.
pub fn stable_hash(domain: &str, value: &serde_json::Value) -> String {
    use sha2::{Digest, Sha256};
    let mut text = String::new();
    canonical_json(value, &mut text);
    let mut hasher = Sha256::new();
    hasher.update(domain.as_bytes());
    hasher.update([0u8]);
    hasher.update(text.as_bytes());
    let digest = hasher.finalize();
    digest[..8].iter().map(|b| format!("{b:02x}")).collect()
}

/// Writes `value` as JSON with object keys sorted, no whitespace.
pub fn canonical_json(value: &serde_json::Value, out: &mut String) {
    use serde_json::Value;
    match value {
        Value::Object(map) => {
            let mut entries: Vec<(&String, &Value)> = map.iter().collect();
            entries.sort_by(|a, b| a.0.cmp(b.0));
            out.push('{');
            for (i, (k, v)) in entries.into_iter().enumerate() {
                if i > 0 {
                    out.push(',');
                }
                out.push_str(&Value::String(k.clone()).to_string());
                out.push(':');
                canonical_json(v, out);
            }
            out.push('}');
        }
        Value::Array(items) => {
            out.push('[');
            for (i, v) in items.iter().enumerate() {
                if i > 0 {
                    out.push(',');
                }
                canonical_json(v, out);
            }
            out.push(']');
        }
        scalar => out.push_str(&scalar.to_string()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stable_hash_ignores_key_order_and_separates_domains() {
        let a = serde_json::json!({"b": 1, "a": {"y": [1, 2], "x": "s"}});
        let b: serde_json::Value = serde_json::from_str(r#"{"a": {"x": "s", "y": [1, 2]}, "b": 1}"#).unwrap();
        assert_eq!(stable_hash("run", &a), stable_hash("run", &b));
        assert_ne!(stable_hash("run", &a), stable_hash("stage", &a));
        assert_ne!(stable_hash("run", &a), stable_hash("run", &serde_json::json!({"b": 2})));
        assert_eq!(stable_hash("run", &a).len(), 16);
    }

    fn resolve(toml: &str) -> Experiment {
        let file: ExperimentFile = toml::from_str(&format!("name = \"t\"\ntask = \"lift\"\n{toml}")).unwrap();
        Experiment::resolve(&file, 0)
    }

    #[test]
    fn robosuite_bridges_are_kept_for_the_stages_but_enter_no_run_id() {
        let default = resolve("backend = \"robosuite\"");
        let more = resolve("backend = \"robosuite\"\n[robosuite]\nworkers = 4\npython = \"/opt/venv/bin/python\"");
        assert_eq!(more.robosuite.as_ref().and_then(|r| r.workers).map(|w| w.get()), Some(4));
        assert_ne!(default.to_json(), more.to_json(), "the stages (and a Slurm manifest) read them");
        assert_eq!(default.identity_json(), more.identity_json());
        assert!(default.identity_json().get("robosuite").is_none());
        // Another backend never carries them, written or not.
        let sim = resolve("[robosuite]\nworkers = 4");
        assert_eq!(sim.robosuite, None);
        assert_eq!(sim.to_json(), resolve("").to_json());
    }

    /// `policy.image_size` unset is the task's robomimic size, written into the resolved run (so
    /// an 84-pixel run's configuration reads as it did when the field was always written).
    #[test]
    fn the_image_size_defaults_to_the_tasks() {
        let size = |toml: &str| {
            let file: ExperimentFile = toml::from_str(&format!("name = \"t\"\n{toml}")).unwrap();
            let exp = Experiment::resolve(&file, 0);
            (exp.policy.image_size(), exp.to_json()["policy"]["image_size"].as_u64())
        };
        assert_eq!(size("task = \"lift\""), (84, Some(84)));
        assert_eq!(size("task = \"transport\""), (84, Some(84)));
        assert_eq!(size("task = \"tool_hang\""), (240, Some(240)));
        assert_eq!(size("task = \"tool_hang\"\n[policy]\nimage_size = 84"), (84, Some(84)));
        assert_eq!(size("task = \"pick_cup\"\nmax_steps = 10"), (84, Some(84)));
        // The crop follows: Diffusion Policy's 76 of 84 of ToolHang's 240.
        let file: ExperimentFile = toml::from_str("name = \"t\"\ntask = \"tool_hang\"").unwrap();
        assert_eq!(Experiment::resolve(&file, 0).policy.crop(), 217);
    }
}
