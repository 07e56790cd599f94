"""File output shared by the library: one home for atomic writes and for JSON-ready values.

Every file kncontrol writes (a controller's JSON, snapshots, tables) goes
through :func:`atomic_write`, so that nothing half-written is ever left on disk;
every result written as JSON goes through :func:`jsonable` first.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

__all__ = ["atomic_write", "jsonable"]


def jsonable(value):
    """``value`` with arrays as lists, numpy scalars as Python ones and non-finite floats as ``None``.

    Examples
    --------
    >>> jsonable({"a": np.array([1.0, np.nan]), 2: (np.int64(3), np.bool_(True), float("inf"))})
    {'a': [1.0, None], '2': [3, True, None]}
    """
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if np.isfinite(value) else None
    return value


def atomic_write(path, write, *, binary: bool = False) -> Path:
    r"""Write ``path`` all at once: ``write(fh)`` fills a temporary file, renamed over ``path``.

    The temporary file sits in the same folder (so the rename is atomic). If
    anything fails before the rename, a full disk (``OSError``), an error in
    ``write`` or a ``KeyboardInterrupt``, the temporary file is removed and
    ``path`` is left exactly as it was; the exception propagates. Text files
    are UTF-8 with newlines written as given (``newline=""``, as :mod:`csv` wants).

    Examples
    --------
    >>> import tempfile
    >>> path = Path(tempfile.mkdtemp()) / "table.md"
    >>> atomic_write(path, lambda fh: fh.write("| a |\n")).read_text()
    '| a |\n'
    >>> def broken(fh):
    ...     fh.write("half a ta")
    ...     raise OSError(28, "No space left on device")
    >>> atomic_write(path, broken)
    Traceback (most recent call last):
        ...
    OSError: [Errno 28] No space left on device
    >>> path.read_text(), sorted(p.name for p in path.parent.iterdir())
    ('| a |\n', ['table.md'])
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        if binary:
            with tmp.open("wb") as fh:
                write(fh)
        else:
            with tmp.open("w", encoding="utf-8", newline="") as fh:
                write(fh)
        os.replace(tmp, path)
    except BaseException:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:  # pragma: no cover - the folder itself went away
            pass
        raise
    return path
