"""The authors' double-integrator pursuit–evasion game (``saddlepath.examples.double_integrator``):
λ, the registry's entries, and standard errors that are honest for nearly uniform weights
(``η/λ ≈ 10⁻³``: before issue 19 it printed ``xi = 0.999912 ± 0`` and an ESS above the samples)."""

from __future__ import annotations

import json

import numpy as np
import pytest

import saddlepath as sp
from saddlepath import examples
from saddlepath.cli import main

SAMPLES = 100_000
SEEDS = range(20)
X0 = (0.3, 0.3, 0.0, 0.0)


@pytest.fixture(scope="module")
def game():
    return examples.double_integrator()


@pytest.fixture(scope="module")
def solutions(game):
    return [sp.solve(game, X0, samples=SAMPLES, seed=s, proposal=None, time_step=False) for s in SEEDS]


def test_the_game(game):
    assert game.lam == pytest.approx(1.0 * 1.1 / (1.1 - 1.0), rel=1e-12)  # σ² r_v²/(r_v² − 1) = 11
    assert (game.n, game.m, game.l, game.k, game.steps) == (4, 2, 2, 2, 300)
    assert game.eta == 0.01 and game.T == 3.0 and game.dt == 0.01
    assert game.safe_set.contains(np.array(X0)) and not game.safe_set.contains(np.array([0.05, 0.0, 9.0, 9.0]))
    assert examples.START["double-integrator"] == X0
    assert examples.get("double_integrator").factory is examples.double_integrator


def test_stderr_matches_the_seed_to_seed_spread(solutions):
    """``xi_stderr`` within a factor 1.5 of the standard deviation of ``xi`` over 20 seeds.

    The sample standard deviation of 20 values has a relative error of about 1/√(2·19) ≈ 16 %, so
    a factor 1.5 is about 3 of its standard errors (≈ 0.89 here).  ``xi`` is float32: its logarithm
    is resolved to about 1e-6 (one ulp of log Σw ≈ 11.5), close to the stderr (8.5e-7), which
    adds about 5 % to the spread."""
    xi = np.array([s.xi for s in solutions])
    se = np.array([s.xi_stderr for s in solutions])
    sd = xi.std(ddof=1)
    assert np.all(se > 0) and sd > 0
    assert 1 / 1.5 < se.mean() / sd < 1.5, (se.mean(), sd)
    # J = −λ log ξ: its stderr is λ times ξ's relative one, also nonzero
    assert all(s.value_stderr > 0 for s in solutions)
    assert np.mean([s.value_stderr for s in solutions]) == pytest.approx(11.0 * se.mean() / xi.mean(), rel=1e-3)


def test_ess_never_above_the_samples(solutions):
    ess = np.array([s.ess for s in solutions])
    assert np.all(ess <= SAMPLES) and np.all(ess > 0.999 * SAMPLES)  # nearly uniform weights
    assert not any(s.degenerate for s in solutions)


def test_cli_entries(tmp_path, capsys):
    assert main(["solve", "double-integrator", "--samples", "1000", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["x"] == list(X0) and d["samples"] == 1000 and d["exit_fraction"] > 0 and d["xi_stderr"] > 0 and d["ess"] <= 1000
    fig = tmp_path / "runs.png"
    assert main(["simulate", "double-integrator", "--runs", "2", "--samples", "256", "--set", "T=0.2",
                 "--no-progress", "--json", "--figure", str(fig)]) == 0
    assert json.loads(capsys.readouterr().out)["runs"] == 2 and fig.stat().st_size > 1000
