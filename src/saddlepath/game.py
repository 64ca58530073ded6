"""The game: a controlled SDE, a safe set and the risk-minimizing cost.

    dx = f(x,t) dt + G_u(x,t) u dt + G_v(x,t) v dt + Σ(x,t) dw,      x ∈ safe set
    C  = E[ φ(x(t_f)) + ∫ (V + ½ uᵀR_u u − ½ vᵀR_v v) dt ],  φ = η on exit, ψ at T

:class:`Game` holds the specification, checks shapes when it is built and, in
:attr:`Game.lam`, the linearization condition of Assumption 1 (SPEC §2)

    Σ Σᵀ = λ (G_u R_u⁻¹ G_uᵀ − G_v R_v⁻¹ G_vᵀ)   for all (x, t),

returning the constant ``λ > 0`` or raising :class:`LinearizationError` with the
reason it does not exist.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .sets import SafeSet

__all__ = ["Game", "LinearizationError"]

ArrayOrFn = Any  # a constant array, or a callable (x, t) -> array written with jax.numpy


class LinearizationError(ValueError):
    """Assumption 1 fails: no constant λ > 0 links the noise to the control costs."""


def _as_fn(value, name: str) -> tuple[Callable, np.ndarray | None]:
    """Normalise a constant-or-callable field to ``fn(x, t)`` (and the constant, if any)."""
    if callable(value):
        return value, None
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2:
        raise ValueError(f"{name} must be a 2-D array or a callable (x, t) -> array, got shape {arr.shape}")

    def const(x, t=None):
        return jnp.asarray(arr, x.dtype)

    return const, arr


def _matrix(value, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = arr * np.eye(1)
    if arr.ndim != 2 or arr.shape[0] != arr.shape[1]:
        raise ValueError(f"{name} must be a square matrix, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} has non-finite entries")
    if not np.allclose(arr, arr.T, rtol=1e-10, atol=1e-12):
        raise ValueError(f"{name} must be symmetric")
    ev = np.linalg.eigvalsh(arr)
    if ev.min() <= 0:
        raise ValueError(f"{name} must be positive definite; its smallest eigenvalue is {ev.min():.3g}")
    return arr


@dataclass(frozen=True, eq=False, kw_only=True)
class Game:
    """A risk-minimizing two-player zero-sum stochastic differential game.

    Callables are written for **one** state ``x`` of shape ``(n,)`` with
    ``jax.numpy``; the library vectorizes them.  Matrix fields may be constant
    arrays instead.  ``R_u``/``R_v`` are constant positive definite matrices (a
    scalar means that multiple of the identity).

    Parameters
    ----------
    safe_set: the open safe set (:mod:`saddlepath.sets`); leaving it costs ``eta``.
    G_u: agent input matrix ``(n, m)``.
    Sigma: noise matrix ``(n, k)``.
    R_u: agent control cost ``(m, m)``.
    eta: failure penalty ``η > 0``.
    T, dt: final time and Euler–Maruyama step; ``dt`` must divide ``T − t0``.
    f: drift ``(n,)``; ``None`` means zero drift.
    G_v, R_v: adversary input matrix ``(n, l)`` and cost ``(l, l)``; ``None``
        means a single-agent problem.
    V: running state cost ``V(x, t)``; ``psi``: terminal cost ``ψ(x)`` at ``T``.
    t0: initial time.
    state_dim: ``n``; needed only when ``G_u``, ``G_v`` and ``Sigma`` are all callables.
    name: a label used in results.
    """

    safe_set: SafeSet
    G_u: ArrayOrFn
    Sigma: ArrayOrFn
    R_u: Any
    eta: float
    T: float
    dt: float
    f: Callable | None = None
    G_v: ArrayOrFn | None = None
    R_v: Any | None = None
    V: Callable | None = None
    psi: Callable | None = None
    t0: float = 0.0
    state_dim: int | None = None
    name: str = "game"
    params: dict = field(default_factory=dict)

    # ------------------------------------------------------------------ build
    def __post_init__(self):
        set_ = object.__setattr__
        if not isinstance(self.safe_set, SafeSet):
            raise TypeError(f"safe_set must be a saddlepath.sets.SafeSet, got {type(self.safe_set).__name__}")
        eta = float(self.eta)
        if not (np.isfinite(eta) and eta > 0):
            raise ValueError(f"eta must be a finite positive number, got {self.eta}")
        t0, T, dt = float(self.t0), float(self.T), float(self.dt)
        if not (np.isfinite(t0) and np.isfinite(T) and T > t0):
            raise ValueError(f"need a finite horizon with T > t0, got t0={t0}, T={T}")
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be positive, got {dt}")
        steps = round((T - t0) / dt)
        if steps < 1 or abs(steps * dt - (T - t0)) > 1e-9 * max(1.0, T - t0):
            raise ValueError(f"dt={dt} does not divide the horizon T - t0 = {T - t0}")
        set_(self, "_steps", int(steps))

        R_u = _matrix(self.R_u, "R_u")
        has_adv = self.G_v is not None
        if has_adv != (self.R_v is not None):
            raise ValueError("G_v and R_v must be given together (or both left out for a single-agent problem)")
        R_v = _matrix(self.R_v, "R_v") if has_adv else np.zeros((0, 0))
        set_(self, "_R_u", R_u)
        set_(self, "_R_v", R_v)

        Gu, Gu_c = _as_fn(self.G_u, "G_u")
        Sg, Sg_c = _as_fn(self.Sigma, "Sigma")
        if has_adv:
            Gv, Gv_c = _as_fn(self.G_v, "G_v")
        else:
            Gv, Gv_c = None, None
        n = self.state_dim
        for c in (Gu_c, Gv_c, Sg_c):
            if c is not None:
                if n is not None and c.shape[0] != n:
                    raise ValueError(f"constant matrices disagree on the state dimension: {c.shape[0]} vs {n}")
                n = c.shape[0]
        if n is None:
            raise ValueError("cannot infer the state dimension: pass state_dim= when G_u, G_v and Sigma are all callables")
        n = int(n)
        m, l = R_u.shape[0], R_v.shape[0]
        if not self.safe_set.coords <= set(range(n)):
            raise ValueError(f"safe_set uses coordinates {sorted(self.safe_set.coords)} but the state has dimension {n}")

        if Gv is None:
            def Gv(x, t):
                return jnp.zeros((x.shape[0], 0), x.dtype)
        f = self.f if self.f is not None else (lambda x, t: jnp.zeros_like(x))
        V = self.V if self.V is not None else (lambda x, t: jnp.zeros((), x.dtype))
        psi = self.psi if self.psi is not None else (lambda x: jnp.zeros((), x.dtype))
        set_(self, "_fns", dict(f=f, G_u=Gu, G_v=Gv, Sigma=Sg, V=V, psi=psi))
        set_(self, "_Sigma_const", Sg_c)
        set_(self, "_n", n)
        set_(self, "_m", m)
        set_(self, "_l", l)

        # shapes and finiteness at a state of the safe set
        x = self.sample_states(1, seed=0)[0]
        k = None
        expected = dict(f=(n,), G_u=(n, m), G_v=(n, l), Sigma=(n, None), V=(), psi=())
        for key, shape in expected.items():
            fn = self._fns[key]
            try:
                out = fn(jnp.asarray(x, jnp.float32)) if key == "psi" else fn(jnp.asarray(x, jnp.float32), jnp.float32(t0))
                out = np.asarray(out)
            except Exception as e:  # noqa: BLE001 - re-raised with context
                raise ValueError(f"evaluating {key}(x, t) at x={x.tolist()} failed: {e}") from e
            if key in ("V", "psi") and out.shape == (1,):
                raise ValueError(f"{key} must return a scalar, got shape (1,)")
            ok = len(out.shape) == len(shape) and all(s is None or s == o for s, o in zip(shape, out.shape))
            if not ok:
                want = "(" + ", ".join("k" if s is None else str(s) for s in shape) + ")"
                raise ValueError(f"{key} returned shape {out.shape}, expected {want} (n={n}, m={m}, l={l})")
            if not np.all(np.isfinite(out)):
                raise ValueError(f"{key} returned non-finite values at x={x.tolist()}, t={t0}")
            if key == "Sigma":
                k = out.shape[1]
        set_(self, "_k", int(k))

    # ----------------------------------------------------------------- shapes
    @property
    def n(self) -> int:
        """State dimension."""
        return self._n

    @property
    def m(self) -> int:
        """Agent control dimension."""
        return self._m

    @property
    def l(self) -> int:  # noqa: E743 - the paper's name
        """Adversary control dimension (0 for a single-agent problem)."""
        return self._l

    @property
    def k(self) -> int:
        """Noise dimension."""
        return self._k

    @property
    def steps(self) -> int:
        """Number of Euler–Maruyama steps from ``t0`` to ``T``."""
        return self._steps

    @property
    def has_adversary(self) -> bool:
        return self._l > 0

    # ------------------------------------------------------------- functions
    def drift(self, x, t):
        return self._fns["f"](x, t)

    def G_u_at(self, x, t):
        return self._fns["G_u"](x, t)

    def G_v_at(self, x, t):
        return self._fns["G_v"](x, t)

    def Sigma_at(self, x, t):
        return self._fns["Sigma"](x, t)

    def state_cost(self, x, t):
        return self._fns["V"](x, t)

    def terminal_cost(self, x):
        return self._fns["psi"](x)

    @property
    def R_u_matrix(self) -> np.ndarray:
        return self._R_u

    @property
    def R_v_matrix(self) -> np.ndarray:
        return self._R_v

    def M_at(self, x, t):
        """``G_u R_u⁻¹ G_uᵀ − G_v R_v⁻¹ G_vᵀ`` at one state."""
        Gu = self.G_u_at(x, t)
        M = Gu @ jnp.asarray(np.linalg.inv(self._R_u), x.dtype) @ Gu.T
        if self.has_adversary:
            Gv = self.G_v_at(x, t)
            M = M - Gv @ jnp.asarray(np.linalg.inv(self._R_v), x.dtype) @ Gv.T
        return M

    def bridge_is_trivial(self) -> bool:
        """True when the boundary's coordinates provably carry no noise.

        Then the Brownian-bridge crossing probability is zero and the plain grid
        check is exact; the engine skips the bridge computation."""
        if self._Sigma_const is None:
            return False
        coords = sorted(self.safe_set.coords)
        return bool(np.all(self._Sigma_const[coords, :] == 0)) if coords else True

    # -------------------------------------------------------------- sampling
    def sample_states(self, count: int, seed: int = 0, scale: float = 1.0) -> np.ndarray:
        """States strictly inside the safe set (rejection sampling, for checks).

        Coordinates the safe set bounds are drawn uniformly in its bounding box,
        the others from a normal of standard deviation ``scale``."""
        rng = np.random.default_rng(seed)
        n = self._n
        b = self.safe_set.bounds()
        sd = jax.jit(jax.vmap(self.safe_set.signed_distance))
        found: list[np.ndarray] = []
        for _ in range(50):
            X = rng.normal(0.0, scale, size=(max(64, 4 * count), n))
            for d, (lo, hi) in b.items():
                X[:, d] = rng.uniform(lo, hi, size=X.shape[0])
            inside = np.asarray(sd(jnp.asarray(X, jnp.float32))) > 0
            found.extend(X[inside])
            if len(found) >= count:
                return np.stack(found[:count])
            scale *= 1.5
        raise ValueError("could not find states inside the safe set by sampling; is it empty?")

    # --------------------------------------------------------- linearization
    @cached_property
    def lam(self) -> float:
        """The constant ``λ > 0`` of Assumption 1, checked at many (x, t).

        Raises :class:`LinearizationError` naming the condition that fails.  Evaluated eagerly even
        when first asked for under a JAX trace (it samples states with NumPy)."""
        with jax.ensure_compile_time_eval():
            return _linearization_constant(self)

    def rollout_key(self) -> tuple:
        """What the engine's *uncontrolled* paths and path costs depend on (drift, noise, safe set,
        ``V``, ``ψ``, ``η``, time grid): games with equal keys, e.g. a game and its
        :meth:`without_adversary`, share compiled rollouts that take ``λ`` as an input."""
        def part(v):
            if v is None or callable(v):
                return v
            a = np.asarray(v, float)
            return (a.shape, a.tobytes())
        return (self.f, part(self.Sigma), self.safe_set, self.V, self.psi, float(self.eta), float(self.t0),
                float(self.T), float(self.dt), self.state_dim, self.n, self.k)

    def without_adversary(self) -> Game:
        """The single-agent problem the *unaware* agent solves: the same game with ``G_v = 0``
        (one per game, so that its λ is checked once)."""
        return self._without_adversary

    @cached_property
    def _without_adversary(self) -> Game:
        return dataclasses.replace(self, G_v=None, R_v=None, name=f"{self.name} (no adversary)")

    def replace(self, **changes) -> Game:
        """A copy with some fields changed (re-validated), e.g. ``game.replace(eta=0.5)``.

        A changed field that is also one of the example's recorded ``params`` is updated there too,
        so ``describe()`` reports the new value."""
        params = self.params
        if params and any(k in params for k in changes):
            params = {**params, **{k: v for k, v in changes.items() if k in params}}
            changes = {**changes, "params": changes.get("params", params)}
        return dataclasses.replace(self, **changes)

    def describe(self) -> dict:
        """A JSON-friendly summary of the game's parameters."""
        out = dict(name=self.name, n=self.n, m=self.m, l=self.l, k=self.k, t0=float(self.t0),
                   T=float(self.T), dt=float(self.dt), eta=float(self.eta), steps=self.steps)
        out.update({k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in self.params.items()})
        return out


def _linearization_constant(game: Game, points: int = 64, rtol: float = 1e-6) -> float:
    X = game.sample_states(points, seed=12345)
    rng = np.random.default_rng(54321)
    ts = rng.uniform(float(game.t0), float(game.T), size=points)
    ts[0] = float(game.t0)

    def mats(x, t):
        S = game.Sigma_at(x, t)
        Gu = game.G_u_at(x, t)
        Mu = Gu @ jnp.asarray(np.linalg.inv(game.R_u_matrix), x.dtype) @ Gu.T
        return S @ S.T, game.M_at(x, t), Mu

    with jax.enable_x64(True):
        A, M, MU = jax.vmap(mats)(jnp.asarray(X, jnp.float64), jnp.asarray(ts, jnp.float64))
    MU = np.asarray(MU, dtype=float)
    A = np.asarray(A, dtype=float)
    M = np.asarray(M, dtype=float)
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(M))):
        raise ValueError("Sigma, G_u or G_v returned non-finite values at states of the safe set")
    lams = []
    for x, t, a, mm, mu in zip(X, ts, A, M, MU):
        na = np.linalg.norm(a)
        if na == 0:
            raise LinearizationError(
                f"Sigma is zero at x={np.round(x, 4).tolist()}, t={t:.3g}: the path integral method needs noise in every state")
        # noise outside the control channels?
        w, U = np.linalg.eigh(a)
        noise_dirs = U[:, w > 1e-12 * w.max()]
        restricted = noise_dirs.T @ mm @ noise_dirs
        ev = np.linalg.eigvalsh(restricted)
        nm = np.linalg.norm(mm)
        # the agent's own channels first: noise where G_u R_u^-1 G_u^T vanishes is uncontrolled
        evu = np.linalg.eigvalsh(noise_dirs.T @ mu @ noise_dirs)
        if evu.min() <= 1e-12 * max(np.linalg.norm(mu), 1e-300):
            raise LinearizationError(
                "noise enters outside the control channels: Sigma Sigma^T has directions where "
                "the agent's G_u R_u^-1 G_u^T vanishes "
                f"(at x={np.round(x, 4).tolist()}, t={t:.3g})")
        # the agent acts on every noise direction: M vanishing or negative there is the adversary's doing
        if nm == 0 or ev.max() <= 1e-12 * np.linalg.norm(mu):
            raise LinearizationError(
                "the adversary's control authority is not smaller than the agent's on the noise channel: "
                "G_u R_u^-1 G_u^T - G_v R_v^-1 G_v^T is not positive where the noise acts "
                f"(eigenvalues {np.round(ev, 6).tolist()} at x={np.round(x, 4).tolist()}); "
                "e.g. gamma^2 <= 1 or r_v^2 <= 1, so no lambda > 0 exists")
        lam = float(np.sum(a * mm) / np.sum(mm * mm))
        resid = np.linalg.norm(a - lam * mm) / na
        if resid > rtol:
            P = noise_dirs @ noise_dirs.T
            outside = np.linalg.norm(mm - P @ mm @ P) / nm
            if outside > 1e-9:
                why = ("a control channel carries no noise: G_u R_u^-1 G_u^T - G_v R_v^-1 G_v^T acts in "
                       "directions where Sigma Sigma^T is zero")
            elif ev.min() <= 0:
                why = ("the adversary's control authority is not smaller than the agent's in some noise "
                       f"direction (eigenvalues {np.round(ev, 6).tolist()})")
            else:
                why = "Sigma Sigma^T is not a scalar multiple of G_u R_u^-1 G_u^T - G_v R_v^-1 G_v^T"
            raise LinearizationError(
                f"Assumption 1 fails at x={np.round(x, 4).tolist()}, t={t:.3g}: {why} "
                f"(best fit lambda={lam:.4g}, relative residual {resid:.2e})")
        if lam <= 0:
            raise LinearizationError(f"Assumption 1 fails: the fitted lambda={lam:.4g} is not positive")
        lams.append(lam)
    lams = np.asarray(lams)
    spread = (lams.max() - lams.min()) / lams.mean()
    if spread > rtol:
        raise LinearizationError(
            f"Assumption 1 fails: lambda is not constant over the safe set (it ranges over "
            f"[{lams.min():.6g}, {lams.max():.6g}]); the noise and the control costs must scale together")
    return float(np.mean(lams))
