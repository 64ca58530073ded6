"""Game validation and the linearization constant λ of Assumption 1 (SPEC §2)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

import saddlepath as sp
from saddlepath import Game, LinearizationError
from saddlepath.sets import Box, Everywhere, HalfSpace


def base(**changes):
    """A valid 2-D single-agent game; ``changes`` override its fields."""
    kw = dict(safe_set=Box([-1.0, -1.0], [1.0, 1.0]), G_u=np.eye(2), Sigma=0.3 * np.eye(2), R_u=np.eye(2),
              eta=1.0, T=1.0, dt=0.1)
    kw.update(changes)
    return Game(**kw)


def test_base_game_is_valid():
    g = base()
    assert (g.n, g.m, g.l, g.k, g.steps) == (2, 2, 0, 2, 10)
    assert not g.has_adversary
    assert g.lam == pytest.approx(0.09, rel=1e-12)


# --------------------------------------------------------------- validation
@pytest.mark.parametrize(
    "changes, match",
    [
        # shapes
        (dict(G_u=np.ones((2, 1))), r"G_u returned shape \(2, 1\), expected \(2, 2\)"),
        (dict(R_u=np.eye(3)), r"G_u returned shape \(2, 2\), expected \(2, 3\)"),
        (dict(Sigma=np.ones((3, 2))), "disagree on the state dimension"),
        (dict(G_u=lambda x, t: jnp.eye(2), Sigma=lambda x, t: jnp.ones((3, 2)), state_dim=2),
         r"Sigma returned shape \(3, 2\), expected \(2, k\)"),
        (dict(G_u=np.ones((2, 2, 2))), "G_u must be a 2-D array"),
        (dict(f=lambda x, t: jnp.zeros(3)), r"f returned shape \(3,\), expected \(2\)"),
        (dict(V=lambda x, t: x), r"V returned shape \(2,\), expected \(\)"),
        (dict(psi=lambda x: x), r"psi returned shape \(2,\), expected \(\)"),
        (dict(G_v=np.eye(2), R_v=np.eye(1) * 4.0), r"G_v returned shape \(2, 2\), expected \(2, 1\)"),
        (dict(G_v=np.eye(2)), "G_v and R_v must be given together"),
        (dict(R_v=np.eye(2)), "G_v and R_v must be given together"),
        (dict(G_u=lambda x, t: jnp.eye(2), Sigma=lambda x, t: 0.3 * jnp.eye(2)), "state_dim"),
        # cost matrices
        (dict(R_u=-np.eye(2)), "R_u must be positive definite"),
        (dict(R_u=np.diag([1.0, 0.0])), "R_u must be positive definite"),
        (dict(R_u=np.array([[1.0, 2.0], [0.0, 1.0]])), "R_u must be symmetric"),
        (dict(R_u=np.ones((2, 3))), "R_u must be a square matrix"),
        (dict(R_u=np.array([[1.0, np.nan], [np.nan, 1.0]])), "R_u has non-finite entries"),
        (dict(G_v=np.eye(2), R_v=np.diag([1.0, -2.0])), "R_v must be positive definite"),
        # eta, horizon, step
        (dict(eta=0.0), "eta must be a finite positive number"),
        (dict(eta=-1.0), "eta must be a finite positive number"),
        (dict(eta=np.inf), "eta must be a finite positive number"),
        (dict(eta=np.nan), "eta must be a finite positive number"),
        (dict(dt=0.3), "does not divide the horizon"),
        (dict(dt=0.15), "does not divide the horizon"),
        (dict(dt=2.0), "does not divide the horizon"),
        (dict(dt=0.0), "dt must be positive"),
        (dict(dt=-0.1), "dt must be positive"),
        (dict(T=0.0), "T > t0"),
        (dict(t0=2.0), "T > t0"),
        # non-finite dynamics at construction
        (dict(f=lambda x, t: x / 0.0), "f returned non-finite values"),
        (dict(f=lambda x, t: jnp.full_like(x, jnp.nan)), "f returned non-finite values"),
        (dict(Sigma=lambda x, t: jnp.full((2, 2), jnp.inf)), "Sigma returned non-finite values"),
        (dict(G_u=lambda x, t: jnp.full((2, 2), jnp.nan)), "G_u returned non-finite values"),
        (dict(V=lambda x, t: jnp.inf * jnp.sum(x * x)), "V returned non-finite values"),
        (dict(psi=lambda x: jnp.log(-jnp.sum(x * x))), "psi returned non-finite values"),
        (dict(f=lambda x, t: undefined_name), "evaluating f"),  # noqa: F821 - raises inside f
        # the safe set must live in the state space
        (dict(safe_set=HalfSpace([1.0], 0.0, dims=(3,))),
         r"safe_set uses coordinates \[3\] but the state has dimension 2"),
        (dict(safe_set=Box([0.0, 0.0, 0.0], [1.0, 1.0, 1.0])), r"safe_set uses coordinates \[0, 1, 2\]"),
    ],
)
def test_invalid_game_raises_naming_the_problem(changes, match):
    with pytest.raises(ValueError, match=match):
        base(**changes)


def test_scalar_V_in_one_dimension_must_be_scalar():
    with pytest.raises(ValueError, match="V must return a scalar"):
        Game(safe_set=HalfSpace([1.0], 1.0), G_u=[[1.0]], Sigma=[[1.0]], R_u=1.0, eta=1.0, T=1.0, dt=0.1,
             V=lambda x, t: x ** 2)


def test_safe_set_type_checked():
    with pytest.raises(TypeError, match="SafeSet"):
        base(safe_set=lambda x: 1.0)


def test_time_dependent_callables_and_t0():
    g = base(f=lambda x, t: -x * t, t0=1.0, T=2.0, dt=0.25)
    assert g.steps == 4


# ----------------------------------------------------------------------- λ
@pytest.mark.parametrize(
    "gamma2, sigma, expected",
    [
        (2.0, 0.1, 0.02),  # the paper's Experiment 1 (SPEC §5: lambda = 0.02)
        (2.0, 0.3, 0.18),  # 9x the noise variance
        (7.0, 0.1, 0.01 / (1 - 1 / 7)),
        (3.0, 0.1, 0.015),
        (3.0, 0.2, 0.06),
        (1.5, 1.0, 3.0),
    ],
)
def test_unicycle_lambda(gamma2, sigma, expected):
    g = sp.examples.unicycle(gamma2=gamma2, sigma=sigma, nu=sigma)
    assert g.lam == pytest.approx(expected, rel=1e-9)
    assert g.lam == pytest.approx(sigma ** 2 / (1 - 1 / gamma2), rel=1e-9)


def test_unicycle_single_agent_lambda():
    # the unaware agent's problem: G_v = 0, so lambda = sigma^2
    g = sp.examples.unicycle(gamma2=3.0).without_adversary()
    assert not g.has_adversary
    assert g.lam == pytest.approx(0.01, rel=1e-9)


def test_lambda_first_asked_for_under_a_trace():
    # λ is checked with NumPy at sampled states: asked for inside jit it is still a plain float
    import jax

    g = sp.examples.unicycle(gamma2=3.0)
    assert float(jax.jit(lambda s: s * g.lam)(2.0)) == pytest.approx(0.03, rel=1e-6)
    assert isinstance(g.lam, float)


@pytest.mark.parametrize(
    "rv2, sigma2, expected",
    [(2.0, 0.2, 0.4), (2.0, 0.1, 0.2), (5.0, 0.2, 0.25), (1.25, 0.2, 1.0), (4.0, 0.3, 0.4)],
)
def test_pursuit_evasion_lambda(rv2, sigma2, expected):
    g = sp.examples.pursuit_evasion(rv2=rv2, sigma2=sigma2)
    assert g.lam == pytest.approx(expected, rel=1e-9)
    assert g.lam == pytest.approx(sigma2 / (1 - 1 / rv2), rel=1e-9)


@pytest.mark.parametrize(
    "build",
    [
        lambda: sp.examples.unicycle(gamma2=1.0),
        lambda: sp.examples.unicycle(gamma2=0.5),
        lambda: sp.examples.pursuit_evasion(rv2=1.0),
        lambda: sp.examples.pursuit_evasion(rv2=0.8),
    ],
)
def test_adversary_too_strong_raises(build):
    g = build()  # the game itself is well formed
    with pytest.raises(LinearizationError, match="adversary's control authority"):
        _ = g.lam


def test_linearization_error_is_value_error():
    assert issubclass(LinearizationError, ValueError)


@pytest.mark.parametrize(
    "changes",
    [
        # noise in the second coordinate, which no control reaches
        dict(G_u=np.array([[1.0], [0.0]]), R_u=1.0, Sigma=0.1 * np.eye(2)),
        dict(G_u=np.array([[1.0], [0.0]]), R_u=1.0, Sigma=np.array([[0.0], [0.1]])),
        # the same with an adversary acting on the first coordinate only
        dict(G_u=np.array([[1.0], [0.0]]), R_u=1.0, G_v=np.array([[1.0], [0.0]]), R_v=4.0, Sigma=0.1 * np.eye(2)),
    ],
)
def test_noise_outside_control_channels_raises(changes):
    with pytest.raises(LinearizationError, match="outside the control channels"):
        _ = base(**changes).lam


def test_control_channel_without_noise_raises():
    with pytest.raises(LinearizationError, match="carries no noise"):
        _ = base(Sigma=np.array([[0.1], [0.0]])).lam


def test_noise_not_proportional_raises():
    # unicycle with sigma != nu: Sigma Sigma^T = diag(0, 0, sigma^2, nu^2) is not a multiple of M
    with pytest.raises(LinearizationError, match="not a scalar multiple"):
        _ = sp.examples.unicycle(sigma=0.1, nu=0.2).lam


def test_zero_noise_raises():
    with pytest.raises(LinearizationError, match="Sigma is zero"):
        _ = base(Sigma=np.zeros((2, 2))).lam


def test_state_dependent_sigma_with_varying_lambda_raises():
    g = base(Sigma=lambda x, t: 0.3 * (1.0 + x[0] ** 2) * jnp.eye(2))
    with pytest.raises(LinearizationError, match="not constant"):
        _ = g.lam


def test_time_dependent_sigma_with_varying_lambda_raises():
    g = base(Sigma=lambda x, t: 0.3 * (1.0 + t) * jnp.eye(2))
    with pytest.raises(LinearizationError, match="not constant"):
        _ = g.lam


def test_state_dependent_but_consistent_lambda():
    # Sigma and G_u scale together: Sigma Sigma^T = 0.09 s(x)^2 = lambda * s(x)^2 / R_u with lambda = 0.18
    s = lambda x: 1.0 + x[0] ** 2
    g = Game(safe_set=Everywhere(), G_u=lambda x, t: s(x) * jnp.ones((1, 1)),
             Sigma=lambda x, t: 0.3 * s(x) * jnp.ones((1, 1)), R_u=2.0, eta=1.0, T=1.0, dt=0.1, state_dim=1)
    assert g.lam == pytest.approx(0.18, rel=1e-9)


@pytest.mark.parametrize(
    "changes, expected",
    [
        (dict(), 0.09),  # Sigma = 0.3 I, G_u = I, R_u = I
        (dict(R_u=np.diag([1.0, 4.0]), Sigma=np.diag([0.3, 0.15])), 0.09),  # sigma_i^2 = lambda / r_i
        (dict(R_u=2.0 * np.eye(2)), 0.18),
        # with an adversary: M = (1 - 1/4) I
        (dict(G_v=np.eye(2), R_v=4.0 * np.eye(2)), 0.09 / 0.75),
        # the noise may enter through a rotated channel: Sigma = G_u * 0.3 with a rotation G_u
        (dict(G_u=np.array([[0.6, -0.8], [0.8, 0.6]]), Sigma=0.3 * np.array([[0.6, -0.8], [0.8, 0.6]])), 0.09),
    ],
)
def test_lambda_of_constant_games(changes, expected):
    assert base(**changes).lam == pytest.approx(expected, rel=1e-9)


def test_one_dimensional_lambdas():
    one = dict(safe_set=HalfSpace([1.0], 1.0), G_u=[[1.0]], Sigma=[[0.3]], R_u=2.0, eta=1.0, T=1.0, dt=0.1)
    assert Game(**one).lam == pytest.approx(0.18, rel=1e-9)  # 0.09 = lambda / 2
    g = Game(**{**one, "R_u": 1.0}, G_v=[[1.0]], R_v=3.0)
    assert g.lam == pytest.approx(0.09 / (1 - 1 / 3), rel=1e-9)
    assert g.without_adversary().lam == pytest.approx(0.09, rel=1e-9)
    # one single-agent game per game, so its λ is checked once; replace() makes a new one
    assert g.without_adversary() is g.without_adversary()
    assert g.replace(eta=2.0).without_adversary() is not g.without_adversary()
