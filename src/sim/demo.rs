//! Scripted demonstrators that behave like human teleoperators (the paper's `D_h`), acting only
//! on the low-dimensional observation. Each task is a sequence of phases (approach, descend,
//! grasp, lift, carry, place, release, retreat) whose waypoints come from the observed object
//! pose; the operator's imperfection comes from its [`Profile`]: a speed cap, time-correlated
//! (Ornstein–Uhlenbeck) action noise, hesitations at phase changes, per-attempt waypoint
//! offsets, and occasional failed grasps (closing too high) that are noticed on lifting and
//! followed by a regrasp. Everything random is drawn from the episode's seed.

use std::f64::consts::{FRAC_PI_2, PI};

use super::math::{self, Mat3, Vec3};
use super::rng::Rng;
use super::tasks::{can, square};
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

    pub fn name(self) -> &'static str {
        match self {
            Profile::Better => "better",
            Profile::Okay => "okay",
            Profile::Worse => "worse",
        }
    }

    pub fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|p| p.name() == name)
    }

    fn params(self) -> Skill {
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

/// The numbers behind a profile.
#[derive(Debug, Clone, Copy)]
struct Skill {
    /// Cap on the translation action's norm.
    speed: f64,
    /// Stationary standard deviation of the OU action noise.
    noise: f64,
    /// Probability of pausing when a phase changes.
    hesitation: f64,
    hesitation_steps: (usize, usize),
    /// Standard deviation of the per-attempt grasp offset (m, horizontal).
    offset: f64,
    /// Probability that a grasp attempt closes too high and misses.
    failed_grasp: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum TaskKind {
    Lift,
    Can,
    Square,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    Approach,
    Descend,
    Grasp,
    Lift,
    Regrasp,
    Carry,
    Lower,
    Release,
    Retreat,
}

/// What one observation tells the operator.
struct View {
    eef: Vec3,
    rot: Mat3,
    obj: Vec3,
    obj_yaw: f64,
}

fn view(obs: &Observation) -> View {
    let eef = &obs.low_dim["robot0_eef_pos"];
    let q = &obs.low_dim["robot0_eef_quat"];
    let o = &obs.low_dim["object"];
    let rot = math::quat_to_mat([q[3] as f64, q[0] as f64, q[1] as f64, q[2] as f64]);
    let obj_rot = math::quat_to_mat([o[6] as f64, o[3] as f64, o[4] as f64, o[5] as f64]);
    View {
        eef: [eef[0] as f64, eef[1] as f64, eef[2] as f64],
        rot,
        obj: [o[0] as f64, o[1] as f64, o[2] as f64],
        obj_yaw: math::yaw_of(&obj_rot),
    }
}

/// The gripper pointing straight down with yaw `yaw`: x axis at angle `yaw` in the table plane,
/// z axis down.
fn down_rot(yaw: f64) -> Mat3 {
    let (s, c) = yaw.sin_cos();
    [c, s, 0.0, s, -c, 0.0, 0.0, 0.0, -1.0]
}

/// The angle in `base + k·period` closest to `current`.
fn nearest_symmetric(base: f64, period: f64, current: f64) -> f64 {
    let k = ((current - base) / period).round();
    base + k * period
}

/// Where operators drop the can: inside its compartment, clear of the dividers by a can
/// radius and a margin, on the side nearer the robot (the far corner is at the arm's reach).
fn can_drop_point() -> Vec3 {
    let (x0, _, y0, _) = can::target_region();
    let margin = can::CAN_RADIUS + 0.03;
    [x0 + margin, y0 + margin + 0.01, 0.0]
}

/// The nut yaw at which to fit the nut: its square matches the peg's at every multiple of π/2;
/// operators avoid the ones with the handle pointing away from the robot (out of the arm's reach
/// beyond the peg) and take the smallest turn among the rest.
fn square_place_yaw(nut_yaw: f64) -> f64 {
    let base = nearest_symmetric(0.0, FRAC_PI_2, nut_yaw);
    (-2..=2)
        .map(|k| base + k as f64 * FRAC_PI_2)
        .filter(|yaw| yaw.cos() < 0.5)
        .min_by(|a, b| (a - nut_yaw).abs().total_cmp(&(b - nut_yaw).abs()))
        .expect("two of five candidates point the handle sideways or back")
}

/// A scripted operator for one episode.
pub struct Operator {
    task: TaskKind,
    skill: Skill,
    rng: Rng,
    phase: Phase,
    phase_steps: usize,
    pause: usize,
    noise: [f64; 6],
    offset: Vec3,
    miss: bool,
    grasp_yaw: f64,
    grasp_eef_z: f64,
    grasp_obj_z: f64,
    carry_z: f64,
    /// Square: the nut yaw to place at (a multiple of π/2 with the handle not pointing away).
    place_yaw: f64,
}

impl Operator {
    pub fn new(task: &str, profile: Profile, seed: u64) -> Self {
        let task = match task {
            "lift" => TaskKind::Lift,
            "can" => TaskKind::Can,
            "square" => TaskKind::Square,
            other => panic!("no demonstrator for task `{other}`"),
        };
        let mut op = Self {
            task,
            skill: profile.params(),
            rng: Rng::stream(seed, 2),
            phase: Phase::Approach,
            phase_steps: 0,
            pause: 0,
            noise: [0.0; 6],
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
        // A can held off its axis rolls out between flat pads: operators centre round objects.
        let s = self.skill.offset * if self.task == TaskKind::Can { 0.4 } else { 1.0 };
        self.offset = [s * self.rng.normal(), s * self.rng.normal(), 0.0];
        // A regrasp is done with more care.
        let p = if first { self.skill.failed_grasp } else { self.skill.failed_grasp / 3.0 };
        self.miss = self.rng.chance(p);
    }

    fn enter(&mut self, phase: Phase) {
        self.phase = phase;
        self.phase_steps = 0;
        if self.rng.chance(self.skill.hesitation) {
            let (lo, hi) = self.skill.hesitation_steps;
            self.pause = lo + (self.rng.uniform01() * (hi - lo + 1) as f64) as usize;
        }
    }

    /// The grasp point of the object (its centre, or the nut's handle).
    fn grasp_point(&self, v: &View) -> Vec3 {
        match self.task {
            TaskKind::Square => {
                let (s, c) = v.obj_yaw.sin_cos();
                // Operators take the handle towards its outer end, clear of the ring.
                let reach = square::HANDLE_OFFSET + 0.008;
                math::add(v.obj, [c * reach, s * reach, 0.0])
            }
            _ => v.obj,
        }
    }

    /// The gripper yaw for grasping, respecting the object's symmetry.
    fn grasp_yaw_for(&self, v: &View) -> f64 {
        let current = math::yaw_of(&v.rot);
        match self.task {
            TaskKind::Lift => nearest_symmetric(v.obj_yaw, FRAC_PI_2, current),
            TaskKind::Square => nearest_symmetric(v.obj_yaw, PI, current),
            TaskKind::Can => nearest_symmetric(0.0, PI, current),
        }
    }

    /// Height of the tool centre point above the grasp point when closing.
    fn grasp_depth(&self) -> f64 {
        match self.task {
            TaskKind::Lift => -0.003,
            TaskKind::Can => 0.01,
            TaskKind::Square => 0.01,
        }
    }

    /// The current phase, for diagnostics (`approach`, `descend`, `grasp`, ...).
    pub fn phase_name(&self) -> String {
        format!("{:?}", self.phase).to_lowercase()
    }

    /// How much too high a failed grasp closes: the pads pass just above the object's top.
    fn miss_height(&self) -> f64 {
        match self.task {
            TaskKind::Can => 0.075,
            _ => 0.045,
        }
    }

    /// The action for the next control step.
    pub fn act(&mut self, obs: &Observation) -> Vec<f32> {
        let v = view(obs);
        self.phase_steps += 1;
        let (target, yaw, grip) = self.plan(&v);
        let mut action = [0.0f64; 7];
        action[6] = grip;
        if self.pause > 0 {
            self.pause -= 1;
        } else {
            // Translation: proportional, capped in norm at the operator's speed.
            let err = math::sub(target, v.eef);
            let mut a = math::scale(err, 1.0 / 0.05 * 2.5);
            let n = math::norm(a);
            if n > self.skill.speed {
                a = math::scale(a, self.skill.speed / n);
            }
            action[..3].copy_from_slice(&a);
            let rot_err = math::orientation_error(&down_rot(yaw), &v.rot);
            for k in 0..3 {
                action[3 + k] = (rot_err[k] / 0.5 * 1.2).clamp(-0.8, 0.8);
            }
        }
        // Time-correlated noise, smaller when close to the object (operators slow down).
        let near = matches!(self.phase, Phase::Descend | Phase::Grasp | Phase::Lower);
        let sigma = self.skill.noise * if near { 0.4 } else { 1.0 };
        let theta: f64 = 0.25;
        let drive = sigma * (2.0 * theta - theta * theta).sqrt();
        for k in 0..6 {
            self.noise[k] = (1.0 - theta) * self.noise[k] + drive * self.rng.normal();
            let scale = if k < 3 { 1.0 } else { 0.3 };
            action[k] += scale * self.noise[k];
        }
        action.iter().map(|&x| x.clamp(-1.0, 1.0) as f32).collect()
    }

    /// Target position, target gripper yaw and gripper command for this step; advances phases.
    fn plan(&mut self, v: &View) -> (Vec3, f64, f64) {
        let open = -1.0;
        let close = 1.0;
        let timeout = 60;
        match self.phase {
            Phase::Approach => {
                let grasp = math::add(self.grasp_point(v), self.offset);
                let yaw = self.grasp_yaw_for(v);
                let clearance = if self.task == TaskKind::Can { 0.11 } else { 0.07 };
                let target = math::add(grasp, [0.0, 0.0, clearance]);
                let err = math::sub(target, v.eef);
                let yaw_err = math::wrap_angle(yaw - math::yaw_of(&v.rot)).abs();
                if (err[0].hypot(err[1]) < 0.008 && err[2].abs() < 0.025 && yaw_err < 0.1) || self.phase_steps > timeout
                {
                    self.grasp_yaw = yaw;
                    self.enter(Phase::Descend);
                }
                (target, yaw, open)
            }
            Phase::Descend => {
                let grasp = math::add(self.grasp_point(v), self.offset);
                let depth = self.grasp_depth() + if self.miss { self.miss_height() } else { 0.0 };
                let mut target = math::add(grasp, [0.0, 0.0, depth]);
                let err = math::sub(target, v.eef);
                // Go down only while centred over the grasp point.
                let centred = if self.task == TaskKind::Can { 0.004 } else { 0.006 };
                if err[0].hypot(err[1]) > centred {
                    target[2] = v.eef[2];
                }
                if (err[0].hypot(err[1]) < centred + 0.001 && err[2].abs() < 0.004) || self.phase_steps > 30 {
                    self.enter(Phase::Grasp);
                }
                (target, self.grasp_yaw, open)
            }
            Phase::Grasp => {
                let grasp = math::add(self.grasp_point(v), self.offset);
                let depth = self.grasp_depth() + if self.miss { self.miss_height() } else { 0.0 };
                let target = math::add(grasp, [0.0, 0.0, depth]);
                if self.phase_steps >= 9 {
                    self.grasp_eef_z = v.eef[2];
                    self.grasp_obj_z = v.obj[2];
                    self.enter(Phase::Lift);
                }
                (target, self.grasp_yaw, close)
            }
            Phase::Lift => {
                let lift_to = match self.task {
                    TaskKind::Lift => self.grasp_eef_z + 0.12,
                    TaskKind::Can => 1.02,
                    TaskKind::Square => 1.02,
                };
                let target = [v.eef[0], v.eef[1], lift_to];
                let raised = v.eef[2] - self.grasp_eef_z;
                let obj_raised = v.obj[2] - self.grasp_obj_z;
                if raised > 0.035 && obj_raised < 0.5 * raised - 0.005 {
                    // Nothing came up with the gripper: the grasp failed.
                    self.enter(Phase::Regrasp);
                } else if self.task != TaskKind::Lift && (lift_to - v.eef[2]) < 0.03 {
                    self.carry_z = lift_to;
                    self.place_yaw = square_place_yaw(v.obj_yaw);
                    self.enter(Phase::Carry);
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
            Phase::Carry => {
                let (goal_xy, yaw) = self.placement(v);
                let mut target = [goal_xy[0], goal_xy[1], self.carry_z];
                // Clear the bin walls (0.9 m) with the can's bottom before moving across.
                if self.task == TaskKind::Can && v.obj[2] - can::CAN_HALF_HEIGHT < 0.915 {
                    target[0] = v.eef[0];
                    target[1] = v.eef[1];
                }
                let aligned = self.aligned(v, goal_xy);
                if aligned || self.phase_steps > 2 * timeout {
                    self.enter(Phase::Lower);
                }
                if self.dropped(v) {
                    self.enter(Phase::Regrasp);
                }
                (target, yaw, close)
            }
            Phase::Lower => {
                let (goal_xy, yaw) = self.placement(v);
                let (release_z, eef_floor) = match self.task {
                    TaskKind::Can => (0.905, 0.9),
                    _ => (square::TABLE_TOP + 0.04, square::TABLE_TOP + 0.02),
                };
                let mut target = [goal_xy[0], goal_xy[1], eef_floor];
                if self.task == TaskKind::Square {
                    // Above the peg top, go down only while the nut is centred over the peg.
                    let off = (v.obj[0] - square::PEG_POS[0]).hypot(v.obj[1] - square::PEG_POS[1]);
                    let above_peg =
                        v.obj[2] - square::NUT_HALF_THICKNESS > square::PEG_POS[2] + square::PEG_HALF[2] - 0.005;
                    if above_peg && off > 0.0025 {
                        target[2] = v.eef[2];
                    }
                }
                let obj_low = match self.task {
                    TaskKind::Can => v.eef[2] < release_z,
                    _ => v.obj[2] < release_z,
                };
                if obj_low || self.phase_steps > timeout {
                    self.enter(Phase::Release);
                }
                (target, yaw, close)
            }
            Phase::Release => {
                let target = v.eef;
                if self.phase_steps >= 6 {
                    self.enter(Phase::Retreat);
                }
                (target, math::yaw_of(&v.rot), open)
            }
            Phase::Retreat => {
                let target = [v.eef[0], v.eef[1], (v.eef[2] + 0.1).min(self.carry_z.max(1.0) + 0.1)];
                (target, math::yaw_of(&v.rot), open)
            }
        }
    }

    /// Where the gripper should go so the object ends over its goal, and the gripper yaw.
    fn placement(&self, v: &View) -> (Vec3, f64) {
        match self.task {
            TaskKind::Can => {
                let c = can_drop_point();
                // Carry the can so that its centre (not the gripper) ends over the target.
                let shift = math::sub(c, v.obj);
                ([v.eef[0] + shift[0], v.eef[1] + shift[1], 0.0], self.grasp_yaw)
            }
            TaskKind::Square => {
                let shift = math::sub(square::PEG_POS, v.obj);
                // Turn the nut's square onto the peg's: the smallest turn to a multiple of π/2.
                let residual = math::wrap_angle(v.obj_yaw - self.place_yaw);
                let yaw = math::yaw_of(&v.rot) - residual;
                ([v.eef[0] + shift[0], v.eef[1] + shift[1], 0.0], yaw)
            }
            TaskKind::Lift => (v.eef, self.grasp_yaw),
        }
    }

    fn aligned(&self, v: &View, goal_xy: Vec3) -> bool {
        match self.task {
            TaskKind::Can => {
                let c = can_drop_point();
                (v.obj[0] - c[0]).hypot(v.obj[1] - c[1]) < 0.02
            }
            TaskKind::Square => {
                let residual = math::wrap_angle(v.obj_yaw - self.place_yaw);
                (v.obj[0] - square::PEG_POS[0]).hypot(v.obj[1] - square::PEG_POS[1]) < 0.003 && residual.abs() < 0.04
            }
            TaskKind::Lift => (v.eef[0] - goal_xy[0]).hypot(v.eef[1] - goal_xy[1]) < 0.01,
        }
    }

    /// The object fell out of the gripper while carrying.
    fn dropped(&self, v: &View) -> bool {
        math::norm(math::sub(self.grasp_point(v), v.eef)) > 0.08
    }
}
