"""Input handling of :func:`~kncontrol.optimize.kernel_sos_minimize`: points, values, outlier fence, kernel.

Every error names the argument, what was expected and what came in.
"""
from __future__ import annotations

from typing import Callable

import numpy as np
from scipy.spatial import cKDTree

from kncontrol._validation import as_array, as_batch, check_finite

__all__ = ["as_points", "as_values", "check_duplicates", "gram", "kernel_function", "kernel_matrix",
           "outlier_fence"]


def as_points(points, name: str) -> np.ndarray:
    """``points`` as a finite ``(n, dim)`` float array (shape ``(n,)`` is read as ``dim = 1``)."""
    # as_array: complex (an imaginary part a float cast would drop) and strings are refused, naming name
    arr = as_array(points, name, "a real numeric array of shape (n, dim)")
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2 or arr.shape[1] == 0:
        raise ValueError(f"{name} must have shape (n, dim) or (n,); got shape {arr.shape}")
    return as_batch(arr, name, arr.shape[1])[0]


def as_values(values, n: int, finite: bool = True) -> np.ndarray:
    """``values`` as a float array of shape ``(n,)`` (``(n, 1)`` accepted); finite unless ``finite=False``."""
    arr = as_array(values, "values", "a real numeric array of shape (n,)")
    if arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.ndim != 1:
        raise ValueError(f"values must have shape (n,) or (n, 1); got shape {arr.shape}")
    if arr.shape[0] != n:
        raise ValueError(f"values must have one entry per row of points: expected {n} entries, "
                         f"got {arr.shape[0]}")
    return check_finite(arr, "values") if finite else arr


def outlier_fence(f: np.ndarray, k: float | None):
    """Upper outlier fence ``Q3 + k * IQR`` of ``f`` and the mask of the values above it.

    Returns ``(level, spread, rule, above)``. The spread is the interquartile
    range; if it is 0 (a plateau holding half the values), the 10-90% range,
    with the fence ``Q90 + k * spread``; if that is 0 too, there is no fence.
    Only the upper tail is cut: a low value is a candidate minimum.

    Examples
    --------
    >>> level, spread, rule, above = outlier_fence(np.array([0.0, 1.0, 2.0, 3.0, 100.0]), 10.0)
    >>> level, spread, rule, np.flatnonzero(above).tolist()      # Q3 = 3, IQR = 2: 3 + 10 * 2
    (23.0, 2.0, 'IQR', [4])
    """
    q10, q25, q75, q90 = np.quantile(f, [0.10, 0.25, 0.75, 0.90])
    if q75 > q25:
        spread, rule, top = float(q75 - q25), "IQR", float(q75)
    elif q90 > q10:
        spread, rule, top = float(q90 - q10), "10-90% range", float(q90)
    else:
        spread, rule, top = 0.0, "none (one value from the 10% to the 90% quantile)", np.inf
    if k is None or not np.isfinite(top):
        return np.inf, spread, rule if k is not None else "fence disabled", np.zeros(f.size, bool)
    level = top + k * spread
    return float(level), spread, rule, f > level


def check_duplicates(X: np.ndarray) -> None:
    """Refuse rows closer than ``1e-9`` of the diameter (they would make ``K`` singular), naming the first pair."""
    diam = float(np.linalg.norm(np.ptp(X, axis=0)))
    pairs = cKDTree(X).query_pairs(1e-9 * diam if diam > 0 else 0.0, output_type="ndarray")
    if pairs.size:
        i, j = (int(v) for v in pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))][0])
        raise ValueError(
            f"points has {pairs.shape[0]} pair(s) of duplicate rows (closer than 1e-9 x the "
            f"diameter {diam:.3g}); first: rows {i} and {j} = {X[i].tolist()}. The kernel matrix "
            "would be singular: remove duplicates or merge them (e.g. average their values)")


def kernel_function(kernel) -> Callable:
    """``kernel.gram`` for a kernel object, the callable itself for a function ``k(X, Y)``."""
    gram_method = getattr(kernel, "gram", None)
    if callable(gram_method):
        return gram_method
    if callable(kernel):
        return kernel
    raise TypeError("kernel must be None, an object with a gram(X, Y) method, or a callable "
                    f"k(X, Y) -> (n_X, n_Y) array; got {type(kernel).__name__}")


def gram(fn: Callable, X: np.ndarray, Y: np.ndarray | None = None) -> np.ndarray:
    """``fn(X, Y)`` (``Y = X`` by default) as a dense float array of shape ``(n_X, n_Y)``."""
    Y_ = X if Y is None else Y
    G = fn(X, Y_)
    if hasattr(G, "toarray"):
        G = G.toarray()
    try:
        G = np.array(G, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"kernel must return a numeric array; got {type(G).__name__}") from exc
    if G.shape != (X.shape[0], Y_.shape[0]):
        raise ValueError(f"kernel(X, Y) must return shape ({X.shape[0]}, {Y_.shape[0]}); "
                         f"got shape {G.shape}")
    return G


def kernel_matrix(fn: Callable, X: np.ndarray) -> np.ndarray:
    """The kernel matrix ``K = fn(X, X)``, checked finite, symmetric (to 1e-8) with a positive diagonal, symmetrised."""
    K = gram(fn, X)
    if not np.all(np.isfinite(K)):
        raise ValueError("kernel matrix K = kernel(points, points) must be finite; it has "
                         f"{int(np.size(K) - np.count_nonzero(np.isfinite(K)))} NaN or inf entries")
    scale = float(np.max(np.abs(K)))
    asym = float(np.max(np.abs(K - K.T)))
    if asym > 1e-8 * max(scale, np.finfo(float).tiny):
        raise ValueError(f"kernel matrix K = kernel(points, points) must be symmetric; "
                         f"max |K - K^T| = {asym:.3g} (max |K| = {scale:.3g})")
    if np.any(np.diag(K) <= 0):
        i = int(np.argmin(np.diag(K)))
        raise ValueError(f"kernel matrix must have a positive diagonal; K[{i}, {i}] = {K[i, i]!r}")
    return 0.5 * (K + K.T)
