//! The one module that uses `mujoco_rs`: a compiled scene ([`Model`]) and one simulation state
//! over it ([`Sim`]), exposing only what the tasks, the controller and the benchmark need
//! (positions, velocities, site and body poses, site Jacobians, the joint-space mass matrix,
//! bias forces, controls, contacts) in the project's own plain types. Everything else in the
//! crate speaks these types, so the MuJoCo binding can change in one place.

use std::sync::Arc;

use mujoco_rs::prelude::*;

use super::math::{Mat3, Quat, Vec3};

/// Errors raised while compiling a scene or resolving names in it.
#[derive(Debug, thiserror::Error)]
pub enum MjError {
    #[error("MuJoCo could not compile the scene: {0}")]
    Compile(String),
    #[error("the scene has no {kind} named `{name}`")]
    MissingName { kind: &'static str, name: String },
    #[error("offscreen rendering failed: {0}")]
    Render(String),
}

/// Kinds of named objects looked up in a scene.
#[derive(Debug, Clone, Copy)]
pub enum Obj {
    Body,
    Joint,
    Geom,
    Site,
    Actuator,
    Camera,
}

impl Obj {
    fn raw(self) -> MjtObjBase {
        match self {
            Obj::Body => MjtObjBase::mjOBJ_BODY,
            Obj::Joint => MjtObjBase::mjOBJ_JOINT,
            Obj::Geom => MjtObjBase::mjOBJ_GEOM,
            Obj::Site => MjtObjBase::mjOBJ_SITE,
            Obj::Actuator => MjtObjBase::mjOBJ_ACTUATOR,
            Obj::Camera => MjtObjBase::mjOBJ_CAMERA,
        }
    }

    fn label(self) -> &'static str {
        match self {
            Obj::Body => "body",
            Obj::Joint => "joint",
            Obj::Geom => "geom",
            Obj::Site => "site",
            Obj::Actuator => "actuator",
            Obj::Camera => "camera",
        }
    }
}

/// A compiled scene, shared read-only between workers.
#[derive(Clone)]
pub struct Model {
    inner: Arc<MjModel>,
}

impl Model {
    /// Compiles an MJCF document.
    pub fn from_xml(xml: &str) -> Result<Self, MjError> {
        let inner = MjModel::from_xml_string(xml).map_err(|e| MjError::Compile(e.to_string()))?;
        Ok(Self { inner: Arc::new(inner) })
    }

    /// The id of a named object.
    pub fn id(&self, kind: Obj, name: &str) -> Result<usize, MjError> {
        self.inner
            .name_to_id(kind.raw(), name)
            .ok_or_else(|| MjError::MissingName { kind: kind.label(), name: name.to_string() })
    }

    /// Address of a joint's first coordinate in `qpos`.
    pub fn joint_qpos_adr(&self, joint: usize) -> usize {
        self.inner.jnt_qposadr()[joint] as usize
    }

    /// Address of a joint's first degree of freedom in `qvel`.
    pub fn joint_dof_adr(&self, joint: usize) -> usize {
        self.inner.jnt_dofadr()[joint] as usize
    }

    pub fn nv(&self) -> usize {
        self.inner.ffi().nv as usize
    }

    pub fn nq(&self) -> usize {
        self.inner.ffi().nq as usize
    }

    pub fn nu(&self) -> usize {
        self.inner.ffi().nu as usize
    }

    /// Physics time step (s).
    pub fn timestep(&self) -> f64 {
        self.inner.opt().timestep
    }

    /// Size parameters of a geom as compiled.
    pub fn geom_size(&self, geom: usize) -> Vec3 {
        self.inner.geom_size()[geom]
    }

    /// The geoms attached to `body` itself (not to its children), in id order.
    pub fn body_geoms(&self, body: usize) -> Vec<usize> {
        let owner = body as i32;
        self.inner.geom_bodyid().iter().enumerate().filter(|&(_, &b)| b == owner).map(|(g, _)| g).collect()
    }
}

/// One simulation state over a private copy of a [`Model`] (the copy lets a task change
/// per-episode parameters such as Lift's cube size without touching other workers).
pub struct Sim {
    data: MjData<Box<MjModel>>,
    /// Size parameters of every geom as compiled, to restore before each episode.
    compiled_geom_size: Vec<Vec3>,
    /// Geom positions in their bodies as compiled, likewise.
    compiled_geom_pos: Vec<Vec3>,
    /// Mass, centre of mass, principal axes and diagonal inertia of every body as compiled,
    /// likewise.
    compiled_body_mass: Vec<f64>,
    compiled_body_ipos: Vec<Vec3>,
    compiled_body_iquat: Vec<Quat>,
    compiled_body_inertia: Vec<Vec3>,
}

impl Sim {
    pub fn new(model: &Model) -> Self {
        let copy: MjModel = (*model.inner).clone();
        let compiled_geom_size = copy.geom_size().to_vec();
        Self {
            compiled_geom_size,
            compiled_geom_pos: copy.geom_pos().to_vec(),
            compiled_body_mass: copy.body_mass().to_vec(),
            compiled_body_ipos: copy.body_ipos().to_vec(),
            compiled_body_iquat: copy.body_iquat().to_vec(),
            compiled_body_inertia: copy.body_inertia().to_vec(),
            data: MjData::new(Box::new(copy)),
        }
    }

    /// Resets every state variable (positions to the model's reference, velocities, warm
    /// starts, time) and restores the compiled geom sizes and body masses.
    pub fn reset(&mut self) {
        self.data.reset();
        // SAFETY: only geom sizes and body masses change, to values MuJoCo compiled.
        let model = unsafe { self.data.model_mut() };
        model.geom_size_mut().copy_from_slice(&self.compiled_geom_size);
        model.geom_pos_mut().copy_from_slice(&self.compiled_geom_pos);
        model.body_mass_mut().copy_from_slice(&self.compiled_body_mass);
        model.body_ipos_mut().copy_from_slice(&self.compiled_body_ipos);
        model.body_iquat_mut().copy_from_slice(&self.compiled_body_iquat);
        model.body_inertia_mut().copy_from_slice(&self.compiled_body_inertia);
    }

    /// Sets a geom's position in its body (takes effect from the next pose computation). A task
    /// that moves geoms per episode compiles them at their outermost, so the compiled bounding
    /// volumes still cover them.
    pub fn set_geom_pos(&mut self, geom: usize, pos: Vec3) {
        // SAFETY: a geom position is plain data read by the kinematics.
        let model = unsafe { self.data.model_mut() };
        model.geom_pos_mut()[geom] = pos;
    }

    /// Sets a body's full inertial: mass (kg), centre of mass and principal axes (`[w, x, y, z]`)
    /// in the body frame, and the principal moments (kg m²).
    pub fn set_body_inertial(&mut self, body: usize, mass: f64, ipos: Vec3, iquat: Quat, inertia: Vec3) {
        // SAFETY: a positive mass and inertia keep the mass matrix positive definite.
        let model = unsafe { self.data.model_mut() };
        model.body_mass_mut()[body] = mass;
        model.body_ipos_mut()[body] = ipos;
        model.body_iquat_mut()[body] = iquat;
        model.body_inertia_mut()[body] = inertia;
    }

    /// A body's centre of mass in its frame, principal axes and moments in this state's model.
    pub fn body_inertial(&self, body: usize) -> (Vec3, Quat, Vec3) {
        let m = self.data.model();
        (m.body_ipos()[body], m.body_iquat()[body], m.body_inertia()[body])
    }

    /// World position of a geom.
    pub fn geom_pos(&self, geom: usize) -> Vec3 {
        self.data.geom_xpos()[geom]
    }

    /// World orientation of a geom (row-major rotation matrix).
    pub fn geom_mat(&self, geom: usize) -> Mat3 {
        self.data.geom_xmat()[geom]
    }

    /// Sets a body's mass (kg) and diagonal inertia (kg m², in its compiled inertial frame),
    /// effective from the next step; the body's other inertial parameters stay as compiled.
    pub fn set_body_mass(&mut self, body: usize, mass: f64, inertia: Vec3) {
        // SAFETY: a positive mass and inertia keep the mass matrix positive definite.
        let model = unsafe { self.data.model_mut() };
        model.body_mass_mut()[body] = mass;
        model.body_inertia_mut()[body] = inertia;
    }

    /// A geom's size parameters in this state's model (as [`set_geom_size`](Self::set_geom_size)
    /// left them).
    pub fn geom_size(&self, geom: usize) -> Vec3 {
        self.data.model().geom_size()[geom]
    }

    /// A body's mass (kg) in this state's model.
    pub fn body_mass(&self, body: usize) -> f64 {
        self.data.model().body_mass()[body]
    }

    /// Sets a geom's size parameters (takes effect from the next collision pass).
    pub fn set_geom_size(&mut self, geom: usize, size: Vec3) {
        // SAFETY: a positive size of a primitive geom is always valid for the collision code.
        let model = unsafe { self.data.model_mut() };
        model.geom_size_mut()[geom] = size;
    }

    /// Recomputes every derived quantity (poses, Jacobian inputs, mass matrix) from the state.
    pub fn forward(&mut self) {
        self.data.forward();
    }

    /// Recomputes poses, centres of mass and Jacobian inputs only (no collision or dynamics):
    /// what observations and success checks read after a step.
    pub fn update_poses(&mut self) {
        self.data.forward_kinematics();
    }

    /// One physics step.
    pub fn step(&mut self) {
        self.data.step();
    }

    /// The first half of a physics step: positions and velocities' consequences (poses,
    /// Jacobian inputs, mass matrix, contacts, bias forces) for the current state, so that
    /// controls can be computed from them before [`step2`](Self::step2) integrates.
    pub fn step1(&mut self) {
        self.data.step1();
    }

    /// The second half of a physics step: actuation, accelerations, constraints, integration.
    pub fn step2(&mut self) {
        self.data.step2();
    }

    pub fn time(&self) -> f64 {
        self.data.ffi().time
    }

    pub fn qpos(&self) -> &[f64] {
        self.data.qpos()
    }

    pub fn qpos_mut(&mut self) -> &mut [f64] {
        self.data.qpos_mut()
    }

    pub fn qvel(&self) -> &[f64] {
        self.data.qvel()
    }

    pub fn qvel_mut(&mut self) -> &mut [f64] {
        self.data.qvel_mut()
    }

    pub fn ctrl_mut(&mut self) -> &mut [f64] {
        self.data.ctrl_mut()
    }

    /// Coriolis, centrifugal and gravity forces `C(q, q̇)` in joint space.
    pub fn qfrc_bias(&self) -> &[f64] {
        self.data.qfrc_bias()
    }

    pub fn site_pos(&self, site: usize) -> Vec3 {
        self.data.site_xpos()[site]
    }

    pub fn site_mat(&self, site: usize) -> Mat3 {
        self.data.site_xmat()[site]
    }

    pub fn body_pos(&self, body: usize) -> Vec3 {
        self.data.xpos()[body]
    }

    /// Body orientation `[w, x, y, z]`.
    pub fn body_quat(&self, body: usize) -> Quat {
        self.data.xquat()[body]
    }

    /// Translational and rotational Jacobians of a site, each `[3, nv]` row-major.
    pub fn site_jacobian(&self, site: usize) -> (Vec<f64>, Vec<f64>) {
        self.data.jac_site(true, true, site)
    }

    /// The dense joint-space inertia matrix `[nv, nv]` into `dst`.
    pub fn mass_matrix(&self, dst: &mut [f64]) {
        self.data.full_m(dst).expect("destination holds nv × nv values");
    }

    /// Renders fixed camera `camera` offscreen: `[height, width, 3]` RGB bytes, top row first.
    /// GL contexts are bound to threads, so each thread keeps its own renderers (one per image
    /// size), created on first use; shadows and multisampling are off in our scenes.
    #[cfg(feature = "render")]
    pub fn render_rgb(&mut self, camera: usize, width: u32, height: u32) -> Result<Vec<u8>, MjError> {
        use mujoco_rs::renderer::MjRenderer;
        use std::cell::RefCell;
        thread_local! {
            static RENDERERS: RefCell<Vec<((u32, u32), MjRenderer)>> = const { RefCell::new(Vec::new()) };
        }
        let err = |e: mujoco_rs::renderer::RendererError| MjError::Render(e.to_string());
        RENDERERS.with(|cell| {
            let mut renderers = cell.borrow_mut();
            let index = match renderers.iter().position(|(size, _)| *size == (width, height)) {
                Some(i) => i,
                None => {
                    let renderer =
                        MjRenderer::builder().width(width).height(height).build(self.data.model()).map_err(err)?;
                    renderers.push(((width, height), renderer));
                    renderers.len() - 1
                }
            };
            let renderer = &mut renderers[index].1;
            renderer.set_camera(MjvCamera::new_fixed(camera));
            renderer.sync_data(&mut self.data).map_err(err)?;
            renderer.render().map_err(err)?;
            renderer.rgb_flat().map(<[u8]>::to_vec).ok_or_else(|| MjError::Render("no RGB buffer".into()))
        })
    }

    /// Whether any geom of `a` touches any geom of `b` now (robosuite's `check_contact`).
    pub fn any_contact(&self, a: &[usize], b: &[usize]) -> bool {
        let has = |set: &[usize], g: i32| set.iter().any(|&x| x as i32 == g);
        self.data.contact().iter().any(|c| (has(a, c.geom1) && has(b, c.geom2)) || (has(a, c.geom2) && has(b, c.geom1)))
    }

    /// Whether geoms `a` and `b` are in contact now.
    pub fn in_contact(&self, a: usize, b: usize) -> bool {
        let (a, b) = (a as i32, b as i32);
        self.data.contact().iter().any(|c| (c.geom1 == a && c.geom2 == b) || (c.geom1 == b && c.geom2 == a))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn free_body_falls_under_gravity_and_names_resolve() {
        let model = Model::from_xml(
            "<mujoco><worldbody><body name='ball' pos='0 0 1'><freejoint name='free'/>\
             <geom name='g' size='.1'/></body></worldbody></mujoco>",
        )
        .unwrap();
        assert_eq!(model.nq(), 7);
        let ball = model.id(Obj::Body, "ball").unwrap();
        assert!(matches!(model.id(Obj::Site, "nope"), Err(MjError::MissingName { .. })));
        let mut sim = Sim::new(&model);
        sim.forward();
        assert!((sim.body_pos(ball)[2] - 1.0).abs() < 1e-12);
        for _ in 0..100 {
            sim.step();
        }
        // 100 steps of 2 ms: z ≈ 1 − g t² / 2 = 1 − 9.81 · 0.04 / 2.
        let z = sim.body_pos(ball)[2];
        assert!((z - (1.0 - 9.81 * 0.04 / 2.0)).abs() < 0.01, "z = {z}");
    }
}
