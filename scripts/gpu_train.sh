#!/usr/bin/env bash
# On the GPU machine (after the Warp bundle is staged into /tmp/rw_site): install the project and train one
# run within a time budget; config.json, eval.json, loss_curve.png, eval_overlays.png and the log go to $OUT.
# Usage: TRAIN_SECONDS=480 bash scripts/gpu_train.sh DATA_DIR RUN_DIR [repose-warp train args...]
#   DATA_DIR holds linemod/models (and optionally 000001-color.png, used for background crops).
#   A short probe run (same args, 120 steps) measures it/s; the run then gets --steps = rate x TRAIN_SECONDS and its
#   learning rate is halved every quarter of them (unless the args set --steps / --lr-halve-every).
#   DEADLINE=<epoch seconds> sets TRAIN_SECONDS to what is left of it after the probe, less EVAL_RESERVE
#   (60 s) for start-up and evaluation, and caps the run with --max-minutes (a call's time limit, staging included).
#   STEPS=N skips the probe; PROBE_ONLY=1 stops after it (probe in one call, the run in the next).
#   STEP_BENCH=1 first times a training step's parts (benchmarks/bench_train_step.py, batch 16) into
#   $OUT/step.json. Staging that fits two calls: send .device/p0 with the data (copy it to /tmp, it stays
#   there while the machine is warm), then .device/p1 and .device/p2 together with this script.
set -uo pipefail
REPO="$(cd "$(dirname "$0")/.." && pwd)"
DATA="$1"; RUN="$2"; shift 2
OUT="${OUT:-/tmp/out}"; mkdir -p "$OUT"
source /tmp/rw_site/env.sh
if [ ! -d /tmp/rw_proj/repose_warp ]; then
  pip install -q --no-deps --no-build-isolation --no-index --target /tmp/rw_proj "$REPO" 2>&1 | grep -v "root' user" || true
fi
export PYTHONPATH=/tmp/rw_proj${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/card.txt"
BG=(); [ -f "$DATA/000001-color.png" ] && BG=(--background "$DATA/000001-color.png")
ARGS=(--data "$DATA/linemod/models" "${BG[@]}" --device "${DEVICE:-cuda}" "$@")
if [ "${STEP_BENCH:-0}" = 1 ]; then
  (cd /tmp && python "$REPO/benchmarks/bench_train_step.py" --device "${DEVICE:-cuda}" --batch-size 16 \
    --data "$DATA/linemod/models" "${BG[@]}" --json "$OUT/step.json" 2>&1 | grep -v "^Module\|^Warp\|^   " | tail -2)
fi
cd /tmp
MAX_MIN=()
train() { python -m repose_warp.cli train "${ARGS[@]}" "$@" 2>&1 | grep -v "^Module\|^Warp\|^   "; }
if [ -z "${STEPS:-}" ]; then
  train --steps 5 --eval-samples 0 --out /tmp/rw_probe > /dev/null   # compiles the kernels
  # the probe's rate is its progress bar's (steps over loop time; start-up excluded). The wall-time
  # difference of a 20- and a 120-step run, used before, read 23 it/s on an H200 that then trained at 12.4
  train --steps 120 --eval-samples 0 --out /tmp/rw_probe_120 > "$OUT/probe.log"
  RATE=$(grep -o '([0-9.]* it/s' "$OUT/probe.log" | tail -1 | tr -d '(' | cut -d' ' -f1)
  RATE=${RATE:-1}
  if [ -n "${DEADLINE:-}" ]; then   # epoch seconds by which the run and its evaluation must be done
    TRAIN_SECONDS=$(( DEADLINE - $(date +%s) - ${EVAL_RESERVE:-60} ))
    TRAIN_SECONDS=$(( TRAIN_SECONDS < 30 ? 30 : TRAIN_SECONDS ))  # --max-minutes 0 or less would mean no limit
    MAX_MIN=(--max-minutes "$(python -c "print(round(${TRAIN_SECONDS} / 60, 2))")")
  fi
  STEPS=$(python -c "print(max(100, int($RATE * ${TRAIN_SECONDS:-480})))")
  echo "probe: $RATE it/s -> --steps $STEPS" | tee "$OUT/probe.txt"
fi
[ "${PROBE_ONLY:-0}" = 1 ] && exit 0
train --steps "$STEPS" --lr-halve-every $((STEPS / 4 + 1)) "${MAX_MIN[@]}" --out "$RUN" "$@" | tee "$OUT/train.log" | tail -4
for f in config.json eval.json loss_curve.png eval_overlays.png; do [ -f "$RUN/$f" ] && cp "$RUN/$f" "$OUT/"; done
ls "$OUT"
