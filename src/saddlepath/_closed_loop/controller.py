"""Decisions in time: when a closed loop decides, what it holds in between, and the per-step API.

A decision is made at a time ``t``, which may lie between grid points; its controls are held until
the next decision.  With ``decisions="fixed"`` the next decision comes a decision period later
(``decision_period``, a multiple of the game's ``Δ``; ``None``: ``Δ``).  With
``decisions="adaptive"`` the loop first predicts the probability that holding the decision's
controls exits the safe set before the next regular decision (the first-passage probability of the
held drift and noise through the nearest boundary, :func:`~saddlepath._closed_loop.true_system.first_passage`);
where it exceeds :attr:`AdaptiveDecisions.tolerance` it holds for one step, then for halves of a
step (aligned, so that the parts form Lévy's dyadic refinement of the step), down to
``Δ / 2**levels``, and decides again there.  Everywhere else it keeps ``Δ``.

:class:`BatchController` does this for a batch of runs (``simulate`` advances many of them
together); :class:`Controller` is one run's, for a simulator or a machine of your own.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from .._checks import check_count
from .._deprecations import legacy
from .._engine import random as sprandom
from .._engine.options import EngineOptions, dtype_of
from .._estimate.estimates import Estimates
from .._estimate.inputs import check_state, engine_options
from .._planning.choice import parse_proposal
from ..game import Game
from ..policies import Policy, Zero, as_policy
from .samplers import Sampler, as_sampler
from .true_system import LEVELS, TICKS, TrueSystem, true_system

__all__ = ["AdaptiveDecisions", "BatchController", "Controller", "Decision", "decision_schedule"]


@dataclass(frozen=True)
class AdaptiveDecisions:
    """Settings of ``decisions="adaptive"``.

    tolerance: the predicted probability of exiting while a decision is held above which the loop
        decides again sooner (see the module notes); it also classifies a failure as a *leak*
        (:attr:`saddlepath.Rollouts.leak_share`).
    levels: halvings of a step the loop may make: the shortest hold is ``Δ / 2**levels``
        (default and most 6: ``Δ/64``; fewer halvings cost fewer decisions and leak more).
    """

    tolerance: float = 1e-3
    levels: int = 6

    def __post_init__(self):
        if not 0 < float(self.tolerance) < 1:
            raise ValueError(f"tolerance must be a probability in (0, 1), got {self.tolerance}")
        if not (isinstance(self.levels, int) and 0 <= self.levels <= LEVELS):
            raise ValueError(f"levels must be an int in [0, {LEVELS}], got {self.levels!r}")


def decision_schedule(decisions, decision_period, game: Game) -> tuple[AdaptiveDecisions | None, int, float]:
    """``(adaptive settings or None, the period in grid steps, the leak tolerance)`` of the arguments."""
    if decisions == "fixed":
        adaptive = None
    elif decisions == "adaptive":
        adaptive = AdaptiveDecisions()
    elif isinstance(decisions, AdaptiveDecisions):
        adaptive = decisions
    else:
        raise ValueError(f"decisions must be 'fixed', 'adaptive' or an AdaptiveDecisions, got {decisions!r}")
    if decision_period is None:
        steps = 1
    else:
        period = float(decision_period)
        steps = round(period / game.dt)
        if not (np.isfinite(period) and steps >= 1 and abs(steps * game.dt - period) <= 1e-9 * max(period, 1.0)):
            raise ValueError(f"decision_period={decision_period} must be a positive multiple of the game's "
                             f"dt={game.dt}")
    return adaptive, int(steps), (adaptive or AdaptiveDecisions()).tolerance


def _ladder(tick: int, period_ticks: int, levels: int) -> list[int]:
    """The holds (fine ticks) a decision at ``tick`` may choose, longest first: to the next regular
    decision, then (on the grid) one step, then the halves of a step aligned at ``tick``, down to
    ``TICKS >> levels``."""
    a = tick % TICKS
    rest = period_ticks - tick % period_ticks
    parts = [TICKS >> j for j in range(1, levels + 1) if a % (TICKS >> j) == 0 and (TICKS >> j) < rest]
    return list(dict.fromkeys([rest] + ([TICKS] if a == 0 and TICKS < rest else []) + parts))


@dataclass
class Decision:
    """The last decision of a :class:`Controller`: the agent's ``u``, the adversary's ``v``, their
    standard errors, the ESS behind them, the predicted probability of exiting while they are held,
    when the next decision is due, and the sampler's record (planning and re-planning)."""

    t: float
    u: np.ndarray
    v: np.ndarray
    u_stderr: np.ndarray | None
    v_stderr: np.ndarray | None
    ess: float
    hold: float  #: how long the decision is held (time)
    hold_exit_probability: float  #: predicted probability of exiting while the decision is held
    seconds: float
    estimates: Estimates | None = None
    record: dict = field(default_factory=dict)

    @property
    def risk(self) -> float:
        """Deprecated name of :attr:`hold_exit_probability` ("risk" is η calibration, :mod:`saddlepath.risk`)."""
        warnings.warn("Decision.risk is deprecated: use Decision.hold_exit_probability; the old name goes at the "
                      "next minor version", DeprecationWarning, stacklevel=2)
        return self.hold_exit_probability


class BatchController:
    """The decisions of a batch of runs (see the module notes): a sampler, its state, the held controls
    and each run's next decision time, on a clock of fine ticks (``Δ / TICKS``) from the game's ``t0``."""

    def __init__(self, game: Game, runs: int, samples: int, sampler: Sampler | None, agent: Policy,
                 adversary: Policy, opts: EngineOptions, seed: int, adaptive: AdaptiveDecisions | None,
                 period_steps: int):
        self.game, self.runs, self.samples, self.opts, self.seed = game, int(runs), int(samples), opts, int(seed)
        self.agent, self.adversary, self.adaptive = agent, adversary, adaptive
        self.period_ticks = int(period_steps) * TICKS
        self.levels = adaptive.levels if adaptive else 0
        self.dtype = dtype_of(opts.dtype)
        self.system: TrueSystem = true_system(game.structure, agent, adversary, opts)
        # the true system reads no λ (games outside Assumption 1 play it too: method="iterative")
        self.params = jax.tree.map(lambda v: jnp.asarray(v, self.dtype), game.parameters(lam=False))
        needs = {**adversary.estimator_needs(), **agent.estimator_needs()}
        self.sampler = sampler if (agent.needs_estimate or adversary.needs_estimate) else None
        self.state = self.sampler.init(game, runs, samples, opts, needs) if self.sampler else None
        self.unaware = bool(needs.get("unaware"))
        R = self.runs
        self.u, self.v = np.zeros((R, game.m)), np.zeros((R, game.l))
        self.u_noise, self.v_noise = np.zeros(R), np.zeros(R)
        self.risk, self.next_tick = np.zeros(R), np.zeros(R, np.int64)
        self.count = np.zeros(R, int)
        self.last: Estimates | None = None

    def reset(self, tick: int = 0) -> None:
        """Every run's next decision is due at ``tick``."""
        self.next_tick[:] = int(tick)

    def _key(self, tick: int):
        k, a = divmod(int(tick), TICKS)
        if a == 0:
            return sprandom.seed_key(self.seed, sprandom.Stream.CLOSED_LOOP_ESTIMATE, k)
        return sprandom.seed_key(self.seed, sprandom.Stream.CLOSED_LOOP_ESTIMATE_FINE, int(tick))

    def decide(self, x, tick: int, due, run_ids) -> Estimates | None:
        """Decide for the runs ``due`` (all at fine tick ``tick``, states ``x (R, n)``): their controls
        and how long to hold them.  Returns the estimates (``None`` for fixed policies).

        Fixed decisions hold until the next regular decision.  Adaptive ones first pick, from the
        risk of holding the current controls at the new state, the longest hold within the tolerance,
        decide with sample paths whose first step is that hold, and shorten it (deciding again for
        those runs) while the new controls' risk over it is above the tolerance."""
        game, due = self.game, np.asarray(due, bool)
        k, a = divmod(int(tick), TICKS)
        t = game.t0 + k * game.dt + a * game.dt / TICKS
        np_dtype = np.dtype(self.dtype)
        xj, tj = np.asarray(x, np_dtype), np_dtype.type(t)
        ladder = np.asarray(_ladder(int(tick), self.period_ticks, self.levels), np.int64)  # the same for every run
        padded = np.concatenate([ladder, np.full(LEVELS + 2 - ladder.size, ladder[-1])])  # one shape: one compile
        seconds = np.broadcast_to(padded * (game.dt / TICKS), (self.runs, padded.size)).astype(np_dtype)
        step = np.zeros(self.runs, np.int64)  # each run's hold, as an index into the ladder
        if self.adaptive is not None and self.count.any():
            held = np.asarray(self.system.risk(xj, tj, self.u.astype(np_dtype), self.v.astype(np_dtype), seconds,
                                               self.params), float)[:, :ladder.size]
            step = np.where(self.count > 0, self._holds(held, np.full(self.runs, -1)), step)
        pending, res = due.copy(), None
        for _ in range(self.levels + 2):
            res = self._estimate(x, k, a, ladder[step], pending, run_ids, res)
            out = jax.device_get(self.system.controls(xj, tj, res, seconds, self.params))
            self._check_controls(out, pending, run_ids, t)
            risk = np.asarray(out["risk"], float)[:, :ladder.size]
            for name in ("u", "v", "u_noise", "v_noise"):
                getattr(self, name)[pending] = np.asarray(out[name])[pending]
            at_hold = risk[np.arange(self.runs), step]
            self.risk[pending] = at_hold[pending]
            if self.adaptive is None:
                break
            shorter = self._holds(risk, step)
            redo = pending & (at_hold > self.adaptive.tolerance) & (shorter > step)
            if not redo.any():
                break
            step, pending = np.where(redo, shorter, step), redo
        self.next_tick[due] = int(tick) + ladder[step][due]
        self.count[due] += 1
        self.last = res
        return res

    def _estimate(self, x, k: int, a: int, hold, pending, run_ids, res: Estimates | None) -> Estimates | None:
        """The sampler's estimates for the runs ``pending``, one call per hold shorter than a step (its
        paths' first step) and one for the rest; merged into ``res``."""
        if self.sampler is None:
            return None
        tick = k * TICKS + a
        for h in np.unique(np.minimum(hold[pending], TICKS)):
            runs = pending & (np.minimum(hold, TICKS) == h)
            first = None if h >= TICKS else float(h) * self.game.dt / TICKS
            part, self.state = self.sampler.decide(self.state, x, k, a * self.game.dt / TICKS, run_ids, runs,
                                                   self._key(tick), first=first)
            part = part.host()
            _check_estimates(self.game, part, runs, run_ids, self.game.t0 + tick * self.game.dt / TICKS, x)
            res = part if res is None else res.select(runs, part)
        return res

    def _check_controls(self, out: dict, pending, run_ids, t: float) -> None:
        if not np.all(out["finite"] | ~pending):
            bad = int(np.nonzero(pending & ~out["finite"])[0][0])
            raise FloatingPointError(f"the policies' controls became non-finite in run {int(np.asarray(run_ids)[bad])} "
                                     f"at t={t:g}: check the dynamics and the policies")

    def _holds(self, risk: np.ndarray, after) -> np.ndarray:
        """Each run's longest hold of the ladder after index ``after`` (the ladder runs longest first)
        whose predicted risk ``risk (R, H)`` is within the tolerance, else its shortest: an index."""
        tol = self.adaptive.tolerance if self.adaptive else 1.0
        H = risk.shape[1]
        allowed = np.arange(H)[None, :] > np.asarray(after)[:, None]
        ok = allowed & (risk <= tol)
        return np.where(ok.any(axis=1), np.argmax(ok, axis=1), H - 1)


def _check_estimates(game: Game, res: Estimates, due, run_ids, t: float, x) -> None:
    """Raise if the sample paths of a deciding run became non-finite."""
    bad = np.asarray(due, bool) & (np.asarray(res.nonfinite) > 0)
    if bad.any():
        r = int(np.nonzero(bad)[0][0])
        raise FloatingPointError(
            f"sample paths became non-finite in run {int(np.asarray(run_ids)[r])} at t={t:g} "
            f"(x={np.asarray(x)[r].tolist()}): check the dynamics (or reduce dt)")


class Controller:
    """The per-step API: the saddle-point agent for a simulator or a machine of your own.

    ``ctrl = Controller(game, samples=1000, proposal="auto")``, then ``ctrl.reset(x0, t0)`` and, at
    every step of your loop, ``u = ctrl(x, t)``: the agent's control at your state and time.  The
    controller decides when a decision is due (every ``decision_period``, or sooner with
    ``decisions="adaptive"``; a call between decisions returns the held control) and keeps its
    importance-sampling state (plans, re-plans) between calls.  ``ctrl.last`` is the last
    :class:`Decision` (``v*``, the standard errors, ESS, the held period's predicted exit
    probability, the planning record).  :func:`saddlepath.simulate` runs the same code for many
    runs at once.

    Parameters are those of :func:`saddlepath.simulate`, with the same names, defaults and values
    (``samples``, ``seed``, ``agent``, ``adversary``, ``proposal``, ``decisions``, ``decision_period``,
    ``engine``); a latency-bound loop passes fewer ``samples`` (10³ decide in about 5–20 ms on two
    cores, docs: Benchmarks).  Decisions are made at times on the game's grid ``t0 + kΔ`` and, where
    adaptive decisions refine, at the grid's dyadic parts ``Δ/2^j``; a call at another time decides (or
    holds) as of the last such time before it.
    """

    @legacy(positional=("samples", "proposal"), renamed=dict(options="engine"))
    def __init__(self, game: Game, *, samples: int = 10_000, seed: int = 0, agent="saddle", adversary="saddle",
                 proposal="auto", decisions="fixed", decision_period: float | None = None,
                 engine: EngineOptions | None = None):
        if isinstance(samples, str):
            raise ValueError(f"Controller takes a sample count per decision, got samples={samples!r} (samples='auto' "
                             "applies to solve)")
        self.game, self.samples = game, check_count("samples", samples, minimum=2)
        self.seed = sprandom.check_seed(seed)
        self.opts = engine_options(engine)
        self.agent, self.adversary = as_policy(agent, "agent"), as_policy(adversary, "adversary")
        if not game.has_adversary:
            self.adversary = Zero()
        self.adaptive, self.period_steps, _ = decision_schedule(decisions, decision_period, game)
        self.proposal = parse_proposal(proposal, "Controller").value  # checked now, not at the first reset
        self._batch: BatchController | None = None
        self.last: Decision | None = None
        self.plan = None

    def reset(self, x0, t0: float | None = None) -> None:
        """Start a run at ``(x0, t0)`` (``t0`` on the game's grid; ``None``: the game's ``t0``): plans
        the automatic proposal there, and forgets the last run's state."""
        game = self.game
        x0 = check_state(game, x0)
        tick = self._tick(game.t0 if t0 is None else t0)
        if tick % TICKS:
            raise ValueError(f"t0={t0} must lie on the game's grid t0 + k dt (dt={game.dt})")
        sampler, self.plan = as_sampler(self.proposal, game, x0, self.opts, self.seed, self.agent)
        self._batch = BatchController(game, 1, self.samples, sampler, self.agent, self.adversary, self.opts,
                                      self.seed, self.adaptive, self.period_steps)
        self._batch.reset(tick)
        self.last = None

    def _tick(self, t: float) -> int:
        game = self.game
        t = float(t)
        if not (np.isfinite(t) and game.t0 <= t < game.T):
            raise ValueError(f"t={t} is outside [t0, T) = [{game.t0}, {game.T})")
        return int(np.floor((t - game.t0) / (game.dt / TICKS) + 1e-6))

    def __call__(self, x, t: float) -> np.ndarray:
        """The agent's control at ``(x, t)``: a new decision where one is due, else the held one."""
        if self._batch is None:
            raise RuntimeError("call reset(x0, t0) before the first decision")
        batch = self._batch
        tick = self._tick(t)
        if tick >= batch.next_tick[0]:
            x = check_state(self.game, x)
            start = time.perf_counter()
            res = batch.decide(x[None], tick, np.ones(1, bool), np.zeros(1, np.uint32))
            self.last = self._decision(tick, res, time.perf_counter() - start)
        return batch.u[0].copy()

    def _decision(self, tick: int, res: Estimates | None, seconds: float) -> Decision:
        batch, game = self._batch, self.game
        pick = lambda v: None if v is None else np.asarray(v)[0]  # noqa: E731
        se = None if res is None else (res.u_unaware_se if batch.unaware else res.u_se)
        record = {} if batch.sampler is None else {k: (None if v is None else np.asarray(v)[0])
                                                    for k, v in batch.sampler.records(batch.state).items()}
        ess = float("nan") if res is None else float(np.asarray(res.agent_ess(batch.unaware))[0])
        return Decision(t=game.t0 + tick * game.dt / TICKS, u=batch.u[0].copy(), v=batch.v[0].copy(), u_stderr=pick(se),
                        v_stderr=None if res is None else pick(res.v_se), ess=ess,
                        hold=float(batch.next_tick[0] - tick) * game.dt / TICKS, hold_exit_probability=float(batch.risk[0]),
                        seconds=seconds, estimates=res, record=record)
