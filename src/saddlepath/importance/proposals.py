"""Importance-sampling proposals: noise-channel drifts the sample paths are drawn with.

A proposal adds a drift ``α`` *in the noise channel* to the sampled paths,

    dx = f dt + Σ (α dt + dw),        α = α_open[j] (+ α_fb(x, t)),

and the engine reweights each path by the Girsanov likelihood ratio of the uncontrolled law
``P`` with respect to the proposal ``Q``; per Euler step, with ``ε ~ N(0, I)`` the proposal's
normals, ``log dP/dQ = −αᵀε √Δ − ½ ‖α‖² Δ``, summed over the steps a path takes before it stops.
The first-step term of the u*, v* estimates gains the proposal's own first-step drift
(:func:`saddlepath.weights.first_step_drift`).

* :class:`OpenLoop` — a time-indexed sequence ``α[j]``;
* :class:`FeedbackProposal` — a state feedback ``α(x, t)`` (plus an optional open-loop part);
* :class:`TrackingProposal` — tabulated affine feedback ``ᾱ_j + K_j (x̄_j − x)``, data to the engine;
* :class:`WarmState` — the per-run sequences a :class:`~saddlepath.importance.WarmStart` carries.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar

import jax.numpy as jnp
import numpy as np

from .._engine.options import EngineOptions
from .._engine.paths import tracking_drift, tracking_width
from .._estimate.time_step import refined_rows
from ..game import Game
from ..weights import DEGENERATE_ESS

__all__ = ["Proposal", "OpenLoop", "FeedbackProposal", "TrackingProposal", "RefinedProposal", "pack_tracking",
           "as_proposal", "check_feedback", "WarmState"]


class Proposal(abc.ABC):
    """Base class of importance-sampling proposals (noise-channel drifts ``α``).

    Attributes common to all proposals:

    min_ess: below this effective sample size the proposal counts as
        degenerate (default :data:`saddlepath.weights.DEGENERATE_ESS`).
    fallback: on degeneracy, recompute with the plain estimator (default) and
        say so in ``Solution.warnings``; ``False`` returns the IS estimate with a warning.
    defensive: share ``ρ`` of the paths drawn from the plain law (a defensive
        mixture, weighted by ``dP/dQ_mix = 1/(ρ + (1−ρ) dQ_α/dP)``): the weights stay
        below ``1/ρ``, so modes the proposal misses are still sampled and the variance
        is at most ``1/ρ`` times the plain estimator's (default 0: the proposal alone).

    A subclass gives :meth:`sequence` and, for a state feedback, ``feedback``.
    """

    min_ess: float = DEGENERATE_ESS
    fallback: bool = True
    defensive: float = 0.0

    #: state feedback ``α_fb(x, t) -> (noise_dim,)`` or None
    feedback: Callable | None = None
    #: whether :meth:`sequence` is a tracking table (:class:`TrackingProposal`) rather than ``(N, k)`` drifts
    tracking: ClassVar[bool] = False

    #: the name :meth:`describe` records (default: the class name)
    record_name: ClassVar[str | None] = None

    @abc.abstractmethod
    def sequence(self, game: Game, k0: int) -> np.ndarray:
        """The open-loop part as an absolute-indexed ``(N, noise_dim)`` array (rows ``< k0`` unused)."""

    def describe(self) -> dict:
        """The settings, for results files (arrays and callables are named, not written)."""
        return dict(proposal=self.record_name or type(self).__name__, defensive=float(self.defensive),
                    min_ess=float(self.min_ess), fallback=bool(self.fallback), label=str(getattr(self, "label", "")))


def _resolve_sequence(alpha, start: int | None, game: Game, k0: int) -> np.ndarray:
    N, noise_dim = game.steps, game.k
    a = np.asarray(alpha, dtype=float)
    if a.ndim == 1:
        if a.shape != (noise_dim,):
            raise ValueError(f"a constant proposal must have shape (k,) = ({noise_dim},), got {a.shape}")
        a = np.broadcast_to(a, (N, noise_dim))
        start = 0
    if a.ndim != 2 or a.shape[1] != noise_dim:
        raise ValueError(f"an open-loop proposal must have shape (rows, k) with k={noise_dim} (noise dimension), "
                         f"got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("the proposal alpha has non-finite entries")
    rows = a.shape[0]
    if start is None:
        if rows == N:
            start = 0
        elif rows == N - k0:
            start = k0
        else:
            raise ValueError(
                f"open-loop proposal has {rows} rows: expected N={N} (absolute steps 0..N-1) or the remaining "
                f"horizon N-k0={N - k0} (steps k0..N-1) at k0={k0}; pass start= to say which step row 0 is")
    start = int(start)
    if start > k0 or start + rows < N:
        raise ValueError(f"open-loop proposal covers steps {start}..{start + rows - 1} but the estimate at k0={k0} "
                         f"needs steps {k0}..{N - 1}")
    out = np.zeros((N, noise_dim))
    lo = k0 - start
    out[k0:] = a[lo:lo + N - k0]
    return out


@dataclass(frozen=True, eq=False)
class OpenLoop(Proposal):
    """Open-loop proposal: the drift ``α[j]`` on the Euler step from ``t0 + jΔ`` to ``t0 + (j+1)Δ``.

    ``alpha`` is one of

    * ``(N, k)``: absolute step indices ``0 … N−1`` (``N = game.steps``, ``k`` the noise
      dimension); rows before the decision's step are ignored;
    * ``(N − k0, k)``: the remaining horizon of a decision at step ``k0``, row 0
      being step ``k0`` (recognised by its length; use ``start`` when ambiguous);
    * ``(k,)``: a constant drift.

    ``start`` (optional) fixes the absolute step of row 0.  ``α`` is in units of
    the noise channel: the sampled process is ``dx = f dt + Σ(α dt + dw)``.
    """

    alpha: Any
    start: int | None = None
    min_ess: float = DEGENERATE_ESS
    fallback: bool = True
    defensive: float = 0.0

    def sequence(self, game: Game, k0: int) -> np.ndarray:
        return _resolve_sequence(self.alpha, self.start, game, k0)


@dataclass(frozen=True, eq=False)
class FeedbackProposal(Proposal):
    """State-feedback proposal ``α(x, t) = fn(x, t) (+ alpha[j])``.

    ``fn`` is written for **one** state ``x`` of shape ``(n,)`` with
    ``jax.numpy`` and returns shape ``(k,)`` (the noise dimension).  The compiled estimator is
    cached per ``fn`` object, so keep one :class:`FeedbackProposal` (or one ``fn``) and reuse it.
    ``alpha`` is an optional open-loop part indexed as in :class:`OpenLoop`.
    (Not to be confused with the *policy* :class:`saddlepath.policies.Feedback`, a control law.)
    """

    #: the name results files record (stored experiments compare it when they resume)
    record_name: ClassVar[str | None] = "Feedback"

    fn: Callable
    alpha: Any = None
    start: int | None = None
    min_ess: float = DEGENERATE_ESS
    fallback: bool = True
    defensive: float = 0.0
    label: str = ""  #: a description for results files (the callable itself is not written)

    @property
    def feedback(self) -> Callable:  # type: ignore[override]
        return self.fn

    def sequence(self, game: Game, k0: int) -> np.ndarray:
        if self.alpha is None:
            return np.zeros((game.steps, game.k))
        return _resolve_sequence(self.alpha, self.start, game, k0)


def pack_tracking(alpha, gains, nominal) -> np.ndarray:
    """Tracking tables as the engine reads them, ``[alpha | gains (row-major) | nominal]`` on the last
    axis: ``alpha (..., N, k)``, ``gains (..., N, k, n)``, ``nominal (..., N, n)``."""
    gains = np.asarray(gains)
    return np.concatenate([alpha, gains.reshape(gains.shape[:-2] + (-1,)), nominal], axis=-1)


@dataclass(frozen=True, eq=False)
class TrackingProposal(Proposal):
    """Tabulated affine feedback ``α(x, t_j) = alpha[j] + gains[j] (nominal[j] − x)``: an open-loop
    drift plus linear tracking of a nominal path (what :func:`saddlepath._planning.action.tracking_proposal`
    builds from the minimum-action path and its LQR gains).

    ``alpha (N, k)``, ``gains (N, k, n)`` and ``nominal (N, n)`` are indexed by absolute step.
    The engine evaluates the law from these tables (:func:`saddlepath._engine.paths.tracking_drift`), so
    every tracking proposal of a game shares one compiled estimator, and a closed loop can give
    each run its own plan and re-plan it without compiling anything."""

    #: the name results files record (as :class:`FeedbackProposal`'s: stored experiments compare it)
    record_name: ClassVar[str | None] = "Feedback"
    tracking: ClassVar[bool] = True

    alpha: Any
    gains: Any
    nominal: Any
    min_ess: float = DEGENERATE_ESS
    fallback: bool = True
    defensive: float = 0.0
    label: str = ""  #: a description for results files

    def __post_init__(self):
        a, K, xb = (np.asarray(v, float) for v in (self.alpha, self.gains, self.nominal))
        if a.ndim != 2 or K.shape != a.shape + (xb.shape[-1],) or xb.shape != (a.shape[0], K.shape[-1]):
            raise ValueError(f"a tracking proposal needs alpha (N, k), gains (N, k, n) and nominal (N, n); got "
                             f"{a.shape}, {K.shape}, {xb.shape}")
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(K)) and np.all(np.isfinite(xb))):
            raise ValueError("the tracking proposal's tables have non-finite entries")
        for name, v in (("alpha", a), ("gains", K), ("nominal", xb)):
            object.__setattr__(self, name, v)

    def sequence(self, game: Game, k0: int) -> np.ndarray:
        """The packed tracking table ``(N, tracking_width(game))``: ``[alpha | gains | nominal]`` per step."""
        N, k, n = game.steps, game.k, game.n
        if self.alpha.shape != (N, k) or self.gains.shape != (N, k, n):
            raise ValueError(f"the tracking proposal's tables are for {self.alpha.shape[0]} steps, "
                             f"{self.alpha.shape[1]} noise and {self.gains.shape[2]} state dimensions; the game "
                             f"has N={N}, k={k}, n={n}")
        table = pack_tracking(self.alpha, self.gains, self.nominal)
        assert table.shape[1] == tracking_width(game)
        return table

    def drift(self, x, t_index: int) -> np.ndarray:
        """The drift at state ``x (n,)`` on step ``t_index`` (for inspection; the engine computes its own)."""
        row = np.concatenate([self.alpha[t_index], self.gains[t_index].reshape(-1), self.nominal[t_index]])
        x = np.asarray(x, float)
        return np.asarray(tracking_drift(row[:, None], x[:, None], self.alpha.shape[1], x.shape[0]))[:, 0]


@dataclass(frozen=True, eq=False)
class RefinedProposal(Proposal):
    """A proposal of a game at ``Δ`` used on the grid of ``Δ/2`` (the time-step check,
    :mod:`saddlepath._estimate.time_step`): each half-step reads the table row of the whole step it halves,
    and a state feedback is evaluated as it is (the sampled law is a proposal like any other: the weights
    stay exact)."""

    base: Proposal
    coarse: Game  #: the game at ``Δ`` whose tables ``base`` holds
    k0: int  #: the whole step the paths start at (on the coarse grid)

    def __post_init__(self):
        for name in ("min_ess", "fallback", "defensive"):
            object.__setattr__(self, name, getattr(self.base, name))

    @property
    def feedback(self):  # type: ignore[override]
        return self.base.feedback

    @property
    def tracking(self) -> bool:  # type: ignore[override]
        return self.base.tracking

    def sequence(self, game: Game, k0: int) -> np.ndarray:
        return np.asarray(self.base.sequence(self.coarse, self.k0))[refined_rows(self.k0, k0, game.steps)]


@dataclass
class WarmState:
    """State of a :class:`~saddlepath.importance.WarmStart`: one open-loop proposal per closed-loop run.

    ``alpha`` has shape ``(R, N, k)`` and is indexed by *absolute* step
    (``alpha[r, j]`` acts on the step from ``t0 + jΔ``), the layout an
    :class:`~saddlepath._estimate.estimator.Estimator` built with ``proposal=True`` takes.
    ``k`` is the next decision's step index.  ``history`` holds one diagnostics
    dict per update (see :meth:`WarmStart.update`)."""

    game: Game
    runs: int
    samples: int
    opts: EngineOptions
    alpha: np.ndarray
    k: int = 0
    unaware: bool = False
    history: list = field(default_factory=list)
    warmed: bool = False  #: the warm-up refinement (``WarmStart.warmup``) has run

    def proposal(self, run: int = 0, **kw) -> OpenLoop:
        """Run ``run``'s sequence as an :class:`OpenLoop` (absolute-indexed) for :func:`saddlepath.solve`."""
        return OpenLoop(np.array(self.alpha[run]), start=0, **kw)


def as_proposal(obj) -> Proposal:
    """A :class:`Proposal` from a proposal, an array (open loop), a callable (feedback) or a :class:`WarmState`."""
    if isinstance(obj, Proposal):
        return obj
    if isinstance(obj, WarmState):
        return obj.proposal(0)
    if callable(obj):
        return FeedbackProposal(obj)
    return OpenLoop(obj)


def check_feedback(game: Game, fn: Callable, x: np.ndarray, t: float) -> None:
    """Evaluate a feedback proposal once at ``(x, t)``: a clear error for a wrong shape or a non-finite value."""
    try:
        out = np.asarray(fn(jnp.asarray(x, jnp.float32), jnp.float32(t)))
    except Exception as e:  # noqa: BLE001 - re-raised with context
        raise ValueError(f"evaluating the feedback proposal at x={x.tolist()}, t={t} failed: {e}") from e
    if out.shape != (game.k,):
        raise ValueError(f"the feedback proposal must return shape (k,) = ({game.k},), got {out.shape}")
    if not np.all(np.isfinite(out)):
        raise ValueError(f"the feedback proposal is not finite at x={x.tolist()}, t={t}")
