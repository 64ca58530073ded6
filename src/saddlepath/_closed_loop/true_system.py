"""The true system a closed loop plays: its held controls, its steps, its exit and its risk.

A decision's controls are held until the next decision.  The system moves by the engine's steps
(``EngineOptions.scheme``: Heun's predictor–corrector for the held drift, or Euler–Maruyama) of the
grid's ``Δ`` or, where adaptive decisions refine a period, of a dyadic part ``Δ/2^j`` of a step
(down to ``Δ/2^LEVELS``), with the exit rule of the estimator (outside at the step's end, or a
Brownian-bridge crossing in between).  The noise of a whole step is the one it always was (a pure
function of the seed, the run and the step); the noise of a part of a step comes from the same
Brownian path, refined by Lévy's midpoint construction (the increments of the parts sum to the
step's), so a refined run and an unrefined one see the same Brownian motion.

:func:`first_passage` is the probability that Brownian motion with drift crosses a flat boundary
within a horizon: the predicted exit probability of a held decision (adaptive decisions, leaks)
and the per-step exit probability of the Rao–Blackwellised failure estimate.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import log_ndtr, ndtr

from .._cache import LRU
from .._engine import random as sprandom
from .._engine.options import EngineOptions, check_scheme, dtype_of
from .._engine.paths import bridge_crossing_probability
from .._estimate.estimates import Estimates
from ..game import GameParameters, GameStructure
from ..policies import Player, Policy

__all__ = ["LEVELS", "TICKS", "TrueSystem", "first_passage", "true_system"]

#: halvings of a step that adaptive decisions may make (the finest part is Δ / 2**LEVELS)
LEVELS = 6
#: fine ticks per grid step
TICKS = 1 << LEVELS


def first_passage(d, mu, s2, h):
    """``P(min_{s ≤ h} d + μ s + σ W_s ≤ 0)`` for Brownian motion with drift ``μ`` and variance ``s2 = σ²``
    from a distance ``d`` to a flat boundary (``d ≤ 0``: 1; ``σ = 0``: whether the drift reaches it)."""
    s2 = jnp.maximum(s2, 0.0)
    noisy = s2 > 1e-30
    sd = jnp.sqrt(jnp.where(noisy, s2 * h, 1.0))
    safe_s2 = jnp.where(noisy, s2, 1.0)
    direct = ndtr((-d - mu * h) / sd)
    reflected = jnp.exp(jnp.minimum(-2.0 * mu * d / safe_s2 + log_ndtr((-d + mu * h) / sd), 0.0))
    p = jnp.where(noisy, jnp.clip(direct + reflected, 0.0, 1.0), (d + mu * h <= 0).astype(d.dtype))
    return jnp.where(d > 0, p, 1.0)


class TrueSystem:
    """The compiled parts of a closed loop's true system for one game structure, pair of policies and
    engine options: :meth:`controls` (the policies' controls at a decision, and the predicted exit
    probability of holding them) and :meth:`step` (one Euler step of each run, of its own length)."""

    def __init__(self, structure: GameStructure, agent: Policy, adversary: Policy, opts: EngineOptions):
        self.structure, self.agent, self.adversary = structure, agent, adversary
        self.dtype = dtype_of(opts.dtype)
        self.bridge = opts.bridge and not structure.bridge_is_trivial()
        self.heun = check_scheme(opts.scheme) == "heun"
        self.controls = jax.jit(self._controls)
        self.risk = jax.jit(self._risk)
        self.step = jax.jit(self._step)

    def _drift(self, x, t, u, v, p: GameParameters):
        """The held drift ``f + G_u u + G_v v`` of each run ``(R, n)`` (``t`` one time or one per run)."""
        s = self.structure
        at = 0 if jnp.ndim(t) else None
        f = jax.vmap(s.drift, in_axes=(0, at))(x, t)
        Gu = jax.vmap(s.g_u, in_axes=(0, at, None))(x, t, p)
        Gv = jax.vmap(s.g_v, in_axes=(0, at, None))(x, t, p)
        return f + jnp.einsum("rnm,rm->rn", Gu, u) + jnp.einsum("rnl,rl->rn", Gv, v)

    def _boundary(self, x, t, u, v, p: GameParameters):
        """Per run: the distance to the boundary, the held drift along its normal and the noise variance there."""
        s = self.structure
        Sigma = jax.vmap(s.sigma, in_axes=(0, None, None))(x, t, p)
        b = self._drift(x, t, u, v, p)
        d, grad = jax.vmap(jax.value_and_grad(s.safe_set.signed_distance))(x)
        grad = jnp.nan_to_num(grad)
        return d, jnp.sum(grad * b, axis=-1), jnp.sum(jnp.einsum("rnk,rn->rk", Sigma, grad) ** 2, axis=-1)

    def _risk(self, x, t, u, v, horizons, p: GameParameters):
        """The predicted probability ``(R, H)`` of exiting within each of the runs' ``horizons (R, H)``
        (time) while the controls ``u``, ``v`` are held from ``(x, t)``: the first passage through the
        nearest boundary, or the held drift carrying the state out elsewhere (the end of the held step,
        ``x + b h``, outside or within its noise of another boundary)."""
        s = self.structure
        u, v = u.astype(self.dtype), v.astype(self.dtype)
        d, mu, s2 = self._boundary(x, t, u, v, p)
        near = first_passage(d[:, None], mu[:, None], s2[:, None], horizons)
        b = self._drift(x, t, u, v, p)  # (R, n)
        ends = x[:, None, :] + b[:, None, :] * horizons[..., None]  # (R, H, n)
        d_end, g_end = jax.vmap(jax.vmap(jax.value_and_grad(s.safe_set.signed_distance)))(ends)
        Sigma = jax.vmap(s.sigma, in_axes=(0, None, None))(x, t, p)
        s2_end = jnp.sum(jnp.einsum("rnk,rhn->rhk", Sigma, jnp.nan_to_num(g_end)) ** 2, axis=-1)
        noisy = s2_end * horizons > 1e-30
        far = jnp.where(noisy, ndtr(-d_end / jnp.sqrt(jnp.where(noisy, s2_end * horizons, 1.0))),
                        (d_end <= 0).astype(d_end.dtype))
        return 1.0 - (1.0 - near) * (1.0 - far)

    def _controls(self, x, t, res: Estimates | None, horizons, p: GameParameters):
        """The controls ``u (R, m)``, ``v (R, l)`` of the policies at ``(x, t)`` from the decision's
        estimates, their Monte Carlo noise energy per unit time, and the predicted probability of exiting
        within each of the runs' ``horizons (R, H)`` (time) while they are held, ``(R, H)``."""
        dtype, s = self.dtype, self.structure
        agent_seat, adversary_seat = Player("agent", s.m, dtype), Player("adversary", s.l, dtype)
        u = self.agent.control(x, t, res, agent_seat).astype(dtype)
        v = self.adversary.control(x, t, res, adversary_seat).astype(dtype)
        zeros = jnp.zeros(x.shape[0], dtype)
        Ru, Rv = p.R_u.astype(dtype), p.R_v.astype(dtype)
        u_noise = self.agent.noise_energy(res, Ru, 1.0, agent_seat) if res is not None else None
        v_noise = self.adversary.noise_energy(res, Rv, 1.0, adversary_seat) if res is not None else None
        risk = self._risk(x, t, u, v, horizons, p)
        finite = jnp.all(jnp.isfinite(u), axis=-1) & jnp.all(jnp.isfinite(v), axis=-1)
        return dict(u=u, v=v, u_noise=zeros if u_noise is None else u_noise,
                    v_noise=zeros if v_noise is None else v_noise, risk=risk, finite=finite)

    def _noise(self, k, a, h, run_ids, keys):
        """Standard normals ``(R, k)`` of each run's part ``[a, a + h)`` (fine ticks) of step ``k``, and its
        bridge-test uniforms: a whole step's are the step's own; a part's come from Lévy's construction."""
        s, dtype = self.structure, self.dtype
        key_true, key_bridge = keys
        ids = run_ids.astype(jnp.uint32)
        eps = sprandom.normals(key_true, ids, k, s.k, dtype)
        u_step = sprandom.uniforms(key_true, ids, k, sprandom.UniformStream.BRIDGE_EXIT, dtype)
        W = eps  # the step's increment in units of √Δ
        start, length = jnp.zeros_like(a), jnp.full_like(a, TICKS)
        for level in range(1, LEVELS + 1):
            half = TICKS >> level
            split = h < length
            node = start // (2 * half)  # the node's index at the level above
            Z = sprandom.normals(key_bridge, ids, (k * (LEVELS + 1) + level) * TICKS + node, s.k, dtype)
            left = 0.5 * W + (0.5 * np.sqrt(2 * half / TICKS)) * Z  # in units of √Δ
            right_side = a >= start + half
            W = jnp.where(split[:, None], jnp.where(right_side[:, None], W - left, left), W)
            start = jnp.where(split & right_side, start + half, start)
            length = jnp.where(split, half, length)
        whole = h == TICKS
        scale = jnp.sqrt(jnp.asarray(TICKS, dtype) / jnp.maximum(h, 1).astype(dtype))  # √Δ / √(part)
        eps = jnp.where(whole[:, None], eps, W * scale[:, None])
        u_part = sprandom.uniforms(key_true, ids, k * TICKS + a, sprandom.UniformStream.BRIDGE_EXIT_FINE, dtype)
        return eps, jnp.where(whole, u_step, u_part)

    def _step(self, x, alive, u, v, noise_rates, k, a, h, run_ids, keys, p: GameParameters):
        """One step of each live run from fine tick ``a`` of grid step ``k`` over ``h`` ticks (``h = TICKS``:
        the whole step) with the held controls ``u``, ``v`` (and their Monte Carlo noise energy per unit
        time, ``noise_rates``): the new state, exits, costs and the step's exit probability.  The step
        is the estimator's (``EngineOptions.scheme``): Euler, or Heun's corrector for the held drift."""
        s, dtype = self.structure, self.dtype
        dt = float(s.dt)
        whole = h == TICKS
        length = jnp.where(whole, jnp.asarray(dt, dtype), h.astype(dtype) * jnp.asarray(dt / TICKS, dtype))
        root = jnp.where(whole, jnp.asarray(np.sqrt(dt), dtype), jnp.sqrt(length))
        t = (jnp.asarray(s.t0, dtype) + k.astype(dtype) * jnp.asarray(dt, dtype)
             + a.astype(dtype) * jnp.asarray(dt / TICKS, dtype))
        b = self._drift(x, t, u, v, p)
        Sigma = jax.vmap(s.sigma, in_axes=(0, 0, None))(x, t, p)
        eps, uniform = self._noise(k, a, h, run_ids, keys)
        x_next = x + b * length[:, None] + jnp.einsum("rnk,rk->rn", Sigma, eps) * root[:, None]
        if self.heun:
            x_next = x_next + 0.5 * (self._drift(x_next, t + length, u, v, p) - b) * length[:, None]
        signed_distance = s.safe_set.signed_distance
        dist, grad = jax.vmap(jax.value_and_grad(signed_distance))(x)
        out = ~(jax.vmap(signed_distance)(x_next) > 0)
        if self.bridge:
            prob = bridge_crossing_probability(dist, jax.vmap(signed_distance)(x_next), grad, jnp.swapaxes(Sigma, 1, 2),
                                               length)
            out = out | (uniform < prob)
        grad = jnp.nan_to_num(grad)
        hazard = first_passage(dist, jnp.sum(grad * b, axis=-1),
                               jnp.sum(jnp.einsum("rnk,rn->rk", Sigma, grad) ** 2, axis=-1), length)
        V = jax.vmap(s.state_cost, in_axes=(0, 0))(x, t)
        control_cost = 0.5 * jnp.einsum("rm,mn,rn->r", u, p.R_u.astype(dtype), u)
        adversary_cost = 0.5 * jnp.einsum("rl,lj,rj->r", v, p.R_v.astype(dtype), v)
        finite = jnp.all(jnp.isfinite(x_next), axis=-1)
        x_next = jnp.where(alive[:, None], x_next, x)
        u_rate, v_rate = noise_rates
        return dict(x=x_next, alive=alive & ~out, exited_now=alive & out, running=(control_cost + V) * length,
                    adv=adversary_cost * length, energy=jnp.sum(v * v, axis=-1) * length,
                    u_noise=u_rate * length, v_noise=v_rate * length,
                    hazard=jnp.where(alive, hazard, 0.0), finite=finite | ~alive)


#: the true systems by game structure, policies and options (bounded)
_SYSTEMS = LRU("closed-loop true systems", 8)


def true_system(structure: GameStructure, agent: Policy, adversary: Policy, opts: EngineOptions) -> TrueSystem:
    """The (cached) :class:`TrueSystem` of this structure, pair of policies and options."""
    return _SYSTEMS.get((structure, agent, adversary, opts), lambda: TrueSystem(structure, agent, adversary, opts))
