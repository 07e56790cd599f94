"""Snapshots whose arrays are lazy dask arrays over a zarr store (:meth:`Snapshots.open`).

:class:`LazySnapshots` is a :class:`~kncontrol.data.snapshots.Snapshots`: ``KoopmanNemytskii(solver="nystrom")
.fit`` takes it and streams over its chunks (:mod:`kncontrol.learning.streaming`). Its arrays are never read
whole by this class: :meth:`iter_chunks` yields one row chunk at a time, :meth:`check_finite` is a reduction
over chunks, and :meth:`data_hash` is the hash stored with the data when they were written (:meth:`verify_hash`
recomputes it, chunk by chunk). :meth:`compute` reads everything into an in-memory ``Snapshots``, for the
methods that need all rows at once (orbits, fill distance).
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Iterator

import numpy as np

from kncontrol.data.snapshots import Snapshots

__all__ = ["LazySnapshots"]


@dataclass(eq=False)
class LazySnapshots(Snapshots):
    """Snapshots over dask arrays (see the module docstring); ``stored_hash`` and ``path`` come from the store.

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> from kncontrol import Snapshots, sample_snapshots
    >>> from models import cstr
    >>> s = sample_snapshots(cstr.plant(), cstr.policy_family(2), 250, seed=0)
    >>> lazy = Snapshots.open(s.save(Path(tempfile.mkdtemp()) / "cstr", format="zarr", chunk=100))
    >>> lazy.lazy, type(lazy.x).__name__, lazy.row_chunks
    (True, 'Array', (100, 100, 50))
    >>> lazy.data_hash() == s.data_hash() == lazy.verify_hash()
    True
    >>> bool(np.array_equal(lazy.compute().y, s.y)), lazy.meta == s.meta
    (True, True)
    """

    lazy: ClassVar[bool] = True
    stored_hash: str = ""
    path: Path | None = None

    def __post_init__(self):
        n = self.x.shape[0]
        for nm in ("x", "a", "y") + (("v",) if self.v is not None else ()):
            arr = getattr(self, nm)
            if arr.ndim != 2 or arr.shape[0] != n:
                raise ValueError(f"LazySnapshots.{nm} must be 2-D with {n} rows like x; got shape {arr.shape}")
            if arr.chunks[0] != self.x.chunks[0]:
                raise ValueError(f"LazySnapshots.{nm} must be chunked by rows like x; got {arr.chunks[0]}")
        if self.kind not in ("closed-loop", "open-loop"):
            raise ValueError(f"kind must be 'closed-loop' or 'open-loop'; got {self.kind!r}")
        if self.kind == "closed-loop" and self.v is None:
            raise ValueError("closed-loop snapshots need policy parameters v")

    @property
    def row_chunks(self) -> tuple:
        """Rows per chunk (the store's chunks)."""
        return tuple(int(c) for c in self.x.chunks[0])

    def _fields(self):
        return [nm for nm in ("x", "v", "a", "y", "orbit") if getattr(self, nm) is not None]

    def iter_chunks(self) -> Iterator[tuple[int, dict]]:
        """``(start, {field: ndarray})`` for each row chunk in order; one chunk in memory at a time."""
        import dask

        start = 0
        fields = self._fields()
        for k in self.row_chunks:
            sl = slice(start, start + k)
            values = dask.compute(*[getattr(self, nm)[sl] for nm in fields], scheduler="sync")
            yield start, dict(zip(fields, values))
            start += k

    def check_finite(self) -> "LazySnapshots":
        import dask

        fields = [nm for nm in ("x", "v", "a", "y") if getattr(self, nm) is not None]
        bad = dask.compute(*[(~np.isfinite(getattr(self, nm))).sum() for nm in fields], scheduler="sync")
        for nm, b in zip(fields, bad):
            if b:
                raise ValueError(f"snapshots.{nm} must be finite; it contains {int(b)} NaN or inf entries")
        return self

    def data_hash(self) -> str:
        """The hash stored with the data (:meth:`Snapshots.data_hash` of the arrays written)."""
        return self.stored_hash

    def verify_hash(self) -> str:
        """:meth:`Snapshots.data_hash` recomputed from the store, one chunk at a time."""
        h = hashlib.sha256()
        for nm in ("x", "v", "a", "y", "orbit"):
            arr = getattr(self, nm)
            if arr is None:
                continue
            dtype = np.int64 if nm == "orbit" else np.float64
            for blk in arr.to_delayed().ravel():
                h.update(np.ascontiguousarray(blk.compute(scheduler="sync"), dtype=dtype).tobytes())
        return h.hexdigest()[:16]

    def compute(self) -> Snapshots:
        """All rows in memory, as plain :class:`Snapshots`."""
        import dask

        fields = self._fields()
        values = dict(zip(fields, dask.compute(*[getattr(self, nm) for nm in fields], scheduler="sync")))
        return Snapshots(values["x"], values.get("v"), values["a"], values["y"], self.kind, dict(self.meta),
                         orbit=values.get("orbit"), family=self.family)

    def _in_memory_only(self, what: str):
        raise TypeError(f"{what} needs the snapshots in memory; these are lazy (a zarr store at {self.path}): "
                        "call .compute() first")

    def fill_distance(self, *args, **kwargs) -> float:
        self._in_memory_only("fill_distance")

    def orbits(self):
        self._in_memory_only("orbits")

    def orbit_batch(self, steps=None):
        self._in_memory_only("orbit_batch")

    def __repr__(self) -> str:
        w = self.inputs.shape[1]
        return (f"LazySnapshots(n={self.n}, kind={self.kind!r}, n_states={self.x.shape[1]}, n_inputs={w}, "
                f"chunks={len(self.row_chunks)}, path={str(self.path)!r})")
