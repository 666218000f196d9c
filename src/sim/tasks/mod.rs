//! The task definitions, one module each: Lift, Can (PickPlaceCan), Square (NutAssemblySquare),
//! Transport (TwoArmTransport), ToolHang, after robomimic's versions of robosuite 1.5's environments. Shared helpers for free objects
//! and object-relative observations live here.

pub mod can;
pub mod lift;
pub mod square;
pub mod tool_hang;
pub mod transport;

use super::env::ArmState;
use super::math::{self, Quat, Vec3};
use super::mj::{MjError, Model, Obj, Sim};
use super::rng::Rng;

/// Height of robosuite's Panda base above the floor (the robot stands on a mount).
pub const BASE_HEIGHT: f64 = 0.912;

/// A free-floating object: its body and the address of its free joint in `qpos`.
#[derive(Debug, Clone, Copy, Default)]
pub struct FreeObject {
    pub body: usize,
    pub qpos: usize,
}

impl FreeObject {
    pub fn resolve(model: &Model, body: &str, joint: &str) -> Result<Self, MjError> {
        let body = model.id(Obj::Body, body)?;
        let joint = model.id(Obj::Joint, joint)?;
        Ok(Self { body, qpos: model.joint_qpos_adr(joint) })
    }

    /// Sets the object's pose (position, quaternion `[w, x, y, z]`), at rest.
    pub fn set_pose(&self, sim: &mut Sim, pos: Vec3, quat: Quat) {
        let q = sim.qpos_mut();
        q[self.qpos..self.qpos + 3].copy_from_slice(&pos);
        q[self.qpos + 3..self.qpos + 7].copy_from_slice(&quat);
    }

    pub fn pos(&self, sim: &Sim) -> Vec3 {
        sim.body_pos(self.body)
    }

    pub fn quat(&self, sim: &Sim) -> Quat {
        sim.body_quat(self.body)
    }
}

/// A random rotation about world z (robosuite's `rotation=None` samplers).
pub fn random_yaw(rng: &mut Rng) -> Quat {
    math::quat_from_axis_angle([0.0, 0.0, 1.0], rng.uniform(0.0, std::f64::consts::TAU))
}

/// Where an object's world pose (position, then `[x, y, z, w]` quaternion) starts in the 14-D
/// vector of [`object_in_gripper_obs`].
pub const POSE_IN_GRIPPER_OBS: usize = 7;

/// robosuite 1.5's 14-D object observation for a pick-and-place object (`pick_place.py`,
/// `nut_assembly.py`): the object's position in the gripper frame (3), its orientation relative
/// to the gripper (4, xyzw), then its world position (3) and quaternion (4, xyzw).
pub fn object_in_gripper_obs(pos: Vec3, quat: Quat, arm: &ArmState) -> Vec<f64> {
    let rel_pos = math::mat_t_vec(&arm.eef_rot, math::sub(pos, arm.eef_pos));
    let rel_rot = math::mat_mul(&math::transpose(&arm.eef_rot), &math::quat_to_mat(quat));
    let rel_quat = math::quat_to_xyzw(math::mat_to_quat(&rel_rot));
    let mut out = Vec::with_capacity(14);
    out.extend_from_slice(&rel_pos);
    out.extend_from_slice(&rel_quat);
    out.extend_from_slice(&pos);
    out.extend_from_slice(&math::quat_to_xyzw(quat));
    out
}

/// robosuite's "released" proxy used by PickPlace and NutAssembly: the reach reward
/// `1 − tanh(10 d)` of the closest gripper to the object is below 0.6, i.e. `d > atanh(0.4)/10`
/// (about 4.2 cm).
pub fn released(obj_pos: Vec3, arms: &[ArmState]) -> bool {
    arms.iter().all(|arm| 1.0 - (10.0 * math::norm(math::sub(arm.eef_pos, obj_pos))).tanh() < 0.6)
}

/// Table arena: a table top of `size` (full extents) whose top surface is at `top` (world),
/// legs for show.
pub fn table_xml(center: Vec3, size: Vec3, friction: &str) -> String {
    let (hx, hy, hz) = (size[0] / 2.0, size[1] / 2.0, size[2] / 2.0);
    let z = center[2] - hz;
    let mut xml = format!(
        "<body name=\"table\" pos=\"{} {} {z}\">\n\
         <geom name=\"table_collision\" class=\"fixture\" type=\"box\" size=\"{hx} {hy} {hz}\" friction=\"{friction}\" rgba=\"0.9 0.88 0.85 1\"/>\n\
         <site name=\"table_top\" pos=\"0 0 {hz}\" size=\"0.001\" rgba=\"0 0 0 0\"/>\n",
        center[0], center[1]
    );
    let leg_len = (z - hz) / 2.0;
    for (sx, sy) in [(1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0)] {
        xml.push_str(&format!(
            "<geom class=\"decor\" type=\"cylinder\" pos=\"{} {} {}\" size=\"0.025 {leg_len}\" rgba=\"0.5 0.5 0.5 1\"/>\n",
            sx * (hx - 0.1),
            sy * (hy - 0.1),
            -hz - leg_len
        ));
    }
    xml.push_str("</body>\n");
    xml
}

/// Fixed cameras in robosuite's places: `agentview` (in front, looking back at the robot)
/// and `frontview`.
pub fn cameras_xml(agentview_pos: Vec3) -> String {
    format!(
        "<camera name=\"agentview\" mode=\"fixed\" pos=\"{} {} {}\" quat=\"0.653 0.271 0.271 0.653\"/>\n\
         <camera name=\"frontview\" mode=\"fixed\" pos=\"1.6 0 1.45\" quat=\"0.56 0.43 0.43 0.56\"/>\n",
        agentview_pos[0], agentview_pos[1], agentview_pos[2]
    )
}
