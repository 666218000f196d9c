#!/usr/bin/env bash
# Makes the Franka bridge's virtual environment. Usage:
#   bridges/franka/setup.sh [--hardware] [VENV] [PYTHON]
# VENV defaults to bridges/franka/.venv, PYTHON to python3 (3.10-3.12). Everything comes from
# PyPI. Without --hardware it installs what the bridge and its tests need (grpcio, protobuf,
# grpcio-tools for the stubs, numpy, pytest); with it also franky (libfranka), pyrealsense2,
# OpenCV and pyspacemouse for the arm, cameras and SpaceMouse (docs/robot.md, "On a Franka").
# The protocol's stubs are generated from proto/pacl_robot.proto (never committed).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
hardware=0
if [ "${1:-}" = "--hardware" ]; then hardware=1; shift; fi
venv="${1:-$here/.venv}"
python="${2:-python3}"
if [ ! -x "$venv/bin/python" ]; then
  "$python" -m venv "$venv"
fi
pip() { "$venv/bin/python" -m pip --disable-pip-version-check --quiet "$@"; }
pip install -r "$here/requirements.txt"
if [ "$hardware" = 1 ]; then
  pip install -r "$here/requirements-hardware.txt"
fi
# The bridge's packages, from this checkout (no build step: a .pth file).
site="$("$venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
printf '%s\n%s\n' "$here/../common" "$here" > "$site/pacl_franka.pth"
"$venv/bin/python" -c "import pacl_bridge.protocol, pacl_franka.bridge; print('pacl_franka ready in $venv')"
