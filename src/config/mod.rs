//! Experiment configuration: the schema (`sections`, `raw`), loading with located errors (`load`,
//! `diagnostic`), layered overrides with their provenance (`layer`), sweep expansion (`sweep`) and
//! the semantic checks (`validate`) and this build's limits (`supported`) that produce one resolved
//! [`Experiment`] per run.
//!
//! `raw::ExperimentFile` is what the TOML says, checked for form by serde; [`Experiment`] is a
//! run's validated configuration with every default and implied choice filled in.

pub mod diagnostic;
pub mod experiment;
pub mod fields;
pub mod layer;
pub mod load;
pub mod raw;
pub mod sections;
pub mod supported;
pub mod sweep;
pub mod validate;

pub use diagnostic::{Diagnostic, Location};
pub use experiment::{Experiment, ResolvedActor, stable_hash};
pub use layer::Overrides;
pub use load::{Expanded, Invalid, Run, load, load_str};
pub use raw::ExperimentFile;
pub use sections::*;

/// The JSON Schema (draft 2020-12) of an experiment file, generated from [`ExperimentFile`].
pub fn schema() -> serde_json::Value {
    let generator = schemars::generate::SchemaSettings::draft2020_12().into_generator();
    let schema = generator.into_root_schema_for::<ExperimentFile>();
    serde_json::to_value(schema).expect("a schema is JSON")
}

/// [`schema`] as the text of `schemas/experiment.schema.json`.
pub fn schema_text() -> String {
    let mut text = serde_json::to_string_pretty(&schema()).expect("a schema is JSON");
    text.push('\n');
    text
}
