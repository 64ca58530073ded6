"""The example games and their registry.

An example is one module here (a :class:`~saddlepath.Game` factory and a figure of
its closed-loop runs) and one :func:`register` line below; the command line
(``saddlepath solve NAME``), the figures and the experiments find it by name.
A name may be spelt with ``_`` or ``-`` (``pursuit_evasion`` is ``pursuit-evasion``).

``strong-adversary`` and ``cross-axes`` violate Assumption 1 (:attr:`Game.lam` raises
:class:`~saddlepath.LinearizationError`): the path-integral solver does not apply to them, the HJI
grid solver :func:`saddlepath.pde.solve_hji` does.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any

from ..game import Game
from .arena import ARENA_START, arena
from .arena import plot_runs as _plot_arena
from .corridor import CORRIDOR_START, corridor
from .corridor import plot_runs as _plot_corridor
from .cross_axes import CROSS_AXES_START, cross_axes
from .double_integrator import double_integrator
from .double_integrator import plot_runs as _plot_double_integrator
from .interval import interval
from .interval import plot_runs as _plot_interval
from .pursuit_evasion import plot_runs as _plot_pursuit_evasion
from .pursuit_evasion import pursuit_evasion
from .strong_adversary import STRONG_ADVERSARY_START, strong_adversary
from .unicycle import UNICYCLE_OBSTACLES, UNICYCLE_OUTER, unicycle
from .unicycle import plot_runs as _plot_unicycle

__all__ = ["Example", "register", "unregister", "get", "names", "canonical_name", "REGISTRY", "EXAMPLES", "START",
           "unicycle", "pursuit_evasion", "double_integrator", "interval", "corridor", "arena", "strong_adversary",
           "cross_axes",
           "UNICYCLE_OBSTACLES", "UNICYCLE_OUTER"]


@dataclass(frozen=True)
class Example:
    """One example game.

    ``factory(**params)`` builds the :class:`~saddlepath.Game` (the command line's ``--set NAME=VALUE``
    are its keyword arguments), ``start`` is the default start state, and ``plot(ax, rollouts, game, x0)``
    draws closed-loop runs (:class:`~saddlepath.Rollouts`) on a matplotlib axis (``None``: the first two
    state coordinates, see :func:`saddlepath.drawing.plot_paths`).  ``demo``: whether the demo solves it at
    its start (``False`` for a game whose first call compiles for minutes)."""

    name: str
    factory: Callable[..., Game]
    start: tuple[float, ...]
    plot: Callable[[Any, Any, Game, Any], None] | None = None
    demo: bool = True


#: the registered examples by name (written with ``-``)
REGISTRY: dict[str, Example] = {}


def canonical_name(name: str) -> str:
    """The registry's spelling of an example name (``_`` written as ``-``)."""
    return name.replace("_", "-")


def register(example: Example) -> Example:
    """Add an example to the registry (a name already taken by another example is a ``ValueError``)."""
    key = canonical_name(example.name)
    if REGISTRY.get(key, example) != example:
        raise ValueError(f"an example named {key!r} is registered already")
    REGISTRY[key] = example
    return example


def unregister(name: str) -> None:
    """Remove an example from the registry."""
    REGISTRY.pop(canonical_name(name), None)


def get(name: str) -> Example:
    """The registered example of this name (either spelling); a ``KeyError`` names the known ones."""
    example = REGISTRY.get(canonical_name(name)) if isinstance(name, str) else None
    if example is None:
        raise KeyError(f"unknown example {name!r}; choose one of: {', '.join(names())}")
    return example


def names() -> list[str]:
    """The registered examples' names, in the order they were registered."""
    return list(REGISTRY)


class _FieldView(Mapping):
    """``name -> one field of the example`` over the registry (either spelling of a name)."""

    def __init__(self, field: str):
        self._field = field

    def __getitem__(self, name: str):
        return getattr(get(name), self._field)

    def __iter__(self) -> Iterator[str]:
        return iter(names())

    def __len__(self) -> int:
        return len(REGISTRY)

    def __repr__(self) -> str:
        return repr(dict(self))


#: the examples' game factories by name
EXAMPLES: Mapping[str, Callable[..., Game]] = _FieldView("factory")
#: the examples' default start states by name
START: Mapping[str, tuple[float, ...]] = _FieldView("start")


register(Example("unicycle", unicycle, start=(-0.4, -0.4, 0.0, 0.0), plot=_plot_unicycle))
register(Example("pursuit-evasion", pursuit_evasion, start=(0.3, 0.3), plot=_plot_pursuit_evasion))
register(Example("double-integrator", double_integrator, start=(0.3, 0.3, 0.0, 0.0), plot=_plot_double_integrator))
register(Example("interval", interval, start=(0.0,), plot=_plot_interval))
register(Example("corridor", corridor, start=CORRIDOR_START, plot=_plot_corridor))
register(Example("arena", arena, start=ARENA_START, plot=_plot_arena, demo=False))  # 12 states: three robots
# outside Assumption 1 (no λ): references for the HJI grid solver, saddlepath.pde.solve_hji
register(Example("strong-adversary", strong_adversary, start=STRONG_ADVERSARY_START))
register(Example("cross-axes", cross_axes, start=CROSS_AXES_START))
