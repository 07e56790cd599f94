"""A folder cache of learned artefacts, keyed by the hash of the data they were learned from.

``kncontrol compare cstr --cache DIR`` reuses fitted models and synthesised
laws across runs: each artefact is stored under a key made of the task, the
snapshot data's SHA-256 (:meth:`Snapshots.data_hash`), the settings that
change the result and the kncontrol version. The data are regenerated on
every run (it is cheap, and the seed fixes them), so a changed model, seed or
``m`` gives a new key and never a stale hit.

Entries are pickles (they hold fitted estimators): only point ``--cache`` at
a folder you own. Writes are atomic (temporary file, then rename); an entry
that cannot be read is reported and recomputed.
"""
from __future__ import annotations

import hashlib
import json
import os
import pickle
import warnings
from pathlib import Path

__all__ = ["ArtefactCache", "CACHE_FORMAT"]

# bump when the meaning of a cached artefact changes without a version change
CACHE_FORMAT = 1


class ArtefactCache:
    """Learned artefacts in ``folder``; ``get``/``put`` by :meth:`key`.

    Examples
    --------
    >>> import tempfile
    >>> cache = ArtefactCache(tempfile.mkdtemp())
    >>> k = cache.key("kn_synthesis_2", "0123abcd", {"m": 1000, "seed": 0})
    >>> cache.get(k) is None
    True
    >>> cache.put(k, {"params": [-0.49, 0.04]}).name == k + ".pkl"
    True
    >>> cache.get(k)
    {'params': [-0.49, 0.04]}
    """

    def __init__(self, folder):
        if folder is None or str(folder).strip() == "":
            raise ValueError(f"cache folder must be a path; got {folder!r}")
        self.folder = Path(folder)

    @staticmethod
    def key(task: str, data_hash: str, settings: dict) -> str:
        """``task-<sha256 of (task, data hash, settings, version)>`` (24 hex digits)."""
        from . import __version__

        blob = json.dumps({"task": task, "data": data_hash, "settings": settings, "version": __version__,
                           "format": CACHE_FORMAT}, sort_keys=True)
        return f"{task}-{hashlib.sha256(blob.encode()).hexdigest()[:24]}"

    def _path(self, key: str) -> Path:
        return self.folder / f"{key}.pkl"

    def get(self, key: str):
        """The stored artefact, or ``None`` (missing, or unreadable: then a warning)."""
        path = self._path(key)
        if not path.exists():
            return None
        try:
            with path.open("rb") as fh:
                return pickle.load(fh)
        except Exception as exc:  # noqa: BLE001 - a damaged entry is recomputed, not fatal
            warnings.warn(f"cache entry {path} is unreadable ({type(exc).__name__}: {exc}); recomputing",
                          RuntimeWarning, stacklevel=2)
            return None

    def put(self, key: str, value) -> Path:
        """Store ``value`` atomically; returns the entry's path."""
        self.folder.mkdir(parents=True, exist_ok=True)
        path = self._path(key)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        with tmp.open("wb") as fh:
            pickle.dump(value, fh, protocol=pickle.HIGHEST_PROTOCOL)
        os.replace(tmp, path)
        return path
