"""Tensor grids, boundary location and the finite-difference stencils.

A :class:`Grid` covers the box ``bounds`` with ``shape`` equally spaced nodes
per axis (end points included) and sorts the nodes into three kinds:

* **exit nodes**: ``signed_distance <= 0`` -- outside the open safe set; they
  carry the exit (Dirichlet) value;
* **far nodes** (only with ``far_field="dirichlet"``): safe nodes on the faces
  of the box; they carry a prescribed far-field value;
* **unknowns**: every other node.

For every unknown and axis the grid stores where the stencil's left and right
arms end and which value they read, as a column of an *augmented* vector
``[u_unknowns, exit_value, far_values]``:

* a safe neighbour: distance ``h``, its unknown (or far-node) column;
* an exit neighbour: with ``boundary="shortley-weller"`` the arm stops at the
  boundary crossing on the grid edge, found by bisection on the signed
  distance to round-off (distance ``θ h``, ``0 < θ <= 1``), and reads the exit
  value there; with ``boundary="nodes"`` it reads the exit value at the exit
  node itself (distance ``h``, the boundary is moved to the node: first order);
* no neighbour (a face of the box, zero-normal-derivative far field): the arm
  is *mirrored*, flagged by column ``-1``.

From these the module builds sparse stencil matrices of shape
``(unknowns, augmented columns)``: the Shortley--Weller second difference, the
one-sided first differences used for upwinding, and the central cross
difference for the mixed derivatives.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp

from .._cache import signed_distance_batch
from ..sets import SafeSet

__all__ = ["Grid", "build_grid", "Stencils", "build_stencils"]

#: smallest arm length, in units of h, kept at a boundary crossing
THETA_MIN = 1e-6

BOUNDARY_MODES = ("shortley-weller", "nodes")
FAR_FIELDS = ("neumann", "dirichlet")


@dataclass
class Grid:
    """Nodes, their classification and the stencil arms (see the module docstring).

    Attributes
    ----------
    axes : tuple of ndarray
        Node coordinates along each axis.
    h : ndarray, shape (n,)
        Grid spacing per axis.
    shape : tuple of int
        Nodes per axis.
    nodes : ndarray, shape (N, n)
        All node coordinates, in C order of the multi-index.
    sd : ndarray, shape (N,)
        Signed distance of the safe set at the nodes.
    exit_mask, far_mask : ndarray of bool, shape (N,)
        Exit nodes and Dirichlet far-field nodes.
    unknown : ndarray of int
        Node numbers of the unknowns (``U`` of them).
    far : ndarray of int
        Node numbers of the far nodes.
    unk_of_node : ndarray of int, shape (N,)
        Unknown number of each node, ``-1`` for the others.
    arm_dist, arm_col : ndarray, shape (n, 2, U)
        Arm lengths and augmented columns of the left (``[:, 0]``) and right
        (``[:, 1]``) arms; column ``-1`` marks a mirrored arm.
    boundary, far_field : str
        The options the grid was built with.
    crossings : int
        Number of stencil arms cut by the safe set's boundary.
    """

    axes: tuple[np.ndarray, ...]
    h: np.ndarray
    shape: tuple[int, ...]
    nodes: np.ndarray
    sd: np.ndarray
    exit_mask: np.ndarray
    far_mask: np.ndarray
    unknown: np.ndarray
    far: np.ndarray
    unk_of_node: np.ndarray
    arm_dist: np.ndarray
    arm_col: np.ndarray
    boundary: str
    far_field: str
    crossings: int = 0

    @property
    def n(self) -> int:
        """Space dimension."""
        return len(self.shape)

    @property
    def size(self) -> int:
        """Total number of nodes."""
        return int(self.nodes.shape[0])

    @property
    def n_unknowns(self) -> int:
        """Number of unknowns ``U``."""
        return int(self.unknown.size)

    @property
    def exit_col(self) -> int:
        """Augmented column of the exit value."""
        return self.n_unknowns

    @property
    def n_aug(self) -> int:
        """Number of augmented columns ``U + 1 + far nodes``."""
        return self.n_unknowns + 1 + int(self.far.size)

    def same_as(self, other: Grid) -> bool:
        """Whether ``other`` has the same nodes and node classification."""
        return (self.shape == other.shape and all(np.array_equal(a, b) for a, b in zip(self.axes, other.axes))
                and np.array_equal(self.unknown, other.unknown) and np.array_equal(self.far, other.far))

    def neighbour(self, nodes: np.ndarray, offset: np.ndarray) -> np.ndarray:
        """Node numbers of ``nodes`` shifted by the multi-index ``offset`` (``-1`` outside the box)."""
        idx = np.stack(np.unravel_index(nodes, self.shape), axis=-1) + np.asarray(offset)[None, :]
        ok = np.all((idx >= 0) & (idx < np.asarray(self.shape)[None, :]), axis=1)
        out = np.full(nodes.shape[0], -1, dtype=np.int64)
        if ok.any():
            out[ok] = np.ravel_multi_index(tuple(idx[ok].T), self.shape)
        return out

    def augment(self, full: np.ndarray, exit_value: float) -> np.ndarray:
        """The augmented vector ``[u_unknowns, exit_value, far_values]`` of a node field."""
        return np.concatenate([full[self.unknown], [float(exit_value)], full[self.far]])

    def gradient(self, full: np.ndarray, exit_value: float) -> np.ndarray:
        """Gradient of a node field, shape ``(N, n)``.

        At unknowns: the three-point difference on the (possibly unequal) arms,
        second order, reading the exit value at boundary crossings; zero normal
        derivative across a mirrored (Neumann) face.  At exit and far nodes the
        gradient is extended: the mean of the gradients of the neighbouring
        unknowns along the axes (zero if there are none).  Linear
        interpolation of the gradient within one cell of the boundary is
        therefore only first-order accurate."""
        aug = self.augment(full, exit_value)
        U = self.n_unknowns
        g = np.zeros((self.size, self.n))
        u0 = aug[:U]
        for i in range(self.n):
            a, b = self.arm_dist[i, 0], self.arm_dist[i, 1]
            cl, cr = self.arm_col[i, 0], self.arm_col[i, 1]
            ok = (cl >= 0) & (cr >= 0)
            ul = aug[np.where(ok, cl, 0)]
            ur = aug[np.where(ok, cr, 0)]
            d = -b / (a * (a + b)) * ul + (b - a) / (a * b) * u0 + a / (b * (a + b)) * ur
            g[self.unknown, i] = np.where(ok, d, 0.0)
        # extension to the other nodes
        others, pairs, cnt = self._extension()
        if others.size:
            acc = np.zeros((others.size, self.n))
            for sel, nb in pairs:
                acc[sel] += g[nb]
            has = cnt > 0
            g[others[has]] = acc[has] / cnt[has, None]
        return g

    def _extension(self):
        """Cached (non-unknown nodes, [(rows, unknown neighbour nodes)], neighbour counts)."""
        ext = getattr(self, "_ext", None)
        if ext is None:
            others = np.flatnonzero(self.unk_of_node < 0)
            pairs = []
            cnt = np.zeros(others.size)
            for i in range(self.n):
                for s in (-1, 1):
                    off = np.zeros(self.n, dtype=np.int64)
                    off[i] = s
                    nb = self.neighbour(others, off)
                    good = nb >= 0
                    good[good] = self.unk_of_node[nb[good]] >= 0
                    sel = np.flatnonzero(good)
                    pairs.append((sel, nb[sel]))
                    cnt[sel] += 1
            ext = self._ext = (others, pairs, cnt)
        return ext


def signed_distance(safe_set: SafeSet, X: np.ndarray) -> np.ndarray:
    """The safe set's signed distance at the points ``X (P, n)``, in float64."""
    X = np.asarray(X, dtype=float)
    if X.shape[0] == 0:
        return np.zeros(0)
    with jax.enable_x64(True):
        out = np.asarray(signed_distance_batch(safe_set)(jnp.asarray(X, jnp.float64)), dtype=float)
    return out


def _crossings(safe_set: SafeSet, xa: np.ndarray, xb: np.ndarray, iters: int = 60) -> np.ndarray:
    """Fraction ``θ`` of the way from safe points ``xa`` to exit points ``xb`` where the boundary lies.

    Bisection on the signed distance (safe ``> 0``) along each segment, to
    ``2^-iters`` of the segment: exact to round-off for any set, convex or not
    (for a non-convex set it finds *a* crossing, the first one when the
    segment crosses once)."""
    lo = np.zeros(xa.shape[0])
    hi = np.ones(xa.shape[0])
    with jax.enable_x64(True):
        f = signed_distance_batch(safe_set)
        xa_j, d_j = jnp.asarray(xa, jnp.float64), jnp.asarray(xb - xa, jnp.float64)
        for _ in range(iters):
            mid = 0.5 * (lo + hi)
            sdm = np.asarray(f(xa_j + jnp.asarray(mid)[:, None] * d_j))
            safe = sdm > 0
            lo = np.where(safe, mid, lo)
            hi = np.where(safe, hi, mid)
    return 0.5 * (lo + hi)


def build_grid(safe_set: SafeSet, bounds, shape, *, boundary: str = "shortley-weller",
               far_field: str = "neumann") -> Grid:
    """Lay out the grid and locate the safe set's boundary on it.

    Parameters
    ----------
    safe_set : SafeSet
        The open safe set; nodes with ``signed_distance <= 0`` are exit nodes.
    bounds : array_like, shape (n, 2)
        ``(lo, hi)`` of the box per axis.
    shape : sequence of int
        Nodes per axis (at least 3 each).
    boundary : {"shortley-weller", "nodes"}
        How stencil arms that leave the safe set are treated (module docstring).
    far_field : {"neumann", "dirichlet"}
        What the faces of the box are: a zero-normal-derivative (mirror)
        condition, or Dirichlet nodes with a prescribed value.

    Returns
    -------
    Grid
    """
    if boundary not in BOUNDARY_MODES:
        raise ValueError(f"boundary must be one of {BOUNDARY_MODES}, got {boundary!r}")
    if far_field not in FAR_FIELDS:
        raise ValueError(f"far_field must be one of {FAR_FIELDS}, got {far_field!r}")
    b = np.asarray(bounds, dtype=float)
    if b.ndim == 1 and b.size == 2:
        b = b[None, :]
    shape = tuple(int(s) for s in np.atleast_1d(shape))
    if b.ndim != 2 or b.shape[1] != 2:
        raise ValueError(f"bounds must have shape (n, 2), got {np.asarray(bounds).shape}")
    n = b.shape[0]
    if len(shape) != n:
        raise ValueError(f"shape {shape} has {len(shape)} entries, bounds has {n} axes")
    if not np.all(np.isfinite(b)) or not np.all(b[:, 1] > b[:, 0]):
        raise ValueError(f"bounds must be finite with hi > lo, got {b.tolist()}")
    if min(shape) < 3:
        raise ValueError(f"need at least 3 nodes per axis, got shape {shape}")

    axes = tuple(np.linspace(lo, hi, s) for (lo, hi), s in zip(b, shape))
    h = np.array([(hi - lo) / (s - 1) for (lo, hi), s in zip(b, shape)])
    mesh = np.meshgrid(*axes, indexing="ij")
    nodes = np.stack([m.reshape(-1) for m in mesh], axis=-1)
    sd = signed_distance(safe_set, nodes)
    exit_mask = ~(sd > 0)
    multi = np.stack(np.unravel_index(np.arange(nodes.shape[0]), shape), axis=-1)
    on_face = np.any((multi == 0) | (multi == np.asarray(shape)[None, :] - 1), axis=1)
    far_mask = on_face & ~exit_mask if far_field == "dirichlet" else np.zeros_like(exit_mask)
    unknown = np.flatnonzero(~exit_mask & ~far_mask)
    far = np.flatnonzero(far_mask)
    if unknown.size == 0:
        raise ValueError("the grid has no node inside the safe set (away from Dirichlet faces): "
                         "check bounds and shape")
    U = unknown.size
    unk_of_node = np.full(nodes.shape[0], -1, dtype=np.int64)
    unk_of_node[unknown] = np.arange(U)
    far_of_node = np.full(nodes.shape[0], -1, dtype=np.int64)
    far_of_node[far] = np.arange(far.size)

    grid = Grid(axes=axes, h=h, shape=shape, nodes=nodes, sd=sd, exit_mask=exit_mask, far_mask=far_mask,
                unknown=unknown, far=far, unk_of_node=unk_of_node,
                arm_dist=np.zeros((n, 2, U)), arm_col=np.zeros((n, 2, U), dtype=np.int64),
                boundary=boundary, far_field=far_field)
    cross_a, cross_b, cross_where = [], [], []
    for i in range(n):
        for side, s in enumerate((-1, 1)):
            off = np.zeros(n, dtype=np.int64)
            off[i] = s
            nb = grid.neighbour(unknown, off)
            dist = np.full(U, h[i])
            col = np.full(U, -1, dtype=np.int64)
            inbox = nb >= 0
            nbc = np.where(inbox, nb, 0)
            is_unk = inbox & (unk_of_node[nbc] >= 0)
            is_far = inbox & (far_of_node[nbc] >= 0)
            is_exit = inbox & exit_mask[nbc]
            col[is_unk] = unk_of_node[nbc[is_unk]]
            col[is_far] = U + 1 + far_of_node[nbc[is_far]]
            col[is_exit] = U
            if boundary == "shortley-weller" and is_exit.any():
                rows = np.flatnonzero(is_exit)
                cross_a.append(nodes[unknown[rows]])
                cross_b.append(nodes[nb[rows]])
                cross_where.append((i, side, rows))
            grid.arm_dist[i, side] = dist
            grid.arm_col[i, side] = col
    if cross_where:
        theta = _crossings(safe_set, np.concatenate(cross_a), np.concatenate(cross_b))
        theta = np.maximum(theta, THETA_MIN)
        k = 0
        for i, side, rows in cross_where:
            grid.arm_dist[i, side, rows] = theta[k:k + rows.size] * h[i]
            k += rows.size
        grid.crossings = int(theta.size)
    else:
        grid.crossings = int(np.sum(grid.arm_col == U))
    return grid


@dataclass
class Stencils:
    """Sparse stencil matrices of shape ``(U, n_aug)`` acting on the augmented vector.

    Attributes
    ----------
    second : list of csr_matrix
        ``second[i] ≈ ∂²/∂x_i²`` (Shortley--Weller three-point difference).
    forward, backward : list of csr_matrix
        One-sided first differences ``(u_right − u)/b`` and ``(u − u_left)/a``;
        a row is zero where its arm is mirrored (zero normal derivative).
    cross : dict
        ``cross[(i, j)] ≈ ∂²/∂x_i∂x_j`` for ``i < j`` (four-point central
        difference on the diagonal neighbours; a diagonal neighbour outside the
        safe set contributes the exit value at the node itself, and a row is
        zero where a diagonal neighbour lies outside the box).
    eye : csr_matrix
        ``[I 0]``: the unknowns' own columns.
    left, right : list of ndarray
        Arm lengths ``a`` and ``b`` per axis (before mirroring).
    has_left, has_right : list of ndarray of bool
        Whether the arm exists (is not mirrored).
    """

    second: list
    forward: list
    backward: list
    cross: dict
    eye: sp.csr_matrix
    left: list
    right: list
    has_left: list
    has_right: list


def _diag_col(grid: Grid, offset: np.ndarray) -> np.ndarray:
    """Augmented column of the node at multi-index offset ``offset`` from each unknown (-1: outside the box)."""
    U = grid.n_unknowns
    nb = grid.neighbour(grid.unknown, offset)
    col = np.full(U, -1, dtype=np.int64)
    inbox = nb >= 0
    nbc = np.where(inbox, nb, 0)
    unk = grid.unk_of_node[nbc]
    far_pos = np.searchsorted(grid.far, nbc)
    far_pos = np.minimum(far_pos, max(grid.far.size - 1, 0))
    is_far = inbox & grid.far_mask[nbc]
    col[inbox & (unk >= 0)] = unk[inbox & (unk >= 0)]
    col[is_far] = U + 1 + far_pos[is_far]
    col[inbox & grid.exit_mask[nbc]] = U
    return col


def build_stencils(grid: Grid, cross_pairs: list[tuple[int, int]] | None = None) -> Stencils:
    """Assemble the stencil matrices of ``grid``.

    Parameters
    ----------
    grid : Grid
    cross_pairs : list of (i, j), optional
        Axis pairs ``i < j`` that need a mixed-derivative stencil (all pairs by default).
    """
    n, U, A = grid.n, grid.n_unknowns, grid.n_aug
    r = np.arange(U)
    second, forward, backward = [], [], []
    left, right, has_left, has_right = [], [], [], []
    for i in range(n):
        a, b = grid.arm_dist[i, 0].copy(), grid.arm_dist[i, 1].copy()
        cl, cr = grid.arm_col[i, 0].copy(), grid.arm_col[i, 1].copy()
        # forward / backward differences (zero across a mirrored face)
        okr, okl = cr >= 0, cl >= 0
        left.append(a.copy())
        right.append(b.copy())
        has_left.append(okl)
        has_right.append(okr)
        forward.append(sp.csr_matrix(
            (np.concatenate([1.0 / b[okr], -1.0 / b[okr]]), (np.concatenate([r[okr], r[okr]]),
                                                            np.concatenate([cr[okr], r[okr]]))), shape=(U, A)))
        backward.append(sp.csr_matrix(
            (np.concatenate([1.0 / a[okl], -1.0 / a[okl]]), (np.concatenate([r[okl], r[okl]]),
                                                            np.concatenate([r[okl], cl[okl]]))), shape=(U, A)))
        # mirrored arms copy the opposite arm
        ml, mr = ~okl, ~okr
        a[ml], cl[ml] = b[ml], cr[ml]
        b[mr], cr[mr] = a[mr], cl[mr]
        if np.any(cl < 0) or np.any(cr < 0):
            raise ValueError("a node has no neighbour on either side along an axis")
        vals = np.concatenate([2.0 / (a * (a + b)), 2.0 / (b * (a + b)), -2.0 / (a * b)])
        rows = np.concatenate([r, r, r])
        cols = np.concatenate([cl, cr, r])
        second.append(sp.csr_matrix((vals, (rows, cols)), shape=(U, A)))
    cross = {}
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)] if cross_pairs is None else cross_pairs
    for i, j in pairs:
        cols, signs = [], []
        for si in (-1, 1):
            for sj in (-1, 1):
                off = np.zeros(n, dtype=np.int64)
                off[i], off[j] = si, sj
                cols.append(_diag_col(grid, off))
                signs.append(si * sj)
        cols = np.stack(cols)
        ok = np.all(cols >= 0, axis=0)
        w = 1.0 / (4.0 * grid.h[i] * grid.h[j])
        vals = np.concatenate([np.full(int(ok.sum()), s * w) for s in signs])
        rows = np.concatenate([r[ok]] * 4)
        cc = np.concatenate([c[ok] for c in cols])
        cross[(i, j)] = sp.csr_matrix((vals, (rows, cc)), shape=(U, A))
    eye = sp.csr_matrix((np.ones(U), (r, r)), shape=(U, A))
    return Stencils(second=second, forward=forward, backward=backward, cross=cross, eye=eye, left=left,
                    right=right, has_left=has_left, has_right=has_right)
