"""Figures in the paper's style (SPEC §4): green runs stayed safe, blue runs failed,
red obstacles/capture disk, yellow star the start, magenta star the target."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Circle, Rectangle  # noqa: E402

from .examples.unicycle import UNICYCLE_OBSTACLES, UNICYCLE_OUTER  # noqa: E402

SAFE, FAILED = "#2ca02c", "#1f77b4"

__all__ = ["unicycle_axes", "plot_unicycle_runs", "plot_pursuit_runs", "plot_pfail_curve", "plot_ess", "save"]


def unicycle_axes(ax):
    """Draw the unicycle arena: outer boundary and red obstacles."""
    (x0, y0), (x1, y1) = UNICYCLE_OUTER
    ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, lw=2.0, ec="red"))
    for (a, b), (c, d) in UNICYCLE_OBSTACLES:
        ax.add_patch(Rectangle((a, b), c - a, d - b, color="red", alpha=0.85, lw=0))
    ax.set_xlim(x0 - 0.02, x1 + 0.02)
    ax.set_ylim(y0 - 0.02, y1 + 0.02)
    ax.set_aspect("equal")
    ax.set_xlabel("$p_x$")
    ax.set_ylabel("$p_y$")


def _lengths(ro):
    steps = ro.trajectories.shape[1] - 1
    dt = ro.game["dt"]
    t0 = ro.game["t0"]
    end = np.where(ro.failed, np.rint((ro.exit_time - t0) / dt), steps)
    return end.astype(int)


def plot_unicycle_runs(ax, ro, title: str = "", start=(-0.4, -0.4), target=(0.0, 0.0)):
    """Trajectories of closed-loop unicycle runs over the arena."""
    unicycle_axes(ax)
    ends = _lengths(ro)
    for i in range(ro.runs):
        tr = ro.trajectories[i, : ends[i] + 1]
        ax.plot(tr[:, 0], tr[:, 1], color=FAILED if ro.failed[i] else SAFE, lw=0.7, alpha=0.75)
    ax.plot(*start, marker="*", color="gold", ms=16, mec="k", mew=0.6, zorder=5)
    ax.plot(*target, marker="*", color="magenta", ms=16, mec="k", mew=0.6, zorder=5)
    lo, hi = ro.ci
    ax.set_title(f"{title}\n$P_{{fail}}$ = {ro.failure_probability:.2f}  (95% CI {lo:.2f}–{hi:.2f}, {ro.runs} runs)",
                 fontsize=9)


def plot_pursuit_runs(ax, trajectories, failed, rho: float, start=(0.3, 0.3), title: str = ""):
    """Relative-position trajectories with the red capture disk."""
    ax.add_patch(Circle((0, 0), rho, color="red", alpha=0.8, lw=0))
    for tr, f in zip(trajectories, failed):
        ax.plot(tr[:, 0], tr[:, 1], color=FAILED if f else SAFE, lw=1.0)
    ax.plot(*start, marker="*", color="gold", ms=16, mec="k", mew=0.6, zorder=5)
    ax.set_aspect("equal")
    ax.set_xlabel("$p_x = p^E_x - p^P_x$")
    ax.set_ylabel("$p_y = p^E_y - p^P_y$")
    ax.set_title(title, fontsize=9)
    ax.grid(True, alpha=0.3)


def plot_pfail_curve(ax, xs, ps, cis, label="saddle point", xlabel="$r_v$"):
    ps = np.asarray(ps)
    lo = np.maximum(ps - np.asarray([c[0] for c in cis]), 0.0)  # rounding at p = 0 or 1
    hi = np.maximum(np.asarray([c[1] for c in cis]) - ps, 0.0)
    ax.errorbar(xs, ps, yerr=[lo, hi], fmt="o-", capsize=3, label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("$P_{fail}$ (evader captured)")
    ax.grid(True, alpha=0.3)


def plot_ess(ax, ess_by_label: dict, dt: float):
    """Median (over runs) effective sample size along a run, one line per label."""
    for label, ess in ess_by_label.items():
        med = np.nanmedian(np.where(np.isfinite(ess), ess, np.nan), axis=0)
        ax.semilogy(np.arange(med.size) * dt, med, label=label)
    ax.set_xlabel("t")
    ax.set_ylabel("ESS (median over runs)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)


def save(fig, path) -> str:
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return str(path)
