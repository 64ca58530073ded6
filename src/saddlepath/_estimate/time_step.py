"""The time step's error of an estimate: the same Brownian paths at ``Δ`` and at ``Δ/2``.

An estimate at the game's step ``Δ`` is paired with a batch of the same paths on the grid of ``Δ/2``:
the same path ids and noise key, each whole step's normal split by Lévy's midpoint construction
(:func:`saddlepath._engine.random.refined_normal_rows`), so that both batches see one Brownian motion.
The change of each answer (``J``, ``u*``, ``v*``, ``P*_fail``) from ``Δ`` to ``Δ/2`` is then a difference
of two strongly correlated estimates, and its standard error comes from each path's pair of
contributions (the two ratio estimators' influence functions, path by path): the common noise cancels,
and what is left is the time step's effect.

For a scheme of weak order ``p`` the error at ``Δ`` is ``(est(Δ) − est(Δ/2)) · 2^p/(2^p − 1)``, and the
Richardson extrapolation ``est(Δ/2) + (est(Δ/2) − est(Δ))/(2^p − 1)`` removes it to leading order.
saddlepath assumes ``p = 1`` (:data:`ORDER`): the exit through a boundary between grid points is first
order even where the drift is integrated to second order (docs: "The time step").
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .._engine.options import EngineOptions
from ..game import Game
from ..weights import pareto_k_threshold
from .estimates import Estimates
from .verdict import host_pareto_k

__all__ = ["ORDER", "refined_game", "refined_options", "refined_time", "refined_rows", "paired_change",
           "time_step_advice"]

#: the weak order assumed for the error estimate and the extrapolation
ORDER = 1


def refined_game(game: Game) -> Game:
    """The game on the grid of ``Δ/2`` (the same functions and numbers: its kernels are compiled once)."""
    return game.replace(dt=float(game.dt) / 2)


def refined_options(opts: EngineOptions) -> EngineOptions:
    """``opts`` drawing Lévy-refined normals (:attr:`EngineOptions.refined`), compacting in steps of a
    quarter: half the loop copies to compile for the check batch (results do not depend on compaction)."""
    return dataclasses.replace(opts, refined=True, shrink=min(opts.shrink, 0.25))


def refined_time(game: Game, k0: int, tau: float) -> tuple[int, float]:
    """The start ``(k0, τ)`` on the grid of ``Δ/2`` of a start ``(k0, τ)`` on the game's grid (``τ < Δ``)."""
    half = float(game.dt) / 2
    later = tau >= half * (1 - 1e-9)
    return 2 * int(k0) + int(later), max(float(tau) - half, 0.0) if later else float(tau)


def refined_rows(k0: int, k0_fine: int, steps_fine: int) -> np.ndarray:
    """For each step of the grid of ``Δ/2``, the whole step whose half it is (for paths that start at the
    whole step ``k0`` and the half-step ``k0_fine``): the row of a proposal's table it uses."""
    j = np.arange(steps_fine)
    return np.clip(int(k0) + (j - int(k0_fine)) // 2, 0, None)


def _weights(res: Estimates) -> tuple[np.ndarray, np.ndarray]:
    """The normalized weights ``a`` (mean 1 over the batch) and the valid paths, in float64."""
    logw = np.asarray(res.logw, float).reshape(-1)
    ok = np.isfinite(logw)
    w = np.zeros_like(logw)
    w[ok] = np.exp(logw[ok] - logw[ok].max())
    return w / max(w.mean(), 1e-300), ok


def _influence(res: Estimates) -> dict[str, np.ndarray]:
    """Each path's influence on log ξ, P*_fail, u* and v* (arrays ``(S,)`` or ``(S, dim)``): the
    linearization of the batch's ratio estimators, whose mean over the paths is zero."""
    a, _ = _weights(res)
    exited = np.asarray(res.exited, float).reshape(-1)
    eps = np.asarray(res.eps0, float).reshape(a.size, -1)
    p = np.mean(a * exited)
    m = np.mean(a[:, None] * eps, axis=0)
    dm = a[:, None] * (eps - m)  # (S, k)
    A_u = np.asarray(res.gain_u, float).reshape(-1, eps.shape[1])
    A_v = np.asarray(res.gain_v, float).reshape(-1, eps.shape[1])
    return dict(log_xi=a - 1.0, p_fail=a * (exited - p), u=dm @ A_u.T, v=dm @ A_v.T)


def _values(res: Estimates, lam: float) -> dict[str, np.ndarray]:
    return dict(log_xi=np.asarray(res.log_xi, float).reshape(()), p_fail=np.asarray(res.p_fail, float).reshape(()),
                u=np.asarray(res.u, float).reshape(-1), v=np.asarray(res.v, float).reshape(-1))


def paired_change(coarse: Estimates, fine: Estimates, lam: float, order: int = ORDER) -> dict:
    """The change of every answer from the batch at ``Δ`` (``coarse``) to the same paths at ``Δ/2``
    (``fine``), one run each with per-path weights, noise and gains (``Estimates.eps0``), and the
    Richardson extrapolation of order ``order``: for ``J``, ``u``, ``v`` and ``P*_fail``, ``change``
    (fine − coarse), its standard error, ``error`` (the estimated error at ``Δ``) and ``extrapolated``
    with its standard error, as lists or floats.  The standard errors are those of the paired
    differences: the paths' contributions to the two estimates, subtracted path by path."""
    phi_c, phi_f = _influence(coarse), _influence(fine)
    v_c, v_f = _values(coarse, lam), _values(fine, lam)
    n = phi_c["log_xi"].size
    if phi_f["log_xi"].size != n:
        raise ValueError(f"paired batches must have the same paths, got {n} and {phi_f['log_xi'].size}")
    r = 1.0 / (2**order - 1)
    out = {}
    for name in ("log_xi", "p_fail", "u", "v"):
        d = phi_f[name] - phi_c[name]
        x = (1 + r) * phi_f[name] - r * phi_c[name]
        change = v_f[name] - v_c[name]
        se = np.std(d, axis=0, ddof=1) / math.sqrt(n)
        ext = v_f[name] + r * change
        ext_se = np.std(x, axis=0, ddof=1) / math.sqrt(n)
        if name == "log_xi":  # reported as J = −λ log ξ
            name, change, se, ext, ext_se = "J", -lam * change, lam * se, -lam * ext, lam * ext_se
        out[name] = dict(change=_plain(change), stderr=_plain(se), error=_plain(-(1 + r) * change),
                         extrapolated=_plain(ext), extrapolated_stderr=_plain(ext_se), tail_k=_tail_k(d))
    out["tail_threshold"] = float(pareto_k_threshold(n))
    return out


def _tail_k(d: np.ndarray) -> float:
    """The largest Pareto k̂ of the paired differences' magnitudes (over the components): where it is above
    the threshold a few paths carry the difference, and its standard error is no guide."""
    d = np.abs(np.asarray(d, float).reshape(d.shape[0], -1))
    ks = [host_pareto_k(np.log(np.maximum(d[:, j], 1e-300))) for j in range(d.shape[1])]
    finite = [k for k in ks if np.isfinite(k)]
    return float(max(finite)) if finite else float("-inf")


def _plain(v):
    v = np.asarray(v, float)
    return float(v) if v.ndim == 0 else v.tolist()


def time_step_advice(check: dict, mc_stderr: dict, dt: float, horizon: float, order: int = ORDER,
                     significance: float = 3.0) -> tuple[bool, list[str], float | None]:
    """Whether the time step's estimated error exceeds the Monte Carlo standard error of any answer (and
    is itself significant: the change beyond ``significance`` of its own standard errors, whose paired
    differences are not heavy-tailed: their Pareto k̂ within the threshold), the messages
    saying which, and the largest step that divides the horizon and would bring every such error within
    its standard error (``None`` where none is flagged)."""
    flagged, messages, shrink = False, [], 1.0
    for name, label in (("J", "J"), ("u", "u*"), ("v", "v*"), ("p_fail", "P*_fail")):
        c = check[name]
        if not c["tail_k"] <= check["tail_threshold"]:
            continue  # a few paths carry the difference: no evidence either way (diagnostics keep the k̂)
        err, se_d = np.atleast_1d(c["error"]), np.atleast_1d(c["stderr"])
        change = np.atleast_1d(c["change"])
        mc = np.atleast_1d(mc_stderr[name]) if np.size(mc_stderr[name]) else np.zeros(0)
        if not err.size:
            continue
        mc = np.broadcast_to(mc, err.shape)
        bad = (np.abs(err) > mc) & (np.abs(change) > significance * se_d)
        if np.any(bad):
            flagged = True
            worst = int(np.argmax(np.where(bad, np.abs(err) / np.maximum(mc, 1e-300), 0.0)))
            ratio = float(np.abs(err[worst]) / max(mc[worst], 1e-300))
            shrink = max(shrink, ratio ** (1.0 / order))
            messages.append(f"{label}: the time step's error ≈ {float(err[worst]):+.3g} exceeds the Monte Carlo "
                            f"standard error {float(mc[worst]):.2g}")
    if not flagged:
        return False, [], None
    steps = math.ceil(horizon / dt * shrink - 1e-9)
    return True, messages, horizon / max(steps, 1)
