#!/usr/bin/env python3
"""pacl's simulated tasks beside robosuite 1.5.2's, measured (issue 11, item 5).

For Lift, Can, Square and ToolHang this builds the robosuite environment as robomimic evaluates it (Panda,
OSC_POSE with robosuite 1.5's default_panda.json, which robomimic's v1.5 datasets record: kp 150,
damping ratio 1, deltas in the base frame, ×0.05 m / ×0.5 rad; 20 Hz control; the ph horizon, 400, ToolHang's 700)
and compares it with `pacl replay` and `pacl tasks show`:

1. observation keys, dimensions and order (pacl's `object` is robosuite's `object-state`);
2. the task objects' geoms (type, size, friction, condim) and masses;
3. the end effector's response to one 20-step action sequence in free space, both arms starting
   from robosuite's Panda `init_qpos` without noise (`pacl replay --qpos`): distance and
   orientation difference after each step;
4. success checks on matched states: every state of a scripted pacl demonstration (the object's
   pose and the gripper's position as pacl reports them) judged by robosuite's own check; for
   ToolHang, which has no scripted operator, the goal state and near misses of pacl's unit tests.

Run `tools/parity/setup.sh` first, then:
    tools/parity/.venv/bin/python tools/parity/robosuite_parity.py --pacl target/debug/pacl
Needs no display: robosuite runs without a renderer (MUJOCO_GL=disable).
"""

import argparse
import json
import math
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "disable")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import robosuite  # noqa: E402
from robosuite.controllers import load_composite_controller_config  # noqa: E402

TASKS = {"lift": "Lift", "can": "PickPlaceCan", "square": "NutAssemblySquare", "tool_hang": "ToolHang"}
# robomimic's ph horizons.
HORIZON = {"lift": 400, "can": 400, "square": 400, "tool_hang": 700, "transport": 700}
# Transport is built for robosuite_speed.py only (this script's comparisons are one-arm ones):
# two Pandas, "single-arm-opposed" as robomimic's TwoArmTransport.
TWO_ARM = {"transport": "TwoArmTransport"}
# Where pacl's `object` vector holds the object's world pose (position, quaternion x y z w):
# `TaskId::object_pose_index` in src/sim/mod.rs.
POSE_INDEX = {"lift": 0, "can": 7, "square": 7}
# The objects' root bodies: robosuite's name, pacl's name.
OBJECT_BODY = {
    "lift": [("cube_main", "cube")],
    "can": [("Can_main", "Can")],
    "square": [("SquareNut_main", "SquareNut")],
    "tool_hang": [("stand_root", "stand"), ("frame_root", "frame"), ("tool_root", "tool")],
}


def make_env(task, hard_reset=True):
    config = load_composite_controller_config(robot="Panda")
    two_arm = task in TWO_ARM
    extra = {"env_configuration": "single-arm-opposed"} if two_arm else {}
    return robosuite.make(
        env_name=TWO_ARM[task] if two_arm else TASKS[task],
        hard_reset=hard_reset,
        robots=["Panda", "Panda"] if two_arm else "Panda",
        **extra,
        controller_configs=config,
        has_renderer=False,
        has_offscreen_renderer=False,
        use_camera_obs=False,
        use_object_obs=True,
        reward_shaping=False,
        control_freq=20,
        horizon=HORIZON[task],
        ignore_done=True,
        initialization_noise=None,
    )


class Pacl:
    def __init__(self, binary):
        self.binary = binary

    def out(self, *args):
        done = subprocess.run([self.binary, *args], capture_output=True, text=True)
        if done.returncode != 0:
            sys.exit(f"pacl {' '.join(args)} failed ({done.returncode}):\n{done.stderr}")
        return done.stdout

    def replay(self, task, *args):
        return [json.loads(line) for line in self.out("replay", "--task", task, "--json", *args).splitlines()]

    def shown_dims(self, task):
        """Observation key -> dimension, from `pacl tasks show`."""
        dims = {}
        for line in self.out("tasks", "show", task).splitlines():
            if line.startswith("obs "):
                _, key, dim = line.split()
                dims[key] = int(dim)
        return dims


def section(title):
    print(f"\n## {title}")


def compare_keys(task, env, obs, pacl):
    section(f"{task}: observation keys (robosuite's order)")
    rs_keys = list(obs.keys())
    print("robosuite:", ", ".join(f"{k}[{np.asarray(obs[k]).size}]" for k in rs_keys))
    shown = pacl.shown_dims(task)
    pacl_keys = list(pacl.replay(task, "--actions", EMPTY)[0]["obs"].keys())
    print("pacl:     ", ", ".join(f"{k}[{shown[k]}]" for k in pacl_keys))
    positions = []
    for key in pacl_keys:
        name = "object-state" if key == "object" else key
        if name not in obs:
            print(f"  MISSING in robosuite: {key}")
            continue
        rs_dim = np.asarray(obs[name]).size
        verdict = "ok" if rs_dim == shown[key] else "DIFFERENT"
        print(f"  {key:<22} pacl {shown[key]:>3}  robosuite {name} {rs_dim:>3}  {verdict}")
        positions.append(rs_keys.index(name))
    print("  order:", "same as robosuite's" if positions == sorted(positions) else f"DIFFERENT {positions}")
    parts = [
        (name, np.asarray(o.obs).size)
        for name, o in env._observables.items()
        if o.modality == "object" and o.is_enabled() and o.is_active()
    ]
    print("  robosuite's object-state parts:", ", ".join(f"{n}[{d}]" for n, d in parts))


def geoms_under(model, body_name):
    """The ids of the geoms of `body_name` and of its descendants."""
    root = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body_name)
    for g in range(model.ngeom):
        b = model.geom_bodyid[g]
        while b != 0 and b != root:
            b = model.body_parentid[b]
        if b == root:
            yield g


def collides(model, g):
    return bool(model.geom_contype[g] or model.geom_conaffinity[g])


def geoms_of(model, body_name):
    rows = []
    for g in geoms_under(model, body_name):
        kind = mujoco.mjtGeom(model.geom_type[g]).name.removeprefix("mjGEOM_").lower()
        size = " ".join(f"{s:.4f}" for s in model.geom_size[g][: {"box": 3, "cylinder": 2}.get(kind, 3)])
        friction = " ".join(f"{f:g}" for f in model.geom_friction[g])
        rows.append(f"{kind:<8} size {size:<22} condim {model.geom_condim[g]} friction {friction}" + ("" if collides(model, g) else " (visual)"))
    root = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body_name)
    return rows, float(model.body_subtreemass[root])


def collision_keys(model, body_name):
    """The collision geoms under `body_name` as sorted (type, size, condim, friction) tuples,
    rounded to 1 µm (what the printed rows show to 0.1 mm)."""
    keys = []
    for g in geoms_under(model, body_name):
        if not collides(model, g):
            continue
        n = {mujoco.mjtGeom.mjGEOM_BOX: 3, mujoco.mjtGeom.mjGEOM_CYLINDER: 2}.get(model.geom_type[g], 3)
        size = tuple(round(float(x), 6) for x in model.geom_size[g][:n])
        keys.append((int(model.geom_type[g]), size, int(model.geom_condim[g]), tuple(round(float(f), 6) for f in model.geom_friction[g])))
    return sorted(keys)


def compare_objects(task, env, pacl):
    section(f"{task}: the objects' geoms and masses (collision geoms; visual ones marked)")
    # MuJoCo 3.3 refuses fixed bodies whose geoms are all massless (the arm's base), which 3.17
    # (pacl's) accepts: give those a negligible inertial, for this compile only.
    xml = re.sub(
        r'(<body name="robot\d_base"[^>]*>)',
        r'\1<inertial pos="0 0 0" mass="1e-6" diaginertia="1e-9 1e-9 1e-9"/>',
        pacl.out("tasks", "show", task, "--mjcf"),
    )
    pacl_model = mujoco.MjModel.from_xml_string(xml)
    for rs_body, pacl_body in OBJECT_BODY[task]:
        for side, model, body in [("robosuite", env.sim.model._model, rs_body), ("pacl", pacl_model, pacl_body)]:
            rows, mass = geoms_of(model, body)
            collision = [r for r in rows if not r.endswith("(visual)")]
            print(f"{side}: {body}, mass {mass * 1000:.2f} g, {len(collision)} collision geoms of {len(rows)}")
            for row in collision[:12]:
                print("   ", row)
            if len(collision) > 12:
                print(f"    ... {len(collision) - 12} more")
        same = collision_keys(env.sim.model._model, rs_body) == collision_keys(pacl_model, pacl_body)
        print(f"  collision geoms (type, size to 1 µm, condim, friction) as a multiset: {'the same' if same else 'DIFFERENT'}")


def free_space_actions():
    """20 steps: a circle in x-y, a rise and fall in z, a wrist wobble, the gripper closing."""
    actions = []
    for t in range(20):
        phase = 2 * math.pi * t / 20
        actions.append(
            [0.5 * math.cos(phase), 0.5 * math.sin(phase), 0.4 * math.sin(phase / 2),
             0.3 * math.sin(phase), 0.3 * math.cos(phase), 0.2, 1.0 if t >= 10 else -1.0]
        )
    return actions


def quat_to_mat(xyzw):
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.array([xyzw[3], xyzw[0], xyzw[1], xyzw[2]], dtype=float))
    return m.reshape(3, 3)


def quat_angle_deg(a, b):
    dot = abs(float(np.dot(a / np.linalg.norm(a), b / np.linalg.norm(b))))
    return math.degrees(2 * math.acos(min(1.0, dot)))


def compare_free_space(task, env, pacl, actions_file, actions):
    section(f"{task}: end effector after each of 20 free-space steps from robosuite's init_qpos")
    q0 = np.array(env.robots[0].init_qpos, dtype=float)
    rs = robosuite_track(env, actions, q0)
    lines = pacl.replay(task, "--actions", actions_file, "--qpos", ",".join(repr(float(x)) for x in q0))
    p0 = np.array(lines[0]["obs"]["robot0_eef_pos"])
    hand = quat_to_mat(rs[0][1])
    offset = 1000 * hand.T @ (p0 - rs[0][0])
    print(f"pacl − robosuite at the start, in robosuite's gripper frame: ({offset[0]:.2f}, {offset[1]:.2f}, {offset[2]:.2f}) mm")
    # dist: between the two end effectors; response: between their displacements from the start
    # (what the same actions did, without the starting offset).
    print("step  dist_mm  response_mm  angle_deg  gripper_diff_mm  moved_mm(robosuite)  turned_deg(robosuite  pacl)")
    worst, worst_response = 0.0, 0.0
    for t, line in enumerate(lines):
        p = np.array(line["obs"]["robot0_eef_pos"])
        q = np.array(line["obs"]["robot0_eef_quat"])
        g = np.array(line["obs"]["robot0_gripper_qpos"])
        dist = 1000 * np.linalg.norm(p - rs[t][0])
        response = 1000 * np.linalg.norm((p - p0) - (rs[t][0] - rs[0][0]))
        worst, worst_response = max(worst, dist), max(worst_response, response)
        print(
            f"{t:>4} {dist:8.2f} {response:12.2f} {quat_angle_deg(q, rs[t][1]):10.2f}"
            f" {1000 * np.abs(g - rs[t][2]).max():16.2f} {1000 * np.linalg.norm(rs[t][0] - rs[0][0]):20.1f}"
            f" {quat_angle_deg(rs[t][1], rs[0][1]):22.1f}"
            f" {quat_angle_deg(q, np.array(lines[0]['obs']['robot0_eef_quat'])):5.1f}"
        )
    print(f"largest distance {worst:.2f} mm, largest response difference {worst_response:.2f} mm")
    # The same in a robosuite whose grip site (the point its OSC controls and reports) is moved
    # out to where pacl's is: what is left is the controller and the arm's dynamics.
    shifted_env = make_env(task, hard_reset=False)
    shifted_env.reset()
    eef_body = shifted_env.sim.model.body_name2id("gripper0_right_eef")
    shifted_env.sim.model._model.body_pos[eef_body][2] += offset[2] / 1000
    shifted = robosuite_track(shifted_env, actions, q0)
    shifted_env.close()
    dists = [1000 * np.linalg.norm(np.array(line["obs"]["robot0_eef_pos"]) - shifted[t][0]) for t, line in enumerate(lines)]
    angles = [quat_angle_deg(np.array(line["obs"]["robot0_eef_quat"]), shifted[t][1]) for t, line in enumerate(lines)]
    print(f"robosuite with its grip site moved {offset[2]:.2f} mm out to pacl's:")
    print("  dist_mm  ", " ".join(f"{d:.2f}" for d in dists))
    print("  angle_deg", " ".join(f"{a:.2f}" for a in angles))
    print(f"  largest distance {max(dists):.2f} mm, largest angle {max(angles):.2f} deg")


def robosuite_track(env, actions, q0):
    """End-effector pose and fingers after reset and after each action."""
    obs = env.reset()
    assert np.allclose(obs["robot0_joint_pos"], q0), "robosuite did not start at init_qpos"
    track = [(obs["robot0_eef_pos"].copy(), obs["robot0_eef_quat"].copy(), obs["robot0_gripper_qpos"].copy())]
    for a in actions:
        obs, _, _, _ = env.step(np.array(a))
        track.append((obs["robot0_eef_pos"].copy(), obs["robot0_eef_quat"].copy(), obs["robot0_gripper_qpos"].copy()))
    return track


def robosuite_success(task, env, pos, quat_xyzw, eef):
    """robosuite's success check on the object at (pos, quat) and the gripper at `eef`."""
    sim = env.sim
    joint = env.sim.model.get_joint_qpos_addr(OBJECT_JOINT[task])
    start = joint[0]
    sim.data.qpos[start : start + 3] = pos
    sim.data.qpos[start + 3 : start + 7] = [quat_xyzw[3], *quat_xyzw[:3]]
    sim.forward()
    obj_pos = sim.data.body_xpos[sim.model.body_name2id(OBJECT_BODY[task][0][0])]
    if task == "lift":
        return bool(env._check_success())
    # Can and Square also ask that the gripper is away (1 - tanh(10 d) < 0.6, d the distance from
    # the gripper site): the same formula on pacl's gripper position.
    away = 1 - math.tanh(10.0 * np.linalg.norm(np.asarray(eef) - obj_pos)) < 0.6
    if task == "can":
        return bool((not env.not_in_bin(obj_pos, env.object_id)) and away)
    return bool(env.on_peg(obj_pos, env.nut_id) and away)


OBJECT_JOINT = {"lift": "cube_joint0", "can": "Can_joint0", "square": "SquareNut_joint0"}


def compare_success(task, env, pacl, workdir):
    section(f"{task}: robosuite's success check on the states of a scripted pacl demonstration")
    out = Path(workdir) / task
    pacl.out("demos", "--task", task, "--episodes", "1", "--seed", "0", "--profile", "better", "--jobs", "1", "--out", str(out))
    episode = next(out.glob("*.mcap"))
    lines = pacl.replay(task, "--episode", str(episode))
    env.reset()
    i = POSE_INDEX[task]
    agree, disagree = 0, []
    for line in lines:
        obj = line["obs"]["object"]
        theirs = robosuite_success(task, env, obj[i : i + 3], obj[i + 3 : i + 7], line["obs"]["robot0_eef_pos"])
        if theirs == line["success"]:
            agree += 1
        else:
            disagree.append((line["step"], line["success"], theirs))
    successes = sum(line["success"] for line in lines)
    print(f"{len(lines)} states, pacl success on {successes}; robosuite agrees on {agree}")
    for step, ours, theirs in disagree[:10]:
        print(f"  step {step}: pacl {ours}, robosuite {theirs}")


def tool_hang_goal(env, frame_shift=(0.0, 0.0, 0.0), lift=0.002, fraction=0.3, drop_extra=0.0):
    """Puts robosuite's frame into its stand and hangs its wrench on the frame's arm, at the poses
    pacl's `tool_hang::assembled_frame_pose` and `hanging_tool_pose` compute (the same formulas,
    on robosuite's own geometry), with the arm swung aside; returns robosuite's two checks."""
    sim = env.sim
    m = sim.model._model
    stand = sim.data.qpos[sim.model.get_joint_qpos_addr("stand_joint0")[0] :][:3].copy()
    stand[2] = 0.8 + 0.001 + 0.08
    base_top = stand[2] - 0.08 + 0.01
    site = lambda name: m.site_pos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, name)]
    tip, hang, corner = site("frame_tip_site"), site("frame_hang_site"), site("frame_intersection_site")
    frame = np.array([stand[0] - tip[0], stand[1] + 0.045, base_top + lift - tip[2]]) + np.array(frame_shift)
    ring_body = m.body_pos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "tool_hole1_root")]
    # The ring's inner apothem (its boxes' inner faces) less half the arm's thickness, +50 µm.
    box = m.geom_size[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "tool_hole1_hc_0")]
    apothem = abs(m.geom_pos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "tool_hole1_hc_0")][0]) - box[0]
    drop = apothem - 0.0075 / 2 + 5e-5 + drop_extra
    ring = frame + hang + np.array([fraction * (corner[0] - hang[0]), 0.0, -drop])
    quat = np.array([math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0])  # a quarter turn about y
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, quat)
    tool = ring - rot.reshape(3, 3) @ ring_body
    for joint, pos, q in [("stand_joint0", stand, [1, 0, 0, 0]), ("frame_joint0", frame, [1, 0, 0, 0]), ("tool_joint0", tool, quat)]:
        start = sim.model.get_joint_qpos_addr(joint)[0]
        sim.data.qpos[start : start + 7] = [*pos, *q]
        vel = sim.model.get_joint_qvel_addr(joint)[0]
        sim.data.qvel[vel : vel + 6] = 0
    sim.forward()
    return bool(env._check_frame_assembled()), bool(env._check_tool_on_frame())


def compare_tool_hang_success(env):
    """robosuite's checks on the states pacl's unit tests judge (src/sim/tasks/tool_hang.rs):
    the goal state, its near misses, and the goal state after two seconds of physics."""
    section("tool_hang: robosuite's checks on the states pacl's tests judge (frame_assembled, tool_on_frame)")
    env.reset()
    arm = env.robots[0]
    qpos = np.array(arm.init_qpos, dtype=float)
    qpos[0] = 1.5
    env.sim.data.qpos[arm._ref_joint_pos_indexes] = qpos
    cases = [
        ("goal", {}, (True, True)),
        ("frame tip 6 cm above the base", {"lift": 0.06}, (False, True)),
        ("rod 1 cm beside the tube", {"frame_shift": (0.01, 0.0, 0.0)}, (False, True)),
        ("ring 2 mm above resting", {"drop_extra": -0.002}, (True, False)),
        ("ring beyond the arm's free end", {"fraction": -0.1}, (True, False)),
    ]
    for name, kwargs, pacl_says in cases:
        got = tool_hang_goal(env, **kwargs)
        verdict = "agrees" if got == pacl_says else "DIFFERS"
        print(f"  {name:<32} robosuite {got}, pacl {pacl_says}: {verdict}")
    tool_hang_goal(env)
    # Two seconds with the arm held where it is (robosuite's OSC with zero deltas).
    held = 0
    for _ in range(40):
        env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
        held += bool(env._check_success())
    print(f"  goal held under physics: success on {held} of 40 steps (pacl: 40 of 40)")


EMPTY = None


def main():
    global EMPTY
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pacl", default="target/debug/pacl", help="the pacl binary")
    parser.add_argument("--tasks", default="lift,can,square")
    args = parser.parse_args()
    pacl = Pacl(args.pacl)
    print(f"robosuite {robosuite.__version__}, MuJoCo (python) {mujoco.__version__}")
    with tempfile.TemporaryDirectory() as workdir:
        EMPTY = str(Path(workdir) / "empty.json")
        Path(EMPTY).write_text("[]")
        actions = free_space_actions()
        actions_file = str(Path(workdir) / "free_space.json")
        Path(actions_file).write_text(json.dumps(actions))
        for task in args.tasks.split(","):
            env = make_env(task)
            obs = env.reset()
            compare_keys(task, env, obs, pacl)
            compare_objects(task, env, pacl)
            compare_free_space(task, env, pacl, actions_file, actions)
            if task == "tool_hang":
                # No scripted operator to record a demonstration from: the states pacl's tests judge.
                compare_tool_hang_success(env)
            else:
                compare_success(task, env, pacl, workdir)
            env.close()


if __name__ == "__main__":
    main()
