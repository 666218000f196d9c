//! Simulated tasks end to end: the Panda's kinematics as MuJoCo compiles them, the controller,
//! the success checks, determinism of parallel collection, and the scripted demonstrators.

use pacl::episode::{Environment, Outcome};
use pacl::sim::env::ArmState;
use pacl::sim::math;
use pacl::sim::mj::Obj;
use pacl::sim::panda::{self, JOINT_LIMITS};
use pacl::sim::rng::Rng;
use pacl::sim::tasks::{can, lift, square};
use pacl::sim::{self as sim, Profile, TaskId};

#[test]
fn panda_tcp_matches_the_joint_table_in_every_task() {
    for task in TaskId::ALL {
        let compiled = sim::compile(task).unwrap();
        let mut env = sim::SimEnv::new(&compiled);
        env.reset(0);
        let ids = &compiled.arm_ids[0];
        let mount = &compiled.mounts[0];
        let mut rng = Rng::new(11);
        for _ in 0..20 {
            let q: [f64; 7] = std::array::from_fn(|k| rng.uniform(JOINT_LIMITS[k].0, JOINT_LIMITS[k].1));
            let s = env.sim_mut();
            for (&adr, &angle) in ids.qpos.iter().zip(&q) {
                s.qpos_mut()[adr] = angle;
            }
            s.forward();
            let (want_pos, want_rot) = panda::reference_tcp(mount, &q);
            let got = s.site_pos(ids.ee_site);
            let dist = math::norm(math::sub(got, want_pos));
            assert!(dist < 1e-3, "{task}: TCP off by {dist} m at q = {q:?}");
            let rot_err = math::norm(math::orientation_error(&want_rot, &s.site_mat(ids.ee_site)));
            assert!(rot_err < 1e-3, "{task}: TCP orientation off by {rot_err} rad");
        }
    }
}

#[test]
fn panda_names_and_limits_are_in_the_scene() {
    let compiled = sim::compile(TaskId::Lift).unwrap();
    let model = &compiled.model;
    model.id(Obj::Body, "robot0_base").unwrap();
    model.id(Obj::Site, "robot0_ee").unwrap();
    for j in 1..=7 {
        model.id(Obj::Joint, &format!("robot0_joint{j}")).unwrap();
    }
    let xml = sim::scene_mjcf(TaskId::Lift);
    assert!(xml.contains("range=\"-3.0718 -0.0698\""), "joint 4 limits");
    assert!(xml.contains("ctrlrange=\"-12 12\""), "wrist torque limits");
    // The home pose points the gripper down, above the table centre.
    let mut env = sim::make_env(TaskId::Lift).unwrap();
    let obs = env.reset(0);
    let eef = &obs.low_dim["robot0_eef_pos"];
    assert!(eef[2] > 0.9 && eef[2] < 1.1 && eef[0].abs() < 0.2, "home TCP {eef:?}");
}

/// Drives the controller toward a pose with proportional actions, as an operator would.
fn drive_to(env: &mut sim::SimEnv, target: math::Vec3, target_rot: &math::Mat3, steps: usize) -> (f64, f64) {
    let mut obs = env.reset(5);
    for _ in 0..steps {
        let p = &obs.low_dim["robot0_eef_pos"];
        let q = &obs.low_dim["robot0_eef_quat"];
        let rot = math::quat_to_mat([q[3] as f64, q[0] as f64, q[1] as f64, q[2] as f64]);
        let e = math::sub(target, [p[0] as f64, p[1] as f64, p[2] as f64]);
        let r = math::orientation_error(target_rot, &rot);
        let mut action = vec![0.0f32; 7];
        for k in 0..3 {
            action[k] = (e[k] / 0.05).clamp(-1.0, 1.0) as f32;
            action[3 + k] = (r[k] / 0.5).clamp(-1.0, 1.0) as f32;
        }
        action[6] = -1.0;
        obs = env.step(&action).observation;
    }
    let s = env.sim();
    let ids = &env.controller(0).ids;
    (
        math::norm(math::sub(s.site_pos(ids.ee_site), target)),
        math::norm(math::orientation_error(target_rot, &s.site_mat(ids.ee_site))),
    )
}

#[test]
fn controller_reaches_a_target_pose() {
    let mut env = sim::make_env(TaskId::Lift).unwrap();
    env.reset(5);
    let ids = env.controller(0).ids.clone();
    let start = env.sim().site_pos(ids.ee_site);
    let start_rot = env.sim().site_mat(ids.ee_site);
    let target = math::add(start, [0.12, -0.1, -0.15]);
    let turn = math::quat_to_mat(math::quat_from_axis_angle([0.0, 0.0, 1.0], 0.6));
    let target_rot = math::mat_mul(&turn, &start_rot);
    let (pos_err, rot_err) = drive_to(&mut env, target, &target_rot, 40);
    assert!(pos_err < 0.005, "position error {pos_err} m");
    assert!(rot_err < 0.03, "orientation error {rot_err} rad");
}

#[test]
fn zero_action_holds_the_pose_and_one_action_moves_about_its_scale() {
    let mut env = sim::make_env(TaskId::Lift).unwrap();
    let obs = env.reset(1);
    let p0 = obs.low_dim["robot0_eef_pos"].clone();
    let mut obs = obs;
    for _ in 0..20 {
        obs = env.step(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]).observation;
    }
    let p1 = &obs.low_dim["robot0_eef_pos"];
    let drift: f32 = p0.iter().zip(p1).map(|(a, b)| (a - b) * (a - b)).sum::<f32>().sqrt();
    assert!(drift < 0.005, "drift {drift} m with zero actions");
    // A full +x action asks for 5 cm beyond the achieved pose each step; OSC's critically damped
    // response settles near kp·0.05/kd ≈ 0.3 m/s, i.e. about 1.5 cm per control step.
    let x0 = p1[0];
    let mut x = x0;
    for _ in 0..10 {
        x = env.step(&[1.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]).observation.low_dim["robot0_eef_pos"][0];
    }
    assert!(x - x0 > 0.08 && x - x0 < 0.2, "ten full actions moved {} m", x - x0);
}

fn arm_at(pos: math::Vec3) -> ArmState {
    ArmState { eef_pos: pos, eef_rot: math::quat_to_mat([1.0, 0.0, 0.0, 0.0]), gripper_qpos: [0.04, -0.04] }
}

#[test]
fn success_checks_on_constructed_states() {
    // Lift: the cube's centre more than 4 cm above the table top.
    assert!(lift::cube_lifted(lift::TABLE_TOP + 0.05));
    assert!(!lift::cube_lifted(lift::TABLE_TOP + 0.021));
    // Can: inside its compartment of bin 2 and released.
    let c = can::target_center();
    let inside = [c[0], c[1], 0.87];
    assert!(can::can_success(inside, &[arm_at([c[0], c[1], 1.0])]));
    assert!(!can::can_success(inside, &[arm_at([c[0], c[1], 0.88])]), "still held");
    assert!(!can::can_success([c[0] - 0.2, c[1], 0.87], &[arm_at([0.0, 0.0, 1.2])]), "wrong compartment");
    assert!(!can::can_success([c[0], c[1], 0.95], &[arm_at([0.0, 0.0, 1.2])]), "above the bin");
    assert!(!can::can_success([0.1, -0.25, 0.87], &[arm_at([0.0, 0.0, 1.2])]), "still in bin 1");
    // Square: around the peg, low, released.
    let p = square::PEG_POS;
    assert!(square::nut_success([p[0] + 0.01, p[1] - 0.01, 0.83], &[arm_at([p[0], p[1], 1.0])]));
    assert!(!square::nut_success([p[0] + 0.04, p[1], 0.83], &[arm_at([p[0], p[1], 1.0])]), "beside the peg");
    assert!(!square::nut_success([p[0], p[1], 0.9], &[arm_at([p[0], p[1], 1.1])]), "not down");
    assert!(!square::nut_success([p[0], p[1], 0.83], &[arm_at([p[0], p[1], 0.84])]), "still held");
}

#[test]
fn success_checks_read_the_simulated_state() {
    // Put the object where the check must pass, and where it must not, in the real scenes.
    let cases: [(TaskId, &str, [f64; 3], [f64; 3]); 3] = [
        (TaskId::Lift, "cube_joint", [0.0, 0.0, 0.9], [0.0, 0.0, 0.822]),
        (
            TaskId::Can,
            "Can_joint",
            {
                let c = can::target_center();
                [c[0], c[1], 0.871]
            },
            [0.1, -0.25, 0.871],
        ),
        (TaskId::Square, "SquareNut_joint", [square::PEG_POS[0], square::PEG_POS[1], 0.83], [-0.11, 0.15, 0.83]),
    ];
    for (task, joint, good, bad) in cases {
        let compiled = sim::compile(task).unwrap();
        let mut env = sim::SimEnv::new(&compiled);
        env.reset(3);
        let adr = compiled.model.joint_qpos_adr(compiled.model.id(Obj::Joint, joint).unwrap());
        for (pos, want) in [(good, true), (bad, false)] {
            let s = env.sim_mut();
            s.qpos_mut()[adr..adr + 3].copy_from_slice(&pos);
            s.forward();
            assert_eq!(env.is_success(), want, "{task} with the object at {pos:?}");
        }
    }
}

#[test]
fn reset_is_a_function_of_the_seed() {
    let mut a = sim::make_env(TaskId::Square).unwrap();
    let mut b = sim::make_env(TaskId::Square).unwrap();
    assert_eq!(a.reset(42), b.reset(42));
    assert_ne!(a.reset(42).low_dim["object"], b.reset(43).low_dim["object"]);
    // Lift's cube size is redrawn each episode: the rest height follows it.
    let mut lift_env = sim::make_env(TaskId::Lift).unwrap();
    let heights: Vec<f32> = (0..6).map(|s| lift_env.reset(s).low_dim["object"][2]).collect();
    assert!(heights.iter().any(|&h| (h - heights[0]).abs() > 1e-4), "cube heights {heights:?}");
}

#[test]
fn parallel_collection_is_bit_identical_for_any_worker_count() {
    let one = sim::collect_demos(TaskId::Lift, 4, 9, Profile::Okay, 1).unwrap();
    let three = sim::collect_demos(TaskId::Lift, 4, 9, Profile::Okay, 3).unwrap();
    assert_eq!(one, three);
    assert!(one.windows(2).all(|w| w[0].meta.seed != w[1].meta.seed));
}

fn assert_demos_succeed(task: TaskId, n: usize) {
    let episodes = sim::collect_demos(task, n, 2024, Profile::Okay, 0).unwrap();
    let ok = episodes.iter().filter(|e| e.outcome == Outcome::Success).count();
    let lengths: Vec<usize> = episodes.iter().map(|e| e.len()).collect();
    assert_eq!(ok, n, "{task}: {ok}/{n} scripted episodes succeeded, lengths {lengths:?}");
    for e in &episodes {
        assert_eq!(e.obs_dims["object"], if task == TaskId::Lift { 10 } else { 14 });
        assert!(e.actions.iter().all(|a| (-1.0..=1.0).contains(a)));
    }
}

#[test]
fn lift_demonstrations_succeed() {
    assert_demos_succeed(TaskId::Lift, 3);
}

#[test]
fn can_demonstrations_succeed() {
    assert_demos_succeed(TaskId::Can, 3);
}

#[test]
fn square_demonstrations_succeed() {
    assert_demos_succeed(TaskId::Square, 3);
}

#[test]
fn cameras_need_the_render_feature_or_render_images() {
    let env = sim::make_env(TaskId::Lift).unwrap();
    let result = env.with_cameras(&["agentview", "robot0_eye_in_hand"], 84, 84);
    if cfg!(feature = "render") {
        let mut env = result.unwrap();
        let obs = env.reset(0);
        for camera in ["agentview", "robot0_eye_in_hand"] {
            let image = &obs.images[camera];
            assert_eq!((image.width, image.height, image.rgb.len()), (84, 84, 84 * 84 * 3));
            let distinct: std::collections::BTreeSet<_> = image.rgb.chunks(3).collect();
            assert!(distinct.len() > 10, "{camera} rendered a flat image");
        }
    } else {
        let err = result.err().expect("cameras refused without the render feature");
        assert!(err.to_string().contains("--features render"), "{err}");
    }
}

#[test]
fn unknown_cameras_and_tasks_are_refused_by_name() {
    assert!("stack".parse::<TaskId>().unwrap_err().to_string().contains("unknown task `stack`"));
    if cfg!(feature = "render") {
        let err = sim::make_env(TaskId::Lift).unwrap().with_cameras(&["sideview"], 84, 84).err().unwrap();
        assert!(err.to_string().contains("sideview"), "{err}");
    }
}

/// `robot0_eef_quat` is the hand body's quaternion, continuous along a trajectory: a reading
/// from the rotation matrix with `w ≥ 0` forced flips sign near a top-down hand (w ≈ 0).
#[test]
fn eef_quaternion_is_continuous_along_scripted_episodes() {
    for task in TaskId::ALL.into_iter().filter(|t| t.has_operator()) {
        let mut env = sim::make_env(task).unwrap();
        for i in 0..2 {
            let e = sim::run_demo(&mut env, task, Profile::Worse, sim::episode_seed(5, i), i).unwrap();
            let flips = (1..e.len())
                .filter(|&t| {
                    let (a, b) = (e.obs("robot0_eef_quat", t - 1).unwrap(), e.obs("robot0_eef_quat", t).unwrap());
                    a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>() < 0.0
                })
                .count();
            assert_eq!(flips, 0, "{task} episode {i}: {flips} sign flips in {} steps", e.len());
        }
    }
}

/// robosuite rebuilds Lift's cube at every hard reset, so its mass follows the drawn size; the
/// formula is MuJoCo's own for a box geom (checked against the compiled largest cube).
#[test]
fn lift_cube_mass_follows_its_drawn_size() {
    let compiled = sim::compile(TaskId::Lift).unwrap();
    let cube = compiled.model.id(Obj::Body, "cube").unwrap();
    let geom = compiled.model.id(Obj::Geom, "cube_geom").unwrap();
    let fresh = sim::SimEnv::new(&compiled);
    let (largest, _) = lift::cube_inertial([lift::CUBE_HALF_RANGE.1; 3]);
    assert!((fresh.sim().body_mass(cube) - largest).abs() < 1e-9, "compiled mass {}", fresh.sim().body_mass(cube));
    let mut env = sim::SimEnv::new(&compiled);
    let mut masses = Vec::new();
    for seed in 0..6 {
        env.reset(seed);
        let half = env.sim().geom_size(geom);
        let (want, _) = lift::cube_inertial(half);
        let got = env.sim().body_mass(cube);
        assert!((got - want).abs() < 1e-12, "seed {seed}: mass {got}, size {half:?} wants {want}");
        assert!(got <= largest + 1e-12 && got >= lift::cube_inertial([lift::CUBE_HALF_RANGE.0; 3]).0 - 1e-12);
        masses.push(got);
    }
    assert!(masses.iter().any(|&m| (m - masses[0]).abs() > 1e-4), "masses {masses:?}");
}

/// Sets a free joint's pose and lets the scene settle for `steps` control steps with both arms
/// holding still and their grippers open.
fn place_and_settle(env: &mut sim::SimEnv, placements: &[(&str, [f64; 3], [f64; 4])], steps: usize) {
    let compiled = sim::compile(TaskId::Transport).unwrap();
    for (joint, pos, quat) in placements {
        let adr = compiled.model.joint_qpos_adr(compiled.model.id(Obj::Joint, joint).unwrap());
        let s = env.sim_mut();
        s.qpos_mut()[adr..adr + 3].copy_from_slice(pos);
        s.qpos_mut()[adr + 3..adr + 7].copy_from_slice(quat);
        let dof = compiled.model.joint_dof_adr(compiled.model.id(Obj::Joint, joint).unwrap());
        s.qvel_mut()[dof..dof + 6].fill(0.0);
    }
    env.sim_mut().forward();
    let mut hold = vec![0.0f32; 14];
    hold[6] = -1.0;
    hold[13] = -1.0;
    for _ in 0..steps {
        env.step(&hold);
    }
}

#[test]
fn transport_success_needs_the_hammer_in_the_target_bin_and_the_trash_in_the_trash_bin() {
    use pacl::sim::tasks::transport::{BIN_WALL, TABLE_TOP};
    let mut env = sim::make_env(TaskId::Transport).unwrap();
    let flat = [1.0, 0.0, 0.0, 0.0];
    // The hammer lying flat (its axis along y, the head's long side up), a little above a base.
    let lying = math::quat_from_axis_angle([1.0, 0.0, 0.0], std::f64::consts::FRAC_PI_2);
    let obs = env.reset(4);
    let o = &obs.low_dim["object"];
    let target = [o[21] as f64, o[22] as f64];
    let trash_bin = [o[24] as f64, o[25] as f64];
    let base_top = TABLE_TOP + BIN_WALL;
    let hammer_in_target = ("payload_joint", [target[0], target[1], base_top + 0.05], lying);
    let trash_in_trash_bin = ("trash_joint", [trash_bin[0], trash_bin[1], base_top + 0.03], flat);
    let trash_in_target = ("trash_joint", [target[0] + 0.08, target[1] + 0.08, base_top + 0.03], flat);
    // Near misses: the hammer on the table just beside the target bin; the trash left in the
    // target bin; the hammer resting on the trash bin's base instead.
    let hammer_beside = ("payload_joint", [target[0], target[1] - 0.23, TABLE_TOP + 0.05], lying);
    let hammer_in_trash_bin = ("payload_joint", [trash_bin[0] - 0.06, trash_bin[1], base_top + 0.05], lying);
    let cases = [
        (vec![hammer_in_target, trash_in_trash_bin], true),
        (vec![hammer_in_target, trash_in_target], false),
        (vec![hammer_beside, trash_in_trash_bin], false),
        (vec![hammer_in_trash_bin, trash_in_trash_bin], false),
    ];
    for (placements, want) in cases {
        env.reset(4);
        place_and_settle(&mut env, &placements, 15);
        let o = env.observe().low_dim["object"].clone();
        assert_eq!(env.is_success(), want, "{:?}: flags {} {}", placements, o[27], o[28]);
        assert_eq!((o[27] > 0.5) && (o[28] > 0.5), want, "the flags say what success says");
    }
}

#[test]
fn transport_has_robosuites_layout_and_two_independent_arms() {
    let mut env = sim::make_env(TaskId::Transport).unwrap();
    assert_eq!((env.action_dim(), env.horizon()), (14, 700));
    let obs = env.reset(2);
    assert_eq!(obs.low_dim["object"].len(), 41);
    assert_eq!(
        env.observation_keys(),
        [
            "robot0_eef_pos",
            "robot0_eef_quat",
            "robot0_gripper_qpos",
            "robot1_eef_pos",
            "robot1_eef_quat",
            "robot1_gripper_qpos",
            "object"
        ]
    );
    // gripper0_to_payload = payload − eef0 (the first 3 of `object` are the payload's position).
    let o = &obs.low_dim["object"];
    let eef0 = &obs.low_dim["robot0_eef_pos"];
    for k in 0..3 {
        assert!((o[29 + k] - (o[k] - eef0[k])).abs() < 1e-6);
    }
    // Actions are deltas in each robot's base frame: robot0 faces +y and robot1 −y, so the
    // same forward (+x of the base) action takes robot0's hand to +y and robot1's to −y. An
    // action for one arm leaves the other alone: the other arm's hand follows the path it
    // follows in a twin environment (same seed) where neither arm is commanded (it still
    // settles under its controller, so "alone" is "as without the action", not "still").
    let eef = |o: &pacl::episode::Observation, arm: &str| o.low_dim[&format!("{arm}_eef_pos")].clone();
    let delta = |a: &[f32], b: &[f32]| -> Vec<f32> { a.iter().zip(b).map(|(x, y)| x - y).collect() };
    for (arm, other, slot, sign) in [("robot0", "robot1", 0, 1.0f32), ("robot1", "robot0", 7, -1.0)] {
        let (mut env, mut twin) =
            (sim::make_env(TaskId::Transport).unwrap(), sim::make_env(TaskId::Transport).unwrap());
        let (mut moved, mut alone) = (env.reset(2), twin.reset(2));
        let start = eef(&moved, arm);
        let mut action = vec![0.0f32; 14];
        action[slot] = 0.5;
        for _ in 0..6 {
            moved = env.step(&action).observation;
            alone = twin.step(&[0.0; 14]).observation;
        }
        let d = delta(&eef(&moved, arm), &start);
        assert!(d[1] * sign > 0.02 && d[0].abs() < 0.01, "{arm} moved {d:?}");
        let off = delta(&eef(&moved, other), &eef(&alone, other));
        assert!(off.iter().all(|x| x.abs() < 1e-4), "{other} moved {off:?} off its uncommanded path");
    }
}

/// Transport's arms collide with each other, as robosuite's do (and not with themselves: their
/// link capsules overlap at the joints): both driven forward at full speed, the hands meet over
/// the gap between the tables (after about 28 steps) and are pushed back instead of passing
/// through each other, as they did before. (Pushed on long enough, the two arms buckle and
/// slide past each other after about 50 steps.)
#[test]
fn transport_arms_collide_with_each_other() {
    let compiled = sim::compile(TaskId::Transport).unwrap();
    let model = &compiled.model;
    let bodies = ["base", "link1", "link2", "link3", "link4", "link5", "link6", "link7", "hand", "finger1", "finger2"];
    let geoms = |arm: &str| -> Vec<usize> {
        bodies.iter().flat_map(|b| model.body_geoms(model.id(Obj::Body, &format!("{arm}_{b}")).unwrap())).collect()
    };
    let (arm0, arm1) = (geoms("robot0"), geoms("robot1"));
    let mut env = sim::SimEnv::new(&compiled);
    env.reset(2);
    // Forward is +x of each base: robot0's hand goes to +y, robot1's to −y.
    let mut action = vec![0.0f32; 14];
    action[0] = 1.0;
    action[7] = 1.0;
    let (mut touched, mut closest) = (0, f32::INFINITY);
    for step in 0..40 {
        let obs = env.step(&action).observation;
        let (y0, y1) = (obs.low_dim["robot0_eef_pos"][1], obs.low_dim["robot1_eef_pos"][1]);
        closest = closest.min(y1 - y0);
        assert!(y0 < y1, "step {step}: the hands passed through each other (y {y0} vs {y1})");
        if env.sim().any_contact(&arm0, &arm1) {
            touched += 1;
        }
        assert!(!env.sim().any_contact(&arm0, &arm0) && !env.sim().any_contact(&arm1, &arm1), "an arm touched itself");
    }
    assert!(touched > 0, "the arms never touched (closest hands {closest} m apart in y)");
}

#[test]
fn transport_hammer_head_is_redrawn_per_episode_with_its_mass() {
    use pacl::sim::tasks::transport::{HEAD_HALF_RANGE, hammer_inertial};
    let compiled = sim::compile(TaskId::Transport).unwrap();
    let head = compiled.model.id(Obj::Geom, "payload_head").unwrap();
    let body = compiled.model.id(Obj::Body, "payload").unwrap();
    // The compiled hammer (largest head): MuJoCo's own inertial equals ours.
    let fresh = sim::SimEnv::new(&compiled);
    let (mass, com, iquat, inertia) = hammer_inertial(HEAD_HALF_RANGE.1);
    assert!((fresh.sim().body_mass(body) - mass).abs() < 1e-9, "mass {} vs {mass}", fresh.sim().body_mass(body));
    let (mj_com, mj_quat, mj_inertia) = fresh.sim().body_inertial(body);
    let tensor = |q: [f64; 4], d: [f64; 3]| {
        let r = math::quat_to_mat(q);
        let mut t = [0.0; 9];
        for i in 0..3 {
            for j in 0..3 {
                t[i * 3 + j] = (0..3).map(|k| r[i * 3 + k] * d[k] * r[j * 3 + k]).sum();
            }
        }
        t
    };
    for k in 0..3 {
        assert!((mj_com[k] - com[k]).abs() < 1e-9, "com {mj_com:?} vs {com:?}");
    }
    for (a, b) in tensor(mj_quat, mj_inertia).iter().zip(tensor(iquat, inertia)) {
        assert!((a - b).abs() < 1e-9, "inertia {mj_inertia:?} at {mj_quat:?} vs {inertia:?} at {iquat:?}");
    }
    let mut env = sim::SimEnv::new(&compiled);
    let mut heads = Vec::new();
    for seed in 0..5 {
        env.reset(seed);
        let h = env.sim().geom_size(head)[1];
        assert!((HEAD_HALF_RANGE.0..=HEAD_HALF_RANGE.1).contains(&h), "head half-size {h}");
        assert!((env.sim().body_mass(body) - hammer_inertial(h).0).abs() < 1e-12);
        heads.push(h);
    }
    assert!(heads.iter().any(|&h| (h - heads[0]).abs() > 1e-4), "heads {heads:?}");
}

#[test]
fn transport_episodes_are_deterministic_per_seed_and_read_back_with_both_arms() {
    let dir = std::env::temp_dir().join(format!("pacl-it-transport-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let one = sim::collect_demos(TaskId::Transport, 2, 3, Profile::Better, 1).unwrap();
    let two = sim::collect_demos(TaskId::Transport, 2, 3, Profile::Better, 2).unwrap();
    assert_eq!(one, two);
    for (i, episode) in one.iter().enumerate() {
        assert_eq!(episode.action_dim, 14);
        pacl::episode_file::write_episode(&dir.join(format!("transport_{i}.mcap")), episode).unwrap();
    }
    let back = pacl::episode_file::read_dir(&dir).unwrap();
    assert_eq!(back, one);
    for key in ["robot0_eef_pos", "robot1_eef_pos", "robot0_gripper_qpos", "robot1_gripper_qpos", "object"] {
        assert!(back[0].obs_dims.contains_key(key), "{key} missing from {:?}", back[0].obs_dims);
    }
    assert_eq!(back[0].obs_dims["object"], 41);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The hammer starts lying flat in the start bin, as robosuite places it: its handle level at a
/// yaw within π/6 of ±y, the head's thin side up, resting on the floor rather than sunk into it,
/// with the head toward either arm across episodes; it stays there while the arms hold still.
#[test]
fn transport_hammer_starts_lying_flat_in_the_start_bin() {
    use pacl::sim::tasks::transport::{BIN_WALL, HAMMER_HANDLE_HALF, TABLE_TOP, hammer_rest_quat};
    for head_toward_robot1 in [true, false] {
        let turn = 1.2;
        let r = math::quat_to_mat(hammer_rest_quat(turn, head_toward_robot1));
        let sign = if head_toward_robot1 { 1.0 } else { -1.0 };
        // Columns: the hammer's x (the head's long side), y (its thin side), z (the handle).
        let want_handle = [turn.cos(), sign * turn.sin(), 0.0];
        for k in 0..3 {
            assert!((r[3 * k + 2] - want_handle[k]).abs() < 1e-12, "handle {k}: {r:?}");
        }
        assert!((r[7].abs() - 1.0).abs() < 1e-12, "the head's thin side is vertical: {r:?}");
    }
    let mut env = sim::make_env(TaskId::Transport).unwrap();
    let mut hold = vec![0.0f32; 14];
    hold[6] = -1.0;
    hold[13] = -1.0;
    let mut toward_robot1 = Vec::new();
    for seed in 0..8 {
        let first = env.reset(seed);
        let mut obs = first.clone();
        for _ in 0..10 {
            obs = env.step(&hold).observation;
        }
        for (when, o) in [("reset", &first.low_dim["object"]), ("settled", &obs.low_dim["object"])] {
            let r = math::quat_to_mat([o[6] as f64, o[3] as f64, o[4] as f64, o[5] as f64]);
            let axis = [r[2], r[5], r[8]];
            assert!(axis[2].abs() < 0.02, "seed {seed} {when}: handle tilted, axis {axis:?}");
            assert!(axis[1].abs() > (std::f64::consts::FRAC_PI_3).sin() - 1e-3, "seed {seed} {when}: yaw {axis:?}");
            let floor = TABLE_TOP + BIN_WALL + HAMMER_HANDLE_HALF;
            assert!((o[2] as f64 - floor).abs() < 0.004, "seed {seed} {when}: centre at {} (floor {floor})", o[2]);
            if when == "settled" {
                toward_robot1.push(axis[1] > 0.0);
            }
        }
    }
    assert!(toward_robot1.contains(&true) && toward_robot1.contains(&false), "head directions {toward_robot1:?}");
}

/// ToolHang's goal state holds under physics: a frame put into the stand and a wrench hung on
/// its arm stay there, and the success check stays true, over two seconds of the arm holding
/// still away from them (it swings aside first: at home its hand is where the frame stands).
/// The ring hangs 40 % of the way from the arm's free end. The posed state is marginal in
/// pacl's contacts: the frame rocks in the tube under the hanging wrench, and with the ring at
/// 30 % it rocked out at step 39 (docs/sim.md, "Not done / weak"); 40 % held under every
/// integrator and air setting tried.
#[test]
fn tool_hang_success_holds_under_physics() {
    use pacl::sim::env::Task;
    use pacl::sim::tasks::tool_hang::{self, ToolHang};
    let compiled = sim::compile(TaskId::ToolHang).unwrap();
    let mut env = sim::SimEnv::new(&compiled);
    let mut aside = panda::HOME_QPOS;
    aside[0] = 1.5;
    env.reset_to_joints(3, &aside).unwrap();
    let mut task = ToolHang::default();
    task.bind(&compiled.model).unwrap();
    let [stand, frame, tool] = task.objects();
    let s = env.sim_mut();
    let stand_pos = stand.pos(s);
    let (frame_pos, frame_quat) = tool_hang::assembled_frame_pose(stand_pos, 0.002);
    frame.set_pose(s, frame_pos, frame_quat);
    let (tool_pos, tool_quat) = tool_hang::hanging_tool_pose(frame_pos, 0.4, tool_hang::resting_drop());
    tool.set_pose(s, tool_pos, tool_quat);
    s.forward();
    let mut last = None;
    for step in 0..40 {
        let r = env.step(&[0.0; 7]);
        let state = task.hang_state(env.sim());
        assert!(state.frame_assembled(), "step {step}: {state:?}");
        last = Some((r.success, state));
    }
    let (success, state) = last.unwrap();
    assert!(success && state.tool_on_frame(), "{state:?}");
    // `frame_is_assembled` and `tool_on_frame`, the object vector's last two entries.
    let object = &env.step(&[0.0; 7]).observation.low_dim["object"];
    assert_eq!((object.len(), object[42], object[43]), (44, 1.0, 1.0));
}

/// The first `steps` control steps of a ToolHang episode of the `okay` operator (a whole episode
/// takes hundreds of steps), seeded with `seed`.
fn tool_hang_opening(env: &mut sim::SimEnv, seed: u64, steps: usize) -> pacl::episode::Episode {
    use pacl::episode::{EPISODE_SCHEMA_VERSION, Episode, EpisodeMeta, Source};
    let mut observation = env.reset(seed);
    let meta = EpisodeMeta {
        task: "tool_hang".into(),
        source: Source::Rollout,
        seed,
        episode_id: seed,
        control_hz: env.control_hz(),
        schema_version: EPISODE_SCHEMA_VERSION,
        producer: "okay".into(),
    };
    let mut episode = Episode::new(meta, env.action_dim(), &observation);
    let mut operator = sim::demo::Operator::new(TaskId::ToolHang, sim::Profile::Okay, seed).unwrap();
    for _ in 0..steps {
        let action = operator.act(&observation);
        episode.push(&observation, &action);
        observation = env.step(&action).observation;
    }
    episode
}

/// ToolHang's episodes are deterministic per seed (two environments, the same seed: the same
/// episode; another seed: another placement) and read back from MCAP with every topic.
#[test]
fn tool_hang_episodes_are_deterministic_per_seed_and_read_back() {
    let dir = std::env::temp_dir().join(format!("pacl-it-tool-hang-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let (mut a, mut b) = (sim::make_env(TaskId::ToolHang).unwrap(), sim::make_env(TaskId::ToolHang).unwrap());
    let one = tool_hang_opening(&mut a, 4, 30);
    assert_eq!(one, tool_hang_opening(&mut b, 4, 30));
    let other = tool_hang_opening(&mut b, 5, 30);
    assert_ne!(one.obs("object", 0).unwrap(), other.obs("object", 0).unwrap());
    for (i, episode) in [&one, &other].into_iter().enumerate() {
        pacl::episode_file::write_episode(&dir.join(format!("tool_hang_{i}.mcap")), episode).unwrap();
    }
    let back = pacl::episode_file::read_dir(&dir).unwrap();
    assert_eq!(back, [one, other]);
    for (key, dim) in [("robot0_eef_pos", 3), ("robot0_eef_quat", 4), ("robot0_gripper_qpos", 2), ("object", 44)] {
        assert_eq!(back[0].obs_dims.get(key), Some(&dim), "{key} in {:?}", back[0].obs_dims);
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// ToolHang's scripted `better` operator assembles the frame and hangs the wrench, as its
/// success check judges it: the episodes of `pacl demos --task tool_hang --seed 1` 0 to 2 all
/// succeed, the frame is assembled before the wrench is hung, and the episode ends on success
/// within the horizon.
#[test]
fn tool_hang_operator_assembles_the_frame_and_hangs_the_wrench() {
    let mut env = sim::make_env(TaskId::ToolHang).unwrap();
    for i in 0..3 {
        let e = sim::run_demo(&mut env, TaskId::ToolHang, Profile::Better, sim::episode_seed(1, i), i).unwrap();
        assert_eq!(e.outcome, Outcome::Success, "episode {i}: {} steps", e.len());
        assert!(e.len() < 700, "episode {i} took the whole horizon");
        // `frame_is_assembled` and `tool_on_frame`, the object vector's last two entries.
        let flags = |t: usize| {
            let o = e.obs("object", t).unwrap();
            (o[42], o[43])
        };
        let assembled = (0..e.len()).find(|&t| flags(t).0 == 1.0).expect("the frame is assembled");
        assert!((0..assembled).all(|t| flags(t).1 == 0.0), "episode {i}: the wrench hung before the frame stood");
    }
}

/// With its `D_h` recorded (`data.source`: four ToolHang episodes written as MCAP and marked
/// human successes, their actions sine sweeps), a ToolHang experiment
/// runs every stage natively: the quickstart's smoke sweep (DP and PACL) pretrains on them,
/// deploys in the simulated ToolHang, trains the critic, post-trains and evaluates. What
/// `pacl check` accepts for ToolHang runs.
#[test]
fn tool_hang_runs_every_stage_from_a_recorded_dataset() {
    use pacl::episode::Source;
    let dir = crate::scratch("tool-hang-recorded");
    let data = dir.join("recorded");
    std::fs::create_dir_all(&data).unwrap();
    let mut env = sim::make_env(TaskId::ToolHang).unwrap();
    for seed in 100..104 {
        let mut episode = tool_hang_opening(&mut env, seed, 24);
        (episode.meta.source, episode.outcome, episode.meta.episode_id) = (Source::Human, Outcome::Success, seed - 100);
        let name = pacl::episode_file::episode_file_name(&episode);
        pacl::episode_file::write_episode(&data.join(name), &episode).unwrap();
    }
    let out = dir.join("runs");
    let sets = ["task=\"tool_hang\"".to_string(), format!("data.source=\"{}\"", data.display()), "max_steps=24".into()];
    let mut run = crate::pacl();
    run.args(["-q", "run", "experiments/quickstart.toml", "--profile", "smoke", "--out"]).arg(&out);
    for set in &sets {
        run.args(["--set", set]);
    }
    let run = run.output().unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let report = crate::pacl()
        .args(["report", out.join("quickstart").to_str().unwrap(), "--format", "json", "--no-figures"])
        .output()
        .unwrap();
    assert!(report.status.success(), "{}", String::from_utf8_lossy(&report.stderr));
    let report: serde_json::Value = serde_json::from_slice(&report.stdout).unwrap();
    let runs: Vec<&serde_json::Value> =
        report["runs"].as_array().unwrap().iter().filter(|r| r["run_id"].is_string()).collect();
    assert_eq!(runs.len(), 2, "DP and PACL evaluated: {report}");
    for r in runs {
        assert_eq!(r["task"].as_str(), Some("tool_hang"), "{r}");
    }
}
