"""A long process (issue 29): 500 solves and simulates over 50 games and η values, with bounded memory.

Marked slow (``pytest -m slow tests/test_soak.py``, about five minutes on two cores).  Ten safe-set
geometries (ten game structures, more than the estimator cache holds, so kernels are evicted and
compiled again) times five η (which compile nothing); each game is solved and played five times.
Resident memory may grow while the caches fill; after that it must stay flat: its growth over the
second half of the process is bounded, and so is the number of memory mappings (each XLA
executable holds a few; the kernel's ``vm.max_map_count`` caps a process at 65530)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import saddlepath as sp

pytestmark = pytest.mark.slow


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _maps() -> int:
    return len(Path("/proc/self/maps").read_text().splitlines())


def test_500_solves_and_simulates_keep_memory_bounded():
    games = [sp.examples.pursuit_evasion(rho=0.08 + 0.005 * i, eta=eta, T=0.3)
             for i in range(10) for eta in (0.1, 0.2, 0.4, 0.8, 1.6)]
    x0 = [0.3, 0.3]
    rss, maps = [], []
    for rep in range(5):
        for i, game in enumerate(games):
            sol = sp.solve(game, x0, samples=1000, seed=rep * 100 + i, proposal=None, time_step=False)
            assert np.isfinite(sol.log_xi)
            ro = sp.simulate(game, x0, runs=2, samples=100, seed=rep, proposal=None, run=sp.RunOptions(progress=False))
            assert ro.runs == 2
        rss.append(_rss_mb())
        maps.append(_maps())
    print("RSS (MB) after each round of 100 operations:", [round(r) for r in rss], "mappings:", maps)
    assert rss[-1] - rss[1] < 250, rss  # flat once the caches are full (measured: see docs/benchmarks.md)
    assert maps[-1] - maps[1] < 2000, maps
    assert maps[-1] < 30_000, maps
