//! `pacl report`: tables of evaluated runs (one row per run, the paper's layouts) and the
//! analysis figures, read from a run store written by `pacl run`.
//!
//! A run is found by its `run.json` (see `runner::report`); its resolved `config.toml` gives the
//! task, method, critic, conditioning, N and data composition, and its evaluate stage's
//! `metrics.json` the success count and interval. Figures come from the label stage's
//! `labels.json` (Q and V per chunk) and the evaluate stage's `decision.json`.

pub mod figures;
pub mod table;

use std::path::{Path, PathBuf};

use serde::Deserialize;
use thiserror::Error;

use crate::config::{Count, Experiment};
use crate::episode::{Outcome, Source};
use crate::pipeline::{EvalMetrics, Labels};

pub use table::{ReportFormat, ReportRow};

#[derive(Debug, Error)]
pub enum ReportError {
    #[error("no runs under {0} (looked for */run.json up to two levels down)")]
    NoRuns(PathBuf),
    #[error("cannot read {path}: {message}")]
    Read { path: PathBuf, message: String },
    #[error(transparent)]
    Figure(#[from] figures::FigureError),
}

#[derive(Debug, Deserialize)]
struct RunRecord {
    run_id: String,
    name: String,
    stages: Vec<RunStage>,
}

#[derive(Debug, Deserialize)]
struct RunStage {
    stage: String,
    dir: PathBuf,
}

/// One stored run: its configuration and where its stage outputs are.
pub struct StoredRun {
    pub run_id: String,
    pub experiment: Experiment,
    pub stages: Vec<(String, PathBuf)>,
}

impl StoredRun {
    /// The finished output directory of `stage`, if the run has it and it is done.
    pub fn stage(&self, stage: &str) -> Option<&Path> {
        self.stages.iter().find(|(s, d)| s == stage && d.is_dir()).map(|(_, d)| d.as_path())
    }
}

fn read(path: &Path) -> Result<String, ReportError> {
    std::fs::read_to_string(path).map_err(|e| ReportError::Read { path: path.to_path_buf(), message: e.to_string() })
}

/// Every run stored under `dir` (an output root, an experiment's directory or a run's).
pub fn stored_runs(dir: &Path) -> Result<Vec<StoredRun>, ReportError> {
    let mut files = Vec::new();
    crate::runner::report::find_run_files(dir, 0, &mut files);
    files.sort();
    let mut runs = Vec::new();
    for file in files {
        let bad = |message: String| ReportError::Read { path: file.clone(), message };
        let record: RunRecord = serde_json::from_str(&read(&file)?).map_err(|e| bad(e.to_string()))?;
        let run_dir = file.parent().expect("a file has a parent");
        let config = run_dir.join("config.toml");
        let experiment: Experiment = toml::from_str(&read(&config)?)
            .map_err(|e| ReportError::Read { path: config.clone(), message: e.to_string() })?;
        let _ = &record.name;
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

/// One row per evaluated run (runs whose evaluation has not finished are left out).
pub fn rows(runs: &[StoredRun]) -> Result<Vec<ReportRow>, ReportError> {
    let mut out = Vec::new();
    for run in runs {
        let Some(dir) = run.stage("evaluate") else { continue };
        let path = dir.join("metrics.json");
        let m: EvalMetrics = serde_json::from_str(&read(&path)?)
            .map_err(|e| ReportError::Read { path: path.clone(), message: e.to_string() })?;
        let e = &run.experiment;
        out.push(ReportRow {
            experiment: e.name.clone(),
            run_id: run.run_id.clone(),
            task: kebab(e.task),
            method: kebab(e.actor.method),
            critic: if e.uses_critic() { kebab(e.critic.variant) } else { "-".into() },
            conditioning: kebab(e.actor.conditioning),
            candidates: e.inference.candidates.get(),
            use_human: count(e.data.use_human),
            use_success: count(e.data.use_success),
            use_failure: count(e.data.use_failure),
            episodes: m.episodes,
            successes: m.successes,
            success_rate: m.success_rate,
            ci_low: m.ci_low,
            ci_high: m.ci_high,
        });
    }
    Ok(out)
}

/// Writes the analysis figures of the runs into `dir`; returns the files written.
pub fn write_figures(runs: &[StoredRun], rows: &[ReportRow], dir: &Path) -> Result<Vec<PathBuf>, ReportError> {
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
        if let Some(label_dir) = run.stage("label") {
            // Runs sharing a label stage reach it through different relative paths: its key
            // (the directory's name) identifies it.
            let tag = label_dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            if !seen.insert(tag.clone()) {
                continue;
            }
            let path = label_dir.join("labels.json");
            let labels: Labels = serde_json::from_str(&read(&path)?)
                .map_err(|e| ReportError::Read { path: path.clone(), message: e.to_string() })?;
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
        let Some(eval) = run.stage("evaluate") else { continue };
        let Ok(text) = std::fs::read_to_string(eval.join("decision.json")) else { continue };
        let d: serde_json::Value = serde_json::from_str(&text).unwrap_or_default();
        let (Some(eef), Some(chunks), Some(scores)) =
            (d["eef_pos"].as_array(), d["candidates"].as_array(), d["scores"].as_array())
        else {
            continue;
        };
        if scores.len() < 2 {
            continue;
        }
        let dim = d["action_dim"].as_u64().unwrap_or(7) as usize;
        let start = (eef[0].as_f64().unwrap_or(0.0), eef[1].as_f64().unwrap_or(0.0));
        let values: Vec<f64> = chunks.iter().filter_map(|v| v.as_f64()).collect();
        let per = values.len() / scores.len();
        // The end-effector path a chunk commands: the OSC's translation deltas (0.05 m per unit).
        let candidates: Vec<figures::RankedCandidate> = values
            .chunks(per)
            .zip(scores)
            .map(|(chunk, q)| {
                let mut p = start;
                let mut path = vec![p];
                for a in chunk.chunks(dim) {
                    p = (p.0 + 0.05 * a[0], p.1 + 0.05 * a[1]);
                    path.push(p);
                }
                figures::RankedCandidate { path, q: q.as_f64().unwrap_or(0.0) }
            })
            .collect();
        written.extend(figures::candidate_ranking(&dir.join(format!("candidates_{}", run.run_id)), &candidates)?);
    }
    Ok(written)
}
