#!/usr/bin/env bash
# One-shot set-up on a fresh Debian/Ubuntu machine: system libraries for offscreen rendering and
# chromium (headless, renders the HTML reports in the tests), a virtual environment in .venv,
# PyTorch, and dspv2 with every extra.
#
#   TORCH_SPEC   torch requirement to install (default: torch==2.13.0, the CPU build this project
#                is tested with). GPU users: TORCH_SPEC="torch==2.13.0" TORCH_INDEX=https://download.pytorch.org/whl/cu126
#   TORCH_INDEX  optional extra index URL for torch
#   SPARSE_SPEC  sparse-convolution wheel (default: spconv==2.3.8 for CPU; on CUDA 12 use spconv-cu120 or newer)
set -euo pipefail
cd "$(dirname "$0")/.."

if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
  missing=()
  for pkg in libegl1 libgl1-mesa-dri libegl-mesa0 chromium; do
    dpkg -s "$pkg" >/dev/null 2>&1 || missing+=("$pkg")
  done
  if [ ${#missing[@]} -gt 0 ]; then
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq && apt-get install -y -qq --no-install-recommends "${missing[@]}"
  fi
fi

PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
torch_args=()
[ -n "${TORCH_INDEX:-}" ] && torch_args+=(--extra-index-url "$TORCH_INDEX")
.venv/bin/python -m pip install -q "${TORCH_SPEC:-torch==2.13.0}" "${torch_args[@]}"
.venv/bin/python -m pip install -q -e ".[sim,train,serve,lerobot,viz,fast,dev]" "${SPARSE_SPEC:-spconv==2.3.8}"
.venv/bin/python -c "import torch, dspv2; print('dspv2', dspv2.__version__, 'torch', torch.__version__)"
echo "dspv2 is installed in .venv: activate it with  source .venv/bin/activate  (or call .venv/bin/dspv2)"
