"""The value's features: tensor-product Legendre polynomials of total degree ≤ d on a box.

``Ĵ(x) = Σ_b c_b Π_i P_{b_i}(z_i)``, ``z = clip((x − centre) / half_width, −1, 1)``.  One code path
evaluates the features for a single state in the compiled kernels (scalars, row by row) and for many
states on the host (NumPy columns), so the kernels' gradient is the fitted one.  Outside the box the
gradient is the one at the nearest point of the box (``z`` clipped): bounded, where a polynomial's
would grow without bound.

Near ``T`` the value has a boundary layer at an exit boundary, ``σ√(T − t)`` wide, that no polynomial of
these degrees resolves; the fit adds **layer features** there, ``g(d(x)/(c_k σ_b √(T − t + τ₀)))`` with
``d`` the safe set's signed distance, ``σ_b`` the noise's width across the boundary and a few scales
``c_k`` (:func:`layer_profile`, ``g(z) = erfc(z/√2)``: the heat kernel's exit probability at a flat wall).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.special import erfc

__all__ = ["LegendreBasis", "SQRT_2_PI", "layer_profile", "layer_slope"]


def _legendre(z, degree: int):
    """``[P_0(z) … P_d(z)]`` and their derivatives, by the three-term recurrence (any array ``z``)."""
    one = z * 0 + 1
    P, dP = [one], [z * 0]
    if degree >= 1:
        P.append(z)
        dP.append(one)
    for j in range(1, degree):
        P.append(((2 * j + 1) * z * P[j] - j * P[j - 1]) / (j + 1))
        dP.append(dP[j - 1] + (2 * j + 1) * P[j])
    return P, dP


@dataclass(frozen=True)
class LegendreBasis:
    """The tensor-product Legendre polynomials in ``n`` variables of total degree at most ``degree``."""

    n: int
    degree: int

    @cached_property
    def indices(self) -> tuple[tuple[int, ...], ...]:
        """The multi-indices, by total degree then lexicographically (the constant first)."""
        out = [b for b in itertools.product(range(self.degree + 1), repeat=self.n) if sum(b) <= self.degree]
        return tuple(sorted(out, key=lambda b: (sum(b), tuple(-v for v in b))))

    @property
    def size(self) -> int:
        return len(self.indices)

    def _tables(self, zs):
        return [_legendre(z, max(self.degree, 1)) for z in zs]

    def gradient(self, zs, coef, count: int | None = None) -> list:
        """``∂Ĵ/∂z_i`` for coordinates ``zs`` (a list of ``n`` scalars or arrays) and coefficients ``coef``
        (indexable) of the first ``count`` features (all: ``None``): a list of ``n``."""
        tables = self._tables(zs)
        out = []
        for i in range(self.n):
            acc = None
            for j, b in enumerate(self.indices[:count]):
                if b[i] == 0:
                    continue  # a constant in z_i
                term = coef[j] * tables[i][1][b[i]]
                for l, e in enumerate(b):
                    if l != i and e:
                        term = term * tables[l][0][e]
                acc = term if acc is None else acc + term
            out.append(zs[i] * 0 if acc is None else acc)
        return out

    def value(self, zs, coef, count: int | None = None):
        """``Σ_b coef_b P_b(z)`` over the first ``count`` features (all: ``None``) at coordinates ``zs``."""
        tables = self._tables(zs)
        acc = None
        for j, b in enumerate(self.indices[:count]):
            term = coef[j]
            for i, e in enumerate(b):
                if e:
                    term = term * tables[i][0][e]
            acc = term if acc is None else acc + term
        return zs[0] * 0 if acc is None else acc

    def count_up_to(self, degree: int) -> int:
        """How many features have total degree at most ``degree`` (they come first)."""
        return sum(1 for b in self.indices if sum(b) <= degree)

    def values_matrix(self, Z: np.ndarray) -> np.ndarray:
        """The features at the rows of ``Z (P, n)`` (host, float64): ``(P, size)``."""
        tables = self._tables([np.asarray(Z[:, i], float) for i in range(self.n)])
        cols = []
        for b in self.indices:
            v = np.ones(Z.shape[0])
            for i, e in enumerate(b):
                if e:
                    v = v * tables[i][0][e]
            cols.append(v)
        return np.stack(cols, axis=1)

    def penalty(self) -> np.ndarray:
        """The roughness penalty: Legendre ``P_j`` is the eigenfunction of ``−d/dz (1 − z²) d/dz`` with
        eigenvalue ``j(j + 1)``, so ``Σ_i b_i(b_i + 1)`` is a tensor feature's "curvature"; its square
        (plus one) weighs each coefficient."""
        curv = np.array([sum(e * (e + 1) for e in b) for b in self.indices], float)
        return np.diag(1.0 + curv ** 2)

    def gradient_values(self, Z: np.ndarray, coef: np.ndarray) -> np.ndarray:
        """``∂Ĵ/∂z`` at the rows of ``Z (P, n)``: ``(P, n)``."""
        return np.einsum("pcn,c->pn", self.gradient_matrix(Z), coef)

    def gradient_matrix(self, Z: np.ndarray) -> np.ndarray:
        """``∂ feature / ∂z`` at the rows of ``Z (P, n)``: ``(P, size, n)``."""
        tables = self._tables([np.asarray(Z[:, i], float) for i in range(self.n)])
        out = np.zeros((Z.shape[0], self.size, self.n))
        for j, b in enumerate(self.indices):
            for i in range(self.n):
                if not b[i]:
                    continue
                v = tables[i][1][b[i]]
                for l, e in enumerate(b):
                    if l != i and e:
                        v = v * tables[l][0][e]
                out[:, j, i] = v
        return out


#: ``√(2/π)``: the layer profile's slope at the wall, ``|g′(0)|``
SQRT_2_PI = float(np.sqrt(2.0 / np.pi))


def layer_profile(z: np.ndarray) -> np.ndarray:
    """The boundary layer's profile ``g(z) = erfc(z/√2)`` (host): the probability that a Brownian motion
    started ``z`` of its standard deviations inside a flat wall crosses it."""
    return erfc(np.asarray(z, float) / np.sqrt(2.0))


def layer_slope(z, exp=np.exp):
    """``g′(z) = −√(2/π) e^{−z²/2}``: on the host with NumPy's ``exp``, in the kernels with ``jnp.exp``."""
    return -SQRT_2_PI * exp(-0.5 * z * z)
