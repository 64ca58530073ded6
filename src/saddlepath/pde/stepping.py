"""Implicit backward time stepping of ``−∂_t u = L(t) u + b(t)``.

The semi-discrete system (``u`` the unknowns, ``L`` the sparse spatial
operator, ``b`` the boundary contributions) is marched from ``t = T`` down to
``t0`` with

* ``scheme="cn"``: Crank--Nicolson, ``(I − Δ/2 L_k) u_k = (I + Δ/2 L_{k+1}) u_{k+1}
  + Δ/2 (b_k + b_{k+1})``, whose first ``rannacher`` steps (next to ``T``, where
  the terminal and boundary data disagree) are each replaced by two backward
  Euler half steps (Rannacher's start, which restores second order for
  non-smooth data).  The half steps use the *same* matrix ``I − Δ/2 L`` as the
  Crank--Nicolson steps, so one factorization serves both.
* ``scheme="be"``: backward Euler, ``(I − Δ L_k) u_k = u_{k+1} + Δ b_k`` (first order,
  L-stable, monotone with an M-matrix ``L``).

Linear systems.  With time-independent coefficients the matrix is factorized
**once** with :func:`scipy.sparse.linalg.splu` and every step is a pair of
triangular solves.  With time-dependent coefficients (a time-dependent drift
or running cost, or a closed-loop drift in :func:`~saddlepath.pde.failure_probability`)
each step's system is solved by defect correction preconditioned with the most
recent factorization, ``x ← x + LU⁻¹ (r − M x)``, until the residual is below
``rtol`` times the right-hand side; if it stalls (contraction worse than 1/2 per
sweep, or more than ``max_sweeps`` sweeps) the current matrix is refactorized
and solved directly.  The result is the solution of each step's system to
``rtol`` either way; the counts are reported in :class:`StepStats`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

__all__ = ["StepStats", "march", "SCHEMES"]

SCHEMES = ("cn", "be")


@dataclass
class StepStats:
    """Work done by :func:`march`."""

    steps: int = 0
    factorizations: int = 0
    sweeps: int = 0  #: defect-correction sweeps (time-dependent coefficients only)
    seconds_factorize: float = 0.0
    seconds_solve: float = 0.0
    seconds_assemble: float = 0.0

    def to_dict(self) -> dict:
        return asdict(self)


def _norm(x: np.ndarray) -> float:
    """Euclidean norm without BLAS (``np.linalg.norm`` is slow under thread contention)."""
    return math.sqrt(float(np.sum(x * x)))


class _ShiftedSolver:
    """Solves ``(I − c L) x = r`` for a few shifts ``c``, reusing factorizations."""

    def __init__(self, size: int, time_dependent: bool, stats: StepStats, rtol: float = 1e-11,
                 max_sweeps: int = 10):
        self.size = size
        self.time_dependent = time_dependent
        self.stats = stats
        self.rtol = rtol
        self.max_sweeps = max_sweeps
        self.lu: dict[float, object] = {}
        self.eye = sp.identity(size, format="csc")

    def _factorize(self, c: float, M: sp.csc_matrix):
        t = time.perf_counter()
        lu = sla.splu(M, permc_spec="MMD_AT_PLUS_A")
        self.stats.factorizations += 1
        self.stats.seconds_factorize += time.perf_counter() - t
        self.lu[c] = lu
        return lu

    def solve(self, c: float, L: sp.csc_matrix, r: np.ndarray) -> np.ndarray:
        M = None
        lu = self.lu.get(c)
        if lu is None:
            M = (self.eye - c * L).tocsc()
            lu = self._factorize(c, M)
            return lu.solve(r)
        if not self.time_dependent:
            return lu.solve(r)
        M = (self.eye - c * L).tocsr()
        t = time.perf_counter()
        x = lu.solve(r)
        rn = _norm(r) or 1.0
        prev = np.inf
        for _ in range(self.max_sweeps):
            res = r - M @ x
            nr = _norm(res)
            if nr <= self.rtol * rn:
                self.stats.seconds_solve += time.perf_counter() - t
                return x
            if nr > 0.5 * prev:
                break
            prev = nr
            x = x + lu.solve(res)
            self.stats.sweeps += 1
        self.stats.seconds_solve += time.perf_counter() - t
        lu = self._factorize(c, M.tocsc())
        return lu.solve(r)


def march(times: np.ndarray, system: Callable[[float], tuple[sp.csr_matrix, np.ndarray]], u_T: np.ndarray, *,
          scheme: str = "cn", rannacher: int = 2, time_dependent: bool = False,
          fixed_matrix: bool | None = None,
          store: Callable[[int, np.ndarray], None] | None = None) -> tuple[np.ndarray, StepStats]:
    """March ``−∂_t u = L(t) u + b(t)`` from ``times[-1]`` back to ``times[0]``.

    Parameters
    ----------
    times : ndarray, shape (N+1,)
        Equally spaced time levels, ascending.
    system : callable
        ``system(t) -> (L, b)``: the sparse operator ``(U, U)`` and boundary
        vector ``(U,)`` at time ``t``.  Called once in total when
        ``time_dependent`` is false.
    u_T : ndarray, shape (U,)
        Terminal values at ``times[-1]``.
    scheme : {"cn", "be"}
        Crank--Nicolson with Rannacher start, or backward Euler.
    rannacher : int
        Number of Crank--Nicolson steps next to ``T`` replaced by two backward
        Euler half steps each (``scheme="cn"`` only).
    time_dependent : bool
        Re-evaluate ``system`` at every time needed (see the module docstring).
    fixed_matrix : bool, optional
        With ``time_dependent``, whether only ``b`` changes in time (then the
        factorization is reused exactly).  Default: ``not time_dependent``.
    store : callable, optional
        ``store(k, u_k)`` is called for every level ``k`` (``N`` first, then down to 0).

    Returns
    -------
    u0 : ndarray
        The unknowns at ``times[0]``.
    stats : StepStats
    """
    if scheme not in SCHEMES:
        raise ValueError(f"scheme must be one of {SCHEMES}, got {scheme!r}")
    times = np.asarray(times, dtype=float)
    N = times.size - 1
    if N < 1:
        raise ValueError("need at least one time step")
    dt = (times[-1] - times[0]) / N
    stats = StepStats()
    u = np.array(u_T, dtype=float)
    if fixed_matrix is None:
        fixed_matrix = not time_dependent
    solver = _ShiftedSolver(u.size, not fixed_matrix, stats)
    cache: dict[float, tuple] = {}

    def sys_at(t: float):
        if not time_dependent:
            if not cache:
                t0_ = time.perf_counter()
                cache[0.0] = system(t)
                stats.seconds_assemble += time.perf_counter() - t0_
            return cache[0.0]
        if t in cache:
            return cache[t]
        t0_ = time.perf_counter()
        out = system(t)
        stats.seconds_assemble += time.perf_counter() - t0_
        if len(cache) > 3:
            cache.clear()
        cache[t] = (out[0].tocsr(), out[1])
        return cache[t]

    if store is not None:
        store(N, u)
    for k in range(N - 1, -1, -1):
        t_k, t_k1 = times[k], times[k + 1]
        step = N - 1 - k  # 0 for the step that leaves T
        if scheme == "be":
            L, b = sys_at(t_k)
            u = solver.solve(dt, L, u + dt * b)
        elif step < rannacher:
            th = 0.5 * (t_k + t_k1)
            L, b = sys_at(th)
            w = solver.solve(0.5 * dt, L, u + 0.5 * dt * b)
            L, b = sys_at(t_k)
            u = solver.solve(0.5 * dt, L, w + 0.5 * dt * b)
        else:
            L1, b1 = sys_at(t_k1)
            rhs = u + 0.5 * dt * (L1 @ u + b1)
            L, b = sys_at(t_k)
            u = solver.solve(0.5 * dt, L, rhs + 0.5 * dt * b)
        stats.steps += 1
        if not np.all(np.isfinite(u)):
            raise FloatingPointError(f"the PDE solution became non-finite at t={t_k:.6g}")
        if store is not None:
            store(k, u)
    return u, stats
