"""Counter-based random numbers for the rollout engine.

Every number is a pure function of ``(key, path id, step, stream)``: a path's
noise does not depend on how the batch is split across devices, on which paths
were dropped after exiting, or on how many runs share a batch.  That is what
makes results reproducible bit for bit across device counts and resumable runs.

The hash is Chris Wellons' ``lowbias32`` (two multiply–xorshift rounds per
call), applied twice per number; normals come from Box–Muller pairs.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

_GOLDEN = np.uint32(0x9E3779B9)


def mix32(x):
    """lowbias32 finaliser: a bijection on uint32 with near-ideal avalanche."""
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x846CA68B)
    return x ^ (x >> 16)


def derive_key(*words: int) -> np.uint32:
    """Fold integers (seed, run, decision, purpose …) into one 32-bit key, on the host."""
    h = np.uint32(0x243F6A88)
    with np.errstate(over="ignore"):
        for w in words:
            w = np.uint32(int(w) & 0xFFFFFFFF)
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
    """Uniform uint32 per path id for one step key."""
    return mix32(mix32(ids * _GOLDEN ^ skey) + skey)


def to_unit(b, dtype):
    """uint32 -> uniform in the open interval (0, 1)."""
    return ((b >> 8).astype(dtype) + 0.5) * dtype(1.0 / 16777216.0)


def normals(key, ids, step, k: int, dtype):
    """Standard normals of shape ``ids.shape + (k,)`` for one step."""
    cols = []
    for j in range((k + 1) // 2):
        u1 = to_unit(bits(step_key(key, step, 2 * j), ids), dtype)
        u2 = to_unit(bits(step_key(key, step, 2 * j + 1), ids), dtype)
        r = jnp.sqrt(-2.0 * jnp.log(u1))
        a = dtype(2.0 * np.pi) * u2
        cols.append(r * jnp.cos(a))
        cols.append(r * jnp.sin(a))
    return jnp.stack(cols[:k], axis=-1)


def uniforms(key, ids, step, stream: int, dtype):
    """Uniforms in (0, 1) for one step, on a stream disjoint from the normals'."""
    return to_unit(bits(step_key(key, step, 1000 + stream), ids), dtype)
