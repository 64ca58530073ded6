"""Playing the game: closed-loop runs with online path-integral decisions.

Every run decides at its decision times (:mod:`saddlepath._closed_loop.controller`: every
``decision_period``, or sooner where adaptive decisions refine) from fresh sample paths at its
current ``(x, t)`` (one batch serves both players, and the unaware agent too), holds the decision,
and the *true* system moves by the estimator's steps (Heun's or Euler's) with its own independent noise, stopping when
it leaves the safe set (the same bridge-corrected rule as the estimator) or at ``T``.  The runs of
a batch advance together, each on its own schedule of steps: a run's randomness depends only on
``(seed, run index)``, so results do not depend on the batch size (up to floating-point rounding),
and an interrupted experiment, which re-forms the same batches of run indices, resumes exactly.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from .._cache import LRU
from .._checks import check_count
from .._deprecations import legacy
from .._engine import random as sprandom
from .._engine.options import EngineOptions, dtype_of
from .._estimate.inputs import check_state, engine_options
from ..game import Game
from ..policies import Policy, Zero, as_policy
from .controller import BatchController, decision_schedule
from .rollouts import Rollouts
from .run_options import RunOptions
from .samplers import DEFAULT_DEFENSIVE, Sampler, as_sampler, method_sampler, resolve_proposal
from .true_system import TICKS

__all__ = ["Rollouts", "RunOptions", "simulate", "simulate_runs", "resolve_proposal", "DEFAULT_DEFENSIVE"]

def _default_proposal(proposal) -> bool:
    """Whether ``proposal`` is the default ``"auto"`` or ``None``: "not given" for ``method="iterative"``."""
    return proposal is None or (isinstance(proposal, str) and proposal == "auto")


@legacy(positional=("runs", "samples", "seed", "agent", "adversary"), renamed=dict(x0="x", options="engine",
        importance="proposal"), engine_fields=("bridge", "dtype"), engine_options=engine_options,
        run_fields=("batch", "progress", "on_batch", "skip"), run_options=RunOptions, method=True)
def simulate(game: Game, x, *, runs: int = 100, samples: int = 10_000, seed: int = 0, agent="saddle",
             adversary="saddle", proposal="auto", decisions="fixed", decision_period: float | None = None,
             method="path_integral", engine: EngineOptions | None = None, run: RunOptions | None = None) -> Rollouts:
    """Play the game ``runs`` times from ``x`` with online path-integral decisions.

    Parameters
    ----------
    game, x: the game and the start state (strictly inside the safe set).
    runs: number of independent closed-loop runs.
    samples: sample paths per decision (a count: ``samples="auto"`` applies to :func:`saddlepath.solve`,
        where one estimate may draw batches until its verdict holds; a decision per step cannot wait).
    seed: randomness of run ``r`` depends only on ``(seed, r)``.
    agent: ``"saddle"`` (u*), ``"unaware"`` (ũ*, the single-agent policy),
        ``"none"`` or a :class:`~saddlepath.policies.Policy` / callable ``(x, t) -> u``.
    adversary: ``"saddle"`` (v*), ``"none"``, a :func:`~saddlepath.policies.Scaled`
        saddle, a :class:`~saddlepath.policies.Policy` or a callable ``(x, t) -> v``.
    proposal: the decisions' importance sampling.  ``"auto"`` (the default, or an
        :class:`~saddlepath.AutoImportance`): the proposal :func:`saddlepath._planning.auto.auto_proposal`
        plans from ``x`` (for the unaware agent, in its single-agent game), re-planned per run from its
        own state (``replanned`` and ``plan_seconds`` record it), or the plain estimator where plain
        weights are fine, where planning fails (with a ``RuntimeWarning``) or where the plan is no
        better; what it chose is in ``extra["auto"]``.  ``None`` or ``"plain"``: the paper's
        plain estimator.  ``"warm"``: the default :class:`~saddlepath.importance.WarmStart` (defensive share
        :data:`DEFAULT_DEFENSIVE`), or a ``WarmStart`` with your settings; or one fixed
        :class:`~saddlepath.importance.Proposal` used at every decision of every run (e.g.
        :func:`saddlepath.tracking_proposal`; with the proposal's ``fallback`` a decision whose ESS falls
        below its ``min_ess`` is recomputed with the plain estimator, counted in ``extra["fallbacks"]``).
        (:func:`saddlepath._planning.choice.parse_proposal` reads it, for every entry point.)
    decisions: ``"fixed"`` (every ``decision_period``), ``"adaptive"`` (sooner where holding a
        decision risks an exit: :class:`~saddlepath.AdaptiveDecisions`), or an ``AdaptiveDecisions``.
    decision_period: how long a decision is held, a multiple of ``game.dt`` (``None``: ``dt``).
    method: ``"path_integral"`` (default): the paper's path integral at every decision (Assumption 1);
        ``"iterative"`` (or a :class:`saddlepath.Iterative`): the iterated path integrals of games
        outside it, run once from ``x`` and then at every decision (docs/iterative.md; the plain
        estimator, no ``proposal``); ``extra["iterative"]`` records the iteration.
    engine: the engine's :class:`~saddlepath.EngineOptions`, for the estimator *and* the true system
        (the Brownian-bridge exit correction, the time step's scheme, ``"float32"`` or ``"float64"``).
    run: run control, a :class:`~saddlepath.RunOptions` (batch size, progress bar, a callback per
        finished batch, runs to skip); it changes no number.
    """
    x0 = check_state(game, x)
    opts = engine_options(engine)
    run = RunOptions() if run is None else run
    batch, progress, on_batch, skip = run.batch, run.progress, run.on_batch, run.skip
    other_method = method_sampler(method)  # None: the path integral; else (settings, make its sampler)
    if other_method is not None and not _default_proposal(proposal):
        raise ValueError("method='iterative' samples the augmented game's own paths: leave proposal out "
                         f"(or None), got {proposal!r}")
    proposal = resolve_proposal(proposal)
    agent, adversary = as_policy(agent, "agent"), as_policy(adversary, "adversary")
    if not game.has_adversary and adversary != Zero():  # nobody to play v: no adversary energy either
        adversary = Zero()
    if isinstance(samples, str):
        raise ValueError(f"simulate takes a sample count per decision, got samples={samples!r} (samples='auto' "
                         "applies to solve)")
    runs, samples = check_count("runs", runs), check_count("samples", samples, minimum=2)
    seed = sprandom.check_seed(seed)
    decision_schedule(decisions, decision_period, game)  # checked before any planning
    skip = set(int(r) for r in skip)
    todo = [r for r in range(int(runs)) if r not in skip]
    batch = check_count("batch", max(1, min(int(runs), 2_000_000 // int(samples))) if batch is None else batch)
    t_all = time.perf_counter()
    sampler, plan = None, None
    if todo and (agent.needs_estimate or adversary.needs_estimate):
        sampler, plan = ((other_method[1](x0, seed), None) if other_method is not None
                         else as_sampler(proposal, game, x0, opts, seed, agent))
    bar = _progress(progress, total=len(todo) * game.steps, desc=f"{game.name}: {len(todo)} runs")
    parts = []
    # fixed blocks of run indices, whatever was skipped: a resumed experiment simulates every
    # run in the same batch (same shapes, same positions) as an uninterrupted one
    for start in range(0, int(runs), batch):
        block = list(range(start, min(start + batch, int(runs))))
        if all(r in skip for r in block):
            continue
        part = simulate_runs(game, x0, block, int(samples), seed, agent, adversary, options=opts, sampler=sampler,
                             decisions=decisions, decision_period=decision_period, bar=bar, pad_to=batch, skip=skip)
        parts.append(part)
        if on_batch is not None:
            on_batch(part)
    if bar is not None:
        bar.close()
    if not parts:
        return _empty(game, samples, seed, agent, adversary, opts.bridge)
    out = Rollouts.concatenate(parts)
    out.seconds = time.perf_counter() - t_all
    out.extra = dict(compile_seconds=float(sum(p.extra.get("compile_seconds", 0.0) for p in parts)),
                     importance=bool(sampler is not None and sampler.sampled), decisions=parts[0].extra["decisions"],
                     decision_period=parts[0].extra["decision_period"])
    if plan is not None:
        out.extra["auto"] = plan.describe()
    if sampler is not None:
        out.extra.update(sampler.summary())
    if any(p.extra.get("fallbacks") is not None for p in parts):
        out.extra["fallbacks"] = [f for p in parts for f in (p.extra.get("fallbacks") or [0] * p.runs)]
    return out


def _empty(game, samples, seed, agent, adversary, bridge):
    z = np.zeros(0)
    return Rollouts(game=game.describe(), runs=0, samples=samples, seed=seed, agent=_policy_name(agent),
                    adversary=_policy_name(adversary), bridge=bridge, run_ids=z.astype(int), failed=z.astype(bool),
                    exit_time=z, trajectories=np.zeros((0, game.steps + 1, game.n), np.float32), agent_cost=z,
                    adversary_energy=z, game_cost=z, ess=np.zeros((0, game.steps)), seconds=0.0)


def _progress(enabled: bool, total: int, desc: str):
    if not enabled:
        return None
    # disable=None: a bar on a terminal, nothing in a log file
    return tqdm(total=total, desc=desc, unit="step", leave=False, dynamic_ncols=True, disable=None)


def _policy_name(p) -> str:
    return getattr(p, "name", str(p))


#: the batch shapes a closed loop has run lately (its first step's time is compilation only the first time)
_WARM = LRU("closed-loop batch shapes", 64)


class _Tally:
    """A batch's running sums and records (host arrays), filled step by step."""

    def __init__(self, slots: int, steps: int, n: int, x0):
        self.running, self.adv, self.energy = np.zeros(slots), np.zeros(slots), np.zeros(slots)
        self.u_noise, self.v_noise, self.rb = np.zeros(slots), np.zeros(slots), np.zeros(slots)
        self.ess = np.full((slots, steps), np.nan)
        self.pareto_k = np.full((slots, steps), np.nan)  # the verdict's tail check, per decision on the grid
        self.exit_tick = np.full(slots, -1, np.int64)
        self.leaked = np.zeros(slots, bool)
        self.traj = np.zeros((slots, steps + 1, n), np.float32)
        self.traj[:, 0] = x0
        self.written = np.zeros(slots, np.int64)  # the last grid index each run's trajectory holds

    def add(self, host: dict, at: np.ndarray, tick_end: np.ndarray, risky: np.ndarray) -> None:
        """The step's costs, hazards, exits and grid states of the runs ``at`` that took it."""
        for name, key in (("running", "running"), ("adv", "adv"), ("energy", "energy"), ("u_noise", "u_noise"),
                          ("v_noise", "v_noise"), ("rb", "hazard")):
            getattr(self, name)[at] += np.asarray(host[key])[at]
        now = at & np.asarray(host["exited_now"])
        self.exit_tick[now] = tick_end[now]
        self.leaked[now] = risky[now]
        grid = at & ((tick_end % TICKS == 0) | now)  # a grid time, or an exit (written at the next grid index)
        index = -(-tick_end // TICKS)
        self.traj[grid, index[grid]] = np.asarray(host["x"])[grid]
        self.written[grid] = index[grid]

    def freeze(self) -> None:
        """Every trajectory held at its last state after its end."""
        for r, last in enumerate(self.written):
            self.traj[r, last + 1:] = self.traj[r, last]


def simulate_runs(game: Game, x0, run_ids: Sequence[int], samples: int, seed: int, agent: Policy,
                  adversary: Policy, *, options: EngineOptions | None = None, bridge: bool | None = None,
                  dtype: str | None = None, sampler: Sampler | None = None, proposal=None, decisions="fixed",
                  decision_period: float | None = None, bar=None, pad_to: int | None = None,
                  skip: set | frozenset = frozenset()) -> Rollouts:
    """Simulate the given run indices together (one batch) with the given policies (see
    :func:`~saddlepath.policies.as_policy`) and decisions' ``sampler`` (or ``proposal``, resolved by
    :func:`~saddlepath._closed_loop.samplers.as_sampler`); see :func:`simulate`.

    Runs in ``skip`` keep their slot in the batch but are not simulated or returned."""
    opts = engine_options(options, bridge=bridge, dtype=dtype)
    if sampler is None:
        sampler = as_sampler(resolve_proposal(proposal), game, np.asarray(x0, float), opts, seed, agent)[0]
    adaptive, period_steps, tolerance = decision_schedule(decisions, decision_period, game)
    n_given = len(run_ids)
    slots = max(n_given, pad_to or n_given)  # the batch's width, padding included
    ids = np.zeros(slots, np.uint32)
    ids[:n_given] = run_ids
    alive = np.zeros(slots, bool)
    alive[:n_given] = [r not in skip for r in run_ids]
    keep = alive[:n_given].copy()
    ctrl = BatchController(game, slots, samples, sampler, agent, adversary, opts, seed, adaptive, period_steps)
    x = np.repeat(np.asarray(x0, float)[None], slots, axis=0)
    tally = _Tally(slots, game.steps, game.n, x)
    t_start = time.perf_counter()
    x, first_step = _play(game, ctrl, x, alive, ids, tally, bar, n_given, seed, tolerance)
    tally.freeze()
    seconds = time.perf_counter() - t_start
    warm_key = (game.structure, slots, samples, agent, adversary, opts, type(sampler), adaptive, period_steps)
    compile_seconds = first_step if warm_key not in _WARM else 0.0
    _WARM.get(warm_key, lambda: True)
    return _rollouts(game, ctrl, tally, keep, np.asarray(run_ids, int), opts, samples, seed, seconds, compile_seconds,
                     dict(decisions="adaptive" if adaptive else "fixed", decision_period=period_steps * game.dt,
                          tolerance=tolerance))


def _play(game: Game, ctrl: BatchController, x, alive, ids, tally: _Tally, bar, n_given: int, seed: int,
          tolerance: float):
    """The batch's event loop: at each time, the runs there decide (where due) and take their next step."""
    dtype = np.dtype(dtype_of(ctrl.opts.dtype))
    slots, end = x.shape[0], game.steps * TICKS
    cur = np.zeros(slots, np.int64)  # each run's time in fine ticks
    first_step = None
    ids_j = jnp.asarray(ids)
    # NumPy arguments go to the compiled step directly (jnp.asarray's Python path costs more than the step)
    while alive.any():
        tick = int(cur[alive].min())
        at = alive & (cur == tick)
        due = at & (ctrl.next_tick <= tick)
        t_call = time.perf_counter()
        k, a = divmod(tick, TICKS)
        if due.any():
            res = ctrl.decide(x, tick, due, ids)
            if res is not None and a == 0:
                tally.ess[due, k] = np.asarray(res.agent_ess(ctrl.unaware))[due]
                k_hat = res.agent_pareto_k(ctrl.unaware)
                if k_hat is not None:
                    tally.pareto_k[due, k] = np.asarray(k_hat)[due]
        low = (a & -a) if a else TICKS
        h = np.minimum(np.minimum(ctrl.next_tick - tick, TICKS - a), low).astype(np.int64)
        h = np.where(at, np.maximum(h, 1), TICKS)
        keys = (np.uint32(sprandom.seed_key(seed, sprandom.Stream.CLOSED_LOOP_TRUE, k)),
                np.uint32(sprandom.seed_key(seed, sprandom.Stream.CLOSED_LOOP_BRIDGE, k)))
        rates = (ctrl.u_noise.astype(dtype), ctrl.v_noise.astype(dtype))
        out = ctrl.system.step(x.astype(dtype), at, ctrl.u.astype(dtype), ctrl.v.astype(dtype), rates, np.int32(k),
                               np.full(slots, a, np.int32), h.astype(np.int32), ids_j, keys, ctrl.params)
        host = jax.device_get(out)
        if first_step is None:
            first_step = time.perf_counter() - t_call
        if not np.all(host["finite"][at]):
            bad = int(np.nonzero(at & ~host["finite"])[0][0])
            raise FloatingPointError(f"closed loop became non-finite in run {int(ids[bad])} at "
                                     f"t={game.t0 + tick * game.dt / TICKS:g}: check the dynamics and the policies")
        cur = np.where(at, cur + h, cur)
        tally.add(host, at, cur, ctrl.risk >= tolerance)
        x = np.where(at[:, None], np.asarray(host["x"], float), x)
        alive = np.where(at, np.asarray(host["alive"]), alive) & (cur < end)
        if bar is not None:
            bar.update(int(np.sum((at & (cur % TICKS == 0))[:n_given])))
            bar.set_postfix(t=f"{game.t0 + tick * game.dt / TICKS:.2f}", alive=int(alive[:n_given].sum()))
    return x, first_step or 0.0


def _rollouts(game: Game, ctrl: BatchController, tally: _Tally, keep, run_ids, opts, samples: int, seed: int,
              seconds: float, compile_seconds: float, schedule: dict) -> Rollouts:
    """The batch's :class:`Rollouts` (the runs ``keep``): outcomes, costs and records."""
    steps = game.steps
    failed = tally.exit_tick >= 0
    end = np.where(failed, -(-tally.exit_tick // TICKS), steps)  # the grid index holding the exit state
    xf = tally.traj[np.arange(len(failed)), end]
    psi = np.asarray(jax.vmap(game.terminal_cost)(jnp.asarray(xf, dtype_of(opts.dtype))), float)
    phi = np.where(failed, float(game.eta), psi)
    agent_cost = tally.running + phi
    sl = np.nonzero(keep)[0]
    records = ctrl.sampler.records(ctrl.state) if ctrl.sampler is not None else {}
    fallbacks = records.get("fallbacks")
    replanned, plan_seconds = records.get("replanned"), records.get("plan_seconds")
    exit_time = np.where(failed, game.t0 + tally.exit_tick * (game.dt / TICKS), np.nan)
    return Rollouts(game=game.describe(), runs=int(sl.size), samples=samples, seed=seed, agent=_policy_name(ctrl.agent),
                    adversary=_policy_name(ctrl.adversary), bridge=opts.bridge, run_ids=run_ids[sl],
                    failed=failed[sl], exit_time=exit_time[sl], trajectories=tally.traj[sl],
                    agent_cost=agent_cost[sl], adversary_energy=tally.energy[sl],
                    game_cost=(agent_cost - tally.adv)[sl], ess=tally.ess[sl], seconds=seconds,
                    extra=dict(compile_seconds=compile_seconds, importance=bool(ctrl.sampler and ctrl.sampler.sampled),
                               fallbacks=fallbacks[sl].tolist() if fallbacks is not None else None,
                               decisions=schedule["decisions"], decision_period=schedule["decision_period"]),
                    agent_noise_energy=tally.u_noise[sl], adversary_noise_energy=tally.v_noise[sl],
                    replanned=None if replanned is None else replanned[sl],
                    plan_seconds=None if plan_seconds is None else plan_seconds[sl],
                    rb_failure=tally.rb[sl], leaked=tally.leaked[sl], decisions=ctrl.count[sl],
                    leak_tolerance=schedule["tolerance"], pareto_k=tally.pareto_k[sl])
