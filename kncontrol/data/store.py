r"""Snapshots on disk: a zarr store written chunk by chunk, opened as lazy dask arrays.

A store is a zarr (v3) group: one array per field (``x``, ``v``, ``a``, ``y``, and ``orbit`` for
trajectory data), chunked by rows, and attributes holding the format version
(:data:`FORMAT_VERSION`), ``kind``, the provenance ``meta``, the policy family (as
:meth:`~kncontrol.PolicyFamily.to_dict`) and the :meth:`~kncontrol.data.snapshots.Snapshots.data_hash`
of the arrays. :func:`read_store` gives dask arrays over the store's chunks, which
:meth:`Snapshots.open <kncontrol.data.snapshots.Snapshots.open>` makes
:class:`~kncontrol.data.snapshots.LazySnapshots`; nothing is read until a chunk is used.

Writes are atomic. Everything is written into a temporary folder beside the target
(``.<name>.<pid>.tmp``); the attributes, the last thing written, are what make a store valid, and
the folder is renamed onto the target only then. A write that fails or is interrupted
(``KeyboardInterrupt`` included) removes the temporary folder, and the target is left as it was:
nothing that :func:`read_store` accepts is ever half-written.

zarr and dask are optional: ``pip install 'kncontrol[store]'``.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np

from kncontrol._validation import check_positive
from kncontrol.exceptions import StoreVersionError

__all__ = ["FORMAT_VERSION", "FORMATS", "DEFAULT_CHUNK", "ChunkWriter", "read_store", "save_zarr", "require", "check_chunk"]

#: the version of the store layout this kncontrol writes, and the only one it opens
FORMAT_VERSION = 1
#: the formats of :meth:`Snapshots.save <kncontrol.data.snapshots.Snapshots.save>`
FORMATS = ("npz", "zarr")
#: rows per chunk of a store (and of ``sample_snapshots(out=...)``) unless told otherwise
DEFAULT_CHUNK = 100_000
#: the attribute holding the format version (its presence marks a finished kncontrol store)
VERSION_KEY = "kncontrol_snapshots"
#: the fields of a store, in the order :meth:`Snapshots.data_hash` reads them
FIELDS = ("x", "v", "a", "y", "orbit")


def require(what: str):
    """Import zarr and dask.array, or raise ``ImportError`` naming the ``store`` extra."""
    try:
        import dask.array as da
        import zarr
    except ImportError as exc:
        raise ImportError(f"{what} needs zarr and dask ({exc.name} is missing): "
                          "pip install 'kncontrol[store]'") from exc
    return zarr, da


def check_chunk(chunk, name: str = "chunk") -> int:
    """A positive integer number of rows, or ``TypeError``/``ValueError`` naming ``name``."""
    if isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)):
        raise TypeError(f"{name} must be a positive integer number of rows; got {chunk!r}")
    return int(check_positive(int(chunk), name, integer=True))


def _zarr_path(path) -> Path:
    path = Path(path)
    return path if path.suffix == ".zarr" else path.with_suffix(".zarr")


class ChunkWriter:
    """Write a store row chunk by row chunk into a temporary folder; :meth:`finish` renames it into place.

    ``fields`` maps each field to ``(columns, dtype)``; :meth:`write` takes the rows ``start..``
    of every field. Used as a context manager, an exception before :meth:`finish` removes the
    temporary folder. The data hash is computed by :meth:`finish` from what was written (one read
    of each field, chunk by chunk, in :meth:`Snapshots.data_hash`'s order), unless given.
    """

    def __init__(self, path, n: int, fields: dict, chunk: int = DEFAULT_CHUNK):
        zarr, _ = require("writing a zarr snapshot store")
        self.path = _zarr_path(path)
        self.n, self.chunk = int(n), check_chunk(chunk)
        self.tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        shutil.rmtree(self.tmp, ignore_errors=True)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.group = zarr.open_group(str(self.tmp), mode="w")
        self.fields = dict(fields)
        rows = min(self.chunk, max(self.n, 1))
        # every chunk is written (even one equal to the fill value), so that a missing one means a damaged store;
        # floats fill with NaN, so that a chunk lost later reads as NaN (which the fit refuses), never as data
        self.arrays = {nm: self.group.create_array(nm, shape=(self.n,) if cols is None else (self.n, cols),
                                                   chunks=(rows,) if cols is None else (rows, cols), dtype=dtype,
                                                   fill_value=0 if dtype == "i8" else np.nan,
                                                   config={"write_empty_chunks": True})
                       for nm, (cols, dtype) in self.fields.items()}
        self.written = 0

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:
            self.abort()
        return False

    def abort(self) -> None:
        shutil.rmtree(self.tmp, ignore_errors=True)

    def write(self, start: int, **arrays) -> None:
        """Rows ``start .. start + len`` of every field (all fields at once)."""
        if set(arrays) != set(self.fields):
            raise ValueError(f"write needs the fields {sorted(self.fields)}; got {sorted(arrays)}")
        rows = {np.shape(a)[0] for a in arrays.values()}
        if len(rows) != 1:
            raise ValueError(f"every field needs the same number of rows; got {sorted(rows)}")
        k = rows.pop()
        for nm, a in arrays.items():
            self.arrays[nm][start:start + k] = a
        self.written += k

    def _hash(self) -> str:
        h = hashlib.sha256()
        for nm in FIELDS:
            if nm not in self.arrays:
                continue
            dtype = np.int64 if nm == "orbit" else np.float64
            for s in range(0, self.n, self.chunk):
                h.update(np.ascontiguousarray(self.arrays[nm][s:s + self.chunk], dtype=dtype).tobytes())
        return h.hexdigest()[:16]

    def finish(self, kind: str, meta: dict, family=None, data_hash: str | None = None) -> Path:
        """Write the attributes (hash, provenance, version) and rename the folder onto the target."""
        if self.written != self.n:
            raise ValueError(f"{self.n} rows were declared but {self.written} written")
        attrs = {"kind": kind, "meta": json.loads(json.dumps(meta)), "n": self.n, "chunk": self.chunk,
                 "family": None if family is None else family.to_dict(),
                 "data_hash": self._hash() if data_hash is None else data_hash, VERSION_KEY: FORMAT_VERSION}
        self.group.attrs.update(attrs)
        _replace_dir(self.tmp, self.path)
        return self.path


def _replace_dir(tmp: Path, path: Path) -> None:
    """Rename ``tmp`` onto ``path``; an existing kncontrol store there is replaced, anything else refused."""
    if not path.exists():
        os.replace(tmp, path)
        return
    if not (path.is_dir() and _read_attrs(path) is not None):
        shutil.rmtree(tmp, ignore_errors=True)
        raise FileExistsError(f"{path} exists and is not a kncontrol snapshot store; not overwritten")
    old = path.with_name(f".{path.name}.{os.getpid()}.old")
    shutil.rmtree(old, ignore_errors=True)
    os.replace(path, old)
    os.replace(tmp, path)
    shutil.rmtree(old, ignore_errors=True)


def save_zarr(snapshots, path, chunk: int = DEFAULT_CHUNK) -> Path:
    """Write ``snapshots`` (in memory or lazy) as a store at ``path`` (``.zarr`` added), chunk by chunk."""
    fields = {"x": (snapshots.x.shape[1], "f8"), "a": (snapshots.a.shape[1], "f8"), "y": (snapshots.y.shape[1], "f8")}
    if snapshots.v is not None:
        fields["v"] = (snapshots.v.shape[1], "f8")
    if snapshots.orbit is not None:
        fields["orbit"] = (None, "i8")
    n = snapshots.n
    with ChunkWriter(path, n, fields, chunk) as w:
        for s in range(0, n, w.chunk):
            w.write(s, **{nm: np.asarray(getattr(snapshots, nm)[s:s + w.chunk]) for nm in fields})
        return w.finish(snapshots.kind, snapshots.meta, snapshots.family, data_hash=snapshots.data_hash())


def _read_attrs(path: Path):
    """The store's attributes, or ``None`` if ``path`` is no finished kncontrol store."""
    zarr, _ = require("opening a zarr snapshot store")
    try:
        attrs = dict(zarr.open_group(str(path), mode="r").attrs)
    except Exception:  # noqa: BLE001 - zarr raises several types for "not a group"
        return None
    return attrs if VERSION_KEY in attrs else None


def read_store(path) -> tuple[dict, dict]:
    """``(arrays, attributes)`` of the store at ``path``: dask arrays over its chunks, and its attributes.

    A store of another format version raises :class:`~kncontrol.StoreVersionError`; a folder that is
    no finished kncontrol store (an interrupted write leaves none), or one missing chunks, ``ValueError``.
    :meth:`Snapshots.open <kncontrol.data.snapshots.Snapshots.open>` makes them lazy snapshots.
    """
    zarr, da = require("opening a zarr snapshot store")
    path = Path(path)
    attrs = _read_attrs(path)
    if attrs is None:
        raise ValueError(f"{path} is not a finished kncontrol snapshot store: it has no "
                         f"{VERSION_KEY!r} attribute (a write that did not finish leaves none)")
    found = attrs[VERSION_KEY]
    if found != FORMAT_VERSION:
        raise StoreVersionError(path, FORMAT_VERSION, found)
    group = zarr.open_group(str(path), mode="r")
    for nm in group.array_keys():
        arr = group[nm]
        if arr.nchunks_initialized != arr.nchunks:
            raise ValueError(f"{path} is damaged: its array {nm!r} has {arr.nchunks_initialized} of its "
                             f"{arr.nchunks} chunks")
    return {nm: da.from_zarr(str(path), component=nm) for nm in FIELDS if (path / nm).exists()}, attrs
