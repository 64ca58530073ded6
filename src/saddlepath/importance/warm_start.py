"""Warm starts (iterative path integral): open-loop proposals carried from decision to decision.

The zero-variance proposal is the optimally controlled process, whose noise-channel drift is
``α* = Σᵀ∇ log ξ``; its best *open-loop* approximation in the cross-entropy sense (minimise
``KL(Q* ‖ Q_α)`` over the sequence ``α``, with ``dQ*/dP = w/ξ``, for the stopped process) is

    α_j = E_P[w 1{j < τ} dw_j] / (Δ E_P[w 1{j < τ}])
        = α_j^old + Σ_i p_i 1{alive_i,j} ε_{i,j} / (√Δ Σ_i p_i 1{alive_i,j}),

``p_i`` the normalised IS weights of the samples drawn under ``α^old``.  The weighted noise sums
come from the replay kernel (:func:`~saddlepath.importance.path_moments`); with a defensive share
the weighted mean increment is ``c̄_j α_j + Σ p ε/√Δ`` (``c̄_j`` the weight share of the paths
drawn with the drift), and the update uses exactly that.  After a decision the updated sequence
is the proposal of the next decision (the alpha array is indexed by *absolute* step, so
"shifting" is advancing the decision index).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from .._engine import random as sprandom
from .._engine.options import EngineOptions, dtype_of
from .._engine.paths import tracking_width
from .._estimate.estimates import Estimates
from .._estimate.estimator import get_estimator
from ..game import Game
from ..weights import DEGENERATE_ESS, defensive_count
from .fallback import degenerate_runs, plain_fallback
from .proposals import Proposal, WarmState
from .replay import path_moments

__all__ = ["WarmStart"]


#: the defensive share of a closed loop's default warm start (``proposal="warm"``)
DEFAULT_DEFENSIVE = 0.1


class WarmStart:
    """Open-loop proposals carried from decision to decision (iterative path integral).

    Parameters
    ----------
    iterations: refinement iterations at each decision's state before the
        estimate (each one more rollout of ``refine_samples`` paths; 0 = none).
    refine_samples: paths per refinement iteration (default: the decision's ``samples``).
    step: step size ``β ∈ (0, 1]`` of the update ``α ← α + β (α_CE − α)``; ``1`` is the plain
        cross-entropy update.  In a closed loop the proposal is updated once per decision from
        one batch, and ``0.5`` (the default) averages that noise (the docs' importance-sampling
        page compares the two).  For refinement iterations at one state ``1`` converges faster.
    smooth: half-width (steps) of a moving window over which the weighted noise
        sums are pooled before normalising (0 = per step); trades noise for bias.
    replay: paths per run resampled from the weights and replayed for the update.
    min_ess: a run whose proposal ESS falls below this is degenerate: in
        :meth:`decide` its estimate is recomputed with the plain estimator and
        its sequence restarts from the plain samples.
    max_alpha: entries are clipped to ``[-max_alpha, max_alpha]`` (guards against runaway updates).
    warmup: refinement iterations at the first decision only (the proposal has nothing to
        start from there), each from ``warmup_samples`` paths with the full step ``β = 1``;
        later decisions warm-start from it.  Paths at the first decision are cheap next to a
        run's hundreds of decisions, and a proposal learnt from too few paths can lock onto the
        wrong mode (see ``docs/importance-sampling.md``).
    warmup_samples: paths per warm-up iteration (default: the decision's ``samples``).
    defensive: share ``ρ`` of every run's paths drawn from the plain law (a defensive mixture,
        see :class:`Proposal`): an open-loop sequence follows one mode of the weight and can miss
        the others; the plain share keeps sampling them, and the weights stay below ``1/ρ``.
    proposal: a :class:`~saddlepath.importance.FeedbackProposal` to start from (e.g.
        :func:`saddlepath._planning.action.tracking_proposal`): its open-loop part is every run's initial
        sequence and its state feedback stays in every decision's drift, ``α_r[j] + fb(x, t)``;
        the updates learn the per-run open-loop part on top.  (For paths drawn with the drift the
        update is the exact cross-entropy step; the defensive share's feedback term
        ``E_p[(1 − c) fb(x_j)]`` is left out, which only shapes the proposal, never the estimates.)
        A run whose decision falls back restarts from the proposal's sequence.

    Closed loop (``R`` runs)::

        warm = WarmStart(iterations=0)
        state = warm.init(game, R, samples, opts)
        for k in range(k_start, N):
            res, state = warm.decide(state, x, k, run_ids, active, key)   # Estimates, per run
            ... apply res.u, res.v; x = next states; active = still running ...

    or, by hand, with ``est = get_estimator(game, R, samples, opts, proposal=True)``::

        state = warm.refine(state, x, k, run_ids, active, key_refine)   # optional
        res = est(x, k, run_ids, active, key, warm.alpha(state))
        state = warm.update(state, x, k, run_ids, active, key)           # same key: same paths as res
        state = warm.shift(state)
    """

    def __init__(self, iterations: int = 0, refine_samples: int | None = None, step: float = 0.5, smooth: int = 5,
                 replay: int = 1024, min_ess: float = DEGENERATE_ESS, max_alpha: float = 1e3,
                 defensive: float = 0.0, warmup: int = 0, warmup_samples: int | None = None,
                 proposal: Proposal | None = None):
        if not 0 < step <= 1:
            raise ValueError(f"step must be in (0, 1], got {step}")
        if int(iterations) < 0 or int(smooth) < 0 or int(replay) < 1:
            raise ValueError("iterations and smooth must be >= 0 and replay >= 1")
        self.iterations = int(iterations)
        self.refine_samples = refine_samples
        self.step = float(step)
        self.smooth = int(smooth)
        self.replay = int(replay)
        self.min_ess = float(min_ess)
        self.max_alpha = float(max_alpha)
        defensive_count(2, defensive)  # validates the share
        self.defensive = float(defensive)
        if int(warmup) < 0 or (warmup_samples is not None and int(warmup_samples) < 2):
            raise ValueError("warmup must be >= 0 and warmup_samples >= 2")
        self.warmup = int(warmup)
        self.warmup_samples = None if warmup_samples is None else int(warmup_samples)
        if proposal is not None and not isinstance(proposal, Proposal):
            raise TypeError(f"proposal must be a saddlepath.importance.Proposal, got {type(proposal).__name__}")
        if proposal is not None and float(proposal.defensive) != self.defensive:
            raise ValueError(f"the proposal's defensive share ({proposal.defensive:g}) differs from the warm "
                             f"start's ({self.defensive:g}): pass WarmStart(defensive={proposal.defensive:g}, ...)")
        self.proposal = proposal
        self.feedback = None if proposal is None else proposal.feedback
        #: the proposal is a tracking table: the updates learn its open-loop columns, the gains stay
        self.tracking = proposal is not None and proposal.tracking

    def describe(self) -> dict:
        """The settings, for results files."""
        return dict(iterations=self.iterations, refine_samples=self.refine_samples, step=self.step,
                    smooth=self.smooth, replay=self.replay, min_ess=self.min_ess, max_alpha=self.max_alpha,
                    defensive=self.defensive, warmup=self.warmup, warmup_samples=self.warmup_samples,
                    **({} if self.proposal is None else {"proposal": self.proposal.describe()}))

    def __repr__(self) -> str:
        return "WarmStart(" + ", ".join(f"{k}={v!r}" for k, v in self.describe().items()) + ")"

    # ------------------------------------------------------------ state
    def init(self, game: Game, runs: int, samples: int = 10_000, opts: EngineOptions = EngineOptions(),
             k0: int = 0, alpha=None, unaware: bool = False) -> WarmState:
        """A fresh state for ``runs`` runs: zero proposals (the plain estimator) unless ``alpha`` is given
        (``(N, k)`` for all runs or ``(R, N, k)``, absolute-indexed)."""
        a = np.zeros((runs, game.steps, tracking_width(game) if self.tracking else game.k))
        if alpha is not None:
            a[:] = np.asarray(alpha, float)
        elif self.proposal is not None:
            a[:] = self.proposal.sequence(game, k0)
        return WarmState(game=game, runs=int(runs), samples=int(samples), opts=opts, alpha=a, k=int(k0),
                         unaware=bool(unaware))

    def alpha(self, state: WarmState) -> jax.Array:
        """The proposals for the estimator call, ``(R, N, k)`` absolute-indexed, in the engine's dtype."""
        return jnp.asarray(state.alpha, dtype_of(state.opts.dtype))

    def shift(self, state: WarmState) -> WarmState:
        """Advance to the next decision: the step just decided is in the past (its row is zeroed)."""
        a = state.alpha.copy()
        if state.k < a.shape[1]:
            a[:, : state.k + 1] = 0.0
        return dataclasses.replace(state, alpha=a, k=state.k + 1)

    # ------------------------------------------------------------ update
    def _apply(self, state: WarmState, mom: dict, k0: int, active, step: float | None = None) -> np.ndarray:
        if self.tracking:  # the open-loop columns of the tables (the first k) are what is learnt
            k = state.game.k
            a = self._apply_open_loop(dataclasses.replace(state, alpha=state.alpha[..., :k]), mom, k0, active, step)
            return np.concatenate([a, state.alpha[..., k:]], axis=-1)
        return self._apply_open_loop(state, mom, k0, active, step)

    def _apply_open_loop(self, state: WarmState, mom: dict, k0: int, active, step: float | None) -> np.ndarray:
        num, den = mom["num"].astype(float), mom["den"].astype(float)
        dc = mom["dc"].astype(float) if "dc" in mom else den
        if self.smooth:
            h = self.smooth
            c_num = np.concatenate([np.zeros_like(num[:, :1]), np.cumsum(num, axis=1)], axis=1)
            c_den = np.concatenate([np.zeros_like(den[:, :1]), np.cumsum(den, axis=1)], axis=1)
            c_dc = np.concatenate([np.zeros_like(dc[:, :1]), np.cumsum(dc, axis=1)], axis=1)
            N = num.shape[1]
            lo = np.clip(np.arange(N) - h, 0, N)
            hi = np.clip(np.arange(N) + h + 1, 0, N)
            num = c_num[:, hi] - c_num[:, lo]
            den = c_den[:, hi] - c_den[:, lo]
            dc = c_dc[:, hi] - c_dc[:, lo]
            alive_now = mom["den"] > 0  # pool only onto steps that some heavy path reached
        else:
            alive_now = den > 0
        ok = alive_now & (den > 1e-12) & np.asarray(active, bool)[:, None]
        ok[:, :k0] = False
        safe_den = np.where(ok, den, 1.0)
        inc = np.where(ok[..., None], num / safe_den[..., None], 0.0) / np.sqrt(state.game.dt)
        # the weighted mean increment is c̄ α + inc (c̄ = share of the weight on proposal-drawn paths):
        # the cross-entropy sequence minus the old one is inc − (1 − c̄) α
        lag = np.where(ok, 1.0 - dc / safe_den, 0.0)[..., None] * state.alpha
        a = state.alpha + (self.step if step is None else step) * (inc - lag)
        return np.clip(a, -self.max_alpha, self.max_alpha)

    def update(self, state: WarmState, x, k0: int, run_ids, active, key, res: Estimates | None = None,
               alpha=None, tau: float = 0.0, first: float | None = None) -> WarmState:
        """Update every run's sequence from the batch an estimator drew with ``(x, k0, run_ids, active, key,
        warm.alpha(state))`` (pass the same arguments: the paths are replayed from the counter-based noise).

        ``res`` (the estimator's output, optional) is recorded in the diagnostics; if it holds
        per-path ``logw`` and ``log_lr`` arrays ``(R, samples)`` they are used instead of rerunning
        the engine to recover the paths' weights.
        Appends to ``state.history`` a dict with ``k``, ``ess`` (IS), ``ess_plain`` (what the plain
        estimator's ESS would be, estimated from the same samples), ``u_se``/``u_se_plain`` likewise,
        ``distinct`` and ``replay_mismatch`` (see :func:`path_moments`)."""
        a_used = state.alpha if alpha is None else np.asarray(alpha, float)
        per_path = res is not None and res.logw is not None and res.log_lr is not None
        mom = path_moments(state.game, x, k0, run_ids, active, key, a_used, state.samples, state.opts, self.replay,
                           logw=res.logw if per_path else None, log_lr=res.log_lr if per_path else None,
                           defensive=self.defensive, feedback=self.feedback, tracking=self.tracking, tau=tau,
                           first=first)
        new_alpha = self._apply(dataclasses.replace(state, alpha=a_used), mom, int(k0), active)
        entry = dict(k=int(k0), ess=mom["ess"], ess_plain=mom["ess_plain"], u_se=mom["u_se"],
                     u_se_plain=mom["u_se_plain"], distinct=mom["distinct"], replay_mismatch=mom["replay_mismatch"])
        if res is not None:
            entry["ess_estimator"] = np.asarray(res.ess)
        return dataclasses.replace(state, alpha=new_alpha, k=int(k0), history=state.history + [entry])

    def refine(self, state: WarmState, x, k0: int, run_ids, active, key) -> WarmState:
        """``iterations`` updates at the same ``(x, k0)``, each from fresh paths (keys derived from ``key``).

        Records ``refine_ess`` (one array per iteration) in the next history entry's place: the
        returned state's ``history`` gains one entry with ``k``, ``refine_ess``, ``refine_ess_plain``."""
        return self._refine(state, x, k0, run_ids, active, key, self.iterations,
                            int(self.refine_samples or state.samples), None, sprandom.Stream.WARM_START_REFINE)

    def _refine(self, state, x, k0, run_ids, active, key, iterations: int, samples: int, step, stream: int):
        if not iterations:
            return state
        essl, essp = [], []
        a = state.alpha
        for it in range(iterations):
            key_it = sprandom.derive_key(int(key), stream, it)
            mom = path_moments(state.game, x, k0, run_ids, active, key_it, a, samples, state.opts, self.replay,
                               defensive=self.defensive, feedback=self.feedback, tracking=self.tracking)
            a = self._apply(dataclasses.replace(state, alpha=a), mom, int(k0), active, step)
            essl.append(mom["ess"])
            essp.append(mom["ess_plain"])
        entry = dict(k=int(k0), refine_ess=np.stack(essl), refine_ess_plain=np.stack(essp))
        return dataclasses.replace(state, alpha=a, history=state.history + [entry])

    def refine_best(self, state: WarmState, x, k0: int, run_ids, active, key, iterations: int, samples: int,
                    stream: int) -> tuple[WarmState, np.ndarray, np.ndarray]:
        """``iterations`` cross-entropy steps at one state, each from ``samples`` fresh paths, as a line
        search: a step whose sample has a lower ESS than the best iterate's is retried from the best
        one at half the step (an update learnt from a handful of paths can overshoot).  Returns the
        state holding, per run, the iterate with the highest ESS, the ESS of each iterate
        ``(iterations, R)`` and, from the same samples, what the plain estimator's ESS would be
        (``ess_plain`` of :func:`~saddlepath.importance.path_moments`)."""
        a = np.asarray(state.alpha, float)
        best, direction = a.copy(), np.zeros_like(a)
        best_ess, step, history, plain = np.full(state.runs, -np.inf), np.ones(state.runs), [], []
        for it in range(int(iterations)):
            key_it = sprandom.derive_key(int(key), stream, it)
            logw, log_lr = self._batch_weights(state, x, k0, run_ids, active, key_it, a, samples)
            mom = path_moments(state.game, x, k0, run_ids, active, key_it, a, samples, state.opts, self.replay,
                               logw=logw, log_lr=log_lr, defensive=self.defensive, feedback=self.feedback,
                               tracking=self.tracking)
            ess = np.nan_to_num(np.asarray(mom["ess"], float), nan=-np.inf)
            history.append(ess)
            plain.append(np.asarray(mom["ess_plain"], float))
            better = ess > best_ess
            full_step = self._apply(dataclasses.replace(state, alpha=a), mom, int(k0), active, 1.0) - a
            best[better], direction[better] = a[better], full_step[better]
            best_ess = np.where(better, ess, best_ess)
            step = np.where(better, 1.0, step / 2)
            a = best + step[:, None, None] * direction
        empty = np.zeros((0, state.runs))
        return (dataclasses.replace(state, alpha=best), np.stack(history) if history else empty,
                np.stack(plain) if plain else empty)

    def _batch_weights(self, state: WarmState, x, k0: int, run_ids, active, key, alpha, samples: int):
        """One run's per-path ``(logw, log_lr)`` from the estimator that ``solve``'s proposal batches use (the
        same paths as the replay kernel's own weights: one compiled program fewer), else ``(None, None)``."""
        if state.runs != 1:
            return None, None
        est = get_estimator(state.game, 1, int(samples), state.opts, proposal=True, feedback=self.feedback,
                            defensive=float(self.defensive), tracking=self.tracking, per_path=True, noise=True)
        res = est(x, k0, run_ids, active, key, jnp.asarray(alpha, dtype_of(state.opts.dtype))).host()
        return res.logw, res.log_lr

    # ------------------------------------------------------------ one decision
    def decide(self, state: WarmState, x, k0: int, run_ids, active, key, tau: float = 0.0,
               first: float | None = None) -> tuple[Estimates, WarmState]:
        """One closed-loop decision for all runs: refine (if ``iterations``), estimate with the warm-started
        proposals, fall back to the plain estimator for degenerate runs, update, shift.

        Returns ``(res, state)``: ``res`` is the estimator's per-run :class:`~saddlepath._estimate.estimates.Estimates` (as from
        :class:`~saddlepath._estimate.estimator.Estimator`) plus ``fallback (R,) bool``; ``state`` is ready for
        the decision at ``k0 + 1``."""
        game, R = state.game, state.runs
        x = jnp.asarray(np.asarray(x, float), dtype_of(state.opts.dtype))
        run_ids = jnp.asarray(run_ids, jnp.uint32)
        active_np = np.asarray(active, bool)
        active = jnp.asarray(active_np)
        if self.warmup and not state.warmed:
            state = self._refine(state, x, k0, run_ids, active, key, self.warmup,
                                 int(self.warmup_samples or state.samples), 1.0, sprandom.Stream.WARM_START_WARMUP)
            state = dataclasses.replace(state, warmed=True)
        state = self.refine(state, x, k0, run_ids, active, key)
        est = get_estimator(game, R, state.samples, state.opts, unaware=state.unaware, proposal=True,
                            feedback=self.feedback, defensive=self.defensive, tracking=self.tracking)
        res = est(x, k0, run_ids, active, key, self.alpha(state), tau=tau, first=first).host()
        bad = degenerate_runs(res, active_np, self.min_ess)
        a_used = state.alpha
        if self.feedback is not None or self.tracking:
            # with a feedback part the zero sequence is not the plain law: the plain estimator decides
            # for those runs, the update still learns from the batch drawn (consistent replay), and
            # their sequences restart from the proposal's below
            def plain(mask):
                estimator = get_estimator(game, R, state.samples, state.opts, unaware=state.unaware)
                return estimator(x, k0, run_ids, jnp.asarray(mask), key, tau=tau, first=first)
        else:
            # the zero proposal is the plain estimator (same paths, same numbers): one compiled kernel
            if bad.any():
                a_used = state.alpha.copy()
                a_used[bad] = 0.0  # ... and those runs' sequences restart from the plain paths

            def plain(mask):
                return est(x, k0, run_ids, jnp.asarray(mask), key, jnp.asarray(a_used, est.zero_alpha.dtype), tau=tau,
                           first=first)
        res = plain_fallback(res, bad, plain)._replace(fallback=bad)
        state = self.update(state, x, k0, run_ids, active, key, res=res, alpha=a_used, tau=tau, first=first)
        state.history[-1]["fallback"] = bad
        if bad.any() and (self.feedback is not None or self.tracking):
            state.alpha[bad] = self.proposal.sequence(game, k0)
        return res, self.shift(state)
