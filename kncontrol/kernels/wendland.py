r"""Wendland's compactly supported profiles (the radial factor of every kernel of the package).

The Wendland profile :math:`\phi_{d,k} = I^k (1-r)_+^l`, with
:math:`l = \lfloor d/2 \rfloor + k + 1` and :math:`(Ig)(r) = \int_r^\infty t g(t)\,dt`,
is a polynomial on :math:`[0, 1]` and zero beyond. Its radial kernel
:math:`\phi_{d,k}(|x - x'|/\sigma)` on :math:`\mathbb{R}^d` has the Sobolev space
:math:`H^{(d+1)/2 + k}` as native space (paper, footnote on Wendland kernels).
The linear–radial kernel of the paper's §2.2 multiplies it by :math:`x \cdot x'`.

The kernels built on these profiles are in :mod:`kncontrol.kernels.radial`
(:class:`~kncontrol.kernels.radial.RadialKernel`,
:class:`~kncontrol.kernels.radial.LinearRadialKernel`) and
:mod:`kncontrol.kernels.product` (:class:`~kncontrol.kernels.product.ProductKernel`).
"""
from __future__ import annotations

import functools

import casadi as ca
import numpy as np
from numpy.polynomial import polynomial as npoly

from kncontrol._validation import as_array, check_finite, check_positive
from kncontrol.kernels._common import check_dim, check_k

__all__ = ["Wendland", "wendland_by_recursion", "wendland_profile"]

# Added under the square root so that CasADi's derivatives of sqrt stay finite
# at r2 = 0; it shifts r by at most 1e-20 (in units of the support radius).
_SQRT_TINY = 1e-40
# Below this squared radius the CasADi profile uses the expansion in powers of
# r (exact derivatives at the centre); above it the factored form (accurate
# near r = 1, where the expansion cancels).
_R2_SWITCH = 0.25
# Numerators of the closed forms, ascending powers of r, as functions of l
# (algorithms.md §1); they are normalised by their constant term.
_NUMERATORS = {
    0: lambda l: [1],
    1: lambda l: [1, l + 1],
    2: lambda l: [3, 3 * l + 6, l * l + 4 * l + 3],
    3: lambda l: [15, 15 * l + 45, 6 * l * l + 36 * l + 45, l ** 3 + 9 * l * l + 23 * l + 15],
}


class Wendland:
    r"""Wendland's compactly supported profile :math:`\phi_{d,k}`.

    For :math:`0 \le r < 1`,
    :math:`\phi_{d,k}(r) = (1-r)^{l+k} P_k(r) / P_k(0)` with
    :math:`l = \lfloor d/2 \rfloor + k + 1` and the polynomials :math:`P_k` of
    Wendland's closed forms; :math:`\phi_{d,k}(r) = 0` for :math:`r \ge 1`.
    The normalisation makes :math:`\phi(0) = 1`.

    Parameters
    ----------
    dim : int
        Space dimension ``d >= 1``; the radial kernel is positive definite on
        :math:`\mathbb{R}^d`.
    k : int
        Smoothness index, ``0..3``. The profile is :math:`C^{2k}`; for
        ``k = 0`` the radial kernel has a cone at the centre.

    Attributes
    ----------
    dim, k : int
    l : int
        Exponent of the truncated power :math:`(1-r)_+^l` the recursion starts from.
    smoothness : float
        Native Sobolev index :math:`(d+1)/2 + k`.

    Examples
    --------
    >>> phi = Wendland(1, 1)          # (1-r)^3 (3r + 1)
    >>> phi.l, phi.smoothness
    (2, 2.0)
    >>> phi([0.0, 0.5, 1.0, 2.0]).round(6).tolist()
    [1.0, 0.3125, 0.0, 0.0]
    """

    def __init__(self, dim: int, k: int):
        self.dim = check_dim(dim)
        self.k = check_k(k)
        self.l = self.dim // 2 + self.k + 1
        self.smoothness = (self.dim + 1) / 2 + self.k
        num = np.asarray(_NUMERATORS[self.k](self.l), dtype=float)
        self._exponent = self.l + self.k
        self._num = num / num[0]                       # P_k / P_k(0), ascending
        self._dnum = npoly.polyder(self._num)
        # Expanded polynomial (ascending), split into even and odd powers of r.
        expanded = npoly.polymul(npoly.polypow([1.0, -1.0], self._exponent), self._num)
        self._expanded = expanded
        self._even = expanded[0::2].copy()
        self._odd = expanded[1::2].copy()

    def __repr__(self) -> str:
        return f"Wendland(dim={self.dim}, k={self.k})"

    def __eq__(self, other) -> bool:
        return isinstance(other, Wendland) and (self.dim, self.k) == (other.dim, other.k)

    def __hash__(self) -> int:
        return hash(("Wendland", self.dim, self.k))

    @staticmethod
    def _as_radius(r) -> np.ndarray:
        arr = as_array(r, "r")
        check_finite(arr, "r")
        if np.any(arr < 0):
            raise ValueError(f"r must be >= 0; got minimum {float(arr.min())!r}")
        return arr

    def evaluate_unchecked(self, r: np.ndarray) -> np.ndarray:
        """Profile at radii ``r >= 0`` the caller has validated (no checks: the kernels' hot path).

        Parameters
        ----------
        r : ndarray
            Validated radii ``>= 0``.

        Examples
        --------
        >>> phi = Wendland(1, 1)
        >>> bool(np.array_equal(phi.evaluate_unchecked(np.array([0.0, 0.5, 2.0])), phi([0.0, 0.5, 2.0])))
        True
        """
        # Factored form: no cancellation near r = 1, exact zeros at r >= 1.
        # Integer powers by repeated products and Horner's rule: several times
        # faster than masking plus float ``**`` on large Gram matrices.
        t = np.maximum(1.0 - r, 0.0)
        out = _np_intpow(t, self._exponent)
        rr = np.minimum(r, 1.0)
        poly = np.full_like(rr, self._num[-1])
        for c in self._num[-2::-1]:
            poly *= rr
            poly += c
        out *= poly
        return out

    def __call__(self, r) -> np.ndarray:
        """Evaluate the profile at radii ``r >= 0`` (any shape).

        Parameters
        ----------
        r : array_like
            Radii ``>= 0``.
        """
        return self.evaluate_unchecked(self._as_radius(r))

    def derivative(self, r) -> np.ndarray:
        r"""First derivative :math:`\phi'(r)` at radii ``r >= 0`` (any shape).

        At ``r = 0`` this is the right derivative (``-l`` for ``k = 0``, else 0).

        Parameters
        ----------
        r : array_like
            Radii ``>= 0``.

        Examples
        --------
        >>> Wendland(1, 1).derivative([0.0, 0.5, 1.5]).round(6).tolist()
        [0.0, -1.5, 0.0]
        """
        r = self._as_radius(r)
        out = np.zeros_like(r, dtype=float)
        inside = r < 1.0
        ri = r[inside]
        t = 1.0 - ri
        e = self._exponent
        out[inside] = t ** (e - 1) * (-e * npoly.polyval(ri, self._num) + t * npoly.polyval(ri, self._dnum))
        return out

    def casadi(self, r2):
        r"""CasADi expression of the profile given the squared radius ``r2``.

        Works elementwise on SX, MX or DM matrices (and floats). First and
        second derivatives with respect to anything ``r2`` depends on are
        finite everywhere, including at ``r2 = 0``: near the centre the profile
        is written as :math:`E(r^2) + r\,O(r^2)` with
        :math:`r = \sqrt{r^2 + 10^{-40}}`, and for ``k >= 1`` the odd part has
        no linear term, so that its derivative is exact at ``r2 = 0``.
        Beyond ``r2 >= 1/4`` the factored form with ``fmax(1 - r, 0)`` is used.

        Parameters
        ----------
        r2 : casadi.SX, casadi.MX, casadi.DM or float
            The squared radius.

        Examples
        --------
        >>> import casadi as ca
        >>> r2 = ca.SX.sym("r2")
        >>> f = ca.Function("phi", [r2], [Wendland(3, 2).casadi(r2)])
        >>> float(f(0.25)) - float(Wendland(3, 2)(0.5))
        0.0
        """
        if not isinstance(r2, (ca.SX, ca.MX, ca.DM)):
            arr = as_array(r2, "r2", "a CasADi matrix or numeric array-like")
            check_finite(arr, "r2")
            if np.any(arr < 0):
                raise ValueError(f"r2 (a squared radius) must be >= 0; got minimum {float(arr.min())!r}")
            r2 = ca.DM(arr) if arr.ndim <= 2 else None
            if r2 is None:
                raise ValueError(f"r2 must be at most 2-D; got shape {arr.shape}")
        r = ca.sqrt(r2 + _SQRT_TINY)
        # Inner branch, clamped so that it stays finite where it is not taken.
        q2 = ca.fmin(r2, _R2_SWITCH)
        q = ca.fmin(r, np.sqrt(_R2_SWITCH))
        even = _horner(self._even, q2)
        # For k >= 1 the linear coefficient is zero: r * q2 * Q(q2) keeps d/dr2 exact at 0.
        odd = _horner(self._odd[1:], q2) * q2 if self.k >= 1 else _horner(self._odd, q2)
        inner = even + q * odd
        # Outer branch: factored form, exact zero for r >= 1.
        t = ca.fmax(1.0 - r, 0.0)
        outer = _intpow(t, self._exponent) * _horner(self._num, ca.fmin(r, 1.0))
        return ca.if_else(r2 < _R2_SWITCH, inner, outer)


def _np_intpow(t: np.ndarray, e: int) -> np.ndarray:
    """``t**e`` for an integer ``e >= 1`` by repeated squaring (numpy, new array)."""
    result, base = None, t
    while e:
        if e & 1:
            result = base.copy() if result is None else result * base
        e >>= 1
        if e:
            base = base * base
    return result if result is not None else np.ones_like(t)


def _horner(coeffs_ascending, z):
    """Horner evaluation of an ascending coefficient list at a CasADi expression."""
    coeffs = [float(c) for c in coeffs_ascending]
    acc = coeffs[-1] + 0 * z
    for c in reversed(coeffs[:-1]):
        acc = acc * z + c
    return acc


def _intpow(t, e: int):
    """``t**e`` by repeated squaring (explicit products, finite derivatives at 0)."""
    result, base = None, t
    while e:
        if e & 1:
            result = base if result is None else result * base
        e >>= 1
        if e:
            base = base * base
    return result if result is not None else 1.0 + 0 * t


def wendland_by_recursion(dim: int, k: int, r) -> np.ndarray:
    r"""Wendland profile from its defining recursion, as an independent reference.

    Computes :math:`I^k (1-r)_+^l`, :math:`(Ig)(r) = \int_r^1 t\,g(t)\,dt`,
    by exact integration of polynomials, and normalises it at ``r = 0``.
    Unlike :class:`Wendland` it is not restricted to ``k <= 3``.

    Parameters
    ----------
    dim : int
        Space dimension ``d >= 1``.
    k : int
        Number of applications of :math:`I`, ``k >= 0``.
    r : array_like
        Radii ``>= 0``.

    Returns
    -------
    ndarray
        The profile at ``r``, zero for ``r >= 1``.

    Examples
    --------
    >>> r = np.linspace(0, 1.2, 7)
    >>> bool(np.allclose(wendland_by_recursion(1, 1, r), Wendland(1, 1)(r)))
    True
    """
    dim = check_dim(dim)
    k = int(check_positive(k, "k", strict=False, integer=True))
    r = Wendland._as_radius(r)
    # Work in s = 1 - r, where (1-r)^l = s^l and (Ig)(r) = int_0^s (1-u) g(u) du;
    # this basis avoids cancellation near the edge of the support.
    poly = npoly.polypow([0.0, 1.0], dim // 2 + k + 1)
    for _ in range(k):
        poly = npoly.polyint(npoly.polymul([1.0, -1.0], poly))
    s = np.clip(1.0 - r, 0.0, None)
    return npoly.polyval(s, poly) / npoly.polyval(1.0, poly)


@functools.lru_cache(maxsize=None)
def wendland_profile(dim: int, k: int) -> Wendland:
    """The :class:`Wendland` profile ``(dim, k)``, built once per pair (cached; treat it as read-only).

    Parameters
    ----------
    dim : int
        The space dimension.
    k : int
        The smoothness ``k``.

    Examples
    --------
    >>> wendland_profile(2, 1) is wendland_profile(2, 1), wendland_profile(2, 1) == Wendland(2, 1)
    (True, True)
    """
    return Wendland(dim, k)
