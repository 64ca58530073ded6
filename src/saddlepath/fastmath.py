"""Vectorizable elementary functions for user dynamics.

XLA's CPU backend evaluates ``sin``/``cos`` with a slow generic routine (about
5 ns per element here, more than the rest of a unicycle step together).  These
float32 versions use Cody–Waite range reduction by π/2 (three parts with trailing
zero bits, so the reduction is exact for |x| < 1.2·10⁴ whether or not the compiler
fuses multiply–adds) and the Cephes minimax polynomials, all plain multiply–adds
that vectorize: absolute error below 1e-7 for ``|x| < 10⁴`` (tested compiled and
op by op), and below 1e-5 up to 6.4·10⁶ compiled (tests/test_fastmath.py).  The quadrant comes from the bits
of a shifted float, which holds it for ``|x| < 6.5·10⁶``; beyond, the result
is NaN (which the engine reports as non-finite dynamics), not a wrong number.
In float64 they defer to ``jnp.sin``/``jnp.cos``.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jax import lax

__all__ = ["sincos", "sin", "cos"]

# π/2 in three parts with trailing zero bits (Cephes sinf's split of π/4, doubled)
_DP1 = np.float32(1.5703125)
_DP2 = np.float32(4.837512969970703125e-4)
_DP3 = np.float32(7.54978995489188216e-8)
_TWO_OVER_PI = np.float32(0.6366197723675814)
_SHIFTER = np.float32(12582912.0)  # 1.5 · 2²³
_LIMIT = np.float32(6.5e6)  # |2x/π| < 2²² = 4.19·10⁶ (and 6.5e6 · 2/π = 4.14·10⁶)


def sincos(x):
    """``(sin x, cos x)`` by one shared range reduction."""
    x = jnp.asarray(x)
    if x.dtype != jnp.float32:
        return jnp.sin(x), jnp.cos(x)
    q = jnp.round(x * _TWO_OVER_PI)
    # the quadrant q mod 4 from the low bits of q + 1.5·2²³ (exact for |q| < 2²²), without a
    # float-to-int conversion and its saturation checks (five instructions per element)
    qi = lax.bitcast_convert_type(q + _SHIFTER, jnp.int32)
    r = ((x - q * _DP1) - q * _DP2) - q * _DP3  # exact products for |q| < 2¹³, with or without FMA
    z = r * r
    s = r + r * z * ((-1.9515295891e-4 * z + 8.3321608736e-3) * z - 1.6666654611e-1)
    c = 1.0 - 0.5 * z + z * z * ((2.443315711809948e-5 * z - 1.388731625493765e-3) * z + 4.166664568298827e-2)
    # quadrant qi mod 4: sin x = s, c, −s, −c and cos x = c, −s, −c, s; the sign by flipping the sign bit
    swap = (qi & 1) != 0
    sin_x = jnp.where(swap, c, s)
    cos_x = jnp.where(swap, s, c)
    sin_x = _flip(sin_x, (qi & 2) << 30)
    cos_x = _flip(cos_x, ((qi + 1) & 2) << 30)
    ok = jnp.abs(x) < _LIMIT  # beyond, the shifter loses the quadrant: NaN, never a wrong number
    return jnp.where(ok, sin_x, jnp.nan), jnp.where(ok, cos_x, jnp.nan)


def _flip(v, sign_bit):
    return lax.bitcast_convert_type(lax.bitcast_convert_type(v, jnp.int32) ^ sign_bit, jnp.float32)


def sin(x):
    return sincos(x)[0]


def cos(x):
    return sincos(x)[1]
