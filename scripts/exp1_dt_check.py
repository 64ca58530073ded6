"""Experiment 1 at γ² = 2 with the time step halved: is the auto closed loop's excess P_fail a
discretization effect?

    .venv/bin/python scripts/exp1_dt_check.py [--runs 100] [--samples 1000] [--dts 0.01,0.005] [--more]

For each Δ: the saddle point's predicted P*_fail from the start (``predicted_failure``: one large
solve with the same time step) and the closed loop with ``importance="auto"`` (100 runs, 10³ samples
per decision, seed 0), both in this process with the current code.  Writes
``docs/results/exp1-dt/results.json``.  ``--more`` plays the next ``--runs`` run indices and adds
them to the stored rows (their predictions reused).  If the played excess over the prediction shrinks with Δ,
the zero-order hold of the controls over a step (and the O(Δ) bias of the first-step gradient
estimator) explains it; if not, something else does.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

# isort: off
import saddlepath as sp  # noqa: E402  (before jax: one host device per core)
# isort: on
import numpy as np  # noqa: E402

from saddlepath.experiments.predicted import compare, predicted_failure  # noqa: E402

sys.path.insert(0, str(Path(__file__).parents[1] / "benchmarks"))
from _common import cpu_model  # noqa: E402

X0 = np.array([-0.4, -0.4, 0.0, 0.0])


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--dts", default="0.01,0.005")
    ap.add_argument("--more", action="store_true", help="add the next --runs runs to the stored rows")
    ap.add_argument("--out", type=Path, default=Path("docs/results/exp1-dt"))
    args = ap.parse_args(argv)
    path = args.out / "results.json"
    old = {row["dt"]: row for row in json.loads(path.read_text())["rows"]} if args.more else {}
    res = dict(script="exp1_dt_check", cpu=cpu_model(), date=time.strftime("%Y-%m-%d %H:%M:%S"), gamma2=2.0, eta=0.67,
               samples=args.samples, rows=[])
    for dt in (float(v) for v in args.dts.split(",")):
        game = sp.examples.unicycle(gamma2=2.0, eta=0.67, dt=dt)
        before = old.get(dt, dict(runs=0, failures=0, seconds=0.0))
        pred = before["predicted"] if "predicted" in before else predicted_failure(game, X0)
        t = time.perf_counter()
        first = int(before["runs"])
        ro = sp.simulate(game, X0, runs=first + args.runs, samples=args.samples, seed=0,
                         run=sp.RunOptions(progress=False, skip=range(first)))
        runs, failures = first + ro.runs, int(before["failures"]) + int(np.sum(ro.failed))
        lo, hi = sp._stats.wilson_interval(failures, runs)
        row = dict(dt=dt, steps=game.steps, predicted=pred, runs=runs, failures=failures, played=failures / runs,
                   ci=[lo, hi], median_ess=float(np.nanmedian(ro.ess)), replans=int(ro.replanned.sum()),
                   median_exit_step=float(np.nanmedian((ro.exit_time - game.t0) / dt)),
                   seconds=float(before["seconds"]) + time.perf_counter() - t,
                   **compare(failures / runs, (lo, hi), runs, pred))
        print(json.dumps({k: v for k, v in row.items() if k != "predicted"}), pred["failure_probability"], flush=True)
        res["rows"].append(row)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
