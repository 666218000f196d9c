//! The plan of a `pacl run`: every stage of every run, deduplicated by key into the stage
//! executions actually needed, each marked cached (a finished output exists), shared (one
//! execution serves several runs) or to run. `--dry-run` prints it.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use crate::config::{Expanded, Run};

use super::stages::{StageInstance, StageKind, stages_in};
use super::store::Store;

/// One unique stage execution (one key).
#[derive(Debug, Clone)]
pub struct Node {
    pub instance: StageInstance,
    /// Indices into [`Plan::runs`] of the runs that have this stage.
    pub runs: Vec<usize>,
    /// Whether its output already exists.
    pub cached: bool,
}

/// A run with the nodes of its stages.
#[derive(Debug, Clone)]
pub struct PlannedRun {
    pub run: Run,
    /// (stage, index into [`Plan::nodes`]) in pipeline order.
    pub stages: Vec<(StageKind, usize)>,
}

/// How a run's stage will be obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Status {
    Cached,
    /// Executed once for this many runs.
    Shared(usize),
    ToRun,
}

impl std::fmt::Display for Status {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Status::Cached => f.write_str("cached"),
            Status::Shared(n) => write!(f, "shared×{n}"),
            Status::ToRun => f.write_str("run"),
        }
    }
}

#[derive(Debug, Clone)]
pub struct Plan {
    pub name: String,
    pub axes: Vec<String>,
    pub runs: Vec<PlannedRun>,
    pub nodes: Vec<Node>,
}

impl Plan {
    pub fn new(expanded: &Expanded, store: &Store) -> Plan {
        let mut index: BTreeMap<(StageKind, String), usize> = BTreeMap::new();
        let mut nodes: Vec<Node> = Vec::new();
        let mut runs = Vec::new();
        for (r, run) in expanded.runs.iter().enumerate() {
            let mut stages = Vec::new();
            for instance in stages_in(&run.experiment, store) {
                let id = (instance.kind, instance.key.clone());
                let n = *index.entry(id).or_insert_with(|| {
                    let cached = store.is_done(instance.kind, &instance.key);
                    nodes.push(Node { instance: instance.clone(), runs: Vec::new(), cached });
                    nodes.len() - 1
                });
                nodes[n].runs.push(r);
                stages.push((instance.kind, n));
            }
            runs.push(PlannedRun { run: run.clone(), stages });
        }
        Plan { name: expanded.file.name.clone(), axes: expanded.axes.clone(), runs, nodes }
    }

    pub fn status(&self, node: usize) -> Status {
        let node = &self.nodes[node];
        if node.cached {
            Status::Cached
        } else if node.runs.len() > 1 {
            Status::Shared(node.runs.len())
        } else {
            Status::ToRun
        }
    }

    /// Stage executions still to do.
    pub fn pending(&self) -> usize {
        self.nodes.iter().filter(|n| !n.cached).count()
    }

    /// The plan as a table, one row per run.
    pub fn render(&self, out_root: &str) -> String {
        let stage_total: usize = self.runs.iter().map(|r| r.stages.len()).sum();
        let cached = self.nodes.iter().filter(|n| n.cached).count();
        let mut text = String::new();
        let _ = writeln!(
            text,
            "plan for {}: {} runs, {} stages in all, {} stage executions to run ({} cached), output in {out_root}",
            self.name,
            self.runs.len(),
            stage_total,
            self.pending(),
            cached
        );
        let mut header: Vec<String> = vec!["run_id".into()];
        header.extend(self.axes.iter().cloned());
        header.extend(StageKind::ALL.iter().map(|k| k.name().to_string()));
        let mut rows = vec![header];
        for run in &self.runs {
            let mut row = vec![run.run.run_id.clone()];
            for axis in &self.axes {
                row.push(run.run.axes.get(axis).map(show_value).unwrap_or_default());
            }
            for kind in StageKind::ALL {
                let cell = match run.stages.iter().find(|(k, _)| *k == kind) {
                    Some((_, n)) => self.status(*n).to_string(),
                    None => "-".to_string(),
                };
                row.push(cell);
            }
            rows.push(row);
        }
        text.push_str(&table(&rows));
        text.push_str(
            "\nrun: executes for this run only; shared×K: executes once for K runs; cached: a finished output is reused; -: not part of this run\n",
        );
        text
    }
}

/// A sweep value as people read it: strings without quotes.
pub fn show_value(value: &serde_json::Value) -> String {
    match value {
        serde_json::Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

/// Left-aligned columns separated by two spaces.
pub fn table(rows: &[Vec<String>]) -> String {
    let columns = rows.iter().map(Vec::len).max().unwrap_or(0);
    let widths: Vec<usize> = (0..columns)
        .map(|c| rows.iter().filter_map(|r| r.get(c)).map(|s| s.chars().count()).max().unwrap_or(0))
        .collect();
    let mut out = String::new();
    for row in rows {
        let mut line = String::new();
        for (c, cell) in row.iter().enumerate() {
            if c > 0 {
                line.push_str("  ");
            }
            line.push_str(cell);
            line.push_str(&" ".repeat(widths[c] - cell.chars().count()));
        }
        out.push_str(line.trim_end());
        out.push('\n');
    }
    out
}
