"""Snapshot data ``(x, v, y = f(x, u(x | v)))`` sampled from a plant.

Closed-loop snapshots feed the Koopman–Nemytskii operator; open-loop
snapshots ``(x, a, y = f(x, a))`` feed the input–state operator. Both are
one :class:`Snapshots` type; ``kind`` says which.
"""
from __future__ import annotations

import hashlib
import json
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ._validation import as_box, check_finite, check_no_kwargs, check_positive

__all__ = ["Snapshots", "sample_snapshots", "sample_open_loop", "sample_box"]

METHODS = ("uniform", "sobol", "halton", "grid")


def sample_box(box: np.ndarray, n: int, method: str = "uniform", seed: int | None = 0) -> np.ndarray:
    """``n`` points in a box (``(d, 2)`` array), by ``method``: uniform, sobol, halton or grid.

    Examples
    --------
    >>> pts = sample_box(np.array([[0.0, 1.0], [-2.0, 2.0]]), 4, method="grid")
    >>> pts.tolist()
    [[0.0, -2.0], [0.0, 2.0], [1.0, -2.0], [1.0, 2.0]]
    """
    box = as_box(box, "box")
    check_positive(n, "n", integer=True)
    d = box.shape[0]
    if method == "uniform":
        u = np.random.default_rng(seed).random((n, d))
    elif method in ("sobol", "halton"):
        from scipy.stats import qmc

        eng = qmc.Sobol(d, scramble=True, seed=seed) if method == "sobol" else qmc.Halton(d, scramble=True, seed=seed)
        with warnings.catch_warnings():  # Sobol balance warning for n not a power of 2
            warnings.simplefilter("ignore", UserWarning)
            u = eng.random(n)
    elif method == "grid":
        per = int(round(n ** (1.0 / d)))
        if per ** d != n or per < 2:
            raise ValueError(
                f"method='grid' needs n to be a perfect {d}-th power of an integer >= 2 "
                f"(the grid has the same count per dimension); got n={n}, nearest {max(per, 2) ** d}")
        axes = [np.linspace(0.0, 1.0, per)] * d
        u = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, d)
    else:
        raise ValueError(f"method must be one of {METHODS}; got {method!r}")
    return box[:, 0] + u * (box[:, 1] - box[:, 0])


@dataclass
class Snapshots:
    """Snapshot arrays, batch-major.

    Attributes
    ----------
    x : (n, n_states) states
    v : (n, n_params) policy parameters, or ``None`` for open-loop data
    a : (n, n_actions) applied actions ``u(x | v)`` (or the sampled actions)
    y : (n, n_states) successors
    kind : ``"closed-loop"`` or ``"open-loop"``
    meta : provenance (plant, family, method, seed, integrator)
    """

    x: np.ndarray
    v: np.ndarray | None
    a: np.ndarray
    y: np.ndarray
    kind: str = "closed-loop"
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        n = self.x.shape[0] if np.ndim(self.x) == 2 else -1
        for nm in ("x", "a", "y") + (("v",) if self.v is not None else ()):
            arr = np.asarray(getattr(self, nm), dtype=float)
            if arr.ndim != 2 or arr.shape[0] != n:
                raise ValueError(f"Snapshots.{nm} must be 2-D with {n} rows like x; got shape {arr.shape}")
            setattr(self, nm, arr)
        if self.y.shape[1] != self.x.shape[1]:
            raise ValueError(f"Snapshots.y must have {self.x.shape[1]} columns like x; got {self.y.shape[1]}")
        if self.kind not in ("closed-loop", "open-loop"):
            raise ValueError(f"kind must be 'closed-loop' or 'open-loop'; got {self.kind!r}")
        if self.kind == "closed-loop" and self.v is None:
            raise ValueError("closed-loop snapshots need policy parameters v")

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
        return h.hexdigest()[:16]

    def fill_distance(self, n_probe: int = 20000, seed: int = 0, box: np.ndarray | None = None) -> float:
        """Estimated fill distance of the ``(x, v)`` (or ``(x, a)``) points in their box.

        ``sup_{z in box} min_i |z - z_i|``, estimated on ``n_probe`` Sobol probes;
        the box defaults to ``meta["box"]`` or the data's bounding box.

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

    def save(self, path) -> Path:
        """Write an ``.npz`` (atomically); :meth:`load` reads it back.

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
        >>> back.kind == s.kind, back.meta == s.meta
        (True, True)
        """
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_suffix(".npz")
        tmp = path.with_name(path.stem + ".tmp.npz")
        arrays = {"x": self.x, "a": self.a, "y": self.y}
        if self.v is not None:
            arrays["v"] = self.v
        np.savez(tmp, kind=self.kind, meta=json.dumps(self.meta), **arrays)
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path) -> "Snapshots":
        """Read snapshots written by :meth:`save`; a foreign file raises ``ValueError``.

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
        try:
            with np.load(path, allow_pickle=False) as f:
                return cls(x=f["x"], v=f["v"] if "v" in f else None, a=f["a"], y=f["y"],
                           kind=str(f["kind"]), meta=json.loads(str(f["meta"])))
        except (OSError, KeyError, ValueError) as exc:
            raise ValueError(f"{path} is not a kncontrol snapshot file: {exc}") from exc

    def __repr__(self) -> str:
        w = self.inputs.shape[1]
        return f"Snapshots(n={self.n}, kind={self.kind!r}, n_states={self.x.shape[1]}, n_inputs={w})"


def sample_snapshots(plant, family, n: int, method: str = "uniform", seed: int | None = 0,
                     x_bounds=None, v_bounds=None, **kwargs) -> Snapshots:
    """Closed-loop snapshots: ``(x, v)`` sampled jointly from ``X x V``, ``y = F(x, u(x | v))``.

    Parameters
    ----------
    plant : Plant
    family : PolicyFamily (its ``n_states`` must match the plant's).
    n : number of snapshots.
    method : ``"uniform"``, ``"sobol"``, ``"halton"`` or ``"grid"`` (``scipy.stats.qmc``).
    seed : the same seed gives the same arrays.
    x_bounds, v_bounds : optional sub-boxes; default the plant's and family's.

    Examples
    --------
    >>> from models import tank
    >>> s = sample_snapshots(tank.plant(), tank.policy_family(), 100, seed=1)
    >>> s.x.shape, s.v.shape, s.y.shape
    ((100, 1), (100, 1), (100, 1))
    """
    check_no_kwargs(kwargs, "sample_snapshots")
    _check_pair(plant, family)
    n = check_positive(n, "n", integer=True)
    xb = plant.x_bounds if x_bounds is None else as_box(x_bounds, "x_bounds", plant.n_states)
    vb = family.bounds if v_bounds is None else as_box(v_bounds, "v_bounds", family.n_params)
    box = np.vstack([xb, vb])
    Z = sample_box(box, n, method, seed)
    X, V = Z[:, : plant.n_states], Z[:, plant.n_states:]
    A = family.eval_unchecked(X, V)
    Y = plant.step_unchecked(X, A)
    meta = {"plant": plant.name, "family": family.name, "method": method, "seed": seed,
            "integrator": plant.integrator, "substeps": plant.substeps, "box": box.tolist()}
    return Snapshots(X, V, A, Y, "closed-loop", meta).check_finite()


def sample_open_loop(plant, n: int, method: str = "uniform", seed: int | None = 0,
                     x_bounds=None, a_bounds=None, **kwargs) -> Snapshots:
    """Open-loop snapshots: ``(x, a)`` sampled from ``X x A``, ``y = F(x, a)``.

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
    check_no_kwargs(kwargs, "sample_open_loop")
    n = check_positive(n, "n", integer=True)
    xb = plant.x_bounds if x_bounds is None else as_box(x_bounds, "x_bounds", plant.n_states)
    ab = plant.a_bounds if a_bounds is None else as_box(a_bounds, "a_bounds", plant.n_actions)
    box = np.vstack([xb, ab])
    Z = sample_box(box, n, method, seed)
    X, A = Z[:, : plant.n_states], Z[:, plant.n_states:]
    Y = plant.step_unchecked(X, A)
    meta = {"plant": plant.name, "method": method, "seed": seed,
            "integrator": plant.integrator, "substeps": plant.substeps, "box": box.tolist()}
    return Snapshots(X, None, A, Y, "open-loop", meta).check_finite()


def _check_pair(plant, family) -> None:
    from .plant import Plant
    from .policy import PolicyFamily

    if not isinstance(plant, Plant):
        raise TypeError(f"plant must be a kncontrol.Plant; got {type(plant).__name__}")
    if not isinstance(family, PolicyFamily):
        raise TypeError(f"family must be a kncontrol.PolicyFamily; got {type(family).__name__}")
    if family.n_states != plant.n_states or family.n_actions != plant.n_actions:
        raise ValueError(
            f"family {family.name!r} maps {family.n_states} states to {family.n_actions} actions, "
            f"but plant {plant.name!r} has {plant.n_states} states and {plant.n_actions} actions")
