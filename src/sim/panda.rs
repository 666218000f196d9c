//! The Franka Emika Panda as our own MJCF from primitive geometry: the URDF joint origins, joint
//! and torque limits, robosuite's link inertials, joint damping, armature and friction loss,
//! capsules that both show and collide (arm links collide with the scene, not with each other),
//! torque actuators on the seven joints and a two-finger parallel gripper (two slide joints
//! driven by one shared command). A second arm is the same generator with another prefix
//! (`robot1_`) and base pose.
//!
//! Also the reference forward kinematics straight from the joint table, used by the tests to
//! check the MJCF that MuJoCo compiles.

use super::math::{self, Mat3, Quat, Vec3};
use std::f64::consts::{FRAC_PI_2, FRAC_PI_4, PI};

/// URDF joint origins `(xyz, rpy)` of joints 1..7 and of the hand mount, each relative to the
/// previous link; every joint axis is the local z axis. The hand sits 0.1065 m beyond joint 7
/// as robosuite's `right_hand` body does (`robots/panda/robot.xml`; the URDF's flange is at
/// 0.107).
pub const JOINT_ORIGINS: [(Vec3, Vec3); 8] = [
    ([0.0, 0.0, 0.333], [0.0, 0.0, 0.0]),
    ([0.0, 0.0, 0.0], [-FRAC_PI_2, 0.0, 0.0]),
    ([0.0, -0.316, 0.0], [FRAC_PI_2, 0.0, 0.0]),
    ([0.0825, 0.0, 0.0], [FRAC_PI_2, 0.0, 0.0]),
    ([-0.0825, 0.384, 0.0], [-FRAC_PI_2, 0.0, 0.0]),
    ([0.0, 0.0, 0.0], [FRAC_PI_2, 0.0, 0.0]),
    ([0.088, 0.0, 0.0], [FRAC_PI_2, 0.0, 0.0]),
    ([0.0, 0.0, 0.1065], [0.0, 0.0, 0.0]),
];

/// Joint position limits (rad).
pub const JOINT_LIMITS: [(f64, f64); 7] = [
    (-2.8973, 2.8973),
    (-1.7628, 1.7628),
    (-2.8973, 2.8973),
    (-3.0718, -0.0698),
    (-2.8973, 2.8973),
    (-0.0175, 3.7525),
    (-2.8973, 2.8973),
];

/// Joint torque limits (N m), robosuite's `robots/panda/robot.xml`: ±80 on joints 1–5, ±12 on 6–7.
pub const TORQUE_LIMITS: [f64; 7] = [80.0, 80.0, 80.0, 80.0, 80.0, 12.0, 12.0];

/// Joint damping (N m s/rad), robosuite's `robot.xml`: 0.1 on joints 1–5, 0.01 on 6–7.
pub const JOINT_DAMPING: [f64; 7] = [0.1, 0.1, 0.1, 0.1, 0.1, 0.01, 0.01];

/// Joint friction loss (N m), robosuite's `RobotModel` default.
pub const JOINT_FRICTIONLOSS: f64 = 0.1;

/// Reflected rotor inertia of joint `j` (0-based, kg m²): robosuite's `RobotModel` default
/// `5 / (j + 1)`.
pub fn joint_armature(j: usize) -> f64 {
    5.0 / (j as f64 + 1.0)
}

/// Tool centre point beyond the hand mount along its z axis (m): robosuite's `grip_site`, 0.097 m
/// out in its Panda gripper (`grippers/panda_gripper.xml`), 0.2035 m from joint 7.
pub const TCP_OFFSET: f64 = 0.097;

/// Where the finger bodies start along the hand's z axis (m), robosuite's `leftfinger` /
/// `rightfinger`.
const FINGER_MOUNT: f64 = 0.0524;

/// Where the pads' centres lie along the hand's z axis (m): robosuite's fingertip boxes, 3.6 mm
/// short of the grip site.
pub const PAD_CENTRE: f64 = 0.0934;

/// Hand rotation about the flange z axis (the Panda hand is mounted at −45°).
pub const HAND_YAW: f64 = -FRAC_PI_4;

/// Finger travel per finger (m): 0 closed, 0.04 fully open.
pub const FINGER_TRAVEL: f64 = 0.04;

/// Finger position at reset (m): robosuite starts its Panda gripper half open.
pub const FINGER_INIT_QPOS: f64 = 0.020833;

/// robosuite's Panda home pose, the null-space target of the controller.
pub const HOME_QPOS: [f64; 7] = [0.0, PI / 16.0, 0.0, -PI / 2.0 - PI / 3.0, 0.0, PI - 0.2, PI / 4.0];

/// Inertials of links 1..7 and the hand, robosuite's `robots/panda/robot.xml`: centre of mass
/// (link frame), mass (kg) and a diagonal inertia of equal entries (kg m²).
const LINK_INERTIALS: [(Vec3, f64, f64); 8] = [
    ([0.0, 0.0, -0.07], 3.0, 0.3),
    ([0.0, -0.1, 0.0], 3.0, 0.3),
    ([0.04, 0.0, -0.05], 2.0, 0.2),
    ([-0.04, 0.05, 0.0], 2.0, 0.2),
    ([0.0, 0.0, -0.15], 2.0, 0.2),
    ([0.06, 0.0, 0.0], 1.5, 0.1),
    ([0.0, 0.0, 0.08], 0.5, 0.05),
    ([0.0, 0.0, 0.0], 0.5, 0.05),
];

/// robosuite's Panda gripper body's inertial (`right_gripper` in `panda_gripper.xml`, a frame
/// turned −90° about the hand's z): centre of mass, mass (kg), diagonal inertia (kg m²).
const GRIPPER_INERTIAL: (Vec3, f64, Vec3) = ([0.0, 0.0, 0.17], 0.3, [0.09, 0.07, 0.05]);

/// Where an arm stands and what its names start with.
#[derive(Debug, Clone, PartialEq)]
pub struct ArmMount {
    /// `robot0_`, `robot1_`, ...
    pub prefix: String,
    /// World position of `<prefix>base` (link0).
    pub base_pos: Vec3,
    /// Rotation of the base about world z (rad).
    pub base_yaw: f64,
}

impl ArmMount {
    pub fn new(index: usize, base_pos: Vec3, base_yaw: f64) -> Self {
        Self { prefix: format!("robot{index}_"), base_pos, base_yaw }
    }
}

fn fmt_v(v: Vec3) -> String {
    format!("{:.9} {:.9} {:.9}", v[0], v[1], v[2])
}

fn fmt_q(q: Quat) -> String {
    format!("{:.12} {:.12} {:.12} {:.12}", q[0], q[1], q[2], q[3])
}

/// Capsule geometry (from, to, radius) of links 0..7 in their own frames: the visual shape and
/// the collision shape (robosuite's every link collides).
fn link_shape(link: usize) -> (Vec3, Vec3, f64) {
    match link {
        0 => ([0.0, 0.0, 0.05], [0.0, 0.0, 0.28], 0.07),
        1 => ([0.0, 0.0, -0.27], [0.0, 0.0, -0.05], 0.065),
        2 => ([0.0, 0.0, 0.0], [0.0, -0.26, 0.0], 0.065),
        3 => ([0.0, 0.0, -0.15], [0.0, 0.0, -0.03], 0.06),
        4 => ([0.0, 0.0, 0.0], [-0.08, 0.1, 0.0], 0.06),
        5 => ([0.0, 0.0, -0.25], [0.0, 0.06, -0.05], 0.06),
        6 => ([0.0, 0.0, -0.02], [0.08, 0.0, 0.0], 0.055),
        _ => ([0.0, 0.0, 0.0], [0.0, 0.0, 0.08], 0.05),
    }
}

/// The collision bits of arm `index` of a scene with `arms` arms, as `contype` / `conaffinity`
/// attributes: none with one arm (the classes' `contype 2`, `conaffinity 1`: the arm touches
/// everything of `contype 1`, the table, fixtures and objects, and never itself). With several,
/// arm `i` has its own `contype` bit `2 << i` and its `conaffinity` has bit 1 and every other
/// arm's bit, so arms collide with each other as robosuite's do, and still not with themselves:
/// our link capsules overlap near the joints, where robosuite's meshes do not (its every geom
/// has `contype` = `conaffinity` = 1).
fn collision_bits(index: usize, arms: usize) -> String {
    if arms <= 1 {
        return String::new();
    }
    let own = 2u32 << index;
    let others = (0..arms).filter(|&i| i != index).fold(0, |m, i| m | (2u32 << i));
    format!(" contype=\"{own}\" conaffinity=\"{}\"", 1 | others)
}

/// The `<body>` tree of arm `index` of a scene of `arms` Pandas with grippers, to be placed
/// inside `<worldbody>`.
pub fn arm_body_xml(mount: &ArmMount, index: usize, arms: usize) -> String {
    let p = &mount.prefix;
    let bits = collision_bits(index, arms);
    let mut xml = String::new();
    let base_q = math::quat_from_axis_angle([0.0, 0.0, 1.0], mount.base_yaw);
    xml.push_str(&format!("<body name=\"{p}base\" pos=\"{}\" quat=\"{}\">\n", fmt_v(mount.base_pos), fmt_q(base_q)));
    let (a, b, r) = link_shape(0);
    xml.push_str(&format!(
        "<geom class=\"panda_link\" type=\"capsule\" fromto=\"{} {}\" size=\"{r}\"{bits}/>\n",
        fmt_v(a),
        fmt_v(b)
    ));
    // A pedestal under the base (visual), like robosuite's mount.
    xml.push_str(&format!(
        "<geom class=\"panda_visual\" type=\"cylinder\" pos=\"0 0 {:.4}\" size=\"0.09 {:.4}\" rgba=\"0.3 0.3 0.3 1\"/>\n",
        -mount.base_pos[2] / 2.0,
        mount.base_pos[2] / 2.0
    ));
    for (j, (xyz, rpy)) in JOINT_ORIGINS.iter().take(7).enumerate() {
        let link = j + 1;
        let q = math::quat_from_rpy(rpy[0], rpy[1], rpy[2]);
        let (a, b, r) = link_shape(link);
        let (com, mass, inertia) = LINK_INERTIALS[j];
        let (lo, hi) = JOINT_LIMITS[j];
        let (damping, armature) = (JOINT_DAMPING[j], joint_armature(j));
        xml.push_str(&format!(
            "<body name=\"{p}link{link}\" pos=\"{}\" quat=\"{}\">\n\
             <inertial pos=\"{}\" mass=\"{mass}\" diaginertia=\"{inertia} {inertia} {inertia}\"/>\n\
             <joint name=\"{p}joint{link}\" class=\"panda_joint\" range=\"{lo} {hi}\" damping=\"{damping}\" \
             armature=\"{armature:.6}\" frictionloss=\"{JOINT_FRICTIONLOSS}\"/>\n\
             <geom class=\"panda_link\" type=\"capsule\" fromto=\"{} {}\" size=\"{r}\"{bits}/>\n",
            fmt_v(*xyz),
            fmt_q(q),
            fmt_v(com),
            fmt_v(a),
            fmt_v(b),
        ));
    }
    // The hand (robosuite's `right_hand`, fixed to link 7) carrying the gripper.
    let (flange, _) = JOINT_ORIGINS[7];
    let hand_q = math::quat_from_axis_angle([0.0, 0.0, 1.0], HAND_YAW);
    let hand_i = LINK_INERTIALS[7].2;
    let gripper_q = math::quat_from_axis_angle([0.0, 0.0, 1.0], -FRAC_PI_2);
    let (g_pos, g_mass, g_inertia) = GRIPPER_INERTIAL;
    xml.push_str(&format!(
        "<body name=\"{p}hand\" pos=\"{}\" quat=\"{}\">\n\
         <inertial pos=\"{}\" mass=\"{}\" diaginertia=\"{hand_i} {hand_i} {hand_i}\"/>\n\
         <geom class=\"panda_collision\" type=\"box\" pos=\"0 0 0.03\" size=\"0.025 0.095 0.028\"{bits}/>\n\
         <geom class=\"panda_collision\" type=\"cylinder\" pos=\"0 0 0.004\" size=\"0.045 0.004\"{bits}/>\n\
         <site name=\"{p}ee\" pos=\"0 0 {TCP_OFFSET}\" size=\"0.005\" rgba=\"1 0 0 0.5\" group=\"3\"/>\n\
         <camera name=\"{p}eye_in_hand\" pos=\"0.05 0 0.0\" quat=\"0 0.7071068 0.7071068 0\" fovy=\"75\"/>\n\
         <body name=\"{p}gripper\" quat=\"{}\">\n\
         <inertial pos=\"{}\" quat=\"0.707107 0.707107 0 0\" mass=\"{g_mass}\" diaginertia=\"{}\"/>\n\
         </body>\n",
        fmt_v(flange),
        fmt_q(hand_q),
        fmt_v(LINK_INERTIALS[7].0),
        LINK_INERTIALS[7].1,
        fmt_q(gripper_q),
        fmt_v(g_pos),
        fmt_v(g_inertia),
    ));
    for (finger, sign) in [(1, 1.0), (2, -1.0)] {
        let range = if sign > 0.0 { format!("0 {FINGER_TRAVEL}") } else { format!("-{FINGER_TRAVEL} 0") };
        // The finger's inner pad face sits at y = q: pads meet at q = 0. Finger and fingertip
        // inertials, pads 16 × 16 mm and overdamped slides (damping 100, armature 1, friction
        // loss 1) as robosuite's `panda_gripper.xml`; the fingers' large rotational inertia is
        // most of what the wrist turns besides its armature.
        xml.push_str(&format!(
            "<body name=\"{p}finger{finger}\" pos=\"0 0 {FINGER_MOUNT}\">\n\
             <inertial pos=\"0 0 0.05\" mass=\"0.1\" diaginertia=\"0.01 0.01 0.005\"/>\n\
             <joint name=\"{p}finger_joint{finger}\" type=\"slide\" axis=\"0 1 0\" range=\"{range}\" \
             damping=\"100\" armature=\"1\" frictionloss=\"1\"/>\n\
             <geom class=\"panda_collision\" type=\"box\" pos=\"0 {:.4} 0.022\" size=\"0.012 0.008 0.022\"{bits}/>\n\
             <geom name=\"{p}finger{finger}_pad\" class=\"panda_pad\" type=\"box\" pos=\"0 {:.4} {:.4}\" \
             size=\"0.008 0.004 0.008\"{bits}/>\n\
             <body name=\"{p}finger{finger}_tip\" pos=\"0 {:.4} 0.056\">\n\
             <inertial pos=\"0 0 0\" mass=\"0.01\" diaginertia=\"0.01 0.01 0.01\"/>\n\
             </body>\n\
             </body>\n",
            sign * 0.0155,
            sign * 0.004,
            PAD_CENTRE - FINGER_MOUNT,
            sign * 0.0085,
        ));
    }
    xml.push_str("</body>\n"); // hand
    for _ in 0..7 {
        xml.push_str("</body>\n");
    }
    xml.push_str("</body>\n"); // base
    xml
}

/// `<default>` classes used by the arm; goes inside `<default>`.
pub const DEFAULT_CLASSES: &str = r#"
<default class="panda_joint">
  <joint type="hinge" axis="0 0 1" limited="true"/>
</default>
<default class="panda_visual">
  <geom contype="0" conaffinity="0" group="1" rgba="0.92 0.92 0.95 1" mass="0"/>
</default>
<default class="panda_link">
  <geom contype="2" conaffinity="1" group="0" condim="3" rgba="0.92 0.92 0.95 1" mass="0" friction="1 0.005 0.0001"/>
</default>
<default class="panda_collision">
  <geom contype="2" conaffinity="1" group="0" condim="3" rgba="0.25 0.25 0.25 1" mass="0" friction="1 0.005 0.0001"/>
</default>
<default class="panda_pad">
  <geom contype="2" conaffinity="1" group="0" condim="4" rgba="0.1 0.1 0.1 1" mass="0"
        friction="2 0.05 0.0001" priority="1"/>
</default>
"#;

/// The `<actuator>` entries of one arm: joint torque motors and the two finger position servos.
pub fn actuator_xml(mount: &ArmMount) -> String {
    let p = &mount.prefix;
    let mut xml = String::new();
    for (j, limit) in TORQUE_LIMITS.iter().enumerate() {
        let joint = j + 1;
        xml.push_str(&format!(
            "<motor name=\"{p}torque{joint}\" joint=\"{p}joint{joint}\" ctrllimited=\"true\" \
             ctrlrange=\"-{limit} {limit}\"/>\n"
        ));
    }
    for (finger, range) in [(1, format!("0 {FINGER_TRAVEL}")), (2, format!("-{FINGER_TRAVEL} 0"))] {
        xml.push_str(&format!(
            "<position name=\"{p}gripper_finger{finger}\" joint=\"{p}finger_joint{finger}\" kp=\"1000\" \
             ctrllimited=\"true\" ctrlrange=\"{range}\" forcelimited=\"true\" forcerange=\"-20 20\"/>\n"
        ));
    }
    xml
}

/// Reference forward kinematics from the joint table: the world pose of the tool centre point
/// (position, rotation) for joint angles `q`, the hand's −45° mount included.
pub fn reference_tcp(mount: &ArmMount, q: &[f64; 7]) -> (Vec3, Mat3) {
    let mut pos = mount.base_pos;
    let mut rot = math::quat_to_mat(math::quat_from_axis_angle([0.0, 0.0, 1.0], mount.base_yaw));
    for (j, (xyz, rpy)) in JOINT_ORIGINS.iter().enumerate() {
        pos = math::add(pos, math::mat_vec(&rot, *xyz));
        rot = math::mat_mul(&rot, &math::quat_to_mat(math::quat_from_rpy(rpy[0], rpy[1], rpy[2])));
        if j < 7 {
            rot = math::mat_mul(&rot, &math::quat_to_mat(math::quat_from_axis_angle([0.0, 0.0, 1.0], q[j])));
        }
    }
    rot = math::mat_mul(&rot, &math::quat_to_mat(math::quat_from_axis_angle([0.0, 0.0, 1.0], HAND_YAW)));
    pos = math::add(pos, math::mat_vec(&rot, [0.0, 0.0, TCP_OFFSET]));
    (pos, rot)
}
