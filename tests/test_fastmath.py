"""The vectorizable float32 ``sin``/``cos`` (:mod:`saddlepath.fastmath`) against NumPy's float64 ones."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from saddlepath import fastmath


def _errors(hi, compiled=True, n=400_000):
    rng = np.random.default_rng(0)
    x = np.concatenate([np.linspace(-hi, hi, n + 1), rng.uniform(-hi, hi, n)]).astype(np.float32)
    # the quadrant boundaries k·π/4 themselves (where the branches meet)
    k = np.arange(-int(hi / (np.pi / 4)), int(hi / (np.pi / 4)) + 1)[:: max(1, int(hi) // 100)]
    x = np.concatenate([x, (k * np.pi / 4).astype(np.float32)])
    if compiled:
        s, c = jax.jit(fastmath.sincos)(jnp.asarray(x))
    else:  # op by op: no fused multiply-adds, so the range reduction must be exact by itself
        with jax.disable_jit():
            s, c = fastmath.sincos(jnp.asarray(x))
    s, c = np.asarray(s, float), np.asarray(c, float)
    return np.max(np.abs(s - np.sin(x.astype(float)))), np.max(np.abs(c - np.cos(x.astype(float))))


@pytest.mark.parametrize("hi, compiled, tol", [(4.0, True, 1e-7), (4.0, False, 1e-7), (1e4, True, 1e-7),
                                               (1e4, False, 1e-7), (1e5, True, 1e-7), (6.4e6, True, 1e-5)])
def test_sincos_accuracy(hi, compiled, tol):
    # measured: 8.2e-8/9.2e-8 (|x| < 4), 9.2e-8 (1.2·10⁴, both ways), 9.2e-8 compiled and 9.6e-7 op by
    # op (10⁵), 7.2e-6 compiled (6.4·10⁶)
    es, ec = _errors(hi, compiled)
    assert es < tol and ec < tol


def test_sincos_is_nan_outside_its_range_never_wrong():
    x = jnp.asarray([6.6e6, -1e7, 3e38, np.inf, -np.inf, np.nan], jnp.float32)
    s, c = jax.jit(fastmath.sincos)(x)
    assert np.all(np.isnan(np.asarray(s))) and np.all(np.isnan(np.asarray(c)))


def test_sin_cos_and_float64():
    x = jnp.asarray([0.3, -2.0, 7.5], jnp.float32)
    np.testing.assert_array_equal(np.asarray(fastmath.sin(x)), np.asarray(fastmath.sincos(x)[0]))
    np.testing.assert_array_equal(np.asarray(fastmath.cos(x)), np.asarray(fastmath.sincos(x)[1]))
    xd = np.asarray([0.3, -2.0], np.float64)
    with jax.enable_x64(True):
        s, c = fastmath.sincos(jnp.asarray(xd))
        assert s.dtype == jnp.float64
        np.testing.assert_allclose(np.asarray(s), np.sin(xd), rtol=1e-15)
        np.testing.assert_allclose(np.asarray(c), np.cos(xd), rtol=1e-15)
