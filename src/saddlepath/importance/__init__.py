"""Importance sampling for the path-integral estimates: proposals, warm starts, diagnostics.

Where almost every plain sample path exits early, a handful of paths carries the plain
estimator's weight.  A *proposal* draws the paths with a drift in the noise channel and
reweights them by the likelihood ratio, which keeps every estimate consistent; a good proposal
spreads the weight over many paths.  ``saddlepath.solve(game, x, t, proposal=...)`` and
``saddlepath.simulate(..., proposal=...)`` use them; a proposal whose effective sample size
falls below its ``min_ess`` is reported and (by default) replaced by the plain estimator.

* :mod:`~saddlepath.importance.proposals` — :class:`OpenLoop`, :class:`FeedbackProposal`, :class:`TrackingProposal`
  (and the base :class:`Proposal` to write your own);
* :mod:`~saddlepath.importance.solve` — :func:`~saddlepath.importance.solve.proposal_estimate`, one estimate;
* :mod:`~saddlepath.importance.replay` — :func:`path_moments`, the replay kernel;
* :mod:`~saddlepath.importance.warm_start` — :class:`WarmStart`, proposals learnt along a closed loop;
* :mod:`~saddlepath.importance.fallback` — the fallback to the plain estimator.

The derivations, the defensive mixture and what the proposals do on the examples are on the
docs page ``docs/importance-sampling.md``.
"""

from __future__ import annotations

from .fallback import degenerate_runs, plain_fallback
from .proposals import (
    FeedbackProposal,
    OpenLoop,
    Proposal,
    TrackingProposal,
    WarmState,
    as_proposal,
    check_feedback,
    pack_tracking,
)
from .replay import ReplayKernel, path_moments, replay_kernel
from .warm_start import WarmStart

__all__ = [
    "Proposal",
    "OpenLoop",
    "FeedbackProposal",
    "TrackingProposal",
    "pack_tracking",
    "as_proposal",
    "check_feedback",
    "WarmStart",
    "WarmState",
    "path_moments",
    "ReplayKernel",
    "replay_kernel",
    "degenerate_runs",
    "plain_fallback",
]
