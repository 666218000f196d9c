//! Result rows and their renderings: one row per evaluated run ([`ResultRow`]) and one per
//! configuration pooled over its seeds ([`PooledRow`]), as markdown, CSV, JSON or LaTeX, plus the
//! paper's two layouts (methods × tasks; critic variants × N) of the pooled rows.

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
    /// Episodes with a known outcome (the rate's trials) and their successes.
    pub episodes: u64,
    pub successes: u64,
    pub success_rate: f64,
    pub ci_low: f64,
    pub ci_high: f64,
    /// Episodes of unknown outcome (beside the rate, not in it) and attempts abandoned and run
    /// again (a robot's watchdog).
    #[serde(default)]
    pub unknown: u64,
    #[serde(default)]
    pub aborted: u64,
    /// The run's training seed.
    pub seed: u64,
    /// The configuration the run belongs to: a hash of its resolved configuration without `seed`,
    /// shared by the runs that differ only in their seed.
    pub config: String,
}

/// One configuration over its seeds: the runs whose resolved configurations differ only in
/// `seed`, their episodes pooled.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PooledRow {
    pub experiment: String,
    /// [`ResultRow::config`] of its runs.
    pub config: String,
    /// The seeds of its runs, ascending.
    pub seeds: Vec<u64>,
    pub task: String,
    pub method: String,
    pub critic: String,
    pub conditioning: String,
    pub candidates: u32,
    pub use_human: String,
    pub use_success: String,
    pub use_failure: String,
    /// Evaluation episodes and successes summed over the seeds.
    pub episodes: u64,
    pub successes: u64,
    /// Unknown outcomes and abandoned attempts summed over the seeds.
    #[serde(default)]
    pub unknown: u64,
    #[serde(default)]
    pub aborted: u64,
    /// `successes / episodes` of the pooled counts, with its 95% Wilson interval.
    pub success_rate: f64,
    pub ci_low: f64,
    pub ci_high: f64,
    /// The mean of the per-seed success rates.
    pub mean_rate: f64,
    /// The sample standard deviation (divisor `n − 1`) of the per-seed success rates; absent
    /// (`None`) for a single seed, where it is undefined.
    pub std_rate: Option<f64>,
}

/// The rows pooled per configuration ([`ResultRow::config`]), in the order of each
/// configuration's first run.
pub fn pool(rows: &[ResultRow]) -> Vec<PooledRow> {
    let mut order: Vec<&str> = Vec::new();
    let mut groups: BTreeMap<&str, Vec<&ResultRow>> = BTreeMap::new();
    for row in rows {
        let group = groups.entry(&row.config).or_default();
        if group.is_empty() {
            order.push(&row.config);
        }
        group.push(row);
    }
    order
        .into_iter()
        .map(|config| {
            let mut runs = groups.remove(config).expect("grouped");
            runs.sort_by_key(|r| r.seed);
            let first = runs[0];
            let episodes = runs.iter().map(|r| r.episodes).sum();
            let successes = runs.iter().map(|r| r.successes).sum();
            let ci = crate::stats::wilson_interval(successes, episodes, crate::stats::Z_95);
            let rates: Vec<f64> = runs.iter().map(|r| r.success_rate).collect();
            let n = rates.len() as f64;
            let mean_rate = rates.iter().sum::<f64>() / n;
            let std_rate = (rates.len() > 1)
                .then(|| (rates.iter().map(|r| (r - mean_rate).powi(2)).sum::<f64>() / (n - 1.0)).sqrt());
            PooledRow {
                experiment: first.experiment.clone(),
                config: first.config.clone(),
                seeds: runs.iter().map(|r| r.seed).collect(),
                task: first.task.clone(),
                method: first.method.clone(),
                critic: first.critic.clone(),
                conditioning: first.conditioning.clone(),
                candidates: first.candidates,
                use_human: first.use_human.clone(),
                use_success: first.use_success.clone(),
                use_failure: first.use_failure.clone(),
                episodes,
                successes,
                unknown: runs.iter().map(|r| r.unknown).sum(),
                aborted: runs.iter().map(|r| r.aborted).sum(),
                success_rate: ci.rate,
                ci_low: ci.low,
                ci_high: ci.high,
                mean_rate,
                std_rate,
            }
        })
        .collect()
}

/// Output format of `pacl report`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReportFormat {
    Markdown,
    Csv,
    Json,
    Latex,
}

const COLUMNS: [&str; 19] = [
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
    "unknown",
    "aborted",
    "success_rate",
    "ci_low",
    "ci_high",
    "seed",
    "config",
];

fn cells(row: &ResultRow) -> [String; 19] {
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
        row.unknown.to_string(),
        row.aborted.to_string(),
        format!("{:.4}", row.success_rate),
        format!("{:.4}", row.ci_low),
        format!("{:.4}", row.ci_high),
        row.seed.to_string(),
        row.config.clone(),
    ]
}

const POOLED_COLUMNS: [&str; 20] = [
    "experiment",
    "config",
    "seeds",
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
    "unknown",
    "aborted",
    "success_rate",
    "ci_low",
    "ci_high",
    "mean_rate",
    "std_rate",
];

fn pooled_cells(row: &PooledRow) -> [String; 20] {
    [
        row.experiment.clone(),
        row.config.clone(),
        row.seeds.iter().map(u64::to_string).collect::<Vec<_>>().join(" "),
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
        row.unknown.to_string(),
        row.aborted.to_string(),
        format!("{:.4}", row.success_rate),
        format!("{:.4}", row.ci_low),
        format!("{:.4}", row.ci_high),
        format!("{:.4}", row.mean_rate),
        row.std_rate.map_or_else(|| "-".to_string(), |s| format!("{s:.4}")),
    ]
}

/// A success rate as the paper prints it, in percent, with its 95% interval.
pub fn percent_with_interval(rate: f64, low: f64, high: f64) -> String {
    format!("{:.1} [{:.1}, {:.1}]", 100.0 * rate, 100.0 * low, 100.0 * high)
}

/// A pooled row's cell in the layouts: its pooled rate and interval, and how many seeds it pools
/// when more than one.
fn pooled_cell(row: &PooledRow) -> String {
    let cell = percent_with_interval(row.success_rate, row.ci_low, row.ci_high);
    if row.seeds.len() > 1 { format!("{cell} ({} seeds)", row.seeds.len()) } else { cell }
}

/// Renders the rows (one per run) in `format`. JSON is a list of row objects.
pub fn render_rows(rows: &[ResultRow], format: ReportFormat) -> String {
    let table: Vec<Vec<String>> = rows.iter().map(|r| cells(r).to_vec()).collect();
    match format {
        ReportFormat::Json => serde_json::to_string_pretty(rows).expect("rows serialise") + "\n",
        _ => render_table(&COLUMNS, &table, format),
    }
}

/// Renders the pooled rows (one per configuration) in `format`. JSON is a list of row objects,
/// `std_rate` `null` for a single seed; the text formats write `-` there.
pub fn render_pooled(rows: &[PooledRow], format: ReportFormat) -> String {
    let table: Vec<Vec<String>> = rows.iter().map(|r| pooled_cells(r).to_vec()).collect();
    match format {
        ReportFormat::Json => serde_json::to_string_pretty(rows).expect("rows serialise") + "\n",
        _ => render_table(&POOLED_COLUMNS, &table, format),
    }
}

/// The whole report of `pacl report` in `format`: the runs, then the configurations pooled over
/// their seeds; markdown and LaTeX add the paper's layouts of the pooled rows. JSON is one object
/// `{"runs": [...], "configurations": [...]}`; CSV is the two tables separated by an empty line.
pub fn render_report(rows: &[ResultRow], format: ReportFormat) -> String {
    let pooled = pool(rows);
    match format {
        ReportFormat::Json => {
            #[derive(Serialize)]
            struct Report<'a> {
                runs: &'a [ResultRow],
                configurations: &'a [PooledRow],
            }
            serde_json::to_string_pretty(&Report { runs: rows, configurations: &pooled }).expect("rows serialise")
                + "\n"
        }
        ReportFormat::Csv => render_rows(rows, format) + "\n" + &render_pooled(&pooled, format),
        ReportFormat::Markdown | ReportFormat::Latex => {
            let mut out = render_rows(rows, format);
            out += &format!("\nPooled over seeds:\n\n{}", render_pooled(&pooled, format));
            if !rows.is_empty() {
                out += &format!("\nMethods × tasks:\n\n{}\n", methods_by_tasks(&pooled, format));
                out += &format!("Critic variants × N:\n\n{}\n", variants_by_candidates(&pooled, format));
            }
            out
        }
    }
}

fn render_table(columns: &[&str], table: &[Vec<String>], format: ReportFormat) -> String {
    let header: Vec<String> = columns.iter().map(|c| c.to_string()).collect();
    match format {
        ReportFormat::Csv => {
            let mut out = header.join(",") + "\n";
            for row in table {
                let quoted: Vec<String> = row.iter().map(|c| csv_cell(c)).collect();
                out += &(quoted.join(",") + "\n");
            }
            out
        }
        ReportFormat::Markdown => markdown(&header, table),
        ReportFormat::Latex => latex(&header, table),
        ReportFormat::Json => unreachable!("JSON serialises the rows themselves"),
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

/// A two-way layout of pooled rows: one line per `row_key`, one column per `column_key`, cells
/// "rate [lo, hi]" (with the number of seeds pooled when more than one). Where rows of one cell
/// differ in `detail`, every line of that row key is split by detail and labelled "key (detail)";
/// rows equal in both keys and detail (configurations that differ elsewhere, such as the data
/// composition) share a cell, separated by "; ".
pub fn pivot(
    rows: &[PooledRow],
    row_name: &str,
    row_key: impl Fn(&PooledRow) -> String,
    column_key: impl Fn(&PooledRow) -> String,
    detail: impl Fn(&PooledRow) -> String,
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
        grid.entry(r).or_default().entry(c).or_default().push(pooled_cell(row));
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
fn inference_detail(row: &PooledRow) -> String {
    if row.candidates > 1 {
        format!("N={}, {} critic", row.candidates, row.critic)
    } else {
        format!("N={}", row.candidates)
    }
}

/// The paper's main-results layout: methods × tasks, of the pooled rows. A method evaluated in several ways on one
/// task (N, critic) gets one line per way, labelled with it.
pub fn methods_by_tasks(rows: &[PooledRow], format: ReportFormat) -> String {
    pivot(rows, "method", |r| r.method.clone(), |r| r.task.clone(), inference_detail, format)
}

/// The paper's critic-design layout: critic variants × N candidates. A variant used under
/// several methods at one N gets one line per method.
pub fn variants_by_candidates(rows: &[PooledRow], format: ReportFormat) -> String {
    pivot(rows, "critic", |r| r.critic.clone(), |r| format!("N={}", r.candidates), |r| r.method.clone(), format)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stats::{Z_95, wilson_interval};

    fn row(method: &str, task: &str, critic: &str, n: u32, s: u64, e: u64) -> ResultRow {
        seeded(method, task, critic, n, 0, s, e)
    }

    /// A run of seed `seed`; runs that differ only in their seed share a configuration.
    fn seeded(method: &str, task: &str, critic: &str, n: u32, seed: u64, s: u64, e: u64) -> ResultRow {
        let ci = wilson_interval(s, e, Z_95);
        ResultRow {
            experiment: "x".into(),
            run_id: format!("{method}-{task}-{critic}-{n}-{seed}"),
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
            unknown: 0,
            aborted: 0,
            success_rate: ci.rate,
            ci_low: ci.low,
            ci_high: ci.high,
            seed,
            config: format!("{method}-{task}-{critic}-{n}"),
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
        assert!(csv.contains(",dp,pacl,q,1,all,all,all,10,7,0,0,0.7000,"), "{csv}");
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
        let md = methods_by_tasks(&pool(&rows), ReportFormat::Markdown);
        let lines: Vec<&str> = md.lines().collect();
        assert_eq!(lines[0], "| method | can | lift |");
        assert!(lines[2].starts_with("| dp |  | 50.0 ["), "{md}");
        assert!(lines[3].starts_with("| pacl | 100.0 [72.2, 100.0] | 90.0 ["), "{md}");
        let variants = variants_by_candidates(&pool(&rows), ReportFormat::Csv);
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
        let md = methods_by_tasks(&pool(&rows), ReportFormat::Markdown);
        let lines: Vec<&str> = md.lines().skip(2).collect();
        assert_eq!(lines.len(), 4, "{md}");
        assert!(lines[0].starts_with("| dp (N=1) | 50.0 ["), "{md}");
        assert!(lines[1].starts_with("| dp (N=4, one-step critic) | 60.0 ["), "{md}");
        assert!(lines[2].starts_with("| dp (N=4, pacl critic) | 80.0 ["), "{md}");
        assert!(lines[3].starts_with("| pacl | 70.0 ["), "pacl has one way, no label: {md}");
        // The pacl critic ranks at N = 4 under two methods: one line each.
        let variants = variants_by_candidates(&pool(&rows), ReportFormat::Markdown);
        assert!(
            variants.contains("| pacl (dp) |  | 80.0 [") && variants.contains("| pacl (pacl) |  | 70.0 ["),
            "{variants}"
        );
        assert!(variants.contains("| one-step |  | 60.0 ["), "{variants}");
        // Seeds of one setting pool into one cell; configurations equal in the layout's keys
        // (here: the data composition differs) still share a cell.
        let seeds = vec![seeded("dp", "lift", "-", 1, 0, 5, 10), seeded("dp", "lift", "-", 1, 1, 6, 10)];
        let md = methods_by_tasks(&pool(&seeds), ReportFormat::Markdown);
        let pooled = percent_with_interval(0.55, wilson_interval(11, 20, Z_95).low, wilson_interval(11, 20, Z_95).high);
        assert!(md.contains(&format!("| dp | {pooled} (2 seeds) |")), "{md}");
        let mut other = row("dp", "lift", "-", 1, 6, 10);
        other.config = "dp-lift-fewer-demos".into();
        let md = methods_by_tasks(&pool(&[row("dp", "lift", "-", 1, 5, 10), other]), ReportFormat::Markdown);
        assert!(md.contains("| dp | 50.0 [") && md.contains("; 60.0 ["), "{md}");
    }

    /// Two seeds of one configuration and one configuration with one seed.
    fn two_configurations() -> Vec<ResultRow> {
        vec![
            seeded("pacl", "lift", "pacl", 4, 1, 7, 10),
            seeded("dp", "lift", "-", 1, 0, 5, 10),
            seeded("pacl", "lift", "pacl", 4, 0, 9, 20),
        ]
    }

    #[test]
    fn pooling_sums_the_counts_of_a_configurations_seeds() {
        let pooled = pool(&two_configurations());
        assert_eq!(pooled.len(), 2);
        let (pacl, dp) = (&pooled[0], &pooled[1]);
        assert_eq!((pacl.method.as_str(), dp.method.as_str()), ("pacl", "dp"), "first-run order");
        assert_eq!(pacl.seeds, [0, 1], "seeds ascending");
        assert_eq!((pacl.successes, pacl.episodes), (16, 30));
        // The pooled interval is the Wilson interval of the summed counts.
        let ci = wilson_interval(16, 30, Z_95);
        assert_eq!((pacl.success_rate, pacl.ci_low, pacl.ci_high), (ci.rate, ci.low, ci.high));
        // The mean and sample standard deviation of the per-seed rates 0.45 and 0.7.
        assert!((pacl.mean_rate - 0.575).abs() < 1e-12, "{}", pacl.mean_rate);
        let std = ((0.45f64 - 0.575).powi(2) + (0.7f64 - 0.575).powi(2)).sqrt();
        assert!((pacl.std_rate.unwrap() - std).abs() < 1e-12, "{:?}", pacl.std_rate);
        // One seed: its own counts and interval, and no standard deviation.
        assert_eq!(dp.seeds, [0]);
        assert_eq!((dp.successes, dp.episodes), (5, 10));
        let ci = wilson_interval(5, 10, Z_95);
        assert_eq!((dp.success_rate, dp.ci_low, dp.ci_high), (ci.rate, ci.low, ci.high));
        assert_eq!(dp.mean_rate, 0.5);
        assert_eq!(dp.std_rate, None);
    }

    #[test]
    fn every_format_has_the_runs_and_the_pooled_rows() {
        let rows = two_configurations();
        let json: serde_json::Value = serde_json::from_str(&render_report(&rows, ReportFormat::Json)).unwrap();
        assert_eq!(json["runs"].as_array().unwrap().len(), 3);
        let configurations = json["configurations"].as_array().unwrap();
        assert_eq!(configurations.len(), 2);
        assert_eq!(configurations[0]["seeds"], serde_json::json!([0, 1]));
        assert_eq!(configurations[0]["successes"], 16);
        assert!(configurations[1]["std_rate"].is_null());
        let back: Vec<PooledRow> = serde_json::from_value(json["configurations"].clone()).unwrap();
        assert_eq!(back, pool(&rows));

        let csv = render_report(&rows, ReportFormat::Csv);
        let tables: Vec<&str> = csv.split("\n\n").collect();
        assert_eq!(tables.len(), 2, "{csv}");
        assert_eq!(tables[0].lines().count(), 4);
        assert!(tables[1].starts_with("experiment,config,seeds,task,method"), "{csv}");
        assert!(tables[1].contains(",0 1,lift,pacl,pacl,q,4,all,all,all,30,16,0,0,0.5333,"), "{csv}");
        assert!(
            tables[1].contains(",0,lift,dp,-,q,1,all,all,all,10,5,0,0,0.5000,") && tables[1].ends_with(",0.5000,-\n")
        );

        let md = render_report(&rows, ReportFormat::Markdown);
        assert!(md.contains("Pooled over seeds:") && md.contains("| 0 1 | lift | pacl |"), "{md}");
        assert!(md.contains("| pacl | 53.3 [") && md.contains("(2 seeds) |"), "the layout pools: {md}");
        let tex = render_report(&rows, ReportFormat::Latex);
        assert!(tex.contains("std\\_rate") && tex.matches("\\bottomrule").count() == 4, "{tex}");
    }
}
