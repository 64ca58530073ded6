"""The arena of planar robots (issue 37, item 2): the pair constraint as a set, the game's Assumption 1, and
its decoupled limit (no pair constraint) against the exact product of 2-D grid solves, within Z of the
estimator's own standard errors; with ``-m slow``, the coupled game's default solve at its start against a
much larger plain run."""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import saddlepath as sp
from saddlepath.examples import START, get
from saddlepath.examples.arena import ARENA_START, arena, arena_reference, arena_start
from saddlepath.sets import Apart, Box

Z = 4.0


def test_apart_is_the_distance_to_the_pair_boundary():
    """(‖a − b‖ − r)/√2 at random states, against NumPy; the margin has its sign; the gradient is finite
    where the points meet."""
    s = Apart((0, 1), (3, 4), 0.3)
    x = np.random.default_rng(0).normal(size=(50, 5))
    d = np.linalg.norm(x[:, :2] - x[:, 3:], axis=1)
    got = np.array([float(s.signed_distance(jnp.asarray(r))) for r in x])
    np.testing.assert_allclose(got, (d - 0.3) / np.sqrt(2.0), rtol=1e-5, atol=1e-6)
    assert all(np.sign(float(s.margin(jnp.asarray(r)))) == np.sign(d_ - 0.3) for r, d_ in zip(x, d))
    g = jax.grad(s.signed_distance)(jnp.zeros(5))
    assert np.all(np.isfinite(np.asarray(g)))
    assert s.coords == frozenset({0, 1, 3, 4}) and s.key() == Apart([0, 1], [3, 4], 0.3).key()
    with pytest.raises(ValueError, match="same, non-zero number"):
        Apart((0, 1), (2,), 0.3)
    with pytest.raises(ValueError, match="distinct"):
        Apart((0, 1), (1, 2), 0.3)
    with pytest.raises(ValueError, match="distance must be positive"):
        Apart((0,), (1,), 0.0)


def test_the_arena_couples_the_robots_and_keeps_assumption_one():
    game = arena()
    assert game.n == 12 and game.lam == pytest.approx(1.0, rel=1e-12)
    assert get("arena").factory is arena and START["arena"] == ARENA_START and not get("arena").demo
    x = np.array(ARENA_START)
    assert game.safe_set.contains(x)
    for i, j in itertools.combinations(range(3), 2):  # two robots that meet leave the set
        y = x.copy()
        y[4 * j:4 * j + 2] = y[4 * i:4 * i + 2] + 0.1
        assert not game.safe_set.contains(y)
    assert isinstance(arena(separation=0.0).safe_set, Box)
    assert arena(eta=5.0).structure.key == game.structure.key  # equal arenas share compiled kernels
    assert len(arena_start(5)) == 20 and arena(robots=5).n == 20
    with pytest.raises(ValueError, match="Assumption 1 needs sigma"):
        arena(sigma=1.2)
    with pytest.raises(ValueError, match="separation"):
        arena(separation=-0.1)
    with pytest.raises(ValueError, match="exact only without the pair constraint"):
        arena_reference(game, x)


def test_the_decoupled_limit_matches_the_product_of_axis_solves():
    """No pair constraint, η = 40λ: plain estimates at 12 dimensions within Z standard errors of the product
    of six 2-D grid solves (Richardson-extrapolated; grid error and exit bound reported and small)."""
    game = arena(separation=0.0, eta=40.0)
    ref = arena_reference(game, ARENA_START, nodes=101)
    assert ref.exit_bound < 1e-12 and ref.grid_error < 1e-3
    sol = sp.solve(game, ARENA_START, samples=10_000, seed=0, proposal=None, time_step=False)
    assert sol.reliable, sol.warnings
    assert sol.ess > 0.3 * sol.samples
    assert abs(sol.value - ref.J) < Z * sol.value_stderr + ref.grid_error, (sol.value, ref.J, sol.value_stderr)
    z_u = (sol.u - ref.u) / sol.u_stderr
    assert np.all(np.abs(z_u) < Z), z_u


@pytest.mark.slow
def test_the_default_solve_at_the_coupled_start_agrees_with_a_large_plain_run():
    """The showcase's own start: the default solve (10⁴ paths, the verdict) is reliable and within Z combined
    standard errors of a 2·10⁵-path plain estimate from other seeds, in J, every u* and P*_fail."""
    game = arena()
    sol = sp.solve(game, ARENA_START, samples=10_000, seed=0)
    big = sp.solve(game, ARENA_START, samples=200_000, seed=1000, proposal=None, time_step=False)
    assert sol.reliable, sol.warnings
    assert abs(sol.value - big.value) < Z * np.hypot(sol.value_stderr, big.value_stderr)
    assert np.all(np.abs(sol.u - big.u) < Z * np.hypot(sol.u_stderr, big.u_stderr))
    assert abs(sol.failure_probability - big.failure_probability) < Z * np.hypot(
        sol.failure_probability_stderr, big.failure_probability_stderr)


def test_the_figure_marks_where_a_run_failed():
    """A robot at the wall is marked where it is; two robots that met at their midpoint; where the bridge
    found the exit between grid points (every constraint still holds), the one nearest to breaking."""
    from saddlepath.examples.arena import _failure_marks

    x = np.array(ARENA_START)
    at_wall = x.copy()
    at_wall[4:6] = (1.0, 0.2)
    assert _failure_marks(at_wall, 3, 1.0, 0.3) == [(1.0, 0.2)]
    met = x.copy()
    met[4:6] = x[0:2] + (0.1, 0.0)
    assert _failure_marks(met, 3, 1.0, 0.3) == [pytest.approx((x[0] + 0.05, x[1]))]
    near = x.copy()
    near[8:10] = (-0.2, 0.98)
    assert _failure_marks(near, 3, 1.0, 0.3) == [pytest.approx((-0.2, 0.98))]
