#!/usr/bin/env bash
# On the GPU machine (after the Warp bundle is staged into /tmp/rw_site): install the project, run the test
# suite on CUDA, the CPU/CUDA agreement check, the benchmark and the demo. Logs and results go to $OUT.
# Usage: bash scripts/gpu_check.sh DATA_DIR [CPU_REFERENCE.pt] [BENCH_ARGS...]
set -uo pipefail
REPO="$(cd "$(dirname "$0")/.." && pwd)"
DATA="$1"; shift
REF="${1:-}"; [ $# -gt 0 ] && shift
OUT="${OUT:-/tmp/out}"; mkdir -p "$OUT"
source "$REPO/scripts/gpu_setup.sh" "$OUT"
rm -rf /tmp/rw_tests && cp -r "$REPO/tests" /tmp/rw_tests && cd /tmp/rw_tests
REPOSE_WARP_TEST_DEVICE=cuda REPOSE_WARP_DATA="$DATA" timeout 300 python -m pytest -q -p no:cacheprovider . 2>&1 \
  | grep -v "^Module\|^Warp\|^   " > "$OUT/tests_cuda.log"; tail -4 "$OUT/tests_cuda.log"
if [ -n "$REF" ]; then
  python "$REPO/scripts/cpu_cuda_agreement.py" check "$REF" --mesh "$DATA/linemod/models/obj_000009.ply" 2>&1 \
    | grep -v "^Module\|^Warp\|^   " | tee "$OUT/agreement.log"
fi
cd /tmp && python -m repose_warp.demo --device cuda --out "$OUT/demo_cuda.png" 2>&1 | grep -v "^Module\|^Warp\|^   " | tail -3
python -m repose_warp.bench --device cuda --data "$DATA/linemod/models" --json "$OUT/bench.json" "$@" 2>&1 \
  | grep -v "^Module\|^Warp\|^   \|^timing" | tee "$OUT/bench.log"
