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

import abc
import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._cache import signed_distance_batch
from .sets import SafeSet

__all__ = ["Game", "GameStructure", "GameParameters", "MatrixField", "LinearizationError", "Augmentation"]

ArrayOrFn = Any  # a constant array, or a callable (x, t) -> array written with jax.numpy


#: the safe sets' batched signed distance, jitted once per geometry (every Game samples states)


class LinearizationError(ValueError):
    """Assumption 1 fails: no constant λ > 0 links the noise to the control costs."""


#: what :attr:`Game.lam`'s error adds: the method that does not need Assumption 1
ITERATIVE_HINT = ("; such games are solved by iterated path integrals: solve(..., method=\"iterative\") and "
                  "simulate(..., method=\"iterative\") (docs/iterative.md)")


class Augmentation(abc.ABC):
    """A parametric term that compiled kernels add to a game's state cost and drift.

    ``terms(x, t, row) -> (dV, df)`` for one state: ``V + dV`` is the state cost and ``f + df`` the
    drift of the sampled paths; ``row`` is the step's row (``width`` entries) of a table that is an
    *input* of the kernels (:attr:`GameParameters.augment`, shape ``(steps, width)``), so new
    coefficients compile nothing.  ``controls(x, t, row, p, sqrt_h) -> (A_u, A_v, b_u, b_v)``: the
    saddle point from the weighted first-step noise ``m`` is ``u* = A_u m + b_u``, ``v* = A_v m + b_v``.
    :mod:`saddlepath._iterative` uses it for the iterated path integrals of games outside
    Assumption 1; a structure without one (``GameStructure.augment = None``) compiles none of it."""

    width: int  #: entries of one step's row

    @abc.abstractmethod
    def key(self) -> tuple:
        """What the compiled code depends on (hashable)."""

    @abc.abstractmethod
    def terms(self, x, t, row):
        """``(dV, df)`` at one state ``x (n,)``: the added state cost (scalar) and drift ``(n,)``."""

    @abc.abstractmethod
    def controls(self, x, t, row, p: GameParameters, sqrt_h):
        """``(A_u (m, k), A_v (l, k), b_u (m,), b_v (l,))`` at one state (see the class notes)."""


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
        return jnp.asarray(arr, jnp.result_type(x))  # a NumPy float64 state without x64: float32, no warning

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


def _zero_drift(x, t):
    return jnp.zeros_like(x)


def _zero_state_cost(x, t):
    return jnp.zeros((), x.dtype)


def _zero_terminal_cost(x):
    return jnp.zeros((), x.dtype)


def _no_adversary_input(x, t):
    return jnp.zeros((x.shape[0], 0), x.dtype)


@dataclass(frozen=True, eq=False)
class MatrixField:
    """One of the game's matrices (``Σ``, ``G_u``, ``G_v``) as compiled code sees it: the user's
    function of ``(x, t)``, or a constant whose *values* are an input of the kernels (its shape
    and its zero pattern are compiled in: a zero entry costs nothing)."""

    shape: tuple[int, int]
    fn: Callable | None = None  #: ``fn(x, t) -> (rows, cols)``; None for a constant
    pattern: tuple[tuple[bool, ...], ...] | None = None  #: a constant's nonzero entries

    @property
    def constant(self) -> bool:
        return self.fn is None

    def key(self) -> tuple:
        return ("fn", self.fn, self.shape) if self.fn is not None else ("const", self.shape, self.pattern)

    def at(self, x, t, value):
        """The matrix at one state ``x``: the function's value, or the constant input ``value``."""
        return self.fn(x, t) if self.fn is not None else jnp.asarray(value, x.dtype).reshape(self.shape)


def _field(fn, const: np.ndarray | None, shape: tuple[int, int]) -> MatrixField:
    if const is None:
        return MatrixField(shape=shape, fn=fn)
    return MatrixField(shape=shape, pattern=tuple(tuple(bool(v != 0) for v in row) for row in np.asarray(const)))


@dataclass(frozen=True, eq=False)
class GameStructure:
    """What compiled kernels depend on: the game's functions, shapes, safe set and time grid.

    Games with equal structures share every compiled kernel; their numbers
    (:class:`GameParameters`: ``η``, ``λ``, the ``R``'s and constant ``Σ``, ``G_u``, ``G_v``) are
    the kernels' inputs.  Functions are compared by identity (the same Python function object),
    safe sets by their geometry (:meth:`saddlepath.sets.SafeSet.key`)."""

    n: int
    m: int
    l: int  # noqa: E741 - the paper's name
    k: int
    steps: int
    t0: float
    T: float
    dt: float
    f: Callable
    V: Callable
    psi: Callable
    safe_set: SafeSet
    Sigma: MatrixField
    G_u: MatrixField
    G_v: MatrixField
    #: a parametric term added to the sampled paths' cost and drift (None: the game's own paths)
    augment: Augmentation | None = None

    @cached_property
    def rollout_key(self) -> tuple:
        """What the *uncontrolled* paths and their costs depend on (not the control channels): a
        game and its :meth:`Game.without_adversary` share it, and with it the rollout kernels."""
        key = (self.f, self.V, self.psi, self.safe_set.key(), self.Sigma.key(), self.n, self.k, self.steps,
               self.t0, self.T, self.dt)
        return key if self.augment is None else key + (("augment", self.augment.key()),)

    def augmented(self, augment: Augmentation | None) -> GameStructure:
        """This structure with ``augment`` added to its paths (see :class:`Augmentation`)."""
        return dataclasses.replace(self, augment=augment)

    @cached_property
    def key(self) -> tuple:
        return self.rollout_key + (self.m, self.l, self.G_u.key(), self.G_v.key())

    def __hash__(self) -> int:
        return hash(self.key)

    def __eq__(self, other) -> bool:
        return isinstance(other, GameStructure) and self.key == other.key

    @property
    def has_adversary(self) -> bool:
        return self.l > 0

    def drift(self, x, t):
        return self.f(x, t)

    def state_cost(self, x, t):
        return self.V(x, t)

    def terminal_cost(self, x):
        return self.psi(x)

    def sigma(self, x, t, p: GameParameters):
        return self.Sigma.at(x, t, p.Sigma)

    def g_u(self, x, t, p: GameParameters):
        return self.G_u.at(x, t, p.G_u)

    def g_v(self, x, t, p: GameParameters):
        return self.G_v.at(x, t, p.G_v) if self.l else jnp.zeros((self.n, 0), x.dtype)

    def M(self, x, t, p: GameParameters):
        """``G_u R_u⁻¹ G_uᵀ − G_v R_v⁻¹ G_vᵀ`` at one state."""
        Gu = self.g_u(x, t, p)
        M = Gu @ jnp.asarray(p.R_u_inv, x.dtype) @ Gu.T
        if self.l:
            Gv = self.g_v(x, t, p)
            M = M - Gv @ jnp.asarray(p.R_v_inv, x.dtype) @ Gv.T
        return M

    def bridge_is_trivial(self) -> bool:
        """True when the boundary's coordinates provably carry no noise (a constant ``Σ`` whose rows
        of the safe set's coordinates are zero): the bridge crossing probability is then zero."""
        if not self.Sigma.constant:
            return False
        return not any(any(self.Sigma.pattern[c]) for c in sorted(self.safe_set.coords))

    def parameter_layout(self) -> list[tuple[str, tuple[int, ...]]]:
        """The fields of :class:`GameParameters` and their shapes, in the packed vector's order."""
        m, l = self.m, self.l
        const = lambda f: f.shape if f.constant else (0,)  # noqa: E731
        return [("eta", ()), ("lam", ()), ("lam_unaware", ()), ("R_u", (m, m)), ("R_u_inv", (m, m)),
                ("R_v", (l, l)), ("R_v_inv", (l, l)), ("Sigma", const(self.Sigma)), ("G_u", const(self.G_u)),
                ("G_v", const(self.G_v) if l else (0,)),
                ("augment", (self.steps, self.augment.width) if self.augment is not None else (0,))]

    def parameter_count(self) -> int:
        return sum(int(np.prod(s)) for _, s in self.parameter_layout())

    def unpack_parameters(self, vec) -> GameParameters:
        """:class:`GameParameters` from the flat vector :meth:`GameParameters.pack` wrote (traced)."""
        out, at = {}, 0
        for name, shape in self.parameter_layout():
            size = int(np.prod(shape))
            out[name] = vec[at:at + size].reshape(shape)
            at += size
        return GameParameters(**out)


class GameParameters(NamedTuple):
    """The game's numbers that compiled kernels take as inputs (host arrays, float64)."""

    eta: Any
    lam: Any
    lam_unaware: Any  #: λ of the single-agent game (NaN where not asked for)
    R_u: Any
    R_u_inv: Any
    R_v: Any
    R_v_inv: Any
    Sigma: Any  #: the constant Σ (empty where Σ is a function)
    G_u: Any
    G_v: Any
    #: the :class:`Augmentation`'s per-step table ``(steps, width)`` (empty without one)
    augment: Any = np.zeros(0)

    def pack(self, dtype) -> np.ndarray:
        """One flat vector in ``dtype`` (the order of :meth:`GameStructure.parameter_layout`)."""
        return np.concatenate([np.asarray(v, np.float64).reshape(-1) for v in self]).astype(dtype)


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
            Gv = _no_adversary_input
        f = self.f if self.f is not None else _zero_drift
        V = self.V if self.V is not None else _zero_state_cost
        psi = self.psi if self.psi is not None else _zero_terminal_cost
        set_(self, "_fns", dict(f=f, G_u=Gu, G_v=Gv, Sigma=Sg, V=V, psi=psi))
        set_(self, "_consts", dict(Sigma=Sg_c, G_u=Gu_c, G_v=Gv_c))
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
        return self.structure.bridge_is_trivial()

    # ------------------------------------------------------------- compiled
    @cached_property
    def structure(self) -> GameStructure:
        """What compiled kernels depend on (:class:`GameStructure`): games with equal structures
        share them, whatever their numbers."""
        consts, fns = self._consts, self._fns
        n, m, l, k = self._n, self._m, self._l, self._k
        return GameStructure(n=n, m=m, l=l, k=k, steps=self._steps, t0=float(self.t0), T=float(self.T),
                             dt=float(self.dt), f=fns["f"], V=fns["V"], psi=fns["psi"], safe_set=self.safe_set,
                             Sigma=_field(fns["Sigma"], consts["Sigma"], (n, k)),
                             G_u=_field(fns["G_u"], consts["G_u"], (n, m)),
                             G_v=_field(fns["G_v"], consts["G_v"], (n, l)) if l else _field(None, np.zeros((n, 0)), (n, 0)))

    def parameters(self, unaware: bool = False, lam: bool = True) -> GameParameters:
        """The numbers compiled kernels take as inputs (:class:`GameParameters`).  ``unaware``: also
        the single-agent game's λ (:meth:`without_adversary`), which raises where it has none;
        ``lam=False``: no λ at all (NaN; for code that does not use it, e.g. grid solvers of games
        without Assumption 1).  Unpacked once per game and kept (a game is immutable: ``replace`` makes
        a new one), so every layer below an entry point reads the same numbers at no cost."""
        key = (bool(unaware), bool(lam))
        memo = self.__dict__.setdefault("_parameters_memo", {})
        if key not in memo:
            other = memo.get((key[0], not key[1]))
            if other is not None and not lam:  # the same numbers without λ
                memo[key] = other._replace(lam=np.float64(np.nan))
            elif other is not None:
                memo[key] = other._replace(lam=np.float64(self.lam))
            else:
                memo[key] = self._unpack_parameters(*key)
        return memo[key]

    def _unpack_parameters(self, unaware: bool, lam: bool) -> GameParameters:
        consts = self._consts
        lam_u = self.without_adversary().lam if unaware else np.nan
        empty = np.zeros(0)
        inv = lambda R: np.linalg.inv(R) if R.size else R  # noqa: E731
        return GameParameters(eta=np.float64(self.eta), lam=np.float64(self.lam if lam else np.nan),
                              lam_unaware=np.float64(lam_u),
                              R_u=self._R_u, R_u_inv=inv(self._R_u), R_v=self._R_v, R_v_inv=inv(self._R_v),
                              Sigma=empty if consts["Sigma"] is None else consts["Sigma"],
                              G_u=empty if consts["G_u"] is None else consts["G_u"],
                              G_v=empty if (consts["G_v"] is None or not self._l) else consts["G_v"])

    # -------------------------------------------------------------- sampling
    def sample_states(self, count: int, seed: int = 0, scale: float = 1.0) -> np.ndarray:
        """States strictly inside the safe set (rejection sampling, for checks).

        Coordinates the safe set bounds are drawn uniformly in its bounding box,
        the others from a normal of standard deviation ``scale``."""
        rng = np.random.default_rng(seed)
        n = self._n
        b = self.safe_set.bounds()
        sd = signed_distance_batch(self.safe_set)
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
            try:
                return _linearization_constant(self)
            except LinearizationError as e:
                raise LinearizationError(str(e) + ITERATIVE_HINT) from None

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
        new = dataclasses.replace(self, **changes)
        if "lam" in self.__dict__ and set(changes) <= _LAMBDA_FREE:
            new.__dict__["lam"] = self.__dict__["lam"]  # λ depends on none of the changed fields
        if "_parameters_memo" in self.__dict__ and set(changes) <= _PARAMETER_FREE:
            new.__dict__["_parameters_memo"] = dict(self.__dict__["_parameters_memo"])  # nor do the numbers
        return new

    def describe(self) -> dict:
        """A JSON-friendly summary of the game's parameters."""
        out = dict(name=self.name, n=self.n, m=self.m, l=self.l, k=self.k, t0=float(self.t0),
                   T=float(self.T), dt=float(self.dt), eta=float(self.eta), steps=self.steps)
        out.update({k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in self.params.items()})
        return out


#: fields the kernels' numbers (:meth:`Game.parameters`) do not depend on
_PARAMETER_FREE = frozenset({"V", "psi", "name", "params", "dt"})
#: fields λ does not depend on (Assumption 1 involves Σ, G_u, G_v, R_u, R_v and the states sampled)
_LAMBDA_FREE = frozenset({"eta", "V", "psi", "name", "params", "dt"})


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
