"""Calibrating η to a target failure probability: one reweighted batch against dual ascent.

    .venv/bin/python benchmarks/calibration.py [--games pe,unicycle] [--target 0.1] [--repeats 3]
        [--ascent-seconds 600] [--out DIR]

Ours: :func:`saddlepath.calibrate_eta` (one batch reweighted in η, Brent's root, one confirming
solve; on the unicycle with the minimum-action tracking proposal, whose planning is timed too),
sized so that the predicted P*_fail's standard error is at most about 0.0025 (95 % within
±0.005): the JSON records it.  The reference: the authors' dual ascent (``find_eta_star.m`` of their chance-constrained
path-integral code): from η = 0, each iteration draws a fresh batch of 10⁶ uncontrolled paths,
estimates P̂_fail(η) by self-normalised weights, stops when |P̂ − Δ| < 0.01 and otherwise sets
η ← η + 0.001 (P̂ − Δ).  Each of its batches runs through the same engine (the estimator at the
game's η with per-path outputs, reweighted to the current η: η changes no path, so this is exactly
a fresh batch at η, without a recompilation per iteration).  It runs until it stops or for
``--ascent-seconds``; the JSON says which.  Work is counted in simulated path-steps, as
``paths × steps of the horizon`` (an upper bound: exited paths stop early in both methods).
Prints one JSON document and writes it to ``DIR/calibration.json``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

# isort: off
import saddlepath as sp  # noqa: E402  (before jax: one host device per core)
import jax  # noqa: E402
# isort: on
import numpy as np  # noqa: E402
from scipy.special import logsumexp  # noqa: E402

from saddlepath._engine import random as sprandom  # noqa: E402
from saddlepath._engine.options import EngineOptions  # noqa: E402
from saddlepath._estimate.estimator import get_estimator  # noqa: E402
from saddlepath.experiments.predicted import tracking  # noqa: E402  (plain weights are degenerate on the unicycle)

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import cpu_model  # noqa: E402

GAMES = {"pe": (sp.examples.pursuit_evasion, {}, (0.3, 0.3)),
         "unicycle": (sp.examples.unicycle, dict(gamma2=2.0), (-0.4, -0.4, 0.0, 0.0))}


def ours(game, x0, target, samples, repeats, proposal=False):
    """Wall time of calibrate_eta (planning the proposal included, when one is used)."""
    times, cal = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        prop = tracking(game, x0) if proposal else None
        cal = sp.calibrate_eta(game, x0, target, samples=samples, seed=0, proposal=prop)
        times.append(time.perf_counter() - t)
    paths = 2 * samples  # the calibration batch and the confirming solve
    return dict(proposal="tracking" if proposal else None, eta=cal.eta, predicted=cal.predicted,
                predicted_stderr=cal.predicted_stderr,
                fresh=cal.failure_probability, fresh_stderr=cal.failure_probability_stderr, samples=samples,
                seconds_first=times[0], seconds_median_after_first=statistics.median(times[1:] or times),
                path_steps=paths * game.steps)


def dual_ascent(game, x0, target, max_seconds, batch=1_000_000, rate=1e-3, tol=0.01):
    """The authors' iteration, each batch fresh (its own noise stream)."""
    est = get_estimator(game, 1, batch, EngineOptions(), per_path=True)
    xj = np.asarray([x0], np.float32)
    eta, it, history = 0.0, 0, []
    t0 = time.perf_counter()
    while True:
        key = sprandom.derive_key(1234, it)
        res = jax.device_get(est(xj, 0, np.zeros(1, np.uint32), np.ones(1, bool), key))
        lw = np.asarray(res["logw"][0], np.float64)
        e = np.asarray(res["exited"][0], np.float64)
        ok = np.isfinite(lw)
        lw = lw[ok] - (eta - game.eta) * e[ok] / game.lam
        p = float(np.sum(np.exp(lw - logsumexp(lw)) * e[ok]))
        it += 1
        history.append((eta, p))
        if abs(p - target) < tol:
            converged = True
            break
        eta = eta + rate * (p - target)
        if time.perf_counter() - t0 > max_seconds:
            converged = False
            break
    secs = time.perf_counter() - t0
    return dict(converged=converged, iterations=it, eta=history[-1][0], p_hat=history[-1][1], seconds=secs,
                seconds_per_iteration=secs / it, path_steps=it * batch * game.steps, batch=batch, rate=rate, tol=tol,
                history=history[:: max(1, len(history) // 50)])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--games", default="pe,unicycle")
    ap.add_argument("--target", type=float, default=0.1)
    ap.add_argument("--samples", type=int, default=200_000, help="calibration samples (pursuit–evasion)")
    ap.add_argument("--unicycle-samples", type=int, default=2_000_000,
                    help="calibration samples on the unicycle, with the tracking proposal")
    ap.add_argument("--no-ascent", action="store_true", help="time only ours (keep an earlier run's ascent figures)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--ascent-seconds", type=float, default=600.0)
    ap.add_argument("--out", type=Path, default=Path("docs/results/benchmark"))
    a = ap.parse_args(argv)
    out = dict(cpu=cpu_model(), devices=len(jax.devices()), backend=jax.default_backend(), jax=jax.__version__,
               target=a.target, date=time.strftime("%Y-%m-%d %H:%M"), games={})
    for name in a.games.split(","):
        factory, kw, x0 = GAMES[name]
        game = factory(**kw)
        uni = name == "unicycle"
        o = ours(game, x0, a.target, a.unicycle_samples if uni else a.samples, a.repeats, proposal=uni)
        out["games"][name] = dict(ours=o)
        if not a.no_ascent:
            d = dual_ascent(game, x0, a.target, a.ascent_seconds)
            out["games"][name].update(dual_ascent=d, work_ratio=d["path_steps"] / o["path_steps"],
                                      time_ratio=d["seconds"] / o["seconds_median_after_first"])
        print(json.dumps({name: out["games"][name]}, default=float), file=sys.stderr)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "calibration.json").write_text(json.dumps(out, indent=1, default=float))
    print(json.dumps(out, indent=1, default=float))


if __name__ == "__main__":
    main()
