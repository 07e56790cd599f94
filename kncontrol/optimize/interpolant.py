"""Kernel interpolant of the samples: the ``z_not_worse`` check's model and the polish's objective."""
from __future__ import annotations

import numpy as np
from scipy.linalg import lapack

from kncontrol.optimize.inputs import gram

__all__ = ["Interpolant", "polish"]


class Interpolant:
    """Kernel interpolant of the (normalised) sample values, ``base + k(u, X) beta``.

    It interpolates the deviation from the best sample value, so that near
    the minimum the interpolated values are small (accurate), and where a
    compactly supported kernel leaves gaps the interpolant returns to the
    best value, not below it (no spurious minima in gaps). Ridge ``1e-10
    mean(diag K)``, raised tenfold (up to 8 times) until the Cholesky
    factorisation succeeds; ``ok`` is False if it never does.

    Examples
    --------
    >>> X = np.array([[0.0], [0.5], [1.0]])
    >>> kfn = lambda A, B: np.exp(-(A - B.T) ** 2)
    >>> f = np.array([1.0, 0.0, 2.0])
    >>> s = Interpolant(X, f, kfn(X, X), kfn)
    >>> s.ok, [round(s(x), 8) for x in X]
    (True, [1.0, 0.0, 2.0])
    """

    def __init__(self, X, f_s, K, kfn):
        n = X.shape[0]
        self.X, self.kfn = X, kfn
        self.base = float(np.min(f_s))
        ridge = 1e-10 * float(np.mean(np.diag(K)))
        A = K.copy()
        A[np.diag_indices(n)] += ridge
        self.beta = None
        for _ in range(8):
            L, info = lapack.dpotrf(A, lower=1)
            if info == 0:
                self.beta = lapack.dpotrs(L, (f_s - self.base)[:, None], lower=1)[0][:, 0]
                break
            A[np.diag_indices(n)] += 10 * ridge
            ridge *= 10
        self.ok = self.beta is not None

    def __call__(self, u) -> float:
        return self.base + float(gram(self.kfn, np.asarray(u, float)[None, :], self.X)[0] @ self.beta)


def polish(interp: Interpolant, starts, box, radius):
    """Minimise the kernel interpolant locally, from each ``(label, start)``, inside ``box``.

    Returns ``(x, value, label)`` of the best local minimum (L-BFGS-B within
    ``box`` and within ``radius`` of the start).
    """
    from scipy.optimize import minimize

    best = None
    for label, start in starts:
        x0 = np.clip(start, box[:, 0], box[:, 1])
        lo = np.maximum(box[:, 0], x0 - radius)
        hi = np.minimum(box[:, 1], x0 + radius)
        res = minimize(interp, x0, method="L-BFGS-B", bounds=list(zip(lo, hi)),
                       options={"maxiter": 200, "ftol": 1e-14, "gtol": 1e-10})
        val = float(res.fun)
        if best is None or val < best[1]:
            best = (np.asarray(res.x, dtype=float), val, label)
    return best
