"""How a batch of closed-loop runs gets the estimates of each decision: one :class:`Sampler` protocol.

A sampler is built once per closed loop (``init``: its compiled estimators and per-run state for a
batch of runs) and asked at every decision (``decide``: the runs' states at one time, which may lie
between grid points, and which runs decide) for the per-run
:class:`~saddlepath._estimate.estimates.Estimates`.  Four implementations:

* :class:`PlainSampler` — the paper's estimator on uncontrolled paths;
* :class:`ProposalSampler` — one fixed importance-sampling proposal, with the plain estimator for
  decisions whose weights degenerate (where the proposal asks for it);
* :class:`WarmStartSampler` — open-loop proposals learnt from decision to decision
  (:class:`~saddlepath.importance.WarmStart`);
* :class:`AutoSampler` — the automatic tracking proposal, re-planned per run along the loop
  (:mod:`saddlepath._planning.replan`).

:func:`as_sampler` turns a user's ``proposal=`` argument into one.
"""

from __future__ import annotations

import abc
import dataclasses
import warnings
from dataclasses import dataclass, field
from typing import Any

import jax.numpy as jnp
import numpy as np

from .._engine import random as sprandom
from .._engine.options import EngineOptions, dtype_of
from .._estimate.estimates import Estimates
from .._estimate.estimator import BoundEstimator, get_estimator
from .._planning.auto import AutoImportance, auto_proposal
from .._planning.choice import parse_proposal
from .._planning.replan import AutoLoop, Replanner
from ..game import Game
from ..importance import Proposal, WarmStart, degenerate_runs, plain_fallback
from ..importance.warm_start import DEFAULT_DEFENSIVE
from ..policies import Policy

__all__ = ["Sampler", "SamplerState", "Decisions", "register_method", "method_sampler", "PlainSampler",
           "ProposalSampler", "WarmStartSampler", "AutoSampler", "as_sampler", "resolve_proposal", "DEFAULT_DEFENSIVE"]



@dataclass
class SamplerState:
    """What every sampler keeps for a batch: its estimators, the runs' fallback counts, and its own
    state (``inner``: a warm start's sequences, a re-planner)."""

    estimator: BoundEstimator
    runs: int
    samples: int
    unaware: bool
    fallbacks: np.ndarray
    inner: Any = None
    extra: dict = field(default_factory=dict)


#: the old name of :class:`SamplerState` (a sampler's batch state is not a decision)
Decisions = SamplerState


class Sampler(abc.ABC):
    """How a batch of runs gets its decisions' estimates (see the module notes)."""

    #: whether the decisions are importance-sampled
    sampled: bool = True

    @abc.abstractmethod
    def init(self, game: Game, runs: int, samples: int, opts: EngineOptions, needs: dict) -> SamplerState:
        """The batch's state: compiled estimators for ``runs`` runs of ``samples`` paths (``needs``:
        the estimates the policies read, e.g. ``{"unaware": True}``)."""

    @abc.abstractmethod
    def decide(self, state: SamplerState, x, k0: int, tau: float, run_ids, active, key,
               first: float | None = None) -> tuple[Estimates, SamplerState]:
        """The estimates of the runs ``active`` at states ``x (R, n)`` and time ``t0 + k0 Δ + tau``
        (``0 <= tau < Δ``), from the noise ``key``, with sample paths whose first step is ``first`` long
        (``None``: the grid's ``Δ``; a decision held shorter estimates over its hold)."""

    def describe(self) -> dict:
        """The settings, for results files."""
        return dict(proposal=type(self).__name__)

    def records(self, state: SamplerState) -> dict:
        """Per-run records of the batch (``replanned``, ``plan_seconds``, ``fallbacks``)."""
        return dict(fallbacks=state.fallbacks.copy() if self.sampled else None)

    def summary(self) -> dict:
        """What the closed loop's ``Rollouts.extra`` records of this sampler after the runs (default: nothing)."""
        return {}


#: the closed loops of methods other than the path integral (``simulate(method=...)``): ``(parse, sampler)``
#: pairs, registered by the methods' packages (:func:`register_method`), so that this layer imports none
_METHODS: list[tuple] = []


def register_method(parse, sampler) -> None:
    """Register a ``method=``: ``parse(method)`` gives its settings, or ``None`` where ``method`` is another's;
    ``sampler(settings, x0, seed)`` the :class:`Sampler` of a closed loop from ``x0``."""
    _METHODS.append((parse, sampler))


def method_sampler(method):
    """``None`` for the path integral (``"path_integral"``), else ``(settings, make)`` with
    ``make(x0, seed)`` the registered method's sampler; a ``ValueError`` for an unknown ``method``."""
    if isinstance(method, str) and method in ("path_integral", "exact"):
        return None
    for parse, sampler in _METHODS:
        settings = parse(method)
        if settings is not None:
            return settings, (lambda x0, seed, settings=settings, sampler=sampler: sampler(settings, x0, seed))
    raise ValueError(f"method must be 'path_integral', 'iterative' or a saddlepath.Iterative, got {method!r}")


def _strip(res: Estimates) -> Estimates:
    """The estimates a decision hands on: without the per-path arrays (only samplers use them)."""
    return res._replace(logw=None, log_lr=None, exited=None)


class PlainSampler(Sampler):
    """The paper's plain estimator: uncontrolled sample paths at every decision."""

    sampled = False

    def init(self, game, runs, samples, opts, needs):
        est = get_estimator(game, runs, samples, opts, **needs)
        return SamplerState(est, runs, samples, bool(needs.get("unaware")), np.zeros(runs, int))

    def decide(self, state, x, k0, tau, run_ids, active, key, first=None):
        return _strip(state.estimator(x, k0, run_ids, active, key, tau=tau, first=first)), state

    def describe(self):
        return dict(proposal=None)


@dataclass(frozen=True, eq=False)
class ProposalSampler(Sampler):
    """One fixed proposal (a state-feedback law defined everywhere, e.g. a
    :class:`~saddlepath.importance.TrackingProposal`) at every decision of every run; with the
    proposal's ``fallback``, a decision whose ESS falls below its ``min_ess`` is recomputed with the
    plain estimator (counted in ``fallbacks``)."""

    proposal: Proposal

    def init(self, game, runs, samples, opts, needs):
        prop = self.proposal
        est = get_estimator(game, runs, samples, opts, **needs, proposal=True, feedback=prop.feedback,
                            defensive=float(prop.defensive), tracking=prop.tracking)
        seq = prop.sequence(game, 0)
        tables = jnp.asarray(np.broadcast_to(seq, (runs,) + seq.shape), dtype_of(opts.dtype))
        plain = get_estimator(game, runs, samples, opts, **needs) if prop.fallback else None
        return SamplerState(est, runs, samples, bool(needs.get("unaware")), np.zeros(runs, int), inner=(tables, plain))

    def decide(self, state, x, k0, tau, run_ids, active, key, first=None):
        tables, plain = state.inner
        res = state.estimator(x, k0, run_ids, active, key, tables, tau=tau, first=first)
        if plain is not None:  # degenerate proposal: the plain estimator for those runs
            bad = degenerate_runs(res, active, float(self.proposal.min_ess), state.unaware)
            state.fallbacks += bad
            res = plain_fallback(res, bad, lambda mask: plain(x, k0, run_ids, jnp.asarray(mask), key, tau=tau,
                                                              first=first))
        return _strip(res), state

    def describe(self):
        return self.proposal.describe()


@dataclass(frozen=True, eq=False)
class WarmStartSampler(Sampler):
    """Open-loop proposals carried from decision to decision (:class:`~saddlepath.importance.WarmStart`)."""

    warm: WarmStart

    def init(self, game, runs, samples, opts, needs):
        state = self.warm.init(game, runs, samples, opts, k0=0, **needs)
        est = get_estimator(game, runs, samples, opts, **needs)
        return SamplerState(est, runs, samples, bool(needs.get("unaware")), np.zeros(runs, int), inner=state)

    def decide(self, state, x, k0, tau, run_ids, active, key, first=None):
        res, state.inner = self.warm.decide(state.inner, x, k0, run_ids, active, key, tau=tau, first=first)
        state.fallbacks += np.asarray(res.fallback, int)
        return _strip(res), state

    def describe(self):
        return dict(proposal="WarmStart", **self.warm.describe())


@dataclass(frozen=True, eq=False)
class AutoSampler(Sampler):
    """The automatic tracking proposal planned at the start, re-planned per run from its state
    (:class:`~saddlepath._planning.replan.Replanner`); re-plans happen at decisions on the grid."""

    loop: AutoLoop

    def init(self, game, runs, samples, opts, needs):
        ess_key = "ess_unaware" if needs.get("unaware") else "ess"
        replanner = Replanner(self.loop, runs, opts, ess_key)
        # with the unaware agent's estimate too where the game has one: then the aware and the unaware
        # series of one process (an experiment, a benchmark) share the compiled estimator
        est = get_estimator(game, runs, samples, opts, **{**needs, **_unaware_too(game)}, proposal=True,
                            defensive=float(self.loop.proposal.defensive), tracking=True)
        return SamplerState(est, runs, samples, bool(needs.get("unaware")), np.zeros(runs, int), inner=replanner)

    def decide(self, state, x, k0, tau, run_ids, active, key, first=None):
        replanner, est = state.inner, state.estimator
        x_host, alive_host = np.asarray(x), np.asarray(active)
        if tau == 0 and first is None:
            def estimate(tables, runs):  # the check's batch: fresh noise at the same states, for these runs
                check_key = sprandom.derive_key(int(key), sprandom.Stream.AUTO_REFINE, 1 << 20)
                return est(x, k0, run_ids, alive_host & runs, check_key, tables).host()

            replanner.maybe_replan(x_host, k0, alive_host, np.asarray(run_ids), key, state.samples, estimate)
        res = est(x, k0, run_ids, active, key, replanner.alpha(), tau=tau, first=first)
        replanner.observe(x_host, k0, np.asarray(res.agent_ess(state.unaware)), alive_host, state.samples)
        return _strip(res), state

    def describe(self):
        return dict(self.loop.settings.describe(), plan=self.loop.plan.describe())

    def records(self, state):
        return dict(fallbacks=state.fallbacks.copy(), replanned=state.inner.replanned,
                    plan_seconds=state.inner.plan_seconds)


def _unaware_too(game: Game) -> dict:
    """``{"unaware": True}`` where the game has an adversary and its single-agent game a λ, else ``{}``."""
    if not game.l:
        return {}
    try:
        _ = game.without_adversary().lam  # cached on the game: the estimator reads it again
    except ValueError:
        return {}
    return {"unaware": True}


def resolve_proposal(proposal, where: str = "simulate"):
    """``None`` (the plain estimator), or the :class:`~saddlepath.importance.WarmStart`, fixed
    :class:`~saddlepath.importance.Proposal`, :class:`~saddlepath.AutoImportance` or :class:`Sampler`
    that a closed loop's ``proposal`` argument asks for (:func:`saddlepath._planning.choice.parse_proposal`)."""
    return parse_proposal(proposal, where).value


def as_sampler(proposal, game: Game, x0, opts: EngineOptions, seed: int, agent: Policy) -> tuple[Sampler, Any]:
    """The :class:`Sampler` for a closed loop's ``proposal=`` argument (:func:`resolve_proposal`), and the
    start's :class:`~saddlepath._planning.auto.AutoPlan` where it planned one (else ``None``).

    An :class:`~saddlepath._planning.auto.AutoImportance`: the automatic proposal planned from ``x0``
    (for the unaware agent, in its single-agent game), re-planned along the runs, or the plain
    estimator where plain weights are fine, where planning fails (with a ``RuntimeWarning``) or where
    the plan is no better.  A :class:`~saddlepath.importance.WarmStart`: proposals learnt from decision
    to decision.  A :class:`~saddlepath.importance.Proposal`: that proposal at every decision."""
    proposal = resolve_proposal(proposal)
    if proposal is None:
        return PlainSampler(), None
    if isinstance(proposal, Sampler):
        return proposal, None
    if isinstance(proposal, AutoImportance):
        return _auto(game, x0, opts, seed, agent, proposal)
    if isinstance(proposal, WarmStart):
        return WarmStartSampler(proposal), None
    return ProposalSampler(proposal), None


def _auto(game: Game, x0, opts: EngineOptions, seed: int, agent: Policy, settings: AutoImportance):
    """The automatic proposal planned from the start (:func:`~saddlepath._planning.auto.auto_proposal`),
    re-planned along each run unless ``settings.replan`` is off."""
    plan_game = game.without_adversary() if agent.ess_key == "ess_unaware" else game
    plan = auto_proposal(plan_game, x0, 0, opts=opts, seed=seed, settings=settings)
    for note in plan.warnings:
        warnings.warn(note, RuntimeWarning, stacklevel=4)
    if plan.proposal is None:
        return PlainSampler(), plan
    plan.proposal = dataclasses.replace(plan.proposal, fallback=False)
    if settings.replan:
        return AutoSampler(AutoLoop(plan_game, settings, plan)), plan
    return ProposalSampler(plan.proposal), plan

