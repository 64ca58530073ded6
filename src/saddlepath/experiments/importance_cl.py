"""Importance sampling in the closed loop: paper Experiment 2's aware agent with far fewer samples.

``saddlepath experiment is-exp2 --out DIR [--runs 100] [--set is_samples=1000] [--set plain_samples=1000]
[--set defensive=0.1] [--set warmup=3] [--set warmup_samples=10000] [--set reference=docs/results/paper-exp2]
[--set tracking_samples=1000,500] [--set stiffness=100] [--set clearance=0.01]``

Series (γ² = 3, η = 1, agent u*, adversary v*, seed as given):

* ``importance S=…``: warm-started importance sampling
  (:class:`saddlepath.importance.WarmStart`, step 0.5, defensive share ``defensive``,
  ``warmup`` refinement iterations of ``warmup_samples`` paths at each run's first decision)
  with ``is_samples`` paths per decision;
* ``tracking S=…``: one fixed state-feedback proposal for every decision of every run,
  :func:`saddlepath._planning.action.tracking_proposal` (the minimum-action path from the start with
  clearance ``clearance``, LQR tracking with ``stiffness``, defensive share ``defensive``, no
  fallback), with ``tracking_samples`` paths per decision (batches of ``--batch`` runs);
* ``plain S=…``: the plain estimator at ``plain_samples`` paths per decision (the
  same budget without importance sampling);
* ``auto S=…``: automatic importance sampling (:mod:`saddlepath._planning.auto`, planned once from the start
  state) at 10³ and 300 paths per decision (:mod:`saddlepath.experiments.auto_series`);
* the reference: the plain estimator at 10⁴ paths, read from the ``exp2_aware``
  series of a ``paper-exp2`` output folder (``reference``) when it is there, so
  those long runs are not repeated.

``results.json`` holds every series' P_fail with its 95 % Wilson interval, wall
seconds per run, the ESS along the runs and the saddle point's predicted P*_fail from the start
(``predicted.json``; ``--set predicted=false`` skips it); ``ess_along_runs.png`` plots the
median ESS per decision as a share of the samples, ``pfail.png`` the P_fail and
``trajectories.png`` the runs of the plain 10⁴ and the tracking series (with the
minimum-action path).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from .. import plotting
from .._closed_loop.simulate import DEFAULT_DEFENSIVE, Rollouts
from .._planning.action import minimum_action, tracking_proposal
from ..importance import WarmStart
from .auto_series import OWN_KEYS as AUTO_KEYS
from .auto_series import auto_labels, run_auto_series
from .common import Settings, provenance, save_figure, series_summary, write_results
from .paper import UNICYCLE_X0, unicycle_game
from .predicted import cached_prediction, compare
from .store import RunStore, run_series

_OWN = ("is_samples", "plain_samples", "defensive", "reference", "warmup", "warmup_samples", "tracking_samples",
        "stiffness", "clearance", "predicted", *AUTO_KEYS)


def _reference_store(path: Path | None) -> RunStore | None:
    return RunStore(Path(path), True) if path is not None and RunStore.exists_in(Path(path)) else None


def _reference(path: Path | None, runs: int) -> Rollouts | None:
    """The plain 10⁴-sample aware series of a paper-exp2 folder, or None."""
    if path is None or not RunStore.exists_in(Path(path)):
        return None
    store = RunStore(Path(path), True)
    if not any(r < runs for r in store.done("exp2_aware")):
        return None
    game = unicycle_game(Settings(out=Path(path)), gamma2=3.0, eta=1.0)
    return run_series(store, "exp2_aware", game, UNICYCLE_X0, runs=runs, samples=10_000, seed=0,
                      progress=False, report_only=True)


def is_exp2(s: Settings) -> dict:
    """Experiment 2's aware agent: warm-started importance sampling at reduced samples vs the plain estimator."""
    runs = s.get("runs", 100)
    over = dict(s.overrides or {})
    own = {k: over.pop(k) for k in _OWN if k in over}
    game_s = Settings(**{**s.__dict__, "overrides": over})
    is_samples = [int(v) for v in np.atleast_1d(own.get("is_samples", s.samples or 1000))]
    plain_samples = [int(v) for v in np.atleast_1d(own.get("plain_samples", 1000))]
    defensive = float(own.get("defensive", DEFAULT_DEFENSIVE))
    ref_dir = own.get("reference", "docs/results/paper-exp2")
    if str(ref_dir).lower() in ("", "none"):
        ref_dir = None
    store = RunStore(s.out, s.resume or s.report_only, ray=s.ray_options)
    game = unicycle_game(game_s, gamma2=3.0, eta=1.0)
    warm = WarmStart(defensive=defensive, warmup=int(own.get("warmup", 3)),
                     warmup_samples=int(own.get("warmup_samples", 10_000)))
    tracking_samples = [int(v) for v in np.atleast_1d(own.get("tracking_samples", 1000)) if int(v) > 0]
    stiffness = float(own.get("stiffness", 100.0))
    clearance = float(own.get("clearance", 0.01))
    series: dict[str, Rollouts] = {}
    # the saddle point's own P*_fail from the start (one large solve, cached; --set predicted=false skips it)
    pred = cached_prediction(s.out, game, UNICYCLE_X0) if bool(own.get("predicted", True)) else None
    for S in plain_samples:
        series[f"plain S={S}"] = run_series(store, f"plain S={S}", game, UNICYCLE_X0, runs=runs, samples=S, seed=s.seed,
                                            bridge=s.bridge, progress=s.progress, batch=max(s.batch, 100),
                                            report_only=s.report_only)
    for S in is_samples:
        series[f"importance S={S}"] = run_series(store, f"importance S={S}", game, UNICYCLE_X0, runs=runs, samples=S,
                                                 seed=s.seed, bridge=s.bridge, progress=s.progress,
                                                 batch=max(s.batch, 100), proposal=warm, report_only=s.report_only)
    tracking = None
    if tracking_samples:
        # one state-feedback law for every decision of every run: minimum-action path from the start + LQR
        ma = minimum_action(game, np.asarray(UNICYCLE_X0, float), clearance=clearance)
        tracking = tracking_proposal(game, UNICYCLE_X0, stiffness=stiffness, defensive=defensive, ma=ma)
    for S in tracking_samples:
        series[f"tracking S={S}"] = run_series(store, f"tracking S={S}", game, UNICYCLE_X0, runs=runs, samples=S,
                                               seed=s.seed, bridge=s.bridge, progress=s.progress,
                                               batch=s.batch, proposal=tracking,
                                               report_only=s.report_only)
    ref_store = _reference_store(Path(ref_dir) if ref_dir else None)
    if ref_store is not None and all(ref_store.done(f"exp2_aware {k}") for k in auto_labels(s)):
        # paper-exp2's aware auto series are these very runs (same game, start, seed and settings): read them
        series.update(run_auto_series(replace(s, report_only=True, out=Path(ref_dir)), ref_store, "exp2_aware",
                                      unicycle_game(Settings(out=Path(ref_dir)), gamma2=3.0, eta=1.0), UNICYCLE_X0))
    else:
        series.update(run_auto_series(s, store, "exp2_aware", game, UNICYCLE_X0))
    ref = _reference(Path(ref_dir) if ref_dir else None, runs)
    if ref is not None:
        series = {"plain S=10000 (paper-exp2)": ref, **series}
    res = dict(experiment="is-exp2", runs=runs, is_samples=is_samples, plain_samples=plain_samples,
               defensive=defensive, warm_start=warm.describe(), reference=str(ref_dir) if ref is not None else None,
               tracking_samples=tracking_samples,
               tracking=None if tracking is None else dict(
                   tracking.describe(), stiffness=stiffness, clearance=clearance, action=ma.action,
                   action_cost=ma.cost, action_kl=ma.kl, path=np.round(ma.path[::10, :2], 5).tolist()),
               series={})
    for name, ro in series.items():
        ess = np.asarray(ro.ess, float)
        med = np.nanmedian(np.where(np.isfinite(ess), ess, np.nan), axis=0) if np.isfinite(ess).any() else None
        res["series"][name] = dict(series_summary(ro), seconds_per_run=ro.seconds / max(ro.runs, 1),
                                   ess_share_median=float(np.nanmedian(ess) / ro.samples) if med is not None else None,
                                   **compare(ro.failure_probability, ro.ci, ro.runs, pred))
    if ref is not None:
        r = res["series"]["plain S=10000 (paper-exp2)"]
        for name in series:
            if name.startswith(("importance", "tracking", "auto")):
                row = res["series"][name]
                lo, hi = r["ci"]
                row["vs_reference"] = dict(
                    samples_ratio=10_000 / row["samples"],
                    wall_time_ratio=r["seconds_per_run"] / row["seconds_per_run"],
                    p_fail_inside_reference_ci=bool(lo <= row["failure_probability"] <= hi),
                    reference_inside_own_ci=bool(row["ci"][0] <= r["failure_probability"] <= row["ci"][1]))
    # figures
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, ro in series.items():
        ess = np.asarray(ro.ess, float)
        if not np.isfinite(ess).any():
            continue
        with np.errstate(all="ignore"):
            med = np.nanmedian(ess, axis=0) / ro.samples
        t = game.t0 + game.dt * np.arange(med.size)
        ax.plot(t, med, lw=1.2, label=name)
    ax.set_yscale("log")
    ax.set_xlabel("t")
    ax.set_ylabel("ESS / samples (median over running runs)")
    ax.set_title("ESS along the runs: Experiment 2, aware agent", fontsize=9)
    ax.legend(fontsize=7)
    figs = [save_figure(fig, s, "ess_along_runs.png")]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    names = list(series)
    ps = [series[n].failure_probability for n in names]
    cis = np.array([series[n].ci for n in names])
    yerr = np.maximum([np.subtract(ps, cis[:, 0]), np.subtract(cis[:, 1], ps)], 0.0)  # rounding at p = 0 or 1
    ax.errorbar(range(len(names)), ps, yerr=yerr, fmt="o", capsize=4)
    ax.set_xticks(range(len(names)))
    ax.set_xticklabels(names, fontsize=7, rotation=10)
    ax.set_ylabel("$P_{fail}$ (95% Wilson)")
    if pred is not None:
        ax.axhline(pred["failure_probability"], color="C3", lw=1.0,
                   label=f"predicted saddle $P^*_{{fail}}$ = {pred['failure_probability']:.2g}")
        ax.legend(fontsize=7)
    ax.set_title("Experiment 2, aware agent: failure probability", fontsize=9)
    figs.append(save_figure(fig, s, "pfail.png"))
    # trajectories: the plain 10⁴ agent beside the tracked agents, with the minimum-action path
    shown = [n for n in series if n.startswith(("plain S=10000", "tracking"))]
    if shown:
        fig, axes = plt.subplots(1, len(shown), figsize=(4.2 * len(shown), 4.4), squeeze=False)
        for ax, name in zip(axes[0], shown):
            ro = series[name]
            plotting.plot_unicycle_runs(ax, ro, title=name)
            if tracking is not None and name.startswith("tracking"):
                ax.plot(ma.path[:, 0], ma.path[:, 1], "k--", lw=1.0, label="minimum-action path")
                ax.legend(fontsize=7, loc="lower right")
        figs.append(save_figure(fig, s, "trajectories.png"))
    res["figures"] = figs
    res["provenance"] = provenance(s)
    write_results(s.out, res)
    return res
