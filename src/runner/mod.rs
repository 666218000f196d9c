//! The runner: stage keys (`stages`, the one table of what each stage reads), the run store and
//! stage cache on disk with the records the runner writes there (`store`), the plan of a
//! `pacl run` (`plan`) and its execution through a pluggable [`StageExecutor`] by an engine:
//! `execute` on this machine, `slurm` on a Slurm cluster (through `sbatch`, the only module that
//! runs Slurm commands).

pub mod execute;
pub mod plan;
pub mod sbatch;
pub mod slurm;
pub mod stages;
pub mod store;

pub use execute::{
    NodeResult, Outcome, RecordingExecutor, RunError, StageContext, StageError, StageExecutor, Summary, execute,
    run_stage, with_causes, write_all_timings, write_runs,
};
pub use plan::{Plan, Status};
pub use stages::{STAGES, StageInstance, StageKey, StageKind, StageSpec, When, stages_in, stages_of};
pub use store::{ReadError, RunRecord, RunStage, STAGES_DIR, StageLock, StageTiming, Store, Submitted};
