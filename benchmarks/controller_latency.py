"""Controller latency (issue 26): the time of one decision of saddlepath.Controller, after compilation.

    .venv/bin/python benchmarks/controller_latency.py [--decisions 200] [--out DIR]

Two cases, each one run of a hand-written loop (the controller's own Euler step and noise, as in
docs/closed-loop.md) over ``--decisions`` decisions after a warm-up run that compiles everything:

* pursuit–evasion at 10³ samples, plain estimator (auto chooses plain there);
* the unicycle of Experiment 2 with automatic importance sampling at 10³ samples (its start plan,
  and re-plans every 50 decisions, are part of the decisions' times).

Prints the median, 90th and 99th percentile and the maximum of the decision times (ms) as JSON,
with the CPU model.
"""

# ruff: noqa: I001  (saddlepath before jax: one host device per core)
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import saddlepath as sp  # noqa: I001  (before jax)
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report  # noqa: E402


def cpu() -> str:
    out = subprocess.run(["lscpu"], capture_output=True, text=True, check=False).stdout
    return next((ln.split(":", 1)[1].strip() for ln in out.splitlines() if ln.startswith("Model name")), "unknown")


def loop(game, x0, decisions: int, seed: int, **kw) -> list[float]:
    """One run of a hand-written loop: each decision's wall time (s)."""
    ctrl = sp.Controller(game, seed=seed, **kw)
    rng = np.random.default_rng(seed)
    x = np.asarray(x0, float)
    ctrl.reset(x, game.t0)
    times = []
    for k in range(min(decisions, game.steps)):
        t = game.t0 + k * game.dt
        start = time.perf_counter()
        u = ctrl(x, t)
        times.append(time.perf_counter() - start)
        v = ctrl.last.v
        drift = np.asarray(game.drift(x, t)) + np.asarray(game.G_u_at(x, t)) @ u + np.asarray(game.G_v_at(x, t)) @ v
        x_next = x + drift * game.dt + np.asarray(game.Sigma_at(x, t)) @ rng.normal(size=game.k) * np.sqrt(game.dt)
        if not game.safe_set.contains(x_next):
            break
        x = x_next
    return times


def stats(times: list[float]) -> dict:
    ms = 1e3 * np.asarray(times)
    return dict(decisions=int(ms.size), median_ms=float(np.median(ms)), p90_ms=float(np.percentile(ms, 90)),
                p99_ms=float(np.percentile(ms, 99)), max_ms=float(ms.max()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--decisions", type=int, default=200)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    res = dict(cpu=cpu())
    cases = (("pursuit_evasion_plain_1000", sp.examples.pursuit_evasion(), sp.examples.START["pursuit-evasion"],
              dict(samples=1000, proposal="auto")),
             ("unicycle_exp2_auto_1000", sp.examples.unicycle(gamma2=3.0, eta=1.0), sp.examples.START["unicycle"],
              dict(samples=1000, proposal="auto")))
    for name, game, x0, kw in cases:
        loop(game, x0, 20, seed=99, **kw)  # compiles the estimators, the planner, the true system's steps
        res[name] = stats(loop(game, x0, a.decisions, seed=1, **kw))
        print(name, json.dumps(res[name]), flush=True)
    report(res, a.out, "controller_latency.json")


if __name__ == "__main__":
    main()
