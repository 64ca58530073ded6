"""The decoupled game of N subsystems (issue 37, item 1): its product reference, checked against a 2-D grid
solve of the whole game, and plain path-integral estimates at 12 (and, with ``-m slow``, 32) dimensions
against it, within Z of the estimator's own standard errors."""

from __future__ import annotations

import numpy as np
import pytest

import saddlepath as sp
from saddlepath import pde
from saddlepath.examples.decoupled import Subsystem, decoupled, product_reference

Z = 4.0


def _start(n: int) -> np.ndarray:
    return 0.3 * np.cos(np.arange(n))  # spread over (−0.3, 0.3)


def test_the_product_is_the_whole_game_on_a_grid():
    """N = 2: the product of two 1-D grid solves against one 2-D grid solve of the whole game (an independent
    code path: the 2-D operator, boundary and interpolation), within the 2-D grid's own refinement error."""
    game = decoupled(2)
    x = np.array([0.2, -0.3])
    ref = product_reference(game, x)
    assert ref.exit_bound < 1e-12 and ref.grid_error < 1e-6
    coarse, fine = (pde.solve(game, [(-1.0, 1.0)] * 2, (m, m)) for m in (81, 161))
    J, J_coarse = float(fine.value(x, 0.0)), float(coarse.value(x, 0.0))
    assert abs(ref.J - J) <= abs(J - J_coarse) + ref.grid_error, (ref.J, J, J_coarse)
    u, v = fine.controls(x, 0.0)
    u_coarse, _ = coarse.controls(x, 0.0)
    np.testing.assert_allclose(ref.u, np.ravel(u), atol=float(np.max(np.abs(np.ravel(u) - np.ravel(u_coarse)))) + 1e-6)
    np.testing.assert_allclose(ref.v, np.ravel(v), rtol=0.01)


def test_assumption_one_is_checked_per_subsystem():
    with pytest.raises(ValueError, match="Assumption 1 needs sigma"):
        decoupled(1, lam=0.1, parts=[Subsystem(a=1.0, q=1.0, sigma=0.5)])


@pytest.mark.parametrize("n, samples, reliable", [(12, 20_000, True), pytest.param(32, 50_000, None, marks=pytest.mark.slow)])
def test_plain_estimate_in_many_dimensions(n, samples, reliable):
    """Plain weights stay healthy here (each coordinate leaves rarely): at 12 coordinates the verdict finds
    the estimate reliable; flagged or not, J, u* and v* are within Z standard errors of the product reference
    in every component."""
    game = decoupled(n)
    x = _start(n)
    ref = product_reference(game, x)
    sol = sp.solve(game, x, samples=samples, seed=0, proposal=None, time_step=False)
    assert sol.ess > 0.05 * samples
    # P*_fail ≈ e^-40 here: its standard error underflows, and the verdict must not read that as disagreement
    # at 32 coordinates plain weights keep a third of the paths (ESS share < SPREAD_ESS_FRACTION): a replicate of
    # them is no cross-check, so the verdict rightly asks for a differently placed sampler (docs: Many dimensions)
    if reliable is not None:
        assert sol.reliable is reliable, sol.warnings
    assert abs(sol.value - ref.J) < Z * sol.value_stderr + ref.grid_error, (sol.value, ref.J, sol.value_stderr)
    z_u = (sol.u - ref.u) / sol.u_stderr
    z_v = (sol.v - ref.v) / sol.v_stderr
    assert np.all(np.abs(z_u) < Z), z_u
    assert np.all(np.abs(z_v) < Z), z_v
