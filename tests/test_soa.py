"""The row-by-row evaluation of one-state functions (:mod:`saddlepath._engine.soa`) against ``jax.vmap``."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

import saddlepath as sp
from saddlepath._engine import soa
from saddlepath._engine.soa import soa_vmap

UNI, PE = sp.examples.unicycle(), sp.examples.pursuit_evasion()
A = np.array([[1.0, 0.0, 2.0], [0.0, 3.0, 0.0], [1.0, 1.0, 1.0]], np.float32)

CASES = {
    "unicycle drift": (UNI.drift, 4),
    "pursuit-evasion drift (a constant)": (PE.drift, 2),
    "unicycle margin": (lambda x, t: UNI.safe_set.margin(x), 4),
    "unicycle distance and gradient": (lambda x, t: jax.value_and_grad(UNI.safe_set.signed_distance)(x), 4),
    "ball complement distance and gradient": (lambda x, t: jax.value_and_grad(PE.safe_set.signed_distance)(x), 2),
    "constant matrix": (lambda x, t: A @ x + t, 3),
    "sum": (lambda x, t: -0.5 * x * jnp.sum(x * x), 3),
    "norm": (lambda x, t: jnp.linalg.norm(x) * x, 3),
    "index from a constant": (lambda x, t: x * x[jnp.int32(1)], 3),
    "outer product, transpose": (lambda x, t: (jnp.outer(x, x).T, jnp.flip(x)), 3),
    "matrix-valued (a noise matrix)": (lambda x, t: jnp.diag(x) * 0.1 + t, 3),
    "pytree out, a shared row": (lambda x, t: {"a": x[0], "b": (2 * x, jnp.zeros(2))}, 3),
    "a product in another dtype": (lambda x, t: lax.dot_general(
        x.astype(jnp.bfloat16), x.astype(jnp.bfloat16), (((0,), (0,)), ((), ())),
        preferred_element_type=jnp.float32), 3),
    "a stack of rows and constants": (lambda x, t: jnp.stack([x[0], 0.0, t, x[1] * 2.0]), 3),
    "max, where, integer ops": (lambda x, t: jnp.where(jnp.max(x) > 0, x, -x) * (x.astype(jnp.int32) % 3), 3),
}


@pytest.mark.parametrize("name", list(CASES))
def test_rows_equal_vmap(name):
    fn, n = CASES[name]
    x = jnp.asarray(np.random.default_rng(0).normal(size=(n, 37)), jnp.float32)
    want = jax.vmap(fn, in_axes=(1, None), out_axes=-1)(x, 0.3)
    got = jax.jit(soa_vmap(fn, (True, False)))(x, 0.3)
    assert soa.fallback_reason(fn, (True, False), jnp.zeros(n), jnp.float32(0.3)) is None  # the rows, not vmap
    assert jax.tree_util.tree_structure(got) == jax.tree_util.tree_structure(want)
    for g, w in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
        assert g.shape == w.shape and g.dtype == w.dtype
        # the same arithmetic up to the order of a sum's terms
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=2e-6, atol=1e-6)


def test_unknown_operations_fall_back_to_vmap(monkeypatch):
    fn = lambda x, t: jnp.sort(x) * t  # noqa: E731
    x = jnp.asarray(np.random.default_rng(1).normal(size=(3, 11)), jnp.float32)
    fell = []
    real = soa._Unsupported.__init__

    def spy(self, *a):
        fell.append(a)
        real(self, *a)

    monkeypatch.setattr(soa._Unsupported, "__init__", spy)
    got = soa_vmap(fn, (True, False))(x, 2.0)
    assert fell and "sort" in str(fell[0])
    np.testing.assert_array_equal(np.asarray(got), np.asarray(jax.vmap(fn, in_axes=(1, None), out_axes=-1)(x, 2.0)))


def test_rows_compile_without_interleaved_arrays_or_library_calls():
    # the point of the module: no (P, n) array and no dot or reduction in the compiled function
    fn = lambda x, t: A @ x - 0.5 * x * jnp.sum(x * x)  # noqa: E731
    x = jnp.zeros((3, 64), jnp.float32)
    text = jax.jit(soa_vmap(fn, (True, False))).lower(x, 0.0).as_text()
    vm = jax.jit(jax.vmap(fn, in_axes=(1, None), out_axes=-1)).lower(x, 0.0).as_text()
    assert "dot_general" in vm and "reduce" in vm  # what jax.vmap gives
    assert "dot_general" not in text and "reduce" not in text and "64x3" not in text


def test_a_python_scalar_stays_weakly_typed():
    fn = lambda x, t: x * t  # noqa: E731
    x = jnp.ones((2, 5), jnp.float16)
    assert soa_vmap(fn, (True, False))(x, 0.3).dtype == jax.vmap(fn, in_axes=(1, None), out_axes=-1)(x, 0.3).dtype


def test_wrong_argument_count():
    with pytest.raises(TypeError, match="expected 2 arguments"):
        soa_vmap(UNI.drift, (True, False))(jnp.zeros((4, 3)))


def test_the_librarys_own_functions_are_evaluated_row_by_row():
    """A silent fallback would cost speed only, so it is checked here: the examples' dynamics,
    costs and sets (with the gradients the bridge takes) need no jax.vmap."""
    from saddlepath.sets import Ball, Box, HalfSpace

    x4, x2, t = jnp.zeros(4), jnp.zeros(2), jnp.float32(0.0)
    sets2 = [PE.safe_set, Box([-1.0, -1.0], [1.0, 1.0]), HalfSpace([1.0, 2.0], 1.0) & Ball([0.0, 0.0], 2.0),
             Box([-1.0, -1.0], [1.0, 1.0]) - Ball([0.2, 0.0], 0.3)]
    cases = [(UNI.drift, (x4, t)), (UNI.state_cost, (x4, t)), (UNI.terminal_cost, (x4,)), (UNI.Sigma_at, (x4, t)),
             (UNI.safe_set.margin, (x4,)), (jax.value_and_grad(UNI.safe_set.signed_distance), (x4,)),
             (PE.drift, (x2, t)), (PE.state_cost, (x2, t)), (PE.terminal_cost, (x2,))]
    cases += [(jax.value_and_grad(s.signed_distance), (x2,)) for s in sets2] + [(s.margin, (x2,)) for s in sets2]
    for fn, args in cases:
        assert soa.fallback_reason(fn, (True,) + (False,) * (len(args) - 1), *args) is None, fn
    assert "sort" in soa.fallback_reason(lambda x: jnp.sort(x), (True,), x2)


def test_a_gradient_under_shard_map_is_evaluated_row_by_row():
    """The engine runs its loop under ``shard_map``, where a set's gradient carries placement operations
    (``reshard``); they once sent the bridge's gradient to jax.vmap, a (P, n) layout transposed every step
    (2-5x slower at 8 to 32 coordinates)."""
    from jax.sharding import Mesh, PartitionSpec

    from saddlepath.sets import Box

    if len(jax.devices()) < 2:
        pytest.skip("needs two host devices")
    mesh = Mesh(np.asarray(jax.devices()[:2]), ("paths",))
    fn = jax.value_and_grad(Box([-1.0] * 3, [1.0] * 3).signed_distance)
    reasons = []

    def local(x):
        reasons.append(soa.fallback_reason(fn, (True,), jnp.zeros(3)))
        d, g = soa_vmap(fn, (True,))(x)
        return jnp.concatenate([d[None], g])

    x = jnp.asarray(np.random.default_rng(0).uniform(-0.9, 0.9, (3, 8)), jnp.float32)
    out = jax.shard_map(local, mesh=mesh, in_specs=PartitionSpec(None, "paths"),
                        out_specs=PartitionSpec(None, "paths"))(x)
    d, g = jax.vmap(fn, in_axes=1, out_axes=-1)(x)
    assert reasons == [None], reasons
    np.testing.assert_allclose(np.asarray(out), np.concatenate([np.asarray(d)[None], np.asarray(g)]), rtol=1e-6)
