#!/usr/bin/env bash
# Test job: set up, then run the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=$(bash scripts/setup.sh | tail -n 1)
"$VENV/bin/python" -m pytest -q
