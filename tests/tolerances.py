"""Tolerances derived from the computation, not chosen to make a test pass.

Two implementations of the same sums that differ only in summation order (a
blocked against an unblocked GEMM, or another BLAS kernel) differ by at most
``2 gamma_n sum_k |a_k b_k|`` per length-``n`` dot product, with
``gamma_n = n eps / (1 - n eps)`` (Higham, *Accuracy and Stability of
Numerical Algorithms*, Thm. 3.1). Relative to the result that is
``2 gamma_n kappa`` with the dot product's condition
``kappa = sum |a_k b_k| / |sum a_k b_k|``; over ``steps`` steps of a recursion
whose one-step map is not expanding the errors add.
"""
from __future__ import annotations

import numpy as np

EPS = np.finfo(float).eps


def gamma(n: int) -> float:
    """Higham's ``gamma_n``."""
    return n * EPS / (1.0 - n * EPS)


def dot_condition(A: np.ndarray, B: np.ndarray) -> float:
    """``max_i ||(|A| |B|)_i|| / ||(A B)_i||`` over the rows of the product ``A @ B``."""
    num = np.linalg.norm(np.abs(A) @ np.abs(B), axis=1)
    den = np.linalg.norm(A @ B, axis=1)
    keep = den > 0
    return float(np.max(num[keep] / den[keep])) if np.any(keep) else 1.0


def reassociation_rtol(n_terms: int, steps: int = 1, condition: float = 1.0) -> float:
    """Relative difference allowed between two summation orders of the same recursion.

    A quadratic cost of the states doubles the states' relative error, hence the leading 2.
    """
    return 2.0 * 2.0 * steps * gamma(n_terms) * condition


def nystrom_summation_bounds(Phi: np.ndarray, V: np.ndarray, GXCY: np.ndarray, L: np.ndarray, R: np.ndarray,
                             beta: float, C: np.ndarray, P: np.ndarray) -> dict:
    """Frobenius bounds on ``C`` and ``P`` of two Nyström fits whose accumulators differ only in summation order.

    The pass sums ``m`` terms per entry: ``F = Phi Phi^T``, ``B = Phi V`` and ``Q = G_{X_C Y} Phi^T``
    (``Phi = L^{-1} K_{Cm}``, ``M x m``). Two orders differ by at most ``2 gamma_m`` times the sum of
    the terms' magnitudes (the module docstring): ``E_F = 2 gamma_m |Phi| |Phi|^T`` and likewise
    ``E_B``, ``E_Q``. Then, with ``S = F + m beta I = R R^T``:

    * ``Z = S^{-1} B``: ``|dZ| <= |S^{-1}| (|E_B| + (|E_F| + 2 |D|) |Z|)``, where
      ``|D| = gamma_{3M+1} || |R| |R^T| ||`` is each Cholesky solve's backward error (Higham, Thm 10.4):
      the two fits' solves round differently, so both count;
    * ``C^T = L^{-T} Z``: ``|dC| <= |L^{-1}| (|dZ| + 2 gamma_M || |L| || |C|)`` (each triangular solve's
      backward error, Higham Thm 8.5), and ``P^T = L^{-T} S^{-1} Q^T`` the same way with ``E_Q``.

    ``|.|`` is the spectral norm for the inverses and the Frobenius norm otherwise; the condition
    numbers of ``S`` and ``L`` are what carries the accumulators' rounding into ``C`` and ``P``. The
    solve's terms are multiplied by ``1 / (1 - margin)``, ``margin = |S^{-1}| (|E_F| + 2 |D|) < 1``
    (Higham, Thm 7.2), so the bounds are not only first order. Returns them and ``margin``.
    """
    m, M = Phi.shape[1], Phi.shape[0]
    aPhi = np.abs(Phi)
    E_F = np.linalg.norm(2 * gamma(m) * (aPhi @ aPhi.T))
    E_B = np.linalg.norm(2 * gamma(m) * (aPhi @ np.abs(V)))
    E_Q = np.linalg.norm(2 * gamma(m) * (np.abs(GXCY) @ aPhi.T))
    S = Phi @ Phi.T + m * beta * np.eye(M)
    S_inv = np.linalg.norm(np.linalg.inv(S), 2)
    L_inv = np.linalg.norm(np.linalg.inv(L), 2)
    D = gamma(3 * M + 1) * np.linalg.norm(np.abs(R) @ np.abs(R.T))
    tri = 2 * gamma(M) * np.linalg.norm(np.abs(L))
    Z_C, Z_P = np.linalg.solve(S, Phi @ V), np.linalg.solve(S, GXCY @ Phi.T)
    margin = S_inv * (E_F + 2 * D)
    if not margin < 1:
        raise ValueError(f"kappa(S) |dS| / |S| = {margin:.3g} >= 1: S may be singular within the rounding")
    lift = 1.0 / (1.0 - margin)            # the perturbed inverse: |(S + dS)^{-1}| <= |S^{-1}| / (1 - margin)
    bound_C = L_inv * (lift * S_inv * (E_B + (E_F + 2 * D) * np.linalg.norm(Z_C)) + tri * np.linalg.norm(C))
    bound_P = L_inv * (lift * S_inv * (E_Q + (E_F + 2 * D) * np.linalg.norm(Z_P)) + tri * np.linalg.norm(P))
    return {"C": float(bound_C), "P": float(bound_P), "margin": float(margin)}
