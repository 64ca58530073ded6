"""Risk as an output: the saddle point's failure probability as a function of ``η``, and the ``η``
that meets a target failure probability.

Under the saddle point the closed loop's path law is the uncontrolled law reweighted by ``w/ξ``,
so ``P*_fail = Σ w e / Σ w`` (``e`` the exit flags).  ``η`` enters each path's weight only as
``exp(−η e/λ)`` and ``λ`` does not depend on ``η``, so one batch of weighted paths gives
``P*_fail(η)`` for every ``η``:

    log w_i(η) = log w_i(η₀) − (η − η₀) e_i / λ,      dP*_fail/dη = −Var_w(e) / λ ≤ 0.

:func:`calibrate_eta` finds the root of ``P*_fail(η) = target`` on one batch (exact, by Brent's
method on this monotone function) and confirms it with one fresh solve at that ``η``.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import brentq
from scipy.special import logsumexp

from ._api import solve
from ._checks import check_count
from ._deprecations import legacy
from ._engine import random as sprandom
from ._engine.options import EngineOptions
from ._estimate.inputs import solve_inputs
from ._estimate.plain import plain_batch
from ._estimate.solution import Solution
from ._estimate.verdict import AGREEMENT_Z, host_pareto_k
from ._planning.auto import auto_proposal
from ._planning.choice import parse_proposal
from .game import Game
from .importance.solve import proposal_batch
from .weights import DEGENERATE_ESS, pareto_k_threshold

__all__ = ["Calibration", "EtaCurve", "calibrate_eta", "check_root", "failure_curve"]

#: noise stream of the calibration batch (the confirming solve uses solve's own stream: fresh paths)
CALIBRATION_STREAM = sprandom.Stream.CALIBRATION


@dataclass(frozen=True)
class EtaCurve:
    """``P*_fail`` against ``η`` from one batch of weighted paths (a pure reweighting).

    ``logw`` are the per-path log weights at ``eta0`` (valid, finite paths only), ``exited`` their
    exit flags."""

    logw: np.ndarray
    exited: np.ndarray
    eta0: float
    lam: float

    def log_weights(self, eta: float) -> np.ndarray:
        return self.logw - (float(eta) - self.eta0) * self.exited / self.lam

    def at(self, eta: float) -> tuple[float, float, float]:
        """``(P*_fail, its delta-method standard error, ESS)`` at ``η`` from this batch."""
        lw = self.log_weights(eta)
        p = np.exp(lw - logsumexp(lw))
        prob = float(np.sum(p * self.exited))
        se = float(np.sqrt(np.sum(p * p * (self.exited - prob) ** 2)))
        return prob, se, float(min(1.0 / np.sum(p * p), p.size))  # rounding never lifts the ESS above the paths

    @property
    def limit_at_zero(self) -> float:
        """``P*_fail`` as ``η → 0⁺``: the largest failure probability any ``η > 0`` gives."""
        return self.at(0.0)[0]

    @property
    def survivors(self) -> int:
        """Paths of the batch that stay safe until ``T``: as ``η → ∞`` the weight moves onto them."""
        return int(np.sum(self.exited == 0))


@legacy(positional=("samples", "seed"), renamed=dict(options="engine"))
def failure_curve(game: Game, x, t: float | None = None, *, samples: int = 100_000, seed: int = 0, proposal="auto",
                  engine: EngineOptions | None = None) -> EtaCurve:
    """The batch of weighted paths from ``(x, t)`` that :func:`calibrate_eta` reweights in ``η``.

    ``proposal`` as in :func:`saddlepath.solve` (:func:`saddlepath._planning.choice.parse_proposal`):
    ``"auto"`` (the default) plans where plain weights are concentrated and draws the calibration batch
    under what it chose; a proposal's likelihood ratio is part of every path's weight."""
    x, k0, opts, _ = solve_inputs(game, x, t, samples, seed, engine)  # solve's checks; the key is our own
    key = sprandom.seed_key(seed, CALIBRATION_STREAM)
    law = _calibration_law(game, x, k0, opts, seed, proposal)
    if law is None:
        res, _ = plain_batch(game, x, k0, int(samples), opts, key)
    else:
        res, _ = proposal_batch(game, x, k0, int(samples), opts, key, law)
    if int(res.nonfinite[0]):
        raise FloatingPointError(f"the dynamics produced non-finite values on {int(res.nonfinite[0])} of "
                                 f"{samples} sample paths from x={x.tolist()}: check f, Sigma, V and psi")
    logw = np.asarray(res.logw[0], np.float64)
    ok = np.isfinite(logw)
    return EtaCurve(logw=logw[ok], exited=np.asarray(res.exited[0], np.float64)[ok], eta0=float(game.eta),
                    lam=float(game.lam))


def _calibration_law(game: Game, x, k0: int, opts: EngineOptions, seed: int, proposal):
    """The proposal the calibration batch is drawn under (``None``: plain): the one given, or auto's choice."""
    choice = parse_proposal(proposal, "failure_curve")
    if choice.kind in ("warm", "sampler"):
        raise TypeError(f"failure_curve: proposal={proposal!r} learns from decision to decision; give 'auto', None "
                        "or a fixed proposal")
    if choice.kind == "auto":
        return auto_proposal(game, x, k0, opts=opts, seed=seed, settings=choice.value).proposal
    return choice.value


@dataclass
class Calibration:
    """The ``η`` whose saddle point fails with the target probability, and how well that holds."""

    eta: float  #: the calibrated η (root of P*_fail(η) = target on the calibration batch)
    target: float
    failure_probability: float  #: P*_fail at ``eta``, re-estimated from fresh paths (the confirming solve)
    failure_probability_stderr: float
    predicted: float  #: P*_fail at ``eta`` on the calibration batch (equal to ``target`` up to the root's tolerance)
    predicted_stderr: float
    #: the calibration batch's curve: ``eta``, ``failure_probability``, ``stderr``, ``ess`` on a grid of η
    curve: dict
    reachable: tuple[float, float]  #: the P*_fail range that η > 0 reaches on this batch: (0, P*_fail(0⁺))
    solution: Solution  #: the confirming solve at ``eta``
    game: Game  #: the game at ``eta`` (``game.replace(eta=eta)``)
    samples: int
    seed: int
    lam: float
    seconds: float = float("nan")
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return dict(eta=self.eta, target=self.target, failure_probability=self.failure_probability,
                    failure_probability_stderr=self.failure_probability_stderr, predicted=self.predicted,
                    predicted_stderr=self.predicted_stderr, reachable=list(self.reachable), curve=self.curve,
                    samples=self.samples, seed=self.seed, lam=self.lam, seconds=self.seconds,
                    warnings=list(self.warnings), solution=self.solution.to_dict(), game=self.game.describe())

    def __str__(self) -> str:
        return (f"η = {self.eta:.6g} for target P*_fail = {self.target:g}  (λ={self.lam:.4g}, {self.samples} samples)\n"
                f"  calibration batch: P*_fail(η) = {self.predicted:.4f} ± {self.predicted_stderr:.2g}\n"
                f"  fresh paths:       P*_fail(η) = {self.failure_probability:.4f} ± "
                f"{self.failure_probability_stderr:.2g}\n"
                f"  reachable on this batch: (0, {self.reachable[1]:.4f})"
                + "".join(f"\n  warning: {w}" for w in self.warnings))


def _check_target(target) -> float:
    try:
        target = float(target)
    except (TypeError, ValueError):
        raise ValueError(f"target must be a probability in (0, 1), got {target!r}") from None
    if not (0.0 < target < 1.0):
        raise ValueError(f"target must be a probability in (0, 1), got {target}")
    return target


def _bracket(curve: EtaCurve, target: float) -> float:
    """An η at which the batch's P*_fail is below ``target`` (doubling from λ)."""
    hi = max(curve.lam, curve.eta0, 1e-12)
    for _ in range(200):
        if curve.at(hi)[0] < target:
            return hi
        hi *= 2.0
    raise ValueError(f"no η up to {hi:.3g} brings P*_fail below {target} on this batch")


def _grid(curve: EtaCurve, eta: float, points: int = 61) -> dict:
    etas = np.linspace(0.0, max(3.0 * eta, 2.0 * curve.eta0, 1e-6), points)
    rows = [curve.at(e) for e in etas]
    return dict(eta=etas.tolist(), failure_probability=[r[0] for r in rows], stderr=[r[1] for r in rows],
                ess=[r[2] for r in rows])


def check_root(curve: EtaCurve, eta: float, target: float, sol: Solution, z_max: float = AGREEMENT_Z) -> None:
    """Refuse (``ValueError``, saying why) a calibrated ``η`` whose failure probability is not reliably
    known: the calibration batch's weights at ``η`` are heavy-tailed (Pareto k̂ above
    :func:`~saddlepath.weights.pareto_k_threshold`), the confirming solve's verdict fails (its time-step check
    only where it flags ``P*_fail``), or the batch's
    ``P*_fail(η)`` and the fresh solve's disagree by more than ``z_max`` combined standard errors."""
    lw = curve.log_weights(eta)
    k = host_pareto_k(lw)
    threshold = float(pareto_k_threshold(lw.size))
    where = f"the root η = {eta:.6g} for target {target}"
    if not k <= threshold:
        raise ValueError(f"{where} is unreliable: the calibration batch's weights at η are heavy-tailed (Pareto k̂ = "
                         f"{k:.2f} above {threshold:.2f} for {lw.size} paths); use more samples or a proposal")
    failed = [f for f in sol.diagnostics.get("failed", []) if f != "time_step"]
    step = sol.diagnostics.get("time_step", {})
    p_step = [m for m in step.get("messages", []) if m.startswith("P*_fail")]
    if failed or p_step:  # the time step's error in u* or v* alone does not touch the root
        raise ValueError(f"{where} is unreliable: the confirming solve at η fails its verdict ("
                         + "; ".join([w.removeprefix("unreliable estimate: ") for w in sol.warnings
                                      if w.startswith("unreliable estimate")] + p_step)
                         + "); use more samples or a proposal")
    pred, pred_se, _ = curve.at(eta)
    z = (sol.failure_probability - pred) / np.hypot(pred_se, sol.failure_probability_stderr)
    if not abs(z) <= z_max:
        raise ValueError(f"{where} is unreliable: the calibration batch's P*_fail(η) = {pred:.4g} ± {pred_se:.2g} and "
                         f"fresh paths' {sol.failure_probability:.4g} ± {sol.failure_probability_stderr:.2g} differ by "
                         f"{abs(z):.1f} combined standard errors (one of the batches misses weight); use more samples "
                         "or a proposal")


@legacy(positional=("samples", "seed"), renamed=dict(options="engine"))
def calibrate_eta(game: Game, x, target: float, t: float | None = None, *, samples: int = 100_000, seed: int = 0,
                  proposal="auto", engine: EngineOptions | None = None, min_ess: float = DEGENERATE_ESS,
                  confirm_samples: int | None = None) -> Calibration:
    """The exit cost ``η`` whose saddle point leaves the safe set with probability ``target``.

    One batch of ``samples`` weighted paths from ``(x, t)`` gives ``P*_fail(η)`` for every ``η``
    (see the module docstring); the root of ``P*_fail(η) = target`` is found on it exactly, then
    ``P*_fail`` and the saddle point at that ``η`` are re-estimated by one :func:`saddlepath.solve`
    from fresh paths (``confirm_samples``, default ``samples``).  ``samples`` defaults to 10⁵ (10× ``solve``'s):
    a root of ``P*_fail(η)`` rests on the paths that stay safe.  ``proposal`` and ``engine`` are those of
    :func:`saddlepath.solve`.

    Raises ``ValueError`` for a target outside ``(0, 1)``, a target at or above ``P*_fail(0⁺)``
    (no ``η > 0`` fails that often), a root the batch cannot resolve (effective sample size
    below ``min_ess``, or a standard error above half the target: too few surviving paths carry
    the weight; use more samples or a proposal), or an unreliable root (:func:`check_root`: the
    batch's weights at the root are heavy-tailed, the confirming solve's verdict fails, or the two
    disagree on ``P*_fail``); the message says which.
    """
    target = _check_target(target)
    samples = check_count("samples", samples, minimum=2)
    seed = sprandom.check_seed(seed)
    if confirm_samples is not None:
        confirm_samples = check_count("confirm_samples", confirm_samples, minimum=2)
    t_start = time.perf_counter()
    curve = failure_curve(game, x, t, samples=samples, seed=seed, proposal=proposal, engine=engine)
    p0 = curve.limit_at_zero
    if curve.survivors == 0:
        raise ValueError(f"all {len(curve.logw)} paths of the batch exit before T: P*_fail is 1 for every η on it, "
                         "no target below 1 is reachable (use more samples)")
    if target >= p0:
        raise ValueError(f"target {target} is not reachable: P*_fail is at most {p0:.4g} (its limit as η → 0), "
                         f"so η > 0 reaches targets in (0, {p0:.4g})")
    hi = _bracket(curve, target)
    eta = float(brentq(lambda e: curve.at(e)[0] - target, 0.0, hi, xtol=1e-12 * max(hi, 1.0), rtol=1e-12,
                       maxiter=500))
    pred, pred_se, ess = curve.at(eta)
    if ess < min_ess or pred_se > 0.5 * target:
        ok = [p for p, s, e in zip(*(_grid(curve, eta, 201)[k] for k in ("failure_probability", "stderr", "ess")))
              if e >= min_ess and s <= 0.5 * p]
        resolved = f"[{min(ok):.4g}, {max(ok):.4g}]" if ok else "none"
        raise ValueError(f"target {target} cannot be resolved by this batch: at η = {eta:.4g} the effective sample "
                         f"size is {ess:.1f} and the standard error {pred_se:.2g} (too few surviving paths carry the "
                         f"weight); targets this batch resolves: {resolved}; use more samples or a proposal")
    game_eta = game.replace(eta=eta)
    with warnings.catch_warnings():  # an unreliable confirmation is refused below, with the verdict's reasons
        warnings.filterwarnings("ignore", message="saddlepath.solve: unreliable estimate", category=RuntimeWarning)
        sol = solve(game_eta, x, t, samples=int(confirm_samples or samples), seed=seed, engine=engine,
                    proposal=proposal)
    check_root(curve, eta, target, sol)
    cal = Calibration(eta=eta, target=target, failure_probability=sol.failure_probability,
                      failure_probability_stderr=sol.failure_probability_stderr, predicted=pred, predicted_stderr=pred_se,
                      curve=_grid(curve, eta), reachable=(0.0, p0), solution=sol, game=game_eta, samples=int(samples),
                      seed=int(seed), lam=curve.lam, warnings=list(sol.warnings))
    cal.seconds = time.perf_counter() - t_start
    return cal
