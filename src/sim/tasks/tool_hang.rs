//! ToolHang (robosuite `ToolHang`, robomimic's Tool Hang): put the hook frame's tip into the
//! stand's mount, then hang the ratcheting wrench by its larger ring on the frame's hook.
//! Geometry from robosuite 1.5's `tool_hang.py` and `objects/composite/{stand_with_mount,
//! hook_frame, cone, hollow_cylinder}.py`, `objects/composite_body/ratcheting_wrench.py`, built
//! from the same primitives:
//!
//! - the table 0.8 × 0.8 × 0.05 m, top at 0.8 m; the Panda at x = −0.56 as for Square;
//! - the stand (density 50,000, so it does not tip): a 0.12 × 0.14 × 0.01 m base and a square
//!   tube of four 1 mm walls, 12 mm across and 15 cm tall, 4.5 cm from the base's centre along
//!   its y axis; at (−0.08, 0) on the table, upright, unrotated;
//! - the hook frame (density 500): a 7.5 mm square rod 18 cm tall with a 9.5 cm arm on top and a
//!   1.2 cm catch at the arm's end, a 2.54 × 2.54 × 6.35 cm grip on the rod, and below the rod a
//!   6.5 mm cylinder tip with a cone of 51 thin boxes; it lies on its side at
//!   (−0.04 ± 0.02, −0.24 ± 0.02), turned about y by −π/3 ± π/18;
//! - the wrench (density 2000, friction 0.95): a 16.5 × 1.75 × 0.32 cm handle with a ring at
//!   each end (eight boxes each: outer / inner diameter 3.5 / 2.1 cm and 3 / 2 cm, 7 mm thick,
//!   `condim 4`) and a 3 × 3 × 8 cm grip at its middle; at (0.04 ± 0.02, −0.2 ± 0.02) with a yaw
//!   of −11π/18 ± π/18, its centre 4 cm above the table, from where it drops.
//!
//! robosuite composes each sampled rotation with the object's `init_quat` by a product that
//! reads the sampled `(w, x, y, z)` quaternion as `(x, y, z, w)`, and writes the `(x, y, z, w)`
//! result into `qpos` as `(w, x, y, z)`; the frame's starting orientations are that product's
//! ([`frame_start_quat`]), so they are the ones robomimic's ToolHang data start from.
//!
//! Success (`_check_success`): the frame is assembled (the stand upright within 10°, the frame's
//! tip within 5 cm of the stand's base centre, the rod between both pairs of opposite walls) and
//! the tool hangs on it (no finger touches the wrench, a box of its larger ring touches the
//! frame's arm, the ring's centre within 6.75 mm of the arm's axis, two opposite boxes of the
//! ring on either side of the arm, and the ring 5–100% of the way from the arm's free end to the
//! rod). The `object` vector (44-D, robosuite's order): for the stand's base geom, the frame's
//! corner site (`frame_intersection_site`) and the wrench body, each its position in the gripper
//! frame, its orientation relative to the gripper, its position and its quaternion (14 each,
//! quaternions `[x, y, z, w]`), then `frame_is_assembled` and `tool_on_frame` (0/1).
//!
//! The scripted operator ([`ToolHangOperator`]) grasps the lying frame by its grip, turns it
//! upright (its arm's free end away from the robot), servos the tip over the tube and pushes it
//! down, retrying from above when it sticks; then it grasps the wrench by its grip, turns it
//! flat until its handle points out past the arm's free end, lowers the larger ring over the
//! hook's post onto the arm and lets go: the handle swings down and the ring hangs on the arm.
//! Everything it does reads the observation's object poses (docs/sim.md, "Scripted operators").

use std::f64::consts::{FRAC_PI_2, PI};

use super::{FreeObject, object_in_gripper_obs};
use crate::sim::demo::{Hand, Profile, Skill, down_rot, nearest_symmetric, obs_rot, obs_vec3};
use crate::sim::env::{ArmState, Task};
use crate::sim::math::{self, Mat3, Quat, Vec3};
use crate::sim::mj::{MjError, Model, Obj, Sim};
use crate::sim::panda::ArmMount;
use crate::sim::rng::Rng;

pub const TABLE_TOP: f64 = 0.8;
pub const TABLE_SIZE: Vec3 = [0.8, 0.8, 0.05];
/// The solver settings robosuite gives every ToolHang object (stiff contacts).
const SOLREF: &str = "0.02 1";
const SOLIMP: &str = "0.998 0.998 0.001";

/// Stand: full extents of its bounding box, where the mount's tube stands on the base (x, y),
/// the tube's width, its wall and the base's thickness, density.
pub const STAND_SIZE: Vec3 = [0.12, 0.14, 0.16];
pub const MOUNT_LOCATION: [f64; 2] = [0.0, 0.045];
pub const MOUNT_WIDTH: f64 = 0.012;
pub const WALL_THICKNESS: f64 = 0.001;
pub const BASE_THICKNESS: f64 = 0.01;
pub const STAND_DENSITY: f64 = 50_000.0;
/// Where the stand stands on the table (robosuite: x = −0.1 of the table's length, no tolerance).
pub const STAND_XY: [f64; 2] = [-0.08, 0.0];

/// Hook frame: arm length, rod height, rod thickness, catch height, grip centre above the rod's
/// foot and grip half extents (half side, half length), tip cylinder (half length, radius), cone
/// (tip radius, base radius, height, boxes), density.
pub const FRAME_LENGTH: f64 = 0.095;
pub const FRAME_HEIGHT: f64 = 0.18;
pub const FRAME_THICKNESS: f64 = 0.0075;
pub const HOOK_HEIGHT: f64 = 0.012;
pub const GRIP_LOCATION: f64 = 0.06 - FRAME_THICKNESS / 2.0;
pub const FRAME_GRIP_HALF: [f64; 2] = [0.0127, 0.03175];
pub const TIP_CYLINDER: [f64; 2] = [0.0127, 0.00325];
pub const CONE: (f64, f64, f64, usize) = (0.001, 0.00325, 0.01905, 51);
pub const FRAME_DENSITY: f64 = 500.0;

/// Wrench: handle half extents; each ring's outer and inner radius and half thickness; boxes per
/// ring; grip half extents (half side, half length along the handle); density and friction.
pub const HANDLE_HALF: Vec3 = [0.0825, 0.00875, 0.0016];
pub const RINGS: [(f64, f64, f64); 2] = [(0.0175, 0.0105, 0.0035), (0.015, 0.01, 0.0035)];
pub const RING_BOXES: usize = 8;
pub const TOOL_GRIP_HALF: [f64; 2] = [0.015, 0.04];
pub const TOOL_DENSITY: f64 = 2000.0;
/// How far the wrench's centre starts above the table (robosuite's bottom offset of the composed
/// body, the grip's unrotated half length, plus its 1 mm placement offset).
pub const TOOL_START_HEIGHT: f64 = TOOL_GRIP_HALF[1] + 0.001;

/// Placement ranges relative to the table top's centre: centre ± tolerance for x, y and the
/// rotation (frame about y, tool about z).
pub const FRAME_PLACE: [(f64, f64); 3] = [(-0.04, 0.02), (-0.24, 0.02), (-FRAC_PI_2 + PI / 6.0, PI / 18.0)];
pub const TOOL_PLACE: [(f64, f64); 3] = [(0.04, 0.02), (-0.2, 0.02), (-FRAC_PI_2 - PI / 9.0, PI / 18.0)];

/// Half the frame's bounding box height (rod, tip cylinder and cone).
fn frame_half_height() -> f64 {
    (FRAME_HEIGHT + 2.0 * (TIP_CYLINDER[0] + 2.0 * CONE.2)) / 2.0
}

/// Height of the frame's centre when placed: robosuite's z offset for it (the frame lying on its
/// grip) plus its half height.
pub fn frame_start_z() -> f64 {
    let z_offset = (FRAME_THICKNESS - FRAME_HEIGHT) / 2.0 + 0.001 + BASE_THICKNESS / 2.0 + FRAME_GRIP_HALF[1]
        - (TIP_CYLINDER[0] + 2.0 * CONE.2);
    TABLE_TOP + z_offset + frame_half_height()
}

/// The x of the frame's rod in the frame's body (the rod stands at the arm's far end).
const ROD_X: f64 = (FRAME_LENGTH - FRAME_THICKNESS) / 2.0;

/// Frame sites in the frame's body: the arm's free end, the rod's foot, the corner, the tip.
pub const FRAME_HANG_SITE: Vec3 = [-FRAME_LENGTH / 2.0, 0.0, (FRAME_HEIGHT - FRAME_THICKNESS) / 2.0];
pub const FRAME_MOUNT_SITE: Vec3 = [ROD_X, 0.0, -FRAME_HEIGHT / 2.0];
pub const FRAME_INTERSECTION_SITE: Vec3 = [ROD_X, 0.0, (FRAME_HEIGHT - FRAME_THICKNESS) / 2.0];
pub const FRAME_TIP_SITE: Vec3 = [ROD_X, 0.0, -FRAME_HEIGHT / 2.0 - 2.0 * TIP_CYLINDER[0] - CONE.2];

/// One ring of the wrench as robosuite's `HollowCylinderObject` builds it: each box's half
/// extents (radial, tangential, thickness) and the radius of the boxes' centres.
pub fn ring_boxes(ring: usize) -> (Vec3, f64) {
    let (outer, inner, half_thickness) = RINGS[ring];
    let n = RING_BOXES as f64;
    let radial = (outer - inner) * (PI / n).cos() / 2.0;
    let tangential = outer * (PI / n).sin();
    ([radial, tangential, half_thickness], inner * (PI / n).cos() + radial)
}

/// Where ring `ring`'s centre sits along the wrench's x axis.
pub fn ring_offset(ring: usize) -> f64 {
    let (half, _) = ring_boxes(ring);
    let reach = HANDLE_HALF[0] + RINGS[ring].0 - 2.0 * half[0];
    if ring == 0 { -reach } else { reach }
}

/// The angle of box `i` of a ring about the ring's axis (robosuite: π − i · 2π/n; box 0 points
/// along −x, away from the handle on the larger ring).
pub fn ring_box_angle(i: usize) -> f64 {
    PI - i as f64 * 2.0 * PI / RING_BOXES as f64
}

/// robosuite's `quat_multiply` on `(x, y, z, w)` arrays (the Hamilton product).
fn xyzw_mul(a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
    let p = math::quat_mul([a[3], a[0], a[1], a[2]], [b[3], b[0], b[1], b[2]]);
    [p[1], p[2], p[3], p[0]]
}

/// The frame's starting `qpos` quaternion for a sampled rotation `angle` about y, as robosuite
/// computes it (module docs): `[cos, 0, sin, 0]` read as `(x, y, z, w)`, times the frame's
/// `init_quat` (on its side), the product's `(x, y, z, w)` components written as `(w, x, y, z)`.
pub fn frame_start_quat(angle: f64) -> Quat {
    let h = std::f64::consts::FRAC_1_SQRT_2;
    let init = xyzw_mul([0.0, 0.0, h, h], [-h, 0.0, 0.0, h]);
    xyzw_mul([(angle / 2.0).cos(), 0.0, (angle / 2.0).sin(), 0.0], init)
}

/// The positions the success checks read, in world coordinates, and the two contacts they ask
/// about.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HangState {
    /// Centre of the stand's base geom and the stand's `mount_site` (top of its axis).
    pub base: Vec3,
    pub stand_mount: Vec3,
    /// Centres of the tube's four walls (0 and 2, 1 and 3 face each other).
    pub walls: [Vec3; 4],
    pub frame_tip: Vec3,
    pub frame_mount: Vec3,
    pub frame_intersection: Vec3,
    pub frame_hang: Vec3,
    /// Centre of the larger ring and of its boxes 0 and n/2 (opposite each other).
    pub ring_centre: Vec3,
    pub ring_opposite: [Vec3; 2],
    /// A finger (collision box or pad) of the arm touches a wrench geom.
    pub fingers_touch_tool: bool,
    /// A box of the larger ring touches the frame's arm (`frame_horizontal_frame`).
    pub ring_touches_arm: bool,
}

/// Whether `a` and `b`, relative to a point on a line along `dir`, lie on opposite sides of it
/// (robosuite's cross-product test).
fn opposite_sides(a: Vec3, b: Vec3, dir: Vec3) -> bool {
    math::dot(math::cross(a, dir), math::cross(b, dir)) < 0.0
}

fn unit(v: Vec3) -> (Vec3, f64) {
    let n = math::norm(v);
    (math::scale(v, 1.0 / n), n)
}

impl HangState {
    /// robosuite's `_check_frame_assembled`.
    pub fn frame_assembled(&self) -> bool {
        let (shaft, _) = unit(math::sub(self.stand_mount, self.base));
        let upright = shaft[2].clamp(-1.0, 1.0).acos().abs() < PI / 18.0;
        let close = math::norm(math::sub(self.frame_tip, self.base)) < 0.05;
        let (rod, _) = unit(math::sub(self.frame_intersection, self.frame_mount));
        let wall = |i: usize| math::sub(self.walls[i], self.frame_mount);
        let between = opposite_sides(wall(0), wall(2), rod) && opposite_sides(wall(1), wall(3), rod);
        upright && close && between
    }

    /// robosuite's `_check_tool_on_frame`.
    pub fn tool_on_frame(&self) -> bool {
        let (arm, length) = unit(math::sub(self.frame_intersection, self.frame_hang));
        let to_ring = math::sub(self.ring_centre, self.frame_hang);
        let along = math::dot(to_ring, arm);
        let off_axis = math::norm(math::sub(to_ring, math::scale(arm, along)));
        let centred = off_axis < RINGS[0].1 - FRAME_THICKNESS / 2.0;
        let around = opposite_sides(
            math::sub(self.ring_opposite[0], self.frame_hang),
            math::sub(self.ring_opposite[1], self.frame_hang),
            arm,
        );
        let fraction = along / length;
        let inserted = fraction > 0.05 && fraction < 1.0;
        !self.fingers_touch_tool && self.ring_touches_arm && centred && around && inserted
    }

    pub fn success(&self) -> bool {
        self.frame_assembled() && self.tool_on_frame()
    }
}

/// The ids the task reads in the compiled scene.
#[derive(Debug, Default)]
pub struct ToolHang {
    stand: FreeObject,
    frame: FreeObject,
    tool: FreeObject,
    base_geom: usize,
    wall_geoms: [usize; 4],
    stand_mount: usize,
    frame_sites: [usize; 4],
    arm_geom: usize,
    ring_geoms: Vec<usize>,
    ring_centre: usize,
    tool_geoms: Vec<usize>,
    finger_geoms: Vec<usize>,
}

/// The frame's sites in [`ToolHang::frame_sites`]' order.
const FRAME_SITES: [(&str, Vec3); 4] = [
    ("frame_hang_site", FRAME_HANG_SITE),
    ("frame_mount_site", FRAME_MOUNT_SITE),
    ("frame_intersection_site", FRAME_INTERSECTION_SITE),
    ("frame_tip_site", FRAME_TIP_SITE),
];

fn fmt3(v: Vec3) -> String {
    format!("{} {} {}", v[0], v[1], v[2])
}

fn box_geom(name: &str, pos: Vec3, half: Vec3, quat: Option<Quat>, extra: &str) -> String {
    let quat = quat.map(|q| format!(" quat=\"{} {} {} {}\"", q[0], q[1], q[2], q[3])).unwrap_or_default();
    format!("<geom name=\"{name}\" type=\"box\" pos=\"{}\"{quat} size=\"{}\" {extra}/>\n", fmt3(pos), fmt3(half))
}

fn site(name: &str, pos: Vec3) -> String {
    format!("<site name=\"{name}\" pos=\"{}\" size=\"0.002\" rgba=\"1 0 0 0\"/>\n", fmt3(pos))
}

impl ToolHang {
    fn stand_xml() -> String {
        let [sx, sy, sz] = STAND_SIZE;
        let common = format!(
            "density=\"{STAND_DENSITY}\" solref=\"{SOLREF}\" solimp=\"{SOLIMP}\" friction=\"1 0.005 0.0001\" \
             rgba=\"0.55 0.4 0.2 1\""
        );
        let mut xml = String::from("<body name=\"stand\" pos=\"0 0 1.5\">\n<freejoint name=\"stand_joint\"/>\n");
        xml.push_str(&box_geom(
            "stand_base",
            [0.0, 0.0, -(sz - BASE_THICKNESS) / 2.0],
            [sx / 2.0, sy / 2.0, BASE_THICKNESS / 2.0],
            None,
            &common,
        ));
        let d = (MOUNT_WIDTH - WALL_THICKNESS) / 2.0;
        let [mx, my] = MOUNT_LOCATION;
        let walls = [(0.0, -d, FRAC_PI_2), (-d, 0.0, 0.0), (0.0, d, -FRAC_PI_2), (d, 0.0, PI)];
        for (i, (x, y, yaw)) in walls.into_iter().enumerate() {
            xml.push_str(&box_geom(
                &format!("stand_wall{i}"),
                [mx + x, my + y, BASE_THICKNESS / 2.0],
                [WALL_THICKNESS / 2.0, MOUNT_WIDTH / 2.0, (sz - BASE_THICKNESS) / 2.0],
                Some(math::quat_from_axis_angle([0.0, 0.0, 1.0], yaw)),
                &common,
            ));
        }
        // robosuite's green square marking the hole (visual only).
        let side = 0.7 * d;
        xml.push_str(&box_geom(
            "stand_hole_vis",
            [mx, my, sz / 2.0 - WALL_THICKNESS / 2.0],
            [side, side, WALL_THICKNESS / 2.0],
            None,
            "class=\"decor\" rgba=\"0 1 0 0.5\"",
        ));
        xml.push_str(&site("stand_mount_site", [0.0, 0.0, sz / 2.0]));
        xml.push_str("</body>\n");
        xml
    }

    fn frame_xml() -> String {
        let t = FRAME_THICKNESS;
        let common =
            format!("density=\"{FRAME_DENSITY}\" solref=\"{SOLREF}\" solimp=\"{SOLIMP}\" friction=\"1 0.005 0.0001\"");
        let brass = format!("{common} rgba=\"0.7 0.55 0.25 1\"");
        let mut xml = String::from("<body name=\"frame\" pos=\"0 0.3 1.5\">\n<freejoint name=\"frame_joint\"/>\n");
        xml.push_str(&box_geom(
            "frame_vertical_frame",
            [ROD_X, 0.0, -t / 2.0],
            [t / 2.0, t / 2.0, (FRAME_HEIGHT - t) / 2.0],
            None,
            &brass,
        ));
        xml.push_str(&box_geom(
            "frame_horizontal_frame",
            [0.0, 0.0, (FRAME_HEIGHT - t) / 2.0],
            [FRAME_LENGTH / 2.0, t / 2.0, t / 2.0],
            None,
            &brass,
        ));
        xml.push_str(&box_geom(
            "frame_hook_frame",
            [-ROD_X, 0.0, (FRAME_HEIGHT + HOOK_HEIGHT) / 2.0],
            [t / 2.0, t / 2.0, HOOK_HEIGHT / 2.0],
            None,
            &brass,
        ));
        let [grip_side, grip_half] = FRAME_GRIP_HALF;
        xml.push_str(&box_geom(
            "frame_grip_frame",
            [ROD_X, 0.0, -t / 2.0 + GRIP_LOCATION],
            [grip_side, grip_side, grip_half],
            None,
            &format!("{common} rgba=\"0.13 0.13 0.13 1\""),
        ));
        let steel = format!("{common} rgba=\"0.6 0.6 0.62 1\"");
        let [tip_half, tip_radius] = TIP_CYLINDER;
        let cylinder_z = -FRAME_HEIGHT / 2.0 - tip_half;
        xml.push_str(&format!(
            "<geom name=\"frame_tip_cylinder\" type=\"cylinder\" pos=\"{ROD_X} 0 {cylinder_z}\" size=\"{tip_radius} {tip_half}\" {steel}/>\n"
        ));
        // The cone: thin square slabs, narrowest at the bottom (robosuite's `ConeObject` with
        // `use_box`, its sizes reversed).
        let (tip, base, height, n) = CONE;
        let slab = height / n as f64;
        let cone_z = cylinder_z - tip_half - height / 2.0;
        for i in 0..n {
            let r = tip + (base - tip) * i as f64 / (n - 1) as f64;
            let z = cone_z + (i as f64 - (n - 1) as f64 / 2.0) * slab;
            xml.push_str(&box_geom(&format!("frame_tip_cone_{i}"), [ROD_X, 0.0, z], [r, r, slab / 2.0], None, &steel));
        }
        for (name, pos) in FRAME_SITES {
            xml.push_str(&site(name, pos));
        }
        xml.push_str("</body>\n");
        xml
    }

    fn tool_xml() -> String {
        let common = format!("density=\"{TOOL_DENSITY}\" solref=\"{SOLREF}\" solimp=\"{SOLIMP}\"");
        let steel = format!("{common} friction=\"0.95 0.3 0.1\" rgba=\"0.6 0.6 0.62 1\"");
        let mut xml = String::from(
            "<body name=\"tool\" pos=\"0.2 0.3 1.5\">\n<joint name=\"tool_joint\" type=\"free\" damping=\"0.0005\"/>\n",
        );
        for ring in 0..2 {
            let (half, radius) = ring_boxes(ring);
            let x = ring_offset(ring);
            for i in 0..RING_BOXES {
                let angle = ring_box_angle(i);
                xml.push_str(&box_geom(
                    &format!("tool_hole{}_hc_{i}", ring + 1),
                    [x + radius * angle.cos(), radius * angle.sin(), 0.0],
                    half,
                    Some(math::quat_from_axis_angle([0.0, 0.0, 1.0], angle)),
                    &format!("{steel} condim=\"4\""),
                ));
            }
            xml.push_str(&site(&format!("tool_hole{}_center", ring + 1), [x, 0.0, 0.0]));
        }
        xml.push_str(&box_geom("tool_handle", [0.0; 3], HANDLE_HALF, None, &steel));
        let [side, half] = TOOL_GRIP_HALF;
        xml.push_str(&box_geom(
            "tool_grip",
            [0.0; 3],
            [side, side, half],
            Some(math::quat_from_axis_angle([0.0, 1.0, 0.0], FRAC_PI_2)),
            &format!("{common} friction=\"1 0.005 0.0001\" rgba=\"0.13 0.13 0.13 1\""),
        ));
        xml.push_str("</body>\n");
        xml
    }

    /// The success checks' inputs in the current state.
    pub fn hang_state(&self, sim: &Sim) -> HangState {
        let [hang, mount, intersection, tip] = self.frame_sites.map(|s| sim.site_pos(s));
        HangState {
            base: sim.geom_pos(self.base_geom),
            stand_mount: sim.site_pos(self.stand_mount),
            walls: self.wall_geoms.map(|g| sim.geom_pos(g)),
            frame_tip: tip,
            frame_mount: mount,
            frame_intersection: intersection,
            frame_hang: hang,
            ring_centre: sim.site_pos(self.ring_centre),
            ring_opposite: [sim.geom_pos(self.ring_geoms[0]), sim.geom_pos(self.ring_geoms[RING_BOXES / 2])],
            fingers_touch_tool: sim.any_contact(&self.finger_geoms, &self.tool_geoms),
            ring_touches_arm: sim.any_contact(&self.ring_geoms, &[self.arm_geom]),
        }
    }

    /// The three free objects: stand, frame, tool.
    pub fn objects(&self) -> [FreeObject; 3] {
        [self.stand, self.frame, self.tool]
    }
}

impl Task for ToolHang {
    fn name(&self) -> &'static str {
        "tool_hang"
    }

    fn horizon(&self) -> usize {
        700
    }

    fn arms(&self) -> Vec<ArmMount> {
        vec![ArmMount::new(0, [-0.16 - TABLE_SIZE[0] / 2.0, 0.0, super::BASE_HEIGHT], 0.0)]
    }

    fn world_xml(&self) -> String {
        let mut xml = super::table_xml([0.0, 0.0, TABLE_TOP], TABLE_SIZE, "1 0.005 0.0001");
        // robosuite's agentview and sideview for ToolHang (the same view, 5 cm apart in height),
        // and its frontview.
        let quat = "0.39713290333747864 0.27807527780532837 0.5016612410545349 0.7164464592933655";
        for (name, z) in [("agentview", 1.2639379055124524), ("sideview", 1.2139379055124524)] {
            xml.push_str(&format!(
                "<camera name=\"{name}\" mode=\"fixed\" pos=\"0.4837275266036987 0.2505579098815722 {z}\" quat=\"{quat}\"/>\n"
            ));
        }
        xml.push_str("<camera name=\"frontview\" mode=\"fixed\" pos=\"1.6 0 1.45\" quat=\"0.56 0.43 0.43 0.56\"/>\n");
        xml.push_str(&Self::stand_xml());
        xml.push_str(&Self::frame_xml());
        xml.push_str(&Self::tool_xml());
        xml
    }

    fn bind(&mut self, model: &Model) -> Result<(), MjError> {
        self.stand = FreeObject::resolve(model, "stand", "stand_joint")?;
        self.frame = FreeObject::resolve(model, "frame", "frame_joint")?;
        self.tool = FreeObject::resolve(model, "tool", "tool_joint")?;
        self.base_geom = model.id(Obj::Geom, "stand_base")?;
        for (i, id) in self.wall_geoms.iter_mut().enumerate() {
            *id = model.id(Obj::Geom, &format!("stand_wall{i}"))?;
        }
        self.stand_mount = model.id(Obj::Site, "stand_mount_site")?;
        for (id, (name, _)) in self.frame_sites.iter_mut().zip(FRAME_SITES) {
            *id = model.id(Obj::Site, name)?;
        }
        self.arm_geom = model.id(Obj::Geom, "frame_horizontal_frame")?;
        self.ring_geoms =
            (0..RING_BOXES).map(|i| model.id(Obj::Geom, &format!("tool_hole1_hc_{i}"))).collect::<Result<_, _>>()?;
        self.ring_centre = model.id(Obj::Site, "tool_hole1_center")?;
        self.tool_geoms = model.body_geoms(self.tool.body);
        // robosuite's gripper `important_geoms`: each finger's collision box and pad.
        self.finger_geoms = Vec::new();
        for finger in ["robot0_finger1", "robot0_finger2"] {
            self.finger_geoms.extend(model.body_geoms(model.id(Obj::Body, finger)?));
        }
        Ok(())
    }

    fn place_objects(&self, sim: &mut Sim, rng: &mut Rng) {
        let mut draw = |(centre, tolerance): (f64, f64)| rng.uniform(centre - tolerance, centre + tolerance);
        self.stand.set_pose(
            sim,
            [STAND_XY[0], STAND_XY[1], TABLE_TOP + 0.001 + STAND_SIZE[2] / 2.0],
            [1.0, 0.0, 0.0, 0.0],
        );
        let (x, y, angle) = (draw(FRAME_PLACE[0]), draw(FRAME_PLACE[1]), draw(FRAME_PLACE[2]));
        self.frame.set_pose(sim, [x, y, frame_start_z()], frame_start_quat(angle));
        let (x, y, yaw) = (draw(TOOL_PLACE[0]), draw(TOOL_PLACE[1]), draw(TOOL_PLACE[2]));
        self.tool.set_pose(
            sim,
            [x, y, TABLE_TOP + TOOL_START_HEIGHT],
            math::quat_from_axis_angle([0.0, 0.0, 1.0], yaw),
        );
    }

    fn object_obs(&self, sim: &Sim, arms: &[ArmState]) -> Vec<f64> {
        let arm = &arms[0];
        let mut out = Vec::with_capacity(44);
        let base = math::mat_to_quat(&sim.geom_mat(self.base_geom));
        out.extend(object_in_gripper_obs(sim.geom_pos(self.base_geom), base, arm));
        let corner = self.frame_sites[2];
        out.extend(object_in_gripper_obs(sim.site_pos(corner), math::mat_to_quat(&sim.site_mat(corner)), arm));
        out.extend(object_in_gripper_obs(self.tool.pos(sim), self.tool.quat(sim), arm));
        let state = self.hang_state(sim);
        out.push(f64::from(u8::from(state.frame_assembled())));
        out.push(f64::from(u8::from(state.tool_on_frame())));
        out
    }

    fn success(&self, sim: &Sim, _arms: &[ArmState]) -> bool {
        self.hang_state(sim).success()
    }
}

/// A frame pose that puts the frame's tip into the stand's mount, upright: the frame's body
/// position and quaternion for a stand standing unrotated at `stand_pos` (its centre), the tip
/// `lift` above the base's top.
pub fn assembled_frame_pose(stand_pos: Vec3, lift: f64) -> (Vec3, Quat) {
    let base_top = stand_pos[2] - STAND_SIZE[2] / 2.0 + BASE_THICKNESS;
    let pos = [
        stand_pos[0] + MOUNT_LOCATION[0] - ROD_X,
        stand_pos[1] + MOUNT_LOCATION[1],
        base_top + lift - FRAME_TIP_SITE[2],
    ];
    (pos, [1.0, 0.0, 0.0, 0.0])
}

/// A wrench pose hanging by its larger ring from the arm of a frame at `frame_pos` (upright,
/// unrotated): handle down, the ring's axis along the arm, the ring's centre at `fraction` of
/// the way from the arm's free end to the rod and `drop` below the arm's axis.
pub fn hanging_tool_pose(frame_pos: Vec3, fraction: f64, drop: f64) -> (Vec3, Quat) {
    let arm_length = FRAME_INTERSECTION_SITE[0] - FRAME_HANG_SITE[0];
    let ring = [
        frame_pos[0] + FRAME_HANG_SITE[0] + fraction * arm_length,
        frame_pos[1],
        frame_pos[2] + FRAME_HANG_SITE[2] - drop,
    ];
    // A quarter turn about y takes the wrench's x axis to world −z (the larger ring, at −x, on
    // top) and its ring axis (z) along the arm (+x).
    let quat = math::quat_from_axis_angle([0.0, 1.0, 0.0], FRAC_PI_2);
    let pos = math::sub(ring, math::mat_vec(&math::quat_to_mat(quat), [ring_offset(0), 0.0, 0.0]));
    (pos, quat)
}

/// How far below the arm's axis the ring's centre sits when the ring's top box rests on the arm:
/// the ring's inner apothem less half the arm's thickness, and 50 µm more, so that they touch.
pub fn resting_drop() -> f64 {
    let (half, radius) = ring_boxes(0);
    radius - half[0] - FRAME_THICKNESS / 2.0 + 5e-5
}

/// The frame's yaw when inserted: its arm's free end points away from the robot (+x), so that
/// turning the lying frame upright takes the least wrist rotation and the hand, pointing along
/// −y, stays clear of the stand.
pub const INSERT_YAW: f64 = PI;
/// Where the operator holds the frame's grip (in the frame's body) and the hook's post top.
const FRAME_GRIP: Vec3 = [ROD_X, 0.0, -FRAME_THICKNESS / 2.0 + GRIP_LOCATION];
const HOOK_TOP: Vec3 = [-ROD_X, 0.0, FRAME_HEIGHT / 2.0 + HOOK_HEIGHT];
/// Height of the tool centre point while carrying the frame upright (its tip then clears the
/// stand's tube) and, lower, the wrench flat (its ring clears the hook).
const CARRY_Z: f64 = 1.2;
const TOOL_CARRY_Z: f64 = 1.1;
/// The top-down gripper yaw in the middle of the wrist's range (its last joint turns from
/// about −120° to +200° of yaw from the arm's starting pose).
const WRIST_CENTRE_YAW: f64 = 0.8;
/// The factor on the profile's action noise while centring and inserting the frame's tip and
/// lowering the ring over the hook.
const PRECISE_NOISE: f64 = 0.35;
/// The gripper commands, and the steps after which a phase that waits for something gives up
/// (some wait twice or three times as long).
const OPEN: f64 = -1.0;
const CLOSE: f64 = 1.0;
const TIMEOUT: usize = 80;
/// How far (m) the frame's tip is pushed down the tube per control step at most.
const INSERT_SPEED: f64 = 0.004;

/// What one observation tells the ToolHang operator (world frame).
#[derive(Debug, Clone, Copy)]
struct HangView {
    eef: Vec3,
    rot: Mat3,
    /// The stand's hole (the mount's axis) at the base's top, and the tube's top height.
    hole: Vec3,
    tube_top: f64,
    frame_pos: Vec3,
    frame_rot: Mat3,
    tool_pos: Vec3,
    tool_rot: Mat3,
}

impl HangView {
    fn of(obs: &crate::episode::Observation) -> Self {
        let o = &obs.low_dim["object"];
        let pose = |k: usize| (obs_vec3(&o[14 * k + 7..]), obs_rot(&o[14 * k + 10..14 * k + 14]));
        let (base, base_rot) = pose(0);
        let (corner, frame_rot) = pose(1);
        let (tool_pos, tool_rot) = pose(2);
        let base_top = math::add(base, math::mat_vec(&base_rot, [0.0, 0.0, BASE_THICKNESS / 2.0]));
        let hole = math::add(base_top, math::mat_vec(&base_rot, [MOUNT_LOCATION[0], MOUNT_LOCATION[1], 0.0]));
        HangView {
            eef: obs_vec3(&obs.low_dim["robot0_eef_pos"]),
            rot: obs_rot(&obs.low_dim["robot0_eef_quat"]),
            hole,
            tube_top: base_top[2] + STAND_SIZE[2] - BASE_THICKNESS,
            frame_pos: math::sub(corner, math::mat_vec(&frame_rot, FRAME_INTERSECTION_SITE)),
            frame_rot,
            tool_pos,
            tool_rot,
        }
    }

    fn frame_point(&self, local: Vec3) -> Vec3 {
        math::add(self.frame_pos, math::mat_vec(&self.frame_rot, local))
    }

    fn ring(&self) -> Vec3 {
        math::add(self.tool_pos, math::mat_vec(&self.tool_rot, [ring_offset(0), 0.0, 0.0]))
    }

    /// A column of a rotation matrix (an axis of that frame in the world).
    fn axis(m: &Mat3, k: usize) -> Vec3 {
        [m[k], m[3 + k], m[6 + k]]
    }
}

/// A rotation about world z by `yaw`.
fn yaw_rot(yaw: f64) -> Mat3 {
    math::quat_to_mat(math::quat_from_axis_angle([0.0, 0.0, 1.0], yaw))
}

/// The gripper orientation that turns a held object from `current` toward `goal` (assuming the
/// grasp holds), by at most `max_step` radians per control step.
fn turn_object(gripper: &Mat3, current: &Mat3, goal: &Mat3, max_step: f64) -> (Mat3, f64) {
    let err = math::rotvec_from_mat(&math::mat_mul(goal, &math::transpose(current)));
    let angle = math::norm(err);
    let step = if angle > max_step { math::scale(err, max_step / angle) } else { err };
    let turn = math::quat_to_mat(math::quat_from_rotvec(step));
    (math::mat_mul(&turn, gripper), angle)
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum HangPhase {
    FrameApproach,
    FrameDescend,
    FrameGrasp,
    FrameLift,
    FrameTurn,
    FrameCarry,
    FrameInsert,
    FrameRelease,
    FrameBackOff,
    Home,
    ToolApproach,
    ToolDescend,
    ToolGrasp,
    ToolLift,
    ToolTurn,
    ToolCarry,
    ToolLower,
    ToolRelease,
    Retreat,
}

/// The ToolHang operator: takes the lying hook frame by its grip, turns it upright, puts its tip
/// into the stand's tube and lets go; then takes the wrench by its grip, carries its larger ring,
/// flat, over the hook's post, lowers it onto the frame's arm and lets go, so that the handle
/// swings down and the ring hangs on the arm.
pub struct ToolHangOperator {
    skill: Skill,
    rng: Rng,
    phase: HangPhase,
    steps: usize,
    hand: Hand,
    offset: Vec3,
    grasp_rot: Mat3,
    grasp_eef_z: f64,
    back_off_from: Vec3,
    backed_off: Option<Vec3>,
    /// The frame tip's lowest height so far while inserting, and the step it got there.
    lowest_tip: f64,
    stuck_since: usize,
    retries: usize,
}

impl ToolHangOperator {
    /// The operator of one episode: its noise, pauses and offsets are drawn from `seed`.
    pub fn new(profile: Profile, seed: u64) -> Self {
        let mut op = Self {
            skill: profile.params(),
            rng: Rng::stream(seed, 2),
            phase: HangPhase::FrameApproach,
            steps: 0,
            hand: Hand::default(),
            offset: [0.0; 3],
            grasp_rot: down_rot(0.0),
            grasp_eef_z: 0.0,
            back_off_from: [0.0; 3],
            backed_off: None,
            lowest_tip: f64::INFINITY,
            stuck_since: 0,
            retries: 0,
        };
        op.new_attempt();
        op
    }

    fn new_attempt(&mut self) {
        let s = self.skill.offset * 0.5;
        self.offset = [s * self.rng.normal(), s * self.rng.normal(), 0.0];
    }

    fn enter(&mut self, phase: HangPhase) {
        self.phase = phase;
        self.steps = 0;
        self.hand.maybe_hesitate(&self.skill, &mut self.rng);
    }

    /// The current phase, for diagnostics (`frame_approach`, ..., `tool_lower`, `retreat`).
    pub fn phase_name(&self) -> String {
        let mut name = String::new();
        for (i, c) in format!("{:?}", self.phase).chars().enumerate() {
            if c.is_uppercase() && i > 0 {
                name.push('_');
            }
            name.push(c.to_ascii_lowercase());
        }
        name
    }

    /// The action for the next control step.
    pub fn act(&mut self, obs: &crate::episode::Observation) -> Vec<f32> {
        let v = HangView::of(obs);
        self.steps += 1;
        let (target, rot, grip) = self.plan(&v);
        let near = !matches!(self.phase, HangPhase::FrameApproach | HangPhase::ToolApproach | HangPhase::Retreat);
        // The insertions need a steadier hand than a grasp: a third of the noise near objects.
        let precise = matches!(self.phase, HangPhase::FrameCarry | HangPhase::FrameInsert | HangPhase::ToolLower);
        let skill = Skill { noise: self.skill.noise * if precise { PRECISE_NOISE } else { 1.0 }, ..self.skill };
        let action = self.hand.action_to(&skill, &mut self.rng, v.eef, &v.rot, target, &rot, grip, near);
        action.iter().map(|&x| x.clamp(-1.0, 1.0) as f32).collect()
    }

    /// A top-down gripper orientation whose x axis lies along `line` (either way, the one nearer
    /// the gripper's yaw now).
    fn along(v: &HangView, line: Vec3) -> Mat3 {
        let yaw = nearest_symmetric(line[1].atan2(line[0]), PI, math::yaw_of(&v.rot));
        down_rot(yaw)
    }

    /// The wrench's goal yaw: its handle from the ring out past the arm's free end, flat.
    fn tool_goal_yaw(v: &HangView) -> f64 {
        let out = math::sub(v.frame_point(FRAME_HANG_SITE), v.frame_point(FRAME_INTERSECTION_SITE));
        out[1].atan2(out[0])
    }

    /// The top-down orientation to take the wrench's grip at: along the handle, the way round
    /// that keeps the gripper's yaw nearest the middle of the wrist's range both now and once
    /// the wrench is turned to its goal yaw.
    fn tool_grasp_rot(&self, v: &HangView) -> Mat3 {
        let handle = HangView::axis(&v.tool_rot, 0);
        let line = handle[1].atan2(handle[0]);
        let turn = math::wrap_angle(Self::tool_goal_yaw(v) - line);
        let cost = |yaw: f64| (yaw - WRIST_CENTRE_YAW).abs().max((yaw + turn - WRIST_CENTRE_YAW).abs());
        let yaw = [line, line + PI, line - PI]
            .into_iter()
            .min_by(|a, b| cost(*a).total_cmp(&cost(*b)))
            .expect("three candidates");
        down_rot(yaw)
    }

    /// Down onto `grip` (the tool centre point `depth` above it), only while centred over it;
    /// then `next`.
    fn descend(&mut self, v: &HangView, grip: Vec3, depth: f64, next: HangPhase) -> (Vec3, Mat3, f64) {
        let mut target = math::add(grip, [0.0, 0.0, depth]);
        let err = math::sub(target, v.eef);
        if err[0].hypot(err[1]) > 0.004 {
            target[2] = v.eef[2];
        }
        if (err[0].hypot(err[1]) < 0.005 && err[2].abs() < 0.003) || self.steps > 40 {
            self.enter(next);
        }
        (target, self.grasp_rot, OPEN)
    }

    /// Closing the fingers on `grip` for 10 steps; then `next`.
    fn close_on(&mut self, v: &HangView, grip: Vec3, depth: f64, next: HangPhase) -> (Vec3, Mat3, f64) {
        if self.steps >= 10 {
            self.grasp_eef_z = v.eef[2];
            self.enter(next);
        }
        (math::add(grip, [0.0, 0.0, depth]), self.grasp_rot, CLOSE)
    }

    /// Straight up toward `z`; `next` (which turns the object) once `turn_above` over where
    /// the fingers closed.
    fn lift(&mut self, v: &HangView, z: f64, turn_above: f64, next: HangPhase) -> (Vec3, Mat3, f64) {
        if v.eef[2] - self.grasp_eef_z > turn_above || self.steps > TIMEOUT {
            self.enter(next);
        }
        ([v.eef[0], v.eef[1], z], self.grasp_rot, CLOSE)
    }

    /// Opening the fingers where the hand is, for 10 steps; then `next`, which backs away from
    /// where they opened.
    fn let_go(&mut self, v: &HangView, next: HangPhase) -> (Vec3, Mat3, f64) {
        if self.steps >= 10 {
            self.back_off_from = v.eef;
            self.enter(next);
        }
        (v.eef, v.rot, OPEN)
    }

    fn plan(&mut self, v: &HangView) -> (Vec3, Mat3, f64) {
        let (open, close) = (OPEN, CLOSE);
        let timeout = TIMEOUT;
        let steps = self.steps;
        match self.phase {
            HangPhase::FrameApproach => {
                let grip = math::add(v.frame_point(FRAME_GRIP), self.offset);
                let rot = Self::along(v, HangView::axis(&v.frame_rot, 2));
                let target = math::add(grip, [0.0, 0.0, 0.08]);
                let err = math::sub(target, v.eef);
                let rot_err = math::norm(math::orientation_error(&rot, &v.rot));
                if (err[0].hypot(err[1]) < 0.006 && err[2].abs() < 0.02 && rot_err < 0.08) || steps > timeout {
                    self.grasp_rot = rot;
                    self.enter(HangPhase::FrameDescend);
                }
                (target, rot, open)
            }
            HangPhase::FrameDescend => {
                self.descend(v, math::add(v.frame_point(FRAME_GRIP), self.offset), 0.003, HangPhase::FrameGrasp)
            }
            HangPhase::FrameGrasp => {
                self.close_on(v, math::add(v.frame_point(FRAME_GRIP), self.offset), 0.003, HangPhase::FrameLift)
            }
            // Turn it upright once its tip clears the table as it swings down.
            HangPhase::FrameLift => self.lift(v, CARRY_Z, 0.15, HangPhase::FrameTurn),
            HangPhase::FrameTurn | HangPhase::FrameCarry | HangPhase::FrameInsert => {
                let goal = yaw_rot(INSERT_YAW);
                let (rot, angle) = turn_object(&v.rot, &v.frame_rot, &goal, 0.1);
                let tip = v.frame_point(FRAME_TIP_SITE);
                let off = math::sub(v.hole, tip);
                let centred = off[0].hypot(off[1]);
                let target = match self.phase {
                    HangPhase::FrameTurn => {
                        if angle < 0.15 || steps > 2 * timeout {
                            self.enter(HangPhase::FrameCarry);
                        }
                        [v.eef[0], v.eef[1], CARRY_Z]
                    }
                    HangPhase::FrameCarry => {
                        let above = v.tube_top + 0.015 - tip[2];
                        if (centred < 0.0015 && above.abs() < 0.005 && angle < 0.03) || steps > 2 * timeout {
                            self.lowest_tip = f64::INFINITY;
                            self.stuck_since = 0;
                            self.enter(HangPhase::FrameInsert);
                        }
                        math::add(v.eef, [off[0], off[1], above])
                    }
                    _ => {
                        let inside = tip[2] < v.tube_top - 0.01;
                        let mut down = (v.hole[2] + 0.002 - tip[2]).max(-INSERT_SPEED);
                        if centred > 0.0015 && !inside {
                            down = 0.0;
                        }
                        // In the tube, keep the rod's top over the hole (the tube holds the
                        // tip): pushing the tip sideways would tilt the rod against a wall.
                        let off = if inside { math::sub(v.hole, v.frame_point(FRAME_INTERSECTION_SITE)) } else { off };
                        if tip[2] < self.lowest_tip - 0.002 {
                            self.lowest_tip = tip[2];
                            self.stuck_since = steps;
                        }
                        if tip[2] < v.hole[2] + 0.008 || steps > 3 * timeout {
                            self.enter(HangPhase::FrameRelease);
                        } else if steps - self.stuck_since > 15 && self.retries < 3 {
                            // Stuck against a wall: out of the tube, centre again, retry.
                            self.retries += 1;
                            self.lowest_tip = f64::INFINITY;
                            self.enter(HangPhase::FrameCarry);
                        }
                        math::add(v.eef, [off[0], off[1], down])
                    }
                };
                (target, rot, close)
            }
            HangPhase::FrameRelease => self.let_go(v, HangPhase::FrameBackOff),
            HangPhase::FrameBackOff => {
                // Straight back out along the gripper's axis, then up.
                if self.backed_off.is_none() {
                    let back = math::sub(self.back_off_from, math::scale(HangView::axis(&v.rot, 2), 0.1));
                    if math::norm(math::sub(back, v.eef)) < 0.02 || steps > timeout {
                        self.backed_off = Some(back);
                    }
                    return (back, v.rot, open);
                }
                let back = self.backed_off.unwrap_or(v.eef);
                let target = [back[0], back[1], CARRY_Z];
                if (CARRY_Z - v.eef[2]).abs() < 0.03 || steps > 2 * timeout {
                    self.enter(HangPhase::Home);
                }
                (target, v.rot, open)
            }
            HangPhase::Home => {
                // Pointing down again, at the yaw the arm starts at, before turning to the
                // wrench: the wrist then has its range for the wrench's turn.
                let (rot, err) = turn_object(&v.rot, &v.rot, &down_rot(0.0), 0.3);
                if err < 0.1 || steps > 2 * timeout {
                    self.new_attempt();
                    self.enter(HangPhase::ToolApproach);
                }
                ([v.eef[0], v.eef[1], CARRY_Z], rot, open)
            }
            HangPhase::ToolApproach => {
                let grip = math::add(v.tool_pos, self.offset);
                let rot = self.tool_grasp_rot(v);
                let target = math::add(grip, [0.0, 0.0, 0.08]);
                let err = math::sub(target, v.eef);
                let (step_rot, rot_err) = turn_object(&v.rot, &v.rot, &rot, 0.3);
                if (err[0].hypot(err[1]) < 0.006 && err[2].abs() < 0.02 && rot_err < 0.08) || steps > 4 * timeout {
                    self.grasp_rot = rot;
                    self.enter(HangPhase::ToolDescend);
                }
                // Turn to the grasp yaw where the hand is, then across at the carry height,
                // then down.
                let target = if rot_err > 0.3 {
                    [v.eef[0], v.eef[1], CARRY_Z]
                } else if err[0].hypot(err[1]) > 0.02 {
                    [target[0], target[1], CARRY_Z]
                } else {
                    target
                };
                (target, step_rot, open)
            }
            HangPhase::ToolDescend => self.descend(v, math::add(v.tool_pos, self.offset), 0.004, HangPhase::ToolGrasp),
            HangPhase::ToolGrasp => self.close_on(v, math::add(v.tool_pos, self.offset), 0.004, HangPhase::ToolLift),
            // Turn it once it is off the table.
            HangPhase::ToolLift => self.lift(v, TOOL_CARRY_Z, 0.05, HangPhase::ToolTurn),
            HangPhase::ToolTurn | HangPhase::ToolCarry | HangPhase::ToolLower => {
                let goal = yaw_rot(Self::tool_goal_yaw(v));
                let (rot, angle) = turn_object(&v.rot, &v.tool_rot, &goal, 0.2);
                let ring = v.ring();
                let post = v.frame_point(HOOK_TOP);
                let off = math::sub(post, ring);
                let centred = off[0].hypot(off[1]);
                let half = RINGS[0].2;
                let target = match self.phase {
                    HangPhase::ToolTurn => {
                        if angle < 0.3 || steps > 2 * timeout {
                            self.enter(HangPhase::ToolCarry);
                        }
                        [v.eef[0], v.eef[1], TOOL_CARRY_Z]
                    }
                    HangPhase::ToolCarry => {
                        let above = post[2] + half + 0.015 - ring[2];
                        if (centred < 0.002 && above.abs() < 0.005 && angle < 0.05) || steps > 2 * timeout {
                            self.enter(HangPhase::ToolLower);
                        }
                        math::add(v.eef, [off[0], off[1], above])
                    }
                    _ => {
                        let arm_top = v.frame_point([0.0, 0.0, FRAME_HEIGHT / 2.0])[2];
                        let mut down = arm_top + half + 0.002 - ring[2];
                        if centred > 0.003 && ring[2] - half > post[2] - 0.004 {
                            down = 0.0;
                        }
                        if ring[2] - half < arm_top + 0.004 || steps > 2 * timeout {
                            self.enter(HangPhase::ToolRelease);
                        }
                        math::add(v.eef, [off[0], off[1], down.max(-0.02)])
                    }
                };
                (target, rot, close)
            }
            HangPhase::ToolRelease => self.let_go(v, HangPhase::Retreat),
            HangPhase::Retreat => {
                // Straight up off the grip, then back toward the robot, and stay there.
                let up = math::add(self.back_off_from, [0.0, 0.0, 0.1]);
                let target = if v.eef[2] < up[2] - 0.03 { up } else { math::add(up, [-0.1, 0.0, 0.0]) };
                (target, v.rot, open)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use std::f64::consts::FRAC_PI_3;

    use super::*;
    use crate::sim::env::scene_xml;

    /// The task bound to its compiled scene, with a state whose arm is far from the objects.
    fn scene() -> (ToolHang, Sim) {
        let mut task = ToolHang::default();
        let model = Model::from_xml(&scene_xml(&task)).unwrap();
        task.bind(&model).unwrap();
        let mut sim = Sim::new(&model);
        sim.forward();
        (task, sim)
    }

    fn far_arm() -> Vec<ArmState> {
        vec![ArmState {
            eef_pos: [-0.5, 0.5, 1.4],
            eef_rot: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            gripper_qpos: [0.0; 2],
        }]
    }

    const STAND: Vec3 = [STAND_XY[0], STAND_XY[1], TABLE_TOP + 0.001 + STAND_SIZE[2] / 2.0];

    /// Poses the three objects (frame tip `lift` above the base, the ring at `fraction` along the
    /// arm, `drop` below it) and recomputes positions and contacts without stepping.
    fn pose(task: &ToolHang, sim: &mut Sim, lift: f64, fraction: f64, drop: f64, frame_shift: Vec3) {
        let [stand, frame, tool] = task.objects();
        stand.set_pose(sim, STAND, [1.0, 0.0, 0.0, 0.0]);
        let (frame_pos, frame_quat) = assembled_frame_pose(STAND, lift);
        let frame_pos = math::add(frame_pos, frame_shift);
        frame.set_pose(sim, frame_pos, frame_quat);
        let (tool_pos, tool_quat) = hanging_tool_pose(frame_pos, fraction, drop);
        tool.set_pose(sim, tool_pos, tool_quat);
        sim.forward();
    }

    #[test]
    fn robosuite_geometry_numbers() {
        // The values robosuite 1.5.2 compiles for ToolHang (its model's geom sizes and positions).
        let (half, radius) = ring_boxes(0);
        assert!((half[0] - 0.003234).abs() < 1e-6 && (half[1] - 0.006697).abs() < 1e-6, "{half:?}");
        assert!((radius - 0.012934).abs() < 1e-6, "{radius}");
        assert!((ring_offset(0) + 0.09353).abs() < 1e-5 && (ring_offset(1) - 0.09288).abs() < 1e-5);
        assert!((frame_start_z() - 0.8415).abs() < 1e-4, "{}", frame_start_z());
        assert!((FRAME_TIP_SITE[2] + 0.13445).abs() < 1e-6);
        // The frame's starting quaternion at the centre of its range, as robosuite writes it.
        let q = frame_start_quat(-FRAC_PI_3);
        for (got, want) in q.iter().zip([0.18301, -0.18301, -0.68301, 0.68301]) {
            assert!((got - want).abs() < 1e-5, "{q:?}");
        }
    }

    #[test]
    fn masses_follow_robosuite_densities() {
        let (task, sim) = scene();
        let [stand, frame, tool] = task.objects();
        // robosuite's compiled masses: stand 8.76 kg, frame 28.95 g, wrench 9.70 + 5.94 + 18.48
        // + 144 g.
        for (object, want) in [(stand, 8.76), (frame, 0.02895), (tool, 0.0097 + 0.00594 + 0.01848 + 0.144)] {
            let got = sim.body_mass(object.body);
            assert!((got - want).abs() / want < 0.01, "mass {got} vs robosuite's {want}");
        }
    }

    #[test]
    fn a_hung_tool_on_an_assembled_frame_succeeds() {
        let (task, mut sim) = scene();
        pose(&task, &mut sim, 0.002, 0.3, resting_drop(), [0.0; 3]);
        let state = task.hang_state(&sim);
        assert!(state.frame_assembled(), "{state:?}");
        assert!(state.ring_touches_arm && !state.fingers_touch_tool, "{state:?}");
        assert!(state.tool_on_frame(), "{state:?}");
        assert!(task.success(&sim, &far_arm()));
        let obs = task.object_obs(&sim, &far_arm());
        assert_eq!(obs.len(), 44);
        assert_eq!(&obs[42..], &[1.0, 1.0]);
    }

    #[test]
    fn near_misses_fail() {
        let (task, mut sim) = scene();
        // The frame's tip 6 cm above the base: not inserted (the tool still hangs on it).
        pose(&task, &mut sim, 0.06, 0.3, resting_drop(), [0.0; 3]);
        let state = task.hang_state(&sim);
        assert!(!state.frame_assembled() && state.tool_on_frame(), "{state:?}");
        // The rod 1 cm beside the tube: not between the walls.
        pose(&task, &mut sim, 0.002, 0.3, resting_drop(), [0.01, 0.0, 0.0]);
        assert!(!task.hang_state(&sim).frame_assembled());
        // The ring 2 mm above resting: around the arm, but touching it nowhere.
        pose(&task, &mut sim, 0.002, 0.3, resting_drop() - 0.002, [0.0; 3]);
        let state = task.hang_state(&sim);
        assert!(state.frame_assembled() && !state.ring_touches_arm && !state.tool_on_frame(), "{state:?}");
        // The ring beyond the arm's free end (past the catch): not inserted.
        pose(&task, &mut sim, 0.002, -0.1, resting_drop(), [0.0; 3]);
        assert!(!task.hang_state(&sim).tool_on_frame());
        assert!(!task.success(&sim, &far_arm()));
        // A stand lying on its side is not upright.
        let mut state = {
            pose(&task, &mut sim, 0.002, 0.3, resting_drop(), [0.0; 3]);
            task.hang_state(&sim)
        };
        assert!(state.success());
        state.stand_mount = math::add(state.base, [0.1, 0.0, 0.02]);
        assert!(!state.frame_assembled());
        // A finger touching the wrench: it is held, not hung.
        let mut held = task.hang_state(&sim);
        held.fingers_touch_tool = true;
        assert!(!held.tool_on_frame());
    }

    #[test]
    fn reset_places_the_objects_as_robosuite_does() {
        let (task, mut sim) = scene();
        let mut rng = Rng::new(3);
        task.place_objects(&mut sim, &mut rng);
        sim.forward();
        let [stand, frame, tool] = task.objects();
        let s = stand.pos(&sim);
        assert!(math::norm(math::sub(s, [-0.08, 0.0, 0.881])) < 1e-9, "{s:?}");
        let f = frame.pos(&sim);
        assert!((f[0] + 0.04).abs() <= 0.02 && (f[1] + 0.24).abs() <= 0.02 && (f[2] - 0.8415).abs() < 1e-4);
        let t = tool.pos(&sim);
        assert!((t[0] - 0.04).abs() <= 0.02 && (t[1] + 0.2).abs() <= 0.02 && (t[2] - 0.841).abs() < 1e-9);
        let state = task.hang_state(&sim);
        assert!(!state.frame_assembled() && !state.tool_on_frame());
    }
}
