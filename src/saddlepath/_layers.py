"""The package's layers, bottom up: the one place their order is written.

A module may import the modules of its own layer and of the layers below it, never one above
(``tests/test_layers.py`` checks every import).  The names are dotted module or package prefixes; a
module belongs to the layer of its longest prefix here.
"""

from __future__ import annotations

__all__ = ["LAYERS", "layer_of"]

#: ``(layer, modules)`` from the bottom up
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("base", ("saddlepath._checks", "saddlepath._deprecations", "saddlepath._disk_cache", "saddlepath._cache",
              "saddlepath._layers", "saddlepath._stats", "saddlepath._version", "saddlepath.fastmath")),
    ("model", ("saddlepath.sets", "saddlepath.game", "saddlepath.policies", "saddlepath._interval",
               "saddlepath.drawing")),
    ("engine", ("saddlepath._engine",)),
    ("estimate", ("saddlepath.weights", "saddlepath._estimate")),
    ("importance", ("saddlepath.importance",)),
    ("planning", ("saddlepath._planning",)),
    ("closed loop", ("saddlepath._closed_loop",)),
    ("methods", ("saddlepath._iterative",)),
    ("answers", ("saddlepath._reliable", "saddlepath._api", "saddlepath.risk")),
    ("references", ("saddlepath.pde",)),
    ("examples", ("saddlepath.examples",)),
    ("application", ("saddlepath.plotting", "saddlepath.experiments", "saddlepath.cli", "saddlepath.demo")),
    ("package", ("saddlepath",)),
)


def layer_of(module: str) -> int:
    """The index in :data:`LAYERS` of the layer that holds ``module`` (a ``KeyError`` for one in none)."""
    best, at = -1, None
    for i, (_, prefixes) in enumerate(LAYERS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best:
                best, at = len(prefix), i
    if at is None:
        raise KeyError(f"module {module!r} is in no layer of saddlepath._layers.LAYERS")
    return at
