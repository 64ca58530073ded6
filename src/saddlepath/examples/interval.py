"""Brownian motion on an interval: the 1-D game with a closed form (SPEC §6, §7).

``dx = u dt + v dt + σ dw`` on the open interval ``(lo, hi)``; ``G_u = G_v = 1``, ``Σ = σ``,
``R_u = 1``, ``R_v = γ²`` (``γ² > 1``), ``V = ψ = 0``, so ``λ = σ²/(1 − 1/γ²)``.  The path cost of
the uncontrolled process ``dx̂ = σ dw`` is ``η`` if it leaves the interval before ``T`` and 0
otherwise, so with ``q = e^{−η/λ}`` and ``S(x, τ)`` the probability that Brownian motion of
intensity ``σ`` started at ``x`` stays in the interval for a time ``τ``:

    ξ(x, t) = E[e^{−S_path/λ}] = q (1 − S) + S = q + (1 − q) S(x, T − t),
    saddle drift  u* + v* = σ² ∂_x log ξ = σ² (1 − q) ∂_x S / ξ,
    P*(x, t) = E[w 1{exit}] / E[w] = q (1 − S) / ξ.

Where ``η/λ`` is large the drift grows like ``σ²/d`` near the boundary (``d`` the distance to it)
and saturates at ``σ² (1 − q) ∂_x S / q`` within a layer ``d ≲ q σ √(T − t)``: a decision held
over a step ``Δ`` cannot follow it (SPEC §7), which is what this example is for.

The defaults (``σ = 1`` on ``(−1, 1)``, ``γ² = 2`` so ``λ = 2``, ``η = 24`` so ``η/λ = 12``,
``T = 1``, ``Δ = 0.01``, start ``x = 0``) were chosen so that the exact saddle drift held over
``Δ = 0.01`` fails with a probability of a few per cent from the start (:mod:`saddlepath.pde.
sampled_data`; ``scripts/held_reference.py``), which 2000 closed-loop runs resolve to about
±0.4 %, while ``P* = q (1 − S)/ξ ≈ 5·10⁻⁶``.
"""

from __future__ import annotations

import numpy as np

from .._interval import (
    SWITCH_RATIO,
    IntervalParams,
    exit_probability,
    interval_failure_probability,
    interval_grad_log_xi,
    interval_params,
    interval_saddle_drift,
    interval_xi,
    survival,
    survival_gradient,
)
from ..drawing import plot_paths
from ..game import Game
from ..sets import Box

__all__ = ["interval", "IntervalParams", "interval_params", "survival", "survival_gradient", "exit_probability",
           "interval_xi", "interval_grad_log_xi", "interval_saddle_drift", "interval_failure_probability",
           "SWITCH_RATIO", "plot_runs"]


def interval(sigma: float = 1.0, lo: float = -1.0, hi: float = 1.0, gamma2: float = 2.0, eta: float = 24.0,
             T: float = 1.0, dt: float = 0.01, t0: float = 0.0) -> Game:
    """Brownian motion on ``(lo, hi)``: ``dx = u dt + v dt + σ dw``, ``R_u = 1``, ``R_v = γ²``, ``V = ψ = 0``.

    ``λ = σ²/(1 − 1/γ²)`` (2 at the defaults, ``η/λ = 12``).  The closed form of ``ξ``, the saddle
    drift and ``P*`` are :func:`interval_xi`, :func:`interval_saddle_drift` and
    :func:`interval_failure_probability` (the module docstring says why the defaults)."""
    if not gamma2 > 1:
        raise ValueError(f"gamma2 must exceed 1 (else no λ > 0 exists), got {gamma2}")
    s = float(sigma)
    if not s > 0:
        raise ValueError(f"sigma must be positive, got {sigma}")
    return Game(safe_set=Box([lo], [hi]), G_u=np.ones((1, 1)), G_v=np.ones((1, 1)), Sigma=s * np.ones((1, 1)),
                R_u=np.eye(1), R_v=gamma2 * np.eye(1), eta=eta, t0=t0, T=T, dt=dt, name="interval",
                params=dict(sigma=s, lo=float(lo), hi=float(hi), gamma2=float(gamma2), eta=float(eta), T=float(T),
                            dt=float(dt), t0=float(t0)))


def plot_runs(ax, rollouts, game: Game, x0) -> None:
    """The runs' positions against time (:func:`saddlepath.drawing.plot_paths`), the interval's ends in red."""
    plot_paths(ax, rollouts, game, x0)
    for edge in (game.params["lo"], game.params["hi"]):
        ax.axhline(edge, color="red", lw=1.5)
