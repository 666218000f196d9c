//! The robot backend (issue 13): pacl drives a robot, a real arm behind a bridge or a simulated
//! task behind `pacl serve sim`, through the typed protocol of `proto/pacl_robot.proto`.
//!
//! - [`wire`] is the protocol on the wire: the only module that touches tonic, prost and tokio.
//!   It serves a [`Robot`] and opens sessions to one, speaking the types of this module.
//! - [`sim_server`] is a simulated task as a [`Robot`] (its scripted operator as the
//!   demonstrator, its success check as the detector): what `pacl serve sim` serves.
//! - [`client`] is the pacl side: [`RobotEnv`](client::RobotEnv), an
//!   [`Environment`](crate::episode::Environment) over one session in `sync` mode (every step is
//!   one action sent and one observation received, exactly like the native simulator) or a
//!   [`RealtimeEnvironment`](crate::episode::RealtimeEnvironment) in `async` mode (the robot's
//!   control loop executes queued chunks on its own clock), the client-side safety limits and
//!   watchdog, the sessions shared under a robot's `max_sessions`, and recorded demonstrations.
//!
//! - [`robosuite`] starts robosuite bridges for `backend = "robosuite"` and drives them as
//!   robots in `sync` mode.
//!
//! docs/robot.md describes the exchange, the limits and what is and is not built.

pub mod bench;
pub mod client;
pub mod prompt;
pub mod robosuite;
pub mod sim_server;
pub mod wire;

use crate::episode::Observation;

/// The revision of `pacl.robot.v1` this build speaks; a peer of another revision is refused at
/// connect.
pub const PROTOCOL_VERSION: u32 = 1;

/// The largest message either side accepts, in bytes (two 1280 × 720 RGB images fit).
pub const MAX_MESSAGE_BYTES: usize = 8 << 20;

/// The most actions one chunk may carry.
pub const MAX_CHUNK_STEPS: usize = 256;

/// What a robot says about itself at connect (`Capabilities` on the wire).
#[derive(Debug, Clone, PartialEq)]
pub struct Capabilities {
    pub protocol_version: u32,
    /// A stable name of the robot (`sim:lift`, a serial number): what stage keys record.
    pub identity: String,
    /// The task it is set up for.
    pub task: String,
    /// Arm names in action order (`robot0`).
    pub arms: Vec<String>,
    pub action: ActionSpace,
    pub control_hz: f64,
    pub cameras: Vec<CameraSpec>,
    /// Low-dim observation keys and their dimensions.
    pub observation_keys: Vec<(String, usize)>,
    pub success_detector: bool,
    pub demonstrator: Demonstrator,
    /// The longest episode it runs, in control steps.
    pub max_steps: u32,
    /// Sessions it serves at once.
    pub max_sessions: u32,
}

/// The action vector's layout: `dim` entries, 7 per arm (3 translation, 3 axis-angle, 1 gripper).
#[derive(Debug, Clone, PartialEq)]
pub struct ActionSpace {
    pub dim: usize,
    /// One name per entry.
    pub meaning: Vec<String>,
    /// Metres of translation per unit of a translation entry, per control step.
    pub translation_scale_m: f64,
    /// Radians of rotation per unit of an axis-angle entry, per control step.
    pub rotation_scale_rad: f64,
}

#[derive(Debug, Clone, PartialEq)]
pub struct CameraSpec {
    pub name: String,
    pub width: u32,
    pub height: u32,
}

/// Who demonstrates on the robot.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Demonstrator {
    None,
    Scripted,
    Teleoperated,
}

/// A message from pacl to the robot within a session (after the `Hello`).
#[derive(Debug, Clone, PartialEq)]
pub enum Request {
    /// Start an episode driven by chunks; `max_steps` 0 means the robot's own limit. A non-empty
    /// `initial_state` (a flattened MuJoCo state, with `initial_model` its MJCF or empty) asks
    /// for a recorded start instead of the seed's; a robot that cannot restore one refuses.
    /// `mode` says how the episode's chunks are executed, `blending` how an async chunk joins
    /// the queued actions.
    Reset {
        seed: u64,
        prompt: String,
        max_steps: u32,
        initial_state: Vec<f64>,
        initial_model: String,
        mode: ControlMode,
        blending: Blending,
    },
    /// Start an episode driven by the robot's demonstrator.
    Demonstrate { seed: u64, operator: String, max_steps: u32 },
    /// Execute these actions.
    Chunk(Chunk),
    /// End the current episode at once (outcome unknown), then the session.
    Stop { reason: String },
}

/// How a robot executes an episode's chunks (`ControlMode` on the wire; the proto file's comments
/// define both).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ControlMode {
    /// A chunk is executed when it arrives, an observation after each action; the robot waits.
    #[default]
    Sync,
    /// The robot's control loop runs at its control rate on its own clock, executing a queue of
    /// actions (holding when it is empty); chunks join the queue by the step they are meant for.
    Async,
}

/// How an async chunk that overlaps queued actions joins them (LeRobot's aggregation).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Blending {
    /// The chunk's actions replace the queued ones from its first step on.
    #[default]
    Switch,
    /// Overlapping actions are averaged entry by entry; beyond the overlap, the chunk's own.
    Average,
}

/// An async episode's account of its queue (all zero in sync mode).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct QueueCounts {
    /// Control steps held for want of a queued action.
    pub held_steps: u64,
    /// Chunks that arrived with some of their actions already past (those were skipped).
    pub chunks_late: u64,
    /// Chunks dropped whole: reordered, repeated, or every action already past.
    pub chunks_dropped: u64,
}

/// `steps` actions of `actions.len() / steps` entries each, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Chunk {
    pub index: u64,
    /// Seconds of the episode's clock at which the first action is meant to start.
    pub start_time: f64,
    pub steps: usize,
    pub actions: Vec<f32>,
}

/// A message from the robot within a session.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    Observation(Stamped),
    End(EpisodeEnd),
    Error(Refusal),
}

/// An observation with the robot's clock and step count.
#[derive(Debug, Clone, PartialEq)]
pub struct Stamped {
    /// Seconds since the episode started.
    pub timestamp: f64,
    /// Control steps executed so far.
    pub step: u64,
    pub observation: Observation,
    /// In a demonstration: the action the demonstrator applied after this observation.
    pub applied_action: Vec<f32>,
}

/// How an episode ended on the robot.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeEnd {
    /// The observation after the last action.
    pub last: Stamped,
    pub outcome: RobotOutcome,
    pub labelled_by: Labeller,
    /// `success`, `horizon`, `stopped: ...`.
    pub reason: String,
    pub steps: u64,
    pub queue: QueueCounts,
}

/// An episode's outcome as the robot reports it: `unknown` belongs to neither `D_s` nor `D_f`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RobotOutcome {
    Success,
    Failure,
    Unknown,
}

/// Who decided an outcome: the episode contract's own type, which the protocol carries.
pub use crate::episode::Labeller;

/// A request the robot could not act on; the session goes on.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Refusal {
    pub kind: RefusalKind,
    pub message: String,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RefusalKind {
    /// The message does not fit the robot or the session's state.
    Invalid,
    /// The robot cannot do it.
    Unsupported,
}

impl Refusal {
    pub fn invalid(message: impl Into<String>) -> Self {
        Refusal { kind: RefusalKind::Invalid, message: message.into() }
    }
    pub fn unsupported(message: impl Into<String>) -> Self {
        Refusal { kind: RefusalKind::Unsupported, message: message.into() }
    }
}

/// A robot as a server sees it: what it is, and a fresh session per client.
pub trait Robot: Send + Sync + 'static {
    fn capabilities(&self) -> Capabilities;
    /// A new session, or why none can be opened now (every session in use, the robot down).
    fn open(&self) -> Result<Box<dyn RobotSession>, String>;
}

/// One client's session with a robot: requests in, events out, in order.
pub trait RobotSession: Send {
    /// Acts on `request`, passing each resulting event to `send` in order; `send` returns false
    /// once the client is gone, and the session then stops what it was doing.
    fn handle(&mut self, request: Request, send: &mut dyn FnMut(Event) -> bool);

    /// When the session next acts without a request (an async episode's next control step);
    /// `None`: only when a request comes.
    fn next_tick(&self) -> Option<std::time::Instant> {
        None
    }

    /// Acts at the time [`next_tick`](Self::next_tick) named, passing the events to `send`.
    fn tick(&mut self, _send: &mut dyn FnMut(Event) -> bool) {}
}

/// What can go wrong between pacl and a robot.
#[derive(Debug, thiserror::Error)]
pub enum RobotError {
    #[error("`{0}` is not a robot address (expected host:port)")]
    Address(String),
    #[error("could not connect to the robot at {address}: {message}")]
    Connect { address: String, message: String },
    #[error("the robot at {address} refused the session: {message}")]
    Refused { address: String, message: String },
    /// Every session the robot serves at once is in use (`RESOURCE_EXHAUSTED` on the wire).
    #[error("the robot at {address} is busy: {message}")]
    Busy { address: String, message: String },
    #[error("the robot at {address} is `{found}`, the experiment's robot.identity is `{expected}`")]
    Identity { address: String, expected: String, found: String },
    #[error("the robot at {address} does not fit the experiment: {message}")]
    Mismatch { address: String, message: String },
    #[error(
        "the robot at {address} sent no observation within {watchdog_ms} ms (robot.watchdog_ms) and did not \
         answer again within {grace_s} s (robot.grace_s)"
    )]
    Gone { address: String, watchdog_ms: u64, grace_s: f64 },
    #[error("the connection to the robot at {address} was lost: {message}")]
    Lost { address: String, message: String },
    #[error("the robot at {address} broke the protocol: {message}")]
    Protocol { address: String, message: String },
    #[error("the robot at {address} refused a request: {message}")]
    Rejected { address: String, message: String },
    #[error("could not serve the robot protocol: {0}")]
    Serve(String),
    /// A robosuite bridge pacl started (`backend = "robosuite"`) did not come up.
    #[error("the robosuite bridge `{command}` did not start: {message}")]
    Bridge { command: String, message: String },
}

impl From<RobotError> for crate::runner::StageError {
    fn from(e: RobotError) -> Self {
        crate::runner::StageError::Other(Box::new(e))
    }
}
