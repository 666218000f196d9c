//! A simulated task as a [`Robot`]: what `pacl serve sim` serves. Each session owns one
//! [`SimEnv`] of the task; the task's success check is the robot's success detector and its
//! scripted operator the demonstrator, so that an experiment run against this server in `sync`
//! mode gives the numbers of `backend = "sim"` for the same seeds.

use std::sync::Arc;
use std::sync::atomic::{AtomicU32, Ordering};

use super::{
    ActionSpace, Capabilities, Demonstrator, EpisodeEnd, Event, Labeller, PROTOCOL_VERSION, Refusal, Request, Robot,
    RobotOutcome, RobotSession, Stamped,
};
use crate::episode::{Environment, Observation};
use crate::sim::{self, CompiledTask, Profile, SimEnv, TaskId};

/// A simulated task served to at most `max_sessions` sessions at once.
pub struct SimRobot {
    task: TaskId,
    compiled: Arc<CompiledTask>,
    capabilities: Capabilities,
    open: Arc<AtomicU32>,
}

impl SimRobot {
    pub fn new(task: TaskId, max_sessions: u32) -> Result<SimRobot, sim::SimError> {
        let compiled = Arc::new(sim::compile(task)?);
        let mut env = SimEnv::new(&compiled);
        let first = env.reset(0);
        let arms: Vec<String> = compiled.mounts.iter().map(|m| m.prefix.trim_end_matches('_').to_string()).collect();
        let gains = sim::osc::OscGains::default();
        let meaning = arms
            .iter()
            .flat_map(|arm| ["dx", "dy", "dz", "drx", "dry", "drz", "gripper"].map(|m| format!("{arm}_{m}")))
            .collect();
        let capabilities = Capabilities {
            protocol_version: PROTOCOL_VERSION,
            identity: format!("sim:{}", task.name()),
            task: task.name().to_string(),
            arms,
            action: ActionSpace {
                dim: env.action_dim(),
                meaning,
                translation_scale_m: gains.pos_scale,
                rotation_scale_rad: gains.rot_scale,
            },
            control_hz: env.control_hz(),
            cameras: Vec::new(),
            observation_keys: first.low_dim.iter().map(|(k, v)| (k.clone(), v.len())).collect(),
            success_detector: true,
            demonstrator: Demonstrator::Scripted,
            max_steps: env.horizon() as u32,
            max_sessions,
        };
        Ok(SimRobot { task, compiled, capabilities, open: Arc::new(AtomicU32::new(0)) })
    }
}

impl Robot for SimRobot {
    fn capabilities(&self) -> Capabilities {
        self.capabilities.clone()
    }

    fn open(&self) -> Result<Box<dyn RobotSession>, String> {
        let max = self.capabilities.max_sessions;
        if self.open.fetch_add(1, Ordering::SeqCst) >= max {
            self.open.fetch_sub(1, Ordering::SeqCst);
            return Err(format!("all {max} sessions of this server are in use"));
        }
        Ok(Box::new(SimSession {
            task: self.task,
            env: SimEnv::new(&self.compiled),
            running: None,
            open: self.open.clone(),
        }))
    }
}

struct SimSession {
    task: TaskId,
    env: SimEnv,
    running: Option<Running>,
    open: Arc<AtomicU32>,
}

impl Drop for SimSession {
    fn drop(&mut self) {
        self.open.fetch_sub(1, Ordering::SeqCst);
    }
}

/// The episode a session is running.
struct Running {
    steps: u64,
    horizon: u64,
}

impl SimSession {
    fn stamp(&self, steps: u64, observation: Observation, applied_action: Vec<f32>) -> Stamped {
        Stamped { timestamp: steps as f64 / self.env.control_hz(), step: steps, observation, applied_action }
    }

    fn horizon(&self, max_steps: u32) -> u64 {
        let own = self.env.horizon() as u64;
        if max_steps == 0 { own } else { own.min(max_steps as u64) }
    }

    fn end(&self, last: Stamped, success: bool) -> Event {
        let steps = last.step;
        Event::End(EpisodeEnd {
            last,
            outcome: if success { RobotOutcome::Success } else { RobotOutcome::Failure },
            labelled_by: Labeller::Detector,
            reason: if success { "success" } else { "horizon" }.into(),
            steps,
        })
    }

    fn chunk(&mut self, actions: &[f32], steps: usize, send: &mut dyn FnMut(Event) -> bool) {
        let dim = self.env.action_dim();
        if actions.len() != steps * dim {
            send(Event::Error(Refusal::invalid(format!(
                "a chunk of {steps} steps with {} values: this robot's actions have {dim} entries",
                actions.len()
            ))));
            return;
        }
        for action in actions.chunks_exact(dim) {
            let Some(running) = self.running.as_mut() else {
                send(Event::Error(Refusal::invalid("no episode is running: send a Reset first")));
                return;
            };
            let result = self.env.step(action);
            running.steps += 1;
            let (steps, horizon) = (running.steps, running.horizon);
            let over = result.success || result.done || steps >= horizon;
            let stamped = self.stamp(steps, result.observation, Vec::new());
            let event = if over {
                self.running = None;
                self.end(stamped, result.success)
            } else {
                Event::Observation(stamped)
            };
            if !send(event) || over {
                // The rest of a chunk that outlives its episode is not executed.
                return;
            }
        }
    }

    /// The scripted operator's episode, step by step, exactly as `sim::run_demo` runs it.
    fn demonstrate(&mut self, seed: u64, operator: &str, max_steps: u32, send: &mut dyn FnMut(Event) -> bool) {
        let profile = if operator.is_empty() { Ok(Profile::Okay) } else { operator.parse::<Profile>() };
        let Ok(profile) = profile else {
            let known: Vec<&str> = Profile::ALL.iter().map(|p| p.name()).collect();
            send(Event::Error(Refusal::unsupported(format!(
                "operator `{operator}` is not one of this server's scripted operators ({})",
                known.join(", ")
            ))));
            return;
        };
        self.running = None;
        let horizon = self.horizon(max_steps);
        let mut operator = sim::demo::Operator::new(self.task, profile, seed);
        let mut observation = self.env.reset(seed);
        let mut steps = 0u64;
        while steps < horizon {
            let action = operator.act(&observation);
            let result = self.env.step(&action);
            if !send(Event::Observation(self.stamp(steps, observation, action))) {
                return;
            }
            steps += 1;
            observation = result.observation;
            if result.success || result.done {
                send(self.end(self.stamp(steps, observation, Vec::new()), result.success));
                return;
            }
        }
        send(self.end(self.stamp(steps, observation, Vec::new()), false));
    }
}

impl RobotSession for SimSession {
    fn handle(&mut self, request: Request, send: &mut dyn FnMut(Event) -> bool) {
        match request {
            Request::Reset { initial_state, initial_model, .. }
                if !initial_state.is_empty() || !initial_model.is_empty() =>
            {
                // The simulator's scenes are drawn from a seed by pacl's own task builder; a
                // robosuite state vector does not map onto them (the robosuite bridge serves it).
                send(Event::Error(Refusal::unsupported(format!(
                    "this server starts episodes from seeds only: a reset with an initial state of {} values{} \
                     cannot be served (the robosuite bridge restores recorded starts)",
                    initial_state.len(),
                    if initial_model.is_empty() { "" } else { " and an initial model" }
                ))));
            }
            Request::Reset { seed, prompt: _, max_steps, .. } => {
                let observation = self.env.reset(seed);
                self.running = Some(Running { steps: 0, horizon: self.horizon(max_steps) });
                send(Event::Observation(self.stamp(0, observation, Vec::new())));
            }
            Request::Chunk(chunk) => self.chunk(&chunk.actions, chunk.steps, send),
            Request::Demonstrate { seed, operator, max_steps } => self.demonstrate(seed, &operator, max_steps, send),
            Request::Stop { reason } => {
                if let Some(running) = self.running.take() {
                    let last = self.stamp(running.steps, self.env.observe(), Vec::new());
                    send(Event::End(EpisodeEnd {
                        last,
                        outcome: RobotOutcome::Unknown,
                        labelled_by: Labeller::Nobody,
                        reason: format!("stopped: {reason}"),
                        steps: running.steps,
                    }));
                }
            }
        }
    }
}
