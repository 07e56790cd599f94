"""What a comparison table is about: a :class:`Benchmark` (plant, cost, families, initial box).

A benchmark holds everything the CSTR job used to hard-code: the plant, the
cost whose horizon is the MPC and synthesis horizon, the policy families, the
box the orbits start in, the orbit cost and the run sizes. Build one in Python,
take one from :data:`comparisons.BENCHMARKS` by name, or load one from a file
(``kncontrol compare path/to/file.py:function``, :func:`comparisons.engine.targets.load_target`).

Worker processes rebuild the benchmark from its :class:`BenchmarkSource` (a
registered name or a file and function; :func:`comparisons.engine.targets.load_source`), so
nothing CasADi-made is pickled. This module is the bottom of the engine: it imports no other
engine module (the initial states are :func:`comparisons.peers._common.initial_states`).
"""
from __future__ import annotations

import hashlib
import pickle
import re
from dataclasses import dataclass
from typing import Any, Callable, Mapping

import numpy as np

from kncontrol._validation import as_batch, as_box, check_in_box, check_positive
from comparisons.peers._common import initial_states

__all__ = ["Benchmark", "BenchmarkSource", "source_of", "with_source", "loaded"]

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
_FAMILY_KEY = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_]*$")
N_SYNTHESIS_X0 = 50          # synthesis states drawn in x0_box when synthesis_x0 is None
SYNTHESIS_SEED_OFFSET = 10_000


@dataclass(frozen=True, eq=False)
class Benchmark:
    """One comparison table's problem: plant, cost, families, initial states and sizes.

    Parameters
    ----------
    plant : kncontrol.Plant
        The true plant; every strategy is simulated on it.
    cost : kncontrol.QuadraticCost
        The MPC and synthesis cost; its ``horizon`` is the MPC and synthesis horizon.
    families : dict of str to kncontrol.PolicyFamily
        The explicit-law families (keys become strategy keys: ``kn_synthesis_<key>``);
        may be empty (then every family-based row is skipped).
    x0_box : sequence of (low, high) pairs
        The orbits' initial states are drawn uniformly in this box (inside the plant's
        state box).
    name : str, optional
        Default: the plant's name.
    table_cost : kncontrol.QuadraticCost, optional
        The orbit cost: ``sum_{t=0}^{steps} x_t'Q x_t + a_t'R a_t`` with its ``Q`` and
        ``R`` (its horizon, discount and ``Qf`` are not used). Default: those of ``cost``.
    orbits, steps, m, seed : int
        Initial states, closed-loop steps per orbit, snapshots per learned model, seed.
    synthesis_x0 : array_like (n, n_states), optional
        The states the synthesis averages its predicted cost over. Default: 50 states
        drawn uniformly in ``x0_box`` with seed ``seed + 10000`` of the run.
    paper : dict, optional
        Reference numbers shown as extra columns: ``{key: {"cost": ..., "time_per_step_s":
        ..., "params": [...]}}``; ``paper["lqr"]["cost"]`` scales the "paper cost / paper
        LQR" column.
    strategies : sequence of Strategy, optional
        A hand-made strategy set (the CSTR's paper rows); default: built from the plant,
        cost and families (:func:`comparisons.engine.strategies.default_strategies`).
    default_peers : bool, default True
        Whether the peers' rows are in the default set (the CSTR's default is the paper's 11 rows).
    notes : callable, optional
        ``notes(result) -> str``: text printed under the table (default: what the cost is).
    description : str
        One line for ``kncontrol compare --list``.
    plant_factory : callable, optional
        ``plant_factory(theta) -> kncontrol.Plant``: the plant for a parameter vector (same coordinates),
        for the robustness columns (``kncontrol compare --robustness``, :func:`kncontrol.robustness`).
    nominal_params : array_like (n_params,), optional
        The nominal parameters (with ``plant_factory``; both or neither).
    """

    plant: Any
    cost: Any
    families: Mapping
    x0_box: Any
    name: str | None = None
    table_cost: Any = None
    orbits: int = 12
    steps: int = 50
    m: int = 1000
    seed: int = 0
    synthesis_x0: Any = None
    paper: Mapping | None = None
    strategies: Any = None
    default_peers: bool = True
    notes: Callable | None = None
    description: str = ""
    plant_factory: Callable | None = None
    nominal_params: Any = None

    def __post_init__(self):
        from kncontrol.policies.family import PolicyFamily
        from kncontrol.systems.cost import QuadraticCost
        from kncontrol.systems.plant import Plant

        put = object.__setattr__
        if not isinstance(self.plant, Plant):
            raise TypeError(f"Benchmark: plant must be a kncontrol.Plant; got {type(self.plant).__name__}")
        nx, na = self.plant.n_states, self.plant.n_actions
        for nm in ("cost", "table_cost"):
            c = getattr(self, nm)
            if c is None and nm == "table_cost":
                continue
            if not isinstance(c, QuadraticCost):
                raise TypeError(f"Benchmark: {nm} must be a kncontrol.QuadraticCost; got {type(c).__name__}")
            c.check_dims(nx, na, f"Benchmark.{nm}")
        if not isinstance(self.families, Mapping):
            raise TypeError(f"Benchmark: families must be a dict of name -> PolicyFamily; "
                            f"got {type(self.families).__name__}")
        fams = {}
        for k, f in self.families.items():
            if not isinstance(k, str) or not _FAMILY_KEY.match(k):
                raise ValueError(f"Benchmark: family names must be letters, digits and '_' (they become "
                                 f"strategy keys); got {k!r}")
            if not isinstance(f, PolicyFamily):
                raise TypeError(f"Benchmark: families[{k!r}] must be a kncontrol.PolicyFamily; "
                                f"got {type(f).__name__}")
            if (f.n_states, f.n_actions) != (nx, na):
                raise ValueError(f"Benchmark: families[{k!r}] maps {f.n_states} states to {f.n_actions} actions; "
                                 f"the plant {self.plant.name!r} has {nx} states and {na} actions")
            fams[k] = f
        put(self, "families", fams)
        box = as_box(self.x0_box, "Benchmark.x0_box", nx)
        check_in_box(box.T, self.plant.x_bounds, "Benchmark.x0_box (its corners)")
        put(self, "x0_box", box)
        name = self.plant.name if self.name is None else self.name
        if not isinstance(name, str) or not _NAME.match(name):
            raise ValueError(f"Benchmark: name must be letters, digits, '_', '-' or '.' (it names the output "
                             f"folder); got {name!r}")
        put(self, "name", name)
        for nm in ("orbits", "steps", "m"):
            check_positive(getattr(self, nm), f"Benchmark.{nm}", integer=True)
        check_positive(self.seed, "Benchmark.seed", strict=False, integer=True)
        if self.synthesis_x0 is not None:
            X, _ = as_batch(self.synthesis_x0, "Benchmark.synthesis_x0", nx, allow_1d_as="point")
            check_in_box(X, self.plant.x_bounds, "Benchmark.synthesis_x0")
            put(self, "synthesis_x0", X)
        if self.paper is not None and not isinstance(self.paper, Mapping):
            raise TypeError(f"Benchmark: paper must be a dict key -> reference numbers or None; "
                            f"got {type(self.paper).__name__}")
        if self.notes is not None and not callable(self.notes):
            raise TypeError(f"Benchmark: notes must be callable notes(result) -> str or None; got {self.notes!r}")
        if self.strategies is not None:
            put(self, "strategies", tuple(self.strategies))
        if (self.plant_factory is None) != (self.nominal_params is None):
            raise ValueError("Benchmark: plant_factory and nominal_params go together (give both or neither); got "
                             f"plant_factory={self.plant_factory!r}, nominal_params={self.nominal_params!r}")
        if self.plant_factory is not None:
            if not callable(self.plant_factory):
                raise TypeError(f"Benchmark: plant_factory must be callable plant_factory(theta) -> Plant; "
                                f"got {type(self.plant_factory).__name__}")
            theta = np.asarray(self.nominal_params, dtype=float)
            if theta.ndim != 1 or theta.size == 0 or not np.all(np.isfinite(theta)):
                raise ValueError(f"Benchmark: nominal_params must be a non-empty 1-D array of finite numbers; "
                                 f"got {self.nominal_params!r}")
            put(self, "nominal_params", theta)

    # ---------------------------------------------------------------- states
    def initial_states(self, orbits: int | None = None, seed: int | None = None) -> np.ndarray:
        """The orbits' initial states: uniform in ``x0_box``, ``numpy.random.default_rng(seed)``.

        Examples
        --------
        >>> from comparisons import BENCHMARKS
        >>> X0 = BENCHMARKS["cstr"].initial_states(3)
        >>> X0.shape, bool(np.all(np.abs(X0) <= 0.25))
        ((3, 2), True)
        """
        orbits = self.orbits if orbits is None else orbits
        return initial_states(self.x0_box, orbits, self.seed if seed is None else seed)

    def synthesis_states(self, seed: int | None = None) -> np.ndarray:
        """``synthesis_x0``, or 50 states uniform in ``x0_box`` with seed ``seed + 10000``."""
        if self.synthesis_x0 is not None:
            return self.synthesis_x0
        seed = self.seed if seed is None else seed
        return initial_states(self.x0_box, N_SYNTHESIS_X0, seed + SYNTHESIS_SEED_OFFSET)

    @property
    def orbit_cost(self):
        """The :class:`~kncontrol.QuadraticCost` whose ``Q`` and ``R`` weigh the orbits (``table_cost`` or ``cost``)."""
        return self.cost if self.table_cost is None else self.table_cost

    def reference_cost(self, steps: int):
        """``sum_{t=0}^{steps} x_t'Q x_t + a_t'R a_t`` as a QuadraticCost (horizon ``steps + 1``, no
        terminal weight): the orbit cost, so that :func:`kncontrol.best_in_family` scores the
        same thing as the table."""
        from kncontrol.systems.cost import QuadraticCost

        c = self.orbit_cost
        return QuadraticCost.create(self.plant.n_states, self.plant.n_actions, Q=c.Q, R=c.R, Qf=0.0,
                                    horizon=steps + 1, discount=1.0)

    def summary(self) -> str:
        """One line: name, sizes and families."""
        fams = ", ".join(f"{k} ({f.n_params} par.)" for k, f in self.families.items()) or "none"
        return (f"{self.name}: {self.plant.n_states} states, {self.plant.n_actions} actions, horizon "
                f"{self.cost.horizon}; families {fams}; {self.orbits} orbits x {self.steps} steps, m = {self.m}")


# --------------------------------------------------------------- sources
@dataclass(frozen=True)
class BenchmarkSource:
    """How a worker process rebuilds a benchmark: ``("registry", name)``, ``("file", (path, function))``
    or ``("pickle", bytes)`` (:func:`comparisons.engine.targets.load_source` rebuilds it)."""

    kind: str
    ref: Any

    def key(self) -> tuple:
        """The key of the per-process cache of built benchmarks."""
        return (self.kind, self.ref if self.kind != "pickle" else hashlib.sha256(self.ref).hexdigest())

    def label(self) -> str:
        return {"registry": lambda: self.ref, "file": lambda: f"{self.ref[0]}:{self.ref[1]}",
                "pickle": lambda: "a pickled Benchmark"}[self.kind]()


_LOADED: dict = {}


def loaded(source: BenchmarkSource) -> Benchmark | None:
    """The benchmark this process already built from ``source``, or ``None``."""
    return _LOADED.get(source.key())


def source_of(benchmark: Benchmark) -> BenchmarkSource | None:
    """The benchmark's source, or a pickled copy, or ``None`` if it cannot leave this process."""
    src = getattr(benchmark, "_source", None)       # set by the registry and load_target, not a field:
    if src is not None:                              # dataclasses.replace() gives a copy without it
        return src
    try:
        blob = pickle.dumps(benchmark)
    except Exception:  # noqa: BLE001 - e.g. CasADi SX inside a PolicyFamily: run in this process
        return None
    return BenchmarkSource("pickle", blob)


def with_source(benchmark: Benchmark, source: BenchmarkSource) -> Benchmark:
    """Tag ``benchmark`` with its source, and remember it as this process's build of that source."""
    object.__setattr__(benchmark, "_source", source)
    _LOADED[source.key()] = benchmark
    return benchmark
