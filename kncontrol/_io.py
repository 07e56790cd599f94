"""File output shared by the library: one home for atomic writes.

Every file kncontrol writes (a controller's JSON, snapshots, tables) goes
through :func:`atomic_write`, so that nothing half-written is ever left on disk.
"""
from __future__ import annotations

import os
from pathlib import Path

__all__ = ["atomic_write"]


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
