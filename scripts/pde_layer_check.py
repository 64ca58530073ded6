"""The measurement behind the PDE's boundary-layer check: how ``pde.failure_probability(policy="saddle")``
converges (or not) on the interval game against its closed form, next to the wall Péclet number.

    .venv/bin/python scripts/pde_layer_check.py [--out FILE]

For ``η/λ`` in 1, 3, 6, 12 and grids ``h = 0.1 … 0.0016`` on ``(−1.1, 1.1)`` (``T = 1``, 100 time
steps): the wall Péclet number ``h |∂_n log ξ|`` at ``t0`` (``info["resolution"]["peclet"]``), the
Kolmogorov failure probability at ``x = 0`` and its relative error against ``P* = q(1 − S)/ξ``,
and the relative error of the identity ``P* = ζ/ξ`` (``FailureProbability.saddle_reference``) on the
same grid; one column with 4x the time steps.  Then pursuit–evasion (``T = 1``) at the grids of
tests/test_pde.py: the Péclet number and the Kolmogorov probability against ``ζ/ξ`` at the test
states.  Prints JSON (and writes it to ``--out``).
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

# isort: off
import saddlepath as sp  # noqa: F401,E402  (before jax)
# isort: on
import numpy as np  # noqa: E402
from _report import timed_report  # noqa: E402

from saddlepath import pde  # noqa: E402
from saddlepath.examples import interval, pursuit_evasion  # noqa: E402
from saddlepath.examples.interval import interval_failure_probability  # noqa: E402

BOUNDS = [(-1.1, 1.1)]
NODES = (23, 45, 89, 177, 353, 705, 1409)
PE_STATES = np.array([[0.3, 0.3], [0.2, -0.1], [-0.4, 0.1]])


def _quiet(fn, *args, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return fn(*args, **kw)


def interval_rows(ratio: float) -> list[dict]:
    """One row per grid for ``η/λ = ratio`` (``σ = 1``, ``γ² = 2``: ``η = 2 ratio``)."""
    game = interval(eta=2.0 * ratio)
    p_star = float(interval_failure_probability(game, 0.0))
    rows = []
    for N in NODES:
        fp = _quiet(pde.failure_probability, game, BOUNDS, (N,))
        fp4 = _quiet(pde.failure_probability, game, BOUNDS, (N,), time_steps=4 * game.steps)
        p, p4 = float(_quiet(fp.probability, [0.0])), float(_quiet(fp4.probability, [0.0]))
        res = fp.info["resolution"]
        rows.append(dict(eta_over_lambda=ratio, h=res["h"][0], peclet=res["peclet"], p_kolmogorov=p,
                         relative_error=p / p_star - 1, relative_error_4x_steps=p4 / p_star - 1,
                         identity_relative_error=float(fp.saddle_reference([0.0])) / p_star - 1, p_star=p_star))
    return rows


def pe_rows() -> list[dict]:
    """Pursuit–evasion, ``T = 1``, box ``±1.5``: the grids of tests/test_pde.py and one coarser."""
    game = pursuit_evasion(T=1.0)
    rows = []
    for N in (31, 61, 121):
        fp = _quiet(pde.failure_probability, game, [(-1.5, 1.5)] * 2, (N, N))
        p, ref = _quiet(fp.probability, PE_STATES), fp.saddle_reference(PE_STATES)
        res = fp.info["resolution"]
        rows.append(dict(h=res["h"][0], peclet=res["peclet"], p_kolmogorov=np.asarray(p).tolist(),
                         p_identity=np.asarray(ref).tolist(), max_relative_difference=float(np.max(np.abs(p / ref - 1)))))
    return rows


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    return timed_report(lambda: dict(interval=[row for ratio in (1, 3, 6, 12) for row in interval_rows(ratio)],
                                     pursuit_evasion=pe_rows()), a.out)


if __name__ == "__main__":
    main()
