"""The demo: solve the registered examples at their start states (with the reliability verdict), then play the
unicycle game (aware vs unaware agent against the saddle-point adversary, and the
aware agent with automatic importance sampling) and write the figure and ``results.json``.

    python -m saddlepath.demo [--out results/demo] [--runs 20] [--samples 2000] [--auto-samples 1000]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import matplotlib
import matplotlib.pyplot as plt

from . import examples, plotting
from ._api import solve
from ._closed_loop.simulate import simulate
from ._engine.random import check_seed
from .experiments.common import jsonable
from .game import LinearizationError


def _seed(text: str) -> int:
    return check_seed(int(text))


def main(argv=None) -> int:
    matplotlib.use("Agg")  # the demo writes its figure to a file
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("results/demo"))
    ap.add_argument("--runs", type=int, default=20, help="closed-loop runs per agent (paper: 100)")
    ap.add_argument("--samples", type=int, default=2000, help="samples per decision (paper: 10000)")
    ap.add_argument("--auto-samples", type=int, default=1000,
                    help="samples per decision of the aware agent with importance='auto' (0: skip it)")
    ap.add_argument("--seed", type=_seed, default=0, help="a non-negative integer")
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    res: dict = dict(solve={}, closed_loop={})

    print("== saddle point at the start states (10^4 samples, proposal='auto', with the reliability verdict) ==")
    for name in examples.names():
        example = examples.get(name)
        if not example.demo:
            print(f"-- {name}: not solved here (its first call compiles for minutes; saddlepath solve {name})")
            continue
        game = example.factory()
        x0 = example.start
        try:
            _ = game.lam
        except LinearizationError as e:  # outside Assumption 1: saddlepath.pde.solve_hji is its reference
            print(f"-- {name}: skipped, no path-integral solution ({e})")
            continue
        t = time.perf_counter()
        sol = solve(game, x0, samples=10_000, seed=a.seed)
        first = time.perf_counter() - t
        sol2 = solve(game, x0, samples=10_000, seed=a.seed + 1)
        print(f"-- {name} (first call incl. compile {first:.1f} s, next {sol2.seconds:.2f} s)")
        print(sol if sol.reliable else f"{sol}\n  (NOT RELIABLE: u*, v* and P*_fail above are not to be trusted; "
                                       "see the warnings)")
        res["solve"][name] = dict(sol.to_dict(), first_call_seconds=first, seconds_after_compile=sol2.seconds)

    game = examples.unicycle(gamma2=3.0, eta=1.0)
    x0 = examples.get("unicycle").start
    print(f"\n== unicycle, gamma^2=3, eta=1: {a.runs} runs per agent, {a.samples} samples per decision ==")
    series = [("saddle", "saddle", a.samples, None, "agent aware of the adversary"),
              ("unaware", "unaware", a.samples, None, "unaware agent")]
    if a.auto_samples:
        series.append(("saddle_auto", "saddle", a.auto_samples, "auto", "aware agent, importance='auto'"))
    fig, axes = plt.subplots(1, len(series), figsize=(5 * len(series), 5))
    for ax, (key, agent, samples, importance, title) in zip(axes, series):
        ro = simulate(game, x0, runs=a.runs, samples=samples, seed=a.seed, agent=agent, adversary="saddle",
                      proposal=importance)
        lo, hi = ro.ci
        heavy = ro.heavy_tail_share
        print(f"  {key:11s} P_fail = {ro.failure_probability:.2f}  95% CI [{lo:.2f}, {hi:.2f}]   "
              f"({samples} samples, {ro.seconds:.0f} s; decisions with heavy-tailed weights (Pareto k̂ above "
              f"threshold): {heavy:.0%})")
        res["closed_loop"][key] = ro.summary()
        plotting.plot_unicycle_runs(ax, ro, title=f"{title} ({samples} samples/decision)")
    res["figure"] = plotting.save(fig, a.out / "demo_unicycle.png")
    (a.out / "results.json").write_text(json.dumps(jsonable(res), indent=2))
    print(f"\nwrote {a.out / 'results.json'} and {res['figure']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
