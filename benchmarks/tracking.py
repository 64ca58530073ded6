"""The tracking proposal (saddlepath._planning.action) on the unicycle of Experiment 2: start state and closed loop.

Prints one JSON object (and writes it to ``--out`` if given).

* ``start``: at the start state (γ² = 3, η = 1), ``--seeds`` estimates of ``--start-samples``
  paths each, plain and under the tracking proposal (minimum-action path + LQR tracking,
  ``--stiffness``, defensive share ``--defensive``): ESS, log ξ and u* (mean and spread over
  the seeds), exit fraction; and the minimum-action path's own action (a Laplace
  approximation of −log ξ); one large plain estimate (``--reference`` paths) is the reference
  for u*, and each method's mean over the seeds is compared with it in combined standard errors.
* ``closed_loop`` (``--runs`` > 0): wall time per run, in this process and on the same runs
  (seed 0, runs 0 … R−1, one batch each), of the plain estimator at ``--plain-samples`` and
  of the tracking proposal at each of ``--samples``, compilation excluded (a one-run warm-up of each
  first), with their P_fail; the ratio is what issue 5's "5× less wall time" is about.

    .venv/bin/python benchmarks/tracking.py [--seeds 10] [--runs 10] [--out docs/results/benchmark/tracking.json]

Default runtime: about 9 minutes on 2 CPU cores (most of it the plain 10⁴-sample runs).
"""

from __future__ import annotations

# isort: off
import saddlepath as sp  # first: it gives XLA one host device per CPU core before JAX loads
# isort: on

import argparse
import json
import platform
import time
from pathlib import Path

import jax
import numpy as np

from saddlepath._planning.action import minimum_action, tracking_proposal
from saddlepath.examples import START, unicycle


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--samples", type=str, default="1000,500,300",
                    help="paths per decision under the proposal in the closed loop (comma-separated list)")
    ap.add_argument("--start-samples", type=int, default=10_000, help="paths per estimate at the start state")
    ap.add_argument("--plain-samples", type=int, default=10_000, help="paths per decision of the plain closed loop")
    ap.add_argument("--runs", type=int, default=10, help="closed-loop runs per series (0: skip)")
    ap.add_argument("--reference", type=int, default=1_000_000,
                    help="paths of one large plain estimate at the start state, the reference (0: skip)")
    ap.add_argument("--stiffness", type=float, default=100.0)
    ap.add_argument("--clearance", type=float, default=0.01)
    ap.add_argument("--defensive", type=float, default=0.1)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()

    game = unicycle(gamma2=3.0, eta=1.0)
    x0 = np.array(START["unicycle"])
    t = time.perf_counter()
    ma = minimum_action(game, x0, clearance=a.clearance)
    ma_s = time.perf_counter() - t
    prop = tracking_proposal(game, x0, stiffness=a.stiffness, defensive=a.defensive, ma=ma)
    out = dict(benchmark="tracking", platform=platform.platform(), devices=len(jax.devices()),
               jax=jax.__version__, game=game.describe(), stiffness=a.stiffness, clearance=a.clearance,
               defensive=a.defensive, minimum_action=dict(action=ma.action, cost=ma.cost, kl=ma.kl,
                                                          survival=ma.survival, iterations=ma.iterations,
                                                          seconds=ma_s))
    rows = {}
    for name, p in (("plain", None), ("tracking", prop)):
        sols = [sp.solve(game, x0, samples=a.start_samples, seed=s, proposal=p) for s in range(a.seeds)]
        u = np.array([s.u for s in sols])
        rows[name] = dict(ess_median=float(np.median([s.ess for s in sols])),
                          ess_min=float(np.min([s.ess for s in sols])),
                          log_xi=[round(s.log_xi, 3) for s in sols],
                          log_xi_mean=float(np.mean([s.log_xi for s in sols])),
                          u_mean=u.mean(0).tolist(), u_sd=u.std(0, ddof=1).tolist(),
                          exit_fraction_median=float(np.median([s.exit_fraction for s in sols])),
                          fallbacks=int(sum(bool(s.warnings) and "fell back" in s.warnings[0] for s in sols)))
    out["start"] = dict(samples=a.start_samples, seeds=a.seeds, **rows)
    if a.reference > 0:
        t = time.perf_counter()
        ref = sp.solve(game, x0, samples=a.reference, seed=12345)
        out["start"]["reference"] = dict(samples=a.reference, log_xi=ref.log_xi, u=ref.u.tolist(),
                                         u_stderr=ref.u_stderr.tolist(), ess=ref.ess, seconds=time.perf_counter() - t)
        for name in ("plain", "tracking"):
            r = rows[name]
            se = np.hypot(np.asarray(r["u_sd"]) / np.sqrt(a.seeds), ref.u_stderr)
            r["u_mean_vs_reference_se"] = ((np.asarray(r["u_mean"]) - ref.u) / se).tolist()
    if a.runs > 0:
        cl = {}
        series = [("plain", a.plain_samples, False)]
        series += [(f"tracking S={S}", S, prop) for S in (int(v) for v in a.samples.split(",") if v)]
        for name, S, imp in series:
            sp.simulate(game, x0, runs=1, samples=S, seed=99, run=sp.RunOptions(batch=a.runs, progress=False),
                        proposal=imp)  # compile
            t = time.perf_counter()
            ro = sp.simulate(game, x0, runs=a.runs, samples=S, seed=0, run=sp.RunOptions(batch=a.runs, progress=False),
                             proposal=imp)
            sec = time.perf_counter() - t
            cl[name] = dict(samples=S, runs=a.runs, seconds_per_run=sec / a.runs, failure_probability=ro.failure_probability,
                            ci=list(ro.ci), ess_median=float(np.nanmedian(ro.ess)),
                            fallbacks=None if ro.extra.get("fallbacks") is None else int(sum(ro.extra["fallbacks"])))
        for name, _, imp in series:
            if imp is not False:
                cl[name]["wall_time_ratio"] = cl["plain"]["seconds_per_run"] / cl[name]["seconds_per_run"]
                cl[name]["samples_ratio"] = a.plain_samples / cl[name]["samples"]
        out["closed_loop"] = cl
    text = json.dumps(out, indent=2)
    print(text)
    if a.out is not None:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
