"""The paper's plain estimator at one state: uncontrolled sample paths, no proposal."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .._engine.options import EngineOptions
from ..game import Game
from .estimates import Estimates
from .estimator import BoundEstimator, get_estimator

__all__ = ["DEFAULT_OPTIONS", "PAPER_OPTIONS", "plain_batch"]

#: the engine's default settings (Brownian-bridge exit correction, float32, compaction)
DEFAULT_OPTIONS = EngineOptions()
#: the paper's settings: the plain exit check on the time grid (no Brownian-bridge correction) and
#: Euler–Maruyama steps
PAPER_OPTIONS = EngineOptions(bridge=False, scheme="euler")


def plain_batch(game: Game, x: np.ndarray, k0: int, samples: int, opts: EngineOptions, key,
                tau: float = 0.0, pareto: bool = True) -> tuple[Estimates, BoundEstimator]:
    """One batch of ``samples`` uncontrolled paths from ``(x, t0 + k0 Δ + tau)``: the estimator's output
    (host arrays, one run, with each path's log weight, exit and first-step noise: what the verdict and the
    time-step check read) and the estimator.  Every plain batch of one size is one compiled program
    (``pareto=False``: without the Pareto k̂, for the time-step check's half-step batch)."""
    est = get_estimator(game, 1, int(samples), opts, per_path=True, noise=True, pareto=pareto)
    return est(jnp.asarray(x[None]), k0, jnp.zeros(1, jnp.uint32), jnp.ones(1, bool), key, tau=tau).host(), est
