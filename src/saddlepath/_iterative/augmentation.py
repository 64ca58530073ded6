"""The term the compiled kernels add to the paths of an iteration, and the saddle point's gains.

With ``A = ΣΣᵀ`` and ``M = G_uR_u⁻¹G_uᵀ − G_vR_v⁻¹G_vᵀ`` written ``M = A/λ + D``, the HJI equation
``−∂_t J = V + fᵀ∇J − ½∇JᵀM∇J + ½tr(A∇²J)`` is Cole–Hopf linear but for ``−½∇JᵀD∇J``.  With
``q = ∇Ĵ`` a fitted gradient (:class:`~saddlepath._iterative.basis.LegendreBasis` coefficients, one row
per step of a table that is a kernel input), the residual becomes one of three linear terms, chosen by
the row's cost and drift matrices ``(C, B)``: ``dV = ½ qᵀCq``, ``df = −Bq`` (inputs too: every form shares
one compilation):

* **Picard** ``(−D, 0)``, the issue's form: ``dV = −½ qᵀDq``, no drift: the residual evaluated at ``q``
  and added to the state cost of the *uncontrolled* paths;
* **Newton** ``(D, D)``: ``dV = +½ qᵀDq`` and ``df = −Dq``: the residual linearised at ``q``
  (``−½pᵀDp ≈ ½qᵀDq − (Dq)ᵀp``), i.e. policy iteration on the part of the players' controls that the
  Cole–Hopf transform does not absorb, the path integral optimising the rest;
* **tail** ``(D₊ − D₋, D₊)`` with ``D = D₊ + D₋`` split by the signs of its eigenvalues: Newton along
  ``D₊`` (the agent's unabsorbed part: a drift away from the exit), Picard along ``D₋`` (no drift towards
  it), so that the augmented cost ``½qᵀ(D₊ − D₋)q ≥ 0`` and no drift crosses the boundary layer at ``T``;
  where ``D ≤ 0`` it is the Picard form.

In every form the equation is linear in ``ξ = exp(−J/λ)``, solved by the path integral over
``dx = (f + df) dt + Σ dw``, and at ``q = ∇J`` its solution is the HJI solution.  The saddle point from the
weighted first-step noise ``m``: ``A∇J = −λ Σ m/√h`` gives ``∇J`` on the noise's range, the fit gives the
rest (directions where a control acts without noise): ``∇J = −λA⁺Σm/√h + (I − AA⁺) q`` and
``u* = −R_u⁻¹G_uᵀ∇J``, ``v* = R_v⁻¹G_vᵀ∇J``.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from ..game import Augmentation
from ..sets import SafeSet
from .basis import LegendreBasis, layer_slope

__all__ = ["FORMS", "form_matrices", "sign_split", "ValueAugmentation"]

#: the forms of the residual term (see the module notes)
FORMS = ("picard", "newton", "tail")


def sign_split(D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(D₊, D₋)``: the parts of the symmetric ``D`` with its positive and its negative eigenvalues."""
    w, U = np.linalg.eigh(0.5 * (D + D.T))
    return (U * np.maximum(w, 0)) @ U.T, (U * np.minimum(w, 0)) @ U.T


def form_matrices(D: np.ndarray, form: str) -> tuple[np.ndarray, np.ndarray]:
    """The row's cost and drift matrices ``(C, B)`` of ``form`` for ``D`` (symmetric)."""
    if form == "picard":
        return -D, np.zeros_like(D)
    if form == "newton":
        return D, D
    if form == "tail":
        plus, minus = sign_split(D)
        return plus - minus, plus
    raise ValueError(f"form must be one of {FORMS}, got {form!r}")


@dataclass(frozen=True, eq=False)
class ValueAugmentation(Augmentation):
    """The fitted value's residual term for a game of ``n`` states, ``m``/``l`` controls, ``k`` noises.

    The value's fit ``Ĵ = Σ_b c_b P_b(z)`` on the Legendre features of ``z``
    (:class:`~saddlepath._iterative.basis.LegendreBasis`).  A row holds, in order: the box's centre
    ``c`` (n) and inverse half widths ``s`` (n); the step's range ``[lo, hi]`` of ``z`` where the fit is
    trusted (2n; outside it the gradient is the one at the range's nearest point, bounded where a
    polynomial's would grow); the form's cost and drift matrices ``C``, ``B`` (n·n each,
    :func:`form_matrices`); ``W_u = λR_u⁻¹G_uᵀA⁺Σ`` (m·k), ``W_v = −λR_v⁻¹G_vᵀA⁺Σ`` (l·k),
    ``N_u = −R_u⁻¹G_uᵀ(I − AA⁺)`` (m·n), ``N_v = R_v⁻¹G_vᵀ(I − AA⁺)`` (l·n); the layer features' widths
    ``c_k σ_b`` (``layers``), ``T`` and the floor ``τ₀`` of ``T − t`` (:mod:`~saddlepath._iterative.basis`);
    then the step's coefficients (the polynomials', then the layer features')."""

    n: int
    m: int
    l: int  # noqa: E741 - the paper's name
    k: int
    basis: LegendreBasis
    layers: int = 0  #: boundary-layer features (``safe_set``'s signed distance; 0: none)
    safe_set: SafeSet | None = None

    def key(self) -> tuple:
        return ("value-augmentation", self.n, self.m, self.l, self.k, self.basis.degree, self.layers)

    def __hash__(self) -> int:
        return hash(self.key())

    def __eq__(self, other) -> bool:
        return isinstance(other, ValueAugmentation) and self.key() == other.key()

    @property
    def size(self) -> int:
        """Coefficients of one fit: the polynomials', then the layer features'."""
        return self.basis.size + self.layers

    @property
    def _sizes(self) -> list[tuple[str, int]]:
        n, m, l, k = self.n, self.m, self.l, self.k
        return [("c", n), ("s", n), ("lo", n), ("hi", n), ("C", n * n), ("B", n * n), ("W_u", m * k), ("W_v", l * k),
                ("N_u", m * n), ("N_v", l * n), ("widths", self.layers), ("T", 1), ("tau0", 1), ("coef", self.size)]

    @property
    def width(self) -> int:
        return sum(size for _, size in self._sizes)

    def offsets(self) -> dict[str, slice]:
        out, at = {}, 0
        for name, size in self._sizes:
            out[name] = slice(at, at + size)
            at += size
        return out

    def table(self, constants: dict[str, np.ndarray], per_step: dict[str, np.ndarray]) -> np.ndarray:
        """The ``(steps, width)`` table: the ``constants`` (by the row's names) in every row, the entries
        that vary by step (``per_step[name]``, ``(steps, size)``) in theirs."""
        rows = next(iter(per_step.values())).shape[0]
        out = np.zeros((rows, self.width))
        for name, sl in self.offsets().items():
            size = sl.stop - sl.start
            if not size:
                continue
            value = per_step[name] if name in per_step else np.asarray(constants[name], float).reshape(1, -1)
            out[:, sl] = np.broadcast_to(np.asarray(value, float).reshape(-1, size), (rows, size))
        return out

    # ------------------------------------------------------------------ one state, in the kernels
    def gradient(self, x, t, row) -> list:
        """``q = ∇Ĵ`` at one state ``x (n,)`` and time ``t`` from a row: a list of ``n`` scalars."""
        o = self.offsets()
        c, s, coef, lo, hi = row[o["c"]], row[o["s"]], row[o["coef"]], row[o["lo"]], row[o["hi"]]
        zs = [jnp.clip((x[i] - c[i]) * s[i], lo[i], hi[i]) for i in range(self.n)]
        gz = self.basis.gradient(zs, coef)
        q = [gz[i] * s[i] for i in range(self.n)]
        if not self.layers:
            return q
        # Σ_k a_k g′(d/w_k) ∇d / w_k, w_k = c_k σ_b √(T − t + τ₀): the layer features' gradient
        d, grad_d = jax.value_and_grad(self.safe_set.signed_distance)(x)
        root = jnp.sqrt(jnp.maximum(row[o["T"]][0] - t, 0.0) + row[o["tau0"]][0])
        widths, size = row[o["widths"]], self.basis.size
        slope = sum(coef[size + j] * layer_slope(d / (widths[j] * root), jnp.exp) / (widths[j] * root)
                    for j in range(self.layers))
        return [q[i] + slope * grad_d[i] for i in range(self.n)]

    def terms(self, x, t, row):
        n = self.n
        q = self.gradient(x, t, row)
        o = self.offsets()
        C, B = row[o["C"]], row[o["B"]]
        mat = lambda W, i: sum((W[i * n + j] * q[j] for j in range(1, n)), W[i * n] * q[0])  # noqa: E731
        Cq = [mat(C, i) for i in range(n)]
        quad = sum((q[i] * Cq[i] for i in range(1, n)), q[0] * Cq[0])
        return 0.5 * quad, jnp.stack([-mat(B, i) for i in range(n)])

    def controls(self, x, t, row, p, sqrt_h):
        o = self.offsets()
        q = jnp.stack(self.gradient(x, t, row))
        W_u, W_v = row[o["W_u"]].reshape(self.m, self.k), row[o["W_v"]].reshape(self.l, self.k)
        N_u, N_v = row[o["N_u"]].reshape(self.m, self.n), row[o["N_v"]].reshape(self.l, self.n)
        scale = 1.0 / sqrt_h
        return W_u * scale, W_v * scale, N_u @ q, N_v @ q
