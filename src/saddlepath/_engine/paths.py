"""The rollout engine: many Euler–Maruyama sample paths, stopped at exit or ``T``.

One call simulates a batch of paths of the *uncontrolled* process
``dx = f dt + Σ (α dt + dw)`` (``α = 0`` unless an importance-sampling proposal
is given) from per-path start states at a common start step ``k0``, and returns
each path's cost ``S = φ(x(t_f)) + ∫ V dt``, whether it exited, and the log
likelihood ratio of the proposal.

Design (see the docs' engine page):

* the start step ``k0`` is a traced argument and the loop is a ``while_loop``
  that runs only the remaining ``N − k0`` steps: a shrinking horizon never
  recompiles;
* paths that have exited stop costing work: the batch is compacted (alive paths
  first) and halved whenever at most half of it is still alive (a batch kept in equal blocks of
  one proposal group each, ``block``: every block at once, when no block has more alive paths
  than the next block width; the blocks carry their dead paths until then);
* the noise is counter-based (:mod:`saddlepath._engine.random`): a path's numbers depend
  only on ``(key, id, step)``, so compaction and sharding do not change results; with a
  proposal, a step's normals and drift are computed at the end of the step before and carried
  (XLA:CPU would otherwise recompute them in each consumer);
* the batch is sharded over all local devices with ``shard_map`` (the CPU's
  host devices here, GPUs there), one independent loop per device;
* exit between grid points is detected with a Brownian-bridge correction
  derived from the safe set's signed distance ``d`` and the local noise
  ``σ_d = ‖Σᵀ∇d‖``: a step between two safe points exits with probability
  ``exp(−2 d₀ d₁ / (σ_d² Δ))``.  Where the boundary carries no noise the
  correction is exactly zero and is compiled out.

The pieces, in the order one step runs them: :meth:`_PathKernel.euler_maruyama`
(the plain step), :meth:`_PathKernel.girsanov` (a proposal's drift and
likelihood-ratio increment), :meth:`_PathKernel.exit_test` (grid and bridge
exit), :meth:`_PathKernel.add_group_sums` (the per-group sums of the
cross-entropy update); :meth:`_PathKernel.compacting_loop` runs the steps over
shrinking working sets of :class:`PathState`, and :func:`_sharded` runs one such
loop per device.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.sharding import Mesh, PartitionSpec

from ..game import GameStructure
from . import random as sprandom
from .options import EngineOptions, check_scheme, device_count, dtype_of
from .soa import soa_vmap

__all__ = ["PathInputs", "PathOutput", "build_paths", "bridge_crossing_probability", "first_step",
           "group_block", "step_lengths", "tracking_drift", "tracking_width"]


@dataclass
class PathOutput:
    cost: jax.Array  # (P,) path cost S (φ + ∫V dt)
    exited: jax.Array  # (P,) bool, left the safe set before T
    log_lr: jax.Array  # (P,) log likelihood ratio of the proposal (0 without one)
    finite: jax.Array  # (P,) bool, the path stayed finite
    #: with ``accumulate``: per group and step, sums over the paths still running of
    #: ``w ε`` (G, N, k), ``w`` (G, N) and ``w c`` (G, N) (``w`` the ``weight`` input, ``k`` the
    #: noise dimension), under the keys ``"num"``, ``"den"`` and ``"dc"``
    sums: dict | None = None


class PathInputs(NamedTuple):
    """The inputs every path of a rollout shares (traced: a new value compiles nothing)."""

    key: jax.Array  #: uint32 noise key
    alpha: jax.Array  #: the proposal's per-group tables (ignored without a proposal)
    eta: jax.Array  #: the exit cost η
    sigma: jax.Array | None  #: the constant Σ (n, k); None where Σ is a function
    tau: jax.Array  #: the paths start ``tau`` after the grid point ``t0 + k0 Δ`` (``0 <= tau < Δ``)
    #: the length of the paths' first step (``Δ``: the grid's; shorter for a decision held shorter);
    #: the later steps have the grid's ``Δ``, the last one shortened to end at ``T``
    first: jax.Array
    #: the structure's :class:`~saddlepath.game.Augmentation` table ``(N, width)`` (None without one)
    augment: jax.Array | None = None


class PathState(NamedTuple):
    """The compacting loop's carry: the working set's paths, one entry (or column) each.

    Fields a configuration does not use are ``None``.  The fields' order is the order of the
    compiled loop's carry; keep it: a reordered carry reorders the loop's tuple, which can change
    XLA's fusion decisions and so the last bits of the results."""

    alive: jax.Array  #: (P,) bool: inside the safe set so far
    coef: jax.Array | None  #: (P,) mixture coefficient ``c`` of the proposal drift (with a proposal)
    #: (k, P) the proposal drift ``α`` at the path's state and step (with a proposal)
    drift: jax.Array | None
    eps: jax.Array | None  #: (k, P) the step's normals (with a proposal)
    #: (P,) the signed distance's noise ``σ_d² = ‖Σᵀ∇d‖²`` at ``x`` (with the bridge): carried as one number per
    #: path, not the gradient (n, P), whose rows XLA:CPU would recompute in each consumer (O(n²) per step)
    margin_noise: jax.Array | None
    group: jax.Array | None  #: (P,) int32 proposal group: the row of ``alpha`` (with a proposal)
    ids: jax.Array  #: (P,) uint32 path ids, which pick the noise
    log_lr: jax.Array  #: (P,) Girsanov log likelihood ratio so far
    margin: jax.Array | None  #: (P,) signed distance at ``x`` (with the bridge)
    slot: jax.Array  #: (P,) int32 the path's place in the output batch
    running_cost: jax.Array  #: (P,) ``∫ V dt`` so far
    weight: jax.Array | None  #: (P,) weight in the per-group sums (with ``accumulate``)
    x: jax.Array  #: (n, P) state, one row per coordinate


class PathResult(NamedTuple):
    """What the engine keeps of every path once it leaves the working set, at its output slot."""

    x: jax.Array  #: (n, P) last state
    alive: jax.Array  #: (P,) bool: never exited
    running_cost: jax.Array  #: (P,) ``∫ V dt``
    log_lr: jax.Array  #: (P,) Girsanov log likelihood ratio


def bridge_crossing_probability(d0, d1, grad0, SigT, dt: float):
    """Probability that a Brownian bridge between two safe points crosses the boundary.

    ``d0``, ``d1`` are the signed distances at the two ends (positive inside),
    ``grad0`` the distance's gradient at the first end and ``SigT`` the
    transposed noise matrix there (batched ``(P, k, n)`` or ``(1, k, n)``):
    ``σ_d = ‖Σᵀ∇d‖`` is the distance's local noise and the crossing probability of
    a flat boundary is ``exp(−2 d₀ d₁ / (σ_d² Δ))`` (exact for Brownian motion
    with constant drift and a half-space).  Zero where ``σ_d = 0``."""
    return _crossing(d0, d1, jnp.sum((SigT @ grad0[..., None])[..., 0] ** 2, axis=-1), dt)


def _crossing(d0, d1, sd, dt: float):
    """The flat-boundary crossing probability ``exp(−2 d₀ d₁ / (σ_d² Δ))`` from ``sd = σ_d²``."""
    expo = -2.0 * jnp.maximum(d0, 0.0) * jnp.maximum(d1, 0.0) / jnp.maximum(sd * dt, 1e-30)
    return jnp.where(sd > 0, jnp.exp(expo), 0.0)


def _pattern_matvec_rows(pattern, A, v) -> list:
    """The rows of ``A @ v`` for a small matrix ``A`` whose zero entries are known (``pattern``, a
    nested tuple of bools; ``A`` may be traced) and ``v`` of shape (k, P), as multiply-adds that skip
    the zeros (a tiny matmul would be a library call); ``None`` for a zero row."""
    rows = []
    for i, row in enumerate(pattern):
        terms = [A[i, j] * v[j] for j, nonzero in enumerate(row) if nonzero]
        rows.append(sum(terms[1:], terms[0]) if terms else None)
    return rows


def _pattern_matvec(pattern, A, v, dtype):
    """``A @ v`` (see :func:`_pattern_matvec_rows`) stacked, zero rows included."""
    zero = jnp.zeros(jnp.shape(v[0]), dtype)
    return jnp.stack([zero if r is None else r for r in _pattern_matvec_rows(pattern, A, v)])


def _transposed(pattern):
    return tuple(zip(*pattern)) if pattern else ()


def _rowsum(v):
    """Sum over the first (small) axis as explicit adds: a reduction over a tiny axis becomes a
    library call (XNNPACK/YNNPACK) inside the loop, which keeps XLA from compiling the whole
    rollout loop into one function."""
    return sum((v[i] for i in range(1, v.shape[0])), v[0])


def _matvec_soa(sigma, v):
    """``Σ_j sigma[:, j, p] v[j, p]`` for a per-path matrix ``sigma`` (n, k, P) and ``v`` (k, P)."""
    return sum((sigma[:, j] * v[j][None] for j in range(1, sigma.shape[1])), sigma[:, 0] * v[0][None])


def _boundary_noise(g, pattern, sigma, sigma_paths, dtype):
    """``σ_d² = ‖Σᵀ∇d‖²`` (P,) in the engine's layout (gradients ``g`` (n, P)), without a matrix product:
    ``Σᵀ∇d`` by multiply-adds (constant ``Σ`` of zero ``pattern``) or per path (``sigma_paths`` (n, k, P))."""
    if pattern is not None:
        # row by row, never stacked: a stacked (k, P) is one fusion per row, each recomputing what the
        # rows share (a box's nearest face: O(n) per row, O(n²) per step)
        proj = [r for r in _pattern_matvec_rows(_transposed(pattern), sigma.T, g) if r is not None]
    else:
        proj = list(_rowsum(sigma_paths * g[:, None, :]))  # (k, P)
    if not proj:
        return jnp.zeros(g.shape[1:], dtype)
    return sum((r * r for r in proj[1:]), proj[0] * proj[0])


def _widths(P: int, opts: EngineOptions) -> list[int]:
    """Working-set widths of the compaction levels: ``P``, then shrinking by ``opts.shrink``."""
    ws = [P]
    if opts.compaction:
        while int(ws[-1] * opts.shrink) >= opts.min_width:
            ws.append(int(ws[-1] * opts.shrink))
    return ws


def group_block(runs: int, samples: int, paths: int, devices: int) -> int | None:
    """Paths per proposal group on each device when a batch of ``runs × samples`` paths (run-major,
    ``paths`` in all) lies on the devices in whole equal blocks of one group each (every device holds
    whole runs, or a part of one run), else ``None``.  With such a layout a path's group is its slot
    divided by the block, and the engine reads a proposal's table rows by broadcasting instead of a
    per-path gather."""
    local = paths // devices
    if paths != runs * samples or not runs or not samples or paths % devices:
        return None
    if local % samples == 0:
        return samples
    return local if samples % local == 0 else None


def _block_widths(block: int, groups: int, opts: EngineOptions) -> list[int]:
    """Per-group widths of the compaction levels of a grouped working set: ``block``, then shrinking
    by ``opts.shrink`` while the whole set keeps at least ``opts.min_width`` paths."""
    ws = [block]
    if opts.compaction:
        while int(ws[-1] * opts.shrink) >= 1 and groups * int(ws[-1] * opts.shrink) >= opts.min_width:
            ws.append(int(ws[-1] * opts.shrink))
    return ws


def _alive_first(alive, width: int, groups: int = 1):
    """Indices of the first ``width`` entries of a stable partition, alive entries first; with
    ``groups`` equal blocks, the same within each block: block ``g`` of the ``groups × width``
    result holds block ``g``'s alive entries first, in order (a block's surplus dead entries are
    dropped; never an alive one, since a level ends only when every block has at most ``width``
    alive).

    The same order as ``argsort(~alive, stable=True)[:width]`` per block, by a prefix sum and a
    scatter: O(P), cheaper than XLA's CPU sort."""
    a = alive.reshape(groups, -1).astype(jnp.int32)
    W = a.shape[1]
    before_alive = jnp.cumsum(a, axis=1) - a  # alive entries before this one in its block
    before_dead = jnp.arange(W, dtype=jnp.int32)[None, :] - before_alive
    pos = jnp.where(a > 0, before_alive, jnp.sum(a, axis=1, keepdims=True) + before_dead)
    target = jnp.arange(groups, dtype=jnp.int32)[:, None] * width + pos
    target = jnp.where(pos < width, target, groups * width).reshape(-1)
    return jnp.zeros(groups * width, jnp.int32).at[target].set(jnp.arange(groups * W, dtype=jnp.int32), mode="drop")


def _take(state: PathState, order) -> PathState:
    """The paths ``order`` of the working set (columns of the (n, P) fields)."""
    return jax.tree.map(lambda v: v[:, order] if v.ndim == 2 else v[order], state)


def _write_back(result: PathResult, state: PathState) -> PathResult:
    """``result`` with the working set's paths written to their output slots."""
    now = PathResult(x=state.x, alive=state.alive, running_cost=state.running_cost, log_lr=state.log_lr)
    slot = state.slot
    return jax.tree.map(lambda out, v: out.at[:, slot].set(v) if v.ndim == 2 else out.at[slot].set(v), result, now)


def _add_at_step(sums, v, idx):
    """``v`` (one step's sums, the step axis left out) added into ``sums`` at ``idx``.

    Added to what the slot holds (zero, unless this is a masked step past T, which adds zero): a
    step past T (the loop runs whole blocks of steps) must not overwrite step N − 1."""
    v = v.reshape(v.shape[:1] + (1,) + v.shape[1:])
    return lax.dynamic_update_slice(sums, lax.dynamic_slice(sums, idx, v.shape) + v, idx)


class _PathKernel:
    """One compiled rollout's static parts (the game structure's functions in the engine's layout,
    the options) and the pieces of its loop, traced in this order per step.  The game's numbers
    (``η``, a constant ``Σ``) and the start's offset from the grid arrive traced
    (:class:`PathInputs`)."""

    def __init__(self, structure: GameStructure, opts: EngineOptions, dtype, devices: int, local_paths: int,
                 proposal: bool, feedback: Callable | None, groups: int, tracking: bool = False,
                 block: int | None = None):
        self.dtype = dtype
        self.devices = devices
        self.steps, self.noise_dim = structure.steps, structure.k
        self.t0, self.dt = float(structure.t0), float(structure.dt)
        self.sqrt_dt = float(np.sqrt(self.dt))
        self.bridge = opts.bridge and not structure.bridge_is_trivial()
        self.heun = check_scheme(opts.scheme) == "heun"
        self.refined = bool(opts.refined)
        # the step's normals are carried (computed at the end of the step before) where more than one value
        # consumes them: a proposal's drift and weight, or Heun's predictor (its two consumers, the drift
        # there and the corrected state, would each recompute the normals inside their fusions)
        self.carry_noise = bool(proposal) or self.heun
        self.sigma_pattern = structure.Sigma.pattern  # the zero pattern of a constant Σ, else None
        self.proposal = proposal
        self.tracking = tracking
        self.n = structure.n
        self.groups = groups
        # a grouped working set (see group_block): ``block_groups`` equal blocks, one per proposal group
        self.block_groups = local_paths // block if block and proposal else 0
        if self.block_groups:
            self.group_widths = _block_widths(block, self.block_groups, opts)
            self.widths = [self.block_groups * w for w in self.group_widths]
        else:
            self.widths = _widths(local_paths, opts)
        self.unroll = max(1, int(opts.unroll))
        self.count_every = int(opts.count_every)
        if self.count_every < 1:
            raise ValueError(f"EngineOptions.count_every must be a positive int, got {opts.count_every!r}")
        # Structure-of-arrays layout inside the loop: states are (n, P), so every coordinate is a
        # contiguous vector and XLA's fused loops vectorize.  The user's one-state functions are
        # evaluated row by row (saddlepath._engine.soa): a vmapped jnp.stack is a (P, n) array that XLA:CPU
        # writes interleaved and computes once per entry, and a jnp.sum or A @ x is a library call.
        self.drift = soa_vmap(structure.f, (True, False))
        self.state_cost = soa_vmap(structure.V, (True, False))
        self.terminal_cost = soa_vmap(structure.psi, (True,))
        self.sigma = None if structure.Sigma.constant else soa_vmap(structure.Sigma.fn, (True, False))  # (n, k, P)
        safe_set = structure.safe_set
        if self.bridge:
            self._margin_and_grad = soa_vmap(jax.value_and_grad(safe_set.signed_distance), (True,))
        else:
            margin_only = soa_vmap(safe_set.margin, (True,))
            self._margin_and_grad = lambda x: (margin_only(x), None)
        self.feedback = soa_vmap(feedback, (True, False)) if feedback is not None else None
        # a parametric cost and drift on top of the game's (saddlepath._iterative); None compiles nothing
        self.augment = (soa_vmap(structure.augment.terms, (True, False, False)) if structure.augment is not None
                        else None)

    def augment_terms(self, x, t, step, inp: PathInputs):
        """The augmentation's ``(dV (P,), df (n, P))`` at the step's states, from the step's table row."""
        row = lax.dynamic_index_in_dim(inp.augment, jnp.minimum(step, self.steps - 1), keepdims=False)
        dV, df = self.augment(x, t, row.astype(self.dtype))
        return dV.astype(self.dtype), None if df is None else df.astype(self.dtype)

    def drift_at(self, x, t, step, inp: PathInputs, heun: bool):
        """The drift that the Heun corrector averages at ``x`` (n, P), time ``t`` and ``step``: the game's
        ``f`` plus the augmentation's with ``heun``, else the augmentation's only (None without one)."""
        extra = self.augment_terms(x, t, step, inp)[1] if self.augment is not None else None
        if not heun:
            return extra
        f = self.drift(x, t).astype(self.dtype)
        return f if extra is None else f + extra

    def heun_correction(self, x_next, start_drift, t, step, inp: PathInputs, h):
        """The stochastic Heun corrector: the drift's mean over the step's two ends replaces its value at
        the start, at the predictor ``x_next`` (the Euler end point, with a proposal's push: the
        Girsanov weights change the noise's law only, so they are exact for any map from noise to
        path).  Weak order 2 for a constant Σ; Euler's first-order error is large where the drift is
        steep (a linear drift on a bounded interval: 2 % of J at Δ = 0.01, docs: "The time step")."""
        end = self.drift_at(x_next, t + h, step + 1, inp, self.heun)
        half = 0.5 * h
        # row by row (as the Euler step): a stacked (n, P) difference is written out and read back
        return jnp.stack([(x_next[i] + (end[i] - start_drift[i]) * half).astype(self.dtype)
                          for i in range(x_next.shape[0])])

    def normal_rows(self, key, ids, step, k0) -> tuple:
        """The step's normals, ``noise_dim`` rows (P,): the counter-based stream's, or Lévy's refinement of a
        grid of twice the step (``EngineOptions.refined``) for paths that start at step ``k0``."""
        return sprandom.step_normal_rows(key, ids, step, k0, self.noise_dim, self.dtype, self.refined)

    def margin(self, x, t, inp: PathInputs):
        """Margin (and, with the bridge, the boundary's noise ``σ_d²`` at ``(x, t)``) in the engine's dtype:
        JAX's x64 mode would otherwise promote a float32 state against a set's float constants."""
        m, grad = self._margin_and_grad(x)
        if grad is None:
            return m.astype(self.dtype), None
        sigma_paths = None if self.sigma is None else self.sigma(x, t).astype(self.dtype)
        return m.astype(self.dtype), _boundary_noise(grad.astype(self.dtype), self.sigma_pattern, inp.sigma,
                                                     sigma_paths, self.dtype)

    def noise_matvec(self, v, sigma_paths, inp: PathInputs):
        """``Σ v`` for ``v`` (k, P): multiply-adds with a constant Σ, else per path."""
        return (_pattern_matvec(self.sigma_pattern, inp.sigma, v, self.dtype) if self.sigma_pattern is not None
                else _matvec_soa(sigma_paths, v))

    def step_length(self, step, k0, inp: PathInputs):
        """``(Δ_j, √Δ_j)`` of step ``step`` (:func:`step_lengths`)."""
        return step_lengths(step, k0, inp.tau, inp.first, self.steps, self.dt, self.sqrt_dt, self.dtype)

    def euler_maruyama(self, x, t, eps, inp: PathInputs, h, sqrt_h, extra_drift=None):
        """The plain step ``x + f Δ + Σ ε √Δ`` for normals ``eps`` (k, P) (``f`` plus ``extra_drift``,
        an augmentation's, where given); also returns the per-path Σ (n, k, P), or None where Σ is
        constant, and the drift it used."""
        drift = self.drift(x, t)
        if extra_drift is not None:
            drift = drift + extra_drift
        sigma_paths = None
        if self.sigma_pattern is not None:
            # row by row: a coordinate without noise (a zero row of Σ) gets none, where a (n, P)
            # noise array would be written with zero rows and read back every step
            rows = [x[i] + drift[i] * h for i in range(x.shape[0])]
            noise = _pattern_matvec_rows(self.sigma_pattern, inp.sigma * sqrt_h, eps)
            x_next = jnp.stack([r if e is None else r + e for r, e in zip(rows, noise)])
        else:
            sigma_paths = self.sigma(x, t)
            x_next = x + drift * h + _matvec_soa(sigma_paths, eps) * sqrt_h
        # (cast: a no-op unless JAX's x64 mode promotes float32 dynamics or sets to float64)
        return x_next.astype(self.dtype), sigma_paths, drift

    def proposal_drift(self, x, t, step, state: PathState, alpha):
        """The proposal's drift ``α`` (k, P) at states ``x`` (n, P), time ``t`` and ``step``: the table's
        (tracking: affine feedback ``a − K x`` of the row's form, :func:`_affine_form`) plus the
        ``feedback`` proposal's."""
        row = self.table_rows(alpha, state, step, x.shape[1])  # rows of (P,)
        drift = _affine_drift_rows(row, x, self.noise_dim, self.n) if self.tracking else row  # k rows (P,)
        if self.feedback is not None:
            fb = self.feedback(x, t).astype(self.dtype)
            drift = [a + fb[j] for j, a in enumerate(drift)]
        return jnp.stack(drift)

    def girsanov(self, x_next, state: PathState, eps, live, sigma_paths, inp: PathInputs, h, sqrt_h):
        """The proposal's drift (the carried ``state.drift``) added to the plain step and the Girsanov
        increment of the log likelihood ratio, ``log dP/dQ_α = −αᵀε√Δ − (c − ½)‖α‖²Δ``, for the
        running paths."""
        a, c = state.drift, state.coef
        x_next = x_next + self.noise_matvec(a * c[None], sigma_paths, inp) * h
        increment = -_rowsum(a * eps) * sqrt_h - (c - 0.5) * _rowsum(a * a) * h
        return x_next, state.log_lr + jnp.where(live, increment, 0.0)

    def table_rows(self, alpha, state: PathState, step, paths: int) -> list:
        """Each path's row of the proposal table at ``step``, as ``width`` vectors (P,): the one row
        broadcast for a one-run table; in a grouped working set its group's row broadcast over the
        group's block (the device's first group is its first path's); else a gather by the path's
        group.  Column by column, so that each broadcast fuses into its consumers rather than being
        written out as a (width, P) array every step."""
        at = jnp.minimum(step, self.steps - 1)
        form = (lambda r: _affine_form(r, self.noise_dim, self.n)) if self.tracking else (lambda r: r)  # noqa: E731
        if alpha.shape[0] == 1:  # one table (one run): every path's row
            row = form(lax.dynamic_index_in_dim(alpha[0], at, axis=0, keepdims=False).astype(self.dtype))
            return [jnp.broadcast_to(row[j], (paths,)) for j in range(row.shape[0])]
        if not self.block_groups:
            # the form per table row, then the gather per path (of its fewer columns)
            rows = form(lax.dynamic_index_in_dim(alpha, at, axis=1, keepdims=False).astype(self.dtype))[state.group]
            return [rows[:, j] for j in range(rows.shape[1])]
        G = self.block_groups
        rows = form(lax.dynamic_slice_in_dim(lax.dynamic_index_in_dim(alpha, at, axis=1, keepdims=False),
                                             state.group[0], G, axis=0).astype(self.dtype))  # (G, width)
        return [jnp.broadcast_to(rows[:, j, None], (G, paths // G)).reshape(paths) for j in range(rows.shape[1])]

    def exit_test(self, state: PathState, x_next, t_next, step, inp: PathInputs, h):
        """Which paths exit in this step (outside at ``x_next``, or, with the bridge, crossing
        between the grid points, with the noise ``σ_d²`` of the step's start), and the margin and
        boundary noise at ``(x_next, t_next)``."""
        margin, noise = self.margin(x_next, t_next, inp)
        exits = ~(margin > 0)
        if self.bridge:
            crossing = _crossing(state.margin, margin, state.margin_noise, h)
            u = sprandom.uniforms(inp.key, state.ids, step, sprandom.UniformStream.BRIDGE_EXIT, self.dtype)
            exits = exits | (u < crossing)
        return exits, margin, noise

    def time(self, step, k0, inp: PathInputs):
        """The start time of step ``step``: ``t0 + k0 Δ + τ`` for the first, ``t0 + step Δ + τ + h₀ − Δ``
        after it (``h₀`` the first step's length) in the engine's dtype."""
        dtype = self.dtype
        grid = jnp.asarray(self.t0, dtype) + step.astype(dtype) * jnp.asarray(self.dt, dtype)
        return grid + jnp.where(step == k0, inp.tau, _offset(inp, self.dt, dtype))

    def step(self, step, state: PathState, k0, inp: PathInputs):
        """Step ``step`` of every path still running; the new state, the step's normals (k, P)
        and which paths ran it (alive and before T)."""
        t = self.time(step, k0, inp)
        h, sqrt_h = self.step_length(step, k0, inp)
        x, live = state.x, state.alive & (h > 0)
        if self.carry_noise:
            # carried from the step before (computed there, after the state): a loop carry is the one
            # value XLA:CPU is sure to materialize, where its fusion would otherwise recompute the
            # normals and the drift in each of their consumers (it drops optimization barriers)
            eps = state.eps
        else:
            # row by row: a stacked (k, P) result is one concatenate fusion, which evaluates each row's
            # generator separately per output element and vectorizes worse.  The barrier asks for
            # the normals once; XLA:CPU drops it, which costs nothing here (the step is their one
            # consumer), unlike with a proposal (above)
            eps = jnp.stack(lax.optimization_barrier(self.normal_rows(inp.key, state.ids, step, k0)))
        extra_cost, extra_drift = self.augment_terms(x, t, step, inp) if self.augment is not None else (None, None)
        x_next, sigma_paths, drift = self.euler_maruyama(x, t, eps, inp, h, sqrt_h, extra_drift)
        log_lr = state.log_lr
        if self.heun:  # the corrector at the predictor with the proposal's push (heun_correction)
            if self.proposal:
                x_next, log_lr = self.girsanov(x_next, state, eps, live, sigma_paths, inp, h, sqrt_h)
            x_next = self.heun_correction(x_next, drift.astype(self.dtype), t, step, inp, h)
        else:  # Euler for the game's drift; an augmentation's still gets the corrector (before the push)
            if extra_drift is not None:
                x_next = self.heun_correction(x_next, extra_drift, t, step, inp, h)
            if self.proposal:
                x_next, log_lr = self.girsanov(x_next, state, eps, live, sigma_paths, inp, h, sqrt_h)
        state_cost = self.state_cost(x, t) if extra_cost is None else self.state_cost(x, t) + extra_cost
        running_cost = state.running_cost + jnp.where(live, state_cost * h, 0.0)
        x_next = lax.optimization_barrier(x_next)
        t_next = self.time(step + 1, k0, inp)
        exits, margin, margin_noise = self.exit_test(state, x_next, t_next, step, inp, h)
        new = state._replace(x=jnp.where(live[None], x_next, x), alive=state.alive & ~(live & exits),
                             running_cost=running_cost, log_lr=log_lr)
        if self.carry_noise:  # the next step's normals (and a proposal's drift)
            new = new._replace(eps=jnp.stack(self.normal_rows(inp.key, state.ids, step + 1, k0)))
        if self.proposal:
            new = new._replace(drift=self.proposal_drift(new.x, t_next, step + 1, new,
                                                         inp.alpha))
        if self.bridge:
            new = new._replace(margin=jnp.where(live, margin, state.margin),
                               margin_noise=jnp.where(live, margin_noise, state.margin_noise))
        return new, eps, live

    def add_group_sums(self, sums: dict, step, state: PathState, eps, live) -> dict:
        """Add one step's per-group sums over the running paths (segment sums over ``group``)."""
        weight = jnp.where(live, state.weight, 0.0)
        group_sum = lambda v: jax.ops.segment_sum(v, state.group, num_segments=self.groups)  # noqa: E731
        row = jnp.minimum(step, self.steps - 1)
        num = jnp.stack([group_sum(weight * eps[j]) for j in range(self.noise_dim)], axis=-1)  # (G, k)
        zero = jnp.int32(0)
        return dict(num=_add_at_step(sums["num"], num, (zero, row, zero)),
                    den=_add_at_step(sums["den"], group_sum(weight), (zero, row)),
                    dc=_add_at_step(sums["dc"], group_sum(weight * state.coef), (zero, row)))

    def step_block(self, carry, k0, inp: PathInputs):
        """``unroll`` steps (masked past T), with their per-group sums."""
        step, state, sums = carry
        for offset in range(self.unroll):
            state, eps, live = self.step(step + offset, state, k0, inp)
            if self.groups:
                sums = self.add_group_sums(sums, step + offset, state, eps, live)
        return step + self.unroll, state, sums

    def loop_body(self, carry, k0, inp: PathInputs):
        # the exit test counts the alive paths (a pass over the batch, in scalar code on the
        # CPU): between two tests the loop runs a block of steps, masked past T
        if self.count_every == 1:
            return self.step_block(carry, k0, inp)
        return lax.fori_loop(0, self.count_every, lambda _, block: self.step_block(block, k0, inp), carry)

    def initial_state(self, x, alive, ids, group, coef, weight, start_step, inp: PathInputs) -> PathState:
        """The working set at the start: the start states (P, n) laid out (n, P); a path
        starting outside the safe set counts as exited."""
        dtype = self.dtype
        x = x.astype(dtype).T  # (n, P)
        step = jnp.asarray(start_step, jnp.int32)
        margin, margin_noise = self.margin(x, self.time(step, step, inp), inp)
        alive = alive & (margin > 0)
        P = x.shape[1]
        running_cost, log_lr = jnp.zeros(P, dtype), jnp.zeros(P, dtype)
        slot = jnp.arange(P, dtype=jnp.int32)
        if not self.bridge:
            margin = margin_noise = None
        group, coef = (group, coef.astype(dtype)) if self.proposal else (None, None)
        weight = weight.astype(dtype) if self.groups else None
        state = PathState(alive=alive, coef=coef, drift=None, eps=None, margin_noise=margin_noise, group=group, ids=ids,
                          log_lr=log_lr, margin=margin, slot=slot, running_cost=running_cost, weight=weight, x=x)
        if self.carry_noise:  # the first step's normals (and a proposal's drift), then carried (see step)
            state = state._replace(eps=jnp.stack(self.normal_rows(inp.key, ids, step, step)))
        if self.proposal:
            state = state._replace(drift=self.proposal_drift(x, self.time(step, step, inp), step, state, inp.alpha))
        return state

    def compacting_loop(self, state: PathState, start_step, inp: PathInputs):
        """Run the steps from ``start_step`` until every path has exited or reached T, over
        working sets of shrinking ``widths``: a level ends when at most the next width is still
        alive, and its alive paths move, in order, into the next level's working set (in blocks: when
        no block has more alive paths than the next block width, each block's into its own)."""
        result = PathResult(x=state.x, alive=state.alive, running_cost=state.running_cost, log_lr=state.log_lr)
        step = k0 = jnp.asarray(start_step, jnp.int32)
        G = self.groups
        # the steps end at N, or at N + 1 where a short first step leaves a last part of a step before T
        N = self.steps + (_offset(inp, self.dt, self.dtype) < 0).astype(jnp.int32)
        S = self.steps
        sums = (dict(num=jnp.zeros((G, S, self.noise_dim), self.dtype), den=jnp.zeros((G, S), self.dtype),
                     dc=jnp.zeros((G, S), self.dtype)) if G else {})
        widths = self.group_widths if self.block_groups else self.widths
        blocks = max(self.block_groups, 1)  # a flat working set is one block
        for i in range(len(widths)):
            next_width = widths[i + 1] if i + 1 < len(widths) else 0

            def cond(carry, next_width=next_width):
                at, now, _ = carry
                alive = now.alive.astype(jnp.int32)
                if blocks > 1 and next_width:  # the fullest block decides
                    count = jnp.max(jnp.sum(alive.reshape(blocks, -1), axis=1))
                else:
                    count = jnp.sum(alive)
                return (at < N) & (count > next_width)

            step, state, sums = lax.while_loop(cond, lambda carry: self.loop_body(carry, k0, inp), (step, state, sums))
            result = _write_back(result, state)
            if next_width:
                state = _take(state, _alive_first(state.alive, next_width, blocks))
        return result, sums

    def run(self, x, alive, ids, start_step, group, coef, weight, inp: PathInputs):
        """The rollout of one device's paths: ``(cost, exited, log_lr, finite, sums)``."""
        state = self.initial_state(x, alive, ids, group, coef, weight, start_step, inp)
        result, sums = self.compacting_loop(state, start_step, inp)
        exited = ~result.alive
        term = jnp.where(exited, inp.eta.astype(self.dtype), self.terminal_cost(result.x))
        cost = result.running_cost + term
        finite = jnp.all(jnp.isfinite(result.x), axis=0) & jnp.isfinite(cost)
        if self.groups and self.devices > 1:
            sums = {name: lax.psum(v, "paths") for name, v in sums.items()}
        return cost, exited, result.log_lr, finite, sums


def _sharded(local: Callable, devices: int) -> Callable:
    """``local`` (one device's rollout) over the paths split across ``devices`` devices, with
    ``alpha``, ``k0`` and ``key`` shared and the per-group sums (already summed) replicated."""
    if devices == 1:
        return local
    mesh = Mesh(np.asarray(jax.devices()[:devices]), ("paths",))
    paths, shared = PartitionSpec("paths"), PartitionSpec()
    return jax.shard_map(local, mesh=mesh,
                         in_specs=(paths, paths, paths, shared, paths, paths, paths, shared),
                         out_specs=(paths, paths, paths, paths, shared), check_vma=False)


def tracking_width(game) -> int:
    """Columns of a tracking table's row: ``ᾱ_j`` (k), ``K_j`` (k·n, row-major), ``x̄_j`` (n) (of a
    :class:`~saddlepath.Game` or its structure)."""
    return game.k * (1 + game.n) + game.n


def tracking_drift(row, x, k: int, n: int):
    """``α = ᾱ_j + K_j (x̄_j − x)`` from tracking-table rows ``(width, P)`` and states ``x (n, P)``:
    ``(k, P)``, evaluated as the engine does, ``a − K x`` with ``a = ᾱ + K x̄`` (:func:`_affine_form`)."""
    form = jnp.moveaxis(_affine_form(jnp.moveaxis(jnp.asarray(row), 0, -1), k, n), -1, 0)
    return jnp.stack(_affine_drift_rows(form, x, k, n))


def _affine_form(rows, k: int, n: int):
    """Tracking-table rows ``(..., k(1+n)+n)`` as ``(..., k(1+n))``: the offsets ``a = ᾱ + K x̄`` (k)
    then ``K`` (k·n, row-major), so that ``α = a − K x``: the engine computes ``a`` once per table
    row, not once per path."""
    a = [rows[..., c] + sum(rows[..., k + c * n + i] * rows[..., k + k * n + i] for i in range(n))
         for c in range(k)]
    return jnp.concatenate([jnp.stack(a, axis=-1), rows[..., k:k + k * n]], axis=-1)


def _affine_drift_rows(row, x, k: int, n: int) -> list:
    """``α = a − K x`` from rows in :func:`_affine_form` (indexable by column) and ``x (n, P)``: ``k``
    vectors (P,), one multiply-add per gain entry."""
    out = []
    for c in range(k):
        acc = row[c]
        for i in range(n):
            acc = acc - row[k + c * n + i] * x[i]
        out.append(acc)
    return out


def _offset(inp: PathInputs, dt: float, dtype):
    """Where the steps after the first lie against the grid: ``τ + h₀ − Δ`` (0 for a start on the grid with
    a whole first step)."""
    return inp.tau + inp.first - jnp.asarray(dt, dtype)


def first_step(first, k0, tau, structure: GameStructure, dtype):
    """The first step's length: ``first`` (NaN: the grid's ``Δ``), at most what is left to ``T``."""
    dt = jnp.asarray(structure.dt, dtype)
    first = jnp.where(jnp.isnan(first), dt, first)
    return jnp.minimum(first, (structure.steps - k0).astype(dtype) * dt - tau)


def step_lengths(step, k0, tau, first, steps: int, dt: float, sqrt_dt: float, dtype):
    """``(Δ_j, √Δ_j)`` of step ``step`` for paths that start ``tau`` after the grid point of step ``k0``
    with a first step of length ``first``: the later steps lie ``off = tau + first − Δ`` from the grid,
    have the grid's ``Δ``, and the last one ends at ``T`` (``Δ − off`` for step ``N − 1`` where ``off > 0``,
    ``−off`` for an extra step ``N`` where ``off < 0``); 0 past ``T``.  With ``tau = 0`` and ``first = Δ``
    they are exactly the grid's constants (the bits of an engine without the offset)."""
    dt_c, sqrt_c = jnp.asarray(dt, dtype), jnp.asarray(sqrt_dt, dtype)
    off = tau + first - dt_c
    later = jnp.where(step == steps - 1, dt_c - jnp.maximum(off, 0.0),
                      jnp.where(step == steps, jnp.maximum(-off, 0.0), jnp.where(step < steps, dt_c, 0.0)))
    h = jnp.where(step == k0, first, later)
    whole = h == dt_c
    return h, jnp.where(whole, sqrt_c, jnp.sqrt(jnp.maximum(h, 0.0)))


def build_paths(structure: GameStructure, paths: int, opts: EngineOptions, proposal: bool = False,
                  feedback: Callable | None = None, accumulate: int = 0, tracking: bool = False,
                  block: int | None = None) -> Callable:
    """Compile-ready rollout over ``paths`` paths (a multiple of the device count) for games of this
    :class:`~saddlepath.game.GameStructure`.

    Returns ``fn(x_start (P, n), alive0 (P,), ids (P,) uint32, k0, inputs, group (P,), coef (P,), weight (P,))
    -> PathOutput``, ``k0`` the start step and ``inputs`` the shared :class:`PathInputs` (the noise
    key, the proposal tables ``alpha``, the game's ``η`` and constant ``Σ``, the start's offset ``τ``
    from the grid point ``t0 + k0 Δ``).  With ``proposal=True`` path ``i`` is sampled from
    ``dx = f dt + Σ(c_i α dt + dw)`` with the open-loop ``alpha[group, step]`` (shape
    ``(G, N, k)``, ``k`` the noise dimension: one sequence per group of paths, e.g. per
    closed-loop run) plus ``feedback(x, t)`` if given, and ``c_i = coef[i]`` (1: the proposal,
    0: the plain law, as the defensive share of a mixture draws it).  ``log_lr``
    accumulates the Girsanov log likelihood ratio of the plain law against the
    proposal ``Q_α`` *along the path as drawn*: per step
    ``log dP/dQ_α = −αᵀε√Δ − (c − ½)‖α‖²Δ`` (``ε`` the step's normals), i.e.
    ``−∫αᵀdw + ½∫‖α‖²dt`` with ``dw = cαΔ + √Δ ε``.  Without a proposal ``alpha``,
    ``group`` and ``coef`` are ignored and the α terms are compiled out.

    ``tracking=True`` (with ``proposal=True``): ``alpha`` is a tracking table ``(G, N,
    tracking_width(structure))`` and the drift is the tabulated affine feedback
    ``ᾱ_j + K_j (x̄_j − x)`` (:func:`tracking_drift`) of the path's group: a new plan is new
    table rows, not a new function to compile.

    ``accumulate=G`` (with ``proposal=True``) adds a per-path ``weight`` input and
    returns in ``PathOutput.sums`` the per-step sums, for each group ``g < G``,
    over the paths of the group still running at that step, of ``weight·ε``,
    ``weight`` and ``weight·c`` (what a cross-entropy update of an open-loop
    proposal needs; paths with ``alive0`` False cost nothing after compaction, in the flat layout).

    ``block`` (with ``proposal=True``): the batch lies on the devices in equal blocks of ``block``
    paths of one group each (:func:`group_block`, with ``group`` the block index): the table rows
    are then broadcast over the blocks instead of gathered per path, and compaction keeps the blocks
    (each shrinks to the next width once no block has more alive paths).  Results do not depend on
    it."""
    dtype = dtype_of(opts.dtype)
    devices = device_count(opts)
    if paths % devices:
        raise ValueError(f"paths={paths} must be a multiple of the device count {devices}")
    groups = int(accumulate)
    if groups and not proposal:
        raise ValueError("accumulate needs proposal=True (the sums are per proposal group)")
    if tracking and not proposal:
        raise ValueError("tracking needs proposal=True (the table is the proposal)")
    if block is not None and (not proposal or (paths // devices) % int(block)):
        raise ValueError(f"block={block} needs proposal=True and divide the {paths // devices} paths per device")
    kernel = _PathKernel(structure, opts, dtype, devices, paths // devices, proposal, feedback, groups, tracking,
                         None if block is None else int(block))
    fn = _sharded(kernel.run, devices)

    def rollout(x_start, alive0, ids, k0, inputs: PathInputs, group=None, coef=None, weight=None):
        if group is None:
            group = jnp.zeros(x_start.shape[0], jnp.int32)
        if coef is None:
            coef = jnp.ones(x_start.shape[0], dtype)
        if weight is None:
            weight = jnp.zeros(x_start.shape[0], dtype)
        cost, exited, log_lr, finite, sums = fn(x_start, alive0, ids, k0, group, coef, weight, inputs)
        return PathOutput(cost=cost, exited=exited, log_lr=log_lr, finite=finite, sums=sums if groups else None)

    return rollout
