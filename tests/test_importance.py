"""Importance sampling: proposals, the first-step drift term, warm starts, fallbacks.

Every tolerance comes from the standard errors the estimator reports (or from
per-step effective sample sizes): ``|a − b| < 4 √(se_a² + se_b²)``.

The fixed proposals of ``test_fixed_proposal_agrees_with_plain`` were run
offline on 40 independent seed pairs (seeds 100-179, 1e4 samples): the largest
deviations over ξ, J, u*, v* were 3.1 (pursuit-evasion, push toward the disc),
3.2 (push away), 2.7 (unicycle T=2, accelerate) and 3.8 (turn) combined standard
errors, always in ξ/J.  A sideways push in the pursuit-evasion game (ESS 66-700
of 1e4) reached 4.9 in one pair of 40: with poor proposals the reported standard
error of ξ is itself unreliable (heavy-tailed weights), so it is not used here.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

import saddlepath as sp
from saddlepath._engine import random as sprandom
from saddlepath._engine.options import EngineOptions
from saddlepath._estimate.estimator import get_estimator
from saddlepath.examples import START, pursuit_evasion, unicycle
from saddlepath.importance import FeedbackProposal, OpenLoop, WarmStart, as_proposal, path_moments, replay_kernel
from saddlepath.sets import Everywhere

Z = 4.0  # standard errors


@pytest.fixture(scope="module")
def pe():
    return pursuit_evasion()


@pytest.fixture(scope="module")
def uni2():
    return unicycle(T=2.0)


@pytest.fixture(scope="module")
def uni():
    return unicycle()


# Gaussian game with a closed form: dx = σ dw (no exit), ψ(x) = c x₀, λ = σ².
#   ξ(x, t) = exp(−c x₀/λ + c² σ² (T − t) / (2 λ²)),   u* = −c e₀,
#   optimal noise-channel drift α* = Σᵀ∇log ξ = −c σ/λ e₀ (constant).
SIG, C = 0.5, 0.3
GR, GS = 3, 2000  # runs and samples of the Gaussian checks (one compiled kernel for all)


@pytest.fixture(scope="module")
def gauss():
    return sp.Game(safe_set=Everywhere(), G_u=np.eye(2), Sigma=SIG * np.eye(2), R_u=np.eye(2), eta=1.0,
                   T=1.0, dt=0.01, psi=lambda x: C * x[0], state_dim=2, name="gauss")


def gauss_log_xi(game, x, t):
    lam = game.lam
    return -C * x[0] / lam + C**2 * SIG**2 * (game.T - t) / (2 * lam**2)


def close(a, b, se_a, se_b, z=Z):
    a, b = np.atleast_1d(a), np.atleast_1d(b)
    tol = z * np.hypot(np.atleast_1d(se_a), np.atleast_1d(se_b))
    return np.all(np.abs(a - b) < tol), np.abs(a - b) / np.maximum(tol / z, 1e-300)


# ------------------------------------------------------------------ indexing
def test_open_loop_indexing(pe):
    N, k = pe.steps, pe.k
    full = np.arange(N * k, dtype=float).reshape(N, k)
    # absolute (N, k): rows before k0 are ignored
    seq = OpenLoop(full).sequence(pe, 7)
    assert np.all(seq[:7] == 0) and np.all(seq[7:] == full[7:])
    # remaining horizon (N - k0, k): row 0 is step k0
    rem = full[:N - 7]
    seq = OpenLoop(rem).sequence(pe, 7)
    assert np.all(seq[7:] == rem)
    # explicit start, longer than needed
    seq = OpenLoop(full[3:], start=3).sequence(pe, 7)
    assert np.all(seq[7:] == full[7:])
    # constant
    assert np.all(OpenLoop(np.array([1.0, -2.0])).sequence(pe, 5)[5:] == [1.0, -2.0])
    with pytest.raises(ValueError, match="rows"):
        OpenLoop(full[:50]).sequence(pe, 7)
    with pytest.raises(ValueError, match="needs steps"):
        OpenLoop(full[10:], start=10).sequence(pe, 7)
    with pytest.raises(ValueError, match="noise dimension"):
        OpenLoop(np.zeros((N, 3))).sequence(pe, 0)
    with pytest.raises(ValueError, match="non-finite"):
        OpenLoop(np.full((N, k), np.nan)).sequence(pe, 0)
    assert isinstance(as_proposal(np.zeros(k)), OpenLoop)
    assert isinstance(as_proposal(lambda x, t: jnp.zeros(2)), FeedbackProposal)


# ----------------------------------------------------------- exactness, zero
def test_zero_proposal_reproduces_plain(pe):
    x0 = np.array(START["pursuit_evasion"])
    a = sp.solve(pe, x0, samples=10_000, seed=3, proposal=None, time_step=False)
    b = sp.solve(pe, x0, samples=10_000, seed=3, proposal=OpenLoop(np.zeros((pe.steps, pe.k))), time_step=False)
    for name in ("log_xi", "value", "ess", "exit_fraction"):
        np.testing.assert_allclose(getattr(b, name), getattr(a, name), rtol=1e-6, atol=1e-9, err_msg=name)
    for name in ("u", "v", "u_stderr", "v_stderr", "noise_mean"):
        np.testing.assert_allclose(getattr(b, name), getattr(a, name), rtol=1e-5, atol=1e-7, err_msg=name)
    assert b.warnings == a.warnings


# ------------------------------------------------------- the first-step term
def test_first_step_drift_gaussian(gauss):
    """u* = −c e₀ and ξ in closed form; a proposal shifts the first increment by α⁰√Δ."""
    x0, t = np.array([0.1, -0.2]), 0.2
    lam = gauss.lam
    assert lam == pytest.approx(SIG**2)
    exact_lx = gauss_log_xi(gauss, x0, t)
    a_star = np.array([-C * SIG / lam, 0.0])
    fb = FeedbackProposal(lambda x, t: jnp.stack([-(x[0] - 0.1) * 2.0 - 0.6, 0.3 * x[1]]))
    k0 = 20
    kick = np.zeros((gauss.steps, 2))
    kick[k0] = [5.0, -5.0]  # a large drift on the first step only
    props = {"optimal": OpenLoop(a_star), "half": OpenLoop(a_star / 2), "reversed": OpenLoop(-a_star),
             "kick": OpenLoop(kick), "feedback": fb, "plain": None}
    for i, (name, prop) in enumerate(props.items()):
        sol = sp.solve(gauss, x0, t, samples=GS, seed=10 + i, proposal=prop, time_step=False)
        ok, z = close(sol.log_xi, exact_lx, sol.xi_stderr / sol.xi, 0.0)
        if name == "optimal":  # zero-variance proposal for ξ: every weight is equal
            assert sol.ess == pytest.approx(GS, rel=1e-4)
            assert abs(sol.log_xi - exact_lx) < 1e-4
        else:
            assert ok, (name, sol.log_xi, exact_lx, z)
        ok, z = close(sol.u, [-C, 0.0], sol.u_stderr, 0.0)
        assert ok, (name, sol.u, sol.u_stderr, z)
        if name == "kick":
            # u = σ m/√Δ here, and m contains α⁰√Δ: without that term the estimate is off by σ α⁰
            wrong = sol.u - SIG * kick[k0]
            assert np.all(np.abs(wrong - [-C, 0.0]) > 8 * sol.u_stderr), (wrong, sol.u_stderr)


# ----------------------------------------------- unbiasedness, fixed proposals
CASES = [
    # (game fixture, start, proposal, seeds): pushes toward the boundary and away from it
    ("pe", "pursuit_evasion", np.array([-1.0, -1.0]), (0, 1)),  # toward the capture disc: ESS ~270 of 1e4 (plain ~9550)
    ("pe", "pursuit_evasion", np.array([1.0, 1.0]), (2,)),  # away from the disc: ESS ~640
    ("uni2", "unicycle", np.array([1.0, 0.0]), (0, 1)),  # accelerate into the obstacle: ESS ~115 (plain ~640)
    ("uni2", "unicycle", np.array([0.0, -1.0]), (2,)),  # turn toward the outer wall: ESS ~175
]


@pytest.mark.parametrize("case", range(len(CASES)))
def test_fixed_proposal_agrees_with_plain(case, request):
    gname, start, alpha, seeds = CASES[case]
    game = request.getfixturevalue(gname)
    x0 = np.array(START[start])
    prop = OpenLoop(alpha, min_ess=0)
    for s in seeds:
        a = sp.solve(game, x0, samples=10_000, seed=100 + 2 * s, proposal=None, time_step=False)
        b = sp.solve(game, x0, samples=10_000, seed=101 + 2 * s, proposal=prop, time_step=False)
        assert b.ess < a.ess  # these proposals are poor ones
        for name, va, vb, sa, sb in [("xi", a.xi, b.xi, a.xi_stderr, b.xi_stderr),
                                     ("J", a.value, b.value, a.value_stderr, b.value_stderr),
                                     ("u", a.u, b.u, a.u_stderr, b.u_stderr),
                                     ("v", a.v, b.v, a.v_stderr, b.v_stderr)]:
            ok, z = close(va, vb, sa, sb)
            assert ok, (gname, alpha.tolist(), s, name, va, vb, z)


# ------------------------------------------------------------- degeneracy
def test_degenerate_proposal_falls_back(pe):
    x0 = np.array(START["pursuit_evasion"])
    plain = sp.solve(pe, x0, samples=10_000, seed=5, proposal=None, time_step=False)
    bad = np.array([-50.0, -50.0])  # straight into the capture disc (ESS 2.1 of 1e4 at this seed)
    sol = sp.solve(pe, x0, samples=10_000, seed=5, proposal=OpenLoop(bad), time_step=False)
    assert "fell back to the plain estimator" in sol.warnings[0]
    assert sol.u.tolist() == plain.u.tolist() and sol.ess == plain.ess
    raw = sp.solve(pe, x0, samples=10_000, seed=5, proposal=OpenLoop(bad, fallback=False), time_step=False)
    assert raw.ess < 10 and "degenerated" in raw.warnings[0] and "fallback=False" in raw.warnings[0]


# ------------------------------------------------------------- warm starts
def test_warm_start_update_finds_gaussian_optimum(gauss):
    """One update from plain samples estimates α* = −cσ/λ e₀ at every step (CE optimum)."""
    R = GR
    x = np.zeros((R, 2))
    warm = WarmStart(step=1.0)  # the plain cross-entropy update
    state = warm.init(gauss, R, samples=GS)
    key = sprandom.derive_key(1, 2)
    run_ids, active = np.arange(R), np.ones(R, bool)
    mom = path_moments(gauss, x, 0, run_ids, active, key, state.alpha, GS)
    assert np.all(mom["replay_mismatch"] < 1e-4) and np.all(mom["distinct"] > 100)
    assert np.allclose(mom["ess_plain"], mom["ess"])  # zero proposal: the plain ESS estimate is exact
    # per-path weights handed in (as an estimator returning them would) give the same moments
    ker = replay_kernel(gauss, R, GS, EngineOptions(), 1024)
    logw, log_lr = ker.weights(jnp.asarray(x, jnp.float32), jnp.int32(0), jnp.asarray(run_ids, jnp.uint32),
                               jnp.asarray(active), jnp.uint32(key), jnp.asarray(state.alpha, jnp.float32))
    mom2 = path_moments(gauss, x, 0, run_ids, active, key, state.alpha, GS, logw=logw, log_lr=log_lr)
    np.testing.assert_array_equal(mom2["num"], mom["num"])
    state = warm.update(state, x, 0, run_ids, active, key)
    a_star = -C * SIG / gauss.lam
    for r in range(R):
        a = state.alpha[r]
        # per-step variance of the update: the weighted mean's (1/ESS; no exits here) plus the
        # resampling's (at most 1/K for K resampled paths), in units of 1/Δ
        var_k = (1.0 / mom["ess"][r] + mom["sq"][r] / mom["den"][r] ** 2) / gauss.dt
        se_mean = np.sqrt(np.sum(var_k)) / gauss.steps  # se of the step-average of the update
        assert abs(a[:, 0].mean() - a_star) < Z * se_mean, (r, a[:, 0].mean(), a_star, se_mean)
        assert abs(a[:, 1].mean()) < Z * se_mean
    # the updated proposal is close to zero-variance for ξ (measured: ESS 1942-1971 of 2000 with
    # the default smoothing, 1515-1669 without; plain 1373-1396)
    for r in range(R):
        sol = sp.solve(gauss, x[r], samples=GS, seed=7 + r, proposal=state.proposal(r), time_step=False)
        plain = sp.solve(gauss, x[r], samples=GS, seed=7 + r, proposal=None, time_step=False)
        assert sol.ess > 0.95 * GS and plain.ess < 0.75 * GS, (sol.ess, plain.ess)
        ok, z = close(sol.log_xi, gauss_log_xi(gauss, x[r], 0.0), sol.xi_stderr / sol.xi, 0.0)
        assert ok, z


def test_warm_start_closed_loop_interface(gauss):
    """decide(): per-run results, fallback for degenerate runs, history, absolute indexing and shift."""
    R, S = GR, GS
    warm = WarmStart(iterations=1)
    state = warm.init(gauss, R, samples=S)
    x = np.array([[0.0, 0.0], [0.2, 0.1], [0.0, 0.0]])
    run_ids = np.arange(R, dtype=np.uint32)
    active = np.array([True, True, False])
    plain = get_estimator(gauss, R, S, EngineOptions())
    for k in range(3):
        key = sprandom.derive_key(9, k)
        res, state = warm.decide(state, x, k, run_ids, active, key)
        assert state.k == k + 1 and np.all(state.alpha[:, : k + 1] == 0)
        assert res.u.shape == (R, 2) and not res.fallback.any()
        if k == 0:  # the first decision starts from the zero proposal after one refinement
            assert np.all(state.history[-2]["refine_ess"][0, :2] > 0)
        ok, z = close(res.u[:2], np.tile([-C, 0.0], (2, 1)), res.u_se[:2], 0.0)
        assert ok, z
        np.testing.assert_allclose(state.history[-1]["ess"][:2], res.ess[:2], rtol=1e-5)  # same paths
        x = x + 0.01  # any next state
    assert np.all(state.alpha[2] == 0)  # the inactive run is never updated
    assert np.all(np.abs(state.alpha[:2, 3:]).sum(axis=(1, 2)) > 0)
    h = [e for e in state.history if "ess" in e]
    assert len(h) == 3 and all(e["replay_mismatch"][:2].max() < 1e-4 for e in h)
    # a degenerate run falls back to the plain estimator: forced here by an impossible min_ess
    strict = WarmStart(min_ess=np.inf)
    st2 = strict.init(gauss, R, samples=S, alpha=np.tile([5.0, 5.0], (gauss.steps, 1)))
    key = sprandom.derive_key(9, 99)
    res, st2 = strict.decide(st2, x, 4, run_ids, active, key)
    ref = plain(jnp.asarray(x, jnp.float32), 4, jnp.asarray(run_ids), jnp.asarray(active), key)
    assert res.fallback.tolist() == [True, True, False]
    np.testing.assert_array_equal(res.u[:2], np.asarray(ref.u)[:2])
    # ... and its sequence restarts from the plain samples (not from the degenerate proposal)
    fresh = strict.update(strict.init(gauss, R, samples=S), x, 4, run_ids, active, key)
    np.testing.assert_array_equal(st2.alpha[:2], strict.shift(fresh).alpha[:2])


def test_warm_start_raises_ess_on_unicycle(uni):
    """Refined open-loop proposal at the unicycle's start state (T = 10, 1e4 samples).

    Measured (estimator seeds 1000-1009): plain ESS 213-617, warm-started ESS
    7798-7857 (3 refinement iterations with step 1): ratio >= 12.7, u*
    standard errors smaller by >= 3.4.  This ESS is measured
    under the proposal; benchmarks/importance.py shows the bias this open-loop
    proposal carries at this state (it misses the rare paths that survive to T
    near the target, about 17 % of ξ).  ESS and u* standard errors come from the
    replay kernel, whose per-batch numbers equal the estimator's (checked above)."""
    x0 = np.array(START["unicycle"])[None]
    ids, act = np.zeros(1, np.uint32), np.ones(1, bool)
    warm = WarmStart(iterations=3, step=1.0)
    state = warm.init(uni, 1, samples=10_000)
    state = warm.refine(state, x0, 0, ids, act, sprandom.derive_key(99))
    ref_ess = state.history[-1]["refine_ess"][:, 0]
    assert ref_ess[-1] > 5 * ref_ess[0], ref_ess  # measured 438 -> 7767 -> 7967
    zero = np.zeros_like(state.alpha)
    for s in (1000, 1001, 1002):
        key = sprandom.derive_key(s, sprandom.Stream.SOLVE)  # the key sp.solve(seed=s, proposal=None) uses
        plain = path_moments(uni, x0, 0, ids, act, key, zero, 10_000)
        warm_ = path_moments(uni, x0, 0, ids, act, key, state.alpha, 10_000)
        assert warm_["ess"][0] > 5 * plain["ess"][0], (warm_["ess"], plain["ess"])
        assert np.all(warm_["u_se"] < plain["u_se"] / 2), (warm_["u_se"], plain["u_se"])


# ------------------------------------------------------ defensive mixtures
@pytest.mark.parametrize("case", [0, 2])
def test_defensive_mixture_agrees_with_plain(case, request):
    """A poor proposal mixed with the plain law (ρ = 0.3): still consistent, and every weight
    ``dP/dQ_mix`` is bounded by ``1/ρ`` (checked on the per-path log likelihood ratios)."""
    gname, start, alpha, _ = CASES[case]
    game = request.getfixturevalue(gname)
    x0 = np.array(START[start])
    rho = 0.3
    a = sp.solve(game, x0, samples=10_000, seed=140, proposal=None, time_step=False)
    b = sp.solve(game, x0, samples=10_000, seed=141, proposal=OpenLoop(alpha, min_ess=0, defensive=rho), time_step=False)
    poor = sp.solve(game, x0, samples=10_000, seed=141, proposal=OpenLoop(alpha, min_ess=0), time_step=False)
    assert b.ess > poor.ess  # the plain share rescues part of the sample
    for name, va, vb, sa, sb in [("xi", a.xi, b.xi, a.xi_stderr, b.xi_stderr),
                                 ("J", a.value, b.value, a.value_stderr, b.value_stderr),
                                 ("u", a.u, b.u, a.u_stderr, b.u_stderr), ("v", a.v, b.v, a.v_stderr, b.v_stderr)]:
        ok, z = close(va, vb, sa, sb)
        assert ok, (gname, name, va, vb, z)
    est = get_estimator(game, 1, 10_000, EngineOptions(), proposal=True, defensive=rho)
    seq = jnp.asarray(OpenLoop(alpha).sequence(game, 0)[None], jnp.float32)
    res = est(jnp.asarray(x0[None], jnp.float32), 0, jnp.zeros(1, jnp.uint32), jnp.ones(1, bool),
              jnp.uint32(sprandom.derive_key(3)), seq)
    lr = np.asarray(res.log_lr)
    assert lr.shape == (1, 10_000) and np.all(lr <= -np.log(rho) + 1e-5)
    assert np.all(np.isfinite(np.asarray(res.logw)))


def test_defensive_mixture_gaussian_and_update(gauss):
    """Closed-form ξ and u* through a mixture of the optimal proposal and the plain law; one
    cross-entropy update from a *wrong* proposal in a mixture lands on α* (the update must
    discount the plain share's missing drift: the weighted mean increment is c̄α + inc)."""
    x0, t = np.array([0.1, -0.2]), 0.2
    a_star = np.array([-C * SIG / gauss.lam, 0.0])
    sol = sp.solve(gauss, x0, t, samples=GS, seed=31, proposal=OpenLoop(a_star, defensive=0.25), time_step=False)
    ok, z = close(sol.log_xi, gauss_log_xi(gauss, x0, t), sol.xi_stderr / sol.xi, 0.0)
    assert ok, z
    ok, z = close(sol.u, [-C, 0.0], sol.u_stderr, 0.0)
    assert ok, z
    # a large first-step drift: only the proposal-drawn paths' first increment contains α⁰√Δ
    kick = np.zeros((gauss.steps, 2))
    kick[20] = [5.0, -5.0]
    sol = sp.solve(gauss, x0, t, samples=GS, seed=32, proposal=OpenLoop(kick, defensive=0.25), time_step=False)
    ok, z = close(sol.u, [-C, 0.0], sol.u_stderr, 0.0)
    assert ok, (sol.u, sol.u_stderr, z)
    R = GR
    x = np.zeros((R, 2))
    warm = WarmStart(step=1.0, defensive=0.3)
    state = warm.init(gauss, R, samples=GS, alpha=np.tile(-a_star, (gauss.steps, 1)))
    key = sprandom.derive_key(1, 5)
    run_ids, active = np.arange(R), np.ones(R, bool)
    mom = path_moments(gauss, x, 0, run_ids, active, key, state.alpha, GS, defensive=0.3)
    assert np.all(mom["replay_mismatch"] < 1e-4)
    np.testing.assert_allclose(mom["den"], 1.0, rtol=1e-5)  # no exits: every replayed path runs every step
    share = mom["dc"] / mom["den"]  # weight share of the proposal-drawn paths at each step
    assert np.all((share > 0) & (share < 1))
    state = warm.update(state, x, 0, run_ids, active, key)
    for r in range(R):
        var_k = (1.0 / mom["ess"][r] + mom["sq"][r] / mom["den"][r] ** 2) / gauss.dt
        se_mean = np.sqrt(np.sum(var_k)) / gauss.steps
        a = state.alpha[r]
        assert abs(a[:, 0].mean() - a_star[0]) < Z * se_mean, (r, a[:, 0].mean(), a_star[0], se_mean)
        assert abs(a[:, 1].mean()) < Z * se_mean


def test_warm_start_warmup_runs_once(gauss):
    R, S = GR, GS
    warm = WarmStart(warmup=2, warmup_samples=500, defensive=0.1)
    state = warm.init(gauss, R, samples=S)
    x = np.zeros((R, 2))
    run_ids, active = np.arange(R, dtype=np.uint32), np.ones(R, bool)
    res, state = warm.decide(state, x, 0, run_ids, active, sprandom.derive_key(4, 0))
    assert state.warmed and len(state.history) == 2 and state.history[0]["refine_ess"].shape == (2, R)
    res, state = warm.decide(state, x, 1, run_ids, active, sprandom.derive_key(4, 1))
    assert len(state.history) == 3 and "refine_ess" not in state.history[-1]
    ok, z = close(res.u, np.tile([-C, 0.0], (R, 1)), res.u_se, 0.0)
    assert ok, z
    with pytest.raises(ValueError, match="defensive"):
        WarmStart(defensive=1.0)
    with pytest.raises(ValueError, match="warmup"):
        WarmStart(warmup=-1)


def test_replay_kernel_shared_with_the_unaware_game(pe):
    """A game and its single-agent game share the compiled replay (same uncontrolled paths); each
    kernel weighs the paths with its own λ, as the game's own plain estimator does."""
    single = pe.without_adversary()
    R, S = 2, 256
    ka = replay_kernel(pe, R, S, EngineOptions(), 64)
    ku = replay_kernel(single, R, S, EngineOptions(), 64)
    assert ku.compiled is ka.compiled and ku.lam != ka.lam
    x = np.tile(np.asarray(START["pursuit_evasion"], np.float32), (R, 1))
    ids, active, key = jnp.arange(R, dtype=jnp.uint32), jnp.ones(R, bool), jnp.uint32(5)
    args = (jnp.asarray(x), jnp.int32(3), ids, active, key, jnp.zeros((R, pe.steps, pe.k), jnp.float32))
    la, lra = (np.asarray(v) for v in ka.weights(*args))
    lu, lru = (np.asarray(v) for v in ku.weights(*args))
    np.testing.assert_array_equal(lra, lru)
    np.testing.assert_allclose((la - lra) * ka.lam, (lu - lru) * ku.lam, rtol=1e-5, atol=1e-6)  # the same costs S
    res = get_estimator(single, R, S, EngineOptions(), per_path=True)(x, 3, np.arange(R, dtype=np.uint32),
                                                                     np.ones(R, bool), 5)
    np.testing.assert_allclose(np.asarray(res.logw), lu, rtol=1e-5, atol=1e-6)
