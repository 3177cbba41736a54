#!/bin/sh
# The GPU run as one command: data from the embedded samples, 200 steps of the full model at 128 px
# (batch 20, bf16 autocast) through PairLoader(device=cuda), a mid-run resume, an evaluation; prints
# the figures as JSON (also in gpu-out/gpu.json). Options pass through to bench/gpu.py, e.g.
#   bench/gpu.sh --device cpu --steps 4 --smoke      # the CPU twin
set -e
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
[ -x "$PY" ] || PY=python3
exec timeout 480 "$PY" bench/gpu.py "$@"
