"""The game's functions evaluated at many states in float64 (compiled once per game)."""

from __future__ import annotations

import weakref

import jax
import jax.numpy as jnp
import numpy as np

from ..game import Game

__all__ = ["GameFunctions", "functions_of"]


class GameFunctions:
    """Vectorized float64 versions of a game's ``f, V, ψ, Σ, G_u, G_v``.

    Each method takes states ``X (P, n)`` (and a scalar time ``t``) and returns
    NumPy float64 arrays with a leading axis ``P``."""

    def __init__(self, game: Game):
        self.game = game
        with jax.enable_x64(True):
            self._f = jax.jit(jax.vmap(game.drift, in_axes=(0, None)))
            self._V = jax.jit(jax.vmap(game.state_cost, in_axes=(0, None)))
            self._psi = jax.jit(jax.vmap(game.terminal_cost))
            self._Sigma = jax.jit(jax.vmap(game.Sigma_at, in_axes=(0, None)))
            self._Gu = jax.jit(jax.vmap(game.G_u_at, in_axes=(0, None)))
            self._Gv = jax.jit(jax.vmap(game.G_v_at, in_axes=(0, None)))

    def _call(self, fn, X, *args):
        X = np.asarray(X, dtype=float)
        with jax.enable_x64(True):
            ja = [jnp.asarray(X, jnp.float64)] + [jnp.asarray(a, jnp.float64) for a in args]
            return np.asarray(fn(*ja), dtype=float)

    def drift(self, X, t: float) -> np.ndarray:
        """``f(x, t)``, shape ``(P, n)``."""
        return self._call(self._f, X, t)

    def state_cost(self, X, t: float) -> np.ndarray:
        """``V(x, t)``, shape ``(P,)``."""
        return self._call(self._V, X, t).reshape(-1)

    def terminal_cost(self, X) -> np.ndarray:
        """``ψ(x)``, shape ``(P,)``."""
        return self._call(self._psi, X).reshape(-1)

    def Sigma(self, X, t: float) -> np.ndarray:
        """``Σ(x, t)``, shape ``(P, n, k)``."""
        return self._call(self._Sigma, X, t)

    def G_u(self, X, t: float) -> np.ndarray:
        """``G_u(x, t)``, shape ``(P, n, m)``."""
        return self._call(self._Gu, X, t)

    def G_v(self, X, t: float) -> np.ndarray:
        """``G_v(x, t)``, shape ``(P, n, l)``."""
        return self._call(self._Gv, X, t)


_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def functions_of(game: Game) -> GameFunctions:
    """The cached :class:`GameFunctions` of ``game``."""
    fns = _CACHE.get(game)
    if fns is None:
        fns = _CACHE[game] = GameFunctions(game)
    return fns
