#!/usr/bin/env bash
# The GPU check, for a bare CUDA machine, in under 10 minutes (bench/gpu_check.py has the steps):
#   bench/gpu_check.sh [--out DIR] [--ckpt DIR] [--wheels DIR] [--dry-run]
# 1. an environment: .venv when it imports the project, else one built in $GPU_CHECK_VENV (.venv-gpu-check): torch
#    for this machine's NVIDIA driver (server/cofact_server/cuda_build.py), then the project's server extra, from the
#    wheels in --wheels DIR (carried in, no index needed) or the package index;
# 2. the driver against torch first; then each step under its own time budget (and all within TOTAL_S): a step that
#    fails or runs out of time is recorded as "FAILED: <step>: <message>" in DIR/failures.txt and the check goes on;
#    each step's output is in DIR/<step>.log, the server's in DIR/server.log;
# 3. DIR/gpu_check.md and DIR/gpu_check.json.
# --dry-run: the same steps on the CPU at the tiny model's dimensions ($PYTHON, else .venv's, is used as it is).
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=bench/results/gpu_check CKPT=out/pi05_libero_layout_random WHEELS="" DRY=""
while [ $# -gt 0 ]; do
  case "$1" in
    --out) OUT=$2; shift 2 ;;
    --ckpt) CKPT=$2; shift 2 ;;
    --wheels) WHEELS=$2; shift 2 ;;
    --dry-run) DRY=--dry-run; shift ;;
    *) echo "gpu_check.sh: unknown argument $1 (see the header)" >&2; exit 2 ;;
  esac
done
export HF_HUB_OFFLINE=1
mkdir -p "$OUT"
: > "$OUT/failures.txt"
TOTAL_S=${TOTAL_S:-570}
START=$(date +%s)
fail() { echo "FAILED: $*" | tee -a "$OUT/failures.txt"; }
left() { echo $(( TOTAL_S - ($(date +%s) - START) )); }

# ---- the environment
VENV=${GPU_CHECK_VENV:-.venv-gpu-check}
if [ -n "${PYTHON:-}" ]; then PY=$PYTHON
elif [ -x .venv/bin/python ] && .venv/bin/python -c "import cofact_server, cofact_lab, torch" 2>/dev/null; then PY=.venv/bin/python
elif [ -x "$VENV/bin/python" ] && "$VENV/bin/python" -c "import cofact_server, cofact_lab, torch" 2>/dev/null; then PY=$VENV/bin/python
else
  BASE=$(command -v python3.12 || command -v python3)
  FROM=(); [ -n "$WHEELS" ] && FROM=(--no-index --find-links "$WHEELS")
  build_env() {
    "$BASE" -m venv "$VENV" || return 1
    local torch_args; torch_args=$("$VENV/bin/python" server/cofact_server/cuda_build.py) || return 1
    if [ -n "$torch_args" ]; then
      timeout "$(left)" "$VENV/bin/python" -m pip install --quiet "${FROM[@]}" $torch_args || return 1
    fi
    timeout "$(left)" "$VENV/bin/python" -m pip install --quiet "${FROM[@]}" -e ".[server]"
  }
  echo "[gpu_check] building $VENV with $BASE ..."
  build_env > "$OUT/environment.log" 2>&1 || fail "environment: $(tail -n 1 "$OUT/environment.log")"
  PY=$VENV/bin/python
fi
echo "[gpu_check] python: $PY"

# ---- the steps: name, budget in seconds
step() {
  local name=$1 budget=$2 rc msg
  local remaining; remaining=$(left)
  if [ "$remaining" -le 5 ]; then fail "$name: not run, the check's ${TOTAL_S} s are spent"; return 1; fi
  [ "$budget" -gt "$remaining" ] && budget=$remaining
  echo "[gpu_check] $name (budget ${budget} s) ..."
  timeout --kill-after=10 "$budget" "$PY" bench/gpu_check.py "$name" --out "$OUT" --ckpt "$CKPT" $DRY \
    > "$OUT/$name.log" 2>&1
  rc=$?
  tail -n 3 "$OUT/$name.log" | sed 's/^/    /'
  if [ $rc -eq 0 ]; then return 0; fi
  if [ $rc -eq 124 ] || [ $rc -eq 137 ]; then msg="over its ${budget} s budget"
  else msg=$(grep -v '^\[gpu_check' "$OUT/$name.log" | tail -n 1); fi
  fail "$name: ${msg:-exit status $rc}"
  return 1
}

if step driver 30; then
  if step checkpoint 150; then
    step engine 170
    step serve 140
  else
    fail "engine, serve, bf16-gap: not run without the checkpoint"
  fi
  step solver 30
  [ -f "$CKPT/model.safetensors" ] && step bf16-gap 90
else
  echo "[gpu_check] CUDA is unusable here: the CUDA steps are not run"
fi
# the report whatever happened before (its own 30 s, outside TOTAL_S)
timeout 30 "$PY" bench/gpu_check.py report --out "$OUT" --ckpt "$CKPT" $DRY > "$OUT/report.log" 2>&1 \
  || fail "report: $(tail -n 1 "$OUT/report.log")"
echo "[gpu_check] done in $(( $(date +%s) - START )) s: $OUT/gpu_check.md ($(wc -l < "$OUT/failures.txt") failure(s))"
