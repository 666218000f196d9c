"""Reads pacl's exports of one directory of episodes with the formats' own libraries, h5py and
pyarrow, and checks robomimic's and LeRobot v3's layouts, and that both hold the same values.

    python tools/formats/check_exports.py EXPORT.hdf5 LEROBOT_DIR

Exits 1 naming the first thing that is wrong. Run by .ci/run.
"""

import json
import pathlib
import sys

import h5py
import numpy as np
import pyarrow.parquet as pq


def fail(message):
    print(f"check_exports: {message}", file=sys.stderr)
    sys.exit(1)


def expect(condition, message):
    if not condition:
        fail(message)


def robomimic(path):
    demos = {}
    with h5py.File(path, "r") as f:
        data = f["data"]
        env_args = json.loads(data.attrs["env_args"])
        expect(env_args["env_name"] in {"Lift", "PickPlaceCan", "NutAssemblySquare"}, f"env_name {env_args['env_name']}")
        expect(env_args["type"] == 1, "env_args type is robosuite's (1)")
        names = sorted(data.keys(), key=lambda n: int(n.split("_")[1]))
        total = 0
        for name in names:
            g = data[name]
            n = int(g.attrs["num_samples"])
            total += n
            for key in ["actions", "rewards", "dones", "states"]:
                expect(key in g, f"{name}/{key} missing")
                expect(g[key].shape[0] == n, f"{name}/{key} has {g[key].shape[0]} rows, num_samples {n}")
            expect(g["dones"][-1] == 1, f"{name}/dones does not end the demo")
            obs = {k: g["obs"][k][()] for k in g["obs"].keys()}
            for k, v in obs.items():
                expect(v.shape[0] == n, f"{name}/obs/{k} length")
                expect(g["next_obs"][k].shape == v.shape, f"{name}/next_obs/{k} shape")
            demos[name] = {"actions": g["actions"][()], "obs": obs, "reward": float(g["rewards"][-1])}
        expect(int(data.attrs["total"]) == total, "data/total")
        success = {s.decode() for s in f["mask/success"][()]}
        failure = {s.decode() for s in f["mask/failure"][()]}
        expect(success | failure == set(names) and not success & failure, "mask/success and mask/failure split the demos")
        for name in success:
            expect(demos[name]["reward"] == 1.0, f"{name} is a success with last reward {demos[name]['reward']}")
    return [demos[n] for n in names]


def lerobot(root):
    root = pathlib.Path(root)
    info = json.loads((root / "meta/info.json").read_text())
    expect(info["codebase_version"] == "v3.0", "codebase_version")
    stats = json.loads((root / "meta/stats.json").read_text())
    data = pq.read_table(root / "data/chunk-000/file-000.parquet")
    for name, feature in info["features"].items():
        expect(name in data.column_names, f"feature {name} has no column in the data file")
        if feature["dtype"] in {"float32", "int64"}:
            expect(name in stats, f"stats.json lacks {name}")
    expect(data.num_rows == info["total_frames"], "total_frames")
    tasks = pq.read_table(root / "meta/tasks.parquet")
    expect(set(tasks.column_names) >= {"task_index", "task"}, f"tasks.parquet columns {tasks.column_names}")
    episodes = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    expect(len(episodes) == info["total_episodes"], "total_episodes")
    rows = data.to_pydict()
    out = []
    for e in episodes:
        lo, hi = e["dataset_from_index"], e["dataset_to_index"]
        expect(hi - lo == e["length"], f"episode {e['episode_index']}: from/to and length disagree")
        expect(all(i == e["episode_index"] for i in rows["episode_index"][lo:hi]), "rows of another episode")
        expect(rows["frame_index"][lo:hi] == list(range(e["length"])), "frame_index")
        obs = {n[len("observation."):]: np.array(rows[n][lo:hi]) for n in info["features"] if n.startswith("observation.") and n != "observation.state"}
        state = np.array(rows["observation.state"][lo:hi])
        expect(np.array_equal(state, np.concatenate([obs[k] for k in sorted(obs)], axis=1)), "observation.state is the keys' concatenation")
        out.append({"actions": np.array(rows["action"][lo:hi]), "obs": obs})
    return out


def main():
    if len(sys.argv) != 3:
        fail("usage: check_exports.py EXPORT.hdf5 LEROBOT_DIR")
    h5 = robomimic(sys.argv[1])
    lr = lerobot(sys.argv[2])
    expect(len(h5) == len(lr), f"{len(h5)} demos in the HDF5 file, {len(lr)} LeRobot episodes")
    for i, (a, b) in enumerate(zip(h5, lr)):
        expect(np.array_equal(a["actions"].astype(np.float32), b["actions"].astype(np.float32)), f"episode {i}: actions differ")
        low_dim = {k: v for k, v in a["obs"].items() if not k.endswith("_image")}
        expect(set(low_dim) == set(b["obs"]), f"episode {i}: observation keys differ")
        for k in low_dim:
            expect(np.array_equal(low_dim[k].astype(np.float32), b["obs"][k].astype(np.float32)), f"episode {i}: {k} differs")
    print(f"check_exports: {len(h5)} episodes, robomimic and LeRobot layouts and values agree")


if __name__ == "__main__":
    main()
