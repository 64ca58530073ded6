"""The finite-difference reference solver (:mod:`saddlepath.pde`) and the Monte Carlo estimates against it.

Grid-refinement tests compare with closed forms and check the *observed*
order of convergence ``log2(e_h / e_{h/2})``; the bounds below bracket what was
measured (recorded next to each test) with a margin, and every one of them fails
for a scheme of the wrong order.  With ``V = ψ = 0`` the path cost is ``η`` on
exit and 0 otherwise, so ``ξ = 1 − P_exit (1 − e^{−η/λ})`` with ``P_exit`` the
exit probability of Brownian motion ``dx = f dt + σ dw``:

* interval ``(a, b)``, ``μ = 0``: ``1 − P_exit = Σ_{k odd} 4/(kπ) sin(kπ y/L) exp(−k²π²σ²τ/(2L²))``,
  ``y = x − a``, ``L = b − a``;
* half-line ``x < c`` with drift ``μ`` (Bachelier--Lévy; reflection principle at ``μ = 0``):
  ``P_exit = Φ((μτ − d)/(σ√τ)) + e^{2μd/σ²} Φ((−d − μτ)/(σ√τ))``, ``d = c − x``;
* disk of radius ``R`` in 2-D (radial problem): ``1 − P_exit = Σ_k 2 J₀(j_k r/R)/(j_k J₁(j_k)) e^{−j_k²σ²τ/(2R²)}``;
* ball of radius ``R`` in 3-D: ``1 − P_exit = Σ_k 2(−1)^{k+1} R/(kπr) sin(kπr/R) e^{−k²π²σ²τ/(2R²)}``;
* no exit, ``ψ = xᵀQx``, constant ``V``, correlated noise ``A = ΣΣᵀ`` (tests the cross
  terms): ``ξ = e^{−Vτ/λ} det(I + 2τAP)^{−1/2} exp(−xᵀP(I + 2τAP)⁻¹x)``, ``P = Q/λ``.

Monte Carlo checks (pursuit--evasion, ``T = 1``) use fixed seeds and 4 reported
standard errors plus the PDE's own error estimated from a refinement pair
(``|ξ_h − ξ_2h|``, which over-estimates the error of ``ξ_h`` by about 3 for a
second-order scheme).
"""

from __future__ import annotations

import time

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import j0, j1, jn_zeros
from scipy.stats import norm

import saddlepath as sp
from saddlepath import pde
from saddlepath.examples import pursuit_evasion
from saddlepath.game import Game
from saddlepath.sets import Ball, Box, Everywhere, HalfSpace


def orders(errors) -> np.ndarray:
    """Observed orders ``log2(e_h / e_{h/2})`` of a refinement sequence."""
    e = np.asarray(errors, dtype=float)
    return np.log2(e[:-1] / e[1:])


def brownian_game(safe_set, n: int = 1, sigma: float = 0.5, eta: float = 0.3, T: float = 0.5, **kw) -> Game:
    """``dx = f dt + u dt + σ dw`` (single agent, ``R_u = I``, so ``λ = σ²``)."""
    return Game(safe_set=safe_set, G_u=np.eye(n), Sigma=sigma * np.eye(n), R_u=np.eye(n), eta=eta, T=T,
                dt=0.01, **kw)


# --------------------------------------------------------------------------- 1-D interval
A_, B_, SIG = 0.1234, 1.0987, 0.5


def interval_stay(x, tau, a=A_, b=B_, sigma=SIG, K=4001):
    L = b - a
    k = np.arange(1, K, 2)[:, None]
    y = (np.asarray(x) - a)[None, :]
    e = np.exp(-(k * np.pi) ** 2 * sigma**2 * tau / (2 * L * L))
    stay = np.sum(4 / (k * np.pi) * np.sin(k * np.pi * y / L) * e, axis=0)
    dstay = np.sum(4 / L * np.cos(k * np.pi * y / L) * e, axis=0)
    return stay, dstay


@pytest.fixture(scope="module")
def interval_game():
    return brownian_game(Box([A_], [B_]))


def test_interval_exit_shortley_weller_is_second_order(interval_game):
    """Interval not aligned with the grid.  Measured orders 2.01, 1.99, 2.01 (Shortley--Weller);
    the node-only boundary is 30-600 times worse and roughly first order."""
    g = interval_game
    G = np.exp(-g.eta / g.lam)
    xs = np.linspace(0.2, 1.0, 9)
    stay, _ = interval_stay(xs, g.T)
    exact = 1 - (1 - stay) * (1 - G)
    errs, errs_nodes = [], []
    for N in (21, 41, 81, 161):
        s = pde.solve(g, [(0.0, 1.2)], (N,), time_steps=200)
        errs.append(np.max(np.abs(s.xi(xs[:, None]) - exact)))
        sn = pde.solve(g, [(0.0, 1.2)], (N,), time_steps=200, boundary="nodes")
        errs_nodes.append(np.max(np.abs(sn.xi(xs[:, None]) - exact)))
    p = orders(errs)
    assert np.all((p > 1.85) & (p < 2.2)), (errs, p)
    assert errs[-1] < 5e-5
    # only marking exit nodes moves the boundary by up to h: much worse, at most first order
    assert np.all(np.asarray(errs_nodes) > 10 * np.asarray(errs)), (errs_nodes, errs)
    h = 1.2 / 160
    assert errs_nodes[-1] < 2 * h
    assert np.mean(orders(errs_nodes)) < 1.5


def test_interval_gradient_and_controls_second_order(interval_game):
    """∂ξ/∂x at every unknown (boundary-adjacent nodes included) and u* = λ ξ'/ξ: orders 1.9-2.0 measured."""
    g = interval_game
    lam, G = g.lam, np.exp(-g.eta / g.lam)
    errs, errs_u = [], []
    for N in (41, 81, 161):
        s = pde.solve(g, [(0.0, 1.2)], (N,), time_steps=400)
        X = s.grid.nodes[s.grid.unknown][:, 0]
        stay, dstay = interval_stay(X, g.T)
        dxi = dstay * (1 - G)
        errs.append(np.max(np.abs(s.grad[0, s.grid.unknown, 0] - dxi)))
        xs = np.array([[0.3], [0.55], [0.9]])
        st, dst = interval_stay(xs[:, 0], g.T)
        u_exact = lam * dst * (1 - G) / (1 - (1 - st) * (1 - G))
        u, v = s.controls(xs)
        assert v.shape == (3, 0)
        errs_u.append(np.max(np.abs(u[:, 0] - u_exact)))
    assert np.all(orders(errs) > 1.7), errs
    assert np.all(orders(errs_u) > 1.7), errs_u
    # J = -λ log ξ and ∂J = -λ ξ'/ξ are consistent with the controls
    x = np.array([0.55])
    assert s.value(x) == pytest.approx(-lam * np.log(s.xi(x)), rel=1e-14)
    assert s.controls(x)[0][0] == pytest.approx(-s.grad_value(x)[0], rel=1e-12)


def test_time_stepping_orders(interval_game):
    """Against a 2560-step reference on the same grid: Crank--Nicolson with Rannacher start 2.00 (measured
    2.01, 2.00, 2.00), backward Euler 1.00; Crank--Nicolson without the Rannacher start does not converge
    at these step counts (the exit/terminal discontinuity at T is never damped)."""
    g = interval_game
    ref = pde.solve(g, [(0.0, 1.2)], (201,), time_steps=2560).values[0]
    res = {}
    for scheme, ran in (("cn", 2), ("be", 0), ("cn", 0)):
        res[(scheme, ran)] = [np.max(np.abs(pde.solve(g, [(0.0, 1.2)], (201,), time_steps=N, scheme=scheme,
                                                      rannacher=ran).values[0] - ref)) for N in (10, 20, 40)]
    p_cn, p_be = orders(res[("cn", 2)]), orders(res[("be", 0)])
    assert np.all((p_cn > 1.9) & (p_cn < 2.1)), res
    assert np.all((p_be > 0.9) & (p_be < 1.1)), res
    assert min(res[("cn", 0)]) > 100 * max(res[("cn", 2)]), res


# --------------------------------------------------------------------------- 1-D half-line with drift
def half_line_exit(x, tau, c, mu, sigma):
    d = c - np.asarray(x)
    s = sigma * np.sqrt(tau)
    return norm.cdf((mu * tau - d) / s) + np.exp(2 * mu * d / sigma**2) * norm.cdf((-d - mu * tau) / s)


@pytest.mark.parametrize("mu", [0.0, 0.4])
def test_half_line_drift_upwind_first_order_hybrid_second(mu):
    """Half-line ``x < c``, far field Neumann at ``x = −2.5`` (errors checked on ``x > −1``).  Measured:
    μ = 0 (reflection principle): 1.99, 1.98 either way; μ = 0.4: upwind 0.98, 0.99; hybrid 1.99, 1.98.
    The failure probability with no control, and with the drift supplied as a policy, obey the same
    closed form."""
    c, sigma = 0.6137, 0.5
    f = (lambda x, t: jnp.full_like(x, mu)) if mu else None
    g = brownian_game(HalfSpace([1.0], c), f=f)
    G = np.exp(-g.eta / g.lam)
    err = {"upwind": [], "hybrid": []}
    for N in (81, 161, 321):
        for scheme in err:
            s = pde.solve(g, [(-2.5, 1.0)], (N,), time_steps=400, drift_scheme=scheme)
            U = s.grid.unknown
            X = s.grid.nodes[U][:, 0]
            sel = X > -1.0
            exact = 1 - half_line_exit(X[sel], g.T, c, mu, sigma) * (1 - G)
            err[scheme].append(np.max(np.abs(s.values[0, U][sel] - exact)))
    p_up, p_hy = orders(err["upwind"]), orders(err["hybrid"])
    assert np.all(p_hy > 1.8), err
    if mu:
        assert np.all((p_up > 0.85) & (p_up < 1.15)), err
        assert err["hybrid"][-1] < 0.02 * err["upwind"][-1]
    else:
        assert np.all(p_up > 1.8), err

    # Kolmogorov backward equation: no control, and the same drift as a policy on the driftless game
    g0 = brownian_game(HalfSpace([1.0], c))
    xs = np.array([[-0.5], [0.0], [0.4]])
    exact = half_line_exit(xs[:, 0], g.T, c, mu, sigma)
    P_none = pde.failure_probability(g, [(-2.5, 1.0)], (321,), policy="none", time_steps=200,
                                     drift_scheme="hybrid")

    def policy(X, t):
        return np.full((X.shape[0], 1), mu), None

    P_pol = pde.failure_probability(g0, [(-2.5, 1.0)], (321,), policy=policy, time_steps=200,
                                    drift_scheme="hybrid")
    assert np.max(np.abs(P_none.probability(xs) - exact)) < 2e-4
    assert np.max(np.abs(P_pol.probability(xs) - exact)) < 2e-4
    assert P_pol.info["time_dependent"] and P_pol.info["stepping"]["factorizations"] <= 3


# --------------------------------------------------------------------------- 2-D and 3-D
def test_disk_radial_problem_second_order():
    """Exit from a disk (curved boundary, Shortley--Weller).  Max nodal error, measured orders 1.92, 2.00."""
    sigma, R, T = 0.6, 0.737, 0.4
    c = np.array([0.05, -0.03])
    g = Game(safe_set=Ball(c, R), G_u=np.eye(2), Sigma=sigma * np.eye(2), R_u=np.eye(2), eta=0.5, T=T, dt=0.01)
    G = np.exp(-g.eta / g.lam)
    z = jn_zeros(0, 200)[:, None]
    errs = []
    for N in (21, 41, 81):
        s = pde.solve(g, [(-0.8, 0.9), (-0.85, 0.85)], (N, N), time_steps=200)
        U = s.grid.unknown
        r = np.linalg.norm(s.grid.nodes[U] - c, axis=1)[None, :]
        stay = np.sum(2 * j0(z * r / R) / (z * j1(z)) * np.exp(-(z**2) * sigma**2 * T / (2 * R * R)), axis=0)
        errs.append(np.max(np.abs(s.values[0, U] - (1 - (1 - stay) * (1 - G)))))
        assert s.info["stepping"]["factorizations"] == 1
    p = orders(errs)
    assert np.all((p > 1.8) & (p < 2.3)), (errs, p)


def test_gaussian_cross_terms_running_and_terminal_cost():
    """Correlated noise (cross differences), constant V, quadratic ψ, no exit; the far field is Dirichlet
    with the exact (time-dependent) value.  Measured orders 1.98, 1.93."""
    S = np.array([[0.5, 0.0], [0.3, 0.4]])
    A = S @ S.T
    Q = np.array([[1.0, 0.2], [0.2, 0.5]])
    V0, T = 0.3, 0.5
    g = Game(safe_set=Everywhere(), G_u=np.eye(2), Sigma=S, R_u=np.linalg.inv(A), eta=1.0, T=T, dt=0.01,
             V=lambda x, t: jnp.asarray(V0, x.dtype), psi=lambda x: x @ jnp.asarray(Q, x.dtype) @ x)
    lam = g.lam
    assert lam == pytest.approx(1.0)

    def exact(X, t):
        tau = T - float(t)
        P = Q / lam
        M = np.eye(2) + 2 * tau * A @ P
        quad = np.einsum("pi,ij,pj->p", X, P, np.linalg.solve(M, X.T).T)
        return np.exp(-V0 * tau / lam) / np.sqrt(np.linalg.det(M)) * np.exp(-quad)

    errs = []
    for N in (21, 41, 81):
        s = pde.solve(g, [(-1.5, 1.5)] * 2, (N, N), far_field="dirichlet", far_value=exact, time_steps=100)
        U = s.grid.unknown
        errs.append(np.max(np.abs(s.values[0, U] - exact(s.grid.nodes[U], 0.0))))
    p = orders(errs)
    assert np.all((p > 1.8) & (p < 2.3)), (errs, p)
    # the cross stencil matters: without it the error does not go to zero
    g_diag = g.replace(Sigma=np.diag(np.sqrt(np.diag(A))), R_u=np.linalg.inv(np.diag(np.diag(A))))
    s_diag = pde.solve(g_diag, [(-1.5, 1.5)] * 2, (81, 81), far_field="dirichlet", far_value=exact, time_steps=100)
    assert np.max(np.abs(s_diag.values[0, U] - exact(s.grid.nodes[U], 0.0))) > 20 * errs[-1]


def test_ball_3d_second_order():
    """Exit from a ball in 3-D.  Measured order 1.95 (13³ → 25³ nodes)."""
    sigma, R, T = 0.6, 0.75, 0.3
    c = np.array([0.02, -0.01, 0.03])
    g = Game(safe_set=Ball(c, R), G_u=np.eye(3), Sigma=sigma * np.eye(3), R_u=np.eye(3), eta=0.5, T=T, dt=0.01)
    G = np.exp(-g.eta / g.lam)
    k = np.arange(1, 400)[:, None]
    errs = []
    for N in (13, 25):
        s = pde.solve(g, [(-0.8, 0.85)] * 3, (N, N, N), time_steps=60)
        U = s.grid.unknown
        r = np.maximum(np.linalg.norm(s.grid.nodes[U] - c, axis=1), 1e-12)[None, :]
        stay = np.sum(2 * (-1.0) ** (k + 1) * R / (k * np.pi * r) * np.sin(k * np.pi * r / R)
                      * np.exp(-(k * np.pi) ** 2 * sigma**2 * T / (2 * R * R)), axis=0)
        errs.append(np.max(np.abs(s.values[0, U] - (1 - (1 - stay) * (1 - G)))))
    assert orders(errs)[0] > 1.7, errs


# --------------------------------------------------------------------------- API and errors
def test_rejects_unsupported_games():
    four = brownian_game(Everywhere(), n=4)
    with pytest.raises(ValueError, match="dimensions 1 to 3"):
        pde.solve(four, [(-1, 1)] * 4, (5,) * 4)
    # state-dependent noise (a valid game: λ = 1 everywhere since G_u scales with Σ)
    def scale(x, t):
        return jnp.reshape(0.5 + 0.1 * x[0], (1, 1))

    sig_x = Game(safe_set=Box([-1.0], [1.0]), G_u=scale, Sigma=scale, R_u=np.eye(1), eta=0.3, T=0.5, dt=0.01,
                 state_dim=1)
    assert sig_x.lam == pytest.approx(1.0)
    with pytest.raises(ValueError, match="state-independent Sigma"):
        pde.solve(sig_x, [(-1.2, 1.2)], (21,))
    g = brownian_game(Box([-1.0], [1.0]))
    with pytest.raises(ValueError, match="axes"):
        pde.solve(g, [(-1, 1), (-1, 1)], (5, 5))
    with pytest.raises(ValueError, match="at least 3 nodes"):
        pde.solve(g, [(-1.2, 1.2)], (2,))
    with pytest.raises(ValueError, match="boundary"):
        pde.solve(g, [(-1.2, 1.2)], (21,), boundary="ghost")
    s = pde.solve(g, [(-1.2, 1.2)], (21,), time_steps=10)
    with pytest.raises(ValueError, match="outside the grid"):
        s.xi([1.5])
    with pytest.raises(ValueError, match="policy"):
        pde.failure_probability(g, [(-1.2, 1.2)], (21,), policy="greedy")


def test_time_dependent_coefficients_are_detected():
    """A drift that switches on at t = 0.25 is re-assembled every step; the ξ solution equals the one with
    the drift applied only on [0.25, T] by the Markov property (checked against two chained solves)."""
    def f(x, t):
        return jnp.where(t >= 0.25, 0.4, 0.0) * jnp.ones_like(x)

    g = brownian_game(HalfSpace([1.0], 0.6), f=f)
    s = pde.solve(g, [(-2.5, 1.0)], (161,), time_steps=100, scheme="be")
    assert s.info["time_dependent"] and s.info["stepping"]["sweeps"] > 0
    g_on = brownian_game(HalfSpace([1.0], 0.6), f=lambda x, t: jnp.full_like(x, 0.4))
    s_on = pde.solve(g_on, [(-2.5, 1.0)], (161,), time_steps=100, scheme="be")
    assert not s_on.info["time_dependent"] and s_on.info["stepping"]["factorizations"] == 1
    x = np.array([[0.0], [0.3]])
    # on [0.25, T] the two coincide
    np.testing.assert_allclose(s.xi(x, 0.3), s_on.xi(x, 0.3), rtol=0, atol=1e-10)
    assert np.all(np.abs(s.xi(x, 0.0) - s_on.xi(x, 0.0)) > 1e-3)


# --------------------------------------------------------------------------- pursuit-evasion
PE_T = 1.0
PE_BOX = 1.5
PE_STATES = np.array([[0.3, 0.3], [0.2, -0.1], [-0.4, 0.1]])


@pytest.fixture(scope="module")
def pe():
    """The pursuit-evasion game with T = 1 and a PDE refinement pair (h = 0.025 / 0.05)."""
    game = pursuit_evasion(T=PE_T)
    b = [(-PE_BOX, PE_BOX)] * 2
    fine = pde.solve(game, b, (121, 121))
    coarse = pde.solve(game, b, (61, 61), time_steps=game.steps // 2)
    return game, fine, coarse


def test_pe_far_field_is_harmless(pe):
    """Neumann vs Dirichlet (ξ = 1) far field, and enlarging the box from 1.5 to 2.0: ξ and u* at the
    test states change by less than 1e-6 (measured: agree to 6 digits)."""
    game, fine, _ = pe
    big = pde.solve(game, [(-2.0, 2.0)] * 2, (161, 161))
    dirichlet = pde.solve(game, [(-PE_BOX, PE_BOX)] * 2, (121, 121), far_field="dirichlet")
    for other in (big, dirichlet):
        assert np.max(np.abs(other.xi(PE_STATES) - fine.xi(PE_STATES))) < 1e-6
        assert np.max(np.abs(other.controls(PE_STATES)[0] - fine.controls(PE_STATES)[0])) < 1e-5


def test_pe_structure_of_the_saddle_point(pe):
    """u* = λ∇ξ/ξ points away from the pursuer, v* = u*/r_v² (G_v = −I, R_v = r_v² I), ξ lies between
    exp(−η/λ) and 1 and grows with the distance; P_fail(no control) = (1 − ξ)/(1 − e^{−η/λ}) exactly
    (V = ψ = 0), and the saddle-point closed loop fails less often."""
    game, fine, _ = pe
    u, v = fine.controls(PE_STATES)
    np.testing.assert_allclose(v, u / game.params["rv2"], rtol=1e-12)
    assert np.all(np.sum(u * PE_STATES, axis=1) > 0)
    xi = fine.xi(PE_STATES)
    assert np.all((xi > fine.exit_value) & (xi < 1))
    r = np.linspace(0.12, 1.0, 12)
    ring = fine.xi(np.stack([r, 0 * r], axis=1))
    assert np.all(np.diff(ring) > 0)
    b = [(-PE_BOX, PE_BOX)] * 2
    P_none = pde.failure_probability(game, b, (121, 121), policy="none")
    np.testing.assert_allclose(P_none.probability(PE_STATES), (1 - xi) / (1 - fine.exit_value), atol=1e-10)
    P_saddle = pde.failure_probability(game, b, (121, 121), policy=fine)
    assert np.all(P_saddle.probability(PE_STATES) < P_none.probability(PE_STATES) - 0.03)
    # the boundary-layer check (η/λ = 0.5): resolved (wall Péclet number 0.087 at t0), and the Kolmogorov
    # probability within 5 % of the exact identity P* = ζ/ξ at the test states (measured 3.2 %)
    assert P_saddle.info["resolution"]["resolved"] and P_saddle.info["resolution"]["peclet"] < 0.1
    np.testing.assert_allclose(P_saddle.probability(PE_STATES), P_saddle.saddle_reference(PE_STATES), rtol=0.05)
    # the saddle point interpolated onto another grid gives the same closed loop to that grid's accuracy
    # (measured differences 0.004-0.0065, as large as the 61² grid's own error with its own saddle point)
    P_other = pde.failure_probability(game, b, (61, 61), policy="saddle", solution=fine)
    assert P_other.info["policy"] == "saddle"
    np.testing.assert_allclose(P_other.probability(PE_STATES), P_saddle.probability(PE_STATES), atol=0.01)


@pytest.fixture(scope="module")
def pe_mc(pe):
    """saddlepath.solve at the test states, 4·10⁴ samples, with and without the bridge correction."""
    game, _, _ = pe
    out = {}
    for bridge in (True, False):
        out[bridge] = [sp.solve(game, x, 0.0, samples=40_000, seed=11, proposal=None,
                                engine=sp.EngineOptions(bridge=bridge), time_step=False) for x in PE_STATES]
    return out


def _pde_ref(fine, coarse, x):
    uf, _ = fine.controls(x)
    uc, _ = coarse.controls(x)
    return dict(xi=fine.xi(x), value=fine.value(x), u=uf,
                err_xi=abs(fine.xi(x) - coarse.xi(x)), err_value=abs(fine.value(x) - coarse.value(x)),
                err_u=np.abs(uf - uc))


def test_pe_bridge_estimates_agree_with_pde(pe, pe_mc):
    """Bridge-corrected path integral vs the PDE: ξ, J and u* within 4 standard errors (+ PDE error).
    Measured over 6 seeds at each of these states and at (0.3, 0.3), t = 0.5: all |z| of ξ below 1.6,
    mean z 0.38, −0.15, 0.08, 0.49 (the standard error of a 6-seed mean is 0.41); mean z of u* below 0.6."""
    game, fine, coarse = pe
    for x, s in zip(PE_STATES, pe_mc[True]):
        ref = _pde_ref(fine, coarse, x)
        assert ref["err_xi"] < 0.5 * s.xi_stderr  # the PDE reference is more accurate than the MC estimate
        assert abs(s.xi - ref["xi"]) <= 4 * s.xi_stderr + ref["err_xi"], (x, s.xi, ref)
        assert abs(s.value - ref["value"]) <= 4 * s.value_stderr + ref["err_value"], (x, s.value, ref)
        assert np.all(np.abs(s.u - ref["u"]) <= 4 * s.u_stderr + ref["err_u"]), (x, s.u, s.u_stderr, ref)


def test_pe_grid_check_is_biased(pe, pe_mc):
    """Without the bridge correction the exits between grid points are missed: ξ is too high and J too low
    by 20-35 standard errors (measured over 6 seeds: z = 21.2-23.3 at (0.3, 0.3), 34.3-35.9 at (0.2, −0.1),
    21.3-22.7 at (−0.4, 0.1)).  u* is biased too, but only by about one standard error at 4·10⁴ samples
    (6-seed mean z up to 1.3 at (0.2, −0.1)), so that is not asserted."""
    game, fine, coarse = pe
    for x, s in zip(PE_STATES, pe_mc[False]):
        ref = _pde_ref(fine, coarse, x)
        assert s.xi - ref["xi"] > 10 * s.xi_stderr + ref["err_xi"], (x, s.xi, ref["xi"], s.xi_stderr)
        assert ref["value"] - s.value > 10 * s.value_stderr + ref["err_value"], (x, s.value, ref["value"])


@pytest.mark.slow
def test_pe_closed_loop_failure_probability_matches_pde():
    """saddlepath.simulate (400 runs, 10³ samples per decision, T = 0.2) against the PDE failure probability
    under the exact saddle point, from a state near the capture disk.  Measured: PDE 0.637 (h = 0.0125;
    0.645 at h = 0.025), simulate 0.64 [0.59, 0.69] and 0.62 [0.57, 0.67] (seeds 0, 1).  Marked slow: the
    closed loop's compilation alone takes about 30 s on 2 cores."""
    closed_loop = pytest.importorskip("saddlepath._closed_loop.simulate")
    simulate = getattr(closed_loop, "simulate", None)
    if simulate is None:
        pytest.skip("saddlepath._closed_loop.simulate.simulate is not available")
    game = pursuit_evasion(T=0.2)
    x0 = np.array([0.13, 0.05])
    b = [(-1.0, 1.0)] * 2
    P = pde.failure_probability(game, b, (161, 161)).probability(x0)
    P_coarse = pde.failure_probability(game, b, (81, 81)).probability(x0)
    P_none = pde.failure_probability(game, b, (161, 161), policy="none").probability(x0)
    t = time.perf_counter()
    ro = simulate(game, x0, proposal=None, runs=400, samples=1000, seed=0, run=sp.RunOptions(progress=False))
    lo, hi = ro.ci
    err = abs(P - P_coarse)
    assert lo - err <= P <= hi + err, (ro.failure_probability, ro.ci, P, time.perf_counter() - t)
    # and the test can tell the saddle point from no control at all
    assert P_none > hi + err


def test_pde_validation_experiments_write_results(pe, pe_mc, tmp_path):
    """Smoke test of the experiment functions on a coarse grid (the game object is shared with the
    tests above, so its compiled estimators are reused)."""
    import json

    from saddlepath.experiments.pde_validation import pde_compare, pe_value_map

    game, _, _ = pe
    r = pe_value_map(tmp_path, game=game, h=0.05, half_width=1.5, view=0.8, quiver=9)
    assert (tmp_path / "pe_value_map.png").stat().st_size > 10_000
    assert 0 < r["p_fail_saddle"] < r["p_fail_none"] < 1
    c = pde_compare(tmp_path, samples=40_000, seed=11, game=game, h=0.05, half_width=1.5, simulate=False)
    assert (tmp_path / "pde_compare.png").stat().st_size > 10_000
    saved = json.loads((tmp_path / "results.json").read_text())
    assert set(saved) == {"pe_value_map", "pde_compare"}
    for row, s in zip(c["states"], pe_mc[True]):
        assert row["bridge"]["xi"] == pytest.approx(s.xi, rel=1e-12)  # same seed, same estimator
        assert row["bridge"]["within_4se"] and not row["grid_check"]["within_4se"]
