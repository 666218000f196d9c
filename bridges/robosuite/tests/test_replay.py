"""`python -m pacl_robosuite.replay` on a tiny input written here in the layout of pacl's robomimic
export (no pacl binary): one Lift demo whose `states[0]` is a robosuite start moved into pacl's
qpos order, and a few zero actions."""

import json
import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from pacl_robosuite.bridge import low_dim, make_env
from pacl_robosuite.replay import ARM_JOINTS, FINGER_JOINTS, SCENES, main, observe

STEPS = 4


def pacl_state(env, scene):
    """robosuite's current arm, fingers and object as one of pacl's state rows."""
    model, data = env.sim.model, env.sim.data
    qpos, qvel = np.zeros(scene.nq), np.zeros(scene.nv)
    qpos[scene.arm_qpos] = [data.qpos[model.get_joint_qpos_addr(j)] for j in ARM_JOINTS]
    qpos[scene.finger_qpos] = [data.qpos[model.get_joint_qpos_addr(j)] for j in FINGER_JOINTS]
    qvel[scene.arm_qvel] = [data.qvel[model.get_joint_qvel_addr(j)] for j in ARM_JOINTS]
    qvel[scene.finger_qvel] = [data.qvel[model.get_joint_qvel_addr(j)] for j in FINGER_JOINTS]
    for i, joint in enumerate(scene.object_joints):
        start, end = model.get_joint_qpos_addr(joint)
        qpos[scene.object_qpos(i)] = data.qpos[start:end]
        start, end = model.get_joint_qvel_addr(joint)
        qvel[scene.object_qvel(i)] = data.qvel[start:end]
    return np.concatenate([[data.time], qpos, qvel])


def write_input(path, task, env_name, seed):
    """IN.hdf5 at `path` for `task` and the robosuite start it was made from (drawn with `seed`,
    another than the replay's reset uses, so the start differs from the one that reset draws)."""
    env = make_env(task)
    env.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state
    env.reset()
    # Observed again: the gripper-relative parts of ToolHang's reset observation are zeros (the
    # cache they read is filled by the first pass), as `replay.observe` says.
    obs = low_dim(observe(env), ["robot0"])
    row = pacl_state(env, SCENES[task])
    env.close()
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": env_name, "type": 1, "env_kwargs": {"robots": ["Panda"], "control_freq": 20}})
        data.attrs["total"] = STEPS
        g = data.create_group("demo_0")
        g.attrs["num_samples"] = STEPS
        g.create_dataset("actions", data=np.zeros((STEPS, 7)))
        g.create_dataset("states", data=np.repeat(row[None], STEPS, axis=0))
        for key, value in obs.items():
            g.create_dataset(f"obs/{key}", data=np.repeat(np.asarray(value)[None], STEPS, axis=0))
        f.create_dataset("mask/failure", data=np.array([b"demo_0"]))
        f.create_dataset("mask/success", data=np.array([], dtype="S8"))
        f.create_dataset("mask/okay", data=np.array([b"demo_0"]))
    return path, obs


@pytest.fixture(scope="module")
def pacl_input(tmp_path_factory):
    return write_input(tmp_path_factory.mktemp("replay") / "in.hdf5", "lift", "Lift", 12345)


def test_a_pacl_demo_replays_into_robomimics_layout(pacl_input, tmp_path, capsys):
    path, start = pacl_input
    out = tmp_path / "out.hdf5"
    assert main([str(path), str(out)]) == 0
    printed = capsys.readouterr().out
    assert "demo_0: native failure, robosuite failure, 4 of 4 steps" in printed, printed
    assert "0 of 1 succeed in robosuite" in printed and "ms per env.step" in printed, printed
    assert not list(tmp_path.glob(".*tmp")), "the temporary file is gone"
    with h5py.File(out, "r") as f:
        args = json.loads(f["data"].attrs["env_args"])
        assert (args["env_name"], args["env_version"], args["type"]) == ("Lift", "1.5.2", 1)
        kwargs = args["env_kwargs"]
        assert kwargs["robots"] == ["Panda"] and kwargs["control_freq"] == 20
        assert kwargs["controller_configs"]["body_parts"]["right"]["type"] == "OSC_POSE"
        assert f["data"].attrs["total"] == STEPS
        demo = f["data/demo_0"]
        assert demo.attrs["num_samples"] == STEPS
        assert "<mujoco" in demo.attrs["model_file"]
        assert demo["actions"].shape == (STEPS, 7)
        assert demo["states"].shape == (STEPS, 32)  # robosuite's Lift: time, 16 qpos, 15 qvel
        assert demo["rewards"][()].tolist() == [0.0] * STEPS
        assert demo["dones"][()].tolist() == [0] * (STEPS - 1) + [1]
        dims = {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2, "object": 10}
        for part in ("obs", "next_obs"):
            assert {k: demo[part][k].shape for k in demo[part]} == {k: (STEPS, d) for k, d in dims.items()}
        # next_obs is the following step's obs.
        assert np.array_equal(demo["next_obs/object"][:-1], demo["obs/object"][1:])
        # The start transferred: robosuite's first observation is the one the state came from.
        for key in ("robot0_eef_pos", "object", "robot0_gripper_qpos"):
            assert np.abs(demo["obs"][key][0] - start[key]).max() < 1e-6, key
        # robosuite's own state: its qpos order (arm first), the cube's free joint at 10..16.
        assert np.abs(demo["states"][0, 10:13] - start["object"][:3]).max() < 1e-9
        masks = {k: list(f["mask"][k][()]) for k in f["mask"]}
        assert masks == {"success": [], "failure": [b"demo_0"], "okay": [b"demo_0"]}


def test_tool_hangs_three_objects_transfer(tmp_path, capsys):
    """ToolHang's stand, frame and wrench are three free bodies, before the arm in pacl's qpos
    and after it in robosuite's: a start goes over by joint name, exactly."""
    path, start = write_input(tmp_path / "in.hdf5", "tool_hang", "ToolHang", 777)
    out = tmp_path / "out.hdf5"
    assert main([str(path), str(out)]) == 0
    printed = capsys.readouterr().out
    assert "demo_0: native failure, robosuite failure, 4 of 4 steps" in printed, printed
    with h5py.File(out, "r") as f:
        demo = f["data/demo_0"]
        assert demo["states"].shape == (STEPS, 58)  # time, 9 + 3 x 7 qpos, 9 + 3 x 6 qvel
        assert demo["obs/object"].shape == (STEPS, 44)
        for key in ("robot0_eef_pos", "object", "robot0_gripper_qpos"):
            assert np.abs(demo["obs"][key][0] - start[key]).max() < 1e-6, key
        # robosuite's qpos: arm 7, fingers 2, then the stand's, the frame's and the tool's free
        # joints. `object` is base, frame, tool, each as (to-eef pos 3, quat 4, pos 3, quat 4);
        # only the tool's pos is its body origin (the base's is a geom's, the frame's a site's).
        assert np.abs(demo["states"][0, 24:27] - start["object"][35:38]).max() < 1e-9


def run(*args):
    env = dict(os.environ, MUJOCO_GL="disable")
    return subprocess.run(
        [sys.executable, "-m", "pacl_robosuite.replay", *map(str, args)], capture_output=True, text=True, env=env, timeout=60
    )


def test_bad_inputs_are_named_with_exit_status_2(pacl_input, tmp_path):
    path, _ = pacl_input
    truncated = tmp_path / "truncated.hdf5"
    truncated.write_bytes(Path(path).read_bytes()[:1000])
    no_states = tmp_path / "no_states.hdf5"
    no_states.write_bytes(Path(path).read_bytes())
    with h5py.File(no_states, "a") as f:
        del f["data/demo_0/states"]
    stack = tmp_path / "stack.hdf5"
    stack.write_bytes(Path(path).read_bytes())
    with h5py.File(stack, "a") as f:
        f["data"].attrs["env_args"] = json.dumps({"env_name": "Stack", "type": 1, "env_kwargs": {}})
    for bad, part in [
        (truncated, "file: not a readable HDF5 file"),
        (no_states, "data/demo_0/states: missing"),
        (stack, "data/env_args: env_name `Stack`"),
    ]:
        done = run(bad, tmp_path / "out.hdf5")
        assert done.returncode == 2, (bad, done.stderr)
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"replay: {bad}: {part}"), done.stderr
        assert not (tmp_path / "out.hdf5").exists()
