"""The automatic-importance-sampling series of the paper experiments (``importance="auto"``).

Beside each published plain 10⁴-sample series, ``paper-exp1``, ``paper-exp2`` and ``is-exp2`` play
the same game with :mod:`saddlepath._planning.auto` at 10³ and 300 samples per decision (``--set
auto=1000,300``; ``--set auto=none`` skips them; ``--set auto_runs=N`` sets their runs, default
100).  The runs are stored without their paths (no figure draws them); the figure is the failure
probability of every series beside the saddle point's own predicted one.
"""

from __future__ import annotations

import time

import matplotlib.pyplot as plt
import numpy as np

from .._closed_loop.simulate import Rollouts
from .._planning.auto import AutoImportance
from .common import Settings, save_figure, series_summary
from .store import RunStore, run_series

__all__ = ["AUTO_SAMPLES", "auto_samples", "auto_labels", "auto_runs", "run_auto_series", "auto_rows", "auto_figure"]

#: samples per decision of the auto series
AUTO_SAMPLES = (1000, 300)
#: the keys of ``--set`` this module reads (not game parameters)
OWN_KEYS = ("auto", "auto_runs")


def auto_samples(s: Settings) -> tuple[int, ...]:
    """The auto series' samples per decision (``--set auto=…``; ``none`` for no series)."""
    value = (s.overrides or {}).get("auto", AUTO_SAMPLES)
    if isinstance(value, str) and value.lower() in ("none", "", "false"):
        return ()
    return tuple(int(v) for v in np.atleast_1d(value) if int(v) > 0)


def auto_labels(s: Settings) -> list[str]:
    """The auto series' labels (``"auto S=…"``), as :func:`run_auto_series` names them."""
    return [f"auto S={S}" for S in auto_samples(s)]


def auto_runs(s: Settings) -> int:
    return int((s.overrides or {}).get("auto_runs", 100))


def run_auto_series(s: Settings, store: RunStore, name: str, game, x0, agent: str = "saddle") -> dict[str, Rollouts]:
    """``{series name: Rollouts}`` of the auto series of one game (``name`` prefixes the series names).
    Each series' ``extra["wall_seconds"]`` is the wall time of the call that simulated it (planning and
    compilation included; about 0 when everything was already stored).  With ``--report-only`` a series
    not in the store is left out."""
    out = {}
    for S in auto_samples(s):
        if s.report_only and not store.done(f"{name} auto S={S}"):
            continue  # a folder made before the auto series existed
        t0 = time.perf_counter()
        ro = run_series(store, f"{name} auto S={S}", game, x0, runs=auto_runs(s), samples=S, seed=s.seed,
                        agent=agent, adversary="saddle", bridge=s.bridge, progress=s.progress, batch=s.batch,
                        proposal=AutoImportance(), report_only=s.report_only, thin=True)
        ro.extra["wall_seconds"] = time.perf_counter() - t0
        out[f"auto S={S}"] = ro
    return out


def auto_rows(series: dict[str, Rollouts], compare_to) -> dict:
    """The results rows of the auto series (``compare_to(ro)``: the predicted-against-played fields)."""
    rows = {}
    for label, ro in series.items():
        ess = np.asarray(ro.ess, float)
        rows[label] = dict(series_summary(ro), importance="auto",
                           median_ess_share=float(np.nanmedian(ess) / ro.samples) if np.isfinite(ess).any() else None,
                           **compare_to(ro))
    return rows


def auto_figure(s: Settings, panels: dict[str, dict], name: str) -> str:
    """One panel per game: P_fail with its 95 % interval for each series, and the predicted P*_fail
    (a line with its ±2 standard-error band) where there is one."""
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6), squeeze=False)
    for ax, (title, rows) in zip(axes[0], panels.items()):
        labels = list(rows)
        p = np.array([rows[k]["failure_probability"] for k in labels])
        lo = np.array([rows[k]["ci"][0] for k in labels])
        hi = np.array([rows[k]["ci"][1] for k in labels])
        xs = np.arange(len(labels))
        ax.errorbar(xs, p, yerr=[p - lo, hi - p], fmt="o", capsize=4, color="C0", label="played (95% CI)")
        pred = next((rows[k] for k in labels if "predicted_failure_probability" in rows[k]), None)
        if pred is not None:
            q, se = pred["predicted_failure_probability"], pred["predicted_stderr"]
            ax.axhline(q, color="C3", lw=1.2, label=f"predicted $P^*_{{fail}}$ = {q:.3g}")
            ax.axhspan(q - 2 * se, q + 2 * se, color="C3", alpha=0.15)
        ax.set_xticks(xs, labels, rotation=20, fontsize=8)
        ax.set_ylim(-0.02, 1.02)
        ax.set_ylabel("$P_{fail}$")
        ax.set_title(title, fontsize=9)
        ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    return save_figure(fig, s, name)
