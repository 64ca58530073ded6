"""A plain NumPy rollout of the same estimator, vectorized over samples.

This is the reference the engine is measured against (issue 4): the straight
translation of SPEC §3 that one would write first — every sample advances
every step (exited paths are masked, not dropped), float32 states, NumPy's
PCG64 normals.  It also serves as an independent implementation for
cross-checking the JAX engine's estimates.
"""

from __future__ import annotations

import numpy as np


def unicycle_rollout(x0, gamma2=2.0, eta=0.67, k=0.2, sigma=0.1, nu=0.1, T=10.0, dt=0.01, t=0.0, samples=10_000,
                     seed=0):
    """Return (u*, v*, log ξ) for the paper's unicycle from ``x0`` at time ``t``."""
    rng = np.random.default_rng(seed)
    steps = int(round((T - t) / dt))
    lam = sigma**2 / (1 - 1 / gamma2)
    f32 = np.float32
    px, py, s, th = (np.full(samples, f32(v)) for v in x0)
    alive = np.ones(samples, bool)
    S = np.zeros(samples, f32)
    eps0 = None
    sq = f32(np.sqrt(dt))
    for _ in range(steps):
        e = rng.standard_normal((2, samples), dtype=f32)
        if eps0 is None:
            eps0 = e.copy()
        S += np.where(alive, (px * px + py * py) * f32(dt), f32(0))
        npx = px + (-k * px + s * np.cos(th)) * f32(dt)
        npy = py + (-k * py + s * np.sin(th)) * f32(dt)
        ns = s - k * s * f32(dt) + f32(sigma) * sq * e[0]
        nth = th - k * th * f32(dt) + f32(nu) * sq * e[1]
        inside = (npx > -0.5) & (npx < 0.1) & (npy > -0.5) & (npy < 0.1)
        ob1 = (npx >= -0.3) & (npx <= -0.2) & (npy >= -0.4) & (npy <= -0.25)
        ob2 = (npx >= -0.3) & (npx <= -0.1) & (npy >= -0.15) & (npy <= 0.0)
        out = ~inside | ob1 | ob2
        px = np.where(alive, npx, px)
        py = np.where(alive, npy, py)
        s = np.where(alive, ns, s)
        th = np.where(alive, nth, th)
        alive &= ~out
    S = S + np.where(alive, px * px + py * py, f32(eta))
    logw = -S.astype(np.float64) / lam
    mx = logw.max()
    w = np.exp(logw - mx)
    m = (w[None] * eps0).sum(1) / w.sum()
    u = gamma2 / (gamma2 - 1) * np.array([sigma, nu]) * m / np.sqrt(dt)
    v = -1 / (gamma2 - 1) * np.array([sigma, nu]) * m / np.sqrt(dt)
    return u, v, mx + np.log(w.mean())


def pursuit_evasion_rollout(x0, rv2=2.0, eta=0.2, sigma2=0.2, rho=0.1, T=2.0, dt=0.01, t=0.0, samples=10_000, seed=0):
    """Return (u*, v*, log ξ) for pursuit–evasion, with the Brownian-bridge exit check."""
    rng = np.random.default_rng(seed)
    steps = int(round((T - t) / dt))
    lam = sigma2 / (1 - 1 / rv2)
    f32 = np.float32
    sig = f32(np.sqrt(sigma2))
    x = np.tile(np.asarray(x0, f32)[:, None], (1, samples))
    alive = np.ones(samples, bool)
    eps0 = None
    sq = f32(np.sqrt(dt))
    d0 = np.linalg.norm(x, axis=0) - f32(rho)
    for _ in range(steps):
        e = rng.standard_normal((2, samples), dtype=f32)
        if eps0 is None:
            eps0 = e.copy()
        xn = x + sig * sq * e
        d1 = np.linalg.norm(xn, axis=0) - f32(rho)
        p = np.exp(-2 * np.maximum(d0, 0) * np.maximum(d1, 0) / (sigma2 * dt))
        out = (d1 <= 0) | (rng.random(samples, dtype=f32) < p)
        x = np.where(alive, xn, x)
        d0 = np.where(alive, d1, d0)
        alive &= ~out
    S = np.where(alive, f32(0), f32(eta))
    logw = -S.astype(np.float64) / lam
    mx = logw.max()
    w = np.exp(logw - mx)
    m = (w[None] * eps0).sum(1) / w.sum()
    u = sig * m / np.sqrt(dt) / (1 - 1 / rv2)
    return u, u / rv2, mx + np.log(w.mean())
