//! `pacl report DIR --format table`: the progress of the runs stored under DIR (the output
//! root, an experiment's directory or one run's), with their sweep values, how many of their
//! stages have finished outputs, and the evaluation's success rate where the evaluate stage
//! wrote `metrics.json`.

use std::collections::BTreeMap;
use std::path::Path;

use crate::pipeline::outputs::EvalMetrics;
use crate::runner::StageKind;
use crate::runner::plan::{show_value, table};
use crate::runner::store::{self, RunRecord};

use super::ReportError;

/// How far one run has come (unlike [`super::ResultRow`], also a run that is not evaluated yet).
#[derive(Debug, Clone, serde::Serialize)]
pub struct ProgressRow {
    pub experiment: String,
    pub run_id: String,
    pub axes: BTreeMap<String, serde_json::Value>,
    pub stages_done: usize,
    pub stages_total: usize,
    /// `success_rate` from the evaluate stage's `metrics.json`, in [0, 1].
    pub success_rate: Option<f64>,
    pub episodes: Option<u64>,
}

/// Collects the runs stored under `dir`.
pub fn collect(dir: &Path) -> Result<Vec<ProgressRow>, ReportError> {
    if !dir.is_dir() {
        return Err(ReportError::NotADirectory(dir.to_path_buf()));
    }
    let mut rows = Vec::new();
    for file in store::find_run_files(dir) {
        let record = RunRecord::read(&file)?;
        let run_dir = file.parent().expect("a file has a parent");
        let done = record.stages.iter().filter(|s| run_dir.join(&s.dir).is_dir()).count();
        // A progress table shows what is there: metrics not (yet) readable show as "-".
        let metrics = record
            .stages
            .iter()
            .find(|s| s.stage == StageKind::Evaluate)
            .and_then(|s| EvalMetrics::read(&run_dir.join(&s.dir)).ok());
        rows.push(ProgressRow {
            experiment: record.name,
            run_id: record.run_id,
            axes: record.axes,
            stages_done: done,
            stages_total: record.stages.len(),
            success_rate: metrics.as_ref().map(|m| m.success_rate),
            episodes: metrics.as_ref().map(|m| m.episodes),
        });
    }
    if rows.is_empty() {
        return Err(ReportError::NoRuns(dir.to_path_buf()));
    }
    Ok(rows)
}

/// The report as a table for people.
pub fn render(rows: &[ProgressRow]) -> String {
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
