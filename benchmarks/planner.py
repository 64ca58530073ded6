"""The closed loop's re-planner against SciPy: one minimum-action plan with tracking gains.

    .venv/bin/python benchmarks/planner.py [--repeats 5] [--runs 1,16] [--out DIR]

On the full unicycle (γ² = 3, η = 1, N = 1000 steps) from the Experiment 2 start with
:func:`saddlepath._planning.auto.auto_scales` settings: the median wall time of
:func:`saddlepath._planning.action.minimum_action` (SciPy's L-BFGS-B through the jitted action) followed by
:func:`~saddlepath._planning.action.tracking_gains`, and of :func:`saddlepath._planning.planner.plan_batch` (compiled
once, warm calls) for ``R`` runs, in this process.  Prints one JSON document and writes it to
``DIR/planner.json`` with the CPU model.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

# isort: off
import saddlepath as sp  # noqa: E402  (before jax: one host device per core)
import jax  # noqa: E402
# isort: on
import numpy as np  # noqa: E402

from saddlepath._planning.action import minimum_action, tracking_gains  # noqa: E402
from saddlepath._planning.auto import auto_scales  # noqa: E402
from saddlepath._planning.planner import plan_batch  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from _common import cpu_model  # noqa: E402

X0 = np.array([-0.4, -0.4, 0.0, 0.0])


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--runs", default="1,16", help="batch sizes R of plan_batch")
    ap.add_argument("--out", type=Path, default=Path("docs/results/benchmark"))
    args = ap.parse_args(argv)
    game = sp.examples.unicycle(gamma2=3.0, eta=1.0)
    sc = auto_scales(game, X0, 0)
    scipy_times, scipy_action = [], None
    for _ in range(args.repeats + 1):  # the first call compiles the action
        t = time.perf_counter()
        ma = minimum_action(game, X0, 0, widths=sc["widths"], barriers=sc["barriers"], clearance=sc["clearance"])
        tracking_gains(game, ma, 0, sc["stiffness"])
        scipy_times.append(time.perf_counter() - t)
        scipy_action = ma.action
    res = dict(benchmark="planner", cpu=cpu_model(), devices=jax.device_count(), jax=jax.__version__,
               date=time.strftime("%Y-%m-%d %H:%M:%S"), steps=game.steps,
               scipy=dict(median_seconds=statistics.median(scipy_times[1:]), action=scipy_action), batch={})
    for R in (int(v) for v in args.runs.split(",")):
        rep = lambda a, R=R: np.repeat(np.asarray(a, float)[None], R, axis=0)  # noqa: E731
        kw = dict(widths=rep(sc["widths"]), barriers=rep(sc["barriers"]), clearance=rep(sc["clearance"]),
                  stiffness=rep(sc["stiffness"]))
        times, plan = [], None
        for _ in range(args.repeats + 1):
            t = time.perf_counter()
            plan = plan_batch(game, rep(X0), np.zeros(R, int), np.zeros((R, game.steps, game.k)), **kw, iterations=20)
            times.append(time.perf_counter() - t)
        med = statistics.median(times[1:])
        res["batch"][str(R)] = dict(first_call_seconds=times[0], median_seconds=med, seconds_per_run=med / R,
                                    action=float(plan.action[0]), ok=bool(plan.ok.all()),
                                    speedup_per_run_vs_scipy=res["scipy"]["median_seconds"] / (med / R))
    print(json.dumps(res, indent=2))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "planner.json").write_text(json.dumps(res, indent=2))
    return res


if __name__ == "__main__":
    main()
