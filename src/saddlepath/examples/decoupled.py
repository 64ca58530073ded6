"""A game of ``N`` decoupled 1-D subsystems, with an exact reference in any dimension.

Subsystem ``i`` is an Ornstein–Uhlenbeck coordinate on ``(−1, 1)``::

    dx_i = (−a_i x_i + u_i + v_i) dt + σ_i dw_i,     running cost  q_i x_i² + ½ R_u,i u_i² − ½ R_v,i v_i²,

with one ``λ`` for all: ``σ_i² = λ (1/R_u,i − 1/R_v,i)``, so ``R_v,i = 1 / (1/R_u,i − σ_i²/λ)`` (Assumption 1
holds where ``σ_i² < λ/R_u,i``).  The safe set is the box ``(−1, 1)^N``, ``V = Σ q_i x_i²``, ``ψ = 0``, and
leaving the box costs ``η``.

**Why the reference is exact.**  Under the uncontrolled law the coordinates are independent.  Write
``ξ = E[exp(−(1/λ)∫₀^{T∧τ} V dt) · (1{τ > T} + e^{−η/λ} 1{τ ≤ T})]`` with ``τ`` the first exit of any
coordinate.  Its part on ``{τ > T}`` is ``E[∏_i exp(−(q_i/λ)∫₀^T x_i² dt) 1{τ_i > T}] = ∏_i ξ_i^∞``: a
product of independent factors, each the value of subsystem ``i`` alone with an infinite exit cost.  The
part on ``{τ ≤ T}`` lies in ``[0, e^{−η/λ}]``, and so does each factor's own exit part: ``ξ_i = ξ_i^∞ + b_i``
with ``b_i ∈ [0, e^{−η/λ}]``, with ``ξ_i`` the 1-D game's ``ξ`` at the same ``η``.  Every factor is at most 1
(``V ≥ 0``, ``ψ = 0``), so ``|∏ ξ_i − ∏ ξ_i^∞| ≤ Σ b_i``, and

    |ξ − ∏ ξ_i| ≤ (N + 1) e^{−η/λ},

which :func:`product_reference` reports relative to ``∏ ξ_i`` as ``exit_bound`` (the error of ``J`` is
about ``λ`` times it); at the default ``η = 40 λ`` it is below 10⁻¹² for the games here.
Then ``J = −λ log ξ = Σ_i J_i`` and, since ``∂ξ/∂x_i = (∂ξ_i/∂x_i) ∏_{j≠i} ξ_j``, the
saddle point acts on each coordinate as in its own game: ``u*_i = −∂_i J_i / R_u,i``,
``v*_i = ∂_i J_i / R_v,i``.

Each factor ``J_i`` is solved by :func:`saddlepath.pde.solve` on the 1-D game (central drift
differences, second order), at two grids; their difference is reported as ``grid_error``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from .. import pde
from ..game import Game
from ..sets import Box

__all__ = ["Subsystem", "adversary_cost", "exit_bound", "subsystems",
           "decoupled", "subsystem_game", "ProductReference", "product_reference"]


@dataclass(frozen=True)
class Subsystem:
    """One coordinate: mean reversion ``a``, state cost ``q``, noise ``sigma``, the agent's cost ``r_u``."""

    a: float
    q: float
    sigma: float
    r_u: float = 1.0

    def r_v(self, lam: float) -> float:
        """The adversary's cost that makes ``σ² = λ (1/R_u − 1/R_v)`` (Assumption 1)."""
        return adversary_cost(self.sigma, lam, self.r_u)


def adversary_cost(sigma: float, lam: float, r_u: float) -> float:
    """``R_v = 1 / (1/R_u − σ²/λ)``: the adversary's cost of a channel with noise ``σ`` and agent's cost ``R_u``
    under one ``λ`` (Assumption 1 needs ``σ² < λ / R_u``, checked)."""
    inv = 1.0 / r_u - sigma ** 2 / lam
    if not inv > 0:
        raise ValueError(f"sigma = {sigma} is too large for lambda = {lam} and r_u = {r_u}: "
                         f"Assumption 1 needs sigma**2 < lambda / r_u = {lam / r_u:.4g}")
    return 1.0 / inv


def exit_bound(factors: int, eta: float, lam: float, log_xi: float) -> float:
    """The relative error of a product of ``factors`` independent ``ξ_i`` in ``ξ``: ``(factors + 1) e^{−η/λ} / ξ``
    (module docstring), ``inf`` where ``ξ`` underflows."""
    return (factors + 1) * math.exp(-float(eta) / lam - log_xi) if log_xi > -700 else math.inf


def subsystems(n: int) -> list[Subsystem]:
    """``n`` subsystems with their own drift, state cost and noise (a fixed pattern, repeating every 12)."""
    return [Subsystem(a=0.5 + 0.5 * (i % 3), q=0.5 * (1 + i % 2), sigma=0.4 + 0.05 * (i % 4)) for i in range(n)]


@functools.cache
def _functions(a_list: tuple[float, ...], q_list: tuple[float, ...]):
    """The drift and the state cost, made once per set of numbers: equal games share compiled kernels."""

    def f(x, t):  # the numbers made in the state's dtype, so that float32 and float64 traces agree
        return -jnp.asarray(a_list, x.dtype) * x

    def V(x, t):
        return jnp.sum(jnp.asarray(q_list, x.dtype) * x * x)

    return f, V


def decoupled(n: int = 12, lam: float = 0.5, eta: float | None = None, T: float = 1.0, dt: float = 0.01,
              parts: list[Subsystem] | None = None) -> Game:
    """The ``n``-coordinate game (``parts`` default :func:`subsystems`), ``η = 40 λ`` unless given."""
    parts = subsystems(n) if parts is None else list(parts)
    if len(parts) != n:
        raise ValueError(f"{len(parts)} subsystems for n = {n}")
    eta = 40.0 * lam if eta is None else float(eta)
    f, V = _functions(tuple(float(p.a) for p in parts), tuple(float(p.q) for p in parts))
    return Game(f=f, G_u=np.eye(n), G_v=np.eye(n), Sigma=np.diag([p.sigma for p in parts]),
                R_u=np.diag([p.r_u for p in parts]), R_v=np.diag([p.r_v(lam) for p in parts]), V=V,
                safe_set=Box([-1.0] * n, [1.0] * n), eta=eta, T=T, dt=dt, name=f"decoupled-{n}",
                params=dict(n=n, lam=lam, eta=eta, T=T, dt=dt))


def subsystem_game(part: Subsystem, lam: float, eta: float, T: float, dt: float) -> Game:
    """Subsystem ``part`` alone: the 1-D factor of :func:`decoupled`."""
    a, q = float(part.a), float(part.q)
    return Game(f=lambda x, t: -a * x, G_u=[[1.0]], G_v=[[1.0]], Sigma=[[part.sigma]], R_u=part.r_u,
                R_v=part.r_v(lam), V=lambda x, t: q * x[0] ** 2, safe_set=Box([-1.0], [1.0]), eta=eta, T=T, dt=dt)


@dataclass(frozen=True)
class ProductReference:
    """The exact saddle point of :func:`decoupled` at one state: ``J = Σ J_i``, ``u*``, ``v*``, ``log ξ``;
    ``grid_error`` bounds the factors' grid error in ``J`` (the two grids' difference, summed), ``exit_bound``
    the relative error of the product form in ``ξ``."""

    J: float
    u: np.ndarray
    v: np.ndarray
    log_xi: float
    grid_error: float
    exit_bound: float


def product_reference(game: Game, x, parts: list[Subsystem] | None = None, nodes: int = 801) -> ProductReference:
    """The product reference of a :func:`decoupled` game at ``x`` (time ``game.t0``), from 1-D grid solves
    at ``nodes`` and ``2 nodes − 1`` points (each distinct subsystem solved once)."""
    p = game.params
    n, lam = int(p["n"]), float(p["lam"])
    parts = subsystems(n) if parts is None else list(parts)
    x = np.asarray(x, float).reshape(n)
    solved: dict[Subsystem, tuple] = {}
    J = np.zeros(n)
    err = np.zeros(n)
    u, v = np.zeros(n), np.zeros(n)
    for i, part in enumerate(parts):
        if part not in solved:
            g = subsystem_game(part, lam, float(game.eta), float(game.T), float(game.dt))
            solved[part] = tuple(pde.solve(g, [(-1.0, 1.0)], (m,)) for m in (nodes, 2 * nodes - 1))
        coarse, fine = solved[part]
        xi_ = np.array([x[i]])
        J[i] = float(fine.value(xi_, game.t0))
        err[i] = abs(J[i] - float(coarse.value(xi_, game.t0)))
        ui, vi = fine.controls(xi_, game.t0)
        u[i], v[i] = float(np.ravel(ui)[0]), float(np.ravel(vi)[0])
    log_xi = float(-J.sum() / lam)
    return ProductReference(J=float(J.sum()), u=u, v=v, log_xi=log_xi, grid_error=float(err.sum()),
                            exit_bound=exit_bound(n, game.eta, lam, log_xi))
