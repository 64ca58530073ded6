#!/usr/bin/env bash
# One command: set up .venv, lint, run the test suite in two pytest-xdist workers (the slow statistical
# checks and paper reproductions are deselected; `bash scripts/test.sh --all` runs them too; other
# ARGS go to pytest, e.g. `bash scripts/test.sh tests/test_game.py -n 0`).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/ruff check src tests benchmarks scripts
args=()
for a in "$@"; do
  if [ "$a" = "--all" ]; then args+=(-m "slow or not slow"); else args+=("$a"); fi
done
exec .venv/bin/python -m pytest -q -n "${SADDLEPATH_TEST_WORKERS:-2}" --dist loadfile "${args[@]}"
