#!/usr/bin/env bash
# The prepared GPU check (docs/gpu.md) with a hard limit of 8 minutes: runs benchmarks/gpu_check.py
# from this checkout's src/ with $PYTHON (default: python) and its arguments, e.g.
#   bash benchmarks/gpu_check.sh                       # --device cuda, data/synth-quick, runs/gpu_check
#   bash benchmarks/gpu_check.sh --device cpu --tiny   # seconds, on any machine
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
export PYTHONPATH="$root/src${PYTHONPATH:+:$PYTHONPATH}"
exec timeout 480 "${PYTHON:-python}" "$root/benchmarks/gpu_check.py" "$@"
