"""One family of calls (issue 34): the signature table of docs/api.md against the signatures, the old
spellings (each warns once and means what it meant), ``clear_caches`` and the numbers unpacked once.

The table is read from the docs page, so the page and the code cannot drift apart."""

from __future__ import annotations

import ast
import collections
import inspect
import re
import warnings
from pathlib import Path

import numpy as np
import pytest

import saddlepath as sp
from conftest import PURSUIT_X0

API_PAGE = Path(__file__).resolve().parents[1] / "docs" / "api.md"
CALLS = {"solve": sp.solve, "simulate": sp.simulate, "Controller": sp.Controller.__init__,
         "calibrate_eta": sp.calibrate_eta, "failure_curve": sp.failure_curve}
#: shared parameters whose defaults may differ, and why (docs/api.md says so too)
DIFFERENT_DEFAULTS = {"samples": {"calibrate_eta", "failure_curve"}}


def _table() -> dict[str, dict[str, str]]:
    """``{parameter: {call: cell}}`` of the table under "One family of calls"."""
    text = API_PAGE.read_text()
    block = text[text.index("## One family of calls"):text.index("### Deprecation policy")]
    rows = [line for line in block.splitlines() if line.startswith("| `")]
    header = [c.strip().strip("`") for c in block.splitlines()[[i for i, line in enumerate(block.splitlines())
                                                                 if line.startswith("| parameter")][0]].split("|")[1:-1]]
    table = {}
    for row in rows:
        cells = [c.strip() for c in row.split("|")[1:-1]]
        table[cells[0].strip("`")] = dict(zip(header[1:], cells[1:]))
    return table


def _parameters(fn) -> dict[str, inspect.Parameter]:
    return {n: p for n, p in inspect.signature(fn).parameters.items() if n != "self"}


def test_the_signature_table_is_the_signatures():
    table = _table()
    assert set(CALLS) <= set(next(iter(table.values())))
    for call, fn in CALLS.items():
        params = _parameters(fn)
        documented = {name for name, cells in table.items() if cells[call] not in ("–", "(`reset(x0, t0)`)")}
        assert set(params) == documented, (call, set(params) ^ documented)
        for name in documented:
            cell, p = table[name][call], params[name]
            if cell == "positional":
                assert p.kind is p.POSITIONAL_OR_KEYWORD and p.default is p.empty, (call, name)
            elif cell.startswith("positional, "):  # positional, with a default
                assert p.kind is p.POSITIONAL_OR_KEYWORD, (call, name, p.kind)
                assert p.default == ast.literal_eval(cell.removeprefix("positional, ").strip("`")), (call, name)
            else:
                assert p.kind is p.KEYWORD_ONLY, (call, name, p.kind)
                assert p.default == ast.literal_eval(cell.strip("`")), (call, name, p.default, cell)


def test_shared_parameters_have_one_default():
    seen = collections.defaultdict(dict)
    for call, fn in CALLS.items():
        for name, p in _parameters(fn).items():
            if p.default is not p.empty:
                seen[name][call] = p.default
    for name, defaults in seen.items():
        kept = {c: d for c, d in defaults.items() if c not in DIFFERENT_DEFAULTS.get(name, set())}
        assert len(set(map(repr, kept.values()))) <= 1, (name, defaults)


def test_the_command_line_uses_the_same_names_and_defaults():
    from saddlepath.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command").choices
    for command in ("solve", "simulate", "calibrate"):
        dests = {a.dest: a.default for a in sub[command]._actions}
        assert {"samples", "seed", "set", "no_bridge"} <= set(dests), command
        assert dests["seed"] == 0
    assert {a.dest: a.default for a in sub["solve"]._actions}["proposal"] == "auto"
    assert "proposal" in {a.dest for a in sub["simulate"]._actions}


def _quiet(fn, *args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fn(*args, **kwargs)


def test_old_spellings_warn_once_and_mean_what_they_meant(pursuit_game):
    from saddlepath import _deprecations

    _deprecations._WARNED.clear()
    new = _quiet(sp.solve, pursuit_game, PURSUIT_X0, samples=500, seed=3, proposal=None, time_step=False,
                 engine=sp.EngineOptions(bridge=False))
    with pytest.warns(DeprecationWarning, match=r"solve\(\.\.\., samples as a positional argument\).*samples=") as rec:
        old = sp.solve(pursuit_game, PURSUIT_X0, None, 500, 3, proposal=None, time_step=False, bridge=False)
    messages = " ".join(str(w.message) for w in rec)
    assert "seed=" in messages and "engine=EngineOptions(bridge=...)" in messages
    assert old.log_xi == new.log_xi and np.array_equal(old.u, new.u)
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)  # once per spelling: the second call is silent
        sp.solve(pursuit_game, PURSUIT_X0, None, 500, 3, proposal=None, time_step=False, bridge=False)
    with pytest.warns(DeprecationWarning, match="options="):
        sp.solve(pursuit_game, PURSUIT_X0, samples=500, proposal=None, time_step=False, options=sp.EngineOptions())
    with pytest.warns(DeprecationWarning, match="method='exact'"):
        sp.solve(pursuit_game, PURSUIT_X0, samples=500, proposal=None, time_step=False, method="exact")


def test_old_closed_loop_spellings(pursuit_game):
    from saddlepath import _deprecations

    _deprecations._WARNED.clear()
    new = sp.simulate(pursuit_game, PURSUIT_X0, runs=2, samples=100, seed=1, proposal=None,
                      run=sp.RunOptions(progress=False, batch=1))
    with pytest.warns(DeprecationWarning) as rec:
        old = sp.simulate(pursuit_game, x0=PURSUIT_X0, runs=2, samples=100, seed=1, importance=False,
                          progress=False, batch=1)
    said = " ".join(str(w.message) for w in rec)
    for spelling in ("x0=", "importance=", "progress=", "batch=", "proposal=False"):
        assert spelling in said, (spelling, said)
    np.testing.assert_array_equal(old.trajectories, new.trajectories)
    with pytest.warns(DeprecationWarning, match="samples as a positional"):
        ctrl = sp.Controller(pursuit_game, 100, None)
    assert ctrl.samples == 100 and ctrl.proposal is None


def test_samples_auto_is_refused_where_it_cannot_apply(pursuit_game):
    with pytest.raises(ValueError, match="applies to solve"):
        sp.simulate(pursuit_game, PURSUIT_X0, runs=1, samples="auto")
    with pytest.raises(ValueError, match="applies to solve"):
        sp.Controller(pursuit_game, samples="auto")
    with pytest.raises(TypeError, match="applies to simulate"):
        sp.solve(pursuit_game, PURSUIT_X0, proposal="warm")


def test_one_parser_for_proposal():
    from saddlepath._planning.choice import parse_proposal

    kinds = {"auto": "auto", "plain": "plain", None: "plain", "warm": "warm"}
    for arg, kind in kinds.items():
        assert parse_proposal(arg).kind == kind
    assert parse_proposal(sp.AutoImportance(defensive=0.2)).value.defensive == 0.2
    assert parse_proposal(np.zeros(2)).kind == "fixed"
    with pytest.raises(TypeError, match="proposal must be"):
        parse_proposal("automatic")


def test_clear_caches_frees_every_compiled_program(pursuit_game):
    """Through every public entry point, then ``clear_caches()``: no live XLA executable is left."""
    import gc

    import jax

    game = pursuit_game.replace(T=0.3)
    quiet = sp.RunOptions(progress=False)
    _quiet(sp.solve, game, PURSUIT_X0, samples=1000)
    _quiet(sp.simulate, game, PURSUIT_X0, runs=2, samples=100, run=quiet)
    ctrl = sp.Controller(game, samples=100)
    ctrl.reset(PURSUIT_X0)
    ctrl(PURSUIT_X0, 0.0)
    _quiet(sp.failure_curve, game, PURSUIT_X0, samples=1000)
    _quiet(sp.pde.solve, game, [(-1.2, 1.2)] * 2, (21, 21))
    backend = jax.extend.backend.get_backend()
    assert len(backend.live_executables()) > 0
    del ctrl
    sp.clear_caches()
    gc.collect()
    assert len(backend.live_executables()) == 0


def test_game_numbers_are_unpacked_once_per_call(monkeypatch):
    """``Game.parameters()`` unpacks a game's numbers once and keeps them: a ``solve`` (with its planning,
    checks and time-step batch) and a ``simulate`` unpack each game's numbers at most once."""
    counts = collections.Counter()
    original = sp.Game._unpack_parameters

    def counted(self, *args):
        counts[id(self)] += 1
        return original(self, *args)

    monkeypatch.setattr(sp.Game, "_unpack_parameters", counted)
    for name in ("pursuit-evasion", "unicycle"):
        example = sp.examples.get(name)
        game = example.factory(T=0.3)
        counts.clear()
        _quiet(sp.solve, game, example.start, samples=1000)
        assert set(counts.values()) <= {1}, (name, "solve", counts)
        game = example.factory(T=0.3)
        counts.clear()
        _quiet(sp.simulate, game, example.start, runs=2, samples=100, run=sp.RunOptions(progress=False))
        assert set(counts.values()) <= {1} and counts[id(game)] <= 1, (name, "simulate", counts)


def test_names_say_what_they_are():
    assert sp.SamplerState is sp._closed_loop.samplers.Decisions  # the old name, kept as an alias
    assert re.search(r"path_integral", inspect.signature(sp.simulate).parameters["method"].default)
    import importlib.util

    # "rollouts" are the closed loop's outcomes (sp.Rollouts); the engine's open-loop paths are "paths"
    assert importlib.util.find_spec("saddlepath._engine.paths") is not None
    assert importlib.util.find_spec("saddlepath._engine.rollout") is None


def test_extension_points_are_abstract_bases():
    """The classes users subclass refuse a subclass without their required methods (docs/extending.md)."""
    from saddlepath._closed_loop.samplers import Sampler
    from saddlepath.game import Augmentation
    from saddlepath.importance import Proposal
    from saddlepath.policies import Policy
    from saddlepath.sets import SafeSet

    for base in (SafeSet, Policy, Proposal, Sampler, Augmentation):
        assert inspect.isabstract(base), base
        with pytest.raises(TypeError, match="abstract"):
            type("Incomplete", (base,), {})()

    class Slab(SafeSet):
        coords = frozenset({0})

        def signed_distance(self, x):
            return 1.0 - abs(x[0])

    assert Slab().contains([0.5]) and not Slab().contains([1.5])
