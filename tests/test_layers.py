"""The package's layers: no import circle among saddlepath's modules, no function-local imports of
saddlepath modules (the way to hide a circle), and the public entry points ``import saddlepath`` reaches."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import saddlepath as sp
from saddlepath._engine.random import Stream, UniformStream
from saddlepath._estimate.inputs import engine_options

PACKAGE = Path(sp.__file__).resolve().parent
ROOT = "saddlepath"

#: function-local imports of saddlepath modules that are allowed, as ``(module, function)``
ALLOWED_LOCAL = {
    # the lazy submodules of ``import saddlepath`` (``sp.pde``, ``sp.importance``, ...)
    ("saddlepath", "__getattr__"),
}

#: function-local imports of saddlepath modules still to be removed, as ``(module, function)``: this
#: list must only shrink (the last test below says when an entry is stale)
TO_BE_REMOVED = {
    ("saddlepath.cli", "main"),  # the experiment registry and plotting (matplotlib) for the commands that use them
    ("saddlepath.cli", "_calibrate"),  # plotting (matplotlib) for --figure
}


def _modules() -> dict[str, Path]:
    """Every module of the package by dotted name (a package by its ``__init__``)."""
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = list(path.relative_to(PACKAGE).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join([ROOT, *parts])] = path
    return out


MODULES = _modules()


def _is_package(name: str) -> bool:
    return MODULES[name].name == "__init__.py"


def _resolve(module: str, node: ast.ImportFrom | ast.Import) -> list[str]:
    """The saddlepath modules an import statement in ``module`` loads."""
    if isinstance(node, ast.Import):
        return [_owner(a.name) for a in node.names if a.name == ROOT or a.name.startswith(ROOT + ".")]
    if node.level:
        base = module.split(".") if _is_package(module) else module.split(".")[:-1]
        base = base[: len(base) - (node.level - 1)]
        target = ".".join(base + ([node.module] if node.module else []))
    else:
        target = node.module or ""
    if target != ROOT and not target.startswith(ROOT + "."):
        return []
    found = []
    for alias in node.names:  # ``from . import x``: x is a submodule, or a name of the package
        sub = f"{target}.{alias.name}"
        found.append(sub if sub in MODULES else _owner(target))
    return found


def _owner(name: str) -> str:
    """The module that defines dotted ``name`` (its longest prefix that is a module)."""
    while name not in MODULES and "." in name:
        name = name.rsplit(".", 1)[0]
    return name


def _loaded(module: str, target: str) -> list[str]:
    """What importing ``target`` from ``module`` runs: ``target`` and the packages above it, less
    ``module``'s own packages (already loading when ``module`` runs) unless ``target`` is one."""
    parts = target.split(".")
    chain = [".".join(parts[:i]) for i in range(1, len(parts) + 1)]
    mine = module.split(".")
    own = {".".join(mine[:i]) for i in range(1, len(mine) + 1)}
    return [m for m in chain if m in MODULES and m != module and (m == target or m not in own)]


DYNAMIC = "<importlib.import_module or __import__>"


def _is_dynamic_import(call: ast.Call) -> bool:
    func = call.func
    name = func.attr if isinstance(func, ast.Attribute) else func.id if isinstance(func, ast.Name) else ""
    return name in ("import_module", "__import__")


def _imports(module: str):
    """``(target, function or None, line)`` for every import of a saddlepath module in ``module``
    (``target`` :data:`DYNAMIC` for a call of ``importlib.import_module`` or ``__import__``)."""
    tree = ast.parse(MODULES[module].read_text(), str(MODULES[module]))

    def walk(node, function):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.Import | ast.ImportFrom):
                for target in _resolve(module, child):
                    for loaded in _loaded(module, target):
                        yield loaded, function, child.lineno
            elif isinstance(child, ast.Call) and _is_dynamic_import(child):
                yield DYNAMIC, function, child.lineno
            inner = child.name if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef) else function
            yield from walk(child, inner)

    yield from walk(tree, None)


def _graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {m: set() for m in MODULES}
    for module in MODULES:
        for target, function, _ in _imports(module):
            if (module, function) in ALLOWED_LOCAL or target == DYNAMIC:
                continue  # lazy: runs on attribute access, after the package has loaded
            graph[module].add(target)
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle of ``graph`` (``[a, b, ..., a]``), or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node):
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state:
                found = visit(nxt)
                if found:
                    return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            found = visit(node)
            if found:
                return found
    return None


def test_the_resolver_sees_the_known_edges():
    graph = _graph()
    assert "saddlepath._estimate.estimator" in graph["saddlepath.importance.solve"]
    assert "saddlepath._engine.random" in graph["saddlepath._estimate.estimator"]  # ``from . import random as sprandom``
    assert "saddlepath.weights" in graph["saddlepath._estimate.estimator"]
    assert "saddlepath._reliable" in graph["saddlepath._api"]
    assert "saddlepath.importance.solve" in graph["saddlepath._reliable"]
    assert "saddlepath.importance" not in graph["saddlepath._estimate.estimator"]


def test_cycle_finder_finds_a_planted_circle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_circle():
    """Module-level and function-level imports, relative ones resolved: no circle among the modules."""
    cycle = _cycle(_graph())
    assert cycle is None, "import circle: " + " -> ".join(cycle)


def test_no_function_local_imports_of_saddlepath_modules():
    """Imports of saddlepath modules sit at module top (the lazy ``saddlepath.__getattr__`` aside)."""
    found = []
    for module in MODULES:
        for target, function, line in _imports(module):
            if function is None or (module, function) in ALLOWED_LOCAL | TO_BE_REMOVED:
                continue
            found.append(f"{MODULES[module].relative_to(PACKAGE.parent)}:{line} in {function}() imports {target}")
    assert not found, "function-local imports:\n" + "\n".join(found)


def test_public_entry_points():
    assert callable(sp.pde.solve)
    assert callable(sp.importance.WarmStart)
    assert callable(sp._planning.action.minimum_action)
    assert callable(sp.risk.calibrate_eta)
    assert sp.EngineOptions is sp.EngineOptions
    assert sp.experiments is not None
    assert sp.PAPER_OPTIONS == sp.EngineOptions(bridge=False, scheme="euler")
    assert sp.DEFAULT_OPTIONS == sp.EngineOptions()
    assert sp.solve.__wrapped__ is sp._api.solve.__wrapped__


def test_stream_salts_keep_their_values():
    """The salts are part of the numbers every seed gives: renaming may not change them."""
    assert {s.name: int(s) for s in Stream} == dict(SOLVE=0x501, CLOSED_LOOP_ESTIMATE=0xE57, CLOSED_LOOP_TRUE=0x7E0,
                                                    CLOSED_LOOP_ESTIMATE_FINE=0xE58, CLOSED_LOOP_BRIDGE=0x7E1,
                                                    CALIBRATION=0xCA1, WARM_START_REFINE=0x2EF1,
                                                    WARM_START_WARMUP=0x3A7B, AUTO_PILOT=0x4A11, AUTO_REFINE=0x4A12,
                                                    AUTO_CHECK=0x4A13, VERDICT=0x5A1,
                                                    ITERATIVE_DESIGN=0x1D51)
    assert {s.name: int(s) for s in UniformStream} == dict(BRIDGE_EXIT=0, BRIDGE_EXIT_FINE=1, RESAMPLE=77)
    assert sp.risk.CALIBRATION_STREAM == Stream.CALIBRATION


def test_engine_options_shortcuts():
    assert engine_options() == sp.EngineOptions()
    assert engine_options(bridge=False, dtype="float64") == sp.EngineOptions(bridge=False, dtype="float64")
    assert engine_options(sp.PAPER_OPTIONS, bridge=False) is sp.PAPER_OPTIONS  # agreeing shortcut: fine
    with pytest.raises(ValueError, match="bridge=True"):
        engine_options(sp.PAPER_OPTIONS, bridge=True)
    with pytest.raises(TypeError):
        engine_options({"bridge": False})


def test_allow_lists_are_not_stale():
    """Every allowed function-local import still exists: remove an entry once its import has moved up."""
    local = {(module, function) for module in MODULES for _, function, _ in _imports(module) if function is not None}
    stale = sorted((ALLOWED_LOCAL | TO_BE_REMOVED) - local)
    assert not stale, f"allow-list entries without a function-local import (remove them): {stale}"


def test_layers_only_look_down():
    """Every import goes to the importer's own layer or a lower one (the order is
    :data:`saddlepath._layers.LAYERS`, written there once)."""
    from saddlepath._layers import LAYERS, layer_of

    up = []
    for module, targets in _graph().items():
        for target in targets:
            if layer_of(target) > layer_of(module):
                up.append(f"{module} ({LAYERS[layer_of(module)][0]}) imports {target} ({LAYERS[layer_of(target)][0]})")
    assert not up, "imports that reach up:\n" + "\n".join(sorted(up))


def test_every_module_has_a_layer():
    from saddlepath._layers import layer_of

    for module in MODULES:
        layer_of(module)  # a KeyError names a module outside every layer


def test_layer_check_catches_a_planted_edge():
    from saddlepath._layers import layer_of

    assert layer_of("saddlepath._engine.paths") < layer_of("saddlepath._closed_loop.simulate")
    assert layer_of("saddlepath.pde.solver") > layer_of("saddlepath.game")
    assert layer_of("saddlepath.examples.interval") > layer_of("saddlepath.pde.sampled_data")
