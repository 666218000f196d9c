#!/usr/bin/env bash
# Makes tools/formats/.venv, from PyPI only: cmake >= 3.26 (HDF5's bundled source, built by the
# `hdf5` cargo feature, needs it; Debian 12's is 3.25), h5py and pyarrow (the independent
# readers and writers of the format tests: make_fixtures.py, check_exports.py).
# Usage: tools/formats/setup.sh [PYTHON] (default python3). Prints the CMAKE to export.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
python="${1:-python3}"
venv="$here/.venv"
if [ ! -x "$venv/bin/python" ]; then
  "$python" -m venv "$venv"
fi
"$venv/bin/python" -m pip install --quiet "cmake==3.31.10" "h5py==3.16.0" "pyarrow==26.0.1" "numpy==2.4.6" >&2
echo "export CMAKE=$venv/bin/cmake"
