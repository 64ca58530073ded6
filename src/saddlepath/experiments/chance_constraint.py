"""The chance-constrained game: for each target failure probability, the calibrated ``η``, the
saddle point's predicted ``P*_fail`` at it, the closed loop's played ``P_fail`` and (pursuit–evasion)
the PDE's ``P_fail`` under the exact saddle point at that ``η``."""

from __future__ import annotations

import json
import time

import matplotlib.pyplot as plt
import numpy as np

from .. import examples, plotting
from .._planning.auto import AUTO_V1
from ..risk import calibrate_eta
from .common import Settings, provenance, series_summary, write_results
from .pde_validation import saddle_failure_pair
from .predicted import tracking
from .store import RunStore, run_series

TARGETS = (0.05, 0.1, 0.2, 0.3)
#: paths of each case's calibration batch (``--set calibration_samples=N`` sets all): the unicycle's
#: importance-sampled weights need more paths for the same standard error at the root
CALIBRATION_SAMPLES = {"pe": 200_000, "unicycle-g2": 500_000, "unicycle-g7": 500_000}

#: the games of the experiment: name → (factory, its parameters, start state)
CASES = {
    "pe": (examples.pursuit_evasion, dict(rv2=2.0), examples.START["pursuit-evasion"]),
    "unicycle-g2": (examples.unicycle, dict(gamma2=2.0), examples.START["unicycle"]),
    "unicycle-g7": (examples.unicycle, dict(gamma2=7.0), examples.START["unicycle"]),
}


def _proposal(case: str, game, x0):
    """Plain sampling for pursuit–evasion; on the unicycle, where plain weights are degenerate at the
    start, the minimum-action tracking proposal with a defensive share (its weights keep every
    η's estimate unbiased, so one proposal serves the whole η curve)."""
    return tracking(game, x0) if case.startswith("unicycle") else None


def _calibrations(s: Settings, case: str, game, x0, targets, samples: int) -> dict:
    """Calibrated η per target, cached in ``calibration-<case>.json`` (deterministic, but slow)."""
    path = s.out / f"calibration-{case}.json"
    cached = json.loads(path.read_text()) if path.exists() and (s.resume or s.report_only) else {}
    out, proposal = {}, None
    for target in targets:
        key = f"{target:g}"
        hit = cached.get(key)
        if hit is not None and hit["samples"] == samples and hit["seed"] == s.seed:
            out[key] = hit
            continue
        if s.report_only:
            raise ValueError(f"no stored calibration for {case} at target {target} in {path}")
        if proposal is None:
            proposal = _proposal(case, game, x0) or False
        try:
            cal = calibrate_eta(game, x0, target, samples=samples, seed=s.seed, proposal=proposal or None)
        except ValueError as e:  # an unreliable (or unreachable) root: recorded as refused, not played
            out[key] = dict(target=target, refused=str(e), samples=samples, seed=s.seed,
                            proposal="tracking" if proposal else None)
            path.write_text(json.dumps({**cached, **out}, indent=1))
            continue
        out[key] = dict(target=target, eta=cal.eta, predicted=cal.predicted, predicted_stderr=cal.predicted_stderr,
                        failure_probability=cal.failure_probability,
                        failure_probability_stderr=cal.failure_probability_stderr, reachable=list(cal.reachable),
                        ess=cal.solution.ess, samples=samples, seed=s.seed, seconds=cal.seconds,
                        proposal="tracking" if proposal else None, warnings=cal.warnings)
        path.write_text(json.dumps({**cached, **out}, indent=1))
    return out


def _pde(s: Settings, case: str, game, x0, h: float) -> dict:
    """P_fail under the exact saddle point from the PDE at spacings h and 2h; the first-order
    Richardson extrapolation ``2 p_h − p_2h`` (the scheme converges at first order in h, see the docs),
    with the size of its correction as the error estimate.  Cached per ``(η, h)`` in
    ``pde-<case>.json`` (deterministic, and minutes per η at h = 0.01)."""
    path = s.out / f"pde-{case}.json"
    cached = json.loads(path.read_text()) if path.exists() and (s.resume or s.report_only) else {}
    key = f"eta={float(game.eta)!r},h={float(h)!r}"
    if key not in cached:
        t0 = time.perf_counter()
        p, p2 = saddle_failure_pair(game, x0, h=h)
        cached[key] = dict(h=h, fine=p, coarse=p2, extrapolated=2 * p - p2, error=abs(p - p2),
                           seconds=time.perf_counter() - t0)
        path.write_text(json.dumps(cached, indent=1))
    return cached[key]


def _closed_loop_settings(s: Settings, case: str, samples: int) -> tuple[int, object]:
    """``(samples per decision, importance)`` of a case's closed loops: the experiment's samples and plain
    sampling on pursuit–evasion; on the unicycle, whose plain decisions rest on a few paths,
    ``--set unicycle_samples=`` (default 300) with ``--set unicycle_importance=`` (default ``auto``:
    :mod:`saddlepath._planning.auto` with the settings its stored series were played with,
    :data:`~saddlepath._planning.auto.AUTO_V1`; ``plain`` for the plain estimator)."""
    if not case.startswith("unicycle"):
        return samples, None
    over = s.overrides or {}
    mode = str(over.get("unicycle_importance", "auto")).lower()
    if mode not in ("auto", "plain"):
        raise ValueError(f"--set unicycle_importance must be auto or plain, got {mode!r}")
    return int(over.get("unicycle_samples", 300)), AUTO_V1 if mode == "auto" else None


def _case(s: Settings, store: RunStore, case: str, targets, runs: int, samples: int) -> dict:
    factory, params, x0 = CASES[case]
    game = factory(**params)
    calib_samples = int((s.overrides or {}).get("calibration_samples", CALIBRATION_SAMPLES[case]))
    cals = _calibrations(s, case, game, x0, targets, calib_samples)
    closed_loop = bool((s.overrides or {}).get("closed_loop", True))
    with_pde = case == "pe" and bool((s.overrides or {}).get("pde", True))
    rows = []
    cl_samples, importance = _closed_loop_settings(s, case, samples)
    for target in targets:
        cal = cals[f"{target:g}"]
        if "refused" in cal:  # calibrate_eta refused the root (the verdict): nothing to play at it
            rows.append(dict(cal))
            continue
        g = game.replace(eta=cal["eta"])
        row = dict(cal)
        series = f"{case}:target={target:g}"
        if closed_loop and not (s.report_only and not store.done(series)):  # a report leaves out series not begun
            ro = run_series(store, series, g, x0, runs=runs, samples=cl_samples, seed=s.seed,
                            bridge=s.bridge, progress=s.progress, batch=s.batch, report_only=s.report_only,
                            proposal=importance, thin=bool(importance))
            summ = series_summary(ro)
            lo, hi = ro.ci
            row.update(closed_loop=dict(failure_probability=ro.failure_probability, ci=[lo, hi], runs=ro.runs,
                                        samples=cl_samples, seconds_per_run=summ["seconds_per_run"],
                                        median_ess=summ["median_ess"], importance="auto" if importance else None),
                       target_in_ci=bool(lo <= target <= hi))
            row["predicted_in_ci"] = bool(lo <= cal["failure_probability"] <= hi)
        if with_pde:
            pde = _pde(s, case, g, x0, float((s.overrides or {}).get("pde_h", 0.02)))
            row["pde"] = pde
            row["pde_minus_target"] = pde["extrapolated"] - target
        rows.append(row)
    return dict(game=game.describe(), x0=list(x0), lam=game.lam, calibration_samples=calib_samples, targets=rows)


def _figure(res: dict, s: Settings) -> str:
    cases = list(res["cases"])
    fig, axes = plt.subplots(1, len(cases), figsize=(4.5 * len(cases), 4.2), squeeze=False)
    for ax, case in zip(axes[0], cases):
        rows = [r for r in res["cases"][case]["targets"] if "refused" not in r]
        if not rows:
            continue
        tg = np.array([r["target"] for r in rows])
        ax.plot([0, 0.35], [0, 0.35], color="0.6", lw=1, label="target")
        ax.errorbar(tg, [r["failure_probability"] for r in rows], yerr=[2 * r["failure_probability_stderr"] for r in rows],
                    fmt="o", color="red", ms=4, label="predicted P*_fail at η (fresh solve, ±2 SE)")
        played = [r for r in rows if "closed_loop" in r]
        if played:
            p = np.array([r["closed_loop"]["failure_probability"] for r in played])
            lo, hi = (np.array([r["closed_loop"]["ci"][i] for r in played]) for i in (0, 1))
            ax.errorbar(np.array([r["target"] for r in played]) + 0.004, p, yerr=[p - lo, hi - p], fmt="s",
                        color=plotting.FAILED, ms=4, label=f"closed loop, {played[0]['closed_loop']['runs']} runs "
                                                           f"(95% Wilson; {played[0]['closed_loop']['samples']} samples)")
        if all("pde" in r for r in rows):
            ax.plot(tg - 0.004, [r["pde"]["extrapolated"] for r in rows], "k^", ms=5, label="PDE, exact saddle point")
        ax.set_xlabel("target P_fail")
        ax.set_ylabel("failure probability")
        ax.set_title(f"{case}: η calibrated per target", fontsize=9)
        ax.legend(fontsize=7)
    name = "chance_constraint.png"
    plotting.save(fig, s.out / name)
    return name


def chance_constraint(s: Settings) -> dict:
    """η for target failure probabilities 0.05–0.3 (pursuit–evasion, unicycle γ² = 2 and 7): predicted against played."""
    runs, samples = s.get("runs", 200), s.get("samples", 10_000)
    over = s.overrides or {}
    targets = tuple(float(v) for v in np.atleast_1d(over.get("targets", TARGETS)))
    cases = [str(c) for c in np.atleast_1d(over.get("games", list(CASES)))]
    unknown = sorted(set(cases) - set(CASES))
    if unknown:
        raise ValueError(f"--set games: unknown {unknown}; choose from {sorted(CASES)}")
    store = RunStore(s.out, s.resume or s.report_only, ray=s.ray_options)
    res = dict(experiment="chance-constraint", runs=runs, samples=samples, targets=list(targets), cases={})
    for case in cases:
        res["cases"][case] = _case(s, store, case, targets, runs, samples)
        write_results(s.out, dict(res, provenance=provenance(s)))
    res["figures"] = [_figure(res, s)]
    res["provenance"] = provenance(s)
    write_results(s.out, res)
    return res
