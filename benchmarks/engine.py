"""Engine benchmark (issue 4): saddlepath.solve vs a plain NumPy rollout, in one process.

    .venv/bin/python benchmarks/engine.py [--repeats 11] [--no-closed-loop] [--no-scaling] [--no-batch] [--out DIR]

Prints one JSON document: per example, the compile time, the median time per
decision after compilation, nominal sample-steps per second (samples × steps
of the horizon, as the NumPy reference does them all) and the ratio against
the NumPy reference, both as a ratio of medians and as the median of paired
rounds (one reference run, then five engine calls); the time of one closed-loop unicycle run at the paper's
settings; one decision of a 50-run pursuit–evasion batch in one call and in sub-batches;
and the cost against samples and horizon (a log–log plot
``scaling.png`` in ``--out``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

# isort: off
import saddlepath as sp  # noqa: E402  (before jax: one host device per core)
import jax  # noqa: E402
# isort: on
import numpy as np  # noqa: E402
from numpy_reference import pursuit_evasion_rollout, unicycle_rollout  # noqa: E402

from saddlepath._engine.options import EngineOptions  # noqa: E402
from saddlepath._estimate.estimator import get_estimator  # noqa: E402


def _median_time(fn, repeats):
    ts = []
    for i in range(repeats):
        t = time.perf_counter()
        fn(i)
        ts.append(time.perf_counter() - t)
    return statistics.median(ts), ts


def bench_solve(game, x, repeats, devices=None, samples=10_000):
    opts = EngineOptions(devices=devices)
    t = time.perf_counter()
    est = get_estimator(game, 1, samples, opts)
    xj = np.asarray([x], np.float32)

    def call(i):
        jax.block_until_ready(est(xj, 0, np.zeros(1, np.uint32), np.ones(1, bool), 1000 + i))

    call(-1)
    compile_s = time.perf_counter() - t
    med, ts = _median_time(call, repeats)
    return dict(compile_s=compile_s, median_s=med, times=ts,
                sample_steps_per_s=samples * game.steps / med), call


def paired_ratio(ref, call, rounds: int, calls_per_round: int = 5):
    """The NumPy reference once, then ``calls_per_round`` engine calls, ``rounds`` times over.

    This machine's speed drifts by tens of percent over minutes; a ratio taken within one
    round compares the two at the same moment, and the median over rounds is the figure."""
    out = []
    for i in range(rounds):
        t = time.perf_counter()
        ref(100 + i)
        t_ref = time.perf_counter() - t
        t_eng, _ = _median_time(lambda j: call(10_000 + calls_per_round * i + j), calls_per_round)
        out.append(dict(numpy_s=t_ref, saddlepath_s=t_eng, ratio=t_ref / t_eng))
    return dict(rounds=out, median_ratio=statistics.median(r["ratio"] for r in out))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=11)
    ap.add_argument("--numpy-repeats", type=int, default=5)
    ap.add_argument("--no-closed-loop", action="store_true")
    ap.add_argument("--no-scaling", action="store_true")
    ap.add_argument("--no-batch", action="store_true", help="skip the 50-run batch decision")
    ap.add_argument("--out", default="results/benchmark")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    res = dict(machine=dict(platform=platform.platform(), cpus=os.cpu_count(), jax=jax.__version__,
                            backend=jax.default_backend(), devices=[str(d) for d in jax.devices()]))

    uni = sp.examples.unicycle()
    x_u = (-0.4, -0.4, 0.0, 0.0)
    pe = sp.examples.pursuit_evasion()
    x_p = (0.3, 0.3)
    for name, game, x, ref in (("unicycle", uni, x_u, lambda i: unicycle_rollout(x_u, seed=i)),
                               ("pursuit_evasion", pe, x_p, lambda i: pursuit_evasion_rollout(x_p, seed=i))):
        entry = dict(samples=10_000, steps=game.steps)
        entry["saddlepath"], call = bench_solve(game, x, a.repeats)
        if len(jax.devices()) > 1:
            entry["saddlepath_1_device"], _ = bench_solve(game, x, a.repeats, devices=1)
        med, ts = _median_time(ref, a.numpy_repeats)
        entry["numpy"] = dict(median_s=med, times=ts, sample_steps_per_s=10_000 * game.steps / med)
        entry["speedup_vs_numpy"] = med / entry["saddlepath"]["median_s"]
        entry["paired"] = paired_ratio(ref, call, a.numpy_repeats)
        res[name] = entry
        print(f"{name}: saddlepath {entry['saddlepath']['median_s'] * 1e3:.1f} ms/decision, "
              f"numpy {med * 1e3:.0f} ms, ratio {entry['speedup_vs_numpy']:.1f}x; paired rounds: median ratio "
              f"{entry['paired']['median_ratio']:.1f}x", file=sys.stderr)

    if not a.no_batch:
        # one decision for a closed-loop batch of 50 pursuit–evasion runs (as the r_v sweep makes
        # them): one compiled call over all 5·10⁵ paths against sub-batches of whole runs
        # (EngineOptions.batch_limit), in the same process
        batch = {}
        for label, limit in (("one_call", None), ("sub_batches", "auto")):
            est = get_estimator(pe, 50, 10_000, EngineOptions(batch_limit=limit))
            xs = np.tile(np.asarray([x_p], np.float32), (50, 1))

            def call(i, est=est, xs=xs):
                jax.block_until_ready(est(xs, 0, np.arange(50, dtype=np.uint32), np.ones(50, bool), 2000 + i))

            call(-1)
            med, ts = _median_time(call, 3)
            batch[label] = dict(runs_per_call=est.runs_per_call, median_s=med, times=ts)
        batch["speedup"] = batch["one_call"]["median_s"] / batch["sub_batches"]["median_s"]
        res["pursuit_evasion_batch_of_50"] = batch
        print(f"50-run batch decision: one call {batch['one_call']['median_s']:.2f} s, sub-batches "
              f"{batch['sub_batches']['median_s']:.2f} s ({batch['speedup']:.1f}x)", file=sys.stderr)

    if not a.no_closed_loop:
        g = sp.examples.unicycle(gamma2=3.0, eta=1.0)
        t = time.perf_counter()
        sp.simulate(g, x_u, runs=1, samples=10_000, seed=0, proposal=None, run=sp.RunOptions(progress=False))
        first = time.perf_counter() - t
        runs = []
        for s in (1, 2):
            t = time.perf_counter()
            r = sp.simulate(g, x_u, runs=1, samples=10_000, seed=s, proposal=None, run=sp.RunOptions(progress=False))
            runs.append(dict(seconds=time.perf_counter() - t, failed=bool(r.failed[0])))
        res["closed_loop_unicycle_run"] = dict(game="unicycle gamma2=3 eta=1", samples=10_000, decisions=1000,
                                               first_run_with_compile_s=first, runs=runs,
                                               median_s=statistics.median(r_["seconds"] for r_ in runs))
        print(f"closed loop: {res['closed_loop_unicycle_run']['median_s']:.1f} s per run", file=sys.stderr)

    if not a.no_scaling:
        rows = []
        for T in (2.5, 5.0, 10.0):
            g = sp.examples.unicycle(T=T)
            for S in (1_000, 10_000, 100_000):
                b, _ = bench_solve(g, x_u, max(3, a.repeats // 2), samples=S)
                rows.append(dict(T=T, steps=g.steps, samples=S, median_s=b["median_s"], compile_s=b["compile_s"]))
        res["scaling"] = rows
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(1, 2, figsize=(9, 3.6))
        for T in (2.5, 5.0, 10.0):
            r = [z for z in rows if z["T"] == T]
            ax[0].loglog([z["samples"] for z in r], [z["median_s"] for z in r], "o-", label=f"T={T:g}")
        for S in (1_000, 10_000, 100_000):
            r = [z for z in rows if z["samples"] == S]
            ax[1].loglog([z["steps"] for z in r], [z["median_s"] for z in r], "s-", label=f"{S} samples")
        ax[0].set(xlabel="samples per decision", ylabel="seconds per decision", title="unicycle, cost vs samples")
        ax[1].set(xlabel="horizon steps", title="cost vs horizon")
        for z in ax:
            z.legend(fontsize=8)
            z.grid(True, which="both", alpha=0.3)
        fig.tight_layout()
        fig.savefig(out / "scaling.png", dpi=120)
        res["scaling_figure"] = str(out / "scaling.png")

    (out / "benchmark.json").write_text(json.dumps(res, indent=2))
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
