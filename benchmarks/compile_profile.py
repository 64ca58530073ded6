"""Where a first call's time goes: tracing, lowering and XLA compilation per compiled program.

    python benchmarks/compile_profile.py unicycle [--entry solve|simulate] [--out DIR]

Runs one entry point once in a fresh process (set ``SADDLEPATH_CACHE_DIR`` to an empty folder for a
cold compilation cache, or ``SADDLEPATH_CACHE=off``), with JAX's compile-duration events recorded per
program, and prints a table: program name, count, seconds of tracing, lowering and backend
compilation (a persistent-cache hit's compilation is its read), and the call's wall time.
"""

from __future__ import annotations

import argparse
import collections
import sys
import time
from pathlib import Path

import saddlepath as sp  # noqa: I001  (before jax: XLA's flags)

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import cpu_model, report  # noqa: E402

EVENTS = {"/jax/core/compile/jaxpr_trace_duration": "trace",
          "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
          "/jax/core/compile/backend_compile_duration": "compile"}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("example")
    ap.add_argument("--entry", default="solve", choices=("solve", "simulate", "plain"))
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    table: dict = collections.defaultdict(lambda: collections.Counter())

    def listen(event, seconds, fun_name="?", **kw):
        kind = EVENTS.get(event)
        if kind:
            table[fun_name][kind] += seconds
            if kind == "compile":
                table[fun_name]["count"] += 1

    from jax import monitoring

    monitoring.register_event_duration_secs_listener(listen)
    ex = sp.examples.get(args.example)
    game = ex.factory()
    start = time.perf_counter()
    if args.entry == "simulate":
        sp.simulate(game, ex.start, runs=1, samples=1000, seed=0, run=sp.RunOptions(progress=False))
    else:
        sp.solve(game, ex.start, samples=10_000, seed=0, proposal="auto" if args.entry == "solve" else None)
    wall = time.perf_counter() - start
    rows = sorted(table.items(), key=lambda kv: -sum(v for k, v in kv[1].items() if k != "count"))
    print(f"{args.example} {args.entry}: {wall:.1f} s wall on {cpu_model()}; cache {sp.cache_info()['persistent']}")
    print(f"{'program':40s} {'n':>3s} {'trace':>7s} {'lower':>7s} {'compile':>8s}")
    tot = collections.Counter()
    for name, c in rows[:40]:
        tot.update(c)
        print(f"{name[:40]:40s} {c['count']:3d} {c['trace']:7.2f} {c['lower']:7.2f} {c['compile']:8.2f}")
    print(f"{'all':40s} {tot['count']:3d} {tot['trace']:7.2f} {tot['lower']:7.2f} {tot['compile']:8.2f}")
    report(dict(example=args.example, entry=args.entry, wall=wall, cpu=cpu_model(), total=dict(tot),
                programs={k: dict(v) for k, v in rows}), args.out, f"compile_{args.example}_{args.entry}.json")


if __name__ == "__main__":
    main()
