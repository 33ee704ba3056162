#!/usr/bin/env bash
# On the GPU machine (after the Warp bundle is staged into /tmp/rw_site): the measurements that fit a few
# minutes: CPU/CUDA agreement, the CUDA tests (CUDA_TESTS, TEST_TIMEOUT), `repose-warp bench` (the refinement loop
# at 256x256 and 640x480; REPEATS), `bench --profile` (where one call's time goes), `bench --scaling` (objects,
# image size, faces), `bench --pipeline` (U-Net once per frame + 5 objects) and a training step's parts
# (STEP_STAGES="" skips them).
# Usage: bash scripts/gpu_quick.sh DATA_DIR CPU_REFERENCE.pt
# Results and full logs go into one archive, $OUT/gpu_quick.tgz (the device tool brings back at most 8 files);
# the summaries are printed.
set -uo pipefail
REPO="$(cd "$(dirname "$0")/.." && pwd)"
DATA="$1"; REF="$2"
OUT="${OUT:-/tmp/out}"; mkdir -p "$OUT"
FINAL="$OUT"; OUT="$(mktemp -d)"  # everything is written here, then archived into $FINAL/gpu_quick.tgz
trap 'tar czf "$FINAL/gpu_quick.tgz" -C "$OUT" . && rm -rf "$OUT"' EXIT
source "$REPO/scripts/gpu_setup.sh" "$OUT"
cd /tmp
python "$REPO/scripts/cpu_cuda_agreement.py" check "$REF" --mesh "$DATA/linemod/models/obj_000009.ply" 2>&1 | quiet | tee "$OUT/agreement.log" | tail -3
rm -rf /tmp/rw_tests && cp -r "$REPO/tests" /tmp/rw_tests
(cd /tmp/rw_tests && REPOSE_WARP_TEST_DEVICE=cuda REPOSE_WARP_DATA="$DATA" timeout "${TEST_TIMEOUT:-240}" python -m pytest -q \
  -p no:cacheprovider ${CUDA_TESTS:-test_cuda.py test_step_control.py test_autograd.py test_refine.py test_jacobian.py} 2>&1 \
  | quiet > "$OUT/tests_cuda.log")
grep -E "^(FAILED|ERROR)|passed|failed" "$OUT/tests_cuda.log" | tail -8
python -m repose_warp.bench --device cuda --data "$DATA/linemod/models" --repeats "${REPEATS:-50}" --json "$OUT/bench.json" 2>&1 | quiet | tee "$OUT/bench.log" | tail -9
python -m repose_warp.bench --profile --device cuda --data "$DATA/linemod/models" --batches 1 5 --sizes 256x256 \
  --json "$OUT/profile.json" 2>&1 | quiet > "$OUT/profile.log"
grep "^## " "$OUT/profile.log"
python -m repose_warp.bench --scaling --device cuda --data "$DATA/linemod/models" --repeats 20 --json "$OUT/scaling.json" \
  2>&1 | quiet | grep -v "^scaling" | tee "$OUT/scaling.log" | tail -17
python -m repose_warp.bench --pipeline --device cuda --data "$DATA/linemod/models" --batches 1 5 --sizes 480x640 \
  --frames 1 4 --repeats 30 --json "$OUT/pipeline.json" 2>&1 | quiet | tee "$OUT/pipeline.log" | tail -4
for stage in ${STEP_STAGES-features refine}; do
  python "$REPO/benchmarks/bench_train_step.py" --device cuda --batch-size 16 --stage $stage --data "$DATA/linemod/models" \
    --background "$DATA/000001-color.png" --json "$OUT/step_$stage.json" 2>&1 | quiet | tail -9
done
