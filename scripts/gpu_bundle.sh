#!/usr/bin/env bash
# Builds the two-part GPU bundle .device/q0 and .device/q1 (ignored by git) on this machine, for a GPU machine
# whose Python 3.12 has torch and numpy but no warp, no index and no internet, and whose calls carry at most
# 64 MiB each, working tree included. Two staging calls instead of the three of ../shared/device/prepare.sh: the
# bundle leaves out what this project never uses there (Warp's tests, its CPU compiler warp-clang.so, usd-core)
# and adds what the GPU scripts read:
#   q0/part.0, q1/part.1  Warp (xz -9e), split at 56 MiB;
#   q1/extra.tar.xz       Warp's native headers (its CUDA JIT reads them), its example assets, trimesh;
#   q1/gd.tar.xz          the data the GPU scripts read: linemod/models, linemod/objects.json, ycbv/models and
#                         the YCB-V frame 000001-color.png (the training background) at its root;
#   q1/ref.pt             the CPU side of scripts/cpu_cuda_agreement.py (saved here, checked there).
# Usage, from the project root, with the venv made (scripts/bootstrap.sh):
#   bash scripts/gpu_bundle.sh [DATA_DIR (default ../shared/data)] [WARP_VERSION (default 1.20.1)]
# About 7 minutes on 2 cores (measured here once). Then, with the weight files moved out of the tree (they would not fit beside q0):
#   run(command="bash .device/q0/stage.sh", carry=[".device/q0"])
#   run(command="bash .device/q1/stage.sh | tail -1; mkdir -p /tmp/gpudata && tar -C /tmp/gpudata -xJf .device/q1/gd.tar.xz; ...",
#       carry=[".device/q1"])
# and later calls on that warm machine begin with: source /tmp/rw_site/env.sh;
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
DATA="$(cd "${1:-$ROOT/../shared/data}" && pwd)"
WARP_VERSION="${2:-1.20.1}"
PY="$ROOT/.venv/bin/python"
[ -x "$PY" ] || { echo "no .venv: run scripts/bootstrap.sh first (ref.pt is made with this project)"; exit 1; }
WORK="$(mktemp -d)"
trap 'rm -rf "$WORK"' EXIT
grep -qxF '/.device/' "$ROOT/.git/info/exclude" 2>/dev/null || grep -qxF '/.device/' "$ROOT/.gitignore" \
  || { echo "/.device/ is not ignored by git"; exit 1; }

python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 -d "$WORK/whl" "warp-lang==$WARP_VERSION" trimesh
mkdir -p "$WORK/site" "$WORK/extra/warp/examples" "$WORK/gd/linemod" "$WORK/gd/ycbv" "$WORK/q0" "$WORK/q1"
(cd "$WORK/site" && python3 -m zipfile -e "$WORK"/whl/warp_lang-*.whl .)
(cd "$WORK/extra" && python3 -m zipfile -e "$WORK"/whl/trimesh-*.whl .)
mv "$WORK/site/warp/native" "$WORK/extra/warp/"
mv "$WORK/site/warp/examples/assets" "$WORK/extra/warp/examples/"
rm -rf "$WORK/site/warp/tests" "$WORK/site/warp/bin/warp-clang.so"

echo "packing Warp (xz -9e; several minutes on 2 cores)..."
tar -C "$WORK/site" -cf - . | xz -9e -T2 > "$WORK/bundle.tar.xz"
tar -C "$WORK/extra" -cf - . | xz -9e -T2 > "$WORK/q1/extra.tar.xz"
cp -r "$DATA/linemod/models" "$DATA/linemod/objects.json" "$WORK/gd/linemod/"
cp -r "$DATA/ycbv/models" "$WORK/gd/ycbv/"
cp "$DATA/ycbv/frames/000001-color.png" "$WORK/gd/"
tar -C "$WORK/gd" -cf - . | xz -9 -T2 > "$WORK/q1/gd.tar.xz"
(cd "$ROOT" && "$PY" scripts/cpu_cuda_agreement.py save "$WORK/q1/ref.pt" \
  --mesh "$DATA/linemod/models/obj_000009.ply" 2>&1 | grep -v "^Warp" || true)
[ -s "$WORK/q1/ref.pt" ] || { echo "the CPU/CUDA agreement reference was not written"; exit 1; }

split -b 58720256 -d -a 1 "$WORK/bundle.tar.xz" "$WORK/part."
[ ! -e "$WORK/part.2" ] || { echo "the Warp archive needs more than two parts"; exit 1; }
mv "$WORK/part.0" "$WORK/q0/"; mv "$WORK/part.1" "$WORK/q1/"
SUM=$(sha256sum "$WORK/bundle.tar.xz" | cut -d' ' -f1)
cat > "$WORK/q0/stage.sh" <<'EOF'
#!/usr/bin/env bash
# GPU bundle, part 0 of 2: keeps the first part in /tmp/rw_stage until .device/q1 comes.
set -euo pipefail
mkdir -p /tmp/rw_stage
cp "$(dirname "$0")"/part.0 /tmp/rw_stage/
echo "staged part 0; send .device/q1 now"
EOF
cat > "$WORK/q1/stage.sh" <<EOF
#!/usr/bin/env bash
# GPU bundle, part 1 of 2: joins the parts, checks them, unpacks Warp and the extras into /tmp/rw_site.
set -euo pipefail
D="\$(cd "\$(dirname "\$0")" && pwd)"
[ -e /tmp/rw_stage/part.0 ] || { echo "part 0 missing: send .device/q0 first (the machine may have gone cold)"; exit 1; }
cat /tmp/rw_stage/part.0 "\$D/part.1" > /tmp/rw_bundle.tar.xz
echo "$SUM  /tmp/rw_bundle.tar.xz" | sha256sum -c --quiet || { echo "checksum mismatch: stage both parts again"; rm -rf /tmp/rw_stage; exit 1; }
rm -rf /tmp/rw_site; mkdir -p /tmp/rw_site
xz -d < /tmp/rw_bundle.tar.xz | tar -C /tmp/rw_site -xf -
xz -d < "\$D/extra.tar.xz" | tar -C /tmp/rw_site -xf -
rm -rf /tmp/rw_stage /tmp/rw_bundle.tar.xz
echo 'export PYTHONPATH=/tmp/rw_site\${PYTHONPATH:+:\$PYTHONPATH}' > /tmp/rw_site/env.sh
export PYTHONPATH=/tmp/rw_site
python3 -c "import trimesh" || echo "warning: trimesh did not import"
python3 -c "import warp, torch; warp.init(); print('READY warp', warp.__version__, 'torch', torch.__version__, 'cuda', warp.is_cuda_available())"
EOF
chmod +x "$WORK/q0/stage.sh" "$WORK/q1/stage.sh"
rm -rf "$ROOT/.device/q0" "$ROOT/.device/q1"; mkdir -p "$ROOT/.device"
mv "$WORK/q0" "$WORK/q1" "$ROOT/.device/"
du -sh "$ROOT/.device/q0" "$ROOT/.device/q1"
echo "built .device/q0 and .device/q1 (Warp $WARP_VERSION)"
