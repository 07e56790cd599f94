r"""The dual of the kernel sum-of-squares problem and its damped Newton solver (algorithms.md §3).

With the equality constraint :math:`\mathbf 1^\top \alpha = 1` eliminated,
:func:`solve_dual` minimises

.. math::

    \sum_j \alpha_j f_j - \tfrac{\nu}{2}\Big(\sum_j \alpha_j |u_j|^2 - \big|\sum_j \alpha_j u_j\big|^2\Big)
    - t \log\det\big(\Phi \operatorname{diag}(\alpha) \Phi^\top + \lambda I\big)

by damped Newton steps. With :math:`W = \Phi^\top M^{-1} \Phi` the gradient is
:math:`f - t \operatorname{diag} W - \tfrac{\nu}{2}|u|^2 + \nu U z` and the
Hessian :math:`t\, W \circ W + \nu U U^\top` (factorised by
:func:`factor_hessian`). The two exact forms of :math:`W`, chosen by
:func:`prepare_form`, are :class:`InverseForm` (square Cholesky features of a
well-conditioned ``K``) and :class:`FeatureForm` (pivoted-Cholesky features,
the fallback for ill-conditioned kernel matrices); see
:mod:`kncontrol.optimize.kernel_sos` for the method as a whole.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import lapack

from kncontrol._linalg import NotPositiveDefiniteError, cholesky_with_jitter, pivoted_cholesky_matrix
from kncontrol.exceptions import SolverError

__all__ = [
    "DualSolution",
    "FeatureForm",
    "HESSIAN_JITTER_EXPONENTS",
    "INVERSE_COND_LIMIT",
    "InverseForm",
    "factor_hessian",
    "pivoted_features",
    "prepare_form",
    "solve_dual",
]

#: ``linalg="auto"`` uses the inverse form when the estimated 1-norm condition
#: number of K is below this.
INVERSE_COND_LIMIT = 1e10
#: Jitter schedule of the Newton Hessian: ``mean |diag H| * 10**e`` for these ``e``
#: (the diagonal of ``t W o W + nu U U^T`` is non-negative, so that is ``mean(diag H)``).
HESSIAN_JITTER_EXPONENTS = range(-14, -5, 2)


def _symmetrize_lower(A: np.ndarray) -> np.ndarray:
    """Full symmetric matrix from the lower triangle of a LAPACK output."""
    L = np.tril(A)
    return L + np.tril(L, -1).T


def pivoted_features(K: np.ndarray, rank_tol: float) -> np.ndarray:
    """Features ``Phi`` (r, n) with ``K ~ Phi^T Phi`` by pivoted Cholesky (relative tolerance ``rank_tol``).

    Examples
    --------
    >>> K = np.array([[2.0, 1.0, 1.0], [1.0, 1.0, 0.0], [1.0, 0.0, 1.0]])    # rank 2
    >>> Phi = pivoted_features(K, 1e-12)
    >>> Phi.shape, bool(np.allclose(Phi.T @ Phi, K))
    ((2, 3), True)
    """
    return pivoted_cholesky_matrix(K, rank_tol)[0]


class InverseForm:
    r"""``W = (diag(alpha) + lam K^{-1})^{-1}``: exact when ``K = R^T R`` is full rank.

    With :math:`\Phi` the square Cholesky factor (push-through identity); one
    Cholesky factorisation and one inverse per step, about :math:`n^3` flops
    for :math:`W` instead of about :math:`5 n^3` with square features.
    """

    name = "inverse"

    def __init__(self, K: np.ndarray, Lk: np.ndarray, lam: float):
        Kinv, info = lapack.dpotri(Lk, lower=1)
        if info != 0:  # pragma: no cover - Lk came from a successful dpotrf
            raise SolverError(f"inverting the kernel matrix failed (dpotri info = {info})")
        self.lKinv = lam * _symmetrize_lower(Kinv)
        self.rank = K.shape[0]
        self._diag = np.diag_indices(K.shape[0])

    def factor(self, alpha: np.ndarray):
        """Cholesky factor and log-determinant of ``diag(alpha) + lam K^{-1}``; ``None`` outside the domain."""
        S = self.lKinv.copy(order="F")
        S[self._diag] += alpha
        L, info = lapack.dpotrf(S, lower=1, overwrite_a=1)
        if info != 0:
            return None
        return L, 2.0 * float(np.sum(np.log(np.diag(L))))

    def W(self, fac) -> np.ndarray:
        """``W`` from the factor :meth:`factor` returned."""
        Winv, info = lapack.dpotri(fac[0], lower=1, overwrite_c=1)
        if info != 0:  # pragma: no cover
            raise SolverError(f"inverting S(alpha) failed (dpotri info = {info})")
        return _symmetrize_lower(Winv)


class FeatureForm:
    """``W = Phi^T M^{-1} Phi`` with ``M = Phi diag(alpha) Phi^T + lam I`` (r x r).

    ``Phi`` from a pivoted Cholesky factorisation of ``K`` truncated at a
    relative residual ``rank_tol`` (rank ``r <= n``); one ``r x r`` Cholesky
    of ``M`` and triangular solves per step.
    """

    name = "features"

    def __init__(self, Phi: np.ndarray, lam: float):
        self.Phi = np.asfortranarray(Phi)
        self.lam = lam
        self.rank = Phi.shape[0]
        self._diag = np.diag_indices(Phi.shape[0])

    def factor(self, alpha: np.ndarray):
        """Cholesky factor and log-determinant of ``M(alpha)``; ``None`` outside the domain ``M > 0``."""
        M = (self.Phi * alpha) @ self.Phi.T
        M[self._diag] += self.lam
        L, info = lapack.dpotrf(M, lower=1, overwrite_a=1)
        if info != 0:
            return None
        return L, 2.0 * float(np.sum(np.log(np.diag(L))))

    def W(self, fac) -> np.ndarray:
        """``W`` from the factor :meth:`factor` returned."""
        V, info = lapack.dtrtrs(fac[0], self.Phi, lower=1)
        if info != 0:  # pragma: no cover
            raise SolverError(f"triangular solve failed (dtrtrs info = {info})")
        return V.T @ V


def prepare_form(K: np.ndarray, lam: float, linalg: str, rank_tol: float):
    """Choose and build the linear-algebra form; returns ``(form, cond)``.

    ``linalg``: ``"inverse"``, ``"features"`` or ``"auto"`` (the inverse form
    if ``K`` is positive definite with estimated condition number at most
    :data:`INVERSE_COND_LIMIT`). ``cond`` is that estimate (``inf`` if the
    Cholesky factorisation of ``K`` fails).
    """
    n = K.shape[0]
    Lk, info = lapack.dpotrf(K, lower=1, clean=1)
    cond = np.inf
    if info == 0:
        anorm = float(np.max(np.sum(np.abs(K), axis=0)))
        rcond, _ = lapack.dpocon(Lk, anorm, uplo="L")
        cond = 1.0 / rcond if rcond > 0 else np.inf
    if linalg == "inverse" and info != 0:
        raise SolverError("linalg='inverse' needs a positive definite kernel matrix, but its "
                          f"Cholesky factorisation failed at column {info}; use linalg='features' "
                          "or 'auto' (pivoted Cholesky)")
    if linalg == "inverse" or (linalg == "auto" and info == 0 and cond <= INVERSE_COND_LIMIT):
        return InverseForm(K, Lk, lam), cond
    Phi = pivoted_features(K, rank_tol)
    r = Phi.shape[0]
    if r * (r + 1) // 2 + 1 < n:
        raise ValueError(
            f"kernel matrix has numerical rank {r} (pivoted Cholesky, relative tolerance "
            f"rank_tol = {rank_tol:g}), so an {r} x {r} PSD matrix B cannot meet the n = {n} "
            f"equality constraints (needs r (r + 1) / 2 + 1 >= n); use a kernel with a smaller "
            "scale/bandwidth, fewer points, or a smaller rank_tol")
    return FeatureForm(Phi, lam), cond


def factor_hessian(H: np.ndarray):
    """Cholesky factor of the Newton Hessian, with the jitter schedule :data:`HESSIAN_JITTER_EXPONENTS`.

    Returns ``((L, True), jitter)`` as :func:`kncontrol._linalg.cholesky_with_jitter`;
    raises its :class:`~kncontrol._linalg.NotPositiveDefiniteError` when no jitter helps.

    Examples
    --------
    >>> (L, _), jitter = factor_hessian(np.diag([1.0, 1.0, -1e-10]))    # lifted at 10^-8 mean|diag|
    >>> bool(np.isclose(jitter, (2 + 1e-10) / 3 * 1e-8, rtol=1e-15, atol=0))
    True
    >>> factor_hessian(np.diag([1.0, 1.0, -1e-3]))      # doctest: +ELLIPSIS
    Traceback (most recent call last):
        ...
    kncontrol._linalg.NotPositiveDefiniteError: the Newton Hessian is not positive definite even with jitter 6.67e-07...
    """
    return cholesky_with_jitter(H, HESSIAN_JITTER_EXPONENTS, what="the Newton Hessian")


@dataclass
class DualSolution:
    """Outcome of :func:`solve_dual` (normalised value units)."""

    alpha: np.ndarray
    c: float
    lam2: float
    iterations: int
    converged: bool
    status: str
    residual: np.ndarray
    max_jitter: float


def solve_dual(form, f: np.ndarray, U: np.ndarray, nu: float, t: float, alpha0: np.ndarray,
               max_iter: int, tol: float, floor: float | None = None,
               stall_tol: float | None = None) -> DualSolution:
    """Damped Newton on the dual with the constraint ``sum(alpha) = 1`` eliminated.

    Converged when the squared decrement is ``<= tol``, or ``<= stall_tol``
    and no longer falling (by 4x per step: rounding level). ``floor``: stop
    (not converged) once the vertex estimate ``c - nu/2 |z|^2`` falls below
    it, after at least 5 steps. ``U``: the centred points; ``form``: an
    :class:`InverseForm` or :class:`FeatureForm`.

    The step is the damped Newton step :math:`1 / (1 + \\sqrt{\\delta^\\top H
    \\delta / t})` of self-concordance theory, as in newton-sos; with
    ``tol = eps`` both take the same iterates.
    """
    n = f.size
    ones = np.ones(n)
    sq = np.einsum("ij,ij->i", U, U) if nu > 0 else None
    UUt = nu * (U @ U.T) if nu > 0 else None

    alpha = alpha0.copy()
    fac = form.factor(alpha)
    if fac is None:
        raise SolverError("the starting point alpha is not in the domain M(alpha) > 0")
    c, lam2, residual = np.nan, np.inf, np.full(n, np.nan)
    lam2_prev = np.inf
    status, converged, max_jitter = "", False, 0.0
    steps = 0
    while True:
        W = form.W(fac)
        g = f - t * np.diag(W)
        if nu > 0:
            g = g - 0.5 * nu * sq + nu * (U @ (U.T @ alpha))
        H = W * W
        H *= t
        if nu > 0:
            H += UUt
        try:
            (Lh, _), jitter = factor_hessian(H)
        except NotPositiveDefiniteError:
            status = "Newton Hessian t (W o W) + nu U U^T is not positive definite even with jitter"
            break
        max_jitter = max(max_jitter, jitter)
        sol, _ = lapack.dpotrs(Lh, np.column_stack([g, ones]), lower=1)
        u, w = sol[:, 0], sol[:, 1]
        c = float(u.sum() / w.sum())
        delta = u - c * w
        residual = g - c
        lam2 = float(delta @ residual)
        if not np.isfinite(lam2) or not np.isfinite(c):
            status = "Newton system produced non-finite values"
            break
        if lam2 < 0:
            status = f"Newton decrement is negative ({lam2:.3g}): Hessian numerically indefinite"
            break
        if lam2 <= tol:
            converged = True
            status = f"converged: Newton decrement {lam2:.3g} <= tol {tol:.3g}"
            break
        if stall_tol is not None and lam2 <= stall_tol and lam2 > 0.25 * lam2_prev:
            converged = True
            status = (f"converged to rounding: Newton decrement {lam2:.3g} <= {stall_tol:.3g} "
                      "stopped decreasing")
            break
        lam2_prev = lam2
        if steps >= max_iter:
            status = (f"maximum number of iterations ({max_iter}) reached; Newton decrement "
                      f"{lam2:.3g} > tol {tol:.3g}")
            break
        if floor is not None and steps >= 5:
            z = U.T @ alpha
            vertex = c - 0.5 * nu * float(z @ z)
            if vertex < floor:
                status = (f"stopped after {steps} steps: the parabola vertex estimate {vertex:.4g} "
                          f"fell below {floor:.4g} (normalised units), far under the nu = 0 bound")
                break
        # Damped step of self-concordance theory (the dual divided by t is
        # self-concordant): it stays inside M(alpha) > 0 and decreases the dual.
        # Longer steps (Armijo backtracking from the full step) were tried and
        # often needed more iterations.
        s = 1.0 / (1.0 + np.sqrt(lam2 / t))
        for _ in range(60):
            a_new = alpha - s * delta
            fac_new = form.factor(a_new)
            if fac_new is not None:
                break
            s *= 0.5          # only by rounding: the damped step stays in the domain
        else:
            status = "damped Newton step left the domain M(alpha) > 0"
            break
        alpha, fac = a_new, fac_new
        steps += 1
    return DualSolution(alpha, c, lam2, steps, converged, status, residual, max_jitter)
