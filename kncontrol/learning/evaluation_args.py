"""One argument check for both operators' ``evaluate``, and their defaults in one table.

:meth:`~kncontrol.KoopmanNemytskii.evaluate` (policy-indexed: ``V`` holds a family's parameters and the
operator is fitted on them) and :meth:`~kncontrol.InputStateKoopman.evaluate` (action-indexed: the
family is composed with the operator) take the same arguments. :func:`check_evaluate_args` checks them
in one order and returns them resolved; what differs between the two operators is declared in
:data:`EVALUATE_DEFAULTS`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kncontrol._params import Interval, Options, check_arguments, check_is_fitted
from kncontrol._validation import as_batch
from kncontrol.learning._common import (ACTION_COST_READINGS, EVALUATE_METHODS, FORMULATIONS, METHOD_ALIASES,
                                        resolve_batch_size, resolve_method)
from kncontrol.systems.cost import QuadraticCost

__all__ = ["EVALUATE_CONSTRAINTS", "EVALUATE_DEFAULTS", "EvaluateArgs", "check_evaluate_args"]

#: Both operators' ``evaluate`` checks, declared once (``@declare_params(EVALUATE_CONSTRAINTS)`` on each method,
#: and :func:`check_evaluate_args` for a direct call); the family, ``V`` and ``X0`` depend on the model.
EVALUATE_CONSTRAINTS = {
    "cost": [QuadraticCost], "action_cost": [Options(ACTION_COST_READINGS), None],
    "batch_size": [None, Interval(int, 0, None, closed="neither")], "progress": ["boolean"],
    "method": [Options(EVALUATE_METHODS + tuple(METHOD_ALIASES))], "formulation": [Options(FORMULATIONS)],
    "return_std": ["boolean"],
}

#: ``evaluate``'s defaults, by what the operator is indexed by (``model.policy_indexed``):
#:
#: - ``batch_size``: policies per block when ``batch_size=None``. The Koopman–Nemytskii recursion
#:   shares one kernel vector per policy over all initial states, so its blocks are large; the
#:   composed input–state recursion carries an ``m``-vector per (policy, state) pair.
#: - ``lifted_action_cost``: how ``r(u(x_t))``, ``t >= 1``, is read by the lifted formulation when
#:   ``action_cost=None``: the operator's prediction of the observable ``u(. | v)`` (the paper's kernel
#:   quadratic form) for the Koopman–Nemytskii operator, and the action fed to the model for the
#:   input–state one. Relift always reads ``"plugin"``.
#: - ``family_from_fit``: whether ``family=None`` means the family given to ``fit``.
#:
#: Both operators report non-finite predicted costs with a :class:`~kncontrol.NonFiniteCostWarning`.
EVALUATE_DEFAULTS = {
    True: {"batch_size": 256, "lifted_action_cost": "observable", "family_from_fit": True},
    False: {"batch_size": 64, "lifted_action_cost": "plugin", "family_from_fit": False},
}


@dataclass(frozen=True)
class EvaluateArgs:
    """``evaluate``'s arguments, checked: the cost, the family, ``V (n_p, n_params)``, ``X0 (n_x0, n_states)``,
    the action-cost reading (``None``: the default of :data:`EVALUATE_DEFAULTS`, resolved by the formulation),
    the canonical method, the formulation as asked (``"auto"`` is resolved by the model) and the block size."""

    cost: object
    family: object
    V: np.ndarray
    X0: np.ndarray
    action_cost: str | None
    method: str
    formulation: str
    batch_size: int


def check_evaluate_args(model, cost, V, X0, family, action_cost, batch_size, method, formulation) -> EvaluateArgs:
    """Check ``evaluate``'s arguments for ``model`` (either operator) and return them resolved.

    Every failure is a ``TypeError`` or ``ValueError`` naming the argument, what was expected and what
    came in; an unfitted model is a :class:`~kncontrol.NotFittedError`.

    Examples
    --------
    >>> from kncontrol import KoopmanNemytskii, QuadraticCost, sample_snapshots
    >>> from models import tank
    >>> p, f = tank.plant(), tank.policy_family()
    >>> model = KoopmanNemytskii(scales="sparsity", regularization=1e-8).fit(sample_snapshots(p, f, 60, seed=0),
    ...                                                                    family=f)
    >>> a = check_evaluate_args(model, QuadraticCost.create(1, 1, horizon=5), [[0.1]], [1.0], None, None, None,
    ...                         "batched", "auto")
    >>> a.V.shape, a.X0.shape, a.method, a.batch_size, a.family is f
    ((1, 1), (1, 1), 'batched', 256, True)
    >>> check_evaluate_args(model, QuadraticCost.create(1, 1, horizon=5), [[0.1]], [1.0], None, "exact", None,
    ...                     "auto", "auto")
    Traceback (most recent call last):
    ...
    ValueError: action_cost must be one of ('observable', 'plugin') or None; got 'exact'
    """
    from kncontrol.policies.family import PolicyFamily

    check_is_fitted(model)
    check_arguments(EVALUATE_CONSTRAINTS, {"cost": cost, "action_cost": action_cost, "batch_size": batch_size,
                                           "method": method, "formulation": formulation})
    indexed = bool(model.policy_indexed)
    defaults = EVALUATE_DEFAULTS[indexed]
    if family is None and defaults["family_from_fit"]:
        family = model.family_
    if family is None:
        raise ValueError("evaluate needs the policy family: pass family= here or to fit()" if indexed else
                         "evaluate needs the policy family to compose with the input-state model: pass family=")
    if not isinstance(family, PolicyFamily):
        raise TypeError(f"family must be a PolicyFamily; got {type(family).__name__}")
    if indexed and family.n_params != model.n_inputs_:
        raise ValueError(f"family {family.name!r} has {family.n_params} parameters; "
                         f"the model was fitted on {model.n_inputs_}")
    if not indexed and (family.n_states != model.n_states_ or family.n_actions != model.n_inputs_):
        raise ValueError(f"family {family.name!r} maps {family.n_states} states to {family.n_actions} "
                         f"actions; the model has {model.n_states_} states and {model.n_inputs_} actions")
    cost.check_dims(model.n_states_, family.n_actions, "evaluate")
    method = resolve_method(method)
    batch_size = resolve_batch_size(batch_size, defaults["batch_size"])
    Vb = family.check_params(V, "V")
    X0b, _ = as_batch(X0, "X0", model.n_states_, allow_1d_as="point")
    return EvaluateArgs(cost, family, Vb, X0b, action_cost, method, formulation, int(batch_size))
