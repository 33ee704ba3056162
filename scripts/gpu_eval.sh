#!/usr/bin/env bash
# On the GPU machine, after scripts/gpu_train.sh has trained RUN_DIR (the project installed in /tmp/rw_proj): the
# held-out evaluation of its last.pt under several loop settings, archived into $OUT/gpu_eval.tgz (the device tool
# brings back at most 8 files), and optionally its weights exported as shipped files (EXPORT=NAME, into
# $OUT/pretrained).
# Usage: SAMPLES=160 bash scripts/gpu_eval.sh DATA_DIR RUN_DIR OBJECTS... -- TAG:ARGS [TAG:ARGS ...]
#   each TAG:ARGS is one `repose-warp eval` run with extra arguments, e.g. "auto_soft:--set region=auto"
#   or "truth_auto:--features truth --set region=auto"; results go to <archive>/TAG/eval.{json,md,png}.
set -uo pipefail
DATA="$1"; RUN="$2"; shift 2
OBJECTS=(); while [ $# -gt 0 ] && [ "$1" != "--" ]; do OBJECTS+=("$1"); shift; done; shift
OUT="${OUT:-/tmp/out}"; mkdir -p "$OUT"
source /tmp/rw_site/env.sh
export PYTHONPATH=/tmp/rw_proj${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1
BG=(); [ -f "$DATA/000001-color.png" ] && BG=(--background "$DATA/000001-color.png")
WORK="$(mktemp -d)"
trap 'tar czf "$OUT/gpu_eval.tgz" -C "$WORK" . ; rm -rf "$WORK"' EXIT
cd /tmp
for spec in "$@"; do
  tag="${spec%%:*}"; extra="${spec#*:}"
  # shellcheck disable=SC2086
  python -m repose_warp.cli eval --model "$RUN/last.pt" --objects "${OBJECTS[@]}" --presets lm lmo \
    --samples "${SAMPLES:-160}" --iterations ${ITERATIONS:-0 1 5 10} --device cuda --data "$DATA/linemod/models" \
    "${BG[@]}" --out "$WORK/$tag" $extra 2>&1 | grep "ADD(-S)" | sed "s/^/$tag /"
done
if [ -n "${EXPORT:-}" ]; then
  python -m repose_warp.pretrained export "$RUN/last.pt" --name "$EXPORT" --folder "$OUT/pretrained" \
    --training "{\"card\": \"$(nvidia-smi --query-gpu=name --format=csv,noheader | head -1)\", \"date\": \"$(date -u +%F)\", \"args\": \"${TRAIN_ARGS:-}\"}" \
    2>&1 | grep -v "^Module\|^Warp"
fi
ls "$OUT"
