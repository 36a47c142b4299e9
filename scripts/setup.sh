#!/usr/bin/env bash
# Create .venv (or $MG_ENVS_VENV) and install mg-envs with every extra, from this repository.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${MG_ENVS_VENV:-.venv}"
if [[ ! -x "$VENV/bin/python" ]]; then
  python3 -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install --quiet --upgrade pip
# torch first and pinned: the CPU build this machine has on disk (a plain 'torch' would pull CUDA)
"$VENV/bin/python" -m pip install --quiet "torch==2.13.0"
"$VENV/bin/python" -m pip install --quiet -e ".[all]"
echo "$VENV"
