"""What an iteration is built on: λ and ``D``, the time levels, and the states the value is fitted at.

**λ.**  In the noise's metric the control authority ``M`` has the eigenvalues ``μ`` of
``A^{+½} M A^{+½}`` on the range of ``A = ΣΣᵀ`` (Assumption 1 holds exactly when they all equal one
``1/λ > 0`` and ``M`` vanishes off that range).  The default is ``1/λ = max_i |μ_i|``: then
``D = M − A/λ ≤ 0`` on the noise's range, so Picard's augmented cost ``V − ½qᵀDq ≥ V`` is bounded
below and its weights ``exp(−S/λ)`` bounded above; ``D = 0`` and one path integral is exact wherever
Assumption 1 holds; and the exponential weighting is as strong as the strongest control authority.
Where the adversary dominates every noise direction (all ``μ < 0``, no ``λ > 0`` fits at all) a
larger λ would make ``‖D‖`` smaller, but ``1/λ → 0`` makes the weights uniform (in float32 ``J = −λ log ξ``
loses ``λ·10⁻⁶`` to rounding) and the gradient's first-step estimate vanish with them.  ``lam=``
overrides the rule.

**Regression paths.**  :func:`regression_paths` compiles the simulator an iteration samples: the
augmented game's paths from the start state over the whole horizon, with each path's state, whether
it is alive and its cost so far recorded at the time levels (:func:`level_steps`), so that one batch
gives a regression sample at every level it reaches.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from .._cache import LRU
from ..game import Game, GameStructure

__all__ = ["Linearization", "linearization", "level_steps", "regression_paths", "regression_traces", "box_of"]

#: compiled regression simulators by augmented structure, path count, dtype and exit rule (bounded)
_SIMULATORS = LRU("iterative regression paths", 8)


@dataclass(frozen=True)
class Linearization:
    """``M = A/λ + D`` for a game with constant ``Σ``, ``G_u``, ``G_v`` (host, float64), and the matrices
    the saddle point needs (see :class:`~saddlepath._iterative.augmentation.ValueAugmentation`)."""

    lam: float
    rule: str  #: how λ was chosen
    mu: np.ndarray  #: eigenvalues of M in the noise's metric
    A: np.ndarray
    M: np.ndarray
    D: np.ndarray
    constants: dict  #: the table's constant entries ``D``, ``W_u``, ``W_v``, ``N_u``, ``N_v``

    @property
    def exact(self) -> bool:
        """``D = 0``: the game satisfies Assumption 1 with this λ (one path integral is exact)."""
        return bool(np.max(np.abs(self.D)) <= 1e-10 * max(np.max(np.abs(self.M)), 1e-300))


def linearization(game: Game, lam: float | None = None) -> Linearization:
    """λ (given, or the rule of the module notes) and ``D = M − ΣΣᵀ/λ`` of ``game``."""
    s = game.structure
    if not (s.Sigma.constant and s.G_u.constant and s.G_v.constant):
        raise NotImplementedError("method='iterative' needs constant Sigma, G_u and G_v (state-dependent matrices "
                                  "would need D(x, t) in the kernels)")
    p = game.parameters(lam=False)
    Sigma, G_u = np.asarray(p.Sigma, float), np.asarray(p.G_u, float)
    A = Sigma @ Sigma.T
    M = G_u @ p.R_u_inv @ G_u.T
    if game.l:
        G_v = np.asarray(p.G_v, float)
        M = M - G_v @ p.R_v_inv @ G_v.T
    w, U = np.linalg.eigh(A)
    keep = w > 1e-12 * max(w.max(), 1e-300)
    if not keep.any():
        raise ValueError("the game has no noise: there is nothing to sample")
    half = U[:, keep] / np.sqrt(w[keep])
    mu = np.linalg.eigvalsh(half.T @ M @ half)
    if lam is None:
        top = float(np.max(np.abs(mu)))
        if top <= 0:
            raise ValueError("no control acts where the noise does (M = 0 on the noise's range): pass lam=")
        lam = 1.0 / top
        rule = ("1/lambda = max|mu| = mu_max: D <= 0 on the noise's range, 0 along mu_max" if mu.max() >= top * (1 - 1e-9)
                else "1/lambda = max|mu| (the adversary dominates the strongest noise direction): D < 0 on the noise's range")
    else:
        lam = float(lam)
        if not (np.isfinite(lam) and lam > 0):
            raise ValueError(f"lam must be a finite positive number, got {lam}")
        rule = "given"
    D = M - A / lam
    A_pinv = np.linalg.pinv(A)
    P_null = np.eye(game.n) - A @ A_pinv
    consts = dict(D=D, W_u=lam * p.R_u_inv @ G_u.T @ A_pinv @ Sigma, N_u=-p.R_u_inv @ G_u.T @ P_null,
                  W_v=np.zeros((0, game.k)), N_v=np.zeros((0, game.n)))
    if game.l:
        consts.update(W_v=-lam * p.R_v_inv @ G_v.T @ A_pinv @ Sigma, N_v=p.R_v_inv @ G_v.T @ P_null)
    return Linearization(lam=float(lam), rule=rule, mu=mu, A=A, M=M, D=D, constants=consts)


def level_steps(k0: int, steps: int, levels: int, grading: float) -> np.ndarray:
    """The grid steps of the time levels from ``k0``, graded towards ``T`` (where the value's boundary
    layer is thinnest): ``t_a = t_k0 + (T − t_k0)(1 − (1 − a/L)^grading)``, distinct, below ``steps``."""
    frac = 1.0 - (1.0 - np.arange(levels) / levels) ** float(grading)
    ks = np.unique(np.clip(k0 + np.round(frac * (steps - k0)).astype(int), k0, steps - 1))
    return ks


def box_of(X: np.ndarray, alive: np.ndarray, widen: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """The centre and inverse half widths of the box around the alive states ``X[alive]`` (any leading
    axes), widened by ``widen``; a coordinate that never moves gets a half width of 1."""
    pts = X[alive]
    if not pts.size:
        return np.zeros(X.shape[-1]), np.ones(X.shape[-1])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    half = 0.5 * (hi - lo) * (1 + widen)
    half = np.where(half > 1e-9 * np.maximum(1.0, np.abs(hi)), half, 1.0)
    return 0.5 * (lo + hi), 1.0 / half


def regression_paths(structure: GameStructure, count: int, dtype, bridge: bool, heun: bool = True) -> callable:
    """The compiled simulator of ``count`` sample paths of an augmented structure (constant ``Σ``) for the
    regression: ``fn(x0 (n,), k0, table (N, width), sigma (n, k), key, level_of_step (N,) int32) ->
    (X (L, count, n), alive (L, count), cost_before (L, count), cost (count))``: each path's state,
    whether it is still inside, and its cost so far, at the steps ``j`` with ``level_of_step[j] = a ≥ 0``
    (``L = max + 1`` levels), and its whole cost ``S`` (the exit cost ``η`` or ``ψ`` at ``T`` included).
    Steps of ``dx = (f + df) dt + Σ dw`` by stochastic Heun (for ``f + df`` with ``heun``, the engine's
    default scheme; else Euler for ``f`` and Heun for ``df``) from ``k0`` with the running cost ``V + dV``
    (the table's augmentation) and the engine's exit rule (the Brownian-bridge test with ``bridge``)."""
    key = (structure, int(count), str(np.dtype(dtype)), bool(bridge), bool(heun))
    return _SIMULATORS.get(key, lambda: _build_regression(structure, int(count), dtype, bool(bridge), bool(heun)))


def regression_traces() -> int:
    """How many times a regression simulator has been traced (compiled) in this process."""
    return _TRACES["count"]


_TRACES = {"count": 0}


def _build_regression(structure: GameStructure, count: int, dtype, bridge: bool, heun: bool):
    aug, N, dt = structure.augment, structure.steps, float(structure.dt)
    t0, sqrt_dt = float(structure.t0), float(np.sqrt(dt))
    distance = jax.vmap(jax.value_and_grad(structure.safe_set.signed_distance))
    terms = jax.vmap(aug.terms, in_axes=(0, None, None))
    drift = jax.vmap(structure.f, in_axes=(0, None))
    V = jax.vmap(structure.V, in_axes=(0, None))

    def run(x0, k0, table, sigma, eta, key, level_of_step):
        _TRACES["count"] += 1
        L = level_of_step.shape[0]  # (at most N levels; unused slots stay zero)
        sigma = sigma.astype(dtype)
        x = jnp.broadcast_to(x0.astype(dtype), (count, x0.shape[0]))
        d0, g0 = distance(x)

        def body(carry, j):
            x, alive, cost, d, grad, rec = carry
            lvl = level_of_step[j]
            at = jnp.maximum(lvl, 0)
            take = lambda old, new: old.at[at].set(jnp.where(lvl >= 0, new, old[at]))  # noqa: E731
            rec = (take(rec[0], x), take(rec[1], alive), take(rec[2], cost))
            t = jnp.asarray(t0, dtype) + j.astype(dtype) * jnp.asarray(dt, dtype)
            row = table[j].astype(dtype)
            dV, df = terms(x, t, row)
            kj = jax.random.fold_in(key, j)
            eps = jax.random.normal(kj, (count, structure.k), dtype)
            f0 = drift(x, t)
            nxt = x + (f0 + df) * dt + eps @ sigma.T * sqrt_dt
            # the stochastic Heun step (as the engine's _PathKernel.heun_correction)
            _, df_end = terms(nxt, t + dt, table[jnp.minimum(j + 1, N - 1)].astype(dtype))
            if heun:
                df_end, df = df_end + drift(nxt, t + dt), df + f0
            nxt = nxt + 0.5 * (df_end - df) * dt
            move = alive & (j >= k0)
            cost = cost + jnp.where(move, (V(x, t) + dV) * dt, 0.0)
            d1, g1 = distance(nxt)
            out = ~(d1 > 0)
            if bridge:
                sd = jnp.sum((grad @ sigma) ** 2, axis=-1)
                gap = jnp.maximum(d, 0) * jnp.maximum(d1, 0)
                cross = jnp.where(sd > 0, jnp.exp(-2.0 * gap / jnp.maximum(sd * dt, 1e-30)), 0.0)
                out = out | (jax.random.uniform(jax.random.fold_in(kj, 1), (count,), dtype) < cross)
            x = jnp.where(move[:, None], nxt, x)
            d, grad = jnp.where(move, d1, d), jnp.where(move[:, None], g1, grad)
            return (x, alive & ~(move & out), cost, d, grad, rec), None

        rec0 = (jnp.zeros((L, count, x0.shape[0]), dtype), jnp.zeros((L, count), bool), jnp.zeros((L, count), dtype))
        alive0 = d0 > 0
        carry = (x, alive0, jnp.zeros(count, dtype), d0, jnp.nan_to_num(g0), rec0)
        (x, alive, cost, _, _, rec), _ = jax.lax.scan(body, carry, jnp.arange(N))
        terminal = jnp.where(alive, jax.vmap(structure.psi)(x), eta.astype(dtype))
        # a path that starts outside counts as exited at once
        return rec[0], rec[1] & alive0[None], rec[2], cost + terminal

    return jax.jit(run)
