"""PDE reference solutions for the pursuit--evasion game, and the Monte Carlo estimates against them.

Two experiments, each writing PNG figures and (merging into) ``results.json``
in ``out_dir``:

* :func:`pe_value_map` -- the value ``J(x, t)`` of the pursuit--evasion game
  and the evader's saddle-point control field ``u*`` from
  :func:`saddlepath.pde.solve`, with the closed-loop failure probability at
  the start state (:func:`saddlepath.pde.failure_probability`).
* :func:`pde_compare` -- :func:`saddlepath.solve` (path integral, with and
  without the Brownian-bridge exit correction) at several states against the
  PDE's ``ξ``, ``J`` and ``u*``, in units of the Monte Carlo standard error,
  with the PDE's own discretization error estimated from a refinement pair;
  and the closed-loop failure probability of :func:`saddlepath.simulate`
  (with its Wilson interval) against the PDE's.
"""

from __future__ import annotations

import json
import math
import platform
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import matplotlib
import numpy as np
import scipy

matplotlib.use("Agg")  # the figures are written to files

import matplotlib.pyplot as plt  # noqa: E402

from .. import pde  # noqa: E402
from .._api import solve  # noqa: E402
from .._closed_loop.simulate import simulate as simulate_closed_loop  # noqa: E402
from .._engine.options import EngineOptions  # noqa: E402
from .._version import __version__  # noqa: E402
from ..examples import pursuit_evasion  # noqa: E402
from ..game import Game  # noqa: E402

__all__ = ["pe_value_map", "pde_compare", "pe_game", "pde_pair", "DEFAULT_STATES"]

#: pursuit-evasion states compared in :func:`pde_compare` (the first is the paper's x0)
DEFAULT_STATES = ((0.3, 0.3), (0.2, -0.1), (-0.4, 0.1))

_GAME_KEYS = ("rv2", "eta", "sigma2", "rho", "T", "dt", "t0")


def pe_game(**kw: Any) -> Game:
    """The pursuit--evasion game with the example's keyword arguments (``rv2, eta, sigma2, rho, T, dt, t0``).

    Raises
    ------
    TypeError
        For any other keyword (a misspelt option must not be ignored silently)."""
    unknown = sorted(set(kw) - set(_GAME_KEYS))
    if unknown:
        raise TypeError(f"unknown option(s) {unknown}; the game takes {list(_GAME_KEYS)}")
    return pursuit_evasion(**kw)


def _provenance() -> dict:
    return dict(saddlepath=__version__, jax=jax.__version__, numpy=np.__version__, scipy=scipy.__version__,
                python=platform.python_version(), platform=platform.platform(), backend=jax.default_backend(),
                date=time.strftime("%Y-%m-%d %H:%M:%S"))


def _default_half_width(game) -> float:
    """A box half-width: 0.5 plus 2.5 diffusion lengths ``σ √(T − t0)`` (wide enough that enlarging it
    leaves ``ξ`` near the origin unchanged; the tests check it)."""
    sig = math.sqrt(float(game.params.get("sigma2", 0.2)))
    return round(0.5 + 2.5 * sig * math.sqrt(float(game.T) - float(game.t0)), 1)


def _setup(out_dir, game: Game | None, game_kw: dict, t: float | None, half_width: float | None):
    """The shared preamble of the experiments: output folder, game, time, PDE box half-width."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    game = pe_game(**game_kw) if game is None else game
    t = float(game.t0) if t is None else float(t)
    hw = _default_half_width(game) if half_width is None else float(half_width)
    return out, game, t, hw


def _write_results(out_dir: Path, key: str, payload: dict) -> Path:
    path = out_dir / "results.json"
    data: dict = {}
    if path.exists():
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError):
            data = {}
    data[key] = payload
    path.write_text(json.dumps(data, indent=2, default=_json_default))
    return path


def _json_default(o: Any):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serializable: {type(o).__name__}")


def pde_pair(game, half_width: float, h: float, time_steps: int | None = None, **opts: Any):
    """A PDE solution with spacing ``h`` and its coarse partner with ``2h`` (and twice the time step).

    Returns ``(fine, coarse)``; ``|fine − coarse|`` bounds the fine solution's
    discretization error (by about a factor 3 for a second-order scheme)."""
    N = int(round(2 * half_width / h)) + 1
    if N % 2 == 0:
        N += 1
    steps = game.steps if time_steps is None else int(time_steps)
    bounds = [(-half_width, half_width)] * 2
    fine = pde.solve(game, bounds, (N, N), time_steps=steps, **opts)
    coarse = pde.solve(game, bounds, ((N + 1) // 2, (N + 1) // 2), time_steps=max(1, steps // 2), **opts)
    return fine, coarse


def saddle_failure_pair(game: Game, x0: Sequence[float], h: float = 0.02) -> tuple[float, float]:
    """P_fail from ``x0`` at ``t0`` under the exact saddle point, from the PDE at spacing ``h`` and
    at the refinement pair's spacing ``2h``: ``(fine, coarse)``."""
    hw = _default_half_width(game)
    fine, coarse = pde_pair(game, hw, h)
    bounds = [(-hw, hw)] * 2
    x = np.asarray(x0, dtype=float)
    p = [float(pde.failure_probability(game, bounds, sol.grid.shape, policy="saddle", solution=sol,
                                       time_steps=sol.info["time_steps"]).probability(x, float(game.t0)))
         for sol in (fine, coarse)]
    return p[0], p[1]


def saddle_failure_probability(game: Game, x0: Sequence[float], h: float = 0.02) -> tuple[float, float]:
    """P_fail from ``x0`` at ``t0`` under the exact saddle point, from the PDE (spacing ``h``), and its
    error estimate ``|fine − coarse|`` from the refinement pair (spacing ``2h``)."""
    fine, coarse = saddle_failure_pair(game, x0, h)
    return fine, abs(fine - coarse)


def pe_value_map(out_dir: str | Path, *, h: float = 0.02, half_width: float | None = None, t: float | None = None,
                 x0: Sequence[float] = (0.3, 0.3), time_steps: int | None = None, view: float = 1.0,
                 quiver: int = 21, game: Game | None = None, **game_kw: Any) -> dict:
    """The pursuit--evasion value map ``J(·, t)`` and saddle-point control field from the PDE.

    Parameters
    ----------
    out_dir : str or Path
        Where ``pe_value_map.png`` and ``results.json`` (key ``"pe_value_map"``) go.
    h : float
        Grid spacing.
    half_width : float, optional
        The box is ``[−half_width, half_width]²`` (default: about 4 diffusion
        lengths beyond the view).
    t : float, optional
        Time of the map (default ``t0``).
    x0 : sequence of float
        State at which ``ξ, J, u*, v*`` and the failure probabilities are reported.
    time_steps : int, optional
        PDE time steps (default ``game.steps``).
    view : float
        Half-width of the plotted window.
    quiver : int
        Arrows per axis of the control field.
    game : Game, optional
        A pursuit--evasion game to use instead of building one from ``game_kw``.
    **game_kw :
        Arguments of :func:`saddlepath.examples.pursuit_evasion` (``rv2, eta,
        sigma2, rho, T, dt``).

    Returns
    -------
    dict
        The results written to ``results.json``.
    """
    out, game, t, hw = _setup(out_dir, game, game_kw, t, half_width)
    N = int(round(2 * hw / h)) + 1
    bounds = [(-hw, hw)] * 2
    t_start = time.perf_counter()
    sol = pde.solve(game, bounds, (N, N), time_steps=time_steps)
    t_sol = time.perf_counter() - t_start
    t1 = time.perf_counter()
    p_saddle = pde.failure_probability(game, bounds, (N, N), policy="saddle", solution=sol, time_steps=time_steps)
    t_fail = time.perf_counter() - t1
    p_none = pde.failure_probability(game, bounds, (N, N), policy="none", time_steps=time_steps)
    x0 = np.asarray(x0, dtype=float)
    u0, v0 = sol.controls(x0, t)

    # the map
    g = np.linspace(-view, view, 301)
    XX, YY = np.meshgrid(g, g, indexing="xy")
    P = np.stack([XX.ravel(), YY.ravel()], axis=-1)
    J = sol.value(P, t).reshape(XX.shape)
    rho = float(game.params["rho"])
    J = np.where(np.hypot(XX, YY) <= rho, np.nan, J)
    q = np.linspace(-view, view, quiver)
    QX, QY = np.meshgrid(q, q, indexing="xy")
    Q = np.stack([QX.ravel(), QY.ravel()], axis=-1)
    outside = np.hypot(Q[:, 0], Q[:, 1]) > rho * 1.05
    Uq, _ = sol.controls(Q[outside], t)

    fig, ax = plt.subplots(figsize=(6.4, 5.4), dpi=130)
    im = ax.pcolormesh(XX, YY, J, shading="auto", cmap="viridis")
    fig.colorbar(im, ax=ax, label=r"$J(x, t)$")
    ax.quiver(Q[outside, 0], Q[outside, 1], Uq[:, 0], Uq[:, 1], color="white", alpha=0.85, scale=None)
    ax.add_patch(plt.Circle((0, 0), rho, color="red", alpha=0.9, label=r"capture disk $\|x\|\leq\rho$"))
    ax.plot(*x0, marker="*", color="yellow", markersize=14, markeredgecolor="black", linestyle="none",
            label=r"$x_0$")
    ax.set_aspect("equal")
    ax.set_xlim(-view, view)
    ax.set_ylim(-view, view)
    ax.set_xlabel(r"$p_x$ (evader − pursuer)")
    ax.set_ylabel(r"$p_y$")
    ax.set_title(f"pursuit–evasion (PDE): $J$ and evader's $u^*$, t={t:g}, T={game.T:g}", fontsize=10)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    png = out / "pe_value_map.png"
    fig.savefig(png)
    plt.close(fig)

    res = dict(
        game=game.describe(), lam=sol.lam, t=t, x0=x0.tolist(),
        xi=float(sol.xi(x0, t)), value=float(sol.value(x0, t)), u=np.asarray(u0).tolist(),
        v=np.asarray(v0).tolist(), p_fail_saddle=float(p_saddle.probability(x0, t)),
        p_fail_none=float(p_none.probability(x0, t)),
        grid=dict(bounds=bounds, shape=[N, N], h=2 * hw / (N - 1), time_steps=sol.info["time_steps"]),
        seconds=dict(xi=t_sol, failure_saddle=t_fail), pde_info=sol.info, failure_info=p_saddle.info,
        figure=png.name, provenance=_provenance(),
    )
    _write_results(out, "pe_value_map", res)
    return res


def pde_compare(out_dir: str | Path, samples: int = 10_000, runs: int = 400, seed: int = 0, *,
                states: Sequence[Sequence[float]] = DEFAULT_STATES, t: float | None = None, h: float = 0.02,
                half_width: float | None = None, time_steps: int | None = None, sim_samples: int | None = None,
                simulate: bool = True, game: Game | None = None, **game_kw: Any) -> dict:
    """Path-integral estimates against the PDE reference in the pursuit--evasion game.

    For every state, :func:`saddlepath.solve` with ``samples`` paths (once with
    the Brownian-bridge exit correction, once without) is compared with the
    PDE's ``ξ``, ``J``, ``u*``: the deviation in units of the reported Monte
    Carlo standard error (``z``), and the PDE error estimate ``|fine − coarse|``
    from a refinement pair.  With ``simulate``, :func:`saddlepath.simulate`
    plays ``runs`` closed-loop games from the first state (``sim_samples``
    paths per decision, default ``samples``) and its failure probability and
    95 % Wilson interval are compared with the PDE failure probability under
    the exact saddle point.

    Parameters
    ----------
    out_dir : str or Path
        Where ``pde_compare.png`` and ``results.json`` (key ``"pde_compare"``) go.
    samples : int
        Sample paths per :func:`saddlepath.solve` call.
    runs : int
        Closed-loop runs of :func:`saddlepath.simulate`.
    seed : int
        Seed of the Monte Carlo estimates.
    states : sequence of (2,) states
        Where to compare (outside the capture disk).
    t : float, optional
        Time of the comparison (default ``t0``).
    h, half_width, time_steps :
        The fine PDE grid (see :func:`pe_value_map`); the coarse partner has ``2h``.
    sim_samples : int, optional
        Sample paths per closed-loop decision.
    simulate : bool
        Run the closed-loop comparison.
    game : Game, optional
        A pursuit--evasion game to use instead of building one from ``game_kw``
        (reusing a game object reuses its compiled estimators).
    **game_kw :
        Arguments of :func:`saddlepath.examples.pursuit_evasion`.

    Returns
    -------
    dict
        The results written to ``results.json``.
    """
    out, game, t, hw = _setup(out_dir, game, game_kw, t, half_width)
    t_start = time.perf_counter()
    fine, coarse = pde_pair(game, hw, h, time_steps)
    t_pde = time.perf_counter() - t_start
    rows = [_compare_state(game, fine, coarse, np.asarray(x, dtype=float), t, samples, seed) for x in states]
    closed = None
    if simulate:
        closed = _compare_closed_loop(game, fine, coarse, np.asarray(states[0], dtype=float), hw, int(runs),
                                      int(sim_samples or samples), int(seed))
    png = out / "pde_compare.png"
    _plot_compare(rows, closed, game, samples, png)
    res = dict(game=game.describe(), lam=fine.lam, samples=int(samples), seed=int(seed), t=t, states=rows,
               closed_loop=closed,
               grid=dict(fine=dict(shape=list(fine.grid.shape), h=float(fine.grid.h[0]),
                                   time_steps=fine.info["time_steps"]),
                         coarse=dict(shape=list(coarse.grid.shape), h=float(coarse.grid.h[0]),
                                     time_steps=coarse.info["time_steps"]), half_width=hw),
               seconds_pde=t_pde, figure=png.name, provenance=_provenance())
    _write_results(out, "pde_compare", res)
    return res


def _compare_state(game: Game, fine, coarse, x: np.ndarray, t: float, samples: int, seed: int) -> dict:
    """One state of :func:`pde_compare`: the PDE's ``ξ, J, u*, v*`` with their error estimates, and
    :func:`saddlepath.solve` with and without the bridge against them."""
    uf, vf = fine.controls(x, t)
    uc, _ = coarse.controls(x, t)
    ref = dict(xi=float(fine.xi(x, t)), value=float(fine.value(x, t)), u=np.asarray(uf), v=np.asarray(vf))
    err = dict(xi=abs(float(fine.xi(x, t) - coarse.xi(x, t))),
               value=abs(float(fine.value(x, t) - coarse.value(x, t))), u=np.abs(np.asarray(uf - uc)))
    row = dict(x=x.tolist(), t=t, pde=dict(xi=ref["xi"], value=ref["value"], u=ref["u"].tolist(),
                                           v=ref["v"].tolist()),
               pde_error=dict(xi=err["xi"], value=err["value"], u=err["u"].tolist()))
    for bridge in (True, False):
        t1 = time.perf_counter()
        s = solve(game, x, t, samples=samples, seed=seed, proposal=None, time_step=False,
                  engine=EngineOptions(bridge=bridge))
        el = time.perf_counter() - t1
        z = dict(xi=(s.xi - ref["xi"]) / s.xi_stderr, value=(s.value - ref["value"]) / s.value_stderr,
                 u=((s.u - ref["u"]) / s.u_stderr).tolist())
        row["bridge" if bridge else "grid_check"] = dict(
            xi=s.xi, xi_stderr=s.xi_stderr, value=s.value, value_stderr=s.value_stderr, u=s.u.tolist(),
            u_stderr=s.u_stderr.tolist(), v=s.v.tolist(), v_stderr=s.v_stderr.tolist(), ess=s.ess, z=z,
            seconds=el, within_4se=bool(
                abs(s.xi - ref["xi"]) <= 4 * s.xi_stderr + err["xi"]
                and abs(s.value - ref["value"]) <= 4 * s.value_stderr + err["value"]
                and np.all(np.abs(s.u - ref["u"]) <= 4 * s.u_stderr + err["u"])))
    return row


def _compare_closed_loop(game: Game, fine, coarse, x: np.ndarray, hw: float, runs: int, samples: int,
                         seed: int) -> dict:
    """:func:`saddlepath.simulate`'s failure probability from ``x`` against the PDE's under the exact saddle point."""
    bounds = [(-hw, hw)] * 2
    t1 = time.perf_counter()
    p_saddle = pde.failure_probability(game, bounds, fine.grid.shape, policy="saddle", solution=fine,
                                       time_steps=fine.info["time_steps"])
    p_coarse = pde.failure_probability(game, bounds, coarse.grid.shape, policy="saddle", solution=coarse,
                                       time_steps=coarse.info["time_steps"])
    t_fail = time.perf_counter() - t1
    t1 = time.perf_counter()
    ro = simulate_closed_loop(game, x, runs=runs, samples=samples, seed=seed, progress=False)
    el = time.perf_counter() - t1
    lo, hi = ro.ci
    p = float(p_saddle.probability(x, float(game.t0)))
    return dict(x0=x.tolist(), runs=runs, samples=samples,
                simulate_failure_probability=float(ro.failure_probability), ci=[float(lo), float(hi)],
                pde_failure_probability=p,
                pde_error=abs(p - float(p_coarse.probability(x, float(game.t0)))),
                pde_in_ci=bool(lo <= p <= hi), seconds_simulate=el, seconds_pde=t_fail)


def _plot_compare(rows: list[dict], closed: dict | None, game: Game, samples: int, png: Path) -> None:
    """The figure of :func:`pde_compare`: ξ, J and u* per state, Monte Carlo (bridge / grid check) against the PDE."""
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.8), dpi=120)
    idx = np.arange(len(rows))
    for ax, key, label in ((axes[0], "xi", r"$\xi$"), (axes[1], "value", r"$J$")):
        ax.plot(idx, [r["pde"][key] for r in rows], "ks", label="PDE", markersize=7)
        for off, name, col in ((-0.12, "bridge", "tab:blue"), (0.12, "grid_check", "tab:orange")):
            ax.errorbar(idx + off, [r[name][key] for r in rows], yerr=[4 * r[name][key + "_stderr"] for r in rows],
                        fmt="o", color=col, capsize=3,
                        label=("MC, bridge" if name == "bridge" else "MC, grid check") + r" ($\pm4$ SE)")
        ax.set_xticks(idx, [f"({r['x'][0]:g}, {r['x'][1]:g})" for r in rows])
        ax.set_ylabel(label)
        ax.set_xlabel("state")
    axes[0].legend(fontsize=7)
    ax = axes[2]
    for c, mk in ((0, "o"), (1, "^")):
        ax.plot(idx + 0.05 * c, [r["pde"]["u"][c] for r in rows], "k" + ("s" if c == 0 else "D"),
                label=f"PDE $u_{'xy'[c]}$")
        ax.errorbar(idx + 0.05 * c - 0.12, [r["bridge"]["u"][c] for r in rows],
                    yerr=[4 * r["bridge"]["u_stderr"][c] for r in rows], fmt=mk, color="tab:blue", capsize=3,
                    label=f"MC bridge $u_{'xy'[c]}$")
    ax.set_xticks(idx, [f"({r['x'][0]:g}, {r['x'][1]:g})" for r in rows])
    ax.set_ylabel(r"$u^*$")
    ax.legend(fontsize=7)
    title = f"pursuit–evasion T={game.T:g}: path integral ({samples} samples) vs PDE"
    if closed and "pde_failure_probability" in closed:
        title += (f";  P_fail PDE {closed['pde_failure_probability']:.3f}, simulate "
                  f"{closed['simulate_failure_probability']:.3f} [{closed['ci'][0]:.3f}, {closed['ci'][1]:.3f}]")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(png)
    plt.close(fig)
