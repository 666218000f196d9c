//! Scripted demonstrators that behave like human teleoperators (the paper's `D_h`), acting only
//! on the low-dimensional observation. An [`Operator`] runs one shared phase machine (approach,
//! descend, grasp, lift, carry, lower, release, retreat, with a regrasp after a failed grasp);
//! what differs between tasks (where to grasp, at which yaw and depth, how high to lift, where
//! and how to put the object down) is the task's [`Script`], implemented next to its scene in
//! [`tasks`](super::tasks) and picked by [`TaskId::script`](super::TaskId::script). The
//! operator's imperfection comes from its [`Profile`]: a speed cap, time-correlated
//! (Ornstein–Uhlenbeck) action noise, hesitations at phase changes, per-attempt waypoint
//! offsets, and occasional failed grasps (closing too high) that are noticed on lifting and
//! followed by a regrasp. Everything random is drawn from the episode's seed, by the phase
//! machine only: scripts are deterministic functions of the observation.

use super::TaskId;
use super::math::{self, Mat3, Vec3};
use super::rng::Rng;
use crate::episode::Observation;

/// How skilled the simulated operator is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Profile {
    Better,
    Okay,
    Worse,
}

impl Profile {
    pub const ALL: [Profile; 3] = [Profile::Better, Profile::Okay, Profile::Worse];

    /// The name used on the command line and recorded as a human episode's producer.
    pub fn name(self) -> &'static str {
        match self {
            Profile::Better => "better",
            Profile::Okay => "okay",
            Profile::Worse => "worse",
        }
    }

    pub(crate) fn params(self) -> Skill {
        match self {
            Profile::Better => Skill {
                speed: 1.0,
                noise: 0.08,
                hesitation: 0.15,
                hesitation_steps: (1, 4),
                offset: 0.002,
                failed_grasp: 0.03,
            },
            Profile::Okay => Skill {
                speed: 0.95,
                noise: 0.15,
                hesitation: 0.3,
                hesitation_steps: (2, 7),
                offset: 0.004,
                failed_grasp: 0.10,
            },
            Profile::Worse => Skill {
                speed: 0.75,
                noise: 0.3,
                hesitation: 0.6,
                hesitation_steps: (3, 12),
                offset: 0.008,
                failed_grasp: 0.25,
            },
        }
    }
}

impl std::fmt::Display for Profile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Profile {
    type Err = UnknownProfile;
    fn from_str(name: &str) -> Result<Self, UnknownProfile> {
        Self::ALL.into_iter().find(|p| p.name() == name).ok_or_else(|| UnknownProfile(name.to_string()))
    }
}

/// A profile name that is none of [`Profile::ALL`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown profile `{0}` (better, okay, worse)")]
pub struct UnknownProfile(pub String);

impl From<crate::config::DemoProfile> for Profile {
    fn from(profile: crate::config::DemoProfile) -> Self {
        use crate::config::DemoProfile;
        match profile {
            DemoProfile::Better => Profile::Better,
            DemoProfile::Okay => Profile::Okay,
            DemoProfile::Worse => Profile::Worse,
        }
    }
}

/// The numbers behind a profile.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Skill {
    /// Cap on the translation action's norm.
    pub(crate) speed: f64,
    /// Stationary standard deviation of the OU action noise.
    pub(crate) noise: f64,
    /// Probability of pausing when a phase changes.
    pub(crate) hesitation: f64,
    pub(crate) hesitation_steps: (usize, usize),
    /// Standard deviation of the per-attempt grasp offset (m, horizontal).
    pub(crate) offset: f64,
    /// Probability that a grasp attempt closes too high and misses.
    pub(crate) failed_grasp: f64,
}

/// One operator hand on one arm: its pauses and its time-correlated noise, and how it turns a
/// target pose into a 7-D action (proportional, speed-capped, plus noise). Shared by the
/// one-arm [`Operator`] and the two-arm Transport operator, so that every profile means the
/// same on every task.
#[derive(Debug, Clone, Default)]
pub(crate) struct Hand {
    pause: usize,
    noise: [f64; 6],
}

impl Hand {
    /// On a phase change: pause for a while with the profile's probability.
    pub(crate) fn maybe_hesitate(&mut self, skill: &Skill, rng: &mut Rng) {
        if rng.chance(skill.hesitation) {
            let (lo, hi) = skill.hesitation_steps;
            self.pause = lo + (rng.uniform01() * (hi - lo + 1) as f64) as usize;
        }
    }

    /// The action toward `target` with the gripper pointing down at `yaw`; `near` lowers the
    /// noise (operators slow down close to an object).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn action(
        &mut self,
        skill: &Skill,
        rng: &mut Rng,
        eef: Vec3,
        rot: &Mat3,
        target: Vec3,
        yaw: f64,
        grip: f64,
        near: bool,
    ) -> [f64; 7] {
        self.action_to(skill, rng, eef, rot, target, &down_rot(yaw), grip, near)
    }

    /// [`Hand::action`] toward any gripper orientation `target_rot`, not only pointing down.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn action_to(
        &mut self,
        skill: &Skill,
        rng: &mut Rng,
        eef: Vec3,
        rot: &Mat3,
        target: Vec3,
        target_rot: &Mat3,
        grip: f64,
        near: bool,
    ) -> [f64; 7] {
        let mut action = [0.0f64; 7];
        action[6] = grip;
        if self.pause > 0 {
            self.pause -= 1;
        } else {
            // Translation: proportional, capped in norm at the operator's speed.
            let err = math::sub(target, eef);
            let mut a = math::scale(err, 1.0 / 0.05 * 2.5);
            let n = math::norm(a);
            if n > skill.speed {
                a = math::scale(a, skill.speed / n);
            }
            action[..3].copy_from_slice(&a);
            let rot_err = math::orientation_error(target_rot, rot);
            for k in 0..3 {
                action[3 + k] = (rot_err[k] / 0.5 * 1.2).clamp(-0.8, 0.8);
            }
        }
        let sigma = skill.noise * if near { 0.4 } else { 1.0 };
        let theta: f64 = 0.25;
        let drive = sigma * (2.0 * theta - theta * theta).sqrt();
        for (k, noise) in self.noise.iter_mut().enumerate() {
            *noise = (1.0 - theta) * *noise + drive * rng.normal();
            let scale = if k < 3 { 1.0 } else { 0.3 };
            action[k] += scale * *noise;
        }
        action
    }
}

/// What one observation tells the operator (world frame, metres and radians).
#[derive(Debug, Clone, Copy)]
pub struct View {
    /// The tool centre point.
    pub eef: Vec3,
    /// The gripper's orientation.
    pub rot: Mat3,
    /// The object's position.
    pub obj: Vec3,
    /// The object's rotation about world z.
    pub obj_yaw: f64,
}

/// A position from an observation's 3 entries.
pub(crate) fn obs_vec3(v: &[f32]) -> Vec3 {
    [v[0] as f64, v[1] as f64, v[2] as f64]
}

/// A rotation from an observation's `[x, y, z, w]` quaternion.
pub(crate) fn obs_rot(q: &[f32]) -> Mat3 {
    math::quat_to_mat([q[3] as f64, q[0] as f64, q[1] as f64, q[2] as f64])
}

impl View {
    /// Reads the arm's pose and the object's pose (7 entries of `object` from `pose_index`:
    /// position and `[x, y, z, w]` quaternion, [`TaskId::object_pose_index`]).
    fn of(obs: &Observation, pose_index: usize) -> Self {
        let eef = &obs.low_dim["robot0_eef_pos"];
        let q = &obs.low_dim["robot0_eef_quat"];
        let o = &obs.low_dim["object"][pose_index..pose_index + 7];
        let rot = obs_rot(q);
        let obj_rot = obs_rot(&o[3..7]);
        View { eef: obs_vec3(eef), rot, obj: obs_vec3(o), obj_yaw: math::yaw_of(&obj_rot) }
    }

    /// The gripper's current yaw.
    pub fn eef_yaw(&self) -> f64 {
        math::yaw_of(&self.rot)
    }
}

/// The task-specific half of a scripted operator: how to pick the object up. The shared phase
/// machine of [`Operator`] asks these questions; the answers are deterministic functions of the
/// observation (the operator draws everything random itself, in a fixed order).
pub trait Script: Sync {
    /// The point to grasp (the object's centre, or the nut's handle).
    fn grasp_point(&self, v: &View) -> Vec3;
    /// The gripper yaw for grasping, respecting the object's symmetry: of the yaws that grip it
    /// alike, the one nearest the gripper's yaw now.
    fn grasp_yaw(&self, v: &View) -> f64;
    /// Height of the tool centre point above the grasp point when closing.
    fn grasp_depth(&self) -> f64;
    /// How much too high a failed grasp closes: the pads pass just above the object's top.
    fn miss_height(&self) -> f64;
    /// Height above the grasp point to approach at before descending.
    fn approach_clearance(&self) -> f64;
    /// Horizontal distance to the grasp point within which the operator descends.
    fn centring_tolerance(&self) -> f64;
    /// Factor on the profile's per-attempt grasp offset (below 1 for objects that must be
    /// gripped on their axis).
    fn offset_scale(&self) -> f64;
    /// The height to lift the tool centre point to, given its height when the gripper closed.
    fn lift_height(&self, grasp_eef_z: f64) -> f64;
    /// How to put the object down once lifted; `None` for a task that is done when the object
    /// is up (Lift): the operator then holds it.
    fn placing(&self) -> Option<&dyn Placing>;
}

/// The task-specific half of a pick-and-place operator: how to carry, lower and release.
pub trait Placing: Sync {
    /// The object yaw to place at, fixed when the carry begins.
    fn place_yaw(&self, v: &View) -> f64;
    /// Whether the gripper should only rise, not yet move across (Can: until the can clears the
    /// bin walls).
    fn hold_position_while_carrying(&self, _v: &View) -> bool {
        false
    }
    /// Where the gripper should go (x, y; z is ignored) so that the object ends over its goal,
    /// and the gripper yaw.
    fn placement(&self, v: &View, carry: &Carry) -> (Vec3, f64);
    /// Whether the object is over its goal, ready to be lowered.
    fn aligned(&self, v: &View, carry: &Carry) -> bool;
    /// The release height (for [`Placing::lowered`]) and the lowest tool-centre-point target
    /// while lowering.
    fn release_heights(&self) -> (f64, f64);
    /// Whether to stop going down for now (Square: above the peg, while the nut is off centre).
    fn hold_height_while_lowering(&self, _v: &View) -> bool {
        false
    }
    /// Whether the object is low enough to let go: the object's or the gripper's height below
    /// the release height.
    fn lowered(&self, v: &View, release_z: f64) -> bool;
}

/// What the operator fixed by the time it carries the object, for the task's placement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Carry {
    /// The gripper yaw the object was grasped at.
    pub grasp_yaw: f64,
    /// [`Placing::place_yaw`] at the start of the carry.
    pub place_yaw: f64,
}

/// The angle in `base + k·period` closest to `current`.
pub fn nearest_symmetric(base: f64, period: f64, current: f64) -> f64 {
    let k = ((current - base) / period).round();
    base + k * period
}

/// The gripper pointing straight down with yaw `yaw`: x axis at angle `yaw` in the table plane,
/// z axis down.
pub(crate) fn down_rot(yaw: f64) -> Mat3 {
    let (s, c) = yaw.sin_cos();
    [c, s, 0.0, s, -c, 0.0, 0.0, 0.0, -1.0]
}

#[derive(Clone, Copy)]
enum Phase {
    Approach,
    Descend,
    Grasp,
    Lift,
    Regrasp,
    /// Carrying and lowering exist only for tasks with a [`Placing`].
    Carry(&'static dyn Placing),
    Lower(&'static dyn Placing),
    Release,
    Retreat,
}

impl Phase {
    fn name(self) -> &'static str {
        match self {
            Phase::Approach => "approach",
            Phase::Descend => "descend",
            Phase::Grasp => "grasp",
            Phase::Lift => "lift",
            Phase::Regrasp => "regrasp",
            Phase::Carry(_) => "carry",
            Phase::Lower(_) => "lower",
            Phase::Release => "release",
            Phase::Retreat => "retreat",
        }
    }
}

/// A scripted operator for one episode of a task that has one ([`TaskId::has_operator`]): the
/// shared one-arm pick-and-place machine, Transport's two-arm hand-over, or ToolHang's frame
/// insertion and wrench hanging.
pub enum Operator {
    PickPlace(Box<PickPlaceOperator>),
    Transport(Box<super::tasks::transport::TransportOperator>),
    ToolHang(Box<super::tasks::tool_hang::ToolHangOperator>),
}

impl Operator {
    /// The task's operator; [`SimError::NoOperator`](super::SimError::NoOperator) for a task
    /// without one.
    pub fn new(task: TaskId, profile: Profile, seed: u64) -> Result<Self, super::SimError> {
        if !task.has_operator() {
            return Err(super::SimError::NoOperator(task));
        }
        Ok(match (task.script(), task) {
            (Some(script), _) => {
                Operator::PickPlace(Box::new(PickPlaceOperator::new(script, task.object_pose_index(), profile, seed)))
            }
            (None, TaskId::ToolHang) => {
                Operator::ToolHang(Box::new(super::tasks::tool_hang::ToolHangOperator::new(profile, seed)))
            }
            (None, _) => Operator::Transport(Box::new(super::tasks::transport::TransportOperator::new(profile, seed))),
        })
    }

    /// The action for the next control step.
    pub fn act(&mut self, obs: &Observation) -> Vec<f32> {
        match self {
            Operator::PickPlace(op) => op.act(obs),
            Operator::Transport(op) => op.act(obs),
            Operator::ToolHang(op) => op.act(obs),
        }
    }

    /// The current phase, for diagnostics (`approach`, `descend`, `grasp`, ...; Transport's name
    /// both arms' phases).
    pub fn phase_name(&self) -> String {
        match self {
            Operator::PickPlace(op) => op.phase_name().to_string(),
            Operator::Transport(op) => op.phase_name(),
            Operator::ToolHang(op) => op.phase_name(),
        }
    }
}

/// The one-arm pick-and-place operator, driven by a task's [`Script`].
pub struct PickPlaceOperator {
    script: &'static dyn Script,
    pose_index: usize,
    skill: Skill,
    rng: Rng,
    phase: Phase,
    phase_steps: usize,
    hand: Hand,
    offset: Vec3,
    miss: bool,
    grasp_yaw: f64,
    grasp_eef_z: f64,
    grasp_obj_z: f64,
    carry_z: f64,
    place_yaw: f64,
}

impl PickPlaceOperator {
    pub fn new(script: &'static dyn Script, pose_index: usize, profile: Profile, seed: u64) -> Self {
        let mut op = Self {
            script,
            pose_index,
            skill: profile.params(),
            rng: Rng::stream(seed, 2),
            phase: Phase::Approach,
            phase_steps: 0,
            hand: Hand::default(),
            offset: [0.0; 3],
            miss: false,
            grasp_yaw: 0.0,
            grasp_eef_z: 0.0,
            grasp_obj_z: 0.0,
            carry_z: 0.0,
            place_yaw: 0.0,
        };
        op.new_attempt(true);
        op
    }

    fn new_attempt(&mut self, first: bool) {
        let s = self.skill.offset * self.script.offset_scale();
        self.offset = [s * self.rng.normal(), s * self.rng.normal(), 0.0];
        // A regrasp is done with more care.
        let p = if first { self.skill.failed_grasp } else { self.skill.failed_grasp / 3.0 };
        self.miss = self.rng.chance(p);
    }

    fn enter(&mut self, phase: Phase) {
        self.phase = phase;
        self.phase_steps = 0;
        self.hand.maybe_hesitate(&self.skill, &mut self.rng);
    }

    /// The current phase, for diagnostics (`approach`, `descend`, `grasp`, ...).
    pub fn phase_name(&self) -> &'static str {
        self.phase.name()
    }

    /// Where to close the gripper: the grasp point with this attempt's offset, at the grasp depth
    /// (or too high, for an attempt that is to miss).
    fn grasp_target(&self, v: &View) -> Vec3 {
        let grasp = math::add(self.script.grasp_point(v), self.offset);
        let depth = self.script.grasp_depth() + if self.miss { self.script.miss_height() } else { 0.0 };
        math::add(grasp, [0.0, 0.0, depth])
    }

    /// The action for the next control step.
    pub fn act(&mut self, obs: &Observation) -> Vec<f32> {
        let v = View::of(obs, self.pose_index);
        self.phase_steps += 1;
        let (target, yaw, grip) = self.plan(&v);
        // Time-correlated noise, smaller when close to the object (operators slow down).
        let near = matches!(self.phase, Phase::Descend | Phase::Grasp | Phase::Lower(_));
        let action = self.hand.action(&self.skill, &mut self.rng, v.eef, &v.rot, target, yaw, grip, near);
        action.iter().map(|&x| x.clamp(-1.0, 1.0) as f32).collect()
    }

    /// Target position, target gripper yaw and gripper command for this step; advances phases.
    fn plan(&mut self, v: &View) -> (Vec3, f64, f64) {
        let open = -1.0;
        let close = 1.0;
        let timeout = 60;
        let script = self.script;
        match self.phase {
            Phase::Approach => {
                let grasp = math::add(script.grasp_point(v), self.offset);
                let yaw = script.grasp_yaw(v);
                let target = math::add(grasp, [0.0, 0.0, script.approach_clearance()]);
                let err = math::sub(target, v.eef);
                let yaw_err = math::wrap_angle(yaw - v.eef_yaw()).abs();
                if (err[0].hypot(err[1]) < 0.008 && err[2].abs() < 0.025 && yaw_err < 0.1) || self.phase_steps > timeout
                {
                    self.grasp_yaw = yaw;
                    self.enter(Phase::Descend);
                }
                (target, yaw, open)
            }
            Phase::Descend => {
                let mut target = self.grasp_target(v);
                let err = math::sub(target, v.eef);
                // Go down only while centred over the grasp point.
                let centred = script.centring_tolerance();
                if err[0].hypot(err[1]) > centred {
                    target[2] = v.eef[2];
                }
                if (err[0].hypot(err[1]) < centred + 0.001 && err[2].abs() < 0.004) || self.phase_steps > 30 {
                    self.enter(Phase::Grasp);
                }
                (target, self.grasp_yaw, open)
            }
            Phase::Grasp => {
                let target = self.grasp_target(v);
                if self.phase_steps >= 9 {
                    self.grasp_eef_z = v.eef[2];
                    self.grasp_obj_z = v.obj[2];
                    self.enter(Phase::Lift);
                }
                (target, self.grasp_yaw, close)
            }
            Phase::Lift => {
                let lift_to = script.lift_height(self.grasp_eef_z);
                let target = [v.eef[0], v.eef[1], lift_to];
                let raised = v.eef[2] - self.grasp_eef_z;
                let obj_raised = v.obj[2] - self.grasp_obj_z;
                if raised > 0.035 && obj_raised < 0.5 * raised - 0.005 {
                    // Nothing came up with the gripper: the grasp failed.
                    self.enter(Phase::Regrasp);
                } else if let Some(placing) = script.placing()
                    && (lift_to - v.eef[2]) < 0.03
                {
                    self.carry_z = lift_to;
                    self.place_yaw = placing.place_yaw(v);
                    self.enter(Phase::Carry(placing));
                }
                (target, self.grasp_yaw, close)
            }
            Phase::Regrasp => {
                let target = [v.eef[0], v.eef[1], self.grasp_eef_z + 0.08];
                if self.phase_steps >= 8 {
                    self.new_attempt(false);
                    self.enter(Phase::Approach);
                }
                (target, self.grasp_yaw, open)
            }
            Phase::Carry(placing) => {
                let carry = self.carry();
                let (goal_xy, yaw) = placing.placement(v, &carry);
                let mut target = [goal_xy[0], goal_xy[1], self.carry_z];
                if placing.hold_position_while_carrying(v) {
                    target[0] = v.eef[0];
                    target[1] = v.eef[1];
                }
                if placing.aligned(v, &carry) || self.phase_steps > 2 * timeout {
                    self.enter(Phase::Lower(placing));
                }
                if self.dropped(v) {
                    self.enter(Phase::Regrasp);
                }
                (target, yaw, close)
            }
            Phase::Lower(placing) => {
                let (goal_xy, yaw) = placing.placement(v, &self.carry());
                let (release_z, eef_floor) = placing.release_heights();
                let mut target = [goal_xy[0], goal_xy[1], eef_floor];
                if placing.hold_height_while_lowering(v) {
                    target[2] = v.eef[2];
                }
                if placing.lowered(v, release_z) || self.phase_steps > timeout {
                    self.enter(Phase::Release);
                }
                (target, yaw, close)
            }
            Phase::Release => {
                let target = v.eef;
                if self.phase_steps >= 6 {
                    self.enter(Phase::Retreat);
                }
                (target, v.eef_yaw(), open)
            }
            Phase::Retreat => {
                let target = [v.eef[0], v.eef[1], (v.eef[2] + 0.1).min(self.carry_z.max(1.0) + 0.1)];
                (target, v.eef_yaw(), open)
            }
        }
    }

    fn carry(&self) -> Carry {
        Carry { grasp_yaw: self.grasp_yaw, place_yaw: self.place_yaw }
    }

    /// The object fell out of the gripper while carrying.
    fn dropped(&self, v: &View) -> bool {
        math::norm(math::sub(self.script.grasp_point(v), v.eef)) > 0.08
    }
}

#[cfg(test)]
mod tests {
    use super::{Profile, TaskId};
    use crate::episode::Outcome;
    use crate::sim;

    /// FNV-1a over the bits of every action: any change in a draw or an action changes it.
    fn fingerprint(actions: &[f32]) -> u64 {
        actions
            .iter()
            .flat_map(|a| a.to_bits().to_le_bytes())
            .fold(0xcbf2_9ce4_8422_2325, |h, b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3))
    }

    /// Episodes `episode_seed(17, i)` of every task and profile: length, success, fingerprint of
    /// the actions. Recorded after the simulator's fidelity fixes (issue 11: robosuite's can,
    /// gripper, arm dynamics and collision, Square's round peg, OSC in the base frame), and
    /// again with robosuite's air and Euler integrator (session 16), which changed every
    /// episode. The indices were chosen to cover regrasps after a failed grasp (lift okay 7,
    /// most worse episodes), drops while carrying and failed episodes, as `examples/trace.rs
    /// TASK 40 worse --seed 17` showed them; ToolHang's (added with its operator) one episode of each profile and a second
    /// `worse` one. With the air, the failures among them are can worse 21, square okay 7,
    /// square worse 7, 13 and 21, and tool_hang worse 0.
    /// The numbers depend on MuJoCo's and libm's floating point: a new MuJoCo version or
    /// platform may change them without any change here (then re-record, after checking the
    /// lengths and outcomes still look like the operators').
    const GOLDEN: [(TaskId, Profile, u64, usize, bool, u64); 49] = [
        (TaskId::Lift, Profile::Better, 0, 41, true, 0xfc703d48e4346a2c),
        (TaskId::Lift, Profile::Better, 5, 38, true, 0x5a184e66ff0bdd77),
        (TaskId::Lift, Profile::Better, 7, 39, true, 0x4b2a58aebc27198d),
        (TaskId::Lift, Profile::Better, 13, 42, true, 0x920346a493c1ccd1),
        (TaskId::Lift, Profile::Better, 21, 38, true, 0x0695b9e25bfe6cca),
        (TaskId::Lift, Profile::Okay, 0, 51, true, 0x48cc25c3389ef191),
        (TaskId::Lift, Profile::Okay, 5, 37, true, 0x60cfd7ee8377cbf3),
        (TaskId::Lift, Profile::Okay, 7, 86, true, 0xd4f61733408640e3),
        (TaskId::Lift, Profile::Okay, 13, 43, true, 0x49acbf0f3300a4ec),
        (TaskId::Lift, Profile::Okay, 21, 39, true, 0x120d11852cd8ec82),
        (TaskId::Lift, Profile::Worse, 0, 60, true, 0xb86b63b62e24ff76),
        (TaskId::Lift, Profile::Worse, 5, 63, true, 0x117c9f3104af2d40),
        (TaskId::Lift, Profile::Worse, 7, 132, true, 0x1106b6eeb22afe54),
        (TaskId::Lift, Profile::Worse, 13, 67, true, 0x84986f994560c011),
        (TaskId::Lift, Profile::Worse, 21, 119, true, 0x378d04ceafb2fcdd),
        (TaskId::Can, Profile::Better, 0, 135, true, 0x8c8fcfbc598070fd),
        (TaskId::Can, Profile::Better, 5, 110, true, 0x71f19aa1cfeeeb09),
        (TaskId::Can, Profile::Better, 7, 140, true, 0x6907289d0749e524),
        (TaskId::Can, Profile::Better, 13, 162, true, 0x11d9cd83bd4d985b),
        (TaskId::Can, Profile::Better, 21, 138, true, 0x08725b1f9cd91628),
        (TaskId::Can, Profile::Okay, 0, 143, true, 0x108cc8f6ac96dcaa),
        (TaskId::Can, Profile::Okay, 5, 113, true, 0x3b03d693a20464f0),
        (TaskId::Can, Profile::Okay, 7, 181, true, 0x10fca0775b02ff68),
        (TaskId::Can, Profile::Okay, 13, 177, true, 0x24e45a5b3593dd94),
        (TaskId::Can, Profile::Okay, 21, 145, true, 0xff7496feeed4b395),
        (TaskId::Can, Profile::Worse, 0, 203, true, 0x3dbe032268c37fe1),
        (TaskId::Can, Profile::Worse, 5, 172, true, 0xb6f176f9753b1da7),
        (TaskId::Can, Profile::Worse, 7, 273, true, 0x676ab9eca7c37415),
        (TaskId::Can, Profile::Worse, 19, 379, true, 0x5c6b7eacacc7a00b),
        (TaskId::Can, Profile::Worse, 21, 400, false, 0x0b5d2c6cde005185),
        (TaskId::Square, Profile::Better, 0, 121, true, 0x8fc03a7145f721be),
        (TaskId::Square, Profile::Better, 5, 118, true, 0xd1d933404b54a1d4),
        (TaskId::Square, Profile::Better, 7, 158, true, 0xc3a770645567ac2f),
        (TaskId::Square, Profile::Better, 13, 163, true, 0x6036de321dbf079f),
        (TaskId::Square, Profile::Better, 21, 119, true, 0xd3b12e4c2906d67e),
        (TaskId::Square, Profile::Okay, 0, 131, true, 0xa875baf182311d4f),
        (TaskId::Square, Profile::Okay, 5, 123, true, 0xe77082e1e5524d77),
        (TaskId::Square, Profile::Okay, 7, 400, false, 0x7539a3c09ea04b11),
        (TaskId::Square, Profile::Okay, 13, 142, true, 0x785d61377c9042ba),
        (TaskId::Square, Profile::Okay, 21, 133, true, 0x13e394983f9c25bb),
        (TaskId::Square, Profile::Worse, 6, 353, true, 0x8804648f6a3c8320),
        (TaskId::Square, Profile::Worse, 24, 357, true, 0x629e0672c97c909b),
        (TaskId::Square, Profile::Worse, 7, 400, false, 0x0c8afcfa5630e9ab),
        (TaskId::Square, Profile::Worse, 13, 400, false, 0x8308b0961038a1a0),
        (TaskId::Square, Profile::Worse, 21, 400, false, 0x82ef9887dc5e5ae6),
        (TaskId::ToolHang, Profile::Better, 0, 488, true, 0x670367a1dea99b39),
        (TaskId::ToolHang, Profile::Okay, 5, 479, true, 0x9852e1cb2b9e8184),
        (TaskId::ToolHang, Profile::Worse, 0, 700, false, 0xda26c9c951f03853),
        (TaskId::ToolHang, Profile::Worse, 1, 658, true, 0x09087c3ea594f06a),
    ];

    #[test]
    fn scripted_demos_are_deterministic_per_seed() {
        let mut failures = Vec::new();
        for task in TaskId::ALL.into_iter().filter(|t| t.has_operator()) {
            let mut env = sim::make_env(task).unwrap();
            for &(_, profile, i, length, success, hash) in GOLDEN.iter().filter(|g| g.0 == task) {
                let e = sim::run_demo(&mut env, task, profile, sim::episode_seed(17, i), i).unwrap();
                let got = (e.len(), e.outcome == Outcome::Success, fingerprint(&e.actions));
                if got != (length, success, hash) {
                    failures.push(format!(
                        "{task} {profile} {i}: got ({}, {}, {:#018x}), want ({length}, {success}, {hash:#018x})",
                        got.0, got.1, got.2
                    ));
                }
            }
        }
        assert!(failures.is_empty(), "scripted episodes changed:\n{}", failures.join("\n"));
    }
}
