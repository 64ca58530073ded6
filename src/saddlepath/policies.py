"""The players' policies in a closed loop.

A policy maps the current state (and the path-integral estimates made there)
to a control.  Strings name the built-in ones:

* ``"saddle"`` – the game's saddle point ``u*`` (agent) or ``v*`` (adversary);
* ``"unaware"`` (agent only) – the single-agent path-integral policy ``ũ*`` of
  the same game with ``G_v = 0`` and its own λ, estimated from the same paths;
* ``"none"`` – zero control.

:class:`Scaled` multiplies the saddle point by a constant, and any callable
``(x, t) -> control`` written with ``jax.numpy`` for one state is a fixed
feedback policy (e.g. a constant or random adversary for Theorem 3).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["Saddle", "Unaware", "Zero", "Scaled", "Feedback", "as_policy"]


@dataclass(frozen=True)
class Saddle:
    """The game's saddle-point control for this player."""

    scale: float = 1.0
    name: str = "saddle"


def Scaled(scale: float) -> Saddle:  # noqa: N802 - reads like a class
    """The saddle-point control multiplied by ``scale``."""
    return Saddle(scale=float(scale), name=f"saddle×{scale:g}")


@dataclass(frozen=True)
class Unaware:
    """The agent that ignores the adversary: single-agent path integral (``G_v = 0``)."""

    name: str = "unaware"


@dataclass(frozen=True)
class Zero:
    """No control."""

    name: str = "none"


@dataclass(frozen=True)
class Feedback:
    """A fixed feedback policy ``fn(x, t) -> control`` (one state, jax.numpy)."""

    fn: Callable
    name: str = "feedback"


def as_policy(p, player: str):
    """Normalise a policy given as a string, a policy object or a callable."""
    if isinstance(p, Saddle | Unaware | Zero | Feedback):
        if isinstance(p, Unaware) and player != "agent":
            raise ValueError("the 'unaware' policy is an agent policy")
        return p
    if isinstance(p, str):
        table = {"saddle": Saddle(), "none": Zero(), "zero": Zero()}
        if player == "agent":
            table["unaware"] = Unaware()
        if p not in table:
            raise ValueError(f"unknown {player} policy {p!r}; choose one of {sorted(table)} or pass a callable (x, t) -> control")
        return table[p]
    if callable(p):
        return Feedback(p, name=getattr(p, "__name__", "feedback"))
    raise TypeError(f"{player} policy must be a string, a policy object or a callable, got {type(p).__name__}")
