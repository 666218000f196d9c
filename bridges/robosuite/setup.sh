#!/usr/bin/env bash
# Makes the robosuite bridge's virtual environment. Usage:
#   bridges/robosuite/setup.sh [VENV] [PYTHON]
# VENV defaults to bridges/robosuite/.venv, PYTHON to python3 (3.10-3.12). Everything comes from
# PyPI: robosuite 1.5.2 with MuJoCo 3.3.0 and numpy < 2 (the versions tools/parity/setup.sh
# found to work: MuJoCo 3.17.0, pacl's own, breaks robosuite 1.5.2's joint lookup), grpcio,
# protobuf, grpcio-tools for the stubs (generated from proto/pacl_robot.proto, never committed),
# pytest.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
venv="${1:-$here/.venv}"
python="${2:-python3}"
if [ ! -x "$venv/bin/python" ]; then
  "$python" -m venv "$venv"
fi
"$venv/bin/python" -m pip --disable-pip-version-check --quiet install -r "$here/requirements.txt"
site="$("$venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
printf '%s\n%s\n' "$here/../common" "$here" > "$site/pacl_robosuite.pth"
MUJOCO_GL=disable "$venv/bin/python" -c "import robosuite, pacl_bridge.protocol, pacl_robosuite.bridge; print('pacl_robosuite ready in $venv (robosuite', robosuite.__version__ + ')')" 2>&1 | grep -v WARNING
