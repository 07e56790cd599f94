r"""Choosing the support radius of compactly supported kernels.

Two rules:

* **Sparsity** (the paper's rule, §4.3): a Wendland Gram entry is exactly zero
  when :math:`|x - x'| \ge \sigma`, so the share of zeros among the
  off-diagonal entries is the share of pairwise distances at or above
  :math:`\sigma`. A target share :math:`\tau` is met by taking :math:`\sigma`
  as the :math:`(1 - \tau)`-quantile of the pairwise distances
  (:func:`scale_for_sparsity`); the paper keeps :math:`\tau` below one half.
* **Leave-one-out** error of kernel ridge regression, computed in closed form
  (:func:`kernel_ridge_loo_residuals`), minimised over a list of candidate
  radii (:func:`loo_scale_search`).
"""
from __future__ import annotations

import warnings
from typing import Callable, Sequence

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
from scipy.spatial.distance import pdist

from kncontrol._linalg import NotPositiveDefiniteError, cholesky_with_jitter
from kncontrol._validation import as_batch, check_finite, check_positive

__all__ = [
    "pairwise_distance_quantile",
    "scale_for_sparsity",
    "sparsity",
    "kernel_ridge_loo_residuals",
    "loo_scale_search",
]


def _as_points(X, name: str = "X") -> np.ndarray:
    try:
        arr = np.asarray(X, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be numeric array-like; got {type(X).__name__}") from exc
    return as_batch(arr, name, arr.shape[1] if arr.ndim == 2 else 1)[0]


def _pairwise_distances(X: np.ndarray, max_pairs: int, seed: int) -> np.ndarray:
    """All distances ``i < j``, or ``max_pairs`` random pairs ``i != j``."""
    n = X.shape[0]
    if n * (n - 1) // 2 <= max_pairs:
        return pdist(X)
    i, j = sampled_pairs(n, max_pairs, seed)
    return pair_distances(X[i], X[j])


def sampled_pairs(n: int, max_pairs: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The seeded random pairs ``(i, j)``, ``i != j``, of :func:`pairwise_distance_quantile` above ``max_pairs``."""
    rng = np.random.default_rng(seed)
    i = rng.integers(0, n, size=max_pairs)
    j = rng.integers(0, n - 1, size=max_pairs)
    return i, j + (j >= i)                # uniform over j != i


def pair_distances(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``|a_k - b_k|`` row by row."""
    diff = A - B
    return np.sqrt(np.einsum("ij,ij->i", diff, diff))


def _check_weights(scale_weights, dim: int):
    if scale_weights is None:
        return None
    w = np.asarray(scale_weights, dtype=float)
    if w.ndim == 0:
        w = np.full(dim, float(w))
    if w.shape != (dim,):
        raise ValueError(f"scale_weights must be a scalar or have shape ({dim},); got shape {w.shape}")
    if not np.all(np.isfinite(w)) or np.any(w <= 0):
        raise ValueError(f"scale_weights must be finite and > 0; got {w.tolist()}")
    return w


def pairwise_distance_quantile(X, q: float, scale_weights=None, max_pairs: int = 200_000,
                               seed: int = 0) -> float:
    r"""The ``q``-quantile of the pairwise distances :math:`|(x_i - x_j)/w|`, ``i != j``.

    Parameters
    ----------
    X : array_like, shape (n, dim)
        Points (``n >= 2``); shape ``(n,)`` is read as ``n`` scalars.
    q : float
        Quantile level in ``[0, 1]`` (``numpy.quantile``, linear interpolation).
    scale_weights : float or array_like, shape (dim,) or None, default=None
        Relative per-coordinate length scales ``w``: coordinate ``c`` is divided
        by ``w[c]``. The result :math:`s` then makes ``RadialKernel(scale=s * w)``
        cut off at this quantile.
    max_pairs : int, default=200000
        Above ``n (n - 1) / 2 > max_pairs`` pairs, ``max_pairs`` random pairs are
        used instead of all of them.
    seed : int, default=0
        Seed of the pair subsample (the result is deterministic).

    Examples
    --------
    >>> pairwise_distance_quantile([0.0, 1.0, 3.0], 0.5)     # distances 1, 2, 3
    2.0
    >>> pairwise_distance_quantile([[0.0, 0.0], [2.0, 0.0]], 1.0, scale_weights=[2.0, 1.0])
    1.0
    """
    X = _as_points(X)
    if X.shape[0] < 2:
        raise ValueError(f"X must have at least 2 points; got shape {X.shape}")
    try:
        q = float(q)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"q must be a number in [0, 1]; got {q!r}") from exc
    if not 0.0 <= q <= 1.0:
        raise ValueError(f"q must be in [0, 1]; got {q!r}")
    max_pairs = int(check_positive(max_pairs, "max_pairs", integer=True))
    w = _check_weights(scale_weights, X.shape[1])
    if w is not None:
        X = X / w
    return float(np.quantile(_pairwise_distances(X, max_pairs, seed), q))


def scale_for_sparsity(X, target: float = 0.5, *, per_dimension: bool = False,
                       max_pairs: int = 200_000, seed: int = 0):
    r"""Support radius giving a target share of exact zeros off the Gram diagonal.

    Wendland Gram entries vanish exactly when :math:`|x - x'| \ge \sigma`, so
    :math:`\sigma` is the ``(1 - target)``-quantile of the pairwise distances
    (exact for ``n (n - 1) / 2 <= max_pairs`` points, else estimated from a
    seeded subsample of pairs).

    Parameters
    ----------
    X : array_like, shape (n, dim)
        The points the Gram matrix will be built on.
    target : float, default=0.5
        Share of zeros among the off-diagonal entries, in ``(0, 1)``.
        The paper keeps it below 0.5.
    per_dimension : bool, default=False
        If True, each coordinate is first divided by its range
        ``max - min`` over ``X`` (a constant coordinate by 1), and the result is
        the per-coordinate radius ``sigma * range`` (an array of length ``dim``)
        for an anisotropic kernel.
    max_pairs : int, default=200000
        As in :func:`pairwise_distance_quantile`.
    seed : int, default=0
        As in :func:`pairwise_distance_quantile`.

    Returns
    -------
    float, or ndarray of shape (dim,) when ``per_dimension`` is True

    Examples
    --------
    >>> from kncontrol.kernels import RadialKernel
    >>> X = np.random.default_rng(0).uniform(-1, 1, size=(200, 2))
    >>> s = scale_for_sparsity(X, target=0.3)
    >>> round(sparsity(RadialKernel(dim=2, k=1, scale=s).gram(X), off_diagonal=True), 2)
    0.3
    """
    X = _as_points(X)
    try:
        target = float(target)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"target must be a number in (0, 1); got {target!r}") from exc
    if not 0.0 < target < 1.0:
        raise ValueError(f"target (share of zero entries) must be in (0, 1); got {target!r}")
    if not per_dimension:
        sigma = pairwise_distance_quantile(X, 1.0 - target, max_pairs=max_pairs, seed=seed)
        if sigma <= 0:
            raise ValueError("the points coincide too often: the distance quantile is 0; "
                             "lower target or remove duplicate points")
        return sigma
    ranges = np.ptp(X, axis=0)
    ranges = np.where(ranges > 0, ranges, 1.0)
    sigma = pairwise_distance_quantile(X, 1.0 - target, scale_weights=ranges, max_pairs=max_pairs,
                                       seed=seed)
    if sigma <= 0:
        raise ValueError("the points coincide too often: the distance quantile is 0; "
                         "lower target or remove duplicate points")
    return sigma * ranges


def sparsity(G, *, off_diagonal: bool = False) -> float:
    """Share of exact zeros in a (dense or scipy sparse) matrix.

    Parameters
    ----------
    G : ndarray or scipy.sparse matrix, shape (n, m)
        The matrix.
    off_diagonal : bool, default=False
        Count only the entries ``i != j`` (a Gram matrix of a radial kernel has
        a nonzero diagonal).

    Examples
    --------
    >>> sparsity(np.array([[1.0, 0.0], [0.0, 1.0]]))
    0.5
    >>> sparsity(np.array([[1.0, 0.0], [0.0, 1.0]]), off_diagonal=True)
    1.0
    """
    if sp.issparse(G):
        shape = G.shape
        coo = sp.coo_matrix(G)
        nonzero = coo.data != 0
        n_nonzero = int(np.count_nonzero(nonzero))
        n_diag_nonzero = int(np.count_nonzero(nonzero & (coo.row == coo.col)))
    else:
        A = np.asarray(G)
        if A.ndim != 2:
            raise ValueError(f"G must be a 2-D matrix; got shape {A.shape}")
        shape = A.shape
        n_nonzero = int(np.count_nonzero(A))
        n_diag_nonzero = int(np.count_nonzero(np.diagonal(A)))
    size = shape[0] * shape[1]
    if off_diagonal:
        size -= min(shape)
        n_nonzero -= n_diag_nonzero
    if size == 0:
        raise ValueError(f"G has no entries to count; got shape {shape}")
    return (size - n_nonzero) / size


def _factor(A: np.ndarray, name: str = "G + ridge I"):
    """Cholesky factor of a symmetric matrix, adding jitter if it is not numerically PD."""
    try:
        factor, jitter = cholesky_with_jitter(A, range(-12, -3), what=name)
    except NotPositiveDefiniteError as exc:
        raise NotPositiveDefiniteError(f"{exc}; check that G is a Gram matrix") from None
    if jitter > 0:
        warnings.warn(f"{name} is not numerically positive definite; added jitter {jitter:.3g} "
                      "to the diagonal", RuntimeWarning, stacklevel=3)
    return factor


def kernel_ridge_loo_residuals(G, Y, ridge: float) -> np.ndarray:
    r"""Leave-one-out residuals of kernel ridge regression, in closed form.

    With :math:`A = G + \lambda I` and :math:`\alpha = A^{-1} Y`, the residual
    of the fit without point ``i``, evaluated at point ``i``, is
    :math:`y_i - f_{-i}(x_i) = \alpha_i / (A^{-1})_{ii}`, where :math:`f_{-i}`
    solves the same ridge problem on the other ``n - 1`` points.

    Parameters
    ----------
    G : ndarray or scipy sparse, shape (n, n)
        Symmetric positive semi-definite Gram matrix.
    Y : array_like, shape (n, p) or (n,)
        Targets.
    ridge : float
        :math:`\lambda \ge 0`, added to the diagonal (the toolbox's operators
        use ``m * beta``). With ``ridge = 0``, ``G`` must be positive definite.

    Returns
    -------
    ndarray, shape (n, p), or (n,) for 1-D ``Y``

    Notes
    -----
    ``A`` is factored by Cholesky; if that fails a small jitter is added to the
    diagonal with a ``RuntimeWarning``. Cost: one factorisation and one
    triangular inverse, :math:`O(n^3)`.

    Examples
    --------
    >>> G = np.array([[2.0, 1.0], [1.0, 2.0]])
    >>> kernel_ridge_loo_residuals(G, np.array([1.0, 3.0]), ridge=1.0).round(6).tolist()
    [0.0, 2.666667]
    """
    A = G.toarray() if sp.issparse(G) else np.array(G, dtype=float)
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"G must be a square matrix; got shape {A.shape}")
    check_finite(A, "G")
    n = A.shape[0]
    if not np.allclose(A, A.T, rtol=1e-10, atol=1e-12 * max(1.0, float(np.max(np.abs(A), initial=0)))):
        raise ValueError("G must be symmetric")
    try:
        Yarr = np.asarray(Y, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"Y must be numeric array-like; got {type(Y).__name__}") from exc
    if Yarr.ndim not in (1, 2):
        raise ValueError(f"Y must have shape (n, p) or (n,); got shape {Yarr.shape}")
    single = Yarr.ndim == 1
    Ya = check_finite(Yarr[:, None] if single else Yarr, "Y")
    if Ya.shape[0] != n:
        raise ValueError(f"Y must have one row per row of G; G has shape {A.shape}, Y has shape {Yarr.shape}")
    ridge = check_positive(ridge, "ridge", strict=False)
    A[np.diag_indices(n)] += ridge
    L, lower = _factor(A)
    alpha = sla.cho_solve((L, lower), Ya, check_finite=False)
    Linv = sla.solve_triangular(np.tril(L), np.eye(n), lower=True, check_finite=False)
    diag_inv = np.einsum("ij,ij->j", Linv, Linv)          # (A^-1)_ii = |L^-1 e_i|^2
    res = alpha / diag_inv[:, None]
    return res[:, 0] if single else res


def loo_scale_search(make_gram: Callable[[float], np.ndarray], Y, ridge: float,
                     candidates: Sequence[float]):
    """Pick the support radius with the smallest leave-one-out RMSE.

    For every candidate ``s`` the Gram matrix ``make_gram(s)`` is built and
    the closed-form leave-one-out residuals of kernel ridge regression
    (:func:`kernel_ridge_loo_residuals`) are scored by their root mean square
    over all points and outputs. A candidate whose Gram matrix cannot be
    factored scores ``inf``.

    Parameters
    ----------
    make_gram : callable
        ``make_gram(scale) -> G`` with ``G`` of shape ``(n, n)``.
    Y : array_like, shape (n, p) or (n,)
        Targets.
    ridge : float
        Ridge added to the diagonal, as in :func:`kernel_ridge_loo_residuals`.
    candidates : sequence of float
        Positive radii to try.

    Returns
    -------
    best_scale : float
        The candidate with the smallest score (the first one on ties).
    scores : ndarray, shape (len(candidates),)
        Leave-one-out RMSE per candidate, in the given order.

    Examples
    --------
    >>> from kncontrol.kernels import RadialKernel
    >>> X = np.linspace(-1, 1, 40)
    >>> Y = np.sin(3 * X)
    >>> best, scores = loo_scale_search(
    ...     lambda s: RadialKernel(dim=1, k=2, scale=s).gram(X), Y, 1e-6, [0.05, 0.5, 2.0, 8.0])
    >>> best, scores.round(4).tolist()      # too narrow interpolates nothing, too wide is stiff
    (2.0, [0.7145, 0.0047, 0.0006, 0.0023])
    """
    if not callable(make_gram):
        raise TypeError(f"make_gram must be callable scale -> G; got {type(make_gram).__name__}")
    cands = np.asarray(candidates, dtype=float).ravel()
    if cands.size == 0:
        raise ValueError("candidates must contain at least one scale")
    if not np.all(np.isfinite(cands)) or np.any(cands <= 0):
        raise ValueError(f"candidates must be finite and > 0; got {cands.tolist()}")
    scores = np.empty(cands.size)
    for idx, scale in enumerate(cands):
        G = make_gram(float(scale))
        try:
            res = kernel_ridge_loo_residuals(G, Y, ridge)
        except np.linalg.LinAlgError:
            scores[idx] = np.inf
            continue
        scores[idx] = float(np.sqrt(np.mean(np.square(res))))
    best = int(np.argmin(scores))
    return float(cands[best]), scores
