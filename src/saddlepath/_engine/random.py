"""Counter-based random numbers for the path engine.

Every number is a pure function of ``(key, path id, step, stream)``: a path's
noise does not depend on how the batch is split across devices, on which paths
were dropped after exiting, or on how many runs share a batch.  Results are
therefore the same across compaction (bit for bit, tested) and across device
counts and batch sizes up to floating-point rounding of differently vectorized
loops (tested to 1e-6); a resumed experiment re-forms the same batches, so it
repeats an uninterrupted one exactly (tested).

The hash is Chris Wellons' ``lowbias32`` (two multiply–xorshift rounds per
call): twice for each per-step key (a scalar, once per step for the whole
batch), once per number on the path id's Weyl sequence ``id·φ ⊕ key``; normals
come from the quantile transform (:func:`ndtri`).

Every purpose has its own key or stream, named in :class:`Stream` (the salts
:func:`derive_key` folds into a seed) and :class:`UniformStream` (the streams of
:func:`uniforms`).  :data:`GENERATOR` is the version of the numbers, recorded
with stored experiments; the docs' engine page has the versions' history.
"""

from __future__ import annotations

from enum import IntEnum

import jax.numpy as jnp
import numpy as np
from jax import lax

_GOLDEN = np.uint32(0x9E3779B9)

#: version of the random streams: recorded with stored experiments, which refuse to resume
#: runs that another generator made (see ``saddlepath.experiments.store``)
GENERATOR = 3


class Stream(IntEnum):
    """The salts :func:`derive_key` folds into a seed: one independent key per purpose.

    The values are part of the numbers a seed gives (changing one changes every result that
    uses it); a new purpose takes a new value."""

    SOLVE = 0x501  #: ``saddlepath.solve``'s paths
    CLOSED_LOOP_ESTIMATE = 0xE57  #: a closed loop's decisions (with the step index)
    CLOSED_LOOP_TRUE = 0x7E0  #: the true system's noise in a closed loop (with the step index)
    #: the decisions a closed loop makes between grid points (with the fine tick)
    CLOSED_LOOP_ESTIMATE_FINE = 0xE58
    #: the midpoints of the true system's Brownian path inside a step (with the refinement level)
    CLOSED_LOOP_BRIDGE = 0x7E1
    CALIBRATION = 0xCA1  #: the batch ``calibrate_eta`` reweights in η
    WARM_START_REFINE = 0x2EF1  #: a warm start's refinement iterations (with the iteration)
    WARM_START_WARMUP = 0x3A7B  #: a warm start's warm-up iterations (with the iteration)
    AUTO_PILOT = 0x4A11  #: the plain pilot batch of ``proposal="auto"``
    AUTO_REFINE = 0x4A12  #: the refinement iterations of ``proposal="auto"`` (with the iteration)
    AUTO_CHECK = 0x4A13  #: the check batches of ``proposal="auto"``'s samplers (with the sampler's index)
    #: the reliability verdict's own batches: checks of a given proposal or the plain estimator, and the
    #: further batches of ``samples="auto"`` (with the batch's sampler index and number)
    VERDICT = 0x5A1
    ITERATIVE_DESIGN = 0x1D51  #: the design paths of ``method="iterative"`` (the states it fits at)


class UniformStream(IntEnum):
    """The ``stream`` argument of :func:`uniforms` (disjoint from the normals' streams)."""

    BRIDGE_EXIT = 0  #: the Brownian-bridge exit test of a step (engine and true system)
    BRIDGE_EXIT_FINE = 1  #: the true system's bridge exit test of a part of a step (with the fine tick)
    RESAMPLE = 77  #: the systematic resampling offset of a warm start's replay (one per run)


def mix32(x):
    """lowbias32 finaliser: a bijection on uint32 with near-ideal avalanche."""
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x846CA68B)
    return x ^ (x >> 16)


#: seeds below this give the same numbers as every earlier version (they fold in as one word)
SEED_WORD = 2**32


def check_seed(seed) -> int:
    """``seed`` as a Python ``int``, or a ``ValueError`` naming the supported range.

    A seed is a non-negative integer (``int`` or a numpy integer; not a ``bool``, not a float),
    of any size: :func:`seed_key` folds all of its bits into the key.  Negative seeds are refused
    rather than wrapped (``-1`` would otherwise give the numbers of ``2**32 - 1``)."""
    if isinstance(seed, bool | np.bool_) or not isinstance(seed, int | np.integer):
        raise ValueError(f"seed must be a non-negative integer (0 <= seed; any size), got {seed!r} "
                         f"of type {type(seed).__name__}")
    seed = int(seed)
    if seed < 0:
        raise ValueError(f"seed must be a non-negative integer (0 <= seed; any size), got {seed}")
    return seed


def seed_words(seed) -> tuple[int, ...]:
    """The 32-bit words of a seed (checked by :func:`check_seed`), least significant first, as
    few as hold it: one word for ``0 <= seed < 2**32``, and a last word that is never zero."""
    seed = check_seed(seed)
    words = [seed & 0xFFFFFFFF]
    seed >>= 32
    while seed:
        words.append(seed & 0xFFFFFFFF)
        seed >>= 32
    return tuple(words)


def seed_key(seed, stream: int, *words: int) -> np.uint32:
    """The key of ``seed`` for one purpose (a :class:`Stream` and its further words, e.g. a step):
    the one place where a seed becomes a key.

    ``derive_key(seed, stream, *words)`` for ``0 <= seed < 2**32`` (the numbers of earlier
    versions, bit for bit); a larger seed appends its higher 32-bit words after ``words``, so every
    bit of it enters the key (two seeds ``2**32`` apart differ).  The salt stays in the second
    place for every seed, and the higher words, as few as hold the seed, come after the purpose's
    fixed number of words: different seeds give different word sequences (the keys themselves,
    32 bits, coincide with probability 2⁻³², as for any two seeds)."""
    low, *high = seed_words(seed)
    return derive_key(low, stream, *words, *high)


def derive_key(*words: int) -> np.uint32:
    """Fold integers (seed word, run, decision, purpose …), each in ``[0, 2**32)``, into one 32-bit
    key, on the host; a word outside that range is a ``ValueError`` (a seed goes through
    :func:`seed_key`, which splits it into words)."""
    h = np.uint32(0x243F6A88)
    with np.errstate(over="ignore"):
        for w in words:
            w = int(w)
            if not 0 <= w < SEED_WORD:
                raise ValueError(f"derive_key: each word must be in [0, 2**32), got {w} (pass seeds to seed_key)")
            w = np.uint32(w)
            h = _mix32_np(h ^ _mix32_np(w + _GOLDEN))
    return h


def _mix32_np(x: np.uint32) -> np.uint32:
    x = np.uint32(x)
    with np.errstate(over="ignore"):
        x ^= x >> np.uint32(16)
        x = np.uint32(x * np.uint32(0x7FEB352D))
        x ^= x >> np.uint32(15)
        x = np.uint32(x * np.uint32(0x846CA68B))
        x ^= x >> np.uint32(16)
    return x


def step_key(key, step, stream: int):
    """Per-(step, stream) scalar key; cheap, computed once per step for the whole batch."""
    s = jnp.asarray(step).astype(jnp.uint32)
    return mix32(mix32(key ^ jnp.uint32(((stream + 1) * 0x632BE5AB) & 0xFFFFFFFF)) + s * _GOLDEN)


def bits(skey, ids):
    """Uniform uint32 per path id for one step key: one ``lowbias32`` of ``id·φ ⊕ key``."""
    return mix32(ids * _GOLDEN ^ skey)


def to_unit(b, dtype):
    """uint32 -> uniform on the 23-bit grid ``(j + ½)/2²³`` inside the open interval (0, 1).

    23 bits, not 24: ``1 − 2⁻²⁵`` (the top of a 24-bit grid) rounds to 1.0 in
    float32 and would turn a normal into ±inf about once per 2²⁴ draws."""
    return ((b >> 9).astype(dtype) + 0.5) * dtype(1.0 / 8388608.0)


#: ``erfinv(x)/x`` as a polynomial in ``z = 2w/15.5 − 1``, ``w = −log(1 − x²)``, highest degree first
#: (fitted by ``scripts/fit_quantile.py``: Chebyshev least squares, relative weight, degree 14)
_QUANTILE_POLY = (0.005416586750278804, -0.007552852043057644, -0.01398863746519461, 0.029202562799425597,
                  -0.006002794481808047, -0.020215281017088922, 0.02949640182232014, -0.03976384284855901,
                  0.04347149433888484, -0.02174298953913596, -0.02930926210769773, 0.1183379154549348,
                  -0.31490208661271957, 1.3867185793680619, 2.617029506236259)


def ndtri(u):
    """Standard normal quantile of ``u`` on the uniform grid of :func:`to_unit`: ``√2 · erfinv(2u − 1)``.

    ``erfinv(x)/x`` is an analytic function of ``w = −log(1 − x²)``, and one
    polynomial of degree 14 in ``w`` covers the grid's whole range ``w ≤ 15.25``
    (normals up to 5.3 in magnitude): one logarithm (:func:`log_positive`) and 15 multiply–adds, no
    branch, where M. Giles' single-precision ``erfinv`` (GPU Computing Gems, 2011),
    which generators 1 and 2 used, evaluates two polynomials and a square root
    for every number and selects one.  Absolute error below 1e-6, tested
    against SciPy over all 2²³ points of the grid; outside the grid (``w`` above
    15.5, ``u`` within 2⁻²⁴ of 0 or 1) the polynomial is not fitted."""
    dtype = u.dtype
    w = -log_positive(4.0 * u * (1.0 - u))  # = −log(1 − x²), x = 2u − 1
    z = w * jnp.asarray(2.0 / 15.5, dtype) - 1.0
    p = jnp.asarray(_QUANTILE_POLY[0], dtype)
    for c in _QUANTILE_POLY[1:]:
        p = p * z + jnp.asarray(c, dtype)
    return jnp.asarray(np.sqrt(2.0), dtype) * p * (2.0 * u - 1.0)


_SQRT_HALF_BITS = 0x3F3504F3  # float32 bit pattern of √½
#: Cephes ``logf`` minimax coefficients of ``(log(1 + r) − r + r²/2) / r³`` on ``1 + r ∈ [√½, √2)``
_LOG_POLY = (7.0376836292e-2, -1.1514610310e-1, 1.1676998740e-1, -1.2420140846e-1, 1.4249322787e-1,
             -1.6668057665e-1, 2.0000714765e-1, -2.4999993993e-1, 3.3333331174e-1)


def log_positive(v):
    """Natural logarithm of positive, finite, normal numbers (float32; other dtypes: ``jnp.log``).

    The exponent and the mantissa are split on the bits, with the mantissa taken
    into ``[√½, √2)`` by offsetting the bits by those of ``√½`` (the musl ``logf``
    reduction), and ``log(1 + r)`` is the Cephes ``logf`` polynomial: fewer
    instructions than XLA's ``log``, which also handles zero, negative,
    infinite and NaN arguments.  Zero, subnormal, negative, infinite or NaN
    input gives a wrong finite number, so only call it where the argument is
    known to be a positive normal float (here: ``4u(1 − u)`` for ``u`` on the
    open 23-bit grid, at least 2.4e-7).  Relative error below 1e-7 (tested)."""
    v = jnp.asarray(v)
    if v.dtype != jnp.float32:
        return jnp.log(v)
    i = lax.bitcast_convert_type(v, jnp.int32) - jnp.int32(_SQRT_HALF_BITS)
    e = lax.shift_right_arithmetic(i, jnp.int32(23)).astype(jnp.float32)  # v = 2^e · m, m ∈ [√½, √2)
    m = lax.bitcast_convert_type((i & jnp.int32(0x007FFFFF)) + jnp.int32(_SQRT_HALF_BITS), jnp.float32)
    r = m - 1.0
    r2 = r * r
    p = jnp.float32(_LOG_POLY[0])
    for c in _LOG_POLY[1:]:
        p = p * r + jnp.float32(c)
    # log 2 split in two (Cephes): 0.693359375 is exact in a few bits, so e·ln2 adds without rounding
    return (r + (p * r * r2 - 0.5 * r2 + jnp.float32(-2.12194440e-4) * e)) + jnp.float32(0.693359375) * e


def normal_rows(key, ids, step, noise_dim: int, dtype) -> tuple:
    """Standard normals for one step: ``noise_dim`` arrays shaped like ``ids``, one per coordinate.

    Coordinate ``j`` uses stream ``j``; the normal is the quantile transform of
    a 23-bit uniform (tails truncated beyond about 5.3σ, probability 1e-7)."""
    return tuple(ndtri(to_unit(bits(step_key(key, step, j), ids), dtype)) for j in range(noise_dim))


#: the stream of the midpoint normals in :func:`refined_normal_rows` (disjoint from the normals' streams
#: ``0 … noise_dim − 1`` and the uniforms' ``1000 + …``)
LEVY_STREAM = 2000


def refined_normal_rows(key, ids, step, k0, noise_dim: int, dtype) -> tuple:
    """The normals of half-step ``step`` of paths that start at half-step ``k0``, from the Brownian path of
    the steps of twice the length that start there: Lévy's midpoint construction.  Half-steps ``k0 + 2i``
    and ``k0 + 2i + 1`` split the whole step ``c = k0 // 2 + i`` (whose normal is :func:`normal_rows` ``(key,
    ids, c)``, ``ε``) with an independent midpoint normal ``z``: ``(ε + z)/√2`` and ``(ε − z)/√2``.  They are
    i.i.d. standard normals, and their increments sum to the whole step's: a path on the half-step grid
    and the path of the whole steps see one Brownian motion (common random numbers)."""
    rel = jnp.asarray(step, jnp.int32) - jnp.asarray(k0, jnp.int32)
    coarse = jnp.asarray(k0, jnp.int32) // 2 + rel // 2
    sign = jnp.where(rel % 2 == 1, -1.0, 1.0).astype(dtype)
    whole = normal_rows(key, ids, coarse, noise_dim, dtype)
    mid = tuple(ndtri(to_unit(bits(step_key(key, coarse, LEVY_STREAM + j), ids), dtype)) for j in range(noise_dim))
    r = jnp.asarray(np.sqrt(0.5), dtype)
    return tuple((e + sign * z) * r for e, z in zip(whole, mid))


def step_normal_rows(key, ids, step, k0, noise_dim: int, dtype, refined: bool = False) -> tuple:
    """The engine's normals of ``step``: :func:`normal_rows`, or with ``refined`` the half-step normals of
    :func:`refined_normal_rows` (the time-step check's paths)."""
    if refined:
        return refined_normal_rows(key, ids, step, k0, noise_dim, dtype)
    return normal_rows(key, ids, step, noise_dim, dtype)


def normals(key, ids, step, noise_dim: int, dtype, axis: int = -1):
    """:func:`normal_rows` stacked on ``axis``."""
    return jnp.stack(normal_rows(key, ids, step, noise_dim, dtype), axis=axis)


def uniforms(key, ids, step, stream: int, dtype):
    """Uniforms in (0, 1) for one step, on a stream disjoint from the normals' (``stream``: a
    :class:`UniformStream`)."""
    return to_unit(bits(step_key(key, step, 1000 + stream), ids), dtype)
