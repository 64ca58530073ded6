"""The path of one public call through the package's layers: entries into ``game.py`` and climbs upward.

    python scripts/call_path.py [--entry simulate|solve] [--example pursuit-evasion] [--out FILE.json]

Runs the call once to compile, then once more under ``sys.setprofile`` and records every call edge
``caller function → callee function`` between two modules of ``saddlepath`` (each edge once, however
often the loops repeat it).  Reported: the edges that enter ``saddlepath.game`` from another module
(and through which of its functions), and the edges that climb, from a module of a lower layer to one
of a higher layer (``saddlepath._layers``): a lower layer reaching a higher one at run time, through a
registry or a callback, since the imports only look down (``tests/test_layers.py``).
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

import saddlepath as sp  # noqa: I001  (before jax: XLA's flags)
from saddlepath._layers import LAYERS, layer_of


def _module(frame) -> str | None:
    name = frame.f_globals.get("__name__", "")
    return name if name == "saddlepath" or name.startswith("saddlepath.") else None


def _protocol(name: str) -> bool:
    """A dunder (a cache hashing its key) or a property read of :class:`~saddlepath.Game`."""
    return (name.startswith("__") and name.endswith("__")) or isinstance(getattr(sp.Game, name, None), property)


def record(call) -> set[tuple[str, str, str, str]]:
    """The edges ``(caller module, caller function, callee module, callee function)`` of ``call()``."""
    edges: set[tuple[str, str, str, str]] = set()

    def profile(frame, event, arg):
        if event != "call":
            return
        callee = _module(frame)
        back = frame.f_back
        while back is not None and _module(back) is None:  # through a library (jax, numpy): its caller
            back = back.f_back
        caller = _module(back) if back is not None else None
        if callee and caller and callee != caller:
            edges.add((caller, back.f_code.co_name, callee, frame.f_code.co_name))

    sys.setprofile(profile)
    try:
        call()
    finally:
        sys.setprofile(None)
    return edges


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--entry", choices=["simulate", "solve"], default="simulate")
    ap.add_argument("--example", default="pursuit-evasion")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    warnings.simplefilter("ignore")
    ex = sp.examples.get(a.example)
    game = ex.factory(T=0.3)

    def call():
        if a.entry == "solve":
            return sp.solve(game, ex.start, samples=1000, seed=0)
        return sp.simulate(game, ex.start, runs=1, samples=200, seed=0, run=sp.RunOptions(progress=False))

    call()  # compile first: the path of a warm call, not of the tracer's traces
    edges = record(call)
    into_game = sorted({(c, f, g) for c, f, m, g in edges if m == "saddlepath.game"})
    methods = [e for e in into_game if not _protocol(e[2])]
    climbs = sorted({e for e in edges if layer_of(e[0]) < layer_of(e[2])}, key=lambda e: (layer_of(e[0]), e))
    real = [e for e in climbs if not _protocol(e[3]) and e[:2] != ("saddlepath._deprecations", "call")]
    res = dict(entry=a.entry, example=a.example, edges=len(edges),
               game_methods=[f"{c}.{f} → game.{g}" for c, f, g in methods],
               game_properties=[f"{c}.{f} → game.{g}" for c, f, g in into_game if _protocol(g)],
               climbs=[f"{c}.{f} [{LAYERS[layer_of(c)][0]}] → {m}.{g} [{LAYERS[layer_of(m)][0]}]"
                       for c, f, m, g in real],
               protocol_climbs=len(climbs) - len(real))
    text = json.dumps(res, indent=2, ensure_ascii=False)
    print(text)
    print(f"{a.entry}: {len(edges)} edges between modules; {len(methods)} call a method of game.py "
          f"({len(into_game) - len(methods)} more read a property or hash a key); {len(real)} climb "
          f"({len(climbs) - len(real)} more are a cache hashing its key or the deprecation wrapper)")
    if a.out is not None:
        a.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
