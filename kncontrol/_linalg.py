"""Dense linear algebra shared by the library: the jittered Cholesky and the one pivoted Cholesky.

:func:`pivoted_cholesky` is the pivoted Cholesky of the library (Nyström centres, the ``rank=r``
compression of both solvers); its full-matrix path :func:`pivoted_cholesky_matrix` (LAPACK ``dpstrf``,
blocked, for a matrix already formed: the kernel sum-of-squares features) returns the same
``(L^T, pivots, residual)``.
"""
from __future__ import annotations

from typing import Iterable

import numpy as np
from scipy.linalg import lapack

from kncontrol.exceptions import SolverError

__all__ = ["NotPositiveDefiniteError", "PIVOT_RTOL", "cholesky_with_jitter", "pivoted_cholesky",
           "pivoted_cholesky_matrix"]

#: a pivot whose residual falls below this share of the largest diagonal ends the factorisation
PIVOT_RTOL = 1e-13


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


def pivoted_cholesky(diag, column, r: int, method: str = "greedy", rng=None, rtol: float = PIVOT_RTOL):
    r"""Pivoted Cholesky ``K ~= L L^T`` of a PSD matrix given by its diagonal and a column oracle.

    Parameters
    ----------
    diag : ndarray, shape ``(n,)``
        ``K_ii``.
    column : callable ``p -> K[:, p]`` (shape ``(n,)``); only the ``r`` pivot columns are formed.
    r : int
        Largest rank; the factorisation stops early when the next pivot's residual is at
        most ``rtol`` times the largest diagonal entry.
    method : str, default="greedy"
        ``"greedy"`` (largest residual; ties to the first) or ``"rpcholesky"`` (residual-proportional
        draws from ``rng``).
    rng : numpy.random.Generator or None, default=None
        The draws of ``"rpcholesky"``.
    rtol : float, default=PIVOT_RTOL
        The stopping share of the largest diagonal entry (``0``: stop only at a zero residual).

    Returns
    -------
    LT : ndarray, shape ``(r', n)``
        ``L^T`` (rows are the factor's columns, contiguous for the ``O(n r)`` updates).
    pivots : ndarray of int, shape ``(r',)``
    residual : float
        Relative trace residual :math:`\operatorname{tr}(K - L L^\top) / \operatorname{tr} K`.

    Examples
    --------
    >>> K = np.array([[2.0, 1.0, 1.0], [1.0, 1.0, 0.0], [1.0, 0.0, 1.0]])    # rank 2
    >>> LT, piv, res = pivoted_cholesky(np.diag(K), lambda p: K[:, p], 3)
    >>> piv.tolist(), bool(np.allclose(LT.T @ LT, K)), abs(res) < 1e-15
    ([0, 1], True, True)
    """
    d = np.array(diag, dtype=float)
    n = d.size
    total = float(d.sum())
    floor = rtol * float(d.max()) if n else 0.0
    LT = np.zeros((min(r, n), n))
    piv = np.empty(LT.shape[0], dtype=np.intp)
    chosen = np.zeros(n, dtype=bool)
    k = LT.shape[0]
    for i in range(LT.shape[0]):
        if method == "greedy":
            p = int(np.argmax(np.where(chosen, -np.inf, d)))
        else:
            w = np.where(chosen, 0.0, d)
            s = w.sum()
            p = int(rng.choice(n, p=w / s)) if s > 0 else int(np.argmax(w))
        if not d[p] > floor:
            k = i
            break
        col = np.array(column(p), dtype=float)
        if i:
            col -= LT[:i, p] @ LT[:i]
        LT[i] = col / np.sqrt(d[p])
        d -= LT[i] ** 2
        np.maximum(d, 0.0, out=d)
        d[p] = 0.0
        chosen[p] = True
        piv[i] = p
    return LT[:k], piv[:k], float(d[~chosen].sum() / max(total, 1e-300))


def pivoted_cholesky_matrix(K: np.ndarray, rtol: float = PIVOT_RTOL):
    r"""The full-matrix path of :func:`pivoted_cholesky`: LAPACK ``dpstrf`` on a matrix already formed.

    Greedy pivoting on the largest residual diagonal like :func:`pivoted_cholesky` with
    ``method="greedy"``, stopping once the largest residual is below ``rtol`` times the largest
    diagonal entry of ``K``; blocked (level-3 BLAS), so much faster when every column is formed
    anyway. Pivot ties and round-off may differ from the column loop in the last bits.

    Parameters
    ----------
    K : ndarray, shape ``(n, n)``
        Symmetric positive semidefinite (its lower triangle is read).
    rtol : float, default=PIVOT_RTOL
        The stopping share of the largest diagonal entry.

    Returns
    -------
    LT : ndarray, shape ``(r, n)``
        ``L^T`` in the original order of the points: ``K ~= LT.T @ LT``.
    pivots : ndarray of int, shape ``(r,)``
    residual : float
        Relative trace residual :math:`\operatorname{tr}(K - L L^\top) / \operatorname{tr} K`.

    Examples
    --------
    >>> K = np.array([[2.0, 1.0, 1.0], [1.0, 1.0, 0.0], [1.0, 0.0, 1.0]])    # rank 2
    >>> LT, piv, res = pivoted_cholesky_matrix(K, 1e-12)
    >>> LT.shape, piv.tolist(), bool(np.allclose(LT.T @ LT, K)), abs(res) < 1e-15
    ((2, 3), [0, 1], True, True)
    """
    n = K.shape[0]
    diag = np.diag(K)
    tol = rtol * float(np.max(diag)) if n else 0.0
    c, piv, rank, info = lapack.dpstrf(K, tol=tol, lower=1)
    if info < 0:  # pragma: no cover - LAPACK argument error
        raise SolverError(f"pivoted Cholesky (dpstrf) failed with info = {info}")
    rank = int(rank)
    LT = np.empty((rank, n))
    LT[:, piv - 1] = np.tril(c[:, :rank]).T
    total = float(np.sum(diag))
    return LT, piv[:rank] - 1, float((total - np.sum(LT ** 2)) / max(total, 1e-300))
