//! pacl's side of the robot protocol: [`RobotEnv`], an [`Environment`] over one session in
//! `sync` mode (each step sends a one-action chunk and waits for the observation it produced, so
//! it steps exactly like the simulator) or, in `async` mode, a [`RealtimeEnvironment`] (chunks
//! queued on the robot, executed steps read back as they come), the client-side safety limits,
//! the watchdog, the per-address session ledger, and the robot's demonstrations as episodes.
//!
//! Faults, as the rollout engine sees them ([`Fault`]): no observation within the watchdog time
//! holds the arm (a `Stop`), abandons the episode, and waits up to the grace time for the robot
//! to accept a new session: if it does, the episode is run again ([`Fault::Aborted`]), if not,
//! the stage fails ([`RobotError::Gone`]). A lost connection (the server killed) or a broken
//! protocol fails at once ([`Fault::Failed`]).

use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Condvar, Mutex, OnceLock};
use std::time::{Duration, Instant};

use super::prompt;
use super::wire::{self, Session, Silence};
use super::{
    Blending, Capabilities, Chunk, ControlMode, Demonstrator, Event, Labeller, PROTOCOL_VERSION, QueueCounts, Request,
    RobotError, RobotOutcome,
};
use crate::config::{Backend, ChunkBlending, Experiment, RobotMode};
use crate::episode::{
    EPISODE_SCHEMA_VERSION, Environment, EnvironmentEnd, Episode, EpisodeMeta, Executed, Fault, Observation, Outcome,
    RealtimeEnvironment, RecordedStart, RobotEpisode, Source, StepResult, Timing,
};

/// The client-side safety limits (`[robot]`'s), applied to every action before it is sent.
#[derive(Debug, Clone, PartialEq)]
pub struct SafetyLimits {
    /// m/s of end-effector translation.
    pub max_linear_speed: f64,
    /// rad/s of end-effector rotation.
    pub max_angular_speed: f64,
    /// `(min, max)` corners of the allowed end-effector box, metres.
    pub workspace: Option<([f64; 3], [f64; 3])>,
}

impl SafetyLimits {
    /// Clips `action` (7 entries per arm) so that the commanded motion over one control period
    /// stays within the speed limits and the end effector within the workspace box, read from
    /// the `{arm}_eef_pos` key of `observation`. Entries that need no clipping are left bit for
    /// bit as they are. Returns whether anything was clipped.
    pub fn clip(&self, action: &mut [f32], caps: &Capabilities, observation: &Observation) -> bool {
        let hz = caps.control_hz;
        let (t_scale, r_scale) = (caps.action.translation_scale_m, caps.action.rotation_scale_rad);
        let mut clipped = false;
        for (arm, a) in caps.arms.iter().zip(action.chunks_exact_mut(7)) {
            clipped |= limit_norm(&mut a[0..3], self.max_linear_speed / (t_scale * hz));
            clipped |= limit_norm(&mut a[3..6], self.max_angular_speed / (r_scale * hz));
            let (Some((lo, hi)), Some(pos)) = (self.workspace, observation.low_dim.get(&format!("{arm}_eef_pos")))
            else {
                continue;
            };
            for k in 0..3.min(pos.len()) {
                let target = pos[k] as f64 + a[k] as f64 * t_scale;
                if target < lo[k] || target > hi[k] {
                    a[k] = ((target.clamp(lo[k], hi[k]) - pos[k] as f64) / t_scale) as f32;
                    clipped = true;
                }
            }
        }
        clipped
    }
}

/// Scales `v` down to Euclidean norm `max` if it is longer.
fn limit_norm(v: &mut [f32], max: f64) -> bool {
    let norm = v.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
    if norm <= max {
        return false;
    }
    for x in v.iter_mut() {
        *x = (*x as f64 * max / norm) as f32;
    }
    true
}

/// The sessions this process holds per robot address, so that rollouts running at once (the
/// stages of a sweep under `--jobs`) never ask a robot for more than its `max_sessions`: a
/// rollout that finds them all held here waits for one to be given back.
struct SessionLedger {
    held: Mutex<HashMap<String, u32>>,
    given_back: Condvar,
}

fn ledger() -> &'static SessionLedger {
    static LEDGER: OnceLock<SessionLedger> = OnceLock::new();
    LEDGER.get_or_init(|| SessionLedger { held: Mutex::new(HashMap::new()), given_back: Condvar::new() })
}

/// One of a robot's `max_sessions`, held by this process until dropped.
struct Lease {
    address: String,
}

impl Lease {
    /// A lease on one of the `max_sessions` of `address`, waiting for one if `wait`, otherwise
    /// `None` when all are held.
    fn take(address: &str, max_sessions: u32, wait: bool) -> Option<Lease> {
        let ledger = ledger();
        let mut held = ledger.held.lock().expect("lock");
        loop {
            let n = held.entry(address.to_string()).or_insert(0);
            if *n < max_sessions.max(1) {
                *n += 1;
                return Some(Lease { address: address.to_string() });
            }
            if !wait {
                return None;
            }
            tracing::debug!(address, max_sessions, "waiting for one of the robot's sessions");
            held = ledger.given_back.wait(held).expect("lock");
        }
    }
}

impl Drop for Lease {
    fn drop(&mut self) {
        let ledger = ledger();
        if let Some(n) = ledger.held.lock().expect("lock").get_mut(&self.address) {
            *n = n.saturating_sub(1);
        }
        ledger.given_back.notify_all();
    }
}

/// What the client needs of `[robot]` and the experiment.
#[derive(Debug, Clone)]
pub struct RobotSettings {
    pub addresses: Vec<String>,
    pub identity: String,
    /// The experiment's task: the robot must be set up for it (its capabilities' `task`).
    pub task: String,
    pub control_hz: f64,
    /// The episodes' horizon (`max_steps`).
    pub max_steps: u32,
    pub limits: SafetyLimits,
    pub watchdog: Duration,
    pub grace: Duration,
    /// How the robot executes chunks (`robot.mode`), and in async mode how a chunk joins the
    /// queue and when the next is asked for.
    pub mode: ControlMode,
    pub blending: Blending,
    pub queue_threshold: f64,
    /// Who is asked the outcome of an episode the robot ended without a verdict (the terminal,
    /// when pacl runs at one: [`prompt::terminal`]); `None` keeps such episodes `unknown`.
    pub ask: Option<Arc<dyn prompt::OutcomeAsker>>,
}

impl RobotSettings {
    /// The outcome and labeller of an episode the robot ended with `outcome` by `labelled_by`:
    /// the operator's answer where the robot gave no verdict and someone can be asked
    /// ([`prompt::wants_an_answer`]), else the robot's.
    fn settle(&self, episode: prompt::Unlabelled<'_>, outcome: Outcome, labelled_by: Labeller) -> (Outcome, Labeller) {
        let asked = self
            .ask
            .as_ref()
            .filter(|_| prompt::wants_an_answer(outcome, labelled_by == Labeller::Nobody, episode.reason))
            .and_then(|asker| asker.ask(&episode));
        match asked {
            Some(answer) => (answer, Labeller::Operator),
            None => (outcome, labelled_by),
        }
    }
}

impl RobotSettings {
    /// The settings of a `backend = "robot"` experiment; `None` for the simulator.
    pub fn of(exp: &Experiment) -> Option<RobotSettings> {
        let robot = exp.robot.as_ref().filter(|_| exp.backend == Backend::Robot)?;
        Some(RobotSettings {
            addresses: robot.address.list().into_iter().map(str::to_string).collect(),
            identity: robot.identity.clone(),
            task: exp.task.name().to_string(),
            control_hz: robot.control_rate_hz,
            max_steps: exp.max_steps,
            limits: SafetyLimits {
                max_linear_speed: robot.max_linear_speed,
                max_angular_speed: robot.max_angular_speed,
                workspace: robot.workspace_min.zip(robot.workspace_max),
            },
            watchdog: Duration::from_millis(robot.watchdog_ms),
            grace: Duration::from_secs_f64(robot.grace_s),
            mode: match robot.mode {
                RobotMode::Sync => ControlMode::Sync,
                RobotMode::Async => ControlMode::Async,
            },
            blending: match robot.blending {
                ChunkBlending::Switch => Blending::Switch,
                ChunkBlending::Average => Blending::Average,
            },
            queue_threshold: robot.queue_threshold,
            ask: prompt::terminal(),
        })
    }

    /// Checks that the robot at `address` is the experiment's robot and fits it.
    fn check(&self, address: &str, caps: &Capabilities) -> Result<(), RobotError> {
        if caps.identity != self.identity {
            return Err(RobotError::Identity {
                address: address.into(),
                expected: self.identity.clone(),
                found: caps.identity.clone(),
            });
        }
        let mismatch = |message: String| Err(RobotError::Mismatch { address: address.into(), message });
        if caps.task != self.task {
            return mismatch(format!("it is set up for task `{}`, the experiment's is `{}`", caps.task, self.task));
        }
        if (caps.control_hz - self.control_hz).abs() > 1e-9 {
            return mismatch(format!(
                "it runs at {} Hz, robot.control_rate_hz is {}",
                caps.control_hz, self.control_hz
            ));
        }
        if caps.action.dim != 7 * caps.arms.len() || caps.arms.is_empty() {
            return mismatch(format!(
                "{} action entries for {} arms (7 per arm expected)",
                caps.action.dim,
                caps.arms.len()
            ));
        }
        Ok(())
    }

    /// Opens a session with the robot at `address`, checked. A robot that answers busy (its
    /// sessions held by another client, or one this process just gave back and the robot has not
    /// closed yet) is asked again until the grace time has passed, if `wait`.
    fn open(&self, address: &str, wait: bool) -> Result<Session, RobotError> {
        let deadline = Instant::now() + self.grace;
        loop {
            match Session::open(address, self.grace, PROTOCOL_VERSION) {
                Ok(session) => {
                    self.check(address, &session.capabilities)?;
                    return Ok(session);
                }
                Err(RobotError::Busy { .. }) if wait && Instant::now() + BUSY_RETRY < deadline => {
                    std::thread::sleep(BUSY_RETRY);
                }
                Err(e) => return Err(e),
            }
        }
    }
}

/// How long a client waits before asking a busy robot for a session again.
const BUSY_RETRY: Duration = Duration::from_millis(100);

/// The environments of a rollout of `n` episodes on the experiment's robots: as many sessions as
/// each robot serves at once (its `max_sessions`), up to `n` in all, at least one per robot.
pub fn environments(settings: &RobotSettings, n: usize) -> Result<Vec<Box<dyn Environment>>, RobotError> {
    let mut out: Vec<Box<dyn Environment>> = Vec::new();
    for (i, address) in settings.addresses.iter().enumerate() {
        let caps = wire::describe(address, settings.grace, PROTOCOL_VERSION)?;
        settings.check(address, &caps)?;
        let left_for_others = settings.addresses.len() - i - 1;
        let sessions = (caps.max_sessions.max(1) as usize).min(n.saturating_sub(out.len() + left_for_others).max(1));
        for k in 0..sessions {
            // The first session is waited for; more are taken only while free.
            let Some(lease) = Lease::take(address, caps.max_sessions, k == 0) else { break };
            match RobotEnv::open_leased(settings.clone(), address, lease, k == 0) {
                Ok(env) => out.push(Box::new(env)),
                // Other clients hold the robot's other sessions: run on fewer.
                Err(RobotError::Refused { message, .. } | RobotError::Busy { message, .. }) if k > 0 => {
                    tracing::debug!(address, sessions = k, message, "fewer sessions than asked");
                    break;
                }
                Err(e) => return Err(e),
            }
        }
    }
    Ok(out)
}

/// An [`Environment`] over one session with a robot, in `sync` mode.
pub struct RobotEnv {
    settings: RobotSettings,
    address: String,
    session: Option<Session>,
    /// The robot's session this environment holds (kept across a watchdog's new session).
    _lease: Lease,
    capabilities: Capabilities,
    horizon: usize,
    chunk: u64,
    steps: u64,
    last: Observation,
    fault: Option<Fault>,
    /// Actions the safety limits clipped, over the environment's life.
    pub clipped: u64,
    /// The current episode's record: when it started and its last observation came, the
    /// periods between observations, late chunks, and how the robot ended it.
    started: Instant,
    last_at: Instant,
    periods_ms: Vec<f64>,
    chunks_late: u64,
    end: Option<(Outcome, Labeller, String)>,
    /// An async episode's queue, as the robot counted it at the end.
    queue: QueueCounts,
    /// The current episode's seed (for the operator's question).
    seed: u64,
    /// The robot's timestamp of the last observation (async mode's periods).
    last_stamp: f64,
}

impl RobotEnv {
    /// Opens an environment on one of the robot's sessions, waiting (as [`environments`] does)
    /// for one that this process or another client holds.
    pub fn open(settings: RobotSettings, address: &str) -> Result<RobotEnv, RobotError> {
        let caps = wire::describe(address, settings.grace, PROTOCOL_VERSION)?;
        let lease = Lease::take(address, caps.max_sessions, true).expect("a waiting lease");
        RobotEnv::open_leased(settings, address, lease, true)
    }

    fn open_leased(settings: RobotSettings, address: &str, lease: Lease, wait: bool) -> Result<RobotEnv, RobotError> {
        let session = settings.open(address, wait)?;
        let capabilities = session.capabilities.clone();
        let own = capabilities.max_steps as usize;
        let horizon = (settings.max_steps as usize).min(if own == 0 { usize::MAX } else { own });
        Ok(RobotEnv {
            settings,
            address: address.to_string(),
            session: Some(session),
            _lease: lease,
            capabilities,
            horizon,
            chunk: 0,
            steps: 0,
            last: Observation::default(),
            fault: None,
            clipped: 0,
            started: Instant::now(),
            last_at: Instant::now(),
            periods_ms: Vec::new(),
            chunks_late: 0,
            end: None,
            queue: QueueCounts::default(),
            seed: 0,
            last_stamp: 0.0,
        })
    }

    pub fn capabilities(&self) -> &Capabilities {
        &self.capabilities
    }

    /// The watchdog fired: hold the arm, drop the session, and wait up to the grace time for the
    /// robot to accept a new one.
    fn watchdog_fired(&mut self) -> Fault {
        if let Some(mut session) = self.session.take() {
            // Best effort: a silent robot may not read it.
            let _ = session.send(&Request::Stop { reason: "watchdog".into() });
        }
        let deadline = Instant::now() + self.settings.grace;
        while Instant::now() < deadline {
            let left = deadline.saturating_duration_since(Instant::now()).max(Duration::from_millis(10));
            match Session::open(&self.address, left.min(Duration::from_secs(2)), PROTOCOL_VERSION) {
                Ok(session) => {
                    self.session = Some(session);
                    return Fault::Aborted(format!(
                        "no observation within {} ms from {}; the robot answered again",
                        self.settings.watchdog.as_millis(),
                        self.address
                    ));
                }
                Err(_) => std::thread::sleep(Duration::from_millis(200).min(left)),
            }
        }
        Fault::Failed(Box::new(RobotError::Gone {
            address: self.address.clone(),
            watchdog_ms: self.settings.watchdog.as_millis() as u64,
            grace_s: self.settings.grace.as_secs_f64(),
        }))
    }

    /// Sends `request` and waits up to `timeout` for the event that answers it.
    fn exchange(&mut self, request: &Request, timeout: Duration) -> Result<Event, Fault> {
        let Some(session) = self.session.as_mut() else {
            return Err(Fault::Failed(Box::new(RobotError::Lost {
                address: self.address.clone(),
                message: "no session".into(),
            })));
        };
        session.send(request).map_err(|e| Fault::Failed(Box::new(e)))?;
        match session.receive(timeout) {
            Ok(Event::Error(refusal)) => Err(Fault::Failed(Box::new(RobotError::Rejected {
                address: self.address.clone(),
                message: refusal.message,
            }))),
            Ok(event) => Ok(event),
            Err(Silence::Timeout) => Err(self.watchdog_fired()),
            Err(Silence::Closed(e)) => Err(Fault::Failed(Box::new(e))),
        }
    }

    fn protocol_fault(&self, message: &str) -> Fault {
        Fault::Failed(Box::new(RobotError::Protocol { address: self.address.clone(), message: message.into() }))
    }

    /// Starts an episode from `seed` in `mode`: its first observation becomes [`Self::last`].
    fn begin(&mut self, seed: u64, mode: ControlMode) -> Result<(), Fault> {
        self.begin_from(seed, mode, None)
    }

    /// [`Self::begin`], from a recorded state instead of the seed's when `start` is given (the
    /// robot restores it, or refuses).
    fn begin_from(&mut self, seed: u64, mode: ControlMode, start: Option<&RecordedStart>) -> Result<(), Fault> {
        self.seed = seed;
        self.last_stamp = 0.0;
        self.chunk = 0;
        self.steps = 0;
        self.periods_ms.clear();
        self.chunks_late = 0;
        self.end = None;
        self.queue = QueueCounts::default();
        let request = Request::Reset {
            seed,
            prompt: String::new(),
            max_steps: self.horizon as u32,
            initial_state: start.map(|s| s.state.clone()).unwrap_or_default(),
            initial_model: start.map(|s| s.model.clone()).unwrap_or_default(),
            mode,
            blending: self.settings.blending,
        };
        // A reset may wait for an operator: it gets the grace time, not the watchdog's.
        match self.exchange(&request, self.settings.grace)? {
            Event::Observation(stamped) => {
                self.last = stamped.observation;
                (self.started, self.last_at) = (Instant::now(), Instant::now());
                Ok(())
            }
            _ => Err(self.protocol_fault("a reset was not answered by an observation")),
        }
    }

    /// The last good observation, as the result of a step that faulted.
    fn faulted(&mut self, fault: Fault) -> StepResult {
        self.fault = Some(fault);
        StepResult { observation: self.last.clone(), success: false, done: true }
    }
}

impl Environment for RobotEnv {
    fn action_dim(&self) -> usize {
        self.capabilities.action.dim
    }

    fn horizon(&self) -> usize {
        self.horizon
    }

    fn control_hz(&self) -> f64 {
        self.capabilities.control_hz
    }

    fn reset(&mut self, seed: u64) -> Observation {
        if let Err(fault) = self.begin(seed, ControlMode::Sync) {
            self.fault = Some(fault);
        }
        self.last.clone()
    }

    fn reset_to_state(&mut self, seed: u64, start: &RecordedStart) -> Option<Observation> {
        if let Err(fault) = self.begin_from(seed, ControlMode::Sync, Some(start)) {
            self.fault = Some(fault);
        }
        Some(self.last.clone())
    }

    fn step(&mut self, action: &[f32]) -> StepResult {
        let mut action = action.to_vec();
        if self.settings.limits.clip(&mut action, &self.capabilities, &self.last) {
            self.clipped += 1;
        }
        let start_time = self.steps as f64 / self.capabilities.control_hz;
        // Late: sent more than a control period after the time it was meant to start.
        if self.started.elapsed().as_secs_f64() > start_time + 1.0 / self.capabilities.control_hz {
            self.chunks_late += 1;
        }
        let request = Request::Chunk(Chunk { index: self.chunk, start_time, steps: 1, actions: action });
        self.chunk += 1;
        let answer = self.exchange(&request, self.settings.watchdog);
        if matches!(answer, Ok(Event::Observation(_) | Event::End(_))) {
            self.periods_ms.push(self.last_at.elapsed().as_secs_f64() * 1e3);
            self.last_at = Instant::now();
        }
        match answer {
            Ok(Event::Observation(stamped)) => {
                self.steps += 1;
                self.last = stamped.observation;
                StepResult { observation: self.last.clone(), success: false, done: false }
            }
            Ok(Event::End(end)) => {
                self.steps += 1;
                self.last = end.last.observation;
                // An unknown outcome (an operator's stop) is kept as data of neither D_s nor D_f.
                self.end = Some((outcome_of(end.outcome), end.labelled_by, end.reason));
                StepResult { observation: self.last.clone(), success: end.outcome == RobotOutcome::Success, done: true }
            }
            Ok(_) => {
                let fault = self.protocol_fault("an action was not answered by an observation");
                self.faulted(fault)
            }
            Err(fault) => self.faulted(fault),
        }
    }

    fn take_fault(&mut self) -> Option<Fault> {
        self.fault.take()
    }

    fn episode_end(&mut self) -> Option<EnvironmentEnd> {
        // The robot ends every episode itself (its reset carried the horizon); one it did not
        // end has no verdict.
        let (outcome, labelled_by, reason) = self.end.take().unwrap_or((
            Outcome::Unknown,
            Labeller::Nobody,
            "the robot did not end the episode at pacl's horizon".into(),
        ));
        let identity = &self.capabilities.identity;
        let asked = prompt::Unlabelled { robot: identity, seed: self.seed, steps: self.steps, reason: &reason };
        let (outcome, labelled_by) = self.settings.settle(asked, outcome, labelled_by);
        Some(EnvironmentEnd {
            outcome,
            labelled_by,
            identity: self.capabilities.identity.clone(),
            reason,
            control_periods_ms: std::mem::take(&mut self.periods_ms),
            control_hz: self.capabilities.control_hz,
            mode: match self.settings.mode {
                ControlMode::Sync => "sync",
                ControlMode::Async => "async",
            },
            chunks_sent: self.chunk,
            // In sync mode the robot waits for every chunk (none is dropped) and lateness is
            // the client's; in async mode the robot counts both.
            chunks_late: self.chunks_late + self.queue.chunks_late,
            chunks_dropped: self.queue.chunks_dropped,
            held_steps: self.queue.held_steps,
        })
    }

    fn realtime(&mut self) -> Option<&mut dyn RealtimeEnvironment> {
        if self.settings.mode == ControlMode::Async { Some(self) } else { None }
    }
}

impl RealtimeEnvironment for RobotEnv {
    fn start(&mut self, seed: u64) -> Result<Observation, Fault> {
        self.begin(seed, ControlMode::Async)?;
        Ok(self.last.clone())
    }

    fn queue_chunk(&mut self, index: u64, first_step: u64, actions: &[Vec<f32>]) -> Result<(), Fault> {
        let mut flat = Vec::with_capacity(actions.iter().map(Vec::len).sum());
        for action in actions {
            let mut action = action.clone();
            // Against the latest observation: the robot may have moved on since the chunk's.
            if self.settings.limits.clip(&mut action, &self.capabilities, &self.last) {
                self.clipped += 1;
            }
            flat.extend(action);
        }
        let start_time = first_step as f64 / self.capabilities.control_hz;
        let request = Request::Chunk(Chunk { index, start_time, steps: actions.len(), actions: flat });
        self.chunk += 1;
        let session = self.session.as_mut().ok_or_else(|| {
            Fault::Failed(Box::new(RobotError::Lost { address: self.address.clone(), message: "no session".into() }))
        })?;
        session.send(&request).map_err(|e| Fault::Failed(Box::new(e)))
    }

    fn executed(&mut self, wait: bool) -> Result<Option<Executed>, Fault> {
        let Some(session) = self.session.as_mut() else {
            return Err(Fault::Failed(Box::new(RobotError::Lost {
                address: self.address.clone(),
                message: "no session".into(),
            })));
        };
        let timeout = if wait { self.settings.watchdog } else { Duration::ZERO };
        let event = match session.receive(timeout) {
            Ok(event) => event,
            Err(Silence::Timeout) if !wait => return Ok(None),
            Err(Silence::Timeout) => return Err(self.watchdog_fired()),
            Err(Silence::Closed(e)) => return Err(Fault::Failed(Box::new(e))),
        };
        let (stamped, success, done) = match event {
            Event::Observation(stamped) => (stamped, false, false),
            Event::End(end) => {
                self.queue = end.queue;
                self.end = Some((outcome_of(end.outcome), end.labelled_by, end.reason));
                (end.last, end.outcome == RobotOutcome::Success, true)
            }
            Event::Error(refusal) => {
                return Err(Fault::Failed(Box::new(RobotError::Rejected {
                    address: self.address.clone(),
                    message: refusal.message,
                })));
            }
        };
        if stamped.applied_action.len() != self.capabilities.action.dim {
            return Err(self.protocol_fault("an async step without the action it executed"));
        }
        // The robot's own period: its clock stamps each executed step (the client may read
        // several at once after a decision).
        self.periods_ms.push((stamped.timestamp - self.last_stamp) * 1e3);
        self.last_stamp = stamped.timestamp;
        self.last_at = Instant::now();
        self.steps = stamped.step;
        self.last = stamped.observation;
        Ok(Some(Executed {
            steps: stamped.step,
            action: stamped.applied_action,
            observation: self.last.clone(),
            success,
            done,
        }))
    }

    fn queue_threshold(&self) -> f64 {
        self.settings.queue_threshold
    }
}

fn outcome_of(outcome: RobotOutcome) -> Outcome {
    match outcome {
        RobotOutcome::Success => Outcome::Success,
        RobotOutcome::Failure => Outcome::Failure,
        RobotOutcome::Unknown => Outcome::Unknown,
    }
}

/// The robot's demonstrations as the `demos` stage's episodes: episode `i` of `indices` is
/// demonstrated from seed `seed_of(i)` by `operator`, on up to `jobs` sessions at once, and
/// handed to `keep` as it ends (nothing an operator demonstrated is lost if a later one fails).
/// The episodes come back in index order, whatever the sessions' timing.
#[allow(clippy::too_many_arguments, reason = "the demos stage's settings; each is used once")]
pub fn demonstrations<E: From<RobotError> + Send>(
    settings: &RobotSettings,
    indices: &[u64],
    seed_of: &(dyn Fn(u64) -> u64 + Sync),
    operator: &str,
    task: &str,
    jobs: usize,
    keep: &(dyn Fn(&Episode) -> Result<(), E> + Sync),
) -> Result<Vec<Episode>, E> {
    let mut sessions = Vec::new();
    for address in &settings.addresses {
        let caps = wire::describe(address, settings.grace, PROTOCOL_VERSION)?;
        settings.check(address, &caps)?;
        if caps.demonstrator == Demonstrator::None {
            return Err(RobotError::Mismatch {
                address: address.clone(),
                message: "it has no demonstrator; record demonstrations elsewhere and set data.source".into(),
            }
            .into());
        }
        for k in 0..(caps.max_sessions.max(1) as usize).min(jobs.max(1)) {
            let Some(lease) = Lease::take(address, caps.max_sessions, k == 0) else { break };
            match settings.open(address, k == 0) {
                // The session closes before its lease is given back (a tuple drops in order).
                Ok(session) => sessions.push((session, lease)),
                Err(RobotError::Refused { .. } | RobotError::Busy { .. }) if k > 0 => break,
                Err(e) => return Err(e.into()),
            }
        }
    }
    let queue: Mutex<VecDeque<u64>> = Mutex::new(indices.iter().copied().collect());
    let results: Mutex<Vec<(u64, Episode)>> = Mutex::new(Vec::new());
    let first_error: Mutex<Option<E>> = Mutex::new(None);
    std::thread::scope(|scope| {
        for mut leased in sessions {
            let (queue, results, first_error) = (&queue, &results, &first_error);
            scope.spawn(move || {
                let session = &mut leased.0;
                loop {
                    if first_error.lock().expect("lock").is_some() {
                        return;
                    }
                    let Some(i) = queue.lock().expect("lock").pop_front() else { return };
                    let demonstrated = demonstrate(session, settings, seed_of(i), i, operator, task)
                        .map_err(E::from)
                        .and_then(|episode| keep(&episode).map(|()| episode));
                    match demonstrated {
                        Ok(episode) => results.lock().expect("lock").push((i, episode)),
                        Err(e) => {
                            first_error.lock().expect("lock").get_or_insert(e);
                            return;
                        }
                    }
                }
            });
        }
    });
    if let Some(e) = first_error.into_inner().expect("lock") {
        return Err(e);
    }
    let mut results = results.into_inner().expect("lock");
    results.sort_by_key(|(i, _)| *i);
    Ok(results.into_iter().map(|(_, e)| e).collect())
}

/// One demonstration on `session`.
fn demonstrate(
    session: &mut Session,
    settings: &RobotSettings,
    seed: u64,
    episode_id: u64,
    operator: &str,
    task: &str,
) -> Result<Episode, RobotError> {
    let address = session.address().to_string();
    // The demonstrator's own horizon, as the simulator's demos run to the task's.
    session.send(&Request::Demonstrate { seed, operator: operator.into(), max_steps: 0 })?;
    let meta = EpisodeMeta {
        task: task.to_string(),
        source: Source::Human,
        seed,
        episode_id,
        control_hz: session.capabilities.control_hz,
        schema_version: EPISODE_SCHEMA_VERSION,
        producer: operator.to_string(),
    };
    let dim = session.capabilities.action.dim;
    let mut episode: Option<Episode> = None;
    let (mut last_at, mut periods_ms) = (Instant::now(), Vec::new());
    loop {
        // A demonstration may wait for its operator between steps: the grace time.
        let event = session.receive(settings.grace).map_err(|silence| match silence {
            Silence::Timeout => RobotError::Gone {
                address: address.clone(),
                watchdog_ms: settings.grace.as_millis() as u64,
                grace_s: settings.grace.as_secs_f64(),
            },
            Silence::Closed(e) => e,
        })?;
        let protocol = |message: String| RobotError::Protocol { address: address.clone(), message };
        match event {
            Event::Observation(stamped) => {
                if episode.is_some() {
                    periods_ms.push(last_at.elapsed().as_secs_f64() * 1e3);
                }
                last_at = Instant::now();
                if stamped.applied_action.len() != dim {
                    return Err(protocol(format!(
                        "a demonstration step with {} action values ({dim} expected)",
                        stamped.applied_action.len()
                    )));
                }
                let ep = episode.get_or_insert_with(|| Episode::new(meta.clone(), dim, &stamped.observation));
                let dims: Vec<(&String, usize)> =
                    stamped.observation.low_dim.iter().map(|(k, v)| (k, v.len())).collect();
                if !dims.iter().copied().eq(ep.obs_dims.iter().map(|(k, d)| (k, *d))) {
                    return Err(protocol(format!("a demonstration whose observation keys changed to {dims:?}")));
                }
                ep.push(&stamped.observation, &stamped.applied_action);
            }
            Event::End(end) => {
                let mut ep =
                    episode.ok_or_else(|| protocol("a demonstration that ended before its first step".into()))?;
                periods_ms.push(last_at.elapsed().as_secs_f64() * 1e3);
                let asked = prompt::Unlabelled {
                    robot: &session.capabilities.identity,
                    seed,
                    steps: ep.len() as u64,
                    reason: &end.reason,
                };
                let (outcome, labelled_by) = settings.settle(asked, outcome_of(end.outcome), end.labelled_by);
                ep.outcome = outcome;
                ep.labelled_by = Some(labelled_by);
                let period_ms = 1e3 / session.capabilities.control_hz;
                let jitter: Vec<f64> = periods_ms.iter().map(|p| (p - period_ms).abs()).collect();
                ep.robot = Some(RobotEpisode {
                    identity: session.capabilities.identity.clone(),
                    mode: "sync".into(),
                    reason: end.reason,
                    aborted_attempts: 0,
                    // The demonstrator's actions: no chunks, no inference.
                    inference_ms: Timing::default(),
                    control_period_ms: Timing::of(&periods_ms),
                    jitter_ms: Timing::of(&jitter),
                    chunks_sent: 0,
                    chunks_late: 0,
                    chunks_dropped: 0,
                    held_steps: 0,
                });
                return Ok(ep);
            }
            Event::Error(refusal) => return Err(RobotError::Rejected { address, message: refusal.message }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::sim_server::SimRobot;
    use crate::robot::{Refusal, Robot as _, RobotSession};
    use crate::sim::{SimEnv, TaskId};
    use std::sync::atomic::{AtomicU32, Ordering};

    fn loopback() -> std::net::TcpListener {
        std::net::TcpListener::bind("127.0.0.1:0").unwrap()
    }

    fn settings(address: &str, identity: &str) -> RobotSettings {
        RobotSettings {
            addresses: vec![address.to_string()],
            identity: identity.to_string(),
            // The sim server's task (`sim:<task>`).
            task: identity.strip_prefix("sim:").unwrap_or("lift").to_string(),
            control_hz: 20.0,
            max_steps: 30,
            // Loose enough never to bind on the simulator's actions.
            limits: SafetyLimits { max_linear_speed: 10.0, max_angular_speed: 100.0, workspace: None },
            watchdog: Duration::from_millis(2000),
            grace: Duration::from_secs(5),
            mode: ControlMode::Sync,
            blending: Blending::Switch,
            queue_threshold: 0.5,
            ask: None,
        }
    }

    /// Seeded actions in [-1, 1].
    fn actions(seed: u64, n: usize) -> Vec<Vec<f32>> {
        let mut rng = crate::sim::rng::Rng::new(seed);
        (0..n).map(|_| (0..7).map(|_| (2.0 * rng.uniform01() - 1.0) as f32).collect()).collect()
    }

    /// In `sync` mode a robot session steps exactly like the simulator: the same observations,
    /// bit for bit, for the same seed and actions.
    #[test]
    fn a_served_task_steps_exactly_like_the_simulator() {
        let server = wire::spawn(Arc::new(SimRobot::new(TaskId::Lift, 4).unwrap()), loopback()).unwrap();
        let address = server.address.to_string();
        let mut robot = RobotEnv::open(settings(&address, "sim:lift"), &address).unwrap();
        let mut sim = SimEnv::new(&crate::sim::compile(TaskId::Lift).unwrap());
        assert_eq!((robot.action_dim(), robot.control_hz(), robot.horizon()), (7, 20.0, 30));
        for seed in [3u64, 11] {
            assert_eq!(robot.reset(seed), sim.reset(seed));
            assert!(robot.take_fault().is_none());
            for (t, action) in actions(seed, 30).iter().enumerate() {
                let (r, s) = (robot.step(action), sim.step(action));
                assert!(robot.take_fault().is_none());
                assert_eq!(r.observation, s.observation, "seed {seed}, step {t}");
                assert_eq!(r.success, s.success);
                if t + 1 == 30 {
                    assert!(r.done, "the horizon ends the episode");
                }
            }
        }
        assert_eq!(robot.clipped, 0);
    }

    /// A policy whose every candidate pushes `+x` at a quarter speed, taking `think` to decide
    /// (the stand-in for the N candidates' sampling); its chunks have 8 actions.
    struct Slow {
        think: Duration,
    }

    impl crate::rollout::ChunkPolicy for Slow {
        fn prediction_horizon(&self) -> usize {
            8
        }
        fn propose(
            &self,
            _obs: &crate::rollout::ObsWindows,
            batch: usize,
            candidates: usize,
            _noise: &[f32],
        ) -> Vec<f32> {
            std::thread::sleep(self.think);
            [0.25, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0].repeat(batch * candidates * 8)
        }
    }

    fn async_rollout(think: Duration, max_steps: u32) -> Vec<Episode> {
        let server = wire::spawn(Arc::new(SimRobot::new(TaskId::Lift, 2).unwrap()), loopback()).unwrap();
        let address = server.address.to_string();
        let mut s = settings(&address, "sim:lift");
        (s.mode, s.max_steps) = (ControlMode::Async, max_steps);
        let spec = crate::rollout::RolloutSpec {
            obs_keys: vec!["robot0_eef_pos".into()],
            cameras: Vec::new(),
            obs_horizon: 2,
            action_horizon: 8,
            action_offset: 0,
            candidates: 1,
            choice: crate::rollout::Choice::Best,
            task: TaskId::Lift.name().into(),
            source: Source::Rollout,
            producer: "test".into(),
        };
        let envs = environments(&s, 2).unwrap();
        assert_eq!(envs.len(), 2);
        let (episodes, first) =
            crate::rollout::run_episodes(envs, &[1, 2, 3], &Slow { think }, None, &spec, &|_| ()).unwrap();
        assert!(first.is_some_and(|d| d.episode == 0 && d.step == 0));
        episodes
    }

    /// In async mode the robot runs at its control rate while the next chunk is decided: with
    /// inference well inside a period no step is held and no chunk is late.
    #[test]
    fn an_async_rollout_runs_its_chunks_at_the_control_rate() {
        for episode in async_rollout(Duration::from_millis(5), 24) {
            let record = episode.robot.as_ref().unwrap();
            assert_eq!((record.mode.as_str(), episode.len()), ("async", 24));
            assert_eq!(episode.labelled_by, Some(Labeller::Detector));
            // A chunk is asked for with 4 of 8 actions left: one at the start, then every 4 steps.
            assert!(record.chunks_sent >= 6 && record.chunks_sent <= 7, "{record:?}");
            assert_eq!(record.inference_ms.count, record.chunks_sent);
            // A control period half again as long as 50 ms is the machine stalling a thread (a
            // loaded CI runner), not the loop: only an episode without one must be clean.
            if record.control_period_ms.max < 75.0 {
                // Every executed action is the policy's (no hold: the gripper stayed closed at -1).
                assert!((0..24).all(|t| episode.action(t) == [0.25, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]), "{episode:?}");
                assert_eq!((record.chunks_late, record.chunks_dropped), (0, 0), "{record:?}");
            } else {
                assert!(record.chunks_late <= 1 && record.chunks_dropped == 0, "{record:?}");
            }
            assert_eq!(record.control_period_ms.count, 24);
            // 24 periods of 50 ms on a loaded machine: the mean is the rate's.
            assert!((record.control_period_ms.mean - 50.0).abs() < 10.0, "{record:?}");
        }
    }

    /// Inference slower than the queue lasts: the robot holds, the late chunks' past actions
    /// are skipped, and the record says so.
    #[test]
    fn an_async_rollout_with_slow_inference_holds_and_counts_late_chunks() {
        for episode in async_rollout(Duration::from_millis(260), 20) {
            let record = episode.robot.as_ref().unwrap();
            assert_eq!(episode.len(), 20);
            assert!(record.chunks_late >= 1, "{record:?}");
            let held = (0..20).filter(|&t| episode.action(t)[0] == 0.0).count();
            assert!(held >= 5, "the first chunk alone takes 5 periods: {held} holds");
            assert!(record.inference_ms.mean >= 250.0, "{record:?}");
        }
    }

    #[test]
    fn the_identity_and_the_protocol_version_are_checked_at_connect() {
        let server = wire::spawn(Arc::new(SimRobot::new(TaskId::Lift, 4).unwrap()), loopback()).unwrap();
        let address = server.address.to_string();
        let err = RobotEnv::open(settings(&address, "fr3-lab"), &address).err().unwrap().to_string();
        assert!(err.contains("is `sim:lift`, the experiment's robot.identity is `fr3-lab`"), "{err}");

        for refused in [
            wire::describe(&address, Duration::from_secs(5), PROTOCOL_VERSION + 1).err().unwrap(),
            Session::open(&address, Duration::from_secs(5), PROTOCOL_VERSION + 1).err().unwrap(),
        ] {
            let message = refused.to_string();
            assert!(matches!(refused, RobotError::Refused { .. }), "{message}");
            assert!(message.contains("protocol version 2 is not served here"), "{message}");
            assert!(message.contains("revision 1"), "{message}");
        }
        // The server still serves clients of its own revision.
        assert!(RobotEnv::open(settings(&address, "sim:lift"), &address).is_ok());
    }

    /// Malformed, garbage and oversized input: each gets an error, and the server goes on serving.
    #[test]
    fn bad_messages_get_an_error_and_the_server_keeps_serving() {
        use std::io::Write;
        let server = wire::spawn(Arc::new(SimRobot::new(TaskId::Lift, 8).unwrap()), loopback()).unwrap();
        let address = server.address.to_string();
        let long = Duration::from_secs(5);
        let mut session = Session::open(&address, long, PROTOCOL_VERSION).unwrap();

        // A chunk before any reset, and one of the wrong dimension: refused, the session goes on.
        let chunk = |actions: Vec<f32>| Request::Chunk(Chunk { index: 0, start_time: 0.0, steps: 1, actions });
        session.send(&chunk(vec![0.0; 7])).unwrap();
        let Ok(Event::Error(Refusal { message, .. })) = session.receive(long) else { panic!("no refusal") };
        assert!(message.contains("send a Reset first"), "{message}");
        // A recorded start this server cannot restore: refused as unsupported, the session goes on.
        let reset = |initial_state: Vec<f64>| Request::Reset {
            seed: 1,
            prompt: String::new(),
            max_steps: 10,
            initial_state,
            initial_model: String::new(),
            mode: crate::robot::ControlMode::Sync,
            blending: crate::robot::Blending::Switch,
        };
        session.send(&reset(vec![0.0; 20])).unwrap();
        let Ok(Event::Error(Refusal { kind, message })) = session.receive(long) else { panic!("no refusal") };
        assert_eq!(kind, crate::robot::RefusalKind::Unsupported, "{message}");
        assert!(message.contains("an initial state of 20 values"), "{message}");
        session.send(&reset(Vec::new())).unwrap();
        assert!(matches!(session.receive(long), Ok(Event::Observation(_))));
        session.send(&chunk(vec![0.0; 5])).unwrap();
        let Ok(Event::Error(Refusal { message, .. })) = session.receive(long) else { panic!("no refusal") };
        assert!(message.contains("this robot's actions have 7 entries"), "{message}");
        session.send(&chunk(vec![0.0; 7])).unwrap();
        assert!(matches!(session.receive(long), Ok(Event::Observation(_))), "the session goes on");
        session.send(&Request::Demonstrate { seed: 1, operator: "expert".into(), max_steps: 0 }).unwrap();
        let Ok(Event::Error(Refusal { message, .. })) = session.receive(long) else { panic!("no refusal") };
        assert!(message.contains("operator `expert` is not one of"), "{message}");

        // Garbage on the port, and a truncated HTTP/2 preface.
        for bytes in [&b"\x00\xffnot a grpc request\r\n\r\n"[..], &b"PRI * HTTP/2.0\r\n"[..]] {
            let mut raw = std::net::TcpStream::connect(&address).unwrap();
            raw.write_all(bytes).unwrap();
            drop(raw);
        }
        // An oversized message ends its own stream with an error.
        let mut big = Session::open(&address, long, PROTOCOL_VERSION).unwrap();
        let steps = crate::robot::MAX_CHUNK_STEPS;
        let values = crate::robot::MAX_MESSAGE_BYTES / 4 + 1024;
        big.send(&Request::Chunk(Chunk {
            index: 0,
            start_time: 0.0,
            steps,
            actions: vec![0.0; values - values % steps],
        }))
        .unwrap();
        match big.receive(long) {
            Err(Silence::Closed(e)) => assert!(e.to_string().contains(&address), "{e}"),
            other => panic!("an oversized message was accepted: {other:?}"),
        }
        // The first session and new ones are still served.
        session.send(&chunk(vec![0.1; 7])).unwrap();
        assert!(matches!(session.receive(long), Ok(Event::Observation(_))));
        let mut robot = RobotEnv::open(settings(&address, "sim:lift"), &address).unwrap();
        robot.reset(5);
        robot.step(&[0.0; 7]);
        assert!(robot.take_fault().is_none());
    }

    /// One episode of zero actions on `env` to the horizon, checking that nothing faulted.
    fn run_to_the_horizon(env: &mut dyn Environment, seed: u64) {
        env.reset(seed);
        assert!(env.take_fault().is_none());
        for _ in 0..env.horizon() {
            let result = env.step(&[0.0; 7]);
            assert!(env.take_fault().is_none(), "seed {seed}");
            if result.done {
                return;
            }
        }
        panic!("seed {seed}: the robot did not end the episode at its horizon");
    }

    /// Two evaluations at once (a sweep's stages under `--jobs`) against a one-session robot:
    /// the second waits for the first's session instead of being refused.
    #[test]
    fn rollouts_at_once_share_a_one_session_robot() {
        let server = wire::spawn(Arc::new(SimRobot::new(TaskId::Lift, 1).unwrap()), loopback()).unwrap();
        let address = server.address.to_string();
        let mut s = settings(&address, "sim:lift");
        s.max_steps = 5;
        let finished = AtomicU32::new(0);
        std::thread::scope(|scope| {
            for evaluation in 0..2u64 {
                let (s, finished) = (&s, &finished);
                scope.spawn(move || {
                    let mut envs = environments(s, 3).unwrap();
                    assert_eq!(envs.len(), 1, "one session: the robot's max_sessions");
                    for seed in 0..3 {
                        run_to_the_horizon(envs[0].as_mut(), 10 * evaluation + seed);
                    }
                    finished.fetch_add(1, Ordering::SeqCst);
                });
            }
        });
        assert_eq!(finished.load(Ordering::SeqCst), 2);
    }

    /// A session held by another client (outside this process's ledger): a rollout waits for it
    /// within the grace time, and fails as busy when it is not given back within it.
    #[test]
    fn a_busy_robot_is_waited_for_within_the_grace_time() {
        let server = wire::spawn(Arc::new(SimRobot::new(TaskId::Lift, 1).unwrap()), loopback()).unwrap();
        let address = server.address.to_string();
        let mut s = settings(&address, "sim:lift");
        s.grace = Duration::from_millis(1500);
        let other = Session::open(&address, s.grace, PROTOCOL_VERSION).unwrap();
        let started = Instant::now();
        let refused = environments(&s, 1).err().expect("the robot is held");
        let waited = started.elapsed();
        assert!(matches!(refused, RobotError::Busy { .. }), "{refused}");
        assert!(refused.to_string().contains("sessions of this server are in use"), "{refused}");
        assert!(waited >= Duration::from_millis(1300) && waited < Duration::from_millis(4000), "{waited:?}");

        let released = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(300));
            drop(other);
        });
        let mut envs = environments(&s, 1).expect("the session given back in time");
        released.join().unwrap();
        run_to_the_horizon(envs[0].as_mut(), 4);
    }

    /// A robot that answers its resets and then goes silent on the `silent_at`-th action; after
    /// its first session it accepts new ones only if `comes_back`.
    struct SilentRobot {
        inner: SimRobot,
        sessions: Arc<AtomicU32>,
        comes_back: bool,
    }

    struct SilentSession {
        inner: Box<dyn RobotSession>,
        actions: u32,
    }

    impl crate::robot::Robot for SilentRobot {
        fn capabilities(&self) -> Capabilities {
            self.inner.capabilities()
        }
        fn open(&self) -> Result<Box<dyn RobotSession>, String> {
            if self.sessions.fetch_add(1, Ordering::SeqCst) >= 1 && !self.comes_back {
                return Err("the arm is in its protective stop".into());
            }
            Ok(Box::new(SilentSession { inner: self.inner.open()?, actions: 0 }))
        }
    }

    impl RobotSession for SilentSession {
        fn handle(&mut self, request: Request, send: &mut dyn FnMut(Event) -> bool) {
            if matches!(request, Request::Chunk(_)) {
                self.actions += 1;
                if self.actions >= 3 {
                    // Silent: the observation never comes.
                    return;
                }
            }
            self.inner.handle(request, send);
        }
    }

    fn silent(comes_back: bool) -> (wire::ServerHandle, Arc<AtomicU32>) {
        let sessions = Arc::new(AtomicU32::new(0));
        let robot =
            SilentRobot { inner: SimRobot::new(TaskId::Lift, 8).unwrap(), sessions: sessions.clone(), comes_back };
        (wire::spawn(Arc::new(robot), loopback()).unwrap(), sessions)
    }

    #[test]
    fn a_silent_robot_fires_the_watchdog_and_fails_after_the_grace_time() {
        let (server, _) = silent(false);
        let address = server.address.to_string();
        let mut s = settings(&address, "sim:lift");
        s.watchdog = Duration::from_millis(200);
        s.grace = Duration::from_millis(800);
        let mut robot = RobotEnv::open(s, &address).unwrap();
        robot.reset(1);
        for _ in 0..2 {
            assert!(!robot.step(&[0.0; 7]).done);
        }
        let started = Instant::now();
        let result = robot.step(&[0.0; 7]);
        let waited = started.elapsed();
        assert!(result.done, "the silent step ends the episode");
        let Some(Fault::Failed(e)) = robot.take_fault() else { panic!("no failure") };
        let message = e.to_string();
        assert!(message.contains("no observation within 200 ms") && message.contains("within 0.8 s"), "{message}");
        // The watchdog's 200 ms, then the grace's 800 ms, and not much more.
        assert!(waited >= Duration::from_millis(1000) && waited < Duration::from_millis(3000), "{waited:?}");
    }

    #[test]
    fn a_silent_robot_that_comes_back_abandons_the_episode_only() {
        let (server, sessions) = silent(true);
        let address = server.address.to_string();
        let mut s = settings(&address, "sim:lift");
        s.watchdog = Duration::from_millis(200);
        let mut robot = RobotEnv::open(s, &address).unwrap();
        robot.reset(1);
        robot.step(&[0.0; 7]);
        robot.step(&[0.0; 7]);
        let started = Instant::now();
        assert!(robot.step(&[0.0; 7]).done);
        assert!(started.elapsed() < Duration::from_millis(1500), "{:?}", started.elapsed());
        let Some(Fault::Aborted(reason)) = robot.take_fault() else { panic!("not abandoned") };
        assert!(reason.contains("no observation within 200 ms"), "{reason}");
        assert_eq!(sessions.load(Ordering::SeqCst), 2, "a new session was opened");
        // The new session runs the next episode.
        robot.reset(2);
        assert!(robot.take_fault().is_none());
        assert!(!robot.step(&[0.0; 7]).done);
        assert!(robot.take_fault().is_none());
    }

    /// A robot whose operator stops every episode at its 4th action (as a bridge's stop key
    /// does), or that ends it there without a verdict for the reason given: the episode ends
    /// with outcome `unknown`, labelled by nobody.
    struct StoppingRobot(SimRobot, &'static str);

    struct StoppingSession {
        inner: Box<dyn RobotSession>,
        actions: u32,
        reason: &'static str,
    }

    impl crate::robot::Robot for StoppingRobot {
        fn capabilities(&self) -> Capabilities {
            self.0.capabilities()
        }
        fn open(&self) -> Result<Box<dyn RobotSession>, String> {
            Ok(Box::new(StoppingSession { inner: self.0.open()?, actions: 0, reason: self.1 }))
        }
    }

    impl RobotSession for StoppingSession {
        fn handle(&mut self, request: Request, send: &mut dyn FnMut(Event) -> bool) {
            self.actions = if matches!(request, Request::Reset { .. }) { 0 } else { self.actions + 1 };
            let stop = self.actions == 4;
            self.inner.handle(request, &mut |event| match event {
                Event::Observation(last) if stop => send(Event::End(crate::robot::EpisodeEnd {
                    steps: last.step,
                    last,
                    outcome: RobotOutcome::Unknown,
                    labelled_by: Labeller::Nobody,
                    reason: self.reason.into(),
                    queue: Default::default(),
                })),
                event => send(event),
            });
        }
    }

    /// An operator's stop ends the episode at once with outcome `unknown`: kept as data (not
    /// run again), with the robot's identity, its periods and chunks.
    #[test]
    fn an_operators_stop_ends_the_episode_as_unknown() {
        let robot = StoppingRobot(SimRobot::new(TaskId::Lift, 2).unwrap(), "stopped: operator");
        let server = wire::spawn(Arc::new(robot), loopback()).unwrap();
        let address = server.address.to_string();
        let mut env = RobotEnv::open(settings(&address, "sim:lift"), &address).unwrap();
        env.reset(7);
        for _ in 0..3 {
            assert!(!env.step(&[0.0; 7]).done);
        }
        let last = env.step(&[0.0; 7]);
        assert!(last.done && !last.success);
        assert!(env.take_fault().is_none(), "not a fault: the episode is kept");
        let end = env.episode_end().unwrap();
        assert_eq!((end.outcome, end.labelled_by), (Outcome::Unknown, Labeller::Nobody));
        assert_eq!((end.identity.as_str(), end.reason.as_str()), ("sim:lift", "stopped: operator"));
        assert_eq!((end.control_periods_ms.len(), end.chunks_sent, end.chunks_dropped), (4, 4, 0));
        // The next episode starts afresh.
        env.reset(8);
        env.step(&[0.0; 7]);
        assert!(env.take_fault().is_none());
    }

    /// Answers every question with its outcome and counts the questions.
    #[derive(Debug)]
    struct Answering(Option<Outcome>, AtomicU32);

    impl prompt::OutcomeAsker for Answering {
        fn ask(&self, episode: &prompt::Unlabelled<'_>) -> Option<Outcome> {
            assert_eq!((episode.robot, episode.seed, episode.steps), ("sim:lift", 7, 4));
            self.1.fetch_add(1, Ordering::SeqCst);
            self.0
        }
    }

    /// An episode the robot ended without a verdict gets the operator's answer (labelled by
    /// the operator); one the operator stopped is not asked about and stays `unknown`.
    #[test]
    fn the_operator_is_asked_the_outcome_the_robot_did_not_give() {
        for (reason, answer, expected) in [
            ("horizon: not labelled by the operator", Some(Outcome::Failure), (Outcome::Failure, Labeller::Operator)),
            ("horizon: not labelled by the operator", None, (Outcome::Unknown, Labeller::Nobody)),
            ("stopped: operator", Some(Outcome::Success), (Outcome::Unknown, Labeller::Nobody)),
        ] {
            let robot = StoppingRobot(SimRobot::new(TaskId::Lift, 2).unwrap(), reason);
            let server = wire::spawn(Arc::new(robot), loopback()).unwrap();
            let address = server.address.to_string();
            let asker = Arc::new(Answering(answer, AtomicU32::new(0)));
            let mut s = settings(&address, "sim:lift");
            s.ask = Some(asker.clone());
            let mut env = RobotEnv::open(s, &address).unwrap();
            env.reset(7);
            while !env.step(&[0.0; 7]).done {}
            let end = env.episode_end().unwrap();
            assert_eq!((end.outcome, end.labelled_by), expected, "{reason}");
            let asked = asker.1.load(Ordering::SeqCst);
            assert_eq!(asked, u32::from(!reason.starts_with("stopped")), "{reason}");
        }
    }

    #[test]
    fn safety_limits_clip_speed_and_workspace_and_leave_the_rest_alone() {
        let caps = SimRobot::new(TaskId::Lift, 1).unwrap().capabilities();
        let limits = SafetyLimits {
            max_linear_speed: 0.5,
            max_angular_speed: 100.0,
            workspace: Some(([-1.0, -1.0, 0.8], [1.0, 1.0, 2.0])),
        };
        let mut obs = Observation::default();
        obs.low_dim.insert("robot0_eef_pos".into(), vec![0.0, 0.0, 1.0]);
        // 0.5 m/s at 20 Hz is 0.025 m a step, half a unit of 0.05 m.
        let mut fast = [1.0, 0.0, 0.0, 0.3, 0.0, 0.0, 1.0];
        assert!(limits.clip(&mut fast, &caps, &obs));
        assert!((fast[0] - 0.5).abs() < 1e-6 && fast[3] == 0.3 && fast[6] == 1.0, "{fast:?}");
        let mut slow = [0.1, -0.2, 0.3, 0.01, 0.02, -0.03, -1.0];
        let before = slow;
        assert!(!limits.clip(&mut slow, &caps, &obs));
        assert_eq!(slow, before, "bit for bit");
        // 0.02 m above the floor of the box: at most 0.4 units down.
        obs.low_dim.insert("robot0_eef_pos".into(), vec![0.0, 0.0, 0.82]);
        let mut down = [0.0, 0.0, -0.5, 0.0, 0.0, 0.0, 0.0];
        assert!(limits.clip(&mut down, &caps, &obs));
        assert!((down[2] + 0.4).abs() < 1e-4, "{down:?}");
    }

    /// The server's demonstrator gives the simulator's demonstrations.
    #[test]
    fn recorded_demonstrations_equal_the_simulated_ones() {
        let server = wire::spawn(Arc::new(SimRobot::new(TaskId::Lift, 4).unwrap()), loopback()).unwrap();
        let address = server.address.to_string();
        let s = settings(&address, "sim:lift");
        let seed_of = |i| crate::sim::episode_seed(9, i);
        let kept = Mutex::new(Vec::new());
        let keep = |e: &Episode| -> Result<(), RobotError> {
            kept.lock().unwrap().push(e.meta.episode_id);
            Ok(())
        };
        let robot = demonstrations(&s, &[0, 1, 2], &seed_of, "worse", "lift", 2, &keep).unwrap();
        let mut kept = kept.into_inner().unwrap();
        kept.sort();
        assert_eq!(kept, [0, 1, 2], "each demonstration is kept as it ends");
        // The robot's own record: its identity, its detector's verdict, a period per step.
        let mut robot = robot;
        for e in &mut robot {
            let record = e.robot.take().expect("a robot record");
            assert_eq!((record.identity.as_str(), record.control_period_ms.count), ("sim:lift", e.len() as u64));
            assert_eq!(e.labelled_by.take(), Some(Labeller::Detector));
        }
        let sim = crate::sim::collect_demos(TaskId::Lift, 3, 9, crate::sim::Profile::Worse, 1).unwrap();
        assert_eq!(robot, sim);
    }
}
