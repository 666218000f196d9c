#!/usr/bin/env bash
# Makes tools/formats/.venv-lerobot, from PyPI only, with lerobot 0.4.4 (its LeRobotDataset reads
# the LeRobot v3 exports of `pacl export --format lerobot`, see tools/formats/load_lerobot.py).
# Not run by .ci/run: PyPI's torch for Linux x86_64 is its CUDA build, and the venv is several GB
# (docs/formats.md has the size measured). Separate from tools/formats/.venv (setup.sh), which CI uses.
# Usage: tools/formats/setup_lerobot.sh [PYTHON] (default python3; lerobot needs Python >= 3.10).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
python="${1:-python3}"
venv="$here/.venv-lerobot"
if [ ! -x "$venv/bin/python" ]; then
  "$python" -m venv "$venv"
fi
"$venv/bin/python" -m pip install --quiet "lerobot==0.4.4" >&2
"$venv/bin/python" -c 'import lerobot, torch; print(f"lerobot {lerobot.__version__}, torch {torch.__version__}")'
