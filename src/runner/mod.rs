//! The runner: stage keys (`stages`, the one table of what each stage reads), the run store and
//! stage cache on disk (`store`), the plan of a `pacl run` (`plan`), its execution through a
//! pluggable [`StageExecutor`] (`execute`), and `pacl report` (`report`).

pub mod execute;
pub mod plan;
pub mod report;
pub mod stages;
pub mod store;

pub use execute::{
    NodeResult, Outcome, RecordingExecutor, RunError, StageContext, StageError, StageExecutor, Summary, execute,
};
pub use plan::{Plan, Status};
pub use stages::{STAGES, StageInstance, StageKey, StageKind, StageSpec, When, stages_of};
pub use store::{STAGES_DIR, Store};
