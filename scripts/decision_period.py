"""Decisions in time (issue 26): fixed against adaptive decisions, with the references that exist.

    .venv/bin/python scripts/decision_period.py CASE [--runs R] [--samples S] [--out DIR]

CASE is one of

* ``interval``: the 1-D closed-form game (``examples.interval``, η/λ = 12): the path-integral loop
  (plain estimator) with fixed and with adaptive decisions, 2000 runs each by default, against the
  sampled-data chain's held references (a) exact saddle drift and (b) the one-step reweighted mean
  (``pde.held_failure_probability``) and the closed-form P*; also the exact saddle drift held by the
  loop itself (no Monte Carlo in the decisions), fixed and adaptive;
* ``corridor``: the 2-D corridor with a pillar (``examples.corridor``, η/λ = 16), fixed and adaptive,
  100 runs each (auto importance sampling, as ``simulate``'s default);
* ``exp2``: the unicycle of Experiment 2, aware agent, auto, adaptive decisions, 200 runs at 300 samples;
* ``exp1``: the unicycle of Experiment 1, γ² = 2, auto, adaptive decisions, 200 runs at 1000 samples.

Writes ``DIR/CASE.json`` (default ``docs/results/decision-period``) with every failure probability,
its Wilson interval, the Rao–Blackwellised estimate, the leak share, decisions per run, the wall
times and the CPU model.
"""

# ruff: noqa: I001  (saddlepath before jax: one host device per core)
from __future__ import annotations

import argparse
import json
import subprocess
import time
from pathlib import Path

import saddlepath as sp  # noqa: I001  (before jax)
import jax
import jax.numpy as jnp
import numpy as np

from saddlepath import pde
from saddlepath.examples.interval import interval, interval_failure_probability, interval_params


def cpu() -> str:
    out = subprocess.run(["lscpu"], capture_output=True, text=True, check=False).stdout
    return next((ln.split(":", 1)[1].strip() for ln in out.splitlines() if ln.startswith("Model name")), "unknown")


def row(ro: sp.Rollouts, seconds: float) -> dict:
    lo, hi = ro.ci
    return dict(runs=ro.runs, failures=int(np.sum(ro.failed)), p_fail=ro.failure_probability, ci=[lo, hi],
                rb=ro.rb_failure_probability, rb_stderr=ro.rb_stderr, leak_share=ro.leak_share,
                decisions_per_run=float(np.mean(ro.decisions)), median_ess=ro.summary()["median_ess"], seconds=seconds)


def play(game, x0, **kw) -> dict:
    t = time.perf_counter()
    ro = sp.simulate(game, x0, **kw, run=sp.RunOptions(progress=False))
    out = row(ro, time.perf_counter() - t)
    print(json.dumps({k: kw.get(k) for k in ("decisions", "samples", "runs")} | out, default=str), flush=True)
    return out


class ExactDrift(sp.policies.Policy):
    """The interval game's exact saddle closed-loop drift σ²∂log ξ (images series, in JAX)."""

    name = "exact-saddle-drift"

    def __init__(self, game):
        self.p = interval_params(game)

    def control(self, x, t, res, player):
        p = self.p
        L, y, s = p.hi - p.lo, x[:, 0] - p.lo, p.sigma * jnp.sqrt(jnp.maximum(p.T - t, 1e-12))
        m = jnp.arange(-8, 9)[None, :]
        phi = jax.scipy.stats.norm
        S = jnp.sum((-1.0) ** m * (phi.cdf((m * L + y[:, None]) / s) - phi.cdf((m * L - y[:, None]) / s)), axis=1)
        dS = jnp.sum((-1.0) ** m * (phi.pdf((m * L + y[:, None]) / s) + phi.pdf((m * L - y[:, None]) / s)), axis=1) / s
        return (p.sigma**2 * (1 - p.q) * dS / (p.q + (1 - p.q) * S))[:, None].astype(x.dtype)


def case_interval(a) -> dict:
    game, x0 = interval(), [0.0]
    res = dict(game=game.describe(), lam=game.lam, eta_over_lambda=game.eta / game.lam,
               p_star_closed_form=float(interval_failure_probability(game, 0.0, 0.0)))
    for key, drift in (("held_saddle", "saddle"), ("held_reweighted", "reweighted")):
        r = pde.held_failure_probability(game, 0.0, game.dt, drift)
        res[key] = dict(probability=r.probability, error=r.error)
    sol = sp.solve(game, x0, samples=40_000, seed=0, proposal=None)
    res["solve_p_star"] = dict(value=sol.failure_probability, stderr=sol.failure_probability_stderr)
    exact = ExactDrift(game)
    for label, dec in (("exact_fixed", "fixed"), ("exact_adaptive", "adaptive"),
                       ("exact_adaptive_levels6", sp.AdaptiveDecisions(levels=6))):
        res[label] = play(game, x0, runs=a.runs or 2000, samples=2, seed=11, agent=exact, adversary="none",
                          decisions=dec)
    for label, dec in (("fixed", "fixed"), ("adaptive", "adaptive")):
        res[label] = play(game, x0, runs=a.runs or 2000, samples=a.samples or 1000, seed=1, proposal=None,
                          decisions=dec)
    return res


def case_corridor(a) -> dict:
    game = sp.examples.corridor()
    x0 = sp.examples.START["corridor"]
    res = dict(game=game.describe(), lam=game.lam, eta_over_lambda=game.eta / game.lam)
    sol = sp.solve(game, x0, samples=40_000, seed=0, proposal=None)
    res["solve_p_star"] = dict(value=sol.failure_probability, stderr=sol.failure_probability_stderr)
    for label, dec in (("fixed", "fixed"), ("adaptive", "adaptive")):
        res[label] = play(game, x0, runs=a.runs or 100, samples=a.samples or 1000, seed=2, decisions=dec)
    res["cost_ratio"] = res["adaptive"]["seconds"] / res["fixed"]["seconds"]
    return res


def case_unicycle(a, gamma2: float, eta: float, samples: int) -> dict:
    game = sp.examples.unicycle(gamma2=gamma2, eta=eta)
    x0 = sp.examples.START["unicycle"]
    return dict(game=game.describe(), adaptive=play(game, x0, runs=a.runs or 200, samples=a.samples or samples,
                                                    seed=0, decisions="adaptive"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("case", choices=["interval", "corridor", "exp2", "exp1"])
    ap.add_argument("--runs", type=int, default=None)
    ap.add_argument("--samples", type=int, default=None)
    ap.add_argument("--out", type=Path, default=Path("docs/results/decision-period"))
    a = ap.parse_args()
    t = time.perf_counter()
    cases = dict(interval=lambda: case_interval(a), corridor=lambda: case_corridor(a),
                 exp2=lambda: case_unicycle(a, 3.0, 1.0, 300), exp1=lambda: case_unicycle(a, 2.0, 0.67, 1000))
    res = cases[a.case]()
    res.update(cpu=cpu(), total_seconds=time.perf_counter() - t, command=f"scripts/decision_period.py {a.case}")
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / f"{a.case}.json").write_text(json.dumps(res, indent=1, default=str) + "\n")
    print(json.dumps(res, indent=1, default=str))


if __name__ == "__main__":
    main()
