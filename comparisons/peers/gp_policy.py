"""Gaussian-process dynamics and policy search on them (PILCO-style) as a peer: scikit-learn GPs and ``cma``.

What a user of model-based policy search would do with the same ``m``
snapshots ``(x, a) -> y`` the Koopman–Nemytskii method learns from (Deisenroth
& Rasmussen, ICML 2011, without PILCO's moment matching; no maintained PILCO
package installs beside numpy 2):

1. **Dynamics** (:func:`fit_gp`): one
   :class:`sklearn.gaussian_process.GaussianProcessRegressor` per state on
   the input ``z = (x, a)`` scaled to the unit box by the plant's boxes,
   with target the increment ``y_i - x_i`` (PILCO's choice: the prior mean is
   "the state stays"), kernel ``c * RBF(ARD length scales) + white noise``,
   ``normalize_y=True``. The hyperparameters are fitted by sklearn's
   maximum marginal likelihood (seeded restarts) on a seeded subset of
   ``n_hyper`` rows, then every GP is refitted on all rows with those
   hyperparameters fixed (with more diagonal jitter if its Gram matrix is not
   numerically positive definite) (the ``O(m^3)`` marginal-likelihood optimisation on
   all ``m`` rows is what sparse GPs avoid; this keeps its cost fixed).
2. **Policy search** (:func:`build_gp_tuned`): the family's parameters tuned
   by CMA-ES (``cma``, on the box scaled to the unit cube) on rollouts of
   the GP **mean** ``x+ = x + mu(x, clip(u(x | v)))`` from the given initial
   states, with the cost's horizon and weights. The row's law is the
   family member ``u(. | v*)``; its cost is what the true plant then gives.
"""
from __future__ import annotations

import time
import warnings
from dataclasses import dataclass

import numpy as np

from ._common import (PeerController, PeerInputError, check_family, check_int, check_plant_cost, check_real,
                      check_seed, check_snapshots, import_peer, peer_states)

__all__ = ["GPModel", "fit_gp", "build_gp_tuned", "gp_rollout_cost"]


@dataclass(frozen=True, eq=False)
class GPModel:
    """GP dynamics ``x+ = x + mu(x, a)``: one fitted GaussianProcessRegressor per state.

    Attributes
    ----------
    gps : tuple of sklearn GaussianProcessRegressor
        Fitted on all snapshots, hyperparameters fixed (``kernels`` holds them).
    center, scale : ndarray (n_states + n_actions,)
        ``z = ((x, a) - center) / scale`` (the plant's boxes to ``[-1, 1]``).
    n_states, n_actions, n_snapshots : int
    kernels : tuple of str
        The fitted kernels.
    learn_s : float
    """

    gps: tuple
    center: np.ndarray
    scale: np.ndarray
    n_states: int
    n_actions: int
    n_snapshots: int
    kernels: tuple
    learn_s: float

    def predict(self, X, A) -> np.ndarray:
        """The GP mean's successor ``x + mu(x, a)`` for a batch ``X (n, n_states)``, ``A (n, n_actions)``."""
        X = np.asarray(X, float).reshape(-1, self.n_states)
        Z = (np.hstack([X, np.asarray(A, float).reshape(-1, self.n_actions)]) - self.center) / self.scale
        return X + np.column_stack([gp.predict(Z) for gp in self.gps])

    step = predict


def fit_gp(plant, snapshots, *, n_hyper: int = 300, n_restarts: int = 1, seed: int = 0) -> GPModel:
    """Fit the GP dynamics to the snapshots; see the module docstring.

    Parameters
    ----------
    plant : Plant
        Only its sizes and boxes are used.
    snapshots : Snapshots
        ``(x, a) -> y`` (``a`` the applied actions).
    n_hyper : int, default 300
        Rows of the seeded subset the hyperparameters are fitted on (all rows if fewer).
    n_restarts : int, default 1
        sklearn's ``n_restarts_optimizer`` (seeded with ``seed``).
    seed : int
    """
    where = "fit_gp"
    t0 = time.perf_counter()
    gpm = import_peer("sklearn.gaussian_process")
    kern = import_peer("sklearn.gaussian_process.kernels")
    s = check_snapshots(plant, snapshots, where, minimum=3)
    n_hyper = check_int(n_hyper, "n_hyper", where, minimum=3)
    n_restarts = check_int(n_restarts, "n_restarts", where, minimum=0)
    seed = check_seed(seed, where)
    boxes = np.vstack([plant.x_bounds, plant.a_bounds])
    center, scale = boxes.mean(axis=1), np.diff(boxes, axis=1)[:, 0] / 2
    Z = (np.hstack([s.x, s.a]) - center) / scale
    D = s.y - s.x
    rng = np.random.default_rng(seed)
    sub = rng.choice(s.n, size=min(n_hyper, s.n), replace=False)
    nz = Z.shape[1]
    gps, kernels = [], []
    for i in range(plant.n_states):
        k0 = (kern.ConstantKernel(1.0, (1e-4, 1e4)) * kern.RBF(np.ones(nz), (1e-2, 1e3))
              + kern.WhiteKernel(1e-6, (1e-8, 1e-1)))     # noise >= 1e-8 of the targets' variance
        gp = gpm.GaussianProcessRegressor(k0, normalize_y=True, n_restarts_optimizer=n_restarts,
                                          random_state=seed + i)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")          # ConvergenceWarning: a hyperparameter at its bound
            gp.fit(Z[sub], D[sub, i])
            final = _refit(gpm, gp.kernel_, Z, D[:, i])
        gps.append(final)
        kernels.append(str(gp.kernel_))
    return GPModel(tuple(gps), center, scale, plant.n_states, plant.n_actions, s.n, tuple(kernels),
                   time.perf_counter() - t0)


def _refit(gpm, kernel, Z, d):
    """The GP on all rows with the fitted kernel; if its Gram matrix is not numerically positive definite
    (near-duplicate rows, noise at its bound), with sklearn's ``alpha`` jitter raised 100-fold at a time."""
    from numpy.linalg import LinAlgError

    last = None
    for alpha in (1e-10, 1e-8, 1e-6, 1e-4):
        try:
            return gpm.GaussianProcessRegressor(kernel, alpha=alpha, normalize_y=True, optimizer=None).fit(Z, d)
        except (LinAlgError, ValueError) as exc:
            last = exc
    raise PeerInputError(f"fit_gp: the GP's Gram matrix on {Z.shape[0]} rows is not positive definite even with "
                         f"jitter 1e-4 ({last})")


def gp_rollout_cost(model: GPModel, family, cost, v, X0, a_bounds) -> float:
    """``J_gp(v)``: the mean cost of ``u(. | v)`` (clipped to ``a_bounds``) on rollouts of the GP mean from ``X0``."""
    X = np.array(X0, float)
    T = cost.horizon
    states = np.empty((X.shape[0], T + 1, X.shape[1]))
    actions = np.empty((X.shape[0], T, family.n_actions))
    states[:, 0] = X
    for t in range(T):
        A = np.clip(family(X, v, check_bounds=False), a_bounds[:, 0], a_bounds[:, 1])
        actions[:, t] = A
        X = model.predict(X, A)
        states[:, t + 1] = X
    with np.errstate(all="ignore"):
        J = float(np.mean(cost.of_trajectory(states, actions)))
    return J if np.isfinite(J) else np.inf


def build_gp_tuned(plant, cost, family=None, snapshots=None, *, seed: int = 0, budget: int = 600, x0=None,
                   n_x0: int = 12, sigma0: float = 0.3, model: GPModel | None = None):
    """The family's parameters tuned by CMA-ES on rollouts of the GP dynamics' mean.

    Parameters
    ----------
    plant : Plant
        Sizes and boxes (the true plant is never rolled out).
    cost : QuadraticCost
        The objective's weights and horizon.
    family : PolicyFamily
        Required.
    snapshots : Snapshots, optional
        The data the GPs are fitted on (unless ``model``).
    seed : int
    budget : int, default 600
        Largest number of model evaluations of ``J_gp`` (whole CMA-ES populations).
    x0 : array_like (n, n_states), optional
        The rollouts' initial states (the engine passes the benchmark's synthesis states); by
        default ``n_x0`` seeded uniform draws from the plant's box.
    sigma0 : float
        CMA-ES's initial step on the unit cube.
    model : GPModel, optional
        A fitted model (shared between rows).

    Returns
    -------
    controller : PeerController
        ``u(. | v*)``, name ``"gp-tuned"``.
    info : dict
        ``data``, ``learn_s``, ``params``, ``model``, ``model_cost`` (``J_gp(v*)``), ``model_evaluations``.
    """
    from .policy_search import DIVERGED, cma_search

    where = "build_gp_tuned"
    t0 = time.perf_counter()
    check_plant_cost(plant, cost, where)
    family = check_family(plant, family, where)
    seed = check_seed(seed, where)
    budget = check_int(budget, "budget", where)
    sigma0 = check_real(sigma0, "sigma0", where)
    if model is None:
        model = fit_gp(plant, snapshots, seed=seed)
    elif not isinstance(model, GPModel):
        raise TypeError(f"{where}: model must be a GPModel (from fit_gp) or None; got {type(model).__name__}")
    X0 = peer_states(plant, x0, where, n_x0=n_x0, seed=seed)
    lo, hi = family.bounds[:, 0].copy(), family.bounds[:, 1].copy()
    a_bounds = plant.a_bounds

    def objective(v):
        J = gp_rollout_cost(model, family, cost, np.clip(v, lo, hi), X0, a_bounds)
        return J if np.isfinite(J) else DIVERGED

    v, J, used = cma_search(objective, lo, hi, budget, seed, sigma0)
    v = np.clip(v, lo, hi)
    ctrl = family.fixed(v, name="gp-tuned")
    info = {"data": f"{model.n_snapshots} snapshots", "learn_s": time.perf_counter() - t0 + model.learn_s,
            "params": v.copy(), "model": model, "model_cost": J, "model_evaluations": used, "x0": X0}
    if not np.isfinite(J) or J >= DIVERGED:
        raise PeerInputError(f"{where}: every policy tried diverged on the GP model")
    return PeerController(ctrl, "gp-tuned", plant.n_states, plant.n_actions, supports_batch=True, inner=ctrl), info
