"""Experiment 2 with automatic importance sampling: all its runs (aware and unaware agent), timed.

    .venv/bin/python benchmarks/auto_exp2.py [--samples 1000,300] [--runs 100] [--plain-runs 4] [--batch B]
        [--replan on|off] [--out DIR]

For each ``S`` in ``--samples``: the wall time of ``simulate(game, x0, runs, samples=S,
importance="auto")`` for the aware agent and for the unaware agent, one after the other in this
process, planning and compilation included (each call plans afresh).  The reference, in the same
process: the plain 10⁴-sample estimator of the paper on ``--plain-runs`` runs per agent (its per-run
time, compilation excluded, times ``runs``: a full plain series takes hours on 2 cores).  Prints one
JSON document and writes it to ``DIR/auto_exp2.json`` with the CPU model and its vector extensions.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

# isort: off
import saddlepath as sp  # noqa: E402  (before jax: one host device per core)
import jax  # noqa: E402
# isort: on
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from _common import cpu_model  # noqa: E402

X0 = np.array([-0.4, -0.4, 0.0, 0.0])


def cpu_extensions() -> list[str]:
    """The vector extensions the CPU reports (AVX2, AVX-512 …), from /proc/cpuinfo."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                flags = line.split(":", 1)[1].split()
                return sorted(f for f in flags if f.startswith(("avx", "fma", "sse4")))
    except OSError:
        pass
    return []


def timed(game, agent: str, runs: int, samples: int, importance, batch: int | None) -> dict:
    t = time.perf_counter()
    ro = sp.simulate(game, X0, runs=runs, samples=samples, seed=0, agent=agent, run=sp.RunOptions(batch=batch, progress=False),
                     proposal=importance)
    wall = time.perf_counter() - t
    auto = ro.extra.get("auto") or {}
    lo, hi = ro.ci
    return dict(agent=agent, runs=runs, samples=samples, batch=batch, wall_seconds=wall,
                compile_seconds=ro.extra["compile_seconds"], plan_seconds=auto.get("seconds"),
                replans=int(ro.replanned.sum()), replan_seconds=float(ro.plan_seconds.sum()),
                method=auto.get("method"), failure_probability=ro.failure_probability, ci=[lo, hi],
                median_ess=float(np.nanmedian(ro.ess)),
                seconds_per_run=(wall - ro.extra["compile_seconds"] - (auto.get("seconds") or 0.0)) / runs)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", default="1000,300", help="samples per decision of the auto series")
    ap.add_argument("--runs", type=int, default=100, help="runs per agent")
    ap.add_argument("--plain-runs", type=int, default=4, help="runs per agent of the plain 10^4 reference")
    ap.add_argument("--batch", type=int, default=None, help="runs per compiled batch (default: simulate's, all runs)")
    ap.add_argument("--replan", choices=("on", "off"), default="on", help="re-planning along the runs")
    ap.add_argument("--out", type=Path, default=Path("docs/results/benchmark"))
    args = ap.parse_args(argv)
    game = sp.examples.unicycle(gamma2=3.0, eta=1.0)
    res = dict(benchmark="auto_exp2", cpu=cpu_model(), cpu_extensions=cpu_extensions(), devices=jax.device_count(),
               jax=jax.__version__, date=time.strftime("%Y-%m-%d %H:%M:%S"), runs_per_agent=args.runs,
               replan=args.replan == "on", batch=args.batch, auto={}, plain={})
    for agent in ("saddle", "unaware"):
        res["plain"][agent] = timed(game, agent, args.plain_runs, 10_000, False, min(args.plain_runs, 10))
    plain_total = sum(r["seconds_per_run"] for r in res["plain"].values()) * args.runs
    res["plain_estimated_total_seconds"] = plain_total
    for S in (int(v) for v in args.samples.split(",")):
        auto = sp._planning.auto.AutoImportance(replan=args.replan == "on")
        rows = {agent: timed(game, agent, args.runs, S, auto, args.batch) for agent in ("saddle", "unaware")}
        total = sum(r["wall_seconds"] for r in rows.values())
        res["auto"][str(S)] = dict(rows, total_wall_seconds=total, under_5_minutes=bool(total < 300),
                                   speedup_vs_plain=plain_total / total)
    print(json.dumps(res, indent=2))
    args.out.mkdir(parents=True, exist_ok=True)
    name = "auto_exp2.json" if args.replan == "on" else "auto_exp2_no_replan.json"
    (args.out / name).write_text(json.dumps(res, indent=2))
    return res


if __name__ == "__main__":
    main()
