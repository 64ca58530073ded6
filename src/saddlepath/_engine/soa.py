"""A user's one-state function evaluated on a batch laid out one coordinate per row.

The engine keeps its batch as structure of arrays: a state batch is ``(n, P)``,
one contiguous row per coordinate.  ``jax.vmap`` of a function written for one
state (``f(x)`` with ``x`` of shape ``(n,)``) puts the batch first: every
``jnp.stack`` or ``concatenate`` in the function becomes a ``(P, n)`` array, which
XLA's CPU backend writes interleaved and computes once per output element (the
unicycle's ``sin``/``cos`` twice per path, measured 6–8 % of a decision); a
``jnp.sum`` or an ``A @ x`` becomes a reduction or a small matrix product over a
tiny axis, a library call that keeps the rollout loop from compiling into one
function (about 1.5× slower).

:func:`soa_vmap` evaluates the function's jaxpr instead with each batched value of
per-state shape ``S`` held as an array of ``S``'s entries, each a ``(P,)`` row:
elementwise operations act row by row, slicing, reshaping, stacking and padding
rearrange rows, and reductions and small matrix products become explicit
multiply-adds.  The result is the same arithmetic as the vmapped function,
element by element, up to the order of the terms in a sum, except that a product
with a constant exact zero is left out (so an infinite or NaN coordinate times a
zero entry of a constant matrix gives no NaN; the engine still flags a state
that turns non-finite).  Where the function uses an operation
this evaluator does not know (a sort, a gather with traced indices, a loop …),
or its per-state arrays are large, it falls back to ``jax.vmap``.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.extend.core import Literal

__all__ = ["fallback_reason", "soa_vmap"]

#: most entries of a per-state array held row by row; larger ones fall back to ``jax.vmap``
MAX_ENTRIES = 256

_ELEMENTWISE = {
    "abs", "acos", "acosh", "add", "add_any", "and", "asin", "asinh", "atan", "atan2", "atanh", "cbrt", "ceil",
    "clamp", "convert_element_type", "copy", "copy_p", "cos", "cosh", "div", "eq", "erf", "erf_inv", "erfc", "exp",
    "exp2", "expm1", "floor", "ge", "gt", "integer_pow", "is_finite", "le", "lgamma", "digamma", "log", "log1p",
    "logistic", "lt", "max", "min", "mul", "ne", "neg", "nextafter", "not", "or", "pow", "reduce_precision", "rem",
    "round", "rsqrt", "select_n", "shift_left", "shift_right_arithmetic", "shift_right_logical", "sign", "sin",
    "sinh", "sqrt", "square", "sub", "tan", "tanh", "xor", "population_count", "clz", "stop_gradient",
}
_REDUCERS = {"reduce_sum": lax.add, "reduce_max": lax.max, "reduce_min": lax.min, "reduce_prod": lax.mul,
             "reduce_and": lax.bitwise_and, "reduce_or": lax.bitwise_or}
#: operations that only say where a value lies on the devices: identities on one device's rows
_PLACEMENT = {"reshard", "mesh_cast", "pvary", "sharding_constraint"}
_CALLS = {"pjit": "jaxpr", "jit": "jaxpr", "closed_call": "call_jaxpr", "core_call": "call_jaxpr",
          "custom_jvp_call": "call_jaxpr", "custom_vjp_call": "call_jaxpr", "custom_vjp_call_jaxpr": "fun_jaxpr",
          "remat": "jaxpr", "remat2": "jaxpr", "checkpoint": "jaxpr"}


class _Unsupported(Exception):
    pass


class _Rows:
    """A batched value: an object array of the per-state shape whose entries are ``(P,)`` rows."""

    __slots__ = ("a",)

    def __init__(self, a: np.ndarray):
        self.a = a


def _is_concrete(v) -> bool:
    return not isinstance(v, jax.core.Tracer)


def soa_vmap(fn: Callable, batched: tuple[bool, ...]) -> Callable:
    """``fn`` vectorized over the last axis of its batched arguments and of all its results.

    ``batched[i]`` says whether argument ``i`` carries a batch (shape ``S + (P,)``
    for a per-state shape ``S``) or is shared by the whole batch.  The call
    ``soa_vmap(fn, batched)(*args)`` equals ``jax.vmap(fn, in_axes=…, out_axes=-1)``
    with ``in_axes`` the last axis for batched arguments and ``None`` otherwise, in
    value (a gradient of ``fn`` taken inside ``fn`` is part of its jaxpr and fine).
    Differentiating *through* the result is not supported: the function's calls are
    inlined, so a ``custom_jvp``/``custom_vjp`` rule in it would be lost.  The engine
    never differentiates its rollouts."""
    batched = tuple(bool(b) for b in batched)
    in_axes = tuple(-1 if b else None for b in batched)
    vmapped = jax.vmap(fn, in_axes=in_axes, out_axes=-1)

    def call(*args):
        if len(args) != len(batched):
            raise TypeError(f"expected {len(batched)} arguments, got {len(args)}")
        args = [jnp.asarray(a) for a in args]
        P = next(a.shape[-1] for a, b in zip(args, batched) if b)
        one = [jax.ShapeDtypeStruct(a.shape[:-1] if b else a.shape, a.dtype, weak_type=a.weak_type)
               for a, b in zip(args, batched)]
        closed, out_shape = jax.make_jaxpr(fn, return_shape=True)(*one)
        try:
            leaves = _by_rows(closed, batched, args, P)
        except Exception:  # noqa: BLE001  an operation it does not know, or a case it gets wrong: vmap
            return vmapped(*args)  # (and vmap raises the function's own errors, if any)
        return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(out_shape), leaves)

    call.__wrapped__ = fn
    return call


def fallback_reason(fn: Callable, batched: tuple[bool, ...], *args) -> str | None:
    """Why :func:`soa_vmap` would fall back to ``jax.vmap`` for ``fn`` on ``args`` (one state's
    shapes, as ``fn`` takes them), or ``None`` if it evaluates ``fn`` row by row."""
    P = 2
    batched_args = [jnp.broadcast_to(jnp.asarray(a)[..., None], jnp.shape(a) + (P,)) if b else jnp.asarray(a)
                    for a, b in zip(args, batched)]
    one = [jax.ShapeDtypeStruct(jnp.shape(a), jnp.result_type(a)) for a in args]  # traced as soa_vmap traces it
    closed = jax.make_jaxpr(fn)(*one)
    try:
        jax.make_jaxpr(lambda *a: _by_rows(closed, batched, a, P))(*batched_args)
    except _Unsupported as e:
        return str(e) or "unsupported"
    except Exception as e:  # noqa: BLE001  (soa_vmap falls back on any error)
        return f"{type(e).__name__}: {e}"
    return None


def _by_rows(closed, batched, args, P: int) -> list:
    """The flat results of ``closed`` (one state's jaxpr) on batched ``args``, evaluated row by row."""
    ins = [_to_rows(a) if b else a for a, b in zip(args, batched)]
    outs = _eval(closed.jaxpr, closed.consts, ins, P)
    return [_from_rows(o, P, v.aval) for o, v in zip(outs, closed.jaxpr.outvars)]


def _to_rows(a) -> _Rows:
    shape = a.shape[:-1]
    if math.prod(shape) > MAX_ENTRIES:
        raise _Unsupported(f"per-state array of shape {shape}")
    rows = np.empty(shape, dtype=object)
    for idx in np.ndindex(*shape):
        rows[idx] = a[idx]
    return _Rows(rows)


def _from_rows(v, P: int, aval):
    if not isinstance(v, _Rows):  # shared by the whole batch
        v = jnp.asarray(v, aval.dtype)
        return jnp.broadcast_to(v[..., None], v.shape + (P,))
    flat = [_row(r, P, aval.dtype) for r in v.a.reshape(-1)]  # an entry may be a shared constant
    return flat[0] if v.a.ndim == 0 else jnp.stack(flat).reshape(v.a.shape + (P,))


def _as_object(v) -> np.ndarray:
    """Entries of a shared value as an object array of ``(P,)`` rows (or concrete scalars)."""
    if isinstance(v, _Rows):
        return v.a
    shape = np.shape(v)
    if math.prod(shape) > MAX_ENTRIES:
        raise _Unsupported(f"shared array of shape {shape}")
    out = np.empty(shape, dtype=object)
    arr = np.asarray(v) if _is_concrete(v) else v  # concrete entries stay concrete (zeros are skipped)
    for idx in np.ndindex(*shape):
        out[idx] = arr[idx]
    return out


def _row(e, P: int, dtype):
    """One entry as a ``(P,)`` row of ``dtype``."""
    if isinstance(e, jax.Array) and e.shape == (P,) and not _is_concrete(e):
        return e if e.dtype == dtype else lax.convert_element_type(e, dtype)
    e = jnp.asarray(e, dtype)
    return e if e.shape == (P,) else lax.broadcast_in_dim(e, (P,), ())


def _read(env, v):
    if isinstance(v, Literal):
        return np.asarray(v.val, v.aval.dtype)
    return env[v]


def _eval(jaxpr, consts, args, P: int) -> list:
    env = {}
    for v, c in zip(jaxpr.constvars, consts):
        env[v] = c
    for v, a in zip(jaxpr.invars, args):
        env[v] = a
    for eqn in jaxpr.eqns:
        ins = [_read(env, v) for v in eqn.invars]
        name = eqn.primitive.name
        if not any(isinstance(i, _Rows) for i in ins):
            params = eqn.primitive.get_bind_params(eqn.params)
            if all(_is_concrete(i) for i in ins) and name not in _CALLS:
                with jax.ensure_compile_time_eval():  # shared constants stay concrete (zeros are skipped)
                    outs = eqn.primitive.bind(*ins, **params)
            else:
                with eqn.ctx.manager:
                    outs = eqn.primitive.bind(*ins, **params)
            outs = outs if eqn.primitive.multiple_results else [outs]
        elif name in _CALLS:
            sub = eqn.params.get(_CALLS[name])
            if sub is None:
                raise _Unsupported(f"{name} without {_CALLS[name]}")
            if hasattr(sub, "jaxpr"):
                outs = _eval(sub.jaxpr, sub.consts, ins, P)
            else:
                outs = _eval(sub, (), ins, P)
        else:
            outs = [_rule(eqn, ins, P)]
        for v, o in zip(eqn.outvars, outs):
            env[v] = o
    return [_read(env, v) for v in jaxpr.outvars]


def _rule(eqn, ins, P: int):
    name, p = eqn.primitive.name, eqn.params
    out_aval = eqn.outvars[0].aval
    dtypes = [getattr(v.aval, "dtype", None) for v in eqn.invars]
    if len(eqn.outvars) != 1:
        raise _Unsupported(name)
    if name in _ELEMENTWISE or (name == "bitcast_convert_type" and out_aval.shape == eqn.invars[0].aval.shape):
        arrs = [_as_object(i) for i in ins]
        shape = out_aval.shape
        arrs = [np.broadcast_to(a, shape) for a in arrs]
        out = np.empty(shape, dtype=object)
        for idx in np.ndindex(*shape):
            out[idx] = eqn.primitive.bind(*[_row(a[idx], P, d) for a, d in zip(arrs, dtypes)], **p)
        return _Rows(out)
    a = _as_object(ins[0])
    if name in _PLACEMENT:  # where a value lies (a gradient under shard_map has these): rows stay as they are
        return _Rows(a)
    if name == "slice":
        st = p["strides"] or (1,) * a.ndim
        return _Rows(a[tuple(slice(s, e, k) for s, e, k in zip(p["start_indices"], p["limit_indices"], st))].copy())
    if name == "dynamic_slice":
        idx = ins[1:]
        if not all(_is_concrete(i) and not isinstance(i, _Rows) for i in idx):
            raise _Unsupported("dynamic_slice with traced indices")
        sizes = p["slice_sizes"]
        starts = [int(np.clip(int(i), 0, d - s)) for i, d, s in zip(idx, a.shape, sizes)]
        return _Rows(a[tuple(slice(s, s + n) for s, n in zip(starts, sizes))].copy())
    if name == "squeeze":
        return _Rows(np.squeeze(a, axis=tuple(p["dimensions"])) if p["dimensions"] else a)
    if name == "expand_dims":
        return _Rows(np.expand_dims(a, tuple(p["dimensions"])))
    if name == "reshape":
        if p.get("dimensions") not in (None, ()):
            raise _Unsupported("reshape with dimensions")
        return _Rows(a.reshape(p["new_sizes"]))
    if name == "broadcast_in_dim":
        shape, dims = tuple(p["shape"]), tuple(p["broadcast_dimensions"])
        expanded = a.reshape([a.shape[dims.index(i)] if i in dims else 1 for i in range(len(shape))])
        return _Rows(np.array(np.broadcast_to(expanded, shape)))
    if name == "transpose":
        return _Rows(np.transpose(a, p["permutation"]).copy())
    if name == "rev":
        return _Rows(np.flip(a, axis=tuple(p["dimensions"])).copy())
    if name in ("concatenate", "stack"):
        arrs = [_as_object(i) for i in ins]
        f = np.concatenate if name == "concatenate" else np.stack
        return _Rows(f(arrs, axis=p["dimension"] if name == "concatenate" else p["axis"]))
    if name == "pad":
        if isinstance(ins[1], _Rows):
            raise _Unsupported("batched padding value")
        pad_val = ins[1]
        out = a
        for ax, (lo, hi, interior) in enumerate(p["padding_config"]):
            lo, hi, interior = int(lo), int(hi), int(interior)
            if interior or lo < 0 or hi < 0:
                raise _Unsupported("pad with interior or negative padding")
            width = [(0, 0)] * out.ndim
            width[ax] = (lo, hi)
            out = np.pad(out, width, mode="constant", constant_values=None)
            fill = tuple(slice(None) if i != ax else slice(0, lo) for i in range(out.ndim))
            out[fill] = pad_val
            fill = tuple(slice(None) if i != ax else slice(out.shape[ax] - hi, None) for i in range(out.ndim))
            out[fill] = pad_val
        return _Rows(out)
    if name in _REDUCERS:
        op, axes = _REDUCERS[name], tuple(p["axes"])
        keep = [i for i in range(a.ndim) if i not in axes]
        moved = np.transpose(a, keep + list(axes))
        flat = moved.reshape(moved.shape[:len(keep)] + (-1,))
        out = np.empty(flat.shape[:-1], dtype=object)
        for idx in np.ndindex(*out.shape):
            out[idx] = functools.reduce(lambda x, y: op(_row(x, P, dtypes[0]), _row(y, P, dtypes[0])),
                                        list(flat[idx]))
        return _Rows(out)
    if name == "dot_general":
        return _dot(ins, p, out_aval, P)
    raise _Unsupported(name)


def _dot(ins, p, out_aval, P: int):
    (lc, rc), (lb, rb) = p["dimension_numbers"]
    if lb or rb:
        raise _Unsupported("dot_general with batch dimensions")
    lhs, rhs = (_as_object(i) for i in ins)
    l_free = [i for i in range(lhs.ndim) if i not in lc]
    r_free = [i for i in range(rhs.ndim) if i not in rc]
    L = np.transpose(lhs, l_free + list(lc)).reshape([lhs.shape[i] for i in l_free] + [-1])
    R = np.transpose(rhs, r_free + list(rc)).reshape([rhs.shape[i] for i in r_free] + [-1])
    out = np.empty(L.shape[:-1] + R.shape[:-1], dtype=object)
    dt = out_aval.dtype
    for li in np.ndindex(*L.shape[:-1]):
        for ri in np.ndindex(*R.shape[:-1]):
            terms = []
            for a, b in zip(L[li], R[ri]):
                if _is_zero(a) or _is_zero(b):
                    continue
                terms.append(lax.mul(_row(a, P, dt), _row(b, P, dt)))
            out[li + ri] = functools.reduce(lax.add, terms) if terms else lax.broadcast_in_dim(
                jnp.zeros((), dt), (P,), ())
    return _Rows(out)


def _is_zero(e) -> bool:
    if isinstance(e, jax.core.Tracer) or (isinstance(e, jax.Array) and e.ndim):
        return False
    try:
        return bool(np.asarray(e) == 0)
    except (TypeError, ValueError):
        return False
