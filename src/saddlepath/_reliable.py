"""``solve``'s reliability verdict: the estimate, the independent batches it is judged against, and
``samples="auto"``.

Every :func:`saddlepath.solve` judges its estimate (:mod:`saddlepath._estimate.verdict`) against
independent batches drawn for the purpose:

* ``proposal="auto"`` (the default): the batches :func:`~saddlepath._planning.auto.auto_proposal`
  drew to choose between plain sampling and a plan (the plain pilot; where it planned, a batch of
  the refined plan, of the unrefined plan and of a second refinement);
* ``proposal=None``: a second plain batch; it cross-checks only where the plain weights are
  spread (elsewhere the verdict says the estimate is not cross-checked: use ``proposal="auto"``);
* a given proposal: a plain batch and a second batch of the proposal.

With ``samples="auto"`` the estimate and every check draw further batches (of
:data:`AUTO_BATCH` paths each, pooled per sampler) until the verdict holds and u*'s largest
standard error is at most ``tolerance``, or the next round would exceed ``max_samples`` paths;
``Solution.diagnostics["samples_auto"]`` says which.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import numpy as np

from ._checks import check_count
from ._engine import random as sprandom
from ._engine.options import EngineOptions
from ._estimate.plain import plain_batch
from ._estimate.solution import Solution, solution_from, with_verdict
from ._estimate.time_step import ORDER, paired_change, refined_game, refined_options, refined_time, time_step_advice
from ._estimate.verdict import Batch, Verdict, judge, pool
from ._planning.auto import auto_proposal
from ._planning.choice import ProposalChoice
from .game import Game
from .importance.proposals import RefinedProposal, as_proposal
from .importance.solve import proposal_batch, proposal_estimate

__all__ = ["AUTO_BATCH", "DEFAULT_MAX_SAMPLES", "checked_solve"]

#: paths per batch of ``samples="auto"``
AUTO_BATCH = 10_000
#: ``samples="auto"``'s default budget: paths of the estimate and its checks together
DEFAULT_MAX_SAMPLES = 1_000_000


@dataclass
class _Arm:
    """One sampler's batches: the estimate's (index 0) or a check's."""

    name: str
    law: object  # None: the plain law; else the proposal
    samples: int
    index: int
    batches: list = field(default_factory=list)
    first_key: int | None = None  # the key of the first batch (the time-step check draws its paths again)
    res: object = None  # the estimate's first batch (host Estimates with per-path noise: the time-step check's pair)

    def draw(self, game: Game, x, k0: int, opts: EngineOptions, key, tau: float = 0.0) -> Batch:
        if self.law is None:
            res, est = plain_batch(game, x, k0, self.samples, opts, key, tau=tau)
        else:
            res, est = proposal_batch(game, x, k0, self.samples, opts, key, self.law, tau)
        batch = Batch.of(self.name, res, self.samples, est.lam, law=self.law)
        self.batches.append(batch)
        return batch

    def pooled(self) -> Batch:
        return pool(self.batches)


def _estimate(game: Game, x, k0: int, samples: int, opts: EngineOptions, key, law, name: str, tau: float
              ) -> tuple[Solution, _Arm]:
    """The estimate with ``law`` (``None``: plain) at ``samples`` paths, and its arm."""
    if law is None:
        res, est = plain_batch(game, x, k0, samples, opts, key, tau=tau)
        sol = solution_from(res, 0, game, est, x, game.t0 + k0 * game.dt + tau)
        fell_back = False
    else:
        sol, res, fell_back = proposal_estimate(game, x, k0, samples, opts, key, law, tau)
    arm = _Arm("plain" if fell_back else name, None if fell_back else law, samples, 0, first_key=key)
    arm.batches.append(Batch.of(arm.name, res, samples, float(game.lam), law=arm.law))
    arm.res = res
    return sol, arm


def _time_step(game: Game, x, k0: int, opts: EngineOptions, arm: _Arm, tau: float) -> dict:
    """The estimate's first batch paired with the same paths on the grid of ``Δ/2``
    (:mod:`saddlepath._estimate.time_step`): the change of every answer and its extrapolation."""
    t_start = time.perf_counter()
    fine, fine_opts = refined_game(game), refined_options(opts)
    k0f, tauf = refined_time(game, k0, tau)
    if arm.law is None:
        res, _ = plain_batch(fine, x, k0f, arm.samples, fine_opts, arm.first_key, tau=tauf, pareto=False)
    else:
        law = RefinedProposal(as_proposal(arm.law), game, int(k0))
        res, _ = proposal_batch(fine, x, k0f, arm.samples, fine_opts, arm.first_key, law, tauf, pareto=False)
    check = paired_change(arm.res, res, float(game.lam))
    return dict(dt=float(game.dt), fine_dt=float(fine.dt), order=ORDER, samples=arm.samples,
                pairing="the estimate's first batch and the same paths (ids, key) at dt/2, each step's normal split "
                        "by Lévy's midpoint construction; standard errors of the paths' paired contributions",
                seconds=time.perf_counter() - t_start, **check)


def _with_time_step(sol: Solution, check: dict, game: Game, extrapolate: bool) -> Solution:
    """``sol`` with the time-step check in ``diagnostics["time_step"]``, flagged where its error exceeds a
    Monte Carlo standard error; with ``extrapolate``, the Richardson-extrapolated answers."""
    mc = dict(J=sol.value_stderr, u=sol.u_stderr, v=sol.v_stderr, p_fail=sol.failure_probability_stderr)
    flagged, messages, dt_ok = time_step_advice(check, mc, float(game.dt), float(game.T - game.t0))
    check.update(flagged=flagged, messages=messages, suggested_dt=dt_ok, extrapolated=bool(extrapolate))
    sol.diagnostics["time_step"] = check
    if extrapolate:
        J, u, v, p = check["J"], check["u"], check["v"], check["p_fail"]
        sol.value, sol.value_stderr = J["extrapolated"], max(J["extrapolated_stderr"], sol.value_stderr)
        sol.log_xi = -sol.value / sol.lam
        sol.xi, sol.xi_stderr = float(np.exp(sol.log_xi)), float(np.exp(sol.log_xi)) * sol.value_stderr / sol.lam
        sol.u = np.asarray(u["extrapolated"], float).reshape(sol.u.shape)
        sol.u_stderr = np.maximum(np.asarray(u["extrapolated_stderr"], float).reshape(sol.u.shape), sol.u_stderr)
        sol.v = np.asarray(v["extrapolated"], float).reshape(sol.v.shape)
        sol.v_stderr = np.maximum(np.asarray(v["extrapolated_stderr"], float).reshape(sol.v.shape), sol.v_stderr)
        sol.failure_probability = p["extrapolated"]
        sol.failure_probability_stderr = max(p["extrapolated_stderr"], sol.failure_probability_stderr)
    elif flagged:
        sol.reliable = False
        sol.diagnostics["failed"] = [*sol.diagnostics.get("failed", []), "time_step"]
        sol.warnings.append("time step: " + "; ".join(messages) + f" (dt = {game.dt:g}); dt = {dt_ok:.3g} would bring "
                            "it within, or pass extrapolate=True for the Richardson-extrapolated answer")
    return sol


def _own_checks(game: Game, x, k0: int, samples: int, opts: EngineOptions, seed: int, law, tau: float
                ) -> list[_Arm]:
    """The checks of an estimate made without ``"auto"``: a plain batch and, for a proposal, a second
    batch of it (``Stream.VERDICT`` keys, fresh paths)."""
    arms = [_Arm("plain", None, samples, 1)]
    if law is not None:
        arms.append(_Arm("proposal", law, samples, 2))
    for arm in arms:
        arm.draw(game, x, k0, opts, sprandom.seed_key(seed, sprandom.Stream.VERDICT, arm.index, 0), tau)
    return arms


def _first(game: Game, x, k0: int, samples: int, opts: EngineOptions, seed: int, choice: ProposalChoice, tau: float
           ) -> tuple[Solution, _Arm, list[_Arm], dict | None]:
    """The estimate, its arm, its check arms and (auto) what auto chose."""
    key = sprandom.seed_key(seed, sprandom.Stream.SOLVE)
    if choice.kind != "auto":
        law = choice.value  # None: plain; else the fixed proposal
        name = "plain" if law is None else "proposal"
        sol, arm = _estimate(game, x, k0, samples, opts, key, law, name, tau)
        return sol, arm, _own_checks(game, x, k0, samples, opts, seed, law, tau), None
    plan = auto_proposal(game, x, k0, opts=opts, seed=seed, settings=choice.value, tau=tau)
    chosen = plan.choice.get("chosen") or ("plain" if plan.proposal is None else "plan")
    sol, arm = _estimate(game, x, k0, samples, opts, key, plan.proposal, chosen, tau)
    checks = [_Arm(b.sampler, b.law, b.samples, 1 + i, [b]) for i, b in enumerate(plan.checks)]
    sol.warnings[:0] = plan.warnings
    sol.importance = plan.describe()
    sol.seconds += plan.seconds
    return sol, arm, checks, plan


def _round(game: Game, x, k0: int, opts: EngineOptions, seed: int, arms: list[_Arm], tau: float) -> None:
    """One more batch for every arm (``samples="auto"``)."""
    for arm in arms:
        arm.draw(game, x, k0, opts, sprandom.seed_key(seed, sprandom.Stream.VERDICT, arm.index, len(arm.batches)), tau)


def _sample_until(game: Game, x, k0: int, opts: EngineOptions, seed: int, arm: _Arm, checks: list[_Arm],
                  max_samples: int, tolerance: float | None, p_tolerance: float | None, tau: float
                  ) -> tuple[Verdict, dict]:
    """``samples="auto"``: rounds of batches until the verdict holds and u*'s and P*_fail's standard errors are
    within ``tolerance`` and ``p_tolerance``, or the budget would be exceeded."""
    arms = [arm, *checks]
    per_round = sum(a.samples for a in arms)
    while True:
        verdict = judge(arm.pooled(), [c.pooled() for c in checks])
        u_se = np.asarray(verdict.stderr["u_se"], float)
        p_se = float(np.asarray(verdict.stderr["p_fail_se"], float).reshape(-1)[0])
        within = ((tolerance is None or u_se.size == 0 or float(np.max(u_se)) <= tolerance)
                  and (p_tolerance is None or p_se <= p_tolerance))
        drawn = sum(a.samples * len(a.batches) for a in arms)
        if verdict.reliable and within:
            stopped = "reliable" + ("" if tolerance is None else ", u* standard error within tolerance") + (
                "" if p_tolerance is None else ", P*_fail standard error within p_tolerance")
            break
        if drawn + per_round > max_samples:
            stopped = "budget spent"
            break
        _round(game, x, k0, opts, seed, arms, tau)
    info = dict(stopped=stopped, paths=drawn, estimate_paths=arm.samples * len(arm.batches),
                batches=len(arm.batches), max_samples=int(max_samples), tolerance=tolerance, p_tolerance=p_tolerance,
                u_stderr=u_se.tolist(), p_fail_stderr=p_se, reliable=verdict.reliable)
    return verdict, info


def _advice(failed: list[str], messages: list[str], auto: bool) -> str:
    if any(m.startswith("not cross-checked") for m in messages):
        if not auto:
            return "use proposal='auto' (the default), which checks the estimate against differently placed samplers"
        return ("draw more paths (samples='auto', max_samples=...): pooled batches can give the check samplers a "
                "reliable tail; the error bars are widened to the independent batches' spread")
    if "tail" in failed:
        return ("draw more paths (samples='auto' with a larger max_samples) or use a better-placed proposal; "
                "the error bars are widened to the independent batches' spread")
    return ("the error bars are widened to the independent batches' spread; draw more paths (samples='auto', "
            "max_samples=...) or use a better-placed proposal before trusting u*, v* or P*_fail")


def checked_solve(game: Game, x: np.ndarray, k0: int, samples, opts: EngineOptions, seed: int, choice: ProposalChoice,
                  *, max_samples: int | None = None, tolerance: float | None = None, p_tolerance: float | None = None,
                  tau: float = 0.0, time_step: bool = True, extrapolate: bool = False) -> Solution:
    """:func:`saddlepath.solve` after its inputs are checked: the estimate and its verdict (module notes)."""
    t_start = time.perf_counter()
    auto_samples = isinstance(samples, str)
    sol, arm, checks, _ = _first(game, x, k0, AUTO_BATCH if auto_samples else int(samples), opts, seed, choice, tau)
    if auto_samples:
        budget = DEFAULT_MAX_SAMPLES if max_samples is None else check_count("max_samples", max_samples, minimum=2)
        verdict, info = _sample_until(game, x, k0, opts, seed, arm, checks, budget, tolerance, p_tolerance, tau)
        pooled = arm.pooled()
        fresh = solution_from(pooled.res, 0, game, pooled, x, game.t0 + k0 * game.dt + tau)
        fresh.warnings[:0] = [w for w in sol.warnings if not w.startswith("degenerate weights")]
        fresh.importance, sol = sol.importance, fresh
        sol.diagnostics["samples_auto"] = info
        if info["stopped"] == "budget spent":
            sol.warnings.append(f"samples='auto': the budget of {info['max_samples']} paths is spent before the "
                                "verdict held" + ("" if tolerance is None else " with u*'s standard error within "
                                                  f"{tolerance:g}")
                                + ("" if p_tolerance is None else f" and P*_fail's within {p_tolerance:g}"))
    else:
        verdict = judge(arm.pooled(), [c.pooled() for c in checks])
    sol = with_verdict(sol, verdict)
    if time_step or extrapolate:
        sol = _with_time_step(sol, _time_step(game, x, k0, opts, arm, tau), game, extrapolate)
    sol.seconds = time.perf_counter() - t_start
    if not sol.reliable:
        said = [*verdict.messages] + [w for w in sol.warnings if w.startswith("time step:")]
        advice = [_advice(verdict.failed, verdict.messages, sol.importance is not None)] if not verdict.reliable else []
        warnings.warn(f"saddlepath.solve: unreliable estimate at x={np.asarray(x).tolist()}, t={sol.t:g}: "
                      + "; ".join(said) + "." + (" What to do: " + advice[0] if advice else ""),
                      RuntimeWarning, stacklevel=3)
    return sol
