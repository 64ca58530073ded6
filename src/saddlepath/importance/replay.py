"""The replay kernel: a batch's sample paths rerun, resampled and summed step by step.

Since the normals are counter-based (:mod:`saddlepath._engine.random`), every path an
:class:`~saddlepath._estimate.estimator.Estimator` drew can be recomputed after the fact.
:func:`path_moments` resamples ``replay`` paths per run from the importance weights (systematic
resampling, which keeps every weighted sum unbiased) and has the engine replay exactly those
(the others start stopped and are compacted away), summing their noise at every step while they
run: the weighted noise moments a :class:`~saddlepath.importance.WarmStart` updates from, and
diagnostics (the batch's ESS and u* standard errors, and what the plain estimator's would be).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .._cache import LRU
from .._engine import random as sprandom
from .._engine.options import EngineOptions, compiler_options, dtype_of, padded_paths
from .._engine.paths import PathInputs, build_paths, first_step, step_lengths
from ..game import Game, GameStructure
from ..weights import (
    batch_paths,
    control_gains,
    defensive_count,
    first_step_drift,
    mixture_coef,
    mixture_log_lr,
    noise_in_plain_units,
)

__all__ = ["ReplayKernel", "replay_kernel", "path_moments"]


class ReplayKernel:
    """Compiled replay of a batch's sample paths for warm starts and diagnostics.

    ``weights(x, k0, run_ids, active, key, alpha)`` reruns the engine on exactly
    the paths an :class:`~saddlepath._estimate.estimator.Estimator` with the same
    arguments draws (same ids, key, alpha) and returns their per-path
    log-weights and log likelihood ratios; ``moments(...)`` takes those,
    resamples ``replay`` paths per run from the weights and replays them step by step,
    returning the weighted noise sums of the alive paths at every step and the
    diagnostics.

    The compiled part is shared by games with the same uncontrolled paths (equal
    :attr:`~saddlepath.game.GameStructure.rollout_key`, e.g. a game and its
    :meth:`~saddlepath.Game.without_adversary`): ``λ``, ``η``, a constant ``Σ`` and the agent's gains
    are its inputs."""

    def __init__(self, game: Game, runs: int, samples: int, opts: EngineOptions, replay: int,
                 defensive: float = 0.0, feedback: Callable | None = None, tracking: bool = False):
        self.game, self.runs, self.samples, self.opts = game, runs, samples, opts
        self.replay = int(replay)
        structure = game.structure
        key = (structure.rollout_key, runs, samples, opts, self.replay, float(defensive), feedback, bool(tracking))
        self.compiled = _REPLAY.get(key, lambda: _ReplayCompiled(structure, runs, samples, opts, replay, defensive,
                                                                 feedback, tracking))
        self.dtype = dtype = self.compiled.dtype
        params = game.parameters()
        self.params, self.lam = params, float(params.lam)
        self.inputs = (jnp.asarray(params.lam, dtype), jnp.asarray(params.eta, dtype),
                       jnp.asarray(params.Sigma, dtype) if structure.Sigma.constant else None)
        self._agent_gains = _AGENT_GAINS.get((structure, dtype), lambda: _agent_gains_fn(structure))

    def _time(self, k0, tau, first):
        dtype = self.dtype
        k0, tau = jnp.asarray(k0, jnp.int32), jnp.asarray(tau, dtype)
        first = first_step(jnp.asarray(np.nan if first is None else first, dtype), k0, tau, self.game.structure, dtype)
        return k0, tau, first

    def weights(self, x, k0, run_ids, active, key, alpha, tau: float = 0.0, first: float | None = None):
        """Per-path ``(logw, log_lr)`` ``(R, samples)`` of the batch (see the class notes)."""
        k0, tau, first = self._time(k0, tau, first)
        return self.compiled.weights(x, k0, run_ids, active, key, alpha, *self.inputs, tau, first)

    def moments(self, logw, log_lr, x, k0, run_ids, active, key, alpha, tau: float = 0.0, first: float | None = None):
        """``(num, den, sq, dc, diagnostics)`` of the batch (see :func:`path_moments`)."""
        game, dtype = self.game, self.dtype
        k0, tau, first = self._time(k0, tau, first)
        t = (jnp.asarray(float(game.t0), dtype) + k0.astype(dtype) * jnp.asarray(float(game.dt), dtype)) + tau
        _, sqrt_h = step_lengths(k0, k0, tau, first, game.steps, float(game.dt), float(np.sqrt(game.dt)), dtype)
        A_u = self._agent_gains(jnp.asarray(x).astype(dtype), t, self.params, sqrt_h)
        return self.compiled.moments(logw, log_lr, x, k0, run_ids, active, key, alpha, *self.inputs, tau, first, A_u)


def _agent_gains_fn(structure: GameStructure):
    """The agent's gains ``(R, m, k)`` at a batch of states, jitted once per structure (numbers as inputs)."""
    gains = control_gains(structure)
    return jax.jit(jax.vmap(lambda xr, tr, p, sqrt_h: gains(xr, tr, p, sqrt_h)[0], in_axes=(0, None, None, None)))


#: replay kernels by rollout structure and settings, and the agents' gains by structure (bounded)
_REPLAY = LRU("replay kernels", 6)
_AGENT_GAINS = LRU("agent gains", 8)


class _ReplayCompiled:
    """The compiled functions of a :class:`ReplayKernel`, for every game with the same rollout."""

    def __init__(self, structure: GameStructure, runs: int, samples: int, opts: EngineOptions, replay: int,
                 defensive: float = 0.0, feedback: Callable | None = None, tracking: bool = False):
        self.game, self.runs, self.samples, self.opts = structure, runs, samples, opts
        self.n_plain = defensive_count(samples, defensive)
        self.dtype = dtype_of(opts.dtype)
        self.paths = runs * samples
        self.padded = padded_paths(self.paths, opts)
        self.replay = int(replay)
        self.feedback = feedback
        self.tracking = bool(tracking)
        # one flat working set (no grouped blocks): a refinement often has few of its runs active,
        # and only a flat set shrinks to those
        self._rollout = build_paths(structure, self.padded, opts, proposal=True, feedback=feedback, tracking=tracking)
        self._replayer = build_paths(structure, self.padded, opts, proposal=True, feedback=feedback, accumulate=runs,
                                       tracking=tracking)
        co = compiler_options(opts)
        self.weights = jax.jit(self._weights, compiler_options=co)
        self.moments = jax.jit(self._moments, compiler_options=co)

    def _inputs(self, key, alpha, eta, sigma, tau, first):
        return PathInputs(key=key, alpha=alpha.astype(self.dtype), eta=eta, sigma=sigma, tau=tau, first=first)

    def _weights(self, x, k0, run_ids, active, key, alpha, lam, eta, sigma, tau, first):
        R, S, P, dtype = self.runs, self.samples, self.paths, self.dtype
        x = x.astype(dtype)
        xs, ids, valid, group = batch_paths(x, run_ids, active, S, self.padded)
        coef = mixture_coef(S, self.n_plain, R, self.padded, dtype)
        out = self._rollout(xs, valid, ids, k0, self._inputs(key, alpha, eta, sigma, tau, first), group, coef)
        ok = (valid & out.finite)[:P].reshape(R, S)
        log_lr = mixture_log_lr(out.log_lr[:P], S, self.n_plain).reshape(R, S)
        logw = jnp.where(ok, -out.cost[:P].reshape(R, S) / lam + log_lr, -jnp.inf)
        return logw, log_lr

    def _diagnostics(self, p, has, logw, log_lr, lse_safe, x, t, k0, key, ids, coef, alpha, A_u, sqrt_h):
        """The whole sample's IS estimate and, from the same samples, what the plain estimator's
        ESS and u* standard errors would be (see :func:`path_moments`)."""
        game, R, S, dtype = self.game, self.runs, self.samples, self.dtype
        noise_dim = game.k
        a0 = first_step_drift(alpha, k0, x, t, self.feedback, game.steps, dtype, self.tracking)
        eps0 = noise_in_plain_units(sprandom.normals(key, ids.reshape(-1), k0, noise_dim, dtype).reshape(R, S, noise_dim),
                                    coef, a0, sqrt_h)
        m = jnp.einsum("rs,rsk->rk", p, eps0)
        d = eps0 - m[:, None, :]
        cov = jnp.einsum("rs,rsk,rsj->rkj", p * p, d, d)
        lq = 2.0 * logw - log_lr - 2.0 * lse_safe[:, None]  # see path_moments: the plain weights' q_i
        q = jnp.where(has[:, None] & jnp.isfinite(logw), jnp.exp(lq), 0.0)
        cov_plain = jnp.einsum("rs,rsk,rsj->rkj", q, d, d)
        u_se = jnp.sqrt(jnp.maximum(jnp.einsum("rck,rkj,rcj->rc", A_u, cov, A_u), 0.0))
        u_se_plain = jnp.sqrt(jnp.maximum(jnp.einsum("rck,rkj,rcj->rc", A_u, cov_plain, A_u), 0.0))
        ess = 1.0 / jnp.maximum(jnp.sum(p * p, axis=1), 1e-30)
        ess_plain = 1.0 / jnp.maximum(jnp.sum(q, axis=1), 1e-30)
        return dict(ess=ess, ess_plain=ess_plain, u_se=u_se, u_se_plain=u_se_plain, m=m)

    def _resample(self, p, has, logw, key, run_ids):
        """``replay`` paths per run drawn from the weights ``p (R, S)`` by systematic resampling:
        ``(drawn (R, S), distinct (R,))``, ``drawn`` each path's share ``j/replay`` of the draws."""
        R, S, dtype, replay = self.runs, self.samples, self.dtype, self.replay
        cdf = jnp.cumsum(p, axis=1)
        cdf = cdf / jnp.where(has[:, None], cdf[:, -1:], 1.0)
        u0 = sprandom.uniforms(key, run_ids.astype(jnp.uint32), self.game.steps + 1, sprandom.UniformStream.RESAMPLE,
                               dtype)  # one per run
        pos = (u0[:, None] + jnp.arange(replay, dtype=dtype)[None, :]) / replay
        idx = jnp.minimum(jax.vmap(jnp.searchsorted)(cdf, pos), S - 1).astype(jnp.int32)  # (R, replay), sorted
        distinct = 1 + jnp.sum(idx[:, 1:] != idx[:, :-1], axis=1)
        drawn = jnp.zeros((R, S), dtype).at[jnp.arange(R)[:, None], idx].add(1.0 / replay)
        drawn = jnp.where(has[:, None] & jnp.isfinite(logw), drawn, 0.0)
        return drawn, distinct

    def _moments(self, logw, log_lr, x, k0, run_ids, active, key, alpha, lam, eta, sigma, tau, first, A_u):
        R, S, P, dtype, replay = self.runs, self.samples, self.paths, self.dtype, self.replay
        x = x.astype(dtype)
        alpha = alpha.astype(dtype)
        k0 = jnp.asarray(k0, jnp.int32)
        t = (jnp.asarray(float(self.game.t0), dtype) + k0.astype(dtype) * jnp.asarray(float(self.game.dt), dtype)) + tau
        _, sqrt_h = step_lengths(k0, k0, tau, first, self.game.steps, float(self.game.dt), float(np.sqrt(self.game.dt)),
                                 dtype)
        # the estimator's own batch layout: path ids, mixture components (one computation, sliced)
        xs, ids_f, valid, group = batch_paths(x, run_ids, active, S, self.padded)
        coef_f = mixture_coef(S, self.n_plain, R, self.padded, dtype)
        ids, coef = ids_f[:P].reshape(R, S), coef_f[:P].reshape(R, S)
        lse = jax.nn.logsumexp(logw, axis=1)  # (R,)
        has = jnp.isfinite(lse) & active
        lse_safe = jnp.where(has, lse, 0.0)
        p = jnp.where(has[:, None], jnp.exp(logw - lse_safe[:, None]), 0.0)  # (R, S)
        diag = self._diagnostics(p, has, logw, log_lr, lse_safe, x, t, k0, key, ids, coef, alpha, A_u, sqrt_h)
        # replay paths resampled from the weights and replayed by the engine itself (same ids, key,
        # proposal, mixture components: the same paths), which sums their noise at every step while
        # they run.  Σ_i p_i h_i ≈ (1/replay) Σ_j h_{i_j} is unbiased for any h, including the noise
        # at every step; keeping the heaviest paths instead would be biased whenever the weights are
        # spread (heavy paths are those whose noise went one way).  A path drawn j times counts
        # j/replay; the others start stopped and cost nothing once the engine compacts them away.
        drawn, distinct = self._resample(p, has, logw, key, run_ids)
        w = (jnp.concatenate([drawn.reshape(-1), jnp.zeros(self.padded - P, dtype)]) if self.padded > P
             else drawn.reshape(-1))
        out = self._replayer(xs, valid & (w > 0), ids_f, k0, self._inputs(key, alpha, eta, sigma, tau, first), group,
                             coef_f, w)
        # replay check: the replayed paths must reproduce the weights they were drawn with
        log_lr_re = mixture_log_lr(out.log_lr[:P], S, self.n_plain).reshape(R, S)
        logw_re = -out.cost[:P].reshape(R, S) / lam + log_lr_re
        mismatch = jnp.max(jnp.where(drawn > 0, jnp.abs(logw_re - logw), 0.0), axis=1)
        diag.update(distinct=distinct, replay_mismatch=mismatch)
        sums = out.sums
        # Σ over resampled copies of (1/replay)² 1{alive} is den / replay
        return sums["num"], sums["den"], sums["den"] / replay, sums["dc"], diag


def replay_kernel(game: Game, runs: int, samples: int, opts: EngineOptions, replay: int,
                  defensive: float = 0.0, feedback: Callable | None = None, tracking: bool = False) -> ReplayKernel:
    """The :class:`ReplayKernel` for these settings (its compiled part is shared, see the class notes)."""
    return ReplayKernel(game, runs, samples, opts, int(replay), defensive, feedback, tracking)


def path_moments(game: Game, x, k0: int, run_ids, active, key, alpha, samples: int,
                 opts: EngineOptions = EngineOptions(), replay: int = 1024, logw=None, log_lr=None,
                 defensive: float = 0.0, feedback: Callable | None = None, tracking: bool = False,
                 tau: float = 0.0, first: float | None = None) -> dict:
    """Weighted noise moments and diagnostics of one batch (what :class:`~saddlepath.importance.WarmStart` uses).

    Arguments as for an :class:`~saddlepath._estimate.estimator.Estimator` call (``x (R, n)``,
    ``run_ids (R,)``, ``active (R,)``, ``alpha (R, N, k)``); the paths are the
    same.  Returns numpy arrays: ``num (R, N, k)`` = Σ_i p_i 1{alive_i,j} ε_{i,j},
    ``den (R, N)`` = Σ_i p_i 1{alive_i,j}, ``sq (R, N)`` = Σ_i p_i² 1{alive_i,j},
    ``dc (R, N)`` = Σ_i p_i 1{alive_i,j} c_i (``c_i`` = 1 for a path drawn from the
    proposal, 0 for one of the ``defensive`` share drawn from the plain law)
    (estimated from ``replay`` paths per run resampled from the weights ``p``,
    each counting ``1/replay``) and the diagnostics

    * ``ess``, ``u_se``, ``m``: the batch's effective sample size, u* standard
      errors and weighted first-step noise (equal to the estimator's);
    * ``ess_plain``, ``u_se_plain``: what the *plain* estimator's ESS and u*
      standard errors would be at this sample size, estimated from the same
      samples: with ``ℓ_i = −S_i/λ + log L_i`` (``L = dP/dQ``),
      ``E_P[w²] = E_Q[w² L]`` gives ``ESS_plain ≈ (Σ e^ℓ)² / Σ e^{2ℓ − log L}``
      and the plain delta-method covariance of m is ``Σ_i q_i d_i d_iᵀ`` with
      ``q_i = e^{2ℓ_i − log L_i} / (Σ e^ℓ)²`` (exact for the zero proposal; an
      estimate otherwise, blind to what the proposal does not sample);
    * ``distinct``: distinct paths among the resampled ones;
    * ``replay_mismatch``: the largest |log-weight| difference between the
      replay and the engine over the resampled paths (a consistency check: float
      rounding only; a large value means the replay no longer follows the engine).

    ``logw`` and ``log_lr`` (``(R, samples)``: per-path ``−S/λ + log dP/dQ``, ``−inf`` for
    invalid paths, and ``log dP/dQ``) skip the rerun of the engine when the caller has them.
    ``feedback`` is the state-feedback part of the proposal the paths were drawn with (if any);
    ``tracking``: ``alpha`` holds tracking tables (the noise sums ``num`` are still ``(R, N, k)``).
    ``tau``, ``first``: the paths start ``tau`` after the grid point ``t0 + k0 Δ`` (a decision off the grid)
    with a first step of length ``first`` (``None``: the grid's).
    """
    x = jnp.asarray(np.atleast_2d(np.asarray(x, float)))
    R = x.shape[0]
    kernel = replay_kernel(game, R, int(samples), opts, replay, defensive, feedback, tracking)
    dtype = kernel.dtype
    args = (x, jnp.int32(k0), jnp.asarray(run_ids, jnp.uint32), jnp.asarray(active, bool), jnp.uint32(key),
            jnp.asarray(alpha, dtype))
    if logw is None or log_lr is None:
        logw, log_lr = kernel.weights(*args, tau=tau, first=first)
    num, den, sq, dc, diag = kernel.moments(jnp.asarray(logw, dtype), jnp.asarray(log_lr, dtype), *args, tau=tau,
                                            first=first)
    out = jax.device_get(dict(num=num, den=den, sq=sq, dc=dc, **diag))
    return {name: np.asarray(v) for name, v in out.items()}
