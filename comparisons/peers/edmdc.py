"""EDMD with control (pykoop) as a peer: a lifted linear model, then LQR or linear MPC on it.

The Korda–Mezić pipeline (Automatica 93, 2018), given the same ``m`` snapshots
``(x, a) -> y`` the Koopman–Nemytskii method learns from:

1. lift the state only, ``z = psi(x) = (x, phi_1(x), ..., phi_N(x))``, and keep
   the action linear: pykoop's :class:`pykoop.KoopmanPipeline` with one
   :class:`pykoop.SplitPipeline` whose state lifting is a
   :class:`pykoop.RbfLiftingFn` (thin-plate splines ``r^2 log r`` at
   quasi-random centres, as Korda and Mezić use) or a
   :class:`pykoop.PolynomialLiftingFn`, and no input lifting; the regressor
   is :class:`pykoop.Edmd` (least squares with Tikhonov weight ``alpha``).
   Every snapshot is one two-row episode ``[(x, a), (y, .)]`` in pykoop's
   episode-feature convention. ``alpha`` is picked by a held-out check: a
   seeded split keeps ``holdout`` of the rows out, each candidate is fitted on
   the rest and scored by the one-step error of ``C (A psi(x) + B a)``
   against ``y``, the best is refitted on all rows.
2. read the model ``z+ = A z + B a`` from the regressor's Koopman matrix
   ``[A B]`` and the output map ``x = C z`` (pykoop keeps the original
   state first, so ``C = [I 0]``; checked on the data).
3. control it in deviation coordinates ``dz = psi(x) - psi(0)``, in which the
   origin is the model's equilibrium with ``a = 0`` (the fit's residual at the
   origin, ``A psi(0) - psi(0)``, is dropped and reported): the discrete LQR
   ``a = -K dz`` for the lifted weight ``C'QC`` (:func:`build_edmdc_lqr`), or
   the Korda–Mezić linear MPC, one sparse OSQP QP per step with the cost
   ``C'QC``, ``R``, ``C'Qf C`` and the action box, condensed to the actions
   as Korda and Mezić do (:func:`build_edmdc_mpc`,
   :class:`~comparisons.peers.lifted_mpc.CondensedLiftedMPC`).

The lifting at run time is pykoop's own ``lift_state``, called with pykoop's
``skip_validation`` (the controller checks its input itself).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from kncontrol import Plant, SolverError

from ._common import (PeerController, PeerInputError, check_family, check_int, check_plant_cost, check_real,
                      check_seed, check_snapshots, import_peer)
from .lifted_mpc import CondensedLiftedMPC

__all__ = ["LiftedModel", "fit_edmdc", "build_edmdc_lqr", "build_edmdc_mpc", "DEFAULT_ALPHAS", "LIFTINGS"]

DEFAULT_ALPHAS = (0.0, 1e-6, 1e-4, 1e-2, 1.0)
LIFTINGS = ("rbf", "polynomial")


@dataclass(frozen=True, eq=False)
class LiftedModel:
    """A lifted linear model ``z+ = A z + B a``, ``x = C z``, fitted by pykoop.

    Attributes
    ----------
    pipeline : pykoop.KoopmanPipeline
        The fitted pipeline (refitted on all rows at ``alpha``).
    A, B, C : ndarray
        ``(p, p)``, ``(p, n_actions)``, ``(n_states, p)``.
    z0 : ndarray (p,)
        ``psi(0)``, the lift of the equilibrium.
    alpha : float
        The Tikhonov weight the held-out check chose; ``alphas`` and
        ``holdout_rmse`` the candidates and their one-step errors.
    lifting : str
        ``"rbf"`` or ``"polynomial"``, with ``lifting_options``.
    n_snapshots : int
    learn_s : float
    """

    pipeline: object
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    z0: np.ndarray
    alpha: float
    alphas: tuple
    holdout_rmse: np.ndarray
    lifting: str
    lifting_options: dict
    n_snapshots: int
    learn_s: float

    @property
    def n_lifted(self) -> int:
        return self.A.shape[0]

    @property
    def origin_residual(self) -> float:
        """``max |A psi(0) - psi(0)|``: how far the fit misses the equilibrium (dropped by the controllers)."""
        return float(np.max(np.abs(self.A @ self.z0 - self.z0)))

    def lift(self, X: np.ndarray) -> np.ndarray:
        """``psi(x)`` for a batch ``(n, n_states)`` by pykoop (validation skipped): ``(n, p)``."""
        import pykoop

        with pykoop.config_context(skip_validation=True):
            return np.asarray(self.pipeline.lift_state(X, episode_feature=False), float)

    def predict(self, X: np.ndarray, A: np.ndarray) -> np.ndarray:
        """One-step prediction of the state, ``C (A psi(x) + B a)``."""
        return (self.lift(X) @ self.A.T + A @ self.B.T) @ self.C.T


def _episodes(x, a, y) -> np.ndarray:
    """Snapshots as two-row episodes ``[ep, x, a]``, ``[ep, y, a]`` (the last input is unused)."""
    n = x.shape[0]
    X = np.empty((2 * n, 1 + x.shape[1] + a.shape[1]))
    X[:, 0] = np.repeat(np.arange(n), 2)
    X[0::2, 1:1 + x.shape[1]], X[1::2, 1:1 + x.shape[1]] = x, y
    X[0::2, 1 + x.shape[1]:], X[1::2, 1 + x.shape[1]:] = a, a
    return X


def _pipeline(pk, lifting, opts, alpha, seed):
    if lifting == "rbf":
        fn = pk.RbfLiftingFn(rbf=opts["rbf"], shape=opts["shape"],
                             centers=pk.QmcCenters(n_centers=opts["n_centers"], random_state=seed))
    else:
        fn = pk.PolynomialLiftingFn(order=opts["order"])
    split = pk.SplitPipeline(lifting_functions_state=[(lifting, fn)], lifting_functions_input=None)
    return pk.KoopmanPipeline(lifting_functions=[("split", split)], regressor=pk.Edmd(alpha=alpha))


def _matrices(kp, nx):
    U = np.asarray(kp.regressor_.coef_, float).T        # [A B], (p, p + m)
    p = int(kp.n_states_out_)
    return U[:, :p], U[:, p:], np.hstack([np.eye(nx), np.zeros((nx, p - nx))])


def fit_edmdc(plant, snapshots, *, lifting: str = "rbf", n_centers: int = 40, rbf: str = "thin_plate",
              shape: float = 1.0, order: int = 2, alphas=DEFAULT_ALPHAS, holdout: float = 0.2,
              seed: int = 0) -> LiftedModel:
    """Fit a lifted linear model with control from snapshots; see the module docstring.

    Parameters
    ----------
    plant : Plant
        The true plant (only its sizes are used).
    snapshots : Snapshots
        Pairs ``(x, a) -> y``.
    lifting : {"rbf", "polynomial"}
    n_centers, rbf, shape : RBF lifting: number of centres (pykoop's
        ``QmcCenters`` in the data's bounding box, seeded), the RBF name of
        :class:`pykoop.RbfLiftingFn` and its shape parameter.
    order : int
        Polynomial lifting: the largest monomial degree (1 is no lifting, DMDc).
    alphas : sequence of float >= 0
        Tikhonov weights tried (pykoop adds ``alpha I`` to the Gram matrix).
    holdout : float in (0, 1)
    seed : int
        Seed of the centres and of the held-out split.

    Returns
    -------
    LiftedModel
    """
    where = "fit_edmdc"
    t0 = time.perf_counter()
    pk = import_peer("pykoop")
    if not isinstance(plant, Plant):
        raise TypeError(f"{where}: plant must be a kncontrol Plant; got {type(plant).__name__}")
    s = check_snapshots(plant, snapshots, where, minimum=4)
    if lifting not in LIFTINGS:
        raise PeerInputError(f"{where}: lifting must be one of {LIFTINGS}; got {lifting!r}")
    seed = check_seed(seed, where)
    if lifting == "rbf":
        opts = {"n_centers": check_int(n_centers, "n_centers", where), "rbf": str(rbf),
                "shape": check_real(shape, "shape", where)}
    else:
        opts = {"order": check_int(order, "order", where)}
    holdout = check_real(holdout, "holdout", where)
    if holdout >= 1:
        raise PeerInputError(f"{where}: holdout must be a fraction in (0, 1); got {holdout!r}")
    try:
        als = tuple(float(a) for a in alphas)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{where}: alphas must be a sequence of numbers >= 0; got {alphas!r}") from exc
    if not als or any(not np.isfinite(a) or a < 0 for a in als):
        raise PeerInputError(f"{where}: alphas must be a non-empty sequence of finite numbers >= 0; got {als}")
    nx = plant.n_states
    n = s.n
    n_hold = min(n - 2, max(1, int(round(holdout * n))))
    perm = np.random.default_rng(seed).permutation(n)
    hold, train = perm[:n_hold], perm[n_hold:]
    rmse = np.empty(len(als))
    for k, al in enumerate(als):
        kp = _pipeline(pk, lifting, opts, al, seed)
        try:
            kp.fit(_episodes(s.x[train], s.a[train], s.y[train]), n_inputs=plant.n_actions, episode_feature=True)
        except (ValueError, np.linalg.LinAlgError):
            rmse[k] = np.inf
            continue
        A, B, C = _matrices(kp, nx)
        with pk.config_context(skip_validation=True), np.errstate(all="ignore"):
            Z = np.asarray(kp.lift_state(s.x[hold], episode_feature=False), float)
        err = (Z @ A.T + s.a[hold] @ B.T) @ C.T - s.y[hold]
        rmse[k] = float(np.sqrt(np.mean(err ** 2))) if np.all(np.isfinite(err)) else np.inf
    if not np.any(np.isfinite(rmse)):
        raise SolverError(f"{where}: no alpha in {als} gave a finite held-out error")
    best = int(np.argmin(rmse))
    kp = _pipeline(pk, lifting, opts, als[best], seed)
    kp.fit(_episodes(s.x, s.a, s.y), n_inputs=plant.n_actions, episode_feature=True)
    A, B, C = _matrices(kp, nx)
    model = LiftedModel(pipeline=kp, A=A, B=B, C=C, z0=np.zeros(A.shape[0]), alpha=als[best], alphas=als,
                        holdout_rmse=rmse, lifting=lifting, lifting_options=opts, n_snapshots=n, learn_s=0.0)
    Z = model.lift(s.x)
    if Z.shape[1] != A.shape[0] or not np.array_equal(Z[:, :nx], s.x):
        raise SolverError(f"{where}: pykoop's lifted state does not start with the original state "
                          "(C = [I 0] is assumed)")
    z0 = model.lift(np.zeros((1, nx)))[0]
    return LiftedModel(pipeline=kp, A=A, B=B, C=C, z0=z0, alpha=als[best], alphas=als, holdout_rmse=rmse,
                       lifting=lifting, lifting_options=opts, n_snapshots=n, learn_s=time.perf_counter() - t0)


def _model(plant, snapshots, model, seed, fit_options, where) -> LiftedModel:
    if model is not None:
        if not isinstance(model, LiftedModel):
            raise TypeError(f"{where}: model must be a LiftedModel from fit_edmdc (or None); "
                            f"got {type(model).__name__}")
        if fit_options:
            raise PeerInputError(f"{where}: fit options {sorted(fit_options)} have no effect with a given model")
        if model.C.shape[0] != plant.n_states or model.B.shape[1] != plant.n_actions:
            raise PeerInputError(f"{where}: model is for {model.C.shape[0]} states and {model.B.shape[1]} "
                                 f"actions; plant has {plant.n_states} and {plant.n_actions}")
        return model
    return fit_edmdc(plant, snapshots, seed=seed, **fit_options)


def _common_checks(plant, cost, family, budget, seed, where):
    check_plant_cost(plant, cost, where)
    check_family(plant, family, where, required=False)
    if budget is not None:
        raise PeerInputError(f"{where}: this peer spends no simulation budget (its data are the snapshots); "
                             f"budget must be None, got {budget!r}")
    return check_seed(seed, where)


def _lift_law(model: LiftedModel, nx: int, then, *, batch: bool):
    """``x -> then(psi(x) - psi(0))`` for one state ``(nx,)``, or a batch ``(n, nx)`` if ``batch``."""
    def law(x):
        X = np.asarray(x, float)
        single = X.shape == (nx,)
        if not (single or (batch and X.ndim == 2 and X.shape[1] == nx)):
            want = f"({nx},) or (n, {nx})" if batch else f"({nx},) (one state per call)"
            raise PeerInputError(f"x must have shape {want}; got {X.shape}")
        X = X.reshape(-1, nx)
        if not np.all(np.isfinite(X)):
            raise PeerInputError(f"x must be finite; got {X.tolist()}")
        out = then(model.lift(X) - model.z0)
        return out[0] if single else out
    return law


def _info(model, learn_s):
    return {"data": f"{model.n_snapshots} snapshots", "learn_s": learn_s, "model": model,
            "lifting": model.lifting, "n_lifted": model.n_lifted, "alpha": model.alpha,
            "origin_residual": model.origin_residual}


def build_edmdc_lqr(plant, cost, family=None, snapshots=None, *, seed: int = 0, budget=None, model=None,
                    lifted_weight: float = 0.0, **fit_options):
    """Discrete LQR on the lifted linear model, ``a = -K (psi(x) - psi(0))``.

    Parameters
    ----------
    plant, cost, family, snapshots, seed, budget :
        As for :func:`comparisons.peers.sindy.build_sindy_lqr` (``family``
        unused, ``budget`` must be None).
    model : LiftedModel, optional
        A fitted model to reuse (``info["model"]`` of another EDMDc row).
    lifted_weight : float >= 0, default 0
        Added as ``lifted_weight * I`` to the lifted state weight ``C'QC``
        (a Riccati equation whose lifted modes are unobservable on the unit
        circle has no stabilising solution without it).
    **fit_options
        Keywords of :func:`fit_edmdc` (``lifting``, ``n_centers``, ``order``, ...).

    Returns
    -------
    controller : PeerController
        Batch-capable, name ``"edmdc-lqr"``.
    info : dict
        ``data``, ``learn_s``, ``model``, ``lifting``, ``n_lifted``, ``alpha``,
        ``origin_residual``, ``K`` ``(n_actions, p)``.
    """
    import control

    where = "build_edmdc_lqr"
    t0 = time.perf_counter()
    seed = _common_checks(plant, cost, family, budget, seed, where)
    w = check_real(lifted_weight, "lifted_weight", where, strict=False)
    m = _model(plant, snapshots, model, seed, fit_options, where)
    Ql = m.C.T @ cost.Q @ m.C + w * np.eye(m.n_lifted)
    try:
        K = np.asarray(control.dlqr(m.A, m.B, Ql, cost.R)[0], float)
    except Exception as exc:  # noqa: BLE001 - python-control raises several types
        raise SolverError(f"{where}: the lifted LQR problem has no stabilising solution "
                          f"(try lifted_weight > 0): {exc}") from exc
    law = _lift_law(m, plant.n_states, lambda dZ: -dZ @ K.T, batch=True)
    info = _info(m, time.perf_counter() - t0)
    info["K"] = K
    return PeerController(law, "edmdc-lqr", plant.n_states, plant.n_actions, supports_batch=True), info


def build_edmdc_mpc(plant, cost, family=None, snapshots=None, *, seed: int = 0, budget=None, model=None,
                    horizon=None, osqp_settings: dict | None = None, **fit_options):
    """Korda–Mezić linear MPC on the lifted model: the condensed QP, OSQP (:mod:`.lifted_mpc`).

    The QP at each step, from ``dz_0 = psi(x) - psi(0)``: ``min sum_{k<N}
    d^k (x_k'Q x_k + a_k'R a_k) + x_N'Qf x_N`` with ``x_k = C dz_k``,
    ``dz_{k+1} = A dz_k + B a_k`` and the action box, condensed to the
    ``N n_actions`` actions (its size does not grow with the lifting).

    Parameters
    ----------
    plant, cost, family, snapshots, seed, budget, model, **fit_options :
        As for :func:`build_edmdc_lqr`.
    horizon : int, optional
        Prediction horizon (default ``cost.horizon``).
    osqp_settings : dict, optional
        OSQP settings (defaults ``eps_abs = eps_rel = 1e-10``, no polishing).

    Returns
    -------
    controller : PeerController
        One state per call; ``reset()`` drops the warm start; ``inner`` is the
        :class:`~comparisons.peers.lifted_mpc.CondensedLiftedMPC` (its
        ``stats``, ``failures``); name ``"edmdc-mpc"``.
    info : dict
        As for :func:`build_edmdc_lqr`, without ``K``, with ``horizon``.
    """
    where = "build_edmdc_mpc"
    t0 = time.perf_counter()
    seed = _common_checks(plant, cost, family, budget, seed, where)
    N = cost.horizon if horizon is None else check_int(horizon, "horizon", where)
    if osqp_settings is not None and not isinstance(osqp_settings, dict):
        raise TypeError(f"{where}: osqp_settings must be a dict; got {type(osqp_settings).__name__}")
    m = _model(plant, snapshots, model, seed, fit_options, where)
    mpc = CondensedLiftedMPC(m.A, m.B, m.C, cost.Q, cost.R, cost.Qf, N, plant.a_bounds,
                             discount=cost.discount, settings=osqp_settings, name="edmdc-mpc")
    law = _lift_law(m, plant.n_states, lambda dZ: mpc(dZ[0])[None, :], batch=False)
    info = _info(m, time.perf_counter() - t0)
    info["horizon"] = N
    out = PeerController(law, "edmdc-mpc", plant.n_states, plant.n_actions, supports_batch=False,
                         reset=mpc.reset, inner=mpc)
    return out, info
