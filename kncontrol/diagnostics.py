"""Accuracy diagnostics of a learned operator against the true plant (paper §4.3).

Each function takes a fitted model and independently simulated truth, and
returns plain numbers or arrays, so that studies and tests share them.
"""
from __future__ import annotations

import numpy as np

__all__ = ["single_step_rmse", "sector_bound", "multistep_errors", "cost_prediction_errors",
           "true_costs"]


def single_step_rmse(model, test) -> float:
    """RMSE of one-step predictions on test snapshots ``(x, v, y)``."""
    err = model.predict(test.x, test.inputs) - test.y
    return float(np.sqrt(np.mean(np.sum(err ** 2, axis=1))))


def sector_bound(model, test, percentile: float = 99.0, min_norm: float = 1e-3) -> dict:
    """Estimate ``c`` in ``|x_hat+ - x+| <= c |x|`` (Theorem 4.1): max and percentile ratio.

    States with ``|x| < min_norm`` are left out of the ratio (both sides vanish).
    """
    err = np.linalg.norm(model.predict(test.x, test.inputs) - test.y, axis=1)
    nx = np.linalg.norm(test.x, axis=1)
    keep = nx >= min_norm
    ratio = err[keep] / nx[keep]
    return {"max": float(ratio.max()), f"p{percentile:g}": float(np.percentile(ratio, percentile)),
            "n": int(keep.sum())}


def multistep_errors(model, plant, family, X0, V, times) -> dict:
    """``|x_hat_t - x_t|`` for each ``t`` in ``times``, by the operator recursion.

    Returns ``{t: errors (n,)}`` for paired ``(X0[i], V[i])``.
    """
    T = int(max(times))
    pred = model.rollout(X0, V, T)
    truth = np.empty_like(pred)
    truth[:, 0] = X0
    x = X0.copy()
    for t in range(T):
        x = plant.step_unchecked(x, family.eval_unchecked(x, V))
        truth[:, t + 1] = x
    return {int(t): np.linalg.norm(pred[:, t] - truth[:, t], axis=1) for t in times}


def true_costs(plant, family, cost, V, X0) -> np.ndarray:
    """The accumulated cost of each policy from each initial state, by simulating the true plant.

    Vectorised over policies × states: shape ``(n_policies, n_x0)``.
    """
    V = np.atleast_2d(np.asarray(V, float))
    X0 = np.atleast_2d(np.asarray(X0, float))
    n_p, n0 = V.shape[0], X0.shape[0]
    X = np.tile(X0, (n_p, 1))
    Vr = np.repeat(V, n0, axis=0)
    T = cost.horizon
    states = np.empty((X.shape[0], T + 1, plant.n_states))
    actions = np.empty((X.shape[0], T, plant.n_actions))
    states[:, 0] = X
    for t in range(T):
        a = family.eval_unchecked(states[:, t], Vr)
        actions[:, t] = a
        states[:, t + 1] = plant.step_unchecked(states[:, t], a)
    return cost.of_trajectory(states, actions).reshape(n_p, n0)


def cost_prediction_errors(model, plant, family, cost, V, X0) -> dict:
    """Predicted against true accumulated cost on the grid ``V x X0`` (arrays ``(n_policies, n_x0)``)."""
    pred = model.evaluate(cost, V, X0, family=family)
    true = true_costs(plant, family, cost, V, X0)
    err = pred - true
    return {"predicted": pred, "true": true,
            "max_abs_error": float(np.max(np.abs(err))),
            "rmse": float(np.sqrt(np.mean(err ** 2))),
            "max_rel_error": float(np.max(np.abs(err) / np.maximum(np.abs(true), 1e-12))),
            "mean_cost_max_rel_error": float(np.max(np.abs(pred.mean(1) / true.mean(1) - 1)))}
