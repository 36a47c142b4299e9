#!/usr/bin/env bash
# Test job: set up, then run the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=$(bash scripts/setup.sh | tail -n 1)
# one BLAS thread per process: the small dense problems here only lose from more (and on 2 busy
# cores scipy's SLSQP slows down badly with more)
export OPENBLAS_NUM_THREADS="${OPENBLAS_NUM_THREADS:-1}"
"$VENV/bin/python" -m pytest -q
