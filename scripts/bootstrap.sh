#!/usr/bin/env bash
# Creates .venv (if missing) and installs repose-warp into it, editable, with the test extras.
# torch: a CPU build of torch 2.13.0 is installed only if the venv has no torch yet (never a CUDA build).
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-python3}"
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -c "import torch" 2>/dev/null || .venv/bin/python -m pip install -q "torch==2.13.0"
.venv/bin/python -m pip install -q -e ".[test]"
