"""Points in a box: the design of the samplers (uniform, Sobol, Halton, grid), whole or chunk by chunk."""
from __future__ import annotations

import warnings
from typing import Iterator

import numpy as np

from kncontrol._validation import as_box, check_positive, check_seed

__all__ = ["METHODS", "sample_box", "box_chunks"]

METHODS = ("uniform", "sobol", "halton", "grid")


def sample_box(box: np.ndarray, n: int, method: str = "uniform", seed: int | None = 0) -> np.ndarray:
    """``n`` points in a box (``(d, 2)`` array), by ``method``: uniform, sobol, halton or grid.

    Parameters
    ----------
    box : ndarray
        The box, one ``(low, high)`` row per coordinate.
    n : int
        Number of points.
    method : {"uniform", "sobol", "halton", "grid"}, default="uniform"
        How the points are drawn.
    seed : int or None, default=0
        Seed of the draw.

    Examples
    --------
    >>> pts = sample_box(np.array([[0.0, 1.0], [-2.0, 2.0]]), 4, method="grid")
    >>> pts.tolist()
    [[0.0, -2.0], [0.0, 2.0], [1.0, -2.0], [1.0, 2.0]]
    """
    box = as_box(box, "box")
    check_positive(n, "n", integer=True)
    seed = check_seed(seed)
    d = box.shape[0]
    if method == "uniform":
        u = np.random.default_rng(seed).random((n, d))
    elif method in ("sobol", "halton"):
        from scipy.stats import qmc

        eng = qmc.Sobol(d, scramble=True, seed=seed) if method == "sobol" else qmc.Halton(d, scramble=True, seed=seed)
        with warnings.catch_warnings():  # Sobol balance warning for n not a power of 2
            warnings.simplefilter("ignore", UserWarning)
            u = eng.random(n)
    elif method == "grid":
        per = int(round(n ** (1.0 / d)))
        if per ** d != n or per < 2:
            raise ValueError(
                f"method='grid' needs n to be a perfect {d}-th power of an integer >= 2 "
                f"(the grid has the same count per dimension); got n={n}, nearest {max(per, 2) ** d}")
        axes = [np.linspace(0.0, 1.0, per)] * d
        u = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, d)
    else:
        raise ValueError(f"method must be one of {METHODS}; got {method!r}")
    return box[:, 0] + u * (box[:, 1] - box[:, 0])


def box_chunks(box: np.ndarray, n: int, method: str, seed, chunk: int) -> Iterator[np.ndarray]:
    """:func:`sample_box`'s points ``chunk`` rows at a time: the same stream, drawn in pieces."""
    box = as_box(box, "box")
    seed = check_seed(seed)
    d = box.shape[0]
    if method == "uniform":
        rng = np.random.default_rng(seed)
        draw = lambda k: rng.random((k, d))  # noqa: E731
    elif method in ("sobol", "halton"):
        from scipy.stats import qmc

        eng = qmc.Sobol(d, scramble=True, seed=seed) if method == "sobol" else qmc.Halton(d, scramble=True, seed=seed)

        def draw(k):
            with warnings.catch_warnings():  # Sobol balance warning for n not a power of 2
                warnings.simplefilter("ignore", UserWarning)
                return eng.random(k)
    elif method == "grid":
        per = int(round(n ** (1.0 / d)))
        if per ** d != n or per < 2:
            sample_box(box, n, method, seed)                      # its error message
        axis = np.linspace(0.0, 1.0, per)
        done = [0]

        def draw(k):
            idx = np.unravel_index(np.arange(done[0], done[0] + k), (per,) * d)
            done[0] += k
            return np.stack([axis[i] for i in idx], axis=-1)
    else:
        raise ValueError(f"method must be one of {METHODS}; got {method!r}")
    for s in range(0, n, chunk):
        yield box[:, 0] + draw(min(chunk, n - s)) * (box[:, 1] - box[:, 0])
