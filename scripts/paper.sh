#!/usr/bin/env bash
# The paper reproductions at the paper's settings (long: hours on 2 cores). Resumable:
# rerun the same command to continue where it stopped. Results land in docs/results/<experiment>/.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
OUT=${OUT:-docs/results}
RUNS_SWEEP=${RUNS_SWEEP:-400}
for e in paper-exp1 paper-exp2 pe-trajectories; do
  .venv/bin/saddlepath experiment "$e" --out "$OUT/$e" --samples 10000 --resume --no-progress "$@"
done
.venv/bin/saddlepath experiment pe-rv-sweep --out "$OUT/pe-rv-sweep" --samples 10000 --runs "$RUNS_SWEEP" --batch 50 --resume --no-progress "$@"
.venv/bin/saddlepath experiment theorem3 --out "$OUT/theorem3" --samples 10000 --runs 30 --resume --no-progress "$@"
# beyond the paper: Theorem 3 on pursuit–evasion (accurate policies) and importance sampling in Experiment 2
.venv/bin/saddlepath experiment theorem3-pe --out "$OUT/theorem3-pe" --samples 2000 --runs 200 --batch 100 --resume --no-progress "$@"
.venv/bin/saddlepath experiment is-exp2 --out "$OUT/is-exp2" --runs 100 --set reference="$OUT/paper-exp2" --set tracking_samples=1000,500,300 --resume --no-progress "$@"
# risk: η calibrated per target failure probability, predicted against played (pursuit–evasion with plain
# decisions at 2000 samples and the PDE; the unicycle with automatic importance sampling at 300 samples)
.venv/bin/saddlepath experiment chance-constraint --out "$OUT/chance-constraint" --runs 200 --samples 2000 --batch 50 --set pde_h=0.01 --resume --no-progress "$@"
