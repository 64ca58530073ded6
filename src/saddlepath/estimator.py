"""Path-integral estimates of ξ, J, u*, v* at a state (SPEC §3).

With uncontrolled sample paths from ``(x, t)``, weights ``w_i = exp(−S_i/λ)``
(times the proposal's likelihood ratio under importance sampling) and the
first-step normals ``ε_i⁰``:

    ξ   = mean(w),   J = −λ log ξ
    m   = Σ w_i ε_i⁰ / Σ w_i,   g = Σ(x,t) m / √Δ ≈ Σ Σᵀ ∇ξ/ξ
    u*  = R_u⁻¹ G_uᵀ M⁺ g,      v* = −R_v⁻¹ G_vᵀ M⁺ g,
    M   = G_u R_u⁻¹ G_uᵀ − G_v R_v⁻¹ G_vᵀ.

Everything is computed in log space (log-sum-exp), so weights that underflow
``exp`` (``S/λ`` of 30–50 in the unicycle games) are handled; the effective
sample size ``(Σw)²/Σw²`` says how many paths carry the estimate.
"""

from __future__ import annotations

import time
import weakref
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from . import random as sprandom
from .game import Game
from .rollout import EngineOptions, batch_limit, build_rollout, compiler_options, device_count, dtype_of, padded_paths, placement

__all__ = ["Solution", "solve", "Estimator", "get_estimator", "batch_paths", "DEGENERATE_ESS", "trace_count",
           "mixture_log_lr", "mixture_coef", "defensive_count"]

#: below this effective sample size a Solution is flagged ``degenerate``
DEGENERATE_ESS = 10.0

_TRACES = {"count": 0}


def trace_count() -> int:
    """How many times an estimator has been traced (compiled) in this process."""
    return _TRACES["count"]


@dataclass
class Solution:
    """The saddle point at one ``(x, t)``, with its Monte Carlo diagnostics."""

    x: np.ndarray
    t: float
    u: np.ndarray  #: agent's saddle-point control u*(x, t)
    v: np.ndarray  #: adversary's saddle-point control v*(x, t) (empty without an adversary)
    xi: float  #: desirability ξ = E[exp(−S/λ)]
    log_xi: float  #: log ξ (finite even where ξ underflows)
    value: float  #: J = −λ log ξ
    xi_stderr: float
    value_stderr: float
    u_stderr: np.ndarray
    v_stderr: np.ndarray
    ess: float  #: effective sample size (Σw)²/Σw²
    samples: int
    exit_fraction: float  #: share of sampled paths that exit before T
    lam: float
    noise_mean: np.ndarray  #: m = Σ w ε⁰ / Σ w, the weighted first-step noise
    degenerate: bool = False
    warnings: list[str] = field(default_factory=list)
    seconds: float = float("nan")  #: wall time of the call

    def to_dict(self) -> dict:
        d = asdict(self)
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in d.items()}

    def __str__(self) -> str:
        fmt = lambda a: "[" + ", ".join(f"{z:+.4f}" for z in np.atleast_1d(a)) + "]"  # noqa: E731
        lines = [
            f"Solution at x={fmt(self.x)}, t={self.t:g}  (λ={self.lam:.4g}, {self.samples} samples)",
            f"  xi    = {self.xi:.6g} ± {self.xi_stderr:.2g}   (log xi = {self.log_xi:.4f})",
            f"  value = {self.value:.5f} ± {self.value_stderr:.2g}",
            f"  u*    = {fmt(self.u)} ± {fmt(self.u_stderr)}",
        ]
        if self.v.size:
            lines.append(f"  v*    = {fmt(self.v)} ± {fmt(self.v_stderr)}")
        lines.append(f"  ESS   = {self.ess:.1f}   exit fraction = {self.exit_fraction:.3f}")
        lines += [f"  warning: {w}" for w in self.warnings]
        return "\n".join(lines)


def weighted_stats(logw, eps0, valid):
    """Self-normalised statistics of one run's weights (all in log space).

    ``logw (S,)``, ``eps0 (S, k)``, ``valid (S,)`` → log ξ, relative stderr of ξ,
    ESS, weighted mean m of ε⁰ and its covariance."""
    S_eff = jnp.sum(valid)
    logw = jnp.where(valid, logw, -jnp.inf)
    lse = jax.nn.logsumexp(logw)
    p = jnp.exp(logw - lse)  # normalised weights
    sum_p2 = jnp.sum(p * p)
    ess = 1.0 / sum_p2
    log_xi = lse - jnp.log(S_eff.astype(logw.dtype))
    rel_se = jnp.sqrt(jnp.maximum(S_eff * sum_p2 - 1.0, 0.0) / jnp.maximum(S_eff - 1.0, 1.0))
    m = p @ eps0
    d = eps0 - m
    cov = (d * (p * p)[:, None]).T @ d
    return log_xi, rel_se, ess, m, cov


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
    dt_ = log_lr.dtype
    return -jnp.logaddexp(jnp.asarray(np.log(rho), dt_), jnp.asarray(np.log1p(-rho), dt_) - log_lr)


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


class Estimator:
    """A compiled estimator for one game, batch shape and engine options.

    ``__call__(x (R, n), k0, run_ids (R,), active (R,), key, alpha (R, N, k))`` returns
    per-run arrays (a dict); compiled once, reused for every state, time and key.
    ``alpha`` (one open-loop noise-channel proposal per run) is used only when
    the estimator was built with ``proposal=True`` (or a ``feedback`` proposal);
    ``defensive`` (``ρ``) then draws the first ``round(ρ·samples)`` paths of every run
    from the plain law (a defensive mixture, see :func:`mixture_log_lr`), and the
    output also holds the per-path ``logw`` and ``log_lr`` (``(R, samples)``, ``−inf``
    for invalid paths) that a warm start's update needs.
    With ``unaware=True`` it also returns the unaware agent's ``u_unaware`` from
    the same paths (the game with ``G_v = 0`` and its own λ).

    A batch of more paths than ``EngineOptions.batch_limit`` per device is run as
    a sequence of compiled calls on ``runs_per_call`` whole runs each: every run's
    paths are the same, so only the per-run reductions' float32 rounding can differ
    from one big call (measured over 50 pursuit–evasion closed-loop runs: identical
    trajectories, standard errors within 1e-6 relative)."""

    def __init__(self, game: Game, runs: int, samples: int, opts: EngineOptions,
                 unaware: bool = False, proposal: bool = False, feedback: Callable | None = None,
                 defensive: float = 0.0):
        self.game, self.runs, self.samples, self.opts = game, runs, samples, opts
        n_plain = defensive_count(samples, defensive)
        self.defensive = float(defensive)
        self.lam = game.lam
        self.lam_unaware = game.without_adversary().lam if unaware else None
        dt_ = dtype_of(opts.dtype)
        self._placement = placement(opts)
        # runs per compiled call: a big batch runs as a sequence of sub-batches of whole runs
        # (see EngineOptions.batch_limit); each sub-batch's numbers depend only on run ids
        limit = batch_limit(opts)
        sub = runs if limit is None else max(1, min(runs, (limit * device_count(opts)) // samples))
        self.runs_per_call = sub
        runs_all, runs = runs, sub
        P = runs * samples
        P_pad = padded_paths(P, opts)
        self.paths = P_pad
        proposal = bool(proposal or feedback is not None)
        self.proposal = proposal
        rollout = build_rollout(game, P_pad, opts, proposal=proposal, feedback=feedback)
        lam, lam_u = self.lam, self.lam_unaware
        k = game.k
        sqrt_dt = float(np.sqrt(game.dt))
        Ru_inv = np.linalg.inv(game.R_u_matrix)
        Rv_inv = np.linalg.inv(game.R_v_matrix) if game.has_adversary else np.zeros((0, 0))
        t0, dt = float(game.t0), float(game.dt)

        def gains(x, t):
            """Maps from m to u*, v* (and ũ* for the unaware agent) at one state."""
            Sg = game.Sigma_at(x, t)
            Gu = game.G_u_at(x, t)
            Mp = jnp.linalg.pinv(game.M_at(x, t))
            Au = jnp.asarray(Ru_inv, x.dtype) @ Gu.T @ Mp @ Sg / sqrt_dt
            if game.has_adversary:
                Av = -jnp.asarray(Rv_inv, x.dtype) @ game.G_v_at(x, t).T @ Mp @ Sg / sqrt_dt
            else:
                Av = jnp.zeros((0, k), x.dtype)
            Mu = Gu @ jnp.asarray(Ru_inv, x.dtype) @ Gu.T
            Aun = jnp.asarray(Ru_inv, x.dtype) @ Gu.T @ jnp.linalg.pinv(Mu) @ Sg / sqrt_dt
            return Au, Av, Aun

        gather = self._placement if device_count(opts) > 1 else None
        self._np_dtype = np.dtype(dt_)
        wpx = self._np_dtype.itemsize // 4  # uint32 words per state coordinate in the packed input

        def run(packed, alpha):
            _TRACES["count"] += 1
            x, k0, run_ids, active, key = unpack_inputs(packed, runs, game.n, wpx, dt_)
            xs, ids, valid, group = batch_paths(x, run_ids, active, samples, P_pad)
            coef = mixture_coef(samples, n_plain, runs, P_pad, dt_) if proposal else None
            o = rollout(xs, valid, ids, k0, key, alpha, group, coef)
            # first-step noise in units of the *uncontrolled* increment dw/√Δ
            eps0 = sprandom.normal_rows(key, ids, k0, k, dt_)  # k rows of (P_pad,)
            per_path = [o.cost, o.log_lr, o.exited.astype(dt_), o.finite.astype(dt_), valid.astype(dt_), *eps0]
            if gather is not None:
                # the per-path results reach every device in one all-gather (packed in one array)
                # and each device reduces them itself: reductions over the sharded path axis were
                # five dependent all-reduces, about 2.5 ms of a 14 ms unicycle decision
                per_path = jax.lax.with_sharding_constraint(jnp.stack(per_path), gather)
            sl = slice(0, P)
            cost, lr, exited, finite, valid_rs = (per_path[i][sl].reshape(runs, samples) for i in range(5))
            exited, finite, valid_rs = exited > 0.5, finite > 0.5, valid_rs > 0.5
            lr = mixture_log_lr(lr.reshape(-1), samples, n_plain).reshape(runs, samples)
            eps0 = jnp.stack([per_path[5 + j][sl] for j in range(k)], axis=-1).reshape(runs, samples, k)
            t = jnp.asarray(t0, dt_) + jnp.asarray(k0, dt_) * jnp.asarray(dt, dt_)
            if proposal:
                a0 = alpha[:, jnp.minimum(k0, game.steps - 1)].astype(dt_)
                if feedback is not None:
                    a0 = a0 + jax.vmap(feedback, in_axes=(0, None))(x, t).astype(dt_)
                c0 = coef[sl].reshape(runs, samples, 1)
                eps0 = eps0 + c0 * a0[:, None, :] * sqrt_dt
            Au, Av, Aun = jax.vmap(gains, in_axes=(0, None))(x, t)

            def per_run(lamv, A_list):
                logw = -cost / lamv + lr
                log_xi, rel_se, ess, m, cov = jax.vmap(weighted_stats)(logw, eps0, valid_rs)
                outs = []
                for A in A_list:
                    mean = jnp.einsum("rck,rk->rc", A, m)
                    var = jnp.einsum("rck,rkj,rcj->rc", A, cov, A)
                    outs.append((mean, jnp.sqrt(jnp.maximum(var, 0.0))))
                return log_xi, rel_se, ess, m, outs

            log_xi, rel_se, ess, m, ((u, u_se), (v, v_se)) = per_run(lam, [Au, Av])
            res = dict(log_xi=log_xi, rel_se=rel_se, ess=ess, m=m, u=u, u_se=u_se, v=v, v_se=v_se,
                       exit_fraction=jnp.sum(exited & valid_rs, axis=1) / jnp.maximum(jnp.sum(valid_rs, axis=1), 1),
                       nonfinite=jnp.sum(~finite & valid_rs, axis=1))
            if proposal:
                ok = valid_rs & finite
                res.update(logw=jnp.where(ok, -cost / lam + lr, -jnp.inf), log_lr=lr)
            if lam_u is not None:
                _, _, essu, _, ((uu, uu_se),) = per_run(lam_u, [Aun])
                res.update(u_unaware=uu, u_unaware_se=uu_se, ess_unaware=essu)
            return res

        # all per-call inputs travel as one packed uint32 vector, placed (replicated over the
        # devices) by the jit itself: separate numpy arguments of a multi-device executable each
        # take JAX's Python fallback, measured 1.7–3 ms of a 17 ms unicycle decision before the
        # loops start; one packed argument costs about 0.3 ms
        self._run = jax.jit(run, in_shardings=self._placement, compiler_options=compiler_options(opts))
        self.zero_alpha = jax.device_put(jnp.zeros((runs_all, game.steps, game.k), dt_) if proposal
                                         else jnp.zeros((1, 1, game.k), dt_), self._placement)

    def _call(self, x, k0, run_ids, active, key, alpha):
        R, n = self.runs_per_call, self.game.n
        shapes = dict(x=np.shape(x), run_ids=np.shape(run_ids), active=np.shape(active))
        if shapes != dict(x=(R, n), run_ids=(R,), active=(R,)):
            # the packed input's layout is fixed at compile time: a wrong shape would be misread
            raise ValueError(f"estimator call for {R} run(s) of a {n}-dimensional game needs x {(R, n)}, "
                             f"run_ids {(R,)} and active {(R,)}; got {shapes}")
        packed = pack_inputs(x, k0, run_ids, active, key, self._np_dtype)
        if getattr(alpha, "sharding", None) != self._placement:
            alpha = jax.device_put(alpha, self._placement)
        return self._run(packed, alpha)

    def __call__(self, x, k0, run_ids, active, key, alpha=None):
        alpha = self.zero_alpha if alpha is None else alpha
        R, sub = self.runs, self.runs_per_call
        if sub >= R:
            return self._call(x, k0, run_ids, active, key, alpha)
        x, run_ids, active = np.asarray(x), np.asarray(run_ids), np.asarray(active)
        parts = []
        for i in range(0, R, sub):
            j = min(i + sub, R)
            pick = np.minimum(np.arange(i, i + sub), j - 1)  # the last sub-batch repeats its last run…
            act = active[pick] & (np.arange(i, i + sub) < j)  # …inactive
            out = self._call(x[pick], k0, run_ids[pick], act, key, jnp.asarray(alpha)[pick] if self.proposal else alpha)
            # one sub-batch at a time: each is sharded over the host devices, which meet in an
            # all-gather; several in flight at once can take every thread of the CPU client's
            # pool with one device's half each and wait for each other forever (seen: a
            # deadlock on the second decision of a 50-run batch)
            parts.append(jax.block_until_ready(out))
        return {name: jnp.concatenate([p[name] for p in parts])[:R] for name in parts[0]}


def pack_inputs(x, k0, run_ids, active, key, dtype) -> np.ndarray:
    """One uint32 vector holding an estimator call's inputs: the states ``x`` (R, n) as
    ``dtype`` bits, ``run_ids`` (R,), ``active`` (R,), then ``k0`` and ``key``."""
    xw = np.ascontiguousarray(np.asarray(x, dtype)).reshape(-1).view(np.uint32)
    return np.concatenate([xw, np.asarray(run_ids, np.uint32).reshape(-1),
                           np.asarray(active, bool).reshape(-1).astype(np.uint32),
                           np.array([int(k0) & 0xFFFFFFFF, int(key) & 0xFFFFFFFF], np.uint32)])


def unpack_inputs(packed, runs: int, n: int, wpx: int, dtype):
    """Inverse of :func:`pack_inputs` inside the compiled call (``wpx`` words per coordinate)."""
    nx = runs * n * wpx
    xw = packed[:nx].reshape(runs, n, wpx) if wpx > 1 else packed[:nx].reshape(runs, n)
    x = jax.lax.bitcast_convert_type(xw, dtype)
    run_ids = packed[nx:nx + runs]
    active = packed[nx + runs:nx + 2 * runs] != 0
    k0 = packed[nx + 2 * runs].astype(jnp.int32)
    return x, k0, run_ids, active, packed[nx + 2 * runs + 1]


_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def get_estimator(game: Game, runs: int, samples: int, opts: EngineOptions, unaware: bool = False,
                  proposal: bool = False, feedback: Callable | None = None, defensive: float = 0.0) -> Estimator:
    """The cached :class:`Estimator` for these settings (compiled once per process)."""
    per_game = _CACHE.setdefault(game, {})
    key = (runs, samples, opts, unaware, proposal, feedback, float(defensive))
    if key not in per_game:
        per_game[key] = Estimator(game, runs, samples, opts, unaware=unaware, proposal=proposal, feedback=feedback,
                                  defensive=defensive)
    return per_game[key]


def time_index(game: Game, t: float | None) -> int:
    """Grid index of ``t`` (``None`` means ``t0``); raises unless ``t0 <= t < T`` on the grid."""
    if t is None:
        return 0
    t = float(t)
    if not np.isfinite(t) or t < game.t0 or t >= game.T:
        raise ValueError(f"t={t} is outside [t0, T) = [{game.t0}, {game.T})")
    k = round((t - game.t0) / game.dt)
    if abs(game.t0 + k * game.dt - t) > 1e-6 * game.dt + 1e-12:
        raise ValueError(f"t={t} is not on the time grid t0 + k*dt (dt={game.dt})")
    if k >= game.steps:
        raise ValueError(f"t={t} leaves no step before T={game.T}")
    return int(k)


def check_state(game: Game, x) -> np.ndarray:
    """Validate one state: shape ``(n,)``, finite, strictly inside the safe set."""
    x = np.asarray(x, dtype=float)
    if x.shape != (game.n,):
        raise ValueError(f"state x must have shape ({game.n},), got {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"state x={x.tolist()} is not finite")
    d = float(game.safe_set.signed_distance(jnp.asarray(x, jnp.float32)))
    if not d > 0:
        raise ValueError(f"state x={x.tolist()} is outside the safe set (signed distance {d:.4g} <= 0)")
    return x


def solution_from(res: dict, i: int, game: Game, est: Estimator, x: np.ndarray, t: float,
                  prefix: str = "") -> Solution:
    """Build the :class:`Solution` of run ``i`` from an estimator's per-run output."""
    nonfinite = int(res["nonfinite"][i])
    if nonfinite:
        raise FloatingPointError(
            f"the dynamics produced non-finite values on {nonfinite} of {est.samples} sample paths "
            f"from x={np.asarray(x).tolist()}, t={t}: check f, Sigma, V and psi (or reduce dt)")
    lam = est.lam
    log_xi = float(res["log_xi"][i])
    rel = float(res["rel_se"][i])
    xi = float(np.exp(log_xi))
    ess = float(res["ess"][i])
    warnings = []
    degenerate = ess < DEGENERATE_ESS
    if degenerate:
        warnings.append(f"degenerate weights: effective sample size {ess:.1f} of {est.samples}; "
                        "a handful of paths carry all the weight, so u, v and their standard errors are unreliable "
                        "(use more samples or importance sampling)")
    vals = [log_xi, rel, ess]
    if not np.all(np.isfinite(vals)):
        raise FloatingPointError(f"non-finite estimate (log xi={log_xi}, rel. stderr={rel}, ESS={ess})")
    return Solution(
        x=np.asarray(x, float), t=float(t),
        u=np.asarray(res["u"][i], float), v=np.asarray(res["v"][i], float),
        xi=xi, log_xi=log_xi, value=-lam * log_xi,
        xi_stderr=xi * rel, value_stderr=lam * rel,
        u_stderr=np.asarray(res["u_se"][i], float), v_stderr=np.asarray(res["v_se"][i], float),
        ess=ess, samples=est.samples, exit_fraction=float(res["exit_fraction"][i]), lam=lam,
        noise_mean=np.asarray(res["m"][i], float), degenerate=degenerate, warnings=warnings)


def solve(game: Game, x, t: float | None = None, samples: int = 10_000, seed: int = 0, *,
          bridge: bool = True, dtype: str = "float32", compaction: bool = True,
          proposal=None) -> Solution:
    """Estimate ξ, J, u*, v* at ``(x, t)`` from ``samples`` uncontrolled paths.

    Parameters
    ----------
    game: the :class:`~saddlepath.Game`; its λ is computed (and Assumption 1 checked) first.
    x: state of shape ``(n,)`` strictly inside the safe set.
    t: time on the grid ``t0 + k dt`` with ``t0 <= t < T``; ``None`` means ``t0``.
    samples: number of sample paths.
    seed: the same seed gives the same result on the same machine (for any device count).
    bridge: Brownian-bridge exit correction (``False`` reproduces the paper's grid check).
    dtype: ``"float32"`` (default) or ``"float64"``.
    proposal: importance-sampling proposal (see :mod:`saddlepath.importance`), or ``None``.
    """
    if int(samples) < 2:
        raise ValueError(f"samples must be at least 2, got {samples}")
    x = check_state(game, x)
    k0 = time_index(game, t)
    opts = EngineOptions(bridge=bool(bridge), dtype=dtype, compaction=bool(compaction))
    key = sprandom.derive_key(seed, 0x501)
    if proposal is not None:
        from .importance import solve_with_proposal

        return solve_with_proposal(game, x, k0, int(samples), opts, key, proposal)
    est = get_estimator(game, 1, int(samples), opts)
    t_start = time.perf_counter()
    res = est(jnp.asarray(x[None]), k0, jnp.zeros(1, jnp.uint32), jnp.ones(1, bool), key)
    res = jax.device_get(res)
    sol = solution_from(res, 0, game, est, x, game.t0 + k0 * game.dt)
    sol.seconds = time.perf_counter() - t_start
    return sol
