#!/usr/bin/env bash
# On the GPU machine (after the Warp bundle is staged into /tmp/rw_site): train, continuing a run from its last
# checkpoint, so that one training can span several calls of at most 10 minutes while the machine stays up.
# Usage: STEPS=N DEADLINE=<epoch s> bash scripts/gpu_train.sh DATA_DIR RUN_DIR [repose-warp train args...]
#   STEPS: the run's total optimiser steps (both stages); each call trains until DEADLINE (less EVAL_RESERVE,
#     default 30 s, and what evaluation needs) and checkpoints RUN_DIR/last.pt; the next call with the same
#     RUN_DIR resumes from it (RESUME=path takes another checkpoint, e.g. one brought back in the working tree).
#   EVAL=N: held-out samples evaluated at the end of this call (default 0: none).
#   EXPORT=NAME: write the model as shipped weights (float16 parts of <= 16 MiB, manifest.json) into
#     $OUT/pretrained, with the run's eval.json when there is one.
#   STEP_BENCH=1: first time a training step's parts (benchmarks/bench_train_step.py, batch 16, both stages).
#   BENCH=1: first run `repose-warp bench` (the refinement loop: 1/5/10 objects, 256x256, 50 repeats).
# config.json, eval.json, loss_curve.png, eval_overlays.png, the log and the step timings go to $OUT.
set -uo pipefail
REPO="$(cd "$(dirname "$0")/.." && pwd)"
DATA="$1"; RUN="$2"; shift 2
OUT="${OUT:-/tmp/out}"; mkdir -p "$OUT"
source "$REPO/scripts/gpu_setup.sh" "$OUT"
BG=(); [ -f "$DATA/000001-color.png" ] && BG=(--background "$DATA/000001-color.png")
quiet() { grep -v "^Module\|^Warp\|^   "; }
cd /tmp
if [ "${BENCH:-0}" = 1 ]; then
  python -m repose_warp.bench --device cuda --data "$DATA/linemod/models" --sizes 256x256 --repeats 50 \
    --json "$OUT/bench.json" 2>&1 | quiet | grep -v "^timing" | tail -12
fi
if [ "${STEP_BENCH:-0}" = 1 ]; then
  for stage in features refine; do
    python "$REPO/benchmarks/bench_train_step.py" --device cuda --batch-size 16 --stage $stage \
      --data "$DATA/linemod/models" "${BG[@]}" --json "$OUT/step_$stage.json" 2>&1 | quiet | tail -9
  done
fi
ARGS=(--data "$DATA/linemod/models" "${BG[@]}" --device cuda --steps "${STEPS:-6000}" --out "$RUN"
      --eval-samples "${EVAL:-0}" "$@")
RES="${RESUME:-}"; [ -z "$RES" ] && [ -f "$RUN/last.pt" ] && RES="$RUN/last.pt"
[ -n "$RES" ] && ARGS+=(--resume "$RES")
if [ -n "${DEADLINE:-}" ]; then
  LEFT=$(( DEADLINE - $(date +%s) - ${EVAL_RESERVE:-30} - ${EVAL:-0} / 10 ))
  LEFT=$(( LEFT < 30 ? 30 : LEFT ))
  ARGS+=(--max-minutes "$(python -c "print(round($LEFT / 60, 2))")")
fi
python -m repose_warp.cli train "${ARGS[@]}" 2>&1 | quiet | tee -a "$OUT/train.log" | grep -v "^\[" | tail -6
grep "^\[" "$OUT/train.log" | tail -2
for f in config.json eval.json loss_curve.png eval_overlays.png; do [ -f "$RUN/$f" ] && cp "$RUN/$f" "$OUT/"; done
if [ -n "${EXPORT:-}" ]; then
  EV=(); [ -f "$RUN/eval.json" ] && EV=(--evaluation "$RUN/eval.json")
  python -m repose_warp.pretrained export "$RUN/last.pt" --name "$EXPORT" --folder "$OUT/pretrained" "${EV[@]}" \
    --training "{\"card\": \"$(cut -d, -f1 "$OUT/card.txt")\", \"date\": \"$(date -u +%F)\", \"args\": \"$*\"}" 2>&1 | quiet
fi
ls "$OUT"
