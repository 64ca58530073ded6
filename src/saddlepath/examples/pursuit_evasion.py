"""Pursuit–evasion in relative coordinates (paper §IV-B)."""

from __future__ import annotations

import numpy as np

from ..game import Game
from ..sets import Ball


def pursuit_evasion(rv2: float = 2.0, eta: float = 0.2, sigma2: float = 0.2, rho: float = 0.1, T: float = 2.0,
                    dt: float = 0.01, t0: float = 0.0) -> Game:
    """``x = p_E − p_P``; ``dx = u dt − v dt + σ dw``; safe set ``‖x‖ > ρ``.

    ``sigma2`` is the *relative* noise variance per axis: the paper's players each
    have variance 0.1, so the default is 0.2; the authors' code used 0.1
    (``sigma2=0.1``).  ``R_u = I``, ``R_v = r_v² I``; ``λ = σ²/(1 − 1/r_v²)``."""
    s = float(np.sqrt(sigma2))
    return Game(safe_set=~Ball((0.0, 0.0), rho), G_u=np.eye(2), G_v=-np.eye(2), Sigma=s * np.eye(2),
                R_u=np.eye(2), R_v=rv2 * np.eye(2), eta=eta, t0=t0, T=T, dt=dt, name="pursuit-evasion",
                params=dict(rv2=rv2, eta=eta, sigma2=sigma2, rho=rho, T=T, dt=dt, t0=t0))
