"""The iteration: sample paths of the augmented game, a regression per time level, repeat.

Iteration ``k`` simulates ``paths`` sample paths from the start state with the augmentation of
the previous fit ``q_{k−1} = ∇Ĵ_{k−1}`` (``q_0 = 0``: the first iteration is the plain path
integral with the residual dropped), one compiled simulator for every iteration (the fit's
coefficients are an input), and regresses at each time level ``t_a`` the paths' weights
``exp(−S_a/λ)`` (``S_a`` a path's cost from ``t_a`` on) on the Legendre features of their states
there: by the Markov property that is the least-squares projection of ``ξ(·, t_a)``, a regression
Monte Carlo (Longstaff–Schwartz, Tsitsiklis–Van Roy) of the linear equation, so that every path
serves every level and no path integral is nested in another.  ``Ĵ_k = −λ log ξ̂_k`` is then projected
onto the same features (the table holds ``Ĵ``'s coefficients).  All iterations share one set of
normals (common random numbers): an iteration is one deterministic map of the coefficients,
whose fixed point Anderson mixing finds (Picard converges linearly and oscillates where ``D`` is
large; Anderson's extrapolation over the last few iterates removes most of that).

The residual of iteration ``k`` is the relative change of the fitted gradient over the states the
paths visit, ``‖q_k − q_{k−1}‖ / ‖q_k‖`` (sums over the alive paths' states at every level), with the
change of ``J`` at the start state (the paths' own estimate there); the iteration stops when both
are within ``grad_tol`` and ``tol`` (relative), or after ``max_iterations``.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
from scipy.special import logsumexp

from .._cache import LRU, jitted
from .._engine import random as sprandom
from .._engine.options import EngineOptions, check_scheme, dtype_of
from .._estimate.estimator import Estimator, trace_count
from ..game import Game, GameParameters, GameStructure
from .augmentation import ValueAugmentation, form_matrices, sign_split
from .basis import LegendreBasis, layer_profile, layer_slope
from .design import Linearization, box_of, level_steps, linearization, regression_paths, regression_traces

__all__ = ["Iterative", "IterationResult", "AugmentedEstimator", "iterate", "augmented_estimator"]

#: compiled estimators of augmented structures by structure, batch shape and options (bounded)
_ESTIMATORS = LRU("iterative estimators", 8)

#: the default total degree of the value's fit by state dimension (dimension 5 and up: 2)
DEFAULT_DEGREE = {1: 12, 2: 6, 3: 4, 4: 3}


@dataclass(frozen=True)
class Iterative:
    """Settings of ``method="iterative"`` (docs/iterative.md).

    scheme: the iterations' form (:mod:`saddlepath._iterative.augmentation`): ``"newton"`` (default:
        the residual linearised at the previous iterate, which shifts the paths' drift by ``−Dq``,
        integrated by the stochastic Heun step; its error is quadratic in the fit's) or
        ``"picard"`` (the residual added to the state cost of the uncontrolled paths).  The answers
        (``solve``'s estimate, the closed loop's decisions) are the iterations' form at the converged
        fit (:attr:`IterationResult.answer_form`), or the exact path integral where ``D = 0``.
    degree: total degree of the Legendre features of the value's fit (``None``: by dimension,
        :data:`DEFAULT_DEGREE`).
    levels: time levels the value is fitted at (graded towards ``T`` by ``grading``).
    paths: sample paths per iteration (every path gives a sample at every level it reaches).
    max_iterations, tol, grad_tol: the stopping rule (relative change of ``J`` at the start state within
        ``tol`` and of the fitted gradient within ``grad_tol``: the regressions' noise in the boundary
        layer near ``T`` leaves the gradient's change at 2–5 % per iteration where ``J`` changes by 0.1 %).
    anderson: iterates Anderson mixing extrapolates over (0: plain fixed-point iteration).
    lam: λ of the answers' path integrals (``None``: the rule of :mod:`saddlepath._iterative.design`).
    iteration_lam: λ of the iterations' path integrals (``None``: ``lam_factor × lam``): a larger λ
        makes ``D`` smaller (Picard contracts faster) and the weights tamer (see docs/iterative.md).
    ridge: the fits' roughness penalty, relative to the mean diagonal of their normal matrices.
    damping: the share of each mixed update taken (1: none; 0.5 settles the cross-axes game).
    picard_tail: the last share of the horizon where Newton iterations take the tail form (Picard along
        ``D``'s negative part; default 0: none; ``None``: the time when the boundary layer is narrower
        than two Euler steps of Newton's drift, the rule before the Heun step).
    layers: scales ``c_k`` of the boundary-layer features ``erfc(d(x)/(√2 c_k σ_b √(T − t)))`` added to the
        fit (:mod:`saddlepath._iterative.basis`; ``()``: none), used at the levels where ``σ_b √(T − t)``
        is at most ``layer_reach`` of the fit box's smallest half width across the boundary.
    replicas: independent iterations ``solve`` runs, each with its own paths and final path integral: the
        answers are their mean, and the standard errors come from their spread, so that they include
        the fit's own noise (not a bias all replicas share).  ``simulate`` runs one.
    """

    scheme: str = "newton"
    degree: int | None = None
    levels: int = 16
    grading: float = 2.0
    paths: int = 50_000
    max_iterations: int = 20
    tol: float = 0.01
    grad_tol: float = 0.05
    anderson: int = 4
    lam: float | None = None
    iteration_lam: float | None = None
    lam_factor: float = 4.0
    picard_tail: float | None = 0.0
    ridge: float = 1e-6
    damping: float = 1.0
    layers: tuple[float, ...] = (0.7, 1.0, 1.5, 2.2)
    layer_reach: float = 0.3
    replicas: int = 1

    def __post_init__(self):
        if self.scheme not in ("newton", "picard"):
            raise ValueError(f"scheme must be 'newton' or 'picard', got {self.scheme!r}")
        for name in ("levels", "paths", "max_iterations", "replicas"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be a positive int, got {getattr(self, name)!r}")
        if int(self.levels) < 2:
            raise ValueError(f"levels must be at least 2, got {self.levels}")
        if self.degree is not None and int(self.degree) < 1:
            raise ValueError(f"degree must be a positive int or None, got {self.degree!r}")
        if int(self.anderson) < 0:
            raise ValueError(f"anderson must be a non-negative int, got {self.anderson}")
        if not (np.isfinite(float(self.lam_factor)) and float(self.lam_factor) > 0):
            raise ValueError(f"lam_factor must be a positive number, got {self.lam_factor}")
        if self.picard_tail is not None and not 0 <= float(self.picard_tail) <= 1:
            raise ValueError(f"picard_tail must be None or in [0, 1], got {self.picard_tail}")
        if not 0 < float(self.damping) <= 1:
            raise ValueError(f"damping must be in (0, 1], got {self.damping}")
        object.__setattr__(self, "layers", tuple(float(c) for c in self.layers))
        if not all(np.isfinite(c) and c > 0 for c in self.layers):
            raise ValueError(f"layers must be positive scales, got {self.layers}")
        if not (np.isfinite(float(self.layer_reach)) and float(self.layer_reach) > 0):
            raise ValueError(f"layer_reach must be a positive number, got {self.layer_reach}")
        for name in ("tol", "grad_tol"):
            if not 0 < float(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be in (0, 1), got {getattr(self, name)}")

    def degree_for(self, n: int) -> int:
        return int(self.degree) if self.degree is not None else DEFAULT_DEGREE.get(n, 2)

    def describe(self) -> dict:
        return dict(scheme=self.scheme, degree=self.degree, levels=self.levels, grading=self.grading,
                    paths=self.paths, max_iterations=self.max_iterations, tol=self.tol,
                    grad_tol=self.grad_tol, anderson=self.anderson,
                    lam=self.lam, iteration_lam=self.iteration_lam, lam_factor=self.lam_factor,
                    picard_tail=self.picard_tail, ridge=self.ridge, damping=self.damping,
                    layers=list(self.layers), layer_reach=self.layer_reach, replicas=self.replicas)


class AugmentedEstimator:
    """A compiled estimator of an augmented structure with one table of coefficients and λ: called as a
    :class:`~saddlepath._estimate.estimator.BoundEstimator` is."""

    def __init__(self, estimator: Estimator, params: GameParameters, lam: float):
        self.estimator, self.lam = estimator, float(lam)
        self.params = params.pack(estimator._np_dtype)

    def __getattr__(self, name):
        return getattr(self.estimator, name)

    def __call__(self, x, k0, run_ids, active, key, alpha=None, tau: float = 0.0, first: float | None = None):
        return self.estimator(x, k0, run_ids, active, key, alpha, params=self.params, tau=tau, first=first)


def augmented_estimator(structure: GameStructure, runs: int, samples: int, opts: EngineOptions) -> Estimator:
    """The (cached) compiled estimator of an augmented structure for ``runs × samples`` paths."""
    key = (structure, int(runs), int(samples), opts)
    return _ESTIMATORS.get(key, lambda: Estimator(structure, int(runs), int(samples), opts))


class _Fitter:
    """The per-level least-squares fits of the value, and the per-step tables built from them."""

    def __init__(self, aug: ValueAugmentation, levels: np.ndarray, game: Game, ridge: float,
                 scales: tuple[float, ...] = (), sigma_b: float = 0.0):
        self.aug, self.basis, n = aug, aug.basis, game.n
        self.c, self.s = np.zeros(n), np.ones(n)
        self.steps, self.ridge = game.steps, float(ridge)
        self.knots = np.concatenate([levels, [game.steps]])
        #: per knot, the range of z where the fit is trusted (the bulk of that level's states)
        self.lo, self.hi = -np.ones((len(self.knots), n)), np.ones((len(self.knots), n))
        self.penalty = np.diag(np.concatenate([np.diag(self.basis.penalty()), np.ones(aug.layers)]))
        # the layer features: widths c_k σ_b, the time left at each knot (floored at half a step), and
        # the knots where they are used (set by :meth:`use_layers` once the box is known)
        self.sigma_b, self.widths = float(sigma_b), float(sigma_b) * np.asarray(scales, float)
        self.T, self.tau0 = float(game.T), 0.5 * float(game.dt)
        self.left = np.maximum(float(game.T) - (float(game.t0) + self.knots * float(game.dt)), 0.0)
        self.layer_on = np.zeros(len(self.knots), bool)
        self.distance = (jitted(jax.vmap(jax.value_and_grad(aug.safe_set.signed_distance)),
                                key=("distance and gradient", aug.safe_set.key())) if aug.layers else None)

    def use_layers(self, reach: float, coords) -> None:
        """Use the layer features at the knots where the noise's width ``σ_b √(T − t)`` is at most ``reach``
        of the box's smallest half width along the safe set's coordinates ``coords``."""
        if self.aug.layers and len(coords):
            half = float(np.min(1.0 / self.s[list(coords)]))
            self.layer_on = self.sigma_b * np.sqrt(self.left) <= reach * half

    def _layers(self, P: np.ndarray, a: int) -> tuple[np.ndarray, np.ndarray]:
        """The layer features ``(P, layers)`` at the states ``P`` and knot ``a``'s time, and their gradients
        ``(P, layers, n)``; zero at knots that do not use them."""
        L = self.aug.layers
        if not (L and self.layer_on[a] and P.shape[0]):
            return np.zeros((P.shape[0], L)), np.zeros((P.shape[0], L, P.shape[1]))
        rows = 1 << max(int(P.shape[0] - 1).bit_length(), 8)  # padded: a few compilations, not one per count
        padded = np.concatenate([P, np.repeat(P[:1], rows - P.shape[0], axis=0)])
        d, grad = (np.asarray(v, float)[:P.shape[0]] for v in self.distance(jnp.asarray(padded)))
        w = self.widths[None, :] * np.sqrt(self.left[a] + self.tau0)
        z = d[:, None] / w
        return layer_profile(z), (layer_slope(z) / w)[:, :, None] * grad[:, None, :]

    def z(self, P: np.ndarray, a: int | None = None) -> np.ndarray:
        """``z`` of the states ``P``, clipped to the box (or to knot ``a``'s trusted range)."""
        lo, hi = (-1.0, 1.0) if a is None else (self.lo[a], self.hi[a])
        return np.clip((P - self.c) * self.s, lo, hi)

    def trust(self, a: int, P: np.ndarray, share: float = 0.005) -> None:
        """Knot ``a``'s trusted range: the central ``1 − 2 share`` of its states' ``z`` per coordinate."""
        if P.shape[0]:
            z = self.z(P)
            self.lo[a], self.hi[a] = np.quantile(z, share, axis=0), np.quantile(z, 1 - share, axis=0)

    def features(self, P: np.ndarray, a: int) -> np.ndarray:
        """The fit's features at the states ``P`` (in the box) at knot ``a``: polynomials, then layers."""
        return np.hstack([self.basis.values_matrix(self.z(P)), self._layers(P, a)[0]])

    def fit(self, F: np.ndarray, values: np.ndarray) -> np.ndarray:
        """Penalised least-squares coefficients of ``values`` on the feature rows ``F``."""
        C = F.shape[1]
        if F.shape[0] == 0:
            return np.zeros(C)
        G = F.T @ F
        G = G + self.ridge * max(np.trace(G) / C, 1e-300) * self.penalty
        return np.linalg.solve(G, F.T @ values)

    def gradient(self, P: np.ndarray, coef: np.ndarray, a: int) -> np.ndarray:
        """``∇Ĵ`` of knot ``a``'s fit at the states ``P`` (``(P, n)``), as the kernels evaluate it."""
        size = self.basis.size
        out = self.basis.gradient_values(self.z(P, a), coef[:size]) * self.s
        if self.aug.layers:
            out = out + np.einsum("pcn,c->pn", self._layers(P, a)[1], coef[size:])
        return out

    def table(self, coefs: np.ndarray, lin: Linearization, form: str) -> np.ndarray:
        """The ``(steps, width)`` table of ``form`` at ``lin``'s λ: the knots' coefficients and trusted
        ranges interpolated linearly in time."""
        j = np.arange(self.steps)
        a = np.clip(np.searchsorted(self.knots, j, side="right") - 1, 0, len(self.knots) - 2)
        w = np.clip((j - self.knots[a]) / (self.knots[a + 1] - self.knots[a]), 0.0, 1.0)[:, None]
        lerp = lambda v: (1 - w) * v[a] + w * v[a + 1]  # noqa: E731
        C, B = form_matrices(lin.D, form)
        constants = {**lin.constants, "C": C, "B": B, "c": self.c, "s": self.s, "widths": self.widths, "T": self.T,
                     "tau0": self.tau0}
        return self.aug.table(constants, dict(coef=lerp(coefs), lo=lerp(self.lo), hi=lerp(self.hi)))


@dataclass
class IterationResult:
    """What an iteration found: λ and ``D`` (of the answers and of the iterations), the augmented
    structure, the fit (per-level coefficients and the box) and the history."""

    settings: Iterative
    linearization: Linearization  #: λ and D of the answers (the Picard form)
    iteration_linearization: Linearization  #: λ and D of the iterations
    structure: GameStructure  #: the game's structure with the :class:`ValueAugmentation`
    fitter: _Fitter
    coefs: np.ndarray  #: the last fit's coefficients per level (the last row: T)
    history: list[dict] = field(default_factory=list)  #: one record per iteration
    converged: bool = False
    seconds: float = 0.0
    compilations: int = 0  #: regression-simulator compilations the iteration caused (0 or 1)
    tail_steps: int = 0  #: the last steps where Newton iterations use the tail form
    diverged: int = 0  #: the iteration that gave a non-finite value (0: none)

    @property
    def iterations(self) -> int:
        return len(self.history)

    @property
    def residuals(self) -> list[float]:
        """The relative change of the fitted gradient per iteration (NaN for the first)."""
        return [h["grad_change"] for h in self.history]

    def _lin(self, form: str) -> Linearization:
        return self.linearization if form == "picard" else self.iteration_linearization

    def table(self, form: str = "picard") -> np.ndarray:
        """The ``(steps, width)`` table of the last fit in ``form``: ``"picard"`` (the answers', at
        ``lam``), ``"newton"`` (at ``iteration_lam``; its weighted paths follow the saddle point) or
        ``"iteration"`` (the iterations', at ``iteration_lam``, in the scheme's form; Newton's with the
        tail form on the last ``picard_tail`` of the horizon)."""
        newton = form == "newton" or (form == "iteration" and self.settings.scheme == "newton")
        table = self.fitter.table(self.coefs, self._lin(form), "newton" if newton else "picard")
        if form == "iteration" and newton and self.tail_steps:
            tail = np.arange(self.fitter.steps) >= self.fitter.steps - self.tail_steps
            o, (C, B) = self.fitter.aug.offsets(), form_matrices(self._lin(form).D, "tail")
            table[tail, o["C"]], table[tail, o["B"]] = C.reshape(-1), B.reshape(-1)
        return table

    @property
    def answer_form(self) -> str:
        """The form of the answers' path integral: ``"picard"`` (at ``lam``) where ``D = 0`` (the exact path
        integral), else the iterations' own form (``"iteration"``, at ``iteration_lam``): at the fixed point
        the Newton form's error is quadratic in the fit's error, the Picard form's linear."""
        return "picard" if self.linearization.exact else "iteration"

    def parameters(self, game: Game, form: str = "picard") -> GameParameters:
        """``game``'s numbers with the λ and table of ``form``."""
        return game.parameters(lam=False)._replace(lam=np.float64(self._lin(form).lam), augment=self.table(form))

    def bind(self, estimator: Estimator, game: Game, form: str = "picard") -> AugmentedEstimator:
        return AugmentedEstimator(estimator, self.parameters(game, form), self._lin(form).lam)

    def describe(self) -> dict:
        lin, it = self.linearization, self.iteration_linearization
        return dict(method="iterative", lam=lin.lam, lam_rule=lin.rule, mu=lin.mu.tolist(), D=lin.D.tolist(),
                    iteration_lam=it.lam, exact=lin.exact, iterations=self.iterations, converged=self.converged,
                    seconds=self.seconds, compilations=self.compilations, features=self.fitter.aug.size,
                    levels=int(len(self.fitter.knots) - 1), settings=self.settings.describe(), history=self.history)


def _setup(game: Game, settings: Iterative, k0: int) -> IterationResult:
    """λ's, the augmented structure and an empty fit."""
    lin = linearization(game, settings.lam)
    lam_it = settings.iteration_lam if settings.iteration_lam is not None else _iteration_lam(lin, settings)
    basis = LegendreBasis(game.n, settings.degree_for(game.n))
    sigma_b = _boundary_noise(game, lin)
    scales = settings.layers if sigma_b > 0 else ()
    aug = ValueAugmentation(game.n, game.m, game.l, game.k, basis, len(scales), game.safe_set if scales else None)
    levels = level_steps(k0, game.steps, settings.levels, settings.grading)
    fitter = _Fitter(aug, levels, game, settings.ridge, scales, sigma_b)
    lin_it = linearization(game, lam_it)
    return IterationResult(settings=settings, linearization=lin, iteration_linearization=lin_it,
                           structure=game.structure.augmented(aug), fitter=fitter,
                           coefs=np.zeros((len(levels) + 1, aug.size)), tail_steps=_tail_steps(game, lin_it, k0, settings))


def _iteration_lam(lin: Linearization, settings: Iterative) -> float:
    """The iterations' default λ: ``lam_factor × lam``; for the Picard scheme no more than ``1/μ_max`` where
    the agent dominates some noise direction (``μ_max > 0``): a larger λ would make ``D`` positive there,
    and Picard's augmented cost ``−½qᵀDq`` unbounded below along it.  Newton's cost ``½qᵀDq`` takes ``D``
    of either sign (its tail form splits it, :func:`~saddlepath._iterative.augmentation.form_matrices`)."""
    lam = settings.lam_factor * lin.lam
    top = float(np.max(lin.mu))
    return min(lam, 1.0 / top) if top > 0 and settings.scheme == "picard" else lam


def _tail_steps(game: Game, lin: Linearization, k0: int, settings: Iterative) -> int:
    """The tail of Newton iterations, in steps: ``picard_tail`` of the horizon, or (``None``) the
    time before ``T`` when the layer at the boundary, ``σ_b √(T − t)`` wide (``σ_b²`` the noise's smallest
    variance along the safe set's coordinates), is narrower than 2 steps of Newton's drift across it,
    ``|D₋| η Δ/σ_b`` per ``√(T − t)`` (the drift ``−D₋q`` towards the exit with ``|q| ≈ η / (σ_b √(T − t))``
    there): ``T − t < 4 ‖D₋‖ η Δ / σ_b²``, at most half the horizon."""
    left = game.steps - k0
    if settings.picard_tail is not None:
        return int(round(float(settings.picard_tail) * left))
    var = _boundary_noise(game, lin) ** 2
    if not var:
        return 0  # no noise across the boundary: no diffusive layer
    push = np.linalg.norm(sign_split(lin.D)[1], 2)  # ‖D₋‖: the drift towards the exit
    tau = 4.0 * push * float(game.eta) * game.dt / var
    return int(min(np.ceil(tau / game.dt), left // 2))


def _boundary_noise(game: Game, lin: Linearization) -> float:
    """``σ_b``: the noise's smallest standard deviation along the safe set's coordinates (0 where it has
    none, or where some direction across the boundary has no noise: no diffusive layer there)."""
    coords = sorted(game.safe_set.coords)
    var = np.linalg.eigvalsh(lin.A[np.ix_(coords, coords)]).min() if coords else 0.0
    return float(np.sqrt(var)) if var > 1e-12 * max(np.max(np.abs(lin.A)), 1e-300) else 0.0


class _Map:
    """One iteration as a map of the coefficients: simulate with the table of ``coefs``, regress."""

    def __init__(self, game: Game, x: np.ndarray, k0: int, opts: EngineOptions, result: IterationResult, seed: int,
                 replica: int = 0):
        self.game, self.result, self.x, self.k0 = game, result, x, int(k0)
        self.dtype = np.dtype(dtype_of(opts.dtype))
        bridge = opts.bridge and not result.structure.bridge_is_trivial()
        self.simulate = regression_paths(result.structure, int(result.settings.paths), self.dtype, bridge,
                                         heun=check_scheme(opts.scheme) == "heun")
        words = (replica,) if replica else ()  # (replica 0: the numbers of a single iteration)
        self.key = jax.random.PRNGKey(int(sprandom.seed_key(seed, sprandom.Stream.ITERATIVE_DESIGN, *words)))
        levels = result.fitter.knots[:-1]
        self.level_of_step = np.full(game.steps, -1, np.int32)
        self.level_of_step[levels] = np.arange(len(levels))
        self.sigma = np.asarray(game.parameters(lam=False).Sigma, float)
        self.psi = jitted(jax.vmap(result.structure.psi), key=("terminal cost", result.structure.psi))
        self.lam = result._lin("iteration").lam

    def paths(self):
        r = self.result
        out = self.simulate(jnp.asarray(self.x, self.dtype), jnp.int32(self.k0),
                            jnp.asarray(r.table("iteration"), self.dtype), jnp.asarray(self.sigma, self.dtype),
                            jnp.asarray(self.game.eta, self.dtype), self.key, jnp.asarray(self.level_of_step))
        L = len(r.fitter.knots) - 1  # (the simulator's records have a slot for every step)
        X, alive, before, cost = (np.asarray(v, float) for v in jax.device_get(out))
        return X[:L], alive[:L] > 0.5, before[:L], cost

    def __call__(self, coefs: np.ndarray) -> tuple[np.ndarray, float, list]:
        """The next coefficients from ``coefs``, ``J`` at the start state, and the levels' states."""
        r, f = self.result, self.result.fitter
        r.coefs = coefs
        X, alive, before, cost = self.paths()
        lam = self.lam
        J_x = float(-lam * (logsumexp(-cost / lam) - np.log(cost.size)))
        new, points = np.zeros_like(coefs), [X[0][:0]]
        for a in range(1, len(f.knots) - 1):
            P = X[a][alive[a]]
            rest = cost[alive[a]] - before[a][alive[a]]
            shift = float(np.min(rest)) if rest.size else 0.0
            F = f.features(P, a)
            w = np.exp(-(rest - shift) / lam)
            # ξ̂ e^{shift/λ} at the states; a conditional mean lies within the range of what is averaged,
            # and a polynomial that leaves it (a negative ξ̂ where the weights are steep) would give a
            # J of hundreds of λ there, and a gradient that blows the next iteration up
            xi = np.clip(F @ f.fit(F, w), w.min(), w.max()) if w.size else w
            new[a] = f.fit(F, shift - lam * np.log(xi))  # Ĵ = −λ log ξ̂, projected onto the features
            points.append(P[:4096])  # (the residual's states: a sample)
        new[0] = new[1]  # the start level has one state: the first level's fit holds from t0
        last = X[-1][alive[-1]]
        psi = np.asarray(self.psi(jnp.asarray(last, self.dtype)), float) if last.size else np.zeros(0)
        new[-1] = f.fit(f.features(last, len(f.knots) - 1), psi)
        return new, J_x, points


def iterate(game: Game, x: np.ndarray, k0: int, opts: EngineOptions, settings: Iterative, seed: int,
            replica: int = 0) -> IterationResult:
    """The iteration from ``(x, t0 + k0 Δ)`` (see the module notes), on replica ``replica``'s paths."""
    t_start, traces = time.perf_counter(), regression_traces()
    result = _setup(game, settings, k0)
    step = _Map(game, x, k0, opts, result, seed, replica)
    X, alive, _, _ = step.paths()  # the uncontrolled paths fix the box of the fit (kept: one map)
    result.fitter.c, result.fitter.s = box_of(X[1:], alive[1:])
    for a in range(1, len(result.fitter.knots)):  # the trusted ranges of the levels (T: the last level's)
        result.fitter.trust(a, X[min(a, X.shape[0] - 1)][alive[min(a, X.shape[0] - 1)]])
    result.fitter.lo[0], result.fitter.hi[0] = result.fitter.lo[1], result.fitter.hi[1]
    result.fitter.use_layers(settings.layer_reach, sorted(game.safe_set.coords))
    mixer = _Anderson(int(settings.anderson))
    coefs, prev_J = np.zeros_like(result.coefs), None
    # where D = 0 (Assumption 1 holds with the answers' λ) one iteration fits the value for the
    # directions without noise, and the answers are the exact path integral
    for it in range(1, (1 if result.linearization.exact else settings.max_iterations) + 1):
        t_it = time.perf_counter()
        new, J_x, points = step(coefs)
        if not (np.isfinite(J_x) and np.all(np.isfinite(new))):
            result.diverged = it  # keep the last finite fit; the answers use it
            break
        record = _record(it, result.fitter, points, new, coefs if it > 1 else None, J_x, prev_J,
                         time.perf_counter() - t_it)
        result.history.append(record)
        prev_J = J_x
        done = result.linearization.exact or (it > 1 and record["grad_change"] <= settings.grad_tol
                                              and record["value_change"] <= settings.tol * max(abs(J_x), 1e-12))
        coefs = new if done else coefs + settings.damping * (mixer(coefs, new) - coefs)
        if done:
            result.converged = True
            break
    result.coefs = coefs
    if result.diverged:
        warnings.warn(f"method='iterative' diverged: iteration {result.diverged} gave a non-finite value; the answers "
                      "use the last finite fit.  Try Iterative(damping=0.3) or a larger iteration_lam "
                      "(docs/iterative.md)", RuntimeWarning, stacklevel=3)
    elif not result.converged:
        warnings.warn(f"method='iterative' did not converge in {settings.max_iterations} iterations (last change of "
                      f"the fitted gradient {result.history[-1]['grad_change']:.3g}, grad_tol {settings.grad_tol}; of J "
                      f"{result.history[-1]['value_change']:.3g}, tol {settings.tol} relative)",
                      RuntimeWarning, stacklevel=3)
    result.seconds = time.perf_counter() - t_start
    result.compilations = regression_traces() - traces
    return result


class _Anderson:
    """Anderson mixing of a fixed-point iteration ``x ↦ G(x)`` over the last ``memory`` iterates
    (type II, undamped): the next iterate is ``G(x_k) − ΔG γ`` with ``γ`` the least-squares fit of the
    residual ``G(x_k) − x_k`` by the residuals' differences ``ΔF``."""

    def __init__(self, memory: int):
        self.memory, self.xs, self.gs = memory, [], []

    def __call__(self, x: np.ndarray, g: np.ndarray) -> np.ndarray:
        if not self.memory:
            return g
        self.xs.append(x.reshape(-1).copy())
        self.gs.append(g.reshape(-1).copy())
        self.xs, self.gs = self.xs[-(self.memory + 1):], self.gs[-(self.memory + 1):]
        if len(self.xs) < 2:
            return g
        F = np.stack([gi - xi for gi, xi in zip(self.gs, self.xs)], axis=1)
        dF, dG = np.diff(F, axis=1), np.diff(np.stack(self.gs, axis=1), axis=1)
        gamma = np.linalg.lstsq(dF, F[:, -1], rcond=None)[0]
        return (self.gs[-1] - dG @ gamma).reshape(g.shape)


def _record(it: int, fitter: _Fitter, points: list, new: np.ndarray, old: np.ndarray | None, J_x: float,
            prev_J: float | None, seconds: float) -> dict:
    """One iteration's record: ``J`` at the start state, its change, the fitted gradient's change."""
    if old is None:
        change = float("nan")
    else:
        pairs = [(fitter.gradient(P, new[a], a), fitter.gradient(P, old[a], a)) for a, P in enumerate(points) if P.size]
        num = sum(float(np.sum((g_new - g_old) ** 2)) for g_new, g_old in pairs)
        den = sum(float(np.sum(g_new ** 2)) for g_new, _ in pairs)
        change = float(np.sqrt(num / den)) if den > 0 else 0.0
    return dict(iteration=it, value=J_x, value_change=float("nan") if prev_J is None else abs(J_x - prev_J),
                grad_change=change, states=int(sum(P.shape[0] for P in points)), seconds=seconds)


_ = trace_count  # the estimator's compilations are counted where the answers are computed
