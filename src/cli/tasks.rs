//! `pacl tasks [show TASK [--mjcf]]`: the simulated tasks, or one task's observation layout and
//! robomimic cameras, or its scene MJCF.

use clap::{Args, Subcommand};

use super::{ExitStatus, Printer};
use crate::episode::Environment;
use crate::sim::{self, TaskId, env::SUBSTEPS};

pub const EXAMPLES: &str = "Examples:
  pacl tasks
  pacl tasks show square
  pacl tasks show lift --mjcf > lift.xml";

#[derive(Debug, Args)]
pub struct TasksArgs {
    #[command(subcommand)]
    pub command: Option<TasksCommand>,
}

#[derive(Debug, Subcommand)]
pub enum TasksCommand {
    /// Show one task: its observation keys and sizes, or its full scene MJCF.
    #[command(after_help = "Examples:\n  pacl tasks show square\n  pacl tasks show lift --mjcf > lift.xml")]
    Show {
        /// Task name (`pacl tasks` lists them).
        #[arg(value_parser = parse_task)]
        task: TaskId,
        /// Print the complete scene MJCF instead of the summary.
        #[arg(long)]
        mjcf: bool,
    },
}

/// A task name from the command line.
pub fn parse_task(name: &str) -> Result<TaskId, String> {
    name.parse::<TaskId>().map_err(|e| e.to_string())
}

pub fn run(args: &TasksArgs, printer: &Printer) -> anyhow::Result<ExitStatus> {
    match &args.command {
        None => {
            for task in TaskId::ALL {
                writeln!(printer, "{:<9} {}", task.name(), task.description())?;
            }
        }
        Some(TasksCommand::Show { task, mjcf: true }) => printer.write_str(&sim::scene_mjcf(*task))?,
        Some(TasksCommand::Show { task, mjcf: false }) => {
            let mut env = sim::make_env(*task)?;
            let obs = env.reset(0);
            writeln!(printer, "task        {task}")?;
            writeln!(
                printer,
                "horizon     {} control steps at {} Hz ({SUBSTEPS} physics steps each)",
                env.horizon(),
                env.control_hz()
            )?;
            writeln!(
                printer,
                "action      {} (per arm: 3 translation × 0.05 m, 3 axis-angle × 0.5 rad, 1 gripper)",
                env.action_dim()
            )?;
            writeln!(printer, "cameras     {}", task.cameras().join(", "))?;
            for (key, value) in &obs.low_dim {
                writeln!(printer, "obs         {key:<22} {}", value.len())?;
            }
        }
    }
    Ok(ExitStatus::Success)
}
