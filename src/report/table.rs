//! Result rows and their renderings: one row per evaluated run, as markdown, CSV, JSON or LaTeX,
//! plus the paper's two layouts (methods × tasks; critic variants × N).

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;

use serde::{Deserialize, Serialize};

/// One evaluated run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ResultRow {
    pub experiment: String,
    pub run_id: String,
    pub task: String,
    pub method: String,
    pub critic: String,
    pub conditioning: String,
    pub candidates: u32,
    /// Post-training composition: `D_h`, `D_s`, `D_f` episodes used (`"all"` or a count).
    pub use_human: String,
    pub use_success: String,
    pub use_failure: String,
    pub episodes: u64,
    pub successes: u64,
    pub success_rate: f64,
    pub ci_low: f64,
    pub ci_high: f64,
}

/// Output format of `pacl report`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReportFormat {
    Markdown,
    Csv,
    Json,
    Latex,
}

const COLUMNS: [&str; 15] = [
    "experiment",
    "run_id",
    "task",
    "method",
    "critic",
    "conditioning",
    "candidates",
    "use_human",
    "use_success",
    "use_failure",
    "episodes",
    "successes",
    "success_rate",
    "ci_low",
    "ci_high",
];

fn cells(row: &ResultRow) -> [String; 15] {
    [
        row.experiment.clone(),
        row.run_id.clone(),
        row.task.clone(),
        row.method.clone(),
        row.critic.clone(),
        row.conditioning.clone(),
        row.candidates.to_string(),
        row.use_human.clone(),
        row.use_success.clone(),
        row.use_failure.clone(),
        row.episodes.to_string(),
        row.successes.to_string(),
        format!("{:.4}", row.success_rate),
        format!("{:.4}", row.ci_low),
        format!("{:.4}", row.ci_high),
    ]
}

/// A success rate as the paper prints it, in percent, with its 95% interval.
pub fn percent_with_interval(row: &ResultRow) -> String {
    format!("{:.1} [{:.1}, {:.1}]", 100.0 * row.success_rate, 100.0 * row.ci_low, 100.0 * row.ci_high)
}

/// Renders the rows (one per run) in `format`. JSON is a list of row objects.
pub fn render_rows(rows: &[ResultRow], format: ReportFormat) -> String {
    let table: Vec<Vec<String>> = rows.iter().map(|r| cells(r).to_vec()).collect();
    let header: Vec<String> = COLUMNS.iter().map(|c| c.to_string()).collect();
    match format {
        ReportFormat::Json => serde_json::to_string_pretty(rows).expect("rows serialise") + "\n",
        ReportFormat::Csv => {
            let mut out = header.join(",") + "\n";
            for row in &table {
                let quoted: Vec<String> = row.iter().map(|c| csv_cell(c)).collect();
                out += &(quoted.join(",") + "\n");
            }
            out
        }
        ReportFormat::Markdown => markdown(&header, &table),
        ReportFormat::Latex => latex(&header, &table),
    }
}

fn csv_cell(cell: &str) -> String {
    if cell.contains([',', '"', '\n']) { format!("\"{}\"", cell.replace('"', "\"\"")) } else { cell.to_string() }
}

fn markdown(header: &[String], table: &[Vec<String>]) -> String {
    let mut out = format!("| {} |\n", header.join(" | "));
    out += &format!("|{}\n", "---|".repeat(header.len()));
    for row in table {
        out += &format!("| {} |\n", row.join(" | "));
    }
    out
}

fn latex_escape(cell: &str) -> String {
    cell.replace('\\', "\\textbackslash{}")
        .replace('_', "\\_")
        .replace('%', "\\%")
        .replace('&', "\\&")
        .replace('#', "\\#")
}

fn latex(header: &[String], table: &[Vec<String>]) -> String {
    let mut out = format!("\\begin{{tabular}}{{{}}}\n\\toprule\n", "l".repeat(header.len()));
    let esc = |r: &[String]| r.iter().map(|c| latex_escape(c)).collect::<Vec<_>>().join(" & ");
    let _ = writeln!(out, "{} \\\\\n\\midrule", esc(header));
    for row in table {
        let _ = writeln!(out, "{} \\\\", esc(row));
    }
    out + "\\bottomrule\n\\end{tabular}\n"
}

/// A two-way layout: one line per `row_key`, one column per `column_key`, cells "rate [lo, hi]".
/// Where runs of one cell differ in `detail`, every line of that row key is split by detail and
/// labelled "key (detail)"; runs equal in both keys and detail (seeds of one setting) share a
/// cell, separated by "; ".
pub fn pivot(
    rows: &[ResultRow],
    row_name: &str,
    row_key: impl Fn(&ResultRow) -> String,
    column_key: impl Fn(&ResultRow) -> String,
    detail: impl Fn(&ResultRow) -> String,
    format: ReportFormat,
) -> String {
    let mut details: BTreeMap<(String, String), BTreeSet<String>> = BTreeMap::new();
    for row in rows {
        details.entry((row_key(row), column_key(row))).or_default().insert(detail(row));
    }
    let split: BTreeSet<String> = details.into_iter().filter(|(_, d)| d.len() > 1).map(|((r, _), _)| r).collect();
    let mut grid: BTreeMap<String, BTreeMap<String, Vec<String>>> = BTreeMap::new();
    let mut columns = BTreeSet::new();
    for row in rows {
        let key = row_key(row);
        let r = if split.contains(&key) { format!("{key} ({})", detail(row)) } else { key };
        let c = column_key(row);
        columns.insert(c.clone());
        grid.entry(r).or_default().entry(c).or_default().push(percent_with_interval(row));
    }
    let columns: Vec<String> = columns.into_iter().collect();
    let mut header = vec![row_name.to_string()];
    header.extend(columns.iter().cloned());
    let table: Vec<Vec<String>> = grid
        .into_iter()
        .map(|(r, cells)| {
            let mut line = vec![r];
            line.extend(columns.iter().map(|c| cells.get(c).map(|v| v.join("; ")).unwrap_or_default()));
            line
        })
        .collect();
    match format {
        ReportFormat::Latex => latex(&header, &table),
        ReportFormat::Csv => {
            let mut out = header.iter().map(|c| csv_cell(c)).collect::<Vec<_>>().join(",") + "\n";
            for line in &table {
                out += &(line.iter().map(|c| csv_cell(c)).collect::<Vec<_>>().join(",") + "\n");
            }
            out
        }
        ReportFormat::Json => {
            let objects: Vec<BTreeMap<&str, &str>> = table
                .iter()
                .map(|line| header.iter().map(String::as_str).zip(line.iter().map(String::as_str)).collect())
                .collect();
            serde_json::to_string_pretty(&objects).expect("serialise") + "\n"
        }
        ReportFormat::Markdown => markdown(&header, &table),
    }
}

/// "N=4, pacl critic" (or "N=1" for a policy without a critic).
fn inference_detail(row: &ResultRow) -> String {
    if row.candidates > 1 {
        format!("N={}, {} critic", row.candidates, row.critic)
    } else {
        format!("N={}", row.candidates)
    }
}

/// The paper's main-results layout: methods × tasks. A method evaluated in several ways on one
/// task (N, critic) gets one line per way, labelled with it.
pub fn methods_by_tasks(rows: &[ResultRow], format: ReportFormat) -> String {
    pivot(rows, "method", |r| r.method.clone(), |r| r.task.clone(), inference_detail, format)
}

/// The paper's critic-design layout: critic variants × N candidates. A variant used under
/// several methods at one N gets one line per method.
pub fn variants_by_candidates(rows: &[ResultRow], format: ReportFormat) -> String {
    pivot(rows, "critic", |r| r.critic.clone(), |r| format!("N={}", r.candidates), |r| r.method.clone(), format)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stats::{Z_95, wilson_interval};

    fn row(method: &str, task: &str, critic: &str, n: u32, s: u64, e: u64) -> ResultRow {
        let ci = wilson_interval(s, e, Z_95);
        ResultRow {
            experiment: "x".into(),
            run_id: format!("{method}-{task}-{critic}-{n}"),
            task: task.into(),
            method: method.into(),
            critic: critic.into(),
            conditioning: "q".into(),
            candidates: n,
            use_human: "all".into(),
            use_success: "all".into(),
            use_failure: "all".into(),
            episodes: e,
            successes: s,
            success_rate: ci.rate,
            ci_low: ci.low,
            ci_high: ci.high,
        }
    }

    #[test]
    fn json_rows_round_trip() {
        let rows = vec![row("dp", "lift", "pacl", 1, 7, 10), row("pacl", "lift", "pacl", 12, 9, 10)];
        let json = render_rows(&rows, ReportFormat::Json);
        let back: Vec<ResultRow> = serde_json::from_str(&json).unwrap();
        assert_eq!(back, rows);
    }

    #[test]
    fn csv_and_markdown_have_one_line_per_run() {
        let rows = vec![row("dp", "lift", "pacl", 1, 7, 10), row("pacl", "can", "pacl", 12, 9, 10)];
        let csv = render_rows(&rows, ReportFormat::Csv);
        assert_eq!(csv.lines().count(), 3);
        assert!(csv.starts_with("experiment,run_id,task,method"));
        assert!(csv.contains(",dp,pacl,q,1,all,all,all,10,7,0.7000,"), "{csv}");
        let md = render_rows(&rows, ReportFormat::Markdown);
        assert_eq!(md.lines().count(), 4);
        let tex = render_rows(&rows, ReportFormat::Latex);
        assert!(tex.contains("run\\_id") && tex.contains("\\bottomrule"));
    }

    #[test]
    fn pivots_place_each_run_in_its_cell() {
        let rows = vec![
            row("dp", "lift", "pacl", 1, 5, 10),
            row("pacl", "lift", "pacl", 12, 9, 10),
            row("pacl", "can", "pacl", 12, 10, 10),
        ];
        let md = methods_by_tasks(&rows, ReportFormat::Markdown);
        let lines: Vec<&str> = md.lines().collect();
        assert_eq!(lines[0], "| method | can | lift |");
        assert!(lines[2].starts_with("| dp |  | 50.0 ["), "{md}");
        assert!(lines[3].starts_with("| pacl | 100.0 [72.2, 100.0] | 90.0 ["), "{md}");
        let variants = variants_by_candidates(&rows, ReportFormat::Csv);
        assert_eq!(variants.lines().next().unwrap(), "critic,N=1,N=12");
        assert!(variants.contains("\"90.0 ["), "cells with commas are quoted: {variants}");
    }

    #[test]
    fn a_method_evaluated_two_ways_gets_two_labelled_lines() {
        let rows = vec![
            row("dp", "lift", "-", 1, 5, 10),
            row("dp", "lift", "pacl", 4, 8, 10),
            row("dp", "lift", "one-step", 4, 6, 10),
            row("pacl", "lift", "pacl", 4, 7, 10),
        ];
        let md = methods_by_tasks(&rows, ReportFormat::Markdown);
        let lines: Vec<&str> = md.lines().skip(2).collect();
        assert_eq!(lines.len(), 4, "{md}");
        assert!(lines[0].starts_with("| dp (N=1) | 50.0 ["), "{md}");
        assert!(lines[1].starts_with("| dp (N=4, one-step critic) | 60.0 ["), "{md}");
        assert!(lines[2].starts_with("| dp (N=4, pacl critic) | 80.0 ["), "{md}");
        assert!(lines[3].starts_with("| pacl | 70.0 ["), "pacl has one way, no label: {md}");
        // The pacl critic ranks at N = 4 under two methods: one line each.
        let variants = variants_by_candidates(&rows, ReportFormat::Markdown);
        assert!(
            variants.contains("| pacl (dp) |  | 80.0 [") && variants.contains("| pacl (pacl) |  | 70.0 ["),
            "{variants}"
        );
        assert!(variants.contains("| one-step |  | 60.0 ["), "{variants}");
        // Seeds of one setting still share a cell.
        let seeds = vec![row("dp", "lift", "-", 1, 5, 10), row("dp", "lift", "-", 1, 6, 10)];
        let md = methods_by_tasks(&seeds, ReportFormat::Markdown);
        assert!(md.contains("| dp | 50.0 [") && md.contains("; 60.0 ["), "{md}");
    }
}
