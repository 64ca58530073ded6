"""A team of planar robots that must stay in an arena and apart, against a disturbance on every robot.

Robot ``k`` is a damped double integrator in the plane, state ``(p_x, p_y, v_x, v_y)``; the team's state
stacks the robots (``robots = 3``: 12 states, 6 controls per player)::

    dp_k = v_k dt,    dv_k = (−c v_k + u_k + v'_k) dt + σ dw_k,     running cost  q ‖v‖² + ½ R_u ‖u‖² − ½ R_v ‖v'‖²,

with the agent's accelerations ``u``, the disturbance ``v'`` and the noise all acting on the velocities.
Assumption 1 holds with ``λ`` given: ``σ² = λ (1/R_u − 1/R_v)``, so ``R_v = 1 / (1/R_u − σ²/λ)``.  The safe
set couples the robots: every position inside the square ``(−L, L)²``, and every pair at least
``separation`` apart (:class:`~saddlepath.sets.Apart`); leaving it costs ``η``.

**The decoupled limit is exact.**  With ``separation = 0`` (no pair constraint) the safe set is the product
of ``2·robots`` intervals ``|p_{k,a}| < L``, one per robot and axis, and each axis ``(p_{k,a}, v_{k,a})``
is an independent 2-D subsystem with the same dynamics and costs.  As in
:mod:`~saddlepath.examples.decoupled`, ``ξ = ∏ ξ_{k,a}`` up to ``(2·robots + 1) e^{−η/λ}``, ``J`` is the
sum of the axes' values and ``u*`` acts on each axis as in its own game.  :func:`arena_reference` solves
the axis game by :func:`saddlepath.pde.solve` (the velocity truncated at ``±v_max`` with a zero-flux far
field) on three grids in ``p``, with two Richardson steps.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from .. import pde
from ..drawing import mark_start, run_paths
from ..game import Game
from ..sets import Apart, Box
from .decoupled import adversary_cost, exit_bound

__all__ = ["arena", "arena_start", "axis_game", "ArenaReference", "arena_reference", "plot_runs", "ARENA_START", "PLOT_RUNS"]


def arena_start(robots: int = 3, radius: float = 0.55, speed: float = 0.5) -> tuple[float, ...]:
    """Robots evenly spaced on a circle, each heading to its centre at ``speed``: uncontrolled, they meet."""
    out: list[float] = []
    for k in range(robots):
        a = math.pi / 2 + 2 * math.pi * k / robots
        c, s = math.cos(a), math.sin(a)
        out += [radius * c, radius * s, -speed * c, -speed * s]
    return tuple(out)


#: the default start of three robots (12 states)
ARENA_START = arena_start(3)


def _velocity_rows(robots: int) -> np.ndarray:
    """The (4K, 2K) matrix that puts robot ``k``'s acceleration on its velocities."""
    G = np.zeros((4 * robots, 2 * robots))
    for k in range(robots):
        G[4 * k + 2, 2 * k] = G[4 * k + 3, 2 * k + 1] = 1.0
    return G


@functools.cache
def _functions(robots: int, c: float, q: float):
    """The drift and the state cost, made once per ``(robots, c, q)``: equal arenas share compiled kernels
    (a game's structure is keyed by its functions)."""

    def f(x, t):  # dp = v, dv = −c v, written per row (no gathers: XLA keeps the loop fused)
        rows = []
        for k in range(robots):
            vx, vy = x[4 * k + 2], x[4 * k + 3]
            rows += [vx, vy, -c * vx, -c * vy]
        return jnp.stack(rows)

    def V(x, t):
        return q * sum(x[4 * k + 2] ** 2 + x[4 * k + 3] ** 2 for k in range(robots))

    return f, V


def arena(robots: int = 3, half_width: float = 1.0, separation: float = 0.3, damping: float = 1.0,
          sigma: float = 0.7, lam: float = 1.0, r_u: float = 1.0, q: float = 0.1, eta: float = 3.0,
          T: float = 2.0, dt: float = 0.01) -> Game:
    """``robots`` planar double integrators in ``(−L, L)²`` (``L = half_width``), pairwise ``separation``
    apart (0: no pair constraint, the decoupled limit).  Defaults: 3 robots (12 states), ``c = 1``,
    ``σ = 0.7``, ``λ = 1`` (so ``R_v = 1/(1 − σ²) ≈ 1.96``), ``q = 0.1``, ``η = 3``, ``T = 2``."""
    robots = int(robots)
    if robots < 1:
        raise ValueError(f"robots must be at least 1, got {robots}")
    sep = float(separation)
    if not (math.isfinite(sep) and sep >= 0):
        raise ValueError(f"separation must be a non-negative number, got {separation}")
    n, c, qq = 4 * robots, float(damping), float(q)
    G = _velocity_rows(robots)
    L = float(half_width)
    pos = [d for k in range(robots) for d in (4 * k, 4 * k + 1)]
    safe = Box([-L] * len(pos), [L] * len(pos), dims=pos)
    if sep > 0:
        for i, j in itertools.combinations(range(robots), 2):
            safe = safe & Apart((4 * i, 4 * i + 1), (4 * j, 4 * j + 1), sep)

    f, V = _functions(robots, c, qq)
    r_v = adversary_cost(float(sigma), float(lam), float(r_u))
    return Game(f=f, G_u=G, G_v=G, Sigma=float(sigma) * G, R_u=float(r_u) * np.eye(2 * robots),
                R_v=r_v * np.eye(2 * robots), V=V, safe_set=safe, eta=eta, T=T, dt=dt, name=f"arena-{n}",
                params=dict(robots=robots, half_width=L, separation=sep, damping=c, sigma=float(sigma),
                            lam=float(lam), r_u=float(r_u), q=qq, eta=float(eta), T=float(T), dt=float(dt)))


def axis_game(game: Game) -> Game:
    """One robot's one axis ``(p, v)`` of an :func:`arena` game alone: the 2-D factor of its decoupled limit."""
    p = game.params
    c, q, L = p["damping"], p["q"], p["half_width"]
    return Game(f=lambda x, t: jnp.stack([x[1], -c * x[1]]), G_u=[[0.0], [1.0]], G_v=[[0.0], [1.0]],
                Sigma=[[0.0], [p["sigma"]]], R_u=p["r_u"], R_v=adversary_cost(p["sigma"], p["lam"], p["r_u"]),
                V=lambda x, t: q * x[1] ** 2, safe_set=Box([-L], [L], dims=(0,)), eta=p["eta"], T=p["T"],
                dt=p["dt"])


@dataclass(frozen=True)
class ArenaReference:
    """The exact saddle point of a decoupled :func:`arena` game (``separation = 0``) at one state:
    ``J``, ``u*``, ``log ξ``; ``grid_error`` the two Richardson extrapolations' difference in ``J`` (summed
    over the axes),
    ``exit_bound`` the relative error of the product form in ``ξ``."""

    J: float
    u: np.ndarray
    log_xi: float
    grid_error: float
    exit_bound: float


def _axis_values(sol, game: Game, x) -> tuple[np.ndarray, np.ndarray]:
    """Each robot axis's ``J`` and ``u*`` at ``x`` from one grid solution of the axis game."""
    robots = game.params["robots"]
    J, u = np.zeros(2 * robots), np.zeros(2 * robots)
    for k, a in itertools.product(range(robots), range(2)):
        y = np.array([x[4 * k + a], x[4 * k + 2 + a]])
        J[2 * k + a] = float(sol.value(y, game.t0))
        u[2 * k + a] = float(np.ravel(sol.controls(y, game.t0)[0])[0])
    return J, u


def arena_reference(game: Game, x, nodes: int = 201, v_nodes: int = 161, v_max: float = 4.0) -> ArenaReference:
    """The product reference of an :func:`arena` game with ``separation = 0`` at ``x`` (time ``game.t0``).

    The axis game is solved on ``(−L, L) × (−v_max, v_max)`` with ``nodes``, ``2 nodes − 1`` and
    ``4 nodes − 3`` points in ``p``: its drift differences in ``p`` are upwind (no noise acts on ``p``), so
    the grid error is first order, and two Richardson steps (``2 J_fine − J_coarse``) remove it; their
    difference is ``grid_error``."""
    p = game.params
    if p["separation"] != 0:
        raise ValueError("the product reference is exact only without the pair constraint (separation = 0)")
    lam = p["lam"]
    g = axis_game(game)
    bounds = [(-p["half_width"], p["half_width"]), (-v_max, v_max)]
    x = np.asarray(x, float).reshape(4 * p["robots"])
    levels = [_axis_values(pde.solve(g, bounds, (m, v_nodes)), game, x) for m in (nodes, 2 * nodes - 1, 4 * nodes - 3)]
    (J1, u1), (J2, u2), (J3, u3) = levels
    J_a, J_b = 2 * J2 - J1, 2 * J3 - J2
    J = float(J_b.sum())
    log_xi = -J / lam
    return ArenaReference(J=J, u=2 * u3 - u2, log_xi=log_xi, grid_error=float(np.abs(J_b - J_a).sum()),
                          exit_bound=exit_bound(2 * p["robots"], p["eta"], lam, log_xi))


_COLOURS = ("tab:blue", "tab:green", "tab:purple", "tab:brown", "tab:cyan", "tab:olive")
#: runs drawn by :func:`plot_runs` (more hide each other)
PLOT_RUNS = 30


def _failure_marks(end: np.ndarray, robots: int, L: float, sep: float) -> list[tuple[float, float]]:
    """Where a failed run left the safe set: the robots at the wall and the midpoints of pairs that met
    (every constraint that is broken at its last state, else the one nearest to breaking: an exit found
    between two grid points by the bridge leaves the last state inside)."""
    p = end[: 4 * robots].reshape(robots, 4)[:, :2]
    cands = [(L - float(np.max(np.abs(q))), tuple(q)) for q in p]
    if sep > 0:
        cands += [(float(np.linalg.norm(p[i] - p[j])) - sep, tuple((p[i] + p[j]) / 2))
                  for i, j in itertools.combinations(range(robots), 2)]
    broken = [xy for m, xy in cands if m <= 0]
    return broken or [min(cands)[1]]


def plot_runs(ax, rollouts, game: Game, x0) -> None:
    """The robots' paths in the arena for the first :data:`PLOT_RUNS` runs, one colour per robot, and a red
    cross where a failed run left the safe set (a robot at the wall, or the midpoint of two that met)."""
    from matplotlib.patches import Rectangle

    prm = game.params
    L, robots = prm["half_width"], prm["robots"]
    ax.add_patch(Rectangle((-L, -L), 2 * L, 2 * L, fill=False, ec="k", lw=1.2))
    paths = run_paths(rollouts)[:PLOT_RUNS]
    for path, failed in zip(paths, rollouts.failed[:PLOT_RUNS]):
        for k in range(robots):
            ax.plot(path[:, 4 * k], path[:, 4 * k + 1], lw=0.6, alpha=0.6, color=_COLOURS[k % len(_COLOURS)])
        if failed:
            for mx, my in _failure_marks(path[-1], robots, L, prm["separation"]):
                ax.plot(mx, my, "x", color="tab:red", ms=6, mew=1.5, zorder=4)
    x0 = np.asarray(x0, float)
    for k in range(robots):
        mark_start(ax, (x0[4 * k], x0[4 * k + 1]))
    ax.set_aspect("equal")
    ax.set_xlim(-1.05 * L, 1.05 * L)
    ax.set_ylim(-1.05 * L, 1.05 * L)
    ax.set_xlabel("$p_x$")
    ax.set_ylabel("$p_y$")
    n_failed = int(np.sum(rollouts.failed[:PLOT_RUNS]))
    ax.set_title(f"{len(paths)} of {rollouts.runs} runs, one colour per robot; "
                 f"red x: where {n_failed} of them failed", fontsize=9)
