//! Transport (robosuite `TwoArmTransport`, robomimic's Transport): two Pandas facing each other
//! across two tables move a hammer from a lidded start bin into a target bin and a piece of
//! trash from the target bin into a trash bin. Geometry from robosuite's
//! `two_arm_transport.py`, `objects/group/transport.py`, `objects/composite/{bin,lid,hammer}.py`:
//!
//! - two tables 0.8 × 0.3 × 0.05 m, tops at 0.8 m, centred at y = ∓0.45;
//! - robot0 at (0, −0.81, 0.912) turned +π/2 about z, robot1 at (0, +0.81, 0.912) turned −π/2
//!   ("opposed"): each faces the other's table;
//! - three free bins 0.3 × 0.3 × 0.15 m with 0.01 m walls and density 10000: the start bin on
//!   table 0 at x = +0.2, the target bin on table 1 at x = −0.2, the trash bin on table 1 at
//!   x = +0.2, each within ±5 mm;
//! - the lid, 0.3 × 0.3 × 0.01 m (density 250) with a 0.02 × 0.08 × 0.03 m handle (density 500),
//!   resting on the start bin;
//! - the hammer (payload): a 0.03 × 0.03 × 0.2 m box handle (density 150, friction 4) and a head
//!   of half-size h drawn from U[0.015, 0.018] per episode (robosuite redraws it at every hard
//!   reset), made of a box, a neck and a face cylinder and a claw (density 225); it lies flat in
//!   the start bin, its handle at a yaw of ±(π/2 ± π/6), the head toward either arm
//!   ([`hammer_rest_quat`]);
//! - the trash, a 4 cm cube (density 1000), in the target bin with a yaw of ±0.3π.
//!
//! Success (`TransportGroup`): a hammer geom touches the target bin's base and a trash geom
//! touches the trash bin's base. The `object` vector (41-D, robosuite's order): payload pos (3),
//! payload quat (4), trash pos, trash quat, lid handle pos, lid handle quat, target bin pos (its
//! base geom), trash bin pos, `payload_in_target_bin`, `trash_in_trash_bin` (0/1), then
//! `gripper0_to_payload`, `gripper0_to_lid_handle`, `gripper1_to_payload`, `gripper1_to_trash`
//! (object − eef, world frame). Quaternions are `[x, y, z, w]`: the bodies' MuJoCo quaternions
//! and, for the handle geom, its orientation converted from the rotation matrix.

use std::f64::consts::{FRAC_PI_2, FRAC_PI_6, PI};

use super::FreeObject;
use crate::sim::demo::{Hand, Profile, Skill, nearest_symmetric, obs_rot, obs_vec3};
use crate::sim::env::{ArmState, Task};
use crate::sim::math::{self, Quat, Vec3};
use crate::sim::mj::{MjError, Model, Obj, Sim};
use crate::sim::panda::ArmMount;
use crate::sim::rng::Rng;

pub const TABLE_TOP: f64 = 0.8;
/// Full extents of each table.
pub const TABLE_SIZE: Vec3 = [0.8, 0.3, 0.05];
/// Table centres' y (table 0 in front of robot0, table 1 in front of robot1).
pub const TABLE_Y: [f64; 2] = [-0.45, 0.45];
/// Where the arms' bases stand and how they are turned (robosuite's "opposed" configuration).
pub const ARM_BASES: [(Vec3, f64); 2] = [([0.0, -0.81, 0.912], FRAC_PI_2), ([0.0, 0.81, 0.912], -FRAC_PI_2)];
/// Full extents of a bin and its wall thickness.
pub const BIN_SIZE: Vec3 = [0.3, 0.3, 0.15];
pub const BIN_WALL: f64 = 0.01;
pub const BIN_DENSITY: f64 = 10000.0;
/// Lid plate thickness and handle full extents (thickness, length, height).
pub const LID_THICKNESS: f64 = 0.01;
pub const HANDLE_SIZE: Vec3 = [0.02, 0.08, 0.03];
pub const LID_DENSITY: f64 = 250.0;
/// Hammer handle half-width and length, density and friction; the head is 1.5× as dense.
pub const HAMMER_HANDLE_HALF: f64 = 0.015;
pub const HAMMER_HANDLE_LENGTH: f64 = 0.2;
pub const HAMMER_DENSITY: f64 = 150.0;
pub const HAMMER_FRICTION: f64 = 4.0;
pub const HEAD_DENSITY_RATIO: f64 = 1.5;
/// The head's half-size is drawn from U[handle half-width, 1.2 × handle half-width].
pub const HEAD_HALF_RANGE: (f64, f64) = (HAMMER_HANDLE_HALF, 1.2 * HAMMER_HANDLE_HALF);
pub const TRASH_HALF: f64 = 0.02;
/// Bin centres' x on their tables (start bin on table 0; target and trash bins on table 1).
pub const START_BIN_X: f64 = 0.2;
pub const TARGET_BIN_X: f64 = -0.2;
pub const TRASH_BIN_X: f64 = 0.2;
/// robosuite's placement tolerance for the bins (m).
pub const BIN_TOLERANCE: f64 = 0.005;

/// The hammer's geoms in robosuite's order: handle, head, neck, face, claw.
const HAMMER_PARTS: [&str; 5] = ["payload_handle", "payload_head", "payload_neck", "payload_face", "payload_claw"];

/// One solid part of the hammer in the hammer's frame: shape, half-sizes (box) or radius and
/// half-length (cylinder along x), centre, density.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Part {
    Box {
        half: Vec3,
        pos: Vec3,
        density: f64,
    },
    /// A cylinder whose axis is the hammer's x axis.
    CylinderX {
        radius: f64,
        half_length: f64,
        pos: Vec3,
        density: f64,
    },
}

impl Part {
    fn pos(&self) -> Vec3 {
        match *self {
            Part::Box { pos, .. } | Part::CylinderX { pos, .. } => pos,
        }
    }

    /// Mass and the diagonal of the inertia about the part's centre in the hammer's frame (every
    /// part's principal axes are the hammer's: the claw is turned 45° about y but has equal x and
    /// z extents).
    fn mass_inertia(&self) -> (f64, Vec3) {
        match *self {
            Part::Box { half: [a, b, c], density, .. } => {
                let m = density * 8.0 * a * b * c;
                (m, [m / 3.0 * (b * b + c * c), m / 3.0 * (a * a + c * c), m / 3.0 * (a * a + b * b)])
            }
            Part::CylinderX { radius: r, half_length: l, density, .. } => {
                let m = density * PI * r * r * 2.0 * l;
                let side = m * (3.0 * r * r + 4.0 * l * l) / 12.0;
                (m, [m * r * r / 2.0, side, side])
            }
        }
    }

    /// The MuJoCo geom size parameters.
    fn size(&self) -> Vec3 {
        match *self {
            Part::Box { half, .. } => half,
            Part::CylinderX { radius, half_length, .. } => [radius, half_length, 0.0],
        }
    }
}

/// The hammer's five parts for head half-size `h` (robosuite's `HammerObject`), in
/// [`HAMMER_PARTS`] order.
pub fn hammer_parts(h: f64) -> [Part; 5] {
    let r = HAMMER_HANDLE_HALF;
    let z = HAMMER_HANDLE_LENGTH / 2.0 + h;
    let head = HAMMER_DENSITY * HEAD_DENSITY_RATIO;
    [
        Part::Box { half: [r, r, HAMMER_HANDLE_LENGTH / 2.0], pos: [0.0; 3], density: HAMMER_DENSITY },
        Part::Box { half: [2.0 * h, h, h], pos: [0.0, 0.0, z], density: head },
        Part::CylinderX { radius: 0.8 * h, half_length: 0.2 * h, pos: [2.2 * h, 0.0, z], density: head },
        Part::CylinderX { radius: h, half_length: 0.4 * h, pos: [2.8 * h, 0.0, z], density: head },
        Part::Box { half: [0.7072 * h, 0.95 * h, 0.7072 * h], pos: [-2.0 * h, 0.0, z], density: head },
    ]
}

/// The hammer body's inertial for head half-size `h`: mass, centre of mass, principal axes
/// (`[w, x, y, z]`, a turn about y: every part lies in the x–z plane) and principal moments,
/// as MuJoCo computes them from the geoms.
pub fn hammer_inertial(h: f64) -> (f64, Vec3, Quat, Vec3) {
    let parts = hammer_parts(h);
    let masses: Vec<(f64, Vec3)> = parts.iter().map(Part::mass_inertia).collect();
    let mass: f64 = masses.iter().map(|(m, _)| m).sum();
    let com: Vec3 =
        std::array::from_fn(|k| parts.iter().zip(&masses).map(|(p, (m, _))| m * p.pos()[k]).sum::<f64>() / mass);
    let (mut ixx, mut iyy, mut izz, mut ixz) = (0.0, 0.0, 0.0, 0.0);
    for (part, (m, i)) in parts.iter().zip(&masses) {
        let d = math::sub(part.pos(), com);
        ixx += i[0] + m * (d[1] * d[1] + d[2] * d[2]);
        iyy += i[1] + m * (d[0] * d[0] + d[2] * d[2]);
        izz += i[2] + m * (d[0] * d[0] + d[1] * d[1]);
        ixz -= m * d[0] * d[2];
    }
    // Principal axes: the frame R_y(θ) whose first and third axes diagonalise the x–z block.
    let theta = 0.5 * (-2.0 * ixz).atan2(ixx - izz);
    let (s, c) = theta.sin_cos();
    let e1 = [c, -s];
    let e3 = [s, c];
    let quad = |e: [f64; 2]| e[0] * e[0] * ixx + 2.0 * e[0] * e[1] * ixz + e[1] * e[1] * izz;
    let iquat = math::quat_from_axis_angle([0.0, 1.0, 0.0], theta);
    (mass, com, iquat, [quad(e1), iyy, quad(e3)])
}

/// A bin's body XML: base and four walls, robosuite's `Bin`.
fn bin_xml(name: &str, pos: Vec3, rgba: &str) -> String {
    let [sx, sy, sz] = BIN_SIZE;
    let t = BIN_WALL;
    let mut xml = format!(
        "<body name=\"{name}\" pos=\"{} {} {}\">\n<freejoint name=\"{name}_joint\"/>\n\
         <geom name=\"{name}_base\" type=\"box\" pos=\"0 0 {}\" size=\"{} {} {}\" density=\"{BIN_DENSITY}\" \
         friction=\"1 0.005 0.0001\" rgba=\"{rgba}\"/>\n",
        pos[0],
        pos[1],
        pos[2],
        -(sz - t) / 2.0,
        (sx - t) / 2.0,
        (sy - t) / 2.0,
        t / 2.0
    );
    for (i, (x, y, hx, hy)) in [
        (0.0, -(sy - t) / 2.0, sx / 2.0, t / 2.0),
        (-(sx - t) / 2.0, 0.0, t / 2.0, sy / 2.0),
        (0.0, (sy - t) / 2.0, sx / 2.0, t / 2.0),
        ((sx - t) / 2.0, 0.0, t / 2.0, sy / 2.0),
    ]
    .into_iter()
    .enumerate()
    {
        xml.push_str(&format!(
            "<geom name=\"{name}_wall{i}\" type=\"box\" pos=\"{x} {y} 0\" size=\"{hx} {hy} {}\" density=\"{BIN_DENSITY}\" \
             friction=\"1 0.005 0.0001\" rgba=\"1 1 1 0.3\"/>\n",
            sz / 2.0
        ));
    }
    xml.push_str("</body>\n");
    xml
}

/// The lid's body XML: plate and handle, robosuite's `Lid` (its body centre is the middle of the
/// plate-plus-handle height).
fn lid_xml(pos: Vec3) -> String {
    let full = LID_THICKNESS + HANDLE_SIZE[2];
    format!(
        "<body name=\"lid\" pos=\"{} {} {}\">\n<freejoint name=\"lid_joint\"/>\n\
         <geom name=\"lid_plate\" type=\"box\" pos=\"0 0 {}\" size=\"{} {} {}\" density=\"{LID_DENSITY}\" rgba=\"0.6 0.4 0.2 1\"/>\n\
         <geom name=\"lid_handle\" type=\"box\" pos=\"0 0 {}\" size=\"{} {} {}\" density=\"{}\" rgba=\"0.3 0.2 0.1 1\"/>\n\
         </body>\n",
        pos[0],
        pos[1],
        pos[2],
        (-full + LID_THICKNESS) / 2.0,
        BIN_SIZE[0] / 2.0,
        BIN_SIZE[1] / 2.0,
        LID_THICKNESS / 2.0,
        (full - HANDLE_SIZE[2]) / 2.0,
        HANDLE_SIZE[0] / 2.0,
        HANDLE_SIZE[1] / 2.0,
        HANDLE_SIZE[2] / 2.0,
        2.0 * LID_DENSITY,
    )
}

/// The hammer's body XML, compiled with the largest head so that the compiled bounding volumes
/// cover every drawn head.
fn hammer_xml(pos: Vec3) -> String {
    let mut xml = format!(
        "<body name=\"payload\" pos=\"{} {} {}\">\n<freejoint name=\"payload_joint\"/>\n",
        pos[0], pos[1], pos[2]
    );
    let rotations = [
        "1 0 0 0",
        "1 0 0 0",
        "0.707106781 0 0.707106781 0",
        "0.707106781 0 0.707106781 0",
        "0.923879533 0 0.382683432 0",
    ];
    let colours = ["0.6 0.3 0.1 1", "0.3 0.8 0.8 1", "0.2 0.3 0.9 1", "0.2 0.3 0.9 1", "0.2 0.8 0.2 1"];
    for (i, part) in hammer_parts(HEAD_HALF_RANGE.1).iter().enumerate() {
        let (kind, density) = match part {
            Part::Box { density, .. } => ("box", density),
            Part::CylinderX { density, .. } => ("cylinder", density),
        };
        let size = part.size();
        let size = if kind == "box" {
            format!("{} {} {}", size[0], size[1], size[2])
        } else {
            format!("{} {}", size[0], size[1])
        };
        let friction = if i == 0 { format!("{HAMMER_FRICTION} 0.005 0.0001") } else { "1 0.005 0.0001".to_string() };
        let p = part.pos();
        xml.push_str(&format!(
            "<geom name=\"{}\" type=\"{kind}\" pos=\"{} {} {}\" quat=\"{}\" size=\"{size}\" density=\"{density}\" \
             friction=\"{friction}\" rgba=\"{}\"/>\n",
            HAMMER_PARTS[i], p[0], p[1], p[2], rotations[i], colours[i]
        ));
    }
    xml.push_str("</body>\n");
    xml
}

/// robosuite's fixed cameras of the task: `agentview` and each arm's shoulder camera.
fn cameras_xml() -> String {
    "<camera name=\"agentview\" mode=\"fixed\" pos=\"0.8894 0 1.7384\" quat=\"0.6531 0.2710 0.2710 0.6531\"/>\n\
     <camera name=\"shouldercamera0\" mode=\"fixed\" pos=\"0.4430 -1.0697 1.3640\" quat=\"0.8041 0.5532 0.1129 0.1864\"/>\n\
     <camera name=\"shouldercamera1\" mode=\"fixed\" pos=\"-0.4090 0.9614 1.3084\" quat=\"0.1548 0.1208 -0.5477 -0.8133\"/>\n"
        .to_string()
}

/// The hammer's orientation at reset (`[w, x, y, z]`), as robosuite's placement produces it:
/// lying flat, its handle horizontal at yaw `turn` (head toward robot1, +y) or `−turn` (head
/// toward robot0), the head's thin side vertical. robosuite's sampler draws `turn` as a rotation
/// about y and composes it with the hammer's `init_quat` (one of two, at random), but its
/// quaternion is w-first where the product expects x-first, so what MuJoCo receives is this yaw
/// of a flat hammer, not a tilt: a hammer tilted by up to π/6 would start with its head 6 cm deep
/// in the bin's floor.
pub fn hammer_rest_quat(turn: f64, head_toward_robot1: bool) -> Quat {
    // The hammer's z (handle, toward the head) to world x, its x (head's long side) to y, its y
    // (head's thin side) to z: a 120° turn about (1, 1, 1).
    let flat = [0.5, 0.5, 0.5, 0.5];
    let z = [0.0, 0.0, 1.0];
    if head_toward_robot1 {
        math::quat_mul(math::quat_from_axis_angle(z, turn), flat)
    } else {
        // The other `init_quat`: the same hammer turned over about world x first.
        let over = math::quat_mul(math::quat_from_axis_angle([1.0, 0.0, 0.0], PI), flat);
        math::quat_mul(math::quat_from_axis_angle(z, -turn), over)
    }
}

/// The success check from its two contact flags.
pub fn transport_success(payload_in_target_bin: bool, trash_in_trash_bin: bool) -> bool {
    payload_in_target_bin && trash_in_trash_bin
}

#[derive(Debug, Default)]
pub struct Transport {
    payload: FreeObject,
    trash: FreeObject,
    lid: FreeObject,
    bins: [FreeObject; 3],
    /// Geom ids: the hammer's parts, the trash, the lid handle, the target and trash bins' bases.
    payload_geoms: [usize; 5],
    trash_geom: usize,
    handle_geom: usize,
    target_base: usize,
    trash_base: usize,
}

/// Indices into [`Transport::bins`].
const START: usize = 0;
const TARGET: usize = 1;
const TRASH: usize = 2;
const BIN_NAMES: [&str; 3] = ["start_bin", "target_bin", "trash_bin"];

impl Transport {
    /// Whether a hammer geom touches the target bin's base.
    pub fn payload_in_target_bin(&self, sim: &Sim) -> bool {
        sim.any_contact(&self.payload_geoms, &[self.target_base])
    }

    /// Whether the trash touches the trash bin's base.
    pub fn trash_in_trash_bin(&self, sim: &Sim) -> bool {
        sim.any_contact(&[self.trash_geom], &[self.trash_base])
    }
}

impl Task for Transport {
    fn name(&self) -> &'static str {
        "transport"
    }

    fn horizon(&self) -> usize {
        700
    }

    fn arms(&self) -> Vec<ArmMount> {
        ARM_BASES.iter().enumerate().map(|(i, &(pos, yaw))| ArmMount::new(i, pos, yaw)).collect()
    }

    fn world_xml(&self) -> String {
        let mut xml = String::new();
        for (i, y) in TABLE_Y.iter().enumerate() {
            xml.push_str(&super::table_xml([0.0, *y, TABLE_TOP], TABLE_SIZE, "1 0.005 0.0001").replacen(
                "name=\"table",
                &format!("name=\"table{i}"),
                3,
            ));
        }
        xml.push_str(&cameras_xml());
        let z = TABLE_TOP + BIN_SIZE[2] / 2.0;
        xml.push_str(&bin_xml("start_bin", [START_BIN_X, TABLE_Y[0], z], "0.5 0.5 0.7 1"));
        xml.push_str(&bin_xml("target_bin", [TARGET_BIN_X, TABLE_Y[1], z], "0.5 0.7 0.5 1"));
        xml.push_str(&bin_xml("trash_bin", [TRASH_BIN_X, TABLE_Y[1], z], "0.7 0.5 0.5 1"));
        xml.push_str(&lid_xml([START_BIN_X, TABLE_Y[0], TABLE_TOP + BIN_SIZE[2] + 0.02]));
        xml.push_str(&hammer_xml([START_BIN_X, TABLE_Y[0], TABLE_TOP + 0.05]));
        xml.push_str(&format!(
            "<body name=\"trash\" pos=\"{} {} {}\">\n<freejoint name=\"trash_joint\"/>\n\
             <geom name=\"trash_geom\" type=\"box\" size=\"{TRASH_HALF} {TRASH_HALF} {TRASH_HALF}\" density=\"1000\" \
             friction=\"1 0.005 0.0001\" rgba=\"0.6 0.15 0.1 1\"/>\n</body>\n",
            TARGET_BIN_X,
            TABLE_Y[1],
            TABLE_TOP + BIN_WALL + TRASH_HALF
        ));
        xml
    }

    fn bind(&mut self, model: &Model) -> Result<(), MjError> {
        self.payload = FreeObject::resolve(model, "payload", "payload_joint")?;
        self.trash = FreeObject::resolve(model, "trash", "trash_joint")?;
        self.lid = FreeObject::resolve(model, "lid", "lid_joint")?;
        for (bin, name) in self.bins.iter_mut().zip(BIN_NAMES) {
            *bin = FreeObject::resolve(model, name, &format!("{name}_joint"))?;
        }
        for (id, name) in self.payload_geoms.iter_mut().zip(HAMMER_PARTS) {
            *id = model.id(Obj::Geom, name)?;
        }
        self.trash_geom = model.id(Obj::Geom, "trash_geom")?;
        self.handle_geom = model.id(Obj::Geom, "lid_handle")?;
        self.target_base = model.id(Obj::Geom, "target_bin_base")?;
        self.trash_base = model.id(Obj::Geom, "trash_bin_base")?;
        Ok(())
    }

    fn place_objects(&self, sim: &mut Sim, rng: &mut Rng) {
        // The hammer's head is redrawn (robosuite builds a new hammer at every hard reset).
        let h = rng.uniform(HEAD_HALF_RANGE.0, HEAD_HALF_RANGE.1);
        for (&geom, part) in self.payload_geoms.iter().zip(hammer_parts(h)) {
            sim.set_geom_size(geom, part.size());
            sim.set_geom_pos(geom, part.pos());
        }
        let (mass, com, iquat, inertia) = hammer_inertial(h);
        sim.set_body_inertial(self.payload.body, mass, com, iquat, inertia);

        // Bins: their x centre ± 5 mm, y on their table ± 5 mm, unrotated, resting on the table.
        let bin_z = TABLE_TOP + BIN_SIZE[2] / 2.0;
        let mut bin_pos = [[0.0; 3]; 3];
        for (k, (x, table)) in [(START_BIN_X, 0), (TARGET_BIN_X, 1), (TRASH_BIN_X, 1)].into_iter().enumerate() {
            bin_pos[k] = [
                x + rng.uniform(-BIN_TOLERANCE, BIN_TOLERANCE),
                TABLE_Y[table] + rng.uniform(-BIN_TOLERANCE, BIN_TOLERANCE),
                bin_z,
            ];
            self.bins[k].set_pose(sim, bin_pos[k], [1.0, 0.0, 0.0, 0.0]);
        }
        // The lid on the start bin: its centre half its height above the bin's rim.
        let lid_half = (LID_THICKNESS + HANDLE_SIZE[2]) / 2.0;
        let start = bin_pos[START];
        self.lid.set_pose(sim, [start[0], start[1], TABLE_TOP + lid_half + BIN_SIZE[2]], [1.0, 0.0, 0.0, 0.0]);
        // The hammer lying flat in the start bin, a handle half-width (and robosuite's 1 mm)
        // above the bin's floor: [`hammer_rest_quat`].
        let turn = rng.uniform(FRAC_PI_2 - FRAC_PI_6, FRAC_PI_2 + FRAC_PI_6);
        let head_toward_robot1 = rng.chance(0.5);
        let z = TABLE_TOP + HAMMER_HANDLE_HALF + BIN_WALL + 0.001;
        self.payload.set_pose(sim, [start[0], start[1], z], hammer_rest_quat(turn, head_toward_robot1));
        // The trash in the target bin, yaw ±0.3π.
        let yaw = rng.uniform(-0.3 * PI, 0.3 * PI);
        let target = bin_pos[TARGET];
        self.trash.set_pose(
            sim,
            [target[0], target[1], TABLE_TOP + TRASH_HALF + BIN_WALL],
            math::quat_from_axis_angle([0.0, 0.0, 1.0], yaw),
        );
    }

    fn object_obs(&self, sim: &Sim, arms: &[ArmState]) -> Vec<f64> {
        let payload = self.payload.pos(sim);
        let trash = self.trash.pos(sim);
        let handle = sim.geom_pos(self.handle_geom);
        let mut out = Vec::with_capacity(41);
        out.extend_from_slice(&payload);
        out.extend_from_slice(&math::quat_to_xyzw(self.payload.quat(sim)));
        out.extend_from_slice(&trash);
        out.extend_from_slice(&math::quat_to_xyzw(self.trash.quat(sim)));
        out.extend_from_slice(&handle);
        out.extend_from_slice(&math::quat_to_xyzw(math::mat_to_quat(&sim.geom_mat(self.handle_geom))));
        out.extend_from_slice(&sim.geom_pos(self.target_base));
        out.extend_from_slice(&sim.geom_pos(self.trash_base));
        out.push(f64::from(u8::from(self.payload_in_target_bin(sim))));
        out.push(f64::from(u8::from(self.trash_in_trash_bin(sim))));
        out.extend_from_slice(&math::sub(payload, arms[0].eef_pos));
        out.extend_from_slice(&math::sub(handle, arms[0].eef_pos));
        out.extend_from_slice(&math::sub(payload, arms[1].eef_pos));
        out.extend_from_slice(&math::sub(trash, arms[1].eef_pos));
        out
    }

    fn success(&self, sim: &Sim, _arms: &[ArmState]) -> bool {
        transport_success(self.payload_in_target_bin(sim), self.trash_in_trash_bin(sim))
    }
}

/// Bodies and geoms of the task by name, for tests and tools that arrange states.
impl Transport {
    pub fn payload(&self) -> FreeObject {
        self.payload
    }
    pub fn trash(&self) -> FreeObject {
        self.trash
    }
    pub fn lid(&self) -> FreeObject {
        self.lid
    }
    /// The start, target and trash bins.
    pub fn bins(&self) -> [FreeObject; 3] {
        self.bins
    }
    /// Target and trash bins (indices into [`bins`](Self::bins)).
    pub const TARGET: usize = TARGET;
    pub const TRASH: usize = TRASH;
}

/// What the Transport operator reads off one observation (world frame).
#[derive(Debug, Clone, Copy)]
struct Scene {
    eef: [Vec3; 2],
    rot: [math::Mat3; 2],
    payload: Vec3,
    /// The hammer's axis (its handle's length direction, toward the head).
    axis: Vec3,
    trash: Vec3,
    trash_yaw: f64,
    handle: Vec3,
    handle_yaw: f64,
    target_bin: Vec3,
    trash_bin: Vec3,
    payload_in_target_bin: bool,
}

impl Scene {
    fn of(obs: &crate::episode::Observation) -> Self {
        let o = &obs.low_dim["object"];
        let arm = |k: usize| {
            (obs_vec3(&obs.low_dim[&format!("robot{k}_eef_pos")]), obs_rot(&obs.low_dim[&format!("robot{k}_eef_quat")]))
        };
        let ((e0, r0), (e1, r1)) = (arm(0), arm(1));
        let payload_rot = obs_rot(&o[3..7]);
        Scene {
            eef: [e0, e1],
            rot: [r0, r1],
            payload: obs_vec3(&o[0..3]),
            axis: [payload_rot[2], payload_rot[5], payload_rot[8]],
            trash: obs_vec3(&o[7..10]),
            trash_yaw: math::yaw_of(&obs_rot(&o[10..14])),
            handle: obs_vec3(&o[14..17]),
            handle_yaw: math::yaw_of(&obs_rot(&o[17..21])),
            target_bin: obs_vec3(&o[21..24]),
            trash_bin: obs_vec3(&o[24..27]),
            payload_in_target_bin: o[27] > 0.5,
        }
    }
}

/// What an arm picks up.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Item {
    Lid,
    Trash,
    /// The hammer's handle, robot0 from the start bin, on robot0's side of the handle's centre.
    HammerFromBin,
    /// The hammer's handle, robot1 from robot0's hand, on robot1's side of the handle's centre.
    HammerFromHand,
}

/// Where along the hammer's axis (toward the head) from the handle's centre the arms grip (m):
/// each arm on its own side (robot0 toward −y, robot1 toward +y), whichever way the head
/// points, so that no arm has to turn the hammer end for end (a half turn of the wrist that its
/// last joint's limit may not allow). The grips are 12 cm apart, so that both hands fit on the
/// 20 cm handle at once with their wrists apart (the arms collide: 10 cm apart, the two link 7
/// capsules, 5 cm in radius, touched through the hand-over and 40% of `better`'s episodes
/// failed), and shifted toward the head, whose weight puts the centre of mass about 5.5 cm from
/// the handle's centre: the arm on the head's side holds it 3 cm beyond, 1.5 cm short of the
/// head, the other 9 cm from it, where a 10.5 cm lever twisted the hammer out of the fingers.
const HAMMER_GRIPS: (f64, f64) = (-0.035, 0.085);
/// Where robot0 holds the hammer for the hand-over (its grip point): 5 cm on its side of y = 0,
/// robot1's grip 12 cm further along the handle.
const HAND_OVER: Vec3 = [0.0, -0.05, 1.05];

impl Item {
    /// The object's reference point the operator watches (to see whether it came up): the
    /// point it grips. A hammer gripped off its centre hangs head down and turns about the
    /// fingers, so its centre rises by less than the hand does while the grip point follows it.
    fn watched(self, s: &Scene) -> Vec3 {
        self.grasp_point(s)
    }

    fn grasp_point(self, s: &Scene) -> Vec3 {
        match self {
            Item::Lid => s.handle,
            Item::Trash => s.trash,
            Item::HammerFromBin | Item::HammerFromHand => {
                let (tail_side, head_side) = HAMMER_GRIPS;
                // The arm the head points toward holds the head's side.
                let head_toward_robot1 = s.axis[1] >= 0.0;
                let along = match (self == Item::HammerFromHand, head_toward_robot1) {
                    (true, true) | (false, false) => head_side,
                    (true, false) | (false, true) => tail_side,
                };
                math::add(s.payload, math::scale(s.axis, along))
            }
        }
    }

    /// The gripper yaw that closes the fingers (along the hand's y axis) across the object, the
    /// symmetric one nearest the arm's yaw now.
    fn grasp_yaw(self, s: &Scene, arm: usize) -> f64 {
        let now = math::yaw_of(&s.rot[arm]);
        match self {
            // The handle is thin along the lid's x axis.
            Item::Lid => nearest_symmetric(s.handle_yaw + FRAC_PI_2, PI, now),
            Item::Trash => nearest_symmetric(s.trash_yaw, FRAC_PI_2, now),
            // Fingers across the hammer's axis: the hand's x axis along it.
            Item::HammerFromBin | Item::HammerFromHand => nearest_symmetric(s.axis[1].atan2(s.axis[0]), PI, now),
        }
    }

    /// How far off the grasp point a horizontal error `err` (grasp point − tool centre point)
    /// puts the fingers: all of it, but for the hammer's handle, along which the fingers may
    /// close anywhere within a centimetre of the grip point.
    fn off_centre(self, s: &Scene, err: Vec3) -> f64 {
        match self {
            Item::HammerFromBin | Item::HammerFromHand => {
                let axis = s.axis[0].hypot(s.axis[1]);
                let (ux, uy) = (s.axis[0] / axis, s.axis[1] / axis);
                let along = err[0] * ux + err[1] * uy;
                let across = (err[0] * uy - err[1] * ux).abs();
                across.max(along.abs() - 0.01)
            }
            Item::Lid | Item::Trash => err[0].hypot(err[1]),
        }
    }

    /// Height of the tool centre point above the grasp point when closing.
    fn depth(self) -> f64 {
        match self {
            Item::Trash => -0.003,
            _ => 0.0,
        }
    }

    /// How high above the grasp point the operator comes in before descending: clear of the
    /// bins' walls.
    fn clearance(self) -> f64 {
        match self {
            Item::Lid | Item::HammerFromHand => 0.08,
            Item::Trash | Item::HammerFromBin => 0.11,
        }
    }

    /// Height the tool centre point is lifted to after closing.
    fn lift_to(self) -> f64 {
        match self {
            Item::Lid => 1.08,
            Item::Trash => 1.08,
            Item::HammerFromBin => 1.12,
            Item::HammerFromHand => HAND_OVER[2] + 0.03,
        }
    }
}

/// One arm's phase in the Transport operator.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    Approach(Item),
    Descend(Item),
    Grasp(Item),
    Lift(Item),
    /// Back up after a grasp that caught nothing, then try again.
    Regrasp(Item),
    /// Carry the item to where it goes (the lid aside, the trash over its bin, the hammer to
    /// the hand-over point or over the target bin).
    Carry(Item),
    Lower(Item),
    Release(Item),
    /// Rise after letting go, then the next job.
    Retreat(Item),
    /// robot1: waits, ready above the hand-over point, for robot0 to hold the hammer there.
    Ready,
    /// robot0: holds the hammer still until robot1 has closed on it.
    Hold,
    /// The arm's part is done: stay clear.
    Done,
}

impl Phase {
    fn name(self) -> &'static str {
        match self {
            Phase::Approach(_) => "approach",
            Phase::Descend(_) => "descend",
            Phase::Grasp(_) => "grasp",
            Phase::Lift(_) => "lift",
            Phase::Regrasp(_) => "regrasp",
            Phase::Carry(_) => "carry",
            Phase::Lower(_) => "lower",
            Phase::Release(_) => "release",
            Phase::Retreat(_) => "retreat",
            Phase::Ready => "ready",
            Phase::Hold => "hold",
            Phase::Done => "done",
        }
    }
}

/// One arm of the operator: its phase and what it fixed so far.
#[derive(Debug, Clone)]
struct ArmScript {
    phase: Phase,
    steps: usize,
    hand: Hand,
    offset: Vec3,
    miss: bool,
    grasp_yaw: f64,
    /// Where the tool centre point was when the gripper closed.
    grasp_eef: Vec3,
    grasp_obj_z: f64,
    /// The yaw robot0 carries the hammer at (the handle along y).
    carry_yaw: f64,
}

/// The scripted Transport operator (a pair of human operators, as in robomimic's two-arm
/// demonstrations): robot0 lifts the lid off the start bin and sets it down on its table, while
/// robot1 moves the trash from the target bin into the trash bin; robot0 then takes the hammer
/// out of the start bin by the handle on its side of the centre and holds it out midway, along
/// y; robot1 grips the handle on its own side, robot0 lets go and rises clear, and robot1 lowers
/// the hammer into the target bin. Imperfections as the one-arm
/// operator's ([`Profile`]): speed cap, noise, hesitations, grasp offsets and failed grasps
/// noticed on lifting and retried.
pub struct TransportOperator {
    skill: Skill,
    rng: Rng,
    arms: [ArmScript; 2],
}

/// Where robot0 sets the lid down (its handle's centre): on table 0, left of the start bin.
const LID_DROP: Vec3 = [-0.2, TABLE_Y[0], TABLE_TOP + 0.06];
/// How far above the hand-over point robot0's tool centre point rises, straight up, before
/// either arm moves across: clear of the handle with its fingers open.
const HAND_OVER_CLEARANCE: f64 = 0.08;
/// Where along y robot0's hand backs away to after the hand-over (toward its base), while
/// retreating and once done.
const BACK_AWAY_Y: f64 = -0.35;
/// How far (m) robot0 has backed away along y from the hand-over point (on its way to
/// [`BACK_AWAY_Y`]) before robot1 carries the hammer off.
const HAND_OVER_BACKOFF: f64 = 0.1;
/// Where robot1 waits for the hammer: above its grip point at the hand-over.
const READY: Vec3 = [0.0, HAND_OVER[1] + HAMMER_GRIPS.1 - HAMMER_GRIPS.0, HAND_OVER[2] + 0.1];

impl TransportOperator {
    pub fn new(profile: Profile, seed: u64) -> Self {
        let arm = |item| ArmScript {
            phase: Phase::Approach(item),
            steps: 0,
            hand: Hand::default(),
            offset: [0.0; 3],
            miss: false,
            grasp_yaw: 0.0,
            grasp_eef: [0.0; 3],
            grasp_obj_z: 0.0,
            carry_yaw: 0.0,
        };
        let mut op =
            Self { skill: profile.params(), rng: Rng::stream(seed, 2), arms: [arm(Item::Lid), arm(Item::Trash)] };
        op.new_attempt(0, Item::Lid, true);
        op.new_attempt(1, Item::Trash, true);
        op
    }

    /// Both arms' phases, robot0's first (`lift/carry`).
    pub fn phase_name(&self) -> String {
        format!("{}/{}", self.arms[0].phase.name(), self.arms[1].phase.name())
    }

    fn new_attempt(&mut self, arm: usize, item: Item, first: bool) {
        let s = self.skill.offset * if matches!(item, Item::Trash) { 1.0 } else { 0.5 };
        self.arms[arm].offset = [s * self.rng.normal(), s * self.rng.normal(), 0.0];
        // The hand-over grasp is made with both operators watching: it does not miss.
        let p = if item == Item::HammerFromHand {
            0.0
        } else if first {
            self.skill.failed_grasp
        } else {
            self.skill.failed_grasp / 3.0
        };
        self.arms[arm].miss = self.rng.chance(p);
    }

    fn enter(&mut self, arm: usize, phase: Phase) {
        let a = &mut self.arms[arm];
        a.phase = phase;
        a.steps = 0;
        a.hand.maybe_hesitate(&self.skill, &mut self.rng);
    }

    fn grasp_target(&self, arm: usize, item: Item, s: &Scene) -> Vec3 {
        let a = &self.arms[arm];
        let miss = if a.miss { 0.04 } else { 0.0 };
        math::add(math::add(item.grasp_point(s), a.offset), [0.0, 0.0, item.depth() + miss])
    }

    /// The action for the next control step: robot0's 7 entries, then robot1's.
    pub fn act(&mut self, obs: &crate::episode::Observation) -> Vec<f32> {
        let s = Scene::of(obs);
        let mut out = Vec::with_capacity(14);
        for (arm, &(_, base_yaw)) in ARM_BASES.iter().enumerate() {
            self.arms[arm].steps += 1;
            let (target, yaw, grip) = self.plan(arm, &s);
            let near = matches!(self.arms[arm].phase, Phase::Descend(_) | Phase::Grasp(_) | Phase::Lower(_));
            let skill = self.skill;
            let a = &mut self.arms[arm];
            let mut action = a.hand.action(&skill, &mut self.rng, s.eef[arm], &s.rot[arm], target, yaw, grip, near);
            // The hand plans in the world; the arm takes deltas in its base's frame, turned by
            // the base's yaw about z.
            let (sin, cos) = base_yaw.sin_cos();
            for k in [0, 3] {
                let (x, y) = (action[k], action[k + 1]);
                action[k] = cos * x + sin * y;
                action[k + 1] = -sin * x + cos * y;
            }
            out.extend(action.iter().map(|&x| x.clamp(-1.0, 1.0) as f32));
        }
        out
    }

    /// Target position, gripper yaw and gripper command of one arm; advances its phase.
    fn plan(&mut self, arm: usize, s: &Scene) -> (Vec3, f64, f64) {
        let (open, close) = (-1.0, 1.0);
        let timeout = 60;
        let eef = s.eef[arm];
        let eef_yaw = math::yaw_of(&s.rot[arm]);
        let a = self.arms[arm].clone();
        match a.phase {
            Phase::Approach(item) => {
                let grasp = math::add(item.grasp_point(s), a.offset);
                let yaw = item.grasp_yaw(s, arm);
                let target = math::add(grasp, [0.0, 0.0, item.clearance()]);
                let err = math::sub(target, eef);
                let yaw_err = math::wrap_angle(yaw - eef_yaw).abs();
                if (err[0].hypot(err[1]) < 0.008 && err[2].abs() < 0.025 && yaw_err < 0.1) || a.steps > timeout {
                    self.arms[arm].grasp_yaw = yaw;
                    self.enter(arm, Phase::Descend(item));
                }
                (target, yaw, open)
            }
            Phase::Descend(item) => {
                let mut target = self.grasp_target(arm, item, s);
                let err = math::sub(target, eef);
                let off_centre = item.off_centre(s, err);
                if off_centre > 0.006 {
                    target[2] = eef[2];
                }
                if (off_centre < 0.007 && err[2].abs() < 0.004) || a.steps > 40 {
                    self.enter(arm, Phase::Grasp(item));
                }
                (target, a.grasp_yaw, open)
            }
            Phase::Grasp(item) => {
                let target = self.grasp_target(arm, item, s);
                if a.steps >= 12 {
                    let obj = item.watched(s);
                    let arm_state = &mut self.arms[arm];
                    arm_state.grasp_eef = eef;
                    arm_state.grasp_obj_z = obj[2];
                    // robot0 carries the hammer across to robot1 (along y): the hand's x axis
                    // (along the hammer) turns to whichever of ±y is nearer, at most π/6.
                    arm_state.carry_yaw = nearest_symmetric(FRAC_PI_2, PI, eef_yaw);
                    let next = if item == Item::HammerFromHand { Phase::Hold } else { Phase::Lift(item) };
                    self.enter(arm, next);
                }
                (target, a.grasp_yaw, close)
            }
            Phase::Lift(item) => {
                // Straight up from where the fingers closed, 2 cm ahead of the hand at a time:
                // with the whole rise as the target the speed cap leaves almost nothing of the
                // horizontal correction, the loaded hand drifts, and the hammer's head drags
                // along the start bin's wall and twists out of the fingers.
                // The hammer comes up 1.5 cm toward its handle's end: its head reaches 3.3 cm
                // further from the centre than the handle does and starts 1 to 2 cm from a wall.
                let shift = if item == Item::HammerFromBin {
                    let axis = s.axis[0].hypot(s.axis[1]);
                    [-0.015 * s.axis[0] / axis, -0.015 * s.axis[1] / axis]
                } else {
                    [0.0; 2]
                };
                let target =
                    [a.grasp_eef[0] + shift[0], a.grasp_eef[1] + shift[1], (eef[2] + 0.02).min(item.lift_to())];
                let raised = eef[2] - a.grasp_eef[2];
                let obj_raised = item.watched(s)[2] - a.grasp_obj_z;
                if raised > 0.035 && obj_raised < 0.5 * raised - 0.005 {
                    self.enter(arm, Phase::Regrasp(item));
                } else if item.lift_to() - eef[2] < 0.03 || a.steps > timeout {
                    self.enter(arm, Phase::Carry(item));
                }
                (target, a.grasp_yaw, close)
            }
            Phase::Regrasp(item) => {
                let target = [eef[0], eef[1], a.grasp_eef[2] + 0.1];
                if a.steps >= 8 {
                    self.new_attempt(arm, item, false);
                    self.enter(arm, Phase::Approach(item));
                }
                (target, a.grasp_yaw, open)
            }
            Phase::Carry(item) => {
                let (goal, yaw) = self.carry_goal(arm, item, s);
                let err = math::sub(goal, eef);
                let yaw_err = math::wrap_angle(yaw - eef_yaw).abs();
                if math::norm(math::sub(item.grasp_point(s), eef)) > 0.08 {
                    // Dropped on the way: pick it up again.
                    self.new_attempt(arm, item, false);
                    self.enter(arm, Phase::Approach(item));
                } else if (err[0].hypot(err[1]) < 0.012 && err[2].abs() < 0.03 && yaw_err < 0.1)
                    || a.steps > 3 * timeout
                {
                    let next = if item == Item::HammerFromBin { Phase::Hold } else { Phase::Lower(item) };
                    self.enter(arm, next);
                }
                (goal, yaw, close)
            }
            Phase::Lower(item) => {
                let (goal, yaw) = self.carry_goal(arm, item, s);
                let (release_z, floor) = match item {
                    Item::Lid => (LID_DROP[2] + 0.005, LID_DROP[2] - 0.02),
                    Item::Trash => (TABLE_TOP + 0.08, TABLE_TOP + 0.05),
                    _ => (TABLE_TOP + 0.07, TABLE_TOP + 0.045),
                };
                let target = [goal[0], goal[1], floor];
                let low = item.watched(s)[2] < release_z
                    || (item == Item::HammerFromHand && s.payload_in_target_bin)
                    || a.steps > timeout;
                if low {
                    self.enter(arm, Phase::Release(item));
                }
                (target, yaw, close)
            }
            Phase::Release(item) => {
                if a.steps >= 8 {
                    self.enter(arm, Phase::Retreat(item));
                }
                (eef, eef_yaw, open)
            }
            Phase::Retreat(item) => {
                let (rise_to, next) = match (arm, item) {
                    (0, Item::Lid) => (1.1, Phase::Approach(Item::HammerFromBin)),
                    (1, Item::Trash) => (1.1, Phase::Ready),
                    _ => (1.15, Phase::Done),
                };
                // After the hand-over robot0 rises clear of the hammer, then backs away toward its
                // base: open fingers drawn along the handle would catch the head (on robot0's
                // side when it points that way) and pull the hammer out of robot1's hand.
                let target = if arm == 0 && item == Item::HammerFromBin {
                    if eef[2] < HAND_OVER[2] + HAND_OVER_CLEARANCE {
                        [HAND_OVER[0], HAND_OVER[1], rise_to]
                    } else {
                        [eef[0], BACK_AWAY_Y, rise_to]
                    }
                } else {
                    [eef[0], eef[1], rise_to]
                };
                if rise_to - eef[2] < 0.03 || a.steps > timeout {
                    if let Phase::Approach(next_item) = next {
                        self.new_attempt(arm, next_item, true);
                    }
                    self.enter(arm, next);
                }
                (target, eef_yaw, open)
            }
            Phase::Ready => {
                let other = &self.arms[0];
                let held = other.phase == Phase::Hold && other.steps > 6;
                if held {
                    self.new_attempt(arm, Item::HammerFromHand, true);
                    self.enter(arm, Phase::Approach(Item::HammerFromHand));
                }
                (READY, Item::HammerFromHand.grasp_yaw(s, arm), open)
            }
            Phase::Hold => {
                if arm == 0 {
                    // Hold until robot1 has closed on the hammer and lifts (it enters `Hold`
                    // itself once its fingers are shut).
                    let taken = self.arms[1].phase == Phase::Hold;
                    if taken {
                        self.enter(arm, Phase::Release(Item::HammerFromBin));
                    }
                    (HAND_OVER, a.carry_yaw, close)
                } else {
                    // robot1 holds still until robot0 has let go, risen clear and backed away
                    // toward its base: the arms collide, and robot1's wrist rising with the
                    // hammer caught robot0's hand hovering above the hand-over point.
                    let clear = s.eef[0][2] > HAND_OVER[2] + HAND_OVER_CLEARANCE
                        && s.eef[0][1] < HAND_OVER[1] - HAND_OVER_BACKOFF;
                    let released = matches!(self.arms[0].phase, Phase::Retreat(_) | Phase::Done) && clear;
                    if released {
                        self.enter(arm, Phase::Carry(Item::HammerFromHand));
                    }
                    (a.grasp_eef, a.grasp_yaw, close)
                }
            }
            Phase::Done => {
                let target = if arm == 0 { [eef[0], BACK_AWAY_Y, 1.15] } else { [eef[0], eef[1], 1.15] };
                (target, eef_yaw, open)
            }
        }
    }

    /// Where an arm carries an item to (its tool centre point) and at which yaw.
    fn carry_goal(&self, arm: usize, item: Item, s: &Scene) -> (Vec3, f64) {
        let a = &self.arms[arm];
        match item {
            Item::Lid => ([LID_DROP[0], LID_DROP[1], item.lift_to()], a.grasp_yaw),
            Item::Trash => ([s.trash_bin[0], s.trash_bin[1], item.lift_to()], a.grasp_yaw),
            Item::HammerFromBin => (HAND_OVER, a.carry_yaw),
            // The hammer's centre over the bin's: it is 0.23 m long, the bin 0.28 m inside.
            Item::HammerFromHand => {
                let grip_from_centre = math::sub(item.grasp_point(s), s.payload);
                ([s.target_bin[0] + grip_from_centre[0], s.target_bin[1] + grip_from_centre[1], 1.12], a.grasp_yaw)
            }
        }
    }
}
