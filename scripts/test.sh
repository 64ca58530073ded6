#!/usr/bin/env bash
# One command: set up .venv, lint, run the test suite (the slow paper reproductions are deselected).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/ruff check src tests benchmarks
if [ "$#" -gt 0 ]; then
  exec .venv/bin/python -m pytest -q "$@"
fi
# One pytest process per test file: the whole suite in one process crashed inside XLA
# (a segmentation fault at the same test, twice, 2026-12-16) although every file passes on its own
# (see docs/benchmarks.md, "The test suite").
status=0
for f in tests/test_*.py; do
  rc=0
  .venv/bin/python -m pytest -q -p no:cacheprovider "$f" || rc=$?
  if [ "$rc" -ne 0 ] && [ "$rc" -ne 5 ]; then  # 5: every test of the file deselected
    echo "FAILED: $f (exit $rc)"
    status=1
  fi
done
exit "$status"
