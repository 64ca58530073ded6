"""η sweep on pursuit–evasion (issue 29): one compilation for every η, the time and the memory.

    .venv/bin/python benchmarks/eta_sweep.py [--values 100] [--samples 2000] [--out DIR]

Solves ``pursuit_evasion().replace(eta=η)`` at the start state for ``--values`` η in [0.05, 2]
(2000 samples each), and prints one JSON document: the estimator compilations during the sweep
(``saddlepath._estimate.estimator.trace_count``), the total and median time per η, and the resident
memory before the sweep (after one warm-up solve), after it, and its peak, with the CPU model.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

import saddlepath as sp  # noqa: I001  (before jax: one host device per core)
from saddlepath._estimate.estimator import trace_count

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import cpu_model, report, rss_mb  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--values", type=int, default=100)
    ap.add_argument("--samples", type=int, default=2000)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    base = sp.examples.pursuit_evasion()
    x0 = sp.examples.START["pursuit-evasion"]
    t = time.perf_counter()
    sp.solve(base, x0, samples=a.samples, seed=0, proposal=None)  # warm-up: the one compilation
    warmup = time.perf_counter() - t
    rss0, _ = rss_mb()
    traces0 = trace_count()
    times, p_fail = [], []
    t_all = time.perf_counter()
    for i, eta in enumerate(np.linspace(0.05, 2.0, a.values)):
        t = time.perf_counter()
        sol = sp.solve(base.replace(eta=float(eta)), x0, samples=a.samples, seed=i, proposal=None)
        times.append(time.perf_counter() - t)
        p_fail.append(sol.failure_probability)
    total = time.perf_counter() - t_all
    rss1, peak = rss_mb()
    out = dict(cpu=cpu_model(), values=a.values, samples=a.samples, warmup_seconds=warmup,
               compilations_during_sweep=trace_count() - traces0, total_seconds=total,
               median_seconds_per_eta=statistics.median(times), max_seconds_per_eta=max(times),
               rss_mb_before=round(rss0, 1), rss_mb_after=round(rss1, 1), rss_mb_peak=round(peak, 1),
               p_fail_first_last=[p_fail[0], p_fail[-1]], caches=sp.cache_info())
    report(out, a.out, "eta_sweep.json")


if __name__ == "__main__":
    main()
