"""The plain path-integral estimator: ξ, J, u*, v* at a state from uncontrolled sample paths.

With uncontrolled sample paths from ``(x, t)``, weights ``w_i = exp(−S_i/λ)``
(times the proposal's likelihood ratio under importance sampling) and the
first-step normals ``ε_i⁰``:

    ξ   = mean(w),   J = −λ log ξ
    m   = Σ w_i ε_i⁰ / Σ w_i,   g = Σ(x,t) m / √Δ ≈ Σ Σᵀ ∇ξ/ξ
    u*  = R_u⁻¹ G_uᵀ M⁺ g,      v* = −R_v⁻¹ G_vᵀ M⁺ g,
    M   = G_u R_u⁻¹ G_uᵀ − G_v R_v⁻¹ G_vᵀ.

Everything is computed in log space (log-sum-exp, :mod:`saddlepath.weights`), so
weights that underflow ``exp`` are handled; the effective sample size
``(Σw)²/Σw²`` says how many paths carry the estimate.

This module is the compiled :class:`Estimator`, one per game *structure* and batch shape (the
game's numbers are inputs, :class:`BoundEstimator` carries one game's), used by the plain solve,
the importance sampler and the closed loop, which pass it proposals.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .._cache import LRU
from .._engine import random as sprandom
from .._engine.options import (
    EngineOptions,
    batch_limit,
    compiler_options,
    device_count,
    dtype_of,
    padded_paths,
    placement,
)
from .._engine.paths import PathInputs, build_paths, first_step, group_block, step_lengths, tracking_width
from ..game import Game, GameStructure
from ..weights import (
    batch_paths,
    control_gains,
    defensive_count,
    first_step_drift,
    mixture_coef,
    mixture_log_lr,
    noise_in_plain_units,
    pareto_k,
    weighted_probability,
    weighted_stats,
)
from .estimates import Estimates

__all__ = ["BoundEstimator", "Estimator", "get_estimator", "pack_inputs", "trace_count", "unpack_inputs"]

_TRACES = {"count": 0}


def trace_count() -> int:
    """How many times an estimator has been traced (compiled) in this process."""
    return _TRACES["count"]


def _runs_per_call(runs: int, samples: int, opts: EngineOptions) -> int:
    """Runs per compiled call: a big batch runs as a sequence of sub-batches of whole runs
    (see ``EngineOptions.batch_limit``); each sub-batch's numbers depend only on run ids."""
    limit = batch_limit(opts)
    if limit is None:
        return runs
    most = max(1, min(runs, (limit * device_count(opts)) // samples))
    calls = -(-runs // most)
    even = -(-runs // calls)  # as many calls, sized evenly (no mostly-idle last call)
    ndev = device_count(opts)
    if even % ndev and -(-even // ndev) * ndev <= most:  # whole runs per device where that fits
        even = -(-even // ndev) * ndev
    return even


def _estimates(cost, log_lr, exited, valid, eps0, lam, gains: list) -> tuple:
    """One λ's per-run estimates from the per-path arrays ``(R, S)`` (``eps0 (R, S, noise_dim)``):
    ``(log_xi, rel_se, ess, m, [(mean, stderr) for each gain in gains], (p_fail, p_fail_se))``."""
    logw = -cost * (1.0 / lam) + log_lr  # as XLA computes a division by a constant: times its reciprocal
    log_xi, rel_se, ess, m, cov = jax.vmap(weighted_stats)(logw, eps0, valid)
    p_fail = jax.vmap(weighted_probability)(logw, exited, valid)
    controls = []
    for A in gains:
        mean = jnp.einsum("rck,rk->rc", A, m)
        var = jnp.einsum("rck,rkj,rcj->rc", A, cov, A)
        controls.append((mean, jnp.sqrt(jnp.maximum(var, 0.0))))
    return log_xi, rel_se, ess, m, controls, p_fail


def _estimate_fn(structure: GameStructure, runs: int, samples: int, padded: int, opts: EngineOptions,
                 rollout: Callable, *, n_plain: int, proposal: bool, feedback: Callable | None, per_path: bool,
                 unaware: bool, gather, tracking: bool = False, pareto: bool = True, noise: bool = False) -> Callable:
    """The function an :class:`Estimator` compiles: ``run(packed, alpha) -> Estimates`` (per-run arrays)."""
    dtype = dtype_of(opts.dtype)
    noise_dim = structure.k
    paths = runs * samples
    sqrt_dt = float(np.sqrt(structure.dt))
    t0, dt = float(structure.t0), float(structure.dt)
    gains = control_gains(structure)
    words_per_coord = np.dtype(dtype).itemsize // 4  # uint32 words per state coordinate in the packed input
    n_params = structure.parameter_count()

    def run(packed, alpha):
        _TRACES["count"] += 1
        x, k0, run_ids, active, key, (tau, first), params = unpack_inputs(packed, runs, structure.n,
                                                                          words_per_coord, dtype, n_params)
        p = structure.unpack_parameters(params)
        first = first_step(first, k0, tau, structure, dtype)
        xs, ids, valid, group = batch_paths(x, run_ids, active, samples, padded)
        coef = mixture_coef(samples, n_plain, runs, padded, dtype) if proposal else None
        inputs = PathInputs(key=key, alpha=alpha, eta=p.eta, sigma=p.Sigma if structure.Sigma.constant else None,
                               tau=tau, first=first, augment=None if structure.augment is None else p.augment)
        out = rollout(xs, valid, ids, k0, inputs, group, coef)
        # first-step noise in units of the *uncontrolled* increment dw/√h (h the first step's length)
        eps0 = sprandom.step_normal_rows(key, ids, k0, k0, noise_dim, dtype, opts.refined)  # noise_dim rows (padded,)
        path_rows = [out.cost, out.log_lr, out.exited.astype(dtype), out.finite.astype(dtype), valid.astype(dtype),
                     *eps0]
        if gather is not None:
            # the per-path results reach every device in one all-gather (packed in one array)
            # and each device reduces them itself, instead of one dependent all-reduce per
            # reduction over the sharded path axis
            path_rows = jax.lax.with_sharding_constraint(jnp.stack(path_rows), gather)
        real = slice(0, paths)
        cost, log_lr, exited, finite, valid_rs = (path_rows[i][real].reshape(runs, samples) for i in range(5))
        exited, finite, valid_rs = exited > 0.5, finite > 0.5, valid_rs > 0.5
        log_lr = mixture_log_lr(log_lr.reshape(-1), samples, n_plain).reshape(runs, samples)
        eps0 = jnp.stack([path_rows[5 + j][real] for j in range(noise_dim)], axis=-1).reshape(runs, samples, noise_dim)
        t = (jnp.asarray(t0, dtype) + jnp.asarray(k0, dtype) * jnp.asarray(dt, dtype)) + tau
        _, sqrt_h = step_lengths(k0, k0, tau, first, structure.steps, dt, sqrt_dt, dtype)
        if proposal:
            a0 = first_step_drift(alpha, k0, x, t, feedback, structure.steps, dtype, tracking)
            eps0 = noise_in_plain_units(eps0, coef[real].reshape(runs, samples), a0, sqrt_h)
        if structure.augment is None:
            A_u, A_v, A_unaware = jax.vmap(gains, in_axes=(0, None, None, None))(x, t, p, sqrt_h)
        else:  # the augmentation's saddle point: u* = A_u m + b_u, v* = A_v m + b_v
            A_u, A_v, b_u, b_v = _augmented_gains(structure, x, t, k0, p, sqrt_h)
        log_xi, rel_se, ess, m, ((u, u_se), (v, v_se)), (p_fail, p_fail_se) = _estimates(
            cost, log_lr, exited, valid_rs, eps0, p.lam, [A_u, A_v])
        if structure.augment is not None:
            u, v = u + b_u.astype(u.dtype), v + b_v.astype(v.dtype)
        res = Estimates(log_xi=log_xi, rel_se=rel_se, ess=ess, m=m, u=u, u_se=u_se, v=v, v_se=v_se,
                        p_fail=p_fail, p_fail_se=p_fail_se,
                        exit_fraction=jnp.sum(exited & valid_rs, axis=1) / jnp.maximum(jnp.sum(valid_rs, axis=1), 1),
                        nonfinite=jnp.sum(~finite & valid_rs, axis=1))
        if pareto:  # the weights' tail, per run (a top-k of S log weights and a small fit)
            res = res._replace(pareto_k=pareto_k(-cost * (1.0 / p.lam) + log_lr, valid_rs))
        if proposal or per_path:
            ok = valid_rs & finite
            res = res._replace(logw=jnp.where(ok, -cost * (1.0 / p.lam) + log_lr, -jnp.inf), log_lr=log_lr,
                               exited=exited)
        if noise:  # what a paired comparison of two batches needs (the time-step check)
            res = res._replace(eps0=eps0, gain_u=A_u, gain_v=A_v)
        if unaware:
            log_xi_u, _, ess_u, _, ((u_u, u_u_se),), _ = _estimates(cost, log_lr, exited, valid_rs, eps0,
                                                                    p.lam_unaware, [A_unaware])
            res = res._replace(u_unaware=u_u, u_unaware_se=u_u_se, ess_unaware=ess_u, log_xi_unaware=log_xi_u)
            if pareto:
                res = res._replace(pareto_k_unaware=pareto_k(-cost * (1.0 / p.lam_unaware) + log_lr, valid_rs))
        return res

    return run


def _augmented_gains(structure: GameStructure, x, t, k0, p, sqrt_h):
    """The :class:`~saddlepath.game.Augmentation`'s ``(A_u, A_v, b_u, b_v)`` of each run (``x (R, n)``)
    at step ``k0``'s row of its table."""
    row = jax.lax.dynamic_index_in_dim(p.augment, jnp.minimum(k0, structure.steps - 1), keepdims=False)
    return jax.vmap(structure.augment.controls, in_axes=(0, None, None, None, None))(x, t, row.astype(x.dtype), p,
                                                                                      sqrt_h)


class Estimator:
    """A compiled estimator for one game, batch shape and engine options.

    ``__call__(x (R, n), k0, run_ids (R,), active (R,), key, alpha (R, N, noise_dim))`` returns
    per-run arrays (a dict); compiled once, reused for every state, time and key.
    ``alpha`` (one open-loop noise-channel proposal per run) is used only when
    the estimator was built with ``proposal=True`` (or a ``feedback`` proposal);
    ``defensive`` (``ρ``) then draws the first ``round(ρ·samples)`` paths of every run
    from the plain law (a defensive mixture, see :func:`saddlepath.weights.mixture_log_lr`), and the
    output also holds the per-path ``logw`` and ``log_lr`` (``(R, samples)``, ``−inf``
    for invalid paths) that a warm start's update needs.
    With ``unaware=True`` it also returns the unaware agent's ``u_unaware`` from
    the same paths (the game with ``G_v = 0`` and its own λ).
    With ``per_path=True`` (or a proposal) the output also holds each path's ``logw`` (``−inf``
    for invalid or non-finite paths) and ``exited`` flag, ``(R, samples)``: what
    :func:`saddlepath.calibrate_eta` reweights in ``η``.
    With ``tracking=True`` ``alpha`` holds one tracking table per run, ``(R, N,
    tracking_width(game))`` (:func:`saddlepath._engine.paths.tracking_drift`): per-run affine feedback
    that is data, so a new plan reuses the compiled estimator.
    With ``noise=True`` it also returns each path's first-step noise (in the plain law's units) and the
    gains of u* and v* (``Estimates.eps0``, ``gain_u``, ``gain_v``): the influence of every path on u*,
    which :mod:`saddlepath._estimate.time_step` pairs across two batches.
    With ``pareto=True`` (the default) it also returns each run's Pareto k̂ of its log weights
    (:func:`saddlepath.weights.pareto_k`; with ``unaware``, of the unaware agent's too): the
    reliability verdict's tail check, a top-k of each run's weights and a small fit.

    A batch of more paths than ``EngineOptions.batch_limit`` per device is run as
    a sequence of compiled calls on ``runs_per_call`` whole runs each: every run's
    paths are the same, so only the per-run reductions' float rounding can differ
    from one big call; such a call returns host (NumPy) arrays, joined there.  Where the active
    runs fit in fewer calls, only those are made, on the active runs packed first
    (:func:`_packing`).  A proposal estimator whose runs lie in equal blocks
    (:attr:`~saddlepath._engine.paths.EngineOptions.grouped`) runs a call with fewer than half of its
    runs active in the flat layout (compiled when first needed): the numbers are the same."""

    def __init__(self, structure: GameStructure, runs: int, samples: int, opts: EngineOptions,
                 unaware: bool = False, proposal: bool = False, feedback: Callable | None = None,
                 defensive: float = 0.0, per_path: bool = False, tracking: bool = False, pareto: bool = True,
                 noise: bool = False):
        self.structure, self.runs, self.samples, self.opts = structure, runs, samples, opts
        self.pareto = bool(pareto)
        if structure.augment is not None and unaware:
            raise ValueError("an augmented structure (method='iterative') has no unaware agent's estimate")
        n_plain = defensive_count(samples, defensive)
        self.defensive = float(defensive)
        self.unaware = bool(unaware)
        dtype = dtype_of(opts.dtype)
        self._placement = placement(opts)
        self.runs_per_call = _runs_per_call(runs, samples, opts)
        self.paths = padded_paths(self.runs_per_call * samples, opts)
        self.proposal = bool(proposal or feedback is not None or tracking)
        self.tracking = bool(tracking)
        self.block = (group_block(self.runs_per_call, samples, self.paths, device_count(opts))
                      if self.proposal and opts.grouped else None)
        gather = self._placement if device_count(opts) > 1 else None
        self._np_dtype = np.dtype(dtype)

        def compiled(block):
            rollout = build_paths(structure, self.paths, opts, proposal=self.proposal, feedback=feedback,
                                    tracking=tracking, block=block)
            run = _estimate_fn(structure, self.runs_per_call, samples, self.paths, opts, rollout, n_plain=n_plain,
                               proposal=self.proposal, feedback=feedback, per_path=per_path, unaware=self.unaware,
                               gather=gather, tracking=self.tracking, pareto=self.pareto, noise=bool(noise))
            # all per-call inputs travel as one packed uint32 vector, placed (replicated over the
            # devices) by the jit itself: separate numpy arguments of a multi-device executable each
            # take JAX's slower Python path before the loops start
            return jax.jit(run, in_shardings=self._placement, compiler_options=compiler_options(opts))

        self._compiled = compiled
        self._run = compiled(self.block)
        self._run_flat = None  # with blocks: the flat layout for calls with few active runs (compiled when needed)
        self._tables = None  # (alpha, {pick: its rows, placed}) of the last sub-batched call (_tables_of)
        width = tracking_width(structure) if tracking else structure.k
        self.zero_alpha = jax.device_put(jnp.zeros((runs, structure.steps, width), dtype) if self.proposal
                                         else jnp.zeros((1, 1, structure.k), dtype), self._placement)

    def bind(self, game: Game) -> BoundEstimator:
        """This estimator with ``game``'s numbers (``game`` must have the structure it was built for)."""
        if game.structure != self.structure:
            raise ValueError(f"game {game.name!r} does not have the structure this estimator was compiled for")
        return BoundEstimator(self, game)

    def _call(self, x, k0, run_ids, active, key, alpha, params, tau, first):
        R, n = self.runs_per_call, self.structure.n
        shapes = dict(x=np.shape(x), run_ids=np.shape(run_ids), active=np.shape(active))
        if shapes != dict(x=(R, n), run_ids=(R,), active=(R,)):
            # the packed input's layout is fixed at compile time: a wrong shape would be misread
            raise ValueError(f"estimator call for {R} run(s) of a {n}-dimensional game needs x {(R, n)}, "
                             f"run_ids {(R,)} and active {(R,)}; got {shapes}")
        if self.proposal and np.shape(alpha)[0] not in (1, R):
            raise ValueError(f"alpha must hold one table or one per run ({R}), got {np.shape(alpha)[0]}")
        active = np.asarray(active, bool)
        packed = pack_inputs(x, k0, run_ids, active, key, self._np_dtype, tau, first, params)
        if getattr(alpha, "sharding", None) != self._placement:
            alpha = jax.device_put(alpha, self._placement)
        run = self._run
        if self.block and 2 * int(active.sum()) < R:
            # a block of an inactive run costs its width at every step; a flat set drops those paths
            if self._run_flat is None:
                self._run_flat = self._compiled(None)
            run = self._run_flat
        return run(packed, alpha)

    def __call__(self, x, k0, run_ids, active, key, alpha=None, *, params, tau: float = 0.0,
                 first: float | None = None):
        """Per-run :class:`~saddlepath._estimate.estimates.Estimates` for the game whose numbers ``params`` (a
        packed :class:`~saddlepath.game.GameParameters`) are, at ``t0 + k0 Δ + tau`` with a first step of
        length ``first`` (``None``: the grid's ``Δ``; the paths' later steps are ``Δ``, the last ending at
        ``T``): JAX arrays from one compiled call, NumPy arrays where the runs took several (sub-batches,
        joined on the host)."""
        alpha = self.zero_alpha if alpha is None else alpha
        R, sub = self.runs, self.runs_per_call
        if sub >= R:
            return self._call(x, k0, run_ids, active, key, alpha, params, tau, first)
        x, run_ids, active = np.asarray(x), np.asarray(run_ids), np.asarray(active, bool)
        order, back = _packing(active, sub)
        parts = []
        for i in range(0, order.size, sub):
            j = min(i + sub, order.size)
            pick = order[np.minimum(np.arange(i, i + sub), j - 1)]  # the last sub-batch repeats its last run…
            act = active[pick] & (np.arange(i, i + sub) < j)  # …inactive
            out = self._call(x[pick], k0, run_ids[pick], act, key, self._tables_of(alpha, pick), params, tau, first)
            # one sub-batch at a time: each is sharded over the host devices, which meet in an
            # all-gather; several in flight at once can take every thread of the CPU client's
            # pool with one device's half each and wait for each other forever (a deadlock)
            parts.append(out.host())
        # joined on the host: a device gather per output would cost more than the sub-batch's call
        return Estimates.concatenate(parts).take(back)

    def _tables_of(self, alpha, pick: np.ndarray):
        """The rows ``pick`` of the per-run tables ``alpha``, placed for a call; kept while ``alpha``
        is the same array (a closed loop passes the same tables until it re-plans), so a decision does
        not gather and copy them to every device again."""
        if not self.proposal or np.shape(alpha)[0] == 1:
            return alpha
        if not isinstance(alpha, jax.Array):  # a NumPy array may change in place: no cache
            return jax.device_put(np.asarray(alpha)[pick], self._placement)
        cached = self._tables
        if cached is None or cached[0] is not alpha:
            cached = self._tables = (alpha, {})  # holding alpha keeps its id from being reused
        parts = cached[1]
        key = pick.tobytes()
        if key not in parts:
            if len(parts) > 64:
                parts.clear()
            parts[key] = jax.device_put(jnp.asarray(alpha)[pick], self._placement)
        return parts[key]


def _packing(active: np.ndarray, sub: int) -> tuple[np.ndarray, np.ndarray]:
    """The runs to call, in order, in sub-batches of ``sub``, and where each run's results are in their
    concatenation: ``(order, back)``.  All runs in order; or, where fewer calls hold the active runs
    with a slot to spare, the active runs first and as many calls as they fill (an inactive run's
    results, which nobody reads, are then a spare slot's).  A run's paths and numbers do not
    depend on its slot (its noise is its id's)."""
    R = active.size
    everything = (np.arange(R), np.arange(R))
    on = np.flatnonzero(active)
    calls = -(-(on.size + 1) // sub)  # the active runs and a spare slot
    if calls >= -(-R // sub):
        return everything
    off = np.flatnonzero(~active)
    order = np.concatenate([on, off])[: calls * sub]
    back = np.empty(R, np.int64)
    back[on] = np.arange(on.size)
    back[off] = on.size  # the first spare slot: an inactive run's
    return order, back


def pack_inputs(x, k0, run_ids, active, key, dtype, tau=0.0, first=None, params=None) -> np.ndarray:
    """One uint32 vector holding an estimator call's inputs: the states ``x`` (R, n) as
    ``dtype`` bits, ``run_ids`` (R,), ``active`` (R,), then ``k0`` and ``key``, then the time offset
    ``tau``, the first step's length ``first`` (NaN: the grid's) and the game's numbers ``params`` (a
    packed :class:`~saddlepath.game.GameParameters`) as ``dtype`` bits."""
    xw = np.ascontiguousarray(np.asarray(x, dtype)).reshape(-1).view(np.uint32)
    first = np.nan if first is None else first
    tail = np.concatenate([np.asarray([tau, first], dtype), np.zeros(0, dtype) if params is None
                           else np.asarray(params, dtype).reshape(-1)]).view(np.uint32)
    return np.concatenate([xw, np.asarray(run_ids, np.uint32).reshape(-1),
                           np.asarray(active, bool).reshape(-1).astype(np.uint32),
                           np.array([int(k0) & 0xFFFFFFFF, int(key) & 0xFFFFFFFF], np.uint32), tail])


def unpack_inputs(packed, runs: int, n: int, words_per_coord: int, dtype, n_params: int = 0):
    """Inverse of :func:`pack_inputs` inside the compiled call (``words_per_coord`` uint32 words
    per state coordinate): ``(x, k0, run_ids, active, key, (tau, first), params)``."""
    w = words_per_coord

    def floats(words, count):
        words = words.reshape(count, w) if w > 1 else words
        return jax.lax.bitcast_convert_type(words, dtype)

    nx = runs * n * w
    x = floats(packed[:nx], runs * n).reshape(runs, n)
    run_ids = packed[nx:nx + runs]
    active = packed[nx + runs:nx + 2 * runs] != 0
    at = nx + 2 * runs
    k0 = packed[at].astype(jnp.int32)
    key = packed[at + 1]
    tail = floats(packed[at + 2:at + 2 + (2 + n_params) * w], 2 + n_params)
    return x, k0, run_ids, active, key, (tail[0], tail[1]), tail[2:]


#: compiled estimators by game structure and settings (bounded: an evicted one frees its executables)
_ESTIMATORS = LRU("estimators", 8)


class BoundEstimator:
    """A compiled :class:`Estimator` with one game's numbers: called as the estimator is, without
    ``params`` (the game's :class:`~saddlepath.game.GameParameters`, packed once)."""

    def __init__(self, estimator: Estimator, game: Game):
        self.estimator, self.game = estimator, game
        self.params = game.parameters(unaware=estimator.unaware).pack(estimator._np_dtype)
        self.lam = float(game.lam)

    def __getattr__(self, name):  # runs, samples, opts, zero_alpha, ... of the compiled estimator
        return getattr(self.estimator, name)

    def __call__(self, x, k0, run_ids, active, key, alpha=None, tau: float = 0.0, first: float | None = None):
        return self.estimator(x, k0, run_ids, active, key, alpha, params=self.params, tau=tau, first=first)


def get_estimator(game: Game, runs: int, samples: int, opts: EngineOptions, unaware: bool = False,
                  proposal: bool = False, feedback: Callable | None = None, defensive: float = 0.0,
                  per_path: bool = False, tracking: bool = False, pareto: bool = True,
                  noise: bool = False) -> BoundEstimator:
    """The :class:`Estimator` for these settings, compiled once per game *structure* (every game of
    that structure shares it: its numbers are inputs), bound to ``game``'s numbers.  ``pareto``: compute
    each run's Pareto k̂ (``Estimates.pareto_k``; its cost is measured in docs/results.md); ``noise``: each
    path's first-step noise and the gains (for paired batches)."""
    structure = game.structure
    key = (structure, int(runs), int(samples), opts, bool(unaware), bool(proposal), feedback, float(defensive),
           bool(per_path), bool(tracking), bool(pareto), bool(noise))
    est = _ESTIMATORS.get(key, lambda: Estimator(structure, runs, samples, opts, unaware=unaware, proposal=proposal,
                                                 feedback=feedback, defensive=defensive, per_path=per_path,
                                                 tracking=tracking, pareto=pareto, noise=noise))
    return BoundEstimator(est, game)


