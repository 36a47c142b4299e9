#!/usr/bin/env bash
# Main job: set up, then regenerate the paper's results into results/ (report: results/report.md).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=$(bash scripts/setup.sh | tail -n 1)
"$VENV/bin/mg-eval" reproduce --out "${1:-results}"
