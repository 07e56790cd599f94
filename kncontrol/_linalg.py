"""Dense linear algebra shared by the library: one home for the jittered Cholesky factorisation."""
from __future__ import annotations

from typing import Iterable

import numpy as np
from scipy.linalg import lapack

from kncontrol.exceptions import SolverError

__all__ = ["NotPositiveDefiniteError", "cholesky_with_jitter"]


class NotPositiveDefiniteError(SolverError, np.linalg.LinAlgError):
    """A matrix that should be symmetric positive definite is not, even with the largest jitter tried."""


def cholesky_with_jitter(A: np.ndarray, exponents: Iterable[int] = range(-12, 3, 2), *,
                         what: str = "the matrix"):
    """Lower Cholesky factor of ``A``, retried on ``A + jitter I`` if ``A`` is not numerically PD.

    The first attempt uses ``A`` itself; then ``jitter = base * 10**e`` for each
    ``e`` in ``exponents``, where ``base`` is the mean absolute diagonal of ``A``.
    ``A`` is never modified.

    Returns
    -------
    factor : tuple ``(L, True)``
        In :func:`scipy.linalg.cho_factor` form, ready for :func:`scipy.linalg.cho_solve`.
        ``L`` holds the lower factor; its strict upper triangle is not referenced.
    jitter : float
        ``0.0`` if ``A`` itself was factorised, else the jitter that was added.

    Raises
    ------
    NotPositiveDefiniteError
        (a :class:`~kncontrol.SolverError` and a :class:`numpy.linalg.LinAlgError`)
        if no jitter tried gives a factorisation, or the diagonal is not finite.

    Examples
    --------
    >>> import numpy as np
    >>> (L, lower), jitter = cholesky_with_jitter(np.array([[4.0, 2.0], [2.0, 2.0]]))
    >>> np.tril(L).tolist(), jitter
    ([[2.0, 0.0], [1.0, 1.0]], 0.0)
    >>> (L, lower), jitter = cholesky_with_jitter(np.ones((2, 2)))   # rank one: jitter 1e-12
    >>> jitter
    1e-12
    """
    A = np.asarray(A, dtype=float)
    L, info = lapack.dpotrf(A, lower=1, clean=0, overwrite_a=0)
    if info == 0:
        return (L, True), 0.0
    base = max(float(np.mean(np.abs(np.diag(A)))), np.finfo(float).tiny)
    if not np.isfinite(base):
        raise NotPositiveDefiniteError(f"{what} has a non-finite diagonal; it cannot be factorised")
    jitter = 0.0
    diag = np.diag_indices_from(A)
    for e in exponents:
        jitter = base * 10.0 ** e
        Aj = A.copy()
        Aj[diag] += jitter
        L, info = lapack.dpotrf(Aj, lower=1, clean=0, overwrite_a=1)
        if info == 0:
            return (L, True), jitter
    raise NotPositiveDefiniteError(f"{what} is not positive definite even with jitter {jitter:.3g} "
                                   f"({A.shape[0]} x {A.shape[0]}, mean |diagonal| {base:.3g})")
