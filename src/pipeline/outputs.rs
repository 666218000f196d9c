//! The records that stage outputs hold for later stages and for `pacl report`: one type per
//! file, with its file name and its read and write functions, so that the stage that writes a
//! file and every reader agree on it by construction. Each takes the stage's output directory.
//!
//! - `summary.json` ([`CollectionSummary`]): `demos/`, `deploy/`;
//! - `labels.json` ([`Labels`]): `label/`;
//! - `metrics.json` ([`EvalMetrics`]) and `decision.json` ([`DecisionRecord`]): `evaluate/`.

use std::collections::BTreeMap;
use std::io;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::episode::{Episode, Outcome, Source};
use crate::model::adapter::Condition;
use crate::runner::store::{ReadError, read_json, write_json};

/// The summary of a collection of episodes.
pub const SUMMARY_FILE: &str = "summary.json";
/// The label stage's chunk values and conditions.
pub const LABELS_FILE: &str = "labels.json";
/// The evaluation's success rate.
pub const METRICS_FILE: &str = "metrics.json";
/// The evaluation's first candidate ranking.
pub const DECISION_FILE: &str = "decision.json";

/// Summary of a collection of episodes (`summary.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CollectionSummary {
    pub episodes: usize,
    pub successes: usize,
    /// Episodes of unknown outcome (an operator's stop): in neither `D_s` nor `D_f`.
    #[serde(default)]
    pub unknown: usize,
    pub mean_length: f64,
    /// Every episode seed the collection used, in order: also those of attempts it dropped
    /// (failed demonstrations), since their initial states were seen all the same. Evaluation
    /// refuses to reuse any of them. Required: a summary without it (an older store) is an error.
    pub seeds: Vec<u64>,
}

impl CollectionSummary {
    /// The summary of `episodes`, collected from the initial states of `seeds`.
    pub fn of(episodes: &[Episode], seeds: Vec<u64>) -> CollectionSummary {
        CollectionSummary {
            episodes: episodes.len(),
            successes: episodes.iter().filter(|e| e.outcome == Outcome::Success).count(),
            unknown: episodes.iter().filter(|e| e.outcome == Outcome::Unknown).count(),
            mean_length: episodes.iter().map(|e| e.len() as f64).sum::<f64>() / episodes.len().max(1) as f64,
            seeds,
        }
    }

    pub fn write(&self, dir: &Path) -> io::Result<()> {
        write_json(&dir.join(SUMMARY_FILE), self)
    }

    pub fn read(dir: &Path) -> Result<CollectionSummary, ReadError> {
        read_json(&dir.join(SUMMARY_FILE))
    }
}

/// What the label stage writes per episode: the chunk values and conditions, by step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeLabels {
    pub source: Source,
    pub outcome: Outcome,
    pub seed: u64,
    pub episode_id: u64,
    /// Per step: `q_t = min_j Q_j` (absent for labels that use no critic).
    pub q: Vec<f32>,
    pub v: Vec<f32>,
    /// Per step, as codes: 0 bad, 1 good, 2 null (see [`Condition`]).
    pub condition: Vec<Condition>,
}

/// The label stage's output (`labels.json`): the strategy, its thresholds, how many chunks got
/// each condition, and every episode's labels.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Labels {
    pub strategy: String,
    pub lower: Option<f32>,
    pub upper: Option<f32>,
    pub counts: BTreeMap<String, usize>,
    pub episodes: Vec<EpisodeLabels>,
}

impl Labels {
    pub fn write(&self, dir: &Path) -> io::Result<()> {
        write_json(&dir.join(LABELS_FILE), self)
    }

    pub fn read(dir: &Path) -> Result<Labels, ReadError> {
        read_json(&dir.join(LABELS_FILE))
    }
}

/// What `evaluate` writes (`metrics.json`), read by `pacl report`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalMetrics {
    /// Episodes with a known outcome: the rate's trials.
    pub episodes: u64,
    pub successes: u64,
    pub success_rate: f64,
    pub ci_low: f64,
    pub ci_high: f64,
    /// Episodes of unknown outcome (an operator's stop), beside the rate and not in it.
    #[serde(default)]
    pub unknown: u64,
    /// Attempts abandoned (a robot's watchdog) and run again from their seed.
    #[serde(default)]
    pub aborted: u64,
    pub mean_length: f64,
    pub candidates: u32,
    pub seconds: f64,
}

impl EvalMetrics {
    pub fn write(&self, dir: &Path) -> io::Result<()> {
        write_json(&dir.join(METRICS_FILE), self)
    }

    pub fn read(dir: &Path) -> Result<EvalMetrics, ReadError> {
        read_json(&dir.join(METRICS_FILE))
    }
}

/// The first candidate ranking of an evaluation (`decision.json`), for the ranking figure.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DecisionRecord {
    /// The step of the first episode at which the candidates were ranked.
    pub step: usize,
    /// The end effector's position at that step (`None` if the episode does not record it).
    pub eef_pos: Option<Vec<f32>>,
    /// `[N, H_a, D_a]`, flat.
    pub candidates: Vec<f32>,
    /// The critic's score of each candidate.
    pub scores: Vec<f32>,
    pub chosen: usize,
    pub action_dim: usize,
}

impl DecisionRecord {
    pub fn write(&self, dir: &Path) -> io::Result<()> {
        write_json(&dir.join(DECISION_FILE), self)
    }

    pub fn read(dir: &Path) -> Result<DecisionRecord, ReadError> {
        read_json(&dir.join(DECISION_FILE))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn labels() -> Labels {
        Labels {
            strategy: "q".into(),
            lower: Some(0.25),
            upper: Some(0.75),
            counts: BTreeMap::from([("good".to_string(), 1), ("bad".to_string(), 1), ("null".to_string(), 1)]),
            episodes: vec![EpisodeLabels {
                source: Source::Rollout,
                outcome: Outcome::Failure,
                seed: 7,
                episode_id: 3,
                q: vec![0.1, 0.5, 0.9],
                v: vec![0.2, 0.5, 0.8],
                condition: vec![Condition::Bad, Condition::Null, Condition::Good],
            }],
        }
    }

    fn temp_dir(name: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("pacl-outputs-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn labels_keep_condition_codes_on_disk() {
        let dir = temp_dir("codes");
        labels().write(&dir).unwrap();
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join(LABELS_FILE)).unwrap()).unwrap();
        assert_eq!(json["episodes"][0]["condition"], serde_json::json!([0, 2, 1]), "the codes of earlier stores");
        assert_eq!(Labels::read(&dir).unwrap(), labels());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_corrupt_condition_code_is_an_error_naming_the_file() {
        let dir = temp_dir("corrupt");
        labels().write(&dir).unwrap();
        let path = dir.join(LABELS_FILE);
        let mut json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        // No condition has code 7 (an earlier reader took it for null).
        json["episodes"][0]["condition"][2] = 7.into();
        std::fs::write(&path, json.to_string()).unwrap();
        let err = Labels::read(&dir).unwrap_err();
        assert!(matches!(&err, ReadError::Json { path: p, .. } if *p == path), "{err:?}");
        let message = crate::runner::with_causes(&err);
        assert!(message.contains(&path.display().to_string()), "{message}");
        assert!(message.contains("unknown condition code 7"), "{message}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
