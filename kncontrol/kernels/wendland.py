r"""Compactly supported kernels: Wendland profiles, radial, linear–radial, product.

The Wendland profile :math:`\phi_{d,k} = I^k (1-r)_+^l`, with
:math:`l = \lfloor d/2 \rfloor + k + 1` and :math:`(Ig)(r) = \int_r^\infty t g(t)\,dt`,
is a polynomial on :math:`[0, 1]` and zero beyond. Its radial kernel
:math:`\phi_{d,k}(|x - x'|/\sigma)` on :math:`\mathbb{R}^d` has the Sobolev space
:math:`H^{(d+1)/2 + k}` as native space (paper, footnote on Wendland kernels).
The linear–radial kernel of the paper's §2.2 multiplies it by :math:`x \cdot x'`.

Conventions: point sets are batch-major arrays ``(n_points, dim)``; a
``scale`` is the support radius, a positive scalar or one radius per coordinate
(anisotropic: each coordinate is divided by its own radius). Every kernel has
a numpy ``gram`` and a CasADi ``casadi`` evaluation that agree to rounding,
and whose CasADi derivatives stay finite at ``x == centre``.
"""
from __future__ import annotations

import functools
import json
from typing import Any

import casadi as ca
import numpy as np
import scipy.sparse as sp
from numpy.polynomial import polynomial as npoly
from scipy.spatial import cKDTree

from kncontrol._validation import as_array, as_batch, check_finite, check_no_kwargs, check_positive

__all__ = [
    "Wendland",
    "wendland_by_recursion",
    "RadialKernel",
    "LinearRadialKernel",
    "ProductKernel",
    "kernel_from_params",
]

# Added under the square root so that CasADi's derivatives of sqrt stay finite
# at r2 = 0; it shifts r by at most 1e-20 (in units of the support radius).
_SQRT_TINY = 1e-40
# Below this squared radius the CasADi profile uses the expansion in powers of
# r (exact derivatives at the centre); above it the factored form (accurate
# near r = 1, where the expansion cancels).
_R2_SWITCH = 0.25
# Dense Gram matrices are built in row blocks of at most this many entries. Small
# blocks keep the temporaries (512 KiB each) in cache and on the heap: blocks of 4M
# entries went through fresh mmap'd pages every time, and their page faults made a
# 6400 x 2000 Gram 8x slower (2.8 s against 0.33 s on this project's 2-core machines).
# Every entry is computed by the same operations whatever the block size.
_BLOCK_ELEMENTS = 1 << 16

# Numerators of the closed forms, ascending powers of r, as functions of l
# (algorithms.md §1); they are normalised by their constant term.
_NUMERATORS = {
    0: lambda l: [1],
    1: lambda l: [1, l + 1],
    2: lambda l: [3, 3 * l + 6, l * l + 4 * l + 3],
    3: lambda l: [15, 15 * l + 45, 6 * l * l + 36 * l + 45, l ** 3 + 9 * l * l + 23 * l + 15],
}


def _check_dim(dim, name: str = "dim") -> int:
    return int(check_positive(dim, name, integer=True))


def _check_k(k) -> int:
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)):
        raise TypeError(f"k must be an integer in 0..3; got {k!r}")
    if not 0 <= k <= 3:
        raise ValueError(f"k must be in 0..3 (closed forms are implemented for these); got {k}")
    return int(k)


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
        self.dim = _check_dim(dim)
        self.k = _check_k(k)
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

    def _eval(self, r: np.ndarray) -> np.ndarray:
        """Profile at validated radii ``r >= 0`` (no checks; hot path)."""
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
        """Evaluate the profile at radii ``r >= 0`` (any shape)."""
        return self._eval(self._as_radius(r))

    def derivative(self, r) -> np.ndarray:
        r"""First derivative :math:`\phi'(r)` at radii ``r >= 0`` (any shape).

        At ``r = 0`` this is the right derivative (``-l`` for ``k = 0``, else 0).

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
    dim = _check_dim(dim)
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
def _profile(dim: int, k: int) -> Wendland:
    return Wendland(dim, k)


def _check_scale(scale, dim: int | None):
    """Return ``(scale, dim)`` with scale a float or a read-only 1-D array."""
    if isinstance(scale, (bool, np.bool_, str, bytes, complex, np.complexfloating)) or scale is None:
        raise TypeError(f"scale must be a positive number or array; got {scale!r}")
    if np.ndim(scale) == 0:
        try:
            value = float(scale)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"scale must be a positive number or array; got {scale!r}") from exc
        if not np.isfinite(value) or value <= 0:
            raise ValueError(f"scale (support radius) must be finite and > 0; got {value!r}")
        return value, dim
    arr = np.array(as_array(scale, "scale", "a positive number or array"), dtype=float)
    if np.asarray(scale).dtype.kind == "b":
        raise TypeError(f"scale must be a positive number or array; got booleans {scale!r}")
    if arr.ndim != 1 or arr.size == 0:
        raise ValueError(f"scale must be a scalar or a 1-D array of length dim; got shape {arr.shape}")
    if dim is not None and arr.size != dim:
        raise ValueError(f"scale must have length dim={dim}; got length {arr.size}: {arr.tolist()}")
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ValueError(f"scale (support radii) must be finite and > 0; got {arr.tolist()}")
    arr.setflags(write=False)
    return arr, arr.size if dim is None else dim


def _points(values, name: str, width: int | None, ref: tuple[str, tuple] | None = None) -> np.ndarray:
    """Coerce to a finite ``(n, width)`` array; ``width=None`` takes the data's width.

    ``ref = (other_name, other_shape)`` names the array whose width is expected,
    so that a mismatch reports both shapes.
    """
    arr = as_array(values, name)
    if arr.ndim > 2:
        raise ValueError(f"{name} must be 1-D or 2-D; got {arr.ndim}-D shape {arr.shape}")
    if width is None:
        width = arr.shape[1] if arr.ndim == 2 else 1
        if width == 0:
            raise ValueError(f"{name} must have at least one column; got shape {arr.shape}")
    if arr.ndim == 2 and arr.shape[1] != width:
        expected = f"as {ref[0]} (shape {ref[1]})" if ref else "(the kernel's dim)"
        raise ValueError(f"{name} has the wrong number of columns; expected {width} {expected} "
                         f"instead of {arr.shape[1]} (shape {arr.shape})")
    return as_batch(arr, name, width, min_rows=0)[0]    # an empty point set has an empty Gram matrix


def _pair(X, Y, dim: int | None):
    """Validate a pair of point sets of the same width."""
    Xa = _points(X, "X", dim)
    if Y is None:
        return Xa, None
    return Xa, _points(Y, "Y", Xa.shape[1], ref=("X", Xa.shape))


def _check_sparse_flag(sparse):
    """Return ``"auto"``, True or False (numpy booleans become Python ones)."""
    if isinstance(sparse, str) and sparse == "auto":
        return "auto"
    if isinstance(sparse, (bool, np.bool_)):
        return bool(sparse)
    raise TypeError(f"sparse must be True, False or 'auto'; got {sparse!r}")


def _casadi_point(x, name: str, dim: int | None):
    """A CasADi column of length dim (a row of that length is transposed)."""
    if isinstance(x, (ca.SX, ca.MX, ca.DM)):
        xc = x
    else:
        try:
            xc = ca.DM(as_array(x, name).reshape(-1, 1))
        except (TypeError, ValueError, NotImplementedError) as exc:
            raise TypeError(f"{name} must be a CasADi SX/MX/DM column or numeric array; "
                            f"got {type(x).__name__}") from exc
    shape = xc.shape
    if shape[0] == 1 and shape[1] != 1:
        xc = xc.T                                  # a row is accepted as a point too
    if xc.shape[1] != 1 or (dim is not None and xc.shape[0] != dim):
        raise ValueError(f"{name} must be a column of shape ({dim if dim is not None else 'dim'}, 1); "
                         f"got shape {shape}")
    return xc


def _casadi_centres(centres, name: str, dim: int):
    """Centres as a CasADi (n, dim) matrix; numpy input becomes one DM constant."""
    if isinstance(centres, (ca.SX, ca.MX, ca.DM)):
        if centres.shape[1] != dim:
            raise ValueError(f"{name} must have {dim} columns (one row per centre); "
                             f"got shape {centres.shape}")
        return centres
    return ca.DM(_points(centres, name, dim))


class _Kernel:
    """Shared plumbing: call, equality, JSON parameters."""

    def __call__(self, X, Y=None):
        return self.gram(X, Y)

    def __eq__(self, other) -> bool:
        return type(self) is type(other) and self.get_params() == other.get_params()

    def __hash__(self) -> int:
        return hash(json.dumps(self.get_params(), sort_keys=True))


class RadialKernel(_Kernel):
    r"""Wendland radial kernel :math:`k(x, x') = \phi_{d,k}(|(x - x') / \sigma|)`.

    Parameters
    ----------
    dim : int or None
        Space dimension ``d`` (sets the Wendland profile). ``None`` takes it
        from the data at each call (the number of columns of ``X``, or the
        length of ``x`` in :meth:`casadi`); the object itself is not changed.
        Use :meth:`with_dim` to fix it. An array ``scale`` fixes ``dim`` to
        its length.
    k : int
        Wendland smoothness index ``0..3``.
    scale : float or array_like
        Support radius :math:`\sigma > 0`, or one radius per coordinate.
        ``k(x, x') = 0`` exactly when :math:`|(x - x')/\sigma| \ge 1`.

    Examples
    --------
    >>> kern = RadialKernel(dim=1, k=1, scale=2.0)
    >>> kern.gram([0.0, 1.0, 3.0]).tolist()      # phi(1/2) = (1/2)^3 (5/2)
    [[1.0, 0.3125, 0.0], [0.3125, 1.0, 0.0], [0.0, 0.0, 1.0]]
    >>> kern.gram([0.0, 1.0, 3.0], sparse=True).nnz
    5
    """

    def __init__(self, dim: int | None = None, k: int = 2, scale=1.0):
        dim = None if dim is None else _check_dim(dim)
        self.k = _check_k(k)
        self.scale, self.dim = _check_scale(scale, dim)

    # -- descriptors ---------------------------------------------------------
    @property
    def support_radius(self):
        """The support radius (``scale``): a float or a per-coordinate array."""
        return self.scale

    @property
    def smoothness(self) -> float | None:
        """Native Sobolev index :math:`(d+1)/2 + k`; ``None`` while ``dim`` is unset."""
        return None if self.dim is None else (self.dim + 1) / 2 + self.k

    @property
    def profile(self) -> Wendland | None:
        """The :class:`Wendland` profile; ``None`` while ``dim`` is unset."""
        return None if self.dim is None else _profile(self.dim, self.k)

    def __repr__(self) -> str:
        scale = self.scale if np.ndim(self.scale) == 0 else np.asarray(self.scale).tolist()
        return f"RadialKernel(dim={self.dim}, k={self.k}, scale={scale!r})"

    def get_params(self) -> dict[str, Any]:
        """JSON-able parameters; :func:`kernel_from_params` rebuilds the kernel."""
        scale = self.scale if np.ndim(self.scale) == 0 else [float(s) for s in self.scale]
        return {"type": "RadialKernel", "dim": self.dim, "k": self.k, "scale": scale}

    def with_scale(self, scale) -> "RadialKernel":
        """A copy with another support radius (scalar or per coordinate).

        Examples
        --------
        Scaling the radius by 3 is scaling the points by 1/3:

        >>> kern = RadialKernel(dim=2, k=2, scale=1.0)
        >>> wide = kern.with_scale(3.0)
        >>> X = np.array([[0.0, 0.0], [1.0, 0.5], [2.0, -1.0]])
        >>> bool(np.allclose(wide.gram(X), kern.gram(X / 3.0))), kern.scale, wide.scale
        (True, 1.0, 3.0)
        """
        return RadialKernel(self.dim, self.k, scale)

    def with_dim(self, dim: int) -> "RadialKernel":
        """A copy with the space dimension fixed to ``dim``."""
        return RadialKernel(dim, self.k, self.scale)

    # -- numpy ---------------------------------------------------------------
    def _scaled(self, X: np.ndarray) -> np.ndarray:
        return X / self.scale

    def _dense(self, Xs: np.ndarray, Ys: np.ndarray, phi: Wendland) -> np.ndarray:
        n, m, d = Xs.shape[0], Ys.shape[0], Xs.shape[1]
        out = np.empty((n, m))
        block = max(1, _BLOCK_ELEMENTS // max(1, m))
        for start in range(0, n, block):
            Xb = Xs[start:start + block]
            # coordinate loop: no (n, m, d) temporary, same summation order as the sparse path
            r2 = np.subtract.outer(Xb[:, 0], Ys[:, 0])
            r2 *= r2
            for k in range(1, d):
                dk = np.subtract.outer(Xb[:, k], Ys[:, k])
                dk *= dk
                r2 += dk
            np.sqrt(r2, out=r2)
            out[start:start + block] = phi._eval(r2)
        return out

    def _sparse_entries(self, Xs: np.ndarray, Ys: np.ndarray, phi: Wendland):
        """Rows, columns and values of the nonzero entries (compact support)."""
        if Xs.shape[0] == 0 or Ys.shape[0] == 0:
            empty = np.zeros(0, dtype=np.intp)
            return empty, empty, np.zeros(0)
        tx = cKDTree(Xs)
        ty = tx if Ys is Xs else cKDTree(Ys)
        # The tree only proposes pairs; distances are recomputed exactly as in
        # the dense path, so that both paths agree to the last bit.
        pairs = tx.sparse_distance_matrix(ty, 1.0 + 1e-12, output_type="ndarray")
        rows = pairs["i"].astype(np.intp)
        cols = pairs["j"].astype(np.intp)
        diff = Xs[rows] - Ys[cols]
        vals = phi._eval(np.sqrt(np.sum(diff * diff, axis=-1)))
        keep = vals != 0.0
        return rows[keep], cols[keep], vals[keep]

    def _validated(self, X, Y):
        Xa, Ya = _pair(X, Y, self.dim)
        return Xa, Ya, _profile(Xa.shape[1], self.k)

    def gram(self, X, Y=None, sparse=False):
        """Gram matrix ``G[i, j] = k(X[i], Y[j])``.

        Parameters
        ----------
        X : array_like, shape (n_X, dim)
            Points; shape ``(n,)`` is read as ``n`` points when ``dim`` is 1.
        Y : array_like, shape (n_Y, dim), optional
            Second point set; defaults to ``X`` (the result is then exactly
            symmetric).
        sparse : bool or "auto"
            ``False``: dense ndarray. ``True``: ``scipy.sparse.csr_matrix``
            holding only the nonzero entries (found with a k-d tree, so the
            cost scales with the number of pairs within the support).
            ``"auto"``: the sparse result if at most a quarter of the entries
            are nonzero, else its dense form.

        Returns
        -------
        ndarray or scipy.sparse.csr_matrix, shape (n_X, n_Y)

        Examples
        --------
        Against the closed form ``phi_{2,1}(r) = (1 - r)_+^4 (4 r + 1)`` with
        one radius per coordinate:

        >>> kern = RadialKernel(dim=2, k=1, scale=[1.0, 0.6])
        >>> X = np.array([[0.0, 0.0], [0.3, -0.2]])
        >>> Y = np.array([[0.5, 0.3], [0.1, 0.1], [2.0, 0.0]])
        >>> r = np.sqrt((((X[:, None, :] - Y[None, :, :]) / [1.0, 0.6]) ** 2).sum(-1))
        >>> ref = np.where(r < 1, (1 - r) ** 4 * (4 * r + 1), 0.0)
        >>> bool(np.allclose(kern.gram(X, Y), ref)), bool(np.allclose(kern.gram(X, Y, sparse=True).toarray(), ref))
        (True, True)
        >>> kern.gram(X, Y, sparse=True).nnz          # the point (2, 0) is outside both supports
        4
        """
        sparse = _check_sparse_flag(sparse)
        Xa, Ya, phi = self._validated(X, Y)
        Xs = self._scaled(Xa)
        Ys = Xs if Ya is None else self._scaled(Ya)
        if sparse is False:
            return self._dense(Xs, Ys, phi)
        rows, cols, vals = self._sparse_entries(Xs, Ys, phi)
        return _finish_sparse(rows, cols, vals, (Xs.shape[0], Ys.shape[0]), sparse)

    def diag(self, X) -> np.ndarray:
        """``k(x_i, x_i)`` for every row of ``X`` (all ones: ``phi(0) = 1``).

        Examples
        --------
        >>> kern = RadialKernel(dim=2, k=3, scale=0.5)
        >>> X = np.array([[0.0, 0.0], [0.3, -0.2], [5.0, 1.0]])
        >>> kern.diag(X).tolist(), bool(np.array_equal(kern.diag(X), np.diag(kern.gram(X))))
        ([1.0, 1.0, 1.0], True)
        """
        Xa = _points(X, "X", self.dim)
        return np.ones(Xa.shape[0])

    # -- CasADi ----------------------------------------------------------------
    def _casadi_r2(self, x, centres):
        dim = self.dim
        if dim is None:
            dim = _casadi_point(x, "x", None).shape[0]
        xc = _casadi_point(x, "x", dim)
        C = _casadi_centres(centres, "centres", dim)
        inv = ca.DM(np.broadcast_to(1.0 / np.asarray(self.scale, dtype=float), (dim,)).reshape(-1, 1))
        n = C.shape[0]
        # Broadcast the point against all centres with matrix operations:
        # one (n, dim) difference, no per-centre scalar graphs.
        diff = ca.repmat((xc * inv).T, n, 1) - C @ ca.diag(inv)
        return ca.sum2(diff * diff), xc, C, dim

    def casadi(self, x, centres):
        """CasADi column ``[k(c_j, x)]_j`` of shape ``(n_centres, 1)``.

        Parameters
        ----------
        x : casadi.SX, casadi.MX or casadi.DM, shape (dim, 1)
            The point (a row of length ``dim`` is accepted too).
        centres : ndarray (n, dim) or CasADi matrix (n, dim)
            A numpy array is embedded once as a DM constant; a symbolic matrix
            keeps the centres as an input of the expression.

        Returns
        -------
        casadi expression, shape (n, 1)
            Its gradient and Hessian in ``x`` are finite everywhere, including
            at ``x == c_j``.

        Examples
        --------
        >>> import casadi as ca
        >>> kern = RadialKernel(dim=2, k=2, scale=1.5)
        >>> C = np.array([[0.0, 0.0], [1.0, 0.5]])
        >>> x = ca.SX.sym("x", 2)
        >>> f = ca.Function("k", [x], [kern.casadi(x, C)])
        >>> bool(np.allclose(f([0.2, 0.1]).full().ravel(), kern.gram(C, [[0.2, 0.1]]).ravel()))
        True
        """
        r2, _, _, dim = self._casadi_r2(x, centres)
        return _profile(dim, self.k).casadi(r2)


def _finish_sparse(rows, cols, vals, shape, sparse):
    G = sp.csr_matrix((vals, (rows, cols)), shape=shape)
    G.sort_indices()
    if sparse == "auto" and G.nnz > 0.25 * shape[0] * shape[1]:
        return G.toarray()
    return G


class LinearRadialKernel(_Kernel):
    r"""Linear–radial kernel :math:`\kappa(x, x') = (x \cdot x')\, \phi(|(x - x')/\sigma|)` (paper §2.2).

    Every function of its RKHS vanishes at the origin: :math:`\kappa(0, \cdot) = 0`,
    so a data point at the origin gives a zero row of the Gram matrix. With a
    Wendland profile of native space :math:`H^s` the RKHS is the
    linear–Sobolev space of the paper.

    Parameters
    ----------
    radial : RadialKernel, optional
        The radial factor. Give either this or the keyword arguments.
    **radial_kwargs
        ``dim``, ``k``, ``scale`` for a new :class:`RadialKernel`.

    Examples
    --------
    >>> kern = LinearRadialKernel(dim=1, k=1, scale=2.0)
    >>> kern.gram([0.0, 1.0, 2.0]).tolist()      # 2 * phi(1/2) = 0.625
    [[0.0, 0.0, 0.0], [0.0, 1.0, 0.625], [0.0, 0.625, 4.0]]
    """

    def __init__(self, radial: RadialKernel | None = None, **radial_kwargs):
        check_no_kwargs(radial_kwargs, "LinearRadialKernel", allowed=("dim", "k", "scale"))
        if radial is None:
            radial = RadialKernel(**radial_kwargs)
        elif radial_kwargs:
            raise TypeError("LinearRadialKernel takes either radial or keyword arguments "
                            f"{sorted(radial_kwargs)}, not both")
        if not isinstance(radial, RadialKernel):
            raise TypeError(f"radial must be a RadialKernel; got {type(radial).__name__}")
        self.radial = radial

    dim = property(lambda self: self.radial.dim, doc="Space dimension (``None`` while unset).")
    k = property(lambda self: self.radial.k, doc="Wendland smoothness index.")
    scale = property(lambda self: self.radial.scale, doc="Support radius of the radial factor.")
    support_radius = property(lambda self: self.radial.scale, doc="Alias of ``scale``.")
    smoothness = property(lambda self: self.radial.smoothness,
                          doc="Sobolev index of the radial factor's native space.")

    def __repr__(self) -> str:
        return f"LinearRadialKernel({self.radial!r})"

    def get_params(self) -> dict[str, Any]:
        """JSON-able parameters; :func:`kernel_from_params` rebuilds the kernel."""
        return {"type": "LinearRadialKernel", "radial": self.radial.get_params()}

    def with_scale(self, scale) -> "LinearRadialKernel":
        """A copy with another support radius."""
        return LinearRadialKernel(self.radial.with_scale(scale))

    def with_dim(self, dim: int) -> "LinearRadialKernel":
        """A copy with the space dimension fixed to ``dim``."""
        return LinearRadialKernel(self.radial.with_dim(dim))

    def gram(self, X, Y=None, sparse=False):
        """Gram matrix ``(X @ Y.T) * radial.gram(X, Y)``; arguments as :meth:`RadialKernel.gram`.

        Examples
        --------
        Against the closed form ``(x . y) phi_{1,2}(r)`` with
        ``phi_{1,2}(r) = (1 - r)_+^5 (8 r^2 + 5 r + 1)``:

        >>> kern = LinearRadialKernel(dim=1, k=2, scale=1.5)
        >>> X, Y = np.array([[0.0], [0.5], [-1.0]]), np.array([[0.2], [1.0], [2.0]])
        >>> r = np.abs(X - Y.T) / 1.5
        >>> ref = (X @ Y.T) * np.where(r < 1, (1 - r) ** 5 * (8 * r ** 2 + 5 * r + 1), 0.0)
        >>> bool(np.allclose(kern.gram(X, Y), ref)), bool(np.allclose(kern.gram(X, Y, sparse=True).toarray(), ref))
        (True, True)
        >>> kern.gram(X)[0].tolist()                  # kappa(0, .) = 0
        [0.0, 0.0, 0.0]
        """
        sparse = _check_sparse_flag(sparse)
        rad = self.radial
        Xa, Ya, phi = rad._validated(X, Y)
        Xs = rad._scaled(Xa)
        Ys = Xs if Ya is None else rad._scaled(Ya)
        Yb = Xa if Ya is None else Ya
        if sparse is False:
            G = (Xa @ Yb.T) * rad._dense(Xs, Ys, phi)
            # Matrix products need not be bitwise symmetric; the Gram must be.
            return 0.5 * (G + G.T) if Ya is None else G
        rows, cols, vals = rad._sparse_entries(Xs, Ys, phi)
        vals = vals * np.einsum("ij,ij->i", Xa[rows], Yb[cols])
        keep = vals != 0.0
        return _finish_sparse(rows[keep], cols[keep], vals[keep], (Xa.shape[0], Yb.shape[0]), sparse)

    def diag(self, X) -> np.ndarray:
        """``kappa(x_i, x_i) = |x_i|^2``."""
        Xa = _points(X, "X", self.dim)
        return np.einsum("ij,ij->i", Xa, Xa)

    def casadi(self, x, centres):
        """CasADi column ``[kappa(c_j, x)]_j``; arguments as :meth:`RadialKernel.casadi`.

        Examples
        --------
        >>> import casadi as ca
        >>> kern = LinearRadialKernel(dim=2, k=2, scale=1.5)
        >>> C = np.array([[0.0, 0.0], [1.0, 0.5]])
        >>> x = ca.MX.sym("x", 2)
        >>> f = ca.Function("k", [x], [kern.casadi(x, C)])
        >>> bool(np.allclose(f([0.2, 0.1]).full().ravel(), kern.gram(C, [[0.2, 0.1]]).ravel()))
        True
        """
        r2, xc, C, dim = self.radial._casadi_r2(x, centres)
        return (C @ xc) * _profile(dim, self.radial.k).casadi(r2)


class ProductKernel(_Kernel):
    r"""Product kernel on concatenated inputs :math:`z = [x, w]`.

    :math:`k(z, z') = k_1(x, x')\, k_2(w, w')` with ``x = z[:, :split]`` and
    ``w = z[:, split:]``; its Gram matrix is the elementwise product of the two
    factors' Gram matrices (e.g. state × policy, algorithms.md §1).

    Parameters
    ----------
    first, second : kernel
        Kernels on the leading ``split`` and the remaining coordinates.
    split : int
        Number of leading coordinates that belong to ``first``.

    Examples
    --------
    >>> kx = LinearRadialKernel(dim=1, k=1, scale=2.0)
    >>> kv = RadialKernel(dim=1, k=1, scale=2.0)
    >>> kern = ProductKernel(kx, kv, split=1)
    >>> Z = np.array([[1.0, 0.0], [2.0, 1.0]])
    >>> bool(np.allclose(kern.gram(Z), kx.gram(Z[:, :1]) * kv.gram(Z[:, 1:])))
    True
    """

    def __init__(self, first, second, split: int):
        for name, kern in (("first", first), ("second", second)):
            if not all(hasattr(kern, attr) for attr in ("gram", "casadi", "get_params")):
                raise TypeError(f"{name} must be a kernel with gram, casadi and get_params; "
                                f"got {type(kern).__name__}")
        self.split = _check_dim(split, "split")
        if getattr(first, "dim", None) not in (None, self.split):
            raise ValueError(f"first kernel has dim={first.dim} but split={self.split}")
        self.first, self.second = first, second

    @property
    def dim(self) -> int | None:
        """Total input width ``split + second.dim`` (``None`` while unset)."""
        d2 = getattr(self.second, "dim", None)
        return None if d2 is None else self.split + d2

    def __repr__(self) -> str:
        return f"ProductKernel({self.first!r}, {self.second!r}, split={self.split})"

    def get_params(self) -> dict[str, Any]:
        """JSON-able parameters; :func:`kernel_from_params` rebuilds the kernel."""
        return {"type": "ProductKernel", "first": self.first.get_params(),
                "second": self.second.get_params(), "split": self.split}

    def _split(self, Z, name: str, width: int | None, ref=None):
        Za = _points(Z, name, width, ref)
        if Za.shape[1] <= self.split:
            raise ValueError(f"{name} must have more than split={self.split} columns; got shape {Za.shape}")
        return Za[:, :self.split], Za[:, self.split:]

    def gram(self, Z, Z2=None, sparse=False):
        """Gram matrix ``first.gram(X, X2) * second.gram(W, W2)`` (elementwise).

        ``sparse`` as in :meth:`RadialKernel.gram`; with ``True`` both factors
        are built sparse and multiplied on their common pattern.

        Examples
        --------
        Against the closed forms of the factors, ``(x . x') (1 - r)_+^3 (3 r + 1)``
        on the state and ``(1 - r)_+`` (``k = 0``) on the second variable:

        >>> kern = ProductKernel(LinearRadialKernel(dim=1, k=1, scale=2.0),
        ...                      RadialKernel(dim=1, k=0, scale=1.0), split=1)
        >>> Z = np.array([[1.0, 0.0], [0.5, 0.5], [-1.0, 0.9]])
        >>> Z2 = np.array([[1.5, 0.2], [0.0, 0.0], [-0.5, 0.5]])
        >>> rx = np.abs(Z[:, :1] - Z2[:, :1].T) / 2.0
        >>> rw = np.abs(Z[:, 1:] - Z2[:, 1:].T)
        >>> ref = ((Z[:, :1] @ Z2[:, :1].T) * np.clip(1 - rx, 0, None) ** 3 * (3 * rx + 1)
        ...        * np.clip(1 - rw, 0, None))
        >>> bool(np.allclose(kern.gram(Z, Z2), ref)), bool(np.allclose(kern.gram(Z, Z2, sparse=True).toarray(), ref))
        (True, True)
        """
        sparse = _check_sparse_flag(sparse)
        X, W = self._split(Z, "Z", self.dim)
        X2 = W2 = None
        if Z2 is not None:
            shape = (X.shape[0], X.shape[1] + W.shape[1])
            X2, W2 = self._split(Z2, "Z2", shape[1], ref=("Z", shape))
        if sparse is False:
            return self.first.gram(X, X2) * self.second.gram(W, W2)
        G = sp.csr_matrix(self.first.gram(X, X2, sparse=True)).multiply(
            sp.csr_matrix(self.second.gram(W, W2, sparse=True)))
        G = sp.csr_matrix(G)
        G.eliminate_zeros()
        G.sort_indices()
        if sparse == "auto" and G.nnz > 0.25 * G.shape[0] * G.shape[1]:
            return G.toarray()
        return G

    def diag(self, Z) -> np.ndarray:
        """``k(z_i, z_i)`` for every row of ``Z``."""
        X, W = self._split(Z, "Z", self.dim)
        return self.first.diag(X) * self.second.diag(W)

    def casadi(self, z, centres):
        """CasADi column ``[k(c_j, z)]_j`` for a column ``z = [x; w]``.

        Examples
        --------
        >>> import casadi as ca
        >>> kern = ProductKernel(RadialKernel(dim=1, k=1), RadialKernel(dim=1, k=2), split=1)
        >>> C = np.array([[0.0, 0.0], [0.5, 0.2]])
        >>> z = ca.SX.sym("z", 2)
        >>> f = ca.Function("k", [z], [kern.casadi(z, C)])
        >>> bool(np.allclose(f([0.1, 0.1]).full().ravel(), kern.gram(C, [[0.1, 0.1]]).ravel()))
        True
        """
        zc = _casadi_point(z, "z", self.dim)
        if zc.shape[0] <= self.split:
            raise ValueError(f"z must have more than split={self.split} rows; got shape {zc.shape}")
        if isinstance(centres, (ca.SX, ca.MX, ca.DM)):
            C = _casadi_centres(centres, "centres", zc.shape[0])
            C1, C2 = C[:, :self.split], C[:, self.split:]
        else:
            Ca = _points(centres, "centres", zc.shape[0])
            C1, C2 = Ca[:, :self.split], Ca[:, self.split:]
        return self.first.casadi(zc[:self.split], C1) * self.second.casadi(zc[self.split:], C2)


_KERNEL_TYPES = {"RadialKernel", "LinearRadialKernel", "ProductKernel"}


def kernel_from_params(d: dict):
    """Rebuild a kernel from :meth:`get_params` output (e.g. after a JSON round trip).

    Examples
    --------
    >>> kern = ProductKernel(LinearRadialKernel(dim=2, scale=[0.5, 1.0]), RadialKernel(dim=1), split=2)
    >>> kernel_from_params(json.loads(json.dumps(kern.get_params()))) == kern
    True
    >>> kernel_from_params({"type": "LinearRadialKernel", "radial": 5})
    Traceback (most recent call last):
        ...
    TypeError: kernel parameters['radial'] must be a dict; got int
    """
    return _kernel_from_params(d, "kernel parameters")


def _kernel_from_params(d, where: str):
    if not isinstance(d, dict):
        raise TypeError(f"{where} must be a dict; got {type(d).__name__}")
    kind = d.get("type")
    if kind not in _KERNEL_TYPES:
        raise ValueError(f"{where}: unknown kernel type {kind!r}; expected one of {sorted(_KERNEL_TYPES)}")
    rest = {key: val for key, val in d.items() if key != "type"}
    try:
        if kind == "RadialKernel":
            check_no_kwargs(rest, f"{where} (RadialKernel)", allowed=("dim", "k", "scale"))
            return RadialKernel(**rest)
        if kind == "LinearRadialKernel":
            check_no_kwargs(rest, f"{where} (LinearRadialKernel)", allowed=("radial",))
            return LinearRadialKernel(_kernel_from_params(rest["radial"], f"{where}['radial']"))
        check_no_kwargs(rest, f"{where} (ProductKernel)", allowed=("first", "second", "split"))
        return ProductKernel(_kernel_from_params(rest["first"], f"{where}['first']"),
                             _kernel_from_params(rest["second"], f"{where}['second']"), rest["split"])
    except KeyError as exc:
        raise ValueError(f"{where} ({kind}) are missing the key {exc.args[0]!r}; got {sorted(d)}") from None
