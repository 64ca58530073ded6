"""Batched minimum-action planning: :mod:`saddlepath.action` compiled once for many runs.

A closed loop re-plans many runs from their current states ``(x_r, k_r)``.  :func:`plan_batch`
does what :func:`~saddlepath.action.minimum_action` followed by
:func:`~saddlepath.action.tracking_gains` does, for ``R`` runs in one compiled call whatever
their start steps:

* the action is written over the **full** horizon with a mask: step ``j`` is active iff
  ``j >= k0_r``; before ``k0_r`` the state is frozen at ``x_r`` and no cost or KL is paid, so one
  :func:`jax.lax.scan` over all ``N`` steps serves every start step;
* each continuation stage runs at most ``iterations`` L-BFGS steps, warm-started from the run's
  previous drift.  The L-BFGS is written here, with a backtracking line search built only of
  ``where`` and ``while_loop``: under :func:`jax.vmap` every ``lax.cond`` becomes a select that
  evaluates both branches, and a batched line search runs as long as its slowest run, so
  :func:`optax.lbfgs` (zoom line search, ``cond`` inside) cost ~30 batched evaluations per step for
  100 runs; here a stopped run stops searching and a step costs one or two;
* the LQR tracking gains along each run's noise-free path come from a masked backward Riccati
  :func:`jax.lax.scan`; instead of raising where the expansion is not convex, a per-run ``ok``
  flag says whether the plan can be used.

Runs are vmapped ``chunk`` at a time and the chunks run in sequence (:func:`jax.lax.map`): on CPU a
batched evaluation costs as much as the single ones, so the default there is one run after another
(:func:`default_chunk`); on an accelerator all runs are vmapped together.  The compiled function is
cached per game (and iteration count and chunk), so a closed loop pays one compilation per batch
size.  Everything is float32, as in :mod:`saddlepath.action`.
"""

from __future__ import annotations

import time
import weakref
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from .action import action_step
from .auto import auto_scales
from .game import Game
from .importance import TrackingProposal

__all__ = ["BatchPlan", "auto_settings", "default_chunk", "plan_batch", "proposal_of"]

#: L-BFGS memory; trials of the backtracking line search per iteration; its Armijo constant
MEMORY, LINESEARCH_STEPS, ARMIJO = 10, 10, 1e-4
EPS32 = float(np.finfo(np.float32).eps)

_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_DISTANCE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


@dataclass(frozen=True)
class BatchPlan:
    """Result of :func:`plan_batch` for ``R`` runs (numpy arrays, absolute step indexing).

    alpha: ``(R, N, k)`` minimum-action noise-channel drift (rows ``< k0_r`` zero).
    gains: ``(R, N, k, n)`` LQR tracking gains (rows ``< k0_r`` zero).
    nominal: ``(R, N, n)`` noise-free drifted path ``x̄_j`` at the start of step ``j`` (rows ``< k0_r``: ``x_r``).
    action: ``(R,)`` ``cost/λ + kl`` at the last stage (barrier excluded), as :attr:`MinimumAction.action`.
    ok: ``(R,)`` whether the run's plan is usable: the Riccati recursion stayed positive definite and
        every output is finite.
    seconds: wall time of the call.
    """

    alpha: np.ndarray
    gains: np.ndarray
    nominal: np.ndarray
    action: np.ndarray
    ok: np.ndarray
    seconds: float


# ------------------------------------------------------------------ the masked action
def _rollout(game: Game, x0, k0, a, width, clearance):
    """Noise-free drifted path over the full horizon, frozen before ``k0``: per-step cost, barrier, states."""
    dt = float(game.dt)
    N = game.steps
    js = jnp.arange(N, dtype=jnp.int32)
    ts = jnp.asarray(game.t0 + dt * np.arange(N), jnp.float32)
    sd = game.safe_set.signed_distance

    def step(carry, inp):
        x, dmin = carry
        j, t, ak = inp
        on = j >= k0
        x1, dmin1, c, b = action_step(game, x, dmin, t, ak, width, clearance)
        zero = jnp.zeros((), c.dtype)
        new = (jnp.where(on, x1, x), jnp.where(on, dmin1, dmin))
        return new, (jnp.where(on, c, zero), jnp.where(on, b, zero), x)

    (xN, dminN), (c, b, xs) = jax.lax.scan(step, (x0, sd(x0)), (js, ts, a))
    qN = jax.nn.sigmoid(dminN / width)
    cost = jnp.sum(c) + qN * game.terminal_cost(xN)
    return cost, jnp.sum(b), xs, xN


def _objective(game: Game, a, x0, k0, width, barrier, clearance):
    """The smoothed action plus the clearance barrier (what is minimised), and ``cost/λ + kl``."""
    on = (jnp.arange(game.steps) >= k0)[:, None]
    a = jnp.where(on, a, 0.0)
    cost, b, _, _ = _rollout(game, x0, k0, a, width, clearance)
    action = cost / float(game.lam) + 0.5 * jnp.sum(a * a) * float(game.dt)
    return action + barrier * b, action


# ------------------------------------------------------------------ the optimiser
def _direction(g, S, Y, rho, newest, gamma):
    """The L-BFGS direction ``−H g`` by the two-loop recursion over the circular memory (unused slots have ρ = 0)."""
    q, coef = g, []
    for i in range(MEMORY):
        idx = (newest - i) % MEMORY
        c = rho[idx] * jnp.vdot(S[idx], q)
        q = q - c * Y[idx]
        coef.append((idx, c))
    r = gamma * q
    for idx, c in reversed(coef):
        r = r + S[idx] * (c - rho[idx] * jnp.vdot(Y[idx], r))
    return -r


def _line_search(vg, a, f, slope, d, skip):
    """Backtracking (safeguarded quadratic interpolation) from the unit step to the Armijo condition.

    Only ``where`` and one ``while_loop``: under ``vmap`` every trial is one batched evaluation, and the
    loop runs while any run is still searching (``skip``: a run that has stopped does not search).  Returns
    the step, the new value and gradient, and success."""
    def cond(c):
        return ~c[3] & ~skip & (c[4] < LINESEARCH_STEPS)

    def body(c):
        t, _, _, _, n = c
        f1, g1 = vg(a + t * d)
        ok = jnp.isfinite(f1) & jnp.all(jnp.isfinite(g1)) & (f1 <= f + ARMIJO * t * slope)
        guess = -slope * t * t / (2 * (f1 - f - slope * t))
        guess = jnp.where(jnp.isfinite(guess), guess, 0.1 * t)
        t_next = jnp.where(ok, t, jnp.clip(guess, 0.1 * t, 0.5 * t))
        return t_next, f1, g1, ok, n + 1

    t, f1, g1, ok, _ = jax.lax.while_loop(cond, body, (jnp.ones((), f.dtype), f, jnp.zeros_like(a), False, 0))
    return t, f1, g1, ok


def _lbfgs(vg, a, iterations: int, scale0: float):
    """At most ``iterations`` L-BFGS steps on ``vg`` (value and gradient of a flat vector) from ``a``.

    The first inverse-Hessian guess is ``scale0`` (``1/Δ``: the inverse curvature of the KL part); pairs
    with ``sᵀy ≤ eps·yᵀy`` are skipped, so the direction stays a descent one.  A failed line search clears
    the memory; a run stops where it fails again from the scaled gradient, i.e. where no step lowers the
    float32 action any more (a small-decrease criterion stops too early: the continuation crosses plateaus)."""
    D = a.shape[0]
    f, g = vg(a)
    zeros = jnp.zeros((MEMORY, D), a.dtype)
    init = (0, a, f, g, zeros, zeros, jnp.zeros(MEMORY, a.dtype), jnp.asarray(MEMORY - 1), jnp.asarray(scale0, a.dtype),
            ~(jnp.isfinite(f) & jnp.all(jnp.isfinite(g))))

    def cond(c):
        return (c[0] < iterations) & ~c[-1]

    def body(c):
        it, a, f, g, S, Y, rho, newest, gamma, stopped = c
        d = _direction(g, S, Y, rho, newest, gamma)
        slope = jnp.vdot(g, d)
        descent = slope < 0
        d = jnp.where(descent, d, -scale0 * g)
        slope = jnp.where(descent, slope, -scale0 * jnp.vdot(g, g))
        t, f1, g1, ok = _line_search(vg, a, f, slope, d, stopped)
        ok = ok & ~stopped
        s, y = t * d, g1 - g
        sy, yy = jnp.vdot(s, y), jnp.vdot(y, y)
        store = ok & (sy > EPS32 * yy) & (yy > 0)
        slot = (newest + 1) % MEMORY
        S = jnp.where(store, S.at[slot].set(s), S)
        Y = jnp.where(store, Y.at[slot].set(y), Y)
        rho = jnp.where(store, rho.at[slot].set(1 / jnp.where(store, sy, 1.0)), rho)
        newest = jnp.where(store, slot, newest)
        gamma = jnp.where(store, sy / jnp.where(store, yy, 1.0), gamma)
        a, f, g = jnp.where(ok, a + s, a), jnp.where(ok, f1, f), jnp.where(ok, g1, g)
        # a failed search restarts from the scaled gradient once (as L-BFGS-B does); a second failure stops
        fresh = jnp.all(rho == 0)
        restart = ~ok & ~fresh & ~stopped
        rho, gamma = jnp.where(restart, 0.0, rho), jnp.where(restart, scale0, gamma)
        return it + 1, a, f, g, S, Y, rho, newest, gamma, stopped | (~ok & fresh)

    return jax.lax.while_loop(cond, body, init)[1]


def _minimise_stage(game: Game, a, x0, k0, width, barrier, clearance, iterations: int):
    """One continuation stage: L-BFGS on the flattened drift, from ``a`` (a fresh memory: the objective changed)."""
    shape = a.shape
    vg = jax.value_and_grad(lambda z: _objective(game, z.reshape(shape), x0, k0, width, barrier, clearance)[0])
    return _lbfgs(vg, a.reshape(-1), iterations, 1.0 / float(game.dt)).reshape(shape)


def _gains(game: Game, xs, xN, a, k0, stiffness):
    """Masked backward Riccati recursion along the path (as :func:`~saddlepath.action.tracking_gains`):
    the gains ``(N, k, n)`` and whether ``S = IΔ + BᵀPB`` stayed positive definite at every active step."""
    N, n, k = game.steps, game.n, game.k
    lam, dt = float(game.lam), float(game.dt)
    ts = jnp.asarray(game.t0 + dt * np.arange(N), jnp.float32)

    def step_map(x, t, u):
        return x + (game.drift(x, t) + game.Sigma_at(x, t) @ u) * dt

    A = jax.vmap(jax.jacfwd(step_map))(xs, ts, a)
    B = jax.vmap(lambda x, t: game.Sigma_at(x, t) * dt)(xs, ts)
    HV = jax.vmap(jax.hessian(game.state_cost))(xs, ts) / lam
    coords = np.zeros(n, np.float32)
    coords[sorted(game.safe_set.coords)] = 1.0
    W = jnp.diag(stiffness * jnp.asarray(coords))
    P0 = jax.hessian(game.terminal_cost)(xN) / lam + W

    def back(P, inp):
        j, Aj, Bj, Hj = inp
        on = j >= k0
        Qj = (0.5 * (Hj + Hj.T) + W) * dt
        S = jnp.eye(k, dtype=P.dtype) * dt + Bj.T @ P @ Bj
        S = 0.5 * (S + S.T)
        pd = jnp.min(jnp.linalg.eigvalsh(S)) > 0
        Kj = jnp.linalg.solve(S, Bj.T @ P @ Aj)
        P1 = Qj + Aj.T @ P @ (Aj - Bj @ Kj)
        P1 = 0.5 * (P1 + P1.T)
        return jnp.where(on, P1, P), (jnp.where(on, Kj, 0.0), on & ~pd)

    _, (K, bad) = jax.lax.scan(back, P0, (jnp.arange(N), A, B, HV), reverse=True)
    return K, ~jnp.any(bad)


def _plan_one(game: Game, iterations: int, x0, k0, a0, widths, barriers, clearance, stiffness):
    """One run: the continuation over the stages, then the path, the action and the gains."""
    on = (jnp.arange(game.steps) >= k0)[:, None]
    a0 = jnp.where(on, a0, 0.0)

    def stage(a, hb):
        h, beta = hb
        return _minimise_stage(game, a, x0, k0, h, beta, clearance, iterations), None

    a, _ = jax.lax.scan(stage, a0, (widths, barriers))
    a = jnp.where(on, a, 0.0)
    _, action = _objective(game, a, x0, k0, widths[-1], barriers[-1], clearance)
    _, _, xs, xN = _rollout(game, x0, k0, a, widths[-1], clearance)
    K, pd = _gains(game, xs, xN, a, k0, stiffness)
    finite = jnp.isfinite(action) & jnp.all(jnp.isfinite(a)) & jnp.all(jnp.isfinite(K)) & jnp.all(jnp.isfinite(xs))
    return a, K, xs, action, pd & finite


def _distance(game: Game):
    """The safe set's signed distance of a batch of states, jitted once per game (a closed loop
    checks its re-planned states at every checkpoint)."""
    if game not in _DISTANCE:
        _DISTANCE[game] = jax.jit(jax.vmap(game.safe_set.signed_distance))
    return _DISTANCE[game]


def _compiled(game: Game, iterations: int, chunk: int):
    """The jitted planner for this game, iteration count and chunk (cached per game): runs are vmapped
    ``chunk`` at a time, the chunks in sequence (:func:`jax.lax.map`; ``chunk=1`` plans one run after another)."""
    float(game.lam)  # a cached property that samples states with numpy: evaluated here, not under the trace
    per_game = _CACHE.setdefault(game, {})
    key = (int(iterations), int(chunk), MEMORY, LINESEARCH_STEPS)
    if key not in per_game:
        one = lambda args: _plan_one(game, int(iterations), *args)
        batch = None if chunk == 1 else int(chunk)
        per_game[key] = jax.jit(lambda *args: jax.lax.map(one, args, batch_size=batch))
    return per_game[key]


def default_chunk(runs: int) -> int:
    """How many runs :func:`plan_batch` vmaps together by default: one on CPU, all of them on an accelerator.

    On CPU a batched evaluation of the action costs as much as the runs' evaluations one by one, while the
    vmapped optimiser loops run until the slowest run stops, so a sequence of single runs is fastest."""
    return 1 if jax.default_backend() == "cpu" else int(runs)


# ------------------------------------------------------------------ inputs
def _array(name: str, value, shape: tuple, dtype=np.float64) -> np.ndarray:
    """``value`` as a numpy array of exactly ``shape`` (``None`` entries free), finite, or a ValueError naming it."""
    arr = np.asarray(value, dtype)
    if arr.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, arr.shape)):
        want = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} has non-finite entries")
    return arr


def _inputs(game: Game, x, k0, alpha0, widths, barriers, clearance, stiffness) -> tuple:
    """Checked numpy inputs (shapes, ranges, states inside the safe set)."""
    N, n, k = game.steps, game.n, game.k
    x = np.asarray(x, float)
    if x.ndim != 2 or x.shape[1] != n or x.shape[0] < 1:
        raise ValueError(f"x must have shape (R, n) = (R, {n}) with R >= 1, got {x.shape}")
    R = x.shape[0]
    x = _array("x", x, (R, n))
    k0_raw = np.asarray(k0)
    if k0_raw.shape != (R,) or not (np.issubdtype(k0_raw.dtype, np.integer) or np.all(k0_raw == np.round(k0_raw))):
        raise ValueError(f"k0 must be {R} integer start steps, shape ({R},), got shape {k0_raw.shape}")
    k0 = k0_raw.astype(np.int64)
    if np.any(k0 < 0) or np.any(k0 >= N):
        raise ValueError(f"k0 must be in [0, {N}), got {k0.tolist()}")
    alpha0 = _array("alpha0", alpha0, (R, N, k))
    widths = _array("widths", widths, (R, None))
    S = widths.shape[1]
    if S < 1 or np.any(widths <= 0):
        raise ValueError(f"widths must be (R, S) positive numbers with S >= 1, got {widths.tolist()}")
    barriers = _array("barriers", barriers, (R, S))
    if np.any(barriers < 0):
        raise ValueError("barriers must be >= 0")
    clearance = _array("clearance", clearance, (R,))
    stiffness = _array("stiffness", stiffness, (R,))
    for name, v in (("clearance", clearance), ("stiffness", stiffness)):
        if np.any(v < 0):
            raise ValueError(f"{name} must be >= 0, got {v.tolist()}")
    d = np.asarray(_distance(game)(jnp.asarray(x, jnp.float32)))
    if not np.all(d > 0):
        raise ValueError(f"x rows {np.flatnonzero(~(d > 0)).tolist()} are not inside the safe set")
    return x, k0, alpha0, widths, barriers, clearance, stiffness


# ------------------------------------------------------------------ API
def plan_batch(game: Game, x, k0, alpha0, widths, barriers, clearance, stiffness, *, iterations: int = 50,
               chunk: int | None = None) -> BatchPlan:
    """Minimum-action drifts and LQR tracking gains for ``R`` runs in one compiled call (see the module notes).

    Parameters
    ----------
    x: ``(R, n)`` the runs' states, inside the safe set; ``k0``: ``(R,)`` their start steps.
    alpha0: ``(R, N, k)`` absolute-indexed warm start (rows ``< k0_r`` ignored).
    widths, barriers: ``(R, S)`` the soft-exit widths and clearance-barrier weights of the ``S``
        continuation stages (as in :func:`~saddlepath.action.minimum_action`).
    clearance, stiffness: ``(R,)`` the barrier's clearance and the tracking stiffness
        (:func:`auto_settings` gives all four from the game's scales).
    iterations: the most L-BFGS iterations per stage (the call compiles once per game, ``R``, ``S``,
        ``iterations`` and ``chunk``).
    chunk: runs optimised together by :func:`jax.vmap` (the rest in sequence); default :func:`default_chunk`.
    """
    t_start = time.perf_counter()
    if int(iterations) < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    if chunk is not None and int(chunk) < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    x, k0, alpha0, widths, barriers, clearance, stiffness = _inputs(game, x, k0, alpha0, widths, barriers,
                                                                    clearance, stiffness)
    R = x.shape[0]
    chunk = min(default_chunk(R) if chunk is None else int(chunk), R)
    f32 = lambda v: jnp.asarray(v, jnp.float32)
    out = _compiled(game, int(iterations), chunk)(f32(x), jnp.asarray(k0, jnp.int32), f32(alpha0), f32(widths),
                                                  f32(barriers), f32(clearance), f32(stiffness))
    alpha, gains, nominal, action, ok = (np.asarray(v) for v in jax.device_get(out))
    nominal = nominal.astype(float)
    before = np.arange(game.steps)[None, :] <= k0[:, None]  # the path starts at x_r: keep its float64 value
    nominal[before] = np.broadcast_to(x[:, None, :], nominal.shape)[before]
    return BatchPlan(alpha=alpha.astype(float), gains=gains.astype(float), nominal=nominal,
                     action=action.astype(float), ok=ok.astype(bool), seconds=time.perf_counter() - t_start)


def proposal_of(plan: BatchPlan, r: int, defensive: float, label: str = "", *, fallback: bool = False) -> TrackingProposal:
    """Run ``r``'s plan as a :class:`~saddlepath.importance.TrackingProposal` (a ValueError where it is not ok)."""
    r = int(r)
    if not 0 <= r < plan.ok.shape[0]:
        raise ValueError(f"r must be in [0, {plan.ok.shape[0]}), got {r}")
    if not plan.ok[r]:
        raise ValueError(f"run {r}'s plan is not usable (indefinite LQR expansion or non-finite values)")
    return TrackingProposal(alpha=plan.alpha[r], gains=plan.gains[r], nominal=plan.nominal[r], defensive=defensive,
                            fallback=bool(fallback), label=label)


def auto_settings(game: Game, x, k0) -> dict:
    """:func:`~saddlepath.auto.auto_scales` per run, stacked into :func:`plan_batch`'s
    ``widths``, ``barriers`` (``(R, 3)``), ``clearance`` and ``stiffness`` (``(R,)``)."""
    x = np.atleast_2d(np.asarray(x, float))
    k0 = np.broadcast_to(np.asarray(k0, int), (x.shape[0],))
    scales = [auto_scales(game, xr, int(kr)) for xr, kr in zip(x, k0)]
    return dict(widths=np.array([s["widths"] for s in scales]), barriers=np.array([s["barriers"] for s in scales]),
                clearance=np.array([s["clearance"] for s in scales]), stiffness=np.array([s["stiffness"] for s in scales]))
