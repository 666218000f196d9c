//! A simulated task as a [`Robot`]: what `pacl serve sim` serves. Each session owns one
//! [`SimEnv`] of the task; the task's success check is the robot's success detector and its
//! scripted operator the demonstrator, so that an experiment run against this server in `sync`
//! mode gives the numbers of `backend = "sim"` for the same seeds.

use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

use super::{
    ActionSpace, Blending, CameraSpec, Capabilities, Chunk, ControlMode, Demonstrator, EpisodeEnd, Event, Labeller,
    PROTOCOL_VERSION, QueueCounts, Refusal, Request, Robot, RobotOutcome, RobotSession, Stamped,
};
use crate::episode::{Environment, Observation};
use crate::sim::{self, CompiledTask, Profile, SimEnv, TaskId};

/// A simulated task served to at most `max_sessions` sessions at once.
pub struct SimRobot {
    task: TaskId,
    compiled: Arc<CompiledTask>,
    capabilities: Capabilities,
    /// Cameras rendered into every observation it sends (none by default).
    cameras: sim::Cameras,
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
            // A task without a scripted operator would be served without a demonstrator.
            demonstrator: if task.has_operator() { Demonstrator::Scripted } else { Demonstrator::None },
            max_steps: env.horizon() as u32,
            max_sessions,
        };
        Ok(SimRobot {
            task,
            compiled,
            capabilities,
            cameras: sim::Cameras::default(),
            open: Arc::new(AtomicU32::new(0)),
        })
    }

    /// Reports its task as `name` and its identity as `sim:<name>`: the simulation stands in for
    /// a robot set up for a task of its own (`task = "pick_cup"`, `backend = "robot"`), so that
    /// such an experiment can be rehearsed before the robot is there.
    pub fn serving_as(mut self, name: &str) -> SimRobot {
        self.capabilities.task = name.to_string();
        self.capabilities.identity = format!("sim:{name}");
        self
    }

    /// Renders `cameras` into every observation it sends, and says so in its capabilities.
    /// Refused where the task lacks a camera, or the build cannot render (`--features render`).
    pub fn with_cameras(mut self, cameras: sim::Cameras) -> Result<SimRobot, sim::CameraError> {
        cameras.apply(SimEnv::new(&self.compiled))?;
        self.capabilities.cameras = cameras
            .names
            .iter()
            .map(|name| CameraSpec { name: name.clone(), width: cameras.width, height: cameras.height })
            .collect();
        self.cameras = cameras;
        Ok(self)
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
            env: self.cameras.apply(SimEnv::new(&self.compiled)).expect("the cameras were checked at `with_cameras`"),
            running: None,
            async_ended: false,
            open: self.open.clone(),
        }))
    }
}

struct SimSession {
    task: TaskId,
    env: SimEnv,
    running: Option<Running>,
    /// The last episode was async and no other has started: a chunk now was decided before
    /// the client saw its end, and is ignored.
    async_ended: bool,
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
    /// In async mode, its control loop.
    realtime: Option<Realtime>,
}

/// An async episode's control loop. After the reset's observation it waits for its first
/// chunk (nothing is executed or held while the client decides it); then control step `k` is
/// executed at `k / control_hz` seconds after that chunk came, with the action queued for it
/// or, if none, the hold. The robot's clock reads `(k + 1) / control_hz` at the observation
/// after step `k`: the wait for the first decision is not on it.
struct Realtime {
    /// Where the robot's clock reads 0: one period before the first chunk came (`None` until
    /// then), so that step 0 runs as it comes.
    started: Option<Instant>,
    period: Duration,
    blending: Blending,
    /// `queue[j]`: the action for control step `steps + j`; `None` where no chunk gave one.
    queue: VecDeque<Option<Vec<f32>>>,
    /// The highest chunk index accepted so far.
    last_index: Option<u64>,
    /// Zero motion with the gripper as last commanded (zeros before any action).
    hold: Vec<f32>,
    counts: QueueCounts,
}

impl Realtime {
    /// Queues `chunk` (actions of `dim` entries, the first meant for control step `start`),
    /// with `next` the next step to execute. Actions meant for steps at or past `horizon` are
    /// not kept (the episode ends before them): the queue never outgrows the episode, whatever
    /// `start_time` a client sends.
    fn join(&mut self, index: u64, start: u64, actions: &[f32], dim: usize, next: u64, horizon: u64) {
        if self.last_index.is_some_and(|last| index <= last) {
            // Reordered or repeated: a later chunk is already queued.
            self.counts.chunks_dropped += 1;
            return;
        }
        self.last_index = Some(index);
        if self.started.is_none() {
            let now = Instant::now();
            self.started = Some(now.checked_sub(self.period).unwrap_or(now));
        }
        let steps = actions.len() / dim;
        let skip = next.saturating_sub(start) as usize;
        if skip >= steps {
            self.counts.chunks_dropped += 1;
            return;
        }
        if skip > 0 {
            self.counts.chunks_late += 1;
        }
        if start >= horizon {
            return;
        }
        let steps = steps.min((horizon - start) as usize);
        let actions = &actions[..steps * dim];
        let offset = (start + skip as u64 - next) as usize;
        if self.blending == Blending::Switch {
            self.queue.truncate(offset);
        }
        while self.queue.len() < offset {
            self.queue.push_back(None);
        }
        for (j, action) in actions.chunks_exact(dim).skip(skip).enumerate() {
            match self.queue.get_mut(offset + j) {
                Some(Some(queued)) => {
                    for (q, a) in queued.iter_mut().zip(action) {
                        *q = 0.5 * (*q + a);
                    }
                }
                Some(slot) => *slot = Some(action.to_vec()),
                None => self.queue.push_back(Some(action.to_vec())),
            }
        }
    }

    /// The action for the next control step, counting a hold.
    fn next_action(&mut self) -> Vec<f32> {
        let action = match self.queue.pop_front().flatten() {
            Some(action) => action,
            None => {
                self.counts.held_steps += 1;
                self.hold.clone()
            }
        };
        // Every 7th entry is an arm's gripper: the hold keeps it, and zeroes the motion.
        for (k, (h, a)) in self.hold.iter_mut().zip(&action).enumerate() {
            *h = if k % 7 == 6 { *a } else { 0.0 };
        }
        action
    }
}

impl SimSession {
    fn stamp(&self, steps: u64, observation: Observation, applied_action: Vec<f32>) -> Stamped {
        Stamped { timestamp: steps as f64 / self.env.control_hz(), step: steps, observation, applied_action }
    }

    fn horizon(&self, max_steps: u32) -> u64 {
        let own = self.env.horizon() as u64;
        if max_steps == 0 { own } else { own.min(max_steps as u64) }
    }

    fn end(&self, last: Stamped, success: bool, queue: QueueCounts) -> Event {
        let steps = last.step;
        Event::End(EpisodeEnd {
            last,
            outcome: if success { RobotOutcome::Success } else { RobotOutcome::Failure },
            labelled_by: Labeller::Detector,
            reason: if success { "success" } else { "horizon" }.into(),
            steps,
            queue,
        })
    }

    /// Executes one action of the running episode and sends what followed: an observation
    /// (with `applied`, in async mode, as the action executed), or the episode's end. Returns
    /// whether the episode goes on and the client is there.
    fn execute(&mut self, action: &[f32], applied: Vec<f32>, send: &mut dyn FnMut(Event) -> bool) -> bool {
        // The robot's clock when the action is applied: the step's simulation and rendering
        // come after, so that their time is latency, not jitter of the control period.
        let clock = self.running.as_ref().and_then(|r| r.realtime.as_ref()?.started).map(|s| s.elapsed().as_secs_f64());
        let result = self.env.step(action);
        let running = self.running.as_mut().expect("an episode is running");
        running.steps += 1;
        let (steps, horizon) = (running.steps, running.horizon);
        let over = result.success || result.done || steps >= horizon;
        let mut stamped = self.stamp(steps, result.observation, applied);
        if let Some(clock) = clock {
            // The robot's own clock (zero one period before the first chunk came), read as
            // the step's action was applied.
            stamped.timestamp = clock;
        }
        let event = if over {
            let realtime = self.running.take().and_then(|r| r.realtime);
            self.async_ended = realtime.is_some();
            let queue = realtime.map(|r| r.counts).unwrap_or_default();
            self.end(stamped, result.success, queue)
        } else {
            Event::Observation(stamped)
        };
        send(event) && !over
    }

    fn chunk(&mut self, chunk: &Chunk, send: &mut dyn FnMut(Event) -> bool) {
        let (index, start_time, actions, steps) = (chunk.index, chunk.start_time, &chunk.actions, chunk.steps);
        let dim = self.env.action_dim();
        if actions.len() != steps * dim {
            send(Event::Error(Refusal::invalid(format!(
                "a chunk of {steps} steps with {} values: this robot's actions have {dim} entries",
                actions.len()
            ))));
            return;
        }
        let Some(running) = self.running.as_mut() else {
            if !self.async_ended {
                send(Event::Error(Refusal::invalid("no episode is running: send a Reset first")));
            }
            return;
        };
        if let Some(realtime) = running.realtime.as_mut() {
            let start = (start_time * self.env.control_hz()).round().max(0.0) as u64;
            realtime.join(index, start, actions, dim, running.steps, running.horizon);
            return;
        }
        for action in actions.chunks_exact(dim) {
            if !self.execute(action, Vec::new(), send) {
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
        (self.running, self.async_ended) = (None, false);
        let horizon = self.horizon(max_steps);
        let mut operator = match sim::demo::Operator::new(self.task, profile, seed) {
            Ok(operator) => operator,
            Err(e) => {
                send(Event::Error(Refusal::unsupported(e.to_string())));
                return;
            }
        };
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
                send(self.end(self.stamp(steps, observation, Vec::new()), result.success, QueueCounts::default()));
                return;
            }
        }
        send(self.end(self.stamp(steps, observation, Vec::new()), false, QueueCounts::default()));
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
            Request::Reset { seed, prompt: _, max_steps, mode, blending, .. } => {
                self.async_ended = false;
                let observation = self.env.reset(seed);
                let realtime = (mode == ControlMode::Async).then(|| Realtime {
                    started: None,
                    period: Duration::from_secs_f64(1.0 / self.env.control_hz()),
                    blending,
                    queue: VecDeque::new(),
                    last_index: None,
                    hold: vec![0.0; self.env.action_dim()],
                    counts: QueueCounts::default(),
                });
                self.running = Some(Running { steps: 0, horizon: self.horizon(max_steps), realtime });
                send(Event::Observation(self.stamp(0, observation, Vec::new())));
            }
            Request::Chunk(chunk) => self.chunk(&chunk, send),
            Request::Demonstrate { seed, operator, max_steps } => self.demonstrate(seed, &operator, max_steps, send),
            Request::Stop { reason } => {
                if let Some(running) = self.running.take() {
                    self.async_ended = running.realtime.is_some();
                    let last = self.stamp(running.steps, self.env.observe(), Vec::new());
                    send(Event::End(EpisodeEnd {
                        last,
                        outcome: RobotOutcome::Unknown,
                        labelled_by: Labeller::Nobody,
                        reason: format!("stopped: {reason}"),
                        steps: running.steps,
                        queue: running.realtime.map(|r| r.counts).unwrap_or_default(),
                    }));
                }
            }
        }
    }

    fn next_tick(&self) -> Option<Instant> {
        let running = self.running.as_ref()?;
        let realtime = running.realtime.as_ref()?;
        Some(realtime.started? + realtime.period * (running.steps as u32 + 1))
    }

    fn tick(&mut self, send: &mut dyn FnMut(Event) -> bool) {
        let Some(realtime) = self.running.as_mut().and_then(|r| r.realtime.as_mut()) else { return };
        let action = realtime.next_action();
        self.execute(&action, action.clone(), send);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::wire::{self, Session, Silence};

    /// Chunk `rows` actions of 7 entries, row `k` all `base + 0.01 k`.
    fn rows(base: f32, from: usize, n: usize) -> Vec<f32> {
        (from..from + n).flat_map(|k| [base + 0.01 * k as f32; 7]).collect()
    }

    fn queue_of(r: &Realtime) -> Vec<Option<f32>> {
        r.queue.iter().map(|a| a.as_ref().map(|a| a[0])).collect()
    }

    /// A task without a scripted operator would be served without a demonstrator (every task
    /// has one since ToolHang's).
    #[test]
    fn the_demonstrator_is_the_tasks_scripted_operator_if_it_has_one() {
        for task in TaskId::ALL {
            let want = if task.has_operator() { Demonstrator::Scripted } else { Demonstrator::None };
            assert_eq!(SimRobot::new(task, 1).unwrap().capabilities().demonstrator, want, "{task}");
        }
    }

    fn realtime(blending: Blending) -> Realtime {
        Realtime {
            started: None,
            period: Duration::from_millis(50),
            blending,
            queue: VecDeque::new(),
            last_index: None,
            hold: vec![0.0; 7],
            counts: QueueCounts::default(),
        }
    }

    #[test]
    fn chunks_join_the_queue_by_step_switching_or_averaging() {
        let mut switch = realtime(Blending::Switch);
        switch.join(0, 0, &[1.0; 4 * 7], 7, 0, 400);
        switch.join(1, 2, &[0.0; 4 * 7], 7, 0, 400);
        assert_eq!(queue_of(&switch), [Some(1.0), Some(1.0), Some(0.0), Some(0.0), Some(0.0), Some(0.0)]);
        let mut average = realtime(Blending::Average);
        average.join(0, 0, &[1.0; 4 * 7], 7, 0, 400);
        average.join(1, 2, &[0.0; 4 * 7], 7, 0, 400);
        assert_eq!(queue_of(&average), [Some(1.0), Some(1.0), Some(0.5), Some(0.5), Some(0.0), Some(0.0)]);
        // A chunk beyond the queue leaves a gap that holds; one of an older index is dropped.
        average.join(2, 8, &[0.25; 7], 7, 0, 400);
        assert_eq!(queue_of(&average)[6..], [None, None, Some(0.25)]);
        average.join(1, 0, &[0.75; 7], 7, 0, 400);
        assert_eq!(average.counts, QueueCounts { held_steps: 0, chunks_late: 0, chunks_dropped: 1 });
        // Late: with steps 0..3 executed, the first 3 of 4 actions are past; all 4 of the next.
        let mut late = realtime(Blending::Switch);
        late.join(0, 0, &rows(0.1, 0, 4), 7, 3, 400);
        assert_eq!(queue_of(&late), [Some(0.13)]);
        late.join(1, 0, &rows(0.1, 0, 2), 7, 3, 400);
        assert_eq!(late.counts, QueueCounts { held_steps: 0, chunks_late: 1, chunks_dropped: 1 });
        // Executing: the queued action, then the hold (zero motion, the gripper kept).
        let mut hold = realtime(Blending::Switch);
        hold.join(0, 0, &[0.5, 0.5, 0.5, 0.5, 0.5, 0.5, -1.0], 7, 0, 400);
        assert_eq!(hold.next_action(), [0.5, 0.5, 0.5, 0.5, 0.5, 0.5, -1.0]);
        assert_eq!(hold.next_action(), [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]);
        assert_eq!(hold.counts.held_steps, 1);
        // Nothing is kept past the horizon: a chunk meant for step 2^60 leaves the queue as it
        // was (it used to fill the gap up to it, without bound), one across it is cut there.
        let mut far = realtime(Blending::Switch);
        far.join(0, 1 << 60, &[1.0; 7], 7, 0, 400);
        far.join(1, u64::MAX, &[1.0; 7], 7, 0, 400);
        assert!(queue_of(&far).is_empty());
        far.join(2, 398, &[1.0; 4 * 7], 7, 0, 400);
        assert_eq!(queue_of(&far).len(), 400);
        assert_eq!(far.counts, QueueCounts::default());
    }

    fn async_reset(max_steps: u32) -> Request {
        Request::Reset {
            seed: 3,
            prompt: String::new(),
            max_steps,
            initial_state: Vec::new(),
            initial_model: String::new(),
            mode: ControlMode::Async,
            blending: Blending::Switch,
        }
    }

    /// The observations of one async episode until its end: `(step, applied action)` each.
    fn run_out(session: &mut Session) -> (Vec<(u64, Vec<f32>)>, EpisodeEnd) {
        let mut seen = Vec::new();
        for _ in 0..1000 {
            match session.receive(Duration::from_secs(5)) {
                Ok(Event::Observation(o)) => seen.push((o.step, o.applied_action)),
                Ok(Event::End(end)) => {
                    seen.push((end.last.step, end.last.applied_action.clone()));
                    return (seen, end);
                }
                other => panic!("{other:?}"),
            }
        }
        panic!("the episode did not end");
    }

    fn served() -> (wire::ServerHandle, Session) {
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let server = wire::spawn(Arc::new(SimRobot::new(TaskId::Lift, 2).unwrap()), listener).unwrap();
        let session = Session::open(&server.address.to_string(), Duration::from_secs(5), PROTOCOL_VERSION).unwrap();
        (server, session)
    }

    /// An async episode waits for its first chunk (nothing is executed or held while the client
    /// decides it); from then on it runs on its own clock, holding when its queue is empty.
    #[test]
    fn an_async_episode_waits_for_its_first_chunk_then_runs_at_the_control_rate_holding_when_its_queue_is_empty() {
        let (_server, mut session) = served();
        session.send(&async_reset(6)).unwrap();
        assert!(matches!(session.receive(Duration::from_secs(5)), Ok(Event::Observation(_))));
        // Four periods without a chunk: no step.
        assert!(matches!(session.receive(Duration::from_millis(200)), Err(Silence::Timeout)));
        let started = Instant::now();
        session.send(&Request::Chunk(Chunk { index: 0, start_time: 0.0, steps: 1, actions: rows(0.1, 0, 1) })).unwrap();
        let (seen, end) = run_out(&mut session);
        let took = started.elapsed();
        assert_eq!(seen.iter().map(|(step, _)| *step).collect::<Vec<_>>(), [1, 2, 3, 4, 5, 6]);
        // Step 0 ran the chunk's action, not late; the five after it held (zero motion, the
        // gripper as the chunk left it).
        assert_eq!(seen[0].1, vec![0.1; 7]);
        let hold = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.1];
        assert!(seen[1..].iter().all(|(_, applied)| applied == &hold), "{seen:?}");
        assert_eq!(end.queue, QueueCounts { held_steps: 5, chunks_late: 0, chunks_dropped: 0 });
        // Step 0 at once, then five periods of 50 ms: 0.3 s on the robot's clock (which starts
        // one period before the first chunk), 0.25 s on ours from the chunk on.
        assert!(end.last.timestamp >= 0.3 - 1e-3 && end.last.timestamp < 0.3 + 0.2, "{}", end.last.timestamp);
        assert!(took >= Duration::from_millis(249) && took < Duration::from_secs(3), "{took:?}");
    }

    /// A chunk that arrives after its first steps were executed: those are skipped, the rest
    /// run at their own steps.
    #[test]
    fn a_late_chunk_runs_from_the_current_step() {
        let (_server, mut session) = served();
        session.send(&async_reset(10)).unwrap();
        assert!(matches!(session.receive(Duration::from_secs(5)), Ok(Event::Observation(_))));
        // A one-step chunk of zero motion starts the clock; the steps after it hold.
        session.send(&Request::Chunk(Chunk { index: 0, start_time: 0.0, steps: 1, actions: vec![0.0; 7] })).unwrap();
        let mut executed = 0;
        while executed < 3 {
            match session.receive(Duration::from_secs(5)) {
                Ok(Event::Observation(o)) => executed = o.step,
                other => panic!("{other:?}"),
            }
        }
        session.send(&Request::Chunk(Chunk { index: 1, start_time: 0.0, steps: 8, actions: rows(0.1, 0, 8) })).unwrap();
        let (seen, end) = run_out(&mut session);
        // The observation of step k + 1 carries the action executed at step k: its chunk row
        // or, before the chunk came and after its end, the hold.
        let mut from_chunk = 0;
        for (step, applied) in &seen {
            let k = step - 1;
            if applied[0] != 0.0 {
                assert!((3..8).contains(&k), "step {k} ran {applied:?}");
                assert_eq!(applied, &vec![0.1 + 0.01 * k as f32; 7], "step {k}");
                from_chunk += 1;
            }
        }
        assert!(from_chunk >= 1, "{seen:?}");
        assert_eq!((end.steps, end.queue.chunks_late, end.queue.chunks_dropped), (10, 1, 0));
        // Step 0 ran the first chunk; every other step not run by the late one held.
        assert_eq!(end.queue.held_steps, 10 - 1 - from_chunk);
    }

    /// A chunk overtaken by a later one (reordered on the way) is dropped whole.
    #[test]
    fn a_reordered_chunk_is_dropped() {
        let (_server, mut session) = served();
        session.send(&async_reset(8)).unwrap();
        assert!(matches!(session.receive(Duration::from_secs(5)), Ok(Event::Observation(_))));
        let chunk = |index, base| Request::Chunk(Chunk { index, start_time: 0.0, steps: 8, actions: rows(base, 0, 8) });
        session.send(&chunk(1, 0.5)).unwrap();
        session.send(&chunk(0, -0.5)).unwrap();
        let (seen, end) = run_out(&mut session);
        for (step, applied) in &seen {
            assert!(applied[0] >= 0.0, "step {step} ran the reordered chunk: {applied:?}");
        }
        assert_eq!(end.queue.chunks_dropped, 1);
        assert!(seen.iter().any(|(_, applied)| applied[0] >= 0.5), "{seen:?}");
    }
}
