"""Input checking shared by every public entry point.

Every error raised here subclasses a built-in (``ValueError`` or ``TypeError``)
and names the argument, what was expected and what came in, so that a user
never has to read a CasADi traceback to find out what was wrong.
"""
from __future__ import annotations

import warnings
from typing import Iterable, Sequence

import numpy as np

__all__ = [
    "KNControlError",
    "NotFittedError",
    "SolverError",
    "StateOutOfBoundsWarning",
    "as_box",
    "as_batch",
    "check_finite",
    "check_in_box",
    "check_no_kwargs",
    "check_positive",
]


class KNControlError(Exception):
    """Base class of the toolbox's own exceptions."""


class NotFittedError(KNControlError, ValueError, AttributeError):
    """An estimator was used before ``fit``."""


class SolverError(KNControlError, RuntimeError):
    """A numerical solver failed in a way the caller must handle."""


class StateOutOfBoundsWarning(UserWarning):
    """A state lies outside the declared state box."""


def as_box(bounds, name: str, dim: int | None = None) -> np.ndarray:
    """Return a box as a ``(dim, 2)`` float array of ``(low, high)`` rows.

    Accepts a sequence of ``(low, high)`` pairs, or a single pair for a
    one-dimensional box. Empty, inverted, NaN or infinite boxes are rejected.
    """
    try:
        arr = np.asarray(bounds, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be a sequence of (low, high) pairs; got {bounds!r}") from exc
    if arr.ndim == 1 and arr.shape == (2,):
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] == 0:
        raise ValueError(
            f"{name} must have shape (n, 2) with one (low, high) pair per dimension; "
            f"got shape {arr.shape}"
        )
    if dim is not None and arr.shape[0] != dim:
        raise ValueError(f"{name} must have {dim} (low, high) pairs; got {arr.shape[0]}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite; got {arr.tolist()}")
    bad = np.nonzero(arr[:, 0] >= arr[:, 1])[0]
    if bad.size:
        i = int(bad[0])
        raise ValueError(
            f"{name} is empty or inverted in dimension {i}: expected low < high, "
            f"got ({arr[i, 0]}, {arr[i, 1]})"
        )
    return arr


def check_finite(arr: np.ndarray, name: str) -> np.ndarray:
    """Raise ``ValueError`` naming ``name`` if ``arr`` has NaN or inf."""
    if not np.all(np.isfinite(arr)):
        n_bad = int(np.size(arr) - np.count_nonzero(np.isfinite(arr)))
        raise ValueError(f"{name} must be finite; it contains {n_bad} NaN or inf entries")
    return arr


def as_batch(values, name: str, width: int, *, allow_1d_as: str = "auto") -> tuple[np.ndarray, bool]:
    """Coerce ``values`` to a finite ``(n, width)`` float array.

    Returns ``(array, was_single)``; ``was_single`` is True when a single
    point (shape ``(width,)`` or a scalar for ``width == 1``) came in, so that
    callers can return a result of matching rank.

    A 1-D array of length ``n != width`` is read as ``n`` points when
    ``width == 1`` (shape ``(n,)``). ``allow_1d_as="point"`` forces a 1-D array
    to be one point.
    """
    try:
        arr = np.asarray(values, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be numeric array-like; got {type(values).__name__}") from exc
    single = False
    if arr.ndim == 0:
        if width != 1:
            raise ValueError(f"{name} must have shape (n, {width}) or ({width},); got a scalar")
        arr, single = arr.reshape(1, 1), True
    elif arr.ndim == 1:
        if arr.shape[0] == width and (allow_1d_as == "point" or width != 1):
            arr, single = arr[None, :], True
        elif width == 1:
            arr = arr[:, None]
        else:
            raise ValueError(
                f"{name} must have shape (n, {width}) or ({width},); got shape {arr.shape}"
            )
    elif arr.ndim == 2:
        if arr.shape[1] != width:
            raise ValueError(
                f"{name} has the wrong number of columns; expected {width} instead of "
                f"{arr.shape[1]} (shape {arr.shape})"
            )
    else:
        raise ValueError(f"{name} must be 1-D or 2-D; got {arr.ndim}-D shape {arr.shape}")
    check_finite(arr, name)
    return arr, single


def check_in_box(arr: np.ndarray, box: np.ndarray, name: str, on_violation: str = "error",
                 tol: float = 1e-12) -> None:
    """Check that every row of ``arr`` lies in ``box`` (``(dim, 2)``).

    ``on_violation`` is ``"error"`` (``ValueError``), ``"warn"``
    (:class:`StateOutOfBoundsWarning`) or ``"ignore"``.
    """
    if on_violation == "ignore":
        return
    if on_violation not in ("error", "warn"):
        raise ValueError(f"on_violation must be 'error', 'warn' or 'ignore'; got {on_violation!r}")
    low, high = box[:, 0] - tol, box[:, 1] + tol
    outside = np.any((arr < low) | (arr > high), axis=1)
    if np.any(outside):
        i = int(np.nonzero(outside)[0][0])
        msg = (
            f"{name} has {int(outside.sum())} of {arr.shape[0]} rows outside the box "
            f"{box.tolist()}; first offending row {i}: {arr[i].tolist()}"
        )
        if on_violation == "error":
            raise ValueError(msg)
        warnings.warn(msg, StateOutOfBoundsWarning, stacklevel=3)


def check_no_kwargs(kwargs: dict, where: str, allowed: Iterable[str] = ()) -> None:
    """Raise ``TypeError`` for unknown keyword arguments, naming them."""
    unknown = sorted(set(kwargs) - set(allowed))
    if unknown:
        raise TypeError(
            f"{where} got unexpected keyword argument(s) {unknown}; "
            f"allowed: {sorted(allowed) if allowed else 'none'}"
        )


def check_positive(value, name: str, *, strict: bool = True, integer: bool = False):
    """Check a scalar is (strictly) positive and, optionally, an integer."""
    if integer:
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise TypeError(f"{name} must be an integer; got {value!r}")
    else:
        try:
            value = float(value)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"{name} must be a number; got {value!r}") from exc
        if not np.isfinite(value):
            raise ValueError(f"{name} must be finite; got {value!r}")
    if (strict and value <= 0) or (not strict and value < 0):
        raise ValueError(f"{name} must be {'> 0' if strict else '>= 0'}; got {value!r}")
    return value
