"""The estimate at one state from paths drawn under a proposal (``saddlepath.solve(..., proposal=)``)."""

from __future__ import annotations

import time

import jax.numpy as jnp
import numpy as np

from .._engine.options import EngineOptions, dtype_of
from .._estimate.estimates import Estimates
from .._estimate.estimator import BoundEstimator, get_estimator
from .._estimate.plain import plain_batch
from .._estimate.solution import Solution, solution_from
from ..game import Game
from ..weights import defensive_count
from .fallback import degenerate_runs
from .proposals import as_proposal, check_feedback

__all__ = ["proposal_batch", "proposal_estimate"]


def proposal_batch(game: Game, x: np.ndarray, k0: int, samples: int, opts: EngineOptions, key,
                   proposal, tau: float = 0.0, pareto: bool = True) -> tuple[Estimates, BoundEstimator]:
    """One batch of ``samples`` paths drawn under ``proposal`` from ``(x, t0 + k0 Δ + tau)``, no fallback:
    the estimator's output (host arrays, one run, with each path's log weight, exit and first-step noise)
    and the estimator."""
    prop = as_proposal(proposal)
    x = np.asarray(x, float)
    fb = prop.feedback
    if fb is not None:
        check_feedback(game, fb, x, float(game.t0 + k0 * game.dt + tau))
    defensive_count(int(samples), prop.defensive)  # validates
    est = get_estimator(game, 1, int(samples), opts, proposal=True, feedback=fb, defensive=float(prop.defensive),
                        tracking=prop.tracking, per_path=True, noise=True, pareto=pareto)
    seq = jnp.asarray(prop.sequence(game, k0)[None], dtype_of(opts.dtype))
    return est(jnp.asarray(x[None]), k0, jnp.zeros(1, jnp.uint32), jnp.ones(1, bool), key, seq, tau=tau).host(), est


def proposal_estimate(game: Game, x: np.ndarray, k0: int, samples: int, opts: EngineOptions, key,
                      proposal, tau: float = 0.0) -> tuple[Solution, Estimates, bool]:
    """The estimate from ``samples`` paths drawn under ``proposal`` (no verdict: :func:`saddlepath.solve` adds
    one) with the batch behind it: ``(solution, estimates, fell_back)``.  Where the proposal degenerates
    (an ESS below its ``min_ess``) and its ``fallback`` is set, the plain estimator (same key) decides:
    ``fell_back`` is then True and ``solution.warnings`` says so."""
    prop = as_proposal(proposal)
    x = np.asarray(x, float)
    t = float(game.t0 + k0 * game.dt + tau)
    t_start = time.perf_counter()
    res, est = proposal_batch(game, x, k0, samples, opts, key, prop, tau)
    min_ess = float(prop.min_ess)
    bad = degenerate_runs(res, np.ones(1, bool), min_ess)
    fell_back = False
    if bad[0]:
        note = (f"importance sampling: the proposal degenerated (effective sample size {float(res.ess[0]):.1f} "
                f"of {samples}, below {min_ess:g})")
        if prop.fallback:
            res, plain = plain_batch(game, x, k0, samples, opts, key, tau)  # the same key: the plain estimate
            sol = solution_from(res, 0, game, plain, x, t)
            sol.warnings.insert(0, note + f"; fell back to the plain estimator (ESS {sol.ess:.1f})")
            fell_back = True
        else:
            sol = solution_from(res, 0, game, est, x, t)
            sol.warnings.insert(0, note + "; the estimate below uses it anyway (fallback=False)")
    else:
        sol = solution_from(res, 0, game, est, x, t)
    sol.seconds = time.perf_counter() - t_start
    return sol, res, fell_back
