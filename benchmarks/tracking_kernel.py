"""The engine's cost per path-step: plain, open-loop proposal and tracking proposal, in one process.

    .venv/bin/python benchmarks/tracking_kernel.py [--runs 100] [--samples 300] [--repeats 9] [--out FILE]

The unicycle's dynamics in a safe set no path leaves (a box of half-width 100), so every path runs
all ``N`` steps: one decision of ``--runs`` runs × ``--samples`` paths each, timed (median of
``--repeats``, the three estimators interleaved round by round, compilation excluded) with the plain
estimator, an open-loop proposal (random per-run drift tables) and a tracking proposal (random
per-run tables of drifts, gains and nominal states).  Prints one JSON document: seconds per
decision, wall nanoseconds per path-step and the ratio against the plain estimator.
"""

from __future__ import annotations

# isort: off
import saddlepath as sp  # first: it gives XLA one host device per CPU core before JAX loads
# isort: on

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from saddlepath._engine.options import EngineOptions
from saddlepath._engine.paths import tracking_width
from saddlepath._estimate.estimator import Estimator
from saddlepath.examples.unicycle import unicycle
from saddlepath.sets import Box

sys.path.insert(0, str(Path(__file__).parent))
from _common import cpu_model  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--samples", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    u = unicycle(gamma2=3.0, eta=1.0)
    game = sp.Game(safe_set=Box((-100.0, -100.0), (100.0, 100.0), dims=(0, 1)), f=u.f, G_u=u.G_u, G_v=u.G_v,
                   Sigma=u.Sigma, R_u=u.R_u, R_v=u.R_v, V=u.V, psi=u.psi, eta=1.0, T=u.T, dt=u.dt, name="open unicycle")
    R, S, N = a.runs, a.samples, game.steps
    x = np.tile(np.array([-0.4, -0.4, 0.0, 0.0], np.float32), (R, 1))
    ids, active = np.arange(R, dtype=np.uint32), np.ones(R, bool)
    rng = np.random.default_rng(0)
    table = np.zeros((R, N, tracking_width(game)), np.float32)
    table[..., :2] = rng.normal(0, 0.3, (R, N, 2))
    table[..., 2:10] = rng.normal(0, 1.0, (R, N, 8))
    table[..., 10:] = x[0]
    opts = EngineOptions()
    cases = {"plain": (Estimator(game, R, S, opts), None),
             "open_loop": (Estimator(game, R, S, opts, proposal=True, defensive=0.1), jnp.asarray(table[..., :2])),
             "tracking": (Estimator(game, R, S, opts, proposal=True, tracking=True, defensive=0.1), jnp.asarray(table))}
    for est, alpha in cases.values():
        jax.block_until_ready(est(x, 0, ids, active, 1, alpha))
    times = {name: [] for name in cases}
    for r in range(a.repeats):
        for name, (est, alpha) in cases.items():
            t = time.perf_counter()
            jax.block_until_ready(est(x, 0, ids, active, 2 + r, alpha))
            times[name].append(time.perf_counter() - t)
    med = {name: float(np.median(ts)) for name, ts in times.items()}
    out = dict(benchmark="tracking_kernel", cpu=cpu_model(), devices=len(jax.devices()), jax=jax.__version__,
               runs=R, samples=S, steps=N, repeats=a.repeats,
               cases={name: dict(median_seconds=med[name], ns_per_path_step=med[name] / (R * S * N) * 1e9,
                                 ratio_to_plain=med[name] / med["plain"], seconds=times[name]) for name in cases})
    text = json.dumps(out, indent=2)
    print(text)
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
