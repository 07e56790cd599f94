"""SINDy with control (pysindy) as a peer: a sparse polynomial model identified from the snapshots.

The pipeline, given the same ``m`` snapshots ``(x, v, a, y)`` the
Koopman–Nemytskii method learns from:

1. fit a discrete-time SINDy model ``x+ = Xi Theta(x, a)`` with pysindy's
   :class:`pysindy.DiscreteSINDy`, a :class:`pysindy.PolynomialLibrary` without
   the constant term (kncontrol plants have their equilibrium at the origin, so
   ``F(0, 0) = 0`` is known) and the sequentially thresholded least squares
   optimiser :class:`pysindy.STLSQ`. Its threshold is picked by a held-out
   check: a seeded split keeps ``holdout`` of the rows out, every candidate
   threshold is fitted on the rest and scored by its one-step mean squared
   error on them, and the largest threshold within 10 % of the best score
   (plus a floor of ``1e-12`` of the held-out successors' mean square, which
   settles ties of exact fits) wins; the model is then refitted on all rows.
   The actions are ``Snapshots.a``: the applied (clipped) actions
   ``clip(u(x | v))`` that produced ``y``.
2. build a kncontrol :class:`~kncontrol.Plant` (CasADi SX) from the
   identified equations: the library's monomials ``prod_i z_i^{p_ji}`` of
   ``z = (x, a)`` (pysindy's ``powers_``, input order states then actions)
   weighted by the coefficient matrix, with the true plant's state and action
   boxes.
3. control it: (a) :func:`build_sindy_lqr`, the discrete LQR on its
   linearisation; (b) :func:`build_sindy_nmpc`, the native CasADi NMPC
   (:class:`kncontrol.control.NonlinearMPC`, Gauss–Newton SQP on OSQP) with
   the identified model as prediction model; (c) :func:`build_sindy_tuned`,
   the family's parameters tuned by :func:`kncontrol.best_in_family` on the
   identified model (its true cost is whatever the true plant then gives).

Every ``build_*`` function has the signature
``build_x(plant, cost, family=None, snapshots=None, *, seed=0, budget=None, ...)
-> (controller, info)``; see :mod:`comparisons.peers`.
"""
from __future__ import annotations

import time
import warnings
from dataclasses import dataclass

import casadi as ca
import numpy as np

from kncontrol import Plant, best_in_family

from ._common import (PeerController, PeerInputError, check_family, check_int, check_plant_cost, check_real,
                      check_seed, check_snapshots, import_peer, peer_states)

__all__ = ["SindyModel", "fit_sindy", "build_sindy_lqr", "build_sindy_nmpc", "build_sindy_tuned",
           "DEFAULT_THRESHOLDS"]

DEFAULT_THRESHOLDS = (0.0, 1e-4, 3e-4, 1e-3, 3e-3, 1e-2, 3e-2, 1e-1)
_SPARSITY_SLACK = 1.1      # a threshold within 10 % of the best held-out error counts as as good
_TIE_FLOOR = 1e-12         # ... or within this fraction of the held-out successors' mean square


@dataclass(frozen=True, eq=False)
class SindyModel:
    """An identified SINDy model and its kncontrol plant.

    Attributes
    ----------
    model : pysindy.DiscreteSINDy
        The fitted pysindy model (refitted on all snapshots at ``threshold``).
    plant : Plant
        The identified map ``x+ = Xi Theta(x, a)`` as a CasADi plant with the
        true plant's boxes and ``dt``.
    threshold : float
        The STLSQ threshold the held-out check chose.
    thresholds, holdout_mse : tuple, ndarray
        The candidates and their held-out one-step mean squared errors.
    degree : int
        Degree of the polynomial library.
    n_snapshots : int
        Rows the model was identified from.
    learn_s : float
        Wall time of the selection, the final fit and the plant's construction.
    """

    model: object
    plant: Plant
    threshold: float
    thresholds: tuple
    holdout_mse: np.ndarray
    degree: int
    n_snapshots: int
    learn_s: float

    @property
    def coefficients(self) -> np.ndarray:
        """``Xi``, shape ``(n_states, n_features)``, columns in the order of :attr:`feature_names`."""
        return np.asarray(self.model.coefficients(), float)

    @property
    def feature_names(self) -> list:
        """pysindy's names of the library's features (``x0``, ``u0``, ``x0 u0``, ``x1^2``, ...)."""
        return list(self.model.get_feature_names())

    @property
    def n_terms(self) -> int:
        """Non-zero coefficients of the identified model."""
        return int(np.count_nonzero(self.coefficients))


def _sindy(ps, degree: int, threshold: float, alpha: float):
    lib = ps.PolynomialLibrary(degree=degree, include_bias=False)
    return ps.DiscreteSINDy(optimizer=ps.STLSQ(threshold=threshold, alpha=alpha), feature_library=lib)


def _fit(ps, degree, threshold, alpha, X, A, Y):
    m = _sindy(ps, degree, threshold, alpha)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")      # "eliminated all coefficients", ill-conditioning
        m.fit(X, t=1, x_next=Y, u=A)
    return m


def _to_plant(model, plant: Plant) -> Plant:
    """The identified equations as a CasADi plant (SX), boxes and ``dt`` of ``plant``."""
    nx, na = plant.n_states, plant.n_actions
    powers = np.asarray(model.feature_library.powers_, int)
    Xi = np.asarray(model.coefficients(), float)
    if powers.shape[1] != nx + na or Xi.shape != (nx, powers.shape[0]):
        raise PeerInputError(f"SINDy model has {powers.shape[1]} inputs and coefficients {Xi.shape}; "
                             f"expected {nx + na} inputs (states then actions) and ({nx}, {powers.shape[0]})")
    x, a = ca.SX.sym("x", nx), ca.SX.sym("a", na)
    z = ca.vertcat(x, a)
    used = np.flatnonzero(np.any(Xi != 0, axis=0))
    feats = []
    for j in used:
        term = ca.SX(1.0)
        for i, p in enumerate(powers[j]):
            if p:
                term = term * z[i] ** int(p)
        feats.append(term)
    x_next = ca.mtimes(ca.DM(Xi[:, used]), ca.vertcat(*feats)) if feats else ca.SX.zeros(nx)
    return Plant.discrete(x, a, x_next, x_bounds=plant.x_bounds, a_bounds=plant.a_bounds, dt=plant.dt,
                          name=f"sindy({plant.name})", on_out_of_bounds="ignore",
                          source="pysindy DiscreteSINDy, polynomial library, STLSQ")


def fit_sindy(plant, snapshots, *, degree: int = 3, thresholds=DEFAULT_THRESHOLDS, alpha: float = 1e-9,
              holdout: float = 0.2, seed: int = 0) -> SindyModel:
    """Identify a discrete-time SINDy model with control from snapshots; see the module docstring.

    Parameters
    ----------
    plant : Plant
        The true plant: only its sizes, boxes and ``dt`` are used.
    snapshots : Snapshots
        Pairs ``(x, a) -> y`` (closed- or open-loop).
    degree : int, default 3
        Degree of the polynomial library in ``(x, a)`` (no constant term).
    thresholds : sequence of float >= 0
        STLSQ thresholds tried by the held-out check.
    alpha : float, default 1e-9
        STLSQ's ridge weight inside the thresholding iterations (STLSQ
        refits the kept terms without it, ``unbias=True``).
    holdout : float in (0, 1), default 0.2
        Fraction of rows held out for the threshold choice.
    seed : int
        Seed of the held-out split.

    Returns
    -------
    SindyModel
    """
    where = "fit_sindy"
    t0 = time.perf_counter()
    ps = import_peer("pysindy")
    if not isinstance(plant, Plant):
        raise TypeError(f"{where}: plant must be a kncontrol Plant; got {type(plant).__name__}")
    s = check_snapshots(plant, snapshots, where, minimum=4)
    degree = check_int(degree, "degree", where)
    alpha = check_real(alpha, "alpha", where, strict=False)
    holdout = check_real(holdout, "holdout", where)
    if holdout >= 1:
        raise PeerInputError(f"{where}: holdout must be a fraction in (0, 1); got {holdout!r}")
    seed = check_seed(seed, where)
    try:
        ths = tuple(float(t) for t in thresholds)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{where}: thresholds must be a sequence of numbers >= 0; got {thresholds!r}") from exc
    if not ths or any(not np.isfinite(t) or t < 0 for t in ths):
        raise PeerInputError(f"{where}: thresholds must be a non-empty sequence of finite numbers >= 0; got {ths}")
    n = s.n
    n_hold = min(n - 2, max(1, int(round(holdout * n))))
    perm = np.random.default_rng(seed).permutation(n)
    hold, train = perm[:n_hold], perm[n_hold:]
    mse = np.empty(len(ths))
    for k, th in enumerate(ths):
        m = _fit(ps, degree, th, alpha, s.x[train], s.a[train], s.y[train])
        with np.errstate(all="ignore"):
            err = np.asarray(m.predict(s.x[hold], u=s.a[hold]), float) - s.y[hold]
        mse[k] = float(np.mean(err ** 2)) if np.all(np.isfinite(err)) else np.inf
    if not np.any(np.isfinite(mse)):
        raise PeerInputError(f"{where}: no threshold in {ths} gave a finite held-out error")
    floor = _TIE_FLOOR * float(np.mean(s.y[hold] ** 2))
    ok = [k for k in range(len(ths)) if mse[k] <= _SPARSITY_SLACK * np.min(mse) + floor]
    best = max(ok, key=lambda k: ths[k])
    model = _fit(ps, degree, ths[best], alpha, s.x, s.a, s.y)
    sp = _to_plant(model, plant)
    return SindyModel(model=model, plant=sp, threshold=ths[best], thresholds=ths, holdout_mse=mse,
                      degree=degree, n_snapshots=n, learn_s=time.perf_counter() - t0)


def _model(plant, snapshots, model, seed, fit_options, where) -> SindyModel:
    if model is not None:
        if not isinstance(model, SindyModel):
            raise TypeError(f"{where}: model must be a SindyModel from fit_sindy (or None); "
                            f"got {type(model).__name__}")
        if fit_options:
            raise PeerInputError(f"{where}: fit options {sorted(fit_options)} have no effect with a given model")
        if (model.plant.n_states, model.plant.n_actions) != (plant.n_states, plant.n_actions):
            raise PeerInputError(f"{where}: model is for {model.plant.n_states} states and "
                                 f"{model.plant.n_actions} actions; plant has {plant.n_states} and "
                                 f"{plant.n_actions}")
        return model
    return fit_sindy(plant, snapshots, seed=seed, **fit_options)


def _no_budget(budget, where):
    if budget is not None:
        raise PeerInputError(f"{where}: this peer spends no simulation budget (its data are the snapshots); "
                             f"budget must be None, got {budget!r}")


def _base_info(m: SindyModel, learn_s: float) -> dict:
    return {"data": f"{m.n_snapshots} snapshots", "learn_s": learn_s, "model": m,
            "threshold": m.threshold, "n_terms": m.n_terms, "degree": m.degree}


def build_sindy_lqr(plant, cost, family=None, snapshots=None, *, seed: int = 0, budget=None, model=None,
                    **fit_options):
    """Discrete LQR on the linearisation of the identified SINDy model.

    Parameters
    ----------
    plant : Plant
        The true plant (sizes, boxes, ``dt``).
    cost : QuadraticCost
        Its ``Q`` and ``R`` weight the Riccati equation.
    family : PolicyFamily, optional
        Not used (the row is not a member of a family); checked if given.
    snapshots : Snapshots
        Required unless ``model`` is given.
    seed : int
        Seed of the held-out split of :func:`fit_sindy`.
    budget : None
        This peer runs no simulation; anything else is refused.
    model : SindyModel, optional
        A model from :func:`fit_sindy` (or ``info["model"]`` of another SINDy
        row) to reuse; ``learn_s`` then counts only the gain.
    **fit_options
        ``degree``, ``thresholds``, ``alpha``, ``holdout`` of :func:`fit_sindy`.

    Returns
    -------
    controller : PeerController
        ``a = -K x`` (batch-capable), name ``"sindy-lqr"``.
    info : dict
        ``data``, ``learn_s``, ``model``, ``threshold``, ``n_terms``, ``degree``, ``K``.
    """
    from kncontrol.control import lqr

    where = "build_sindy_lqr"
    t0 = time.perf_counter()
    check_plant_cost(plant, cost, where)
    check_family(plant, family, where, required=False)
    _no_budget(budget, where)
    m = _model(plant, snapshots if model is None else None, model, check_seed(seed, where), fit_options, where)
    ctrl = lqr(m.plant, cost.Q, cost.R, kind="discrete", name="sindy-lqr")
    info = _base_info(m, time.perf_counter() - t0)
    info["K"] = np.asarray(ctrl.metadata["K"], float)
    out = PeerController(ctrl, "sindy-lqr", plant.n_states, plant.n_actions, supports_batch=True, inner=ctrl)
    return out, info


def build_sindy_nmpc(plant, cost, family=None, snapshots=None, *, seed: int = 0, budget=None, model=None,
                     horizon=None, solver: str = "sqp", mpc_options: dict | None = None, **fit_options):
    """Native CasADi NMPC (:class:`kncontrol.control.NonlinearMPC`) on the identified SINDy model.

    Parameters are those of :func:`build_sindy_lqr`, and

    horizon : int, optional
        Prediction horizon (default ``cost.horizon``).
    solver : {"sqp", "ipopt"}, default "sqp"
        ``NonlinearMPC(backend="casadi", solver=...)``.
    mpc_options : dict, optional
        Further keyword arguments of ``NonlinearMPC``.

    Returns
    -------
    controller : NonlinearMPC
        One state per call, ``reset()`` drops the warm start, ``stats`` per call;
        name ``"sindy-nmpc"``.
    info : dict
        ``data``, ``learn_s`` (model and solver set-up), ``model``, ``threshold``, ``n_terms``, ``degree``.
    """
    from kncontrol.control import NonlinearMPC

    where = "build_sindy_nmpc"
    t0 = time.perf_counter()
    check_plant_cost(plant, cost, where)
    check_family(plant, family, where, required=False)
    _no_budget(budget, where)
    if mpc_options is not None and not isinstance(mpc_options, dict):
        raise TypeError(f"{where}: mpc_options must be a dict of NonlinearMPC keywords; "
                        f"got {type(mpc_options).__name__}")
    m = _model(plant, snapshots if model is None else None, model, check_seed(seed, where), fit_options, where)
    mpc = NonlinearMPC(m.plant, cost, horizon, backend="casadi", solver=solver, name="sindy-nmpc",
                       **(mpc_options or {}))
    info = _base_info(m, time.perf_counter() - t0)
    return mpc, info


def build_sindy_tuned(plant, cost, family=None, snapshots=None, *, seed: int = 0, budget: int = 2000,
                      model=None, x0=None, n_x0: int = 12, **fit_options):
    """The family's parameters tuned on the identified SINDy model by :func:`kncontrol.best_in_family`.

    Parameters are those of :func:`build_sindy_lqr`, and

    family : PolicyFamily
        Required: the policies ``u(x | v)`` whose ``v`` is tuned.
    budget : int, default 2000
        Closed-loop cost evaluations *on the model* (each a rollout of all
        ``x0`` over ``cost.horizon``); they cost no plant data.
    x0 : array_like (n, n_states), optional
        Initial states of the tuning objective; by default ``n_x0`` states drawn
        uniformly from the plant's box with ``seed``.

    Returns
    -------
    controller : PeerController
        The law ``u(x | v*)`` (batch-capable), name ``"sindy-tuned"``.
    info : dict
        ``data``, ``learn_s``, ``params`` (``v*``), ``model_cost`` (``J(v*)``
        on the model), ``model_evaluations``, ``model``, ``threshold``,
        ``n_terms``, ``degree``, ``x0``.
    """
    where = "build_sindy_tuned"
    t0 = time.perf_counter()
    check_plant_cost(plant, cost, where)
    family = check_family(plant, family, where)
    seed = check_seed(seed, where)
    budget = check_int(budget, "budget", where)
    X0 = peer_states(plant, x0, where, n_x0=n_x0, seed=seed)
    m = _model(plant, snapshots if model is None else None, model, seed, fit_options, where)
    opt = best_in_family(m.plant, family, cost, X0, budget=budget, seed=seed)
    ctrl = family.fixed(opt.params, name="sindy-tuned")
    info = _base_info(m, time.perf_counter() - t0)
    info.update(params=opt.params.copy(), model_cost=float(opt.cost), model_evaluations=int(opt.n_evaluations),
                x0=X0)
    out = PeerController(ctrl, "sindy-tuned", plant.n_states, plant.n_actions, supports_batch=True, inner=ctrl)
    return out, info
