"""The roles every part of kncontrol plays: :class:`Controller` and :class:`PredictionModel`.

These protocols sit in the bottom layer, beside the shared helpers, because
:meth:`kncontrol.Plant.simulate`, :class:`kncontrol.ExplicitController`, every
MPC and the comparison engine use them. They are ``runtime_checkable``:
``isinstance(obj, Controller)`` checks that the members exist (not their
signatures), so no code needs ``hasattr`` probing.

- :class:`Controller`: anything that acts, ``controller(x) -> a`` — explicit
  laws, LQR, every MPC and Koopman MPC. Its solve statistics live in a
  :class:`ControllerStats` on the side.
- :class:`PredictionModel`: anything an MPC can predict with — the true
  :class:`~kncontrol.Plant` or a learned
  :class:`~kncontrol.InputStateKoopman` — with box bounds, ``step(x, a)`` and
  ``linearize()``.
"""
from __future__ import annotations

import abc
from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = ["COST_MODEL_MEMBERS", "Controller", "ControllerStats", "CostModel", "PolicyFamilyType", "PredictionModel",
           "is_cost_model"]


@runtime_checkable
class ControllerStats(Protocol):
    """What a controller did: steps, failed solves, fallbacks, timings and iterations.

    Every controller keeps one as ``controller.stats`` and appends one record per call through
    :meth:`record`; ``clear()`` forgets them. It also behaves as the sequence of its per-step records
    (``len(stats)``, ``stats[-1]``, iteration), each a dict with at least ``step``, ``success``,
    ``time_s``, ``iterations`` and ``fallback``. Two implementations:
    :class:`~kncontrol.policies.stats.SolveStats` (a record dict per call: the MPCs, LQR, the peers) and
    :class:`~kncontrol.LawStats` (counters: explicit laws). ``isinstance(obj, ControllerStats)`` checks
    that the members exist.

    Attributes
    ----------
    records : list of dict
        The per-call records.
    steps, failures, fallbacks, iterations : int
        Calls recorded, failed solves, calls a fallback answered, total solver iterations.
    times_s : ndarray
        Each call's wall-clock seconds.
    median_time_s, max_time_s : float
        ``nan`` before the first call.

    Methods
    -------
    record(*, time_s, iterations=0, success=True, fallback=None, status="", **extra)
        Append the record of one call and return it.
    clear()
        Forget every record.
    fallback_counts()
        ``{fallback name: calls}``.
    to_dict()
        The aggregates as plain numbers (times ``None`` when there are none).
    """

    records: list

    def record(self, *, time_s: float, iterations: int = 0, success: bool = True,
               fallback: str | None = None, status: str = "", **extra: Any) -> dict:
        """Append the record of one call and return it.

        Parameters
        ----------
        time_s : float
            Wall-clock seconds the call took.
        iterations : int, default=0
            Solver iterations of the call (0 for a law without a solver).
        success : bool, default=True
            Whether the call's solve succeeded.
        fallback : str or None, default=None
            The fallback used after a failed solve (``"shift"``, ``"lqr"``, ``"zero"``), or ``None``.
        status : str, default=""
            The solver's status message.
        **extra
            Further items stored in the record as given.
        """
        ...

    def clear(self) -> None: ...

    def __len__(self) -> int: ...

    def __iter__(self): ...

    def __getitem__(self, i): ...

    steps: int
    failures: int
    fallbacks: int
    iterations: int
    times_s: np.ndarray
    median_time_s: float
    max_time_s: float

    def fallback_counts(self) -> dict: ...

    def to_dict(self) -> dict: ...


@runtime_checkable
class Controller(Protocol):
    """Anything that acts on a plant: ``controller(x) -> a``.

    Attributes
    ----------
    n_states, n_actions : int
        Sizes of the state it reads and the action it returns.
    name : str
        A short label (used in tables and logs).
    supports_batch : bool
        Whether ``controller(X)`` with ``X`` of shape ``(n, n_states)`` returns
        ``(n, n_actions)`` in one call. Otherwise callers loop over states.
    stats : ControllerStats
        Solve statistics of the calls since the last ``reset()``.

    Methods
    -------
    __call__(x)
        The action at state ``x`` (shape ``(n_states,)`` -> ``(n_actions,)``).
    reset()
        Forget warm starts, plans and statistics: the next call behaves as the first.
    """

    n_states: int
    n_actions: int
    name: str
    supports_batch: bool
    stats: ControllerStats

    def __call__(self, x) -> np.ndarray:
        """The action for the state ``x``.

        Parameters
        ----------
        x : array_like, shape (n_states,)
            The state (a controller with ``supports_batch`` also takes ``(n, n_states)``).
        """
        ...

    def reset(self) -> None: ...


@runtime_checkable
class PredictionModel(Protocol):
    """Anything an MPC can predict with: the true plant or a learned surrogate.

    Attributes
    ----------
    n_states, n_actions : int
    x_bounds, a_bounds : ndarray, shape ``(n, 2)``
        Box bounds of states and actions (``[low, high]`` rows).
    dt : float
        Sampling time.

    Methods
    -------
    step(x, a)
        The successor state ``f(x, a)``.
    linearize()
        A :class:`~kncontrol.Linearization` at the model's equilibrium.
    """

    n_states: int
    n_actions: int
    x_bounds: np.ndarray
    a_bounds: np.ndarray
    dt: float

    def step(self, x, a) -> np.ndarray:
        """The successor state ``f(x, a)``.

        Parameters
        ----------
        x : array_like, shape (n_states,) or (n, n_states)
            State(s).
        a : array_like, shape (n_actions,) or (n, n_actions)
            Action(s), one per state.
        """
        ...

    def linearize(self): ...


class PolicyFamilyType(abc.ABC):
    """The nominal type of a policy family: :class:`~kncontrol.PolicyFamily` registers as one.

    Code that only checks that it was given a family, or rebuilds one from its ``to_dict``
    (:class:`~kncontrol.ExplicitController`), goes through this type, so it need not import the module
    that builds families, which builds explicit controllers (``PolicyFamily.fixed``): the two modules
    import in one direction only.

    Examples
    --------
    >>> from kncontrol import PolicyFamily
    >>> fam = PolicyFamily.linear(1, [(-1, 1)])
    >>> isinstance(fam, PolicyFamilyType), isinstance(object(), PolicyFamilyType)
    (True, False)
    >>> PolicyFamilyType.from_dict(fam.to_dict()).name == fam.name
    True
    """

    _family_class = None

    @classmethod
    def register_family(cls, family_class):
        """Register ``family_class`` as the policy family type (and the one :meth:`from_dict` builds).

        Parameters
        ----------
        family_class : type
            The policy family class.
        """
        cls.register(family_class)
        cls._family_class = family_class
        return family_class

    @classmethod
    def from_dict(cls, d: dict):
        """The registered family class's ``from_dict(d)``.

        Parameters
        ----------
        d : dict
            The output of the family's ``to_dict()``.
        """
        return cls._family_class.from_dict(d)


@runtime_checkable
class CostModel(Protocol):
    """A fitted model that predicts policies' accumulated costs: what :func:`~kncontrol.synthesize` asks of it.

    Both operators implement it (:class:`~kncontrol.KoopmanNemytskii`, :class:`~kncontrol.InputStateKoopman`);
    the synthesis layer asks these members instead of testing the model's class.

    Attributes
    ----------
    policy_indexed : bool
        ``True`` when the model is indexed by a family's policy parameters (its inputs are ``v``);
        ``False`` when a family is composed with an action-indexed operator.
    formulations : tuple of str
        The formulations ``evaluate`` runs.
    predicts_cost_std : bool
        Whether ``evaluate(..., return_std=True)`` and ``cost_ensemble`` are offered.

    Methods
    -------
    evaluate(cost, V, X0, family=None, ...)
        Predicted accumulated costs ``(n_policies, n_x0)``.
    resolve_formulation(horizon)
        The formulation ``evaluate(formulation="auto")`` runs at that horizon.
    support_count(v)
        How many snapshots the policy kernel sees at ``v`` (``None``: no policy kernel).
    spectral_radius(v)
        The lifted propagator's spectral radius for ``v`` (``None``: not defined for the model).
    """

    policy_indexed: bool
    formulations: tuple
    predicts_cost_std: bool

    def evaluate(self, cost, V, X0, family=None, **options) -> np.ndarray:
        """Predicted accumulated costs ``(n_policies, n_x0)``.

        Parameters
        ----------
        cost : QuadraticCost
            The accumulated cost to predict.
        V : array_like, shape (n_policies, n_params)
            Policy parameters.
        X0 : array_like, shape (n_x0, n_states)
            Initial states.
        family : PolicyFamily or None, default=None
            The policy family (``None``: the one the model was fitted with).
        **options
            The model's further keywords (``formulation``, ``batch_size``, ...).
        """
        ...

    def resolve_formulation(self, horizon: int) -> str:
        """The formulation ``evaluate(formulation="auto")`` runs at that horizon.

        Parameters
        ----------
        horizon : int
            The cost horizon.
        """
        ...

    def support_count(self, v):
        """How many snapshots the policy kernel sees at ``v`` (``None``: no policy kernel).

        Parameters
        ----------
        v : array_like, shape (n_params,)
            Policy parameters.
        """
        ...

    def spectral_radius(self, v):
        """The lifted propagator's spectral radius for ``v`` (``None``: not defined for the model).

        Parameters
        ----------
        v : array_like, shape (n_params,)
            Policy parameters.
        """
        ...


#: The members of :class:`CostModel`, for a check on the class (``isinstance`` on a runtime protocol reads
#: each member on the instance, and an unfitted estimator's fitted properties raise).
COST_MODEL_MEMBERS = ("policy_indexed", "formulations", "predicts_cost_std", "evaluate", "resolve_formulation",
                      "support_count", "spectral_radius")


def is_cost_model(model) -> bool:
    """Whether ``model``'s class has every member of :class:`CostModel` (fitted or not).

    Parameters
    ----------
    model : object
        The model to check.

    Examples
    --------
    >>> from kncontrol import InputStateKoopman, KoopmanNemytskii
    >>> is_cost_model(KoopmanNemytskii()), is_cost_model(InputStateKoopman()), is_cost_model("model")
    (True, True, False)
    """
    return all(hasattr(type(model), name) for name in COST_MODEL_MEMBERS)
