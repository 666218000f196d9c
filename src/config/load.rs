//! Loading an experiment: parse the file (syntax and form errors located in the file), layer
//! defaults ← file ← profile ← `PACL_` environment ← `--set` with figment (errors name the
//! override that supplied the bad value), expand the sweep, resolve and check every run.
//! Nothing is written; the result is either every run or every problem found.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use figment::{Figment, Metadata, Profile as FigmentProfile, Provider};
use serde_json::Value;

use super::diagnostic::{Diagnostic, KeyPath, Location, Seg, Source, from_serde_message};
use super::experiment::{Experiment, stable_hash};
use super::fields;
use super::raw::ExperimentFile;
use super::validate;

/// Values given outside the file.
#[derive(Debug, Clone, Default)]
pub struct Overrides {
    /// `--set key=value` arguments, in order (later wins).
    pub sets: Vec<String>,
    /// `--profile NAME`.
    pub profile: Option<String>,
    /// `PACL_*` environment variables (name, value), e.g. `PACL_CRITIC__VARIANT=chunk`.
    pub env: Vec<(String, String)>,
}

impl Overrides {
    /// The `PACL_*` variables of this process's environment.
    pub fn env_from_process() -> Vec<(String, String)> {
        let mut env: Vec<(String, String)> = std::env::vars().filter(|(k, _)| k.starts_with(ENV_PREFIX)).collect();
        env.sort();
        env
    }
}

const ENV_PREFIX: &str = "PACL_";

/// An experiment expanded into its runs.
#[derive(Debug, Clone)]
pub struct Expanded {
    /// The layered file (defaults filled, overrides applied), before sweep expansion.
    pub file: ExperimentFile,
    /// Sweep axis names in expansion order, then `seed`.
    pub axes: Vec<String>,
    /// The names of the file's `[profiles.*]`.
    pub profiles: Vec<String>,
    pub runs: Vec<Run>,
}

/// One run of an experiment.
#[derive(Debug, Clone)]
pub struct Run {
    /// Stable hash of the resolved configuration.
    pub run_id: String,
    /// The sweep axis values of this run (and its `seed`).
    pub axes: BTreeMap<String, Value>,
    pub experiment: Experiment,
}

/// An invalid experiment: every problem found, rendered with file locations.
#[derive(Debug, thiserror::Error)]
#[error("{rendered}")]
pub struct Invalid {
    pub diagnostics: Vec<Diagnostic>,
    /// The diagnostics rendered against the file's text.
    pub rendered: String,
}

/// Loads, layers, expands and validates the experiment file at `path`.
pub fn load(path: &Path, overrides: &Overrides) -> Result<Expanded, Invalid> {
    let source = Source::new(path, String::new());
    let text = match std::fs::read_to_string(path) {
        Ok(text) => text,
        Err(err) => {
            let d = Diagnostic::new(format!("cannot read {}: {err}", path.display()), Location::File);
            return Err(invalid(&source, vec![d]));
        }
    };
    load_str(path, text, overrides)
}

/// Like [`load`] with the file's text given.
pub fn load_str(path: &Path, text: String, overrides: &Overrides) -> Result<Expanded, Invalid> {
    let mut source = Source::new(path, text);
    match Loader::new(&mut source, overrides) {
        Ok(expanded) => Ok(expanded),
        Err(diagnostics) => Err(invalid(&source, diagnostics)),
    }
}

fn invalid(source: &Source, mut diagnostics: Vec<Diagnostic>) -> Invalid {
    let mut seen = BTreeSet::new();
    diagnostics.retain(|d| seen.insert(format!("{d:?}")));
    let rendered = source.render(&diagnostics);
    Invalid { diagnostics, rendered }
}

/// Where a layer's values came from.
#[derive(Debug, Clone)]
enum LayerKind {
    File,
    Profile(String),
    Override(String),
}

struct Layer {
    kind: LayerKind,
    tree: toml::Table,
}

/// A figment provider for one layer; its metadata name is the layer's index so that an
/// extraction error can be traced back to the layer.
struct LayerProvider {
    index: usize,
    tree: toml::Table,
}

impl Provider for LayerProvider {
    fn metadata(&self) -> Metadata {
        Metadata::named(self.index.to_string())
    }
    fn data(&self) -> Result<figment::value::Map<FigmentProfile, figment::value::Dict>, figment::Error> {
        let value = figment::value::Value::serialize(&self.tree)?;
        let dict = value.into_dict().unwrap_or_default();
        Ok(FigmentProfile::Default.collect(dict))
    }
}

struct Loader<'a> {
    source: &'a Source,
    layers: Vec<Layer>,
}

type Diagnostics = Vec<Diagnostic>;

impl<'a> Loader<'a> {
    #[allow(clippy::new_ret_no_self)]
    fn new(source: &'a mut Source, overrides: &Overrides) -> Result<Expanded, Diagnostics> {
        // 1. Syntax.
        let doc = toml_edit::ImDocument::parse(source.text.clone()).map_err(|err| {
            let location = err.span().map_or(Location::File, Location::Span);
            let message = err.message().trim().to_string();
            vec![Diagnostic::new(format!("TOML syntax error: {message}"), location)]
        })?;
        source.doc = Some(doc);
        let source: &Source = source;

        // 2. Form: the file alone against the schema types, located by toml's spans.
        let file: ExperimentFile = toml::from_str(&source.text).map_err(|err| {
            let span = err.span();
            if let Some(field) = err.message().strip_prefix("missing field `").and_then(|r| r.split('`').next()) {
                return vec![missing_field(source, field, span)];
            }
            let key = span.as_ref().and_then(|s| source.path_at(s.start));
            let location = span.map_or(Location::File, Location::Span);
            vec![from_serde_message(err.message(), key.as_ref(), location)]
        })?;
        let mut table: toml::Table = toml::from_str(&source.text).expect("parsed above");
        table.remove("profiles");

        let mut layers = vec![Layer { kind: LayerKind::File, tree: table }];

        // 3. Profile.
        if let Some(name) = &overrides.profile {
            let Some(_) = file.profiles.get(name) else {
                let names: Vec<&str> = file.profiles.keys().map(String::as_str).collect();
                let mut message = format!("unknown profile `{name}`");
                if let Some(best) = super::diagnostic::closest(name, names.iter().copied()) {
                    message.push_str(&format!(", did you mean `{best}`?"));
                }
                let note = if names.is_empty() {
                    "this file defines no [profiles.*]".to_string()
                } else {
                    format!("profiles defined in the file: {}", names.join(", "))
                };
                let d = Diagnostic::new(message, Location::Override(format!("--profile {name}"))).note(note);
                return Err(vec![d]);
            };
            let raw: toml::Table = toml::from_str(&source.text).expect("parsed above");
            let tree =
                raw.get("profiles").and_then(|p| p.get(name)).and_then(|p| p.as_table()).cloned().unwrap_or_default();
            layers.push(Layer { kind: LayerKind::Profile(name.clone()), tree });
        }

        // 4. Environment and --set: key paths checked against the schema's fields.
        let mut errors = Vec::new();
        let mut override_keys = Vec::new();
        for (var, value) in &overrides.env {
            let Some(rest) = var.strip_prefix(ENV_PREFIX) else { continue };
            let key = rest.to_lowercase().replace("__", ".");
            // A `PACL_` variable without `__` that names no top-level field belongs to something
            // else (a tool's own setting), not to the experiment.
            if !rest.contains("__") && fields::get(&key).is_none() {
                tracing::debug!("ignoring environment variable {var}: not an experiment field");
                continue;
            }
            let origin = format!("environment variable {var}={value}");
            match override_layer(&key, value, &origin) {
                Ok(layer) => {
                    override_keys.push((key, origin));
                    layers.push(layer);
                }
                Err(d) => errors.push(d),
            }
        }
        for arg in &overrides.sets {
            let origin = format!("--set {arg}");
            let Some((key, value)) = arg.split_once('=') else {
                errors.push(
                    Diagnostic::new(format!("`--set {arg}` is not KEY=VALUE"), Location::Override(origin))
                        .note("example: --set critic.variant=chunk"),
                );
                continue;
            };
            let key = key.trim();
            match override_layer(key, value.trim(), &origin) {
                Ok(layer) => {
                    override_keys.push((key.to_string(), origin));
                    layers.push(layer);
                }
                Err(d) => errors.push(d),
            }
        }
        if !errors.is_empty() {
            return Err(errors);
        }

        let loader = Loader { source, layers };
        let mut expanded = loader.finish(override_keys)?;
        expanded.profiles = file.profiles.keys().cloned().collect();
        Ok(expanded)
    }

    fn finish(self, override_keys: Vec<(String, String)>) -> Result<Expanded, Diagnostics> {
        // 5. Layer with figment and extract.
        let mut figment = Figment::new();
        for (index, layer) in self.layers.iter().enumerate() {
            figment = figment.merge(LayerProvider { index, tree: layer.tree.clone() });
        }
        let file: ExperimentFile = figment.extract().map_err(|err| self.figment_errors(err))?;

        // 6. Sweep and seeds.
        let axes = self.check_sweep(&file, &override_keys)?;
        self.check_seeds(&file)?;

        // 7. Expand, resolve, check each run.
        let mut base_file = file.clone();
        base_file.sweep = Default::default();
        base_file.profiles = Default::default();
        let base = serde_json::to_value(&base_file).expect("an experiment file serialises");

        let mut errors = Vec::new();
        // Each axis value alone must be valid for its field.
        for axis in &axes {
            for (i, value) in axis.values.iter().enumerate() {
                let mut json = base.clone();
                set_path(&mut json, &axis.path, value.clone());
                if let Err(err) = serde_json::from_value::<ExperimentFile>(json) {
                    let key = KeyPath::dotted(&axis.path);
                    let d = from_serde_message(&err.to_string(), Some(&key), self.axis_location(axis, i))
                        .note(format!("from sweep axis `{}`", axis.path));
                    errors.push(d);
                }
            }
        }
        if !errors.is_empty() {
            return Err(errors);
        }

        let mut runs = Vec::new();
        let mut ids: BTreeMap<String, usize> = BTreeMap::new();
        for point in sweep_points(&axes) {
            let mut json = base.clone();
            let mut axis_values = BTreeMap::new();
            let mut located = BTreeMap::new();
            for (a, i) in &point {
                let axis = &axes[*a];
                set_path(&mut json, &axis.path, axis.values[*i].clone());
                axis_values.insert(axis.path.clone(), axis.values[*i].clone());
                located.insert(axis.path.clone(), self.axis_location(axis, *i));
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
                for problem in validate::check(&experiment) {
                    let location = located
                        .get(problem.path)
                        .cloned()
                        .unwrap_or_else(|| self.locate(&KeyPath::dotted(problem.path)));
                    let mut d = Diagnostic::new(problem.message, location).with_key(problem.path);
                    if let Some(note) = problem.note {
                        d = d.note(note);
                    }
                    errors.push(d);
                }
                let run_id = stable_hash("run", &experiment.to_json());
                let mut axes_of_run = axis_values.clone();
                axes_of_run.insert("seed".to_string(), Value::from(seed));
                if let Some(&other) = ids.get(&run_id) {
                    errors.push(
                        Diagnostic::new(
                            format!("runs {} and {} resolve to the same configuration", other + 1, runs.len() + 1),
                            self.locate(&KeyPath::dotted("sweep")),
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
        if !errors.is_empty() {
            return Err(errors);
        }
        let mut axis_names: Vec<String> = axes.iter().map(|a| a.path.clone()).collect();
        axis_names.push("seed".to_string());
        Ok(Expanded { file, axes: axis_names, profiles: Vec::new(), runs })
    }

    /// The index of the last layer that sets `path` (or a table or value above it).
    fn layer_of(&self, path: &KeyPath) -> Option<usize> {
        (0..self.layers.len()).rev().find(|&i| {
            let mut item = toml::Value::Table(self.layers[i].tree.clone());
            for seg in &path.0 {
                let next = match (seg, &item) {
                    (Seg::Key(k), toml::Value::Table(t)) => t.get(k).cloned(),
                    (Seg::Index(n), toml::Value::Array(a)) => a.get(*n).cloned(),
                    _ => return true,
                };
                match next {
                    Some(v) => item = v,
                    None => return false,
                }
            }
            true
        })
    }

    /// Where the value at `path` came from.
    fn locate(&self, path: &KeyPath) -> Location {
        let Some(index) = self.layer_of(path) else { return Location::Default };
        let in_doc = match &self.layers[index].kind {
            LayerKind::File => path.clone(),
            LayerKind::Profile(name) => KeyPath::default().key("profiles").key(name.clone()).join(path),
            LayerKind::Override(origin) => return Location::Override(origin.clone()),
        };
        // The layer may set a table above `path`: use the deepest path the document has.
        let mut probe = in_doc;
        loop {
            if let Some(span) = self.source.span_of(&probe) {
                return Location::Span(span);
            }
            if probe.0.pop().is_none() {
                return Location::File;
            }
        }
    }

    fn locate_key(&self, path: &KeyPath) -> Location {
        match self.locate(path) {
            Location::Span(_) => {
                let index = self.layer_of(path).expect("located");
                let in_doc = match &self.layers[index].kind {
                    LayerKind::Profile(name) => KeyPath::default().key("profiles").key(name.clone()).join(path),
                    _ => path.clone(),
                };
                self.source.key_span_of(&in_doc).map_or_else(|| self.locate(path), Location::Span)
            }
            other => other,
        }
    }

    fn axis_location(&self, axis: &Axis, i: usize) -> Location {
        self.locate(&axis.key_path().index(i))
    }

    fn figment_errors(&self, err: figment::Error) -> Diagnostics {
        err.into_iter()
            .map(|e| {
                let mut path = KeyPath(e.path.iter().map(|k| Seg::Key(k.clone())).collect());
                let layer = e.metadata.as_ref().and_then(|m| m.name.parse::<usize>().ok());
                let message = match &e.kind {
                    figment::error::Kind::UnknownField(field, expected) => {
                        if path.0.last() != Some(&Seg::Key(field.clone())) {
                            path = path.key(field.clone());
                        }
                        serde_message("unknown field", field, expected)
                    }
                    figment::error::Kind::UnknownVariant(value, expected) => {
                        serde_message("unknown variant", value, expected)
                    }
                    kind => kind.to_string(),
                };
                let location = match layer {
                    Some(_) => self.locate(&path),
                    None => Location::File,
                };
                from_serde_message(&message, (!path.0.is_empty()).then_some(&path), location)
            })
            .collect()
    }

    fn check_sweep(&self, file: &ExperimentFile, override_keys: &[(String, String)]) -> Result<Vec<Axis>, Diagnostics> {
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
                        Diagnostic::new(message, self.locate_key(&key))
                            .with_key(&key)
                            .note("an axis is a dotted field path such as \"critic.variant\""),
                    );
                    continue;
                }
                if !fields::sweepable(path) {
                    let why = if fields::get(path).is_some_and(|f| f.is_section) {
                        "it is a table; sweep its fields one by one".to_string()
                    } else if path == "seeds" {
                        "the top-level `seeds` list already multiplies every run".to_string()
                    } else {
                        format!("`{path}` identifies the experiment")
                    };
                    errors.push(
                        Diagnostic::new(format!("`{path}` cannot be a sweep axis: {why}"), self.locate_key(&key))
                            .with_key(&key),
                    );
                    continue;
                }
                if values.is_empty() {
                    errors.push(
                        Diagnostic::new(format!("sweep axis `{path}` is empty"), self.locate(&key))
                            .with_key(&key)
                            .note("an axis needs at least one value; remove it to keep the field's value"),
                    );
                    continue;
                }
                if kind == AxisKind::Zip && file.sweep.grid.contains_key(path) {
                    errors.push(
                        Diagnostic::new(format!("`{path}` is both a grid and a zip axis"), self.locate_key(&key))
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
                            self.locate(&key),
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
                                self.locate(&key.clone().index(i)),
                            )
                            .with_key(&key),
                        );
                    }
                }
                for (k, origin) in override_keys {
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

    fn check_seeds(&self, file: &ExperimentFile) -> Result<(), Diagnostics> {
        let mut errors = Vec::new();
        let key = KeyPath::dotted("seeds");
        if file.seeds.is_empty() {
            errors.push(Diagnostic::new("`seeds` is empty: no run would be made", self.locate(&key)).with_key("seeds"));
        }
        for (i, seed) in file.seeds.iter().enumerate() {
            if file.seeds[..i].contains(seed) {
                errors.push(
                    Diagnostic::new(format!("duplicate seed {seed}"), self.locate(&key.clone().index(i)))
                        .with_key("seeds")
                        .note("each seed makes one run per sweep point; a repeated seed would repeat runs"),
                );
            }
        }
        if errors.is_empty() { Ok(()) } else { Err(errors) }
    }
}

/// A required field is absent: point at the table that lacks it (the file's start for the top
/// level) and say what it takes.
fn missing_field(source: &Source, field: &str, span: Option<std::ops::Range<usize>>) -> Diagnostic {
    // toml reports the span of the table missing the field; the top level spans the whole file.
    let parent = span.as_ref().filter(|s| s.start > 0).and_then(|s| source.path_at(s.start)).unwrap_or_default();
    let key = parent.clone().key(field);
    let start = span.map_or(0, |s| s.start);
    let mut d = Diagnostic::new(format!("missing required field `{key}`"), Location::Span(start..start)).with_key(&key);
    let dotted = key.to_string();
    if let Some(info) = fields::get(&dotted) {
        if !info.allowed.is_empty() {
            d = d.note(format!("expected one of the values: {}", info.allowed.join(", ")));
        }
    }
    let table = if parent.0.is_empty() { "at the top of the file".to_string() } else { format!("in [{parent}]") };
    d.note(format!("add `{field} = ...` {table}"))
}

fn serde_message(what: &str, word: &str, expected: &[&str]) -> String {
    let list: Vec<String> = expected.iter().map(|e| format!("`{e}`")).collect();
    format!("{what} `{word}`, expected one of {}", list.join(", "))
}

/// Builds the layer for one override, after checking that its key names a field.
fn override_layer(key: &str, value: &str, origin: &str) -> Result<Layer, Diagnostic> {
    let location = Location::Override(origin.to_string());
    if key == "profiles" || key.starts_with("profiles.") {
        return Err(Diagnostic::new("profiles cannot be overridden; choose one with --profile", location).with_key(key));
    }
    if fields::get(key).is_none() {
        let mut message = format!("unknown key `{key}`");
        if let Some(best) = fields::closest(key, |_| true) {
            message.push_str(&format!(", did you mean `{best}`?"));
        }
        return Err(Diagnostic::new(message, location)
            .with_key(key)
            .note("keys are dotted field paths such as critic.variant; `pacl schema` lists them"));
    }
    let mut value = parse_value(value);
    for k in key.rsplit('.') {
        let mut t = toml::Table::new();
        t.insert(k.to_string(), value);
        value = toml::Value::Table(t);
    }
    let toml::Value::Table(tree) = value else { unreachable!() };
    Ok(Layer { kind: LayerKind::Override(origin.to_string()), tree })
}

/// An override's value: a TOML value (`4`, `true`, `[40, 60]`, `"x"`), else the text as a string.
pub fn parse_value(text: &str) -> toml::Value {
    match toml::from_str::<toml::Table>(&format!("v = {text}")) {
        Ok(mut t) => t.remove("v").expect("parsed"),
        Err(_) => toml::Value::String(text.to_string()),
    }
}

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

#[derive(Debug, Clone)]
struct Axis {
    kind: AxisKind,
    path: String,
    values: Vec<Value>,
}

impl Axis {
    fn key_path(&self) -> KeyPath {
        KeyPath::default().key("sweep").key(self.kind.name()).key(self.path.clone())
    }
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
