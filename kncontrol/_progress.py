"""Progress bars for long work (tqdm), silent in tests and when output is not a terminal."""
from __future__ import annotations

import os
import sys


def progress_enabled() -> bool:
    if os.environ.get("KNCONTROL_NO_PROGRESS"):
        return False
    return sys.stderr.isatty() or bool(os.environ.get("KNCONTROL_PROGRESS"))


def progress_bar(iterable=None, **kwargs):
    """A tqdm bar over ``iterable`` (disabled when progress is off)."""
    from tqdm.auto import tqdm

    kwargs.setdefault("disable", not progress_enabled())
    kwargs.setdefault("leave", False)
    kwargs.setdefault("dynamic_ncols", True)
    return tqdm(iterable, **kwargs)
