"""How a closed loop runs, as opposed to what it computes: :class:`RunOptions`."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

__all__ = ["RunOptions"]


@dataclass(frozen=True)
class RunOptions:
    """Run control of :func:`saddlepath.simulate` (none of it changes a number).

    batch: runs advanced together (``None``: all, capped so that ``batch × samples <= 2·10⁶`` paths).
    progress: show a progress bar over runs and steps.
    on_batch: called with each finished batch's :class:`~saddlepath.Rollouts` (for incremental saving).
    skip: run indices already done (``--resume``); they are not simulated.
    """

    batch: int | None = None
    progress: bool = True
    on_batch: Callable | None = None
    skip: Sequence[int] = ()
