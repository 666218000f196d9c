//! A simulated task as a [`pacl::episode::Environment`](crate::episode::Environment): one task
//! definition ([`Task`]), one compiled scene shared by all workers, and per worker one [`Sim`]
//! with one operational-space controller per arm. Control runs at 20 Hz over a 500 Hz physics
//! step (25 substeps, torques recomputed at every substep).
//!
//! Observations use robomimic's keys: per arm `robotK_eef_pos` (3), `robotK_eef_quat` (4,
//! `[x, y, z, w]`, the hand body's MuJoCo quaternion as robosuite reports it: continuous along a
//! trajectory), `robotK_gripper_qpos` (2), plus the task's `object` vector.

use std::collections::BTreeMap;
use std::sync::Arc;

use super::math::{self, Vec3};
use super::mj::{MjError, Model, Sim};
use super::osc::{ArmIds, Osc, OscGains};
use super::panda::{self, ArmMount};
use super::rng::Rng;
use crate::episode::{Environment, Observation, StepResult};

/// Physics steps per control step.
pub const SUBSTEPS: usize = 25;
/// Physics time step (s): 500 Hz.
pub const TIMESTEP: f64 = 0.002;
/// Control rate (Hz).
pub const CONTROL_HZ: f64 = 20.0;
/// Standard deviation of the Gaussian noise added to the home joint angles at reset (rad), as
/// robosuite's default `initialization_noise`.
pub const INIT_NOISE: f64 = 0.02;

/// What the arm and task logic see of the state after a step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmState {
    pub eef_pos: Vec3,
    pub eef_rot: math::Mat3,
    pub gripper_qpos: [f64; 2],
}

/// Why cameras could not be added to an environment.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    #[error("camera images need pacl built with `--features render` (EGL offscreen rendering)")]
    NotBuilt,
    #[error("image size {width}×{height} outside 1×1 ..= 640×480 (the scenes' offscreen buffer)")]
    Size { width: u32, height: u32 },
    #[error(transparent)]
    MuJoCo(#[from] MjError),
}

/// Why [`SimEnv::reset_to_joints`] refused the joint angles it was given.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum JointsError {
    #[error("{got} joint angles given, the task's arms have {expected} (7 per arm)")]
    Count { expected: usize, got: usize },
    #[error("arm {arm} joint {joint}: {angle} rad is outside its limits [{lo}, {hi}]")]
    OutOfRange { arm: usize, joint: usize, angle: f64, lo: f64, hi: f64 },
}

/// A task: its scene, its randomisation, its object observation and its success check.
/// Implementations are stateless apart from resolved ids, so one instance serves all workers.
pub trait Task: Send + Sync {
    fn name(&self) -> &'static str;
    /// The episode horizon in control steps: robomimic's evaluation horizon for its `ph`
    /// (proficient-human) datasets, 400 for Lift, Can and Square (700 for Transport and
    /// ToolHang); its `mh` datasets use 500 (1100). An experiment's `max_steps` overrides it.
    fn horizon(&self) -> usize {
        400
    }
    /// The arms and where they stand.
    fn arms(&self) -> Vec<ArmMount>;
    /// Scene content inside `<worldbody>` other than the arms (arena, fixtures, objects).
    fn world_xml(&self) -> String;
    /// Resolves the names the task uses in the compiled scene.
    fn bind(&mut self, model: &Model) -> Result<(), MjError>;
    /// Places the objects for a new episode (the arms are already at their initial pose).
    fn place_objects(&self, sim: &mut Sim, rng: &mut Rng);
    /// The `object` observation vector.
    fn object_obs(&self, sim: &Sim, arms: &[ArmState]) -> Vec<f64>;
    /// The success check on the current state.
    fn success(&self, sim: &Sim, arms: &[ArmState]) -> bool;
}

/// The full MJCF of a task's scene.
pub fn scene_xml(task: &dyn Task) -> String {
    let arms = task.arms();
    let mut xml = String::new();
    xml.push_str(&format!("<mujoco model=\"pacl_{}\">\n", task.name()));
    xml.push_str("<compiler angle=\"radian\" autolimits=\"true\"/>\n");
    // Air, as robosuite's `base.xml` has it (density 1.2, viscosity 2e-5): MuJoCo's fluid model
    // drags each body as the box of its inertia, and the Panda's placeholder link inertias
    // (0.05–0.3 kg m², robosuite's) make those boxes large, so the drag slows the arm's fast
    // rotations (a 0.8 wrist command turned the hand 45° in 10 steps without it, 29° with it and
    // in robosuite; docs/sim.md, "Parity"). Euler, robosuite's integrator (MuJoCo's default,
    // joint damping still implicit): `implicitfast` also differentiates the fluid forces every
    // step, which took 40 % of a Lift step (`mjd_inertiaBoxFluid`, `addJTBJ`).
    xml.push_str(&format!(
        "<option timestep=\"{TIMESTEP}\" integrator=\"Euler\" cone=\"elliptic\" impratio=\"10\" tolerance=\"1e-6\" ls_tolerance=\"0.01\" density=\"1.2\" viscosity=\"0.00002\"/>\n"
    ));
    // Offscreen rendering without shadows or multisampling, and curved primitives (the arm's
    // capsules and cylinders) tessellated in 12 slices and 6 stacks instead of MuJoCo's 28 and 16:
    // Mesa's software rasteriser is bound by vertices at 84×84, and this renders about 2× the
    // frames per second (docs/sim.md, "Rendering"), with the silhouettes' edges a few pixels off.
    xml.push_str(
        "<visual><global offwidth=\"640\" offheight=\"480\"/><quality shadowsize=\"0\" offsamples=\"0\" numslices=\"12\" numstacks=\"6\" numquads=\"1\"/></visual>\n",
    );
    xml.push_str("<default>\n");
    xml.push_str(panda::DEFAULT_CLASSES);
    xml.push_str(
        "<default class=\"fixture\"><geom contype=\"1\" conaffinity=\"1\" condim=\"3\" friction=\"1 0.005 0.0001\" rgba=\"0.75 0.7 0.6 1\"/></default>\n\
         <default class=\"decor\"><geom contype=\"0\" conaffinity=\"0\" group=\"1\" mass=\"0\"/></default>\n",
    );
    xml.push_str("</default>\n<worldbody>\n");
    xml.push_str(
        "<geom name=\"floor\" type=\"plane\" size=\"3 3 0.1\" rgba=\"0.8 0.8 0.8 1\" contype=\"1\" conaffinity=\"1\"/>\n\
         <light name=\"top\" pos=\"0 0 3\" dir=\"0 0 -1\" directional=\"true\" castshadow=\"false\"/>\n",
    );
    xml.push_str(&task.world_xml());
    for (index, mount) in arms.iter().enumerate() {
        xml.push_str(&panda::arm_body_xml(mount, index, arms.len()));
    }
    xml.push_str("</worldbody>\n<actuator>\n");
    for mount in &arms {
        xml.push_str(&panda::actuator_xml(mount));
    }
    xml.push_str("</actuator>\n</mujoco>\n");
    xml
}

/// A task with its compiled scene, shared by every worker.
#[derive(Clone)]
pub struct CompiledTask {
    pub task: Arc<dyn Task>,
    pub model: Model,
    pub mounts: Vec<ArmMount>,
    pub arm_ids: Vec<ArmIds>,
}

impl CompiledTask {
    pub fn compile(mut task: Box<dyn Task>) -> Result<Self, MjError> {
        let model = Model::from_xml(&scene_xml(task.as_ref()))?;
        task.bind(&model)?;
        let mounts = task.arms();
        let arm_ids = mounts.iter().map(|m| ArmIds::resolve(&model, m)).collect::<Result<_, _>>()?;
        Ok(Self { task: Arc::from(task), model, mounts, arm_ids })
    }
}

/// One worker's environment.
pub struct SimEnv {
    compiled: CompiledTask,
    sim: Sim,
    arms: Vec<Osc>,
    steps: usize,
    /// Cameras rendered (name, id), and the image size.
    cameras: Vec<(String, usize)>,
    image_size: (u32, u32),
    /// Whether every observation carries the cameras' images; else only `render` draws them.
    every_step: bool,
}

impl SimEnv {
    pub fn new(compiled: &CompiledTask) -> Self {
        let sim = Sim::new(&compiled.model);
        let arms = compiled
            .arm_ids
            .iter()
            .zip(&compiled.mounts)
            .map(|(ids, mount)| Osc::new(&compiled.model, ids.clone(), mount, OscGains::default()))
            .collect();
        Self {
            compiled: compiled.clone(),
            sim,
            arms,
            steps: 0,
            cameras: Vec::new(),
            image_size: (84, 84),
            every_step: true,
        }
    }

    /// Adds camera images (`agentview`, `robot0_eye_in_hand`, ...) of `width × height` to every
    /// observation. Needs the `render` cargo feature; low-dim environments render nothing.
    pub fn with_cameras(mut self, names: &[&str], width: u32, height: u32) -> Result<Self, CameraError> {
        if !cfg!(feature = "render") {
            return Err(CameraError::NotBuilt);
        }
        if width == 0 || height == 0 || width > 640 || height > 480 {
            return Err(CameraError::Size { width, height });
        }
        self.cameras = names
            .iter()
            .map(|n| Ok((n.to_string(), self.compiled.model.id(super::mj::Obj::Camera, n)?)))
            .collect::<Result<_, MjError>>()?;
        self.image_size = (width, height);
        Ok(self)
    }

    /// Renders the cameras set by [`with_cameras`](Self::with_cameras) only when
    /// [`Environment::render`] asks (observations carry no images): what an evaluation, which
    /// records nothing, needs for the frames its policy reads.
    pub fn on_demand(mut self) -> Self {
        self.every_step = false;
        self
    }

    pub fn task(&self) -> &dyn Task {
        self.compiled.task.as_ref()
    }

    pub fn sim(&self) -> &Sim {
        &self.sim
    }

    pub fn sim_mut(&mut self) -> &mut Sim {
        &mut self.sim
    }

    pub fn arm_states(&self) -> Vec<ArmState> {
        self.arms
            .iter()
            .map(|osc| {
                let ids = &osc.ids;
                let q = self.sim.qpos();
                ArmState {
                    eef_pos: self.sim.site_pos(ids.ee_site),
                    eef_rot: self.sim.site_mat(ids.ee_site),
                    gripper_qpos: [q[ids.finger_qpos[0]], q[ids.finger_qpos[1]]],
                }
            })
            .collect()
    }

    /// The observation of the current state.
    pub fn observe(&self) -> Observation {
        let arms = self.arm_states();
        let mut low_dim = BTreeMap::new();
        for ((mount, arm), osc) in self.compiled.mounts.iter().zip(&arms).zip(&self.arms) {
            let p = &mount.prefix;
            // MuJoCo composes body quaternions along the chain without fixing a sign, so the
            // reading is continuous; one converted from the rotation matrix (w ≥ 0) flips sign
            // near a top-down hand (a 180° rotation, w ≈ 0) on every small wrist tilt.
            let quat = math::quat_to_xyzw(self.sim.body_quat(osc.ids.hand_body));
            low_dim.insert(format!("{p}eef_pos"), arm.eef_pos.iter().map(|&x| x as f32).collect());
            low_dim.insert(format!("{p}eef_quat"), quat.iter().map(|&x| x as f32).collect());
            low_dim.insert(format!("{p}gripper_qpos"), arm.gripper_qpos.iter().map(|&x| x as f32).collect());
        }
        let object = self.task().object_obs(&self.sim, &arms);
        low_dim.insert("object".to_string(), object.iter().map(|&x| x as f32).collect());
        Observation { low_dim, images: BTreeMap::new() }
    }

    /// [`observe`](Self::observe) plus the configured camera images when they are rendered
    /// every step.
    fn observe_with_images(&mut self) -> Observation {
        let mut obs = self.observe();
        if self.every_step {
            obs.images = self.render_cameras();
        }
        obs
    }

    /// The configured cameras' images of the current state (none in a build without `render`,
    /// where no camera can be configured).
    fn render_cameras(&mut self) -> BTreeMap<String, crate::episode::Image> {
        #[cfg_attr(not(feature = "render"), allow(unused_mut))]
        let mut images = BTreeMap::new();
        #[cfg(feature = "render")]
        for (name, id) in &self.cameras {
            let (width, height) = self.image_size;
            // A camera that rendered once keeps working; a failure here is a broken GL setup.
            let rgb = self.sim.render_rgb(*id, width, height).unwrap_or_else(|e| panic!("camera `{name}`: {e}"));
            images.insert(name.clone(), crate::episode::Image { width, height, rgb });
        }
        images
    }

    /// The task's success check on the current state.
    pub fn is_success(&self) -> bool {
        self.task().success(&self.sim, &self.arm_states())
    }

    /// Goal poses of the arms' controllers (for tests and diagnostics).
    pub fn controller(&self, arm: usize) -> &Osc {
        &self.arms[arm]
    }

    /// Resets for a new episode as [`Environment::reset`] does with `seed` (the same object
    /// placement), but with the arms' joints at `joints` (7 angles per arm, in arm order, in
    /// radians) instead of the noisy home pose: the controllers' goals and null-space targets
    /// start from them. Refuses a wrong count or an angle outside its joint's limits.
    pub fn reset_to_joints(&mut self, seed: u64, joints: &[f64]) -> Result<Observation, JointsError> {
        let expected = 7 * self.arms.len();
        if joints.len() != expected {
            return Err(JointsError::Count { expected, got: joints.len() });
        }
        for (i, &angle) in joints.iter().enumerate() {
            let (lo, hi) = panda::JOINT_LIMITS[i % 7];
            if !(lo..=hi).contains(&angle) {
                return Err(JointsError::OutOfRange { arm: i / 7, joint: i % 7 + 1, angle, lo, hi });
            }
        }
        Ok(self.reset_with(seed, Some(joints)))
    }

    /// The observation keys in robosuite's order (its observation dictionary's: each arm's
    /// `eef_pos`, `eef_quat`, `gripper_qpos` in arm order, then `object`); an
    /// [`Observation`]'s map holds them sorted by name instead.
    pub fn observation_keys(&self) -> Vec<String> {
        let mut keys: Vec<String> = self
            .compiled
            .mounts
            .iter()
            .flat_map(|m| ["eef_pos", "eef_quat", "gripper_qpos"].map(|k| format!("{}{k}", m.prefix)))
            .collect();
        keys.push("object".to_string());
        keys
    }

    /// [`Environment::reset`], with the arms' joints overridden by `joints` when given. The
    /// initial-pose noise is drawn either way, so the objects land where `seed` puts them.
    fn reset_with(&mut self, seed: u64, joints: Option<&[f64]>) -> Observation {
        let mut rng = Rng::stream(seed, 1);
        self.sim.reset();
        for (arm, osc) in self.arms.iter().enumerate() {
            let ids = osc.ids.clone();
            let q = self.sim.qpos_mut();
            for k in 0..7 {
                let (lo, hi) = panda::JOINT_LIMITS[k];
                let noisy = (panda::HOME_QPOS[k] + INIT_NOISE * rng.normal()).clamp(lo, hi);
                q[ids.qpos[k]] = joints.map_or(noisy, |j| j[7 * arm + k]);
            }
            q[ids.finger_qpos[0]] = panda::FINGER_INIT_QPOS;
            q[ids.finger_qpos[1]] = -panda::FINGER_INIT_QPOS;
        }
        let task = self.compiled.task.clone();
        task.place_objects(&mut self.sim, &mut rng);
        self.sim.forward();
        for osc in &mut self.arms {
            osc.reset(&self.sim);
        }
        self.steps = 0;
        self.observe_with_images()
    }

    /// Runs the physics for one control step with the controllers' current goals. Each substep
    /// computes the state's poses, mass matrix and bias forces first (`step1`), the torques from
    /// them, then integrates (`step2`): the controller never reads the previous substep's.
    pub fn run_substeps(&mut self) {
        for _ in 0..SUBSTEPS {
            self.sim.step1();
            for osc in &mut self.arms {
                osc.apply(&mut self.sim);
            }
            self.sim.step2();
        }
    }
}

impl Environment for SimEnv {
    fn action_dim(&self) -> usize {
        7 * self.arms.len()
    }

    fn horizon(&self) -> usize {
        self.task().horizon()
    }

    fn control_hz(&self) -> f64 {
        CONTROL_HZ
    }

    fn reset(&mut self, seed: u64) -> Observation {
        self.reset_with(seed, None)
    }

    fn render(&mut self) -> BTreeMap<String, crate::episode::Image> {
        self.render_cameras()
    }

    fn step(&mut self, action: &[f32]) -> StepResult {
        assert_eq!(action.len(), self.action_dim(), "action dimension");
        for (k, osc) in self.arms.iter_mut().enumerate() {
            osc.set_action(&self.sim, &action[7 * k..7 * (k + 1)]);
        }
        self.run_substeps();
        // Poses after the last step are those of the state before it; refresh them.
        self.sim.update_poses();
        self.steps += 1;
        let success = self.is_success();
        StepResult { observation: self.observe_with_images(), success, done: success || self.steps >= self.horizon() }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::mj::Obj;

    /// A task whose only purpose is to place two arms: the second arm is a parameter of the
    /// same generator, not a copy (Transport will use this).
    struct TwoArms;

    impl Task for TwoArms {
        fn name(&self) -> &'static str {
            "two_arms"
        }
        fn arms(&self) -> Vec<ArmMount> {
            vec![
                ArmMount::new(0, [0.0, -0.6, 0.912], std::f64::consts::FRAC_PI_2),
                ArmMount::new(1, [0.0, 0.6, 0.912], -std::f64::consts::FRAC_PI_2),
            ]
        }
        fn world_xml(&self) -> String {
            String::new()
        }
        fn bind(&mut self, _model: &Model) -> Result<(), MjError> {
            Ok(())
        }
        fn place_objects(&self, _sim: &mut Sim, _rng: &mut Rng) {}
        fn object_obs(&self, _sim: &Sim, arms: &[ArmState]) -> Vec<f64> {
            arms.iter().flat_map(|a| a.eef_pos).collect()
        }
        fn success(&self, _sim: &Sim, _arms: &[ArmState]) -> bool {
            false
        }
    }

    #[test]
    fn a_second_arm_is_a_prefix_and_a_base_pose() {
        let compiled = CompiledTask::compile(Box::new(TwoArms)).unwrap();
        compiled.model.id(Obj::Body, "robot1_base").unwrap();
        compiled.model.id(Obj::Site, "robot1_ee").unwrap();
        let mut env = SimEnv::new(&compiled);
        assert_eq!(env.action_dim(), 14);
        let obs = env.reset(0);
        assert_eq!(obs.low_dim["robot1_eef_pos"].len(), 3);
        // Both arms hold their poses under zero actions, each through its own controller.
        let mut action = vec![0.0f32; 14];
        action[6] = -1.0;
        action[13] = -1.0;
        let after = (0..5).fold(obs.clone(), |_, _| env.step(&action).observation);
        for key in ["robot0_eef_pos", "robot1_eef_pos"] {
            let drift: f32 = obs.low_dim[key].iter().zip(&after.low_dim[key]).map(|(a, b)| (a - b).abs()).sum();
            assert!(drift < 0.01, "{key} drifted {drift}");
        }
        // Mirror-image mounts: the hands start on opposite sides of y = 0.
        assert!(obs.low_dim["robot0_eef_pos"][1] < 0.0 && obs.low_dim["robot1_eef_pos"][1] > 0.0);
    }

    #[test]
    fn reset_to_joints_starts_there_and_places_objects_as_the_seed_does() {
        let mut env = crate::sim::make_env(crate::sim::TaskId::Lift).unwrap();
        let by_seed = env.reset(3);
        let ids = env.controller(0).ids.clone();
        let noisy: Vec<f64> = ids.qpos.iter().map(|&a| env.sim().qpos()[a]).collect();
        // The seed's own joint angles reproduce the seed's reset exactly.
        assert_eq!(env.reset_to_joints(3, &noisy).unwrap(), by_seed);
        let q = [0.1, 0.3, -0.1, -2.0, 0.05, 2.4, 0.6];
        let obs = env.reset_to_joints(3, &q).unwrap();
        let got: Vec<f64> = ids.qpos.iter().map(|&a| env.sim().qpos()[a]).collect();
        assert_eq!(got, q);
        assert_ne!(obs.low_dim["robot0_eef_pos"], by_seed.low_dim["robot0_eef_pos"]);
        // The cube's pose (the first 7 of Lift's `object`) is the seed's.
        assert_eq!(obs.low_dim["object"][..7], by_seed.low_dim["object"][..7]);
        assert_eq!(env.reset_to_joints(3, &q[..6]).unwrap_err(), JointsError::Count { expected: 7, got: 6 });
        let mut far = q;
        far[3] = 0.5;
        assert!(matches!(env.reset_to_joints(3, &far), Err(JointsError::OutOfRange { arm: 0, joint: 4, .. })));
        assert_eq!(env.observation_keys(), ["robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "object"]);
    }
}
