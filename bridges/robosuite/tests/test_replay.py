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
from pacl_robosuite.replay import ARM_JOINTS, FINGER_JOINTS, SCENES, main

STEPS = 4


def pacl_state(env, scene):
    """robosuite's current arm, fingers and object as one of pacl's state rows."""
    model, data = env.sim.model, env.sim.data
    qpos, qvel = np.zeros(scene.nq), np.zeros(scene.nv)
    qpos[scene.arm_qpos] = [data.qpos[model.get_joint_qpos_addr(j)] for j in ARM_JOINTS]
    qpos[scene.finger_qpos] = [data.qpos[model.get_joint_qpos_addr(j)] for j in FINGER_JOINTS]
    qvel[scene.arm_qvel] = [data.qvel[model.get_joint_qvel_addr(j)] for j in ARM_JOINTS]
    qvel[scene.finger_qvel] = [data.qvel[model.get_joint_qvel_addr(j)] for j in FINGER_JOINTS]
    start, end = model.get_joint_qpos_addr(scene.object_joint)
    qpos[scene.object_qpos] = data.qpos[start:end]
    start, end = model.get_joint_qvel_addr(scene.object_joint)
    qvel[scene.object_qvel] = data.qvel[start:end]
    return np.concatenate([[data.time], qpos, qvel])


@pytest.fixture(scope="module")
def pacl_input(tmp_path_factory):
    """IN.hdf5 and the robosuite start it was made from (another seed than the replay's reset, so
    the start differs from the one the replay's own reset draws)."""
    env = make_env("lift")
    env.rng.bit_generator.state = np.random.default_rng(12345).bit_generator.state
    obs = low_dim(env.reset(), ["robot0"])
    row = pacl_state(env, SCENES["lift"])
    env.close()
    path = tmp_path_factory.mktemp("replay") / "in.hdf5"
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "Lift", "type": 1, "env_kwargs": {"robots": ["Panda"], "control_freq": 20}})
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
