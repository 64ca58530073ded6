#!/usr/bin/env bash
# One command: set up .venv and run the demo (solve the examples, play the unicycle game, write figure + JSON).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/python -m saddlepath.demo "$@"
