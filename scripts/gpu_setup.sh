# Sourced by the gpu_*.sh scripts on the GPU machine (after the Warp bundle is staged into /tmp/rw_site), with
# REPO set: installs this call's working tree into /tmp/rw_proj (not an earlier call's), puts it first on
# PYTHONPATH, defines `quiet` (drops Warp's module and timing lines) and writes the card's name to $1/card.txt.
# Usage: source "$REPO/scripts/gpu_setup.sh" CARD_DIR
source /tmp/rw_site/env.sh
rm -rf /tmp/rw_proj
pip install -q --no-deps --no-build-isolation --no-index --target /tmp/rw_proj "$REPO" 2>&1 | grep -v "root' user" || true
export PYTHONPATH=/tmp/rw_proj${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1
quiet() { grep -v "^Module\|^Warp\|^   \|^timing"; }
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$1/card.txt"
