"""The one owner of compiled state: bounded least-recently-used caches, and :func:`clear_caches`.

Every compiled kernel of saddlepath (estimators, replay kernels, planners, closed-loop steppers,
the PDE's float64 evaluators) lives in an :class:`LRU` registered here, keyed by the game's
*structure* (its functions, shapes, safe set and time grid: :class:`saddlepath.game.GameStructure`),
never by a game object: the game's numbers (``η``, the ``R``'s, constant ``Σ``, ``G``'s, ``λ``)
are inputs of the kernels, so ``game.replace(eta=...)`` reuses them.  The caches are bounded:
an evicted kernel is dropped, and with it its XLA executable and its memory mappings.  The bounds
are small on purpose: a compiled estimator of the engine holds several hundred memory mappings
(measured: about 700–900 on two host devices, jax 0.10.2), a process may have at most
``vm.max_map_count`` of them (65530 by default), and a process that kept every executable it
compiled crashed inside XLA when it ran out (docs: Benchmarks, "The test suite").
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Any

import jax

from . import _disk_cache

__all__ = ["LRU", "clear_caches", "cache_info", "jitted", "signed_distance_batch"]

_REGISTRY: list[LRU] = []


class LRU:
    """A thread-safe least-recently-used map of at most ``maxsize`` entries, built on demand.

    ``get(key, build)`` returns the entry for ``key``, calling ``build()`` to make it when it is
    missing (and evicting the least recently used entry past ``maxsize``).  Every instance is
    registered, so :func:`clear_caches` empties them all."""

    def __init__(self, name: str, maxsize: int):
        if int(maxsize) < 1:
            raise ValueError(f"maxsize must be a positive int, got {maxsize}")
        self.name, self.maxsize = name, int(maxsize)
        self._data: OrderedDict[Hashable, Any] = OrderedDict()
        self._lock = threading.RLock()
        self.hits = self.misses = self.evictions = 0
        _REGISTRY.append(self)

    def get(self, key: Hashable, build: Callable[[], Any]) -> Any:
        with self._lock:
            if key in self._data:
                self._data.move_to_end(key)
                self.hits += 1
                return self._data[key]
        value = build()  # outside the lock: a build may compile and fill other caches
        with self._lock:
            if key in self._data:  # built meanwhile by another thread: keep the first
                self._data.move_to_end(key)
                return self._data[key]
            self.misses += 1
            self._data[key] = value
            while len(self._data) > self.maxsize:
                self._data.popitem(last=False)
                self.evictions += 1
            return value

    def __len__(self) -> int:
        return len(self._data)

    def __contains__(self, key: Hashable) -> bool:
        return key in self._data

    def clear(self) -> None:
        with self._lock:
            self._data.clear()


#: small compiled helpers keyed by what they compile (a function object, a safe set's geometry)
_HELPERS = LRU("compiled helpers", 64)


def jitted(fn: Callable, key: Hashable | None = None, **jit_kwargs) -> Callable:
    """``jax.jit(fn, **jit_kwargs)``, owned here: one per ``key`` (default: ``fn`` itself), bounded, cleared
    by :func:`clear_caches`.  For the helpers outside a structure's kernels (the Pareto k̂ of host weights,
    a batch of signed distances, a terminal cost)."""
    key = (fn if key is None else key, tuple(sorted(jit_kwargs.items())))
    return _HELPERS.get(key, lambda: jax.jit(fn, **jit_kwargs))


def signed_distance_batch(safe_set) -> Callable:
    """The safe set's signed distance of a batch of states ``(P, n) -> (P,)``, compiled once per geometry
    (:meth:`saddlepath.sets.SafeSet.key`): the game's state sampler, the planner and the PDE grid share it."""
    return jitted(jax.vmap(safe_set.signed_distance), key=("signed distance", safe_set.key()))


def clear_caches() -> None:
    """Drop every compiled kernel saddlepath holds, and JAX's own caches (:func:`jax.clear_caches`).

    Nothing else changes: the next call compiles again.  A long-running process never needs
    this (the caches are bounded); it frees the memory at once."""
    for cache in _REGISTRY:
        cache.clear()
    jax.clear_caches()


def cache_info() -> dict[str, dict]:
    """Per in-memory cache: its size, bound, hits, misses (builds) and evictions; and under
    ``"persistent"`` the compilation cache on disk (:func:`saddlepath._disk_cache.info`: whether it is on,
    its directory, entries and bytes)."""
    info: dict[str, dict] = {c.name: dict(size=len(c), maxsize=c.maxsize, hits=c.hits, misses=c.misses,
                                          evictions=c.evictions) for c in _REGISTRY}
    info["persistent"] = _disk_cache.info()
    return info
