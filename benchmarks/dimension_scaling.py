"""Cost and accuracy per dimension on the decoupled game (issue 37): ``N`` coordinates at fixed samples.

    python benchmarks/dimension_scaling.py [--dims 1 2 4 8 16 32 64] [--samples 10000] [--seeds 0 1 2]
                                           [--default-max-dim 16] [--out docs/results/high-dimensions/scaling.json]

For each ``N``: the game :func:`saddlepath.examples.decoupled.decoupled` at ``x_i = 0.3 cos i``, its exact
product reference, then ``solve`` with plain sampling (``proposal=None``) and with the defaults, each at
``--samples`` and every seed.  Reported per ``N`` and sampler: the first call (compilation included, in
this process), the median warm call, sample-steps per second of the warm call (the paths the call drew,
check batches included, times the steps), ESS, Pareto k̂, the verdict, and J's and u*'s errors against the
reference in the estimate's own standard errors; the process's resident memory after each ``N``.  The
defaults are timed up to ``--default-max-dim``: above about 20 coordinates plain weights fall below half
an ESS share and the defaults plan a proposal, whose compilation in many dimensions is not yet cut (issue 37).
The JSON is written after every ``N``.

``--auto-tolerance TOL`` adds a column: ``solve(..., samples="auto", tolerance=TOL)`` with the defaults
(up to ``--default-max-dim``) and with ``proposal=None`` (every ``N``, at most ``--auto-max-samples``
paths): the estimate's paths, all paths of the estimate and its checks (``auto_paths``), the verdict,
why it stopped, and the errors against the reference.  ``--no-fixed`` skips the fixed-sample columns
(to add the auto column on its own).
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

import saddlepath as sp  # noqa: I001  (before jax: one host device per core)
from saddlepath.examples.decoupled import decoupled, product_reference

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import cpu_model, report, rss_mb  # noqa: E402


def paths_drawn(sol) -> int:
    """Paths a solve drew: its estimate's, its checks' and its time-step check's (``diagnostics``)."""
    d = sol.diagnostics
    drawn = int(d.get("samples", sol.samples))
    drawn += sum(int(c.get("samples", 0)) for c in d.get("agreement", {}).get("checks", []))
    drawn += int(d.get("time_step", {}).get("samples", 0)) * 2  # the same paths at twice the steps
    return drawn


def one(game, x, ref, samples: int, seed: int, kwargs: dict) -> dict:
    t = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sol = sp.solve(game, x, samples=samples, seed=seed, **kwargs)
    seconds = time.perf_counter() - t
    z_u = (sol.u - ref.u) / sol.u_stderr
    return dict(seed=seed, seconds=round(seconds, 3), reliable=sol.reliable, sampler=sol.diagnostics.get("sampler"),
                J=float(sol.value), J_stderr=float(sol.value_stderr), z_J=round(float((sol.value - ref.J) / sol.value_stderr), 2),
                max_abs_z_u=round(float(np.max(np.abs(z_u))), 2), ess=round(float(sol.ess)),
                pareto_k=round(float(sol.diagnostics.get("tail", {}).get("pareto_k", np.nan)), 3),
                paths_drawn=paths_drawn(sol), steps=int(game.steps), samples=int(sol.samples),
                stop=sol.diagnostics.get("samples_auto", {}).get("stopped"),
                auto_paths=sol.diagnostics.get("samples_auto", {}).get("paths"))


def sampler_row(game, x, ref, samples: int, seeds: list[int], kwargs: dict) -> dict:
    first = one(game, x, ref, samples, seeds[0], kwargs)  # compiles (in this process)
    runs = [one(game, x, ref, samples, s, kwargs) for s in seeds]
    warm = float(np.median([r["seconds"] for r in runs]))
    steps = np.median([r["paths_drawn"] * r["steps"] for r in runs])
    return dict(first_call_seconds=first["seconds"], warm_seconds=round(warm, 3),
                sample_steps_per_second=float(f"{steps / warm:.3g}"), runs=runs,
                reliable=sum(bool(r["reliable"]) for r in runs),
                within_4se=sum(abs(r["z_J"]) < 4 and r["max_abs_z_u"] < 4 for r in runs))


def auto_row(game, x, ref, tolerance: float, max_samples: int, seeds: list[int], kwargs: dict) -> dict:
    """``samples="auto"`` per seed: the estimate's paths, all paths drawn, the verdict and the stop."""
    runs = []
    for s in seeds:
        r = one(game, x, ref, "auto", s, dict(tolerance=tolerance, max_samples=max_samples, **kwargs))
        runs.append(r)
    return dict(tolerance=tolerance, max_samples=max_samples, runs=runs,
                median_samples=float(np.median([r["samples"] for r in runs])),
                median_auto_paths=float(np.median([r["auto_paths"] for r in runs])),
                median_seconds=float(np.median([r["seconds"] for r in runs])),
                reliable=sum(bool(r["reliable"]) for r in runs),
                within_4se=sum(abs(r["z_J"]) < 4 and r["max_abs_z_u"] < 4 for r in runs))


def compute(dims: list[int], samples: int, seeds: list[int], default_max_dim: int, out_path: Path | None,
            fixed: bool = True, auto_tolerance: float | None = None, auto_max_samples: int = 200_000) -> dict:
    out = dict(benchmark="dimension_scaling", cpu=cpu_model(), samples=samples, seeds=seeds,
               date=time.strftime("%Y-%m-%d"), rows=[])
    for n in dims:
        game = decoupled(n)
        x = 0.3 * np.cos(np.arange(n))
        ref = product_reference(game, x)
        row = dict(n=n, reference_J=ref.J, grid_error=ref.grid_error, exit_bound=ref.exit_bound)
        if fixed:
            row["plain"] = sampler_row(game, x, ref, samples, seeds, dict(proposal=None))
            if n <= default_max_dim:
                row["default"] = sampler_row(game, x, ref, samples, seeds, {})
        if auto_tolerance is not None:
            row["auto_plain"] = auto_row(game, x, ref, auto_tolerance, auto_max_samples, seeds, dict(proposal=None))
            if n <= default_max_dim:
                row["auto_default"] = auto_row(game, x, ref, auto_tolerance, auto_max_samples, seeds, {})
        row["rss_mb"], row["peak_rss_mb"] = (round(v) for v in rss_mb())
        out["rows"].append(row)
        print(f"N={n}: " + ", ".join(f"{k} reliable {v['reliable']}/{len(seeds)}" for k, v in row.items()
                                      if isinstance(v, dict)), file=sys.stderr, flush=True)
        if out_path is not None:  # after every N: the large ones take minutes
            report(out, out_path.parent, out_path.name)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dims", type=int, nargs="+", default=[1, 2, 4, 8, 16, 32, 64])
    ap.add_argument("--samples", type=int, default=10_000)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--default-max-dim", type=int, default=16, help="time the default solve up to this N")
    ap.add_argument("--out", type=Path, default=None, help="write the JSON here")
    ap.add_argument("--auto-tolerance", type=float, default=None, help="add samples='auto' with this tolerance on u*")
    ap.add_argument("--auto-max-samples", type=int, default=200_000, help="the auto column's budget of paths")
    ap.add_argument("--no-fixed", action="store_true", help="skip the fixed-sample columns")
    a = ap.parse_args()
    data = compute(a.dims, a.samples, a.seeds, a.default_max_dim, a.out, fixed=not a.no_fixed,
                   auto_tolerance=a.auto_tolerance, auto_max_samples=a.auto_max_samples)
    if a.out is None:
        report(data, None, "")


if __name__ == "__main__":
    main()
