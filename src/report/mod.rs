//! `pacl report`: tables of evaluated runs (one row per run, one per configuration pooled over its
//! seeds, the paper's layouts of the pooled rows) and the
//! analysis figures, read from a run store written by `pacl run`; and the progress table of
//! `--format table` (`progress`).
//!
//! A run is found by its `run.json` (`runner::store::RunRecord`); its resolved `config.toml` gives
//! the task, method, critic, conditioning, N and data composition, and its evaluate stage's
//! `metrics.json` the success count and interval. Figures come from the label stage's
//! `labels.json` (Q and V per chunk) and the evaluate stage's `decision.json`; each file is read
//! through its one record type (`pipeline::outputs`).

pub mod figures;
pub mod progress;
pub mod table;

use std::path::{Path, PathBuf};

use thiserror::Error;

use crate::config::{Count, Experiment};
use crate::episode::{Outcome, Source};
use crate::pipeline::outputs::{DecisionRecord, EvalMetrics, Labels};
use crate::runner::StageKind;
use crate::runner::store::{self, ReadError, RunRecord};

pub use progress::ProgressRow;
pub use table::{PooledRow, ReportFormat, ResultRow};

/// Why a report could not be made. A file that cannot be read is named, with the cause as the
/// error's source.
#[derive(Debug, Error)]
pub enum ReportError {
    #[error("{0} is not a directory")]
    NotADirectory(PathBuf),
    #[error("no runs under {0} (looked for */run.json up to two levels down)")]
    NoRuns(PathBuf),
    #[error("cannot read {}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot read {}", path.display())]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("cannot read {}", path.display())]
    Toml {
        path: PathBuf,
        #[source]
        source: toml::de::Error,
    },
    #[error(transparent)]
    Figure(#[from] figures::FigureError),
}

impl From<ReadError> for ReportError {
    fn from(err: ReadError) -> ReportError {
        match err {
            ReadError::Io { path, source } => ReportError::Io { path, source },
            ReadError::Json { path, source } => ReportError::Json { path, source },
        }
    }
}

/// One stored run: its configuration and where its stage outputs are.
pub struct StoredRun {
    pub run_id: String,
    pub experiment: Experiment,
    pub stages: Vec<(StageKind, PathBuf)>,
}

impl StoredRun {
    /// The finished output directory of `stage`, if the run has it and it is done.
    pub fn stage(&self, stage: StageKind) -> Option<&Path> {
        self.stages.iter().find(|(s, d)| *s == stage && d.is_dir()).map(|(_, d)| d.as_path())
    }
}

/// Every run stored under `dir` (an output root, an experiment's directory or a run's).
pub fn stored_runs(dir: &Path) -> Result<Vec<StoredRun>, ReportError> {
    let mut runs = Vec::new();
    for file in store::find_run_files(dir) {
        let record = RunRecord::read(&file)?;
        let run_dir = file.parent().expect("a file has a parent");
        let config = run_dir.join("config.toml");
        let text =
            std::fs::read_to_string(&config).map_err(|source| ReportError::Io { path: config.clone(), source })?;
        let experiment: Experiment =
            toml::from_str(&text).map_err(|source| ReportError::Toml { path: config.clone(), source })?;
        runs.push(StoredRun {
            run_id: record.run_id,
            experiment,
            stages: record.stages.into_iter().map(|s| (s.stage, run_dir.join(s.dir))).collect(),
        });
    }
    if runs.is_empty() {
        return Err(ReportError::NoRuns(dir.to_path_buf()));
    }
    Ok(runs)
}

fn count(c: Count) -> String {
    match c {
        Count::All => "all".into(),
        Count::Exactly(n) => n.to_string(),
    }
}

fn kebab(value: impl serde::Serialize) -> String {
    serde_json::to_value(value).ok().and_then(|v| v.as_str().map(String::from)).unwrap_or_default()
}

/// The configuration a run belongs to: the stable hash of its resolved configuration without
/// `seed`, so that the runs of one sweep point over several seeds share it.
pub fn config_id(experiment: &Experiment) -> String {
    let mut json = experiment.identity_json();
    json.as_object_mut().expect("an experiment is a JSON object").remove("seed");
    crate::config::stable_hash("config", &json)
}

/// One row per evaluated run (runs whose evaluation has not finished are left out).
pub fn rows(runs: &[StoredRun]) -> Result<Vec<ResultRow>, ReportError> {
    let mut out = Vec::new();
    for run in runs {
        let Some(dir) = run.stage(StageKind::Evaluate) else { continue };
        let m = EvalMetrics::read(dir)?;
        let e = &run.experiment;
        out.push(ResultRow {
            experiment: e.name.clone(),
            run_id: run.run_id.clone(),
            // robosuite's runs of a task are another column of the methods × tasks layout than
            // the native simulator's: the two side by side are the simulator's fidelity gap.
            task: match e.backend {
                crate::config::Backend::Robosuite => format!("{} (robosuite)", e.task.name()),
                crate::config::Backend::Sim | crate::config::Backend::Robot => e.task.name().to_string(),
            },
            method: kebab(e.actor.method),
            critic: crate::methods::critic(e).map_or_else(|| "-".into(), |c| kebab(c.variant)),
            conditioning: kebab(e.actor.conditioning),
            candidates: e.inference.candidates.get(),
            use_human: count(e.data.use_human),
            use_success: count(e.data.use_success),
            use_failure: count(e.data.use_failure),
            episodes: m.episodes,
            successes: m.successes,
            unknown: m.unknown,
            aborted: m.aborted,
            success_rate: m.success_rate,
            ci_low: m.ci_low,
            ci_high: m.ci_high,
            seed: e.seed,
            config: config_id(e),
        });
    }
    Ok(out)
}

/// Writes the analysis figures of the runs into `dir`; returns the files written.
pub fn write_figures(runs: &[StoredRun], rows: &[ResultRow], dir: &Path) -> Result<Vec<PathBuf>, ReportError> {
    let mut written = Vec::new();
    if !rows.is_empty() {
        let bars: Vec<figures::RateBar> = rows
            .iter()
            .map(|r| figures::RateBar {
                label: format!("{} N={}", r.method, r.candidates),
                rate: r.success_rate,
                low: r.ci_low,
                high: r.ci_high,
            })
            .collect();
        written.extend(figures::success_rates(&dir.join("success_rates"), "success rate, 95% Wilson interval", &bars)?);
    }
    let mut seen = std::collections::BTreeSet::new();
    for run in runs {
        if let Some(label_dir) = run.stage(StageKind::Label) {
            // Runs sharing a label stage reach it through different relative paths: its key
            // (the directory's name) identifies it.
            let tag = label_dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            if !seen.insert(tag.clone()) {
                continue;
            }
            let labels = Labels::read(label_dir)?;
            let (mut success, mut failure) = (Vec::new(), Vec::new());
            for ep in labels.episodes.iter().filter(|e| e.source == Source::Rollout && !e.q.is_empty()) {
                let points = ep.q.iter().zip(&ep.v).map(|(&q, &v)| (q as f64, v as f64));
                if ep.outcome == Outcome::Success { success.extend(points) } else { failure.extend(points) }
            }
            if success.is_empty() && failure.is_empty() {
                continue;
            }
            let (files, r_s, r_f) = figures::q_against_v(&dir.join(format!("q_vs_v_{tag}")), &success, &failure)?;
            tracing::info!(labels = tag, pearson_success = ?r_s, pearson_failure = ?r_f, "Q against V");
            written.extend(files);
            let qs: Vec<f64> = success.iter().map(|p| p.0).collect();
            let qf: Vec<f64> = failure.iter().map(|p| p.0).collect();
            written.extend(figures::q_histograms(&dir.join(format!("q_hist_{tag}")), &qs, &qf, 30)?);
        }
    }
    for run in runs {
        let Some(eval) = run.stage(StageKind::Evaluate) else { continue };
        // The ranking figure is optional: a run without a readable `decision.json` that holds
        // the end effector's position gets none.
        let Ok(d) = DecisionRecord::read(eval) else { continue };
        let Some(eef) = d.eef_pos.as_deref().filter(|p| p.len() >= 2) else { continue };
        if d.scores.len() < 2 {
            continue;
        }
        let start = (eef[0] as f64, eef[1] as f64);
        let per = d.candidates.len() / d.scores.len();
        // The end-effector path a chunk commands: the OSC's translation deltas (0.05 m per unit).
        let candidates: Vec<figures::RankedCandidate> = d
            .candidates
            .chunks(per)
            .zip(&d.scores)
            .map(|(chunk, &q)| {
                let mut p = start;
                let mut path = vec![p];
                for a in chunk.chunks(d.action_dim) {
                    p = (p.0 + 0.05 * a[0] as f64, p.1 + 0.05 * a[1] as f64);
                    path.push(p);
                }
                figures::RankedCandidate { path, q: q as f64 }
            })
            .collect();
        written.extend(figures::candidate_ranking(&dir.join(format!("candidates_{}", run.run_id)), &candidates)?);
    }
    Ok(written)
}
