"""What one estimator call returns: per-run estimates of one decision, as a NamedTuple of arrays.

Every field is an array with the runs on its first axis (JAX arrays from a compiled call, NumPy
arrays once on the host); a field the call did not compute is ``None``.  It is a JAX pytree, so it
passes through ``jit`` and :func:`jax.device_get` whole.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import numpy as np

__all__ = ["Estimates"]


class Estimates(NamedTuple):
    """Per-run estimates of one decision (runs on the first axis; ``None`` where not computed)."""

    log_xi: Any  #: log ξ
    rel_se: Any  #: relative standard error of ξ
    ess: Any  #: effective sample size (Σw)²/Σw²
    m: Any  #: (R, k) weighted first-step noise Σ w ε⁰ / Σ w
    u: Any  #: (R, m) the agent's saddle-point control u*
    u_se: Any
    v: Any  #: (R, l) the adversary's v*
    v_se: Any
    p_fail: Any  #: P*_fail, the saddle point's failure probability
    p_fail_se: Any
    exit_fraction: Any  #: share of the sampled paths that exit
    nonfinite: Any  #: paths that became non-finite
    logw: Any = None  #: (R, S) per-path log weights (−inf for invalid paths), with ``per_path`` or a proposal
    log_lr: Any = None  #: (R, S) per-path log likelihood ratios of the proposal
    exited: Any = None  #: (R, S) per-path exit flags
    u_unaware: Any = None  #: (R, m) the unaware agent's ũ* (the game with G_v = 0), with ``unaware``
    u_unaware_se: Any = None
    ess_unaware: Any = None
    log_xi_unaware: Any = None
    pareto_k: Any = None  #: the Pareto k̂ of the weights' tail (saddlepath.weights.pareto_k), with ``pareto``
    fallback: Any = None  #: (R,) bool: the run's decision fell back to the plain estimator
    pareto_k_unaware: Any = None  #: the Pareto k̂ of the unaware agent's weights, with ``unaware`` and ``pareto``
    #: (R, S, k) each path's first-step noise in units of the plain law's increment, with ``noise``
    eps0: Any = None
    gain_u: Any = None  #: (R, m, k) the gains of u* = A_u m (``m`` the weighted first-step noise), with ``noise``
    gain_v: Any = None  #: (R, l, k) the gains of v* = A_v m, with ``noise``

    def __getitem__(self, key):
        """A field by name too (``res["u"]`` is ``res.u``), besides by position."""
        if isinstance(key, str):
            try:
                return getattr(self, key)
            except AttributeError:
                raise KeyError(key) from None
        return tuple.__getitem__(self, key)

    def host(self) -> Estimates:
        """The same estimates as NumPy arrays (one transfer)."""
        return Estimates(*(None if v is None else np.asarray(v) for v in jax.device_get(tuple(self))))

    def select(self, mask, other: Estimates) -> Estimates:
        """Per run: ``other``'s values where ``mask (R,)`` is set (the fields ``other`` has), else these."""
        mask = np.asarray(mask, bool)

        def pick(mine, theirs):
            if mine is None or theirs is None:
                return mine
            return np.where(mask.reshape((-1,) + (1,) * (np.ndim(mine) - 1)), np.asarray(theirs), np.asarray(mine))

        return Estimates(*(pick(a, b) for a, b in zip(self, other)))

    def take(self, index) -> Estimates:
        """The runs ``index`` (host arrays)."""
        return Estimates(*(None if v is None else np.asarray(v)[index] for v in self))

    @staticmethod
    def concatenate(parts: Sequence[Estimates]) -> Estimates:
        """Runs of several calls joined (host arrays)."""
        return Estimates(*(None if vs[0] is None else np.concatenate([np.asarray(v) for v in vs])
                           for vs in zip(*parts)))

    def agent_ess(self, unaware: bool = False):
        """The ESS of the weights behind the agent's decision (its own λ for the unaware agent)."""
        return self.ess_unaware if unaware else self.ess

    def agent_pareto_k(self, unaware: bool = False):
        """The Pareto k̂ of the weights behind the agent's decision (``None`` where not computed)."""
        return self.pareto_k_unaware if unaware else self.pareto_k
