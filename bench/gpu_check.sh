#!/usr/bin/env bash
# The GPU check (bench/gpu_check.py; --dry-run: its CPU part): under 10 minutes on one CUDA GPU, writes
# gpu_check.json and gpu_check.md to --out (default bench/results/gpu_check).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
[ -x "$PY" ] || PY=python3
export HF_HUB_OFFLINE=1
exec "$PY" bench/gpu_check.py "$@"
