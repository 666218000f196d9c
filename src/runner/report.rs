//! `pacl report DIR`: a table of the runs stored under DIR (the output root, an experiment's
//! directory or one run's), with their sweep values, how many of their stages have finished
//! outputs, and the evaluation's success rate where the evaluate stage wrote `metrics.json`.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::plan::{show_value, table};

#[derive(Debug, Deserialize)]
struct RunRecord {
    run_id: String,
    name: String,
    axes: std::collections::BTreeMap<String, serde_json::Value>,
    stages: Vec<RunStage>,
}

#[derive(Debug, Deserialize)]
struct RunStage {
    stage: String,
    dir: PathBuf,
}

/// One row of the report.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ReportRow {
    pub experiment: String,
    pub run_id: String,
    pub axes: std::collections::BTreeMap<String, serde_json::Value>,
    pub stages_done: usize,
    pub stages_total: usize,
    /// `success_rate` from the evaluate stage's `metrics.json`, in [0, 1].
    pub success_rate: Option<f64>,
    pub episodes: Option<u64>,
}

#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("{0} is not a directory")]
    NotADirectory(PathBuf),
    #[error("no runs under {0} (looked for */run.json up to two levels down)")]
    NoRuns(PathBuf),
    #[error("cannot read {path}: {message}")]
    Read { path: PathBuf, message: String },
}

/// Collects the runs stored under `dir`.
pub fn collect(dir: &Path) -> Result<Vec<ReportRow>, ReportError> {
    if !dir.is_dir() {
        return Err(ReportError::NotADirectory(dir.to_path_buf()));
    }
    let mut files = Vec::new();
    find_run_files(dir, 0, &mut files);
    files.sort();
    let mut rows = Vec::new();
    for file in files {
        let read_err = |message: String| ReportError::Read { path: file.clone(), message };
        let text = std::fs::read_to_string(&file).map_err(|e| read_err(e.to_string()))?;
        let record: RunRecord = serde_json::from_str(&text).map_err(|e| read_err(e.to_string()))?;
        let run_dir = file.parent().expect("a file has a parent");
        let done = record.stages.iter().filter(|s| run_dir.join(&s.dir).is_dir()).count();
        let metrics = record
            .stages
            .iter()
            .find(|s| s.stage == "evaluate")
            .map(|s| run_dir.join(&s.dir).join("metrics.json"))
            .and_then(|p| std::fs::read_to_string(p).ok())
            .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok());
        rows.push(ReportRow {
            experiment: record.name,
            run_id: record.run_id,
            axes: record.axes,
            stages_done: done,
            stages_total: record.stages.len(),
            success_rate: metrics.as_ref().and_then(|m| m.get("success_rate")).and_then(|v| v.as_f64()),
            episodes: metrics.as_ref().and_then(|m| m.get("episodes")).and_then(|v| v.as_u64()),
        });
    }
    if rows.is_empty() {
        return Err(ReportError::NoRuns(dir.to_path_buf()));
    }
    Ok(rows)
}

pub(crate) fn find_run_files(dir: &Path, depth: usize, out: &mut Vec<PathBuf>) {
    let candidate = dir.join("run.json");
    if candidate.is_file() {
        out.push(candidate);
        return;
    }
    if depth >= 2 {
        return;
    }
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    for entry in entries.flatten() {
        let path = entry.path();
        let hidden = entry.file_name().to_string_lossy().starts_with('.');
        let is_cache = depth == 0 && entry.file_name() == super::store::STAGES_DIR;
        if path.is_dir() && !hidden && !is_cache {
            find_run_files(&path, depth + 1, out);
        }
    }
}

/// The report as a table for people.
pub fn render(rows: &[ReportRow]) -> String {
    let mut axes: Vec<String> = Vec::new();
    for row in rows {
        for axis in row.axes.keys() {
            if !axes.contains(axis) {
                axes.push(axis.clone());
            }
        }
    }
    let mut header = vec!["experiment".to_string(), "run_id".to_string()];
    header.extend(axes.iter().cloned());
    header.extend(["stages".to_string(), "success".to_string()]);
    let mut table_rows = vec![header];
    for row in rows {
        let mut cells = vec![row.experiment.clone(), row.run_id.clone()];
        cells.extend(axes.iter().map(|a| row.axes.get(a).map(show_value).unwrap_or_default()));
        cells.push(format!("{}/{}", row.stages_done, row.stages_total));
        cells.push(match (row.success_rate, row.episodes) {
            (Some(rate), Some(n)) => format!("{:.1}% of {n}", rate * 100.0),
            (Some(rate), None) => format!("{:.1}%", rate * 100.0),
            _ => "-".to_string(),
        });
        table_rows.push(cells);
    }
    let mut out = table(&table_rows);
    if rows.iter().all(|r| r.success_rate.is_none()) {
        out.push_str("\nsuccess: no evaluate stage has written metrics.json yet\n");
    }
    out
}
