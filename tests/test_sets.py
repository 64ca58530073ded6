"""Safe sets: exact signed distances, composition, openness (boundary = outside)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import saddlepath as sp
from saddlepath.examples import UNICYCLE_OBSTACLES, UNICYCLE_OUTER
from saddlepath.sets import Ball, Box, Complement, Everywhere, HalfSpace, Intersection, Union

ABS = 1e-6  # float32 evaluation of exactly representable geometry


def sd(s, x):
    return float(s.signed_distance(jnp.asarray(x, jnp.float32)))


# --------------------------------------------------------------- primitives
@pytest.mark.parametrize(
    "x, expected",
    [
        ((0.5, 0.5), 0.5),  # centre
        ((0.2, 0.5), 0.2),  # nearest face x = 0
        ((0.5, 0.9), 0.1),  # nearest face y = 1
        ((2.0, 0.5), -1.0),  # outside a face
        ((2.0, 2.0), -np.sqrt(2.0)),  # outside a corner: Euclidean distance to (1, 1)
        ((-3.0, -4.0), -5.0),  # outside the corner (0, 0)
        ((1.0, 0.5), 0.0),  # on a face
        ((0.0, 0.0), 0.0),  # on a corner
    ],
)
def test_box_signed_distance(x, expected):
    assert sd(Box([0.0, 0.0], [1.0, 1.0]), x) == pytest.approx(expected, abs=ABS)


def test_box_acts_on_chosen_dims_only():
    b = Box([0.0, -1.0], [2.0, 1.0], dims=(1, 3))
    # coordinates 0 and 2 are ignored
    assert sd(b, (100.0, 0.5, -7.0, 0.0)) == pytest.approx(0.5, abs=ABS)
    assert sd(b, (0.0, 3.0, 0.0, 0.0)) == pytest.approx(-1.0, abs=ABS)
    assert b.coords == frozenset({1, 3})


@pytest.mark.parametrize(
    "x, expected",
    [
        ((1.0, 2.0), 0.5),  # centre
        ((1.0, 2.3), 0.2),
        ((1.0, 3.0), -0.5),
        ((4.0, 6.0), 0.5 - 5.0),  # distance 5 from the centre
        ((1.5, 2.0), 0.0),  # on the sphere
        ((1.0, 1.5), 0.0),
    ],
)
def test_ball_signed_distance(x, expected):
    assert sd(Ball([1.0, 2.0], 0.5), x) == pytest.approx(expected, abs=ABS)


@pytest.mark.parametrize(
    "x, expected",
    [
        ((0.0, 0.0), 1.0),  # {3x + 4y < 5}: distance 5/5
        ((3.0, 4.0), -4.0),  # (5 - 25)/5
        ((-3.0, -4.0), 6.0),  # (5 + 25)/5
        ((1.0, 0.5), 0.0),  # on the plane
    ],
)
def test_halfspace_signed_distance_uses_unit_normal(x, expected):
    assert sd(HalfSpace([3.0, 4.0], 5.0), x) == pytest.approx(expected, abs=ABS)


def test_halfspace_one_dimensional():
    h = HalfSpace([1.0], 0.7)  # x < 0.7
    assert sd(h, (0.2,)) == pytest.approx(0.5, abs=ABS)
    assert sd(h, (1.0,)) == pytest.approx(-0.3, abs=ABS)
    assert not h.contains(jnp.asarray([0.7], jnp.float32))


def test_everywhere():
    e = Everywhere()
    assert sd(e, (1e30, -1e30)) == np.inf
    assert e.contains([0.0, 0.0])
    assert e.coords == frozenset()


# ------------------------------------------------------------- compositions
A = Box([0.0, 0.0], [2.0, 2.0])
B = Ball([2.0, 2.0], 1.0)


@pytest.mark.parametrize(
    "s, x, expected",
    [
        # union = max of the members
        (A | B, (2.5, 2.5), 1.0 - np.sqrt(0.5)),
        (A | B, (0.5, 0.5), 0.5),
        (A | B, (3.5, 2.0), -0.5),
        # intersection = min
        (A & B, (1.5, 1.5), 1.0 - np.sqrt(0.5)),
        (A & B, (0.5, 0.5), 1.0 - np.sqrt(4.5)),
        # difference A - B = A & ~B
        (A - B, (0.5, 0.5), 0.5),
        (A - B, (1.5, 1.5), -(1.0 - np.sqrt(0.5))),
        (A - B, (2.0, 1.0), 0.0),  # on both boundaries
        # complement negates
        (~A, (3.0, 1.0), 1.0),
        (~A, (1.0, 1.5), -0.5),
    ],
)
def test_composition_signed_distance(s, x, expected):
    assert sd(s, x) == pytest.approx(expected, abs=ABS)


def test_composition_types_and_coords():
    assert isinstance(A | B, Union)
    assert isinstance(A & B, Intersection)
    assert isinstance(~A, Complement)
    assert ~~A is A
    assert (Box([0.0], [1.0], dims=(2,)) | HalfSpace([1.0], 0.0, dims=(0,))).coords == frozenset({0, 2})


def test_de_morgan_and_membership_at_random_points():
    C = HalfSpace([1.0, -1.0], 0.5)
    pts = np.random.default_rng(3).uniform(-1.0, 4.0, size=(200, 2)).astype(np.float32)
    ev = lambda s: np.asarray(jax.vmap(s.signed_distance)(jnp.asarray(pts)))
    np.testing.assert_array_equal(ev(~(A | B)), ev(~A & ~B))
    np.testing.assert_array_equal(ev(~(A & B)), ev(~A | ~B))
    inA, inB, inC = ev(A) > 0, ev(B) > 0, ev(C) > 0
    np.testing.assert_array_equal(ev((A | B) & C) > 0, (inA | inB) & inC)
    np.testing.assert_array_equal(ev(A - B - C) > 0, inA & ~inB & ~inC)


# ----------------------------------------------------- complement of a ball
def test_complement_of_ball_open_and_exact():
    s = ~Ball([0.0, 0.0], 0.1)  # pursuit-evasion: no capture while ||x|| > 0.1
    assert sd(s, (0.3, 0.3)) == pytest.approx(np.sqrt(0.18) - 0.1, abs=ABS)
    assert sd(s, (0.0, 0.0)) == pytest.approx(-0.1, abs=ABS)
    assert sd(s, (0.05, 0.0)) == pytest.approx(-0.05, abs=ABS)
    for boundary in [(0.1, 0.0), (0.0, -0.1)]:
        assert sd(s, boundary) == 0.0
        assert not s.contains(jnp.asarray(boundary, jnp.float32))
    assert s.contains(jnp.asarray([0.2, 0.0], jnp.float32))


def test_boundary_points_are_outside():
    box = Box([0.0, 0.0], [1.0, 1.0])
    for x in [(0.0, 0.5), (1.0, 0.5), (0.5, 0.0), (0.5, 1.0), (1.0, 1.0)]:
        assert sd(box, x) == 0.0
        assert not box.contains(jnp.asarray(x, jnp.float32))
    ball = Ball([0.0, 0.0], 1.0)
    assert not ball.contains(jnp.asarray([1.0, 0.0], jnp.float32))
    assert not HalfSpace([1.0, 0.0], 1.0).contains(jnp.asarray([1.0, 5.0], jnp.float32))
    # a closed obstacle: its boundary is outside the difference
    hole = box - Box([0.25, 0.25], [0.5, 0.5])
    assert not hole.contains(jnp.asarray([0.25, 0.3], jnp.float32))
    assert not hole.contains(jnp.asarray([0.5, 0.5], jnp.float32))
    assert hole.contains(jnp.asarray([0.6, 0.3], jnp.float32))


# ----------------------------------------------------------- unicycle set
@pytest.fixture(scope="module")
def unicycle_set():
    return sp.examples.unicycle().safe_set


# (p_x, p_y) -> inside?
UNICYCLE_POINTS = [
    ((-0.4, -0.4), True),  # the start
    ((0.0, 0.0), True),  # the target
    ((-0.15, -0.3), True),  # between the obstacles' x-ranges
    ((-0.25, -0.2), True),  # between obstacle 1 (y <= -0.25) and obstacle 2 (y >= -0.15)
    ((-0.05, -0.05), True),
    ((-0.49, 0.09), True),
    ((-0.25, -0.3), False),  # inside obstacle 1
    ((-0.2, -0.1), False),  # inside obstacle 2
    ((-0.3, -0.3), False),  # left edge of obstacle 1
    ((-0.2, -0.25), False),  # corner of obstacle 1
    ((-0.25, -0.4), False),  # bottom edge of obstacle 1
    ((-0.1, -0.15), False),  # corner of obstacle 2
    ((-0.2, 0.0), False),  # top edge of obstacle 2
    ((0.1, -0.2), False),  # outer boundary
    ((-0.5, -0.2), False),
    ((-0.2, 0.1), False),
    ((0.2, 0.0), False),  # outside the outer box
    ((-0.6, -0.6), False),
]


@pytest.mark.parametrize("p, inside", UNICYCLE_POINTS)
def test_unicycle_membership(unicycle_set, p, inside):
    for s, th in [(0.0, 0.0), (3.0, -2.0)]:  # speed and heading do not matter
        x = jnp.asarray([p[0], p[1], s, th], jnp.float32)
        assert unicycle_set.contains(x) is inside


@pytest.mark.parametrize(
    "p, expected",
    [
        ((-0.15, -0.2), 0.05),  # to obstacle 2's bottom edge y = -0.15 (obstacle 1's corner is 0.0707 away)
        ((-0.45, -0.3), 0.05),  # to the outer wall x = -0.5
        ((-0.25, -0.3), -0.05),  # 0.05 deep inside obstacle 1
        ((-0.05, -0.05), 0.05),  # to obstacle 2's right edge x = -0.1
        ((0.0, -0.45), 0.05),  # to the outer wall y = -0.5
    ],
)
def test_unicycle_signed_distance(unicycle_set, p, expected):
    assert sd(unicycle_set, (p[0], p[1], 0.0, 0.0)) == pytest.approx(expected, abs=ABS)


def test_unicycle_geometry_constants():
    assert UNICYCLE_OUTER == ((-0.5, -0.5), (0.1, 0.1))
    assert UNICYCLE_OBSTACLES == (((-0.3, -0.4), (-0.2, -0.25)), ((-0.3, -0.15), (-0.1, 0.0)))
    assert sp.examples.unicycle().safe_set.coords == frozenset({0, 1})


def test_signed_distance_under_jit_vmap_matches_pointwise(unicycle_set):
    pts = np.array([[p[0], p[1], 0.0, 0.0] for p, _ in UNICYCLE_POINTS], np.float32)
    batched = np.asarray(jax.jit(jax.vmap(unicycle_set.signed_distance))(jnp.asarray(pts)))
    np.testing.assert_array_equal(batched > 0, [inside for _, inside in UNICYCLE_POINTS])
    for row, d in zip(pts, batched, strict=True):
        assert d == pytest.approx(sd(unicycle_set, row), abs=1e-7)


# -------------------------------------------------------------- validation
@pytest.mark.parametrize(
    "build, match",
    [
        (lambda: Box([0.0, 0.0], [1.0]), "shape"),
        (lambda: Box([0.0, 1.0], [1.0, 1.0]), "hi > lo"),
        (lambda: Box([0.0], [1.0], dims=(0, 1)), "dims"),
        (lambda: Box([0.0, 0.0], [1.0, 1.0], dims=(2, 2)), "distinct"),
        (lambda: Box([0.0], [1.0], dims=(-1,)), "non-negative"),
        (lambda: Ball([0.0], 0.0), "radius must be positive"),
        (lambda: Ball([0.0], -1.0), "radius must be positive"),
        (lambda: HalfSpace([0.0, 0.0], 1.0), "non-zero"),
    ],
)
def test_invalid_sets_raise(build, match):
    with pytest.raises(ValueError, match=match):
        build()


# ------------------------------------------------------------ gradients
# the Brownian-bridge exit correction uses sigma_d = ||Sigma^T grad d||: every set's signed distance
# must have a finite gradient, the unit normal of the nearest face, strictly inside the set
@pytest.mark.parametrize(
    "s, x, grad",
    [
        (Box([-1.0], [1.0]), (0.3,), (-1.0,)),  # nearest face x = 1
        (Box([-1.0], [1.0]), (-0.3,), (1.0,)),
        (Box([0.0, 0.0], [1.0, 1.0]), (0.5, 0.9), (0.0, -1.0)),
        (Box([0.0, 0.0], [1.0, 1.0]), (2.0, 0.5), (-1.0, 0.0)),  # outside
        (Ball([0.0, 0.0], 1.0), (0.3, 0.4), (-0.6, -0.8)),
        (~Ball([0.0, 0.0], 0.1), (0.3, 0.4), (0.6, 0.8)),
        (HalfSpace([3.0, 4.0], 5.0), (0.0, 0.0), (-0.6, -0.8)),
        (Box([0.0, 0.0], [1.0, 1.0]) - Box([0.4, 0.4], [0.6, 0.6]), (0.3, 0.5), (-1.0, 0.0)),
        (Box([0.0, 0.0], [1.0, 1.0]) | Ball([2.0, 0.5], 0.5), (0.9, 0.5), (-1.0, 0.0)),
    ],
)
def test_signed_distance_gradient_is_the_unit_normal(s, x, grad):
    g = np.asarray(jax.grad(s.signed_distance)(jnp.asarray(x, jnp.float32)))
    np.testing.assert_allclose(g, grad, atol=1e-6)


def test_unicycle_signed_distance_gradient(unicycle_set):
    pts = jnp.asarray([[p[0], p[1], 0.1, 0.2] for p, inside in UNICYCLE_POINTS if inside], jnp.float32)
    g = np.asarray(jax.vmap(jax.grad(unicycle_set.signed_distance))(pts))
    # finite everywhere (at ties between faces, e.g. the start, min/max split the gradient)
    assert np.all(np.isfinite(g))
    np.testing.assert_array_equal(g[:, 2:], 0.0)  # speed and heading do not move the boundary
    # a unique nearest face: the unit normal
    for p, n in [((-0.15, -0.3), (1.0, 0.0)),  # obstacle 1's right face
                 ((-0.05, -0.05), (1.0, 0.0)),  # obstacle 2's right face
                 ((-0.45, -0.3), (1.0, 0.0)),  # outer wall x = -0.5
                 ((0.0, -0.45), (0.0, 1.0))]:  # outer wall y = -0.5
        gx = np.asarray(jax.grad(unicycle_set.signed_distance)(jnp.asarray([p[0], p[1], 0.0, 0.0], jnp.float32)))
        np.testing.assert_allclose(gx, [n[0], n[1], 0.0, 0.0], atol=1e-6)


def test_the_room_of_your_own_game_plays():
    """The fast counterpart of docs/your-own-game.md's room block (a ``slow-test`` block: its default solve
    plans a proposal around the pillar): the same game, its λ and membership, and a plain solve whose
    paths exit through the pillar as well as the walls."""
    room = Box([-1.0, -1.0], [1.0, 1.0]) - Ball([0.4, 0.0], 0.2)
    game = sp.Game(f=lambda x, t: -0.5 * x, G_u=np.eye(2), G_v=np.eye(2), Sigma=0.4 * np.eye(2), R_u=np.eye(2),
                   R_v=3.0 * np.eye(2), V=lambda x, t: jnp.sum(x ** 2), safe_set=room, eta=2.0, T=1.0, dt=0.02)
    assert game.lam == pytest.approx(0.16 * 1.5, rel=1e-6)  # Σ Σᵀ = λ (R_u⁻¹ − R_v⁻¹) = λ (1 − 1/3)
    assert room.contains([0.0, 0.0]) and not room.contains([0.4, 0.1])
    sol = sp.solve(game, [0.1, 0.0], samples=500, seed=1, proposal=None, time_step=False)
    assert sol.u.shape == (2,) and np.all(np.isfinite(sol.u)) and 0 < sol.exit_fraction < 1
    assert sol.u[0] < -3 * sol.u_stderr[0]  # pushed away from the pillar, to the left of the start
