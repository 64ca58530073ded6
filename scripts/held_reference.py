"""The held-decision reference of the interval game: failure probabilities of loops that decide every Δ_d.

    .venv/bin/python scripts/held_reference.py [--dt 0.01] [--multiples 1,2,4,8,16,32] [--nodes 200] [--out FILE]

For each decision period ``Δ_d = dt · k`` (``k`` in ``--multiples``) the failure probability before
``T`` from the start ``x = 0`` of the loop that holds, over each period,

* (a) the exact saddle drift ``σ² ∂_x log ξ(x_k, t_k)`` (``held_saddle``), and
* (b) the path-integral ``u* + v*`` in its infinite-sample limit, ``σ m/√h`` with the estimator's
  own Euler step ``h = dt`` (``held_reweighted``),

by the transition-kernel chain of :func:`saddlepath.pde.held_failure_probability` (with its
``nodes``/``2·nodes`` error estimate), next to the saddle point's own ``P*`` (closed form).  Prints
the table as JSON (and writes it to ``--out`` if given).  ``--dt`` builds the game with another time
step (the periods are multiples of it, and (b) uses it as ``h``).
"""

from __future__ import annotations

import argparse
import platform
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

# isort: off
import saddlepath as sp  # noqa: F401,E402  (before jax: one host device per core)
# isort: on
from _report import timed_report  # noqa: E402

from saddlepath import pde  # noqa: E402
from saddlepath.examples.interval import interval, interval_failure_probability  # noqa: E402


def _cpu() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=False).stdout
        return next(line.split(":", 1)[1].strip() for line in out.splitlines() if line.startswith("Model name"))
    except (OSError, StopIteration):
        return platform.processor() or "unknown"


def table(dt: float = 0.01, multiples=(1, 2, 4, 8, 16, 32), nodes: int = 200, x: float = 0.0) -> dict:
    """The rows ``(Δ_d, held (a), held (b), P*)`` with the chain's error estimates and timings."""
    game = interval(dt=dt)
    p_star = float(interval_failure_probability(game, x, game.t0))
    rows = []
    for k in multiples:
        row = dict(period=k * dt, multiple=int(k))
        for key, drift in (("held_saddle", "saddle"), ("held_reweighted", "reweighted")):
            r = pde.held_failure_probability(game, x, k * dt, drift, nodes=nodes)
            row[key], row[key + "_error"], row[key + "_seconds"] = r.probability, r.error, round(r.seconds, 2)
        row["p_star"] = p_star
        rows.append(row)
        print(f"  Δ_d = {k * dt:.4g}: held (a) {row['held_saddle']:.5f}, held (b) {row['held_reweighted']:.5f}, "
              f"P* {p_star:.3g}", flush=True)
    return dict(game=dict(game.params, lam=game.lam, eta_over_lambda=game.eta / game.lam), x=x, nodes=nodes,
                rows=rows, cpu=_cpu())


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dt", type=float, default=0.01)
    ap.add_argument("--multiples", default="1,2,4,8,16,32")
    ap.add_argument("--nodes", type=int, default=200)
    ap.add_argument("--x", type=float, default=0.0)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    return timed_report(lambda: table(a.dt, tuple(int(k) for k in a.multiples.split(",")), a.nodes, a.x), a.out)


if __name__ == "__main__":
    main()
