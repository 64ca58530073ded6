"""Automatic importance sampling (``proposal="auto"``, ``importance="auto"``; issue 17).

References: the plain estimator where auto chooses it (bit-identical numbers), the PDE's
closed-loop failure probability under the exact saddle point on pursuit–evasion, and on the
unicycle's Experiment 2 start (where plain weights rest on about two paths of 10⁴) the ESS the
proposal must reach and a much larger importance-sampled reference."""

from __future__ import annotations

import json

import numpy as np
import pytest

import saddlepath as sp
from conftest import PURSUIT_X0
from saddlepath._planning.auto import AutoImportance, auto_proposal, auto_scales
from saddlepath.cli import main
from saddlepath.experiments.pde_validation import saddle_failure_pair
from saddlepath.sets import Box

EXP2_X0 = np.array([-0.4, -0.4, 0.0, 0.0])


def test_auto_is_plain_where_plain_weights_are_fine(pursuit_game):
    """Pursuit–evasion's plain weights are not degenerate: auto keeps the plain estimator, so its
    numbers are the plain ones to the bit (same key)."""
    auto = sp.solve(pursuit_game, PURSUIT_X0, samples=20_000, seed=3, proposal="auto", time_step=False)
    plain = sp.solve(pursuit_game, PURSUIT_X0, samples=20_000, seed=3, proposal=None, time_step=False)
    assert auto.importance["method"] == "plain" and auto.importance["pilot_ess_fraction"] > 0.05
    assert np.array_equal(auto.u, plain.u) and auto.log_xi == plain.log_xi and auto.ess == plain.ess
    assert not auto.warnings


@pytest.mark.parametrize("runs, h", [pytest.param(400, 0.02, marks=pytest.mark.slow), (50, 0.04)])
def test_auto_closed_loop_on_pursuit_evasion_against_the_pde(pursuit_game, runs, h):
    """The auto closed loop's P_fail against the PDE's closed-loop P_fail under the exact saddle point
    (Richardson-extrapolated as in test_risk), within 3 binomial standard errors (plus the PDE's); the
    default suite plays 50 runs against a PDE on h = 0.04, ``-m slow`` 400 on h = 0.02."""
    fine, coarse = saddle_failure_pair(pursuit_game, PURSUIT_X0, h=h)
    ref, ref_err = 2 * fine - coarse, 0.5 * abs(fine - coarse)
    ro = sp.simulate(pursuit_game, PURSUIT_X0, runs=runs, samples=1000, seed=5, proposal="auto",
                     run=sp.RunOptions(progress=False))
    assert ro.extra["auto"]["method"] == "plain"
    se = np.hypot(np.sqrt(ref * (1 - ref) / ro.runs), ref_err)
    assert abs(ro.failure_probability - ref) < 3 * se, (ro.failure_probability, ref, se)


def _indefinite_game():
    """A 1-D game whose state cost is a hill (``V = −50 x²``): plain weights are degenerate (the paths
    that reach the walls' neighbourhood carry them), and the LQR expansion around any path is not
    convex, so planning cannot succeed."""
    return sp.Game(safe_set=Box([-1.0], [1.0]), G_u=[[1.0]], Sigma=[[0.3]], R_u=1.0, eta=0.1, T=1.0, dt=0.02,
                   V=lambda x, t: -50.0 * x[0] ** 2)


def test_auto_falls_back_to_plain_with_a_warning_where_planning_fails():
    game = _indefinite_game()
    settings = AutoImportance(plain_ess_fraction=1.0)  # plan even where the pilot is fine
    auto = sp.solve(game, [0.0], samples=2000, seed=1, proposal=settings, time_step=False)
    plain = sp.solve(game, [0.0], samples=2000, seed=1, proposal=None, time_step=False)
    assert auto.importance["method"] == "plain"
    assert any("auto importance sampling" in w and "plain estimator decides" in w for w in auto.warnings)
    assert np.array_equal(auto.u, plain.u) and auto.log_xi == plain.log_xi
    with pytest.warns(RuntimeWarning, match="auto importance sampling"):
        ro = sp.simulate(game, [0.0], runs=2, samples=100, seed=0, proposal=settings, run=sp.RunOptions(progress=False))
    assert ro.extra["auto"]["method"] == "plain" and ro.extra["importance"] is False


def test_auto_scales_follow_the_game():
    """The planner's widths scale with the distance to the boundary, the stiffness with its inverse square."""
    game = sp.examples.unicycle()
    s = auto_scales(game, EXP2_X0)
    assert s["d0"] == pytest.approx(0.1, rel=1e-5)
    assert s["widths"] == pytest.approx((0.05, 0.02, 0.01), rel=1e-4) and s["clearance"] == pytest.approx(0.01, rel=1e-4)
    assert s["stiffness"] == pytest.approx(1 / (0.01 * game.T), rel=1e-4)
    s2 = auto_scales(game, np.array([-0.45, -0.45, 0.0, 0.0]))
    assert s2["d0"] == pytest.approx(0.05, rel=1e-5) and s2["stiffness"] == pytest.approx(4 * s["stiffness"], rel=1e-4)
    with pytest.raises(ValueError, match="not inside the safe set"):
        auto_scales(game, np.array([-0.6, -0.4, 0.0, 0.0]))


@pytest.mark.parametrize("reference", [pytest.param(100_000, marks=pytest.mark.slow), 10_000])
def test_auto_at_the_experiment2_start_is_not_degenerate(reference):
    """Experiment 2's start (γ² = 3, η = 1): plain weights rest on ~2 paths of 10⁴; the auto
    proposal must carry at least 50 effective paths, and its u* must agree with an
    importance-sampled reference from another seed (10⁵ paths with ``-m slow``, 10⁴ by default: the
    estimate's own compiled program) within 4 combined standard errors."""
    game = sp.examples.unicycle(gamma2=3.0, eta=1.0)
    plain = sp.solve(game, EXP2_X0, samples=10_000, seed=0, proposal=None, time_step=False)
    assert plain.ess < 10
    sol = sp.solve(game, EXP2_X0, samples=10_000, seed=0, proposal="auto", time_step=False)
    assert sol.importance["method"] == "tracking", sol.warnings
    assert sol.ess >= 50, sol.ess
    plan = auto_proposal(game, EXP2_X0, seed=1)
    ref = sp.solve(game, EXP2_X0, samples=reference, seed=1, proposal=plan.proposal, time_step=False)
    z = (sol.u - ref.u) / np.hypot(sol.u_stderr, ref.u_stderr)
    assert np.all(np.abs(z) < 4), (sol.u, ref.u, z)


def test_cli_solve_and_simulate_take_importance_auto(capsys):
    assert main(["solve", "pursuit-evasion", "--samples", "4000", "--importance", "auto", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["importance"]["method"] == "plain"
    assert main(["simulate", "pursuit-evasion", "--runs", "2", "--samples", "200", "--importance", "auto",
                 "--no-progress", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["auto"]["method"] == "plain"


def test_importance_argument_is_checked(pursuit_game):
    with pytest.raises(TypeError, match="auto"):
        sp.simulate(pursuit_game, PURSUIT_X0, runs=1, samples=10, proposal="automatic", run=sp.RunOptions(progress=False))


@pytest.mark.parametrize("bad", [dict(pilot_samples=2.5), dict(refine_iterations=0), dict(plain_ess_fraction=1.5),
                                 dict(defensive=1.0), dict(refine_samples=True)])
def test_auto_settings_are_checked(bad):
    with pytest.raises(ValueError):
        AutoImportance(**bad)


def test_closed_loop_replans_runs_that_leave_the_tube():
    """``importance="auto"`` re-plans a run from its own state when it leaves the plan's tube (here a
    narrow one, so that it happens within a short horizon), records per decision whether it did and
    the planning time, and the records round-trip through the run store's format."""
    game = sp.examples.unicycle(gamma2=3.0, eta=1.0, T=0.6)
    settings = AutoImportance(pilot_samples=2000, refine_samples=2000, refine_iterations=3, tube=0.02,
                              replan_every=10, replan_iterations=20)
    ro = sp.simulate(game, EXP2_X0, runs=3, samples=300, seed=2, proposal=settings, run=sp.RunOptions(progress=False))
    assert ro.extra["auto"]["method"] == "tracking"
    assert ro.replanned.shape == ro.ess.shape == (3, game.steps)
    assert ro.replanned.any()
    steps = np.nonzero(ro.replanned.any(axis=0))[0]
    assert np.all(steps % 10 == 0) and np.all(steps > 0)
    assert np.all(ro.plan_seconds[ro.replanned] > 0) and ro.summary()["replans"] == int(ro.replanned.sum())
    back = sp.Rollouts.from_records(ro.run_records(), dict(game=ro.game, samples=300, seed=2, agent="saddle",
                                    adversary="saddle", bridge=True), game.steps, game.n)
    np.testing.assert_array_equal(back.replanned, ro.replanned)
    assert back.plan_seconds.sum() == pytest.approx(ro.plan_seconds.sum(), abs=1e-3)
    # without re-planning the same runs use the start's plan throughout
    fixed = sp.simulate(game, EXP2_X0, runs=3, samples=300, seed=2,
                        proposal=AutoImportance(**{**settings.__dict__, "replan": False}), run=sp.RunOptions(progress=False))
    assert not fixed.replanned.any() and fixed.extra["auto"]["method"] == "tracking"


def test_the_plain_share_is_cross_checked_by_the_plans_paths():
    """Where a heavy-tailed plain pilot overstates its own ESS (the unicycle's chance-constrained start,
    γ² = 7, η = 0.6843, where the chance-constraint experiment's pilot alone once chose the plain
    estimator and every run failed), the plan's paths estimate the plain estimator's share more than
    ten times lower, and the plan is kept."""
    game = sp.examples.unicycle(gamma2=7.0, eta=0.6843)
    plan = auto_proposal(game, EXP2_X0, seed=0)
    assert plan.method == "tracking", plan.warnings
    assert plan.plain_cross_ess_fraction < 0.1 * plan.pilot_ess_fraction
    assert plan.ess_fraction > plan.plain_cross_ess_fraction


def test_auto_is_the_default_and_plain_is_one_argument_away(pursuit_game):
    """``simulate(game, x0)`` uses automatic importance sampling; where it keeps the plain estimator
    the runs are the plain ones to the bit, and ``importance=False`` is the paper's plain estimator."""
    auto = sp.simulate(pursuit_game, PURSUIT_X0, runs=3, samples=200, seed=4, run=sp.RunOptions(progress=False))
    plain = sp.simulate(pursuit_game, PURSUIT_X0, runs=3, samples=200, seed=4, proposal=None, run=sp.RunOptions(progress=False))
    assert auto.extra["auto"]["method"] == "plain" and "auto" not in plain.extra
    np.testing.assert_array_equal(auto.trajectories, plain.trajectories)
    # fixed policies on both seats: nothing to sample, nothing planned
    fixed = sp.simulate(pursuit_game, PURSUIT_X0, runs=1, samples=2, agent="none", adversary="none",
                        run=sp.RunOptions(progress=False))
    assert "auto" not in fixed.extra
