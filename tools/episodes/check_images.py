"""Reads the camera images of pacl's episode files with the official MCAP reader and its
protobuf decoder (mcap, mcap-protobuf-support), and Pillow for the PNG bytes.

    python tools/episodes/check_images.py --cameras agentview,robot0_eye_in_hand --size 84 DIR

For every `*.mcap` in DIR: each camera's `/obs/<camera>/image` channel is Foxglove's
`foxglove.CompressedImage` in protobuf, with one message per recorded step (as many as `/action`
messages and the `outcome` record's `length`), at that step's log time; each message is a PNG of
SIZE×SIZE 8-bit RGB, stamped with its log time, in the camera's frame; a camera's images change
during the episode and are not all flat.
Exits 1 naming the first thing that is wrong. Run by .ci/run.
"""

import argparse
import io
import pathlib
import sys

import numpy as np
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from PIL import Image


def fail(message):
    print(f"check_images: {message}", file=sys.stderr)
    sys.exit(1)


def expect(condition, message):
    if not condition:
        fail(message)


def distinct_colours(pixels):
    return len(np.unique(pixels.reshape(-1, 3), axis=0))


def check(path, cameras, size):
    topics = {f"/obs/{camera}/image": camera for camera in cameras}
    frames = {camera: [] for camera in cameras}
    action_times = []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        expect(metadata["episode"]["schema_version"] == "2", f"{path}: schema version {metadata['episode']['schema_version']}")
        length = int(metadata["outcome"]["length"])
        for schema, channel, message in reader.iter_messages(topics=["/action"]):
            action_times.append(message.log_time)
        for schema, channel, message, decoded in reader.iter_decoded_messages(topics=list(topics)):
            where = f"{path} {channel.topic} message {len(frames[topics[channel.topic]])}"
            expect(schema.name == "foxglove.CompressedImage", f"{where}: schema {schema.name}")
            expect(schema.encoding == "protobuf" and channel.message_encoding == "protobuf", f"{where}: not protobuf")
            expect(decoded.format == "png", f"{where}: format {decoded.format}")
            expect(decoded.frame_id == topics[channel.topic], f"{where}: frame_id {decoded.frame_id}")
            stamp = decoded.timestamp.seconds * 1_000_000_000 + decoded.timestamp.nanos
            expect(stamp == message.log_time, f"{where}: timestamp {stamp} ns, log time {message.log_time} ns")
            image = Image.open(io.BytesIO(decoded.data))
            expect(image.format == "PNG" and image.mode == "RGB", f"{where}: {image.format} {image.mode}")
            pixels = np.asarray(image)
            expect(pixels.shape == (size, size, 3) and pixels.dtype == np.uint8, f"{where}: {pixels.shape} {pixels.dtype}")
            frames[topics[channel.topic]].append((message.log_time, pixels))
    expect(length > 0 and len(action_times) == length, f"{path}: {len(action_times)} actions, length {length}")
    for camera, got in frames.items():
        expect(len(got) == length, f"{path}: {len(got)} {camera} images for {length} steps")
        expect([t for t, _ in got] == action_times, f"{path}: {camera} images not at the steps' log times")
        expect(any(not np.array_equal(got[0][1], p) for _, p in got), f"{path}: {camera} never changes")
        # A close-up (the eye-in-hand camera holding the cube) can be nearly one colour; a
        # camera whose every frame is, rendered nothing.
        expect(any(distinct_colours(p) > 10 for _, p in got), f"{path}: every {camera} image is flat")
    return length


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cameras", required=True, help="comma-separated camera names")
    parser.add_argument("--size", type=int, required=True, help="image width and height in pixels")
    parser.add_argument("dir", type=pathlib.Path)
    args = parser.parse_args()
    cameras = args.cameras.split(",")
    paths = sorted(args.dir.glob("*.mcap"))
    expect(paths, f"{args.dir}: no episode files")
    steps = sum(check(path, cameras, args.size) for path in paths)
    print(f"check_images: {len(paths)} episodes, {steps} steps, {len(cameras)} cameras: every image read")


if __name__ == "__main__":
    main()
