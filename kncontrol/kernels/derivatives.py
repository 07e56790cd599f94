r"""Derivatives of the radial and linear–radial Wendland kernels in their second argument.

:func:`kernel_derivatives` gives the values, gradients and Hessians of kernel columns
:math:`k(c_j, a)` from the Wendland profile's polynomial form; the learned surrogate's
linearisation (:meth:`~kncontrol.InputStateKoopman.linearize`) and the Koopman MPC's Jacobians use it.
"""
from __future__ import annotations

import functools

import numpy as np

from kncontrol.kernels.radial import LinearRadialKernel, RadialKernel

__all__ = ["kernel_derivatives"]


@functools.lru_cache(maxsize=None)
def _profile_polynomials(dim: int, k: int):
    r"""Ascending coefficients of :math:`\phi`, :math:`\phi'(r)/r` and :math:`(\phi'' - \phi'/r)/r^2` on ``[0, 1)``.

    Built from the public profile only: :math:`\phi(r) / (1-r)^{l+k}` is a
    polynomial of degree ``k``, recovered exactly from ``k + 1`` values. The
    last polynomial is returned without its :math:`r^{-1}` term, whose
    coefficient (``3 c_3``) is returned separately.
    """
    from numpy.polynomial import polynomial as npoly

    phi = RadialKernel(dim=dim, k=k).profile
    e = phi.l + phi.k
    r = np.linspace(0.0, 0.5, k + 1)
    num = np.linalg.solve(np.vander(r, k + 1, increasing=True), phi(r) / (1.0 - r) ** e)
    c = npoly.polymul(npoly.polypow([1.0, -1.0], e), num)
    c[np.abs(c) < 1e-11 * np.abs(c).max()] = 0.0             # exact zeros (c_1 = 0 for k >= 1, ...)
    d1 = npoly.polyder(c)
    slope = d1[1:] if d1.size > 1 else np.zeros(1)           # phi'(r) / r (needs c_1 = 0: k >= 1)
    j = np.arange(c.size)
    q = (c * j * (j - 2.0))[2:]                              # (phi'' - phi'/r), powers r^0, r^1, ...
    inv_r = q[1] if q.size > 1 else 0.0                      # coefficient of r^-1 after / r^2
    curv = q[2:] if q.size > 2 else np.zeros(1)
    return c, slope, curv, float(inv_r), float(d1[0])


def kernel_derivatives(kernel, centres: np.ndarray, A: np.ndarray, order: int = 1):
    r"""Values, gradients (and Hessians) of the kernel columns ``k(c_j, a)`` at the rows of ``A``.

    Parameters
    ----------
    kernel : RadialKernel or LinearRadialKernel
        The kernel (Wendland ``k >= 1``, so that it is differentiable at its centres).
    centres : ndarray, shape (m, d)
        The centres ``c_j``.
    A : ndarray, shape (n, d)
        The evaluation points.
    order : {1, 2}, default=1
        1: values and gradients; 2: Hessians too.

    Returns
    -------
    K : (m, n), ``K[j, i] = k(c_j, a_i)``
    dK : (m, n, d), gradients in ``a``
    d2K : (m, n, d, d), Hessians in ``a`` (only for ``order=2``; radial kernels only)

    Notes
    -----
    With :math:`D = (a - c)/\sigma` and :math:`r = |D|`:
    :math:`\nabla k = \phi'(r)/r \; D/\sigma` and
    :math:`\nabla^2 k = \phi'(r)/r \; \mathrm{diag}(\sigma^{-2}) + (\phi'' - \phi'/r)/r^2 \;
    (D/\sigma)(D/\sigma)^\top`; both quotients are polynomials in ``r`` for
    ``k >= 1`` (no division at the centre). For the linear–radial kernel
    :math:`\kappa = (c \cdot a)\rho`: :math:`\nabla\kappa = c\rho + (c \cdot a)\nabla\rho`.

    Examples
    --------
    >>> kern = RadialKernel(dim=1, k=2, scale=2.0)
    >>> C = np.array([[0.0], [0.5], [0.3]])
    >>> K, dK, d2K = kernel_derivatives(kern, C, np.array([[0.3]]), order=2)
    >>> h = 1e-5
    >>> fd = (kern.gram(C, [[0.3 + h]]) - kern.gram(C, [[0.3 - h]])) / (2 * h)
    >>> bool(np.allclose(dK[:, :, 0], fd, atol=1e-9))
    True
    """
    from numpy.polynomial import polynomial as npoly

    if order not in (1, 2):
        raise ValueError(f"order must be 1 or 2; got {order!r}")
    if isinstance(kernel, LinearRadialKernel):
        if order == 2:
            raise ValueError("second derivatives are implemented for radial kernels only")
        R, dR = kernel_derivatives(kernel.radial, centres, A, 1)
        dot = centres @ A.T                                              # (m, n)
        return dot * R, centres[:, None, :] * R[..., None] + dot[..., None] * dR
    if not isinstance(kernel, RadialKernel):
        raise TypeError(f"kernel must be a RadialKernel or LinearRadialKernel; got {type(kernel).__name__}")
    if kernel.k < 1:
        raise ValueError("kernel derivatives need a Wendland profile with k >= 1 (k = 0 has a cone at "
                         "its centres)")
    d = centres.shape[1]
    c, slope_c, curv_c, inv_r_c, _ = _profile_polynomials(d, kernel.k)
    inv = 1.0 / np.broadcast_to(np.asarray(kernel.scale, dtype=float), (d,))
    D = (A[None, :, :] - centres[:, None, :]) * inv                     # (m, n, d)
    r = np.sqrt(np.einsum("jnd,jnd->jn", D, D))
    inside = r < 1.0
    rr = np.where(inside, r, 0.0)
    K = (kernel if kernel.dim is not None else kernel.with_dim(d)).profile.evaluate_unchecked(r)
    slope = np.where(inside, npoly.polyval(rr, slope_c), 0.0)
    Ds = D * inv                                                        # D / sigma
    dK = slope[..., None] * Ds
    if order == 1:
        return K, dK
    curv = npoly.polyval(rr, curv_c)
    if inv_r_c != 0.0:
        with np.errstate(divide="ignore", invalid="ignore"):
            curv = curv + np.where(rr > 0, inv_r_c / np.where(rr > 0, rr, 1.0), 0.0)
    curv = np.where(inside, curv, 0.0)
    d2K = slope[..., None, None] * np.diag(inv * inv) + curv[..., None, None] * (Ds[..., :, None] * Ds[..., None, :])
    return K, dK, d2K
