r"""Wendland radial and linear–radial kernels.

:class:`RadialKernel` is :math:`k(x, x') = \phi_{d,k}(|(x - x')/\sigma|)` with a
Wendland profile (:mod:`kncontrol.kernels.wendland`); :class:`LinearRadialKernel`
is the kernel of the paper's §2.2, :math:`(x \cdot x')\, \phi_{d,k}(|(x - x')/\sigma|)`.

Conventions: point sets are batch-major arrays ``(n_points, dim)``; a
``scale`` is the support radius, a positive scalar or one radius per coordinate
(anisotropic: each coordinate is divided by its own radius). Every kernel has
a numpy ``gram`` and a CasADi ``casadi`` evaluation that agree to rounding,
and whose CasADi derivatives stay finite at ``x == centre``; ``to_dict`` /
``from_dict`` serialise it.
"""
from __future__ import annotations

import casadi as ca
import numpy as np
from scipy.spatial import cKDTree

from kncontrol._validation import check_no_kwargs
from kncontrol.kernels._common import (KernelBase, as_point_pair, as_points, casadi_centres, casadi_point,
                                       check_dim, check_k, check_scale, check_sparse_flag, finish_sparse,
                                       kernel_from_dict, register_kernel)
from kncontrol.kernels.wendland import Wendland, wendland_profile

__all__ = ["RadialKernel", "LinearRadialKernel"]

# Dense Gram matrices are built in row blocks of at most this many entries. Small
# blocks keep the temporaries (512 KiB each) in cache and on the heap: large blocks go
# through fresh mmap'd pages every time, and their page faults slow the Gram down several
# times (docs/performance.md, "Policy evaluation"). Every entry is computed by the same
# operations whatever the block size.
_BLOCK_ELEMENTS = 1 << 16


class RadialKernel(KernelBase):
    r"""Wendland radial kernel :math:`k(x, x') = \phi_{d,k}(|(x - x') / \sigma|)`.

    Parameters
    ----------
    dim : int or None, default=None
        Space dimension ``d`` (sets the Wendland profile). ``None`` takes it
        from the data at each call (the number of columns of ``X``, or the
        length of ``x`` in :meth:`casadi`); the object itself is not changed.
        Use :meth:`with_dim` to fix it. An array ``scale`` fixes ``dim`` to
        its length.
    k : int, default=2
        Wendland smoothness index ``0..3``.
    scale : float or array_like, default=1.0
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
        dim = None if dim is None else check_dim(dim)
        self.k = check_k(k)
        self.scale, self.dim = check_scale(scale, dim)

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
        return None if self.dim is None else wendland_profile(self.dim, self.k)

    def __repr__(self) -> str:
        scale = self.scale if np.ndim(self.scale) == 0 else np.asarray(self.scale).tolist()
        return f"RadialKernel(dim={self.dim}, k={self.k}, scale={scale!r})"

    def with_scale(self, scale) -> "RadialKernel":
        """A copy with another support radius (scalar or per coordinate).

        Parameters
        ----------
        scale : float or array_like
            The new support radius (scalar or per coordinate).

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
        """A copy with the space dimension fixed to ``dim``.

        Parameters
        ----------
        dim : int
            The space dimension.
        """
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
            out[start:start + block] = phi.evaluate_unchecked(r2)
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
        vals = phi.evaluate_unchecked(np.sqrt(np.sum(diff * diff, axis=-1)))
        keep = vals != 0.0
        return rows[keep], cols[keep], vals[keep]

    def _validated(self, X, Y):
        Xa, Ya = as_point_pair(X, Y, self.dim)
        return Xa, Ya, wendland_profile(Xa.shape[1], self.k)

    def pair_values(self, X, Y) -> np.ndarray:
        """``k(X[i], Y[i])`` for paired rows (shape ``(n,)``): the entries of :meth:`gram` at those pairs.

        The same operations as the dense :meth:`gram` (scaling, then the squared differences summed
        coordinate by coordinate), so each value equals its Gram entry bit for bit; used to assemble
        a sparse Gram on the pairs a k-d tree proposes (:mod:`kncontrol.learning.sparse_gram`).

        Parameters
        ----------
        X : array_like, shape (n, dim)
            First points.
        Y : array_like, shape (n, dim)
            Second points.

        Examples
        --------
        >>> kern = RadialKernel(dim=2, k=1, scale=[1.0, 0.6])
        >>> X = np.array([[0.0, 0.0], [0.3, -0.2]]); Y = np.array([[0.5, 0.3], [0.1, 0.1]])
        >>> bool(np.array_equal(kern.pair_values(X, Y), np.diag(kern.gram(X, Y))))
        True
        """
        Xa, Ya, phi = self._validated(X, Y)
        if Xa.shape[0] != Ya.shape[0]:
            raise ValueError(f"X and Y must have one row per pair; got {Xa.shape[0]} and {Ya.shape[0]} rows")
        Xs, Ys = self._scaled(Xa), self._scaled(Ya)
        r2 = Xs[:, 0] - Ys[:, 0]
        r2 *= r2
        for k in range(1, Xs.shape[1]):
            dk = Xs[:, k] - Ys[:, k]
            dk *= dk
            r2 += dk
        np.sqrt(r2, out=r2)
        return phi.evaluate_unchecked(r2)

    def gram(self, X, Y=None, sparse=False):
        """Gram matrix ``G[i, j] = k(X[i], Y[j])``.

        Parameters
        ----------
        X : array_like, shape (n_X, dim)
            Points; shape ``(n,)`` is read as ``n`` points when ``dim`` is 1.
        Y : array_like, shape (n_Y, dim) or None, default=None
            Second point set; defaults to ``X`` (the result is then exactly
            symmetric).
        sparse : bool or "auto", default=False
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
        sparse = check_sparse_flag(sparse)
        Xa, Ya, phi = self._validated(X, Y)
        Xs = self._scaled(Xa)
        Ys = Xs if Ya is None else self._scaled(Ya)
        if sparse is False:
            return self._dense(Xs, Ys, phi)
        rows, cols, vals = self._sparse_entries(Xs, Ys, phi)
        return finish_sparse(rows, cols, vals, (Xs.shape[0], Ys.shape[0]), sparse)

    def diag(self, X) -> np.ndarray:
        """``k(x_i, x_i)`` for every row of ``X`` (all ones: ``phi(0) = 1``).

        Parameters
        ----------
        X : array_like, shape (n, dim)
            Points.

        Examples
        --------
        >>> kern = RadialKernel(dim=2, k=3, scale=0.5)
        >>> X = np.array([[0.0, 0.0], [0.3, -0.2], [5.0, 1.0]])
        >>> kern.diag(X).tolist(), bool(np.array_equal(kern.diag(X), np.diag(kern.gram(X))))
        ([1.0, 1.0, 1.0], True)
        """
        Xa = as_points(X, "X", self.dim)
        return np.ones(Xa.shape[0])

    # -- CasADi ----------------------------------------------------------------
    def _casadi_r2(self, x, centres):
        dim = self.dim
        if dim is None:
            dim = casadi_point(x, "x", None).shape[0]
        xc = casadi_point(x, "x", dim)
        C = casadi_centres(centres, "centres", dim)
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
        centres : ndarray, shape (n, dim) or CasADi matrix (n, dim)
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
        return wendland_profile(dim, self.k).casadi(r2)


class LinearRadialKernel(KernelBase):
    r"""Linear–radial kernel :math:`\kappa(x, x') = (x \cdot x')\, \phi(|(x - x')/\sigma|)` (paper §2.2).

    Every function of its RKHS vanishes at the origin: :math:`\kappa(0, \cdot) = 0`,
    so a data point at the origin gives a zero row of the Gram matrix. With a
    Wendland profile of native space :math:`H^s` the RKHS is the
    linear–Sobolev space of the paper.

    Parameters
    ----------
    radial : RadialKernel or None, default=None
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

    def with_scale(self, scale) -> "LinearRadialKernel":
        """A copy with another support radius.

        Parameters
        ----------
        scale : float or array_like
            The new support radius.
        """
        return LinearRadialKernel(self.radial.with_scale(scale))

    def with_dim(self, dim: int) -> "LinearRadialKernel":
        """A copy with the space dimension fixed to ``dim``.

        Parameters
        ----------
        dim : int
            The space dimension.
        """
        return LinearRadialKernel(self.radial.with_dim(dim))

    def gram(self, X, Y=None, sparse=False):
        """Gram matrix ``(X @ Y.T) * radial.gram(X, Y)``; arguments as :meth:`RadialKernel.gram`.

        Parameters
        ----------
        X : array_like, shape (n, dim)
            Points.
        Y : array_like or None, default=None
            Second points, ``(n_Y, dim)``; ``None`` for ``X``.
        sparse : bool, default=False
            Return a scipy sparse matrix, as :meth:`RadialKernel.gram`.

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
        sparse = check_sparse_flag(sparse)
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
        return finish_sparse(rows[keep], cols[keep], vals[keep], (Xa.shape[0], Yb.shape[0]), sparse)

    def pair_values(self, X, Y) -> np.ndarray:
        """``kappa(X[i], Y[i])`` for paired rows: ``(x . y)`` summed coordinate by coordinate, times
        :meth:`RadialKernel.pair_values` (the dense :meth:`gram` takes ``x . y`` from a matrix
        product, which may round its last bit differently).

        Parameters
        ----------
        X : array_like, shape (n, dim)
            First points.
        Y : array_like, shape (n, dim)
            Second points.

        Examples
        --------
        >>> kern = LinearRadialKernel(dim=2, k=2, scale=1.5)
        >>> X = np.array([[0.2, 0.1], [1.0, -0.5]]); Y = np.array([[0.5, 0.3], [0.4, 0.4]])
        >>> bool(np.allclose(kern.pair_values(X, Y), np.diag(kern.gram(X, Y)), rtol=1e-15, atol=0))
        True
        """
        rad = self.radial.pair_values(X, Y)
        Xa, Ya = as_point_pair(X, Y, self.dim)
        dot = Xa[:, 0] * Ya[:, 0]
        for k in range(1, Xa.shape[1]):
            dot += Xa[:, k] * Ya[:, k]
        return dot * rad

    def diag(self, X) -> np.ndarray:
        """``kappa(x_i, x_i) = |x_i|^2``.

        Parameters
        ----------
        X : array_like, shape (n, dim)
            Points.
        """
        Xa = as_points(X, "X", self.dim)
        return np.einsum("ij,ij->i", Xa, Xa)

    def casadi(self, x, centres):
        """CasADi column ``[kappa(c_j, x)]_j``; arguments as :meth:`RadialKernel.casadi`.

        Parameters
        ----------
        x : casadi.SX, casadi.MX or casadi.DM
            The point, a column.
        centres : ndarray, shape (m, dim)
            The centres ``c_j``.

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
        return (C @ xc) * wendland_profile(dim, self.radial.k).casadi(r2)


register_kernel(RadialKernel, ("dim", "k", "scale"), lambda fields, name: RadialKernel(**fields))
register_kernel(LinearRadialKernel, ("radial",),
                lambda fields, name: LinearRadialKernel(kernel_from_dict(fields["radial"], name=f"{name}['radial']")))
