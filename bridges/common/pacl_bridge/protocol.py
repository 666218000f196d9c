"""The pacl robot protocol's Python stubs, generated from `proto/pacl_robot.proto`.

The stubs are never committed: the first import generates them with grpcio-tools' bundled
`protoc` into `_generated/` beside this file (ignored by git), and regenerates them whenever
the proto's contents change (its SHA-256 is recorded beside them), so a bridge can never speak
a stale copy of the protocol. `PACL_PROTO` names the proto file where the bridge is installed
outside a pacl checkout.

Importing this module puts the generated modules on `sys.path` (grpc's generated service file
imports its message module by its bare name) and exposes them as `pb` and `pb_grpc`.
"""

import hashlib
import os
import shutil
import sys
import tempfile
from pathlib import Path

_HERE = Path(__file__).resolve().parent
PROTO = Path(os.environ.get("PACL_PROTO", _HERE.parents[2] / "proto" / "pacl_robot.proto"))
GENERATED = _HERE / "_generated"
_DIGEST_FILE = "SOURCE_SHA256"


def _digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def generate(proto=PROTO, out=GENERATED):
    """Generates the stubs of `proto` into `out` unless they are there for these contents.

    Generates into a temporary directory beside `out` and renames it into place, so that two
    processes importing at once never see half a directory.
    """
    if not proto.is_file():
        raise FileNotFoundError(f"the robot protocol {proto} is not there: set PACL_PROTO to pacl_robot.proto")
    digest = _digest(proto)
    marker = out / _DIGEST_FILE
    if marker.is_file() and marker.read_text().strip() == digest:
        return out
    from grpc_tools import protoc  # only needed when the stubs are (re)generated

    tmp = Path(tempfile.mkdtemp(prefix=".generating-", dir=out.parent))
    try:
        args = [
            "grpc_tools.protoc",
            f"-I{proto.parent}",
            f"--python_out={tmp}",
            f"--grpc_python_out={tmp}",
            str(proto),
        ]
        if protoc.main(args) != 0:
            raise RuntimeError(f"protoc could not compile {proto}")
        (tmp / _DIGEST_FILE).write_text(digest + "\n")
        old = None
        if out.exists():
            old = out.with_name(f".old-{os.getpid()}-{out.name}")
            out.rename(old)
        try:
            tmp.rename(out)
        except OSError:
            # Another process put its (identical) stubs in place first.
            shutil.rmtree(tmp, ignore_errors=True)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return out


generate()
if str(GENERATED) not in sys.path:
    sys.path.insert(0, str(GENERATED))

import pacl_robot_pb2 as pb  # noqa: E402
import pacl_robot_pb2_grpc as pb_grpc  # noqa: E402

__all__ = ["pb", "pb_grpc", "PROTO", "generate"]
