"""A folder cache of learned artefacts, keyed by the hash of the data they were learned from.

``kncontrol compare cstr --cache DIR`` reuses fitted models and synthesised
laws across runs: each artefact is stored under a key made of the task, the
snapshot data's SHA-256 (:meth:`Snapshots.data_hash`), the settings that
change the result, the kncontrol version and a fingerprint of the source code
of ``kncontrol`` and ``models`` (:func:`code_fingerprint`). The data are
regenerated on every run (it is cheap, and the seed fixes them), so changed
data, settings or code give a new key, never a stale hit.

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

from kncontrol._io import atomic_write

__all__ = ["ArtefactCache", "CACHE_FORMAT", "code_fingerprint", "atomic_write"]

# bump when the meaning of a cached artefact changes without a version change
CACHE_FORMAT = 1


_FINGERPRINT = None


def code_fingerprint() -> str:
    """SHA-256 (16 hex digits) of the ``.py`` sources of ``kncontrol`` and ``models``.

    Part of every cache key: an edit to the learning code (a kernel default, a
    synthesis budget, a plant) invalidates the cached artefacts it could change.
    """
    global _FINGERPRINT
    if _FINGERPRINT is None:
        import kncontrol
        import models

        h = hashlib.sha256()
        for pkg in (kncontrol, models):
            root = Path(pkg.__file__).parent
            for f in sorted(root.rglob("*.py")):
                h.update(str(f.relative_to(root)).encode())
                h.update(f.read_bytes())
        _FINGERPRINT = h.hexdigest()[:16]
    return _FINGERPRINT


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
        if folder is None or not isinstance(folder, (str, os.PathLike)) or str(folder).strip() == "":
            raise ValueError(f"cache folder must be a path; got {folder!r}")
        self.folder = Path(folder)
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ValueError(f"cache: expected a writable folder; got {str(folder)!r} "
                             f"({type(exc).__name__}: {exc})") from None
        if not os.access(self.folder, os.W_OK):
            raise ValueError(f"cache: expected a writable folder; got {str(folder)!r} (not writable)")

    @staticmethod
    def key(task: str, data_hash: str, settings: dict) -> str:
        """``task-<sha256 of (task, data hash, settings, version, code)>`` (24 hex digits)."""
        from kncontrol import __version__

        blob = json.dumps({"task": task, "data": data_hash, "settings": settings, "version": __version__,
                           "format": CACHE_FORMAT, "code": code_fingerprint()}, sort_keys=True)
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
        """Store ``value`` atomically (no partial entry is left on failure); returns the entry's path."""
        self.folder.mkdir(parents=True, exist_ok=True)
        return atomic_write(self._path(key), lambda fh: pickle.dump(value, fh, protocol=pickle.HIGHEST_PROTOCOL),
                            binary=True)
