"""Argument checks shared by LQR and the MPC controllers.

Every error names the argument, what was expected and what came in, and
subclasses a built-in (``TypeError`` or ``ValueError``).
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from kncontrol._validation import check_no_kwargs
from kncontrol.protocols import PredictionModel
from kncontrol.systems.cost import QuadraticCost
from kncontrol.systems.plant import Plant

__all__ = ["check_definite", "check_horizon", "check_iterations", "check_plant", "check_prediction_model",
           "check_weights", "describe_model", "resolve_cost", "validate_options"]


def check_horizon(horizon) -> int:
    """A prediction horizon: an integer >= 1.

    Examples
    --------
    >>> check_horizon(5)
    5
    >>> check_horizon(0)
    Traceback (most recent call last):
    ...
    ValueError: horizon must be an integer >= 1; got 0
    """
    if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)):
        raise TypeError(f"horizon must be an integer >= 1; got {horizon!r}")
    if horizon < 1:
        raise ValueError(f"horizon must be an integer >= 1; got {horizon!r}")
    return int(horizon)


def check_iterations(value, name: str):
    """An iteration limit: an integer >= 1, or ``None`` (the solver's default).

    Examples
    --------
    >>> check_iterations(None, "max_iter"), check_iterations(3, "max_iter")
    (None, 3)
    >>> check_iterations(0, "max_iter")
    Traceback (most recent call last):
    ...
    ValueError: max_iter must be an integer >= 1 or None; got 0
    """
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be an integer >= 1 or None; got {value!r}")
    return int(value)


def check_definite(M: np.ndarray, name: str) -> np.ndarray:
    """``M`` (a symmetric PSD matrix) if it is positive definite; else ``ValueError``.

    Examples
    --------
    >>> check_definite(np.zeros((1, 1)), "R")
    Traceback (most recent call last):
    ...
    ValueError: R must be positive definite; its smallest eigenvalue is 0
    """
    ev = float(np.linalg.eigvalsh(M).min())
    if ev <= 1e-12 * max(1.0, float(np.abs(M).max())):
        raise ValueError(f"{name} must be positive definite; its smallest eigenvalue is {ev:.3g}")
    return M


def check_weights(Q, R, n_states: int, n_actions: int):
    """LQR weights: ``Q`` ``(n_states, n_states)`` symmetric PSD, ``R`` ``(n_actions, n_actions)`` PD.

    A scalar stands for a multiple of the identity. Shapes, symmetry and
    semidefiniteness are checked by :meth:`QuadraticCost.create`.

    Examples
    --------
    >>> Q, R = check_weights(2.0, 1.0, 2, 1)
    >>> Q.tolist(), R.tolist()
    ([[2.0, 0.0], [0.0, 2.0]], [[1.0]])
    """
    weights = QuadraticCost.create(n_states, n_actions, Q=Q, R=R, horizon=1)
    return weights.Q, check_definite(weights.R, "R")


def check_plant(plant) -> Plant:
    """``plant`` if it is a :class:`~kncontrol.Plant`; else ``TypeError``."""
    if not isinstance(plant, Plant):
        raise TypeError(f"plant must be a kncontrol.Plant; got {type(plant).__name__}")
    return plant


def check_prediction_model(model, name: str = "plant"):
    """``model`` if it is a :class:`~kncontrol.protocols.PredictionModel` (a Plant or a fitted surrogate)."""
    if not isinstance(model, PredictionModel):
        raise TypeError(f"{name} must be a kncontrol.Plant or another PredictionModel (n_states, n_actions, "
                        f"x_bounds, a_bounds, dt, step, linearize), e.g. a fitted InputStateKoopman; "
                        f"got {type(model).__name__}")
    return model


def describe_model(model) -> str:
    """A short label of a prediction model: a plant's name, else its type."""
    return model.name if isinstance(model, Plant) else type(model).__name__


def resolve_cost(cost, model, horizon) -> QuadraticCost:
    """Check ``cost`` against ``model`` and override its horizon if ``horizon`` is given."""
    if not isinstance(cost, QuadraticCost):
        raise TypeError(f"cost must be a kncontrol.QuadraticCost; got {type(cost).__name__}")
    cost.check_dims(model.n_states, model.n_actions, "cost")
    if np.linalg.eigvalsh(cost.R).min() <= 0:
        raise ValueError("cost.R must be positive definite for a well-posed MPC problem; "
                         f"its eigenvalues are {np.linalg.eigvalsh(cost.R).tolist()}")
    h = cost.horizon if horizon is None else check_horizon(horizon)
    return cost if h == cost.horizon else replace(cost, horizon=h)


def validate_options(options: dict, where: str, allowed) -> None:
    """Unknown options are a ``TypeError`` naming them and the allowed ones."""
    check_no_kwargs(options, where, allowed)
