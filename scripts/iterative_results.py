"""Measured numbers of ``method="iterative"`` (docs/iterative.md): writes docs/results/iterative/*.json.

    python scripts/iterative_results.py [--only NAME ...]

One JSON per claim: ``assumption1`` (iterative vs the exact path integral), ``strong`` (the strong
adversary's J vs its closed form and the grid), ``layers`` (the same without the boundary-layer
features), ``closed_loop`` (P_fail of the iterative closed loop vs
the grid's Kolmogorov P_fail under its own saddle policy), ``cross_axes`` (J, u* vs the grid at three
states) and ``cost`` (iterations and seconds per iteration by state dimension).  Each records the CPU.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import time
import warnings
from pathlib import Path

import numpy as np

import saddlepath as sp
from saddlepath import examples, pde

OUT = Path(__file__).resolve().parents[1] / "docs" / "results" / "iterative"
STRONG_J = 0.1647706  # the strong adversary's closed form at (0.25, 0) (tests/test_hji.py)


def cpu() -> str:
    """The CPU model (``lscpu``), or the platform's processor string."""
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        return next(line.split(":", 1)[1].strip() for line in out.splitlines() if line.startswith("Model name"))
    except (OSError, subprocess.CalledProcessError, StopIteration):
        return platform.processor()


def _sol(s) -> dict:
    d = dict(J=s.value, J_se=s.value_stderr, u=np.asarray(s.u).tolist(), u_se=np.asarray(s.u_stderr).tolist(),
             lam=s.lam, seconds=s.seconds)
    if hasattr(s, "iterations"):
        d.update(iterations=s.iterations, converged=s.converged, residuals=s.residuals,
                 seconds_per_iteration=float(np.mean([h["seconds"] for h in s.history])))
    return d


def assumption1() -> dict:
    out = {}
    for name in ("interval", "pursuit-evasion"):
        ex = examples.get(name)
        game = ex.factory(T=0.5) if name == "pursuit-evasion" else ex.factory()
        x = np.asarray(ex.start)
        exact = sp.solve(game, x, samples=4_000, seed=3, proposal=None)
        it = sp.solve(game, x, samples=4_000, seed=4, method=sp.Iterative(paths=5_000))
        z = (it.value - exact.value) / np.hypot(it.value_stderr, exact.value_stderr)
        out[name] = dict(exact=_sol(exact), iterative=_sol(it), z_J=float(z),
                         z_u=((it.u - exact.u) / np.hypot(it.u_stderr, exact.u_stderr)).tolist())
    return out


def strong() -> dict:
    game, x0 = examples.strong_adversary(), np.asarray(examples.START["strong-adversary"])
    grid = {N: float(pde.solve_hji(game, [(-1, 1)], (N,), time_steps=(N - 1) // 2).value(x0)) for N in (81, 161, 321)}
    runs = {}
    for label, settings in [("default", sp.Iterative()), ("paths=200000", sp.Iterative(paths=200_000))]:
        for seed in (0, 1, 2):
            s = sp.solve(game, x0, samples=100_000, seed=seed, method=settings)
            runs[f"{label} seed={seed}"] = dict(_sol(s), rel_error=s.value / STRONG_J - 1)
    return dict(x=x0.tolist(), closed_form=STRONG_J, grid_be={str(k): v for k, v in grid.items()}, runs=runs)


def layers() -> dict:
    """The strong adversary without the boundary-layer features, and with the tail form of before the Heun
    step, against the defaults (``strong``)."""
    game, x0 = examples.strong_adversary(), np.asarray(examples.START["strong-adversary"])
    runs = {}
    for label, settings in [("layers=()", sp.Iterative(layers=())),
                            ("layers=(), picard_tail=None", sp.Iterative(layers=(), picard_tail=None))]:
        for seed in (0, 1, 2):
            s = sp.solve(game, x0, samples=100_000, seed=seed, method=settings)
            runs[f"{label} seed={seed}"] = dict(_sol(s), rel_error=s.value / STRONG_J - 1)
    return dict(x=x0.tolist(), closed_form=STRONG_J, runs=runs)


def closed_loop() -> dict:
    game, x0 = examples.strong_adversary(), np.asarray(examples.START["strong-adversary"])
    h = pde.solve_hji(game, [(-1, 1)], (161,), time_steps=80, scheme="tr-bdf2")
    grid_p = float(pde.failure_probability(game, [(-1, 1)], (161,), policy=h.policy, time_steps=80)(x0))
    t = time.perf_counter()
    r = sp.simulate(game, x0, runs=400, samples=1_000, seed=0, method="iterative", run=sp.RunOptions(progress=False))
    return dict(x=x0.tolist(), grid_p_fail=grid_p, runs=r.runs, samples=1_000, p_fail=r.failure_probability,
                ci95=list(r.ci), binomial_se=float(np.sqrt(grid_p * (1 - grid_p) / r.runs)),
                seconds=time.perf_counter() - t)


#: the settings under which the cross-axes iteration converges (docs/iterative.md, "Cross-axes")
CROSS = dict(paths=30_000, max_iterations=20, tol=0.05, anderson=2, damping=0.5, picard_tail=0.05, layers=())


def _cross_grid(game):
    return pde.solve_hji(game, [(-1, 1)] * 2, (65, 65), time_steps=32, scheme="tr-bdf2")


def cross_axes() -> dict:
    game = examples.cross_axes()
    h = _cross_grid(game)
    fine = pde.solve_hji(game, [(-1, 1)] * 2, (129, 129), time_steps=64, scheme="tr-bdf2")
    out = {}
    for x in [examples.START["cross-axes"], (0.5, -0.4), (0.0, 0.6)]:
        x = np.asarray(x)
        s = sp.solve(game, x, samples=50_000, seed=0, method=sp.Iterative(**CROSS, replicas=4))
        out[str(x.tolist())] = dict(iterative=_sol(s), values=[hh["value"] for hh in s.history], replicas=s.replicas,
                                    grid_J=float(h.value(x)), grid_u=np.asarray(h.controls(x)[0]).tolist(),
                                    fine_grid_J=float(fine.value(x)), fine_grid_u=np.asarray(fine.controls(x)[0]).tolist())
    return dict(settings=f"Iterative(**{CROSS}, replicas=4), samples=50000; grids 65x65 (32 steps) and 129x129 (64 steps), "
                         "tr-bdf2", states=out)


def cross_closed_loop() -> dict:
    game, x0 = examples.cross_axes(), np.asarray(examples.START["cross-axes"])
    h = _cross_grid(game)
    grid_p = float(pde.failure_probability(game, [(-1, 1)] * 2, (65, 65), policy=h.policy, time_steps=32)(x0))
    t = time.perf_counter()
    r = sp.simulate(game, x0, runs=300, samples=2_000, seed=0, method=sp.Iterative(**CROSS), run=sp.RunOptions(progress=False))
    return dict(x=x0.tolist(), grid_p_fail=grid_p, runs=r.runs, samples=2_000, p_fail=r.failure_probability,
                ci95=list(r.ci), binomial_se=float(np.sqrt(grid_p * (1 - grid_p) / r.runs)),
                converged=r.extra["iterative"]["converged"], seconds=time.perf_counter() - t)


def replicas() -> dict:
    """Standard errors from independent replicas of the whole iteration (they include the fit's noise)."""
    out = {}
    game, x0 = examples.strong_adversary(), np.asarray(examples.START["strong-adversary"])
    for seed in (0, 1):
        s = sp.solve(game, x0, samples=100_000, seed=seed, method=sp.Iterative(replicas=5))
        out[f"strong-adversary seed={seed}"] = dict(_sol(s), reference=STRONG_J, z=(s.value - STRONG_J) / s.value_stderr,
                                                    replicas=s.replicas)
    game, x = examples.cross_axes(), np.asarray((0.5, -0.4))
    fine = pde.solve_hji(game, [(-1, 1)] * 2, (129, 129), time_steps=64, scheme="tr-bdf2")
    s = sp.solve(game, x, samples=50_000, seed=0, method=sp.Iterative(**CROSS, replicas=4))
    ref = float(fine.value(x))
    out["cross-axes (0.5, -0.4)"] = dict(_sol(s), reference=ref, z=(s.value - ref) / s.value_stderr, replicas=s.replicas)
    return dict(settings="strong: Iterative(replicas=5), samples=100000; cross-axes: Iterative(**CROSS, replicas=4), "
                         "samples=50000, reference the 129x129 grid", cases=out)


def cost() -> dict:
    cases = [("strong-adversary (n=1)", examples.strong_adversary(), examples.START["strong-adversary"]),
             ("cross-axes (n=2)", examples.cross_axes(), examples.START["cross-axes"]),
             ("double integrator, position noise (n=4)", examples.double_integrator(position_noise=0.1),
              examples.START["double-integrator"])]
    out = {}
    for name, game, x in cases:
        s = sp.solve(game, np.asarray(x), samples=10_000, seed=0, method=sp.Iterative(paths=20_000, max_iterations=10))
        out[name] = dict(n=game.n, steps=game.steps, features=s.iteration["features"], iterations=s.iterations,
                         converged=s.converged, seconds_per_iteration=[h["seconds"] for h in s.history],
                         median_seconds_per_iteration=float(np.median([h["seconds"] for h in s.history[1:]])),
                         seconds_total=s.seconds, J=s.value, residuals=s.residuals)
    return dict(settings="Iterative(paths=20000, max_iterations=10), samples=10000", cases=out)


CLAIMS = dict(assumption1=assumption1, strong=strong, layers=layers, closed_loop=closed_loop, cross_axes=cross_axes,
              cross_closed_loop=cross_closed_loop, replicas=replicas, cost=cost)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", choices=sorted(CLAIMS), help="claims to measure (default: all)")
    args = ap.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    warnings.simplefilter("ignore", RuntimeWarning)
    for name in args.only or CLAIMS:
        t = time.perf_counter()
        data = dict(claim=name, cpu=cpu(), command=f"python scripts/iterative_results.py --only {name}",
                    **CLAIMS[name](), wall_seconds=None)
        data["wall_seconds"] = time.perf_counter() - t
        (OUT / f"{name}.json").write_text(json.dumps(data, indent=1, default=float))
        print(f"{name}: {data['wall_seconds']:.0f} s", flush=True)


if __name__ == "__main__":
    main()
