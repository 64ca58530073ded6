"""Minimum-action open-loop proposals: the most likely way to pay little (an initial proposal).

The weight of a path under the plain law is ``exp(−S/λ)``, and by the
Donsker–Varadhan / Boué–Dupuis variational formula

    −log ξ = min_Q  E_Q[S/λ] + KL(Q ‖ P),      KL = E_Q[½ ∫ ‖α‖² dt]

for a noise-channel drift ``α`` (``dx = f dt + Σ(α dt + dw)``).  Replacing the
expectation by the noise-free path of the drifted system gives the *action*

    A(α) = (1/λ) [Σ_j q_j V(x_j, t_j) Δ + η Σ_j (q_{j−1} − q_j) + q_N ψ(x_N)] + ½ Σ_j ‖α_j‖² Δ,
    x_{j+1} = x_j + (f(x_j, t_j) + Σ(x_j, t_j) α_j) Δ,

where the exit, a jump in the cost, is smoothed into a soft survival
``q_j = sigmoid(min_{i≤j} d(x_i) / h)`` (``d`` the safe set's signed distance,
``h`` a width: ``q`` is ½ on the boundary).  Its minimiser is the large-deviation (Laplace) approximation of
the optimally controlled process, i.e. of the zero-variance proposal, and is
found by L-BFGS (:func:`scipy.optimize.minimize`) with gradients through the
dynamics (:func:`jax.value_and_grad` of a :func:`jax.lax.scan`), with a
continuation ``h`` large → small so the walls are felt before they are sharp.

Why it matters: where almost every plain path exits early (the unicycle games),
the cross-entropy updates of :class:`saddlepath.importance.WarmStart` learn from
the few paths a sample holds, i.e. the quick-exit mode, and can never find a mode
they have not sampled; the minimum-action path *is* the surviving mode when it is
the cheaper one.  It is a starting point only: the importance weights keep every
estimate unbiased whatever the proposal, and a defensive share keeps the other
modes sampled.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize

from .game import Game
from .importance import TrackingProposal

__all__ = ["MinimumAction", "minimum_action", "tracking_gains", "tracking_proposal", "action_step"]


@dataclass(frozen=True)
class MinimumAction:
    """Result of :func:`minimum_action` at a decision ``(x, k0)``.

    alpha: ``(N, k)`` absolute-indexed noise-channel drift (rows ``< k0`` zero), the layout of
        :class:`saddlepath.importance.OpenLoop` and :class:`~saddlepath.importance.WarmStart` (``k`` the
        noise dimension).
    action: the action ``A = cost + kl`` (nats) of the minimiser at the final width: ``cost`` is
        ``E[S]/λ`` under the soft survival and ``kl`` the control part ``½Σ‖α‖²Δ``; ``barrier`` is
        the clearance penalty the optimiser added on top (not part of ``A``).
    survival: the soft survival ``q_N`` of the noise-free path at ``T``.
    path: ``(N − k0 + 1, n)`` noise-free states of the drifted system from ``x``.
    iterations: L-BFGS iterations over all widths; ``success`` whether the last stage converged.
    k0: the decision's step; ``settings`` the optimiser's inputs.
    """

    alpha: np.ndarray
    action: float
    cost: float
    kl: float
    survival: float
    path: np.ndarray
    iterations: int
    success: bool
    k0: int = 0
    barrier: float = 0.0
    settings: dict = field(default_factory=dict)  #: the optimiser's inputs (widths, barriers, clearance, …)


def action_step(game: Game, x, dmin, t, a, width, clearance):
    """One step of the smoothed action along the drifted path: the next state, the running minimum
    of the signed distance, the step's soft-survival cost ``q V Δ + (q − q') η`` and its clearance
    barrier (the squared soft violation of the clearance, which does not saturate inside the walls)."""
    v = game.state_cost(x, t)
    x1 = x + (game.drift(x, t) + game.Sigma_at(x, t) @ a) * float(game.dt)
    d1 = game.safe_set.signed_distance(x1)
    dmin1 = jnp.minimum(dmin, d1)
    q, q1 = jax.nn.sigmoid(dmin / width), jax.nn.sigmoid(dmin1 / width)
    c = q * v * float(game.dt) + (q - q1) * float(game.eta)
    b = (width * jax.nn.softplus((clearance - d1) / width)) ** 2 * float(game.dt)
    return x1, dmin1, c, b


def _action_fn(game: Game, k0: int, width: float, barrier: float, clearance: float):
    lam, dt = float(game.lam), float(game.dt)
    t0 = float(game.t0)
    N = game.steps
    ts = jnp.asarray(t0 + dt * np.arange(k0, N), jnp.float32)
    sd = game.safe_set.signed_distance

    def rollout(x0, a):
        def step(carry, inp):
            x, dmin = carry
            t, ak = inp
            x1, dmin1, c, b = action_step(game, x, dmin, t, ak, width, clearance)
            return (x1, dmin1), (c, b, x1)

        (xN, dminN), (c, b, xs) = jax.lax.scan(step, (x0, sd(x0)), (ts, a))
        qN = jax.nn.sigmoid(dminN / width)
        cost = jnp.sum(c) + qN * game.terminal_cost(xN)
        return cost, jnp.sum(b), qN, xs

    def action(a_flat, x0):
        a = a_flat.reshape(N - k0, game.k)
        cost, b, qN, _ = rollout(x0, a)
        kl = 0.5 * jnp.sum(a * a) * dt
        return cost / lam + kl + barrier * b, (cost / lam, kl, qN, barrier * b)

    return jax.jit(jax.value_and_grad(action, has_aux=True)), jax.jit(rollout)


def minimum_action(game: Game, x, k0: int = 0, *, alpha0=None, widths=(0.05, 0.02, 0.01),
                   survive: bool = True, barriers=(1e4, 1e5, 1e6), clearance: float = 0.01,
                   maxiter: int = 200, tol: float = 1e-6) -> MinimumAction:
    """The open-loop drift ``α`` minimising the smoothed action from ``(x, t0 + k0Δ)`` (see the module notes).

    Parameters
    ----------
    game: the game (its λ, η, V, ψ, dynamics and safe set).
    x: the decision's state ``(n,)``, inside the safe set.
    k0: the decision's step.
    alpha0: initial guess, ``(N, k)`` absolute-indexed or ``(N − k0, k)`` (default zero: the plain law).
    widths: the soft-exit widths ``h`` of the continuation, in units of the signed distance; each stage
        starts from the previous one's minimiser.
    maxiter: L-BFGS iterations per stage.
    tol: L-BFGS gradient tolerance.
    """
    x = np.asarray(x, float)
    if x.shape != (game.n,):
        raise ValueError(f"x must have shape (n,) = ({game.n},), got {x.shape}")
    if not game.safe_set.contains(x):
        raise ValueError(f"x={x.tolist()} is not inside the safe set")
    N, noise_dim = game.steps, game.k
    k0 = int(k0)
    if not 0 <= k0 < N:
        raise ValueError(f"k0 must be in [0, {N}), got {k0}")
    widths = tuple(float(h) for h in np.ravel(widths))
    if not widths or any(not (np.isfinite(h) and h > 0) for h in widths):
        raise ValueError(f"widths must be positive numbers, got {widths}")
    a = np.zeros((N - k0, noise_dim))
    if alpha0 is not None:
        a0 = np.asarray(alpha0, float)
        if a0.shape == (N, noise_dim):
            a0 = a0[k0:]
        if a0.shape != (N - k0, noise_dim):
            raise ValueError(f"alpha0 must have shape (N, k) = ({N}, {noise_dim}) or (N - k0, k) = ({N - k0}, {noise_dim}), "
                             f"got {a0.shape}")
        if not np.all(np.isfinite(a0)):
            raise ValueError("alpha0 has non-finite entries")
        a = a0.copy()
    x0 = jnp.asarray(x, jnp.float32)
    its, res, aux = 0, None, None
    if survive and len(tuple(barriers)) != len(tuple(widths)):
        raise ValueError(f"barriers must have one weight per width: {len(tuple(widths))} widths, "
                         f"{len(tuple(barriers))} barriers")
    if survive and any(not (np.isfinite(b) and b >= 0) for b in barriers):
        raise ValueError(f"barriers must be finite and >= 0, got {barriers}")
    if not (np.isfinite(clearance) and clearance >= 0):
        raise ValueError(f"clearance must be finite and >= 0, got {clearance}")
    stages = list(zip(widths, barriers, strict=True)) if survive else [(h, 0.0) for h in widths]
    for h, beta in stages:
        vg, rollout = _action_fn(game, k0, float(h), float(beta), float(clearance))

        def fun(z, vg=vg):
            (val, _), g = vg(jnp.asarray(z, jnp.float32), x0)
            val, g = float(val), np.asarray(g, float)
            if not (np.isfinite(val) and np.all(np.isfinite(g))):
                raise FloatingPointError(f"the action is not finite (width {h}): check the dynamics and costs")
            return val, g

        res = scipy.optimize.minimize(fun, a.ravel(), jac=True, method="L-BFGS-B",
                                      options=dict(maxiter=int(maxiter), gtol=tol))
        its += int(res.nit)
        a = res.x.reshape(N - k0, noise_dim)
        (val, aux), _ = vg(jnp.asarray(a, jnp.float32).ravel(), x0)
    cost, kl, qN, pen = (float(v) for v in aux)
    _, _, _, xs = rollout(x0, jnp.asarray(a, jnp.float32))
    path = np.concatenate([x[None], np.asarray(xs, float)], axis=0)
    full = np.zeros((N, noise_dim))
    full[k0:] = a
    return MinimumAction(alpha=full, action=cost + kl, cost=cost, kl=kl, survival=qN, path=path,
                         iterations=its, success=bool(res.success), k0=k0, barrier=pen,
                         settings=dict(widths=[float(h) for h in widths], survive=bool(survive),
                                       barriers=[float(b) for b in barriers] if survive else [],
                                       clearance=float(clearance), maxiter=int(maxiter), tol=float(tol),
                                       alpha0=alpha0 is not None))


def tracking_gains(game: Game, ma: MinimumAction, k0: int = 0, stiffness: float = 0.0) -> np.ndarray:
    """Time-varying LQR gains ``K_j`` (``(N, k, n)``, rows ``< k0`` zero) that track ``ma.path``.

    The second-order (Laplace) expansion of the action around the minimum-action path, with
    deviation ``e = x − x̄``: linear dynamics ``e_{j+1} = A_j e_j + B_j δα_j`` (``A = I + Δ ∂(f + Σᾱ)/∂x``,
    ``B = Δ Σ``), stage cost ``½ eᵀ Q e Δ + ½ ‖δα‖² Δ`` with ``Q = ∇²V/λ + stiffness · I`` on the safe
    set's coordinates, terminal ``∇²ψ/λ + stiffness · I`` (the terminal pull weighs as much as one
    unit of time of the stage pull), solved by the discrete Riccati recursion; ``δα = −K e``.
    ``stiffness`` (1/(unit² s)) pulls the sampled paths towards the nominal one beyond what the
    state cost does: the exit penalty's pull, which the expansion cannot see."""
    if ma.k0 != int(k0):
        raise ValueError(f"the minimum-action result was computed at k0={ma.k0}, not at k0={k0}")
    if not (np.isfinite(stiffness) and stiffness >= 0):
        raise ValueError(f"stiffness must be finite and >= 0, got {stiffness}")
    N, n, noise_dim = game.steps, game.n, game.k
    lam, dt = float(game.lam), float(game.dt)
    ts = game.t0 + dt * np.arange(k0, N)
    xs = jnp.asarray(ma.path[:-1], jnp.float32)
    al = jnp.asarray(ma.alpha[k0:], jnp.float32)

    def step_map(x, t, a):
        return x + (game.drift(x, t) + game.Sigma_at(x, t) @ a) * dt

    tj = jnp.asarray(ts, jnp.float32)
    A = np.asarray(jax.vmap(jax.jacfwd(step_map), in_axes=(0, 0, 0))(xs, tj, al), float)
    B = np.asarray(jax.vmap(lambda x, t: game.Sigma_at(x, t) * dt)(xs, tj), float)
    HV = np.asarray(jax.vmap(jax.hessian(game.state_cost), in_axes=(0, 0))(xs, tj), float) / lam
    Hpsi = np.asarray(jax.hessian(game.terminal_cost)(jnp.asarray(ma.path[-1], jnp.float32)), float) / lam
    W = np.zeros((n, n))
    if stiffness:
        for c in sorted(game.safe_set.coords):
            W[c, c] = float(stiffness)
    P = Hpsi + W
    K = np.zeros((N, noise_dim, n))
    for j in range(N - k0 - 1, -1, -1):
        Aj, Bj = A[j], B[j]
        Qj = (0.5 * (HV[j] + HV[j].T) + W) * dt
        S = np.eye(noise_dim) * dt + Bj.T @ P @ Bj
        if not np.all(np.linalg.eigvalsh(0.5 * (S + S.T)) > 0):
            raise ValueError(f"the LQR expansion is not convex at step {k0 + j} (indefinite curvature of V or ψ "
                             "along the minimum-action path): add stiffness or use OpenLoop(ma.alpha)")
        Kj = np.linalg.solve(S, Bj.T @ P @ Aj)
        P = Qj + Aj.T @ P @ (Aj - Bj @ Kj)
        P = 0.5 * (P + P.T)
        K[k0 + j] = Kj
    return K


def tracking_proposal(game: Game, x, k0: int = 0, *, stiffness: float = 0.0, defensive: float = 0.0,
                      fallback: bool = False, ma: MinimumAction | None = None, **kw):
    """A state-feedback proposal ``α(x, t) = ᾱ_j + K_j (x̄_j − x)``: the minimum-action drift plus LQR
    tracking of its path (:func:`tracking_gains`), defined for every state and time of the horizon.

    Returns a :class:`saddlepath.importance.TrackingProposal` (``defensive`` as there; ``kw`` go to
    :func:`minimum_action` unless ``ma`` is given).  The law is global, so one proposal serves every
    later decision of a closed loop from any state (``simulate(..., importance=proposal)``).

    ``fallback`` is off by default: with a defensive share the mixture estimate is never much worse
    than the plain estimator on ``ρS`` paths, while replacing a low-ESS decision by the plain
    estimator on the same budget can be (the docs' importance-sampling page has the comparison).
    The ESS is recorded either way."""
    if ma is None:
        ma = minimum_action(game, x, k0, **kw)
    elif kw:
        raise ValueError(f"options {sorted(kw)} go to minimum_action, but a precomputed ma was given")
    elif not np.allclose(ma.path[0], np.asarray(x, float)):
        raise ValueError(f"ma starts at {ma.path[0].tolist()}, not at x={np.asarray(x, float).tolist()}")
    K = tracking_gains(game, ma, k0, stiffness)
    N = game.steps
    xbar = np.zeros((N + 1, game.n))
    xbar[k0:] = ma.path
    xbar[:k0] = ma.path[0]
    # the inputs that define the proposal (not the optimiser's output: resumed experiments compare labels)
    label = (f"tracking(stiffness={float(stiffness):g}, k0={k0}, x0={np.round(np.asarray(x, float), 6).tolist()}, "
             f"minimum_action={ma.settings})")
    return TrackingProposal(alpha=ma.alpha, gains=K, nominal=xbar[:N], defensive=defensive, fallback=bool(fallback),
                            label=label)
