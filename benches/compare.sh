#!/usr/bin/env bash
# The benchmark ratio of issue 4, measured side by side: `pacl bench model` (burn) against
# `benches/dp_bench.py` (PyTorch eager) on the same network and the same threads, alternating
# ROUNDS times so that a noisy machine hurts both sides alike. Prints each JSON line and then the
# median ratio burn / PyTorch per figure.
#
#   benches/compare.sh                      # flex against PyTorch, 2 threads, 3 rounds
#   PACL=target/debug/pacl BACKENDS="flex tch" benches/compare.sh
#   ONLY=train_step_b256,sample_n12_ddim10 benches/compare.sh   # a subset of the figures
#
# PyTorch: $TORCH_PYTHON if set, else benches/.venv (created with `pip install torch==2.9.0` on
# first use; the wheel comes from PyPI).
set -euo pipefail
cd "$(dirname "$0")/.."
THREADS=${THREADS:-2}
ROUNDS=${ROUNDS:-3}
BACKENDS=${BACKENDS:-flex}
PACL=${PACL:-}
ONLY=${ONLY:+--only $ONLY}
if [[ -z "$PACL" ]]; then
    cargo build --release --quiet
    PACL=target/release/pacl
fi
if [[ -z "${TORCH_PYTHON:-}" ]]; then
    if [[ ! -x benches/.venv/bin/python ]]; then
        python3 -m venv benches/.venv
        benches/.venv/bin/pip install --quiet torch==2.9.0
    fi
    TORCH_PYTHON=benches/.venv/bin/python
fi
# Idle OpenMP threads of PyTorch spin by default and steal the other side's cores.
export OMP_WAIT_POLICY=PASSIVE
out=$(mktemp)
trap 'rm -f "$out"' EXIT
for round in $(seq "$ROUNDS"); do
    for backend in $BACKENDS; do
        "$PACL" bench model --json --threads "$THREADS" --backend "$backend" $ONLY | sed "s/^/burn-$backend /" | tee -a "$out"
    done
    "$TORCH_PYTHON" benches/dp_bench.py --json --threads "$THREADS" $ONLY | sed "s/^/torch /" | tee -a "$out"
done
python3 - "$out" <<'EOF'
import json, statistics, sys
rows = {}
for line in open(sys.argv[1]):
    side, text = line.split(" ", 1)
    fig = json.loads(text)
    rows.setdefault(fig["name"], {}).setdefault(side, []).append(fig["ms"])
print("\nfigure                 side         median ms   ratio to torch")
for name, sides in rows.items():
    torch = statistics.median(sides["torch"]) if "torch" in sides else None
    for side, ms in sorted(sides.items()):
        m = statistics.median(ms)
        ratio = f"{m / torch:.2f}x" if torch and side != "torch" else ""
        print(f"{name:<22} {side:<12} {m:>9.1f}   {ratio}")
EOF
