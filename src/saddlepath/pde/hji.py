"""The nonlinear HJI (Isaacs) equation on a grid: a value reference that needs no λ.

For games of state dimension 1 or 2 with a state-independent ``Σ``, :func:`solve_hji` solves

    −∂_t J = V + fᵀ∇J − ½ ∇Jᵀ M ∇J + ½ Tr(Σ Σᵀ ∇²J)     in the safe set, t < T,
    J = η  outside (and on the boundary of) the safe set,     J(·, T) = ψ,
    M = G_u R_u⁻¹ G_uᵀ − G_v R_v⁻¹ G_vᵀ,

the Isaacs min–max in closed form (``u* = −R_u⁻¹G_uᵀ∇J``, ``v* = R_v⁻¹G_vᵀ∇J``).  Nothing here
uses λ: ``M`` may be indefinite or singular (an adversary stronger than the agent, players on
different axes) and ``Σ Σᵀ`` need not be proportional to it (noise where no control acts), the
games outside Assumption 1 for which :func:`saddlepath.pde.solve` does not apply.

The scheme, and why
-------------------
* **Hamiltonian**: ``H(x, p) = V + fᵀp − ½ pᵀMp`` at the central gradient ``p̄`` (the
  three-point difference on the possibly unequal Shortley--Weller arms ``a``, ``b``), plus a
  local Lax--Friedrichs viscosity ``ν_i (p⁺_i − p⁻_i)/2`` per axis, ``p^±`` the one-sided
  differences.  ``ν_i = max(0, 2α_i max(a, b)/(a+b) − 2A_ii/(a+b))`` with
  ``α_i = max |∂H/∂p_i|`` over the box spanned by ``p⁻`` and ``p⁺`` (``∂H/∂p = f − Mp`` is
  affine, so its extremes sit at the box's corners) and ``A = Σ Σᵀ``: the viscosity adds only
  what the physical diffusion lacks.  Where the cell Péclet number ``|∂H/∂p_i| h/A_ii`` is at
  most 1 (on a fine enough grid, everywhere the axis carries noise and ``J`` is smooth) it is
  zero and the scheme is central, second order; elsewhere (no noise on the axis, the layer at
  the boundary next to ``T``) it is the local Lax--Friedrichs flux, first order.
* **Monotone**: every neighbour's coefficient in the discrete operator ``F`` is non-negative, so
  ``F`` is non-decreasing in the neighbours' values.  With ``ν`` frozen that is the choice of ``ν``
  above; with ``ν`` a function of the neighbours (through ``α``) it is the monotonicity of the
  local Lax--Friedrichs flux (Osher & Shu, SIAM J. Numer. Anal. 28, 1991), which holds axis by axis
  when ``M`` is diagonal (``∂H/∂p_i`` depends on ``p_i`` alone; all the examples).  An
  off-diagonal ``M`` couples the axes' bounds, and the mixed second differences of correlated
  noise (``A_ij ≠ 0``) are central, as in :func:`~saddlepath.pde.solve`: neither is monotone.
* **Time**: implicit, so ``Δt`` is bound neither by ``h²`` (diffusion) nor by ``h/|∂H/∂p|`` (the
  Hamiltonian, steep next to the boundary near ``T``).  ``scheme="be"`` (default): backward
  Euler, monotone for every ``Δt`` (Newton's matrix ``I − Δt ∂F`` is an M-matrix), first order.
  ``scheme="tr-bdf2"``: the L-stable second-order TR-BDF2 (a trapezoidal stage to ``γΔt``, a BDF2
  stage, ``γ = 2 − √2``), its first ``rannacher`` steps replaced by two backward Euler half steps
  each; not monotone, but L-stable: Crank--Nicolson, tried first, left a stiff mode at a node a
  few per cent of ``h`` from an obstacle alternating above ``η`` from step to step.  At ``T`` the
  data jump from ``ψ`` to ``η`` at the boundary: equal steps cost the second-order scheme its order
  (about 1.1 measured), so the time levels are graded towards ``T`` (:func:`graded_times`,
  ``γ_t = 3`` for TR-BDF2, 2 for backward Euler).  Each step's nonlinear system is solved by a
  damped Newton method (:func:`_newton`).
* **Convergence**: a monotone, stable (the discrete maximum principle bounds ``J`` by its data)
  and consistent scheme converges to the viscosity solution (Barles & Souganidis, Asymptotic
  Anal. 4, 1991): with ``"be"`` that is the guarantee; ``"tr-bdf2"`` is checked against it and
  against closed forms.  Measured orders (docs/pde.md): space 2 (1.7--1.9 on the grids used, the
  layer at the boundary next to ``T`` acting like ``h² log(1/h)``), time 1.01 for ``"be"``, 2.0
  for ``"tr-bdf2"``.
* **Boundary**: Dirichlet ``η`` at the safe set's boundary on Shortley--Weller cut arms (the
  boundary located by bisection, :func:`~saddlepath.pde.build_grid`); faces of the box get a
  zero normal derivative (``far_field="neumann"``, for unbounded safe sets) or a Dirichlet
  value (``far_field="dirichlet"``, default ``ψ``), as in :func:`~saddlepath.pde.solve`.

Example
-------
>>> from saddlepath import pde
>>> from saddlepath.examples import strong_adversary
>>> sol = pde.solve_hji(strong_adversary(), bounds=[(-1.0, 1.0)], shape=(201,), time_steps=200)
>>> sol.value([0.25]), sol.controls([0.25])  # doctest: +SKIP
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from ..game import Game
from .evaluate import functions_of
from .grid import Grid, build_grid, build_stencils
from .solution import GridField, _time_lerp, controls_by_time
from .solver import (
    _PROBE_FRACTIONS,
    DEFAULT_STORE_BYTES,
    _cross_pairs,
    _diffusion,
    _far_fn,
    _level_store,
    _maybe_constant,
    _store_levels,
    _varies_in_time,
)

__all__ = ["solve_hji", "HJISolution", "HJI_SCHEMES", "graded_times"]

#: time stepping of :func:`solve_hji`
HJI_SCHEMES = ("be", "tr-bdf2")

#: TR-BDF2's stage fraction 2 − √2 (both stages then share the shift c = γΔt/2)
TRBDF2_GAMMA = 2.0 - np.sqrt(2.0)


# ------------------------------------------------------------------ the grid's operators
@dataclass
class _Operators:
    """Sparse ``(U, n_aug)`` stencils on the augmented vector ``[J_unknowns, η, far values]``.

    ``central[i]``, ``forward[i]``, ``backward[i]``: the three-point, right and left differences
    along axis ``i`` (a mirrored arm reads the opposite one: zero normal derivative); ``jump[i]
    = forward[i] − backward[i]``; ``visc_arm[i] = 2 max(a, b)/(a + b)`` and ``visc_diff[i] =
    2/(a + b)`` the arms' factors in the viscosity; ``second``, ``cross`` the diffusion stencils
    of :func:`~saddlepath.pde.grid.build_stencils`; ``newton`` builds Newton's matrix."""

    central: list
    forward: list
    backward: list
    jump: list
    visc_arm: np.ndarray
    visc_diff: np.ndarray
    second: list
    cross: dict
    newton: _NewtonMatrix


class _NewtonMatrix:
    """``I − c Σ_terms diag(coef_term) S_term`` on the unknowns' columns, on a fixed CSC pattern.

    The pattern (the union of the terms' entries and the diagonal) is sorted once; each matrix
    is then one weighted ``bincount``."""

    def __init__(self, U: int, terms: dict[str, sp.csr_matrix]):
        rows, cols, data, self.slices = [np.arange(U)], [np.arange(U)], [np.ones(U)], {}
        k = U
        for name, S in terms.items():
            c = S.tocoo()
            keep = c.col < U
            rows.append(c.row[keep].astype(np.int64))
            cols.append(c.col[keep].astype(np.int64))
            data.append(c.data[keep])
            self.slices[name] = slice(k, k + int(keep.sum()))
            k += int(keep.sum())
        self.U = U
        self.rows = np.concatenate(rows)
        self.data = np.concatenate(data)
        uniq, self.inverse = np.unique(np.concatenate(cols) * U + self.rows, return_inverse=True)
        self.n_uniq = uniq.size
        self.indices = (uniq % U).astype(np.int32)
        self.indptr = np.concatenate([[0], np.cumsum(np.bincount(uniq // U, minlength=U))]).astype(np.int32)

    def matrix(self, coef: dict[str, Any], c: float) -> sp.csc_matrix:
        """``I − c L`` for per-term coefficients (a scalar or a per-row vector)."""
        w = self.data.copy()
        for name, sl in self.slices.items():
            k = coef.get(name)
            if k is None:
                w[sl] = 0.0
            elif np.ndim(k) == 0:
                w[sl] *= -c * float(k)
            else:
                w[sl] *= -c * np.asarray(k)[self.rows[sl]]
        vals = np.bincount(self.inverse, weights=w, minlength=self.n_uniq)
        return sp.csc_matrix((vals, self.indices, self.indptr), shape=(self.U, self.U))


def _mirrored_arms(grid: Grid, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Arm lengths ``a, b`` and columns of axis ``i``, a missing arm replaced by the opposite one."""
    a, b = grid.arm_dist[i, 0].copy(), grid.arm_dist[i, 1].copy()
    cl, cr = grid.arm_col[i, 0].copy(), grid.arm_col[i, 1].copy()
    ml, mr = cl < 0, cr < 0
    a[ml], cl[ml] = b[ml], cr[ml]
    b[mr], cr[mr] = a[mr], cl[mr]
    if np.any(cl < 0) or np.any(cr < 0):
        raise ValueError("a node has no neighbour on either side along an axis")
    return a, b, cl, cr


def _three_point(grid: Grid, cl: np.ndarray, cr: np.ndarray, wl, w0, wr) -> sp.csr_matrix:
    """``wl u_left + w0 u + wr u_right`` as a ``(U, n_aug)`` matrix."""
    U = grid.n_unknowns
    r = np.arange(U)
    ones = np.ones(U)
    vals = np.concatenate([wl * ones, w0 * ones, wr * ones])
    return sp.csr_matrix((vals, (np.concatenate([r, r, r]), np.concatenate([cl, r, cr]))), shape=(U, grid.n_aug))


def _operators(grid: Grid, cross_pairs: list[tuple[int, int]]) -> _Operators:
    """The stencils of :class:`_Operators` and Newton's matrix pattern."""
    st = build_stencils(grid, cross_pairs)
    central, forward, backward, jump, varm, vdiff = [], [], [], [], [], []
    for i in range(grid.n):
        a, b, cl, cr = _mirrored_arms(grid, i)
        central.append(_three_point(grid, cl, cr, -b / (a * (a + b)), (b - a) / (a * b), a / (b * (a + b))))
        forward.append(_three_point(grid, cl, cr, 0.0, -1.0 / b, 1.0 / b))
        backward.append(_three_point(grid, cl, cr, -1.0 / a, 1.0 / a, 0.0))
        jump.append((forward[-1] - backward[-1]).tocsr())
        varm.append(2.0 * np.maximum(a, b) / (a + b))
        vdiff.append(2.0 / (a + b))
    terms: dict[str, sp.csr_matrix] = {}
    for i in range(grid.n):
        terms[f"central{i}"] = central[i]
        terms[f"jump{i}"] = jump[i]
        terms[f"second{i}"] = st.second[i]
        terms[f"forward{i}"] = forward[i]
        terms[f"backward{i}"] = backward[i]
    terms.update({f"cross{i}{j}": C for (i, j), C in st.cross.items()})
    return _Operators(central=central, forward=forward, backward=backward, jump=jump, visc_arm=np.array(varm),
                      visc_diff=np.array(vdiff), second=st.second, cross=st.cross,
                      newton=_NewtonMatrix(grid.n_unknowns, terms))


# ------------------------------------------------------------------ the game's coefficients
class _Coefficients:
    """``f``, ``V``, ``M`` at the unknowns and ``A = Σ Σᵀ`` as functions of time (constants once)."""

    def __init__(self, game: Game, grid: Grid, probe: np.ndarray, A_of: Callable[[float], np.ndarray],
                 A_time: bool):
        fns = functions_of(game)
        Xu = grid.nodes[grid.unknown]
        Ru_inv = np.linalg.inv(game.R_u_matrix)
        Rv_inv = np.linalg.inv(game.R_v_matrix) if game.has_adversary else None

        def M_of(t: float) -> np.ndarray:
            Gu = fns.G_u(Xu, t)
            M = np.einsum("pim,mk,pjk->pij", Gu, Ru_inv, Gu)
            if Rv_inv is not None:
                Gv = fns.G_v(Xu, t)
                M = M - np.einsum("pim,mk,pjk->pij", Gv, Rv_inv, Gv)
            return M

        self.f = _maybe_constant(lambda t: fns.drift(Xu, t), probe)
        self.V = _maybe_constant(lambda t: fns.state_cost(Xu, t), probe)
        self.M = _maybe_constant(M_of, probe)
        self.A = A_of
        self.time_dependent = A_time or any(_varies_in_time(g, probe) for g in (self.f, self.V, self.M))
        self.terminal = fns.terminal_cost(Xu)


def _diffusion_operator(ops: _Operators, A: np.ndarray) -> sp.csr_matrix:
    """``½ Σ_i A_ii ∂²_i + Σ_{i<j} A_ij ∂_i∂_j`` on the augmented vector."""
    L = 0.5 * A[0, 0] * ops.second[0]
    for i in range(1, len(ops.second)):
        L = L + 0.5 * A[i, i] * ops.second[i]
    for (i, j), C in ops.cross.items():
        L = L + A[i, j] * C
    return L.tocsr()


# ------------------------------------------------------------------ one time level
def _compact(x: np.ndarray) -> float | np.ndarray:
    """A float where the node values ``x (U,)`` are all equal (cheaper arithmetic), else ``x``."""
    return float(x[0]) if x.size and np.all(x == x[0]) else x


def _columns(f: np.ndarray) -> list:
    """``f (U, n)`` as a list of per-axis columns (:func:`_compact`)."""
    return [_compact(f[:, i]) for i in range(f.shape[1])]


def _entries(M: np.ndarray) -> list:
    """``M (U, n, n)`` as nested lists of per-entry node values (:func:`_compact`)."""
    return [[_compact(M[:, i, k]) for k in range(M.shape[2])] for i in range(M.shape[1])]


@dataclass
class _Level:
    """The coefficients at one time: ``f`` and ``M`` per axis and entry (floats where constant
    over the nodes), ``V (U,)``, ``A (n, n)``, the diffusion operator and the tail ``[η, far
    values]`` of the augmented vector."""

    f: list
    V: np.ndarray
    M: list
    A: np.ndarray
    diffusion: sp.csr_matrix
    tail: np.ndarray


def _axis_viscosity(ops: _Operators, lv: _Level, i: int, pf: list, pb: list, jacobian: bool):
    """The viscosity ``ν_i (U,)`` of axis ``i`` and, with ``jacobian``, the weights of ``dν_i`` on
    the one-sided differences ``pf_k``, ``pb_k`` (``{k: (on pf_k, on pb_k)}``).

    ``α_i = max |∂H/∂p_i|`` over the box spanned by ``pb`` and ``pf``: ``∂H/∂p_i = f_i − Σ_k M_ik
    p_k`` is affine, so its extremes take each ``p_k`` at an end of ``[lo_k, hi_k]`` by the sign
    of ``M_ik``, and ``dα_i = −sign · Σ_k M_ik d(the end taken)``."""
    c_max = c_min = lv.f[i]
    ends = []
    for k in range(len(pf)):
        Mik = lv.M[i][k]
        if np.ndim(Mik) == 0 and Mik == 0.0:
            continue
        pos = Mik >= 0
        f_is_lo = pf[k] <= pb[k]
        lo, hi = np.minimum(pf[k], pb[k]), np.maximum(pf[k], pb[k])
        c_max = c_max - Mik * np.where(pos, lo, hi)  # p_k minimizing M_ik p_k
        c_min = c_min - Mik * np.where(pos, hi, lo)
        ends.append((k, Mik, np.where(pos, f_is_lo, ~f_is_lo)))  # whether the minimizer is pf_k
    use_max = np.abs(c_max) >= np.abs(c_min)
    alpha = np.where(use_max, np.abs(c_max), np.abs(c_min))
    nu = np.maximum(0.0, alpha * ops.visc_arm[i] - lv.A[i, i] * ops.visc_diff[i])
    if not jacobian:
        return nu, {}
    sign = np.where(use_max, np.sign(c_max), np.sign(c_min))
    w = -0.5 * (pf[i] - pb[i]) * ops.visc_arm[i] * (nu > 0) * sign
    weights = {}
    for k, Mik, min_is_f in ends:
        reads_f = np.where(use_max, min_is_f, ~min_is_f)
        wk = w * Mik
        weights[k] = (wk * reads_f, wk * ~reads_f)
    return nu, weights


def _operator(ops: _Operators, lv: _Level, u: np.ndarray, jacobian: bool = True):
    """The discrete HJI operator ``F(J)`` at the unknowns ``u``, the coefficients of its Jacobian
    ``∂F/∂u`` (for :class:`_NewtonMatrix`; exact where ``F`` is differentiable, the viscosity's
    dependence on ``u`` included) and the fraction of (node, axis) pairs with viscosity."""
    aug = np.concatenate([u, lv.tail])
    n = len(ops.central)
    pc = [D @ aug for D in ops.central]
    pf = [D @ aug for D in ops.forward]
    pb = [D @ aug for D in ops.backward]
    Mp = [sum(lv.M[i][k] * pc[k] for k in range(n)) for i in range(n)]
    F = lv.V + lv.diffusion @ aug
    coef: dict[str, Any] = {}
    active = 0.0
    for i in range(n):
        F = F + (lv.f[i] - 0.5 * Mp[i]) * pc[i]
        nu, weights = _axis_viscosity(ops, lv, i, pf, pb, jacobian)
        F = F + 0.5 * nu * (pf[i] - pb[i])
        active += float(np.mean(nu > 0)) / n
        if jacobian:
            coef[f"central{i}"] = lv.f[i] - Mp[i]
            coef[f"jump{i}"] = 0.5 * nu
            coef[f"second{i}"] = 0.5 * lv.A[i, i]
            for k, (on_f, on_b) in weights.items():
                coef[f"forward{k}"] = coef.get(f"forward{k}", 0.0) + on_f
                coef[f"backward{k}"] = coef.get(f"backward{k}", 0.0) + on_b
    coef.update({f"cross{i}{j}": lv.A[i, j] for (i, j) in ops.cross})
    return F, (coef if jacobian else None), active


@dataclass
class _NewtonStats:
    """Work done by the Newton iterations."""

    iterations: int = 0
    most: int = 0
    solves: int = 0
    factorizations: int = 0
    sweeps: int = 0
    viscous: float = 0.0
    seconds_solve: float = 0.0


def _norm(x: np.ndarray) -> float:
    return float(np.sqrt(np.dot(x, x)))


class _LinearSolver:
    """Newton's linear systems ``(I − c ∂F) du = −G``, solved to :data:`INNER_RTOL`.

    In 1-D a tridiagonal solve.  In 2-D by defect correction ``x ← x + LU⁻¹ (r − A x)`` with the
    sparse LU of an earlier matrix (they change little between iterations and time steps),
    refactorized when a sweep contracts the residual by less than a half, after
    :data:`INNER_SWEEPS` sweeps, or when ``c`` (the step) changes by more than :data:`REUSE_SHIFT`."""

    def __init__(self, ops: _Operators, stats: _NewtonStats):
        self.ops, self.stats = ops, stats
        self.banded = len(ops.central) == 1
        self.lu = None
        self.c = None
        self.diagonal = None

    def solve(self, coef: dict, c: float, r: np.ndarray) -> np.ndarray:
        t0 = time.perf_counter()
        mat = self.ops.newton.matrix(coef, c)
        self.diagonal = mat.diagonal()
        try:
            if self.banded:
                ab = np.zeros((3, r.size))
                ab[0, 1:], ab[1], ab[2, :-1] = mat.diagonal(1), self.diagonal, mat.diagonal(-1)
                return la.solve_banded((1, 1), ab, r, check_finite=False)
            if self.lu is not None and abs(self.c - c) <= REUSE_SHIFT * self.c:
                x = self._correct(mat, r)
                if x is not None:
                    return x
            self.lu, self.c = sla.splu(mat, permc_spec="MMD_AT_PLUS_A"), c
            self.stats.factorizations += 1
            return self.lu.solve(r)
        finally:
            self.stats.seconds_solve += time.perf_counter() - t0

    def _correct(self, mat: sp.csc_matrix, r: np.ndarray) -> np.ndarray | None:
        """Defect correction with the stored LU; None where it does not converge fast."""
        x = self.lu.solve(r)
        rn = _norm(r) or 1.0
        prev = np.inf
        for _ in range(INNER_SWEEPS):
            res = r - mat @ x
            nr = _norm(res)
            if nr <= INNER_RTOL * rn:
                return x
            if nr > 0.5 * prev:
                return None
            prev = nr
            x = x + self.lu.solve(res)
            self.stats.sweeps += 1
        return None


#: relative residual to which Newton's linear systems are solved (2-D)
INNER_RTOL = 1e-3
#: most defect-correction sweeps before the LU is refactorized
INNER_SWEEPS = 16
#: relative change of the step ``c`` up to which a stored LU is tried (a sweep then contracts by about that much)
REUSE_SHIFT = 0.25


def _newton(ops: _Operators, lv: _Level, guess: np.ndarray, rhs: np.ndarray, c: float, tol: float,
            max_iter: int, solver: _LinearSolver, t: float) -> np.ndarray:
    """Solve ``G(u) = u − c F(u) − rhs = 0`` by Newton's method from ``guess``.

    Converged when a step changes ``u`` by at most ``tol (1 + max |u|)``.  Steps are damped by
    backtracking on ``‖G / diag‖₂`` (rows scaled by the Newton matrix's diagonal, which is huge
    next to a boundary crossing very close to a node): the first steps next to ``T``, where ``J``
    jumps from ``ψ`` to ``η`` at the boundary, overshoot without it."""
    stats = solver.stats
    u = guess.copy()
    F, coef, active = _operator(ops, lv, u)
    G = u - c * F - rhs
    for it in range(1, max_iter + 1):
        du = solver.solve(coef, c, -G)
        if not np.all(np.isfinite(du)):
            raise FloatingPointError(f"the HJI Newton step became non-finite at t={t:.6g}")
        size = float(np.max(np.abs(du)))
        if size <= tol * (1.0 + float(np.max(np.abs(u)))):
            stats.iterations += it
            stats.most = max(stats.most, it)
            stats.solves += 1
            stats.viscous += active
            return u + du
        scale = 1.0 / solver.diagonal
        g = _norm(G * scale)
        s = 1.0
        while True:
            un = u + s * du
            Fn, coefn, activen = _operator(ops, lv, un)
            Gn = un - c * Fn - rhs
            if _norm(Gn * scale) <= (1.0 - 1e-4 * s) * g or s <= 1.0 / 1024:
                break
            s *= 0.5
        u, F, coef, active, G = un, Fn, coefn, activen, Gn
    raise RuntimeError(f"Newton's method did not converge in {max_iter} iterations at t={t:.6g} "
                       f"(last step {size:.3g}); try more time steps")


# ------------------------------------------------------------------ marching
class _Marcher:
    """Backward time stepping of the HJI system, with the time levels' coefficients cached."""

    def __init__(self, ops: _Operators, co: _Coefficients, far: Callable[[float], np.ndarray], eta: float,
                 tol: float, max_iter: int):
        self.ops, self.co, self.far, self.eta = ops, co, far, float(eta)
        self.tol, self.max_iter = tol, max_iter
        self.stats = _NewtonStats()
        self.solver = _LinearSolver(ops, self.stats)
        self._cache: dict[float, _Level] = {}
        self._diff: tuple[np.ndarray, sp.csr_matrix] | None = None

    def level(self, t: float) -> _Level:
        lv = self._cache.get(t)
        if lv is None:
            A = np.asarray(self.co.A(t), dtype=float)
            if self._diff is None or not np.array_equal(self._diff[0], A):
                self._diff = (A, _diffusion_operator(self.ops, A))
            lv = _Level(f=_columns(self.co.f(t)), V=self.co.V(t), M=_entries(self.co.M(t)), A=A,
                        diffusion=self._diff[1], tail=np.concatenate([[self.eta], self.far(t)]))
            if len(self._cache) > 3:
                self._cache.clear()
            self._cache[t] = lv
        return lv

    def implicit(self, u: np.ndarray, rhs: np.ndarray, t: float, c: float) -> np.ndarray:
        """``u_new − c F(u_new, t) = rhs`` from the guess ``u``."""
        return _newton(self.ops, self.level(t), u, rhs, c, self.tol, self.max_iter, self.solver, t)

    def predict(self, u: np.ndarray, t: float, c: float) -> np.ndarray:
        """Newton's first guess for the step that leaves ``T``: the same step with ``M = 0`` (the
        Hamiltonian's quadratic part dropped).  At ``T`` the data jump from ``ψ`` to ``η`` at the
        boundary; from ``u = ψ`` Newton would see gradients ``η/(θh)`` at a node next to a
        boundary crossing at a fraction ``θ`` of the spacing and need ``log₂(1/θ)`` damped
        iterations; the linear step is close to ``η`` there already."""
        lv = self.level(t)
        n = len(lv.f)
        linear = dataclasses.replace(lv, M=[[0.0] * n for _ in range(n)])
        return _newton(self.ops, linear, u, u, c, self.tol, self.max_iter, self.solver, t)

    def step(self, u: np.ndarray, t_new: float, t_old: float, scheme: str, startup: bool,
             older: np.ndarray | None = None, t_older: float | None = None, first: bool = False) -> np.ndarray:
        """One step from ``t_old`` back to ``t_new < t_old``.  Newton's first guess: :meth:`predict`
        for the ``first`` step; with backward Euler ``u`` extrapolated linearly in time from
        ``older`` at ``t_older`` (the level before ``u``; not the terminal data, whose jump at the
        boundary would be extrapolated); with TR-BDF2 ``u``."""
        dt = t_old - t_new
        if first:
            guess = self.predict(u, t_new, dt if scheme == "be" else 0.5 * dt)
        elif older is None or scheme != "be":
            guess = u
        else:
            guess = u + (u - older) * (dt / (t_older - t_old))
        if scheme == "be":
            return self.implicit(guess, u, t_new, dt)
        if startup:  # Rannacher: two backward Euler half steps
            w = self.implicit(guess, u, 0.5 * (t_new + t_old), 0.5 * dt)
            return self.implicit(w, w, t_new, 0.5 * dt)
        g = TRBDF2_GAMMA
        c = 0.5 * g * dt
        F_old, _, _ = _operator(self.ops, self.level(t_old), u, jacobian=False)
        w = self.implicit(guess, u + c * F_old, t_old - g * dt, c)  # trapezoidal stage to t_old − γΔt
        rhs = (w - (1.0 - g) ** 2 * u) / (g * (2.0 - g))  # BDF2 stage on (u, w)
        return self.implicit(w, rhs, t_new, c)


def _march(grid: Grid, marcher: _Marcher, times: np.ndarray, scheme: str, rannacher: int,
           levels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """March from ``T`` to ``t0``; node values and gradients at the stored ``levels``."""
    store, values, grads = _level_store(grid, times, levels, marcher.eta, marcher.far)
    N = times.size - 1
    u = marcher.co.terminal.copy()
    store(N, u)
    older = None
    for k in range(N - 1, -1, -1):
        new = marcher.step(u, float(times[k]), float(times[k + 1]), scheme, startup=N - 1 - k < rannacher,
                           older=older if k < N - 2 else None, t_older=float(times[min(k + 2, N)]),
                           first=k == N - 1)
        older, u = u, new
        store(k, u)
    return values, grads


# ------------------------------------------------------------------ public
#: default grading exponent of the time levels per scheme
DEFAULT_GRADING = {"be": 2.0, "tr-bdf2": 3.0}


def graded_times(t0: float, T: float, steps: int, grading: float) -> np.ndarray:
    """Time levels ``t_k = T − (T − t0)(1 − k/N)^γ``, ascending, refined towards ``T`` for ``γ > 1``.

    At ``T`` the data jump from ``ψ`` to ``η`` at the boundary; on equal steps this costs a
    second-order scheme its order (Crank--Nicolson measured 1.05--1.1 on the strong-adversary
    game) and backward Euler some of its first (0.8); graded with ``γ = 3`` and ``γ = 2`` they are
    back to 2.0 and 0.97--0.99 (docs/pde.md)."""
    N = int(steps)
    if N < 1:
        raise ValueError(f"time_steps must be a positive integer, got {steps}")
    if not (np.isfinite(grading) and grading >= 1.0):
        raise ValueError(f"time_grading must be a number >= 1, got {grading}")
    times = T - (T - t0) * (1.0 - np.arange(N + 1) / N) ** float(grading)
    times[0], times[-1] = t0, T
    return times


def _check(game: Game, scheme: str, rannacher: int, newton_tol: float, max_newton: int) -> None:
    if game.n not in (1, 2):
        raise ValueError(f"the HJI grid solver handles state dimensions 1 and 2; this game has n={game.n}")
    if scheme not in HJI_SCHEMES:
        raise ValueError(f"scheme must be one of {HJI_SCHEMES}, got {scheme!r}")
    if int(rannacher) < 0:
        raise ValueError(f"rannacher must be a non-negative integer, got {rannacher}")
    if not (newton_tol > 0) or int(max_newton) < 1:
        raise ValueError(f"need newton_tol > 0 and max_newton >= 1, got {newton_tol}, {max_newton}")


def solve_hji(game: Game, bounds, shape, *, time_steps: int | None = None, scheme: str = "be",
              time_grading: float | None = None, rannacher: int = 2, boundary: str = "shortley-weller",
              far_field: str = "neumann", far_value: Any = None, newton_tol: float = 1e-10, max_newton: int = 50,
              store_every: int | None = None, store_bytes: float = DEFAULT_STORE_BYTES) -> HJISolution:
    """Solve the nonlinear HJI equation for the value ``J`` on a grid (module docstring: the scheme).

    Parameters
    ----------
    game : Game
        State dimension 1 or 2, state-independent ``Σ``; Assumption 1 is not needed (``game.lam``
        is never evaluated).
    bounds : array_like, shape (n, 2)
        The computational box ``(lo, hi)`` per axis.
    shape : sequence of int
        Nodes per axis (end points included).
    time_steps : int, optional
        Time steps from ``t0`` to ``T`` (default ``game.steps``).
    time_grading : float, optional
        Exponent ``γ >= 1`` of the time levels (:func:`graded_times`; 1: equal steps); default 2
        for ``"be"``, 3 for ``"tr-bdf2"``.
    scheme : {"be", "tr-bdf2"}
        Backward Euler (monotone, first order in time) or TR-BDF2 (L-stable, second order).
    rannacher : int
        With ``"tr-bdf2"``: the first steps next to ``T`` done as two backward Euler half steps each.
    boundary, far_field : str
        As in :func:`saddlepath.pde.solve`.
    far_value : float or callable, optional
        Dirichlet far-field value of ``J`` (``far_field="dirichlet"``; default ``ψ``).
    newton_tol, max_newton : float, int
        Newton's stopping rule (``max |ΔJ| <= newton_tol (1 + max |J|)``) and iteration cap.
    store_every, store_bytes :
        Stored time levels, as in :func:`saddlepath.pde.solve`.

    Returns
    -------
    HJISolution

    Raises
    ------
    ValueError
        For state dimension above 2, a state-dependent ``Σ``, inconsistent ``bounds``/``shape``
        or options.
    RuntimeError
        When Newton's method does not converge in ``max_newton`` iterations (more time steps help).
    """
    _check(game, scheme, rannacher, newton_tol, max_newton)
    t_start = time.perf_counter()
    grid = build_grid(game.safe_set, bounds, shape, boundary=boundary, far_field=far_field)
    if grid.n != game.n:
        raise ValueError(f"bounds has {grid.n} axes, the game's state has dimension {game.n}")
    grading = DEFAULT_GRADING[scheme] if time_grading is None else float(time_grading)
    times = graded_times(float(game.t0), float(game.T), game.steps if time_steps is None else time_steps, grading)
    probe = float(game.t0) + np.asarray(_PROBE_FRACTIONS) * (float(game.T) - float(game.t0))
    try:
        A_of, A_time = _diffusion(game, grid, probe)
    except ValueError as e:
        raise ValueError(f"solve_hji: {e}") from e
    fns = functions_of(game)
    far, far_time = _far_fn(grid, far_value, fns.terminal_cost)
    co = _Coefficients(game, grid, probe, A_of, A_time)
    ops = _operators(grid, _cross_pairs(A_of, probe, grid.n))
    marcher = _Marcher(ops, co, far, float(game.eta), float(newton_tol), int(max_newton))
    per_level = grid.size * 8.0 * (1 + grid.n)
    levels = _store_levels(times.size, per_level, store_every, store_bytes)
    t_setup = time.perf_counter() - t_start
    t_march = time.perf_counter()
    values, grads = _march(grid, marcher, times, scheme, int(rannacher) if scheme != "be" else 0, levels)
    s = marcher.stats
    info = dict(problem="hji", unknowns=grid.n_unknowns, nodes=grid.size, crossings=grid.crossings,
                shape=list(grid.shape), bounds=np.asarray(bounds, float).reshape(grid.n, 2).tolist(),
                h=grid.h.tolist(), time_steps=int(times.size - 1), time_grading=grading,
                dt_max=float(np.max(np.diff(times))), dt_min=float(np.min(np.diff(times))),
                stored_levels=int(levels.size), scheme=scheme, rannacher=int(rannacher) if scheme != "be" else 0,
                boundary=grid.boundary, far_field=grid.far_field,
                time_dependent=bool(co.time_dependent or far_time), newton_iterations=s.iterations,
                newton_solves=s.solves, newton_most=s.most,
                factorizations=s.factorizations, defect_sweeps=s.sweeps, viscous_fraction=s.viscous / max(s.solves, 1),
                seconds_setup=t_setup, seconds_linear_solves=s.seconds_solve,
                seconds_march=time.perf_counter() - t_march, seconds=time.perf_counter() - t_start)
    return HJISolution(game, grid, times[levels], values, grads, info)


class HJISolution(GridField):
    """The value ``J`` of the HJI equation on a grid, its gradient and the saddle point.

    ``values`` holds ``J`` at the nodes (``η`` at the exit nodes), ``grad`` the node gradients
    (second-order three-point differences on the Shortley--Weller arms, extended to the exit
    nodes, :meth:`Grid.gradient`); both are interpolated multilinearly in space and time (first
    order in the cells cut by the boundary).  The saddle point is
    ``u* = −R_u⁻¹G_uᵀ∇J``, ``v* = R_v⁻¹G_vᵀ∇J``.

    Attributes
    ----------
    grad : ndarray, shape (L, N, n)
        ``∇J`` at the stored levels and nodes (level-major).
    exit_value : float
        ``η``.
    """

    def __init__(self, game: Game, grid: Grid, times: np.ndarray, values: np.ndarray, grad: np.ndarray,
                 info: dict):
        super().__init__(game, grid, times, values, info)
        self.grad = np.asarray(grad, dtype=float)
        self.exit_value = float(game.eta)

    def value(self, x, t: Any = None) -> np.ndarray:
        """``J(x, t)`` at states ``(..., n)``, ``t`` scalar or ``(...)`` (default ``t0``)."""
        return self(x, t)

    def grad_value(self, x, t: Any = None) -> np.ndarray:
        """``∇J(x, t)``, shape ``(..., n)``."""
        return self.interpolate("grad", self.grad, x, t)

    def controls_from_gradient(self, X: np.ndarray, t: float, dJ: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(u* (P, m), v* (P, l))`` at states ``X (P, n)`` and one time ``t`` from ``∇J (P, n)``."""
        fns = functions_of(self.game)
        u = -np.einsum("pnm,pn,im->pi", fns.G_u(X, t), dJ, np.linalg.inv(self.game.R_u_matrix))
        if self.game.has_adversary:
            v = np.einsum("pnl,pn,il->pi", fns.G_v(X, t), dJ, np.linalg.inv(self.game.R_v_matrix))
        else:
            v = np.zeros((X.shape[0], 0))
        return u, v

    def controls(self, x, t: Any = None) -> tuple[np.ndarray, np.ndarray]:
        """The saddle point ``(u*(x, t), v*(x, t))``, shapes ``(..., m)`` and ``(..., l)``."""
        x = np.asarray(x, dtype=float)
        lead = x.shape[:-1]
        X = x.reshape(-1, self.grid.n)
        dJ = np.asarray(self.grad_value(X, t)).reshape(-1, self.grid.n)
        tt = np.broadcast_to(np.asarray(self.times[0] if t is None else t, dtype=float), lead).reshape(-1)
        u, v = controls_by_time(self.controls_from_gradient, X, tt, dJ, self.game.m, self.game.l)
        return u.reshape(*lead, self.game.m), v.reshape(*lead, self.game.l)

    def policy(self, X, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The grid's saddle-point feedback ``(X (P, n), t) -> (u (P, m), v (P, l))``: the ``policy=``
        of :func:`saddlepath.pde.failure_probability`."""
        X = np.asarray(X, dtype=float).reshape(-1, self.grid.n)
        dJ = np.asarray(self.grad_value(X, float(t))).reshape(-1, self.grid.n)
        return self.controls_from_gradient(X, float(t), dJ)

    def node_gradient_value(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """``(J, ∇J)`` at all nodes at time ``t`` (linear in time between stored levels)."""
        return _time_lerp(self.times, self.values, t), _time_lerp(self.times, self.grad, t)

    def summary(self, x, t: Any = None) -> dict:
        """``J, ∇J, u*, v*`` at one state as a JSON-friendly dict."""
        x = np.asarray(x, dtype=float)
        u, v = self.controls(x, t)
        return dict(x=x.tolist(), t=float(self.times[0] if t is None else t), value=float(self.value(x, t)),
                    grad=np.asarray(self.grad_value(x, t)).tolist(), u=np.asarray(u).tolist(),
                    v=np.asarray(v).tolist())
