"""The interval game's closed form, the sampled-data (held-decision) reference and the PDE's boundary-layer checks.

References are exact or computed independently of the code under test: the closed form against the
finite-difference solver (``pde.solve``, its error measured from an ``h``/``2h`` pair) and against
the path-integral estimator (``saddlepath.solve``, within 4 of its own standard errors); the sine
series against the images; the transition-kernel chain against a NumPy Monte Carlo of the held loop
written here (exact Brownian steps with drift, a Brownian-bridge exit check per boundary) within 4
binomial standard errors plus the chain's own error estimate.  Seeds are fixed.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from scipy.special import ndtr

import saddlepath as sp
from saddlepath import pde
from saddlepath.examples import EXAMPLES, START, corridor, get, interval, pursuit_evasion
from saddlepath.examples.corridor import corridor_cost, corridor_terminal_cost
from saddlepath.examples.interval import (
    exit_probability,
    interval_failure_probability,
    interval_grad_log_xi,
    interval_params,
    interval_saddle_drift,
    interval_xi,
    survival,
    survival_gradient,
)
from saddlepath.pde.sampled_data import fejer_rule, killed_kernel, reweighted_noise_mean
from saddlepath.sets import Box

BOUNDS = [(-1.1, 1.1)]


# --------------------------------------------------------------------------- the games
def test_games_lambda_and_registry():
    """λ = σ²/(1 − 1/γ²) from Game.lam; the defaults' η/λ; both games registered with a start state inside."""
    for kw in ({}, dict(sigma=0.7, gamma2=3.0, eta=5.0)):
        g = interval(**kw)
        s, g2 = kw.get("sigma", 1.0), kw.get("gamma2", 2.0)
        assert g.lam == pytest.approx(s**2 / (1 - 1 / g2), rel=1e-12)
    g = interval()
    assert g.eta / g.lam == pytest.approx(12.0)
    assert interval_params(g).q == pytest.approx(math.exp(-12.0), rel=1e-12)
    c = corridor()
    assert c.lam == pytest.approx(0.25 / 0.5, rel=1e-12) and c.eta / c.lam == pytest.approx(16.0)
    for name in ("interval", "corridor"):
        ex = get(name)
        assert EXAMPLES[name] is ex.factory and ex.factory().safe_set.contains(np.array(START[name]))
    # the corridor's callables are module-level functions: the same objects for every game
    assert corridor().V is corridor_cost and corridor(sigma=0.3).psi is corridor_terminal_cost
    assert corridor(pull=False).V is None
    assert c.safe_set.contains(np.array([0.3, 0.2])) and not c.safe_set.contains(np.array([0.8, 0.05]))
    with pytest.raises(ValueError, match="gamma2"):
        interval(gamma2=1.0)
    with pytest.raises(ValueError, match="gamma2"):
        corridor(gamma2=0.5)
    with pytest.raises(ValueError, match="interval"):
        interval_xi(pursuit_evasion(), 0.0)


# --------------------------------------------------------------------------- the closed form
def test_sine_and_image_series_agree():
    """Where both converge (σ²τ/L² from 0.0025 to 0.5) the two series agree to round-off, S and ∂S alike."""
    x = np.linspace(-1.0, 1.0, 41)
    for tau in (0.01, 0.05, 0.2, 0.5, 2.0):
        for fn in (survival, survival_gradient, exit_probability):
            a, b = fn(x, tau, -1.0, 1.0, 1.0, "sine"), fn(x, tau, -1.0, 1.0, 1.0, "images")
            assert np.max(np.abs(a - b)) < 2e-15 * max(1.0, np.max(np.abs(b))), (fn.__name__, tau)
    # "auto" switches between them; both ends agree with it
    for tau in (1e-6, 0.1, 3.0):
        np.testing.assert_allclose(survival(x, tau, -1.0, 1.0, 1.0), survival(x, tau, -1.0, 1.0, 1.0, "images"),
                                   rtol=0, atol=5e-15)


def test_survival_limits_and_independent_forms():
    """Exit probability at small τ = the reflection principle at both ends (4Φ(−d/s) from the middle), to
    relative 1e-12 where it is 10⁻²³; S(τ = 0) = 1 inside, S = 0 outside; symmetric; d/dx by differences."""
    s = math.sqrt(0.01)
    assert exit_probability(0.0, 0.01, -1, 1, 1.0) == pytest.approx(4 * ndtr(-1 / s), rel=1e-12)
    assert exit_probability(0.5, 0.01, -1, 1, 1.0) == pytest.approx(2 * ndtr(-0.5 / s) + 2 * ndtr(-1.5 / s),
                                                                    rel=1e-12)
    np.testing.assert_array_equal(survival([-1.5, -1.0, 0.3, 1.0, 2.0], 0.0, -1, 1, 1.0), [0, 0, 1, 0, 0])
    x = np.linspace(-0.99, 0.99, 23)
    np.testing.assert_allclose(survival(x, 0.3, -1, 1, 1.0), survival(-x, 0.3, -1, 1, 1.0), atol=1e-15)
    e = 1e-6
    for tau in (0.003, 0.3):
        fd = (survival(x + e, tau, -1, 1, 1.0) - survival(x - e, tau, -1, 1, 1.0)) / (2 * e)
        np.testing.assert_allclose(survival_gradient(x, tau, -1, 1, 1.0), fd, rtol=1e-6, atol=1e-7)
    with pytest.raises(ValueError, match="method"):
        survival(0.0, 0.1, -1, 1, 1.0, method="fourier")
    with pytest.raises(ValueError, match="non-negative"):
        survival(0.0, -0.1, -1, 1, 1.0)
    with pytest.raises(ValueError, match="exceed"):
        interval_xi(interval(), 0.0, 1.5)


def test_closed_form_against_pde_solve():
    """ξ and the saddle drift σ²∂log ξ against the finite-difference solver (an independent method) at
    several (x, t), within the solver's error measured from an h/2h pair (second order, so |ξ_h − ξ_2h|
    over-estimates the error of ξ_h by about 3).  Measured: max |ξ_h − exact| 1.8e-6 at t = 0 and 5.7e-5 at
    t = 0.9, each a third of |ξ_h − ξ_2h|."""
    g = interval()
    fine = pde.solve(g, BOUNDS, (441,), time_steps=400)
    coarse = pde.solve(g, BOUNDS, (221,), time_steps=200)
    X = np.array([[-0.8], [-0.3], [0.0], [0.45], [0.9]])
    for t in (0.0, 0.5, 0.9):
        exact = interval_xi(g, X[:, 0], t)
        err = np.abs(fine.xi(X, t) - coarse.xi(X, t))
        assert np.all(np.abs(fine.xi(X, t) - exact) <= err + 1e-12), (t, fine.xi(X, t) - exact, err)
        # the drift at nodes away from the walls (interpolation of ∂ξ is second order there)
        Xd = np.array([[-0.5], [0.2], [0.6]])
        u, v = fine.controls(Xd, t)
        uc, vc = coarse.controls(Xd, t)
        drift, err_d = (u + v)[:, 0], np.abs((u + v) - (uc + vc))[:, 0]
        assert np.all(np.abs(drift - interval_saddle_drift(g, Xd[:, 0], t)) <= err_d + 1e-10), t
    np.testing.assert_allclose(interval_saddle_drift(g, X[:, 0], 0.2),
                               interval_params(g).sigma ** 2 * interval_grad_log_xi(g, X[:, 0], 0.2), rtol=1e-15)


@pytest.fixture(scope="module")
def default_game():
    """The default interval game, shared so that its estimator compiles once."""
    return interval()


@pytest.mark.parametrize("x, t", [(0.0, 0.0), (0.95, 0.5)])
def test_failure_probability_and_noise_mean_against_path_integral(default_game, x, t):
    """P* = q(1 − S)/ξ against saddlepath.solve's failure_probability within 4 of its standard errors
    (measured: 1.033e-5 ± 1.1e-7 against 1.043e-5 from the start; 1.080e-4 ± 2.4e-6 against 1.070e-4 at
    x = 0.95, t = 0.5); the estimator's m = Σwε⁰/Σw against the quadrature of reweighted_noise_mean (its
    infinite-sample limit; measured −1.173 ± 0.015 against −1.154 at x = 0.95), and u* + v* = σ m/√Δ
    (SPEC §3: u* = γ²/(γ²−1)·σm/√Δ, v* = −1/(γ²−1)·σm/√Δ)."""
    g = default_game
    sol = sp.solve(g, [x], t, samples=40_000, seed=3, engine=sp.EngineOptions(dtype="float64"), time_step=False)
    p_star = float(interval_failure_probability(g, x, t))
    assert abs(sol.failure_probability - p_star) <= 4 * sol.failure_probability_stderr, (sol.failure_probability,
                                                                                           p_star)
    sigma, h, g2 = 1.0, g.dt, 2.0
    m = float(sol.noise_mean[0])
    np.testing.assert_allclose(sol.u[0] + sol.v[0], sigma * m / math.sqrt(h), rtol=1e-10)
    np.testing.assert_allclose(sol.u[0], g2 / (g2 - 1) * sigma * m / math.sqrt(h), rtol=1e-10)
    m_se = float(sol.u_stderr[0]) * math.sqrt(h) * (g2 - 1) / (g2 * sigma)
    m_exact = float(reweighted_noise_mean(g, x, t))
    assert abs(m - m_exact) <= 4 * m_se, (m, m_exact, m_se)


# --------------------------------------------------------------------------- the sampled-data reference
def test_killed_kernel_against_half_line_formula():
    """Mass of the killed kernel with a constant drift, from near one end (the other is 20 noise steps away),
    against the Bachelier–Lévy survival of a half-line, 1 − Φ((−d−μτ)/s) − e^{−2μd/σ²} Φ((−d+μτ)/s), to
    1e-12, for drifts towards the wall, away from it, and large (a step of 10 noise steps, still 8 short of
    the far end)."""
    sigma, tau = 1.0, 0.01
    z, w = fejer_rule(400, -1.0, 1.0)
    d = np.array([0.003, 0.03, 0.1, 0.2])
    for mu in (-30.0, 0.0, 5.0, 100.0):
        s = sigma * math.sqrt(tau)
        mass = killed_kernel(-1.0 + d, np.full(d.size, mu), z, tau, -1.0, 1.0, sigma) @ w
        half = 1 - ndtr((-d - mu * tau) / s) - np.exp(-2 * mu * d / sigma**2) * ndtr((-d + mu * tau) / s)
        np.testing.assert_allclose(mass, half, rtol=0, atol=1e-12)
    # zero drift, long time: the closed-form survival
    x = np.array([-0.9, 0.0, 0.4])
    np.testing.assert_allclose(killed_kernel(x, np.zeros(3), z, 0.7, -1, 1, 1.0) @ w, survival(x, 0.7, -1, 1, 1.0),
                               atol=1e-13)


def _held_monte_carlo(game, x0: float, period: float, drift, paths: int, seed: int) -> tuple[float, float]:
    """The held loop simulated directly: over each period x ← x + b(x_k, t_k)τ + σ√τ ε, killed if outside or,
    between two safe points, with the Brownian-bridge probability 1 − (1 − e^{−2d₀d₁/(σ²τ)})(1 − ...) for the
    two ends (exact for one end; the bridge reaching both ends within one period is negligible here)."""
    p = game.params
    lo, hi, sigma = p["lo"], p["hi"], p["sigma"]
    rng = np.random.default_rng(seed)
    x = np.full(paths, float(x0))
    alive = np.ones(paths, dtype=bool)
    times = np.append(np.arange(p["t0"], p["T"] - 1e-12, period), p["T"])
    for t0, t1 in zip(times[:-1], times[1:]):
        tau = t1 - t0
        idx = np.flatnonzero(alive)
        xa = x[idx]
        x1 = xa + drift(xa, float(t0)) * tau + sigma * math.sqrt(tau) * rng.standard_normal(idx.size)
        inside = (x1 > lo) & (x1 < hi)
        stay = np.ones(idx.size)
        for d0, d1 in ((xa - lo, x1 - lo), (hi - xa, hi - x1)):
            stay *= 1 - np.exp(-2 * np.maximum(d0, 0) * np.maximum(d1, 0) / (sigma**2 * tau))
        failed = ~inside | (rng.random(idx.size) >= stay)
        alive[idx[failed]] = False
        x[idx] = x1
    fail = 1 - alive.mean()
    return float(fail), math.sqrt(fail * (1 - fail) / paths)


def test_chain_against_monte_carlo_of_the_held_loop():
    """The exact saddle drift held over Δ_d = 2 dt: the transition-kernel chain against 10⁵ simulated runs.
    Measured: chain 0.09818 (error estimate 3e-6), Monte Carlo 0.0980 ± 0.0009."""
    g = interval()
    ref = pde.held_failure_probability(g, 0.0, 2 * g.dt, "saddle")
    mc, se = _held_monte_carlo(g, 0.0, 2 * g.dt, pde.exact_drift(g), paths=100_000, seed=7)
    assert ref.decisions == 50 and ref.error < 1e-4
    assert abs(ref.probability - mc) <= 4 * se + ref.error, (ref, mc, se)
    # the held loop fails far more often than the saddle point itself
    assert ref.probability > 1000 * interval_failure_probability(g, 0.0)


def test_reweighted_drift_quadrature_and_held_loop():
    """The quadrature of m converges (64 vs 256 Gauss–Legendre nodes: 1e-13 measured); its drift σm/√h is
    bounded (measured |m| ≤ 1.57: at a wall ξ̃ grows like ε², and E[ε³; ε>0]/E[ε²; ε>0] = 1.60) where the
    exact drift is not; held over Δ_d = 4 dt both loops fail at rates
    far above P* (measured: exact 0.141, reweighted 0.151, P* 1.0e-5)."""
    g = interval()
    z, _ = fejer_rule(100, -1.0, 1.0)
    for t in (0.0, 0.6, 0.98):
        a, b = reweighted_noise_mean(g, z, t), reweighted_noise_mean(g, z, t, order=256)
        assert np.max(np.abs(a - b)) < 1e-12, t
        assert np.max(np.abs(a)) < 2 * math.sqrt(2 / math.pi)
    near = np.array([-0.999, 0.999])
    assert np.all(np.abs(interval_saddle_drift(g, near, 0.0)) > 900)
    assert np.all(np.abs(pde.reweighted_drift(g)(near, 0.0)) < 16)
    held = {d: pde.held_failure_probability(g, 0.0, 4 * g.dt, d) for d in ("saddle", "reweighted")}
    p_star = float(interval_failure_probability(g, 0.0))
    for r in held.values():
        assert r.decisions == 25 and r.error < 1e-5 and r.probability > 1e3 * p_star


def test_sampled_data_rejects_other_games():
    g = interval()
    with pytest.raises(ValueError, match="multiple of game.dt"):
        pde.held_failure_probability(g, 0.0, 0.015)
    with pytest.raises(ValueError, match="inside"):
        pde.held_failure_probability(g, 1.2, 0.01)
    with pytest.raises(ValueError, match="time step"):
        pde.held_failure_probability(g, 0.0, 0.01, t=0.005)
    with pytest.raises(ValueError, match="drift must be"):
        pde.held_failure_probability(g, 0.0, 0.01, "greedy")
    with pytest.raises(ValueError, match="1-D"):
        pde.held_failure_probability(pursuit_evasion(), [0.3, 0.3], 0.01)
    drifting = sp.Game(safe_set=Box([-1.0], [1.0]), G_u=np.eye(1), Sigma=np.eye(1), R_u=np.eye(1), eta=1.0, T=1.0,
                       dt=0.01, f=lambda x, t: 0.3 + 0 * x)
    with pytest.raises(ValueError, match="f = 0"):
        pde.held_failure_probability(drifting, 0.0, 0.01, lambda X, t: 0 * X)
    with pytest.raises(ValueError, match="interval"):
        pde.held_failure_probability(drifting.replace(f=None), 0.0, 0.01, "saddle")  # no closed form of ξ
    # any held drift on a driftless interval game works: zero drift is the uncontrolled exit probability
    r = pde.held_failure_probability(drifting.replace(f=None), 0.0, 0.05, lambda X, t: 0 * X)
    assert r.probability == pytest.approx(float(exit_probability(0.0, 1.0, -1, 1, 1.0)), abs=1e-10)


# --------------------------------------------------------------------------- the PDE's boundary-layer checks
def test_pde_warns_where_the_layer_is_unresolved():
    """η/λ = 12 on h = 0.025: the wall Péclet number is ~2400, the Kolmogorov probability 0.055 against
    P* = 1.0e-5; the check warns, names a spacing, and ζ/ξ (the exact identity on the same grid) is right to
    2e-4 (measured 1.4e-4).  Controls read next to the wall warn too, in the interior they do not."""
    g = interval()
    with pytest.warns(RuntimeWarning, match=r"does not resolve the boundary layer.*needs h ≲"):
        fp = pde.failure_probability(g, BOUNDS, (89,))
    res = fp.info["resolution"]
    assert not res["resolved"] and res["peclet"] > 1000 and res["h_needed"][0] < 1e-3 * res["h"][0]
    p_star = float(interval_failure_probability(g, 0.0))
    assert fp.saddle_reference([0.0]) == pytest.approx(p_star, rel=2e-4)
    with pytest.warns(RuntimeWarning, match="disagrees with the exact saddle identity"):
        assert fp.probability([0.0]) > 1000 * p_star
    sol = fp.solution
    assert sol.info["resolution"]["resolved"] is False
    with pytest.warns(RuntimeWarning, match="next to the exit boundary"):
        sol.controls([[0.99]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sol.controls([[0.0], [0.5]])


def test_pde_does_not_warn_where_the_layer_is_resolved():
    """η/λ = 1 on h = 0.025: wall Péclet number 0.025 at t0, the Kolmogorov probability within 4 % of the
    closed form (measured 3.6 %; it converges at first order, 0.55 % at h = 0.0016), no warning."""
    g = interval(eta=2.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fp = pde.failure_probability(g, BOUNDS, (89,))
        p = fp.probability([0.0])
        fp.solution.controls([[0.99], [0.0]])
    assert fp.info["resolution"]["resolved"] and fp.info["resolution"]["peclet"] < 0.05
    p_star = float(interval_failure_probability(g, 0.0))
    assert abs(p / p_star - 1) < 0.04
    assert fp.saddle_reference([0.0]) == pytest.approx(p_star, rel=2e-4)


def test_corridor_saddle_point_is_safe_and_its_pde_check_warns():
    """The corridor (η/λ = 16, V, ψ ≥ 0): from the start P* = ζ/ξ obeys P* ≤ e^{−η/λ}/ξ (ζ ≤ q because
    V ≥ 0) and is of order 10⁻⁵ (measured 3.7e-5 both at h = 0.01 and at h = 0.04 here), while the Kolmogorov
    solve with the saddle drift cannot resolve the walls' layer on this grid and says so."""
    g = corridor()
    x0 = np.array(START["corridor"])
    with pytest.warns(RuntimeWarning, match="does not resolve the boundary layer"):
        fp = pde.failure_probability(g, [(-0.04, 2.04), (-0.28, 0.28)], (53, 15))
    xi, q = float(fp.solution.xi(x0)), fp.solution.exit_value
    p_star = float(fp.saddle_reference(x0))
    assert 0 < p_star <= q / xi and p_star < 1e-4, (p_star, q / xi)
    assert fp.info["resolution"]["peclet"] > 100
