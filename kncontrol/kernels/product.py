r"""Product kernel on concatenated inputs, e.g. state × policy (algorithms.md §1)."""
from __future__ import annotations


import casadi as ca
import numpy as np
import scipy.sparse as sp

from kncontrol.kernels._common import (KernelBase, as_points, casadi_centres, casadi_point, check_dim,
                                       check_sparse_flag, kernel_from_dict, register_kernel)

__all__ = ["ProductKernel"]


class ProductKernel(KernelBase):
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
    >>> from kncontrol.kernels import LinearRadialKernel, RadialKernel
    >>> kx = LinearRadialKernel(dim=1, k=1, scale=2.0)
    >>> kv = RadialKernel(dim=1, k=1, scale=2.0)
    >>> kern = ProductKernel(kx, kv, split=1)
    >>> Z = np.array([[1.0, 0.0], [2.0, 1.0]])
    >>> bool(np.allclose(kern.gram(Z), kx.gram(Z[:, :1]) * kv.gram(Z[:, 1:])))
    True
    """

    def __init__(self, first, second, split: int):
        for name, kern in (("first", first), ("second", second)):
            if not all(hasattr(kern, attr) for attr in ("gram", "casadi", "to_dict")):
                raise TypeError(f"{name} must be a kernel with gram, casadi and to_dict; "
                                f"got {type(kern).__name__}")
        self.split = check_dim(split, "split")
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

    def _split(self, Z, name: str, width: int | None, ref=None):
        Za = as_points(Z, name, width, ref)
        if Za.shape[1] <= self.split:
            raise ValueError(f"{name} must have more than split={self.split} columns; got shape {Za.shape}")
        return Za[:, :self.split], Za[:, self.split:]

    def gram(self, Z, Z2=None, sparse=False):
        """Gram matrix ``first.gram(X, X2) * second.gram(W, W2)`` (elementwise).

        ``sparse`` as in :meth:`RadialKernel.gram`; with ``True`` both factors
        are built sparse and multiplied on their common pattern.

        Parameters
        ----------
        Z : array_like, shape (n, dim)
            Points ``[x, w]``.
        Z2 : array_like or None, default=None
            Second points; ``None`` for ``Z``.
        sparse : bool, default=False
            Return a scipy sparse matrix.

        Examples
        --------
        Against the closed forms of the factors, ``(x . x') (1 - r)_+^3 (3 r + 1)``
        on the state and ``(1 - r)_+`` (``k = 0``) on the second variable:

        >>> from kncontrol.kernels import LinearRadialKernel, RadialKernel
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
        sparse = check_sparse_flag(sparse)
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
        """``k(z_i, z_i)`` for every row of ``Z``.

        Parameters
        ----------
        Z : array_like, shape (n, dim)
            Points ``[x, w]``.
        """
        X, W = self._split(Z, "Z", self.dim)
        return self.first.diag(X) * self.second.diag(W)

    def casadi(self, z, centres):
        """CasADi column ``[k(c_j, z)]_j`` for a column ``z = [x; w]``.

        Parameters
        ----------
        z : casadi.SX, casadi.MX or casadi.DM
            The point ``[x; w]``, a column.
        centres : ndarray, shape (m, dim)
            The centres ``c_j``.

        Examples
        --------
        >>> import casadi as ca
        >>> from kncontrol.kernels import RadialKernel
        >>> kern = ProductKernel(RadialKernel(dim=1, k=1), RadialKernel(dim=1, k=2), split=1)
        >>> C = np.array([[0.0, 0.0], [0.5, 0.2]])
        >>> z = ca.SX.sym("z", 2)
        >>> f = ca.Function("k", [z], [kern.casadi(z, C)])
        >>> bool(np.allclose(f([0.1, 0.1]).full().ravel(), kern.gram(C, [[0.1, 0.1]]).ravel()))
        True
        """
        zc = casadi_point(z, "z", self.dim)
        if zc.shape[0] <= self.split:
            raise ValueError(f"z must have more than split={self.split} rows; got shape {zc.shape}")
        if isinstance(centres, (ca.SX, ca.MX, ca.DM)):
            C = casadi_centres(centres, "centres", zc.shape[0])
            C1, C2 = C[:, :self.split], C[:, self.split:]
        else:
            Ca = as_points(centres, "centres", zc.shape[0])
            C1, C2 = Ca[:, :self.split], Ca[:, self.split:]
        return self.first.casadi(zc[:self.split], C1) * self.second.casadi(zc[self.split:], C2)


register_kernel(ProductKernel, ("first", "second", "split"),
                lambda fields, name: ProductKernel(kernel_from_dict(fields["first"], name=f"{name}['first']"),
                                                   kernel_from_dict(fields["second"], name=f"{name}['second']"),
                                                   fields["split"]))
