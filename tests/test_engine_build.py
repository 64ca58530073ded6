"""How the engine is compiled on the CPU: each rollout loop as one function (see ``saddlepath._HOIST_OPTION``).

XLA compiles a ``while_loop`` into a single function only if its body holds no library
call (a reduction over a tiny axis, a small matrix product, a sort, a scatter).  The engine
writes those as explicit multiply-adds, and evaluates the user's one-state functions row by
row (:mod:`saddlepath._engine.soa`), so that a ``jnp.sum`` or ``A @ x`` there becomes adds too; a regression would not
change any result, only make every decision about 1.5× slower, so it is checked here on the
compiled program itself.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import saddlepath as sp
from saddlepath._engine.options import EngineOptions, compiler_options
from saddlepath._estimate.estimator import Estimator, pack_inputs
from saddlepath.sets import Ball, Box, HalfSpace

pytestmark = pytest.mark.skipif(jax.default_backend() != "cpu", reason="XLA:CPU compilation detail")


def compiled_text(game, samples=10_000):
    est = Estimator(game.structure, 1, samples, EngineOptions())
    packed = pack_inputs(np.zeros((1, game.n)), 0, np.zeros(1), np.ones(1, bool), 1, np.float32,
                         params=game.parameters().pack(np.float32))
    return est._run.lower(packed, est.zero_alpha).compile().as_text()


A2 = np.array([[0.0, 1.0], [-1.0, -0.2]])


def _games():
    two_d = dict(G_u=np.eye(2), Sigma=0.3 * np.eye(2), R_u=np.eye(2), eta=1.0, T=0.5, dt=0.01)
    return {
        "unicycle": sp.examples.unicycle(T=0.5),
        "pursuit-evasion (bridge, ball complement)": sp.examples.pursuit_evasion(T=0.5),
        "box with bridge": sp.Game(safe_set=Box([-1.0, -1.0], [1.0, 1.0]), **two_d),
        "half-plane and ball": sp.Game(safe_set=HalfSpace([1.0, 2.0], 1.0) & Ball([0.0, 0.0], 2.0), **two_d),
        # reductions and matrix products in the user's dynamics (evaluated row by row, saddlepath._engine.soa)
        "jnp.sum and A @ x in the dynamics": sp.Game(
            safe_set=Box([-1.0, -1.0], [1.0, 1.0]), f=lambda x, t: A2 @ x - 0.5 * x * jnp.sum(x * x),
            V=lambda x, t: jnp.linalg.norm(x), **two_d),
    }


@pytest.mark.parametrize("name", list(_games()))
def test_rollout_loops_compile_into_one_function_each(name):
    text = compiled_text(_games()[name])
    loops = text.count(" while(")
    assert loops >= 2  # one loop per compaction level
    assert text.count('xla_cpu_small_call="true"') == loops, name


def test_a_reduction_in_the_dynamics_changes_nothing():
    # jnp.sum over the state's coordinates, evaluated row by row (saddlepath._engine.soa), gives the
    # estimate of the same dynamics written with explicit adds
    kw = dict(safe_set=Box([-1.0, -1.0], [1.0, 1.0]), G_u=np.eye(2), Sigma=0.3 * np.eye(2), R_u=np.eye(2), eta=1.0,
              T=0.5, dt=0.01)
    g_sum = sp.Game(f=lambda x, t: -0.5 * x * jnp.sum(x * x), **kw)
    g_add = sp.Game(f=lambda x, t: -0.5 * x * (x[0] * x[0] + x[1] * x[1]), **kw)
    a, b = (sp.solve(g, [0.3, -0.2], samples=4000, seed=5, proposal=None, time_step=False) for g in (g_sum, g_add))
    np.testing.assert_allclose(a.u, b.u, rtol=1e-4, atol=1e-6)
    assert a.xi == pytest.approx(b.xi, rel=1e-5) and a.exit_fraction == b.exit_fraction


@pytest.mark.parametrize("flags, want", [
    ("", "--xla_backend_extra_options=" + sp._HOIST_OPTION),
    ("--xla_backend_extra_options=foo=1", "--xla_backend_extra_options=foo=1," + sp._HOIST_OPTION),
    ("--a --xla_backend_extra_options= --b", "--a --xla_backend_extra_options=" + sp._HOIST_OPTION + " --b"),
    ("--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=0",
     "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=0"),  # the user's value wins
])
def test_hoisting_option_joins_the_users_backend_options(flags, want):
    assert sp._with_hoisting(flags) == want


def test_cpu_vector_width_option():
    assert compiler_options(EngineOptions()) == {"xla_cpu_prefer_vector_width": 512}
    assert compiler_options(EngineOptions(cpu_vector_width=None)) is None
    with pytest.raises(ValueError, match="cpu_vector_width"):
        compiler_options(EngineOptions(cpu_vector_width=300))


@pytest.mark.skipif(len(jax.devices()) < 2, reason="needs two host devices")
def test_sharded_estimator_meets_the_other_devices_once():
    # the per-path results travel in one all-gather and every device reduces them itself
    # (the reductions over the sharded path axis were five dependent all-reduces, ~2.5 ms)
    text = compiled_text(sp.examples.unicycle(T=0.5))
    assert text.count(" all-gather(") == 1
    assert text.count(" all-reduce(") == 0 and text.count(" all-to-all(") == 0


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_packed_inputs_round_trip(dtype):
    from saddlepath._estimate.estimator import unpack_inputs

    x = np.array([[0.1, -2.5e-8, 3.0], [np.pi, 1e30, -0.0]], dtype)
    params = np.array([0.25, -3.0, 1e-7], dtype)
    packed = pack_inputs(x, 7, np.array([5, 2**32 - 1]), np.array([True, False]), 0xDEADBEEF, dtype, tau=0.125,
                         first=0.5, params=params)
    assert packed.dtype == np.uint32
    jdt = jnp.float64 if dtype == np.float64 else jnp.float32
    with jax.enable_x64(dtype == np.float64):
        out = jax.jit(lambda p: unpack_inputs(p, 2, 3, 2 if dtype == np.float64 else 1, jdt, 3))(packed)
        xs, k0, ids, active, key, (tau, first), ps = jax.tree.map(np.asarray, out)
    np.testing.assert_array_equal(xs, x)
    np.testing.assert_array_equal(ps, params)
    assert float(tau) == 0.125 and float(first) == 0.5
    assert xs.dtype == dtype and int(k0) == 7 and int(key) == 0xDEADBEEF
    np.testing.assert_array_equal(ids, [5, 2**32 - 1])
    np.testing.assert_array_equal(active, [True, False])


def test_float64_engine_agrees_with_float32():
    # the same streams in double precision (inputs packed as two words per coordinate)
    g = sp.examples.pursuit_evasion(T=0.5)
    a = sp.solve(g, [0.3, 0.3], samples=2000, seed=3, proposal=None, time_step=False)
    was = jax.config.jax_enable_x64
    try:
        b = sp.solve(g, [0.3, 0.3], samples=2000, seed=3, proposal=None,
                     engine=sp.EngineOptions(dtype="float64"), time_step=False)  # switches x64 on
    finally:
        jax.config.update("jax_enable_x64", was)
    assert abs(a.xi - b.xi) < 4.0 * a.xi_stderr
    assert np.all(np.abs(a.u - b.u) < 4.0 * a.u_stderr)


def test_estimator_call_rejects_wrong_shapes():
    # the packed input's layout is fixed when the estimator is built: a wrong shape is an error
    est = Estimator(sp.examples.pursuit_evasion(T=0.5).structure, 2, 100, EngineOptions()).bind(
        sp.examples.pursuit_evasion(T=0.5))
    with pytest.raises(ValueError, match="needs x"):
        est(np.zeros((2, 3)), 0, np.zeros(2), np.ones(2, bool), 1)
    with pytest.raises(ValueError, match="run_ids"):
        est(np.zeros((2, 2)), 0, np.zeros(3), np.ones(2, bool), 1)
