r"""Learned operators: the closed-loop Koopman–Nemytskii operator (paper §3–4).

:class:`KoopmanNemytskii` learns :math:`T: \phi_x \otimes \varphi_v \mapsto
\phi_{f(x, u(x|v))}` from closed-loop snapshots. Multi-step prediction runs
the *operator recursion* on RKHS coefficients (:meth:`KoopmanNemytskii.rollout`);
feeding predicted states back into the one-step map is a different predictor,
offered as :meth:`KoopmanNemytskii.rollout_relift`.

Policy evaluation (:meth:`KoopmanNemytskii.evaluate`) uses the exact reduced
recursion of algorithms.md §2: only the samples in the support
:math:`S = \mathrm{supp}\, k_V(v)` of the policy kernel enter, and the
recursion is run on the readout side (an adjoint sweep), so each step costs
``(n_states + n_actions) |S|^2`` instead of ``n_x0 m^2``.
"""
from __future__ import annotations

import warnings

import numpy as np

from kncontrol.learning._common import (ACTION_COST_READINGS, EVALUATE_METHODS, FORMULATIONS,  # noqa: F401
                                        check_steps, values_of)
from kncontrol._params import store_params
from kncontrol.learning.edmd import KernelEDMD
from kncontrol.learning.policy_evaluation import PolicyEvaluation
from kncontrol.learning.sparse import DEFAULT_N_NEIGHBORS

__all__ = ["KoopmanNemytskii", "ACTION_COST_READINGS", "FORMULATIONS", "EVALUATE_METHODS"]




class KoopmanNemytskii(PolicyEvaluation, KernelEDMD):
    """Kernel-EDMD estimate of the Koopman–Nemytskii operator.

    Parameters
    ----------
    state_kernel : RadialKernel or LinearRadialKernel or None, default=None
        State kernel; default linear–radial Wendland (``k = 2``),
        which keeps every prediction exactly 0 at ``x = 0``.
    policy_kernel : RadialKernel or None, default=None
        Kernel on policy parameters; default radial Wendland (``k = 2``).
    regularization : float or "auto", default="auto"
        ``beta`` (the loss is ``1/m``-normalised), or ``"auto"``.
    rank : int or None, default=None
        ``None`` (the full estimate) or ``r``: compress the multi-step propagator
        ``P = G_XY Theta`` to rank ``r`` through a pivoted-Cholesky (Nyström)
        factorisation of the state kernel, ``G_XY ~= Phi_X Phi_Y^T``, which makes
        policy evaluation an ``r x r`` recursion per policy.
    reduced_rank : bool, default=False
        See :class:`~kncontrol.learning.edmd.KernelEDMD`.
    scales : {"auto", "sparsity", "fixed"}, default="auto"
        ``"auto"`` (leave-one-out), ``"sparsity"`` (paper) or ``"fixed"``.
    sparsity_target : float, default=0.5
        See :class:`~kncontrol.learning.edmd.KernelEDMD`.
    scale_factors : tuple of float, default=(0.5, 1.0, 2.0, 4.0, 8.0)
        See :class:`~kncontrol.learning.edmd.KernelEDMD`.
    regularization_grid : tuple of float, default=(1e-10, 1e-07, 0.0001)
        See :class:`~kncontrol.learning.edmd.KernelEDMD`.
    drop_origin : bool, default=True
        See :class:`~kncontrol.learning.edmd.KernelEDMD`.
    selection_subsample : int, default=600
        See :class:`~kncontrol.learning.edmd.KernelEDMD`.
    seed : int or None, default=0
        See :class:`~kncontrol.learning.edmd.KernelEDMD`.
    selection : {"auto", "loo", "multistep"}, default="auto"
        See :class:`~kncontrol.learning.edmd.KernelEDMD`.
    solver : {"dense", "nystrom", "sparse", "auto"}, default="dense"
        ``"dense"``, ``"nystrom"`` with ``n_centers`` centres,
        ``"sparse"`` with radii for ``n_neighbors`` neighbours (:mod:`kncontrol.learning.sparse`), or
        ``"auto"``; see :class:`~kncontrol.learning.edmd.KernelEDMD`.
    n_centers : int or None, default=None
        See :class:`~kncontrol.learning.edmd.KernelEDMD`.
    n_neighbors : int, default=64
        Neighbours inside the kernels' support with ``solver="sparse"``; see
        :class:`~kncontrol.learning.edmd.KernelEDMD`.

    Examples
    --------
    >>> from kncontrol import sample_snapshots
    >>> from models import tank
    >>> data = sample_snapshots(tank.plant(), tank.policy_family(), 300, method="sobol", seed=0)
    >>> model = KoopmanNemytskii().fit(data)
    >>> x_next = model.predict([[1.0]], [[0.0]])
    >>> true = tank.plant().step([1.0], tank.policy_family()([[1.0]], [[0.0]])[0])
    >>> bool(abs(x_next[0, 0] - true[0]) < 1e-2)
    True
    >>> X = np.linspace(-2, 2, 41)[:, None]          # the sectorial error bound of the paper's Thm. 1
    >>> err = np.abs(model.predict(X, [[0.0]]) - tank.plant().step(X, tank.policy_family()(X, [0.0])))
    >>> bool(np.all(err[:, 0] <= 0.02 * np.abs(X[:, 0]) + 1e-12))
    True
    """

    _input_name = "v"
    _input_kernel_param = "policy_kernel"
    _parameter_constraints = {**{k: v for k, v in KernelEDMD._parameter_constraints.items() if k != "input_kernel"},
                              "policy_kernel": KernelEDMD._parameter_constraints["input_kernel"]}
    _union_chunk = 48

    def __init__(self, *, state_kernel=None, policy_kernel=None, regularization="auto", rank=None,
                 reduced_rank=False, scales="auto", sparsity_target=0.5, scale_factors=(0.5, 1.0, 2.0, 4.0, 8.0),
                 regularization_grid=(1e-10, 1e-7, 1e-4), drop_origin=True, selection_subsample=600,
                 seed=0, selection="auto", solver="dense", n_centers=None, n_neighbors=DEFAULT_N_NEIGHBORS):
        store_params(self, locals())

    def fit(self, snapshots, *, family=None, validation=None, dask=None):
        """Learn the operator from closed-loop snapshots; returns ``self``.

        Parameters
        ----------
        snapshots : Snapshots
            Closed-loop data ``(x, v, y)``, e.g. from :func:`~kncontrol.sample_snapshots`.
        family : PolicyFamily or None, default=None
            The family the snapshots were sampled with. Default: ``snapshots.family``
            (set by the samplers), so :meth:`evaluate` need not be told again.
        validation : Snapshots or None, default=None
            Held-out closed-loop orbits (:func:`~kncontrol.sample_trajectories`) for
            multi-step model selection (see ``selection``).
        dask : str or distributed.Client or None, default=None
            For lazy snapshots (:meth:`~kncontrol.Snapshots.open` of a zarr store, ``solver="nystrom"``):
            run the pass over their chunks on this dask cluster (a scheduler address, or a client).
            Default: the active ``distributed.Client`` if there is one, else in this process, one
            chunk at a time (:mod:`kncontrol.learning.streaming`).
        """
        if family is None and snapshots is not None:
            family = getattr(snapshots, "family", None)
        return self._fit(snapshots, family=family, validation=validation, dask=dask)

    def _inputs(self, snapshots):
        if snapshots.kind != "closed-loop":
            raise ValueError("KoopmanNemytskii needs closed-loop snapshots (x, v, y); got open-loop data. "
                             "Use InputStateKoopman for (x, a, y) data.")
        return snapshots.v

    def _extra_fit(self, snapshots, kwargs):
        family = kwargs.get("family")
        if family is not None:
            from kncontrol.policies.family import PolicyFamily

            if not isinstance(family, PolicyFamily):
                raise TypeError(f"family must be a PolicyFamily; got {type(family).__name__}")
            if family.n_params != snapshots.v.shape[1] or family.n_states != snapshots.x.shape[1]:
                raise ValueError(
                    f"family {family.name!r} has {family.n_params} parameters and {family.n_states} states; "
                    f"the snapshots have {snapshots.v.shape[1]} and {snapshots.x.shape[1]}")
        self.family_ = family
        return family

    # ------------------------------------------------ multi-step selection
    def _validation_orbits(self, validation, n_states, n_inputs):
        """Validation orbits under fixed policies (``sample_trajectories``), stacked to one length."""
        if validation is None:
            return None
        from kncontrol.data.snapshots import Snapshots

        if not isinstance(validation, Snapshots) or validation.orbit is None or validation.v is None:
            raise TypeError("validation must be closed-loop trajectory Snapshots with an orbit index "
                            f"(from sample_trajectories); got {type(validation).__name__}"
                            + ("" if not isinstance(validation, Snapshots) else " without orbits"))
        if validation.x.shape[1] != n_states or validation.v.shape[1] != n_inputs:
            raise ValueError(f"validation has {validation.x.shape[1]} states and {validation.v.shape[1]} policy "
                             f"parameters; the snapshots have {n_states} and {n_inputs}")
        lengths = np.bincount(validation.orbit)
        steps = int(validation.meta.get("steps", lengths.max()))
        batch = validation.orbit_batch(steps)
        if batch.x0.shape[0] < 2:
            steps = int(np.max(lengths[lengths > 0]))
            batch = validation.orbit_batch(steps)
        if batch.x0.shape[0] == 0:
            raise ValueError("validation holds no orbit with a step")
        return batch

    def _orbit_predictions(self, C, P, X, W, kx, kw, batch):
        """Lifted and relift predictions ``(k, T, n_states)`` of the validation orbits' states."""
        T = batch.states.shape[1] - 1
        KV = kw.gram(batch.v, W)                                   # (k, m)
        B = kx.gram(X, batch.x0)                                   # (m, k)
        lifted = np.empty((KV.shape[0], T, X.shape[1]))
        relift = np.empty_like(lifted)
        x = batch.x0
        with np.errstate(over="ignore", invalid="ignore"):
            for t in range(T):
                c = KV.T * B
                lifted[:, t] = (C @ c).T
                B = P @ c
                bad = ~np.all(np.isfinite(x), axis=1)
                F = kx.gram(np.where(bad[:, None], 0.0, x), X) * KV
                x = F @ C.T
                x[bad] = np.nan
                relift[:, t] = x
        return lifted, relift

    @staticmethod
    def _orbit_error(pred, truth) -> float:
        """Relative multi-step RMSE ``||x_hat - x|| / ||x||`` over all steps and orbits (inf if not finite)."""
        num = float(np.sum((pred - truth) ** 2))
        den = float(np.sum(truth ** 2))
        return float(np.sqrt(num / max(den, 1e-300))) if np.isfinite(num) else float("inf")

    def _multistep_score(self, X, W, Y, kx, kw, G, ridge, batch):
        """Lifted and relift errors on the validation orbits ``batch`` of the estimate at ``(kx, kw, ridge)``."""
        import scipy.linalg as sla

        H = G + ridge * np.eye(G.shape[0])
        c, info = sla.lapack.dpotrf(H, lower=1, clean=1)
        if info != 0:
            return {"lifted_error": float("inf"), "relift_error": float("inf")}
        Theta = sla.cho_solve((c, True), np.eye(G.shape[0]), check_finite=False)
        lifted, relift = self._orbit_predictions(Y.T @ Theta, kx.gram(X, Y) @ Theta, X, W, kx, kw, batch)
        truth = batch.states[:, 1:]
        return {"lifted_error": self._orbit_error(lifted, truth), "relift_error": self._orbit_error(relift, truth)}

    def _validation_errors(self, batch) -> dict:
        lifted, relift = self._orbit_predictions(self.C_, self.P_, self.X_, self.W_, self.state_kernel_,
                                                 self.input_kernel_, batch)
        truth = batch.states[:, 1:]
        return {"lifted": self._orbit_error(lifted, truth), "relift": self._orbit_error(relift, truth),
                "steps": int(truth.shape[1]), "n_orbits": int(truth.shape[0])}

    @property
    def policy_kernel_(self):
        return self.input_kernel_

    # --------------------------------------------------------- prediction
    def predict(self, x, v) -> np.ndarray:
        """One-step successors ``x_hat+`` for paired ``(x_i, v_i)``: shape ``(n, n_states)``.

        A single ``v`` is broadcast to every ``x``.

        Parameters
        ----------
        x : array_like, shape (n, n_states) or (n_states,)
            States.
        v : array_like, shape (n, n_params) or (n_params,)
            Policy parameters, one per state or one for all.

        Examples
        --------
        The first step of :meth:`rollout`, and close to the true successor:

        >>> from kncontrol import sample_snapshots
        >>> from models import tank
        >>> p, f = tank.plant(), tank.policy_family()
        >>> model = KoopmanNemytskii(scales="sparsity", regularization=1e-8).fit(
        ...     sample_snapshots(p, f, 200, method="sobol", seed=0), family=f)
        >>> X0, v = np.array([[1.0], [-1.5]]), np.array([0.2])
        >>> x1 = model.predict(X0, v)
        >>> bool(np.allclose(x1, model.rollout(X0, v, 1)[:, 1]))
        True
        >>> bool(np.abs(x1 - p.step(X0, f(X0, v))).max() < 1e-2)
        True
        """
        return self._predict_pairs(x, v, "v")

    def _groups(self, X0, v):
        Vq = self._input_batch(v, X0.shape[0], "v")
        uniq, inv = np.unique(Vq, axis=0, return_inverse=True)
        return uniq, inv.ravel()

    def _forward(self, X0: np.ndarray, v_row: np.ndarray, steps: int, readout: np.ndarray) -> np.ndarray:
        """Reduced operator recursion for one policy; returns ``(n_x0, steps, q)`` (the estimate's ``forward``)."""
        return self.estimate_.forward(X0, v_row, steps, readout)

    def rollout(self, x0, v, steps: int) -> np.ndarray:
        """Multi-step prediction by the operator recursion: ``(n_x0, steps + 1, n_states)``.

        ``alpha^1 = Theta (k_V(v) ∘ k_X(x0))``, ``alpha^{t+1} = Theta (k_V(v) ∘ (G_XY alpha^t))``,
        ``x_hat_t = Y^T alpha^t``. ``v`` is one policy or one per initial state.

        Parameters
        ----------
        x0 : array_like, shape (n_x0, n_states) or (n_states,)
            Initial states.
        v : array_like, shape (n_x0, n_params) or (n_params,)
            Policy parameters, one per initial state or one for all.
        steps : int
            Number of steps.

        Examples
        --------
        Against the recursion on ``alpha`` written out with the dense
        matrices (the method itself runs a reduced recursion on ``P``):

        >>> from kncontrol import sample_snapshots
        >>> from models import tank
        >>> p, f = tank.plant(), tank.policy_family()
        >>> model = KoopmanNemytskii(scales="sparsity", regularization=1e-8).fit(
        ...     sample_snapshots(p, f, 200, method="sobol", seed=0), family=f)
        >>> X0, v = np.array([[1.0], [-1.5]]), np.array([0.2])
        >>> traj = model.rollout(X0, v, 5)
        >>> kv = model.policy_kernel_.gram(v[None], model.W_)[0][:, None]
        >>> alpha = model.Theta_ @ (kv * model.state_kernel_.gram(model.X_, X0))
        >>> hand = []
        >>> for t in range(5):
        ...     hand.append((model.Y_.T @ alpha).T)
        ...     alpha = model.Theta_ @ (kv * (model.GXY_ @ alpha))
        >>> traj.shape, bool(np.allclose(traj[:, 1:], np.stack(hand, axis=1)))
        ((2, 6, 1), True)
        >>> truth = p.simulate(X0, f.fixed(v), 5).states
        >>> bool(np.abs(traj - truth).max() < 2e-2)
        True
        """
        self._check_fitted()
        X0, _ = self._state_batch(x0, "x0")
        steps = check_steps(steps)
        uniq, inv = self._groups(X0, v)
        out = np.empty((X0.shape[0], steps + 1, self.n_states_))
        out[:, 0] = X0
        readout = self.C_.T
        with np.errstate(over="ignore", invalid="ignore"):
            for g, vrow in enumerate(uniq):
                idx = np.flatnonzero(inv == g)
                out[idx, 1:] = self._forward(X0[idx], vrow, steps, readout)
        bad = int(np.count_nonzero(~np.all(np.isfinite(out), axis=(1, 2))))
        if bad:
            warnings.warn(f"KoopmanNemytskii.rollout: the operator recursion overflowed for {bad} of {len(out)} "
                          "initial states (a growing lifted propagator, see spectral_radius(v)); those rows are "
                          "not finite. rollout_relift does not carry that growth", RuntimeWarning, stacklevel=2)
        return out

    def rollout_relift(self, x0, v, steps: int) -> np.ndarray:
        """The re-lifting predictor ``x_hat_{t+1} = F_hat(x_hat_t, v)`` (not the operator recursion).

        Parameters
        ----------
        x0 : array_like, shape (n, n_states) or (n_states,)
            Initial states.
        v : array_like, shape (n, n_params) or (n_params,)
            Policy parameters, one per initial state or one for all.
        steps : int
            Number of steps.

        Examples
        --------
        Against :meth:`predict` applied step by step:

        >>> from kncontrol import sample_snapshots
        >>> from models import tank
        >>> p, f = tank.plant(), tank.policy_family()
        >>> model = KoopmanNemytskii(scales="sparsity", regularization=1e-8).fit(
        ...     sample_snapshots(p, f, 200, method="sobol", seed=0), family=f)
        >>> X0, v = np.array([[1.0], [-1.5]]), np.array([0.2])
        >>> x, hand = X0, [X0]
        >>> for t in range(4):
        ...     x = model.predict(x, v)
        ...     hand.append(x)
        >>> bool(np.allclose(model.rollout_relift(X0, v, 4), np.stack(hand, axis=1)))
        True
        """
        self._check_fitted()
        X0, _ = self._state_batch(x0, "x0")
        steps = check_steps(steps)
        Vq = self._input_batch(v, X0.shape[0], "v")
        out = np.empty((X0.shape[0], steps + 1, self.n_states_))
        out[:, 0] = X0
        out[:, 1:] = self.estimate_.relift(X0, Vq, steps)
        return out

    def predict_observable(self, g, x0, v, steps: int | None = None) -> np.ndarray:
        """Predicted values of an observable ``g``.

        ``g`` is a callable ``g(states (n, n_states)) -> (n,) or (n, p)`` or a
        CasADi Function of one state. With ``steps=None``: the one-step
        prediction ``sum_i alpha_i g(y_i)``, shape ``(n, p)``. Otherwise the
        operator recursion for ``t = 0..steps``: shape ``(n, steps + 1, p)``
        (``t = 0`` is ``g(x0)`` itself).

        Parameters
        ----------
        g : callable or casadi.Function
            The observable.
        x0 : array_like, shape (n, n_states) or (n_states,)
            States.
        v : array_like, shape (n, n_params) or (n_params,)
            Policy parameters, one per state or one for all.
        steps : int or None, default=None
            Number of steps of the recursion; ``None`` for the one-step prediction.

        Examples
        --------
        One step: ``sum_i alpha_i g(y_i)`` with the coefficients of
        :meth:`~kncontrol.learning.edmd.KernelEDMD.coefficients`; several steps of the
        identity observable: :meth:`rollout`.

        >>> from kncontrol import sample_snapshots
        >>> from models import tank
        >>> p, f = tank.plant(), tank.policy_family()
        >>> model = KoopmanNemytskii(scales="sparsity", regularization=1e-8).fit(
        ...     sample_snapshots(p, f, 200, method="sobol", seed=0), family=f)
        >>> X0, v = np.array([[1.0], [0.5]]), np.array([0.2])
        >>> g = lambda Y: Y[:, 0] ** 2
        >>> bool(np.allclose(model.predict_observable(g, X0, v), model.coefficients(X0, v) @ g(model.Y_)[:, None]))
        True
        >>> bool(np.allclose(model.predict_observable(lambda Y: Y, X0, v, steps=4), model.rollout(X0, v, 4)))
        True
        """
        self._check_fitted()
        X0, _ = self._state_batch(x0, "x0")
        gY = values_of(g, self.estimate_.successors)
        if steps is None:
            return self.predict_observable_values(gY, X0, v)
        steps = check_steps(steps)
        readout = self.estimate_.recursion_readout(gY)
        uniq, inv = self._groups(X0, v)
        out = np.empty((X0.shape[0], steps + 1, gY.shape[1]))
        out[:, 0] = values_of(g, X0)
        for gi, vrow in enumerate(uniq):
            idx = np.flatnonzero(inv == gi)
            out[idx, 1:] = self._forward(X0[idx], vrow, steps, readout)
        return out
