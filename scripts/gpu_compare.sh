#!/usr/bin/env bash
# On the GPU machine (after the Warp bundle is staged into /tmp/rw_site): the CUDA tests of the loop, then
# `repose-warp bench` of this tree and of a reference copy of the package, back to back in one call (timings are
# compared only within a call), and optionally the pipeline bench. Logs and JSON go into $OUT/compare.tgz.
# Usage: bash scripts/gpu_compare.sh DATA_DIR REFERENCE_DIR
#   REFERENCE_DIR: a folder holding an older `repose_warp` package (kernels included, no weights needed), made
#   here before the call, e.g.  git worktree add /tmp/ref <commit> && mkdir ref && cp -rL /tmp/ref/repose_warp ref/
#   (inside the working tree, untracked and not ignored, so that it travels to the device machine).
#   REFERENCE_DIR "-": time this tree only (the shortest run that still gives every number of the loop).
#   TESTS (default: test_cuda.py test_render.py test_step_control.py test_jacobian.py; one pytest each), TT (their
#   time limit, s, shared evenly between the files, default 400: on a fresh machine Warp compiles every module for
#   CUDA first), FH (a test's time after which pytest dumps the stacks,
#   default 100),
#   REP (bench repeats, default 30), BT (each bench's time limit, s), PIPE=1 (also `bench --pipeline`, with and
#   without a depth head reading a 160 px window),
#   STEP=1 (then benchmarks/bench_train_step.py, refine stage, batch 16: eager, --unet-graph, and --unet-graph
#   --lm-graph with --profile; ST: each one's time limit, s, default 240; STEPV: the variants, default
#   "eager unet both"; "both-inline" is "both" with the batches made in line (--no-prefetch), "all" is "both" with
#   --optimizer-graph, "all-inline" and "all-process" that with --no-prefetch and with --prefetch-process, "ref-both" the
#   last one with REFERENCE_DIR's package (and its REFERENCE_DIR/bench_train_step.py where there is one), in the
#   same call);
#   on 2026-12-21 every run hung in its first backward: a tile read in a branch of the reduction, since fixed),
#   The tests' limits send SIGINT first, so pytest still prints its failures; a step bench at its limit gets SIGABRT
#   with Python's fault handler on, which prints every thread's stack even when one waits inside a CUDA call.
#   AGREE=ref.pt (first `scripts/cpu_cuda_agreement.py check` against a reference saved on a CPU machine with
#   `scripts/cpu_cuda_agreement.py save ref.pt --mesh obj_000009.ply`).
set -uo pipefail
REPO="$(cd "$(dirname "$0")/.." && pwd)"
DATA="$1"; REF="$2"; [ "$REF" != - ] && REF="$(cd "$REF" && pwd)"
OUT="${OUT:-/tmp/out}"; mkdir -p "$OUT"
WORK="$(mktemp -d)"
trap 'tar czf "$OUT/compare.tgz" -C "$WORK" .' EXIT
source "$REPO/scripts/gpu_setup.sh" "$WORK"
if [ -n "${AGREE:-}" ]; then
  (cd /tmp && timeout 60 python "$REPO/scripts/cpu_cuda_agreement.py" check "$AGREE" \
    --mesh "$DATA/linemod/models/obj_000009.ply" 2>&1 | quiet > "$WORK/agreement.log")
  tail -3 "$WORK/agreement.log"
fi
rm -rf /tmp/rw_tests && cp -r "$REPO/tests" /tmp/rw_tests
# one pytest per file, each with its share of TT, so that a hung test stops its own file only; a test running
# longer than FH seconds gets every thread's Python stack dumped into the log (pytest's faulthandler_timeout),
# which also shows a test blocked inside a CUDA call, where SIGINT cannot reach it
files=(${TESTS:-test_cuda.py test_render.py test_step_control.py test_jacobian.py})
: > "$WORK/tests_cuda.log"
for f in "${files[@]}"; do
  (cd /tmp/rw_tests && REPOSE_WARP_TEST_DEVICE=cuda REPOSE_WARP_DATA="$DATA" \
    timeout -s INT -k 20 "$(( ${TT:-400} / ${#files[@]} ))" python -m pytest -q -p no:cacheprovider \
    -o faulthandler_timeout="${FH:-100}" "$f" 2>&1 | quiet > "$WORK/tests_file.log")
  summary="$(grep -E "passed|failed|error|no tests ran" "$WORK/tests_file.log" | tail -1)"
  echo "== $f: ${summary:-no summary (stopped at its limit): $(head -c 200 "$WORK/tests_file.log" | head -1)}"
  { echo "== $f"; cat "$WORK/tests_file.log"; } >> "$WORK/tests_cuda.log"
done
rm -f "$WORK/tests_file.log"
grep -E "^(FAILED|ERROR)|^Timeout" "$WORK/tests_cuda.log" | head -10
cd /tmp
trees=(this); [ "$REF" != - ] && trees+=(reference)
for tree in "${trees[@]}"; do
  path="$PYTHONPATH"; [ "$tree" = reference ] && path="$REF:$PYTHONPATH"
  PYTHONPATH="$path" timeout "${BT:-200}" python -m repose_warp.bench --device cuda --data "$DATA/linemod/models" \
    --repeats "${REP:-30}" --json "$WORK/bench_$tree.json" 2>&1 | quiet > "$WORK/bench_$tree.log"
  echo "== $tree"; tail -9 "$WORK/bench_$tree.log"
done
if [ "${PIPE:-0}" = 1 ]; then
  timeout 200 python -m repose_warp.bench --pipeline --device cuda --data "$DATA/linemod/models" --batches 1 5 \
    --sizes 480x640 --frames 1 4 --depth-head 160 --repeats 30 --json "$WORK/pipeline.json" 2>&1 | quiet > "$WORK/pipeline.log"
  tail -6 "$WORK/pipeline.log"
fi
if [ "${STEP:-0}" = 1 ]; then  # a training step's parts, eager and with the opt-in CUDA graphs (profiled last)
  BG=(); [ -f "$DATA/000001-color.png" ] && BG=(--background "$DATA/000001-color.png")
  declare -A flags=([eager]="" [unet]="--unet-graph" [both]="--unet-graph --lm-graph --profile"
                    [ref-both]="--unet-graph --lm-graph --profile" [both-inline]="--unet-graph --lm-graph --no-prefetch"
                    [all]="--unet-graph --lm-graph --optimizer-graph --profile"
                    [all-inline]="--unet-graph --lm-graph --optimizer-graph --no-prefetch"
                    [all-process]="--unet-graph --lm-graph --optimizer-graph --prefetch-process --profile")
  for tag in ${STEPV:-eager unet both}; do
    path="$PYTHONPATH"; script="$REPO/benchmarks/bench_train_step.py"
    if [ "${tag#ref-}" != "$tag" ]; then
      [ "$REF" = - ] && { echo "== step ($tag): no REFERENCE_DIR"; continue; }
      path="$REF:$PYTHONPATH"
      [ -f "$REF/bench_train_step.py" ] && script="$REF/bench_train_step.py"  # the reference's own script
    fi
    # shellcheck disable=SC2086
    PYTHONPATH="$path" PYTHONFAULTHANDLER=1 timeout -s ABRT -k 20 "${ST:-240}" python "$script" --device cuda --batch-size 16 --stage refine \
      --data "$DATA/linemod/models" "${BG[@]}" ${flags[$tag]} --json "$WORK/step_$tag.json" 2>&1 | quiet \
      | grep -v "^USDT" > "$WORK/step_$tag.log"
    echo "== step ($tag)"; grep -E "^\| (data|forward|backward|optimizer|step) |^stream" "$WORK/step_$tag.log" | head -7
    grep -q "^stream" "$WORK/step_$tag.log" || grep -v "^Extension modules" "$WORK/step_$tag.log" | tail -8  # where it stopped
  done
fi
