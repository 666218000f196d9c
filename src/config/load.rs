//! Loading an experiment: parse the file (syntax and form errors located in the file), layer
//! defaults ← file ← profile ← `PACL_` environment ← `--set` (`layer`: errors name the override
//! that supplied the bad value), expand the sweep and resolve and check every run (`sweep`).
//! Nothing is written; the result is either every run or every problem found.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use serde_json::Value;

use super::diagnostic::{Diagnostic, Location, Source, from_serde_message};
use super::experiment::Experiment;
use super::fields;
use super::layer::{Layers, Overrides};
use super::raw::ExperimentFile;
use super::sweep;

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
    match load_source(&mut source, overrides) {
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

type Diagnostics = Vec<Diagnostic>;

/// The steps of loading, each stopping at the first step that finds problems.
fn load_source(source: &mut Source, overrides: &Overrides) -> Result<Expanded, Diagnostics> {
    parse_syntax(source)?;
    let source: &Source = source;
    let file = parse_form(source)?;
    let mut layers = Layers::of_file(source);
    if let Some(name) = &overrides.profile {
        layers.add_profile(&file, name).map_err(|d| vec![d])?;
    }
    let override_keys = layers.add_overrides(overrides)?;
    let layered = layers.merge()?;
    let axes = sweep::check_axes(&layered, &override_keys, &layers)?;
    sweep::check_seeds(&layered, &layers)?;
    let runs = sweep::expand(&layered, &axes, &layers)?;
    let mut axis_names: Vec<String> = axes.iter().map(|a| a.path.clone()).collect();
    axis_names.push("seed".to_string());
    Ok(Expanded { file: layered, axes: axis_names, profiles: file.profiles.keys().cloned().collect(), runs })
}

/// Syntax: the text as a TOML document, kept in `source` to map key paths to spans.
fn parse_syntax(source: &mut Source) -> Result<(), Diagnostics> {
    let doc = toml_edit::ImDocument::parse(source.text.clone()).map_err(|err| {
        let location = err.span().map_or(Location::File, Location::Span);
        let message = err.message().trim().to_string();
        vec![Diagnostic::new(format!("TOML syntax error: {message}"), location)]
    })?;
    source.doc = Some(doc);
    Ok(())
}

/// Form: the file alone against the schema types, located by toml's spans.
fn parse_form(source: &Source) -> Result<ExperimentFile, Diagnostics> {
    toml::from_str(&source.text).map_err(|err| {
        let span = err.span();
        if let Some(field) = err.message().strip_prefix("missing field `").and_then(|r| r.split('`').next()) {
            return vec![missing_field(source, field, span)];
        }
        let key = span.as_ref().and_then(|s| source.path_at(s.start));
        let location = span.map_or(Location::File, Location::Span);
        vec![from_serde_message(err.message(), key.as_ref(), location)]
    })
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
    if let Some(info) = fields::get(&dotted)
        && !info.allowed.is_empty()
    {
        d = d.note(format!("expected one of the values: {}", info.allowed.join(", ")));
    }
    let table = if parent.0.is_empty() { "at the top of the file".to_string() } else { format!("in [{parent}]") };
    d.note(format!("add `{field} = ...` {table}"))
}
