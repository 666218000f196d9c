//! `pacl serve sim`: a simulated task behind the robot protocol (docs/robot.md), for running an
//! experiment with `backend = "robot"` without a robot, and for testing the protocol's faults.

use std::sync::Arc;

use anyhow::Context as _;
use clap::{Args, Subcommand};

use super::tasks::parse_task;
use super::{ExitStatus, Printer};
use crate::robot::{sim_server::SimRobot, wire};
use crate::sim::{Cameras, TaskId};

pub const EXAMPLES: &str = "Examples:
  pacl serve sim --task lift --port 50051
  pacl serve sim --task square --port 0      # a free port, printed as `listening on 127.0.0.1:PORT`
  pacl serve sim --task lift --cameras agentview,robot0_eye_in_hand   # needs --features render
  pacl serve sim --task lift --serve-as pick_cup   # stands in for a robot set up for pick_cup";

#[derive(Debug, Subcommand)]
pub enum ServeCommand {
    /// Serve a simulated task as a robot: its scripted operator demonstrates, its success check
    /// labels outcomes. Runs until killed.
    #[command(after_help = EXAMPLES)]
    Sim(SimArgs),
}

#[derive(Debug, Args)]
pub struct SimArgs {
    /// Task name (`pacl tasks` lists them).
    #[arg(long, value_parser = parse_task)]
    pub task: TaskId,
    /// TCP port; 0 picks a free one.
    #[arg(long, default_value_t = 50051)]
    pub port: u16,
    /// Address to listen on (loopback unless you mean to serve other machines).
    #[arg(long, default_value = "127.0.0.1")]
    pub host: String,
    /// Sessions served at once (each one simulation).
    #[arg(long, default_value_t = 256)]
    pub max_sessions: u32,
    /// Cameras rendered into every observation sent (comma separated; `pacl tasks show T` lists
    /// the task's). Needs pacl built with `--features render`.
    #[arg(long, value_delimiter = ',')]
    pub cameras: Vec<String>,
    /// Square image size in pixels for `--cameras`.
    #[arg(long, default_value_t = 84)]
    pub image_size: u32,
    /// Report the task as this name (and the identity as `sim:NAME`): rehearse an experiment
    /// of a robot's own task (`task = "pick_cup"`) on the simulation of `--task`.
    #[arg(long, value_name = "NAME", value_parser = parse_robot_task)]
    pub serve_as: Option<String>,
}

/// A robot's own task name, as an experiment file's `task` accepts it.
fn parse_robot_task(name: &str) -> Result<String, String> {
    name.parse::<crate::config::Task>().map(|t| t.name().to_string())
}

pub fn run(command: &ServeCommand, printer: &Printer) -> anyhow::Result<ExitStatus> {
    match command {
        ServeCommand::Sim(args) => {
            let cameras = Cameras::square(&args.cameras, args.image_size);
            let mut robot = SimRobot::new(args.task, args.max_sessions)?.with_cameras(cameras).context("--cameras")?;
            if let Some(name) = &args.serve_as {
                robot = robot.serving_as(name);
            }
            let listener = std::net::TcpListener::bind((args.host.as_str(), args.port))
                .with_context(|| format!("listening on {}:{}", args.host, args.port))?;
            let server = wire::spawn(Arc::new(robot), listener)?;
            writeln!(printer, "listening on {}", server.address)?;
            printer.flush()?;
            tracing::info!(task = %args.task, address = %server.address, "serving");
            loop {
                std::thread::park();
            }
        }
    }
}
