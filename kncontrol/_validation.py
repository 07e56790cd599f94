"""Input checking shared by every public entry point.

Every error raised here subclasses a built-in (``ValueError`` or ``TypeError``)
and names the argument, what was expected and what came in, so that a user
never has to read a CasADi traceback to find out what was wrong.
"""
from __future__ import annotations

import os
import sys
import warnings
from pathlib import Path
from typing import Iterable

import numpy as np

from kncontrol.exceptions import (KNControlError, NotFittedError, SolverError,  # noqa: F401
                                  StateOutOfBoundsWarning, TrustWarning)

__all__ = [
    "KNControlError",
    "NotFittedError",
    "SolverError",
    "StateOutOfBoundsWarning",
    "TrustWarning",
    "as_array",
    "as_box",
    "as_batch",
    "check_bool",
    "check_finite",
    "check_in_box",
    "check_no_kwargs",
    "check_positive",
    "check_writable_folder",
    "check_seed",
    "find_stack_level",
]


def as_array(values, name: str, what: str = "numeric array-like") -> np.ndarray:
    """``values`` as a float array, refusing what a float cast would silently change.

    Complex numbers (the cast would drop the imaginary part), strings (even
    numeric ones such as ``"0.5"``), ragged nested sequences and objects that
    are not numbers raise ``TypeError`` naming ``name``. Booleans are read as
    0 and 1, as numpy does.

    Examples
    --------
    >>> as_array([[1, 2], [3, 4]], "x").dtype
    dtype('float64')
    >>> as_array(np.array([1 + 2j]), "x")
    Traceback (most recent call last):
        ...
    TypeError: x must be real; got a complex array (complex128)
    >>> as_array(["0.5"], "x")
    Traceback (most recent call last):
        ...
    TypeError: x must be numeric array-like; got strings (<U3)
    """
    if isinstance(values, np.ndarray):
        raw = values
    else:
        try:
            raw = np.asarray(values)
        except (TypeError, ValueError) as exc:   # ragged nested sequences
            raise TypeError(f"{name} must be {what}; got {type(values).__name__} ({exc})") from None
    kind = raw.dtype.kind
    if kind == "c":
        raise TypeError(f"{name} must be real; got a complex array ({raw.dtype})")
    if kind in "USV":
        raise TypeError(f"{name} must be {what}; got strings ({raw.dtype})")
    if kind == "O" and any(isinstance(v, (complex, np.complexfloating, str, bytes)) for v in raw.flat):
        raise TypeError(f"{name} must be {what} of real numbers; got {type(values).__name__} "
                        "holding complex numbers or strings")
    if kind in "fiub" and raw.dtype == np.float64:
        return raw
    try:
        return raw.astype(float)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be {what}; got {type(values).__name__}") from exc


def as_box(bounds, name: str, dim: int | None = None) -> np.ndarray:
    """Return a box as a ``(dim, 2)`` float array of ``(low, high)`` rows.

    Accepts a sequence of ``(low, high)`` pairs, or a single pair for a
    one-dimensional box. Empty, inverted, NaN or infinite boxes are rejected.

    Examples
    --------
    >>> as_box((0, 1), "bounds").tolist()
    [[0.0, 1.0]]
    >>> as_box([(0, 1), (2, 2)], "bounds")
    Traceback (most recent call last):
        ...
    ValueError: bounds is empty or inverted in dimension 1: expected low < high, got (2.0, 2.0)
    """
    try:
        arr = as_array(bounds, name, "a sequence of (low, high) pairs")
    except TypeError as exc:
        raise TypeError(f"{exc}; got {bounds!r}") from None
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


def as_batch(values, name: str, width: int, *, allow_1d_as: str = "auto",
             min_rows: int = 1) -> tuple[np.ndarray, bool]:
    """Coerce ``values`` to a finite ``(n, width)`` float array with ``n >= min_rows``.

    Returns ``(array, was_single)``; ``was_single`` is True when a single
    point (shape ``(width,)`` or a scalar for ``width == 1``) came in, so that
    callers can return a result of matching rank.

    A 1-D array of length ``n != width`` is read as ``n`` points when
    ``width == 1`` (shape ``(n,)``). ``allow_1d_as="point"`` forces a 1-D array
    to be one point. Complex, string and ragged input is a ``TypeError``
    (:func:`as_array`); an empty batch is a ``ValueError`` unless ``min_rows=0``.

    Examples
    --------
    >>> X, single = as_batch([0.5, 1.0], "x", 2)
    >>> X.tolist(), single
    ([[0.5, 1.0]], True)
    >>> as_batch(np.zeros((0, 2)), "x", 2)
    Traceback (most recent call last):
        ...
    ValueError: x must hold at least 1 point(s) of width 2; got shape (0, 2)
    """
    arr = as_array(values, name)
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
    if arr.shape[0] < min_rows:
        raise ValueError(f"{name} must hold at least {min_rows} point(s) of width {width}; got shape {arr.shape}")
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
    """Check a scalar is (strictly) positive and, optionally, an integer.

    Booleans, strings and complex numbers are not numbers here (``float("0.5")``
    and ``float(True)`` would succeed silently).

    Examples
    --------
    >>> check_positive(0.5, "dt"), check_positive(3, "steps", integer=True)
    (0.5, 3)
    >>> check_positive("0.5", "dt")
    Traceback (most recent call last):
        ...
    TypeError: dt must be a number; got '0.5'
    """
    if integer:
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
            raise TypeError(f"{name} must be an integer; got {value!r}")
    else:
        if isinstance(value, (bool, np.bool_, str, bytes, complex, np.complexfloating)):
            raise TypeError(f"{name} must be a number; got {value!r}")
        try:
            value = float(value)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"{name} must be a number; got {value!r}") from exc
        if not np.isfinite(value):
            raise ValueError(f"{name} must be finite; got {value!r}")
    if (strict and value <= 0) or (not strict and value < 0):
        raise ValueError(f"{name} must be {'> 0' if strict else '>= 0'}; got {value!r}")
    return value


def check_bool(value, name: str) -> bool:
    """``value`` if it is ``True`` or ``False`` (numpy booleans too); else ``TypeError`` naming ``name``.

    Examples
    --------
    >>> check_bool(np.True_, "polish")
    True
    >>> check_bool("no", "polish")
    Traceback (most recent call last):
        ...
    TypeError: polish must be True or False; got 'no'
    """
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be True or False; got {value!r}")
    return bool(value)


def check_writable_folder(path, name: str) -> Path:
    """Check, without creating anything, that ``path`` is or can become a writable folder.

    The folder itself, or else its nearest existing ancestor, must be a
    directory the process may write to (``os.access``). Meant to run before
    any expensive work, so that a run does not fail at its very end. Raises
    ``ValueError`` naming ``name``; returns ``Path(path)``.

    Examples
    --------
    >>> import tempfile
    >>> folder = Path(tempfile.mkdtemp())
    >>> check_writable_folder(folder / "new" / "sub", "out") == folder / "new" / "sub"
    True
    >>> _ = (folder / "file").write_text("")
    >>> check_writable_folder(folder / "file" / "sub", "out")
    Traceback (most recent call last):
        ...
    ValueError: out: expected a writable folder; got '.../file/sub' (.../file is a file, not a folder)
    """
    if path is None or not isinstance(path, (str, os.PathLike)) or str(path).strip() == "":
        raise ValueError(f"{name}: expected a folder path; got {path!r}")
    target = Path(path)
    probe = target
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        raise ValueError(f"{name}: expected a writable folder; got {str(path)!r} "
                         f"({probe} is a file, not a folder)")
    if not os.access(probe, os.W_OK | os.X_OK):
        what = "is not writable" if probe == target else f"cannot be created: {probe} is not writable"
        raise ValueError(f"{name}: expected a writable folder; got {str(path)!r} ({what})")
    return target


def check_seed(seed, name: str = "seed", *, allow_none: bool = True):
    """``seed`` if it is an integer >= 0 (or ``None`` when allowed: numpy's seed contract), else a named error.

    Examples
    --------
    >>> check_seed(3), check_seed(None)
    (3, None)
    >>> check_seed(-1)
    Traceback (most recent call last):
        ...
    ValueError: seed must be None or an integer >= 0; got -1
    >>> check_seed(None, allow_none=False)
    Traceback (most recent call last):
        ...
    TypeError: seed must be an integer >= 0; got NoneType None
    """
    what = "None or an integer >= 0" if allow_none else "an integer >= 0"
    if seed is None and allow_none:
        return None
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)):
        raise TypeError(f"{name} must be {what}; got {type(seed).__name__} {seed!r}")
    if seed < 0:
        raise ValueError(f"{name} must be {what}; got {seed!r}")
    return seed


def find_stack_level() -> int:
    """The ``stacklevel`` at which a warning names the first caller outside ``kncontrol``.

    A warning raised inside the library is about the user's call; counted from the function that
    calls :func:`warnings.warn`, this is how many frames up that call is, whatever lies between
    (private steps, the argument-checking wrapper of :func:`~kncontrol._params.declare_params`).
    pandas' ``find_stack_level`` does the same.

    Examples
    --------
    >>> def library_step():
    ...     return find_stack_level()
    >>> library_step()          # defined outside the package: the function calling warn is itself the one
    1
    """
    package = os.path.dirname(os.path.abspath(__file__))
    frame, level = sys._getframe(1), 0
    while frame is not None and os.path.abspath(frame.f_code.co_filename).startswith(package + os.sep):
        frame, level = frame.f_back, level + 1
    return level + 1
