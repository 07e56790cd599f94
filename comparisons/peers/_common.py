"""What every peer pipeline shares: input checks, the controller wrapper, initial states.

Only public kncontrol names are used here (the library's private helpers move
between releases).
"""
from __future__ import annotations

import numbers

import numpy as np

from kncontrol import KNControlError, Plant, PolicyFamily, QuadraticCost, Snapshots

__all__ = ["PeerInputError", "PeerController", "check_plant_cost", "check_family", "check_snapshots",
           "check_int", "check_real", "check_seed", "initial_states", "peer_states", "import_peer"]


class PeerInputError(KNControlError, ValueError):
    """A peer pipeline was given an argument it cannot use (named in the message)."""


def import_peer(module: str, extra: str = "peers"):
    """Import a peer library, or say which extra installs it."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise ImportError(f"the peer pipelines need {module!r}: pip install 'kncontrol[{extra}]' "
                          f"({type(exc).__name__}: {exc})") from exc


def check_plant_cost(plant, cost, where: str) -> None:
    """``plant`` a kncontrol Plant and ``cost`` a QuadraticCost of its sizes."""
    if not isinstance(plant, Plant):
        raise TypeError(f"{where}: plant must be a kncontrol Plant; got {type(plant).__name__}")
    if not isinstance(cost, QuadraticCost):
        raise TypeError(f"{where}: cost must be a kncontrol QuadraticCost; got {type(cost).__name__}")
    if (cost.n_states, cost.n_actions) != (plant.n_states, plant.n_actions):
        raise PeerInputError(f"{where}: cost is for {cost.n_states} states and {cost.n_actions} actions; "
                             f"plant {plant.name!r} has {plant.n_states} and {plant.n_actions}")


def check_family(plant, family, where: str, *, required: bool = True):
    """``family`` a PolicyFamily mapping the plant's states to its actions (or ``None`` if allowed)."""
    if family is None:
        if required:
            raise PeerInputError(f"{where}: family is required (its parameters are what this peer tunes); "
                                 "got None")
        return None
    if not isinstance(family, PolicyFamily):
        raise TypeError(f"{where}: family must be a kncontrol PolicyFamily or None; got {type(family).__name__}")
    if (family.n_states, family.n_actions) != (plant.n_states, plant.n_actions):
        raise PeerInputError(f"{where}: family {family.name!r} maps {family.n_states} states to "
                             f"{family.n_actions} actions; plant {plant.name!r} has {plant.n_states} "
                             f"states and {plant.n_actions} actions")
    return family


def check_snapshots(plant, snapshots, where: str, *, minimum: int = 2) -> Snapshots:
    """Snapshots of the plant's sizes with at least ``minimum`` finite rows."""
    if snapshots is None:
        raise PeerInputError(f"{where}: snapshots are required (the data the model is identified from); "
                             "got None. Pass e.g. kncontrol.sample_snapshots(plant, family, m, seed=0)")
    if not isinstance(snapshots, Snapshots):
        raise TypeError(f"{where}: snapshots must be kncontrol Snapshots; got {type(snapshots).__name__}")
    if snapshots.x.shape[1] != plant.n_states or snapshots.a.shape[1] != plant.n_actions:
        raise PeerInputError(f"{where}: snapshots have {snapshots.x.shape[1]} states and "
                             f"{snapshots.a.shape[1]} actions; plant {plant.name!r} has {plant.n_states} "
                             f"and {plant.n_actions}")
    if snapshots.n < minimum:
        raise PeerInputError(f"{where}: snapshots must hold at least {minimum} rows; got {snapshots.n}")
    for nm in ("x", "a", "y"):
        if not np.all(np.isfinite(getattr(snapshots, nm))):
            raise PeerInputError(f"{where}: snapshots.{nm} holds non-finite values")
    return snapshots


def check_int(value, name: str, where: str, *, minimum: int = 1) -> int:
    """An integer ``>= minimum`` (booleans refused)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{where}: {name} must be an integer >= {minimum}; got {type(value).__name__} {value!r}")
    if value < minimum:
        raise PeerInputError(f"{where}: {name} must be an integer >= {minimum}; got {value!r}")
    return int(value)


def check_real(value, name: str, where: str, *, positive: bool = True, strict: bool = True) -> float:
    """A finite real number (``> 0``, or ``>= 0`` with ``strict=False``, when ``positive``)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not np.isfinite(value):
        raise TypeError(f"{where}: {name} must be a finite real number; got {type(value).__name__} {value!r}")
    if positive and (value <= 0 if strict else value < 0):
        raise PeerInputError(f"{where}: {name} must be {'>' if strict else '>='} 0; got {value!r}")
    return float(value)


def check_seed(seed, where: str) -> int:
    return check_int(seed, "seed", where, minimum=0)


def initial_states(box, n: int, seed: int) -> np.ndarray:
    """``n`` initial states uniform in ``box`` (rows ``[lo, hi]``), ``numpy.random.default_rng(seed)``.

    The one draw of initial states in ``comparisons/``: :meth:`comparisons.Benchmark.initial_states`,
    the studies, the timing benchmarks and the peers' defaults all call it (this module is the bottom
    of the experiments layer).

    Examples
    --------
    >>> X = initial_states(np.array([[-0.25, 0.25], [-0.25, 0.25]]), 3, 0)
    >>> bool(np.all(X == np.random.default_rng(0).uniform(-0.25, 0.25, (3, 2))))
    True
    """
    box = np.asarray(box, dtype=float)
    return np.random.default_rng(seed).uniform(box[:, 0], box[:, 1], (n, box.shape[0]))


def peer_states(plant, x0, where: str, *, n_x0: int = 12, seed: int = 0) -> np.ndarray:
    """``x0`` as an ``(n, n_states)`` array inside the plant's box, or ``n_x0`` seeded uniform draws of it."""
    if x0 is None:
        return initial_states(plant.x_bounds, check_int(n_x0, "n_x0", where), seed)
    try:
        X0 = np.array(x0, dtype=float, ndmin=2)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{where}: x0 must be an array of initial states (n, {plant.n_states}); "
                        f"got {type(x0).__name__}") from exc
    if X0.ndim != 2 or X0.shape[1] != plant.n_states or X0.shape[0] == 0:
        raise PeerInputError(f"{where}: x0 must have shape (n, {plant.n_states}) with n >= 1; got {np.shape(x0)}")
    lo, hi = plant.x_bounds[:, 0], plant.x_bounds[:, 1]
    if not np.all(np.isfinite(X0)) or np.any((X0 < lo) | (X0 > hi)):
        raise PeerInputError(f"{where}: x0 must be finite and inside the plant's state box "
                             f"{plant.x_bounds.tolist()}")
    return X0


class PeerController:
    """A peer's feedback ``controller(x) -> a`` with the attributes the benchmark engine reads.

    Parameters
    ----------
    law : callable
        ``law(x) -> a`` for one state ``(n_states,)``; if ``supports_batch`` also
        for a batch ``(n, n_states) -> (n, n_actions)``.
    name : str
    n_states, n_actions : int
    supports_batch : bool
        Whether :meth:`kncontrol.Plant.simulate` may call it on a whole batch.
    reset : callable, optional
        Called by :meth:`reset` (an MPC's warm start is dropped there).
    inner : object, optional
        The wrapped object (an ``ExplicitController``, an MPC, ...), for inspection.
    """

    def __init__(self, law, name: str, n_states: int, n_actions: int, *, supports_batch: bool = False,
                 reset=None, inner=None):
        self._law = law
        self.name = str(name)
        self.n_states, self.n_actions = int(n_states), int(n_actions)
        self.supports_batch = bool(supports_batch)
        self._reset = reset
        self.inner = inner

    def __call__(self, x):
        return self._law(x)

    def reset(self) -> None:
        """Forget any state kept between calls (warm starts); a no-op for static laws."""
        if self._reset is not None:
            self._reset()

    def __repr__(self) -> str:
        return f"PeerController({self.name!r}, n_states={self.n_states}, n_actions={self.n_actions})"
