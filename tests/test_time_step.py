"""The time step's error (issue 35): drifted games against exact values, the paired time-step check and
the Richardson extrapolation.

References: Chebyshev collocation with the exact exponential in time (``tests/chebyshev.py``, which does
not use saddlepath, converged to 1e-10), for a 1-D game with a linear drift, the same game with a
constant drift, and a 2-D game with a coupled linear drift.  Tolerances are multiples of the estimate's
own standard error (``Z``); the orders are those measured in docs/pde.md and docs/results.md.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

import saddlepath as sp
from chebyshev import xi_box
from saddlepath import pde

Z = 3.5
LAM = 0.36 / (1 - 1 / 3)  # Σ² / (1/R_u − 1/R_v) with Σ = 0.6, R_u = 1, R_v = 3
X0 = np.array([-0.2])


def _linear(x, t):
    return 0.5 - x


def _constant(x, t):
    return 0.5 + 0.0 * x


def drift_game(f=_linear, dt: float = 0.01) -> sp.Game:
    """``dx = f dt + u dt + v dt + 0.6 dw`` on (−1, 1): R_u = 1, R_v = 3 (λ = 0.54), η = 2, T = 1, V = ψ = 0."""
    return sp.Game(f=f, G_u=[[1.0]], G_v=[[1.0]], Sigma=[[0.6]], R_u=1.0, R_v=3.0,
                   safe_set=sp.sets.Box([-1.0], [1.0]), eta=2.0, T=1.0, dt=dt, name="drift-1d")


def exact(f) -> tuple[float, float]:
    """``(J, u*)`` at ``X0``, t = 0, of :func:`drift_game` with drift ``f``."""
    xi, grad = xi_box(lambda X: np.asarray(f(X, 0.0)), [[0.6]], LAM, 2.0, 1.0, X0, [-1.0], [1.0], N=40)
    return -LAM * np.log(xi), LAM * grad[0] / xi


@pytest.fixture(scope="module")
def references():
    return {"linear": exact(_linear), "constant": exact(_constant)}


def test_the_chebyshev_reference_matches_the_issue(references):
    """The exact values the issue quotes (an eigenfunction series and a Crank–Nicolson solve)."""
    assert references["linear"][0] == pytest.approx(0.0478502, abs=1e-7)
    assert references["constant"][0] == pytest.approx(0.1404413, abs=1e-7)


@pytest.mark.parametrize("kind", ["linear", "constant"])
def test_default_solve_of_a_drifted_game_is_unbiased(references, kind):
    """Heun's step (the default) at dt = 0.01: J and u* within Z standard errors of the exact values, and
    the time-step check finds nothing to flag (Euler was +2.0 % off in J, 6.5 SE at 1.2·10⁶ paths)."""
    f = _linear if kind == "linear" else _constant
    sol = sp.solve(drift_game(f), X0, samples=200_000, seed=11, proposal=None)
    J, u = references[kind]
    assert abs(sol.value - J) < Z * sol.value_stderr, (sol.value, J, sol.value_stderr)
    assert abs(sol.u[0] - u) < Z * sol.u_stderr[0], (sol.u, u, sol.u_stderr)
    check = sol.diagnostics["time_step"]
    assert not check["flagged"], check["messages"]
    assert abs(check["J"]["change"]) < Z * check["J"]["stderr"]


def test_euler_is_first_order_and_the_check_flags_it(references):
    """Euler's bias (the drift at the step's start) is first order: at dt = 0.02 the check pairs the batch
    with the same Brownian paths at dt/2, sees J fall by about half the bias, and flags the estimate with a
    smaller dt; the CRN pairing makes the change's standard error smaller than the estimate's."""
    J, _ = references["linear"]
    euler = sp.EngineOptions(scheme="euler")
    with pytest.warns(RuntimeWarning, match="time step"):
        sol = sp.solve(drift_game(dt=0.02), X0, samples=200_000, seed=12, proposal=None, engine=euler)
    assert sol.value - J > 4 * sol.value_stderr  # the bias the issue found (+4.6 % at dt = 0.02)
    check = sol.diagnostics["time_step"]
    assert check["flagged"] and "time_step" in sol.diagnostics["failed"] and sol.reliable is False
    assert check["suggested_dt"] < 0.02 and (1.0 / check["suggested_dt"]) == pytest.approx(round(1 / check["suggested_dt"]))
    assert check["J"]["stderr"] < 0.6 * sol.value_stderr
    # first order: the change from dt to dt/2 is half the error at dt
    assert abs(check["J"]["change"] + 0.5 * (sol.value - J)) < Z * np.hypot(check["J"]["stderr"], 0.5 * sol.value_stderr)


@pytest.mark.parametrize("scheme,dt", [("euler", 0.02), ("heun", 0.02),
                                       pytest.param("euler", 0.01, marks=pytest.mark.slow)])
def test_extrapolation_is_within_its_standard_error_of_the_exact_value(references, scheme, dt):
    """``extrapolate=True``: Richardson from dt and dt/2 on common random numbers, with the pairing's standard
    error, within Z of the exact J and u* (Euler at dt = 0.01 with ``-m slow``; Euler at 0.02 is the fast
    counterpart, with twice the bias to remove)."""
    J, u = references["linear"]
    sol = sp.solve(drift_game(dt=dt), X0, samples=200_000, seed=13, proposal=None, extrapolate=True,
                   engine=sp.EngineOptions(scheme=scheme))
    assert sol.diagnostics["time_step"]["extrapolated"]
    assert abs(sol.value - J) < Z * sol.value_stderr, (sol.value, J, sol.value_stderr)
    assert abs(sol.u[0] - u) < Z * sol.u_stderr[0], (sol.u, u, sol.u_stderr)


def test_time_step_check_pairs_importance_sampled_batches(references):
    """With a proposal the check draws the same proposal on the half-step grid (its tables read per whole
    step): the change is within its standard error for Heun's step, whose bias is below the noise."""
    alpha = np.full((drift_game().steps, 1), -0.3)
    sol = sp.solve(drift_game(), X0, samples=50_000, seed=14, proposal=sp.importance.OpenLoop(alpha))
    check = sol.diagnostics["time_step"]
    assert abs(check["J"]["change"]) < Z * check["J"]["stderr"]
    assert abs(sol.value - references["linear"][0]) < Z * sol.value_stderr


A2 = np.array([[-1.0, 0.8], [-0.8, -1.0]])
B2 = np.array([0.3, 0.0])
X2 = np.array([0.2, -0.1])


def _rotating(x, t):
    """A coupled linear drift ``A2 x + B2``: a damped rotation pushed to the right.  Written with Python
    floats: a NumPy constant captured by a function traced in float32 (the estimate) and then in float64
    (the grid reference) trips a JAX bug (jax 0.10.2: ``make_jaxpr`` in float32, then a jit under
    ``jax.enable_x64``, fails to lower: docs/pde.md)."""
    return jnp.stack([-1.0 * x[0] + 0.8 * x[1] + 0.3, -0.8 * x[0] - 1.0 * x[1]])


def test_a_2d_game_with_a_coupled_linear_drift():
    """``dx = (A x + b) dt + 0.5 dw`` (A a damped rotation) on the square (−1, 1)², R_u = 1, R_v = 2 (λ = 0.5),
    η = 2: J and u* within Z standard errors of the 2-D Chebyshev reference (converged to 1e-10 at 32 nodes
    per axis), and the grid reference (``pde.solve``, central drift differences) second order."""
    game = sp.Game(f=_rotating, G_u=np.eye(2), G_v=np.eye(2), Sigma=0.5 * np.eye(2), R_u=np.eye(2),
                   R_v=2 * np.eye(2), safe_set=sp.sets.Box([-1.0, -1.0], [1.0, 1.0]), eta=2.0, T=1.0, dt=0.01)
    assert game.lam == pytest.approx(0.5)
    xi, grad = xi_box(lambda X: X @ A2.T + B2, 0.5 * np.eye(2), 0.5, 2.0, 1.0, X2, [-1, -1], [1, 1], N=32)
    J, u = -0.5 * np.log(xi), 0.5 * grad / xi
    sol = sp.solve(game, X2, samples=200_000, seed=15, proposal=None)
    assert abs(sol.value - J) < Z * sol.value_stderr, (sol.value, J, sol.value_stderr)
    assert np.all(np.abs(sol.u - u) < Z * sol.u_stderr), (sol.u, u, sol.u_stderr)
    errs = [abs(float(pde.solve(game, [(-1.0, 1.0)] * 2, (m, m)).value(X2, 0.0)) - J) for m in (41, 81)]
    assert errs[1] < errs[0] / 3, errs  # second order: a quarter (first order would halve it)


@pytest.mark.parametrize("scheme,order", [("upwind", 1), ("hybrid", 2)])
def test_pde_order_in_the_drift(references, scheme, order):
    """The 1-D grid reference converges at first order with upwinded drift and at second order with the
    default (central differences where the cell Péclet number is at most 1)."""
    J = references["linear"][0]
    errs = [abs(float(pde.solve(drift_game(), [(-1.0, 1.0)], (m,), drift_scheme=scheme, time_steps=400)
                      .value(X0, 0.0)) - J) for m in (201, 401)]
    assert errs[0] / errs[1] == pytest.approx(2.0**order, rel=0.25), errs
