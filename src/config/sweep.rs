//! Sweep expansion: the `[sweep]` grid and zip axes and the `seeds` list are checked against the
//! schema, then the layered file is expanded into its points × seeds; each point is resolved into
//! an [`Experiment`] and checked by `validate` (what it means) and `supported` (whether this build
//! can run it), and two runs that resolve to the same configuration are an error. A problem with a
//! swept value points at the axis value that set it.

use std::collections::BTreeMap;

use serde_json::Value;

use super::diagnostic::{Diagnostic, KeyPath, Location, from_serde_message};
use super::experiment::{Experiment, stable_hash};
use super::fields;
use super::layer::{Layers, OverrideKey};
use super::load::Run;
use super::raw::ExperimentFile;
use super::{supported, validate};

type Diagnostics = Vec<Diagnostic>;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum AxisKind {
    Grid,
    Zip,
}

impl AxisKind {
    fn name(self) -> &'static str {
        match self {
            AxisKind::Grid => "grid",
            AxisKind::Zip => "zip",
        }
    }
}

/// One sweep axis: a dotted field path and the values it takes.
#[derive(Debug, Clone)]
pub(super) struct Axis {
    kind: AxisKind,
    pub path: String,
    values: Vec<Value>,
}

impl Axis {
    fn key_path(&self) -> KeyPath {
        KeyPath::default().key("sweep").key(self.kind.name()).key(self.path.clone())
    }

    fn location(&self, layers: &Layers, i: usize) -> Location {
        layers.locate(&self.key_path().index(i))
    }
}

/// The file's sweep axes, grid axes first, after checking that each names a sweepable field, is
/// not empty, repeats no grid value, matches the other zip axes' length and is not also set by an
/// override.
pub(super) fn check_axes(
    file: &ExperimentFile,
    override_keys: &[OverrideKey],
    layers: &Layers,
) -> Result<Vec<Axis>, Diagnostics> {
    let mut errors = Vec::new();
    let mut axes = Vec::new();
    let zip_len = file.sweep.zip.values().map(Vec::len).max();
    for (kind, map) in [(AxisKind::Grid, &file.sweep.grid), (AxisKind::Zip, &file.sweep.zip)] {
        for (path, values) in map {
            let axis = Axis { kind, path: path.clone(), values: values.clone() };
            let key = axis.key_path();
            if fields::get(path).is_none() {
                let mut message = format!("sweep axis `{path}` names no field");
                if let Some(best) = fields::closest(path, fields::sweepable) {
                    message.push_str(&format!(", did you mean `{best}`?"));
                }
                errors.push(
                    Diagnostic::new(message, layers.locate_key(&key))
                        .with_key(&key)
                        .note("an axis is a dotted field path such as \"critic.variant\""),
                );
                continue;
            }
            if !fields::sweepable(path) {
                let why = if fields::get(path).is_some_and(|f| f.is_section) {
                    "it is a table; sweep its fields one by one".to_string()
                } else if fields::is_execution(path) {
                    "it says how stages are executed, which no run's results depend on".to_string()
                } else if path == "seeds" {
                    "the top-level `seeds` list already multiplies every run".to_string()
                } else {
                    format!("`{path}` identifies the experiment")
                };
                errors.push(
                    Diagnostic::new(format!("`{path}` cannot be a sweep axis: {why}"), layers.locate_key(&key))
                        .with_key(&key),
                );
                continue;
            }
            if values.is_empty() {
                errors.push(
                    Diagnostic::new(format!("sweep axis `{path}` is empty"), layers.locate(&key))
                        .with_key(&key)
                        .note("an axis needs at least one value; remove it to keep the field's value"),
                );
                continue;
            }
            if kind == AxisKind::Zip && file.sweep.grid.contains_key(path) {
                errors.push(
                    Diagnostic::new(format!("`{path}` is both a grid and a zip axis"), layers.locate_key(&key))
                        .with_key(&key),
                );
                continue;
            }
            if kind == AxisKind::Zip && Some(values.len()) != zip_len {
                errors.push(
                    Diagnostic::new(
                        format!(
                            "zip axis `{path}` has {} values but the longest zip axis has {}",
                            values.len(),
                            zip_len.unwrap_or(0)
                        ),
                        layers.locate(&key),
                    )
                    .with_key(&key)
                    .note("zip axes vary in lockstep, so they must all have the same length"),
                );
                continue;
            }
            // Zip values repeat by design; a repeated zip row is caught as two identical runs.
            for (i, v) in values.iter().enumerate().filter(|_| kind == AxisKind::Grid) {
                if values[..i].contains(v) {
                    errors.push(
                        Diagnostic::new(
                            format!("sweep axis `{path}` lists {v} twice"),
                            layers.locate(&key.clone().index(i)),
                        )
                        .with_key(&key),
                    );
                }
            }
            for OverrideKey { key: k, origin } in override_keys {
                if k == path || path.starts_with(&format!("{k}.")) {
                    errors.push(
                        Diagnostic::new(
                            format!("`{k}` is swept by [sweep]; an override cannot fix it"),
                            Location::Override(origin.clone()),
                        )
                        .with_key(k)
                        .note(format!(
                            "override the axis instead, e.g. --set 'sweep.{}={{\"{path}\" = [...]}}'",
                            kind.name()
                        )),
                    );
                }
            }
            axes.push(axis);
        }
    }
    if errors.is_empty() { Ok(axes) } else { Err(errors) }
}

/// Checks that `seeds` makes at least one run and repeats no seed.
pub(super) fn check_seeds(file: &ExperimentFile, layers: &Layers) -> Result<(), Diagnostics> {
    let mut errors = Vec::new();
    let key = KeyPath::dotted("seeds");
    if file.seeds.is_empty() {
        errors.push(Diagnostic::new("`seeds` is empty: no run would be made", layers.locate(&key)).with_key("seeds"));
    }
    for (i, seed) in file.seeds.iter().enumerate() {
        if file.seeds[..i].contains(seed) {
            errors.push(
                Diagnostic::new(format!("duplicate seed {seed}"), layers.locate(&key.clone().index(i)))
                    .with_key("seeds")
                    .note("each seed makes one run per sweep point; a repeated seed would repeat runs"),
            );
        }
    }
    if errors.is_empty() { Ok(()) } else { Err(errors) }
}

/// Expands the layered file into one resolved, checked run per sweep point and seed.
pub(super) fn expand(file: &ExperimentFile, axes: &[Axis], layers: &Layers) -> Result<Vec<Run>, Diagnostics> {
    let mut base_file = file.clone();
    base_file.sweep = Default::default();
    base_file.profiles = Default::default();
    let base = serde_json::to_value(&base_file).expect("an experiment file serialises");

    check_axis_values(&base, axes, layers)?;

    let mut errors = Vec::new();
    let mut runs = Vec::new();
    let mut ids: BTreeMap<String, usize> = BTreeMap::new();
    for point in sweep_points(axes) {
        let mut json = base.clone();
        let mut axis_values = BTreeMap::new();
        let mut located = BTreeMap::new();
        for (a, i) in &point {
            let axis = &axes[*a];
            set_path(&mut json, &axis.path, axis.values[*i].clone());
            axis_values.insert(axis.path.clone(), axis.values[*i].clone());
            located.insert(axis.path.clone(), axis.location(layers, *i));
        }
        let point_file: ExperimentFile = match serde_json::from_value(json) {
            Ok(f) => f,
            Err(err) => {
                errors.push(Diagnostic::new(format!("a sweep point is invalid: {err}"), Location::File));
                continue;
            }
        };
        for &seed in &file.seeds {
            let experiment = Experiment::resolve(&point_file, seed);
            // First what the run means, then whether this build can run it.
            for problem in validate::check(&experiment).into_iter().chain(supported::check(&experiment)) {
                let location =
                    located.get(problem.path).cloned().unwrap_or_else(|| layers.locate(&KeyPath::dotted(problem.path)));
                let mut d = Diagnostic::new(problem.message, location).with_key(problem.path);
                if let Some(note) = problem.note {
                    d = d.note(note);
                }
                errors.push(d);
            }
            let run_id = stable_hash("run", &experiment.identity_json());
            let mut axes_of_run = axis_values.clone();
            axes_of_run.insert("seed".to_string(), Value::from(seed));
            if let Some(&other) = ids.get(&run_id) {
                errors.push(
                    Diagnostic::new(
                        format!("runs {} and {} resolve to the same configuration", other + 1, runs.len() + 1),
                        layers.locate(&KeyPath::dotted("sweep")),
                    )
                    .note(format!(
                        "run {}: {}",
                        runs.len() + 1,
                        Value::from(serde_json::Map::from_iter(axes_of_run.clone()))
                    )),
                );
            }
            ids.insert(run_id.clone(), runs.len());
            runs.push(Run { run_id, axes: axes_of_run, experiment });
        }
    }
    if errors.is_empty() { Ok(runs) } else { Err(errors) }
}

/// Each axis value alone must be valid for its field.
fn check_axis_values(base: &Value, axes: &[Axis], layers: &Layers) -> Result<(), Diagnostics> {
    let mut errors = Vec::new();
    for axis in axes {
        for (i, value) in axis.values.iter().enumerate() {
            let mut json = base.clone();
            set_path(&mut json, &axis.path, value.clone());
            if let Err(err) = serde_json::from_value::<ExperimentFile>(json) {
                let key = KeyPath::dotted(&axis.path);
                let d = from_serde_message(&err.to_string(), Some(&key), axis.location(layers, i))
                    .note(format!("from sweep axis `{}`", axis.path));
                errors.push(d);
            }
        }
    }
    if errors.is_empty() { Ok(()) } else { Err(errors) }
}

/// Every sweep point as (axis index, value index) pairs: the product of the grid axes (the last
/// axis varying fastest) with the rows of the zip axes.
fn sweep_points(axes: &[Axis]) -> Vec<Vec<(usize, usize)>> {
    let mut points: Vec<Vec<(usize, usize)>> = vec![Vec::new()];
    for (a, axis) in axes.iter().enumerate().filter(|(_, a)| a.kind == AxisKind::Grid) {
        points = points
            .into_iter()
            .flat_map(|p| {
                (0..axis.values.len()).map(move |i| {
                    let mut p = p.clone();
                    p.push((a, i));
                    p
                })
            })
            .collect();
    }
    let zips: Vec<usize> = axes.iter().enumerate().filter(|(_, a)| a.kind == AxisKind::Zip).map(|(a, _)| a).collect();
    if let Some(&first) = zips.first() {
        let rows = axes[first].values.len();
        points = points
            .into_iter()
            .flat_map(|p| {
                let zips = zips.clone();
                (0..rows).map(move |row| {
                    let mut p = p.clone();
                    p.extend(zips.iter().map(|&a| (a, row)));
                    p
                })
            })
            .collect();
    }
    points
}

/// Sets the value at a dotted path of a JSON object, creating tables on the way.
fn set_path(json: &mut Value, path: &str, value: Value) {
    let mut v = json;
    let keys: Vec<&str> = path.split('.').collect();
    for key in &keys[..keys.len() - 1] {
        if !v.get(*key).is_some_and(Value::is_object) {
            v[*key] = Value::Object(Default::default());
        }
        v = &mut v[*key];
    }
    v[keys[keys.len() - 1]] = value;
}
