#!/usr/bin/env bash
# One command: set up .venv, lint, run the test suite (the slow paper reproductions are deselected).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/ruff check src tests benchmarks
.venv/bin/python -m pytest -q "$@"
