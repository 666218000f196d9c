"""Loads a LeRobot v3 export of pacl (`pacl export DIR --format lerobot --out OUT`) with the `lerobot`
package's own `LeRobotDataset`, offline, and checks what a user of it relies on:

- episodes and frames: `num_episodes`, `num_frames`, `len()` and the loaded table equal
  meta/info.json's `total_episodes` and `total_frames`;
- features: every feature of meta/info.json comes out of `dataset[i]` as a torch tensor of its
  dtype and shape (LeRobot gives shape `[1]` features as 0-d tensors), nothing else but `task`;
  `meta.stats` has min, max, mean, std of each numeric feature's shape;
- values: the first and last frame of each episode and a few seeded others equal, bit for bit,
  what pyarrow reads from the data parquet files directly;
- episode boundaries: the episodes table's `dataset_from_index` / `dataset_to_index` / `length`
  tile the frames, `index` is the row, `episode_index` is constant within an episode and
  `frame_index` counts from 0; each frame's `task` is the episode's task;
- time: `timestamp` is `frame_index / fps` within LeRobot's `tolerance_s` (1e-4 s), and a second
  `LeRobotDataset` with `delta_timestamps` (an action chunk and the previous state, as a policy
  trains on) passes LeRobot's `check_delta_timestamps` and gives, at the ends of each episode,
  the frames clamped to the episode with `*_is_pad` set past them;
- images (LeRobot's `image` feature, PNG bytes in parquet): each comes out as float32 [3, H, W]
  whose pixels times 255 are Pillow's decode of the parquet cell, exactly; `meta.camera_keys` are
  the image features, each a VISUAL policy feature, with per-channel [3, 1, 1] stats;
- a torch `DataLoader` batches it.

    tools/formats/setup_lerobot.sh
    tools/formats/.venv-lerobot/bin/python tools/formats/load_lerobot.py LEROBOT_DIR

Runs with HF_HUB_OFFLINE=1 and HF_DATASETS_OFFLINE=1 (set here, before lerobot is imported) and
a temporary `datasets` cache, so nothing is fetched and no cache of an earlier export is read.
Prints a summary and exits 0; exits 1 naming the first thing that is wrong. Not run by .ci/run
(the venv is several GB: docs/formats.md).
"""

import argparse
import json
import os
import pathlib
import random
import sys
import tempfile
import time

os.environ["HF_HUB_OFFLINE"] = "1"
os.environ["HF_DATASETS_OFFLINE"] = "1"

import numpy as np  # noqa: E402
import pyarrow as pa  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402

TORCH_DTYPES = {"float32": "torch.float32", "float64": "torch.float64", "int64": "torch.int64", "bool": "torch.bool"}


def fail(message):
    print(f"load_lerobot: {message}", file=sys.stderr)
    sys.exit(1)


def expect(condition, message):
    if not condition:
        fail(message)


def parquet_rows(root):
    """Every data file of the export, in LeRobot's order (sorted paths), read with pyarrow alone."""
    paths = sorted((root / "data").glob("*/*.parquet"))
    expect(paths, f"{root}/data has no parquet file")
    return pa.concat_tables([pq.read_table(p) for p in paths]).to_pydict()


def as_numpy(value, feature):
    return np.asarray(value, dtype=np.dtype(feature["dtype"])).reshape(tuple(feature["shape"]) if feature["shape"] != [1] else ())


def check_item(item, i, rows, features, what):
    for name, feature in features.items():
        expect(name in item, f"{what} {i}: no {name}")
        got = item[name]
        expect(str(got.dtype) == TORCH_DTYPES[feature["dtype"]], f"{what} {i}: {name} is {got.dtype}, info.json says {feature['dtype']}")
        shape = () if feature["shape"] == [1] else tuple(feature["shape"])
        expect(tuple(got.shape) == shape, f"{what} {i}: {name} has shape {tuple(got.shape)}, expected {shape}")
        want = as_numpy(rows[name][i], feature)
        expect(np.array_equal(got.numpy(), want), f"{what} {i}: {name} is {got.numpy()}, the parquet file has {want}")


def check_images(item, i, rows, images, what):
    """An image feature comes out of LeRobotDataset as torchvision's ToTensor of the PNG: float32
    [3, H, W] in [0, 1]; its pixels times 255 are the cell's PNG decoded by Pillow, exactly."""
    import io

    from PIL import Image

    for name, feature in images.items():
        expect(name in item, f"{what} {i}: no {name}")
        got = item[name]
        h, w, c = feature["shape"]
        expect(str(got.dtype) == "torch.float32", f"{what} {i}: {name} is {got.dtype}, LeRobot gives images as float32")
        expect(tuple(got.shape) == (c, h, w), f"{what} {i}: {name} has shape {tuple(got.shape)}, expected {(c, h, w)}")
        cell = rows[name][i]
        expect(isinstance(cell, dict) and cell.get("bytes"), f"{what} {i}: {name}'s parquet cell is not a {{bytes, path}} struct with PNG bytes")
        with Image.open(io.BytesIO(cell["bytes"])) as png:
            expect(png.format == "PNG" and png.mode == "RGB" and png.size == (w, h), f"{what} {i}: {name}'s cell is {png.format} {png.mode} {png.size}")
            want = np.asarray(png).transpose(2, 0, 1)
        pixels = got.numpy() * 255.0
        expect(np.abs(pixels - np.rint(pixels)).max() < 1e-3, f"{what} {i}: {name} is not a whole number of 1/255 steps")
        expect(np.array_equal(np.rint(pixels).astype(np.uint8), want), f"{what} {i}: {name}'s pixels differ from the PNG cell's")


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("root", type=pathlib.Path, help="the export's directory (the one with meta/info.json)")
    parser.add_argument(
        "--repo-id", default=None, help="LeRobotDataset's repo_id (default pacl/<directory name>; with root= it only names the dataset)"
    )
    parser.add_argument("--frames", type=int, default=16, help="seeded frames compared beside each episode's first and last (default 16)")
    parser.add_argument("--horizon", type=int, default=8, help="action chunk length of the delta_timestamps check (default 8)")
    args = parser.parse_args()
    root = args.root.resolve()
    expect((root / "meta/info.json").is_file(), f"{root}/meta/info.json: no such file (not a LeRobot export?)")
    info = json.loads((root / "meta/info.json").read_text())
    repo_id = args.repo_id or f"pacl/{root.name}"
    started = time.monotonic()

    import datasets
    import torch

    import lerobot
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    with tempfile.TemporaryDirectory(prefix="load_lerobot-") as cache:
        datasets.config.HF_DATASETS_CACHE = pathlib.Path(cache)
        try:
            ds = LeRobotDataset(repo_id, root=root)
        except Exception as e:  # what LeRobot refuses in the export is the finding: say it whole
            causes, c = [], e
            while c is not None:
                causes.append(f"{type(c).__name__}: {c}")
                c = c.__cause__ or c.__context__
            fail(f"LeRobotDataset({repo_id!r}, root={str(root)!r}) raised " + " <- ".join(causes))
        loaded_s = time.monotonic() - started
        summary = check(ds, root, info, args, repo_id, LeRobotDataset, torch)
    elapsed = time.monotonic() - started
    print(f"load_lerobot: lerobot {lerobot.__version__}, torch {torch.__version__}, datasets {datasets.__version__}")
    print(f"load_lerobot: {root}: {summary}")
    print(f"load_lerobot: LeRobotDataset loaded in {loaded_s:.1f} s, all checks {elapsed:.1f} s; every check passed")


def check(ds, root, info, args, repo_id, LeRobotDataset, torch):
    features = {k: v for k, v in info["features"].items() if v["dtype"] not in {"image", "video"}}
    images = {k: v for k, v in info["features"].items() if v["dtype"] == "image"}
    expect(len(features) + len(images) == len(info["features"]), "video features: pacl exports images as LeRobot's image feature")
    for name, feature in images.items():
        expect(len(feature["shape"]) == 3 and feature["shape"][2] == 3, f"image feature {name}: shape {feature['shape']} is not [height, width, 3]")
    for name, feature in features.items():
        expect(feature["dtype"] in TORCH_DTYPES, f"feature {name}: dtype {feature['dtype']} not checked here")

    # Episodes and frames.
    n, frames = info["total_episodes"], info["total_frames"]
    expect(ds.num_episodes == n, f"num_episodes {ds.num_episodes}, info.json total_episodes {n}")
    expect(ds.num_frames == frames and len(ds) == frames, f"num_frames {ds.num_frames}, len {len(ds)}, info.json total_frames {frames}")
    expect(len(ds.hf_dataset) == frames, f"the loaded table has {len(ds.hf_dataset)} rows, total_frames {frames}")
    expect(len(ds.meta.episodes) == n, f"the episodes table has {len(ds.meta.episodes)} rows, total_episodes {n}")
    expect(len(ds.meta.tasks) == info["total_tasks"], f"{len(ds.meta.tasks)} tasks, info.json total_tasks {info['total_tasks']}")
    expect(ds.fps == info["fps"], f"fps {ds.fps}, info.json {info['fps']}")

    # Episode boundaries, as LeRobot reads them (its episodes table and its loaded data table).
    rows = parquet_rows(root)
    expect(len(rows["index"]) == frames, f"pyarrow reads {len(rows['index'])} frames, total_frames {frames}")
    hf = ds.hf_dataset.with_format(None)
    index = np.array(hf["index"])
    episode_index = np.array(hf["episode_index"])
    frame_index = np.array(hf["frame_index"])
    timestamp = np.array(hf["timestamp"], dtype=np.float64)
    expect(np.array_equal(index, np.arange(frames)), "index is not the row number")
    episodes = ds.meta.episodes.to_list()
    tasks = {int(ti): str(task) for task, ti in zip(ds.meta.tasks.index, ds.meta.tasks["task_index"])}
    lengths, end = [], 0
    for k, e in enumerate(episodes):
        lo, hi, length = e["dataset_from_index"], e["dataset_to_index"], e["length"]
        expect(e["episode_index"] == k, f"episodes table row {k} has episode_index {e['episode_index']}")
        expect(lo == end and hi - lo == length and length > 0, f"episode {k}: from {lo} to {hi}, length {length}, after frame {end}")
        expect((episode_index[lo:hi] == k).all(), f"episode {k}: rows {lo}..{hi} hold episode_index {sorted(set(episode_index[lo:hi]))}")
        expect(np.array_equal(frame_index[lo:hi], np.arange(length)), f"episode {k}: frame_index is not 0..{length}")
        expect(list(e["tasks"]) and all(t in tasks.values() for t in e["tasks"]), f"episode {k}: tasks {e['tasks']} not in tasks.parquet")
        lengths.append(length)
        end = hi
    expect(end == frames, f"the episodes cover {end} frames of {frames}")

    # Time: timestamp = frame_index / fps within LeRobot's tolerance.
    fps, tol = ds.fps, ds.tolerance_s
    worst = float(np.abs(timestamp - frame_index / fps).max())
    expect(worst <= tol, f"timestamp differs from frame_index / fps by up to {worst:.3g} s (tolerance_s {tol})")

    # Features, shapes, dtypes and values of LeRobotDataset.__getitem__ against pyarrow.
    ends = sorted({i for e in episodes for i in (e["dataset_from_index"], e["dataset_to_index"] - 1)})
    picks = sorted(set(ends) | set(random.Random(0).sample(range(frames), min(args.frames, frames))))
    for i in picks:
        try:
            item = ds[i]
        except Exception as e:  # e.g. a corrupt PNG cell: Pillow's error, named by the frame
            fail(f"frame {i}: LeRobotDataset[{i}] raised {type(e).__name__}: {e}")
        check_item(item, i, rows, features, "frame")
        check_images(item, i, rows, images, "frame")
        extra = set(item) - set(features) - set(images) - {"task"}
        expect(not extra, f"frame {i}: keys info.json has no feature for: {sorted(extra)}")
        expect(item["task"] == tasks[int(item["task_index"])], f"frame {i}: task {item['task']!r}")
        ep = episodes[int(item["episode_index"])]
        expect(item["task"] in list(ep["tasks"]), f"frame {i}: task {item['task']!r} is not its episode's {list(ep['tasks'])}")

    # The rest of the metadata LeRobot's properties read, and the features a policy is built from.
    from lerobot.configs.types import FeatureType
    from lerobot.datasets.utils import dataset_to_policy_features

    meta = ds.meta
    expect(sorted(meta.camera_keys) == sorted(images) and meta.video_keys == [], f"camera keys {meta.camera_keys}, video keys {meta.video_keys}, image features {sorted(images)}")
    props = (meta.robot_type, meta.data_path, meta.chunks_size, meta.data_files_size_in_mb, meta.video_files_size_in_mb)
    expect(all(v is not None for v in props), f"robot_type, data_path, chunks_size, data/video_files_size_in_mb: {props}")
    policy = dataset_to_policy_features(ds.features)
    expect(policy["action"].type == FeatureType.ACTION and policy["action"].shape == tuple(features["action"]["shape"]), f"policy feature action: {policy.get('action')}")
    observed = sorted(k for k in features if k.startswith("observation."))
    expect(sorted(k for k, f in policy.items() if f.type == FeatureType.STATE) == observed, f"policy STATE features {sorted(policy)}, observation features {observed}")
    for name, feature in images.items():
        ih, iw, ic = feature["shape"]
        got = policy.get(name)
        expect(got is not None and got.type == FeatureType.VISUAL and tuple(got.shape) == (ic, ih, iw), f"policy feature {name}: {got}, expected VISUAL {(ic, ih, iw)}")

    # Stats LeRobot's normalisers read.
    for name, feature in features.items():
        if feature["dtype"] == "bool":
            continue
        expect(ds.meta.stats is not None and name in ds.meta.stats, f"meta.stats lacks {name}")
        for stat in ("min", "max", "mean", "std"):
            got = np.asarray(ds.meta.stats[name][stat])
            expect(got.shape == tuple(feature["shape"]), f"meta.stats {name}/{stat} has shape {got.shape}, the feature {tuple(feature['shape'])}")
    for name in images:
        expect(ds.meta.stats is not None and name in ds.meta.stats, f"meta.stats lacks {name}")
        for stat in ("min", "max", "mean", "std"):
            got = np.asarray(ds.meta.stats[name][stat])
            expect(got.shape == (3, 1, 1), f"meta.stats {name}/{stat} has shape {got.shape}, LeRobot's per-channel (3, 1, 1)")

    # delta_timestamps as a policy's config gives them: an action chunk, the previous and current state.
    h = args.horizon
    deltas = {"action": [k / fps for k in range(h)], "observation.state": [-1 / fps, 0.0]}
    chunked = LeRobotDataset(repo_id, root=root, delta_timestamps=deltas)
    for i in ends:
        item = chunked[i]
        ep = episodes[int(item["episode_index"])]
        lo, hi = ep["dataset_from_index"], ep["dataset_to_index"]
        for key, ds_ in deltas.items():
            offsets = [round(d * fps) for d in ds_]
            want = np.stack([as_numpy(rows[key][min(max(i + o, lo), hi - 1)], features[key]) for o in offsets])
            got = item[key].numpy()
            expect(got.shape == want.shape and np.array_equal(got, want), f"frame {i}: delta_timestamps {key} is not frames {[i + o for o in offsets]} clamped to {lo}..{hi}")
            pad = [not lo <= i + o < hi for o in offsets]
            expect(item[f"{key}_is_pad"].tolist() == pad, f"frame {i}: {key}_is_pad {item[f'{key}_is_pad'].tolist()}, expected {pad}")

    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=8, shuffle=False)))
    for name, feature in features.items():
        shape = (min(8, frames),) + (() if feature["shape"] == [1] else tuple(feature["shape"]))
        expect(tuple(batch[name].shape) == shape, f"DataLoader batch: {name} has shape {tuple(batch[name].shape)}, expected {shape}")
    for name, feature in images.items():
        ih, iw, ic = feature["shape"]
        shape = (min(8, frames), ic, ih, iw)
        expect(tuple(batch[name].shape) == shape, f"DataLoader batch: {name} has shape {tuple(batch[name].shape)}, expected {shape}")

    shapes = ", ".join(f"{k} {feature['dtype']}{list(feature['shape'])}" for k, feature in features.items())
    if images:
        shapes += "; images " + ", ".join(f"{k} {list(f['shape'])} -> float32[3, H, W] equal to Pillow's decode of the PNG cell / 255" for k, f in images.items())
    return (
        f"{ds.num_episodes} episodes (lengths {lengths}), {ds.num_frames} frames at {fps} fps, task {sorted(tasks.values())}; "
        f"{len(picks)} frames equal to pyarrow's in all {len(features)} features ({shapes}); "
        f"timestamps within {worst:.2g} s of frame_index/fps (tolerance {tol}); "
        f"delta_timestamps (action x{h}, state -1..0) clamped and padded at all {len(ends)} episode ends"
    )


if __name__ == "__main__":
    main()
