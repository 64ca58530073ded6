"""The reliability verdict (issue 28): ``Solution.reliable``, ``Solution.diagnostics``, the warning,
``str()`` marking, the CLI's ``--json``, ``calibrate_eta`` refusing, ``samples="auto"``.

References are exact: the drifted half-line (Brownian motion with constant drift towards a wall,
where the engine's Brownian-bridge exit test is exact and ``P*_fail = q p₀/(q p₀ + 1 − p₀)`` with
``p₀`` the first-passage probability in closed form), the pooling algebra (two batches against one
batch of the same paths), and the PDE for pursuit–evasion.  Tolerances come from the estimator's
own standard errors."""

from __future__ import annotations

import json
import types
import warnings

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import logsumexp
from scipy.stats import norm

import saddlepath as sp
from conftest import PURSUIT_X0
from saddlepath._engine.options import EngineOptions
from saddlepath._estimate.estimates import Estimates
from saddlepath._estimate.estimator import get_estimator
from saddlepath._estimate.verdict import AGREEMENT_FAMILY, AGREEMENT_Z, Batch, family_z, judge, pool
from saddlepath.cli import main
from saddlepath.experiments.pde_validation import saddle_failure_pair
from saddlepath.risk import EtaCurve, check_root
from saddlepath.sets import HalfSpace
from saddlepath.weights import pareto_k

SIGMA, WALL, MU, GAMMA2 = 0.5, 0.6, 2.5, 4.0


def drifted(eta: float) -> sp.Game:
    """dx = μ dt + σ dw from 0 towards the wall at 0.6 over τ = 1 (μ = 2.5: 2.6·10⁻⁵ of the paths stay safe)."""
    return sp.Game(safe_set=HalfSpace([1.0], WALL), G_u=[[1.0]], G_v=[[1.0]], Sigma=[[SIGMA]], R_u=1.0, R_v=GAMMA2,
                   eta=eta, T=1.0, dt=0.02, f=lambda x, t: jnp.array([MU]))


def p_hit() -> float:
    """First passage of Brownian motion with drift μ through the wall before τ = 1 (closed form)."""
    s = SIGMA
    return float(norm.cdf((MU - WALL) / s) + np.exp(2 * MU * WALL / s**2) * norm.cdf((-MU - WALL) / s))


def p_star(game: sp.Game) -> float:
    q, p0 = np.exp(-game.eta / game.lam), p_hit()
    return float(q * p0 / (q * p0 + 1.0 - p0))


#: the η at which the saddle point fails with probability 0.3 (the survivors carry 70 % of ξ)
ETA = float(-(SIGMA**2 / (1 - 1 / GAMMA2)) * np.log(0.3 * (1.0 - p_hit()) / (0.7 * p_hit())))


def _batch(sampler, log_xi, rel_se, u, u_se, p, p_se, ess=500.0, k=0.3, samples=10_000, exit_fraction=0.9):
    """A batch with given numbers (one run)."""
    a = lambda *v: np.asarray([v], float)  # noqa: E731
    res = Estimates(log_xi=np.asarray([log_xi]), rel_se=np.asarray([rel_se]), ess=np.asarray([ess]), m=a(*u),
                    u=a(*u), u_se=a(*u_se), v=a(*u), v_se=a(*u_se), p_fail=np.asarray([p]),
                    p_fail_se=np.asarray([p_se]), exit_fraction=np.asarray([exit_fraction]),
                    nonfinite=np.asarray([0]), pareto_k=np.asarray([k]))
    return Batch(sampler, res, samples, 0.02)


def test_judge_sees_weight_a_batch_missed():
    """Issue 28's numbers: a plain batch at P* = 0.992 ± 0.0045 with a fine tail (k̂ 0.2) against a
    plan that finds log ξ higher: the plain batch missed weight, is unreliable, and its error bars
    widen to the distance to the plan's estimate (one check: the root-mean-square distance is it)."""
    plain = _batch("plain", -44.45, 0.04, (0.73, 0.14), (0.08, 0.06), 0.992, 0.0045, k=0.2)
    plan = _batch("plan", -44.31, 0.01, (0.72, 0.0), (0.02, 0.02), 0.864, 0.01, k=0.5)
    v = judge(plain, [plan])
    assert not v.reliable and v.failed == ["agreement"]
    assert v.diagnostics["agreement"]["checks"][0]["outcome"] == "estimate missed weight"
    assert any("missed weight" in m for m in v.messages)
    assert v.stderr["p_fail_se"] == pytest.approx(0.992 - 0.864)
    np.testing.assert_allclose(v.stderr["u_se"], [0.08, 0.14])  # max(own, |Δ|) per component
    # seen from the plan, the plain batch is the one that missed weight: set aside, nothing else checks it
    w = judge(plan, [plain])
    assert w.diagnostics["agreement"]["checks"][0]["outcome"].startswith("check missed weight")
    assert not w.reliable and any(m.startswith("not cross-checked") for m in w.messages)
    # with a second, agreeing plan the plan's verdict holds and keeps its own error bars
    other = _batch("plan 2", -44.32, 0.012, (0.70, 0.01), (0.03, 0.03), 0.87, 0.012, k=0.4)
    ok = judge(plan, [plain, other])
    assert ok.reliable and ok.stderr["p_fail_se"] == 0.01


def test_agreement_limit_keeps_its_false_alarm_rate_in_many_dimensions():
    """Independent Gaussian z-scores, 20 000 families of m (a check of the limit itself, by simulation): the
    chance that any exceeds :func:`family_z` stays at most the Bonferroni bound it is built on, 2 F Φ(−3), for
    any m; up to F quantities the limit is 3 exactly (the paper's games, unchanged), and with 66 (a
    32-coordinate game) the plain limit of 3 would raise a false alarm about one check in six."""
    bound = 2 * AGREEMENT_FAMILY * norm.sf(AGREEMENT_Z)
    rng = np.random.default_rng(0)
    families = 20_000
    for m in (2, AGREEMENT_FAMILY, 66, 130):
        z = np.abs(rng.standard_normal((families, m))).max(axis=1)
        rate = float(np.mean(z > family_z(AGREEMENT_Z, m)))
        assert rate <= bound + 3 * np.sqrt(bound * (1 - bound) / families), (m, rate, bound)
        if m <= AGREEMENT_FAMILY:
            assert family_z(AGREEMENT_Z, m) == AGREEMENT_Z
    assert float(np.mean(np.abs(rng.standard_normal((families, 66))).max(axis=1) > AGREEMENT_Z)) > 0.1
    # the judge uses it: 33 components of u (and of v), one of them 3.3 standard errors off, agree
    n = 33
    est = _batch("plain", -1.0, 0.01, [0.0] * n, [0.1] * n, 0.1, 0.01)
    off = [0.0] * n
    off[4] = 0.33 * np.sqrt(2)  # 3.3 combined standard errors
    row = judge(est, [_batch("plain", -1.0, 0.01, off, [0.1] * n, 0.1, 0.01)]).diagnostics["agreement"]["checks"][0]
    assert row["outcome"].startswith("agrees") and 3.2 < row["max_abs_z"] < row["z_limit"], row


def test_judge_tail_and_outcomes():
    """A k̂ above min(1 − 1/log10 S, 0.7) fails the tail check (with the sample size it would need);
    a batch whose every path exits fails the outcomes check; a replicate of concentrated weights is
    no cross-check, one of spread weights is."""
    est = _batch("plan", -10.0, 0.01, (0.1,), (0.01,), 0.5, 0.01, k=0.8)
    rep = _batch("plan", -10.0, 0.01, (0.1,), (0.01,), 0.5, 0.01, k=0.3, ess=500)
    v = judge(est, [rep])
    assert v.failed == ["tail", "agreement"] and "1e+05" in v.messages[0]  # 10^(1/(1 − 0.8))
    assert v.diagnostics["agreement"]["checks"][0]["outcome"].startswith("agrees (a replicate of concentrated")
    spread = _batch("plain", -10.0, 0.01, (0.1,), (0.01,), 0.5, 0.01, k=-np.inf, ess=9000)
    assert judge(spread, [spread]).reliable
    all_exit = _batch("plain", -10.0, 0.0, (0.1,), (0.01,), 1.0, 0.0, k=-np.inf, ess=10_000, exit_fraction=1.0)
    assert judge(all_exit, [all_exit]).failed == ["outcomes"]  # a replicate agrees: only the outcomes fail


def test_pool_is_one_batch_of_all_the_paths(pursuit_game):
    """The pool of independent batches is the estimate of the union of their paths: log ξ, P*_fail with
    its delta-method error, the ESS and the Pareto k̂, each against its direct computation from the
    per-path weights and exit flags of both batches (float32 rounding of the reductions aside)."""
    opts, S = EngineOptions(), 10_000
    est = get_estimator(pursuit_game, 1, S, opts, per_path=True)
    x = jnp.asarray([PURSUIT_X0])
    runs = [est(x, 0, jnp.zeros(1, jnp.uint32), jnp.ones(1, bool), key).host() for key in (11, 12)]
    pooled = pool([Batch.of("plain", r, S, pursuit_game.lam) for r in runs])
    lw = np.concatenate([np.asarray(r.logw[0], np.float64) for r in runs])
    e = np.concatenate([np.asarray(r.exited[0], np.float64) for r in runs])
    p = np.exp(lw - logsumexp(lw))
    P = float(np.sum(p * e))
    assert pooled.samples == 2 * S and pooled.batches == 2
    assert float(pooled.res.log_xi[0]) == pytest.approx(logsumexp(lw) - np.log(2 * S), abs=2e-6)
    assert float(pooled.res.p_fail[0]) == pytest.approx(P, rel=1e-5)
    assert float(pooled.res.p_fail_se[0]) == pytest.approx(np.sqrt(np.sum(p * p * (e - P) ** 2)), rel=1e-4)
    assert float(pooled.res.ess[0]) == pytest.approx(1.0 / np.sum(p * p), rel=1e-4)
    assert float(pooled.res.pareto_k[0]) == float(pareto_k(jnp.asarray(lw, jnp.float32))) == -np.inf  # two-valued


def test_plain_batch_that_misses_the_mass_is_flagged():
    """The drifted half-line at 10⁴ paths: the survivors (2.6·10⁻⁵ of the paths) carry 70 % of ξ, and
    this seed's batch (and its replicate) has none.  Its P*_fail is 1 ± 0, its ESS is all its paths
    and its tail is flat (k̂ = −inf), so neither the ESS nor k̂ sees anything; the exact P*_fail is
    0.3.  The verdict flags it, with a warning saying why and what to do, and str() marks the numbers."""
    game = drifted(ETA)
    assert p_star(game) == pytest.approx(0.3)
    with pytest.warns(RuntimeWarning, match=r"unreliable estimate.*every one of the 10000 paths exits.*What to do"):
        sol = sp.solve(game, [0.0], samples=10_000, seed=3, proposal=None, time_step=False)
    assert sol.exit_fraction == 1.0 and sol.failure_probability == pytest.approx(1.0, abs=1e-6)
    assert sol.failure_probability_stderr < 1e-6  # zero up to float32 rounding
    assert sol.reliable is False and "outcomes" in sol.diagnostics["failed"]
    assert sol.diagnostics["tail"]["pareto_k"] == -np.inf and sol.ess == 10_000
    text = str(sol)
    for line in ("  u*    =", "  v*    =", "  P*_fail ="):
        assert any(ln.startswith(line) and ln.endswith("UNRELIABLE") for ln in text.splitlines()), (line, text)
    assert "verdict: UNRELIABLE" in text


def test_pursuit_evasion_start_is_reliable_and_agrees_with_the_pde(pursuit_game):
    """The default solve at the pursuit–evasion start: plain (no planning), k̂ = −inf (two-valued weights),
    reliable, P*_fail within 3 standard errors of the PDE (Richardson-extrapolated, its correction as
    its error)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        sol = sp.solve(pursuit_game, PURSUIT_X0, samples=10_000, seed=3, time_step=False)
    assert sol.reliable is True and sol.importance["method"] == "plain"
    assert sol.diagnostics["tail"]["pareto_k"] == -np.inf and sol.diagnostics["agreement"]["counted"] >= 1
    assert "verdict: reliable (Pareto k̂ = -inf" in str(sol) and "UNRELIABLE" not in str(sol)
    fine, coarse = saddle_failure_pair(pursuit_game, PURSUIT_X0, h=0.04)
    ref, ref_err = 2 * fine - coarse, abs(fine - coarse)
    se = np.hypot(sol.failure_probability_stderr, ref_err)
    assert abs(sol.failure_probability - ref) < 3 * se, (sol.failure_probability, ref, se)


def test_cli_json_carries_the_verdict(capsys):
    assert main(["solve", "pursuit-evasion", "--json", "--samples", "10000", "--seed", "3"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["reliable"] is True and out["diagnostics"]["tail"]["threshold"] == pytest.approx(0.7)
    assert out["diagnostics"]["agreement"]["checks"][0]["sampler"] == "plain"


def _curve(logw, exited, lam=0.4, eta0=0.2):
    return EtaCurve(logw=np.asarray(logw, float), exited=np.asarray(exited, float), eta0=eta0, lam=lam)


def test_check_root_refuses_an_unreliable_root():
    """calibrate_eta's refusals (:func:`saddlepath.risk.check_root`), each with its reason: weights with a
    Pareto tail of shape 0.9 at the root; a confirming solve whose verdict failed; a confirmation that
    disagrees with the calibration batch's P*_fail by more than 3 combined standard errors."""
    rng = np.random.default_rng(5)
    exited = (rng.random(4000) < 0.5).astype(float)
    heavy = _curve(0.9 * np.log(rng.pareto(1 / 0.9, 4000) + 1.0), exited)  # log of GPD(k = 0.9) draws
    flat = _curve(np.where(exited > 0, -0.5, 0.0), exited)
    p, se, _ = flat.at(0.2)
    fine = types.SimpleNamespace(reliable=True, failure_probability=p, failure_probability_stderr=se, warnings=[],
                                 diagnostics={"failed": []})
    with pytest.raises(ValueError, match=r"heavy-tailed \(Pareto k̂ = 0\.[89]\d above 0\.70"):
        check_root(heavy, 0.2, 0.1, fine)
    bad = types.SimpleNamespace(reliable=False, failure_probability=p, failure_probability_stderr=se,
                                warnings=["unreliable estimate: not cross-checked: (…)"],
                                diagnostics={"failed": ["cross_check"]})
    with pytest.raises(ValueError, match=r"confirming solve at η fails its verdict \(not cross-checked"):
        check_root(flat, 0.2, 0.1, bad)
    off = types.SimpleNamespace(reliable=True, failure_probability=p + 4 * np.hypot(se, se),
                                failure_probability_stderr=se, warnings=[], diagnostics={"failed": []})
    with pytest.raises(ValueError, match=r"differ by 4\.0 combined standard errors"):
        check_root(flat, 0.2, 0.1, off)
    check_root(flat, 0.2, 0.1, fine)  # accepted
    said = ": the time step's error ≈ +0.1 exceeds the Monte Carlo standard error 0.01"
    steps = {"failed": ["time_step"], "time_step": {"messages": ["u*" + said]}}
    check_root(flat, 0.2, 0.1, types.SimpleNamespace(**{**vars(fine), "diagnostics": steps}))  # u* alone: accepted
    steps = {"failed": ["time_step"], "time_step": {"messages": ["P*_fail" + said]}}
    with pytest.raises(ValueError, match=r"fails its verdict \(P\*_fail: the time step"):
        check_root(flat, 0.2, 0.1, types.SimpleNamespace(**{**vars(fine), "diagnostics": steps}))


def test_calibrate_eta_accepts_a_reliable_root(pursuit_game):
    cal = sp.calibrate_eta(pursuit_game, PURSUIT_X0, 0.1, samples=10_000, seed=1)
    assert cal.solution.reliable is True and abs(cal.failure_probability - 0.1) < 3 * cal.failure_probability_stderr


@pytest.mark.slow
def test_calibrate_eta_refuses_a_root_its_confirmation_cannot_check(pursuit_game):
    """A confirming solve on 20 paths cannot check its tail (PSIS fits no tail below 25 weights)."""
    match = r"unreliable: the confirming solve at η fails its verdict \(the weights' tail cannot be judged"
    with pytest.raises(ValueError, match=match):
        sp.calibrate_eta(pursuit_game, PURSUIT_X0, 0.1, samples=10_000, seed=1, confirm_samples=20)


def test_samples_auto_stops_when_reliable_or_when_the_budget_is_spent(pursuit_game):
    """``samples="auto"``: on pursuit–evasion the first round is reliable (one batch); a tolerance on u*'s
    standard error below one batch's draws more batches, each shrinking it like 1/√batches, and a
    budget too small for the next round stops with "budget spent"."""
    first = sp.solve(pursuit_game, PURSUIT_X0, samples="auto", seed=3, time_step=False)
    assert first.reliable and first.diagnostics["samples_auto"]["stopped"] == "reliable"
    assert first.samples == 10_000
    se1 = float(np.max(first.u_stderr))
    tol = se1 / 1.9  # needs about 4 batches
    more = sp.solve(pursuit_game, PURSUIT_X0, samples="auto", seed=3, tolerance=tol, time_step=False)
    info = more.diagnostics["samples_auto"]
    assert info["stopped"] == "reliable, u* standard error within tolerance" and float(np.max(more.u_stderr)) <= tol
    assert 3 <= info["batches"] <= 6 and more.samples == 10_000 * info["batches"]
    short = sp.solve(pursuit_game, PURSUIT_X0, samples="auto", seed=3, tolerance=tol, max_samples=45_000, time_step=False)
    assert short.diagnostics["samples_auto"]["stopped"] == "budget spent"
    assert any("budget of 45000 paths is spent" in w for w in short.warnings)
    with pytest.raises(ValueError, match="apply to samples='auto'"):
        sp.solve(pursuit_game, PURSUIT_X0, samples=1000, max_samples=10, time_step=False)
    # p_tolerance: the same rounds until P*_fail's standard error is within it (issue 36)
    p_tol = first.failure_probability_stderr / 1.9
    by_p = sp.solve(pursuit_game, PURSUIT_X0, samples="auto", seed=3, p_tolerance=p_tol, time_step=False)
    info = by_p.diagnostics["samples_auto"]
    assert info["stopped"] == "reliable, P*_fail standard error within p_tolerance"
    assert by_p.failure_probability_stderr <= p_tol and 3 <= info["batches"] <= 6
    with pytest.raises(ValueError, match="p_tolerance must be a positive number"):
        sp.solve(pursuit_game, PURSUIT_X0, samples="auto", p_tolerance=-1.0)


@pytest.mark.slow
def test_auto_finds_the_mass_plain_missed():
    """On the drifted half-line the default solve plans (the plain pilot sees no survivor), finds the
    survivors' weight and estimates P*_fail = 0.3 within 4 of its standard errors."""
    game = drifted(ETA)
    sol = sp.solve(game, [0.0], samples=10_000, seed=2, time_step=False)
    assert sol.importance["method"] == "tracking", sol.importance
    assert abs(sol.failure_probability - p_star(game)) < 4 * sol.failure_probability_stderr or not sol.reliable
    assert sol.reliable, sol.warnings
