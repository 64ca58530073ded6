"""Minimum-action proposals (saddlepath._planning.action): exact in linear-Gaussian games, unbiased everywhere.

References are closed forms (continuous and discrete time) or the plain estimator
with its own standard errors: ``|a − b| < 4 √(se_a² + se_b²)``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import saddlepath as sp
from saddlepath._planning.action import minimum_action, tracking_gains, tracking_proposal
from saddlepath.examples import START, pursuit_evasion, unicycle
from saddlepath.importance import OpenLoop
from saddlepath.sets import Everywhere

Z = 4.0


def close(a, b, se_a, se_b, z=Z):
    a, b = np.atleast_1d(a), np.atleast_1d(b)
    tol = z * np.hypot(np.atleast_1d(se_a), np.atleast_1d(se_b))
    return bool(np.all(np.abs(a - b) < tol)), np.abs(a - b) / np.maximum(tol / z, 1e-300)


SIG, C, Q = 0.5, 0.3, 2.0


@pytest.fixture(scope="module")
def linear():
    """dx = σ dw, ψ = c x₀ (no exit): ξ = exp(−c x₀/λ + c²σ²(T − t)/(2λ²)), α* = −cσ/λ e₀ constant."""
    return sp.Game(safe_set=Everywhere(), G_u=np.eye(2), Sigma=SIG * np.eye(2), R_u=np.eye(2), eta=1.0,
                   T=1.0, dt=0.01, psi=lambda x: C * x[0], state_dim=2, name="linear")


@pytest.fixture(scope="module")
def quadratic():
    """dx = σ dw, V = ½ q ‖x‖² (no exit): an LQ problem whose optimal proposal is a linear feedback."""
    return sp.Game(safe_set=Everywhere(), G_u=np.eye(2), Sigma=SIG * np.eye(2), R_u=np.eye(2), eta=1.0,
                   T=1.0, dt=0.01, V=lambda x, t: 0.5 * Q * (x[0] ** 2 + x[1] ** 2), state_dim=2, name="quadratic")


def discrete_lq_log_xi(game, x):
    """Exact log ξ of the Euler chain x_{k+1} = x_k + σ√Δ ε with cost Σ_k ½ q ‖x_k‖² Δ (left points).

    Per axis ξ_k(x) = exp(−½ a_k x² − b_k), ξ_N = 1, and a Gaussian integral gives
    a_k = qΔ/λ + a_{k+1}/(1 + a_{k+1} s²), b_k = b_{k+1} + ½ log(1 + a_{k+1} s²), s² = σ²Δ."""
    lam, dt, s2 = game.lam, game.dt, SIG**2 * game.dt
    a = b = 0.0
    for _ in range(game.steps):
        a, b = Q * dt / lam + a / (1 + a * s2), b + 0.5 * np.log1p(a * s2)
    return float(-0.5 * a * np.sum(np.square(x)) - 2 * b)


# ---------------------------------------------------------------- exactness
def test_minimum_action_linear_game_is_exact(linear):
    """ψ linear: the minimiser is α* (constant), the action is −log ξ, and the proposal has zero variance."""
    x0 = np.array([0.1, -0.2])
    lam = linear.lam
    exact = -C * x0[0] / lam + C**2 * SIG**2 * linear.T / (2 * lam**2)
    ma = minimum_action(linear, x0)
    a_star = np.array([-C * SIG / lam, 0.0])
    np.testing.assert_allclose(ma.alpha, np.broadcast_to(a_star, ma.alpha.shape), atol=1e-3)
    assert ma.action == pytest.approx(-exact, rel=1e-4)
    assert ma.survival == 1.0 and ma.path.shape == (linear.steps + 1, 2)
    # no curvature: the tracking gains vanish
    assert np.all(tracking_gains(linear, ma) == 0.0)
    sol = sp.solve(linear, x0, samples=2000, seed=1, proposal=tracking_proposal(linear, x0, ma=ma), time_step=False)
    assert sol.ess == pytest.approx(2000, rel=1e-4)
    assert abs(sol.log_xi - exact) < 1e-3
    # equal weights, but u* still averages the sampled first-step noise: within its standard error
    ok, z = close(sol.u, [-C, 0.0], sol.u_stderr, 0.0)
    assert ok, (sol.u, sol.u_stderr, z)


def test_tracking_proposal_lq_game_near_zero_variance(quadratic):
    """V quadratic: the LQR feedback around the minimum-action path is (up to O(Δ)) the zero-variance proposal.

    Checked against the exact discrete-time log ξ, and against the open-loop part alone."""
    x0 = np.array([0.3, -0.2])
    exact = discrete_lq_log_xi(quadratic, x0)
    # continuous time, as a sanity check of the reference: P(0) = √q tanh(√q T), ½∫P = ½ log cosh(√q T)
    rq = np.sqrt(Q)
    cont = -(0.5 * rq * np.tanh(rq * quadratic.T) * np.sum(x0**2) + SIG**2 * np.log(np.cosh(rq * quadratic.T))) \
        / quadratic.lam
    assert abs(exact - cont) < 0.05 * abs(cont)
    prop = tracking_proposal(quadratic, x0)
    sol = sp.solve(quadratic, x0, samples=4000, seed=2, proposal=prop, time_step=False)
    ol = sp.solve(quadratic, x0, samples=4000, seed=2, proposal=OpenLoop(prop.alpha, start=0), time_step=False)
    plain = sp.solve(quadratic, x0, samples=4000, seed=3, proposal=None, time_step=False)
    assert sol.ess > 0.99 * 4000, sol.ess
    assert ol.ess < 0.9 * 4000 and plain.ess < 0.9 * 4000, (ol.ess, plain.ess)
    ok, z = close(sol.log_xi, exact, sol.xi_stderr / sol.xi, 0.0)
    assert ok or abs(sol.log_xi - exact) < 1e-4, (sol.log_xi, exact, z)
    ok, z = close(plain.log_xi, exact, plain.xi_stderr / plain.xi, 0.0)
    assert ok, (plain.log_xi, exact, z)
    # u* = −P(0) x (continuous time; the estimates are Δ-accurate): agreement with plain within SE
    ok, z = close(sol.u, plain.u, sol.u_stderr, plain.u_stderr)
    assert ok, (sol.u, plain.u, z)


# ------------------------------------------------------------- unbiasedness
@pytest.mark.parametrize("name", ["pe", "uni2"])
def test_tracking_proposal_agrees_with_plain(name):
    """With exits, the tracking proposal is not optimal, but the estimates stay unbiased."""
    if name == "pe":
        game, x0, stiffness = pursuit_evasion(), np.array(START["pursuit_evasion"]), 50.0
    else:
        game, x0, stiffness = unicycle(T=2.0), np.array(START["unicycle"]), 0.0
    prop = dataclasses.replace(tracking_proposal(game, x0, stiffness=stiffness, defensive=0.1), min_ess=0)
    assert np.abs(tracking_gains(game, minimum_action(game, x0), stiffness=stiffness)).max() > 0
    a = sp.solve(game, x0, samples=10_000, seed=40, proposal=None, time_step=False)
    b = sp.solve(game, x0, samples=10_000, seed=41, proposal=prop, time_step=False)
    for q, va, vb, sa, sb in [("xi", a.xi, b.xi, a.xi_stderr, b.xi_stderr),
                              ("u", a.u, b.u, a.u_stderr, b.u_stderr),
                              ("v", a.v, b.v, a.v_stderr, b.v_stderr)]:
        ok, z = close(va, vb, sa, sb)
        assert ok, (name, q, va, vb, z)


# ------------------------------------------------------------- closed loop
def test_fixed_proposal_in_closed_loop(quadratic):
    """simulate(proposal=<Proposal>): near-equal weights at every decision of the LQ game; a proposal that always
    counts as degenerate reproduces the plain closed loop exactly (every decision falls back)."""
    x0 = np.array([0.3, -0.2])
    prop = tracking_proposal(quadratic, x0)
    plain = sp.simulate(quadratic, x0, proposal=None, runs=2, samples=400, seed=5, run=sp.RunOptions(progress=False))
    imp = sp.simulate(quadratic, x0, runs=2, samples=400, seed=5, proposal=prop, run=sp.RunOptions(progress=False))
    assert imp.extra["importance"] and sum(imp.extra["fallbacks"]) == 0
    # the ESS deficit 1 − ESS/S: under 1 % at every decision with the proposal, ~10 % plain
    worst, typical = 400 - np.nanmin(imp.ess), 400 - np.nanmedian(plain.ess)
    assert worst < 0.2 * typical, (worst, typical)
    never = dataclasses.replace(prop, min_ess=401, fallback=True)
    fb = sp.simulate(quadratic, x0, runs=2, samples=400, seed=5, proposal=never, run=sp.RunOptions(progress=False))
    assert fb.extra["fallbacks"] == [quadratic.steps] * 2
    np.testing.assert_array_equal(fb.trajectories, plain.trajectories)
    np.testing.assert_allclose(fb.agent_cost, plain.agent_cost, rtol=1e-12)


# ------------------------------------------------------------------ errors
def test_minimum_action_bad_input(linear):
    pe = pursuit_evasion()
    with pytest.raises(ValueError, match="not inside the safe set"):
        minimum_action(pe, np.array([0.01, 0.0]))
    with pytest.raises(ValueError, match="shape"):
        minimum_action(linear, np.zeros(3))
    with pytest.raises(ValueError, match="alpha0"):
        minimum_action(linear, np.zeros(2), alpha0=np.zeros((5, 2)))
    with pytest.raises(ValueError, match="widths"):
        minimum_action(linear, np.zeros(2), widths=(0.0,))
    with pytest.raises(ValueError, match="k0"):
        minimum_action(linear, np.zeros(2), k0=linear.steps)
    with pytest.raises(ValueError, match="one weight per width"):
        minimum_action(linear, np.zeros(2), widths=(0.1, 0.05, 0.02, 0.01))
    ma = minimum_action(linear, np.zeros(2), widths=(0.05,), barriers=(1e4,))
    assert ma.action == pytest.approx(ma.cost + ma.kl) and ma.barrier >= 0 and ma.settings["widths"] == [0.05]
    # array-valued widths and barriers are read like tuples, to the same minimiser
    ma_np = minimum_action(linear, np.zeros(2), widths=np.array([0.05]), barriers=np.array([1e4]))
    assert ma_np.settings["widths"] == [0.05] and ma_np.action == ma.action
    with pytest.raises(ValueError, match="precomputed"):
        tracking_proposal(linear, np.zeros(2), ma=ma, clearance=0.1)
    with pytest.raises(ValueError, match="starts at"):
        tracking_proposal(linear, np.ones(2), ma=ma)
    with pytest.raises(ValueError, match="k0=0"):
        tracking_gains(linear, ma, k0=3)
    with pytest.raises(ValueError, match="stiffness"):
        tracking_gains(linear, ma, stiffness=-1.0)
    from saddlepath.importance import WarmStart

    with pytest.raises(ValueError, match="defensive share"):
        WarmStart(proposal=tracking_proposal(linear, np.zeros(2), ma=ma, defensive=0.1))


def test_warm_start_on_a_feedback_proposal(quadratic):
    """WarmStart(proposal=...) keeps the feedback in every drift: the replay reproduces the estimator's
    paths (weights, first-step noise, ESS), and a closed loop keeps the near-equal weights."""
    import jax.numpy as jnp

    from saddlepath._engine.options import EngineOptions
    from saddlepath._estimate.estimator import get_estimator
    from saddlepath.importance import WarmStart, path_moments

    x0 = np.array([0.3, -0.2])
    prop = tracking_proposal(quadratic, x0)
    warm = WarmStart(proposal=prop)
    state = warm.init(quadratic, 2, 400)
    np.testing.assert_array_equal(state.alpha[1], prop.sequence(quadratic, 0))
    assert warm.describe()["proposal"]["proposal"] == "Feedback"
    x = jnp.asarray(np.stack([x0, x0 + 0.05]), jnp.float32)
    ids, act, key, k0 = jnp.asarray([3, 4], jnp.uint32), jnp.ones(2, bool), 17, 5
    est = get_estimator(quadratic, 2, 400, EngineOptions(), proposal=True, tracking=True)
    res = est(x, k0, ids, act, jnp.uint32(key), warm.alpha(state))
    mom = path_moments(quadratic, x, k0, ids, act, key, state.alpha, 400, tracking=True)
    assert np.max(mom["replay_mismatch"]) < 1e-3
    np.testing.assert_allclose(mom["ess"], np.asarray(res.ess), rtol=1e-4)
    np.testing.assert_allclose(mom["m"], np.asarray(res.m), rtol=1e-4, atol=1e-6)
    # without the feedback the replay would follow other paths
    off = path_moments(quadratic, x, k0, ids, act, key, state.alpha[..., :quadratic.k], 400)
    assert not np.allclose(off["ess"], mom["ess"], rtol=1e-3)
    # starting at the (near) optimum an update can only add its sampling noise: a small step keeps it
    # there (with the default step 0.5 and 400 paths the ESS drifts down to ~50 before a fallback resets it)
    slow = WarmStart(proposal=prop, step=0.1)
    ro = sp.simulate(quadratic, x0, runs=2, samples=400, seed=5, proposal=slow, run=sp.RunOptions(progress=False))
    plain = sp.simulate(quadratic, x0, proposal=None, runs=2, samples=400, seed=5, run=sp.RunOptions(progress=False))
    worst, typical = 400 - np.nanmin(ro.ess), 400 - np.nanmedian(plain.ess)
    assert worst < 0.5 * typical, (worst, typical)


# ------------------------------------------------------------- tables, not functions
def test_tracking_proposals_are_data_to_one_compiled_estimator(quadratic):
    """A tracking proposal is tables the engine reads: its drift is ᾱ_j + K_j (x̄_j − x), a second plan
    from another state reuses the compiled estimator (no trace), and the same FeedbackProposal law
    written as a function gives the same estimate (same paths) up to float rounding."""
    import jax.numpy as jnp

    from saddlepath._estimate.estimator import trace_count
    from saddlepath.importance import FeedbackProposal

    x0, x1 = np.array([0.3, -0.2]), np.array([-0.1, 0.25])
    prop = tracking_proposal(quadratic, x0)
    x = np.array([0.05, 0.4])
    j = 7
    expect = prop.alpha[j] + prop.gains[j] @ (prop.nominal[j] - x)
    np.testing.assert_allclose(prop.drift(x, j), expect, rtol=1e-5, atol=1e-6)
    a = sp.solve(quadratic, x0, samples=2000, seed=2, proposal=prop, time_step=False)
    traces = trace_count()
    b = sp.solve(quadratic, x1, samples=2000, seed=2, proposal=tracking_proposal(quadratic, x1), time_step=False)
    assert trace_count() == traces
    assert b.ess > 0.9 * 2000
    K, xb, t0, dt = jnp.asarray(prop.gains, jnp.float32), jnp.asarray(prop.nominal, jnp.float32), quadratic.t0, quadratic.dt

    def fn(x, t):
        step = jnp.clip(jnp.round((t - t0) / dt).astype(jnp.int32), 0, quadratic.steps - 1)
        return K[step] @ (xb[step] - x)

    c = sp.solve(quadratic, x0, samples=2000, seed=2, proposal=FeedbackProposal(fn, alpha=prop.alpha, start=0), time_step=False)
    np.testing.assert_allclose(c.u, a.u, rtol=1e-4, atol=1e-5)
    assert c.log_xi == pytest.approx(a.log_xi, abs=1e-5)
    with pytest.raises(ValueError, match="alpha \\(N, k\\), gains \\(N, k, n\\)"):
        sp.importance.TrackingProposal(alpha=prop.alpha, gains=prop.gains[:, :1], nominal=prop.nominal)
