//! The checked-in JSON Schema equals `pacl schema`, and an independent validator (the
//! `jsonschema` crate) accepts every shipped experiment and rejects unknown keys.
//! `BLESS_SCHEMA=1 cargo test` rewrites `schemas/experiment.schema.json`.

use serde_json::Value;

use crate::{experiment_files, root};

fn checked_in_path() -> std::path::PathBuf {
    root().join("schemas").join("experiment.schema.json")
}

#[test]
fn checked_in_schema_is_current() {
    let generated = pacl::config::schema_text();
    if std::env::var_os("BLESS_SCHEMA").is_some() {
        std::fs::create_dir_all(root().join("schemas")).unwrap();
        std::fs::write(checked_in_path(), &generated).unwrap();
    }
    let checked_in = std::fs::read_to_string(checked_in_path()).expect("schemas/experiment.schema.json exists");
    assert!(
        checked_in == generated,
        "schemas/experiment.schema.json is stale: run `BLESS_SCHEMA=1 cargo test schema` and commit it"
    );
}

#[test]
fn pacl_schema_prints_the_checked_in_schema() {
    let out = crate::pacl().arg("schema").output().unwrap();
    assert!(out.status.success());
    let printed: Value = serde_json::from_slice(&out.stdout).unwrap();
    let checked_in: Value = serde_json::from_str(&std::fs::read_to_string(checked_in_path()).unwrap()).unwrap();
    assert_eq!(printed, checked_in);
    assert_eq!(printed["$schema"], "https://json-schema.org/draft/2020-12/schema");
    assert_eq!(printed["additionalProperties"], false);
}

fn validator() -> jsonschema::Validator {
    let schema: Value = serde_json::from_str(&std::fs::read_to_string(checked_in_path()).unwrap()).unwrap();
    jsonschema::validator_for(&schema).expect("the schema is a valid JSON Schema")
}

fn as_json(text: &str) -> Value {
    let table: toml::Table = toml::from_str(text).unwrap();
    serde_json::to_value(table).unwrap()
}

#[test]
fn independent_validator_accepts_every_experiment() {
    let validator = validator();
    for file in experiment_files() {
        let instance = as_json(&std::fs::read_to_string(&file).unwrap());
        let errors: Vec<String> = validator.iter_errors(&instance).map(|e| e.to_string()).collect();
        assert!(errors.is_empty(), "{}: {errors:?}", file.display());
    }
}

#[test]
fn independent_validator_rejects_unknown_keys_and_values() {
    let validator = validator();
    let base = std::fs::read_to_string(root().join("experiments/quickstart.toml")).unwrap();
    let mut top = as_json(&base);
    top["nmae"] = "x".into();
    assert!(!validator.is_valid(&top), "unknown top-level key accepted");
    let mut nested = as_json(&base);
    nested["critic"]["varient"] = "pacl".into();
    assert!(!validator.is_valid(&nested), "unknown nested key accepted");
    let mut value = as_json(&base);
    value["critic"]["variant"] = "pacll".into();
    assert!(!validator.is_valid(&value), "unknown enum value accepted");
    let mut zero = as_json(&base);
    zero["inference"]["candidates"] = 0.into();
    assert!(!validator.is_valid(&zero), "zero candidates accepted");
    let mut count = as_json(&base);
    count["data"]["use_failure"] = "some".into();
    assert!(!validator.is_valid(&count), "a count that is neither a number nor \"all\" accepted");
}
