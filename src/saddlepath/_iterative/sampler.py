"""``simulate(..., method="iterative")``: the closed loop's decisions from the converged iteration.

The iteration runs once, from the start state over the whole horizon (its fit covers the region the
paths from there visit); every decision is then the answers' path integral (:attr:`IterationResult.answer_form`) at the run's own
state and time, with the fit's table as an input of one compiled estimator for the batch.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .._closed_loop.samplers import Sampler, SamplerState, register_method
from ..game import Game
from .iteration import IterationResult, Iterative, augmented_estimator, iterate

__all__ = ["IterativeSampler"]


@dataclass(frozen=True, eq=False)
class IterativeSampler(Sampler):
    """Decisions of games outside Assumption 1: the iteration from ``x0`` (at ``t0``), then the
    augmented path integral at each decision (:mod:`saddlepath._iterative`)."""

    x0: np.ndarray
    settings: Iterative
    seed: int = 0
    #: the iteration of each game structure and options this sampler ran (the batches of one
    #: closed loop share it: it depends on neither the batch nor the runs)
    results: dict = field(default_factory=dict)

    sampled = False

    def init(self, game: Game, runs, samples, opts, needs):
        if needs.get("unaware"):
            raise ValueError("method='iterative' has no unaware agent (its single-agent game is a different "
                             "iteration); play agent='saddle' or a fixed policy")
        key = (game.structure, opts)
        if key not in self.results:
            self.results[key] = iterate(game, np.asarray(self.x0, float), 0, opts, self.settings, self.seed)
        result = self.results[key]
        est = result.bind(augmented_estimator(result.structure, runs, samples, opts), game, result.answer_form)
        return SamplerState(est, runs, samples, False, np.zeros(runs, int), inner=result)

    def decide(self, state, x, k0, tau, run_ids, active, key, first=None):
        return state.estimator(x, k0, run_ids, active, key, tau=tau, first=first), state

    def describe(self):
        return dict(proposal=None, method="iterative", **self.settings.describe())

    def records(self, state):
        return dict(fallbacks=None)

    @property
    def last(self) -> IterationResult | None:
        """The last iteration this sampler ran (``None`` before its first batch)."""
        return next(reversed(self.results.values()), None)

    def summary(self) -> dict:
        return {} if self.last is None else dict(iterative=self.last.describe())


def _parse(method) -> Iterative | None:
    """The :class:`Iterative` settings of ``method``, or ``None`` where it is not the iterative method."""
    if isinstance(method, Iterative):
        return method
    return Iterative() if isinstance(method, str) and method == "iterative" else None


register_method(_parse, lambda settings, x0, seed: IterativeSampler(x0, settings, seed))
