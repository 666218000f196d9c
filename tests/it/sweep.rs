//! Property tests of sweep expansion: the run count is the product of the axes (times the zip
//! length and the seeds), run ids are unique, and they do not depend on the order in which the
//! file writes its axes and tables.

use std::collections::BTreeSet;
use std::path::Path;

use pacl::config::{Overrides, load_str};
use proptest::prelude::*;

/// A sweep axis and how to write its i-th value.
type Axis = (&'static str, fn(usize) -> String);

/// Grid axes.
const GRID_AXES: [Axis; 4] = [
    ("inference.candidates", |i| (i + 1).to_string()),
    ("critic.variant", |i| format!("\"{}\"", ["one-step", "predictive-one-step", "chunk", "pacl"][i])),
    ("critic.expectile", |i| format!("0.{}", 5 + i)),
    ("eval.episodes", |i| (10 + i).to_string()),
];
/// Zip axes (in lockstep).
const ZIP_AXES: [Axis; 2] = [("eval.seed", |i| (7 * i).to_string()), ("critic.gamma", |i| format!("0.9{i}"))];

fn list(f: fn(usize) -> String, n: usize) -> String {
    format!("[{}]", (0..n).map(f).collect::<Vec<_>>().join(", "))
}

/// An experiment file with the given axis lengths (0 = absent), written in one of two orders.
fn file_text(grid: &[usize], zip: usize, seeds: usize, reversed: bool) -> String {
    let mut grid_lines: Vec<String> = GRID_AXES
        .iter()
        .zip(grid)
        .filter(|(_, n)| **n > 0)
        .map(|((axis, f), n)| format!("\"{axis}\" = {}", list(*f, *n)))
        .collect();
    let mut zip_lines: Vec<String> = if zip > 0 {
        ZIP_AXES.iter().map(|(axis, f)| format!("\"{axis}\" = {}", list(*f, zip))).collect()
    } else {
        vec![]
    };
    let seeds: Vec<String> = (0..seeds).map(|s| (s * 3).to_string()).collect();
    let mut head =
        ["name = \"prop\"".to_string(), "task = \"square\"".into(), format!("seeds = [{}]", seeds.join(", "))];
    let mut critic = ["[critic]".to_string(), "epochs = 3".into(), "batch_size = 8".into()];
    if reversed {
        grid_lines.reverse();
        zip_lines.reverse();
        head.reverse();
        critic[1..].reverse();
    }
    let mut parts = vec![head.join("\n")];
    let mut sections = vec![critic.join("\n")];
    if !grid_lines.is_empty() {
        sections.push(format!("[sweep.grid]\n{}", grid_lines.join("\n")));
    }
    if !zip_lines.is_empty() {
        sections.push(format!("[sweep.zip]\n{}", zip_lines.join("\n")));
    }
    if reversed {
        sections.reverse();
    }
    parts.extend(sections);
    parts.join("\n\n") + "\n"
}

fn run_ids(text: &str) -> Vec<String> {
    let expanded = load_str(Path::new("prop.toml"), text.to_string(), &Overrides::default())
        .unwrap_or_else(|e| panic!("{text}\n{}", e.rendered));
    expanded.runs.into_iter().map(|r| r.run_id).collect()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

    #[test]
    fn runs_are_the_product_of_the_axes(
        grid in proptest::collection::vec(0usize..=4, 4),
        zip in 0usize..=3,
        seeds in 1usize..=3,
    ) {
        let ids = run_ids(&file_text(&grid, zip, seeds, false));
        let expected: usize = grid.iter().filter(|n| **n > 0).product::<usize>() * zip.max(1) * seeds;
        prop_assert_eq!(ids.len(), expected);
        let unique: BTreeSet<&String> = ids.iter().collect();
        prop_assert_eq!(unique.len(), ids.len(), "run ids collide");
    }

    #[test]
    fn run_ids_do_not_depend_on_key_order(
        grid in proptest::collection::vec(0usize..=3, 4),
        zip in 0usize..=2,
        seeds in 1usize..=2,
    ) {
        let forward: BTreeSet<String> = run_ids(&file_text(&grid, zip, seeds, false)).into_iter().collect();
        let backward: BTreeSet<String> = run_ids(&file_text(&grid, zip, seeds, true)).into_iter().collect();
        prop_assert_eq!(&forward, &backward);
        // And they are stable from one load to the next.
        let again: BTreeSet<String> = run_ids(&file_text(&grid, zip, seeds, false)).into_iter().collect();
        prop_assert_eq!(forward, again);
    }
}

#[test]
fn an_axis_value_equal_to_the_files_value_keeps_its_run_id() {
    // A run's id is a hash of its resolved configuration: how the value was reached is irrelevant.
    let swept = run_ids("name = \"p\"\ntask = \"square\"\n[sweep.grid]\n\"inference.candidates\" = [4]\n");
    let set = run_ids("name = \"p\"\ntask = \"square\"\n[inference]\ncandidates = 4\n");
    assert_eq!(swept, set);
}
