"""Reads pacl's exports of one directory of episodes with the formats' own libraries, h5py and
pyarrow, and checks robomimic's and LeRobot v3's layouts, and that both hold the same values.

    python tools/formats/check_exports.py EXPORT.hdf5 LEROBOT_DIR

Camera images (robomimic's `obs/<camera>_image`, LeRobot's `image` features
`observation.images.<camera>`): each LeRobot cell is the `datasets` library's embedded Image, a
struct of `bytes` (binary) and `path` (string, null); the bytes are a PNG (magic, chunk CRCs,
IHDR 8-bit RGB of info.json's [H, W, 3]) that decodes (zlib and PNG's row filters, here: no
Pillow needed) to the very pixels of the HDF5 file; stats.json has per-channel [3, 1, 1] stats
in [0, 1] that agree with the decoded frames.

Exits 1 naming the first thing that is wrong. Run by .ci/run.
"""

import json
import pathlib
import struct
import sys
import zlib

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq


def fail(message):
    print(f"check_exports: {message}", file=sys.stderr)
    sys.exit(1)


def expect(condition, message):
    if not condition:
        fail(message)


PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
IMAGES = "observation.images."


def png_chunks(data, where):
    expect(data[:8] == PNG_MAGIC, f"{where}: not a PNG (starts {bytes(data[:8])!r})")
    pos = 8
    while pos < len(data):
        expect(pos + 12 <= len(data), f"{where}: PNG truncated at byte {pos}")
        length, kind = struct.unpack(">I4s", data[pos : pos + 8])
        body = data[pos + 8 : pos + 8 + length]
        expect(len(body) == length and pos + 12 + length <= len(data), f"{where}: PNG chunk {kind} truncated")
        (crc,) = struct.unpack(">I", data[pos + 8 + length : pos + 12 + length])
        expect(zlib.crc32(kind + body) == crc, f"{where}: PNG chunk {kind} fails its CRC")
        yield kind, body
        if kind == b"IEND":
            return
        pos += 12 + length


def png_size(data, where):
    """The IHDR's (width, height) of an 8-bit RGB, non-interlaced PNG."""
    kind, body = next(png_chunks(data, where))
    expect(kind == b"IHDR", f"{where}: the first PNG chunk is {kind}, not IHDR")
    width, height, depth, colour, _, _, interlace = struct.unpack(">IIBBBBB", body)
    expect((depth, colour, interlace) == (8, 2, 0), f"{where}: PNG of depth {depth}, colour type {colour}, interlace {interlace}; pacl writes 8-bit RGB (2), not interlaced")
    return width, height


def paeth(a, b, c):
    p = a + b - c
    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
    return a if pa <= pb and pa <= pc else b if pb <= pc else c


def decode_png(data, where):
    """An 8-bit RGB PNG as [H, W, 3] uint8: its IDAT chunks inflated and unfiltered."""
    width, height = png_size(data, where)
    raw = zlib.decompress(b"".join(body for kind, body in png_chunks(data, where) if kind == b"IDAT"))
    stride = width * 3
    expect(len(raw) == height * (stride + 1), f"{where}: {len(raw)} bytes of image data for {width}x{height} RGB")
    rows, prev = [], [0] * stride
    for y in range(height):
        kind, line = raw[y * (stride + 1)], raw[y * (stride + 1) + 1 : (y + 1) * (stride + 1)]
        cur = list(line)
        if kind == 2:
            cur = [(v + b) & 255 for v, b in zip(line, prev)]
        elif kind in (1, 3, 4):
            for x in range(stride):
                a = cur[x - 3] if x >= 3 else 0
                c = prev[x - 3] if x >= 3 else 0
                p = a if kind == 1 else (a + prev[x]) // 2 if kind == 3 else paeth(a, prev[x], c)
                cur[x] = (line[x] + p) & 255
        else:
            expect(kind == 0, f"{where}: PNG row {y} has filter type {kind}")
        rows.append(cur)
        prev = cur
    return np.array(rows, dtype=np.uint8).reshape(height, width, 3)


def image_column(data, name, feature, stats):
    """Every frame of one camera's column, decoded, after checking its layout and stats."""
    where = f"LeRobot {name}"
    expect(feature.get("names") == ["height", "width", "channels"], f"{where}: names {feature.get('names')}")
    shape = feature["shape"]
    expect(len(shape) == 3 and shape[2] == 3, f"{where}: shape {shape}, expected [H, W, 3]")
    column_type = data.schema.field(name).type
    expect(pa.types.is_struct(column_type), f"{where}: column type {column_type}, expected struct<bytes, path>")
    fields = {column_type.field(i).name: column_type.field(i).type for i in range(column_type.num_fields)}
    expect(set(fields) == {"bytes", "path"}, f"{where}: struct fields {sorted(fields)}")
    expect(pa.types.is_binary(fields["bytes"]) or pa.types.is_large_binary(fields["bytes"]), f"{where}: bytes of type {fields['bytes']}")
    expect(pa.types.is_string(fields["path"]) or pa.types.is_large_string(fields["path"]), f"{where}: path of type {fields['path']}")
    frames = []
    for row, cell in enumerate(data.column(name).to_pylist()):
        at = f"{where} row {row}"
        expect(cell is not None and cell["bytes"] is not None, f"{at}: no image bytes")
        expect(cell["path"] is None, f"{at}: path {cell['path']!r}, expected null (embedded bytes)")
        expect(png_size(cell["bytes"], at) == (shape[1], shape[0]), f"{at}: PNG {png_size(cell['bytes'], at)} (width, height), shape {shape}")
        frames.append(decode_png(cell["bytes"], at))
    frames = np.stack(frames)
    expect(name in stats, f"stats.json lacks {name}")
    pixels = frames.reshape(-1, 3).astype(np.float64) / 255.0
    want = {"min": pixels.min(0), "max": pixels.max(0), "mean": pixels.mean(0), "std": pixels.std(0)}
    for key, value in want.items():
        got = np.array(stats[name][key], dtype=np.float64)
        expect(got.shape == (3, 1, 1), f"stats.json {name}/{key} has shape {got.shape}, LeRobot's is (3, 1, 1)")
        expect(np.allclose(got[:, 0, 0], value, rtol=0, atol=1e-9), f"stats.json {name}/{key} {got[:, 0, 0]}, the frames give {value}")
    expect(stats[name]["count"] == [len(frames)], f"stats.json {name}/count {stats[name]['count']}, {len(frames)} frames")
    return frames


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
                # pacl writes images into obs only (docs/formats.md), the low-dim keys into both.
                if k.endswith("_image"):
                    expect(v.dtype == np.uint8 and v.ndim == 4 and v.shape[3] == 3, f"{name}/obs/{k}: {v.dtype} {v.shape}, expected uint8 [T, H, W, 3]")
                else:
                    expect(k in g["next_obs"] and g["next_obs"][k].shape == v.shape, f"{name}/next_obs/{k} shape")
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
        expect(feature["dtype"] != "image" or name.startswith(IMAGES), f"image feature {name} outside {IMAGES}*")
    cameras = {n[len(IMAGES):]: image_column(data, n, f, stats) for n, f in info["features"].items() if f["dtype"] == "image"}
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
        low_dim = [n for n, f in info["features"].items() if n.startswith("observation.") and n != "observation.state" and f["dtype"] != "image"]
        obs = {n[len("observation."):]: np.array(rows[n][lo:hi]) for n in low_dim}
        state = np.array(rows["observation.state"][lo:hi])
        expect(np.array_equal(state, np.concatenate([obs[k] for k in sorted(obs)], axis=1)), "observation.state is the keys' concatenation")
        images = {camera: frames[lo:hi] for camera, frames in cameras.items()}
        out.append({"actions": np.array(rows["action"][lo:hi]), "obs": obs, "images": images})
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
        images = {k[: -len("_image")]: v for k, v in a["obs"].items() if k.endswith("_image")}
        expect(set(images) == set(b["images"]), f"episode {i}: cameras {sorted(images)} in the HDF5 file, {sorted(b['images'])} in LeRobot's")
        for camera, frames in images.items():
            expect(frames.shape == b["images"][camera].shape, f"episode {i}: {camera} frames {frames.shape} and {b['images'][camera].shape}")
            expect(np.array_equal(frames, b["images"][camera]), f"episode {i}: {camera}'s pixels differ between the HDF5 file and LeRobot's PNGs")
    frames = sum(len(f) for e in lr for f in e["images"].values())
    cameras = sorted({c for e in lr for c in e["images"]})
    images = f"; {frames} camera frames ({', '.join(cameras)}) equal pixel for pixel" if cameras else ""
    print(f"check_exports: {len(h5)} episodes, robomimic and LeRobot layouts and values agree{images}")


if __name__ == "__main__":
    main()
