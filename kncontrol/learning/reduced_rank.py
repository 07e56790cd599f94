r"""Reduced-rank regression (Kostic et al. 2022) of the Koopman–Nemytskii and input–state operators.

The paper states the learning problem with a rank constraint: over operators
:math:`T: \mathcal H_{\bar k} \to \mathcal H_\kappa` of rank at most ``r``, minimise

.. math:: \frac1m \sum_i \|\kappa(y_i, \cdot) - T\, \bar k(z_i, \cdot)\|^2 + \beta \|T\|_{HS}^2,
   \qquad z_i = (x_i, w_i).

Every minimiser is :math:`T = \Phi_Y^\top A \Psi` with an ``m x m`` coefficient matrix ``A`` of
rank ``r`` (the full-rank minimiser is kernel ridge regression, :math:`A = \Theta = (K + m\beta I)^{-1}`),
so the fitted model is the dense one with :math:`\Theta` replaced by ``A``: ``C = Y^T A``,
``P = G_XY A``, and every evaluation path is unchanged.

With :math:`K` the product-kernel Gram, :math:`L = G_{YY}` the state kernel on the successors and
:math:`\rho = m\beta`, the objective is, up to a constant,
:math:`\frac1m \|L^{1/2}(A M^{1/2} - K M^{-1/2})\|_F^2` with :math:`M = K(K + \rho I)`. By
Eckart–Young, :math:`A = K M^{-1/2} V_r V_r^\top M^{-1/2}` with :math:`V_r` the leading ``r``
eigenvectors of :math:`M^{-1/2} K L K M^{-1/2}`: the generalised eigenproblem
:math:`L K u = \sigma^2 (K + \rho I) u` of Kostic et al. (their Theorem 2), whose ``r`` largest
:math:`\sigma^2` are kept in ``singular_values**2``.

Numerics (:func:`reduced_rank_dense`): with :math:`K = U \Lambda U^\top`,
:math:`D = \Lambda^{1/2}(\Lambda + \rho)^{-1/2}` and :math:`N = D\, U^\top L U\, D` (symmetric,
``eigh`` gives :math:`N Z = Z \Sigma^2`),

.. math:: A = (U D Z_r)\,(U E_r)^\top, \qquad E_r = (\Lambda + \rho)^{-1} U^\top L U D Z_r \Sigma_r^{-2},

which never divides by a small eigenvalue of ``K`` (the identity :math:`Z = N Z \Sigma^{-2}` moves
:math:`\Lambda^{-1/2}` onto :math:`D`). At ``r = m`` it is :math:`\Theta`. The product form gives
the rank-``r`` propagator factors :math:`P = (G_{XY} U D Z_r)(U E_r)^\top` for the fast ``r x r``
policy evaluation, exactly (the ``rank=`` compression of the full estimate is an approximation).

The Nyström version (:func:`reduced_rank_nystrom`, used by
:func:`~kncontrol.learning.nystrom.nystrom_fit`) is the same problem over the centres' features
:math:`\Phi = K_{mC} L_C^{-\top}`, with the output Gram sketched on the centres' successors
:math:`Y_C` (Meanti et al. 2023): :math:`\Phi^\top L \Phi \approx Q_Y^\top G_{Y_C Y_C}^{-1} Q_Y`,
:math:`Q_Y = G_{Y_C Y}\Phi`, accumulated in the same pass over the data. The eigenproblem
:math:`\Phi^\top L \Phi\, v = \sigma^2 (\Phi^\top\Phi + \rho I) v` is ``M x M``, and
:math:`S^{-1}` of the ridge solution is replaced by :math:`V_r V_r^\top`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from kncontrol._linalg import cholesky_with_jitter, pivoted_cholesky
from kncontrol._results import Result

__all__ = ["ReducedRankFit", "reduced_rank_dense", "reduced_rank_nystrom", "check_rank"]


@dataclass(frozen=True)
class ReducedRankFit(Result):
    """The rank-``r`` coefficients ``A = left @ right.T`` and the kept ``sigma``.

    Attributes
    ----------
    left, right : ndarray, shape ``(n, r)``
        ``A = left @ right.T`` (``n = m`` on the dense path; on the Nyström path ``right`` is
        :math:`V_r` and ``left`` is not used).
    singular_values : ndarray, shape ``(r,)``
        :math:`\\sigma_1 \\ge \\dots \\ge \\sigma_r` of the generalised eigenproblem.
    rank : int
        ``r`` (at most the numerical rank of the problem; see ``requested_rank``).
    requested_rank : int
    """

    left: np.ndarray
    right: np.ndarray
    singular_values: np.ndarray
    rank: int
    requested_rank: int

    _dict_fields = ("rank", "requested_rank", "singular_values")      # to_dict(): the factors are the model's arrays

    def summary(self) -> str:
        """One line: the rank kept and the singular values' span."""
        s = self.singular_values
        return (f"reduced-rank regression: rank {self.rank} (requested {self.requested_rank}); sigma "
                f"{s[0]:.3g} .. {s[-1]:.3g}" if s.size else "reduced-rank regression: rank 0")


def check_rank(rank, limit: int, what: str) -> int:
    """``rank`` as an int in ``[1, limit]``; ``ValueError`` naming ``what`` otherwise."""
    if isinstance(rank, bool) or not isinstance(rank, (int, np.integer)) or not 1 <= int(rank):
        raise ValueError(f"{what} must be a positive integer; got {rank!r}")
    return int(min(int(rank), limit))


def _top(N: np.ndarray, r: int):
    """Leading ``r`` eigenpairs of the symmetric PSD ``N`` (descending), dropping numerically zero ones."""
    n = N.shape[0]
    vals, vecs = sla.eigh(0.5 * (N + N.T), subset_by_index=[max(n - r, 0), n - 1])
    vals, vecs = vals[::-1], vecs[:, ::-1]
    keep = vals > max(float(vals[0]), 0.0) * n * np.finfo(float).eps if vals.size else np.zeros(0, bool)
    return np.maximum(vals[keep], 0.0), vecs[:, keep]


def reduced_rank_dense(K: np.ndarray, L: np.ndarray, ridge: float, rank: int) -> ReducedRankFit:
    """Rank-``r`` minimiser ``A = left @ right.T`` of the regularised risk (module docstring).

    Parameters
    ----------
    K : ndarray, shape ``(m, m)``
        Gram of the product kernel on the data ``z_i``.
    L : ndarray, shape ``(m, m)``
        Gram of the state kernel on the successors ``y_i``.
    ridge : float
        :math:`\\rho = m \\beta > 0`.
    rank : int
        ``r``; clipped to ``m`` and to the numerical rank of the problem.

    Examples
    --------
    With an output Gram of rank 4 the rank stops at 4, and at that rank the predictions in the
    output features, ``Phi_Y^T A``, are the ridge ones:

    >>> rng = np.random.default_rng(0)
    >>> Z = rng.standard_normal((30, 2)); K = np.exp(-((Z[:, None] - Z[None]) ** 2).sum(-1))
    >>> Theta = np.linalg.inv(K + 1e-2 * np.eye(30))
    >>> Yf = rng.standard_normal((30, 4))
    >>> low = reduced_rank_dense(K, Yf @ Yf.T, 1e-2, 30)
    >>> low.rank, bool(np.allclose(Yf.T @ low.left @ low.right.T, Yf.T @ Theta, atol=1e-8))
    (4, True)
    """
    m = K.shape[0]
    if K.shape != (m, m) or L.shape != (m, m):
        raise ValueError(f"K and L must both be ({m}, {m}); got {K.shape} and {L.shape}")
    if not ridge > 0:
        raise ValueError(f"ridge must be > 0 (m * regularization); got {ridge!r}")
    r = check_rank(rank, m, "rank")
    lam, U = sla.eigh(0.5 * (K + K.T))
    lam = np.maximum(lam, 0.0)
    D = np.sqrt(lam / (lam + ridge))
    LU = U.T @ L @ U
    N = D[:, None] * LU * D[None, :]
    sig2, Z = _top(N, r)
    DZ = D[:, None] * Z
    E = (LU @ DZ) / (lam + ridge)[:, None] / sig2[None, :]
    return ReducedRankFit(left=U @ DZ, right=U @ E, singular_values=np.sqrt(sig2), rank=int(sig2.size),
                          requested_rank=int(rank))


def reduced_rank_nystrom(S_factor: np.ndarray, QY: np.ndarray, GYC: np.ndarray, rank: int) -> ReducedRankFit:
    """The Nyström problem's :math:`V_r` (``right``) with :math:`V_r^\\top S V_r = I`.

    Parameters
    ----------
    S_factor : ndarray, shape ``(M, M)``
        Lower Cholesky factor of :math:`S = \\Phi^\\top\\Phi + m\\beta I`.
    QY : ndarray, shape ``(M, M)``
        :math:`G_{Y_C Y}\\Phi` (rows: the centres' successors).
    GYC : ndarray, shape ``(M, M)``
        :math:`G_{Y_C Y_C}`, the state kernel on the centres' successors (factorised with a jitter
        fallback).
    rank : int
    """
    M = S_factor.shape[0]
    r = check_rank(rank, M, "rank")
    (Ly, _), _ = cholesky_with_jitter(0.5 * (GYC + GYC.T), what="the state kernel on the centres' successors")
    T = sla.solve_triangular(np.tril(Ly), QY, lower=True, check_finite=False)        # H_out = T^T T
    R = sla.solve_triangular(S_factor, T.T, lower=True, check_finite=False)          # Ls^{-1} T^T
    sig2, Z = _top(R @ R.T, r)
    V = sla.solve_triangular(S_factor, Z, lower=True, trans="T", check_finite=False)  # Ls^{-T} Z
    return ReducedRankFit(left=np.zeros((M, 0)), right=V, singular_values=np.sqrt(sig2), rank=int(sig2.size),
                          requested_rank=int(rank))


def compress_kernel(kernel, Z: np.ndarray, r: int):
    """Greedy pivoted Cholesky of ``kernel(Z, Z)``: ``K ~= L L^T`` with ``L`` of shape ``(n, r)``.

    The ``rank=r`` compression of the full estimate's propagator (without ``reduced_rank``):
    only ``r`` kernel columns are formed (:func:`kncontrol._linalg.pivoted_cholesky`, stopping only
    at a zero residual). Returns ``(L, relative trace residual)``.
    """
    LT, _, residual = pivoted_cholesky(kernel.diag(Z), lambda p: kernel.gram(Z, Z[p:p + 1])[:, 0],
                                       int(min(r, Z.shape[0])), rtol=0.0)
    return np.ascontiguousarray(LT.T), residual
