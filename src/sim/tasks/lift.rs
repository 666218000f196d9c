//! Lift: pick up a cube and raise it (robosuite `Lift`, robomimic's Lift). Table 0.8 × 0.8 m
//! with its top at 0.8 m; the cube's half-extents are drawn from U[0.020, 0.022] m per axis and
//! its centre from ±0.03 m around the table centre with a random yaw. Success: the cube's centre
//! is more than 0.04 m above the table top. Object observation (10-D): `cube_pos` (3),
//! `cube_quat` (4, xyzw), `gripper_to_cube_pos` = cube − eef (3), as robosuite's `lift.py`. The scripted operator
//! ([`LiftScript`]) grips the cube across two faces and raises it 12 cm; there is nothing to place.

use std::f64::consts::FRAC_PI_2;

use super::{FreeObject, random_yaw};
use crate::sim::demo::{Placing, Script, View, nearest_symmetric};
use crate::sim::env::{ArmState, Task};
use crate::sim::math::{self, Vec3};
use crate::sim::mj::{MjError, Model, Obj, Sim};
use crate::sim::panda::ArmMount;
use crate::sim::rng::Rng;

pub const TABLE_TOP: f64 = 0.8;
pub const TABLE_SIZE: Vec3 = [0.8, 0.8, 0.05];
pub const CUBE_HALF_RANGE: (f64, f64) = (0.020, 0.022);
pub const PLACEMENT_RANGE: f64 = 0.03;
pub const LIFT_HEIGHT: f64 = 0.04;
/// robosuite's `BoxObject` density (kg/m³): the cube's mass follows its drawn size.
pub const CUBE_DENSITY: f64 = 1000.0;

/// Mass (kg) and diagonal inertia (kg m²) of a solid box of half-extents `half` at
/// [`CUBE_DENSITY`], as MuJoCo computes them from a geom.
pub fn cube_inertial(half: Vec3) -> (f64, Vec3) {
    let mass = CUBE_DENSITY * 8.0 * half[0] * half[1] * half[2];
    let [x, y, z] = half.map(|h| h * h);
    (mass, [mass / 3.0 * (y + z), mass / 3.0 * (x + z), mass / 3.0 * (x + y)])
}

/// The success check: cube centre height above the table top by more than 0.04 m.
pub fn cube_lifted(cube_z: f64) -> bool {
    cube_z > TABLE_TOP + LIFT_HEIGHT
}

#[derive(Debug, Default)]
pub struct Lift {
    cube: FreeObject,
    cube_geom: usize,
}

impl Task for Lift {
    fn name(&self) -> &'static str {
        "lift"
    }

    fn arms(&self) -> Vec<ArmMount> {
        vec![ArmMount::new(0, [-0.16 - TABLE_SIZE[0] / 2.0, 0.0, super::BASE_HEIGHT], 0.0)]
    }

    fn world_xml(&self) -> String {
        let h = CUBE_HALF_RANGE.1;
        let mut xml = super::table_xml([0.0, 0.0, TABLE_TOP], TABLE_SIZE, "1 0.005 0.0001");
        xml.push_str(&super::cameras_xml([0.5, 0.0, 1.35]));
        xml.push_str(&format!(
            "<body name=\"cube\" pos=\"0 0 {}\">\n<freejoint name=\"cube_joint\"/>\n\
             <geom name=\"cube_geom\" type=\"box\" size=\"{h} {h} {h}\" density=\"{CUBE_DENSITY}\" \
             friction=\"1 0.005 0.0001\" condim=\"3\" rgba=\"0.85 0.15 0.15 1\"/>\n</body>\n",
            TABLE_TOP + h
        ));
        xml
    }

    fn bind(&mut self, model: &Model) -> Result<(), MjError> {
        self.cube = FreeObject::resolve(model, "cube", "cube_joint")?;
        self.cube_geom = model.id(Obj::Geom, "cube_geom")?;
        Ok(())
    }

    fn place_objects(&self, sim: &mut Sim, rng: &mut Rng) {
        let half: Vec3 = std::array::from_fn(|_| rng.uniform(CUBE_HALF_RANGE.0, CUBE_HALF_RANGE.1));
        sim.set_geom_size(self.cube_geom, half);
        // robosuite rebuilds the cube at every hard reset, so its mass follows the size.
        let (mass, inertia) = cube_inertial(half);
        sim.set_body_mass(self.cube.body, mass, inertia);
        let x = rng.uniform(-PLACEMENT_RANGE, PLACEMENT_RANGE);
        let y = rng.uniform(-PLACEMENT_RANGE, PLACEMENT_RANGE);
        let quat = random_yaw(rng);
        // robosuite drops objects from 1 cm above their resting height.
        self.cube.set_pose(sim, [x, y, TABLE_TOP + half[2] + 0.01], quat);
    }

    fn object_obs(&self, sim: &Sim, arms: &[ArmState]) -> Vec<f64> {
        let pos = self.cube.pos(sim);
        let quat = math::quat_to_xyzw(self.cube.quat(sim));
        let rel = math::sub(pos, arms[0].eef_pos);
        let mut out = Vec::with_capacity(10);
        out.extend_from_slice(&pos);
        out.extend_from_slice(&quat);
        out.extend_from_slice(&rel);
        out
    }

    fn success(&self, sim: &Sim, _arms: &[ArmState]) -> bool {
        cube_lifted(self.cube.pos(sim)[2])
    }
}

/// The scripted operator's decisions for Lift.
#[derive(Debug, Clone, Copy, Default)]
pub struct LiftScript;

impl Script for LiftScript {
    fn grasp_point(&self, v: &View) -> Vec3 {
        v.obj
    }

    /// A cube grips alike every quarter turn.
    fn grasp_yaw(&self, v: &View) -> f64 {
        nearest_symmetric(v.obj_yaw, FRAC_PI_2, v.eef_yaw())
    }

    /// 3 mm below the cube's centre.
    fn grasp_depth(&self) -> f64 {
        -0.003
    }

    fn miss_height(&self) -> f64 {
        0.045
    }

    fn approach_clearance(&self) -> f64 {
        0.07
    }

    fn centring_tolerance(&self) -> f64 {
        0.006
    }

    fn offset_scale(&self) -> f64 {
        1.0
    }

    /// 12 cm above where the gripper closed: well past the success height (4 cm).
    fn lift_height(&self, grasp_eef_z: f64) -> f64 {
        grasp_eef_z + 0.12
    }

    fn placing(&self) -> Option<&dyn Placing> {
        None
    }
}
