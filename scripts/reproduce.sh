#!/usr/bin/env bash
# Main job: set up, then regenerate the paper's results into results/ (report: results/report.md).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=$(bash scripts/setup.sh | tail -n 1)
# one BLAS thread per process: the small dense problems here only lose from more (and on 2 busy
# cores scipy's SLSQP slows down badly with more)
export OPENBLAS_NUM_THREADS="${OPENBLAS_NUM_THREADS:-1}"
"$VENV/bin/mg-eval" reproduce --out "${1:-results}"
