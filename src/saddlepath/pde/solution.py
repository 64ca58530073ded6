"""Grid solutions and their interpolation in space and time."""

from __future__ import annotations

import warnings
from functools import cached_property
from typing import Any

import numpy as np
from scipy.interpolate import RegularGridInterpolator

from ..game import Game
from .evaluate import functions_of
from .grid import Grid
from .resolution import IDENTITY_TOLERANCE, LAYER_PECLET_MAX, LayerResolution, layer_resolution

__all__ = ["GridField", "GridSolution", "FailureProbability"]


class GridField:
    """A scalar field stored at the nodes of a grid at several time levels.

    Values between nodes and levels are multilinear interpolations
    (:class:`scipy.interpolate.RegularGridInterpolator` over space *and* time).
    Queries outside the box ``bounds`` or the stored time range raise
    :class:`ValueError`.

    Attributes
    ----------
    game : Game
        The game the field belongs to.
    grid : Grid
        Nodes and their classification.
    times : ndarray, shape (L,)
        Stored time levels, ascending (a subsample of the time steps when
        ``store_every > 1``).
    values : ndarray, shape (L, N)
        Node values at the stored levels (exit and far nodes included), level-major.
    info : dict
        Options, sizes and timings of the computation.
    """

    def __init__(self, game: Game, grid: Grid, times: np.ndarray, values: np.ndarray, info: dict):
        self.game = game
        self.grid = grid
        self.times = np.asarray(times, dtype=float)
        self.values = np.asarray(values, dtype=float)
        self.info = info
        self._interp: dict[str, RegularGridInterpolator] = {}

    # ------------------------------------------------------------ helpers
    @property
    def axes(self) -> tuple[np.ndarray, ...]:
        """Node coordinates along each axis."""
        return self.grid.axes

    @property
    def bounds(self) -> np.ndarray:
        """The box ``(n, 2)``."""
        return np.array([[a[0], a[-1]] for a in self.grid.axes])

    def on_grid(self, level: int = 0) -> np.ndarray:
        """The node values at stored level ``level`` as an array of shape ``grid.shape``."""
        return self.values[level].reshape(self.grid.shape)

    def _query(self, x, t) -> tuple[np.ndarray, tuple[int, ...]]:
        n = self.grid.n
        x = np.asarray(x, dtype=float)
        if x.shape[-1:] != (n,):
            raise ValueError(f"states must have a last axis of length {n}, got shape {x.shape}")
        lead = x.shape[:-1]
        X = x.reshape(-1, n)
        t = self.times[0] if t is None else t
        T = np.broadcast_to(np.asarray(t, dtype=float), lead).reshape(-1)
        tol = 1e-12 * max(1.0, abs(self.times[-1]))
        T = np.where(np.abs(T - self.times[0]) < tol, self.times[0], T)
        T = np.where(np.abs(T - self.times[-1]) < tol, self.times[-1], T)
        lo, hi = self.bounds[:, 0], self.bounds[:, 1]
        if np.any(X < lo - 1e-12) or np.any(X > hi + 1e-12):
            bad = X[np.any((X < lo - 1e-12) | (X > hi + 1e-12), axis=1)][0]
            raise ValueError(f"state {bad.tolist()} is outside the grid's box {self.bounds.tolist()}")
        if np.any(T < self.times[0]) or np.any(T > self.times[-1]):
            raise ValueError(f"time outside the stored range [{self.times[0]}, {self.times[-1]}]")
        X = np.clip(X, lo, hi)
        return np.column_stack([X, T]), lead

    def _interpolator(self, name: str, arr: np.ndarray) -> RegularGridInterpolator:
        it = self._interp.get(name)
        if it is None:
            trailing = arr.shape[2:]
            if self.times.size == 1:
                raise ValueError("need at least two stored time levels to interpolate")
            vals = np.moveaxis(arr.reshape(self.times.size, *self.grid.shape, *trailing), 0, self.grid.n)
            it = RegularGridInterpolator((*self.grid.axes, self.times), vals, method="linear", bounds_error=True)
            self._interp[name] = it
        return it

    def interpolate(self, name: str, arr: np.ndarray, x, t) -> np.ndarray:
        """Interpolate the level-major node array ``arr (L, N, ...)`` at states ``x`` and times ``t``."""
        pts, lead = self._query(x, t)
        out = self._interpolator(name, arr)(pts).reshape(tuple(lead) + arr.shape[2:])
        return out[()] if out.ndim == 0 else out

    def __call__(self, x, t: Any = None) -> np.ndarray:
        """The field at states ``x (..., n)`` and times ``t`` (scalar or ``(...)``; default ``t0``)."""
        return self.interpolate("values", self.values, x, t)

    def level_values(self, t: float) -> np.ndarray:
        """Node values at time ``t``, linear in time between stored levels, shape ``(N,)``."""
        return _time_lerp(self.times, self.values, t)


def _time_lerp(times: np.ndarray, arr: np.ndarray, t: float) -> np.ndarray:
    """``arr[level]`` (level-major) linearly interpolated in time."""
    t = float(t)
    if t <= times[0]:
        return arr[0]
    if t >= times[-1]:
        return arr[-1]
    j = int(np.searchsorted(times, t, side="right")) - 1
    j = min(max(j, 0), times.size - 2)
    w = (t - times[j]) / (times[j + 1] - times[j])
    if w < 1e-12:
        return arr[j]
    if w > 1 - 1e-12:
        return arr[j + 1]
    return (1 - w) * arr[j] + w * arr[j + 1]


def controls_by_time(controls_from_gradient, X: np.ndarray, tt: np.ndarray, dJ: np.ndarray, m: int,
                     l: int) -> tuple[np.ndarray, np.ndarray]:
    """``(u (P, m), v (P, l))`` at states ``X (P, n)`` and times ``tt (P,)`` from ``∇J (P, n)``:
    ``controls_from_gradient(X, t, dJ)`` called once per distinct time."""
    u = np.zeros((X.shape[0], m))
    v = np.zeros((X.shape[0], l))
    for tv in np.unique(tt):
        sel = np.flatnonzero(tt == tv)
        u[sel], v[sel] = controls_from_gradient(X[sel], float(tv), dJ[sel])
    return u, v


class GridSolution(GridField):
    """The PDE solution ``ξ`` of a game on a grid, with ``J`` and the saddle point.

    ``ξ`` solves the linear backward PDE (15) of the paper,
    ``∂_t ξ = V ξ/λ − fᵀ∂_x ξ − ½ Tr(Σ Σᵀ ∂²_x ξ)``, with ``ξ = exp(−η/λ)``
    outside the safe set and ``ξ(·, T) = exp(−ψ/λ)``.  The value is
    ``J = −λ log ξ`` and the saddle point (Theorem 1 (ii) of the paper)

        u* = −R_u⁻¹ G_uᵀ ∂_x J,       v* = R_v⁻¹ G_vᵀ ∂_x J,       ∂_x J = −λ ∂_x ξ / ξ.

    ``∂_x ξ`` is computed at the nodes (second-order three-point differences
    on the Shortley--Weller arms, see :meth:`Grid.gradient`) and interpolated
    like ``ξ``.

    Accuracy of the interpolation: multilinear, i.e. second order in ``h``
    and in the stored time step, except in grid cells cut by the safe set's
    boundary, where the exit nodes hold ``exp(−η/λ)`` (for ``ξ``) or an
    extension of the neighbouring gradients (for ``∂_x ξ``) and the
    interpolant is only first-order accurate.  Node values (``values``,
    ``grad``) carry the full accuracy of the scheme.

    Attributes
    ----------
    lam : float
        ``λ`` of the game.
    exit_value : float
        ``exp(−η/λ)``.
    grad : ndarray, shape (L, N, n)
        ``∂_x ξ`` at the stored levels and nodes (level-major).
    """

    def __init__(self, game: Game, grid: Grid, times: np.ndarray, values: np.ndarray, grad: np.ndarray,
                 info: dict, lam: float, exit_value: float):
        super().__init__(game, grid, times, values, info)
        self.grad = np.asarray(grad, dtype=float)
        self.lam = float(lam)
        self.exit_value = float(exit_value)

    @cached_property
    def resolution(self) -> LayerResolution:
        """The wall Péclet numbers ``h |∂_n log ξ|`` of the boundary layer at the stored levels
        (:mod:`saddlepath.pde.resolution`); ``info["resolution"]`` holds its summary."""
        return layer_resolution(self.grid, self.times, self.values, self.exit_value)

    def check_layer(self, X: np.ndarray, t: float, what: str = "controls") -> None:
        """Warn (``RuntimeWarning``) where ``X (P, n)`` lies in a cell next to the exit boundary whose
        layer of ``log ξ`` the grid does not resolve at time ``t`` (wall Péclet number above
        :data:`~saddlepath.pde.resolution.LAYER_PECLET_MAX`), naming the spacing it would need."""
        pe = self.resolution.cell_peclet(X, t)
        worst = int(np.argmax(pe)) if pe.size else 0
        if pe.size and pe[worst] > LAYER_PECLET_MAX:
            h = self.grid.h
            warnings.warn(
                f"{what} read at x = {np.asarray(X)[worst].tolist()}, t = {float(t):.4g}: the cell lies next to the "
                f"exit boundary, where the grid (h = {h.tolist()}) does not resolve the boundary layer of log ξ "
                f"(wall cell Péclet number h|∂log ξ| = {pe[worst]:.3g} > {LAYER_PECLET_MAX}): the saddle drift "
                f"there is off by up to a factor {1 + pe[worst]:.3g}; resolving it needs h ≲ "
                f"{(h * LAYER_PECLET_MAX / pe[worst]).tolist()}", RuntimeWarning, stacklevel=3)

    def xi(self, x, t: Any = None) -> np.ndarray:
        """Desirability ``ξ(x, t)`` (states ``(..., n)``, ``t`` scalar or ``(...)``, default ``t0``)."""
        return self(x, t)

    def value(self, x, t: Any = None) -> np.ndarray:
        """Value of the game ``J(x, t) = −λ log ξ(x, t)``."""
        return -self.lam * np.log(self.xi(x, t))

    def grad_xi(self, x, t: Any = None) -> np.ndarray:
        """``∂_x ξ(x, t)``, shape ``(..., n)``."""
        return self.interpolate("grad", self.grad, x, t)

    def grad_value(self, x, t: Any = None) -> np.ndarray:
        """``∂_x J(x, t) = −λ ∂_x ξ / ξ``, shape ``(..., n)``."""
        return -self.lam * self.grad_xi(x, t) / np.asarray(self.xi(x, t))[..., None]

    def controls_from_gradient(self, X: np.ndarray, t: float, dJ: np.ndarray, Gu: np.ndarray | None = None,
                               Gv: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(u*, v*)`` at states ``X (P, n)`` and one time ``t`` from ``∂_x J (P, n)``.

        ``Gu (P, n, m)`` and ``Gv (P, n, l)`` may be passed when already evaluated."""
        fns = functions_of(self.game)
        Gu = fns.G_u(X, t) if Gu is None else Gu
        u = -np.einsum("pm,im->pi", np.sum(Gu * dJ[:, :, None], axis=1), np.linalg.inv(self.game.R_u_matrix))
        if self.game.has_adversary:
            Gv = fns.G_v(X, t) if Gv is None else Gv
            v = np.einsum("pl,il->pi", np.sum(Gv * dJ[:, :, None], axis=1), np.linalg.inv(self.game.R_v_matrix))
        else:
            v = np.zeros((X.shape[0], 0))
        return u, v

    def controls(self, x, t: Any = None) -> tuple[np.ndarray, np.ndarray]:
        """The saddle point ``(u*(x, t), v*(x, t))``.

        Parameters
        ----------
        x : array_like, shape (..., n)
            States inside the grid's box.
        t : float or array_like, optional
            Times (default ``t0``).

        Returns
        -------
        u : ndarray, shape (..., m)
        v : ndarray, shape (..., l)
            Empty last axis for a game without adversary.
        """
        x = np.asarray(x, dtype=float)
        lead = x.shape[:-1]
        X = x.reshape(-1, self.grid.n)
        dJ = self.grad_value(X, t)
        tt = np.broadcast_to(np.asarray(self.times[0] if t is None else t, dtype=float), lead).reshape(-1)
        for tv in np.unique(tt):
            self.check_layer(X[tt == tv], float(tv))
        u, v = controls_by_time(self.controls_from_gradient, X, tt, dJ, self.game.m, self.game.l)
        return u.reshape(*lead, self.game.m), v.reshape(*lead, self.game.l)

    def node_gradient_value(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """``(ξ, ∂_x J)`` at all nodes at time ``t`` (linear in time between stored levels)."""
        xi = _time_lerp(self.times, self.values, t)
        g = _time_lerp(self.times, self.grad, t)
        return xi, -self.lam * g / xi[:, None]

    def summary(self, x, t: Any = None) -> dict:
        """``ξ, J, u*, v*`` at one state as a JSON-friendly dict."""
        x = np.asarray(x, dtype=float)
        u, v = self.controls(x, t)
        return dict(x=x.tolist(), t=float(self.times[0] if t is None else t), xi=float(self.xi(x, t)),
                    value=float(self.value(x, t)), u=np.asarray(u).tolist(), v=np.asarray(v).tolist())


class FailureProbability(GridField):
    """``P(exit before T | x(t) = x)`` under a closed loop, on a grid.

    Solves the Kolmogorov backward equation
    ``∂_t P + (f + G_u u + G_v v)ᵀ ∂_x P + ½ Tr(Σ Σᵀ ∂²_x P) = 0`` with ``P = 1``
    outside the safe set and ``P(·, T) = 0``; see
    :func:`saddlepath.pde.failure_probability`.

    Under ``policy="saddle"`` it also carries the exact saddle identity ``P* = ζ/ξ``
    (:meth:`saddle_reference`: two smooth solutions of the linear PDE (15), accurate where the
    Kolmogorov equation with the saddle drift leaks through an unresolved layer of ``log ξ``), and
    :meth:`probability` warns where the two disagree by more than
    :data:`~saddlepath.pde.resolution.IDENTITY_TOLERANCE` (relative)."""

    def __init__(self, game: Game, grid: Grid, times: np.ndarray, values: np.ndarray, info: dict,
                 solution: GridSolution | None = None, exit_weighted: GridField | None = None):
        super().__init__(game, grid, times, values, info)
        self.solution = solution
        self.exit_weighted = exit_weighted

    def saddle_reference(self, x, t: Any = None) -> np.ndarray:
        """``P*(x, t) = ζ/ξ`` with ``ζ = E[e^{−S/λ} 1{exit}]`` (SPEC §6), from the ``policy="saddle"`` check.

        ``ζ`` solves the PDE of ``ξ`` with the exit value ``q`` and the terminal value 0 (on the
        solution's grid and time steps); ``None`` for other policies."""
        if self.exit_weighted is None:
            return None
        return np.asarray(self.exit_weighted(x, t)) / np.asarray(self.solution.xi(x, t))

    def probability(self, x, t: Any = None) -> np.ndarray:
        """The failure probability at states ``x (..., n)`` and times ``t`` (default ``t0``).

        Under ``policy="saddle"``: a ``RuntimeWarning`` where it disagrees with :meth:`saddle_reference`
        by more than :data:`~saddlepath.pde.resolution.IDENTITY_TOLERANCE` (relative)."""
        p = self(x, t)
        if self.exit_weighted is not None:
            ref = self.saddle_reference(x, t)
            rel = np.abs(np.asarray(p) - ref) / np.maximum(ref, 1e-300)
            worst = np.unravel_index(int(np.argmax(rel)), np.shape(rel)) if np.ndim(rel) else ()
            if float(np.asarray(rel)[worst]) > IDENTITY_TOLERANCE:
                h = self.grid.h
                r = float(np.asarray(rel)[worst])
                warnings.warn(
                    f"pde.failure_probability(policy='saddle') = {float(np.asarray(p)[worst]):.4g} disagrees with the "
                    f"exact saddle identity P* = ζ/ξ = {float(ref[worst]):.4g} (relative {r:.3g} > "
                    f"{IDENTITY_TOLERANCE}) on this grid (h = {h.tolist()}): the Kolmogorov equation leaks through the "
                    f"boundary layer of log ξ (info['resolution']); at first order it needs h ≲ "
                    f"{(h * IDENTITY_TOLERANCE / r).tolist()}, or use FailureProbability.saddle_reference",
                    RuntimeWarning, stacklevel=2)
        return p
