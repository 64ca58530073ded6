"""The strong adversary's Newton and Picard forms with the *exact* gradient in place of the fit (NumPy).

    python scripts/iterative_exact_gradient.py [--paths 400000] [--seed 0]

An independent re-implementation of one path integral of each form (docs/iterative.md, "What is
iterated") at ``x = 0.25``, ``t = 0``, with ``q = ∂J/∂x`` from the closed form (the negative-λ Cole–Hopf
solution, a sine series): it separates the time-stepping's error from the fit's.  Euler and the
stochastic Heun step for Newton's drift, the Brownian-bridge exit test, ``dt = 0.01`` and ``0.005``.
Prints each error against the closed form with its standard error, and writes nothing.
"""

from __future__ import annotations

import argparse

import numpy as np

SIGMA, ETA, LO, HI, T = 0.5, 0.5, -1.0, 1.0, 1.0
LAM0 = -0.25  # the closed form's (negative) λ = σ²/M, M = 1 − 1/r_v² = −1
LAM, M = 1.0, -1.0  # the iterations' λ (4 × 1/max|μ|) and M
XG = np.linspace(LO, HI, 4001)


def value(x: np.ndarray, tau: float) -> np.ndarray:
    """``J(x, T − tau)``: ``|λ₀| log(1 + (e^{η/|λ₀|} − 1) P_exit)``, ``P_exit`` by the sine series."""
    y, tau, s = (np.asarray(x) - LO) / (HI - LO), max(tau, 1e-12), 0.0
    for k in range(1, 400, 2):
        s = s + 4 / (np.pi * k) * np.sin(k * np.pi * y) * np.exp(-(k * np.pi / (HI - LO)) ** 2 * SIGMA ** 2 * tau / 2)
    return abs(LAM0) * np.log1p(np.expm1(ETA / abs(LAM0)) * np.clip(1 - s, 0, 1))


def run(form: str, dt: float, paths: int, seed: int, heun: bool) -> tuple[float, float]:
    """``J`` of one path integral of ``form`` (``"newton"``: cost ``½Dq²``, drift ``−Dq``; ``"picard"``:
    cost ``−½Dq²``, no drift) and its standard error."""
    D = M - SIGMA ** 2 / LAM
    C, B = (D, D) if form == "newton" else (-D, 0.0)
    rng = np.random.default_rng(seed)
    x, alive, S = np.full(paths, 0.25), np.ones(paths, bool), np.zeros(paths)
    grads = {}
    grad = lambda x, tau: np.interp(x, XG, grads.setdefault(round(tau, 12), np.gradient(value(XG, tau), XG)))  # noqa: E731
    for i in range(int(round(T / dt))):
        tau = T - i * dt
        q = grad(x, tau)
        S += np.where(alive, 0.5 * C * q * q * dt, 0.0)
        noise = SIGMA * np.sqrt(dt) * rng.standard_normal(paths)
        x1 = x - B * q * dt + noise
        if heun and B:  # the drift averaged over the step's two ends (the end's at the next time)
            x1 = x - B * 0.5 * (q + grad(x1, max(tau - dt, 1e-9))) * dt + noise
        a0, a1, b0, b1 = x - LO, x1 - LO, HI - x, HI - x1
        cross = (np.exp(-2 * np.maximum(a0, 0) * np.maximum(a1, 0) / (SIGMA ** 2 * dt))
                 + np.exp(-2 * np.maximum(b0, 0) * np.maximum(b1, 0) / (SIGMA ** 2 * dt)))
        out = (a1 <= 0) | (b1 <= 0) | (rng.random(paths) < cross)
        S += np.where(alive & out, ETA, 0.0)
        alive &= ~out
        x = np.where(alive, x1, x)
    w = np.exp(-S / LAM)
    return float(-LAM * np.log(w.mean())), float(LAM * w.std() / np.sqrt(paths) / w.mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--paths", type=int, default=400_000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    ref = float(value(np.array([0.25]), 1.0)[0])
    print(f"closed form J(0.25, 0) = {ref:.7f}")
    for form, dt, heun in [("picard", 0.01, False), ("newton", 0.01, False), ("newton", 0.005, False),
                           ("newton", 0.01, True), ("newton", 0.005, True)]:
        J, se = run(form, dt, args.paths, args.seed, heun)
        step = "Heun" if heun else "Euler"
        print(f"{form:7s} dt={dt:<6} {step:5s}: J = {J:.5f} ± {se:.5f}  error {100 * (J / ref - 1):+.2f} % "
              f"(se {100 * se / ref:.2f} %)", flush=True)


if __name__ == "__main__":
    main()
