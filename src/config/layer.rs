//! Layering an experiment: the file, then its `--profile`, then the `PACL_*` environment, then
//! each `--set`, merged with figment (later wins). Every layer keeps where its values came from,
//! so that an error about a value points at the layer that set it: a span of the file (or of its
//! `[profiles.NAME]` table), or the override's own text.

use figment::{Figment, Metadata, Profile as FigmentProfile, Provider};

use super::diagnostic::{Diagnostic, KeyPath, Location, Seg, Source, from_serde_message};
use super::fields;
use super::raw::ExperimentFile;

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

/// Where a layer's values came from.
#[derive(Debug, Clone)]
enum LayerKind {
    File,
    Profile(String),
    Override(String),
}

/// One layer: the values it sets, as a TOML tree, and their provenance.
pub(super) struct Layer {
    kind: LayerKind,
    tree: toml::Table,
}

/// A key set by an override, with the override's text (`--set k=v`, `environment variable …`).
pub(super) struct OverrideKey {
    pub key: String,
    pub origin: String,
}

/// The layers of one experiment, lowest first, over the file they were read from.
pub(super) struct Layers<'a> {
    source: &'a Source,
    layers: Vec<Layer>,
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

type Diagnostics = Vec<Diagnostic>;

impl<'a> Layers<'a> {
    /// The bottom layer: the file's own values (its `[profiles.*]` are layers of their own).
    pub fn of_file(source: &'a Source) -> Layers<'a> {
        let mut tree: toml::Table = toml::from_str(&source.text).expect("the file parsed before layering");
        tree.remove("profiles");
        Layers { source, layers: vec![Layer { kind: LayerKind::File, tree }] }
    }

    /// Adds the `[profiles.NAME]` table of the file as a layer, or says that it has none.
    pub fn add_profile(&mut self, file: &ExperimentFile, name: &str) -> Result<(), Diagnostic> {
        if !file.profiles.contains_key(name) {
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
            return Err(Diagnostic::new(message, Location::Override(format!("--profile {name}"))).note(note));
        }
        let raw: toml::Table = toml::from_str(&self.source.text).expect("the file parsed before layering");
        let tree =
            raw.get("profiles").and_then(|p| p.get(name)).and_then(|p| p.as_table()).cloned().unwrap_or_default();
        self.layers.push(Layer { kind: LayerKind::Profile(name.to_string()), tree });
        Ok(())
    }

    /// Adds one layer per `PACL_*` variable and `--set`, in that order, after checking that each
    /// names a field; returns the keys they set.
    pub fn add_overrides(&mut self, overrides: &Overrides) -> Result<Vec<OverrideKey>, Diagnostics> {
        let mut errors = Vec::new();
        let mut keys = Vec::new();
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
                    keys.push(OverrideKey { key, origin });
                    self.layers.push(layer);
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
                    keys.push(OverrideKey { key: key.to_string(), origin });
                    self.layers.push(layer);
                }
                Err(d) => errors.push(d),
            }
        }
        if errors.is_empty() { Ok(keys) } else { Err(errors) }
    }

    /// Merges the layers with figment and reads the result as an experiment file; each error
    /// points at the layer that set the bad value.
    pub fn merge(&self) -> Result<ExperimentFile, Diagnostics> {
        let mut figment = Figment::new();
        for (index, layer) in self.layers.iter().enumerate() {
            figment = figment.merge(LayerProvider { index, tree: layer.tree.clone() });
        }
        figment.extract().map_err(|err| self.figment_errors(err))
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
    pub fn locate(&self, path: &KeyPath) -> Location {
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

    /// Where the key (not the value) at `path` was written.
    pub fn locate_key(&self, path: &KeyPath) -> Location {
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
