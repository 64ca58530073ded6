"""The reliability verdict of an estimate: what was checked, with its numbers, and whether it held.

An estimate rests on a batch of weighted paths, and the batch's ESS and self-normalised standard
errors are computed from the paths it has: a batch that missed the paths carrying the weight looks
well behaved (issue 28: ``P* = 0.992 ± 0.0045`` with ESS 631 where the saddle point's is 0.86).
Three checks, whose numbers :attr:`saddlepath.Solution.diagnostics` records:

(a) **tail**: the Pareto k̂ of the batch's log weights (:func:`saddlepath.weights.pareto_k`) is at
    most :func:`~saddlepath.weights.pareto_k_threshold` ``(S) = min(1 − 1/log10 S, 0.7)``, and its
    ESS at least :data:`~saddlepath.weights.DEGENERATE_ESS`.  A tail of equal weights (k̂ = −inf)
    is the best case (but one path above the rest is a "tail" of equal weights too: the ESS bound).
    And the batch saw both outcomes: where every path exits, no path that stays safe was seen,
    whose weight carries no exit cost, and ``P*_fail = 1 ± 0`` is no estimate (**outcomes**).
(b) **agreement**: independent batches agree with the estimate on log ξ, every component of u* and
    P*_fail within :data:`AGREEMENT_Z` combined standard errors.  Only a batch whose own tail
    check passes counts (a heavy-tailed batch's error bars are no evidence either way), with one
    exception: ξ is a mean of positive weights, and a batch that misses weight can only come out
    *low* (it has no paths there), so a check batch whose log ξ lies significantly *above* the
    estimate's shows weight the estimate missed, whatever its tail; one significantly below it
    missed weight itself and is set aside.  The check is only as good as the samplers'
    placement: it needs at least one batch from a *differently placed* sampler (the plain law
    against a planned proposal, or two plans), or a replicate of the same sampler where that
    sampler's weights are spread (:func:`spread`: an ESS of at least :data:`SPREAD_ESS_FRACTION` of
    its paths, where auto importance sampling would not plan either, or a flat tail carried by at
    least :data:`SPREAD_MIN_ESS` paths).  Without such a batch the estimate is not cross-checked,
    and not reliable.
(c) **error bars**: where (a) or (b) fails, each standard error is the larger of the batch's own
    and the *replicate* standard error, the root-mean-square distance from the estimate to the
    independent batches' estimates (leaving out those shown to have missed weight).  The batch's
    own error cannot see weight it missed; the spread between independently drawn, differently
    placed batches can, as soon as one of them found it: with one check batch the error bar
    reaches its estimate.

A :class:`Batch` is one batch's per-run numbers (an :class:`~saddlepath._estimate.estimates.Estimates`
row) with the sampler that drew it; :func:`pool` joins batches of one sampler into the estimate of
their union; :func:`judge` gives the :class:`Verdict`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import jax.numpy as jnp
import numpy as np
from scipy.special import logsumexp
from scipy.stats import norm

from .._cache import jitted
from ..weights import DEGENERATE_ESS, pareto_k, pareto_k_samples_needed, pareto_k_threshold
from .estimates import Estimates

__all__ = ["AGREEMENT_FAMILY", "AGREEMENT_Z", "family_z", "SPREAD_ESS_FRACTION", "SPREAD_MIN_ESS", "Batch",
           "Verdict", "host_pareto_k", "judge",
           "outcomes_check", "pool", "spread", "tail_check"]

#: the smallest difference the agreement check resolves, relative to the numbers' scale (at least 1): float32's
#: resolution, below which a difference is rounding, not disagreement
RESOLUTION = float(np.finfo(np.float32).eps)
#: two estimates agree where they differ by at most this many combined standard errors (with the
#: 3 + u-components quantities compared, about 1 % false alarms for Gaussian errors)
AGREEMENT_Z = 3.0
#: up to this many quantities compared the agreement limit is ``z_max`` itself; a game with more (u* and v* of
#: many coordinates) gets the Bonferroni limit of the same family-wise false-alarm rate (:func:`family_z`)
AGREEMENT_FAMILY = 6
#: a replicate of the same sampler cross-checks an estimate only where that sampler's ESS is at
#: least this share of its paths (:attr:`saddlepath.AutoImportance.plain_ess_fraction`'s default)
SPREAD_ESS_FRACTION = 0.5
#: ... or where its tail is flat and at least this many paths carry the weight
SPREAD_MIN_ESS = 100.0


@dataclass
class Batch:
    """One independent batch's estimate (host numbers of one run) and the sampler that drew it.

    ``sampler`` names the sampler (``"plain"``, ``"plan"``, ...): batches with one name are
    replicates of one law, and :func:`pool` joins them.  ``logw`` (optional) are the batch's
    per-path log weights, kept where batches are pooled (their union's k̂)."""

    sampler: str
    res: Estimates  #: the batch's estimates, one run (host arrays, runs on the first axis)
    samples: int
    lam: float
    logw: np.ndarray | None = None
    batches: int = 1  #: how many batches were pooled into this one
    law: Any = None  #: what drew it, to draw more: ``None`` for the plain law, else the proposal

    @classmethod
    def of(cls, sampler: str, res: Estimates, samples: int, lam: float, i: int = 0, law: Any = None) -> Batch:
        """Run ``i`` of an estimator's output (its per-path ``logw`` kept where it has them)."""
        row = res.host().take(slice(i, i + 1))
        logw = None if row.logw is None else np.asarray(row.logw[0], np.float32)
        return cls(sampler, row._replace(logw=None, log_lr=None, exited=None), int(samples), float(lam), logw,
                   law=law)

    def value(self, name: str) -> np.ndarray:
        return np.atleast_1d(np.asarray(getattr(self.res, name)[0], float))

    @property
    def log_xi(self) -> float:
        return float(self.res.log_xi[0])

    @property
    def ess(self) -> float:
        return float(self.res.ess[0])

    @property
    def pareto_k(self) -> float:
        k = self.res.pareto_k
        return float("nan") if k is None else float(k[0])

    def quantities(self) -> dict[str, tuple[float, float]]:
        """``{name: (value, standard error)}`` of what the agreement check compares: log ξ (whose
        standard error is ξ's relative one), each component of u*, and P*_fail."""
        out = {"log_xi": (self.log_xi, float(self.res.rel_se[0]))}
        for j, (u, s) in enumerate(zip(self.value("u"), self.value("u_se"))):
            out[f"u[{j}]"] = (float(u), float(s))
        out["P_fail"] = (float(self.res.p_fail[0]), float(self.res.p_fail_se[0]))
        return out


def _pooled_mean(c, values, stderr, ess):
    """A weighted mean's union: ``Σ c_j θ_j``, and its delta-method standard error over every path,
    ``√Σ c_j² (s_j² + (θ_j − θ)²/ESS_j)`` (``Σ_i p_i² (x_i − θ)²`` regrouped by batch)."""
    values, stderr = np.asarray(values, float), np.asarray(stderr, float)
    shape = (-1,) + (1,) * (values.ndim - 1)
    cw = c.reshape(shape)
    mean = np.sum(cw * values, axis=0)
    var = np.sum(cw**2 * (stderr**2 + (values - mean) ** 2 / np.asarray(ess).reshape(shape)), axis=0)
    return mean, np.sqrt(var)


def pool(batches: Sequence[Batch]) -> Batch:
    """The estimate of the union of independent batches of one sampler: what one batch of all
    their paths gives (self-normalised: each batch weighs in with its share ``c_j = N_j ξ_j/Σ N ξ``
    of the total weight), with the delta-method errors of the union and, where every batch kept
    its per-path log weights, the union's Pareto k̂."""
    if len(batches) == 1:
        return batches[0]
    if len({b.sampler for b in batches}) != 1:
        raise ValueError(f"pool joins batches of one sampler, got {sorted({b.sampler for b in batches})}")
    N = np.asarray([b.samples for b in batches], float)
    lc = np.log(N) + np.asarray([b.log_xi for b in batches])
    c = np.exp(lc - logsumexp(lc))
    ess = np.asarray([b.ess for b in batches])
    r = [b.res for b in batches]
    col = lambda name: np.stack([np.asarray(getattr(x, name)[0], float) for x in r])  # noqa: E731
    fields = {}
    for name, se in (("m", None), ("u", "u_se"), ("v", "v_se"), ("p_fail", "p_fail_se")):
        values = col(name)
        mean, err = _pooled_mean(c, values, col(se) if se else np.zeros_like(values), ess)
        fields[name] = mean[None]
        if se:
            fields[se] = err[None]
    logws = [b.logw for b in batches]
    logw = np.concatenate(logws) if all(w is not None for w in logws) else None
    if logw is not None:  # the union's k̂
        k = np.asarray([host_pareto_k(logw)])
    else:  # without every batch's weights: the largest batch k̂ (a heavy tail shows in one batch)
        k = np.asarray([max(b.pareto_k for b in batches)])
    res = r[0]._replace(
        log_xi=np.asarray([logsumexp(lc) - np.log(N.sum())]),
        rel_se=np.asarray([np.sqrt(np.sum(c**2 * col("rel_se") ** 2))]),
        ess=np.asarray([1.0 / np.sum(c**2 / ess)]),
        exit_fraction=np.asarray([np.sum(N * col("exit_fraction")) / N.sum()]),
        nonfinite=np.asarray([int(np.sum(col("nonfinite")))]), pareto_k=k, **fields)
    return Batch(batches[0].sampler, res, int(N.sum()), batches[0].lam, logw,
                 batches=sum(b.batches for b in batches), law=batches[0].law)


def host_pareto_k(logw: np.ndarray) -> float:
    """:func:`~saddlepath.weights.pareto_k` of host log weights (e.g. many batches' together), padded
    with invalid (−inf) entries to a power of two: one compilation per size class, not per size."""
    size = 1 << int(np.ceil(np.log2(max(logw.size, 32))))
    padded = np.full(size, -np.inf, np.float32)
    padded[: logw.size] = np.asarray(logw, np.float32).reshape(-1)
    return float(jitted(pareto_k)(jnp.asarray(padded)))


def tail_check(batch: Batch) -> dict:
    """Check (a): the batch's Pareto k̂ against ``min(1 − 1/log10 S, 0.7)`` (−inf, a flat tail,
    passes; NaN, fewer than 25 paths or not computed, fails), and an ESS of at least
    :data:`~saddlepath.weights.DEGENERATE_ESS` (a tail of one or two paths is flat too)."""
    k, S = batch.pareto_k, batch.samples
    threshold = float(pareto_k_threshold(S))
    ok = bool(k <= threshold) if not np.isnan(k) else False
    degenerate = not batch.ess >= DEGENERATE_ESS
    return dict(pareto_k=_num(k), threshold=threshold, ok=ok and not degenerate, samples=S, degenerate=degenerate,
                samples_needed=_num(float(pareto_k_samples_needed(k))) if np.isfinite(k) else None)


def _tail_message(tail: dict, ess: float) -> str:
    """What a failed tail check says: too few paths to fit the tail, degenerate weights, or a heavy
    tail (with the paths it would need, where any number would do)."""
    k, need = tail["pareto_k"], tail["samples_needed"]
    if k is None or (isinstance(k, float) and np.isnan(k)):
        return (f"the weights' tail cannot be judged: the Pareto k̂ needs more paths than the {tail['samples']} "
                f"of this batch (effective sample size {ess:.1f})")
    if tail["degenerate"] and k <= tail["threshold"]:
        return f"degenerate weights: an effective sample size of {ess:.1f} (a handful of paths carry all the weight)"
    text = f"heavy-tailed weights: Pareto k̂ = {_fmt(k)} is above {tail['threshold']:.2f} for {tail['samples']} paths"
    if need is not None and np.isfinite(need):
        return text + f" (a reliable estimate needs about {need:.2g} paths at this k̂)"
    return text + " (at k̂ ≥ 1 no number of paths from this sampler is enough: use a better-placed proposal)"


def outcomes_check(batch: Batch) -> dict:
    """Check (a)'s second part: some path of the batch stays safe (a batch in which every path exits
    has no estimate of the survivors' weight)."""
    share = float(batch.res.exit_fraction[0])
    return dict(exit_fraction=share, ok=bool(share < 1.0))


def spread(batch: Batch, fraction: float = SPREAD_ESS_FRACTION) -> bool:
    """Whether a batch's weights are spread: its ESS is at least ``fraction`` of its paths, or its
    largest weights are all equal (k̂ = −inf: nothing heavier than the plateau was seen) and at
    least :data:`SPREAD_MIN_ESS` paths carry them."""
    return bool(batch.ess >= fraction * batch.samples or (batch.pareto_k == -np.inf and batch.ess >= SPREAD_MIN_ESS))


def family_z(z_max: float, quantities: int) -> float:
    """The agreement limit for ``quantities`` compared at once: ``z_max`` for up to :data:`AGREEMENT_FAMILY`, and
    beyond, the limit at which the chance that any of them exceeds it by chance stays at most what it is for
    :data:`AGREEMENT_FAMILY` at ``z_max`` (Bonferroni: ``2 F Φ(−z_max) / (2 m)`` per quantity).  Without it a
    64-coordinate game compares 130 quantities at 3 standard errors and one check in three fails by chance."""
    if quantities <= AGREEMENT_FAMILY:
        return float(z_max)
    alpha = 2.0 * AGREEMENT_FAMILY * float(norm.sf(z_max))
    return max(float(z_max), float(norm.isf(alpha / (2.0 * quantities))))


def _compare(est: Batch, check: Batch, z_max: float) -> dict:
    """One check batch against the estimate: z-scores of every quantity, and what they show."""
    mine, theirs = est.quantities(), check.quantities()
    z = {}
    for name, (a, sa) in mine.items():
        b, sb = theirs[name]
        # at least float32's resolution of the numbers: a probability of 1e-18 (an exit that costs e^-40) has a
        # standard error that underflows to 0, and two such batches differ by nothing that matters
        s = max(float(np.hypot(sa, sb)), RESOLUTION * max(1.0, abs(a), abs(b)))
        z[name] = float((b - a) / s)
    tail = tail_check(check)
    usable = tail["ok"]
    limit = family_z(z_max, len(z))
    if z["log_xi"] > z_max:
        outcome = "estimate missed weight"  # the check found weight the estimate's paths did not
    elif usable and z["log_xi"] < -z_max:
        outcome, usable = "check missed weight", False  # ... and the other way round: set aside
    elif not usable:
        outcome = "not usable (heavy tail)"
    else:
        worst = max(z, key=lambda n: abs(z[n]))
        outcome = "agrees" if abs(z[worst]) <= limit else f"disagrees on {worst}"
    return dict(sampler=check.sampler, samples=check.samples, batches=check.batches, pareto_k=tail["pareto_k"],
                tail_ok=tail["ok"], ess=_num(check.ess), z=z, max_abs_z=float(max(abs(v) for v in z.values())),
                z_limit=limit,
                outcome=outcome, counts=bool(usable or outcome == "estimate missed weight"),
                estimates={name: v[0] for name, v in theirs.items()})


@dataclass
class Verdict:
    """Whether an estimate is reliable, the checks behind it (``diagnostics``, JSON-friendly), the
    failed checks' messages and the standard errors it reports (check (c))."""

    reliable: bool
    failed: list[str]
    messages: list[str]
    diagnostics: dict
    stderr: dict = field(default_factory=dict)  #: {"rel_se", "u_se", "v_se", "p_fail_se"}: the reported errors


def _replicate_stderr(est: Batch, checks: Sequence[Batch]) -> dict:
    """Check (c)'s replicate errors: the root-mean-square distance from the estimate to the check
    batches' estimates, per field (``rel_se`` is log ξ's)."""
    if not checks:
        return {}
    out = {}
    for name, se in (("log_xi", "rel_se"), ("u", "u_se"), ("v", "v_se"), ("p_fail", "p_fail_se")):
        d = np.stack([c.value(name) - est.value(name) for c in checks])
        out[se] = np.sqrt(np.mean(d**2, axis=0))
    return out


def _outweighed(batches: Sequence[Batch], z_max: float) -> list[str | None]:
    """For each batch, the name of another batch whose log ξ lies more than ``z_max`` combined
    standard errors above its own (the batch missed weight that one found), or ``None``; the first
    batch is the estimate's."""
    lx = np.asarray([b.log_xi for b in batches])
    se = np.asarray([float(b.res.rel_se[0]) for b in batches])
    out = []
    for i in range(len(batches)):
        z = (lx - lx[i]) / np.maximum(np.hypot(se, se[i]), 1e-300)
        z[i] = -np.inf
        j = int(np.argmax(z))
        out.append(("the estimate's batch" if j == 0 else f"the {batches[j].sampler} batch") if z[j] > z_max else None)
    return out


def judge(est: Batch, checks: Sequence[Batch], *, z_max: float = AGREEMENT_Z,
          spread_fraction: float = SPREAD_ESS_FRACTION) -> Verdict:
    """The verdict on ``est`` (checks (a)–(c) of the module notes) given independent ``checks``
    (batches of other samplers, or replicates of its own; none drawn with its paths).  A check batch
    that any other batch shows to have missed weight (its log ξ significantly lower) is set aside."""
    tail = tail_check(est)
    rows = [_compare(est, c, z_max) for c in checks]
    outweighed = _outweighed([est, *checks], z_max)[1:]
    for row, c, by in zip(rows, checks, outweighed):
        same = c.sampler == est.sampler
        row["same_sampler"] = same
        if by is not None and row["outcome"] != "estimate missed weight":
            row["counts"], row["outcome"] = False, f"check missed weight ({by} found more)"
        elif same and row["outcome"] == "agrees" and not spread(c, spread_fraction):
            row["counts"], row["outcome"] = False, "agrees (a replicate of concentrated weights: no cross-check)"
    counted = [r for r in rows if r["counts"]]
    failed, messages = [], []
    outcomes = outcomes_check(est)
    if not outcomes["ok"]:
        failed.append("outcomes")
        messages.append(f"every one of the {est.samples} paths exits: no path that stays safe was seen, so the "
                        "weight of those (which carry no exit cost) is unknown and P*_fail = 1 has no error bar")
    if not tail["ok"]:
        failed.append("tail")
        messages.append(_tail_message(tail, est.ess))
    bad = [r for r in counted if r["outcome"] != "agrees"]
    if bad:
        failed.append("agreement")
        messages += [_disagreement(r) for r in bad]
    elif not counted:
        failed.append("agreement")
        messages.append(_unchecked(rows))
    reliable = not failed
    own = {se: np.asarray(getattr(est.res, se)[0], float) for se in ("rel_se", "u_se", "v_se", "p_fail_se")}
    # check (c): the spread to the batches not shown to have missed weight (those are off by what they missed)
    replicate = _replicate_stderr(est, [c for c, by, r in zip(checks, outweighed, rows)
                                        if by is None or r["outcome"] == "estimate missed weight"])
    reported = dict(own) if reliable or not replicate else {k: np.maximum(own[k], replicate[k]) for k in own}
    diagnostics = dict(reliable=reliable, failed=list(failed), sampler=est.sampler, samples=est.samples,
                       batches=est.batches, ess=_num(est.ess), tail=tail, outcomes=outcomes,
                       agreement=dict(z_max=z_max, checks=rows, counted=len(counted)),
                       stderr="self-normalised" if reliable or not replicate else "replicate",
                       batch_stderr={k: _list(v) for k, v in own.items()},
                       replicate_stderr={k: _list(v) for k, v in replicate.items()})
    return Verdict(reliable, failed, messages, diagnostics, reported)


def _unchecked(rows: list[dict]) -> str:
    """The message of an estimate that no check batch could cross-check, with why each could not."""
    why = "; ".join(f"{r['sampler']}: {r['outcome']}" for r in rows) or "no check batch"
    return ("not cross-checked: no independent batch from a differently placed sampler (or a replicate of spread "
            f"weights) with a reliable tail is left to compare with ({why})")


def _disagreement(row: dict) -> str:
    name = {"log_xi": "log ξ", "P_fail": "P*_fail"}
    if row["outcome"] == "estimate missed weight":
        return (f"missed weight: a {row['sampler']} batch ({row['samples']} paths) finds log ξ higher by "
                f"{row['z']['log_xi']:.1f} standard errors, so this batch's paths miss part of the weight")
    worst = max(row["z"], key=lambda n: abs(row["z"][n]))
    return (f"disagreement: a {row['sampler']} batch ({row['samples']} paths) differs on {name.get(worst, worst)} by "
            f"{abs(row['z'][worst]):.1f} combined standard errors")


def _num(v) -> float | None:
    v = float(v)
    return None if np.isnan(v) else v


def _fmt(v) -> str:
    return "nan" if v is None else f"{v:.2f}"


def _list(v):
    return np.asarray(v, float).tolist()
