//! The experiment's field paths (`critic.variant`, `data.use_human`, ...), read off the generated
//! JSON Schema so that `--set`, `PACL_` variables and sweep axes are checked against exactly the
//! fields serde accepts, with a did-you-mean over the same list.

use std::collections::BTreeMap;
use std::sync::OnceLock;

use serde_json::Value;

/// What kind of node a field path names.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Field {
    /// A table of further fields (`critic`), as opposed to a value (`critic.variant`).
    pub is_section: bool,
    /// The allowed values when the field is an enum.
    pub allowed: Vec<String>,
}

/// Every field path of an experiment file except `profiles.*`.
pub fn all() -> &'static BTreeMap<String, Field> {
    static FIELDS: OnceLock<BTreeMap<String, Field>> = OnceLock::new();
    FIELDS.get_or_init(|| {
        let schema = super::schema();
        let mut out = BTreeMap::new();
        walk(&schema, &schema, "", &mut out);
        out.retain(|k, _| k != "profiles" && !k.starts_with("profiles."));
        out
    })
}

/// Whether a dotted path names a field.
pub fn get(path: &str) -> Option<&'static Field> {
    all().get(path)
}

/// Whether a field may be a sweep axis: a value, not the experiment's identity, the sweep or
/// the execution's resources (`[slurm]`, `[robosuite]`, which enter no run id).
pub fn sweepable(path: &str) -> bool {
    get(path).is_some_and(|f| !f.is_section)
        && !matches!(path, "name" | "seeds" | "description")
        && !path.starts_with("sweep")
        && !is_execution(path)
}

/// Whether a field says how runs are executed (`[slurm]`, `[robosuite]`'s bridges), not what
/// they compute.
pub fn is_execution(path: &str) -> bool {
    ["slurm", "robosuite"].iter().any(|s| path == *s || path.strip_prefix(s).is_some_and(|rest| rest.starts_with('.')))
}

/// The field path closest to `path` (for "did you mean").
pub fn closest(path: &str, filter: impl Fn(&str) -> bool) -> Option<&'static str> {
    // Compare against full paths, so `critic.varient` finds `critic.variant` and `crtic.variant`
    // finds it too.
    super::diagnostic::closest(path, all().keys().map(String::as_str).filter(|k| filter(k)))
}

fn resolve<'a>(root: &'a Value, schema: &'a Value) -> &'a Value {
    if let Some(reference) = schema.get("$ref").and_then(Value::as_str) {
        let name = reference.trim_start_matches("#/$defs/");
        if let Some(def) = root.get("$defs").and_then(|d| d.get(name)) {
            return resolve(root, def);
        }
    }
    // `Option<Struct>` is `anyOf: [{$ref}, {type: null}]`.
    for combinator in ["anyOf", "oneOf"] {
        if let Some(options) = schema.get(combinator).and_then(Value::as_array) {
            let non_null: Vec<&Value> =
                options.iter().filter(|o| o.get("type").and_then(Value::as_str) != Some("null")).collect();
            if non_null.len() == 1 {
                return resolve(root, non_null[0]);
            }
        }
    }
    schema
}

fn allowed_values(root: &Value, schema: &Value) -> Vec<String> {
    let schema = resolve(root, schema);
    let mut out = Vec::new();
    if let Some(values) = schema.get("enum").and_then(Value::as_array) {
        out.extend(values.iter().filter_map(Value::as_str).map(str::to_string));
    }
    for combinator in ["oneOf", "anyOf"] {
        for option in schema.get(combinator).and_then(Value::as_array).into_iter().flatten() {
            let option = resolve(root, option);
            if let Some(c) = option.get("const").and_then(Value::as_str) {
                out.push(c.to_string());
            }
            if let Some(values) = option.get("enum").and_then(Value::as_array) {
                out.extend(values.iter().filter_map(Value::as_str).map(str::to_string));
            }
        }
    }
    out
}

fn walk(root: &Value, schema: &Value, prefix: &str, out: &mut BTreeMap<String, Field>) {
    let schema = resolve(root, schema);
    let Some(properties) = schema.get("properties").and_then(Value::as_object) else { return };
    for (name, sub) in properties {
        let path = if prefix.is_empty() { name.clone() } else { format!("{prefix}.{name}") };
        let resolved = resolve(root, sub);
        let is_section = resolved.get("properties").is_some();
        out.insert(path.clone(), Field { is_section, allowed: allowed_values(root, sub) });
        if is_section {
            walk(root, resolved, &path, out);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn field_paths_cover_sections_and_enums() {
        assert!(get("critic").unwrap().is_section);
        let variant = get("critic.variant").unwrap();
        assert!(!variant.is_section);
        assert_eq!(variant.allowed, ["one-step", "predictive-one-step", "chunk", "pacl"]);
        assert!(get("data.use_failure").is_some());
        assert!(get("robot.address").is_some());
        assert!(get("profiles").is_none());
        assert!(sweepable("inference.candidates"));
        assert!(!sweepable("critic"));
        assert!(!sweepable("name"));
        assert!(get("slurm.partition").is_some());
        assert!(!sweepable("slurm.gpus"), "resources are not a run's configuration");
        assert_eq!(closest("critic.varient", |_| true), Some("critic.variant"));
    }
}
