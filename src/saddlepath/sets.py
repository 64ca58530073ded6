"""Safe sets as signed-distance functions.

Every set is described by ``signed_distance(x)``: positive strictly inside the
set, non-positive outside, and (for the primitives) equal to the Euclidean
distance to the boundary measured in the chosen state coordinates.  Sets are
*open*: a state with ``signed_distance(x) <= 0`` has left the set.

Primitives act on chosen coordinates of the state (``dims``), so the unicycle's
position box ignores speed and heading.  Sets compose with the usual operators::

    outer = Box([-0.5, -0.5], [0.1, 0.1], dims=(0, 1))
    safe = outer - Box([-0.3, -0.4], [-0.2, -0.25]) - Box([-0.3, -0.15], [-0.1, 0.0])
    capture_free = ~Ball([0.0, 0.0], 0.1)          # outside a disk

Unions and intersections take the max/min of the members' distances, which is
exact at the boundary (where exit detection needs it) and a lower bound on the
distance elsewhere.
"""

from __future__ import annotations

import abc
import functools
from collections.abc import Sequence
from dataclasses import dataclass, field

import jax.numpy as jnp
import numpy as np

__all__ = [
    "SafeSet",
    "Box",
    "Ball",
    "HalfSpace",
    "Everywhere",
    "Union",
    "Intersection",
    "Complement",
    "Apart",
]


def _dims(dims: Sequence[int] | None, size: int) -> tuple[int, ...]:
    if dims is None:
        return tuple(range(size))
    dims = tuple(int(d) for d in dims)
    if len(dims) != size:
        raise ValueError(f"dims={dims} has {len(dims)} entries, the set has {size} coordinates")
    if len(set(dims)) != len(dims) or min(dims) < 0:
        raise ValueError(f"dims={dims} must be distinct non-negative state indices")
    return dims


def _take(x, dims: tuple[int, ...]):
    """``x[dims]`` by static slicing (a gather would defeat XLA's loop fusion)."""
    if dims == tuple(range(dims[0], dims[0] + len(dims))):
        return x[dims[0]:dims[0] + len(dims)]
    return jnp.stack([x[d] for d in dims])


def _max(vals):
    """Elementwise max of a list (not a reduction: keeps XLA's loops fused under vmap)."""
    return functools.reduce(jnp.maximum, vals)


def _sumsq(a):
    """Sum of squares over the first axis as explicit adds (not ``jnp.sum``: under vmap a
    reduction over a tiny axis becomes a library call, which keeps XLA from compiling the
    rollout's loop into one function)."""
    return sum(r * r for r in _rows(a))


def _min(vals):
    return functools.reduce(jnp.minimum, vals)


def _rows(a):
    return [a[i] for i in range(a.shape[0])]


class SafeSet(abc.ABC):
    """Base class: an open set of states with a signed distance (positive inside).

    A subclass gives :meth:`signed_distance` and :attr:`coords`; it may override :meth:`margin` (a cheaper
    sign) and :meth:`key` (what equal sets share, so that compiled kernels are reused)."""

    @abc.abstractmethod
    def signed_distance(self, x: jnp.ndarray) -> jnp.ndarray:
        """The signed distance of one state ``x`` to the boundary: positive inside, written with ``jax.numpy``."""

    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        return self.signed_distance(x)

    def margin(self, x: jnp.ndarray) -> jnp.ndarray:
        """A cheap function with the sign of :meth:`signed_distance` (positive inside).

        Used for exit detection where no distance is needed (no bridge
        correction); primitives avoid square roots."""
        return self.signed_distance(x)

    def key(self):
        """A hashable value that equal sets share: what compiled kernels are keyed by (the set's
        geometry is compiled into them).  The built-in sets give their class and numbers; a set of
        your own is keyed by its identity unless it overrides this."""
        return self

    def contains(self, x) -> bool:
        """Whether the single state ``x`` lies strictly inside the set."""
        return bool(self.signed_distance(jnp.asarray(x)) > 0)

    @property
    @abc.abstractmethod
    def coords(self) -> frozenset[int]:
        """State coordinates the set depends on."""

    def bounds(self) -> dict[int, tuple[float, float]]:
        """Finite coordinate bounds of a bounded part of the set, where known.

        Used to sample states for checks; coordinates missing from the dict are
        unbounded (or unknown)."""
        return {}

    # composition -----------------------------------------------------------
    def __or__(self, other: SafeSet) -> SafeSet:
        return Union((self, other))

    def __and__(self, other: SafeSet) -> SafeSet:
        return Intersection((self, other))

    def __invert__(self) -> SafeSet:
        return Complement(self)

    def __sub__(self, other: SafeSet) -> SafeSet:
        return Intersection((self, Complement(other)))


@dataclass(frozen=True, eq=False)
class Box(SafeSet):
    """Open box ``lo < x[dims] < hi``."""

    lo: Sequence[float]
    hi: Sequence[float]
    dims: Sequence[int] | None = None
    _lo: np.ndarray = field(init=False, repr=False)
    _hi: np.ndarray = field(init=False, repr=False)
    _d: tuple[int, ...] = field(init=False, repr=False)

    def __post_init__(self):
        lo = np.asarray(self.lo, dtype=float).reshape(-1)
        hi = np.asarray(self.hi, dtype=float).reshape(-1)
        if lo.shape != hi.shape:
            raise ValueError(f"Box: lo has shape {lo.shape}, hi has shape {hi.shape}")
        if not np.all(hi > lo):
            raise ValueError(f"Box: need hi > lo in every coordinate, got lo={lo}, hi={hi}")
        object.__setattr__(self, "_lo", lo)
        object.__setattr__(self, "_hi", hi)
        object.__setattr__(self, "_d", _dims(self.dims, lo.size))

    def signed_distance(self, x):
        y = _take(x, self._d)
        lo = jnp.asarray(self._lo, y.dtype)
        hi = jnp.asarray(self._hi, y.dtype)
        # q > 0 outside along a coordinate; exact box SDF (negated: positive inside)
        q = jnp.maximum(lo - y, y - hi)
        s2 = _sumsq(jnp.maximum(q, 0.0))
        # sqrt through a double where: its gradient at 0 (every interior point) would be 0 * inf = nan,
        # which silently disabled the Brownian-bridge exit correction (it needs ∇d) for boxes
        outside = jnp.where(s2 > 0, jnp.sqrt(jnp.where(s2 > 0, s2, 1.0)), 0.0)
        inside = jnp.minimum(_max(_rows(q)), 0.0)
        return -(outside + inside)

    def margin(self, x):
        y = _take(x, self._d)
        q = jnp.maximum(jnp.asarray(self._lo, y.dtype) - y, y - jnp.asarray(self._hi, y.dtype))
        return -_max(_rows(q))

    def key(self):
        return ("Box", tuple(self._lo.tolist()), tuple(self._hi.tolist()), self._d)

    @property
    def coords(self):
        return frozenset(self._d)

    def bounds(self):
        return {d: (float(a), float(b)) for d, a, b in zip(self._d, self._lo, self._hi)}


@dataclass(frozen=True, eq=False)
class Ball(SafeSet):
    """Open ball ``‖x[dims] − center‖ < radius``."""

    center: Sequence[float]
    radius: float
    dims: Sequence[int] | None = None
    _c: np.ndarray = field(init=False, repr=False)
    _d: tuple[int, ...] = field(init=False, repr=False)

    def __post_init__(self):
        c = np.asarray(self.center, dtype=float).reshape(-1)
        if not float(self.radius) > 0:
            raise ValueError(f"Ball: radius must be positive, got {self.radius}")
        object.__setattr__(self, "_c", c)
        object.__setattr__(self, "_d", _dims(self.dims, c.size))

    def signed_distance(self, x):
        y = _take(x, self._d) - jnp.asarray(self._c, x.dtype)
        # safe norm: differentiable at the centre
        r = jnp.sqrt(_sumsq(y) + jnp.finfo(x.dtype).tiny)
        return self.radius - r

    def margin(self, x):
        y = _take(x, self._d) - jnp.asarray(self._c, x.dtype)
        return self.radius**2 - _sumsq(y)

    def key(self):
        return ("Ball", tuple(self._c.tolist()), float(self.radius), self._d)

    @property
    def coords(self):
        return frozenset(self._d)

    def bounds(self):
        r = float(self.radius)
        return {d: (float(c) - r, float(c) + r) for d, c in zip(self._d, self._c)}


@dataclass(frozen=True, eq=False)
class Apart(SafeSet):
    """Open set ``‖x[first] − x[second]‖ > distance``: two points kept apart (robots that must not meet).

    The signed distance ``(‖x[first] − x[second]‖ − distance) / √2`` is the Euclidean distance to the
    boundary in the coordinates of both points (the nearest boundary state moves each point half way)."""

    first: Sequence[int]
    second: Sequence[int]
    distance: float
    _a: tuple[int, ...] = field(init=False, repr=False)
    _b: tuple[int, ...] = field(init=False, repr=False)

    def __post_init__(self):
        a, b = tuple(int(d) for d in self.first), tuple(int(d) for d in self.second)
        if len(a) != len(b) or not a:
            raise ValueError(f"Apart: first={a} and second={b} must name the same, non-zero number of coordinates")
        _dims(a + b, len(a) + len(b))
        if not float(self.distance) > 0:
            raise ValueError(f"Apart: distance must be positive, got {self.distance}")
        object.__setattr__(self, "_a", a)
        object.__setattr__(self, "_b", b)

    def _gap2(self, x):
        return _sumsq(_take(x, self._a) - _take(x, self._b))

    def signed_distance(self, x):
        r = jnp.sqrt(self._gap2(x) + jnp.finfo(x.dtype).tiny)  # safe norm: differentiable where the points meet
        return (r - float(self.distance)) * float(np.sqrt(0.5))

    def margin(self, x):
        return self._gap2(x) - float(self.distance) ** 2

    def key(self):
        return ("Apart", self._a, self._b, float(self.distance))

    @property
    def coords(self):
        return frozenset(self._a + self._b)


@dataclass(frozen=True, eq=False)
class HalfSpace(SafeSet):
    """Open half-space ``normal · x[dims] < offset``."""

    normal: Sequence[float]
    offset: float
    dims: Sequence[int] | None = None
    _n: np.ndarray = field(init=False, repr=False)
    _d: tuple[int, ...] = field(init=False, repr=False)

    def __post_init__(self):
        nrm = np.asarray(self.normal, dtype=float).reshape(-1)
        norm = np.linalg.norm(nrm)
        if not norm > 0:
            raise ValueError("HalfSpace: normal must be non-zero")
        object.__setattr__(self, "_n", nrm / norm)
        object.__setattr__(self, "_off", float(self.offset) / norm)
        object.__setattr__(self, "_d", _dims(self.dims, nrm.size))

    def signed_distance(self, x):
        y = _take(x, self._d)
        # multiply-adds, not jnp.dot (see _sumsq)
        return self._off - sum(float(c) * r for c, r in zip(self._n, _rows(y)))

    def key(self):
        return ("HalfSpace", tuple(self._n.tolist()), self._off, self._d)

    @property
    def coords(self):
        return frozenset(self._d)


@dataclass(frozen=True, eq=False)
class Everywhere(SafeSet):
    """The whole state space (no exit; the game only ends at ``T``)."""

    def signed_distance(self, x):
        return jnp.asarray(jnp.inf, x.dtype)

    def key(self):
        return ("Everywhere",)

    @property
    def coords(self):
        return frozenset()


@dataclass(frozen=True, eq=False)
class Union(SafeSet):
    members: tuple[SafeSet, ...]

    def signed_distance(self, x):
        return _max([m.signed_distance(x) for m in self.members])

    def margin(self, x):
        return _max([m.margin(x) for m in self.members])

    def key(self):
        return ("Union",) + tuple(m.key() for m in self.members)

    @property
    def coords(self):
        return frozenset().union(*(m.coords for m in self.members))

    def bounds(self):
        parts = [m.bounds() for m in self.members]
        keys = set.intersection(*(set(p) for p in parts))
        return {k: (min(p[k][0] for p in parts), max(p[k][1] for p in parts)) for k in keys}


@dataclass(frozen=True, eq=False)
class Intersection(SafeSet):
    members: tuple[SafeSet, ...]

    def signed_distance(self, x):
        return _min([m.signed_distance(x) for m in self.members])

    def margin(self, x):
        return _min([m.margin(x) for m in self.members])

    def key(self):
        return ("Intersection",) + tuple(m.key() for m in self.members)

    @property
    def coords(self):
        return frozenset().union(*(m.coords for m in self.members))

    def bounds(self):
        out: dict[int, tuple[float, float]] = {}
        for m in self.members:
            for k, (a, b) in m.bounds().items():
                if k in out:
                    out[k] = (max(out[k][0], a), min(out[k][1], b))
                else:
                    out[k] = (a, b)
        return out


@dataclass(frozen=True, eq=False)
class Complement(SafeSet):
    """The open complement: ``signed_distance`` negated (the boundary is excluded)."""

    inner: SafeSet

    def signed_distance(self, x):
        return -self.inner.signed_distance(x)

    def margin(self, x):
        return -self.inner.margin(x)

    def key(self):
        return ("Complement", self.inner.key())

    @property
    def coords(self):
        return self.inner.coords

    def __invert__(self):
        return self.inner
