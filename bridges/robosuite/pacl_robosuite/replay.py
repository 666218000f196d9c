"""Replays pacl's demonstrations in robosuite 1.5.2 and writes what robosuite did as a robomimic
dataset (issue 14, item 5): robosuite's own states, observations and success, so that a policy
can be pretrained on robosuite data where no human dataset can be downloaded.

    python -m pacl_robosuite.replay IN.hdf5 OUT.hdf5 [--demos N]

IN is pacl's robomimic export (`pacl export DIR --format robomimic --out IN.hdf5`): per demo
`actions`, `obs/<key>` and `states`, which are pacl's NATIVE simulator states `[time, qpos, qvel]`
(docs/formats.md), not robosuite's. The task is `data.attrs["env_args"]`'s `env_name`.

Per demo: the environment is built as the bridge builds it (`bridge.make_env`) and reset (its
generator seeded with the demo's number, so a rerun draws the same cube sizes), then robosuite's
arm joints, fingers and the task objects' free joints (position and quaternion, MuJoCo's w x y z
in both; ToolHang's stand, frame and wrench) are set from pacl's `states[0]`, positions and velocities; the other bodies stay where
robosuite's reset put them. The start is checked: robosuite's `robot0_eef_pos` and `object` after
the transfer against pacl's recorded `obs/robot0_eef_pos[0]` and `obs/object[0]` (refused beyond
`--tolerance`). Then the demo's actions run open loop, one `env.step` each (clipped to [-1, 1], as
the bridge does), until robosuite's `_check_success()` first holds (success) or the actions end
(failure).

OUT has robomimic's layout (as its `dataset_states_to_obs.py` writes it): `data/demo_<i>/{actions,
obs/<key>, next_obs/<key>, states, rewards, dones}` with attributes `num_samples` and
`model_file`; `data` attributes `env_args` (robosuite's `env_name` and `env_version`, `type` 1,
the `env_kwargs` of `bridge.env_kwargs`) and `total`; `mask/success`, `mask/failure` and the
operator masks of IN (`better`, `okay`, `worse`) for the demos replayed. The observations are
the ones robosuite returns online (before each step: the previous step's), as a policy served by
the bridge sees them. It is written to a temporary file beside OUT, renamed at the end.

A bad input (not HDF5, no `data`, a demo without `actions` or `states`, an `env_name` without a
known pacl scene layout, ...) fails with one line `IN: PART: what is wrong` and exit status 2,
before any environment is built.
"""

import argparse
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pacl_robosuite.bridge import ALIASES, TASKS, env_kwargs, low_dim, make_env

ROBOMIMIC_ENV_TYPE = 1  # robomimic's EnvType.ROBOSUITE_TYPE
OPERATOR_MASKS = ("better", "okay", "worse")
ARM_JOINTS = [f"robot0_joint{j}" for j in range(1, 8)]
FINGER_JOINTS = ["gripper0_right_finger_joint1", "gripper0_right_finger_joint2"]


@dataclass(frozen=True)
class PaclScene:
    """Where pacl's own MuJoCo scene keeps what is transferred. pacl's `scene_xml`
    (src/sim/env.rs) writes the task's world (`Task::world_xml`, src/sim/tasks/*.rs: its free
    bodies, the objects, in the order given here) before the arm (`panda::arm_body_xml`:
    `robot0_joint1..7`, then `robot0_finger_joint1`, `robot0_finger_joint2`, both slides, finger
    2 on the negative side as robosuite's). So with k objects qpos = [objects 7k (each x y z,
    w x y z), arm 7, fingers 2] and qvel = [objects 6k, arm 7, fingers 2], and a state row is
    [time, qpos, qvel]: 32 wide for one object (Lift, Can, Square), 58 for ToolHang's three."""

    object_joints: tuple  # robosuite's free joints of the task objects, in pacl's qpos order

    @property
    def objects(self):
        return len(self.object_joints)

    def object_qpos(self, i):
        return slice(7 * i, 7 * i + 7)

    def object_qvel(self, i):
        return slice(6 * i, 6 * i + 6)

    @property
    def arm_qpos(self):
        return slice(7 * self.objects, 7 * self.objects + 7)

    @property
    def finger_qpos(self):
        return slice(7 * self.objects + 7, 7 * self.objects + 9)

    @property
    def arm_qvel(self):
        return slice(6 * self.objects, 6 * self.objects + 7)

    @property
    def finger_qvel(self):
        return slice(6 * self.objects + 7, 6 * self.objects + 9)

    @property
    def nq(self):
        return 7 * self.objects + 9

    @property
    def nv(self):
        return 6 * self.objects + 9

    @property
    def width(self):
        return 1 + self.nq + self.nv


# pacl's tasks whose scenes this replay maps (Transport, two arms, is not done). ToolHang's
# three objects are free bodies in both simulators (robosuite's stand too, 8.76 kg).
SCENES = {
    "lift": PaclScene(("cube_joint0",)),
    "can": PaclScene(("Can_joint0",)),
    "square": PaclScene(("SquareNut_joint0",)),
    "tool_hang": PaclScene(("stand_joint0", "frame_joint0", "tool_joint0")),
}


class BadInput(Exception):
    def __init__(self, path, part, what):
        super().__init__(f"{path}: {part}: {what}")


@dataclass
class Demo:
    name: str
    actions: np.ndarray
    states: np.ndarray
    obs0: dict  # pacl's first observation, the keys the start check compares (where present)
    native: str  # pacl's outcome: success / failure / unknown


def _demo_number(name):
    try:
        return int(name.removeprefix("demo_"))
    except ValueError:
        return None


def read_input(path, limit=None):
    """The task and demos of pacl's export at `path` (raises BadInput)."""
    import h5py

    if not Path(path).is_file():
        raise BadInput(path, "file", "no such file")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise BadInput(path, "file", f"not a readable HDF5 file (truncated?): {e}") from None
    with f:
        if "data" not in f or not isinstance(f["data"], h5py.Group):
            raise BadInput(path, "data", "missing (not a robomimic dataset)")
        data = f["data"]
        if "env_args" not in data.attrs:
            raise BadInput(path, "data/env_args", "missing")
        try:
            args = json.loads(data.attrs["env_args"])
            env_name = args["env_name"]
        except (ValueError, TypeError, KeyError) as e:
            raise BadInput(path, "data/env_args", f"not robomimic's env_args JSON with an env_name: {e}") from None
        task = env_name if env_name in TASKS else ALIASES.get(env_name)
        if task not in SCENES:
            known = ", ".join(TASKS[t].env_name for t in SCENES)
            raise BadInput(path, "data/env_args", f"env_name `{env_name}`: this replay maps pacl's scenes of {known} only")
        scene = SCENES[task]
        names = sorted((n for n in data if _demo_number(n) is not None), key=_demo_number)
        if not names:
            raise BadInput(path, "data", "no demo_<i> groups")
        if limit is not None:
            names = names[:limit]
        masks = {}
        for m in ("success", "failure", *OPERATOR_MASKS):
            if "mask" in f and m in f["mask"]:
                masks[m] = {n.decode() if isinstance(n, bytes) else str(n) for n in f["mask"][m][()]}
        demos = []
        for name in names:
            g = data[name]
            for key in ("actions", "states"):
                if key not in g:
                    raise BadInput(path, f"data/{name}/{key}", "missing")
            actions = np.asarray(g["actions"][()], dtype=np.float64)
            states = np.asarray(g["states"][()], dtype=np.float64)
            if actions.ndim != 2 or actions.shape[1] != 7 or len(actions) == 0:
                raise BadInput(path, f"data/{name}/actions", f"shape {list(actions.shape)}, expected [T, 7] with T > 0")
            if states.ndim != 2 or states.shape[1] != scene.width:
                raise BadInput(
                    path,
                    f"data/{name}/states",
                    f"shape {list(states.shape)}: pacl's {task} scene has rows of {scene.width} "
                    f"(time, {scene.nq} qpos, {scene.nv} qvel)",
                )
            if len(states) != len(actions):
                raise BadInput(path, f"data/{name}/states", f"{len(states)} steps, `actions` has {len(actions)}")
            obs0 = {}
            for key in ("robot0_eef_pos", "object"):
                if "obs" in g and key in g["obs"]:
                    obs0[key] = np.asarray(g["obs"][key][0], dtype=np.float64)
            native = "success" if name in masks.get("success", ()) else "failure" if name in masks.get("failure", ()) else "unknown"
            demos.append(Demo(name, actions, states, obs0, native))
        operator = {m: masks[m] for m in OPERATOR_MASKS if m in masks}
        return task, demos, operator


def set_start(env, scene, row):
    """Sets robosuite's arm, fingers and objects from one of pacl's state rows; forward."""
    sim = env.sim
    qpos = row[1 : 1 + scene.nq]
    qvel = row[1 + scene.nq :]
    model = sim.model
    for names, qp, qv in (
        (ARM_JOINTS, qpos[scene.arm_qpos], qvel[scene.arm_qvel]),
        (FINGER_JOINTS, qpos[scene.finger_qpos], qvel[scene.finger_qvel]),
    ):
        for name, p, v in zip(names, qp, qv):
            sim.data.qpos[model.get_joint_qpos_addr(name)] = p
            sim.data.qvel[model.get_joint_qvel_addr(name)] = v
    for i, joint in enumerate(scene.object_joints):
        start, end = model.get_joint_qpos_addr(joint)
        sim.data.qpos[start:end] = qpos[scene.object_qpos(i)]
        start, end = model.get_joint_qvel_addr(joint)
        sim.data.qvel[start:end] = qvel[scene.object_qvel(i)]
    sim.forward()


def observe(env):
    # Twice: robosuite's gripper-relative object observables (Can's, Square's) read a cache that
    # the first pass after a state change fills.
    env._get_observations(force_update=True)
    return env._get_observations(force_update=True)


def start_differences(first, obs0):
    """Largest absolute differences (m, or quaternion units for `object`) between robosuite's
    start and pacl's recorded one, per compared key."""
    out = {}
    for key, theirs in obs0.items():
        ours = np.asarray(first[key], dtype=np.float64)
        if ours.shape == theirs.shape:
            out[key] = float(np.max(np.abs(ours - theirs)))
    return out


def replay_demo(env, task, scene, demo, seed):
    """One demo replayed in robosuite: its arrays, outcome and step times."""
    env.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state
    env.reset()
    model_file = env.sim.model.get_xml()
    set_start(env, scene, demo.states[0])
    obs = low_dim(observe(env), ["robot0"])
    diffs = start_differences(obs, demo.obs0)
    rows = {"actions": [], "states": [], "rewards": [], "obs": {k: [] for k in obs}, "next_obs": {k: [] for k in obs}}
    step_times = []
    success = False
    for action in demo.actions:
        applied = np.clip(action, -1.0, 1.0)
        rows["actions"].append(applied)
        rows["states"].append(np.array(env.sim.get_state().flatten()))
        for k, v in obs.items():
            rows["obs"][k].append(np.array(v, dtype=np.float64))
        t0 = time.perf_counter()
        raw, _, _, _ = env.step(applied)
        step_times.append(time.perf_counter() - t0)
        obs = low_dim(raw, ["robot0"])
        for k, v in obs.items():
            rows["next_obs"][k].append(np.array(v, dtype=np.float64))
        success = bool(env._check_success())
        rows["rewards"].append(1.0 if success else 0.0)
        if success:
            break
    return rows, model_file, ("success" if success else "failure"), diffs, step_times


def write_output(out, task, results, operator):
    import h5py

    out = Path(out)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    try:
        with h5py.File(tmp, "w") as f:
            data = f.create_group("data")
            import robosuite

            args = {
                "env_name": TASKS[task].env_name,
                "env_version": robosuite.__version__,
                "type": ROBOMIMIC_ENV_TYPE,
                "env_kwargs": env_kwargs(task),
            }
            data.attrs["env_args"] = json.dumps(args)
            total = 0
            masks = {"success": [], "failure": []}
            for name, (rows, model_file, outcome) in results.items():
                g = data.create_group(name)
                n = len(rows["actions"])
                total += n
                g.attrs["num_samples"] = n
                g.attrs["model_file"] = model_file
                g.create_dataset("actions", data=np.asarray(rows["actions"], dtype=np.float64))
                g.create_dataset("states", data=np.asarray(rows["states"], dtype=np.float64))
                g.create_dataset("rewards", data=np.asarray(rows["rewards"], dtype=np.float64))
                dones = np.zeros(n, dtype=np.int64)
                dones[-1] = 1
                g.create_dataset("dones", data=dones)
                for part in ("obs", "next_obs"):
                    sub = g.create_group(part)
                    for k, v in rows[part].items():
                        sub.create_dataset(k, data=np.asarray(v, dtype=np.float64))
                masks[outcome].append(name)
            data.attrs["total"] = total
            for m, names in operator.items():
                masks[m] = [n for n in results if n in names]
            mask = f.create_group("mask")
            for m, names in masks.items():
                mask.create_dataset(m, data=np.array([n.encode() for n in names], dtype="S"))
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()


def main(argv=None):
    parser = argparse.ArgumentParser(
        prog="python -m pacl_robosuite.replay",
        description="Replay pacl's robomimic export in robosuite; write robosuite's states as a robomimic dataset.",
    )
    parser.add_argument("input", help="pacl's robomimic export (pacl export DIR --format robomimic)")
    parser.add_argument("output", help="the robomimic dataset to write (replaced atomically)")
    parser.add_argument("--demos", type=int, default=None, help="replay only the first N demos")
    parser.add_argument(
        "--tolerance",
        type=float,
        default=0.01,
        help="largest start difference (robot0_eef_pos and object, absolute) accepted (default 0.01)",
    )
    args = parser.parse_args(argv)
    if args.demos is not None and args.demos < 1:
        parser.error("--demos must be at least 1")
    try:
        task, demos, operator = read_input(args.input, args.demos)
    except BadInput as e:
        print(f"replay: {e}", file=sys.stderr)
        return 2
    scene = SCENES[task]
    os.environ.setdefault("MUJOCO_GL", "disable")
    t0 = time.perf_counter()
    env = make_env(task)
    print(f"replay: {args.input}: {len(demos)} {TASKS[task].env_name} demos; environment built in {time.perf_counter() - t0:.1f} s")
    results = {}
    step_times = []
    reset_times = []
    agree = 0
    worst = {}
    for demo in demos:
        t1 = time.perf_counter()
        rows, model_file, outcome, diffs, times = replay_demo(env, task, scene, demo, _demo_number(demo.name))
        reset_times.append(time.perf_counter() - t1 - sum(times))
        for key, d in diffs.items():
            worst[key] = max(worst.get(key, 0.0), d)
        far = {k: d for k, d in diffs.items() if d > args.tolerance}
        if far:
            shown = ", ".join(f"{k} {d:.4f}" for k, d in far.items())
            print(
                f"replay: {args.input}: data/{demo.name}: robosuite's start differs from pacl's obs[0] by {shown} "
                f"(> {args.tolerance}): the state mapping does not fit this file",
                file=sys.stderr,
            )
            return 1
        step_times += times
        results[demo.name] = (rows, model_file, outcome)
        agree += outcome == demo.native
        shown = ", ".join(f"{k} {1000 * d:.2f} mm" if k.endswith("pos") else f"{k} {d:.4f}" for k, d in diffs.items())
        print(
            f"{demo.name}: native {demo.native}, robosuite {outcome}, {len(rows['actions'])} of {len(demo.actions)} steps"
            f" (start differences: {shown or 'no pacl obs to compare'})"
        )
    env.close()
    write_output(args.output, task, results, operator)
    successes = sum(r[2] == "success" for r in results.values())
    native = sum(d.native == "success" for d in demos)
    per_step = float(np.mean(step_times)) if step_times else float("nan")
    print(
        f"replay: {successes} of {len(results)} succeed in robosuite ({native} natively; same outcome in {agree}); "
        f"{len(step_times)} steps at {1000 * per_step:.1f} ms per env.step; reset + start {np.mean(reset_times):.2f} s per demo; "
        f"largest start differences: " + ", ".join(f"{k} {d:.4f}" for k, d in worst.items())
    )
    print(f"replay: wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
