"""The public :func:`solve`: the saddle point at one state, with its reliability verdict.

On top of the layers: :mod:`saddlepath._estimate` (the plain estimator and the verdict),
:mod:`saddlepath.importance` (proposals) and :mod:`saddlepath._planning.auto`; :func:`solve` checks
its inputs once and hands them to :func:`saddlepath._reliable.checked_solve`, or, with
``method="iterative"``, to :func:`saddlepath._iterative.solve.solve_iterative` (games outside Assumption 1).
"""

from __future__ import annotations

import numpy as np

from ._checks import check_count
from ._deprecations import legacy
from ._engine.options import EngineOptions
from ._estimate.inputs import engine_options, solve_inputs, time_point
from ._estimate.solution import Solution
from ._iterative.solve import as_iterative, solve_iterative
from ._planning.choice import parse_proposal
from ._reliable import AUTO_BATCH, checked_solve
from .game import Game

__all__ = ["solve"]


@legacy(positional=("samples", "seed"), renamed=dict(options="engine"), engine_fields=("bridge", "dtype", "compaction"),
        engine_options=engine_options, method=True)
def solve(game: Game, x, t: float | None = None, *, samples: int | str = 10_000, seed: int = 0, proposal="auto",
          method="path_integral", engine: EngineOptions | None = None, max_samples: int | None = None,
          tolerance: float | None = None, p_tolerance: float | None = None, time_step: bool = True,
          extrapolate: bool = False) -> Solution:
    """Estimate ξ, J, u*, v* and P*_fail at ``(x, t)``, with a reliability verdict.

    Every estimate is judged (:mod:`saddlepath._estimate.verdict`): ``Solution.reliable`` says whether
    it passed the Pareto-k̂ tail check, agrees with independent batches from differently placed
    samplers and has a time step whose error is within its Monte Carlo error; ``Solution.diagnostics``
    records the numbers, and an unreliable estimate comes with a ``RuntimeWarning`` saying which check
    failed and what to do, its standard errors widened to the independent batches' spread, and ``str()``
    marking it.

    Parameters
    ----------
    game: the :class:`~saddlepath.Game`; its λ is computed (and Assumption 1 checked) first.
    x: state of shape ``(n,)`` strictly inside the safe set.
    t: time with ``t0 <= t < T`` (``None`` means ``t0``); between grid points ``t0 + k dt`` the sample paths
        start at ``t`` on the grid shifted there (the last step is shortened to end at ``T``).
    samples: number of sample paths, an integer >= 2 (a float with an integral value such as ``1e5``
        is accepted; ``2.5`` or a ``bool`` is a ``ValueError``: :func:`saddlepath._checks.check_count`);
        or ``"auto"``: batches of 10⁴ paths until the verdict holds and the standard errors are within
        ``tolerance`` and ``p_tolerance``, or ``max_samples`` paths are spent
        (``diagnostics["samples_auto"]`` says which).
    seed: a non-negative integer of any size (every bit enters the key; a negative seed is a
        ``ValueError``: :func:`saddlepath._engine.random.check_seed`); the same seed gives the same result on
        the same machine (for any device count).
    proposal: ``"auto"`` (the default, or an :class:`~saddlepath.AutoImportance` with your settings): a
        plain pilot batch first, and where its weights are concentrated the minimum-action tracking
        proposal planned from ``x``, refined and checked against the plain batch and other plans
        (:mod:`saddlepath._planning.auto`); ``Solution.importance`` says what it chose.  ``None`` or
        ``"plain"``: the paper's plain estimator (its check is a second plain batch).  Or an
        importance-sampling proposal (see :mod:`saddlepath.importance`: an
        :class:`~saddlepath.importance.OpenLoop` or :class:`~saddlepath.importance.FeedbackProposal`,
        an array or a callable), checked against plain paths and a second batch of its own
        (:func:`saddlepath._planning.choice.parse_proposal` reads it, for every entry point).
    method: ``"path_integral"`` (default): the paper's path integral, which needs Assumption 1 (``game.lam``);
        ``"iterative"`` (or a :class:`saddlepath.Iterative` with your settings): iterated path
        integrals for any game with constant ``Σ``, ``G_u``, ``G_v`` (docs/iterative.md), returning an
        :class:`~saddlepath._iterative.solve.IterativeSolution` (``iterations``, ``residuals``,
        ``history``); its paths are its own: leave ``proposal`` out, and give a fixed ``samples``.
    engine: the engine's settings, a :class:`~saddlepath.EngineOptions` (default
        :data:`~saddlepath.DEFAULT_OPTIONS`; :data:`~saddlepath.PAPER_OPTIONS` reproduces the
        paper's grid exit check and Euler step; ``EngineOptions(dtype="float64")`` computes in double
        precision).
    max_samples: with ``samples="auto"``, the most paths the estimate and its checks draw together
        (default 10⁶; the planning's refinement paths are not counted).
    tolerance: with ``samples="auto"``, the largest standard error of u* (any component) to stop at.
    p_tolerance: with ``samples="auto"``, the largest standard error of P*_fail to stop at.  With neither,
        ``samples="auto"`` stops as soon as the verdict holds.
    time_step: check the time step's error (default): the estimate's first batch is drawn again on the grid of
        ``Δ/2`` from the same Brownian paths (Lévy's refinement), and ``diagnostics["time_step"]`` holds the
        change of J, u*, v*, P*_fail with its paired standard error; an estimate whose time-step error
        exceeds its Monte Carlo standard error is flagged, with the ``dt`` that would do
        (:mod:`saddlepath._estimate.time_step`).  ``False`` skips the extra batch.
    extrapolate: the Richardson extrapolation from ``Δ`` and ``Δ/2`` (first order) instead of the estimate at
        ``Δ``, with standard errors of the paired batches (at least the estimate's own).
    """
    settings = as_iterative(method)
    if settings is not None:
        return _solve_iterative(game, x, t, samples, seed, engine, proposal, max_samples, tolerance, p_tolerance,
                                settings)
    auto_samples = isinstance(samples, str)
    if auto_samples and samples != "auto":
        raise ValueError(f"samples must be a count or 'auto', got {samples!r}")
    if not auto_samples:
        samples = check_count("samples", samples, minimum=2)  # solve_inputs checks it too (and the seed)
        if max_samples is not None or tolerance is not None or p_tolerance is not None:
            raise ValueError("max_samples, tolerance and p_tolerance apply to samples='auto'; with a fixed count "
                             "leave them out")
    tolerances = {}
    for name, value in (("tolerance", tolerance), ("p_tolerance", p_tolerance)):
        if value is not None:
            if not (np.isfinite(float(value)) and float(value) > 0):
                raise ValueError(f"{name} must be a positive number, got {value!r}")
            tolerances[name] = float(value)
    choice = parse_proposal(proposal, "solve")
    if choice.kind in ("warm", "sampler"):
        raise TypeError(f"solve: proposal={proposal!r} learns from decision to decision: it applies to simulate and "
                        "Controller; give solve 'auto', None or a fixed proposal")
    x, k0, opts, _ = solve_inputs(game, x, t, AUTO_BATCH if auto_samples else samples, seed, engine)
    tau = time_point(game, t)[1]  # a time between grid points: the paths start there
    return checked_solve(game, x, k0, samples, opts, int(seed), choice, max_samples=max_samples, tau=tau,
                         time_step=bool(time_step), extrapolate=bool(extrapolate), **tolerances)


def _solve_iterative(game: Game, x, t, samples, seed, engine, proposal, max_samples, tolerance, p_tolerance,
                     settings) -> Solution:
    """``method="iterative"``: its inputs checked (no proposal, no ``samples="auto"``), then the iteration."""
    if not (proposal is None or (isinstance(proposal, str) and proposal in ("auto", "plain"))):
        raise ValueError("method='iterative' samples the augmented game's own paths: leave proposal out "
                         f"(or None), got {proposal!r}")
    if isinstance(samples, str) or max_samples is not None or tolerance is not None or p_tolerance is not None:
        raise ValueError("method='iterative' takes a fixed sample count: samples='auto', max_samples, tolerance "
                         "and p_tolerance apply to the path integral")
    x, k0, opts, key = solve_inputs(game, x, t, samples, seed, engine)
    return solve_iterative(game, x, k0, samples, opts, key, int(seed), settings, tau=time_point(game, t)[1])
