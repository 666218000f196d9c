#!/usr/bin/env bash
# Makes tools/episodes/.venv, from PyPI only: the official MCAP reader with its protobuf
# decoder (mcap, mcap-protobuf-support) and Pillow for PNG, the independent readers of
# check_images.py.
# Usage: tools/episodes/setup.sh [PYTHON] (default python3). Prints the venv's python.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
python="${1:-python3}"
venv="$here/.venv"
if [ ! -x "$venv/bin/python" ]; then
  "$python" -m venv "$venv"
fi
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check \
  "mcap==1.6.0" "mcap-protobuf-support==0.6.0" "pillow==13.0.0" "numpy==2.4.6" "protobuf==7.37.0" >&2
echo "$venv/bin/python"
