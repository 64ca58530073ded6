"""Independent references for drifted games: Chebyshev collocation in space, the exact exponential in time.

For a game on a box with constant ``Σ``, ``V = ψ = 0`` and a drift ``f(x)`` that does not depend on
time, ``ξ(x, t)`` solves the linear PDE ``ξ_t + f·∇ξ + ½ tr(ΣΣᵀ ∇²ξ) = 0`` with ``ξ = e^{−η/λ}`` on the
boundary and ``ξ(·, T) = 1``.  On the tensor Chebyshev–Gauss–Lobatto nodes this is a linear ODE
``u' = L u + r`` in ``τ = T − t`` (``r`` the boundary's constant contribution), solved exactly with
``scipy.linalg.expm``.  Nothing here uses saddlepath; the 1-D values converge to ~1e-12 by 40 nodes,
the 2-D ones to ~1e-6 by 28 per axis (the corners of the box are the slow part).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sl


def cheb(N: int) -> tuple[np.ndarray, np.ndarray]:
    """Trefethen's differentiation matrix and nodes on [−1, 1] (nodes descending)."""
    x = np.cos(np.pi * np.arange(N + 1) / N)
    c = np.hstack([2, np.ones(N - 1), 2]) * (-1.0) ** np.arange(N + 1)
    X = np.tile(x, (N + 1, 1)).T
    D = np.outer(c, 1 / c) / (X - X.T + np.eye(N + 1))
    return D - np.diag(D.sum(axis=1)), x


def _barycentric(nodes: np.ndarray, values: np.ndarray, x0: float) -> np.ndarray:
    """The polynomial through ``values`` (nodes on the first axis) at ``x0``."""
    N = nodes.size - 1
    w = (-1.0) ** np.arange(N + 1)
    w[0] *= 0.5
    w[-1] *= 0.5
    d = x0 - nodes
    if np.any(d == 0):
        return values[np.argmax(d == 0)]
    c = w / d
    return np.tensordot(c, values, axes=(0, 0)) / c.sum()


def xi_box(drift, sigma: np.ndarray, lam: float, eta: float, T: float, x0, lower, upper, N: int = 40):
    """``(ξ, ∇ξ)`` at ``x0`` and ``t = 0`` of a game on the box ``[lower, upper]`` (1-D or 2-D) with drift
    ``drift(X (P, n)) -> (P, n)``, constant ``Σ`` (n, k) and the exit cost ``η``; ``N`` nodes per axis."""
    lower, upper, x0 = (np.atleast_1d(np.asarray(v, float)) for v in (lower, upper, x0))
    n = lower.size
    D1, z = cheb(N)
    Ds, xs = [], []
    for i in range(n):
        scale = 2.0 / (upper[i] - lower[i])
        xs.append(lower[i] + (z + 1) / scale)
        Ds.append(D1 * scale)
    eye = np.eye(N + 1)
    if n == 1:
        grids, Dx = [xs[0]], [Ds[0]]
    else:
        grids = [g.reshape(-1) for g in np.meshgrid(xs[0], xs[1], indexing="ij")]
        Dx = [np.kron(Ds[0], eye), np.kron(eye, Ds[1])]
    X = np.stack(grids, axis=-1)
    A = np.asarray(sigma, float) @ np.asarray(sigma, float).T
    F = np.asarray(drift(X), float).reshape(X.shape)
    L = sum(F[:, i, None] * Dx[i] for i in range(n))
    L = L + 0.5 * sum(A[i, j] * (Dx[i] @ Dx[j]) for i in range(n) for j in range(n))
    edge = np.zeros(X.shape[0], bool)
    for i in range(n):
        edge |= np.isclose(X[:, i], lower[i]) | np.isclose(X[:, i], upper[i])
    inner = ~edge
    gb = np.exp(-eta / lam)
    Li = L[np.ix_(inner, inner)]
    r = L[np.ix_(inner, edge)].sum(axis=1) * gb
    steady = -np.linalg.solve(Li, r)
    u = steady + sl.expm(Li * T) @ (1.0 - steady)
    full = np.full(X.shape[0], gb)
    full[inner] = u
    grad = np.stack([Dx[i] @ full for i in range(n)], axis=-1)
    vals = np.concatenate([full[:, None], grad], axis=1)
    if n == 1:
        out = _barycentric(xs[0], vals, x0[0])
    else:
        vals = vals.reshape(N + 1, N + 1, n + 1)
        out = _barycentric(xs[1], _barycentric(xs[0], vals, x0[0]), x0[1])
    return float(out[0]), np.asarray(out[1:], float)
