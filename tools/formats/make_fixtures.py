"""Writes the dataset fixtures of pacl's format tests, independently of pacl:

- tests/fixtures/formats/lift_robomimic.hdf5 with h5py, in robomimic's layout (the layout of its
  `ph` / `mh` low-dim files: `data/demo_*` with actions, rewards, dones, states, obs/<key>,
  next_obs/<key>, the `env_args` JSON attribute, `mask/<filter>` lists of demo names);
- tests/fixtures/formats/lift_lerobot/ with pyarrow, in LeRobot v3's layout (meta/info.json,
  meta/stats.json, meta/tasks.parquet, meta/episodes/chunk-000/file-000.parquet,
  data/chunk-000/file-000.parquet), low-dim features only.

Values are a seeded function of (demo, step, key) so that tests can recompute them: see
`value()` and tests/it/formats.rs. Run with tools/formats/setup.sh's venv:

    tools/formats/.venv/bin/python tools/formats/make_fixtures.py
"""

import json
import pathlib
import shutil

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

ROOT = pathlib.Path(__file__).resolve().parents[2]
OUT = ROOT / "tests" / "fixtures" / "formats"

# robomimic's low-dim keys for Lift, with their dimensions.
KEYS = {"object": 10, "robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2}
LENGTHS = [5, 7, 6, 4]
ACTION_DIM = 7
STATE_DIM = 32


def value(demo, t, slot, j):
    """The fixture's value of element j of slot (0: action, 1 + i: the i-th key, sorted) at step t.

    A dyadic fraction, so it is exact in float32 and float64 alike.
    """
    return ((demo * 131 + t * 17 + slot * 7 + j * 3) % 64) / 32.0 - 1.0


def array(demo, length, slot, dim):
    return np.array([[value(demo, t, slot, j) for j in range(dim)] for t in range(length)], dtype=np.float64)


def robomimic():
    path = OUT / "lift_robomimic.hdf5"
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        env_args = {
            "env_name": "Lift",
            "type": 1,
            "env_kwargs": {"robots": ["Panda"], "control_freq": 20, "controller_configs": {"type": "OSC_POSE"}},
        }
        data.attrs["env_args"] = json.dumps(env_args, indent=4)
        data.attrs["total"] = sum(LENGTHS)
        for demo, length in enumerate(LENGTHS):
            g = data.create_group(f"demo_{demo}")
            g.attrs["num_samples"] = length
            g.create_dataset("actions", data=array(demo, length, 0, ACTION_DIM))
            rewards = np.zeros(length)
            rewards[-1] = 1.0
            dones = np.zeros(length, dtype=np.int64)
            dones[-1] = 1
            g.create_dataset("rewards", data=rewards)
            g.create_dataset("dones", data=dones)
            g.create_dataset("states", data=np.full((length, STATE_DIM), demo, dtype=np.float64))
            for i, (key, dim) in enumerate(sorted(KEYS.items())):
                obs = array(demo, length, 1 + i, dim)
                g.create_dataset(f"obs/{key}", data=obs)
                g.create_dataset(f"next_obs/{key}", data=np.concatenate([obs[1:], obs[-1:]]))
            # One camera, 2 x 3 pixels, on every demo.
            image = np.arange(length * 2 * 3 * 3, dtype=np.uint8).reshape(length, 2, 3, 3) + demo
            g.create_dataset("obs/agentview_image", data=image)
        # robomimic writes its filters as fixed-length byte strings (numpy "S").
        masks = {"train": [0, 1, 2], "valid": [3], "better": [1, 3], "okay": [0], "worse": [2]}
        for name, demos in masks.items():
            f.create_dataset(f"mask/{name}", data=np.array([f"demo_{d}" for d in demos], dtype="S"))
    print(f"wrote {path} ({path.stat().st_size} bytes)")


def fixed_list(rows, dim):
    flat = pa.array(np.asarray(rows, dtype=np.float32).reshape(-1))
    return pa.FixedSizeListArray.from_arrays(flat, dim)


def lerobot():
    root = OUT / "lift_lerobot"
    if root.exists():
        shutil.rmtree(root)
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    (root / "data" / "chunk-000").mkdir(parents=True)
    fps = 20
    columns = {name: [] for name in ["observation.state", "action", "timestamp", "frame_index", "episode_index", "index", "task_index", "next.reward", "next.done"]}
    per_key = {key: [] for key in KEYS}
    index = 0
    for demo, length in enumerate(LENGTHS):
        for t in range(length):
            state = []
            for i, (key, dim) in enumerate(sorted(KEYS.items())):
                v = [value(demo, t, 1 + i, j) for j in range(dim)]
                per_key[key].append(v)
                state.extend(v)
            columns["observation.state"].append(state)
            columns["action"].append([value(demo, t, 0, j) for j in range(ACTION_DIM)])
            columns["timestamp"].append(t / fps)
            columns["frame_index"].append(t)
            columns["episode_index"].append(demo)
            columns["index"].append(index)
            columns["task_index"].append(0)
            columns["next.reward"].append(1.0 if t == length - 1 else 0.0)
            columns["next.done"].append(t == length - 1)
            index += 1
    state_dim = sum(KEYS.values())
    arrays = {f"observation.{key}": fixed_list(rows, KEYS[key]) for key, rows in sorted(per_key.items())}
    arrays["observation.state"] = fixed_list(columns["observation.state"], state_dim)
    arrays["action"] = fixed_list(columns["action"], ACTION_DIM)
    arrays["timestamp"] = pa.array(columns["timestamp"], type=pa.float32())
    for name in ["frame_index", "episode_index", "index", "task_index"]:
        arrays[name] = pa.array(columns[name], type=pa.int64())
    arrays["next.reward"] = pa.array(columns["next.reward"], type=pa.float32())
    arrays["next.done"] = pa.array(columns["next.done"], type=pa.bool_())
    pq.write_table(pa.table(arrays), root / "data" / "chunk-000" / "file-000.parquet")

    tasks = pa.table({"task_index": pa.array([0], type=pa.int64()), "task": ["lift"]})
    pq.write_table(tasks, root / "meta" / "tasks.parquet")

    starts = np.cumsum([0] + LENGTHS[:-1]).tolist()
    episodes = pa.table({
        "episode_index": pa.array(range(len(LENGTHS)), type=pa.int64()),
        "tasks": pa.array([["lift"]] * len(LENGTHS), type=pa.list_(pa.string())),
        "length": pa.array(LENGTHS, type=pa.int64()),
        "data/chunk_index": pa.array([0] * len(LENGTHS), type=pa.int64()),
        "data/file_index": pa.array([0] * len(LENGTHS), type=pa.int64()),
        "dataset_from_index": pa.array(starts, type=pa.int64()),
        "dataset_to_index": pa.array([s + n for s, n in zip(starts, LENGTHS)], type=pa.int64()),
    })
    pq.write_table(episodes, root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")

    features = {f"observation.{key}": {"dtype": "float32", "shape": [dim], "names": None} for key, dim in sorted(KEYS.items())}
    features["observation.state"] = {"dtype": "float32", "shape": [state_dim], "names": None}
    features["action"] = {"dtype": "float32", "shape": [ACTION_DIM], "names": None}
    for name in ["timestamp", "next.reward"]:
        features[name] = {"dtype": "float32", "shape": [1], "names": None}
    for name in ["frame_index", "episode_index", "index", "task_index"]:
        features[name] = {"dtype": "int64", "shape": [1], "names": None}
    features["next.done"] = {"dtype": "bool", "shape": [1], "names": None}
    info = {
        "codebase_version": "v3.0",
        "robot_type": "panda",
        "total_episodes": len(LENGTHS),
        "total_frames": sum(LENGTHS),
        "total_tasks": 1,
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": fps,
        "splits": {"train": f"0:{len(LENGTHS)}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": None,
        "features": features,
    }
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    stats = {"action": {"min": [-1.0] * ACTION_DIM, "max": [1.0] * ACTION_DIM}}
    (root / "meta" / "stats.json").write_text(json.dumps(stats, indent=4))
    print(f"wrote {root}")


if __name__ == "__main__":
    OUT.mkdir(parents=True, exist_ok=True)
    robomimic()
    lerobot()
