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


def jsonable(value, *, nonfinite_as_none: bool = True, key_format: str | None = None, other=None):
    """``value`` with arrays as lists, numpy scalars as Python ones and nested results as their ``to_dict()``.

    The one JSON helper of the library: the result base (:class:`kncontrol._results.Result`) and every
    JSON file written go through it.

    Parameters
    ----------
    value : object
        Dicts, lists, tuples, arrays, numpy and Python scalars, ``None``, or an object with ``to_dict()``.
    nonfinite_as_none : bool, default=True
        Write ``nan`` and ``inf`` as ``None`` (JSON has no non-finite number); ``False`` keeps them.
    key_format : str or None, default=None
        The format of float dictionary keys (``".6g"``); ``None``: ``str(key)``.
    other : callable or None, default=None
        Applied to any other object (``repr``); ``None`` keeps it as it is.

    Examples
    --------
    >>> jsonable({"a": np.array([1.0, np.nan]), 2: (np.int64(3), np.bool_(True), float("inf"))})
    {'a': [1.0, None], '2': [3, True, None]}
    >>> jsonable({1e-06: np.float64(np.inf)}, nonfinite_as_none=False, key_format=".6g")
    {'1e-06': inf}
    """
    def plain(v):
        if isinstance(v, dict):
            return {(format(k, key_format) if key_format and isinstance(k, float) else str(k)): plain(x)
                    for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, np.ndarray):
            return plain(v.tolist())
        if isinstance(v, (bool, np.bool_)):
            return bool(v)
        if isinstance(v, (int, np.integer)):
            return int(v)
        if isinstance(v, (float, np.floating)):
            return None if nonfinite_as_none and not np.isfinite(v) else float(v)
        if v is None or isinstance(v, str):
            return v
        if callable(getattr(v, "to_dict", None)):
            return v.to_dict()
        return v if other is None else other(v)

    return plain(value)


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
