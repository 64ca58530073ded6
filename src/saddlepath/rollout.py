"""The rollout engine: many Euler–Maruyama sample paths, stopped at exit or ``T``.

One call simulates a batch of paths of the *uncontrolled* process
``dx = f dt + Σ (α dt + dw)`` (``α = 0`` unless an importance-sampling proposal
is given) from per-path start states at a common time index ``k0``, and returns
each path's cost ``S = φ(x(t_f)) + ∫ V dt``, whether it exited, and the log
likelihood ratio of the proposal.

Design (see the README's *Engine* section):

* the time index ``k0`` is a traced argument and the loop is a ``while_loop``
  that runs only the remaining ``N − k0`` steps: a shrinking horizon never
  recompiles;
* paths that have exited stop costing work: the batch is compacted (alive paths
  first) and halved whenever at most half of it is still alive;
* the noise is counter-based (:mod:`saddlepath.random`): a path's numbers depend
  only on ``(key, id, step)``, so compaction and sharding do not change results;
* the batch is sharded over all local devices with ``shard_map`` (the CPU's
  host devices here, GPUs there), one independent loop per device;
* exit between grid points is detected with a Brownian-bridge correction
  derived from the safe set's signed distance ``d`` and the local noise
  ``σ_d = ‖Σᵀ∇d‖``: a step between two safe points exits with probability
  ``exp(−2 d₀ d₁ / (σ_d² Δ))``.  Where the boundary carries no noise the
  correction is exactly zero and is compiled out.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from . import random as sprandom
from .game import Game
from .soa import soa_vmap

__all__ = ["EngineOptions", "RolloutOutput", "batch_limit", "build_rollout", "bridge_crossing_probability",
           "compiler_options", "device_count", "dtype_of", "padded_paths", "placement"]


@dataclass(frozen=True)
class EngineOptions:
    """Static choices of the engine (each distinct value compiles once)."""

    bridge: bool = True  #: Brownian-bridge exit correction (False: plain grid check, as in the paper)
    dtype: str = "float32"  #: "float32" or "float64" (the latter enables JAX's x64 mode)
    compaction: bool = True  #: drop exited paths from the working set
    min_width: int = 128  #: smallest working set per device before compaction stops
    shrink: float = 0.5  #: each compaction level keeps this fraction of the previous width
    devices: int | None = None  #: number of local devices to shard over (None: all)
    unroll: int = 1  #: Euler steps per loop iteration (steps past T are masked; >1 measured slower on CPU)
    #: loop iterations between two counts of the alive paths (the test for the next compaction
    #: level and for the end); the steps in between run regardless, masked past T.  Results do not
    #: depend on it (tested)
    count_every: int = 8
    #: most paths per device in one compiled estimator call: an estimator over many runs (a
    #: closed-loop batch) calls it on sub-batches of whole runs.  "auto": 10240 on CPU, where a
    #: bigger working set falls out of the core's cache (measured: one call for a 50-run
    #: pursuit–evasion batch took 1.2× as long as sub-batches of 2, and 3–4× before each loop was
    #: compiled into one function), no limit on GPU; None: no limit
    batch_limit: int | str | None = "auto"
    #: SIMD width (bits) XLA's CPU code generator should prefer for the compiled estimator; XLA's
    #: own default is 256.  512 measured 27 → 20 ms per unicycle decision on this AVX-512 machine
    #: (a preference only: a CPU without AVX-512 keeps 256).  None: XLA's default.  Ignored on GPU.
    cpu_vector_width: int | None = 512


@dataclass
class RolloutOutput:
    cost: jax.Array  # (P,) path cost S (φ + ∫V dt)
    exited: jax.Array  # (P,) bool, left the safe set before T
    log_lr: jax.Array  # (P,) log likelihood ratio of the proposal (0 without one)
    finite: jax.Array  # (P,) bool, the path stayed finite
    #: with ``accumulate``: per group and step, sums over the paths still running of
    #: ``w ε`` (G, N, k), ``w`` (G, N) and ``w c`` (G, N) (``w`` the ``weight`` input)
    sums: dict | None = None


def dtype_of(name: str):
    if name == "float32":
        return jnp.float32
    if name == "float64":
        if not jax.config.jax_enable_x64:
            jax.config.update("jax_enable_x64", True)
        return jnp.float64
    raise ValueError(f"dtype must be 'float32' or 'float64', got {name!r}")


def batch_limit(opts: EngineOptions, backend: str | None = None) -> int | None:
    """The per-device path limit of one compiled estimator call that ``opts.batch_limit`` means."""
    b = opts.batch_limit
    if b == "auto":
        return 10240 if (backend or jax.default_backend()) == "cpu" else None
    if b is None:
        return None
    if isinstance(b, str) or isinstance(b, bool) or int(b) < 1:
        raise ValueError(f"EngineOptions.batch_limit must be a positive int, 'auto' or None, got {b!r}")
    return int(b)


def compiler_options(opts: EngineOptions) -> dict | None:
    """XLA compile options that ``opts`` asks for (pass to ``jax.jit(..., compiler_options=...)``)."""
    w = opts.cpu_vector_width
    if w is None:
        return None
    if isinstance(w, bool) or not isinstance(w, int) or w not in (128, 256, 512):
        raise ValueError(f"EngineOptions.cpu_vector_width must be 128, 256, 512 or None, got {w!r}")
    return {"xla_cpu_prefer_vector_width": w}


def device_count(opts: EngineOptions) -> int:
    n = len(jax.devices())
    return n if opts.devices is None else max(1, min(n, int(opts.devices)))


def placement(opts: EngineOptions) -> jax.sharding.Sharding:
    """Where an estimator's inputs live: replicated over the engine's devices (one device: that one)."""
    devs = jax.devices()[:device_count(opts)]
    if len(devs) == 1:
        return jax.sharding.SingleDeviceSharding(devs[0])
    return NamedSharding(Mesh(np.asarray(devs), ("paths",)), PartitionSpec())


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


def _const_matvec_rows(A: np.ndarray, v) -> list:
    """The rows of ``A @ v`` for a small constant matrix and ``v`` of shape (k, P), as fused
    multiply-adds that skip zero entries (a tiny matmul would be a library call); ``None`` for a
    zero row of ``A``."""
    rows = []
    for i in range(A.shape[0]):
        terms = [float(A[i, j]) * v[j] for j in range(A.shape[1]) if A[i, j] != 0]
        rows.append(sum(terms[1:], terms[0]) if terms else None)
    return rows


def _const_matvec(A: np.ndarray, v, dtype):
    """``A @ v`` (see :func:`_const_matvec_rows`) stacked, zero rows included."""
    zero = jnp.zeros(v.shape[1:], dtype)
    return jnp.stack([zero if r is None else r for r in _const_matvec_rows(A, v)])


def _rowsum(v):
    """Sum over the first (small) axis as explicit adds: a reduction over a tiny axis becomes a
    library call (XNNPACK/YNNPACK) inside the loop, which keeps XLA from compiling the whole
    rollout loop into one function."""
    return sum((v[i] for i in range(1, v.shape[0])), v[0])


def _matvec_soa(SgB, v):
    """``Σ_j SgB[:, j, p] v[j, p]`` for a per-path matrix ``SgB`` (n, k, P) and ``v`` (k, P)."""
    return sum((SgB[:, j] * v[j][None] for j in range(1, SgB.shape[1])), SgB[:, 0] * v[0][None])


def _bridge_soa(d0, d1, g0, Sig_c, SgB, dt: float, dtype):
    """:func:`bridge_crossing_probability` in the engine's layout (gradients ``g0`` (n, P)),
    without a matrix product: ``Σᵀ∇d`` by multiply-adds (constant ``Σ``) or per path."""
    if Sig_c is not None:
        proj = _const_matvec(np.asarray(Sig_c).T, g0, dtype)  # (k, P)
    else:
        proj = _rowsum(SgB * g0[:, None, :])  # (k, P)
    return _crossing(d0, d1, _rowsum(proj * proj), dt)


def padded_paths(paths: int, opts: EngineOptions) -> int:
    """``paths`` rounded up to a multiple of the device count (the engine's batch size)."""
    ndev = device_count(opts)
    return -(-int(paths) // ndev) * ndev


def _widths(P: int, opts: EngineOptions) -> list[int]:
    """Working-set widths of the compaction levels: ``P``, then shrinking by ``opts.shrink``."""
    ws = [P]
    if opts.compaction:
        while int(ws[-1] * opts.shrink) >= opts.min_width:
            ws.append(int(ws[-1] * opts.shrink))
    return ws


def _alive_first(alive, width: int):
    """Indices of the first ``width`` entries of a stable partition, alive entries first.

    The same order as ``argsort(~alive, stable=True)[:width]``, by a prefix sum and a
    scatter: O(P), where XLA's CPU sort takes about 1 ms for 5000 entries."""
    a = alive.astype(jnp.int32)
    before_alive = jnp.cumsum(a) - a  # alive entries before this one
    before_dead = jnp.arange(alive.shape[0], dtype=jnp.int32) - before_alive
    pos = jnp.where(alive, before_alive, jnp.sum(a) + before_dead)
    return jnp.zeros(width, jnp.int32).at[pos].set(jnp.arange(alive.shape[0], dtype=jnp.int32), mode="drop")


def build_rollout(game: Game, paths: int, opts: EngineOptions, proposal: bool = False,
                  feedback: Callable | None = None, accumulate: int = 0) -> Callable:
    """Compile-ready rollout over ``paths`` paths (a multiple of the device count).

    Returns ``fn(x_start (P, n), alive0 (P,), ids (P,) uint32, k0, key, alpha, group (P,), coef (P,))
    -> RolloutOutput``.  With ``proposal=True`` path ``i`` is sampled from
    ``dx = f dt + Σ(c_i α dt + dw)`` with the open-loop ``alpha[group, k]`` (shape
    ``(G, N, k)``: one sequence per group of paths, e.g. per closed-loop run) plus
    ``feedback(x, t)`` if given, and ``c_i = coef[i]`` (1: the proposal, 0: the
    plain law, as the defensive share of a mixture draws it).  ``log_lr``
    accumulates the Girsanov log likelihood ratio of the plain law against the
    proposal ``Q_α`` *along the path as drawn*: per step
    ``log dP/dQ_α = −αᵀε√Δ − (c − ½)‖α‖²Δ`` (``ε`` the step's normals), i.e.
    ``−∫αᵀdw + ½∫‖α‖²dt`` with ``dw = cαΔ + √Δ ε``.  Without a proposal ``alpha``,
    ``group`` and ``coef`` are ignored and the α terms are compiled out.

    ``accumulate=G`` (with ``proposal=True``) adds a per-path ``weight`` input and
    returns in ``RolloutOutput.sums`` the per-step sums, for each group ``g < G``,
    over the paths of the group still running at that step, of ``weight·ε``,
    ``weight`` and ``weight·c`` (what a cross-entropy update of an open-loop
    proposal needs; paths with ``alive0`` False cost nothing after compaction)."""
    dt_ = dtype_of(opts.dtype)
    ndev = device_count(opts)
    if paths % ndev:
        raise ValueError(f"paths={paths} must be a multiple of the device count {ndev}")
    local_P = paths // ndev
    N, kdim = game.steps, game.k
    t0, dt = float(game.t0), float(game.dt)
    sqrt_dt = float(np.sqrt(dt))
    eta = float(game.eta)
    sdf = game.safe_set.signed_distance
    use_bridge = opts.bridge and not game.bridge_is_trivial()
    Sig_c = game._Sigma_const
    widths = _widths(local_P, opts)
    G = int(accumulate)
    if G and not proposal:
        raise ValueError("accumulate needs proposal=True (the sums are per proposal group)")

    # Structure-of-arrays layout inside the loop: states are (n, P), so every coordinate is a
    # contiguous vector and XLA's fused loops vectorize.  The user's one-state functions are
    # evaluated row by row (saddlepath.soa): a vmapped jnp.stack is a (P, n) array that XLA:CPU
    # writes interleaved and computes once per entry, and a jnp.sum or A @ x is a library call.
    # (unicycle: 4–5 % faster per decision, both layouts measured interleaved in one process)
    f_v = soa_vmap(game.drift, (True, False))
    V_v = soa_vmap(game.state_cost, (True, False))
    psi_v = soa_vmap(game.terminal_cost, (True,))
    Sig_v = soa_vmap(game.Sigma_at, (True, False))  # (n, k, P)
    if use_bridge:
        sdf_vg = soa_vmap(jax.value_and_grad(sdf), (True,))
    else:
        margin_v = soa_vmap(game.safe_set.margin, (True,))

        def sdf_vg(x):
            return margin_v(x), None

    def sdf_v(x):
        """Margin (and gradient with the bridge) in the engine's dtype: JAX's x64 mode would
        otherwise promote a float32 state against a set's float constants."""
        m, g = sdf_vg(x)
        return m.astype(dt_), None if g is None else g.astype(dt_)
    fb_v = soa_vmap(feedback, (True, False)) if feedback is not None else None
    unroll = max(1, int(opts.unroll))
    every = int(opts.count_every)
    if every < 1:
        raise ValueError(f"EngineOptions.count_every must be a positive int, got {opts.count_every!r}")

    def one_step(k, s, key, alpha):
        t = jnp.asarray(t0, dt_) + k.astype(dt_) * jnp.asarray(dt, dt_)
        xk, live = s["x"], s["alive"] & (k < N)
        # materialized once (the barrier keeps XLA from recomputing them in every consumer), row by
        # row: a stacked (k, P) result is one concatenate fusion, which evaluates each row's
        # generator separately per output element and vectorizes worse
        eps = jnp.stack(lax.optimization_barrier(sprandom.normal_rows(key, s["ids"], k, kdim, dt_)))  # (k, P)
        drift = f_v(xk, t)
        if Sig_c is not None:
            # row by row: a coordinate without noise (a zero row of Σ) gets none, where a (n, P)
            # noise array would be written with zero rows and read back every step
            rows = [xk[i] + drift[i] * dt for i in range(xk.shape[0])]
            noise = _const_matvec_rows(Sig_c, eps)
            xn = jnp.stack([r if e is None else r + e * sqrt_dt for r, e in zip(rows, noise)])
        else:
            SgB = Sig_v(xk, t)
            xn = xk + drift * dt + _matvec_soa(SgB, eps) * sqrt_dt
        # (cast: a no-op unless JAX's x64 mode promotes float32 dynamics or sets to float64)
        xn = xn.astype(dt_)
        lr = s["lr"]
        if proposal:
            a = alpha[s["group"], jnp.minimum(k, N - 1)].astype(dt_).T  # (k, P)
            if fb_v is not None:
                a = a + fb_v(xk, t).astype(dt_)
            # α drift in the noise channel (scaled by the path's mixture coefficient) and its Girsanov log-weight
            c = s["coef"]
            ac = a * c[None]
            drift_a = _const_matvec(Sig_c, ac, dt_) if Sig_c is not None else _matvec_soa(SgB, ac)
            xn = xn + drift_a * dt
            dlr = -_rowsum(a * eps) * sqrt_dt - (c - 0.5) * _rowsum(a * a) * dt
            lr = lr + jnp.where(live, dlr, 0.0)
        srun = s["srun"] + jnp.where(live, V_v(xk, t) * dt, 0.0)
        xn = lax.optimization_barrier(xn)
        m1, g1 = sdf_v(xn)
        out_ = ~(m1 > 0)
        if use_bridge:
            p = _bridge_soa(s["m"], m1, s["g"], Sig_c, None if Sig_c is not None else SgB, dt, dt_)
            u = sprandom.uniforms(key, s["ids"], k, 0, dt_)
            out_ = out_ | (u < p)
        new = dict(s)
        new["x"] = jnp.where(live[None], xn, xk)
        new["alive"] = s["alive"] & ~(live & out_)
        new["srun"], new["lr"] = srun, lr
        if use_bridge:
            new["m"] = jnp.where(live, m1, s["m"])
            new["g"] = jnp.where(live[None], g1, s["g"])
        return new, eps, live

    def accumulate_step(acc, k, s, eps, live):
        """Add one step's per-group sums over the running paths (segment sums over ``group``)."""
        wl = jnp.where(live, s["w"], 0.0)
        seg = lambda v: jax.ops.segment_sum(v, s["group"], num_segments=G)  # noqa: E731
        kk = jnp.minimum(k, N - 1)
        num = jnp.stack([seg(wl * eps[j]) for j in range(kdim)], axis=-1)  # (G, k)
        z = jnp.int32(0)

        def add(a, v, idx):
            # added to what the slot holds (zero, unless this is a masked step past T, which adds
            # zero): a step past T (the loop runs whole blocks of steps) must not overwrite step N − 1
            v = v.reshape(v.shape[:1] + (1,) + v.shape[1:])
            return lax.dynamic_update_slice(a, lax.dynamic_slice(a, idx, v.shape) + v, idx)

        return dict(num=add(acc["num"], num, (z, kk, z)), den=add(acc["den"], seg(wl), (z, kk)),
                    dc=add(acc["dc"], seg(wl * s["coef"]), (z, kk)))

    def local(x, alive, ids, k0, key, alpha, group, coef, weight):
        x = x.astype(dt_).T  # (n, P)
        m0, g0 = sdf_v(x)
        alive = alive & (m0 > 0)
        P_ = x.shape[1]
        state = dict(x=x, alive=alive, srun=jnp.zeros(P_, dt_), lr=jnp.zeros(P_, dt_),
                     ids=ids, slot=jnp.arange(P_, dtype=jnp.int32))
        if use_bridge:
            state["m"], state["g"] = m0, g0
        if proposal:
            state["group"] = group
            state["coef"] = coef.astype(dt_)
        if G:
            state["w"] = weight.astype(dt_)
        out = dict(x=state["x"], alive=state["alive"], srun=state["srun"], lr=state["lr"])

        def steps(carry):
            k, s, acc = carry
            for j in range(unroll):
                s, eps, live = one_step(k + j, s, key, alpha)
                if G:
                    acc = accumulate_step(acc, k + j, s, eps, live)
            return k + unroll, s, acc

        def body(carry):
            # the exit test counts the alive paths (a pass over the batch, in scalar code on the
            # CPU): between two tests the loop runs a block of steps, masked past T
            if every == 1:
                return steps(carry)
            return lax.fori_loop(0, every, lambda j, c: steps(c), carry)

        def take(s, order):
            return {name: (v[:, order] if v.ndim == 2 else v[order]) for name, v in s.items()}

        k = jnp.asarray(k0, jnp.int32)
        acc = (dict(num=jnp.zeros((G, N, kdim), dt_), den=jnp.zeros((G, N), dt_), dc=jnp.zeros((G, N), dt_))
               if G else {})
        for i, _w in enumerate(widths):
            nxt = widths[i + 1] if i + 1 < len(widths) else 0

            def cond(carry, nxt=nxt):
                kk, s, _ = carry
                cnt = jnp.sum(s["alive"].astype(jnp.int32))
                return (kk < N) & (cnt > nxt)

            k, state, acc = lax.while_loop(cond, body, (k, state, acc))
            slot = state["slot"]
            for name in out:
                v = state[name]
                out[name] = out[name].at[:, slot].set(v) if v.ndim == 2 else out[name].at[slot].set(v)
            if nxt:
                order = _alive_first(state["alive"], nxt)
                state = take(state, order)

        xf = out["x"]
        exited = ~out["alive"]
        term = jnp.where(exited, jnp.asarray(eta, dt_), psi_v(xf))
        cost = out["srun"] + term
        finite = jnp.all(jnp.isfinite(xf), axis=0) & jnp.isfinite(cost)
        if G and ndev > 1:
            acc = {name: lax.psum(v, "paths") for name, v in acc.items()}
        return cost, exited, out["lr"], finite, acc

    if ndev == 1:
        fn = local
    else:
        mesh = Mesh(np.asarray(jax.devices()[:ndev]), ("paths",))
        ps = PartitionSpec("paths")
        fn = jax.shard_map(local, mesh=mesh,
                           in_specs=(ps, ps, ps, PartitionSpec(), PartitionSpec(), PartitionSpec(), ps, ps, ps),
                           out_specs=(ps, ps, ps, ps, PartitionSpec()), check_vma=False)

    def rollout(x_start, alive0, ids, k0, key, alpha=None, group=None, coef=None, weight=None):
        if alpha is None:
            alpha = jnp.zeros((1, 1, game.k), dt_)
        if group is None:
            group = jnp.zeros(x_start.shape[0], jnp.int32)
        if coef is None:
            coef = jnp.ones(x_start.shape[0], dt_)
        if weight is None:
            weight = jnp.zeros(x_start.shape[0], dt_)
        cost, exited, lr, finite, acc = fn(x_start, alive0, ids, k0, key, alpha, group, coef, weight)
        return RolloutOutput(cost=cost, exited=exited, log_lr=lr, finite=finite, sums=acc if G else None)

    return rollout
