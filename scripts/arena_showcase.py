"""The arena showcase's solves (issue 37, item 2): three robots, 12 states.

    python scripts/arena_showcase.py [--seeds 0 1 2 3] [--samples 10000] [--out docs/results/arena/solves.json]

1. The decoupled limit (``separation = 0``, ``η = 40 λ``) at the arena's start: plain and default ``solve``
   per seed against the exact product of 2-D axis solves (:func:`~saddlepath.examples.arena.arena_reference`),
   errors in the estimates' own standard errors.
2. The coupled game at its start: the default ``solve`` per seed (first call in this process, then warm),
   with the verdict, against one 2·10⁵-path plain estimate from other seeds (errors in combined standard
   errors), and a ``proposal=None`` solve's warm time for the ratio.

The closed loop is the command line's (docs: "Robots in an arena").
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

import saddlepath as sp
from saddlepath.examples.arena import ARENA_START, arena, arena_reference

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import timed_report  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
from _common import cpu_model  # noqa: E402


def _solve(game, samples: int, seed: int, **kw):
    t = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sol = sp.solve(game, ARENA_START, samples=samples, seed=seed, **kw)
    return sol, time.perf_counter() - t


def _row(sol, seconds: float, J: float, J_se: float, u, u_se, p=None, p_se=0.0) -> dict:
    z_u = (sol.u - u) / np.hypot(sol.u_stderr, u_se)
    row = dict(seconds=round(seconds, 2), reliable=sol.reliable, sampler=sol.diagnostics.get("sampler"),
               J=round(float(sol.value), 4), J_stderr=round(float(sol.value_stderr), 4),
               z_J=round(float((sol.value - J) / np.hypot(sol.value_stderr, J_se)), 2),
               max_abs_z_u=round(float(np.max(np.abs(z_u))), 2), ess_share=round(float(sol.ess / sol.samples), 3),
               p_fail=round(float(sol.failure_probability), 4), p_fail_stderr=round(float(sol.failure_probability_stderr), 4))
    if p is not None:
        row["z_p_fail"] = round(float((sol.failure_probability - p) / np.hypot(sol.failure_probability_stderr, p_se)), 2)
    return row


def decoupled_limit(samples: int, seeds: list[int]) -> dict:
    game = arena(separation=0.0, eta=40.0)
    ref = arena_reference(game, ARENA_START)
    out = dict(reference=dict(J=ref.J, u=ref.u.tolist(), grid_error=ref.grid_error, exit_bound=ref.exit_bound))
    for name, kw in (("plain", dict(proposal=None)), ("default", {})):
        out[name] = [_row(*_solve(game, samples, s, **kw), ref.J, 0.0, ref.u, 0.0) for s in seeds]
    return out


def coupled(samples: int, seeds: list[int]) -> dict:
    game = arena()
    sols = [_solve(game, samples, s) for s in seeds]  # the first call compiles (in this process)
    big, big_s = _solve(game, 200_000, 1000, proposal=None, time_step=False)
    ref = dict(J=big.value, J_stderr=big.value_stderr, u=big.u.tolist(), u_stderr=big.u_stderr.tolist(),
               p_fail=big.failure_probability, p_fail_stderr=big.failure_probability_stderr, seconds=round(big_s, 1))
    rows = [_row(sol, sec, big.value, big.value_stderr, big.u, big.u_stderr, big.failure_probability,
                 big.failure_probability_stderr) for sol, sec in sols]
    _solve(game, samples, 0, proposal=None)
    plain = [_solve(game, samples, s, proposal=None)[1] for s in seeds]
    warm = float(np.median([r["seconds"] for r in rows[1:]])) if len(rows) > 1 else float("nan")
    return dict(reference_plain_200k=ref, default=rows, first_call_seconds=rows[0]["seconds"],
                default_warm_median_seconds=round(warm, 2), plain_warm_median_seconds=round(float(np.median(plain)), 3),
                reliable=sum(bool(r["reliable"]) for r in rows))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    ap.add_argument("--samples", type=int, default=10_000)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    timed_report(lambda: dict(cpu=cpu_model(), samples=a.samples, seeds=a.seeds,
                              coupled=coupled(a.samples, a.seeds), decoupled_limit=decoupled_limit(a.samples, a.seeds)),
                 a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
