"""Decisions in time (issue 26): decision periods, adaptive decisions, off-grid estimates, the
Rao–Blackwellised failure estimate and the per-step Controller.

References are independent of the closed loop: the interval game's closed form and the
sampled-data chain of :func:`saddlepath.pde.held_failure_probability` (exact Brownian kernels, no
Monte Carlo).  Tolerances are binomial (3 standard errors of the played failure probability plus
the chain's own error estimate) or the estimator's standard errors."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import saddlepath as sp
from saddlepath import pde
from saddlepath._engine import random as sprandom
from saddlepath._estimate.estimator import get_estimator
from saddlepath.examples.interval import (
    interval,
    interval_failure_probability,
    interval_params,
    interval_saddle_drift,
    interval_xi,
)
from saddlepath.game import Game


class ExactSaddle(sp.policies.Policy):
    """The interval game's exact saddle closed-loop drift ``σ²∂_x log ξ`` as the agent's control (the
    adversary plays none): no Monte Carlo in the decisions.  The closed form by images, in JAX (checked
    against the library's closed form below)."""

    name = "exact-saddle"

    def __init__(self, game: Game):
        self.p = interval_params(game)

    def control(self, x, t, res, player):
        p = self.p
        L, y, s = p.hi - p.lo, x[:, 0] - p.lo, p.sigma * jnp.sqrt(jnp.maximum(p.T - t, 1e-12))
        m = jnp.arange(-8, 9)[None, :]
        cdf, pdf = jax.scipy.stats.norm.cdf, jax.scipy.stats.norm.pdf
        S = jnp.sum((-1.0) ** m * (cdf((m * L + y[:, None]) / s) - cdf((m * L - y[:, None]) / s)), axis=1)
        dS = jnp.sum((-1.0) ** m * (pdf((m * L + y[:, None]) / s) + pdf((m * L - y[:, None]) / s)), axis=1) / s
        return (p.sigma**2 * (1 - p.q) * dS / (p.q + (1 - p.q) * S))[:, None].astype(x.dtype)


RUNS = 2000


@pytest.fixture(scope="module")
def game():
    return interval()


@pytest.fixture(scope="module")
def held(game):
    """The fixed loop holding the exact saddle drift over Δ: 2000 runs (no estimator: a few seconds)."""
    return sp.simulate(game, [0.0], runs=RUNS, samples=2, seed=11, agent=ExactSaddle(game), adversary="none",
                       run=sp.RunOptions(progress=False))


def _binomial_close(ro, p_ref: float, err: float = 0.0, z: float = 3.0) -> bool:
    se = np.sqrt(p_ref * (1 - p_ref) / ro.runs)
    return abs(ro.failure_probability - p_ref) <= z * se + err


def test_the_jax_drift_is_the_closed_form(game):
    xs = np.linspace(-0.999, 0.999, 41)
    for t in (0.0, 0.5, 0.99):
        mine = np.asarray(ExactSaddle(game).control(jnp.asarray(xs[:, None], jnp.float32), jnp.float32(t), None, None))
        np.testing.assert_allclose(mine[:, 0], interval_saddle_drift(game, xs, t), rtol=2e-4, atol=1e-4)


def test_the_held_saddle_loop_matches_the_sampled_data_chain(game, held):
    """The fixed loop holding the exact drift over Δ = dt fails as the chain predicts (measured 0.069),
    far above the continuous-time saddle point's P* (about 1e-5)."""
    ref = pde.held_failure_probability(game, 0.0, game.dt, "saddle")
    assert _binomial_close(held, ref.probability, ref.error), (held.failure_probability, ref.probability)
    assert held.failure_probability > 1000 * interval_failure_probability(game, 0.0, 0.0)


def test_a_decision_period_of_two_steps_matches_the_chain(game):
    ro = sp.simulate(game, [0.0], runs=RUNS, samples=2, seed=12, agent=ExactSaddle(game), adversary="none",
                     decision_period=2 * game.dt, run=sp.RunOptions(progress=False))
    ref = pde.held_failure_probability(game, 0.0, 2 * game.dt, "saddle")
    assert np.all(ro.decisions <= game.steps // 2)
    assert _binomial_close(ro, ref.probability, ref.error), (ro.failure_probability, ref.probability)


def test_adaptive_decisions_fail_at_least_three_times_less(game, held):
    """Deciding again within a step where holding risks an exit, down to Δ/64: at least 3× fewer failures
    than the fixed loop (2000 runs each, the same Brownian paths; measured 38 against 154), at a few extra
    decisions per run.  (The first default, 4 halvings with floor Δ/16, gave 57: the exact drift is singular at the wall.)"""
    ro = sp.simulate(game, [0.0], runs=RUNS, samples=2, seed=11, agent=ExactSaddle(game), adversary="none",
                     decisions=sp.AdaptiveDecisions(levels=6), run=sp.RunOptions(progress=False))
    fixed, adaptive = int(np.sum(held.failed)), int(np.sum(ro.failed))
    assert 3 * adaptive < fixed, (adaptive, fixed)
    assert ro.decisions.mean() > held.decisions.mean()
    assert ro.extra["decisions"] == "adaptive" and held.extra["decisions"] == "fixed"


def test_the_rao_blackwellised_estimate_agrees_with_the_played_one(held):
    """Unbiased for a flat boundary: within the combined standard errors of the two estimates, and
    with a standard error no larger than the binomial one."""
    p, rb, se_rb = held.failure_probability, held.rb_failure_probability, held.rb_stderr
    se_p = np.sqrt(p * (1 - p) / held.runs)
    assert abs(p - rb) <= 3 * np.hypot(se_p, se_rb), (p, rb, se_p, se_rb)
    assert se_rb <= se_p
    assert held.leak_share > 0.9  # the held loop's failures come through held periods' leaks


def test_estimates_between_grid_points(game):
    """solve at a time between grid points: the paths start there and reach T; ξ against the closed
    form within 4 standard errors, at a state where ξ is far from both of its limits."""
    x, t = 0.9, 0.655  # between the grid points 0.65 and 0.66
    sol = sp.solve(game, [x], t=t, samples=40_000, seed=3, proposal=None, time_step=False)
    assert sol.t == pytest.approx(t)
    ref = float(interval_xi(game, x, t))
    assert abs(sol.xi - ref) <= 4 * sol.xi_stderr, (sol.xi, ref, sol.xi_stderr)
    on_grid = sp.solve(game, [x], t=0.65, samples=40_000, seed=3, proposal=None, time_step=False)
    assert sol.xi != on_grid.xi


def test_the_controller_decides_as_simulate_does(game):
    """A Controller's first decision is run 0's first decision of simulate (same seed and noise), and
    a call between decisions returns the held control."""
    pe = sp.examples.pursuit_evasion(T=0.3)
    ctrl = sp.Controller(pe, samples=300, proposal=None, seed=4)
    ctrl.reset([0.3, 0.3])
    u = ctrl([0.3, 0.3], 0.0)
    est = get_estimator(pe, 1, 300, sp.EngineOptions())
    key = sprandom.seed_key(4, sprandom.Stream.CLOSED_LOOP_ESTIMATE, 0)
    res = est(np.asarray([[0.3, 0.3]], np.float32), 0, np.zeros(1, np.uint32), np.ones(1, bool), key).host()
    np.testing.assert_allclose(u, res.u[0], rtol=1e-6)
    np.testing.assert_allclose(ctrl.last.v, res.v[0], rtol=1e-6)
    assert ctrl.last.hold == pytest.approx(pe.dt) and ctrl.last.ess == pytest.approx(float(res.ess[0]))
    assert 0.0 <= ctrl.last.hold_exit_probability < 1.0
    with pytest.warns(DeprecationWarning, match="hold_exit_probability"):
        assert ctrl.last.risk == ctrl.last.hold_exit_probability  # the old name
    np.testing.assert_array_equal(ctrl([0.31, 0.3], 0.5 * pe.dt), u)  # held: no new decision yet
    with pytest.raises(RuntimeError, match="reset"):
        sp.Controller(pe, samples=300)([0.3, 0.3], 0.0)


def test_decision_arguments_are_checked(game):
    with pytest.raises(ValueError, match="multiple of the game's dt"):
        sp.simulate(game, [0.0], runs=1, samples=2, agent="none", decision_period=0.015, run=sp.RunOptions(progress=False))
    with pytest.raises(ValueError, match="decisions must be"):
        sp.simulate(game, [0.0], runs=1, samples=2, agent="none", decisions="sometimes", run=sp.RunOptions(progress=False))
    with pytest.raises(ValueError, match="tolerance"):
        sp.AdaptiveDecisions(tolerance=2.0)
