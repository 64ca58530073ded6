"""The saddle point's failure probability and η calibration against exact references.

Closed form (1-D Brownian motion, safe set ``x < b``, ``V = ψ = 0``): a path's cost is ``η`` on exit
and 0 otherwise, so with ``P₀`` the uncontrolled exit probability (reflection principle, exact
for the bridge-corrected estimator on a flat boundary) and ``q = e^{−η/λ}``

    P*_fail = E[w e]/E[w] = q P₀ / (q P₀ + 1 − P₀),
    P*_fail(η) = Δ  ⇔  η = λ log(P₀ (1 − Δ) / (Δ (1 − P₀))),   reachable for Δ < P₀.

Monte Carlo checks use fixed seeds and 4 of the estimator's own standard errors (a delta-method
error ``se_P`` on P, mapped to η by ``|dη/dP| = λ / Var(e) = λ / (P(1 − P))``).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.stats import norm

import saddlepath as sp
from conftest import PURSUIT_X0
from saddlepath.cli import main
from saddlepath.experiments.pde_validation import saddle_failure_pair
from saddlepath.risk import failure_curve
from saddlepath.sets import HalfSpace

K = 4.0


def halfline(eta=0.5, gamma2=4.0, b=0.6):
    """σ = 0.5 from x = 0 towards b (0.6) over τ = 1 (Δ = 0.02); λ = σ²/(1 − 1/γ²)."""
    return sp.Game(safe_set=HalfSpace([1.0], b), G_u=[[1.0]], G_v=[[1.0]], Sigma=[[0.5]], R_u=1.0, R_v=gamma2,
                   eta=eta, T=1.0, dt=0.02)


def p0_halfline():
    return 2.0 * norm.cdf(-0.6 / 0.5)


def p_star(eta, lam, p0):
    q = np.exp(-eta / lam)
    return q * p0 / (q * p0 + 1.0 - p0)


@pytest.mark.parametrize("eta", [0.05, 0.5, 2.0])
def test_failure_probability_closed_form(eta):
    g = halfline(eta)
    sol = sp.solve(g, [0.0], samples=40_000, seed=7, proposal=None, time_step=False)
    exact = p_star(eta, g.lam, p0_halfline())
    assert sol.failure_probability_stderr > 0
    assert abs(sol.failure_probability - exact) < K * sol.failure_probability_stderr, (sol.failure_probability, exact)


def test_failure_probability_is_minus_lambda_dlogxi_deta(pursuit_game):
    """The identity P*_fail = −λ ∂log ξ/∂η on the estimator's own numbers: central difference on
    common random numbers (η changes no path).  Error budget: the central difference's truncation
    ``h²/6 · |κ₃(e)|/λ²`` (``|κ₃| ≤ 1/(6√3)`` for a 0/1 variable) plus float32 rounding of each
    ``log ξ`` (``δ``, a few ulps of the log-sum-exp) amplified by ``λ/h``."""
    g, h = pursuit_game, 0.02
    lam = g.lam
    sol = sp.solve(g, PURSUIT_X0, samples=20_000, seed=3, proposal=None, time_step=False)
    hi, lo = (sp.solve(g.replace(eta=g.eta + s), PURSUIT_X0, samples=20_000, seed=3, proposal=None, time_step=False)
              for s in (h, -h))
    fd = -lam * (hi.log_xi - lo.log_xi) / (2 * h)
    delta = 16 * np.finfo(np.float32).eps * max(1.0, abs(sol.log_xi))
    tol = h ** 2 / 6 / (6 * np.sqrt(3)) / lam ** 2 + lam * delta / h
    assert abs(fd - sol.failure_probability) < tol, (fd, sol.failure_probability, tol)
    # and the derivative is not trivially small: P*_fail is a real share of the paths here
    assert 0.1 < sol.failure_probability < 0.5


def test_curve_is_the_reweighted_batch_and_monotone(pursuit_game):
    c = failure_curve(pursuit_game, PURSUIT_X0, samples=20_000, seed=1)
    ps = [c.at(e)[0] for e in np.linspace(0.0, 3.0, 31)]
    assert np.all(np.diff(ps) < 0)
    # at η₀ the curve is the batch's own self-normalised exit share
    lw = c.logw
    p = np.exp(lw - lw.max())
    assert np.isclose(c.at(c.eta0)[0], np.sum(p * c.exited) / np.sum(p), rtol=1e-12)


@pytest.mark.parametrize("target", [0.05, 0.2])
def test_calibrate_eta_closed_form(target):
    g = halfline()
    p0 = p0_halfline()
    cal = sp.calibrate_eta(g, [0.0], target, samples=40_000, seed=2)
    exact = g.lam * np.log(p0 * (1 - target) / (target * (1 - p0)))
    se_eta = g.lam * cal.predicted_stderr / (target * (1 - target))
    assert abs(cal.eta - exact) < K * se_eta, (cal.eta, exact, se_eta)
    assert abs(cal.predicted - target) < 1e-9
    # the confirming solve uses fresh paths: its estimate is unbiased for P*_fail(η), ≈ target
    fresh_err = np.hypot(cal.failure_probability_stderr, cal.predicted_stderr)
    assert abs(cal.failure_probability - target) < K * fresh_err
    assert cal.game.eta == cal.eta and cal.solution.failure_probability == cal.failure_probability
    assert cal.reachable[1] == pytest.approx(p0, abs=K * np.sqrt(p0 * (1 - p0) / 40_000))
    ps = np.asarray(cal.curve["failure_probability"])
    assert np.all(np.diff(ps) < 0) and len(ps) == len(cal.curve["eta"])


@pytest.mark.parametrize("target", [0.0, 1.0, -0.2, 1.5, float("nan"), "often"])
def test_calibrate_rejects_targets_outside_the_unit_interval(target):
    with pytest.raises(ValueError, match=r"target must be a probability in \(0, 1\)"):
        sp.calibrate_eta(halfline(), [0.0], target, samples=1000)


def test_calibrate_rejects_unreachable_target():
    """P*_fail(0⁺) = P₀ ≈ 0.23: no η > 0 fails more often."""
    with pytest.raises(ValueError, match=r"not reachable.*reaches targets in \(0, 0\.2"):
        sp.calibrate_eta(halfline(), [0.0], 0.5, samples=4000)


def test_calibrate_rejects_target_the_batch_cannot_resolve():
    """Start 0.02 from the boundary: P₀ = 2Φ(−0.04) ≈ 0.97, so about 6 of 200 paths survive, and a
    target of 0.05 puts 95 % of the weight on them (ESS ≈ 6.6 < 10)."""
    g = halfline(b=0.02)
    c = failure_curve(g, [0.0], samples=200, seed=0)
    assert 1 <= c.survivors <= 9
    with pytest.raises(ValueError, match="cannot be resolved by this batch.*use more samples"):
        sp.calibrate_eta(g, [0.0], 0.05, samples=200)
    # the same target is resolved by a batch with enough survivors
    cal = sp.calibrate_eta(g, [0.0], 0.05, samples=20_000)
    assert abs(cal.predicted - 0.05) < 1e-9


def test_calibrate_rejects_a_batch_where_every_path_exits():
    g = halfline(b=0.001)
    with pytest.raises(ValueError, match="all .* paths of the batch exit"):
        sp.calibrate_eta(g, [0.0], 0.5, samples=50)


def test_game_replace_eta_updates_the_recorded_params(pursuit_game):
    g = pursuit_game.replace(eta=0.7)
    assert g.eta == 0.7 and g.describe()["eta"] == 0.7 and g.params["eta"] == 0.7
    assert pursuit_game.eta == 0.2 and g.lam == pursuit_game.lam


def test_solution_reports_failure_probability(pursuit_game):
    sol = sp.solve(pursuit_game, PURSUIT_X0, samples=2000, seed=0, proposal=None, time_step=False)
    assert "P*_fail" in str(sol)
    d = sol.to_dict()
    assert d["failure_probability"] == sol.failure_probability
    assert d["failure_probability_stderr"] == sol.failure_probability_stderr


def test_cli_calibrate(tmp_path, capsys):
    fig = tmp_path / "eta.png"
    rc = main(["calibrate", "pursuit-evasion", "--target", "0.2", "--samples", "20000", "--json", "--figure", str(fig)])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["target"] == 0.2 and out["eta"] > 0 and abs(out["predicted"] - 0.2) < 1e-9
    assert fig.exists() and fig.stat().st_size > 1000


def test_cli_calibrate_bad_target(capsys):
    assert main(["calibrate", "pursuit-evasion", "--target", "0.9", "--samples", "2000"]) == 2
    assert "not reachable" in capsys.readouterr().err


def test_pursuit_evasion_failure_probability_against_the_pde(pursuit_game):
    """P*_fail at the paper's start state against the PDE's closed-loop P_fail under the exact saddle
    point.  The PDE converges at first order in the spacing h (h = 0.04, 0.02, 0.01 give 0.2501,
    0.2463, 0.2444: successive differences in ratio 1.9), so the reference is the first-order
    Richardson extrapolation 2 p(h) − p(2h) of the h = 0.02 / 0.04 pair, and its error estimate
    half its correction (the h = 0.01 / 0.02 pair extrapolates to 0.2425, against 0.2426)."""
    fine, coarse = saddle_failure_pair(pursuit_game, PURSUIT_X0, h=0.02)
    ref, ref_err = 2 * fine - coarse, 0.5 * abs(fine - coarse)
    sol = sp.solve(pursuit_game, PURSUIT_X0, samples=200_000, seed=11, proposal=None, time_step=False)
    err = np.hypot(sol.failure_probability_stderr, ref_err)
    assert abs(sol.failure_probability - ref) < 3 * err, (sol.failure_probability, ref, err)


def test_chance_constraint_experiment_smoke(tmp_path):
    """The experiment end to end at toy sizes, and --report-only rebuilds the same numbers."""
    args = ["experiment", "chance-constraint", "--out", str(tmp_path), "--runs", "2", "--samples", "200",
            "--batch", "2", "--set", "games=pe", "--set", "targets=0.3", "--set", "calibration_samples=5000",
            "--set", "pde=false", "--no-progress"]
    assert main(args) == 0
    first = json.loads((tmp_path / "results.json").read_text())
    row = first["cases"]["pe"]["targets"][0]
    assert abs(row["predicted"] - 0.3) < 1e-9 and row["closed_loop"]["runs"] == 2
    assert main([*args, "--report-only"]) == 0
    again = json.loads((tmp_path / "results.json").read_text())["cases"]["pe"]["targets"][0]
    assert again["eta"] == row["eta"] and again["closed_loop"]["failure_probability"] == row["closed_loop"]["failure_probability"]
