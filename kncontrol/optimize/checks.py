"""The checks on the parabola centre ``z`` of eq. (rudi.2): in the box, and in the basin of the best sample.

Used by :func:`~kncontrol.optimize.kernel_sos_minimize` after every ``nu > 0``
solve (``basin_ok``, ``z_in_bounds``); the tolerances are shares of the value
range (normalised units).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["BASIN_TOL", "GAP_TOL", "Z_TOL", "descend", "in_box", "nu_check"]

#: nu check: the parabola's vertex value may lie at most this share of the value
#: range below the nu = 0 bound (between what a compliant nu and twice the curvature
#: bound gave on the test functions: docs/concepts/kernel-sos.md).
GAP_TOL = 0.01
#: nu check: end of the nearest-neighbour descent from z may exceed the best
#: sample value by this share of the value range and still count as its basin.
BASIN_TOL = 1e-3
#: z_not_worse check: the kernel interpolant at z may exceed the best sample
#: value by this share of the value range.
Z_TOL = 1e-3


def descend(X: np.ndarray, f: np.ndarray, start: np.ndarray, tree: cKDTree, k: int) -> int:
    """Steepest descent on the k-nearest-neighbour graph, from the sample nearest ``start``; its end's index.

    Examples
    --------
    >>> X = np.arange(6.0)[:, None]
    >>> descend(X, np.array([0.0, 1.0, 2.0, 1.5, 3.0, 4.0]), np.array([5.0]), cKDTree(X), k=1)
    3
    """
    _, i = tree.query(start)
    i = int(i)
    _, nbrs = tree.query(X, k=min(k + 1, X.shape[0]))
    for _ in range(X.shape[0]):
        j = int(nbrs[i][np.argmin(f[nbrs[i]])])
        if f[j] >= f[i]:
            return i
        i = j
    return i  # pragma: no cover


def in_box(z: np.ndarray, box: np.ndarray) -> bool:
    """``z`` inside ``box`` (closed; rounding slack ``1e-12`` of the width)."""
    slack = 1e-12 * (box[:, 1] - box[:, 0])
    return bool(np.all(z >= box[:, 0] - slack) and np.all(z <= box[:, 1] + slack))


def nu_check(X, f_s, z, m_s, c0_s, box, tree) -> tuple[bool, str]:
    """Checks that the parabola centre ``z`` is in the basin of the best sample; ``(passed, reason)``.

    Three tests, in normalised value units: ``z`` in ``box``; the parabola's
    vertex value ``m_s`` not more than :data:`GAP_TOL` below the ``nu = 0`` bound
    ``c0_s`` (both estimate ``min J``; a too-large ``nu`` pushes the parabola
    down); and steepest descent on the nearest-neighbour graph of the samples
    (``max(2 dim + 2, 8)`` neighbours, ``tree`` a k-d tree of ``X``), started at
    the sample nearest ``z``, ending at a sample within :data:`BASIN_TOL` of the
    best value.
    """
    d = X.shape[1]
    if not in_box(z, box):
        return False, f"the parabola centre z = {np.round(z, 6).tolist()} lies outside bounds"
    gap = float(c0_s - m_s)
    if gap > GAP_TOL:
        return False, (f"the parabola vertex lies {gap:.3g} of the value range below the nu = 0 "
                       f"bound (more than {GAP_TOL:g}), so the parabola does not touch the data")
    b = int(np.argmin(f_s))
    end = descend(X, f_s, z, tree, k=max(2 * d + 2, 8))
    if f_s[end] - f_s[b] > BASIN_TOL:
        return False, (f"z = {np.round(z, 6).tolist()} lies in the basin of the local minimum at sample "
                       f"{end} ({np.round(X[end], 6).tolist()}), not in that of the best sample {b}")
    return True, "z is in the basin of the best sample"
