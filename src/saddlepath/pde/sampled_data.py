"""The failure probability of a sampled-data (held-decision) loop in 1-D, by a transition-kernel chain.

A real controller decides at ``t_k = t + kΔ_d`` and holds its decision until ``t_{k+1}``.  For a
1-D game with ``f = 0``, a constant noise ``σ`` and an interval safe set (a :class:`~saddlepath.sets.Box`),
a loop that holds the drift ``b(x_k, t_k)`` over each period moves as Brownian motion with a
constant drift between decisions, so its survival ``V_k(x) = P(no exit on [t_k, T] | x(t_k) = x)``
obeys the backward recursion

    V_K = 1,      V_k(x) = ∫ p^{b(x, t_k)}_{τ_k}(x, z) V_{k+1}(z) dz,

with ``p^μ_τ`` the exact kernel of Brownian motion with drift ``μ`` killed on leaving the interval
(continuous monitoring): by Girsanov the killed Brownian kernel (method of images) times
``exp(μ(z − x)/σ² − μ²τ/(2σ²))``, which folds into each image's Gaussian.  The integral is a
Nyström quadrature on Fejér's first rule (nodes clustered at the ends, where ``V_k`` changes
fastest); the reported error is the change from ``nodes`` to ``2·nodes`` quadrature points.
Nothing of the closed loop's code is used: this is the reference the closed loop is checked
against.

The two held drifts of the interval example (:mod:`saddlepath.examples.interval`):

* :func:`exact_drift`: the saddle drift ``σ² ∂_x log ξ(x_k, t_k)`` held over the period;
* :func:`reweighted_drift`: what the path-integral ``u* + v*`` estimates in the infinite-sample
  limit, ``σ m/√h`` with ``m = E[ε ξ̃]/E[ξ̃]`` the reweighted mean of the first step's noise over
  the estimator's own Euler step ``h = game.dt`` (SPEC §3), held over the period.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from functools import lru_cache, partial

import numpy as np
from scipy.special import ndtr

from .._interval import interval_params, interval_saddle_drift, interval_xi
from ..game import Game
from ..sets import Box
from .evaluate import functions_of

__all__ = ["held_failure_probability", "HeldFailure", "exact_drift", "reweighted_drift", "reweighted_noise_mean",
           "fejer_rule", "killed_kernel"]

#: image terms whose exponent stays below this everywhere are dropped (e^{−60} ≈ 1e-26)
_NEGLIGIBLE = -60.0

Drift = Callable[[np.ndarray, float], np.ndarray]


@dataclass(frozen=True)
class HeldFailure:
    """The held loop's failure probability before ``T`` from ``(x, t)``.

    ``probability`` is the chain on ``2·nodes`` quadrature points, ``coarse`` on ``nodes`` points,
    ``error = |probability − coarse|`` the discretization-error estimate (an over-estimate once the
    quadrature converges)."""

    probability: float
    error: float
    coarse: float
    x: float
    t: float
    period: float
    decisions: int
    nodes: int
    seconds: float

    def to_dict(self) -> dict:
        return asdict(self)


def fejer_rule(n: int, lo: float, hi: float) -> tuple[np.ndarray, np.ndarray]:
    """Fejér's first rule on ``(lo, hi)``: ``n`` Chebyshev nodes (open, clustered at the ends) and weights.

    Exact for polynomials of degree ``n − 1`` and spectrally accurate for smooth integrands."""
    if n < 2:
        raise ValueError(f"need at least 2 quadrature nodes, got {n}")
    theta = (2 * np.arange(1, n + 1) - 1) * math.pi / (2 * n)
    k = np.arange(1, n // 2 + 1)
    w = 2 / n * (1 - 2 * np.sum(np.cos(2 * np.outer(theta, k)) / (4 * k * k - 1), axis=1))
    x = -np.cos(theta)
    return lo + (hi - lo) * (x + 1) / 2, w * (hi - lo) / 2


def killed_kernel(x, mu, z, tau: float, lo: float, hi: float, sigma: float) -> np.ndarray:
    """Transition density ``(len(x), len(z))`` of ``x + μτ + σ w(τ)`` killed on leaving ``(lo, hi)``.

    Images of the killed Brownian kernel ``Σ_n [φ(z − x − 2nL) − φ(z + x − 2lo − 2nL)]`` times the
    Girsanov factor ``exp(μ(z − x)/σ² − μ²τ/(2σ²))`` (exact for a constant drift: the factor depends
    on the end point only), each image written as one Gaussian in ``z``:

        direct n:     exp(−(z − x − 2nL − μτ)²/(2s²) + 2nLμ/σ²),
        reflected n:  exp(−(z + x − 2lo − 2nL − μτ)²/(2s²) − 2μ(x − lo − nL)/σ²),     s = σ√τ."""
    x = np.asarray(x, dtype=float)[:, None]
    mu = np.asarray(mu, dtype=float)[:, None]
    z = np.asarray(z, dtype=float)[None, :]
    L, s2 = hi - lo, sigma**2 * tau
    shift = mu * tau
    nmax = 2 + int(math.ceil(11 * math.sqrt(s2) / L))
    out = np.zeros((x.shape[0], z.shape[1]))
    for n in range(-nmax, nmax + 1):
        for sign, centre, extra in ((1.0, x + 2 * n * L + shift, 2 * n * L * mu / sigma**2),
                                    (-1.0, 2 * lo - x + 2 * n * L + shift, -2 * mu * (x - lo - n * L) / sigma**2)):
            gap = np.maximum(np.maximum(lo - centre, centre - hi), 0.0)  # distance of the centre from [lo, hi]
            if np.max(extra - gap**2 / (2 * s2)) < _NEGLIGIBLE:
                continue
            out += sign * np.exp(extra - (z - centre) ** 2 / (2 * s2))
    return np.maximum(out, 0.0) / math.sqrt(2 * math.pi * s2)


def _interval_of(game: Game) -> tuple[float, float, float]:
    """``(lo, hi, σ)`` of a 1-D game with ``f = 0``, constant ``Σ`` and a Box safe set (``ValueError`` otherwise)."""
    if game.n != 1 or game.k != 1:
        raise ValueError(f"the sampled-data chain handles 1-D games with scalar noise; this game has n={game.n}, "
                         f"k={game.k}")
    if not isinstance(game.safe_set, Box):
        raise ValueError("the sampled-data chain needs an interval safe set (a sets.Box), got "
                         f"{type(game.safe_set).__name__}")
    lo, hi = game.safe_set.bounds()[0]
    fns = functions_of(game)
    X = np.linspace(lo, hi, 7)[1:-1, None]
    times = np.linspace(float(game.t0), float(game.T), 4)
    sig = np.stack([fns.Sigma(X, float(t))[:, 0, 0] for t in times])
    if np.ptp(sig) > 1e-12 * np.max(np.abs(sig)) or not np.all(sig != 0):
        raise ValueError("the sampled-data chain needs a constant, non-zero noise σ")
    drift = np.stack([fns.drift(X, float(t))[:, 0] for t in times])
    if np.any(drift != 0):
        raise ValueError("the sampled-data chain needs f = 0 (the held drift is the only drift)")
    return float(lo), float(hi), abs(float(sig[0, 0]))


def _decision_times(game: Game, t: float, period: float) -> np.ndarray:
    """``t_k = t + kΔ_d`` up to ``T`` (the last period ends at ``T``); ``Δ_d`` a multiple of ``game.dt``."""
    dt = float(game.dt)
    ratio = period / dt
    if not (period > 0 and abs(ratio - round(ratio)) < 1e-9 * max(1.0, ratio)):
        raise ValueError(f"the decision period {period} must be a positive multiple of game.dt = {dt}")
    steps_left = (float(game.T) - t) / dt
    if not (float(game.t0) - 1e-12 <= t < float(game.T)) or abs(steps_left - round(steps_left)) > 1e-9:
        raise ValueError(f"t = {t} must be a time step t0 + k·dt before T = {game.T}")
    m, left = int(round(ratio)), int(round(steps_left))
    ks = np.append(np.arange(0, left, m), left)
    return t + ks * dt


def _chain(x: float, times: np.ndarray, drift: Drift, nodes: int, lo: float, hi: float, sigma: float) -> float:
    """``V_0(x)`` by the backward recursion on Fejér nodes (the last step evaluated at ``x`` itself)."""
    z, w = fejer_rule(nodes, lo, hi)
    V = np.ones(nodes)
    for k in range(times.size - 2, -1, -1):
        tk, tau = float(times[k]), float(times[k + 1] - times[k])
        at = np.array([x]) if k == 0 else z
        mu = np.broadcast_to(np.asarray(drift(at, tk), dtype=float), at.shape)
        if not np.all(np.isfinite(mu)):
            raise ValueError(f"the drift is not finite at t = {tk}")
        V = killed_kernel(at, mu, z, tau, lo, hi, sigma) @ (w * V)
    return float(V[0])


def held_failure_probability(game: Game, x, period: float, drift: Drift | str = "saddle", *, t: float | None = None,
                             nodes: int = 200) -> HeldFailure:
    """Failure probability before ``T`` of the loop that holds ``drift(x_k, t_k)`` over each decision period.

    Parameters
    ----------
    game : Game
        1-D, ``f = 0``, constant ``σ``, an interval safe set (``ValueError`` otherwise).
    x : float
        Start state inside the interval.
    period : float
        The decision period ``Δ_d``, a multiple of ``game.dt``; the last period ends at ``T``.
    drift : {"saddle", "reweighted"} or callable
        ``"saddle"``: :func:`exact_drift`; ``"reweighted"``: :func:`reweighted_drift` (both need an
        :func:`~saddlepath.examples.interval` game); or ``drift(X (P,), t) -> (P,)``, the total drift
        ``G_u u + G_v v`` the loop holds.
    t : float, optional
        Start time on the game's time grid (default ``t0``).
    nodes : int
        Quadrature nodes of the coarse chain (the reported one uses twice as many).
    """
    t_start = time.perf_counter()
    lo, hi, sigma = _interval_of(game)
    x = float(np.asarray(x, dtype=float).reshape(-1)[0]) if np.size(x) == 1 else None
    if x is None or not lo < x < hi:
        raise ValueError(f"x must be one state inside ({lo}, {hi})")
    t = float(game.t0) if t is None else float(t)
    times = _decision_times(game, t, float(period))
    if isinstance(drift, str):
        builders = {"saddle": exact_drift, "reweighted": reweighted_drift}
        if drift not in builders:
            raise ValueError(f"drift must be 'saddle', 'reweighted' or a callable, got {drift!r}")
        drift = builders[drift](game)
    elif not callable(drift):
        raise TypeError(f"drift must be 'saddle', 'reweighted' or a callable, got {type(drift).__name__}")
    nodes = int(nodes)
    coarse = 1.0 - _chain(x, times, drift, nodes, lo, hi, sigma)
    fine = 1.0 - _chain(x, times, drift, 2 * nodes, lo, hi, sigma)
    return HeldFailure(probability=fine, error=abs(fine - coarse), coarse=coarse, x=x, t=t, period=float(period),
                       decisions=int(times.size - 1), nodes=2 * nodes, seconds=time.perf_counter() - t_start)


# ------------------------------------------------------------------ the interval example's held drifts
def exact_drift(game: Game) -> Drift:
    """``(X, t) -> σ² ∂_x log ξ(X, t)``: the exact saddle drift of an interval game (its closed form)."""
    interval_params(game)
    return partial(interval_saddle_drift, game)


@lru_cache(maxsize=8)
def _gauss_legendre(order: int) -> tuple[np.ndarray, np.ndarray]:
    return np.polynomial.legendre.leggauss(order)


def reweighted_noise_mean(game: Game, x, t: float, h: float | None = None, order: int = 64) -> np.ndarray:
    """``m(x, t) = E[ε ξ̃]/E[ξ̃]``: the infinite-sample limit of the estimator's ``Σ w ε⁰/Σ w`` (SPEC §3).

    One Euler step ``x₁ = x + σ√h ε`` (``h = game.dt`` by default), then ``ξ̃ = q`` if ``x₁`` is outside,
    else ``(1 − p_b) ξ(x₁, t + h) + p_b q`` with ``p_b = exp(−2 d₀ d₁/(σ² h))`` the Brownian-bridge
    crossing probability the engine uses (``d`` the distance to the nearer end).  Outside the
    interval the integrals are ``q Φ`` and ``± q φ`` in closed form; inside, ``ξ̃`` is smooth (``ξ``
    is, only ``log ξ`` has a layer) and Gauss–Legendre with ``order`` nodes converges fast."""
    p = interval_params(game)
    h = float(game.dt) if h is None else float(h)
    sq = p.sigma * math.sqrt(h)
    X = np.atleast_1d(np.asarray(x, dtype=float))
    ea, eb = (p.lo - X) / sq, (p.hi - X) / sq
    a, b = np.clip(ea, -12.0, 12.0), np.clip(eb, -12.0, 12.0)
    g, gw = _gauss_legendre(int(order))
    eps = (a + b)[:, None] / 2 + (b - a)[:, None] / 2 * g[None, :]
    wts = (b - a)[:, None] / 2 * gw[None, :] * np.exp(-eps**2 / 2) / math.sqrt(2 * math.pi)
    x1 = X[:, None] + sq * eps
    d0 = np.minimum(X - p.lo, p.hi - X)[:, None]
    d1 = np.minimum(x1 - p.lo, p.hi - x1)
    pb = np.exp(-2 * np.maximum(d0, 0) * np.maximum(d1, 0) / sq**2)
    xi1 = interval_xi(game, x1, min(t + h, p.T))
    xt = (1 - pb) * xi1 + pb * p.q
    phi_a, phi_b = np.exp(-ea**2 / 2), np.exp(-eb**2 / 2)
    num = np.sum(wts * eps * xt, axis=1) + p.q * (phi_b - phi_a) / math.sqrt(2 * math.pi)
    den = np.sum(wts * xt, axis=1) + p.q * (ndtr(ea) + ndtr(-eb))
    m = num / den
    return m.reshape(np.shape(x)) if np.ndim(x) else m[0]


def _reweighted(game: Game, h: float, X, t: float) -> np.ndarray:
    sigma = interval_params(game).sigma
    return sigma * reweighted_noise_mean(game, X, t, h) / math.sqrt(h)


def reweighted_drift(game: Game, h: float | None = None) -> Drift:
    """``(X, t) -> σ m(X, t)/√h``: the path-integral ``u* + v*`` in the infinite-sample limit.

    With ``G_u = G_v = 1``, ``R_u = 1``, ``R_v = γ²``: ``u* = g/(1 − 1/γ²)``,
    ``v* = −g/(γ²(1 − 1/γ²))``, so ``u* + v* = g = σ m/√h`` (SPEC §3)."""
    interval_params(game)
    return partial(_reweighted, game, float(game.dt) if h is None else float(h))
