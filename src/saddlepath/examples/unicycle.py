"""Unicycle navigation under a bounded adversarial disturbance (paper §IV-A)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .._cache import LRU
from ..drawing import FAILED, SAFE, mark_start
from ..fastmath import sincos
from ..game import Game
from ..sets import Box

#: open outer box (lo, hi) of the positions
UNICYCLE_OUTER = ((-0.5, -0.5), (0.1, 0.1))
#: closed rectangular obstacles (lo, hi) of the positions, from the authors' code
UNICYCLE_OBSTACLES = (((-0.3, -0.4), (-0.2, -0.25)), ((-0.3, -0.15), (-0.1, 0.0)))


#: the drift functions by damping ``k``
_DRIFTS = LRU("unicycle drifts", 16)


def _drift(k: float):
    """The unicycle's drift for the damping ``k``: one function per ``k`` (kept in a bounded cache of
    :mod:`saddlepath._cache`), so that games with the same ``k`` share their compiled kernels (the other
    parameters are the kernels' inputs)."""

    def build():
        def f(x, t):
            s, th = x[2], x[3]
            sin_th, cos_th = sincos(th)  # vectorizable float32 sin/cos (saddlepath.fastmath)
            return -k * x + jnp.stack([s * cos_th, s * sin_th, jnp.zeros_like(s), jnp.zeros_like(s)])

        return f

    return _DRIFTS.get(float(k), build)



def _distance_cost(x, t):
    """``V = p_x² + p_y²``: the squared distance to the target."""
    return x[0] ** 2 + x[1] ** 2


def _terminal_cost(x):
    """``ψ = p_x² + p_y²``."""
    return x[0] ** 2 + x[1] ** 2


def unicycle(gamma2: float = 2.0, eta: float = 0.67, k: float = 0.2, sigma: float = 0.1, nu: float = 0.1,
             T: float = 10.0, dt: float = 0.01, t0: float = 0.0) -> Game:
    """State ``(p_x, p_y, s, θ)``; ``R_u = I``, ``R_v = γ² I``, ``Σ = G_u diag(σ, ν)``.

    ``V = ψ = p_x² + p_y²``; safe set = outer box minus the two obstacles.
    ``λ = σ²/(1 − 1/γ²)`` (requires ``σ = ν`` and ``γ² > 1``; :attr:`Game.lam` checks)."""
    G = np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    safe = Box(*UNICYCLE_OUTER, dims=(0, 1))
    for lo, hi in UNICYCLE_OBSTACLES:
        safe = safe - Box(lo, hi, dims=(0, 1))

    return Game(safe_set=safe, f=_drift(float(k)), G_u=G, G_v=G, Sigma=G @ np.diag([sigma, nu]), R_u=np.eye(2),
                R_v=gamma2 * np.eye(2), V=_distance_cost, psi=_terminal_cost, eta=eta, t0=t0, T=T, dt=dt,
                name="unicycle",
                params=dict(gamma2=gamma2, eta=eta, k=k, sigma=sigma, nu=nu, T=T, dt=dt, t0=t0))


def unicycle_axes(ax):
    """Draw the unicycle arena: outer boundary and red obstacles."""
    # matplotlib only when a figure is drawn: `import saddlepath` loads the examples
    from matplotlib.patches import Rectangle

    (x0, y0), (x1, y1) = UNICYCLE_OUTER
    ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, lw=2.0, ec="red"))
    for (a, b), (c, d) in UNICYCLE_OBSTACLES:
        ax.add_patch(Rectangle((a, b), c - a, d - b, color="red", alpha=0.85, lw=0))
    ax.set_xlim(x0 - 0.02, x1 + 0.02)
    ax.set_ylim(y0 - 0.02, y1 + 0.02)
    ax.set_aspect("equal")
    ax.set_xlabel("$p_x$")
    ax.set_ylabel("$p_y$")


def plot_unicycle_runs(ax, ro, title: str = "", start=(-0.4, -0.4), target=(0.0, 0.0)):
    """Trajectories of closed-loop unicycle runs over the arena."""
    unicycle_axes(ax)
    ends = ro.end_steps()
    for i in range(ro.runs):
        tr = ro.trajectories[i, : ends[i] + 1]
        ax.plot(tr[:, 0], tr[:, 1], color=FAILED if ro.failed[i] else SAFE, lw=0.7, alpha=0.75)
    mark_start(ax, start)
    ax.plot(*target, marker="*", color="magenta", ms=16, mec="k", mew=0.6, zorder=5)
    lo, hi = ro.ci
    ax.set_title(f"{title}\n$P_{{fail}}$ = {ro.failure_probability:.2f}  (95% CI {lo:.2f}–{hi:.2f}, {ro.runs} runs)",
                 fontsize=9)


def plot_runs(ax, rollouts, game: Game, x0) -> None:
    """The runs' positions over the arena (the example's figure)."""
    plot_unicycle_runs(ax, rollouts, title=f"unicycle {game.params}", start=tuple(x0[:2]))
