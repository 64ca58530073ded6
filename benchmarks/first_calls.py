"""First calls and the persistent compilation cache: cold, warm cache in a new process, warm call.

    python benchmarks/first_calls.py [--examples unicycle pursuit-evasion] [--before OLD/src] [--out docs/results/benchmark]

For each example and entry point (``solve`` at the start state with the defaults, ``simulate`` with one
run at 10³ samples, and the command ``saddlepath solve NAME``) three fresh processes run in turn on
one empty cache folder: the first compiles everything (cold cache: its first call), the second reads
the compiled programs back (warm cache: its first call in a new process), and each process also times
a second call (warm: nothing to compile).  The command is timed end to end (import included).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import cpu_model, report  # noqa: E402

PROGRAM = """
import json, time, warnings
t0 = time.perf_counter()
import saddlepath as sp
warnings.simplefilter("ignore")
imported = time.perf_counter() - t0
ex = sp.examples.get({name!r}); game = ex.factory()
def call(seed):
    if {entry!r} == "solve":
        return sp.solve(game, ex.start, seed=seed)
    if hasattr(sp, "RunOptions"):
        return sp.simulate(game, ex.start, runs=1, samples=1000, seed=seed, run=sp.RunOptions(progress=False))
    return sp.simulate(game, ex.start, runs=1, samples=1000, seed=seed, progress=False)  # before issue 34
t = time.perf_counter(); call(0); first = time.perf_counter() - t
t = time.perf_counter(); call(1); second = time.perf_counter() - t
persistent = sp.cache_info().get("persistent", {{}})
print(json.dumps(dict(import_s=imported, first_s=first, warm_s=second, cache=persistent.get("entries"))))
"""


def _env(cache: str, source: Path | None = None) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("SADDLEPATH_CACHE", "JAX_COMPILATION"))}
    env["SADDLEPATH_CACHE_DIR"] = cache
    if source is not None:  # another checkout's package (the tree before the cache): no persistent cache
        env["PYTHONPATH"] = str(source)
    return env


def _entry(name: str, entry: str, cache: str, source: Path | None = None) -> dict:
    out = subprocess.run([sys.executable, "-c", PROGRAM.format(name=name, entry=entry)], env=_env(cache, source),
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _command(name: str, cache: str) -> float:
    exe = Path(sys.executable).with_name("saddlepath")
    t = time.perf_counter()
    subprocess.run([str(exe), "solve", name], env=_env(cache), capture_output=True, check=True)
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--examples", nargs="+", default=["unicycle", "pursuit-evasion"])
    ap.add_argument("--entries", nargs="+", default=["solve", "simulate", "command"])
    ap.add_argument("--before", type=Path, default=None,
                    help="an older checkout's src/ folder: also time its first calls (one process each)")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    rows = []
    for name in a.examples:
        for entry in a.entries:
            with tempfile.TemporaryDirectory() as cache:
                if entry == "command":
                    cold, warm_cache = _command(name, cache), _command(name, cache)
                    row = dict(cold_first_s=cold, warm_cache_first_s=warm_cache, warm_s=None)
                else:
                    cold, again = _entry(name, entry, cache), _entry(name, entry, cache)
                    row = dict(cold_first_s=cold["first_s"], warm_cache_first_s=again["first_s"],
                               warm_s=again["warm_s"], import_s=again["import_s"], entries=again["cache"])
                    if a.before is not None:
                        old = _entry(name, entry, cache, a.before)
                        row.update(before_first_s=old["first_s"], before_warm_s=old["warm_s"])
            rows.append(dict(example=name, entry=entry, **row))
            print(json.dumps(rows[-1]), flush=True)
    report(dict(cpu=cpu_model(), rows=rows), a.out, "first_calls.json")


if __name__ == "__main__":
    main()
