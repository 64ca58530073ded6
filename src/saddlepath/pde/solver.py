"""Finite-difference solvers: the linear PDE (15) for ξ and the closed-loop failure probability."""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
import scipy.sparse as sp

from ..game import Game
from .evaluate import functions_of
from .grid import Grid, Stencils, build_grid, build_stencils
from .resolution import LAYER_PECLET_MAX
from .solution import FailureProbability, GridField, GridSolution
from .stepping import march

__all__ = ["solve", "failure_probability", "DEFAULT_STORE_BYTES"]

#: discretizations of the drift term
DRIFT_SCHEMES = ("upwind", "hybrid")

#: default memory budget for the stored time levels (node values and gradients)
DEFAULT_STORE_BYTES = 400e6

#: fractions of the horizon at which coefficients are probed for time dependence
_PROBE_FRACTIONS = (0.0, 0.381966, 0.723607, 1.0)


# ------------------------------------------------------------------ checks
def _check_dimension(game: Game) -> None:
    if game.n not in (1, 2, 3):
        raise ValueError(f"the PDE solver handles state dimensions 1 to 3; this game has n={game.n}")


def _probe_points(grid: Grid, count: int = 512) -> np.ndarray:
    U = grid.n_unknowns
    idx = np.unique(np.linspace(0, U - 1, min(count, U)).astype(np.int64))
    return grid.nodes[grid.unknown[idx]]


def _diffusion(game: Game, grid: Grid, probe_times: np.ndarray) -> tuple[Callable[[float], np.ndarray], bool]:
    """``A(t) = Σ Σᵀ`` as a function of time, and whether it depends on time.

    Raises ValueError if Σ depends on the state."""
    fns = functions_of(game)
    X = _probe_points(grid)
    mats = []
    for t in probe_times:
        S = fns.Sigma(X, float(t))
        A = np.einsum("pik,pjk->pij", S, S)
        scale = max(float(np.max(np.abs(A))), 1e-300)
        dev = float(np.max(np.abs(A - A[:1])))
        if dev > 1e-10 * scale:
            raise ValueError(
                "the PDE solver needs a state-independent Sigma: Sigma(x, t) Sigma(x, t)^T varies over the "
                f"grid by {dev:.3g} (relative {dev / scale:.2g}) at t={float(t):.4g}")
        mats.append(A[0])
    const = all(np.allclose(m, mats[0], rtol=0.0, atol=1e-14 * max(np.max(np.abs(mats[0])), 1e-300))
                for m in mats)
    if const:
        A0 = mats[0]
        return (lambda t: A0), False
    x0 = X[:1]

    def A_of(t: float) -> np.ndarray:
        S = fns.Sigma(x0, float(t))[0]
        return S @ S.T

    return A_of, True


def _varies_in_time(fn: Callable[[float], np.ndarray], probe_times: np.ndarray) -> bool:
    vals = [np.asarray(fn(float(t))) for t in probe_times]
    scale = max(max(float(np.max(np.abs(v))) if v.size else 0.0 for v in vals), 1e-300)
    return not all(np.allclose(v, vals[0], rtol=0.0, atol=1e-14 * scale) for v in vals)


def _maybe_constant(fn: Callable[[float], np.ndarray], probe_times: np.ndarray) -> Callable[[float], np.ndarray]:
    """``fn`` itself, or a constant function if ``fn`` does not vary at the probe times."""
    if _varies_in_time(fn, probe_times):
        return fn
    value = np.asarray(fn(float(probe_times[0])))
    return lambda t: value


def _time_levels(game: Game, time_steps: int | None) -> np.ndarray:
    N = game.steps if time_steps is None else int(time_steps)
    if N < 1:
        raise ValueError(f"time_steps must be a positive integer, got {time_steps}")
    return np.linspace(float(game.t0), float(game.T), N + 1)


def _store_levels(n_levels: int, per_level_bytes: float, store_every: int | None, budget: float) -> np.ndarray:
    if store_every is None:
        store_every = max(1, math.ceil(n_levels * per_level_bytes / budget))
    store_every = int(store_every)
    if store_every < 1:
        raise ValueError(f"store_every must be a positive integer, got {store_every}")
    levels = np.arange(0, n_levels, store_every)
    if levels[-1] != n_levels - 1:
        levels = np.append(levels, n_levels - 1)
    return levels


def _level_store(grid: Grid, times: np.ndarray, levels: np.ndarray, exit_value: float,
                 far: Callable[[float], np.ndarray], with_gradient: bool = True):
    """``(store, values, grads)``: the ``store(k, u)`` callback of a backward march and the arrays it fills.

    ``store(k, u)`` writes the node values at time ``times[k]`` (unknowns ``u``, ``exit_value`` at exit
    nodes, ``far(t)`` at far nodes) into ``values (L, N)`` and their gradient into ``grads (L, N, n)``
    (``None`` without ``with_gradient``) when ``k`` is one of the stored ``levels``; otherwise it does nothing."""
    slot = {int(k): i for i, k in enumerate(levels)}
    values = np.empty((levels.size, grid.size))
    grads = np.empty((levels.size, grid.size, grid.n)) if with_gradient else None
    template = np.empty(grid.size)
    template[grid.exit_mask] = exit_value

    def store(k: int, u: np.ndarray) -> None:
        j = slot.get(k)
        if j is None:
            return
        full = values[j]
        full[:] = template
        full[grid.far] = far(float(times[k]))
        full[grid.unknown] = u
        if grads is not None:
            grads[j] = grid.gradient(full, exit_value)

    return store, values, grads


def _far_fn(grid: Grid, far_value: Any, default: Callable[[np.ndarray], np.ndarray]) -> tuple[Callable, bool]:
    """Far-node values as a function of time, and whether they depend on time."""
    Xf = grid.nodes[grid.far]
    if grid.far.size == 0:
        return (lambda t: np.zeros(0)), False
    if far_value is None:
        v = np.asarray(default(Xf), dtype=float).reshape(-1)
        return (lambda t: v), False
    if callable(far_value):
        def fn(t: float) -> np.ndarray:
            return np.broadcast_to(np.asarray(far_value(Xf, float(t)), dtype=float), (grid.far.size,)).copy()
        return fn, True
    c = float(far_value)
    v = np.full(grid.far.size, c)
    return (lambda t: v), False


# --------------------------------------------------------------- assembly
def _drift_weights(st: Stencils, i: int, f: np.ndarray, Aii: float, drift_scheme: str) -> tuple[np.ndarray, np.ndarray]:
    """Weights of the forward and backward differences approximating ``f ∂_i``.

    ``"upwind"``: ``(f⁺, f⁻)``.  ``"hybrid"``: the second-order three-point
    difference ``(f a/(a+b), f b/(a+b))`` where it keeps the operator's
    off-diagonal entries along the axis non-negative (``A_ii + f a >= 0`` and
    ``A_ii − f b >= 0``, a cell Péclet number of at most 1) and both arms
    exist, upwind elsewhere."""
    wf, wb = np.maximum(f, 0.0), np.minimum(f, 0.0)
    if drift_scheme == "hybrid":
        a, b = st.left[i], st.right[i]
        ok = st.has_left[i] & st.has_right[i] & (Aii + f * a >= 0) & (Aii - f * b >= 0)
        wf = np.where(ok, f * a / (a + b), wf)
        wb = np.where(ok, f * b / (a + b), wb)
    return wf, wb


class _Assembler:
    """Fixed-sparsity assembly of ``L_aug = Σ_terms coefficient[row] · stencil``.

    The union sparsity pattern of all stencil terms is computed once; each
    assembly is then one weighted ``bincount`` over the stencil entries,
    split into the operator on the unknowns ``L (U, U)`` and the coupling to
    the boundary values ``B (U, n_aug − U)``."""

    def __init__(self, grid: Grid, terms: dict[str, sp.csr_matrix]):
        U, n_aug = grid.n_unknowns, grid.n_aug
        self.U = U
        rows, cols, data, self.slices = [], [], [], {}
        k = 0
        for name, M in terms.items():
            c = M.tocoo()
            rows.append(c.row.astype(np.int64))
            cols.append(c.col.astype(np.int64))
            data.append(c.data)
            self.slices[name] = slice(k, k + c.nnz)
            k += c.nnz
        self.rows = np.concatenate(rows)
        cols_ = np.concatenate(cols)
        self.data = np.concatenate(data)
        keys = self.rows * n_aug + cols_
        uniq, self.inverse = np.unique(keys, return_inverse=True)
        self.n_uniq = uniq.size
        ur, uc = uniq // n_aug, uniq % n_aug
        self.left = uc < U
        self.L_indices = uc[self.left]
        self.L_indptr = np.concatenate([[0], np.cumsum(np.bincount(ur[self.left], minlength=U))])
        self.B_indices = uc[~self.left] - U
        self.B_indptr = np.concatenate([[0], np.cumsum(np.bincount(ur[~self.left], minlength=U))])
        self.B_cols = n_aug - U

    def assemble(self, coefficients: dict[str, float | np.ndarray]) -> tuple[sp.csr_matrix, sp.csr_matrix]:
        """``(L, B)`` for per-term coefficients (a scalar or a per-row vector ``(U,)``)."""
        vals = np.zeros_like(self.data)
        for name, sl in self.slices.items():
            coef = coefficients.get(name)
            if coef is None:
                continue
            if np.ndim(coef) == 0:
                vals[sl] = self.data[sl] * float(coef)
            else:
                vals[sl] = self.data[sl] * np.asarray(coef)[self.rows[sl]]
        d = np.bincount(self.inverse, weights=vals, minlength=self.n_uniq)
        L = sp.csr_matrix((d[self.left], self.L_indices, self.L_indptr), shape=(self.U, self.U))
        B = sp.csr_matrix((d[~self.left], self.B_indices, self.B_indptr), shape=(self.U, self.B_cols))
        return L, B


def _cross_pairs(A_of: Callable[[float], np.ndarray], probe_times: np.ndarray, n: int) -> list[tuple[int, int]]:
    pairs = set()
    for t in probe_times:
        A = A_of(float(t))
        for i in range(n):
            for j in range(i + 1, n):
                if A[i, j] != 0:
                    pairs.add((i, j))
    return sorted(pairs)


def _backward(game: Game, grid: Grid, times: np.ndarray, *, drift: Callable[[float], np.ndarray],
              reaction: Callable[[float], np.ndarray] | None, A_of: Callable[[float], np.ndarray],
              exit_value: float, far: Callable[[float], np.ndarray], u_T: np.ndarray, scheme: str, rannacher: int,
              time_dependent: bool, fixed_matrix: bool, store_every: int | None, store_bytes: float,
              with_gradient: bool, probe_times: np.ndarray,
              drift_scheme: str = "upwind") -> tuple[np.ndarray, np.ndarray, np.ndarray | None, dict]:
    """March one backward problem; returns stored times, node values, gradients and info."""
    if drift_scheme not in DRIFT_SCHEMES:
        raise ValueError(f"drift_scheme must be one of {DRIFT_SCHEMES}, got {drift_scheme!r}")
    t_start = time.perf_counter()
    st = build_stencils(grid, _cross_pairs(A_of, probe_times, grid.n))
    U = grid.n_unknowns
    with_drift = time_dependent or any(np.any(drift(float(t)) != 0) for t in probe_times[:1])
    with_reaction = reaction is not None and (time_dependent or np.any(reaction(float(probe_times[0])) != 0))
    terms: dict[str, sp.csr_matrix] = {f"second{i}": st.second[i] for i in range(grid.n)}
    terms.update({f"cross{i}{j}": C for (i, j), C in st.cross.items()})
    if with_drift:
        terms.update({f"forward{i}": st.forward[i] for i in range(grid.n)})
        terms.update({f"backward{i}": st.backward[i] for i in range(grid.n)})
    if with_reaction:
        terms["eye"] = st.eye
    assembler = _Assembler(grid, terms)

    def system(t: float):
        A = A_of(t)
        coef: dict[str, float | np.ndarray] = {f"second{i}": 0.5 * A[i, i] for i in range(grid.n)}
        coef.update({f"cross{i}{j}": A[i, j] for (i, j) in st.cross})
        if with_drift:
            F = drift(t)
            for i in range(grid.n):
                coef[f"forward{i}"], coef[f"backward{i}"] = _drift_weights(st, i, F[:, i], float(A[i, i]),
                                                                           drift_scheme)
        if with_reaction:
            coef["eye"] = -reaction(t)
        L, B = assembler.assemble(coef)
        b = B @ np.concatenate([[exit_value], far(t)])
        return L, b

    per_level = grid.size * 8.0 * (1 + (grid.n if with_gradient else 0))
    levels = _store_levels(times.size, per_level, store_every, store_bytes)
    store, values, grads = _level_store(grid, times, levels, exit_value, far, with_gradient)
    t_setup = time.perf_counter() - t_start
    t0_ = time.perf_counter()
    _, stats = march(times, system, u_T, scheme=scheme, rannacher=rannacher, time_dependent=time_dependent,
                     fixed_matrix=fixed_matrix, store=store)
    info = dict(unknowns=U, nodes=grid.size, crossings=grid.crossings, time_steps=int(times.size - 1),
                dt=float(times[1] - times[0]), h=grid.h.tolist(), stored_levels=int(levels.size),
                scheme=scheme, rannacher=int(rannacher) if scheme == "cn" else 0, boundary=grid.boundary,
                drift_scheme=drift_scheme,
                far_field=grid.far_field, time_dependent=bool(time_dependent),
                seconds_setup=t_setup, seconds_march=time.perf_counter() - t0_, stepping=stats.to_dict())
    return times[levels], values, grads, info


def _prepare(game: Game, bounds, shape, time_steps, boundary, far_field):
    _check_dimension(game)
    grid = build_grid(game.safe_set, bounds, shape, boundary=boundary, far_field=far_field)
    if grid.n != game.n:
        raise ValueError(f"bounds has {grid.n} axes, the game's state has dimension {game.n}")
    times = _time_levels(game, time_steps)
    probe = float(game.t0) + np.asarray(_PROBE_FRACTIONS) * (float(game.T) - float(game.t0))
    return grid, times, probe


# ------------------------------------------------------------------ public
def solve(game: Game, bounds, shape, *, time_steps: int | None = None, scheme: str = "cn", rannacher: int = 2,
          boundary: str = "shortley-weller", far_field: str = "neumann", far_value: Any = None,
          time_dependent: bool | None = None, drift_scheme: str = "hybrid", store_every: int | None = None,
          store_bytes: float = DEFAULT_STORE_BYTES) -> GridSolution:
    """Solve the linear PDE (15) for ``ξ`` on a grid (a reference for the path-integral estimates).

    The backward problem

        −∂_t ξ = fᵀ∂_x ξ + ½ Tr(Σ Σᵀ ∂²_x ξ) − V ξ / λ     in the safe set, t < T,
        ξ = exp(−η/λ)   outside the safe set,     ξ(·, T) = exp(−ψ/λ),

    is discretized on the tensor grid of ``shape`` nodes over the box
    ``bounds``, with ``λ = game.lam``:

    * **space**: the drift takes the second-order central difference wherever
      the cell Péclet number is at most 1, which keeps the scheme monotone, and
      is upwinded elsewhere (``drift_scheme="hybrid"``, the default; ``"upwind"``
      upwinds it everywhere: first order where ``f ≠ 0``, 0.8 % off in ``J`` at
      801 nodes on a 1-D game with a linear drift, docs: PDE references); the diagonal of
      ``Σ Σᵀ`` uses the three-point second difference and its off-diagonal
      entries the four-point central cross difference (second order);
    * **boundary of the safe set**: with ``boundary="shortley-weller"`` every
      stencil arm that leaves the safe set is cut at the boundary, located by
      bisection on ``game.safe_set.signed_distance`` along the grid edge, and
      reads the Dirichlet value ``exp(−η/λ)`` there (Shortley--Weller: second
      order overall for the pure-diffusion stencils; the cross-difference and
      upwind arms reading an exit node are first order).
      ``boundary="nodes"`` only marks nodes with ``signed_distance <= 0`` as
      Dirichlet nodes (the boundary moves to the grid: first order);
    * **far field** (faces of the box where the safe set is unbounded, e.g.
      pursuit--evasion's ``‖x‖ > ρ``): ``far_field="neumann"`` imposes a zero
      normal derivative (the stencil is mirrored; upwind drift across the face
      is dropped), ``far_field="dirichlet"`` holds the safe nodes on the faces
      at ``far_value`` (default ``exp(−ψ/λ)``, the value with no exit and no
      running cost; or a float, or a callable ``(X (P, n), t) -> (P,)``).
      Either is an approximation whose effect decays with the distance from
      the region of interest to the faces: check it by enlarging ``bounds``;
    * **time**: ``time_steps`` equal steps from ``t0`` to ``T`` (default
      ``game.steps``, i.e. ``Δ = game.dt``), Crank--Nicolson with a
      Rannacher start (``scheme="cn"``, second order) or backward Euler
      (``scheme="be"``).  With time-independent ``f``, ``V``, ``Σ`` the
      sparse matrix is factorized once (:func:`scipy.sparse.linalg.splu`);
      time-dependent coefficients are detected by probing ``f, V, Σ`` at four
      times (or forced with ``time_dependent``) and then handled by
      defect correction with refactorization on demand
      (:mod:`saddlepath.pde.stepping`).

    Parameters
    ----------
    game : Game
        A game of state dimension 1 to 3 with state-independent ``Σ``.
    bounds : array_like, shape (n, 2)
        The computational box ``(lo, hi)`` per axis.
    shape : sequence of int
        Nodes per axis (end points included).
    time_steps : int, optional
        Number of time steps (default ``game.steps``).
    scheme : {"cn", "be"}
        Time stepping.
    rannacher : int
        Crank--Nicolson steps next to ``T`` replaced by backward Euler half steps.
    boundary : {"shortley-weller", "nodes"}
        Treatment of the safe set's boundary (above).
    far_field : {"neumann", "dirichlet"}
        Condition on the faces of the box (above).
    far_value : float or callable, optional
        Dirichlet far-field value of ``ξ``.
    time_dependent : bool, optional
        Force (or forbid) re-assembly of the operator every step.
    drift_scheme : {"upwind", "hybrid"}
        Discretization of the drift term (above).
    store_every : int, optional
        Keep every ``store_every``-th time level (plus ``T``); by default all
        levels that fit ``store_bytes``.
    store_bytes : float
        Memory budget of the stored levels when ``store_every`` is not given.

    Returns
    -------
    GridSolution
        ``ξ`` and ``∂_x ξ`` at the nodes and stored levels, with interpolating
        ``xi``, ``value``, ``controls``.

    Raises
    ------
    ValueError
        For games of dimension above 3, state-dependent ``Σ``, or inconsistent
        ``bounds``/``shape``.
    LinearizationError
        When no constant ``λ`` exists (Assumption 1).
    """
    grid, times, probe = _prepare(game, bounds, shape, time_steps, boundary, far_field)
    A_of, A_time = _diffusion(game, grid, probe)
    lam = float(game.lam)
    exit_value = math.exp(-float(game.eta) / lam)
    fns = functions_of(game)
    Xu = grid.nodes[grid.unknown]

    def drift(t: float) -> np.ndarray:
        return fns.drift(Xu, t)

    def reaction(t: float) -> np.ndarray:
        return fns.state_cost(Xu, t) / lam

    far, far_time = _far_fn(grid, far_value, lambda X: np.exp(-fns.terminal_cost(X) / lam))
    if time_dependent is None:
        coef_time = A_time or _varies_in_time(drift, probe) or _varies_in_time(reaction, probe)
    else:
        coef_time = bool(time_dependent)
    u_T = np.exp(-fns.terminal_cost(Xu) / lam)
    t_all = time.perf_counter()
    ts, values, grads, info = _backward(
        game, grid, times, drift=drift, reaction=reaction, A_of=A_of, exit_value=exit_value, far=far, u_T=u_T,
        scheme=scheme, rannacher=rannacher, time_dependent=coef_time or far_time, fixed_matrix=not coef_time,
        store_every=store_every, store_bytes=store_bytes, with_gradient=True, probe_times=probe,
        drift_scheme=drift_scheme)
    info.update(problem="xi", lam=lam, exit_value=exit_value, bounds=np.asarray(bounds, float).tolist(),
                shape=list(grid.shape), seconds=time.perf_counter() - t_all)
    return _recorded(GridSolution(game, grid, ts, values, grads, info, lam=lam, exit_value=exit_value))


Policy = Any  # "saddle" | "none" | GridSolution | callable (X, t) -> (u, v)


def failure_probability(game: Game, bounds, shape, policy: Policy = "saddle", *,
                        solution: GridSolution | None = None, time_steps: int | None = None, scheme: str = "cn",
                        rannacher: int = 2, boundary: str = "shortley-weller", far_field: str = "neumann",
                        far_value: Any = 0.0, drift_scheme: str = "upwind", store_every: int | None = None,
                        store_bytes: float = DEFAULT_STORE_BYTES) -> FailureProbability:
    """Probability of leaving the safe set before ``T`` under a closed loop, by PDE.

    Solves the Kolmogorov backward equation of the closed-loop process
    ``dx = (f + G_u u + G_v v) dt + Σ dw``,

        −∂_t P = (f + G_u u + G_v v)ᵀ ∂_x P + ½ Tr(Σ Σᵀ ∂²_x P),
        P = 1 outside the safe set,      P(·, T) = 0,

    with the discretization of :func:`solve` (Shortley--Weller boundary, far field, Crank--Nicolson/Rannacher),
    the closed-loop drift upwinded by default: a policy read off a grid is rough near the walls, where
    central differences (``drift_scheme="hybrid"``, :func:`solve`'s default) moved the cross-axes game's
    failure probability by 7 % on 31² nodes and converged no faster.

    Parameters
    ----------
    game : Game
        Dimension 1 to 3, state-independent ``Σ``.
    bounds, shape :
        The grid, as in :func:`solve`.
    policy : {"saddle", "none"}, GridSolution or callable
        ``"saddle"``: the exact saddle point ``(u*, v*)`` of the PDE solution
        (``solution``, or one computed by :func:`solve` on the same grid and
        time steps with the same options); a :class:`GridSolution`: its
        saddle point; ``"none"``: ``u = v = 0``; a callable
        ``policy(X, t) -> (u, v)`` with ``X (P, n)`` the grid's unknown nodes
        and ``t`` a float, returning ``u (P, m)`` and ``v (P, l)`` (``v`` may be
        ``None`` without an adversary).  When the solution lives on the same
        grid, the saddle point is read at the nodes (second-order gradients,
        linear in time between stored levels); otherwise it is interpolated.
    solution : GridSolution, optional
        The ``ξ`` solution for ``policy="saddle"``.
    far_value : float or callable
        Dirichlet far-field value of ``P`` (``far_field="dirichlet"``); default 0.
    time_steps, scheme, rannacher, boundary, far_field, drift_scheme, store_every, store_bytes :
        As in :func:`solve`.

    Returns
    -------
    FailureProbability
        ``probability(x, t)`` (interpolated), node values in ``values``.
    """
    grid, times, probe = _prepare(game, bounds, shape, time_steps, boundary, far_field)
    fns = functions_of(game)
    A_of, A_time = _diffusion(game, grid, probe)
    Xu = grid.nodes[grid.unknown]
    if isinstance(policy, GridSolution):
        solution, policy = policy, "saddle"
    if isinstance(policy, str) and policy not in ("saddle", "none"):
        raise ValueError(f"policy must be 'saddle', 'none', a GridSolution or a callable, got {policy!r}")

    base_f = _maybe_constant(lambda t: fns.drift(Xu, t), probe)
    Gu_of = _maybe_constant(lambda t: fns.G_u(Xu, t), probe)
    Gv_of = _maybe_constant(lambda t: fns.G_v(Xu, t), probe) if game.has_adversary else None

    def closed_loop(t: float, u: np.ndarray, v: np.ndarray | None) -> np.ndarray:
        F = base_f(t) + np.sum(Gu_of(t) * u[:, None, :], axis=2)
        if Gv_of is not None:
            F = F + np.sum(Gv_of(t) * v[:, None, :], axis=2)
        return F

    t_sol = 0.0
    if policy == "none":
        drift = base_f
        coef_time = A_time or _varies_in_time(drift, probe)
    elif policy == "saddle":
        if solution is None:
            t_ = time.perf_counter()
            solution = solve(game, bounds, shape, time_steps=time_steps, scheme=scheme, rannacher=rannacher,
                             boundary=boundary, far_field=far_field, drift_scheme=drift_scheme,
                             store_every=store_every, store_bytes=store_bytes)
            t_sol = time.perf_counter() - t_
        if solution.game is not game:
            raise ValueError("the GridSolution belongs to another game")
        sol = solution
        same = sol.grid.same_as(grid)

        def drift(t: float) -> np.ndarray:
            if same:
                _, dJ = sol.node_gradient_value(t)
                dJ = dJ[grid.unknown]
            else:
                dJ = sol.grad_value(Xu, t)
            u, v = sol.controls_from_gradient(Xu, t, dJ, Gu=Gu_of(t), Gv=Gv_of(t) if Gv_of else None)
            return closed_loop(t, u, v)
        coef_time = True
    elif callable(policy):
        U = Xu.shape[0]

        def drift(t: float) -> np.ndarray:
            u, v = policy(Xu, float(t))
            u = np.asarray(u, dtype=float)
            if u.shape != (U, game.m):
                raise ValueError(f"policy returned u of shape {u.shape}, expected {(U, game.m)}")
            if game.has_adversary:
                if v is None:
                    raise ValueError("policy returned v=None for a game with an adversary")
                v = np.asarray(v, dtype=float)
                if v.shape != (U, game.l):
                    raise ValueError(f"policy returned v of shape {v.shape}, expected {(U, game.l)}")
            return closed_loop(t, u, v)
        coef_time = True
    else:
        raise TypeError(f"policy must be 'saddle', 'none', a GridSolution or a callable, got {type(policy).__name__}")

    far, far_time = _far_fn(grid, far_value, lambda X: np.zeros(X.shape[0]))
    t_all = time.perf_counter()
    ts, values, _, info = _backward(
        game, grid, times, drift=drift, reaction=None, A_of=A_of, exit_value=1.0, far=far,
        u_T=np.zeros(grid.n_unknowns), scheme=scheme, rannacher=rannacher, time_dependent=coef_time or far_time,
        fixed_matrix=not coef_time, store_every=store_every, store_bytes=store_bytes, with_gradient=False,
        probe_times=probe, drift_scheme=drift_scheme)
    info.update(problem="failure_probability", policy=policy if isinstance(policy, str) else "callable",
                bounds=np.asarray(bounds, float).tolist(), shape=list(grid.shape),
                seconds=time.perf_counter() - t_all, seconds_xi_solution=t_sol)
    return _saddle_checked(FailureProbability(game, grid, ts, values, info), solution if policy == "saddle" else None)


# ------------------------------------------------------------------ resolution checks (SPEC §7)
def _recorded(sol: GridSolution) -> GridSolution:
    """``sol`` with its boundary-layer check (:attr:`GridSolution.resolution`) summarised in ``info``."""
    sol.info["resolution"] = sol.resolution.summary()
    return sol


def _exit_weighted(sol: GridSolution) -> GridField:
    """``ζ = E[e^{−S/λ} 1{exit}]`` on the solution's grid and time steps: the PDE of ``ξ`` with the exit
    value ``q`` and the terminal value 0 (0 on Dirichlet far-field faces: no exit there)."""
    game, grid, info = sol.game, sol.grid, sol.info
    times = _time_levels(game, info["time_steps"])
    probe = float(game.t0) + np.asarray(_PROBE_FRACTIONS) * (float(game.T) - float(game.t0))
    A_of, A_time = _diffusion(game, grid, probe)
    fns = functions_of(game)
    Xu = grid.nodes[grid.unknown]

    def drift(t: float) -> np.ndarray:
        return fns.drift(Xu, t)

    def reaction(t: float) -> np.ndarray:
        return fns.state_cost(Xu, t) / sol.lam

    far, _ = _far_fn(grid, 0.0, lambda X: np.zeros(X.shape[0]))
    coef_time = bool(info["time_dependent"]) or A_time or _varies_in_time(drift, probe)
    ts, values, _, zinfo = _backward(
        game, grid, times, drift=drift, reaction=reaction, A_of=A_of, exit_value=sol.exit_value, far=far,
        u_T=np.zeros(grid.n_unknowns), scheme=info["scheme"], rannacher=info["rannacher"],
        time_dependent=coef_time, fixed_matrix=not coef_time, store_every=None, store_bytes=DEFAULT_STORE_BYTES,
        with_gradient=False, probe_times=probe, drift_scheme=info["drift_scheme"])
    return GridField(game, grid, ts, values, dict(zinfo, problem="exit_weighted_xi"))


def _saddle_checked(fp: FailureProbability, sol: GridSolution | None) -> FailureProbability:
    """The ``policy="saddle"`` checks, recorded in ``info["resolution"]``: the wall Péclet number of the
    saddle drift at ``t0`` on this grid (a ``RuntimeWarning`` naming the spacing it would need above
    :data:`~saddlepath.pde.resolution.LAYER_PECLET_MAX`), and the disagreement with the exact identity
    ``P* = ζ/ξ`` at the unknowns at ``t0`` (which :meth:`FailureProbability.probability` checks per read)."""
    if sol is None:
        return fp
    grid, t0 = fp.grid, float(fp.times[0])
    layer = sol.resolution.at_level(0)
    scale = float(np.max(grid.h / sol.grid.h))  # the leak is set by the Kolmogorov grid's spacing
    pe = layer["peclet"] * scale
    h_needed = grid.h * min(1.0, LAYER_PECLET_MAX / pe) if pe > 0 else grid.h
    zeta = _exit_weighted(sol)
    out = FailureProbability(fp.game, grid, fp.times, fp.values, fp.info, solution=sol, exit_weighted=zeta)
    X = grid.nodes[grid.unknown]
    ref = zeta(X, t0) / sol.xi(X, t0)
    rel = np.abs(fp.values[0, grid.unknown] - ref) / np.maximum(ref, 1e-300)
    worst = int(np.argmax(rel))
    identity = dict(max_relative=float(rel[worst]), at=X[worst].tolist(), median_relative=float(np.median(rel)))
    out.info["resolution"] = dict(layer, peclet=pe, h=grid.h.tolist(), h_needed=h_needed.tolist(),
                                  resolved=bool(pe <= LAYER_PECLET_MAX), identity=identity)
    if pe > LAYER_PECLET_MAX:
        warnings.warn(
            f"pde.failure_probability(policy='saddle'): the grid (h = {grid.h.tolist()}) does not resolve the boundary "
            f"layer of log ξ at t0 = {t0:.4g}: the saddle drift's cell Péclet number at the wall h|∂log ξ| = {pe:.3g} > "
            f"{LAYER_PECLET_MAX} (layer width δ = {layer['width']:.3g} at x = {layer.get('at')}); resolving it needs "
            f"h ≲ {h_needed.tolist()}.  Here the result disagrees with the exact identity P* = ζ/ξ by up to a "
            f"relative {identity['max_relative']:.3g} (at x = {identity['at']}); FailureProbability.saddle_reference "
            f"gives ζ/ξ", RuntimeWarning, stacklevel=3)
    return out
