"""Vectorizable elementary functions for user dynamics.

XLA's CPU backend evaluates ``sin``/``cos`` with a slow generic routine (about
5 ns per element here, more than the rest of a unicycle step together).  These
float32 versions use Cody–Waite range reduction by π/2 and the Cephes minimax
polynomials, all plain multiply–adds that vectorize: maximum error about 1
ulp for ``|x| < 10³`` (checked in the tests).  In float64 they defer to
``jnp.sin``/``jnp.cos``.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

__all__ = ["sincos", "sin", "cos"]

_PIO2_HI = np.float32(1.5707963705062866)
_PIO2_LO = np.float32(-4.371139000186243e-08)
_TWO_OVER_PI = np.float32(0.6366197723675814)


def sincos(x):
    """``(sin x, cos x)`` by one shared range reduction."""
    x = jnp.asarray(x)
    if x.dtype != jnp.float32:
        return jnp.sin(x), jnp.cos(x)
    q = jnp.round(x * _TWO_OVER_PI)
    r = (x - q * _PIO2_HI) - q * _PIO2_LO
    z = r * r
    s = r + r * z * ((-1.9515295891e-4 * z + 8.3321608736e-3) * z - 1.6666654611e-1)
    c = 1.0 - 0.5 * z + z * z * ((2.443315711809948e-5 * z - 1.388731625493765e-3) * z + 4.166664568298827e-2)
    qi = q.astype(jnp.int32) & 3
    sin_x = jnp.where(qi == 0, s, jnp.where(qi == 1, c, jnp.where(qi == 2, -s, -c)))
    cos_x = jnp.where(qi == 0, c, jnp.where(qi == 1, -s, jnp.where(qi == 2, -c, s)))
    return sin_x, cos_x


def sin(x):
    return sincos(x)[0]


def cos(x):
    return sincos(x)[1]
