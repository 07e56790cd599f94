"""Automatic parameters of :func:`~kncontrol.optimize.kernel_sos_minimize`: the kernel scale and ``nu``.

:func:`default_kernel_scale` (the paper's sparsity rule, with a neighbour
floor), :func:`loo_kernel_scale` (``kernel_scale="loo"``) and
:func:`estimate_nu` (a safe fraction of the secant curvature of the samples).
"""
from __future__ import annotations

import warnings

import numpy as np
from scipy.spatial import cKDTree

from kncontrol._validation import check_positive
from kncontrol.optimize.inputs import as_points, as_values

__all__ = ["LOO_MULTIPLES", "NU_FRACTION", "NU_RADIUS_FACTOR", "SCALE_QUANTILE", "default_kernel_scale",
           "estimate_nu", "loo_kernel_scale", "secant_curvature"]

#: Safety fraction of the secant curvature estimate used as the automatic ``nu``.
NU_FRACTION = 0.5
#: Samples closer than this many mean nearest-neighbour distances to the best
#: sample are left out of the secant estimate (they measure sampling error,
#: not curvature).
NU_RADIUS_FACTOR = 3.0
#: Default kernel scale: quantile of the pairwise distances (the paper's rule:
#: half of the Gram entries are exact zeros; see :func:`default_kernel_scale`).
SCALE_QUANTILE = 0.5
#: ``kernel_scale="loo"``: candidate multiples of the median pairwise distance.
LOO_MULTIPLES = (0.5, 0.7, 1.0, 1.4, 2.0, 2.8, 4.0)


def _mean_nn_distance(X: np.ndarray) -> float:
    dist, _ = cKDTree(X).query(X, k=2)
    return float(np.mean(dist[:, 1]))


def default_kernel_scale(points, quantile: float = SCALE_QUANTILE,
                         min_neighbours: int | None = None) -> float:
    r"""Support radius of the default Wendland kernel, from the sample geometry.

    :math:`\sigma` is the ``quantile`` of the pairwise distances of the
    points (:func:`kncontrol.kernels.scales.pairwise_distance_quantile`), raised if
    needed so that every point's support holds at least ``min_neighbours``
    other points (default ``10 dim``): :math:`\sigma \ge \max_j
    d_{(N)}(u_j)`, the largest distance to the ``N``-th nearest neighbour.

    The default ``quantile = 0.5`` is the paper's rule (§4.3): half of the
    off-diagonal Gram entries are exact zeros, so a sample's support holds
    about half of the others. Why so wide: the certificate
    :math:`J - c = \langle \varphi, A \varphi \rangle` couples only samples
    within a support radius, and on multimodal test functions in 1–3
    dimensions (tests/test_kernel_sos.py) the parabola centre and the
    polished minimiser get steadily more accurate as the support grows from
    a few nearest-neighbour distances to this width, while the Newton
    iteration count does not grow (figures: ``docs/concepts/kernel-sos.md``). Wider supports make ``K`` more
    ill-conditioned; ``linalg="auto"`` then switches to pivoted-Cholesky
    features.

    Parameters
    ----------
    points : array_like, shape (n, dim)
        The sample points.
    quantile : float, default=0.5
        Quantile level in ``(0, 1]``.
    min_neighbours : int or None, default=None
        Minimum neighbour count per support (capped at ``n - 1``).

    Returns
    -------
    float

    Examples
    --------
    >>> x = np.linspace(0.0, 1.0, 101)[:, None]
    >>> round(default_kernel_scale(x), 3)     # median distance on [0, 1]: 1 - 1/sqrt(2) = 0.293
    0.3
    """
    from kncontrol.kernels.scales import pairwise_distance_quantile

    X = as_points(points, "points")
    n, d = X.shape
    if n < 2:
        raise ValueError(f"points must have at least 2 rows; got {n}")
    quantile = check_positive(quantile, "quantile")
    if quantile > 1:
        raise ValueError(f"quantile must be in (0, 1]; got {quantile!r}")
    if min_neighbours is None:
        min_neighbours = 10 * d
    min_neighbours = int(check_positive(min_neighbours, "min_neighbours", integer=True))
    sigma = pairwise_distance_quantile(X, quantile)
    k = min(min_neighbours, n - 1)
    dist, _ = cKDTree(X).query(X, k=k + 1)
    # Strictly beyond the N-th neighbour, so that it is inside the open support.
    sigma = max(sigma, float(np.max(dist[:, k])) * (1 + 1e-9))
    if sigma <= 0:
        raise ValueError("points has duplicate rows: the distance quantile is 0")
    return float(sigma)


def estimate_nu(points, values, fraction: float = NU_FRACTION, radius: float | None = None) -> float:
    r"""Automatic parabola curvature: a safe fraction of the secant curvature.

    Eq. (rudi.2) needs :math:`J(u) - J^\star \ge \tfrac{\nu}{2} |u - u^\star|^2`
    on the whole domain, i.e. :math:`\nu \le \inf_u 2 (J(u) - J^\star) / |u - u^\star|^2`.
    This is estimated from the samples with the best sample
    :math:`(u_b, f_b)` in place of :math:`(u^\star, J^\star)`:

    .. math::

        \hat\nu = \min_{j:\ |u_j - u_b| \ge \rho} \frac{2 (f_j - f_b)}{|u_j - u_b|^2},
        \qquad \nu = \text{fraction} \cdot \hat\nu .

    It covers both the local curvature (samples at distance about
    :math:`\rho` around :math:`u_b`) and other basins (far samples with
    values close to :math:`f_b`). Samples closer than
    :math:`\rho = 3 \bar h` (``NU_RADIUS_FACTOR`` mean nearest-neighbour
    distances) are skipped: there :math:`u_b \ne u^\star` dominates the ratio
    (for a quadratic bowl the ratio at distance :math:`D` is at least
    :math:`\kappa (1 - 2 h / D)`). Using :math:`f_b \ge J^\star` makes the
    ratio conservative. If every sample is within :math:`\rho`, all are used.

    Parameters
    ----------
    points : array_like, shape (n, dim)
        The sample points.
    values : array_like, shape (n,)
        The sampled values.
    fraction : float, default=0.5
        Safety fraction in ``(0, 1]``; default ``NU_FRACTION = 0.5``.
    radius : float or None, default=None
        :math:`\rho`; default ``NU_RADIUS_FACTOR`` times the mean nearest-neighbour distance.

    Returns
    -------
    float
        ``nu`` in the units of ``values`` per squared unit of ``points``
        (0 if another sample ties the best value far away: no unique minimiser).

    Examples
    --------
    >>> u = np.linspace(-1.0, 1.0, 41)[:, None]
    >>> round(estimate_nu(u, 2.0 * u[:, 0] ** 2), 6)    # J = (4/2) u^2: curvature 4
    2.0
    """
    X = as_points(points, "points")
    f = as_values(values, X.shape[0])
    fraction = check_positive(fraction, "fraction")
    if fraction > 1:
        raise ValueError(f"fraction must be in (0, 1]; got {fraction!r}")
    return fraction * secant_curvature(X, f, radius)


def secant_curvature(X: np.ndarray, f: np.ndarray, radius: float | None) -> float:
    """The secant curvature estimate of :func:`estimate_nu` (``fraction = 1``) on validated arrays."""
    b = int(np.argmin(f))
    dist = np.linalg.norm(X - X[b], axis=1)
    rho = NU_RADIUS_FACTOR * _mean_nn_distance(X) if radius is None else check_positive(radius, "radius")
    far = dist >= rho
    if not np.any(far):
        far = dist > 0
    ratio = 2.0 * (f[far] - f[b]) / dist[far] ** 2
    return float(max(np.min(ratio), 0.0))


def loo_kernel_scale(X: np.ndarray, f_s: np.ndarray) -> float:
    """Support radius by leave-one-out over :data:`LOO_MULTIPLES` of the median distance (capped at the diameter)."""
    from scipy.spatial.distance import pdist

    from kncontrol.kernels.radial import RadialKernel
    from kncontrol.kernels.scales import loo_scale_search

    median = default_kernel_scale(X)
    diam = float(np.max(pdist(X)))
    cands = [m * median for m in LOO_MULTIPLES if m * median <= diam * (1 + 1e-12)] or [median]
    kern = RadialKernel(dim=X.shape[1], k=2, scale=1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)       # jitter notices of wide supports
        best, _ = loo_scale_search(lambda s: kern.with_scale(s).gram(X), f_s, 1e-8, cands)
    return float(best)
