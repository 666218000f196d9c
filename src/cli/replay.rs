//! `pacl replay`: runs a recorded episode's actions, or a given list of actions, through a task's
//! simulator from a chosen initial state, and prints every step's observations (robosuite's key
//! names and order): what `tools/parity/robosuite_parity.py` compares with robosuite.

use std::path::PathBuf;

use clap::Args;
use serde::ser::{SerializeMap, Serializer};

use super::tasks::parse_task;
use super::{ExitStatus, Printer};
use crate::episode::{Environment, Observation};
use crate::episode_file::{self, EpisodeFileError};
use crate::sim::{self, JointsError, TaskId};

pub const EXAMPLES: &str = "Output:
  With --json, one JSON object per line: the reset state first ({\"step\": 0, ...}), then one per
  action ({\"step\": t, \"action\": [..]} is the state after action t-1, which it repeats), each
  with `success` (the task's check on that state) and `obs`, the observation keys in robosuite's
  order (robot0_eef_pos, robot0_eef_quat, robot0_gripper_qpos, then robot1's on Transport, then
  object). Without --json, the same
  as text lines.

Examples:
  pacl replay --task lift --episode demos/lift/lift_human_00000.mcap --json
  pacl replay --task lift --actions actions.json --seed 3 --json
  pacl replay --task can --actions actions.json --qpos 0,0.2,0,-2.6,0,2.94,0.785 --json";

#[derive(Debug, Args)]
#[command(group(clap::ArgGroup::new("source").required(true).args(["episode", "actions"])))]
pub struct ReplayArgs {
    /// Task name.
    #[arg(long, value_parser = parse_task)]
    pub task: TaskId,
    /// An episode file (`pacl demos`, rollouts) whose actions to replay, from its own seed.
    #[arg(long, value_name = "FILE.mcap")]
    pub episode: Option<PathBuf>,
    /// A JSON file holding a list of action vectors (`[[dx, dy, dz, rx, ry, rz, grip], ...]`).
    #[arg(long, value_name = "FILE.json")]
    pub actions: Option<PathBuf>,
    /// Seed of the initial state (default: the episode's seed, or 0 with --actions).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Start with the arm's joints here (7 angles per arm in radians, comma separated) instead
    /// of the seed's noisy home pose; the objects are still placed by the seed.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true, value_name = "Q1,...,Q7")]
    pub qpos: Vec<f64>,
    /// Print one JSON object per step.
    #[arg(long)]
    pub json: bool,
}

/// Why a replay could not start: bad input, reported with exit status 2.
#[derive(Debug, thiserror::Error)]
enum ReplayError {
    #[error(transparent)]
    Episode(#[from] EpisodeFileError),
    #[error("{path}: {message}")]
    Actions { path: PathBuf, message: String },
    #[error("{path}: the episode is of task `{found}`, not `{task}`")]
    TaskMismatch { path: PathBuf, found: String, task: TaskId },
    #[error("{path}: action {index} has {got} values; task `{task}` takes {expected}")]
    ActionDim { path: PathBuf, index: usize, got: usize, expected: usize, task: TaskId },
    #[error("--qpos: {0}")]
    Joints(#[from] JointsError),
}

/// The actions to replay and the file they came from.
struct Actions {
    path: PathBuf,
    rows: Vec<Vec<f32>>,
    /// The seed recorded with them (episode files only).
    seed: Option<u64>,
}

fn read_actions(args: &ReplayArgs) -> Result<Actions, ReplayError> {
    if let Some(path) = &args.episode {
        let episode = episode_file::read_episode(path)?;
        if episode.meta.task != args.task.name() {
            return Err(ReplayError::TaskMismatch { path: path.clone(), found: episode.meta.task, task: args.task });
        }
        let rows = (0..episode.len()).map(|t| episode.action(t).to_vec()).collect();
        return Ok(Actions { path: path.clone(), rows, seed: Some(episode.meta.seed) });
    }
    let path = args.actions.clone().expect("clap requires --episode or --actions");
    let bad = |message: String| ReplayError::Actions { path: path.clone(), message };
    let text = std::fs::read_to_string(&path).map_err(|e| bad(e.to_string()))?;
    let rows: Vec<Vec<f32>> = serde_json::from_str(&text)
        .map_err(|e| bad(format!("not a JSON list of action vectors (lists of numbers): {e}")))?;
    if let Some(index) = rows.iter().position(|row| row.iter().any(|x| !x.is_finite())) {
        return Err(bad(format!("action {index} has a value that is not finite")));
    }
    Ok(Actions { path, rows, seed: None })
}

fn check_dims(actions: &Actions, task: TaskId, expected: usize) -> Result<(), ReplayError> {
    match actions.rows.iter().position(|row| row.len() != expected) {
        Some(index) => Err(ReplayError::ActionDim {
            path: actions.path.clone(),
            index,
            got: actions.rows[index].len(),
            expected,
            task,
        }),
        None => Ok(()),
    }
}

/// One step's line: the observation's keys in robosuite's order.
struct StepLine<'a> {
    step: usize,
    /// The action that led here (none for the reset state).
    action: Option<&'a [f32]>,
    success: bool,
    keys: &'a [String],
    obs: &'a Observation,
}

impl serde::Serialize for StepLine<'_> {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        struct Ordered<'a>(&'a [String], &'a Observation);
        impl serde::Serialize for Ordered<'_> {
            fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
                let mut map = serializer.serialize_map(Some(self.0.len()))?;
                for key in self.0 {
                    map.serialize_entry(key, &self.1.low_dim[key])?;
                }
                map.end()
            }
        }
        let mut map = serializer.serialize_map(None)?;
        map.serialize_entry("step", &self.step)?;
        if let Some(action) = self.action {
            map.serialize_entry("action", action)?;
        }
        map.serialize_entry("success", &self.success)?;
        map.serialize_entry("obs", &Ordered(self.keys, self.obs))?;
        map.end()
    }
}

fn print_step(printer: &Printer, json: bool, line: &StepLine) -> anyhow::Result<()> {
    if json {
        writeln!(printer, "{}", serde_json::to_string(line)?)?;
        return Ok(());
    }
    let values = |key: &String| {
        let v: Vec<String> = line.obs.low_dim[key].iter().map(|x| format!("{x:.4}")).collect();
        format!("{key}=[{}]", v.join(" "))
    };
    let obs: Vec<String> = line.keys.iter().map(values).collect();
    writeln!(printer, "step {:>4} success {:<5} {}", line.step, line.success, obs.join(" "))?;
    Ok(())
}

pub fn run(args: &ReplayArgs, printer: &Printer) -> anyhow::Result<ExitStatus> {
    let mut env = sim::make_env(args.task)?;
    let prepared = read_actions(args).and_then(|actions| {
        check_dims(&actions, args.task, env.action_dim())?;
        let seed = args.seed.or(actions.seed).unwrap_or(0);
        let first = match args.qpos.as_slice() {
            [] => env.reset(seed),
            joints => env.reset_to_joints(seed, joints)?,
        };
        Ok((actions, first))
    });
    let (actions, first) = match prepared {
        Ok(prepared) => prepared,
        Err(e) => {
            eprintln!("error: {e}");
            return Ok(ExitStatus::Invalid);
        }
    };
    let keys = env.observation_keys();
    print_step(
        printer,
        args.json,
        &StepLine { step: 0, action: None, success: env.is_success(), keys: &keys, obs: &first },
    )?;
    for (t, action) in actions.rows.iter().enumerate() {
        let result = env.step(action);
        let line = StepLine {
            step: t + 1,
            action: Some(action),
            success: result.success,
            keys: &keys,
            obs: &result.observation,
        };
        print_step(printer, args.json, &line)?;
    }
    Ok(ExitStatus::Success)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn action_dimension_errors_name_the_file_the_step_and_the_task() {
        let actions = Actions { path: PathBuf::from("a.json"), rows: vec![vec![0.0; 7], vec![0.0; 6]], seed: None };
        let err = check_dims(&actions, TaskId::Lift, 7).unwrap_err().to_string();
        assert_eq!(err, "a.json: action 1 has 6 values; task `lift` takes 7");
        assert!(check_dims(&actions, TaskId::Lift, 6).is_err());
    }
}
