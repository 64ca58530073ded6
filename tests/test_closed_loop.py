"""Closed-loop games (issue 3): exact failure probabilities, the bridge, policies, batching."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import norm

import saddlepath as sp
from saddlepath._engine.options import EngineOptions
from saddlepath.policies import Policy, Scaled


def _bm_game(sigma=1.0, b=1.0, T=1.0, dt=0.1, with_adversary=False):
    """dx = u dt (+ v dt) + σ dw on the half-line x < b (so P_fail has a closed form)."""
    kw = dict(G_v=[[1.0]], R_v=4.0) if with_adversary else {}
    return sp.Game(safe_set=sp.sets.HalfSpace([1.0], b), G_u=[[1.0]], Sigma=[[sigma]], R_u=1.0, eta=1.0, T=T, dt=dt,
                   **kw)


def first_passage(x0, b, mu, sigma, tau):
    """P(max_{s<=tau} X_s >= b) for X = x0 + mu s + sigma W_s (exact)."""
    a = b - x0
    st = sigma * np.sqrt(tau)
    return norm.cdf((-a + mu * tau) / st) + np.exp(2 * mu * a / sigma**2) * norm.cdf((-a - mu * tau) / st)


def _z(ro, exact):
    p = ro.failure_probability
    se = np.sqrt(exact * (1 - exact) / ro.runs)
    return (p - exact) / se


@pytest.mark.parametrize("mu", [0.0, 0.6])
def test_failure_probability_exact_with_bridge(mu):
    """No estimator involved: a fixed feedback policy u = μ makes the closed loop a drifted
    Brownian motion, whose exit probability is known exactly. With the bridge correction the
    coarse grid (dt = 0.1) is exact, so P_fail must match within its binomial error."""
    game = _bm_game()
    ro = sp.simulate(game, [0.0], proposal=None, runs=4000, samples=2, seed=1, agent=lambda x, t: x * 0 + mu, adversary="none",
                     run=sp.RunOptions(progress=False))
    exact = first_passage(0.0, 1.0, mu, 1.0, 1.0)
    lo, hi = ro.ci
    assert abs(_z(ro, exact)) < 4, (ro.failure_probability, exact)
    assert lo <= exact + 0.03 and exact - 0.03 <= hi


def test_plain_grid_check_is_biased_in_the_closed_loop():
    """Without the bridge the same closed loop misses excursions between grid points."""
    game = _bm_game()
    ro = sp.simulate(game, [0.0], proposal=None, runs=4000, samples=2, seed=1, agent="none", adversary="none",
                     engine=sp.EngineOptions(bridge=False), run=sp.RunOptions(progress=False))
    exact = first_passage(0.0, 1.0, 0.0, 1.0, 1.0)
    assert _z(ro, exact) < -8, ro.failure_probability


def test_exit_time_and_costs_are_recorded():
    game = _bm_game(T=0.5, dt=0.05)
    ro = sp.simulate(game, [0.5], proposal=None, runs=64, samples=2, seed=3, agent=lambda x, t: x * 0 + 0.5, adversary="none",
                     run=sp.RunOptions(progress=False))
    f = ro.failed
    assert f.any() and (~f).any()
    assert np.all(np.isnan(ro.exit_time[~f])) and np.all((ro.exit_time[f] > 0) & (ro.exit_time[f] <= 0.5 + 1e-9))
    # agent cost = ∫½u² dt + φ with u = 0.5 until the exit
    dur = np.where(f, ro.exit_time, 0.5)
    assert np.allclose(ro.agent_cost, 0.125 * dur + np.where(f, 1.0, 0.0), atol=1e-5)
    assert np.all(ro.adversary_energy == 0)
    # trajectories start at x0 and stay frozen at the exit state after a run ends
    assert np.all(ro.trajectories[:, 0, 0] == 0.5)
    for i in np.nonzero(f)[0]:
        end = int(round(ro.exit_time[i] / 0.05))
        assert np.all(ro.trajectories[i, end:] == ro.trajectories[i, end])
    lo, hi = ro.ci
    assert lo <= ro.failure_probability <= hi


def test_saddle_closed_loop_batch_independent_and_reproducible():
    """A run's randomness depends only on (seed, run): batching must not change any run."""
    game = _bm_game(T=0.3, dt=0.05, with_adversary=True)
    a = sp.simulate(game, [0.2], proposal=None, runs=4, samples=256, seed=5, run=sp.RunOptions(batch=4, progress=False))
    b = sp.simulate(game, [0.2], proposal=None, runs=4, samples=256, seed=5, run=sp.RunOptions(batch=1, progress=False))
    c = sp.simulate(game, [0.2], proposal=None, runs=4, samples=256, seed=5, run=sp.RunOptions(batch=4, progress=False))
    for name in ("failed", "agent_cost", "adversary_energy", "trajectories"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=1e-6, atol=1e-7)
        np.testing.assert_array_equal(getattr(a, name), getattr(c, name))
    d = sp.simulate(game, [0.2], proposal=None, runs=4, samples=256, seed=6, run=sp.RunOptions(batch=4, progress=False))
    assert not np.array_equal(a.trajectories, d.trajectories)


def test_saddle_controls_match_solve_along_the_run():
    """The first decision of a closed-loop run is the saddle point that `solve` reports."""
    game = _bm_game(T=0.3, dt=0.05, with_adversary=True)
    ro = sp.simulate(game, [0.2], proposal=None, runs=1, samples=4096, seed=0, run=sp.RunOptions(progress=False))
    # the adversary plays v* = -u*/γ² (here G_v = G_u = 1, R_v = 4): its energy is 1/16 of the agent's
    u2 = 2 * (ro.agent_cost[0] - (1.0 if ro.failed[0] else 0.0))  # ∫u² dt (V = ψ = 0)
    assert ro.adversary_energy[0] == pytest.approx(u2 / 16, rel=1e-4)


def test_policies_validation():
    game = _bm_game()
    with pytest.raises(ValueError, match="unknown agent policy"):
        sp.simulate(game, [0.0], proposal=None, runs=1, samples=2, agent="clever", run=sp.RunOptions(progress=False))
    with pytest.raises(ValueError, match="unknown adversary policy .unaware."):
        sp.simulate(game, [0.0], proposal=None, runs=1, samples=2, adversary="unaware", run=sp.RunOptions(progress=False))
    with pytest.raises(ValueError, match="outside the safe set"):
        sp.simulate(game, [2.0], proposal=None, runs=1, samples=2, run=sp.RunOptions(progress=False))
    assert Scaled(0.5).scale == 0.5


class HalfSaddle(Policy):
    """A user's policy: half the estimated saddle point, for either player (no noise energy of its own)."""

    needs_estimate = True

    def control(self, x, t, res, player):
        return 0.5 * getattr(res, player.estimate)


class Push(Policy):
    """A user's fixed policy: a constant push of the player's control dimension."""

    def control(self, x, t, res, player):
        return jnp.full((x.shape[0], player.dim), 0.3, player.dtype)


def test_user_defined_policy_in_the_closed_loop():
    """A Policy subclass plugs into the closed loop: half the estimated saddle point plays exactly as
    Scaled(0.5) does (same estimates, same noise) and records no noise energy of its own; a fixed one
    needs no estimator and plays its constant."""
    game = _bm_game(T=0.3, dt=0.05, with_adversary=True)
    mine = sp.simulate(game, [0.2], proposal=None, runs=3, samples=256, seed=5, agent=HalfSaddle(), adversary=HalfSaddle(),
                       run=sp.RunOptions(progress=False))
    ref = sp.simulate(game, [0.2], proposal=None, runs=3, samples=256, seed=5, agent=Scaled(0.5), adversary=Scaled(0.5),
                      run=sp.RunOptions(progress=False))
    for name in ("trajectories", "failed", "agent_cost", "adversary_energy", "ess"):
        np.testing.assert_array_equal(getattr(mine, name), getattr(ref, name))
    assert mine.agent == mine.adversary == "HalfSaddle"
    assert np.all(mine.agent_noise_energy == 0) and np.all(ref.agent_noise_energy > 0)
    pushed = sp.simulate(game, [0.2], proposal=None, runs=2, samples=2, seed=5, agent=Push(), adversary="none",
                         run=sp.RunOptions(progress=False))
    assert np.all(np.isnan(pushed.ess))  # no decision was estimated
    dur = np.where(pushed.failed, pushed.exit_time, 0.3)
    assert np.allclose(pushed.agent_cost, 0.5 * 0.3**2 * dur + np.where(pushed.failed, 1.0, 0.0), atol=1e-5)


def test_engine_options_and_shortcuts():
    """``engine=`` is the engine's options object; the old shortcuts ``bridge``/``dtype`` (deprecated) must agree
    with it."""
    game = _bm_game(T=0.3, dt=0.05)
    a = sp.simulate(game, [0.0], proposal=None, runs=4, samples=2, seed=1, agent="none", adversary="none",
                    engine=sp.EngineOptions(bridge=False), run=sp.RunOptions(progress=False))
    b = sp.simulate(game, [0.0], proposal=None, runs=4, samples=2, seed=1, agent="none", adversary="none",
                    engine=EngineOptions(bridge=False), run=sp.RunOptions(progress=False))
    np.testing.assert_array_equal(a.trajectories, b.trajectories)
    assert a.bridge is b.bridge is False
    with pytest.raises(ValueError, match="bridge=True.*options has False"):
        sp.simulate(game, [0.0], proposal=False, runs=1, samples=2, options=EngineOptions(bridge=False), bridge=True,
                    progress=False)


def test_unaware_agent_uses_single_agent_lambda():
    """With the adversary switched off the unaware and aware agents face the same problem
    from different λ; the unaware agent's control comes from the no-adversary game."""
    game = _bm_game(T=0.3, dt=0.05, with_adversary=True)
    assert game.without_adversary().lam == pytest.approx(1.0)
    assert game.lam == pytest.approx(1.0 / (1 - 1 / 4))
    aware = sp.simulate(game, [0.5], proposal=None, runs=8, samples=512, seed=2, agent="saddle", adversary="none",
                        run=sp.RunOptions(progress=False))
    unaware = sp.simulate(game, [0.5], proposal=None, runs=8, samples=512, seed=2, agent="unaware", adversary="none",
                          run=sp.RunOptions(progress=False))
    # same noise, different policies: trajectories differ
    assert not np.allclose(aware.trajectories, unaware.trajectories)


def test_importance_sampled_closed_loop_runs_and_is_reproducible():
    game = _bm_game(T=0.3, dt=0.05, with_adversary=True)
    a = sp.simulate(game, [0.5], runs=3, samples=256, seed=4, proposal="warm", run=sp.RunOptions(progress=False))
    b = sp.simulate(game, [0.5], runs=3, samples=256, seed=4, proposal="warm", run=sp.RunOptions(progress=False))
    np.testing.assert_array_equal(a.trajectories, b.trajectories)
    assert a.extra["importance"] and len(a.extra["fallbacks"]) == 3
    assert np.all(np.isfinite(a.ess[:, 0])) and np.all(a.ess[:, 0] > 1)


def test_noise_energy_of_estimated_controls():
    """Gaussian game with a constant exact control u* = −c e₀ (no exit, ψ = c x₀, λ = σ²):
    E[agent cost] = c x₀(0) − ½c²T for the exact policy; the played û adds its Monte Carlo
    variance to the control energy, and ``agent_noise_energy`` (from the decisions' standard
    errors) accounts for it: the corrected mean matches the closed form within 4 run-to-run SE,
    the raw one does not (at 200 samples the noise energy is ~0.1, the SE ~0.02)."""
    c, sig, T = 0.3, 0.5, 1.0
    game = sp.Game(safe_set=sp.sets.Everywhere(), G_u=np.eye(2), Sigma=sig * np.eye(2), R_u=np.eye(2), eta=1.0,
                   T=T, dt=0.02, psi=lambda x: c * x[0], state_dim=2)
    ro = sp.simulate(game, [0.1, 0.0], proposal=None, runs=200, samples=200, seed=3, run=sp.RunOptions(progress=False))
    exact = c * 0.1 - 0.5 * c**2 * T
    corrected = ro.agent_cost - ro.agent_noise_energy
    se = np.std(corrected, ddof=1) / np.sqrt(ro.runs)
    assert abs(corrected.mean() - exact) < 4 * se, (corrected.mean(), exact, se)
    assert ro.agent_cost.mean() - exact > 4 * np.std(ro.agent_cost, ddof=1) / np.sqrt(ro.runs)
    assert np.all(ro.adversary_noise_energy == 0)  # no adversary
    rec = ro.run_records()[0]
    back = sp.Rollouts.from_records([rec], dict(game=ro.game, samples=200, seed=3, agent="saddle", adversary="none",
                                                bridge=True), game.steps, game.n)
    assert back.agent_noise_energy[0] == pytest.approx(ro.agent_noise_energy[0])
