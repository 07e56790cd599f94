"""Accuracy diagnostics of a learned operator against the true plant (paper §4.3).

Each function takes a fitted model and independently simulated truth, and
returns plain numbers or arrays, so that studies and tests share them.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kncontrol._results import Result

__all__ = ["SectorBound", "single_step_rmse", "sector_bound", "multistep_errors", "cost_prediction_errors",
           "true_costs", "lifted_spectral_radius"]


def single_step_rmse(model, test) -> float:
    """RMSE of one-step predictions on test snapshots ``(x, v, y)``.

    Parameters
    ----------
    model : KoopmanNemytskii
        A fitted model.
    test : Snapshots
        Test snapshots.

    Examples
    --------
    A stand-in model off by ``(0.03, 0.04)`` everywhere has RMSE ``0.05``:

    >>> from kncontrol import sample_open_loop
    >>> from models import cstr
    >>> p = cstr.plant()
    >>> test = sample_open_loop(p, 50, seed=1)
    >>> class Offset:
    ...     def predict(self, x, a):
    ...         return p.step(x, a) + np.array([0.03, 0.04])
    >>> round(single_step_rmse(Offset(), test), 12)
    0.05

    A fitted model, against the formula:

    >>> from kncontrol import KoopmanNemytskii, sample_snapshots
    >>> from models import tank
    >>> p, f = tank.plant(), tank.policy_family()
    >>> model = KoopmanNemytskii(scales="sparsity", regularization=1e-8).fit(
    ...     sample_snapshots(p, f, 200, method="sobol", seed=0), family=f)
    >>> test = sample_snapshots(p, f, 100, seed=5)
    >>> err = model.predict(test.x, test.v) - test.y
    >>> bool(np.isclose(single_step_rmse(model, test), np.sqrt(np.mean(err[:, 0] ** 2))))
    True
    """
    err = model.predict(test.x, test.inputs) - test.y
    return float(np.sqrt(np.mean(np.sum(err ** 2, axis=1))))


@dataclass(frozen=True)
class SectorBound(Result):
    """The ratio ``|x_hat+ - x+| / |x|`` over the test states (:func:`sector_bound`).

    Attributes
    ----------
    max : float
        Its largest value: the estimate of ``c``.
    quantile : float
        Its ``percentile``-th percentile.
    percentile : float
        The percentile asked for.
    n : int
        States in the ratio (``|x| >= min_norm``).
    """

    max: float
    quantile: float
    percentile: float
    n: int


def sector_bound(model, test, percentile: float = 99.0, min_norm: float = 1e-3) -> SectorBound:
    """Estimate ``c`` in ``|x_hat+ - x+| <= c |x|`` (Theorem 4.1): max and percentile ratio.

    States with ``|x| < min_norm`` are left out of the ratio (both sides vanish).

    Parameters
    ----------
    model : KoopmanNemytskii
        A fitted model.
    test : Snapshots
        Test snapshots.
    percentile : float, default=99.0
        Percentile of the ratio reported.
    min_norm : float, default=0.001
        States with a smaller norm are left out.

    Examples
    --------
    A stand-in model with error exactly ``x / 2`` has ``c = 1/2``; the state
    at the origin is left out:

    >>> from kncontrol import Snapshots
    >>> X = np.array([[0.0], [0.5], [-1.0], [2.0]])
    >>> test = Snapshots(X, np.zeros((4, 1)), np.zeros((4, 1)), X)      # x+ = x
    >>> class HalfOff:
    ...     def predict(self, x, v):
    ...         return 1.5 * x
    >>> sector_bound(HalfOff(), test)
    SectorBound(max=0.5, quantile=0.5, percentile=99.0, n=3)
    """
    err = np.linalg.norm(model.predict(test.x, test.inputs) - test.y, axis=1)
    nx = np.linalg.norm(test.x, axis=1)
    keep = nx >= min_norm
    ratio = err[keep] / nx[keep]
    return SectorBound(float(ratio.max()), float(np.percentile(ratio, percentile)), float(percentile),
                       int(keep.sum()))


def multistep_errors(model, plant, family, X0, V, times) -> dict:
    """``|x_hat_t - x_t|`` for each ``t`` in ``times``, by the operator recursion.

    Returns ``{t: errors (n,)}`` for paired ``(X0[i], V[i])``.

    Parameters
    ----------
    model : KoopmanNemytskii
        A fitted model.
    plant : Plant
        The true plant.
    family : PolicyFamily
        The policy family.
    X0 : array_like, shape (n, n_states)
        Initial states.
    V : array_like, shape (n, n_params)
        Policy parameters, paired with ``X0``.
    times : sequence of int
        Steps at which the error is measured.

    Examples
    --------
    Against :meth:`~kncontrol.KoopmanNemytskii.rollout` and closed-loop
    simulations of the true plant, one per pair:

    >>> from kncontrol import KoopmanNemytskii, sample_snapshots
    >>> from models import tank
    >>> p, f = tank.plant(), tank.policy_family()
    >>> model = KoopmanNemytskii(scales="sparsity", regularization=1e-8).fit(
    ...     sample_snapshots(p, f, 200, method="sobol", seed=0), family=f)
    >>> X0, V = np.array([[1.0], [-1.5], [0.5]]), np.array([[0.2], [-0.5], [0.8]])
    >>> errs = multistep_errors(model, p, f, X0, V, times=[1, 5])
    >>> pred = model.rollout(X0, V, 5)
    >>> truth = np.stack([p.simulate(x, f.fixed(v), 5).states[0] for x, v in zip(X0, V)])
    >>> sorted(errs), bool(np.allclose(errs[5], np.abs(pred[:, 5, 0] - truth[:, 5, 0])))
    ([1, 5], True)
    """
    T = int(max(times))
    pred = model.rollout(X0, V, T)
    truth = np.empty_like(pred)
    truth[:, 0] = X0
    x = X0.copy()
    for t in range(T):
        x = plant.step_unchecked(x, plant.clip_actions(family.eval_unchecked(x, V)))
        truth[:, t + 1] = x
    return {int(t): np.linalg.norm(pred[:, t] - truth[:, t], axis=1) for t in times}


def true_costs(plant, family, cost, V, X0) -> np.ndarray:
    """The accumulated cost of each policy from each initial state, by simulating the true plant.

    Vectorised over policies × states: shape ``(n_policies, n_x0)``. Actions are clipped to
    the plant's ``a_bounds`` before they are applied and costed, as :meth:`~kncontrol.Plant.simulate`
    does and as the snapshots record them.

    Parameters
    ----------
    plant : Plant
        The true plant.
    family : PolicyFamily
        The policy family.
    cost : QuadraticCost
        The cost.
    V : array_like, shape (n_policies, n_params)
        Policy parameters.
    X0 : array_like, shape (n_x0, n_states)
        Initial states.

    Examples
    --------
    Against :meth:`~kncontrol.Plant.simulate` and
    :meth:`~kncontrol.systems.plant.SimulationResult.total_cost`, pair by pair:

    >>> from kncontrol import QuadraticCost
    >>> from models import tank
    >>> p, f = tank.plant(), tank.policy_family()
    >>> cost = QuadraticCost.create(1, 1, Q=1.0, R=0.5, Qf=2.0, horizon=8)
    >>> V, X0 = np.array([[0.2], [-0.5]]), np.array([[1.0], [-1.5], [0.5]])
    >>> J = true_costs(p, f, cost, V, X0)
    >>> ref = [[p.simulate(x, f.fixed(v), 8).total_cost(Q=1.0, R=0.5, Qf=2.0)[0] for x in X0] for v in V]
    >>> J.shape, bool(np.allclose(J, ref))
    ((2, 3), True)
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
        a = plant.clip_actions(family.eval_unchecked(states[:, t], Vr))   # as Plant.simulate and the data
        actions[:, t] = a
        states[:, t + 1] = plant.step_unchecked(states[:, t], a)
    return cost.of_trajectory(states, actions).reshape(n_p, n0)


def cost_prediction_errors(model, plant, family, cost, V, X0) -> dict:
    """Predicted against true accumulated cost on the grid ``V x X0`` (arrays ``(n_policies, n_x0)``).

    Parameters
    ----------
    model : KoopmanNemytskii
        A fitted model.
    plant : Plant
        The true plant.
    family : PolicyFamily
        The policy family.
    cost : QuadraticCost
        The cost.
    V : array_like, shape (n_policies, n_params)
        Policy parameters.
    X0 : array_like, shape (n_x0, n_states)
        Initial states.

    Examples
    --------
    >>> from kncontrol import KoopmanNemytskii, sample_snapshots
    >>> from models import tank
    >>> p, f = tank.plant(), tank.policy_family()
    >>> model = KoopmanNemytskii(scales="sparsity", regularization=1e-8).fit(
    ...     sample_snapshots(p, f, 200, method="sobol", seed=0), family=f)
    >>> from kncontrol import QuadraticCost
    >>> cost = QuadraticCost.create(1, 1, Q=1.0, R=0.5, Qf=2.0, horizon=8)
    >>> V, X0 = np.array([[0.2], [-0.5], [0.8]]), np.array([[1.0], [-1.5], [0.5]])
    >>> r = cost_prediction_errors(model, p, f, cost, V, X0)
    >>> bool(np.allclose(r["predicted"], model.evaluate(cost, V, X0)))
    True
    >>> bool(np.allclose(r["true"], true_costs(p, f, cost, V, X0)))
    True
    >>> bool(np.isclose(r["max_abs_error"], np.abs(r["predicted"] - r["true"]).max()))
    True
    >>> bool(r["max_rel_error"] < 0.1)
    True
    """
    pred = model.evaluate(cost, V, X0, family=family)
    true = true_costs(plant, family, cost, V, X0)
    err = pred - true
    return {"predicted": pred, "true": true,
            "max_abs_error": float(np.max(np.abs(err))),
            "rmse": float(np.sqrt(np.mean(err ** 2))),
            "max_rel_error": float(np.max(np.abs(err) / np.maximum(np.abs(true), 1e-12))),
            "mean_cost_max_rel_error": float(np.max(np.abs(pred.mean(1) / true.mean(1) - 1)))}


def lifted_spectral_radius(model, action=None) -> float:
    r"""Spectral radius of an input–state model's lifted propagator at a constant action.

    Under a constant action ``a`` the lifted recursion of
    :class:`~kncontrol.InputStateKoopman` is linear, ``b_{t+1} = P diag(k_A(a)) b_t``,
    so this is :math:`\rho(P \operatorname{diag} k_A(a))`. Compare it with the
    spectral radius of the true plant's sampled linearisation: a value above 1
    for a stable plant means spurious growing modes, along which the model's
    multi-step lifted predictions (Koopman MPC with ``formulation="lifted"``,
    open-loop synthesis) diverge from the truth even when its one-step
    predictions are accurate.

    Parameters
    ----------
    model : InputStateKoopman
        A fitted input–state model.
    action : array_like, shape (n_actions,), or None, default=None
        The constant action (default: zero).

    Examples
    --------
    Against the eigenvalues of the matrix written out by hand:

    >>> from kncontrol import InputStateKoopman, sample_open_loop
    >>> from models import cstr
    >>> model = InputStateKoopman(scales="sparsity", regularization=1e-8).fit(
    ...     sample_open_loop(cstr.plant(), 200, method="sobol", seed=0))
    >>> ka = model.input_kernel_.gram(model.W_, np.array([[0.2]]))[:, 0]
    >>> hand = np.abs(np.linalg.eigvals(model.P_ @ np.diag(ka))).max()
    >>> bool(np.isclose(lifted_spectral_radius(model, [0.2]), hand, rtol=1e-10))
    True
    """
    from kncontrol._validation import NotFittedError
    from kncontrol.learning.input_state import InputStateKoopman

    if not isinstance(model, InputStateKoopman):
        raise TypeError(f"model must be an InputStateKoopman; got {type(model).__name__}")
    if not hasattr(model, "n_samples_"):
        raise NotFittedError("the InputStateKoopman model is not fitted yet; call fit(snapshots) first")
    if not hasattr(model, "P_"):
        raise ValueError("lifted_spectral_radius needs the model's propagator P_, which an InputStateKoopman "
                         f"fitted with solver={model.solver_!r} does not form; fit with "
                         "solver='dense' or 'nystrom'")
    a = np.zeros(model.n_inputs_) if action is None else np.asarray(action, dtype=float).ravel()
    if a.shape != (model.n_inputs_,) or not np.all(np.isfinite(a)):
        raise ValueError(f"action must be {model.n_inputs_} finite numbers; got {action!r}")
    ka = model.input_kernel_.gram(model.W_, a[None, :])[:, 0]
    return float(np.abs(np.linalg.eigvals(model.P_ * ka[None, :])).max())
