#!/usr/bin/env bash
# On the GPU machine (Warp staged into /tmp/rw_site): train a shipped model's depth head (repose-warp
# train-depth), evaluate the model with and without it on the held-out samples (seed 5000), and export it with
# its head; everything is archived into $OUT/gpu_depth.tgz (and the exported parts into $OUT/pretrained).
# Usage: MODEL=linemod4_h100 SAMPLES=6400 JITTER=1 EPOCHS=10 EVAL=500 WINDOW=160 bash scripts/gpu_depth.sh DATA_DIR OBJECTS...
#   JITTER: moved copies of each training sample (train-depth --jitter; default 0)
#   WINDOW: the part of each crop the head reads (train-depth --window; default 160, for the 256 px crops of
#   linemod4_h100; 0: the whole crop)
#   (DEVICE=cpu runs it on the CPU, to check the script)
#   DATA_DIR holds linemod/models and, if the model was trained with it, 000001-color.png (the background).
set -uo pipefail
DATA="$1"; shift
REPO="$(cd "$(dirname "$0")/.." && pwd)"
OUT="${OUT:-/tmp/out}"; mkdir -p "$OUT"
WORK="$(mktemp -d)"
trap 'tar czf "$OUT/gpu_depth.tgz" --exclude=depth.pt -C "$WORK" . ; rm -rf "$WORK"' EXIT
source "$REPO/scripts/gpu_setup.sh" "$WORK"
MODEL="${MODEL:-linemod4_h100}"
BG=(); [ -f "$DATA/000001-color.png" ] && BG=(--background "$DATA/000001-color.png")
cd /tmp
python -m repose_warp.cli train-depth --model "$MODEL" --objects "$@" --data "$DATA/linemod/models" "${BG[@]}" \
  --samples "${SAMPLES:-6400}" --jitter "${JITTER:-0}" --epochs "${EPOCHS:-10}" --window "${WINDOW:-160}" --device "${DEVICE:-cuda}" --out "$WORK/depth" 2>&1 | quiet \
  | grep -v "^\[" | tee "$WORK/train_depth.log"
for tag in head nohead; do
  extra=(); [ "$tag" = nohead ] && extra=(--no-depth-head)
  python -m repose_warp.cli eval --model "$WORK/depth/depth.pt" --objects "$@" --presets lm lmo \
    --samples "${EVAL:-500}" --iterations 0 5 --device "${DEVICE:-cuda}" --data "$DATA/linemod/models" "${BG[@]}" \
    --out "$WORK/eval_$tag" "${extra[@]}" 2>&1 | grep "ADD(-S)" | sed "s/^/$tag /"
done
python -m repose_warp.pretrained export "$WORK/depth/depth.pt" --name "$MODEL" --folder "$OUT/pretrained" \
  --training "{\"depth_head_run\": {\"command\": \"repose-warp train-depth --samples ${SAMPLES:-6400} --jitter ${JITTER:-0} --epochs ${EPOCHS:-10} --window ${WINDOW:-160}\", \"card\": \"$(head -1 "$WORK/card.txt")\", \"date\": \"$(date -u +%F)\"}}" \
  2>&1 | quiet
