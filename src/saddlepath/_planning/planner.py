"""Batched minimum-action planning: the smoothed action, minimised for many runs in one compiled call.

The weight of a path under the plain law is ``exp(−S/λ)``, and by the Donsker–Varadhan /
Boué–Dupuis variational formula ``−log ξ = min_Q E_Q[S/λ] + KL(Q ‖ P)``, ``KL = E_Q[½∫‖α‖²dt]``
for a noise-channel drift ``α`` (``dx = f dt + Σ(α dt + dw)``).  Replacing the expectation by the
noise-free path of the drifted system gives the *action*

    A(α) = (1/λ) [Σ_j q_j V(x_j, t_j) Δ + η Σ_j (q_{j−1} − q_j) + q_N ψ(x_N)] + ½ Σ_j ‖α_j‖² Δ,

where the exit is smoothed into a soft survival ``q_j = sigmoid(min_{i≤j} d(x_i)/h)`` (``d`` the
safe set's signed distance, ``h`` a width), minimised through a continuation ``h`` large → small,
with a clearance barrier.  Its minimiser is the large-deviation (Laplace) approximation of the
optimally controlled process, the zero-variance proposal.

:func:`plan_batch` does this for ``R`` runs from their own ``(x_r, k_r)`` in one compiled call:

* the action is written over the **full** horizon with a mask: step ``j`` is active iff
  ``j >= k0_r``; before ``k0_r`` the state is frozen at ``x_r`` and no cost or KL is paid, so one
  :func:`jax.lax.scan` over all ``N`` steps serves every start step;
* each continuation stage runs at most ``iterations`` steps of the one L-BFGS
  (:mod:`saddlepath._planning.lbfgs`), warm-started from the run's previous drift;
* the LQR tracking gains along each run's noise-free path come from the one masked Riccati
  recursion (:mod:`saddlepath._planning.riccati`); instead of raising where the expansion is not
  convex, a per-run ``ok`` flag says whether the plan can be used.

Runs are vmapped ``chunk`` at a time and the chunks run in sequence (:func:`jax.lax.map`): on CPU a
batched evaluation costs as much as the single ones, so the default there is one run after another
(:func:`default_chunk`); on an accelerator all runs are vmapped together.  The compiled function is
cached per game *structure* (its numbers, ``η``, ``λ`` and a constant ``Σ``, are inputs), iteration
count and chunk.  Everything is float32.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from .._cache import LRU, signed_distance_batch
from ..game import Game, GameParameters, GameStructure
from ..importance import TrackingProposal
from .lbfgs import LINESEARCH_STEPS, MEMORY, lbfgs
from .riccati import tracking_gains_scan

__all__ = ["BatchPlan", "action_step", "default_chunk", "plan_batch", "proposal_of"]


@dataclass(frozen=True)
class BatchPlan:
    """Result of :func:`plan_batch` for ``R`` runs (numpy arrays, absolute step indexing).

    alpha: ``(R, N, k)`` minimum-action noise-channel drift (rows ``< k0_r`` zero).
    gains: ``(R, N, k, n)`` LQR tracking gains (rows ``< k0_r`` zero).
    nominal: ``(R, N, n)`` noise-free drifted path ``x̄_j`` at the start of step ``j`` (rows ``< k0_r``: ``x_r``).
    end: ``(R, n)`` the path's state at ``T``.
    action: ``(R,)`` ``cost + kl`` at the last stage (barrier excluded): ``cost`` is ``E[S]/λ`` under the
        soft survival, ``kl`` the control part ``½Σ‖α‖²Δ``; ``barrier`` the clearance penalty on top.
    survival: ``(R,)`` the soft survival ``q_N`` of the noise-free path at ``T``.
    iterations: ``(R,)`` L-BFGS iterations over all stages; ``converged``: the last stage stopped
        before its iteration limit.
    ok: ``(R,)`` whether the run's plan is usable: the Riccati recursion stayed positive definite and
        every output is finite.
    seconds: wall time of the call.
    """

    alpha: np.ndarray
    gains: np.ndarray
    nominal: np.ndarray
    end: np.ndarray
    action: np.ndarray
    cost: np.ndarray
    kl: np.ndarray
    barrier: np.ndarray
    survival: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    ok: np.ndarray
    seconds: float


# ------------------------------------------------------------------ the masked action
def action_step(structure: GameStructure, p: GameParameters, x, dmin, t, a, width, clearance):
    """One step of the smoothed action along the drifted path: the next state, the running minimum
    of the signed distance, the step's soft-survival cost ``q V Δ + (q − q') η`` and its clearance
    barrier (the squared soft violation of the clearance, which does not saturate inside the walls)."""
    dt = float(structure.dt)
    v = structure.state_cost(x, t)
    x1 = x + (structure.drift(x, t) + structure.sigma(x, t, p) @ a) * dt
    d1 = structure.safe_set.signed_distance(x1)
    dmin1 = jnp.minimum(dmin, d1)
    q, q1 = jax.nn.sigmoid(dmin / width), jax.nn.sigmoid(dmin1 / width)
    c = q * v * dt + (q - q1) * p.eta.astype(jnp.float32)
    b = (width * jax.nn.softplus((clearance - d1) / width)) ** 2 * dt
    return x1, dmin1, c, b


def _rollout(structure: GameStructure, p: GameParameters, x0, k0, a, width, clearance):
    """Noise-free drifted path over the full horizon, frozen before ``k0``: cost, barrier, states, end,
    soft survival at ``T``."""
    dt = float(structure.dt)
    N = structure.steps
    js = jnp.arange(N, dtype=jnp.int32)
    ts = jnp.asarray(structure.t0 + dt * np.arange(N), jnp.float32)
    sd = structure.safe_set.signed_distance

    def step(carry, inp):
        x, dmin = carry
        j, t, ak = inp
        on = j >= k0
        x1, dmin1, c, b = action_step(structure, p, x, dmin, t, ak, width, clearance)
        zero = jnp.zeros((), c.dtype)
        new = (jnp.where(on, x1, x), jnp.where(on, dmin1, dmin))
        return new, (jnp.where(on, c, zero), jnp.where(on, b, zero), x)

    (xN, dminN), (c, b, xs) = jax.lax.scan(step, (x0, sd(x0)), (js, ts, a))
    qN = jax.nn.sigmoid(dminN / width)
    cost = jnp.sum(c) + qN * structure.terminal_cost(xN)
    return cost, jnp.sum(b), xs, xN, qN


def _objective(structure: GameStructure, p: GameParameters, a, x0, k0, width, barrier, clearance):
    """The smoothed action plus the clearance barrier (what is minimised), and ``(cost/λ, kl, barrier term)``."""
    on = (jnp.arange(structure.steps) >= k0)[:, None]
    a = jnp.where(on, a, 0.0)
    cost, b, _, _, _ = _rollout(structure, p, x0, k0, a, width, clearance)
    cost = cost / p.lam.astype(jnp.float32)
    kl = 0.5 * jnp.sum(a * a) * float(structure.dt)
    return cost + kl + barrier * b, (cost, kl, barrier * b)


def _minimise_stage(structure, p, a, x0, k0, width, barrier, clearance, iterations: int, gtol: float):
    """One continuation stage: L-BFGS on the flattened drift, from ``a`` (a fresh memory: the objective changed)."""
    shape = a.shape
    vg = jax.value_and_grad(lambda z: _objective(structure, p, z.reshape(shape), x0, k0, width, barrier, clearance)[0])
    z, its, converged = lbfgs(vg, a.reshape(-1), iterations, 1.0 / float(structure.dt), gtol)
    return z.reshape(shape), its, converged


def _plan_one(structure: GameStructure, iterations: int, gtol: float, p, x0, k0, a0, widths, barriers, clearance,
              stiffness):
    """One run: the continuation over the stages, then the path, the action and the gains."""
    on = (jnp.arange(structure.steps) >= k0)[:, None]
    a0 = jnp.where(on, a0, 0.0)

    def stage(carry, hb):
        a, its, _ = carry
        h, beta = hb
        a, n, converged = _minimise_stage(structure, p, a, x0, k0, h, beta, clearance, iterations, gtol)
        return (a, its + n, converged), None

    (a, its, converged), _ = jax.lax.scan(stage, (a0, jnp.int32(0), jnp.bool_(False)), (widths, barriers))
    a = jnp.where(on, a, 0.0)
    _, (cost, kl, pen) = _objective(structure, p, a, x0, k0, widths[-1], barriers[-1], clearance)
    _, _, xs, xN, qN = _rollout(structure, p, x0, k0, a, widths[-1], clearance)
    K, pd = tracking_gains_scan(structure, p, xs, xN, a, k0, stiffness)
    action = cost + kl
    finite = jnp.isfinite(action) & jnp.all(jnp.isfinite(a)) & jnp.all(jnp.isfinite(K)) & jnp.all(jnp.isfinite(xs))
    return dict(alpha=a, gains=K, nominal=xs, end=xN, action=action, cost=cost, kl=kl, barrier=pen, survival=qN,
                iterations=its, converged=converged, ok=pd & finite)


#: the planners by game structure and settings (bounded)
_PLANNERS = LRU("planners", 6)


def _distance(structure: GameStructure):
    """The safe set's signed distance of a batch of states (a closed loop checks its re-planned states at
    every checkpoint): :func:`saddlepath._cache.signed_distance_batch`."""
    return signed_distance_batch(structure.safe_set)


def _compiled(structure: GameStructure, iterations: int, chunk: int, gtol: float = 0.0):
    """The jitted planner for this structure, iteration count, chunk and gradient tolerance: runs are
    vmapped ``chunk`` at a time, the chunks in sequence (:func:`jax.lax.map`; ``chunk=1`` plans one run
    after another); the game's numbers are its first input."""
    def build():
        def planner(p, *args):
            one = lambda a: _plan_one(structure, int(iterations), float(gtol), p, *a)  # noqa: E731
            return jax.lax.map(one, args, batch_size=None if chunk == 1 else int(chunk))

        return jax.jit(planner)

    return _PLANNERS.get((structure, int(iterations), int(chunk), float(gtol), MEMORY, LINESEARCH_STEPS), build)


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
    d = np.asarray(_distance(game.structure)(jnp.asarray(x, jnp.float32)))
    if not np.all(d > 0):
        raise ValueError(f"x rows {np.flatnonzero(~(d > 0)).tolist()} are not inside the safe set")
    return x, k0, alpha0, widths, barriers, clearance, stiffness


# ------------------------------------------------------------------ API
def plan_batch(game: Game, x, k0, alpha0, widths, barriers, clearance, stiffness, *, iterations: int = 50,
               chunk: int | None = None, gtol: float = 0.0) -> BatchPlan:
    """Minimum-action drifts and LQR tracking gains for ``R`` runs in one compiled call (see the module notes).

    Parameters
    ----------
    x: ``(R, n)`` the runs' states, inside the safe set; ``k0``: ``(R,)`` their start steps.
    alpha0: ``(R, N, k)`` absolute-indexed warm start (rows ``< k0_r`` ignored).
    widths, barriers: ``(R, S)`` the soft-exit widths and clearance-barrier weights of the ``S``
        continuation stages.
    clearance, stiffness: ``(R,)`` the barrier's clearance and the tracking stiffness
        (:func:`saddlepath._planning.auto.auto_settings` gives all four from the game's scales).
    iterations: the most L-BFGS iterations per stage (the call compiles once per game structure, ``R``,
        ``S``, ``iterations``, ``chunk`` and ``gtol``).
    chunk: runs optimised together by :func:`jax.vmap` (the rest in sequence); default :func:`default_chunk`.
    gtol: a stage also stops where the largest gradient entry is at most this (0: only where no step
        lowers the float32 action any more).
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
    f32 = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    params = jax.tree.map(f32, game.parameters())
    out = _compiled(game.structure, int(iterations), chunk, float(gtol))(
        params, f32(x), jnp.asarray(k0, jnp.int32), f32(alpha0), f32(widths), f32(barriers), f32(clearance),
        f32(stiffness))
    out = {name: np.asarray(v) for name, v in jax.device_get(out).items()}
    nominal = out["nominal"].astype(float)
    before = np.arange(game.steps)[None, :] <= k0[:, None]  # the path starts at x_r: keep its float64 value
    nominal[before] = np.broadcast_to(x[:, None, :], nominal.shape)[before]
    floats = {name: out[name].astype(float) for name in ("alpha", "gains", "end", "action", "cost", "kl", "barrier",
                                                          "survival")}
    return BatchPlan(nominal=nominal, iterations=out["iterations"].astype(int), converged=out["converged"].astype(bool),
                     ok=out["ok"].astype(bool), seconds=time.perf_counter() - t_start, **floats)


def proposal_of(plan: BatchPlan, r: int, defensive: float, label: str = "", *, fallback: bool = False) -> TrackingProposal:
    """Run ``r``'s plan as a :class:`~saddlepath.importance.TrackingProposal` (a ValueError where it is not ok)."""
    r = int(r)
    if not 0 <= r < plan.ok.shape[0]:
        raise ValueError(f"r must be in [0, {plan.ok.shape[0]}), got {r}")
    if not plan.ok[r]:
        raise ValueError(f"run {r}'s plan is not usable (indefinite LQR expansion or non-finite values)")
    return TrackingProposal(alpha=plan.alpha[r], gains=plan.gains[r], nominal=plan.nominal[r], defensive=defensive,
                            fallback=bool(fallback), label=label)
