"""Weighted path statistics: what every estimate makes of a batch of sample paths.

Below the estimator and the importance sampler, above the engine.  Each path ``i`` carries a
log weight ``ℓ_i = −S_i/λ + log dP/dQ`` (``dP/dQ = 1`` without a proposal); everything here is
computed in log space (log-sum-exp), so weights that underflow ``exp`` are handled.

* :func:`weighted_stats`, :func:`weighted_probability`: the self-normalised statistics of one run;
* :func:`defensive_count`, :func:`mixture_coef`, :func:`mixture_log_lr`: the defensive mixture
  (a share of every run's paths drawn from the plain law);
* :func:`batch_paths`: the engine's input layout of several runs' paths;
* :func:`control_gains`: the maps from the weighted first-step noise ``m`` to ``u*``, ``v*``;
* :func:`first_step_drift`, :func:`noise_in_plain_units`: a proposal's first step, which the
  ``u*``, ``v*`` estimates see in units of the uncontrolled noise;
* :func:`pareto_k` and its rules (:func:`pareto_k_threshold`, :func:`pareto_k_samples_needed`):
  PSIS's Pareto k̂, which sees a heavy tail of the weights that the ESS cannot.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ._engine.paths import tracking_drift
from .game import GameStructure

__all__ = ["DEGENERATE_ESS", "weighted_stats", "weighted_probability", "defensive_count", "mixture_coef",
           "mixture_log_lr", "batch_paths", "control_gains", "first_step_drift", "noise_in_plain_units",
           "PARETO_MIN_TAIL", "pareto_k", "pareto_tail_size", "pareto_k_threshold", "pareto_k_samples_needed",
           "pareto_k_stderr"]

#: below this effective sample size a Solution is flagged ``degenerate``
DEGENERATE_ESS = 10.0


def weighted_stats(logw, eps0, valid):
    """Self-normalised statistics of one run's weights (all in log space).

    ``logw (S,)``, ``eps0 (S, noise_dim)``, ``valid (S,)`` → log ξ, relative stderr of ξ,
    ESS, weighted mean m of ε⁰ and its covariance.

    The spread of the weights is computed centred: with ``q_i = w_i/w̄ − 1 = expm1(ℓ_i − log ξ)``
    over the ``N`` valid paths, ``v = Σ (q_i − q̄)² / (N (1 + q̄)²)`` is ``N Σp² − 1`` (the squared
    coefficient of variation of the weights), so the relative stderr ``√(v/(N − 1))`` and the
    ESS ``(Σw)²/Σw² = N/(1 + v)`` survive nearly uniform weights (``N Σp² − 1`` itself cancels
    to zero in float32 when the weights differ by less than about 10⁻³), and the ESS never
    exceeds ``N``."""
    n_valid = jnp.sum(valid)
    logw = jnp.where(valid, logw, -jnp.inf)
    lse = jax.nn.logsumexp(logw)
    p = jnp.exp(logw - lse)  # normalised weights
    n = n_valid.astype(logw.dtype)
    log_xi = lse - jnp.log(n)
    q = jnp.where(valid, jnp.expm1(jnp.where(valid, logw, log_xi) - log_xi), 0.0)  # w_i / mean(w) − 1
    q_mean = jnp.sum(q) / n  # 0 up to the rounding of log ξ, which centring removes
    v = jnp.sum(jnp.where(valid, (q - q_mean) ** 2, 0.0)) / (n * (1.0 + q_mean) ** 2)
    ess = n / (1.0 + v)
    rel_se = jnp.sqrt(v / jnp.maximum(n - 1.0, 1.0))
    m = p @ eps0
    d = eps0 - m
    cov = (d * (p * p)[:, None]).T @ d
    return log_xi, rel_se, ess, m, cov


def weighted_probability(logw, event, valid):
    """Self-normalised probability of ``event`` under the weights, with its delta-method stderr.

    ``P = Σ p_i e_i`` with ``p`` the normalised weights; ``Var P ≈ Σ p_i² (e_i − P)²`` (the same
    first-order rule as the covariance of ``m`` in :func:`weighted_stats`)."""
    logw = jnp.where(valid, logw, -jnp.inf)
    p = jnp.exp(logw - jax.nn.logsumexp(logw))
    e = event.astype(logw.dtype)
    prob = jnp.sum(p * e)
    se = jnp.sqrt(jnp.sum(p * p * (e - prob) ** 2))
    return prob, se


def defensive_count(samples: int, defensive: float) -> int:
    """How many of a run's ``samples`` paths a defensive mixture draws from the plain law."""
    if not 0.0 <= float(defensive) < 1.0:
        raise ValueError(f"defensive must be in [0, 1), got {defensive}")
    return int(round(float(defensive) * int(samples)))


def mixture_coef(samples: int, n_plain: int, runs: int, padded: int, dtype):
    """Per-path drift coefficients of a defensive mixture: the first ``n_plain`` paths of every run
    are drawn from the plain law (0), the others from the proposal (1); padding paths get 1."""
    c = jnp.where(jnp.arange(samples) < n_plain, 0.0, 1.0).astype(dtype)
    c = jnp.tile(c, runs)
    pad = padded - runs * samples
    return jnp.concatenate([c, jnp.ones(pad, dtype)]) if pad else c


def mixture_log_lr(log_lr, samples: int, n_plain: int):
    """``log dP/dQ_mix`` of the deterministic defensive mixture from each path's ``log dP/dQ_α``.

    With ``n_plain`` of ``samples`` paths drawn from ``P`` and the rest from ``Q_α`` (fixed
    counts), weighting every path by ``dP/dQ_mix = 1/(ρ + (1−ρ) dQ_α/dP)``, ``ρ = n_plain/samples``,
    keeps every self-normalised estimate consistent and the plain-law expectations unbiased
    (the balance heuristic of multiple importance sampling), whichever component drew the path;
    the weights are bounded by ``1/ρ``, so the variance is never more than ``1/ρ`` times the plain
    estimator's.  ``n_plain = 0`` returns ``log_lr`` unchanged."""
    if not n_plain:
        return log_lr
    rho = n_plain / samples
    dtype = log_lr.dtype
    return -jnp.logaddexp(jnp.asarray(np.log(rho), dtype), jnp.asarray(np.log1p(-rho), dtype) - log_lr)


def batch_paths(x, run_ids, active, samples: int, padded: int):
    """The engine's inputs for ``samples`` paths from each run's state, padded to ``padded`` paths.

    Path ``i`` of run ``r`` gets the id ``run_ids[r]·samples + i`` (its noise stream);
    padding paths are marked invalid.  Returns ``(x (P, n), ids, valid, group)``."""
    runs = x.shape[0]
    xs = jnp.repeat(x, samples, axis=0)
    ids = (run_ids.astype(jnp.uint32)[:, None] * jnp.uint32(samples)
           + jnp.arange(samples, dtype=jnp.uint32)[None, :]).reshape(-1)
    valid = jnp.repeat(active, samples)
    group = jnp.repeat(jnp.arange(runs, dtype=jnp.int32), samples)
    pad = padded - runs * samples
    if pad:
        xs = jnp.concatenate([xs, jnp.repeat(xs[:1], pad, axis=0)])
        ids = jnp.concatenate([ids, jnp.zeros(pad, jnp.uint32)])
        valid = jnp.concatenate([valid, jnp.zeros(pad, bool)])
        group = jnp.concatenate([group, jnp.zeros(pad, jnp.int32)])
    return xs, ids, valid, group


def control_gains(structure: GameStructure) -> Callable:
    """The gains at one state: ``gains(x, t, p, sqrt_h) -> (A_u, A_v, A_unaware)`` with ``u* = A_u m``,
    ``v* = A_v m`` and the unaware agent's ``ũ* = A_unaware m`` (the game with ``G_v = 0``), for the
    game's numbers ``p`` (:class:`~saddlepath.game.GameParameters`) and a first step of length ``h``.

    ``m`` is the weighted mean of the first-step noise; with ``g = Σ m / √h``,
    ``u* = R_u⁻¹ G_uᵀ M⁺ g`` and ``v* = −R_v⁻¹ G_vᵀ M⁺ g``, ``M = G_u R_u⁻¹ G_uᵀ − G_v R_v⁻¹ G_vᵀ``;
    the unaware agent's ``M`` is ``G_u R_u⁻¹ G_uᵀ``.  Under ``jax.jit`` the gains a caller does
    not use are not computed."""
    noise_dim = structure.k

    def gains(x, t, p, sqrt_h):
        Sigma = structure.sigma(x, t, p)
        G_u = structure.g_u(x, t, p)
        R_u_inv = jnp.asarray(p.R_u_inv, x.dtype)
        M_pinv = jnp.linalg.pinv(structure.M(x, t, p))
        scale = 1.0 / sqrt_h  # a division by √h as XLA computes one by a constant
        A_u = R_u_inv @ G_u.T @ M_pinv @ Sigma * scale
        if structure.has_adversary:
            A_v = -jnp.asarray(p.R_v_inv, x.dtype) @ structure.g_v(x, t, p).T @ M_pinv @ Sigma * scale
        else:
            A_v = jnp.zeros((0, noise_dim), x.dtype)
        M_unaware = G_u @ R_u_inv @ G_u.T
        A_unaware = R_u_inv @ G_u.T @ jnp.linalg.pinv(M_unaware) @ Sigma * scale
        return A_u, A_v, A_unaware

    return gains


def first_step_drift(alpha, k0, x, t, feedback: Callable | None, steps: int, dtype, tracking: bool = False):
    """Each run's proposal drift on the decision's first step, ``α⁰ = α[k0] (+ α_fb(x, t))``.

    ``alpha (R, steps, noise_dim)`` absolute-indexed, ``x (R, n)``; returns ``(R, noise_dim)``.
    With ``tracking`` the rows are tracking tables (:func:`saddlepath._engine.paths.tracking_drift`)."""
    a0 = alpha[:, jnp.minimum(k0, steps - 1)].astype(dtype)
    if tracking:
        n = x.shape[-1]
        k = (a0.shape[-1] - n) // (1 + n)
        a0 = tracking_drift(a0.T, x.astype(dtype).T, k, n).T
    if feedback is not None:  # the feedback part is evaluated at the decision's state
        a0 = a0 + jax.vmap(feedback, in_axes=(0, None))(x, t).astype(dtype)
    return a0


def noise_in_plain_units(eps0, coef, a0, sqrt_dt: float):
    """The first-step noise ``ε⁰_P = dw⁰/√Δ = ε⁰ + c α⁰ √Δ`` in units of the *uncontrolled* increment.

    ``eps0 (R, S, noise_dim)`` the proposal's normals, ``coef (R, S)`` each path's mixture
    component (1: drawn with the drift, 0: from the plain law), ``a0 (R, noise_dim)`` from
    :func:`first_step_drift`: the ``u*``, ``v*`` estimates are weighted means of ``ε⁰_P``."""
    return eps0 + coef[..., None] * a0[:, None, :] * sqrt_dt


# --- The Pareto k̂ diagnostic (PSIS: Vehtari, Simpson, Gelman, Yao & Gabry, JMLR 25, 2024) ----------
#
# The ESS is estimated from the batch and cannot see a tail the batch missed; the shape k̂ of a
# generalized Pareto distribution (GPD) fitted to the largest weights can.  The fit is Zhang &
# Stephens' (2009) empirical-Bayes estimator as PSIS (arviz-stats, posterior/loo) runs it, but
# computed in log space throughout, so neither a −50 offset nor a wide spread of the tail's log
# weights underflows ``exp``.

#: fewest tail weights PSIS fits a GPD to; fewer valid weights (S < 25) give ``pareto_k = NaN``
PARETO_MIN_TAIL = 5

_ZS_PRIOR_N = 10.0  # the weakly informative prior on k̂: as ``_ZS_PRIOR_N`` tail draws at 0.5
_ZS_PRIOR_K = 0.5
_ZS_MIN_WEIGHT = 10 * float(np.finfo(np.float64).eps)  # grid points arviz-stats drops as negligible


def pareto_tail_size(S):
    """How many of ``S`` weights PSIS fits the GPD to: ``M = ⌊min(S/5, 3√S)⌋`` (Appendix H).

    Rounded down as arviz-stats does (posterior and loo round up: one more tail weight where
    ``3√S`` or ``S/5`` is not an integer).  Exact integer arithmetic; ``S`` a Python int (gives an
    int) or an integer JAX array."""
    if isinstance(S, int | np.integer):
        S = int(S)
        r = int(np.floor(np.sqrt(9.0 * S)))
        r = r - 1 if r * r > 9 * S else (r + 1 if (r + 1) ** 2 <= 9 * S else r)  # ⌊√(9S)⌋ exactly
        return min(S // 5, r)
    S = jnp.asarray(S, jnp.int32)
    return jnp.minimum(S // 5, _isqrt(9 * S))


def _isqrt(n):
    """``⌊√n⌋`` of a non-negative integer JAX array, exactly."""
    r = jnp.floor(jnp.sqrt(n.astype(jnp.float32))).astype(jnp.int32)
    r = jnp.where(r * r > n, r - 1, r)
    return jnp.where((r + 1) * (r + 1) <= n, r + 1, r)


def _log1mexp(a):
    """``log(1 − eᵃ)`` for ``a ≤ 0``, accurate at both ends (−inf at ``a = 0``)."""
    return jnp.where(a > -0.6931471805599453, jnp.log(-jnp.expm1(a)), jnp.log1p(-jnp.exp(a)))


def _zs_shape(a, l1, D, n, mask, m_max: int):
    """Zhang–Stephens' posterior-mean GPD shape of excesses ``x_i`` given in log space.

    In units of the largest excess: ``a_i = log x̃_i`` (``≤ 0``), ``l1_i = log(1 − x̃_i)`` and
    ``D = −log x̃_q`` (``x̃_q`` the first quartile), over the ``n`` entries where ``mask``.  arviz's
    grid ``θ_j = 1/x_max + (1 − √(m/(j − ½)))/(3 x_q)`` is ``θ_j = 1 − e^{t_j}`` here, and every
    ``log(1 − θ x̃_i) = logaddexp(l1_i, t + a_i)``, so nothing over- or underflows.  The shape
    returned is PSIS's ``k̂`` (positive: heavy tail), before the prior."""
    dtype = a.dtype
    nf = n.astype(dtype)
    m_est = 30 + _isqrt(n)
    j = jnp.arange(1, m_max + 1)
    on = j <= m_est
    c = jnp.sqrt(m_est.astype(dtype) / (j.astype(dtype) - 0.5)) - 1.0  # > 0 on the grid
    t = jnp.log(jnp.where(on, c, 1.0) / 3.0) + D  # θ_j = 1 − e^{t_j}
    g = jnp.logaddexp(l1[None, :], t[:, None] + a[None, :])  # log(1 − θ_j x̃_i)
    k = jnp.sum(jnp.where(mask[None, :], g, 0.0), axis=1) / nf
    log_theta = jnp.where(t > 0, t + _log1mexp(-jnp.abs(t)), _log1mexp(-jnp.abs(t)))  # log|1 − e^t|
    ll = nf * (log_theta - jnp.log(jnp.abs(k)) - k - 1.0)  # profile log-likelihood of θ_j
    ll = jnp.where(on & (k != 0.0) & jnp.isfinite(log_theta), ll, -jnp.inf)
    w = jax.nn.softmax(ll)
    w = jnp.where(w >= _ZS_MIN_WEIGHT, w, 0.0)
    w = w / jnp.sum(w)
    T = jax.nn.logsumexp(jnp.where(w > 0, t, -jnp.inf), b=w)  # θ_post = Σ w_j θ_j = 1 − e^T
    return jnp.sum(jnp.where(mask, jnp.logaddexp(l1, T + a), 0.0)) / nf


def _pareto_k_1d(log_w, ok):
    """:func:`pareto_k` of one run: ``log_w (S,)`` and its mask ``ok`` of valid finite entries."""
    dtype = log_w.dtype
    m_static = pareto_tail_size(int(log_w.shape[-1]))
    n = jnp.sum(ok).astype(jnp.int32)
    M = pareto_tail_size(n)
    top = jax.lax.top_k(jnp.where(ok, log_w, -jnp.inf), m_static + 1)[0]  # descending
    # without the barrier XLA's CPU backend fuses the top-k (a sort) into each of its consumers and
    # recomputes it there: 9x the cost of the whole k̂ (benchmarks/pareto_cost.py)
    top = jax.lax.optimization_barrier(top)
    top = top - top[0]  # shift invariance: the largest log weight is 0
    u = top[M]  # the threshold: the (M+1)-th largest weight
    i = jnp.arange(m_static + 1)
    mask = (i < M) & (top > u)  # the exceedances (strictly above u, as in peaks over threshold)
    n_exc = jnp.sum(mask).astype(jnp.int32)
    safe = jnp.where(mask, top, 0.0)
    u_safe = jnp.where(jnp.isfinite(u), u, -1.0)
    lx = jnp.where(mask, safe + _log1mexp(jnp.minimum(u_safe - safe, 0.0)), -jnp.inf)  # log(w_i − u)
    a = jnp.where(mask, lx - lx[0], 0.0)  # log of the excesses over the largest one
    l1 = jnp.where(mask, _log1mexp(safe) - lx[0], 0.0)  # log(1 − x̃_i) = log(w_0 − w_i) − log(w_0 − u)
    q = n_exc - (n_exc + 2) // 4  # descending index of arviz's quartile ary[int(n/4 + 0.5) − 1]
    D = -a[jnp.clip(q, 0, m_static)]
    n_fit = jnp.maximum(n_exc, 1)
    k = _zs_shape(a, l1, D, n_fit, mask, 30 + int(np.sqrt(m_static)) + 1)
    nf = n_exc.astype(dtype)
    k = (nf * k + _ZS_PRIOR_N * _ZS_PRIOR_K) / (nf + _ZS_PRIOR_N)
    flat = (n_exc == 0) | (top[jnp.maximum(n_exc - 1, 0)] == top[0])  # the exceedances are all equal
    k = jnp.where(flat, -jnp.inf, k)
    return jnp.where(M >= PARETO_MIN_TAIL, k, jnp.nan).astype(dtype)


def pareto_k(log_w, valid=None):
    """PSIS's Pareto k̂ of a batch's weights: the GPD shape fitted to the ``M`` largest weights.

    ``log_w (..., S)`` log weights (any offset), ``valid`` an optional mask of the same shape;
    returns ``(...)``.  Non-finite log weights count as invalid.  ``S`` is the number of valid
    weights (a dynamic count: the function is jit- and vmap-able with static shapes), ``M =``
    :func:`pareto_tail_size` ``(S)``, the threshold ``u`` the (M+1)-th largest weight, and the fit
    Zhang & Stephens' empirical-Bayes estimator with PSIS's prior ``k̂ ← (M k̂ + 10·½)/(M + 10)``,
    as arviz-stats computes it (within float rounding), in log space.

    Conventions: ``k̂ > ``:func:`pareto_k_threshold` ``(S)`` flags an unreliable estimate.
    Exceedances are the tail weights strictly above ``u``: a tail whose exceedances are all equal
    (all weights equal, or two-valued weights such as exits against survivors with ``V = ψ = 0``)
    has no tail to fit and gets ``−inf``, the best case.  Fewer than 25 valid weights (``M < 5``)
    give NaN, as PSIS fits no tail there."""
    log_w = jnp.asarray(log_w)
    if log_w.ndim == 0:
        raise ValueError("pareto_k needs log weights with a sample axis, shape (..., S)")
    if not jnp.issubdtype(log_w.dtype, jnp.floating):
        log_w = log_w.astype(jnp.result_type(float))
    ok = jnp.isfinite(log_w)
    if valid is not None:
        ok = ok & jnp.broadcast_to(jnp.asarray(valid, bool), log_w.shape)
    if pareto_tail_size(int(log_w.shape[-1])) < PARETO_MIN_TAIL:
        return jnp.full(log_w.shape[:-1], jnp.nan, log_w.dtype)
    return jnp.vectorize(_pareto_k_1d, signature="(s),(s)->()")(log_w, ok)


def pareto_k_threshold(S):
    """PSIS's reliability threshold ``min(1 − 1/log10 S, 0.7)`` (JMLR 2024, §3.2.4 and eq. 13).

    Above it the self-normalised estimate from ``S`` weights has a large error with high
    probability; it grows with ``S`` (0.5 at S = 100, 0.67 at 10³) and is capped at 0.7."""
    S = jnp.asarray(S, jnp.result_type(float))
    return jnp.minimum(1.0 - 1.0 / jnp.log10(S), 0.7)


def pareto_k_samples_needed(k):
    """About how many samples a reliable estimate needs at Pareto shape ``k``: ``10^{1/(1 − k)}``.

    PSIS's eq. 11, with ``k`` floored at 0 as posterior and arviz do (a bounded tail, ``k ≤ 0``,
    still needs about 10); ``inf`` for ``k ≥ 1`` (no finite mean), NaN for NaN."""
    k = jnp.asarray(k, jnp.result_type(float))
    kk = jnp.maximum(k, 0.0)
    out = jnp.where(kk < 1.0, 10.0 ** (1.0 / (1.0 - jnp.minimum(kk, 0.999))), jnp.inf)
    return jnp.where(jnp.isnan(k), jnp.nan, out)


def pareto_k_stderr(k, M):
    """Approximate standard error of :func:`pareto_k` at shape ``k`` from ``M`` tail weights.

    The asymptotic variance of the GPD shape's efficient estimators, ``(1 + k)²/M`` (Smith 1987;
    Zhang & Stephens' estimator attains it asymptotically), scaled by the prior's shrinkage
    ``M/(M + 10)``; valid for ``k > −½``.  ``tests/test_pareto.py`` checks it against the spread
    of k̂ over replicate batches."""
    k = jnp.asarray(k, jnp.result_type(float))
    M = jnp.asarray(M, k.dtype)
    return (1.0 + k) / jnp.sqrt(M) * M / (M + _ZS_PRIOR_N)
