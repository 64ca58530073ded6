"""Closed forms of Brownian motion on an interval: survival, exit probability, and the interval game's ξ,
saddle drift and ``P*`` (the reference of :func:`saddlepath.examples.interval`, whose docstring derives them).

The survival of Brownian motion of intensity ``σ`` in ``(lo, hi)`` for a time ``τ`` is a sine series
for long times and a method-of-images series for short ones (:data:`SWITCH_RATIO`), each truncated
where its terms fall below ``e^{−TAIL}`` of the leading one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.special import erf, erfc, ndtr

from .game import Game

__all__ = ["IntervalParams", "interval_params", "survival", "survival_gradient", "exit_probability", "interval_xi",
           "interval_grad_log_xi", "interval_saddle_drift", "interval_failure_probability", "SWITCH_RATIO"]

#: ``σ²τ/L²`` below which the method-of-images series is used (the sine series above it)
SWITCH_RATIO = 0.05

#: truncation: terms smaller than ``e^{−TAIL}`` of the leading one are dropped
TAIL = 46.0


@dataclass(frozen=True)
class IntervalParams:
    """What the closed form needs: the interval, ``σ``, ``q = e^{−η/λ}``, ``λ`` and ``T``."""

    lo: float
    hi: float
    sigma: float
    q: float
    lam: float
    T: float


def interval_params(game: Game) -> IntervalParams:
    """The closed form's parameters of an :func:`interval` game (``ValueError`` for another game)."""
    p = game.params
    if game.name != "interval" or not {"sigma", "lo", "hi", "gamma2"} <= set(p):
        raise ValueError(f"the interval closed form needs a game built by examples.interval, got {game.name!r}")
    lam = float(game.lam)
    return IntervalParams(lo=p["lo"], hi=p["hi"], sigma=p["sigma"], q=math.exp(-float(game.eta) / lam), lam=lam,
                          T=float(game.T))


# ------------------------------------------------------------------ survival of Brownian motion
def _prepare(x, tau, lo: float, hi: float, sigma: float):
    x, tau = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(tau, dtype=float))
    if np.any(tau < 0):
        raise ValueError("the remaining time tau must be non-negative")
    if not (hi > lo and sigma > 0):
        raise ValueError(f"need lo < hi and sigma > 0, got lo={lo}, hi={hi}, sigma={sigma}")
    L = hi - lo
    y = x - lo
    inside = (y > 0) & (y < L)
    return y, tau, L, inside, sigma**2 * tau / L**2


def _sine(y, tau, L: float, sigma: float, r):
    """``(S, 1 − S, ∂_y S)`` by the eigenfunction series ``S = Σ_{k odd} 4/(kπ) sin(kπy/L) e^{−k²π²σ²τ/(2L²)}``."""
    kmax = int(math.ceil(math.sqrt(2 * TAIL / (math.pi**2 * max(float(np.min(r)), 1e-300))))) + 2
    S = np.zeros(y.shape)
    dS = np.zeros(y.shape)
    for k in range(1, kmax + 1, 2):
        e = np.exp(-(k * math.pi) ** 2 * r / 2)
        S += 4 / (k * math.pi) * np.sin(k * math.pi * y / L) * e
        dS += 4 / L * np.cos(k * math.pi * y / L) * e
    return S, 1.0 - S, dS


def _images(y, tau, L: float, sigma: float, r):
    """``(S, 1 − S, ∂_y S)`` by images: ``S = Σ_{m∈Z} (−1)^m [Φ((mL + y)/s) − Φ((mL − y)/s)]``, ``s = σ√τ``.

    The ``m = 0`` term is ``erf(y/(s√2))``; ``1 − S = erfc(y/(s√2)) + 2 Σ_{m≥1} (−1)^{m+1} E_m`` keeps
    the exit probability's relative accuracy where it is small."""
    s = sigma * np.sqrt(tau)
    mmax = int(math.ceil(math.sqrt(2 * TAIL * max(float(np.max(r)), 0.0)))) + 2
    z = y / (s * math.sqrt(2))
    S = erf(z)
    exit_ = erfc(z)
    dS = 2 * np.exp(-z * z) / (s * math.sqrt(2 * math.pi))
    for m in range(1, mmax + 1):
        # E_m = Φ((mL + y)/s) − Φ((mL − y)/s) = Φc((mL − y)/s) − Φc((mL + y)/s), the same for ±m
        a, b = (m * L - y) / s, (m * L + y) / s
        Em = ndtr(-a) - ndtr(-b)
        dEm = (np.exp(-a * a / 2) + np.exp(-b * b / 2)) / (s * math.sqrt(2 * math.pi))
        sign = -1.0 if m % 2 else 1.0
        S = S + 2 * sign * Em
        exit_ = exit_ - 2 * sign * Em
        dS = dS + 2 * sign * dEm
    return S, exit_, dS


def _survival_all(x, tau, lo: float, hi: float, sigma: float, method: str = "auto"):
    """``(S, 1 − S, ∂_x S)`` at ``x`` (arrays), ``S = 0`` outside the open interval, ``S = 1`` inside at ``τ = 0``."""
    if method not in ("auto", "sine", "images"):
        raise ValueError(f"method must be 'auto', 'sine' or 'images', got {method!r}")
    y, tau, L, inside, r = _prepare(x, tau, lo, hi, sigma)
    S = np.zeros(y.shape)
    exit_ = np.ones(y.shape)
    dS = np.zeros(y.shape)
    on = (y >= 0) & (y <= L) & (tau > 0)  # the boundary itself: S = 0, the gradient from inside
    use_sine = on & ((r >= SWITCH_RATIO) if method == "auto" else (method == "sine"))
    use_images = on & ~use_sine
    for sel, fn in ((use_sine, _sine), (use_images, _images)):
        if np.any(sel):
            S[sel], exit_[sel], dS[sel] = fn(y[sel], tau[sel], L, sigma, r[sel])
    S = np.where(inside, np.clip(S, 0.0, 1.0), 0.0)
    exit_ = np.where(inside, np.clip(exit_, 0.0, 1.0), 1.0)
    S = np.where(inside & (tau == 0), 1.0, S)
    exit_ = np.where(inside & (tau == 0), 0.0, exit_)
    return S, exit_, dS


def survival(x, tau, lo: float, hi: float, sigma: float, method: str = "auto") -> np.ndarray:
    """Probability that ``x + σ w(s)`` stays in ``(lo, hi)`` for ``0 ≤ s ≤ τ`` (``x``, ``τ`` broadcast).

    ``S`` solves the heat equation ``∂_τ S = ½σ² ∂²_y S`` on ``(0, L)`` (``y = x − lo``, ``L = hi − lo``)
    with ``S = 0`` at the ends and ``S(·, 0) = 1``.  Expanding in the Dirichlet eigenfunctions
    ``sin(kπy/L)`` (the sine coefficients of 1 are ``4/(kπ)`` for odd ``k``, 0 for even) gives
    ``S = Σ_{k odd} 4/(kπ) sin(kπy/L) e^{−k²π²σ²τ/(2L²)}``, fast for large ``τ``; integrating the
    killed kernel of the reflection principle, ``Σ_n [φ_s(z − y − 2nL) − φ_s(z + y − 2nL)]``
    (``s = σ√τ``), over ``z ∈ (0, L)`` gives the images ``S = Σ_{m∈Z} (−1)^m [Φ((mL + y)/s) −
    Φ((mL − y)/s)]``, fast for small ``τ``.
    ``method="auto"`` sums the sine (eigenfunction) series where ``σ²τ/L² ≥`` :data:`SWITCH_RATIO`
    and the method-of-images series below it (each truncated at relative terms ``e^{−46}``), so
    it is accurate for every ``τ``; ``"sine"`` or ``"images"`` force one (tests compare them)."""
    return _survival_all(x, tau, lo, hi, sigma, method)[0]


def exit_probability(x, tau, lo: float, hi: float, sigma: float, method: str = "auto") -> np.ndarray:
    """``1 − S``: the probability of leaving ``(lo, hi)`` within ``τ``, accurate also where it is tiny."""
    return _survival_all(x, tau, lo, hi, sigma, method)[1]


def survival_gradient(x, tau, lo: float, hi: float, sigma: float, method: str = "auto") -> np.ndarray:
    """``∂_x S(x, τ)`` (the series differentiated term by term; 0 outside the closed interval)."""
    return _survival_all(x, tau, lo, hi, sigma, method)[2]


# ------------------------------------------------------------------ the game's closed form
def _remaining(p: IntervalParams, t):
    tau = p.T - np.asarray(t, dtype=float)
    if np.any(tau < -1e-12 * max(1.0, abs(p.T))):
        raise ValueError(f"t must not exceed T = {p.T}")
    return np.maximum(tau, 0.0)


def interval_xi(game: Game, x, t=0.0, method: str = "auto") -> np.ndarray:
    """``ξ(x, t) = q + (1 − q) S(x, T − t)``: ``V = ψ = 0`` leaves the exit as the only cost, ``e^{−η/λ} = q``."""
    p = interval_params(game)
    S = survival(x, _remaining(p, t), p.lo, p.hi, p.sigma, method)
    return p.q + (1 - p.q) * S


def interval_grad_log_xi(game: Game, x, t=0.0, method: str = "auto") -> np.ndarray:
    """``∂_x log ξ = (1 − q) ∂_x S / ξ`` (finite up to the boundary, where ``ξ = q``)."""
    p = interval_params(game)
    S, _, dS = _survival_all(x, _remaining(p, t), p.lo, p.hi, p.sigma, method)
    return (1 - p.q) * dS / (p.q + (1 - p.q) * S)


def interval_saddle_drift(game: Game, x, t=0.0, method: str = "auto") -> np.ndarray:
    """The saddle closed loop's drift ``u* + v* = λ M ∂_x log ξ = σ² ∂_x log ξ`` (SPEC §6)."""
    return interval_params(game).sigma ** 2 * interval_grad_log_xi(game, x, t, method)


def interval_failure_probability(game: Game, x, t=0.0, method: str = "auto") -> np.ndarray:
    """``P*(x, t) = q (1 − S)/ξ``: the exit probability under the h-transformed law ``dQ*/dP = w/ξ``."""
    p = interval_params(game)
    S, exit_, _ = _survival_all(x, _remaining(p, t), p.lo, p.hi, p.sigma, method)
    return p.q * exit_ / (p.q + (1 - p.q) * S)
