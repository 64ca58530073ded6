"""The path-integral estimator against exact references (SPEC §3, §5).

Monte Carlo checks use fixed seeds and a tolerance of 4 standard errors, the
standard error being the estimator's own (``*_stderr``) or, for exit
fractions, the binomial one at the exact probability.  A 4-sigma check fails by
chance with probability 6e-5, so the suite's false-alarm rate is negligible;
each reference below is exact (closed form or quadrature), and where the
estimator's finite-Δ target could differ from the continuum formula the test
computes that target and shows the difference is far below the tolerance.

References (1-D Brownian motion ``dx = μ dt + σ dw`` from ``x``, safe set
``x < b``, remaining horizon ``τ``, ``a = b − x``):

* first passage, μ = 0 (reflection principle):  ``P = 2 Φ(−a / (σ√τ))``;
* first passage, μ ≠ 0:  ``P = Φ((−a + μτ)/(σ√τ)) + exp(2μa/σ²) Φ((−a − μτ)/(σ√τ))``;
* with ``V = ψ = 0`` the path cost is η on exit and 0 otherwise, so
  ``ξ = 1 − P (1 − e^{−η/λ})`` and, differentiating the reflection formula,
  ``∂ξ/∂x = −(1 − e^{−η/λ}) · 2 φ(a/(σ√τ)) / (σ√τ)``;
* ``J = −λ log ξ``;  ``u* = −R_u⁻¹ G_uᵀ ∂J = λ R_u⁻¹ G_uᵀ ∂ξ/ξ``, and the adversary's
  ``v* = +R_v⁻¹ G_vᵀ ∂J`` (it maximizes), so in 1-D with ``G_u = G_v = 1``,
  ``R_u = 1``, ``R_v = γ²``:  ``u* = λ ξ'/ξ``, ``v* = −u*/γ²``, ``λ = σ²/(1 − 1/γ²)``
  (``λ = σ²`` without the adversary).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import quad
from scipy.stats import norm

import saddlepath as sp
from conftest import PURSUIT_X0, UNICYCLE_X0
from saddlepath._estimate.estimator import trace_count
from saddlepath.sets import Box, Everywhere, HalfSpace
from saddlepath.weights import DEGENERATE_ESS

K = 4.0  # tolerance in standard errors


# ----------------------------------------------------------------- references
def p_exit_halfline(a, sigma, tau, mu=0.0):
    """P(max_{s<=tau} (mu s + sigma W_s) >= a), a > 0."""
    s = sigma * np.sqrt(tau)
    if mu == 0.0:
        return 2.0 * norm.cdf(-a / s)
    return norm.cdf((-a + mu * tau) / s) + np.exp(2.0 * mu * a / sigma ** 2) * norm.cdf((-a - mu * tau) / s)


def p_exit_interval(x, lo, hi, sigma, tau, terms=400):
    """P(driftless BM from x leaves (lo, hi) before tau), eigenfunction series."""
    L, y = hi - lo, x - lo
    n = np.arange(1, terms + 1)
    surv = np.sum(2.0 / (n * np.pi) * (1 - (-1.0) ** n) * np.sin(n * np.pi * y / L)
                  * np.exp(-(n * np.pi) ** 2 * sigma ** 2 * tau / (2 * L ** 2)))
    return 1.0 - surv


def p_exit_on_grid(x, lo, hi, sigma, dt, steps, h=1e-3):
    """P(a driftless random walk x + σ W_{jΔ}, j = 1..steps, leaves (lo, hi) at a grid time).

    The exact target of the plain grid check (``bridge=False``): the killed density is propagated
    on cells of width h (cell-to-cell Gaussian masses; converged to 1e-7 at h = 1e-3 here)."""
    s = sigma * np.sqrt(dt)
    edges = np.arange(lo, hi + h / 2, h)
    mass = np.diff(norm.cdf((edges - x) / s))
    r = int(10 * s / h) + 1
    kx = np.arange(-r, r + 1) * h
    kern = np.diff(norm.cdf(np.append(kx - h / 2, kx[-1] + h / 2) / s))
    for _ in range(steps - 1):
        mass = np.convolve(mass, kern, mode="full")[r:r + len(edges) - 1]
    return 1.0 - mass.sum()


def halfline_xi(a, sigma, tau, lam, eta):
    """Exact ξ and ξ'(x) for V = ψ = 0, safe set x < b, a = b − x."""
    c = 1.0 - np.exp(-eta / lam)
    s = sigma * np.sqrt(tau)
    xi = 1.0 - c * p_exit_halfline(a, sigma, tau)
    dxi = -c * 2.0 * norm.pdf(a / s) / s
    return xi, dxi


def halfline_u_target_at_dt(a, sigma, tau, lam, eta, dt):
    """What ``u = λ/σ · m/√Δ`` estimates at a finite step Δ (1-D, M folded into λ).

    ``m → E[w ε⁰]/E[w]`` with ``E[w | ε⁰]`` exact: after the first step to
    ``x₁ = x + σ√Δ ε⁰`` the path has exited with the Brownian-bridge probability
    ``exp(−2 a (b − x₁)/(σ²Δ))`` (exact for Brownian motion and a half-line) or
    exits later with ``P(b − x₁, τ − Δ)``.  One-dimensional quadrature."""
    c = 1.0 - np.exp(-eta / lam)
    sd = sigma * np.sqrt(dt)

    def q(e):  # P(exit before tau | eps0 = e)
        a1 = a - sd * e
        if a1 <= 0:
            return 1.0
        pb = np.exp(-2.0 * a * a1 / (sigma ** 2 * dt))
        return pb + (1 - pb) * p_exit_halfline(a1, sigma, tau - dt)

    kink = [a / sd]
    Ew = quad(lambda e: norm.pdf(e) * (1 - c * q(e)), -12, 12, points=kink, limit=400)[0]
    Ewe = quad(lambda e: e * norm.pdf(e) * (1 - c * q(e)), -12, 12, points=kink, limit=400)[0]
    return lam / sigma * Ewe / Ew / np.sqrt(dt)


def halfline_game(sigma, b, eta, T, dt, mu=0.0, gamma2=None):
    kw = dict(safe_set=HalfSpace([1.0], b), G_u=[[1.0]], Sigma=[[sigma]], R_u=1.0, eta=eta, T=T, dt=dt)
    if mu:
        kw["f"] = lambda x, t: jnp.full_like(x, mu)
    if gamma2 is not None:
        kw.update(G_v=[[1.0]], R_v=gamma2)
    return sp.Game(**kw)


def binomial_se(p, n):
    return np.sqrt(p * (1 - p) / n)


# ------------------------------------------ (a) exit probability, bridge
N_EXIT = 20_000


@pytest.fixture(scope="module")
def coarse_bm():
    """σ = 1, exit at x = 1 from x = 0, τ = 1 in ten steps of Δ = 0.1."""
    return halfline_game(sigma=1.0, b=1.0, eta=1.0, T=1.0, dt=0.1)


def test_bridge_exit_fraction_exact_at_coarse_dt(coarse_bm):
    p = p_exit_halfline(1.0, 1.0, 1.0)  # 0.3173
    sol = sp.solve(coarse_bm, [0.0], samples=N_EXIT, seed=11, proposal=None,
                   engine=sp.EngineOptions(bridge=True, compaction=False), time_step=False)
    se = binomial_se(p, N_EXIT)
    assert abs(sol.exit_fraction - p) < K * se, (sol.exit_fraction, p, (sol.exit_fraction - p) / se)


def test_grid_check_without_bridge_is_biased_low(coarse_bm):
    p = p_exit_halfline(1.0, 1.0, 1.0)
    sol = sp.solve(coarse_bm, [0.0], samples=N_EXIT, seed=11, proposal=None,
                   engine=sp.EngineOptions(bridge=False, compaction=False), time_step=False)
    z = (sol.exit_fraction - p) / binomial_se(p, N_EXIT)
    # discrete monitoring misses the excursions between grid points: about -22 standard errors here
    assert z < -15, z
    # ... and matches the exact probability of a grid-time exit instead (0.2422)
    p_grid = p_exit_on_grid(0.0, -10.0, 1.0, 1.0, 0.1, 10)
    assert abs(sol.exit_fraction - p_grid) < K * binomial_se(p_grid, N_EXIT), (sol.exit_fraction, p_grid)


@pytest.mark.parametrize("mu", [0.5, -0.5])
def test_bridge_exit_fraction_with_drift(mu):
    # conditional on its end points, Brownian motion with constant drift is the driftless bridge,
    # and Euler-Maruyama is exact for constant coefficients: the estimate is unbiased at any dt
    g = halfline_game(sigma=1.0, b=1.0, eta=1.0, T=1.0, dt=0.1, mu=mu)
    p = p_exit_halfline(1.0, 1.0, 1.0, mu=mu)  # 0.490 (mu = 0.5), 0.180 (mu = -0.5)
    sol = sp.solve(g, [0.0], samples=N_EXIT, seed=12, proposal=None, engine=sp.EngineOptions(compaction=False), time_step=False)
    assert abs(sol.exit_fraction - p) < K * binomial_se(p, N_EXIT), (sol.exit_fraction, p)


def test_bridge_exit_fraction_interval():
    # interval (-1, 1) from 0.3: the bridge uses the nearest face's distance; the far face's
    # crossing probability per step is below exp(-2 * 1 * 1 / 0.1) = 2e-9, negligible
    g = sp.Game(safe_set=Box([-1.0], [1.0]), G_u=[[1.0]], Sigma=[[1.0]], R_u=1.0, eta=1.0, T=1.0, dt=0.1)
    p = p_exit_interval(0.3, -1.0, 1.0, 1.0, 1.0)
    sol = sp.solve(g, [0.3], samples=N_EXIT, seed=13, proposal=None, engine=sp.EngineOptions(compaction=False), time_step=False)
    assert abs(sol.exit_fraction - p) < K * binomial_se(p, N_EXIT), (sol.exit_fraction, p)
    sol0 = sp.solve(g, [0.3], samples=N_EXIT, seed=13, proposal=None, engine=sp.EngineOptions(bridge=False, compaction=False),
                    time_step=False)
    assert (sol0.exit_fraction - p) / binomial_se(p, N_EXIT) < -15
    p_grid = p_exit_on_grid(0.3, -1.0, 1.0, 1.0, 0.1, 10)
    assert abs(sol0.exit_fraction - p_grid) < K * binomial_se(p_grid, N_EXIT), (sol0.exit_fraction, p_grid)


# ----------------------------------------- (b) closed-form ξ, J, u*, v*
SIG, B, T1, DT = 0.5, 0.4, 1.0, 0.01
N_XI = 40_000


@pytest.fixture(scope="module")
def bm_agent():
    """No adversary: λ = σ² = 0.25, η/λ = 4."""
    return halfline_game(sigma=SIG, b=B, eta=1.0, T=T1, dt=DT)


@pytest.fixture(scope="module")
def bm_game():
    """With an adversary, γ² = 2: λ = σ²/(1 − 1/γ²) = 0.5, η/λ = 4."""
    return halfline_game(sigma=SIG, b=B, eta=2.0, T=T1, dt=DT, gamma2=2.0)


def check_closed_form(game, x, t, seed):
    lam = game.lam
    tau = game.T - t
    a = B - x
    xi, dxi = halfline_xi(a, SIG, tau, lam, float(game.eta))
    u_exact = lam * dxi / xi
    sol = sp.solve(game, [x], t=t, samples=N_XI, seed=seed, proposal=None, engine=sp.EngineOptions(compaction=False),
                   time_step=False)
    assert sol.lam == lam
    assert abs(sol.xi - xi) < K * sol.xi_stderr, (sol.xi, xi, sol.xi_stderr)
    assert abs(sol.value - (-lam * np.log(xi))) < K * sol.value_stderr
    # the finite-dt target of the gradient estimator (quadrature) equals the continuum u*: for
    # Brownian motion E[xi'(x + sigma sqrt(dt) eps, tau - dt)] = xi'(x, tau), so only first steps that
    # reach the boundary (a / (sigma sqrt(dt)) >= 4 here) contribute a bias
    bias = halfline_u_target_at_dt(a, SIG, tau, lam, float(game.eta), DT) - u_exact
    assert abs(bias) < 0.01 * sol.u_stderr[0]
    assert abs(sol.u[0] - u_exact) < K * sol.u_stderr[0], (sol.u, u_exact, sol.u_stderr)
    assert abs(u_exact) > 8 * sol.u_stderr[0]  # the check has power: u* is far from zero
    return sol, u_exact


@pytest.mark.parametrize("x, t", [(0.0, 0.0), (0.0, 0.5), (-0.15, 0.0), (0.2, 0.8)])
def test_single_agent_closed_form(bm_agent, x, t):
    assert bm_agent.lam == pytest.approx(SIG ** 2, rel=1e-9)
    sol, _ = check_closed_form(bm_agent, x, t, seed=21)
    assert sol.v.shape == (0,) and sol.v_stderr.shape == (0,)


@pytest.mark.parametrize("x, t", [(0.0, 0.0), (0.0, 0.5), (0.2, 0.8)])
def test_game_closed_form_with_adversary(bm_game, x, t):
    g2 = 2.0
    assert bm_game.lam == pytest.approx(SIG ** 2 / (1 - 1 / g2), rel=1e-9)
    sol, u_exact = check_closed_form(bm_game, x, t, seed=22)
    v_exact = -u_exact / g2
    assert abs(sol.v[0] - v_exact) < K * sol.v_stderr[0], (sol.v, v_exact, sol.v_stderr)
    # same samples: v* = -u*/gamma^2 exactly
    np.testing.assert_allclose(sol.v, -sol.u / g2, rtol=1e-5)
    np.testing.assert_allclose(sol.v_stderr, sol.u_stderr / g2, rtol=1e-5)
    assert sol.u[0] < 0 < sol.v[0]  # the agent backs away from the boundary at b, the adversary pushes


def test_two_dimensional_closed_form():
    """2-D Brownian motion leaving the half-plane ``n·x < b``, ``n = (2, 1)/√5``: the distance is a
    1-D Brownian motion, so ξ is the half-line's and ``u* = λ ξ'/ξ · n`` (its finite-Δ target by
    quadrature).  Both components of u* need the estimator's first-step noise to be the rollout's
    own, coordinate by coordinate (the 1-D games above have one noise stream)."""
    nrm = np.array([2.0, 1.0]) / np.sqrt(5.0)
    g = sp.Game(safe_set=HalfSpace(nrm, B), G_u=np.eye(2), Sigma=SIG * np.eye(2), R_u=np.eye(2), eta=1.0,
                T=T1, dt=DT)
    xi, _ = halfline_xi(B, SIG, T1, g.lam, 1.0)
    target = halfline_u_target_at_dt(B, SIG, T1, g.lam, 1.0, DT)  # along n
    sol = sp.solve(g, [0.0, 0.0], samples=4 * N_XI, seed=24, proposal=None, engine=sp.EngineOptions(compaction=False),
                   time_step=False)
    assert abs(sol.xi - xi) < K * sol.xi_stderr, (sol.xi, xi, sol.xi_stderr)
    for i in range(2):
        assert abs(sol.u[i] - target * nrm[i]) < K * sol.u_stderr[i], (sol.u, target * nrm, sol.u_stderr)
    # power: u* is far from zero in both components, and far from its mirror image (u₀ ↔ u₁)
    assert abs(target) * nrm.min() > 8 * sol.u_stderr.max()
    assert abs(target) * (nrm[0] - nrm[1]) > 8 * sol.u_stderr.max()


def test_gradient_uses_the_first_step_noise():
    """u* comes from the *first* increment ε⁰ at (x, t).  For Brownian motion with constant noise any
    early increment would do (E[w εʲ] is the same for every j), so here the noise and the control
    authority drop together after the first step (G_u = s(t), Σ = σ s(t), s = 1 on [0, Δ), ρ = 0.3
    after; λ = σ² stays constant).  The estimator's exact target is then a 1-D quadrature over ε⁰
    (bridge exit in the first step, reflection formula with variance σ²ρ²(τ − Δ) after it); an
    estimator using a later step's noise would return about ρ times it."""
    sig, rho, dt, T, b, eta = 0.5, 0.3, 0.01, 1.0, 0.15, 1.0
    s_t = lambda t: jnp.where(t < 0.5 * dt, 1.0, rho)
    g = sp.Game(safe_set=HalfSpace([1.0], b), G_u=lambda x, t: s_t(t) * jnp.ones((1, 1)),
                Sigma=lambda x, t: sig * s_t(t) * jnp.ones((1, 1)), R_u=1.0, eta=eta, T=T, dt=dt, state_dim=1)
    lam = g.lam
    assert lam == pytest.approx(sig ** 2, rel=1e-9)
    c = 1.0 - np.exp(-eta / lam)
    v2 = sig ** 2 * rho ** 2 * (T - dt)
    sd = sig * np.sqrt(dt)

    def q(e):  # P(exit before T | eps0 = e)
        a1 = b - sd * e
        if a1 <= 0:
            return 1.0
        pb = np.exp(-2.0 * b * a1 / (sig ** 2 * dt))
        return pb + (1 - pb) * 2.0 * norm.cdf(-a1 / np.sqrt(v2))

    Ew = quad(lambda e: norm.pdf(e) * (1 - c * q(e)), -12, 12, points=[b / sd], limit=400)[0]
    Ewe = quad(lambda e: e * norm.pdf(e) * (1 - c * q(e)), -12, 12, points=[b / sd], limit=400)[0]
    xi = 1.0 - c * 2.0 * norm.cdf(-b / np.sqrt(sig ** 2 * dt + v2))  # time-changed reflection principle
    assert Ew == pytest.approx(xi, rel=1e-7)
    u_target = sig * Ewe / Ew / np.sqrt(dt)  # u = R_u^-1 G_u M^+ Sigma m / sqrt(dt) at t = 0
    sol = sp.solve(g, [0.0], samples=N_XI, seed=23, proposal=None, engine=sp.EngineOptions(compaction=False), time_step=False)
    assert abs(sol.xi - xi) < K * sol.xi_stderr, (sol.xi, xi)
    assert abs(sol.u[0] - u_target) < K * sol.u_stderr[0], (sol.u, u_target, sol.u_stderr)
    assert (1 - rho) * abs(u_target) > 3 * K * sol.u_stderr[0]  # power against the wrong step


def test_reported_stderrs_match_seed_to_seed_spread(bm_game):
    """The stderrs are honest: over R seeds the spread of the estimates matches the reported stderr.

    The sample sd over R = 100 runs has relative sd 1/sqrt(2(R-1)) = 0.071; the band is 4 of those."""
    R, n = 100, 1000
    sols = [sp.solve(bm_game, [0.0], samples=n, seed=1000 + r, proposal=None, engine=sp.EngineOptions(compaction=False),
                     time_step=False) for r in range(R)]
    band = K / np.sqrt(2 * (R - 1))
    for field, se_field in [("xi", "xi_stderr"), ("value", "value_stderr"), ("u", "u_stderr")]:
        est = np.array([np.atleast_1d(getattr(s, field))[0] for s in sols])
        se = np.array([np.atleast_1d(getattr(s, se_field))[0] for s in sols])
        ratio = est.std(ddof=1) / np.sqrt(np.mean(se ** 2))
        assert abs(ratio - 1) < band, (field, ratio)
    # and the estimates centre on the exact values (the mean of R runs has stderr sd/sqrt(R))
    xi, dxi = halfline_xi(B, SIG, T1, bm_game.lam, float(bm_game.eta))
    u = np.array([s.u[0] for s in sols])
    assert abs(u.mean() - bm_game.lam * dxi / xi) < K * u.std(ddof=1) / np.sqrt(R)


# --------------------------------- log-space: weights that underflow exp
def test_underflowing_weights_exact_tilted_gaussian():
    """ψ = 200 + x, λ = σ² = 1, no exit: w = e^{−200 − x_T} underflows float32, yet
    log ξ = −200 − x + τ/2 and, by Gaussian tilting, E[w ε⁰]/E[w] = −σ√Δ/λ exactly, so u* = −1."""
    g = sp.Game(safe_set=Everywhere(), G_u=[[1.0]], Sigma=[[1.0]], R_u=1.0, eta=1.0, T=1.0, dt=0.1,
                psi=lambda x: 200.0 + x[0])
    x = 0.3
    sol = sp.solve(g, [x], samples=N_EXIT, seed=31, proposal=None, engine=sp.EngineOptions(compaction=False), time_step=False)
    rel = sol.value_stderr / sol.lam
    assert abs(sol.log_xi - (-200.0 - x + 0.5)) < K * rel
    assert abs(sol.value - (200.0 + x - 0.5)) < K * sol.value_stderr
    assert abs(sol.u[0] - (-1.0)) < K * sol.u_stderr[0], (sol.u, sol.u_stderr)
    assert sol.exit_fraction == 0.0
    assert np.isfinite(sol.log_xi) and sol.ess > 0.1 * N_EXIT


@pytest.mark.parametrize("dt", [0.1, 0.002])
def test_running_cost_exact_gaussian(dt):
    """V = x, ψ = 0, no exit, λ = σ² = 1: S = Σ_k x_k Δ (Euler, left point) is Gaussian with mean xτ and
    variance σ²Δ³ Σ_{k<N} k² = σ²Δ³ (N−1)N(2N−1)/6, so log ξ = −xτ/λ + Var/(2λ²) exactly; ε⁰ moves
    x_1 … x_{N−1}, so tilting gives u = σ m/√Δ = −σ²Δ(N−1)/λ.  As Δ → 0 these tend to the continuum
    −xτ + τ³/6 and u* = −τ (the right-point sum would give Var with (N+1) in place of (N−1): at Δ = 0.1
    its log ξ is 0.05 = 12 standard errors away)."""
    g = sp.Game(safe_set=Everywhere(), G_u=[[1.0]], Sigma=[[1.0]], R_u=1.0, eta=1.0, T=1.0, dt=dt,
                V=lambda x, t: x[0])
    x, tau = 0.2, 1.0
    N = round(tau / dt)
    var = dt ** 3 * (N - 1) * N * (2 * N - 1) / 6
    log_xi, u = -x * tau + var / 2, -dt * (N - 1)
    sol = sp.solve(g, [x], samples=N_EXIT, seed=33, proposal=None, engine=sp.EngineOptions(compaction=False), time_step=False)
    rel = sol.value_stderr / sol.lam
    assert abs(sol.log_xi - log_xi) < K * rel, (sol.log_xi, log_xi, rel)
    assert abs(sol.value - (-log_xi)) < K * sol.value_stderr
    assert abs(sol.u[0] - u) < K * sol.u_stderr[0], (sol.u, u, sol.u_stderr)
    if dt < 0.01:  # the continuum limit, discretization bias Δ/4 = 5e-4 in log ξ (0.1 standard error)
        assert abs(sol.log_xi - (-x * tau + tau ** 3 / 6)) < K * rel
        assert abs(sol.u[0] - (-tau)) < K * sol.u_stderr[0]


def test_equal_weights_give_exact_desirability():
    # V = psi = 0 and nowhere to exit: every weight is 1, so xi = 1, J = 0, ESS = N exactly
    g = sp.Game(safe_set=Everywhere(), G_u=[[1.0]], Sigma=[[0.7]], R_u=1.0, eta=1.0, T=1.0, dt=0.1)
    sol = sp.solve(g, [0.0], samples=512, seed=32, proposal=None, time_step=False)
    assert sol.xi == pytest.approx(1.0, abs=1e-6)
    assert sol.value == pytest.approx(0.0, abs=1e-6)
    assert sol.xi_stderr == pytest.approx(0.0, abs=1e-6)
    assert sol.ess == pytest.approx(512, rel=1e-5)
    # u = sigma m / sqrt(dt) with m the plain mean of the first-step normals; E u = 0
    assert sol.u[0] == pytest.approx(0.7 * sol.noise_mean[0] / np.sqrt(0.1), rel=1e-5)
    assert abs(sol.u[0]) < K * sol.u_stderr[0]


# ----------------------------------------- (c) unicycle scalar formulas
N_UNI = 4000


@pytest.mark.parametrize("gamma2", [2.0, 7.0])
def test_unicycle_matches_authors_scalar_formulas(unicycle_game, gamma2):
    g = unicycle_game(gamma2)
    sol = sp.solve(g, UNICYCLE_X0, samples=N_UNI, seed=41, proposal=None, engine=sp.EngineOptions(compaction=gamma2 == 2.0),
                   time_step=False)
    sigma, dt = 0.1, 0.01
    m = sol.noise_mean
    assert m.shape == (2,)
    u_ref = gamma2 / (gamma2 - 1) * sigma * m / np.sqrt(dt)
    v_ref = -1.0 / (gamma2 - 1) * sigma * m / np.sqrt(dt)
    np.testing.assert_allclose(sol.u, u_ref, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(sol.v, v_ref, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(sol.v, -sol.u / gamma2, rtol=1e-5, atol=1e-7)
    assert sol.lam == pytest.approx(sigma ** 2 / (1 - 1 / gamma2), rel=1e-9)
    assert sol.degenerate == (sol.ess < DEGENERATE_ESS)
    # SPEC §5: almost every uncontrolled path exits; S/lambda is far beyond exp's range
    assert sol.exit_fraction > 0.95
    assert sol.log_xi < -30 and np.isfinite(sol.log_xi)
    assert 1 <= sol.ess <= N_UNI


def test_unicycle_agent_speeds_up_towards_the_target(unicycle_game):
    """Heading 0 points at the target: the agent speeds up (u_x > 0), the adversary brakes.

    The weights are heavy-tailed here (at 4000 samples one seed's ESS ranges from about 5 to
    300, and an estimate carried by 5 paths can take either sign), so neither one estimate's
    delta-method standard error nor the mean of a few is a guide.  The claim is a sign test
    over 12 independent estimates: at least 10 positive has probability 1.9 % if u_x had
    median 0."""
    g = unicycle_game(2.0)
    sols = [sp.solve(g, UNICYCLE_X0, samples=N_UNI, seed=seed, proposal=None, time_step=False) for seed in range(100, 112)]
    u = np.array([s.u[0] for s in sols])
    v = np.array([s.v[0] for s in sols])
    assert np.sum(u > 0) >= 10
    np.testing.assert_array_equal(np.sign(v), -np.sign(u))  # v = -u / gamma^2 exactly
    assert np.median([s.ess for s in sols]) > 50  # typically 50-300 paths carry the estimate


def test_unicycle_bridge_is_trivial(unicycle_game):
    # the positions carry no noise: the bridge correction is exactly zero
    g = unicycle_game(2.0)
    assert g.bridge_is_trivial()
    a = sp.solve(g, UNICYCLE_X0, samples=N_UNI, seed=42, proposal=None, engine=sp.EngineOptions(bridge=True), time_step=False)
    b = sp.solve(g, UNICYCLE_X0, samples=N_UNI, seed=42, proposal=None, engine=sp.EngineOptions(bridge=False, compaction=False),
                 time_step=False)
    np.testing.assert_array_equal(a.u, b.u)
    assert (a.log_xi, a.exit_fraction, a.ess) == (b.log_xi, b.exit_fraction, b.ess)


# ------------------------------------------------ (d) pursuit-evasion
def test_pursuit_evasion_v_is_u_over_rv2(pursuit_game):
    g = pursuit_game
    assert not g.bridge_is_trivial()
    assert g.lam == pytest.approx(0.4, rel=1e-9)
    sol = sp.solve(g, PURSUIT_X0, samples=N_UNI, seed=51, proposal=None, time_step=False)
    np.testing.assert_allclose(sol.v, sol.u / 2.0, rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(sol.v_stderr, sol.u_stderr / 2.0, rtol=1e-5, atol=1e-8)
    # (with eta / lambda = 0.5 the policy is small, |u| ~ 0.3, against a stderr of 0.15 at 4000
    # samples: no directional claim is made here)
    assert 0.2 < sol.exit_fraction < 0.6 and sol.ess > 0.5 * N_UNI


def test_compaction_does_not_change_results(pursuit_game):
    """Dropping exited paths from the working set must not change a single number: the noise is a
    function of (key, path id, step) only.  (The Brownian bridge is active in this game.)  This is
    why the 1-D tests may use ``compaction=False``, which compiles several times faster."""
    a = sp.solve(pursuit_game, PURSUIT_X0, samples=N_UNI, seed=52, proposal=None, time_step=False)
    b = sp.solve(pursuit_game, PURSUIT_X0, samples=N_UNI, seed=52, proposal=None, engine=sp.EngineOptions(compaction=False),
                 time_step=False)
    for fa, fb in zip(_fields(a), _fields(b), strict=True):
        np.testing.assert_array_equal(fa, fb)


@pytest.mark.parametrize("runs,samples", [(4, 600), (1, 600), (3, 300)])
def test_grouped_working_set_does_not_change_results(pursuit_game, runs, samples):
    """A proposal's tables broadcast over equal blocks of one run each, with compaction inside the
    blocks (``EngineOptions.grouped``), give the numbers of the per-path gather and one flat working
    set, bit for bit: with whole runs per device, with one run split over the devices, and (falling
    back to the gather) where runs straddle devices.  Per-run tables differ, so a wrong group's row
    would show."""
    from saddlepath._engine.options import EngineOptions, device_count
    from saddlepath._engine.paths import group_block
    from saddlepath._estimate.estimator import Estimator

    g = pursuit_game
    rng = np.random.default_rng(3)
    alpha = jnp.asarray(rng.normal(0.0, 1.5, (runs, g.steps, g.k)), jnp.float32)
    x = np.tile(np.asarray(PURSUIT_X0, np.float32), (runs, 1)) + 0.02 * np.arange(runs)[:, None]
    ids, act = np.arange(runs, dtype=np.uint32) + 5, np.ones(runs, bool)
    out, few = {}, {}
    one = np.arange(runs) == runs - 1  # fewer than half the runs active: a grouped estimator runs flat
    for grouped in (True, False):
        est = Estimator(g.structure, runs, samples, EngineOptions(grouped=grouped, min_width=16), proposal=True,
                        defensive=0.1)
        P = g.parameters().pack(np.float32)
        out[grouped] = est(x, 20, ids, act, 52, alpha, params=P).host()
        few[grouped] = est(x, 20, ids, one, 52, alpha, params=P).host()
        assert (est._run_flat is not None) == (grouped and est.block is not None and runs > 2)
    for name in _present(few[True]):
        np.testing.assert_array_equal(np.asarray(few[True][name])[one], np.asarray(few[False][name])[one], err_msg=name)
    block = group_block(runs, samples, runs * samples, device_count(EngineOptions()))
    if device_count(EngineOptions()) == 2:  # the layouts named above
        assert (block is None) == (runs == 3)
    assert 0.05 < np.min(out[True]["exit_fraction"]) and np.max(out[True]["exit_fraction"]) < 0.95
    assert runs == 1 or np.ptp(out[True]["log_xi"]) > 0  # the runs' tables differ
    for name in _present(out[True]):
        np.testing.assert_array_equal(np.asarray(out[True][name]), np.asarray(out[False][name]), err_msg=name)


def test_sub_batches_skip_inactive_runs(pursuit_game):
    """A sub-batched estimator packs the active runs into as few calls as hold them: the runs'
    numbers are those of the call with every run active, bit for bit, and one call is made."""
    from saddlepath._engine.options import EngineOptions, device_count
    from saddlepath._estimate.estimator import Estimator, _packing

    g, S = pursuit_game, 256
    opts = EngineOptions(batch_limit=S * 2 // device_count(EngineOptions()))  # two runs per call
    est = Estimator(g.structure, 4, S, opts)
    assert est.runs_per_call == 2
    P = g.parameters().pack(np.float32)
    x = np.tile(np.asarray(PURSUIT_X0, np.float32), (4, 1)) + 0.03 * np.arange(4)[:, None]
    ids = np.arange(4, dtype=np.uint32) + 9
    full = est(x, 10, ids, np.ones(4, bool), 77, params=P).host()
    calls = []
    real = est._call
    est._call = lambda *a: calls.append(1) or real(*a)
    part = est(x, 10, ids, np.array([False, False, True, False]), 77, params=P).host()
    assert len(calls) == 1
    for name in _present(full):
        np.testing.assert_array_equal(np.asarray(part[name])[2], np.asarray(full[name])[2], err_msg=name)
    order, back = _packing(np.array([False, True, False, True]), 2)  # no slot to spare: every run
    np.testing.assert_array_equal(order, np.arange(4))
    order, back = _packing(np.array([False, False, False, True, False]), 2)  # one call, a spare slot
    np.testing.assert_array_equal(order, [3, 0])
    np.testing.assert_array_equal(back, [1, 1, 1, 0, 1])


def test_group_block_layouts():
    from saddlepath._engine.paths import group_block

    assert group_block(4, 300, 1200, 2) == 300  # two runs per device
    assert group_block(1, 600, 600, 2) == 300  # one run over both devices
    assert group_block(3, 300, 900, 2) is None  # a run straddles the devices
    assert group_block(2, 300, 602, 2) is None  # padding
    assert group_block(5, 64, 320, 1) == 64


@pytest.mark.parametrize("t", [0.0, 0.37])
def test_count_every_does_not_change_results(pursuit_game, t):
    """Counting the alive paths every few steps only delays compaction and the end of the loop
    (the extra steps past T are masked): every number stays the same, also where the remaining
    steps are not a multiple of the block."""
    from saddlepath._engine.options import EngineOptions
    from saddlepath._estimate.estimator import get_estimator

    k0 = int(round(t / pursuit_game.dt))
    x = np.asarray([PURSUIT_X0], np.float32)
    out = []
    for every in (1, 3, 8):
        est = get_estimator(pursuit_game, 1, N_UNI, EngineOptions(count_every=every))
        out.append(est(x, k0, np.zeros(1, np.uint32), np.ones(1, bool), 52).host())
    assert out[0]["exit_fraction"][0] > 0
    for other in out[1:]:
        for name in _present(out[0]):
            np.testing.assert_array_equal(np.asarray(other[name]), np.asarray(out[0][name]), err_msg=name)
    with pytest.raises(ValueError, match="count_every"):
        get_estimator(pursuit_game, 1, 64, EngineOptions(count_every=0))(x, 0, np.zeros(1, np.uint32),
                                                                          np.ones(1, bool), 1)


def test_rollout_sums_do_not_depend_on_count_every(pursuit_game):
    """The per-step sums of the cross-entropy update: a masked step past T adds nothing (it used
    to be able to overwrite step N − 1's sums with zeros)."""
    from saddlepath._engine.options import EngineOptions
    from saddlepath._engine.paths import PathInputs, build_paths

    g = pursuit_game
    P = 512
    x = np.tile(np.asarray(PURSUIT_X0, np.float32), (P, 1))
    ids = np.arange(P, dtype=np.uint32)
    group = (ids % 2).astype(np.int32)
    alpha = jnp.full((2, g.steps, g.k), 0.3, jnp.float32)
    out = []
    inputs = PathInputs(key=np.uint32(5), alpha=alpha, eta=jnp.float32(g.eta),
                           sigma=jnp.asarray(g.parameters().Sigma, jnp.float32), tau=jnp.float32(0.0),
                           first=jnp.float32(g.dt))
    for every in (1, 8):
        fn = build_paths(g.structure, P, EngineOptions(count_every=every, devices=1), proposal=True, accumulate=2)
        run = jax.jit(lambda *a, fn=fn: (lambda r: (r.cost, r.sums))(fn(*a)))
        out.append(run(x, np.ones(P, bool), ids, g.steps - 13, inputs, group, np.ones(P, np.float32),
                       np.ones(P, np.float32)))
    for name in ("num", "den", "dc"):
        np.testing.assert_array_equal(np.asarray(out[0][1][name]), np.asarray(out[1][1][name]))
    assert np.asarray(out[0][1]["den"])[:, -1].sum() > 0  # the last step has running paths
    np.testing.assert_array_equal(np.asarray(out[0][0]), np.asarray(out[1][0]))


def test_alive_first_is_the_stable_partition():
    """The O(P) compaction order equals ``argsort(~alive, stable=True)[:width]`` (the sort it replaced)."""
    from saddlepath._engine.paths import _alive_first

    rng = np.random.default_rng(3)
    for P, p, width in [(1, 0.5, 1), (7, 0.0, 3), (7, 1.0, 4), (500, 0.3, 250), (513, 0.9, 256)]:
        alive = jnp.asarray(rng.random(P) < p)
        expect = np.argsort(~np.asarray(alive), kind="stable")[:width]
        np.testing.assert_array_equal(np.asarray(_alive_first(alive, width)), expect)


def test_sub_batched_estimator_matches_one_call(pursuit_game):
    """A many-run estimator called on sub-batches of whole runs (``EngineOptions.batch_limit``)
    simulates exactly the same paths (exit fractions equal) and gives the same estimates up to
    float32 rounding of the per-run reductions; an inactive run stays inactive, the last
    sub-batch is padded, and the proposal's per-run ``alpha`` is split with its runs."""
    from saddlepath._engine.options import EngineOptions
    from saddlepath._estimate.estimator import get_estimator

    R, S = 5, 600
    x = np.tile(np.asarray(PURSUIT_X0, np.float32), (R, 1))
    x[:, 0] += np.linspace(0.0, 0.02, R, dtype=np.float32)
    active = np.ones(R, bool)
    active[2] = False
    ids = np.arange(R, dtype=np.uint32) + 10
    rng = np.random.default_rng(0)
    alpha = jnp.asarray(0.3 * rng.standard_normal((R, pursuit_game.steps, pursuit_game.k)), jnp.float32)
    for proposal in (False, True):
        one = get_estimator(pursuit_game, R, S, EngineOptions(batch_limit=None), proposal=proposal)
        sub = get_estimator(pursuit_game, R, S, EngineOptions(batch_limit=S), proposal=proposal)
        assert one.runs_per_call == R and sub.runs_per_call == 2 and sub.runs == R
        a = one(x, 4, ids, active, 99, alpha if proposal else None)
        b = sub(x, 4, ids, active, 99, alpha if proposal else None)
        assert _present(a) == _present(b)
        np.testing.assert_array_equal(np.asarray(a.exit_fraction), np.asarray(b.exit_fraction))
        for name in _present(a):
            va, vb = np.asarray(a[name]), np.asarray(b[name])
            assert va.shape == vb.shape, name
            np.testing.assert_allclose(vb, va, rtol=2e-5, atol=1e-6, equal_nan=True, err_msg=name)
        assert np.isnan(np.asarray(b.u)[2]).all() and np.isfinite(np.asarray(b.u)[[0, 1, 3, 4]]).all()
    with pytest.raises(ValueError, match="batch_limit"):
        get_estimator(pursuit_game, R, S, EngineOptions(batch_limit=0))


def _present(res) -> list[str]:
    """The fields an estimator call computed."""
    return [name for name in res._fields if res[name] is not None]


# --------------------------------------------------- (e) reproducibility
def _fields(s):
    return (s.u, s.v, s.xi, s.log_xi, s.value, s.xi_stderr, s.u_stderr, s.ess, s.exit_fraction, s.noise_mean)


def test_same_seed_same_result_different_seed_differs(unicycle_game, bm_game):
    for g, x, kw in [(unicycle_game(2.0), UNICYCLE_X0, dict(samples=N_UNI)),
                     (bm_game, np.array([0.0]), dict(samples=N_XI, engine=sp.EngineOptions(compaction=False)))]:
        a = sp.solve(g, x, seed=7, **kw, proposal=None, time_step=False)
        b = sp.solve(g, x, seed=7, **kw, proposal=None, time_step=False)
        c = sp.solve(g, x, seed=8, **kw, proposal=None, time_step=False)
        for fa, fb in zip(_fields(a), _fields(b), strict=True):
            np.testing.assert_array_equal(fa, fb)
        assert not np.array_equal(a.noise_mean, c.noise_mean)
        assert a.log_xi != c.log_xi
        assert not np.array_equal(a.u, c.u)


# ------------------------------------------------------- (f) no recompile
def test_later_times_states_and_seeds_do_not_recompile(unicycle_game):
    g = unicycle_game(2.0)
    sp.solve(g, UNICYCLE_X0, t=0.0, samples=N_UNI, seed=0, proposal=None, time_step=False)
    before = trace_count()
    for t, x, seed in [(1.0, UNICYCLE_X0, 0), (5.0, UNICYCLE_X0, 1), (9.99, UNICYCLE_X0, 2),
                       (0.3, np.array([-0.05, -0.05, 0.1, 0.5]), 3)]:
        sol = sp.solve(g, x, t=t, samples=N_UNI, seed=seed, proposal=None, time_step=False)
        assert sol.t == pytest.approx(t)
        assert np.isfinite(sol.log_xi)
    assert trace_count() == before
    # a new game is a new program: that one compiles (the counter works)
    tiny = sp.Game(safe_set=HalfSpace([1.0], 1.0), G_u=[[1.0]], Sigma=[[1.0]], R_u=1.0, eta=1.0, T=1.0, dt=0.5)
    sp.solve(tiny, [0.0], samples=8, proposal=None, engine=sp.EngineOptions(compaction=False), time_step=False)
    assert trace_count() > before  # the estimate's program, and the verdict's per-path check batch


def test_shrinking_horizon_raises_xi(bm_agent):
    # fewer remaining steps, fewer exits: the estimate follows the exact P(tau) at each t
    xs = []
    for t in (0.0, 0.5, 0.9, 0.99):
        sol = sp.solve(bm_agent, [0.0], t=t, samples=N_XI, seed=61, proposal=None, engine=sp.EngineOptions(compaction=False),
                       time_step=False)
        p = p_exit_halfline(B, SIG, T1 - t)
        assert abs(sol.exit_fraction - p) < K * binomial_se(max(p, 1e-12), N_XI) + 1 / N_XI
        xs.append(sol.xi)
    assert xs == sorted(xs)


# ------------------------------------------------------ (g) degenerate
def test_degenerate_weights_are_flagged_and_finite():
    """ψ = 200 + 1000 x² at λ = 1: w ∝ e^{−1000 x_T²} with x_T ~ N(0, 1) puts all weight on the
    few paths ending nearest 0 (x_T ~ N(0, 0.75): expected ESS/N = sqrt(3001)/1501 = 0.036), and every
    weight underflows float32.  With 64 samples ESS < 10; with 8192 it is ~300."""
    g = sp.Game(safe_set=Everywhere(), G_u=[[1.0]], G_v=[[1.0]], R_v=4.0, Sigma=[[np.sqrt(0.75)]], R_u=1.0,
                eta=1.0, T=1.0, dt=0.1, psi=lambda x: 200.0 + 1000.0 * x[0] ** 2)
    assert g.lam == pytest.approx(1.0, rel=1e-9)
    few = sp.solve(g, [0.0], samples=64, seed=71, proposal=None, time_step=False)
    assert few.ess < DEGENERATE_ESS
    assert few.degenerate
    assert any("effective sample size" in w for w in few.warnings)
    for v in (*_fields(few), few.value_stderr, few.v_stderr):
        assert np.all(np.isfinite(v)), v
    many = sp.solve(g, [0.0], samples=8192, seed=71, proposal=None, engine=sp.EngineOptions(compaction=False), time_step=False)
    assert not many.degenerate and not any("effective sample size" in w for w in many.warnings)
    assert many.ess > 100
    # exact: log xi = -200 - 0.5 log(1 + 2000 * sigma^2 * tau) with sigma^2 tau = 0.75
    exact = -200.0 - 0.5 * np.log(1 + 2000 * 0.75)
    assert abs(many.log_xi - exact) < K * many.value_stderr / many.lam


# ------------------------------------------------------- (h) bad input
@pytest.mark.parametrize(
    "x, t, match",
    [
        ([1.0], None, "outside the safe set"),  # on the boundary: the set is open
        ([1.5], None, "outside the safe set"),
        ([0.0, 0.0], None, r"shape \(1,\)"),
        (0.0, None, r"shape \(1,\)"),
        ([[0.0]], None, r"shape \(1,\)"),
        ([np.nan], None, "not finite"),
        ([0.0], -0.1, r"outside \[t0, T\)"),
        ([0.0], 1.0, r"outside \[t0, T\)"),
        ([0.0], 2.0, r"outside \[t0, T\)"),
        ([0.0], np.nan, r"outside \[t0, T\)"),
        ([0.0], 1.0 - 1e-9, "leaves no step"),  # within 10⁻⁶ Δ of T: that grid point, which leaves no step
    ],
)
def test_bad_state_or_time_raises(coarse_bm, x, t, match):
    with pytest.raises(ValueError, match=match):
        sp.solve(coarse_bm, x, t=t, samples=16, proposal=None, time_step=False)


def test_times_between_grid_points_are_estimated_there(coarse_bm):
    """A time between grid points is no error: the paths start there (on the grid shifted to it, the last
    step shortened to end at T), so the estimate differs from both neighbouring grid points' and sits
    between them (ξ falls as the remaining time grows)."""
    mid = sp.solve(coarse_bm, [0.0], t=0.55, samples=4000, seed=2, time_step=False)
    lo, hi = (sp.solve(coarse_bm, [0.0], t=t, samples=4000, seed=2, time_step=False) for t in (0.5, 0.6))
    assert mid.t == pytest.approx(0.55) and lo.xi < mid.xi < hi.xi
    assert sp._estimate.inputs.time_index(coarse_bm, 0.5) == 5
    with pytest.raises(ValueError, match="not on the time grid"):
        sp._estimate.inputs.time_index(coarse_bm, 0.55)


def test_too_few_samples_raise(coarse_bm):
    with pytest.raises(ValueError, match="at least 2"):
        sp.solve(coarse_bm, [0.0], samples=1, proposal=None, time_step=False)


@pytest.mark.parametrize(
    "kw",
    [
        dict(f=lambda x, t: 1e6 * x ** 3),  # finite at construction, overflows float32 in two steps from x = 1
        dict(V=lambda x, t: jnp.exp(jnp.exp(10.0 * x[0]))),  # finite near the sampled state, inf at x = 1
    ],
)
def test_blow_up_during_rollout_raises_floating_point_error(kw):
    g = sp.Game(safe_set=Everywhere(), G_u=[[1.0]], Sigma=[[0.1]], R_u=1.0, eta=1.0, T=1.0, dt=0.1, **kw)
    with pytest.raises(FloatingPointError, match="non-finite"):
        sp.solve(g, [1.0], samples=64, proposal=None, time_step=False)
