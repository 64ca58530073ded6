"""``solve(..., method="iterative")``: the iteration from the state, then one path integral there."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np

from .._engine import random as sprandom
from .._engine.options import EngineOptions
from .._estimate.solution import Solution, solution_from
from ..game import Game
from .iteration import IterationResult, Iterative, augmented_estimator, iterate

__all__ = ["IterativeSolution", "as_iterative", "solve_iterative", "final_solution"]

@dataclass
class IterativeSolution(Solution):
    """A :class:`~saddlepath.Solution` of ``method="iterative"``: the final path integral's estimates
    (their standard errors are its Monte Carlo errors at the converged fit, not the fit's own error),
    with the iteration's record."""

    iterations: int = 0  #: iterations run (1 where D = 0: the exact path integral)
    converged: bool = False
    #: the relative change of the fitted gradient over the design states, per iteration (NaN first)
    residuals: list[float] = field(default_factory=list)
    #: per iteration: J at the state, its change, the gradient's change, seconds
    history: list[dict] = field(default_factory=list)
    iteration: dict | None = None  #: λ and its rule, D, settings, compilations, seconds
    #: with ``Iterative(replicas=K > 1)``: per replica its ``J``, ``u``, ``v``, ``P*_fail``, iterations and
    #: convergence; the answers are their means, the standard errors their spread over ``√K``
    replicas: list[dict] = field(default_factory=list)


def as_iterative(method) -> Iterative | None:
    """The :class:`Iterative` settings a ``method=`` argument asks for, or ``None`` for the paper's path
    integral (``"path_integral"``; ``"exact"`` is its old name)."""
    if isinstance(method, Iterative):
        return method
    if isinstance(method, str) and method == "iterative":
        return Iterative()
    if isinstance(method, str) and method in ("path_integral", "exact"):
        return None
    raise ValueError(f"method must be 'path_integral', 'iterative' or a saddlepath.Iterative, got {method!r}")


def solve_iterative(game: Game, x: np.ndarray, k0: int, samples: int, opts: EngineOptions, key, seed: int,
                    settings: Iterative, tau: float = 0.0) -> IterativeSolution:
    """The iteration from ``(x, t0 + k0 Δ)`` and the final path integral of ``samples`` paths at
    ``(x, t0 + k0 Δ + tau)`` (checked inputs; ``key`` the solve's noise key)."""
    if settings.replicas == 1:
        return final_solution(game, x, k0, samples, opts, key, iterate(game, x, k0, opts, settings, seed), tau)
    sols = [final_solution(game, x, k0, samples, opts, key if r == 0 else sprandom.seed_key(seed, sprandom.Stream.SOLVE, r),
                           iterate(game, x, k0, opts, settings, seed, replica=r), tau)
            for r in range(int(settings.replicas))]
    return _replica_mean(sols)


def _replica_mean(sols: list[IterativeSolution]) -> IterativeSolution:
    """The mean of independent replicas' answers, with standard errors from their spread (the first
    replica's record otherwise)."""
    K, first = len(sols), sols[0]
    mean = lambda name: np.mean([np.asarray(getattr(s, name), float) for s in sols], axis=0)  # noqa: E731
    se = lambda name: np.std([np.asarray(getattr(s, name), float) for s in sols], axis=0, ddof=1) / np.sqrt(K)  # noqa: E731
    value = float(mean("value"))
    out = dataclasses.replace(
        first, value=value, value_stderr=float(se("value")), log_xi=-value / first.lam, xi=float(np.exp(-value / first.lam)),
        u=mean("u"), u_stderr=se("u"), v=mean("v"), v_stderr=se("v"),
        failure_probability=float(mean("failure_probability")),
        failure_probability_stderr=float(se("failure_probability")),
        xi_stderr=float(np.exp(-value / first.lam) * se("value") / first.lam),
        samples=sum(s.samples for s in sols), seconds=sum(s.seconds for s in sols),
        converged=all(s.converged for s in sols),
        warnings=sorted({w for s in sols for w in s.warnings}),
        replicas=[dict(J=s.value, J_se=s.value_stderr, u=np.asarray(s.u).tolist(), v=np.asarray(s.v).tolist(),
                       failure_probability=s.failure_probability, iterations=s.iterations, converged=s.converged)
                  for s in sols])
    return out


def final_solution(game: Game, x: np.ndarray, k0: int, samples: int, opts: EngineOptions, key,
                   result: IterationResult, tau: float = 0.0) -> IterativeSolution:
    """The answers at ``(x, t0 + k0 Δ + tau)`` from the converged fit: ``J``, ``u*``, ``v*`` and ``P*_fail``
    from one path integral in the iterations' own form (:meth:`IterationResult.answer_form`: Newton's,
    whose error is quadratic in the fit's, and whose weighted paths follow the saddle point), or, where
    ``D = 0``, the exact path integral (the Picard form at ``lam``)."""
    compiled = augmented_estimator(result.structure, 1, samples, opts)
    est = result.bind(compiled, game, result.answer_form)
    t_start = time.perf_counter()
    one = (x[None], k0, np.zeros(1, np.uint32), np.ones(1, bool))
    res = est(*one, key, tau=tau).host()
    sol = solution_from(res, 0, game, est, x, game.t0 + k0 * game.dt + tau)
    sol.seconds = time.perf_counter() - t_start + result.seconds
    out = IterativeSolution(**{f.name: getattr(sol, f.name) for f in dataclasses.fields(Solution)},
                            iterations=result.iterations, converged=result.converged, residuals=result.residuals,
                            history=result.history, iteration=result.describe())
    if not result.converged:
        out.warnings.append(f"the iteration did not converge in {result.iterations} iterations")
    return out
