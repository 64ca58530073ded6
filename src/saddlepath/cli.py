"""Command line: ``saddlepath solve|simulate|calibrate|experiment|list|cache``.

Examples::

    saddlepath solve unicycle --x -0.4 -0.4 0 0 --t 0 --samples 10000
    saddlepath solve pursuit-evasion --set rv2=3 --json
    saddlepath simulate unicycle --runs 10 --samples 2000 --set gamma2=7
    saddlepath calibrate pursuit-evasion --target 0.1 --figure eta.png
    saddlepath experiment paper-exp2 --out results/exp2 --runs 100 --samples 10000
    saddlepath experiment paper-exp2 --out results/exp2 --resume
    saddlepath cache info
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import matplotlib

from . import _disk_cache, examples
from ._api import solve
from ._closed_loop.run_options import RunOptions
from ._closed_loop.simulate import DEFAULT_DEFENSIVE, simulate
from ._engine import random as sprandom
from ._engine.options import EngineOptions
from ._planning.action import tracking_proposal
from ._planning.auto import AutoImportance
from .importance import WarmStart
from .risk import calibrate_eta

# The experiments and the figures import matplotlib, which is slow to import and which `solve`,
# `simulate` and `calibrate` without --figure do not need: they are imported where used.


def _value(text: str):
    if "," in text:
        return [_value(t) for t in text.split(",") if t]
    low = text.lower()
    if low in ("true", "false"):
        return low == "true"
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


def _seed(text: str) -> int:
    """``--seed``: a non-negative integer of any size (:func:`saddlepath._engine.random.check_seed`)."""
    try:
        seed = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"seed must be a non-negative integer, got {text!r}") from None
    try:
        return sprandom.check_seed(seed)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _samples(text: str):
    """``--samples``: a positive integer, or ``auto`` (``solve`` only)."""
    if text == "auto":
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"samples must be a positive integer or 'auto', got {text!r}") from None


def _overrides(items: list[str] | None) -> dict:
    out = {}
    for item in items or []:
        if "=" not in item:
            raise SystemExit(f"--set expects NAME=VALUE, got {item!r}")
        name, value = item.split("=", 1)
        out[name.strip()] = _value(value.strip())
    return out


def _proposal(args, game=None, x=None):
    """``simulate``'s ``proposal`` argument from the command line (default: ``"auto"``), for
    :func:`saddlepath._planning.choice.parse_proposal`."""
    defensive = DEFAULT_DEFENSIVE if args.defensive is None else args.defensive
    if args.tracking is not None:
        if args.proposal:
            raise SystemExit("--tracking and --proposal are two different proposals: give one")
        if args.warmup:
            raise SystemExit("--warmup applies to --proposal warm, not to --tracking")
        if not (args.tracking >= 0):
            raise SystemExit(f"--tracking must be a stiffness >= 0, got {args.tracking}")
        return tracking_proposal(game, x, stiffness=args.tracking, defensive=defensive)
    mode = args.proposal or "auto"
    if mode == "plain":
        if args.defensive is not None or args.warmup:
            raise SystemExit("--defensive and --warmup need importance sampling, not --proposal plain")
        return None
    if mode == "auto":
        if args.warmup:
            raise SystemExit("--warmup applies to --proposal warm, not to --proposal auto")
        return AutoImportance() if args.defensive is None else AutoImportance(defensive=args.defensive)
    return WarmStart(defensive=defensive, warmup=args.warmup)


def _example(name: str) -> examples.Example:
    try:
        return examples.get(name)
    except KeyError:
        raise SystemExit(f"unknown example {name!r}; choose one of: {_example_names()}") from None


def _example_names() -> str:
    return ", ".join(examples.names())


def _game(example: examples.Example, overrides: dict):
    try:
        return example.factory(**overrides)
    except TypeError as e:
        raise SystemExit(f"bad --set for {example.name}: {e}") from e


def _add_common(p):
    p.add_argument("--set", action="append", metavar="NAME=VALUE",
                   help="override an example parameter, e.g. --set gamma2=7 --set eta=1 (repeatable)")
    p.add_argument("--samples", type=_samples, default=None,
                   help="sample paths per decision (default 10000); solve also takes 'auto' (batches until the "
                        "reliability verdict holds, see --max-samples)")
    p.add_argument("--seed", type=_seed, default=0,
                   help="random seed, a non-negative integer of any size; the same seed gives the same result")
    p.add_argument("--no-bridge", action="store_true",
                   help="plain grid exit check (as in the paper) instead of the Brownian-bridge correction")
    p.add_argument("--json", action="store_true", help="print the result as JSON")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="saddlepath", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("solve", help="estimate xi, J, u*, v* at one state and time",
                       description="Estimate the saddle point (xi, value J, u*, v*) at (x, t) with standard errors.")
    p.add_argument("example", help=f"the example game: {_example_names()}")
    p.add_argument("--x", type=float, nargs="+", default=None, help="state (default: the example's start state)")
    p.add_argument("--t", type=float, default=None, help="time on the grid t0 + k*dt (default t0)")
    p.add_argument("--dtype", choices=("float32", "float64"), default="float32", help="floating-point precision")
    p.add_argument("--proposal", "--importance", dest="proposal", choices=("auto", "plain"), default="auto",
                   help="'auto' (the default): importance sampling with a proposal planned from x where plain "
                        "weights are concentrated, checked against the plain batch (saddlepath._planning.auto); "
                        "'plain': the paper's plain estimator (--importance is the old name)")
    p.add_argument("--max-samples", type=int, default=None,
                   help="with --samples auto: the most paths the estimate and its checks draw (default 1000000)")
    p.add_argument("--tolerance", type=float, default=None,
                   help="with --samples auto: stop once u*'s largest standard error is at most this")
    p.add_argument("--p-tolerance", type=float, default=None,
                   help="with --samples auto: stop once P*_fail's standard error is at most this")
    _add_common(p)

    p = sub.add_parser("simulate", help="play the game in closed loop and report the failure probability",
                       description="Closed-loop runs with online path-integral decisions at every step.")
    p.add_argument("example", help=f"the example game: {_example_names()}")
    p.add_argument("--x", type=float, nargs="+", default=None, help="start state (default: the example's)")
    p.add_argument("--runs", type=int, default=100, help="number of closed-loop runs (default 100)")
    p.add_argument("--agent", default="saddle", choices=("saddle", "unaware", "none"), help="agent policy")
    p.add_argument("--adversary", default="saddle", choices=("saddle", "none"), help="adversary policy")
    p.add_argument("--proposal", "--importance", dest="proposal", nargs="?", const="warm", default=None,
                   choices=("auto", "plain", "warm"),
                   help="importance sampling for the decisions (simulate(proposal=...); --importance is the old "
                        "name): 'auto' (the default) plans a proposal from the start state and re-plans each run "
                        "from its own (plain sampling where plain weights are fine); 'plain': the paper's plain "
                        "estimator; no value or 'warm': warm-started open-loop proposals")
    p.add_argument("--decisions", choices=("fixed", "adaptive"), default="fixed",
                   help="'fixed': a decision every --decision-period; 'adaptive': sooner where holding a decision "
                        "risks an exit (down to dt/16)")
    p.add_argument("--decision-period", type=float, default=None,
                   help="how long a decision is held, a multiple of the game's dt (default: dt)")
    p.add_argument("--defensive", type=float, default=None,
                   help="with --proposal or --tracking: share of the paths drawn from the plain law (default 0.1)")
    p.add_argument("--warmup", type=int, default=0,
                   help="with --proposal warm: refinement iterations at each run's first decision (default 0)")
    p.add_argument("--tracking", type=float, default=None, metavar="STIFFNESS",
                   help="importance sampling with one state-feedback proposal for every decision: the "
                        "minimum-action path from the start state and LQR tracking of it, with this extra "
                        "stiffness (1/(unit^2 s), e.g. 100; 0 = the state cost's curvature only); "
                        "see saddlepath.tracking_proposal")
    p.add_argument("--batch", type=int, default=None, help="runs advanced together per compiled step")
    p.add_argument("--figure", type=Path, default=None, help="write a PNG of the trajectories here")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    _add_common(p)

    p = sub.add_parser("calibrate", help="find the exit cost eta that meets a target failure probability",
                       description="The eta at which the saddle point's own failure probability P*_fail from (x, t) "
                                   "equals --target: the root of P*_fail(eta) on one batch of weighted paths (eta "
                                   "only reweights them), confirmed by a fresh solve at that eta.")
    p.add_argument("example", help=f"the example game: {_example_names()}")
    p.add_argument("--target", type=float, required=True, help="target failure probability, in (0, 1)")
    p.add_argument("--x", type=float, nargs="+", default=None, help="state (default: the example's start state)")
    p.add_argument("--t", type=float, default=None, help="time on the grid t0 + k*dt (default t0)")
    p.add_argument("--figure", type=Path, default=None, help="write a PNG of P*_fail against eta here")
    _add_common(p)

    p = sub.add_parser("experiment", help="run a named experiment (writes results.json and figures)",
                       description="Named reproducible experiments; see `saddlepath list`.")
    p.add_argument("name", help="experiment name (see `saddlepath list`)")
    p.add_argument("--out", type=Path, required=True, help="output folder for results.json, runs.jsonl.gz and PNGs")
    p.add_argument("--runs", type=int, default=None, help="closed-loop runs per series (default: the paper's)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted experiment in --out")
    p.add_argument("--batch", type=int, default=10, help="runs per saved batch (default 10)")
    p.add_argument("--report-only", action="store_true",
                   help="simulate nothing: rebuild results.json and figures from the runs stored in --out so far")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--ray", default=None, metavar="ADDRESS",
                   help="run each batch as a Ray task: 'local' (a Ray instance on this machine, all its cores) or a "
                        "ray.init address ('auto', 'HEAD:6379', 'ray://HEAD:10001'); needs saddlepath[ray]")
    p.add_argument("--ray-cpus-per-task", type=int, default=1, metavar="N",
                   help="CPUs (and JAX host devices) per Ray task (default 1)")
    _add_common(p)

    sub.add_parser("list", help="list the examples and experiments")

    p = sub.add_parser("cache", help="the persistent compilation cache: where it is, how big, or empty it",
                       description="saddlepath keeps XLA's compiled programs on disk, so that a new process does not "
                                   "compile them again (docs: Getting started, 'The compilation cache').")
    p.add_argument("action", choices=("info", "clear"), help="'info': location, entries and size; 'clear': empty it")
    p.add_argument("--all-cpus", action="store_true",
                   help="with clear: every CPU's subdirectory (default: this CPU's only)")
    return ap


def _cache(args) -> int:
    """``saddlepath cache info|clear``."""
    if args.action == "clear":
        gone = _disk_cache.clear(everything=args.all_cpus)
        print(f"removed {gone['files']} cached programs ({gone['bytes'] / 1e6:.1f} MB) from {gone['path']}")
        return 0
    info = _disk_cache.info()
    state = "on" if info["enabled"] else f"off ({info['reason']})"
    owner = " (set by you for JAX; saddlepath cache clear does not touch it)" if info["owner"] == "user" else ""
    print(f"compilation cache: {state}{owner}\n  directory: {info['path']}\n"
          f"  entries:   {info['entries']} ({info['bytes'] / 1e6:.1f} MB of at most {info['max_bytes'] / 1e9:.0f} GB)")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `saddlepath` command."""
    matplotlib.use("Agg")  # the command writes figures to files
    args = build_parser().parse_args(argv)
    if args.command == "list":
        from .experiments import EXPERIMENTS

        print("examples:   " + ", ".join(sorted(examples.names())))
        print("experiments:")
        for name, fn in EXPERIMENTS.items():
            print(f"  {name:16s} {(fn.__doc__ or '').strip().splitlines()[0]}")
        return 0
    if args.command == "cache":
        return _cache(args)

    if getattr(args, "samples", None) == "auto" and args.command != "solve":
        raise SystemExit("--samples auto applies to solve only")
    overrides = _overrides(args.set)
    if args.command == "experiment":
        from .experiments import EXPERIMENTS, Settings, run_experiment

        if args.name not in EXPERIMENTS:
            raise SystemExit(f"unknown experiment {args.name!r}; choose one of {sorted(EXPERIMENTS)}")
        if args.ray_cpus_per_task < 1:
            raise SystemExit(f"--ray-cpus-per-task must be a positive integer, got {args.ray_cpus_per_task}")
        for name in ("runs", "samples", "batch"):
            v = getattr(args, name)
            if v is not None and v < 1:
                raise SystemExit(f"--{name} must be a positive integer, got {v}")
        try:
            s = Settings(out=args.out, runs=args.runs, samples=args.samples, seed=args.seed, resume=args.resume,
                         progress=not args.no_progress, bridge=not args.no_bridge, overrides=overrides,
                         batch=args.batch, report_only=args.report_only, ray=args.ray,
                         ray_cpus_per_task=args.ray_cpus_per_task)
        except (ImportError, ValueError) as e:  # --ray without the extra; a count Settings refuses
            raise SystemExit(f"saddlepath: error: {e}") from None
        try:
            res = run_experiment(args.name, s)
        except (ValueError, TypeError, FloatingPointError) as e:
            print(f"saddlepath: error: {e}", file=sys.stderr)
            return 2
        if args.json:
            print(json.dumps(res, indent=2, default=str))
        else:
            print(f"{args.name}: wrote {args.out / 'results.json'}")
            for f in res.get("figures", []):
                print(f"  figure: {f}")
            for key, ser in (res.get("series") or {}).items():
                lo, hi = ser["ci"]
                paper = ser.get("paper_failure_probability")
                extra = f"   (paper {paper:.2f})" if paper is not None else ""
                if ser.get("heavy_tail_share"):  # the verdict's tail check, per decision
                    extra += f"   heavy-tailed decisions: {ser['heavy_tail_share']:.0%}"
                if ser.get("predicted_reliable") is False:
                    extra += "   (the predicted P*_fail is NOT reliable)"
                print(f"  {key:14s} P_fail = {ser['failure_probability']:.3f}  95% CI [{lo:.3f}, {hi:.3f}]  "
                      f"{ser['runs']} runs, {ser['seconds_per_run']:.1f} s/run{extra}")
        return 0

    for name in ("runs", "samples", "batch"):
        v = getattr(args, name, None)
        if v is not None and v != "auto" and v < 1:
            raise SystemExit(f"--{name} must be a positive integer, got {v}")
    example = _example(args.example)
    x = args.x if args.x is not None else example.start
    samples = args.samples if args.samples is not None else 10_000  # solve: or "auto"
    try:
        game = _game(example, overrides)
        if args.command == "calibrate":
            return _calibrate(args, game, x, 100_000 if args.samples is None else samples)
        if args.command == "solve":
            return _solve(args, game, x, samples)
        ro = simulate(game, x, runs=args.runs, samples=samples, seed=args.seed, agent=args.agent,
                      adversary=args.adversary, proposal=_proposal(args, game, x), decisions=args.decisions,
                      decision_period=args.decision_period, engine=EngineOptions(bridge=not args.no_bridge),
                      run=RunOptions(batch=args.batch, progress=not args.no_progress))
    except (ValueError, FloatingPointError) as e:
        print(f"saddlepath: error: {e}", file=sys.stderr)
        return 2
    summary = ro.summary()
    if args.figure is not None:
        import matplotlib.pyplot as plt  # matplotlib only for a figure (see the imports)

        from . import plotting

        fig, ax = plt.subplots(figsize=(5.5, 5.5))
        plotting.plot_runs(ax, ro, game, x, example=example)
        summary["figure"] = plotting.save(fig, args.figure)
    if args.json:
        print(json.dumps(summary, indent=2, default=str))
    else:
        lo, hi = ro.ci
        print(f"{game.name}: P_fail = {ro.failure_probability:.3f}  95% CI [{lo:.3f}, {hi:.3f}]  ({ro.runs} runs, "
              f"{samples} samples/decision, {ro.seconds:.1f} s)")
        print(f"  mean agent cost {summary['mean_agent_cost']:.4f}, mean adversary energy {summary['mean_adversary_energy']:.4f}")
    return 0


def _solve(args, game, x, samples) -> int:
    """``saddlepath solve``: the estimate with its verdict (``reliable`` and ``diagnostics`` in --json)."""
    auto = samples == "auto"
    if not auto and (args.max_samples is not None or args.tolerance is not None or args.p_tolerance is not None):
        raise SystemExit("--max-samples, --tolerance and --p-tolerance apply to --samples auto")
    sol = solve(game, x, t=args.t, samples=samples, seed=args.seed, proposal=args.proposal,
                engine=EngineOptions(bridge=not args.no_bridge, dtype=args.dtype),
                **(dict(max_samples=args.max_samples, tolerance=args.tolerance, p_tolerance=args.p_tolerance)
                   if auto else {}))
    print(json.dumps(sol.to_dict(), indent=2, default=str) if args.json else sol)
    return 0


def _calibrate(args, game, x, samples: int) -> int:
    """``saddlepath calibrate``: print (and plot) the calibrated eta."""
    cal = calibrate_eta(game, x, args.target, t=args.t, samples=samples, seed=args.seed,
                        engine=EngineOptions(bridge=not args.no_bridge))
    out = cal.to_dict()
    if args.figure is not None:
        import matplotlib.pyplot as plt  # matplotlib only for a figure (see the imports)

        from . import plotting

        fig, ax = plt.subplots(figsize=(5.5, 4))
        plotting.plot_eta_curve(ax, cal)
        ax.set_title(f"{game.name}: P*_fail from x=({', '.join(f'{float(v):.3g}' for v in x)}) against η", fontsize=9)
        out["figure"] = plotting.save(fig, args.figure)
    print(json.dumps(out, indent=2, default=str) if args.json else cal)
    return 0


if __name__ == "__main__":
    sys.exit(main())
