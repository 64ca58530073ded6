"""``method="iterative"``: iterated path integrals for games outside Assumption 1 (docs/iterative.md).

References are independent of the code under test:

* where Assumption 1 holds, the exact path-integral :func:`saddlepath.solve` (``proposal=None``, the
  plain estimator) at the same state: ``D = 0``, so the iteration is one fit and the answer is the
  exact path integral through the augmented kernels;
* the strong adversary (``R_v < R_u``): its closed form with the negative ``λ`` (tests/test_hji.py), and
  the grid HJI reference :func:`saddlepath.pde.solve_hji` with its closed-loop failure probability under
  its own saddle policy (the Kolmogorov equation, :func:`saddlepath.pde.failure_probability`);
* the cross-axes game (2-D, agent and adversary on different axes) against :func:`saddlepath.pde.solve_hji`.

Tolerances are the estimators' own standard errors, except the strong adversary's value, whose band
is the issue's 1 % (docs/iterative.md, "Results").
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import saddlepath as sp
from saddlepath import LinearizationError, examples, pde

#: J(0.25, 0) of the strong adversary, the closed form of tests/test_hji.py
STRONG_J = 0.1647706


def _within(a: float, b: float, se: float, k: float = 3.0) -> bool:
    return abs(a - b) <= k * se


def _exact_vs_iterative(game, x, samples: int, seed: int):
    exact = sp.solve(game, x, samples=samples, seed=seed, proposal=None, time_step=False)
    it = sp.solve(game, x, samples=samples, seed=seed + 1, method=sp.Iterative(paths=5_000))
    return exact, it


# --------------------------------------------------------------------------- (a) Assumption 1 holds
@pytest.mark.parametrize("name", ["interval", "pursuit-evasion"])
def test_reproduces_the_exact_path_integral(name):
    ex = examples.get(name)
    game = ex.factory(T=0.5) if name == "pursuit-evasion" else ex.factory()
    exact, it = _exact_vs_iterative(game, np.asarray(ex.start), 4_000, 3)
    assert it.iterations == 1 and it.converged and it.iteration["exact"]
    assert it.lam == pytest.approx(exact.lam)
    se = np.hypot(exact.value_stderr, it.value_stderr)
    assert _within(it.value, exact.value, se), (it.value, exact.value, se)
    for a, b, sa, sb in zip(it.u, exact.u, it.u_stderr, exact.u_stderr, strict=True):
        assert _within(a, b, np.hypot(sa, sb)), (it.u, exact.u)


# --------------------------------------------------------------------------- (b) the strong adversary
@pytest.fixture(scope="module")
def strong():
    game = examples.strong_adversary()
    x0 = np.asarray(examples.START["strong-adversary"])
    with pytest.raises(LinearizationError):
        _ = game.lam
    return game, x0, sp.solve(game, x0, samples=100_000, seed=1, method="iterative")


def test_strong_adversary_value(strong):
    """Within 1 % of the closed form (the limit of the grid reference, whose convergence to it is
    tests/test_hji.py's).  The band is the issue's, not a standard error: the Newton form's answer is
    biased below (a lower bound, docs/iterative.md), by the measured 0.1–0.5 % here, and one path
    integral's standard error is 0.5 %."""
    _, _, sol = strong
    assert sol.converged
    assert abs(sol.value / STRONG_J - 1) < 0.01, sol.value


def test_iterations_and_residuals_are_reported(strong):
    _, _, sol = strong
    assert sol.iterations == len(sol.residuals) == len(sol.history) >= 2
    assert np.isnan(sol.residuals[0]) and all(np.isfinite(sol.residuals[1:]))
    assert sol.residuals[-1] <= sol.iteration["settings"]["grad_tol"]
    assert sol.history[-1]["value_change"] <= sol.iteration["settings"]["tol"] * sol.history[-1]["value"]
    assert {"iteration", "value", "value_change", "grad_change", "seconds"} <= set(sol.history[0])
    assert sol.iteration["lam_rule"] and sol.iteration["iteration_lam"] >= sol.iteration["lam"]
    assert "iterations" in sol.iteration and not sol.iteration["exact"]


def test_replicas_give_the_mean_and_its_spread():
    """``Iterative(replicas=K)``: the answers are the replicas' mean, the standard error their spread
    over √K, and the replicas are independent (different paths: different values)."""
    game, x0 = examples.strong_adversary(), [0.25]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        sol = sp.solve(game, x0, samples=4_000, seed=2, method=sp.Iterative(paths=4_000, max_iterations=3, replicas=3))
    J = np.array([r["J"] for r in sol.replicas])
    assert len(J) == 3 and len(set(J.tolist())) == 3
    assert sol.value == pytest.approx(J.mean(), rel=1e-12)
    assert sol.value_stderr == pytest.approx(J.std(ddof=1) / np.sqrt(3), rel=1e-12)
    assert sol.samples == 3 * 4_000


def _closed_loop_check(strong, runs: int, samples: int) -> None:
    """The closed loop of ``simulate(method="iterative")`` against the grid's closed loop under its own
    saddle policy (Kolmogorov), within the runs' binomial error."""
    game, x0, _ = strong
    h = pde.solve_hji(game, [(-1, 1)], (161,), time_steps=80, scheme="tr-bdf2")
    grid_p = float(pde.failure_probability(game, [(-1, 1)], (161,), policy=h.policy, time_steps=80)(x0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        r = sp.simulate(game, x0, runs=runs, samples=samples, seed=0, method="iterative", run=sp.RunOptions(progress=False))
    se = np.sqrt(grid_p * (1 - grid_p) / runs)
    assert _within(r.failure_probability, grid_p, se), (r.failure_probability, grid_p, se)
    assert r.extra["iterative"]["converged"]


def test_strong_adversary_closed_loop_failure_probability(strong):
    _closed_loop_check(strong, runs=40, samples=300)


@pytest.mark.slow
def test_strong_adversary_closed_loop_failure_probability_many_runs(strong):
    _closed_loop_check(strong, runs=400, samples=1_000)


# --------------------------------------------------------------------------- (c) the cross-axes game
#: the settings the cross-axes iteration converges under (scripts/iterative_results.py, docs/iterative.md)
CROSS = dict(paths=30_000, max_iterations=20, tol=0.05, anderson=2, damping=0.5, picard_tail=0.05, layers=())


@pytest.mark.slow
def test_cross_axes_against_the_grid():
    """J and u* at three states against the grid HJI reference; the band is 3 standard errors (from four
    replicas of the iteration, so that they include the fit's noise) plus the grid's own error, estimated
    as the change from 65² to 129² nodes."""
    game = examples.cross_axes()
    h = pde.solve_hji(game, [(-1, 1)] * 2, (65, 65), time_steps=32, scheme="tr-bdf2")
    fine = pde.solve_hji(game, [(-1, 1)] * 2, (129, 129), time_steps=64, scheme="tr-bdf2")
    for x in [examples.START["cross-axes"], (0.5, -0.4), (0.0, 0.6)]:
        x = np.asarray(x)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            sol = sp.solve(game, x, samples=50_000, seed=0, method=sp.Iterative(**CROSS, replicas=4))
        J_grid, u_grid = float(fine.value(x)), fine.controls(x)[0]
        grid_err = abs(J_grid - float(h.value(x)))
        assert abs(sol.value - J_grid) <= 3 * sol.value_stderr + grid_err, (x, sol.value, J_grid)
        u_err = abs(u_grid[0] - h.controls(x)[0][0])
        assert abs(sol.u[0] - u_grid[0]) <= 3 * sol.u_stderr[0] + u_err, (x, sol.u, u_grid)


@pytest.mark.slow
def test_cross_axes_closed_loop_failure_probability():
    """The closed loop of ``simulate(method=Iterative(**CROSS))`` against the grid's closed loop under its own
    saddle policy (Kolmogorov), within the runs' binomial error."""
    game, x0 = examples.cross_axes(), np.asarray(examples.START["cross-axes"])
    h = pde.solve_hji(game, [(-1, 1)] * 2, (65, 65), time_steps=32, scheme="tr-bdf2")
    grid_p = float(pde.failure_probability(game, [(-1, 1)] * 2, (65, 65), policy=h.policy, time_steps=32)(x0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        r = sp.simulate(game, x0, runs=300, samples=2_000, seed=0, method=sp.Iterative(**CROSS),
                        run=sp.RunOptions(progress=False))
    se = np.sqrt(grid_p * (1 - grid_p) / r.runs)
    assert _within(r.failure_probability, grid_p, se), (r.failure_probability, grid_p, se)


def test_tail_form_splits_D_by_sign():
    """Newton along D's positive part, Picard along its negative part: cost ½qᵀ(D₊ − D₋)q ≥ 0, drift −D₊q."""
    from saddlepath._iterative.augmentation import form_matrices

    R = np.array([[np.cos(0.3), -np.sin(0.3)], [np.sin(0.3), np.cos(0.3)]])
    D = R @ np.diag([0.75, -1.25]) @ R.T
    C, B = form_matrices(D, "tail")
    np.testing.assert_allclose(C, R @ np.diag([0.75, 1.25]) @ R.T, atol=1e-12)
    np.testing.assert_allclose(B, R @ np.diag([0.75, 0.0]) @ R.T, atol=1e-12)
    np.testing.assert_allclose(form_matrices(-np.eye(2), "tail")[0], form_matrices(-np.eye(2), "picard")[0])
    assert np.all(form_matrices(-np.eye(2), "tail")[1] == 0)


# --------------------------------------------------------------------------- (d) bad input
def test_linearization_error_names_the_iterative_method():
    with pytest.raises(LinearizationError, match='method="iterative"'):
        _ = examples.strong_adversary().lam
    with pytest.raises(LinearizationError, match='method="iterative"'):
        sp.solve(examples.strong_adversary(), [0.25], samples=100, time_step=False)


def test_bad_arguments_raise():
    game, x0 = examples.strong_adversary(), [0.25]
    with pytest.raises(ValueError, match="method must be"):
        sp.solve(game, x0, samples=100, method="newton")
    with pytest.raises(ValueError, match="proposal"):
        sp.solve(game, x0, samples=100, method="iterative", proposal=np.zeros((1, 1)))
    with pytest.raises(ValueError, match="fixed sample count"):
        sp.solve(game, x0, samples="auto", method="iterative")
    with pytest.raises(ValueError, match="proposal"):
        sp.simulate(game, x0, runs=2, samples=10, method="iterative", proposal=np.zeros((1, 1)),
                    run=sp.RunOptions(progress=False))
    with pytest.raises(ValueError, match="scheme"):
        sp.Iterative(scheme="gauss-seidel")
    with pytest.raises(ValueError, match="levels"):
        sp.Iterative(levels=1)
    with pytest.raises(ValueError, match="tol"):
        sp.Iterative(tol=0.0)
    with pytest.raises(ValueError, match="damping"):
        sp.Iterative(damping=0.0)
    with pytest.raises(ValueError, match="replicas"):
        sp.Iterative(replicas=0)
    with pytest.raises(ValueError, match="lam"):
        sp.solve(game, x0, samples=100, method=sp.Iterative(lam=-1.0))


def test_state_dependent_noise_is_refused():
    game = sp.Game(safe_set=sp.sets.Box([-1.0], [1.0]), G_u=[[1.0]], G_v=[[1.0]],
                   Sigma=lambda x, t: (0.5 + 0.1 * x[0] ** 2) * np.eye(1), R_u=1.0, R_v=0.5, eta=0.5, T=0.2, dt=0.02)
    with pytest.raises(NotImplementedError, match="constant Sigma"):
        sp.solve(game, [0.0], samples=100, method="iterative")
