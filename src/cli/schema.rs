//! `pacl schema`: the JSON Schema (draft 2020-12) of experiment files.

use super::{ExitStatus, Printer};
use crate::config;

pub const EXAMPLES: &str = "Examples:
  pacl schema > schemas/experiment.schema.json";

pub fn run(printer: &Printer) -> anyhow::Result<ExitStatus> {
    printer.write_str(&config::schema_text())?;
    Ok(ExitStatus::Success)
}
