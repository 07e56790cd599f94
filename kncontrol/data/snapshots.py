"""Snapshot data ``(x, v, y = f(x, u(x | v)))`` sampled from a plant.

Closed-loop snapshots feed the Koopman–Nemytskii operator; open-loop
snapshots ``(x, a, y = f(x, a))`` feed the input–state operator. Both are
one :class:`Snapshots` type; ``kind`` says which. Closed-loop *trajectories*
(:func:`sample_trajectories`) are snapshots too, one row per step of an orbit
under a fixed policy, with the orbit index kept in :attr:`Snapshots.orbit`.

Actions are saturated to the plant's ``a_bounds`` by
:meth:`~kncontrol.Plant.clip_actions` before they are applied (``clip=True``,
as in :meth:`~kncontrol.Plant.simulate`), so that ``y = F(x, clip(u(x | v)))``
and ``Snapshots.a`` holds the applied, clipped actions.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Iterator, NamedTuple

import numpy as np

from kncontrol._params import Interval, Options, declare_params
from kncontrol._validation import as_array, as_box, check_finite, check_positive
from kncontrol._io import atomic_write
from kncontrol.data.boxes import METHODS, box_chunks, sample_box  # noqa: F401 - sample_box is public here too

__all__ = ["Snapshots", "LazySnapshots", "Orbit", "sample_snapshots", "sample_open_loop", "sample_trajectories", "sample_box"]

class Orbit(NamedTuple):
    """One closed-loop orbit (or a batch of equal-length orbits) of trajectory snapshots.

    For one orbit: ``x0 (n_states,)``, ``v (n_params,)`` (``None`` for open-loop
    data), ``states (T + 1, n_states)`` (``states[0] = x0``), ``actions (T, n_actions)``
    and ``index`` (the orbit number). :meth:`Snapshots.orbit_batch` stacks orbits
    along a new first axis.

    Attributes
    ----------
    x0 : ndarray
        Initial state(s), ``(n_states,)`` or ``(k, n_states)``.
    v : ndarray or None
        Policy parameters, ``(n_params,)`` or ``(k, n_params)``; ``None`` for open-loop data.
    states : ndarray
        States, ``(T + 1, n_states)`` or ``(k, T + 1, n_states)``; ``states[..., 0, :] = x0``.
    actions : ndarray
        Actions, ``(T, n_actions)`` or ``(k, T, n_actions)``.
    index : int or ndarray
        The orbit number(s).
    """

    x0: np.ndarray
    v: np.ndarray | None
    states: np.ndarray
    actions: np.ndarray
    index: int | np.ndarray


@dataclass
class Snapshots:
    """Snapshot arrays, batch-major.

    Attributes
    ----------
    x : ndarray, shape (n, n_states)
        States.
    v : ndarray, shape (n, n_params), or None
        Policy parameters, or ``None`` for open-loop data.
    a : ndarray, shape (n, n_actions)
        Applied actions ``u(x | v)`` (or the sampled actions).
    y : ndarray, shape (n, n_states)
        Successors.
    kind : {"closed-loop", "open-loop"}, default="closed-loop"
        What the rows are: closed-loop snapshots ``(x, v, y)`` or open-loop ``(x, a, y)``.
    meta : dict, default=dict()
        Provenance (plant, family, method, seed, integrator, clipping).
    orbit : ndarray, shape (n,), or None, default=None
        Integer orbit index of each row, or ``None``. Set by
        :func:`sample_trajectories`: the rows of one orbit are contiguous
        and consecutive in time (``y`` of a row is ``x`` of the next).
    family : PolicyFamily or None, default=None
        The family the closed-loop data were sampled with (set by the samplers), so
        that ``KoopmanNemytskii().fit(snapshots)`` remembers it. Saved and loaded
        with the arrays; not part of :meth:`data_hash`.
    """

    x: np.ndarray
    v: np.ndarray | None
    a: np.ndarray
    y: np.ndarray
    kind: str = "closed-loop"
    meta: dict = field(default_factory=dict)
    orbit: np.ndarray | None = None
    family: Any = field(default=None, compare=False, repr=False)
    #: the arrays are lazy (dask over a zarr store: :class:`~kncontrol.data.snapshots.LazySnapshots`)
    lazy: ClassVar[bool] = False

    def __post_init__(self):
        self.x = as_array(self.x, "Snapshots.x")
        n = self.x.shape[0] if self.x.ndim == 2 else -1
        for nm in ("x", "a", "y") + (("v",) if self.v is not None else ()):
            arr = as_array(getattr(self, nm), f"Snapshots.{nm}")
            if arr.ndim != 2 or arr.shape[0] != n:
                raise ValueError(f"Snapshots.{nm} must be 2-D with {n} rows like x; got shape {arr.shape}")
            setattr(self, nm, arr)
        if self.y.shape[1] != self.x.shape[1]:
            raise ValueError(f"Snapshots.y must have {self.x.shape[1]} columns like x; got {self.y.shape[1]}")
        if self.kind not in ("closed-loop", "open-loop"):
            raise ValueError(f"kind must be 'closed-loop' or 'open-loop'; got {self.kind!r}")
        if self.kind == "closed-loop" and self.v is None:
            raise ValueError("closed-loop snapshots need policy parameters v")
        if self.orbit is not None:
            o = np.asarray(self.orbit)
            if o.ndim != 1 or o.shape[0] != n:
                raise ValueError(f"Snapshots.orbit must be 1-D with {n} entries like x; got shape {o.shape}")
            if o.size and (not np.issubdtype(o.dtype, np.number) or not np.all(np.isfinite(o))
                           or not np.array_equal(o, np.round(o))):
                raise ValueError("Snapshots.orbit must hold integer orbit indices; "
                                 f"got dtype {o.dtype} with non-integer entries")
            self.orbit = o.astype(np.int64)

    def __len__(self) -> int:
        return self.x.shape[0]

    @property
    def n(self) -> int:
        return self.x.shape[0]

    @property
    def inputs(self) -> np.ndarray:
        """The second argument of the operator: ``v`` (closed loop) or ``a`` (open loop)."""
        return self.v if self.kind == "closed-loop" else self.a

    def check_finite(self) -> "Snapshots":
        for nm in ("x", "a", "y") + (("v",) if self.v is not None else ()):
            check_finite(getattr(self, nm), f"snapshots.{nm}")
        return self

    def data_hash(self) -> str:
        """SHA-256 of the arrays (first 16 hex digits): identifies learned artefacts.

        Examples
        --------
        >>> import hashlib
        >>> from models import tank
        >>> p, f = tank.plant(), tank.policy_family()
        >>> s = sample_snapshots(p, f, 50, seed=0)
        >>> h = hashlib.sha256(s.x.tobytes() + s.v.tobytes() + s.a.tobytes() + s.y.tobytes())
        >>> s.data_hash() == h.hexdigest()[:16]
        True
        >>> same, other = sample_snapshots(p, f, 50, seed=0), sample_snapshots(p, f, 50, seed=1)
        >>> s.data_hash() == same.data_hash(), s.data_hash() == other.data_hash()
        (True, False)
        """
        h = hashlib.sha256()
        for arr in (self.x, self.v, self.a, self.y):
            if arr is not None:
                h.update(np.ascontiguousarray(arr, dtype=np.float64).tobytes())
        if self.orbit is not None:  # trajectory data: the orbit index is part of the data
            h.update(np.ascontiguousarray(self.orbit, dtype=np.int64).tobytes())
        return h.hexdigest()[:16]

    def fill_distance(self, n_probe: int = 20000, seed: int = 0, box: np.ndarray | None = None) -> float:
        """Estimated fill distance of the ``(x, v)`` (or ``(x, a)``) points in their box.

        ``sup_{z in box} min_i |z - z_i|``, estimated on ``n_probe`` Sobol probes;
        the box defaults to ``meta["box"]`` or the data's bounding box.

        Parameters
        ----------
        n_probe : int, default=20000
            Number of Sobol probes.
        seed : int, default=0
            Seed of the probes.
        box : ndarray or None, default=None
            The box, ``(d, 2)``; ``None`` for the default.

        Examples
        --------
        A 5 x 5 grid of the unit square has fill distance ``(1/4) / sqrt(2)``
        (the centres of its cells):

        >>> Z = sample_box(np.array([[0.0, 1.0], [0.0, 1.0]]), 25, method="grid")
        >>> grid = Snapshots(Z[:, :1], None, Z[:, 1:], Z[:, :1], kind="open-loop")
        >>> bool(abs(grid.fill_distance() - 0.25 / np.sqrt(2)) < 2e-3)
        True

        Tank snapshots against a brute-force estimate on a dense probe grid of ``X x V``:

        >>> from models import tank
        >>> s = sample_snapshots(tank.plant(), tank.policy_family(), 100, method="sobol", seed=0)
        >>> gx, gv = np.meshgrid(np.linspace(-2, 2, 161), np.linspace(-1, 1, 81))
        >>> probes = np.column_stack([gx.ravel(), gv.ravel()])
        >>> D = np.hstack([s.x, s.v])
        >>> brute = np.sqrt(((probes[:, None, :] - D[None]) ** 2).sum(-1)).min(1).max()
        >>> bool(abs(s.fill_distance() - brute) < 0.02 * brute)
        True
        """
        from scipy.spatial import cKDTree

        Z = np.hstack([self.x, self.inputs])
        if box is None:
            box = np.asarray(self.meta["box"]) if "box" in self.meta else np.stack([Z.min(0), Z.max(0)], 1)
        probes = sample_box(box, n_probe, "sobol", seed)
        dist, _ = cKDTree(Z).query(probes)
        return float(dist.max())

    def save(self, path, format: str = "npz", *, chunk: int | None = None) -> Path:  # noqa: A002 - the issue's name
        """Write an ``.npz`` file or a zarr store (atomically); :meth:`load` and :meth:`open` read them back.

        ``format="npz"`` (default) writes one ``.npz`` file (the suffix is added); ``format="zarr"`` a
        zarr store (a folder, ``.zarr`` added) in row chunks of ``chunk`` rows (default 100 000), which
        :meth:`open` opens lazily (:mod:`kncontrol.data.store`: written in a temporary folder beside
        the target and renamed at the end). Both record the format version
        (:data:`~kncontrol.data.store.FORMAT_VERSION`), ``kind``, ``meta`` and the family; the zarr
        store also the :meth:`data_hash`.

        Parameters
        ----------
        path : str or path-like
            Target file or store.
        format : {"npz", "zarr"}, default="npz"
            The file format (see above).
        chunk : int or None, default=None
            Rows per zarr chunk (``None``: 100 000).

        Examples
        --------
        >>> import tempfile
        >>> from pathlib import Path
        >>> from models import tank
        >>> s = sample_snapshots(tank.plant(), tank.policy_family(), 20, seed=3)
        >>> path = s.save(Path(tempfile.mkdtemp()) / "tank")        # the suffix is added
        >>> path.name
        'tank.npz'
        >>> back = Snapshots.load(path)
        >>> [bool(np.array_equal(getattr(back, k), getattr(s, k))) for k in "xvay"]
        [True, True, True, True]
        >>> back.kind == s.kind, back.meta == s.meta, back.family.to_dict() == s.family.to_dict()
        (True, True, True)
        """
        from kncontrol.data import store

        if format not in store.FORMATS:
            raise ValueError(f"format must be one of {store.FORMATS}; got {format!r}")
        if format == "zarr":
            return store.save_zarr(self, path, store.DEFAULT_CHUNK if chunk is None else store.check_chunk(chunk))
        if chunk is not None:
            raise TypeError(f"chunk is for format='zarr' (row chunks of the store); got chunk={chunk!r} with "
                            "format='npz'")
        if self.lazy:
            return self.compute().save(path, format)
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_suffix(".npz")
        arrays = {"x": self.x, "a": self.a, "y": self.y, store.VERSION_KEY: store.FORMAT_VERSION}
        if self.v is not None:
            arrays["v"] = self.v
        if self.orbit is not None:
            arrays["orbit"] = self.orbit
        if self.family is not None:
            arrays["family"] = json.dumps(self.family.to_dict())
        meta = json.dumps(self.meta)
        # a temporary file in the same folder, renamed over path; removed if anything fails
        return atomic_write(path, lambda fh: np.savez(fh, kind=self.kind, meta=meta, **arrays), binary=True)

    @classmethod
    def load(cls, path) -> "Snapshots":
        """Read snapshots written by :meth:`save`; a foreign file raises ``ValueError``.

        Parameters
        ----------
        path : str or path-like
            The ``.npz`` file.

        Examples
        --------
        >>> import tempfile
        >>> from pathlib import Path
        >>> from models import cstr
        >>> s = sample_open_loop(cstr.plant(), 30, method="halton", seed=2)
        >>> back = Snapshots.load(s.save(Path(tempfile.mkdtemp()) / "cstr.npz"))
        >>> back.v is None, back.kind, back.data_hash() == s.data_hash()
        (True, 'open-loop', True)
        >>> bad = Path(tempfile.mkdtemp()) / "bad.npz"
        >>> _ = bad.write_text("not a snapshot file")
        >>> Snapshots.load(bad)
        Traceback (most recent call last):
            ...
        ValueError: ...bad.npz is not a kncontrol snapshot file: ...
        """
        from kncontrol.data.store import FORMAT_VERSION, VERSION_KEY
        from kncontrol.exceptions import StoreVersionError

        try:
            with np.load(path, allow_pickle=False) as f:
                # files from before the version field have version 1's layout
                found = int(f[VERSION_KEY]) if VERSION_KEY in f else FORMAT_VERSION
                if found != FORMAT_VERSION:
                    raise StoreVersionError(path, FORMAT_VERSION, found)
                family = None
                if "family" in f:
                    from kncontrol.policies.family import PolicyFamily

                    family = PolicyFamily.from_dict(json.loads(str(f["family"])))
                return cls(x=f["x"], v=f["v"] if "v" in f else None, a=f["a"], y=f["y"],
                           kind=str(f["kind"]), meta=json.loads(str(f["meta"])),
                           orbit=f["orbit"] if "orbit" in f else None, family=family)
        except StoreVersionError:
            raise
        except (OSError, KeyError, ValueError) as exc:
            raise ValueError(f"{path} is not a kncontrol snapshot file: {exc}") from exc

    @classmethod
    def open(cls, path) -> "Snapshots":
        """Open what :meth:`save` wrote: a zarr store lazily (dask arrays over its chunks), an ``.npz`` in memory.

        A zarr store returns :class:`~kncontrol.data.snapshots.LazySnapshots` (its :meth:`data_hash` is the
        stored one); a store or file of another format version raises :class:`~kncontrol.StoreVersionError`
        (a ``ValueError``) naming the path, the version expected and the one found.

        Parameters
        ----------
        path : str or path-like
            The zarr store or ``.npz`` file.

        Examples
        --------
        >>> import tempfile
        >>> from pathlib import Path
        >>> from models import tank
        >>> s = sample_snapshots(tank.plant(), tank.policy_family(), 40, seed=3)
        >>> folder = Path(tempfile.mkdtemp())
        >>> lazy = Snapshots.open(s.save(folder / "tank", format="zarr", chunk=16))
        >>> lazy.row_chunks, lazy.data_hash() == s.data_hash(), lazy.meta == s.meta
        ((16, 16, 8), True, True)
        >>> Snapshots.open(s.save(folder / "tank")).lazy          # the .npz file, in memory
        False
        """
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"{path}: no such snapshot store or file")
        if not path.is_dir():
            return cls.load(path)
        from kncontrol.data.store import read_store

        arrays, attrs = read_store(path)
        family = None
        if attrs.get("family") is not None:
            from kncontrol.policies.family import PolicyFamily

            family = PolicyFamily.from_dict(attrs["family"])
        return LazySnapshots(x=arrays["x"], v=arrays.get("v"), a=arrays["a"], y=arrays["y"], kind=attrs["kind"],
                             meta=attrs["meta"], orbit=arrays.get("orbit"), family=family,
                             stored_hash=attrs["data_hash"], path=path)

    # ------------------------------------------------------------- orbits
    def _orbit_slices(self) -> list[tuple[int, int]]:
        if self.orbit is None:
            raise ValueError("these snapshots have no orbit index (Snapshots.orbit is None): "
                             "orbits exist only for data from sample_trajectories")
        o = self.orbit
        if o.size == 0:
            return []
        starts = np.flatnonzero(np.r_[True, o[1:] != o[:-1]])
        ends = np.r_[starts[1:], o.size]
        if np.unique(o).size != starts.size:
            raise ValueError("Snapshots.orbit: the rows of each orbit must be contiguous; "
                             f"{np.unique(o).size} orbits are split into {starts.size} runs")
        for s, e in zip(starts, ends):
            if not np.array_equal(self.x[s + 1:e], self.y[s:e - 1]):
                raise ValueError(f"orbit {int(o[s])} (rows {s}..{e - 1}) is not a chain of consecutive steps: "
                                 "y of a row must equal x of the next")
            if self.v is not None and not np.all(self.v[s:e] == self.v[s]):
                raise ValueError(f"orbit {int(o[s])} (rows {s}..{e - 1}) changes its policy parameters v")
        return [(int(s), int(e)) for s, e in zip(starts, ends)]

    def orbits(self) -> Iterator[Orbit]:
        """The orbits of trajectory data, one :class:`Orbit` ``(x0, v, states, actions, index)`` each.

        ``states`` has one row more than the orbit has snapshots (its last
        successor). Raises ``ValueError`` for data without an orbit index.

        Examples
        --------
        >>> from models import cstr
        >>> p, f = cstr.plant(), cstr.policy_family(2)
        >>> s = sample_trajectories(p, f, n_orbits=3, steps=5, seed=0)
        >>> [(o.index, o.states.shape) for o in s.orbits()]
        [(0, (6, 2)), (1, (6, 2)), (2, (6, 2))]
        >>> o = next(s.orbits())
        >>> bool(np.array_equal(o.states, p.simulate(o.x0, f.fixed(o.v), 5).states[0]))
        True
        """
        for s, e in self._orbit_slices():
            yield Orbit(x0=self.x[s].copy(), v=None if self.v is None else self.v[s].copy(),
                        states=np.vstack([self.x[s:e], self.y[e - 1:e]]), actions=self.a[s:e].copy(),
                        index=int(self.orbit[s]))

    def orbit_batch(self, steps: int | None = None) -> Orbit:
        """The orbits with at least ``steps`` snapshots, cut to ``steps`` and stacked.

        Returns an :class:`Orbit` of arrays ``x0 (k, n_states)``, ``v (k, n_params)``,
        ``states (k, steps + 1, n_states)``, ``actions (k, steps, n_actions)`` and
        ``index (k,)``: the shape of a batch of multi-step predictions, e.g.
        ``model.rollout(batch.x0, batch.v, steps)``. ``steps`` defaults to
        ``meta["steps"]`` (the orbits that were not truncated).

        Parameters
        ----------
        steps : int or None, default=None
            Orbit length; ``None`` for ``meta["steps"]``.

        Examples
        --------
        >>> from models import cstr
        >>> p, f = cstr.plant(), cstr.policy_family(2)
        >>> s = sample_trajectories(p, f, n_orbits=4, steps=6, seed=1)
        >>> b = s.orbit_batch(3)
        >>> b.x0.shape, b.v.shape, b.states.shape, b.actions.shape, b.index.tolist()
        ((4, 2), (4, 2), (4, 4, 2), (4, 3, 1), [0, 1, 2, 3])
        >>> bool(np.array_equal(b.states[:, 1:], np.stack([o.states[1:4] for o in s.orbits()])))
        True
        """
        if steps is None:
            if "steps" not in self.meta:
                raise ValueError("steps is needed: these snapshots have no meta['steps']")
            steps = int(self.meta["steps"])
        steps = check_positive(steps, "steps", integer=True)
        keep = [(s, e) for s, e in self._orbit_slices() if e - s >= steps]
        nx, na = self.x.shape[1], self.a.shape[1]
        k = len(keep)
        states, actions = np.empty((k, steps + 1, nx)), np.empty((k, steps, na))
        for i, (s, e) in enumerate(keep):
            states[i, :steps] = self.x[s:s + steps]
            states[i, steps] = self.y[s + steps - 1]
            actions[i] = self.a[s:s + steps]
        first = np.array([s for s, _ in keep], dtype=int)
        V = None if self.v is None else self.v[first].reshape(k, self.v.shape[1])
        return Orbit(x0=states[:, 0].copy(), v=V, states=states, actions=actions,
                     index=self.orbit[first].reshape(k))

    def __repr__(self) -> str:
        w = self.inputs.shape[1]
        extra = "" if self.orbit is None else f", n_orbits={np.unique(self.orbit).size}"
        return f"Snapshots(n={self.n}, kind={self.kind!r}, n_states={self.x.shape[1]}, n_inputs={w}{extra})"


@dataclass(eq=False)
class LazySnapshots(Snapshots):
    """Snapshots whose arrays are lazy dask arrays over a zarr store (:meth:`Snapshots.open`).

    ``KoopmanNemytskii(solver="nystrom").fit`` takes them and streams over their chunks
    (:mod:`kncontrol.learning.streaming`). Their arrays are never read whole here: :meth:`iter_chunks`
    yields one row chunk at a time, :meth:`check_finite` is a reduction over chunks, and :meth:`data_hash`
    is the hash stored with the data when they were written (:meth:`verify_hash` recomputes it, chunk by
    chunk). :meth:`compute` reads everything into in-memory :class:`Snapshots`, for what needs all rows at
    once (orbits, fill distance). ``stored_hash`` and ``path`` come from the store.

    Parameters
    ----------
    x : dask.array.Array
        States.
    v : dask.array.Array or None
        Policy parameters, or ``None`` for open-loop data.
    a : dask.array.Array
        Actions.
    y : dask.array.Array
        Successors.
    kind : {"closed-loop", "open-loop"}, default="closed-loop"
        As :class:`Snapshots`.
    meta : dict, default=dict()
        How the data were drawn.
    orbit : ndarray or None, default=None
        Orbit number of each row, for trajectory data.
    family : PolicyFamily or None, default=None
        The policy family of closed-loop data.
    stored_hash : str, default=""
        The data hash stored with the data.
    path : Path or None, default=None
        The store the arrays are read from.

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
        """Not offered on lazy data: raises, naming :meth:`compute` (which gives in-memory :class:`Snapshots`).

        Parameters
        ----------
        *args
            As :meth:`Snapshots.fill_distance`.
        **kwargs
            As :meth:`Snapshots.fill_distance`.
        """
        self._in_memory_only("fill_distance")

    def orbits(self):
        self._in_memory_only("orbits")

    def orbit_batch(self, steps=None):
        """Not offered on lazy data: raises, naming :meth:`compute` (which gives in-memory :class:`Snapshots`).

        Parameters
        ----------
        steps : int or None, default=None
            As :meth:`Snapshots.orbit_batch`.
        """
        self._in_memory_only("orbit_batch")

    def __repr__(self) -> str:
        w = self.inputs.shape[1]
        return (f"LazySnapshots(n={self.n}, kind={self.kind!r}, n_states={self.x.shape[1]}, n_inputs={w}, "
                f"chunks={len(self.row_chunks)}, path={str(self.path)!r})")


_COUNT = [Interval(int, 0, None, closed="neither")]
_SEED = [None, Interval(int, 0, None, closed="left")]
#: The samplers' declared checks (the plant, the family and the boxes are checked in the bodies).
SAMPLER_CONSTRAINTS = {"n": _COUNT, "n_orbits": _COUNT, "steps": _COUNT, "method": [Options(METHODS)], "seed": _SEED,
                       "clip": ["boolean"]}


def _declared(*names):
    """:func:`declare_params` with the samplers' constraints on ``names``."""
    return declare_params({k: SAMPLER_CONSTRAINTS[k] for k in names})


@_declared("n", "method", "seed", "clip")
def sample_snapshots(plant, family, n: int, method: str = "uniform", seed: int | None = 0,
                     x_bounds=None, v_bounds=None, clip: bool = True, *, out=None,
                     chunk: int = 100_000) -> Snapshots:
    """Closed-loop snapshots: ``(x, v)`` sampled jointly from ``X x V``, ``y = F(x, clip(u(x | v)))``.

    Parameters
    ----------
    plant : Plant
        The plant.
    family : PolicyFamily
        The policy family (its ``n_states`` must match the plant's).
    n : int
        Number of snapshots (>= 1).
    method : {"uniform", "sobol", "halton", "grid"}, default="uniform"
        How ``(x, v)`` is drawn (the quasi-random ones from ``scipy.stats.qmc``).
    seed : int or None, default=0
        The same seed gives the same arrays.
    x_bounds : array_like or None, default=None
        Sub-box of the states to sample (``None``: the plant's ``x_bounds``).
    v_bounds : array_like or None, default=None
        Sub-box of the parameters to sample (``None``: the family's ``bounds``).
    clip : bool, default=True
        Saturate the actions to ``plant.a_bounds`` with :meth:`~kncontrol.Plant.clip_actions`
        before applying them, as :meth:`~kncontrol.Plant.simulate` does. ``Snapshots.a``
        holds the applied actions; ``meta`` records ``clip``, ``a_bounds`` and
        ``clipped`` (the number of rows whose action was changed).
    out : path or None, default=None
        Write the snapshots to a zarr store there (:meth:`Snapshots.save` with ``format="zarr"``),
        ``chunk`` rows at a time, and return it opened (:class:`~kncontrol.data.snapshots.LazySnapshots`):
        no more than one chunk is held in memory. The rows are those of the in-memory call with the
        same arguments (the box sampler's stream is drawn chunk by chunk, and the plant is stepped row
        by row), and so is the :meth:`~Snapshots.data_hash`.
    chunk : int, default=100000
        Rows per chunk with ``out`` (a positive integer).

    Examples
    --------
    >>> from models import tank
    >>> s = sample_snapshots(tank.plant(), tank.policy_family(), 100, seed=1)
    >>> s.x.shape, s.v.shape, s.y.shape
    ((100, 1), (100, 1), (100, 1))

    A gain too large for the action box: the applied actions are clipped,
    and ``y`` is the successor under the clipped action.

    >>> from kncontrol import PolicyFamily
    >>> from models import cstr
    >>> p = cstr.plant()                                         # A = [-1, 1]
    >>> f = PolicyFamily.linear(2, [(-8.0, 8.0)] * 2)
    >>> s = sample_snapshots(p, f, 200, seed=0)
    >>> raw = f(s.x, s.v)
    >>> bool(np.array_equal(s.a, np.clip(raw, -1, 1))), bool(np.array_equal(s.y, p.step(s.x, s.a)))
    (True, True)
    >>> s.meta["clip"], s.meta["a_bounds"], s.meta["clipped"] == int(np.sum(np.abs(raw) > 1))
    (True, [[-1.0, 1.0]], True)
    """
    _check_pair(plant, family)
    clip = bool(clip)
    xb = plant.x_bounds if x_bounds is None else as_box(x_bounds, "x_bounds", plant.n_states)
    vb = family.bounds if v_bounds is None else as_box(v_bounds, "v_bounds", family.n_params)
    box = np.vstack([xb, vb])
    if out is not None:
        return _sample_to_store(plant, family, n, method, seed, box, clip, out, chunk)
    Z = sample_box(box, n, method, seed)
    X, V = Z[:, : plant.n_states], Z[:, plant.n_states:]
    A, n_clipped = _applied_actions(plant, family, X, V, clip)
    Y = plant.step_unchecked(X, A)
    meta = _closed_loop_meta(plant, family, method, seed, box, clip, n_clipped)
    return Snapshots(X, V, A, Y, "closed-loop", meta, family=family).check_finite()


def _closed_loop_meta(plant, family, method, seed, box, clip, n_clipped) -> dict:
    return {"plant": plant.name, "family": family.name, "method": method, "seed": seed,
            "integrator": plant.integrator, "substeps": plant.substeps, "box": box.tolist(),
            "clip": clip, "a_bounds": plant.a_bounds.tolist(), "clipped": n_clipped}


def _sample_to_store(plant, family, n, method, seed, box, clip, out, chunk) -> Snapshots:
    """:func:`sample_snapshots` into a zarr store, one chunk at a time; the store, opened."""
    from kncontrol.data import store

    chunk = store.check_chunk(chunk)
    nx = plant.n_states
    fields = {"x": (nx, "f8"), "a": (plant.n_actions, "f8"), "y": (nx, "f8"), "v": (family.n_params, "f8")}
    n_clipped, start = 0, 0
    with store.ChunkWriter(out, n, fields, chunk) as w:
        for Z in box_chunks(box, n, method, seed, chunk):
            X, V = Z[:, :nx], Z[:, nx:]
            A, c = _applied_actions(plant, family, X, V, clip)
            Y = plant.step_unchecked(X, A)
            for arr, nm in ((X, "x"), (V, "v"), (A, "a"), (Y, "y")):
                check_finite(arr, f"snapshots.{nm}")
            w.write(start, x=X, v=V, a=A, y=Y)
            n_clipped += c
            start += X.shape[0]
        path = w.finish("closed-loop", _closed_loop_meta(plant, family, method, seed, box, clip, n_clipped), family)
    return Snapshots.open(path)


@_declared("n_orbits", "steps", "method", "seed", "clip")
def sample_trajectories(plant, family, n_orbits: int, steps: int, *, seed: int | None = 0,
                        method: str = "uniform", x_bounds=None, v_bounds=None,
                        clip: bool = True) -> Snapshots:
    """Closed-loop orbits under fixed policies, as snapshots: one row per step.

    ``n_orbits`` pairs ``(x0, v)`` are drawn jointly from ``X0 x V`` (as in
    :func:`sample_snapshots`); each orbit runs ``steps`` steps of
    ``x_{t+1} = F(x_t, clip(u(x_t | v)))`` under its own fixed ``v``. All orbits
    are stepped together (one batched plant call per time step), with the same
    operations as :meth:`~kncontrol.Plant.simulate` of ``family.fixed(v)``.

    An orbit that leaves the plant's state box ``plant.x_bounds`` is truncated
    there: its rows are kept while ``x_t`` is inside the box (the successor
    ``y`` of the last kept row may lie outside, as in :func:`sample_snapshots`),
    so that a model learned on the rows only sees states in its box.

    Parameters
    ----------
    plant : Plant
        The plant.
    family : PolicyFamily
        The policy family.
    n_orbits : int
        Number of orbits (> 0).
    steps : int
        Steps per orbit (> 0).
    seed : int or None, default=0
        As for :func:`sample_snapshots` (the draw of ``(x0, v)``).
    method : {"uniform", "sobol", "halton", "grid"}, default="uniform"
        As for :func:`sample_snapshots` (the draw of ``(x0, v)``).
    x_bounds : array_like or None, default=None
        Box of initial states (inside ``plant.x_bounds``; default that box).
    v_bounds : array_like or None, default=None
        Box of policy parameters (default ``family.bounds``).
    clip : bool, default=True
        Saturate actions to ``plant.a_bounds`` (:meth:`~kncontrol.Plant.clip_actions`).

    Returns
    -------
    Snapshots
        ``kind="closed-loop"``, rows ``(x_t, v, a_t, x_{t+1})`` orbit by orbit
        and in time order within an orbit, ``orbit`` the orbit index of each
        row. ``meta`` holds ``orbits``, ``steps``, ``truncated`` (orbits cut
        short), ``x0_box``, ``box`` (the plant's state box and ``V``: the box
        of the rows), ``clip``, ``a_bounds`` and ``clipped``. It can be given
        to ``KoopmanNemytskii().fit`` directly; :meth:`Snapshots.orbits` and
        :meth:`Snapshots.orbit_batch` give the orbits back.

    Examples
    --------
    Every row is a step of the orbit that :meth:`~kncontrol.Plant.simulate`
    computes for the same ``(x0, v)``:

    >>> from models import cstr
    >>> p, f = cstr.plant(), cstr.policy_family(2)
    >>> s = sample_trajectories(p, f, n_orbits=4, steps=10, seed=0)
    >>> s.n, s.meta["orbits"], s.meta["steps"], s.meta["truncated"], s.orbit[:3].tolist()
    (40, 4, 10, 0, [0, 0, 0])
    >>> o = list(s.orbits())[2]
    >>> sim = p.simulate(o.x0, f.fixed(o.v), 10)
    >>> bool(np.array_equal(o.states, sim.states[0])), bool(np.array_equal(o.actions, sim.actions[0]))
    (True, True)
    """
    _check_pair(plant, family)
    clip = bool(clip)
    xb = plant.x_bounds if x_bounds is None else as_box(x_bounds, "x_bounds", plant.n_states)
    outside = (xb[:, 0] < plant.x_bounds[:, 0]) | (xb[:, 1] > plant.x_bounds[:, 1])
    if np.any(outside):
        i = int(np.flatnonzero(outside)[0])
        raise ValueError(f"x_bounds must lie inside the plant's state box {plant.x_bounds.tolist()}; "
                         f"dimension {i} is {xb[i].tolist()}")
    vb = family.bounds if v_bounds is None else as_box(v_bounds, "v_bounds", family.n_params)
    Z = sample_box(np.vstack([xb, vb]), n_orbits, method, seed)
    X0, V = Z[:, : plant.n_states], Z[:, plant.n_states:]
    nx, na = plant.n_states, plant.n_actions
    lo, hi = plant.x_bounds[:, 0], plant.x_bounds[:, 1]
    states = np.full((n_orbits, steps + 1, nx), np.nan)
    actions = np.full((n_orbits, steps, na), np.nan)
    states[:, 0] = X0
    length = np.full(n_orbits, steps)            # rows kept per orbit
    alive = np.ones(n_orbits, dtype=bool)
    n_clipped = 0
    x = X0
    for t in range(steps):
        inside = np.all((x >= lo) & (x <= hi), axis=1)
        length[alive & ~inside] = t
        alive &= inside
        if not alive.any():
            break
        # orbits already truncated are parked at the equilibrium (their values are not used)
        xs = np.where(alive[:, None], x, 0.0)
        a, c = _applied_actions(plant, family, xs, V, clip, rows=alive)
        n_clipped += c
        with np.errstate(all="ignore"):
            x = plant.step_unchecked(xs, a)
        actions[:, t] = a
        states[:, t + 1] = x
    keep = np.arange(steps)[None, :] < length[:, None]          # (n_orbits, steps), orbit-major
    rows_x, rows_y, rows_a = states[:, :-1][keep], states[:, 1:][keep], actions[keep]
    rows_v = np.repeat(V, length, axis=0)
    orbit = np.repeat(np.arange(n_orbits), length)
    box = np.vstack([plant.x_bounds, vb])
    meta = {"plant": plant.name, "family": family.name, "method": method, "seed": seed,
            "integrator": plant.integrator, "substeps": plant.substeps, "box": box.tolist(),
            "x0_box": xb.tolist(), "clip": clip, "a_bounds": plant.a_bounds.tolist(),
            "clipped": n_clipped, "orbits": n_orbits, "steps": steps,
            "truncated": int(np.sum(length < steps)), "sampling": "trajectories"}
    return Snapshots(rows_x, rows_v, rows_a, rows_y, "closed-loop", meta, orbit=orbit,
                     family=family).check_finite()


@_declared("n", "method", "seed")
def sample_open_loop(plant, n: int, method: str = "uniform", seed: int | None = 0,
                     x_bounds=None, a_bounds=None) -> Snapshots:
    """Open-loop snapshots: ``(x, a)`` sampled from ``X x A``, ``y = F(x, a)``.

    Parameters
    ----------
    plant : Plant
        The plant.
    n : int
        Number of snapshots.
    method : {"uniform", "sobol", "halton", "grid"}, default="uniform"
        How ``(x, a)`` is drawn.
    seed : int or None, default=0
        Seed of the draw.
    x_bounds : array_like or None, default=None
        State box to sample (default the plant's).
    a_bounds : array_like or None, default=None
        Action box to sample (default the plant's).

    Examples
    --------
    >>> from models import cstr
    >>> p = cstr.plant()
    >>> s = sample_open_loop(p, 64, method="sobol", seed=0)
    >>> s.kind, s.v is None, s.x.shape, s.a.shape
    ('open-loop', True, (64, 2), (64, 1))
    >>> bool(np.allclose(s.y, p.step(s.x, s.a)))
    True
    >>> bool(np.all(np.abs(s.x) <= 0.25) and np.all(np.abs(s.a) <= 1.0))
    True
    """
    from kncontrol.systems.plant import Plant

    if not isinstance(plant, Plant):
        raise TypeError(f"plant must be a kncontrol.Plant; got {type(plant).__name__}")
    xb = plant.x_bounds if x_bounds is None else as_box(x_bounds, "x_bounds", plant.n_states)
    ab = plant.a_bounds if a_bounds is None else as_box(a_bounds, "a_bounds", plant.n_actions)
    box = np.vstack([xb, ab])
    Z = sample_box(box, n, method, seed)
    X, A = Z[:, : plant.n_states], Z[:, plant.n_states:]
    Y = plant.step_unchecked(X, A)
    meta = {"plant": plant.name, "method": method, "seed": seed,
            "integrator": plant.integrator, "substeps": plant.substeps, "box": box.tolist()}
    return Snapshots(X, None, A, Y, "open-loop", meta).check_finite()


def _applied_actions(plant, family, X, V, clip: bool, rows=None):
    """``clip(u(x | v))`` by the plant's one clipping rule, and how many rows it changed."""
    A = family.eval_unchecked(X, V)
    if not clip:
        return A, 0
    C = plant.clip_actions(A)
    changed = np.any(C != A, axis=1)
    if rows is not None:
        changed &= rows
    return C, int(changed.sum())


def _check_pair(plant, family) -> None:
    from kncontrol.systems.plant import Plant
    from kncontrol.policies.family import PolicyFamily

    if not isinstance(plant, Plant):
        raise TypeError(f"plant must be a kncontrol.Plant; got {type(plant).__name__}")
    if not isinstance(family, PolicyFamily):
        raise TypeError(f"family must be a kncontrol.PolicyFamily; got {type(family).__name__}")
    if family.n_states != plant.n_states or family.n_actions != plant.n_actions:
        raise ValueError(
            f"family {family.name!r} maps {family.n_states} states to {family.n_actions} actions, "
            f"but plant {plant.name!r} has {plant.n_states} states and {plant.n_actions} actions")
