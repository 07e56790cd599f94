r"""The open-loop (input–state) kernel Koopman operator (paper eq. (1), strategies 3–6).

:class:`InputStateKoopman` learns :math:`O: \phi_x \otimes \phi'_a \mapsto \phi_{f(x, a)}`
from open-loop snapshots ``(x_j, a_j, y_j = f(x_j, a_j))`` by kernel EDMD. It
shares its core with :class:`~kncontrol.KoopmanNemytskii`
(:class:`~kncontrol.learning.edmd.KernelEDMD`); only the second kernel differs: an
*action* kernel :math:`\kappa_A(a, a')` instead of a policy kernel.

Lifted model (the operator recursion on RKHS coefficients). With
:math:`P = G_{XY}\Theta`, :math:`C = Y^\top\Theta`, :math:`b^0 = k_X(x_0)` and
:math:`c^t = k_A(a_t) \circ b^t`:

.. math::

    \hat x_{t+1} = C c^t, \qquad b^{t+1} = P c^t,

which is :math:`\alpha^{t+1} = \Theta (k_A(a_t) \circ (G_{XY}\alpha^t))`,
:math:`\hat x_t = Y^\top \alpha^t` with :math:`b^t = G_{XY}\alpha^t` (so that
no product with :math:`\Theta` is formed twice). This is the model of
:meth:`InputStateKoopman.rollout` and of the Koopman MPC. Feeding predicted
states back into the one-step map, :math:`\hat x_{t+1} = \hat F(\hat x_t, a_t)`,
is a different predictor, offered as :meth:`InputStateKoopman.rollout_relift`.

Open-loop Koopman synthesis (paper strategies 5–6,
:meth:`InputStateKoopman.evaluate`) composes a policy with the lifted model:
:math:`a_t = u(\hat x_t \mid v)`, :math:`\hat x_0 = x_0`.
"""
from __future__ import annotations

import numpy as np

from kncontrol._params import Options, declare_params, store_params
from kncontrol._validation import as_array, as_batch, check_finite, check_positive
from kncontrol.learning import open_loop_evaluation
from kncontrol.learning.edmd import KernelEDMD
from kncontrol.learning.evaluation_args import EVALUATE_CONSTRAINTS
from kncontrol.learning.sparse import DEFAULT_N_NEIGHBORS
from kncontrol.learning.surrogate import SurrogateModel
from kncontrol.kernels import LinearRadialKernel, RadialKernel
from kncontrol.kernels.derivatives import kernel_derivatives  # noqa: F401  (public here too)

__all__ = ["InputStateKoopman", "kernel_derivatives"]

EVALUATE_FORMULATIONS = open_loop_evaluation.EVALUATE_FORMULATIONS


class InputStateKoopman(SurrogateModel, KernelEDMD):
    r"""Kernel-EDMD estimate of the open-loop (input–state) Koopman operator.

    Parameters
    ----------
    state_kernel : RadialKernel or LinearRadialKernel or None, default=None
        Kernel on states; ``None``: linear–radial Wendland (``k = 2``), whose predictions are
        exactly 0 at ``x = 0`` for every action.
    action_kernel : RadialKernel or None, default=None
        Kernel on actions; default radial Wendland (``k = 2``).
    regularization : float or "auto", default="auto"
        ``beta`` in :math:`\Theta = (G + m\beta I)^{-1}`, or chosen by
        leave-one-out error (see :class:`~kncontrol.learning.edmd.KernelEDMD`).
    rank : None, default=None
        Kept for the same option set as :class:`KoopmanNemytskii`; only ``None``
        (the full model) is offered here.
    reduced_rank : bool, default=False
        See :class:`~kncontrol.learning.edmd.KernelEDMD`.
    scales : {"auto", "sparsity", "fixed"}, default="auto"
        ``"auto"`` (leave-one-out), ``"sparsity"`` or ``"fixed"``; see :class:`~kncontrol.learning.edmd.KernelEDMD`.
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
    selection : {"auto", "loo"}, default="auto"
        Leave-one-out one-step selection (open-loop data has no validation orbits).
    add_equilibrium : bool or None, default=None
        Append the datum ``(x, a) = (0, 0) -> 0`` (Bold et al.), so that a
        radial surrogate is (up to the ridge term) exact at the equilibrium.
        ``None`` means True for a radial state kernel and False for a
        linear–radial one, for which it would be a zero row of the Gram
        matrix (``kappa(0, .) = 0``); ``True`` with a linear–radial kernel is
        an error.
    solver : {"dense", "nystrom", "sparse", "auto"}, default="dense"
        ``"dense"``, ``"nystrom"`` with ``n_centers`` centres,
        ``"sparse"`` with radii for ``n_neighbors`` neighbours (:mod:`kncontrol.learning.sparse`; no
        ``P_`` or ``Theta_``, so no :meth:`to_casadi_lifted`), or ``"auto"``; see
        :class:`~kncontrol.learning.edmd.KernelEDMD`.
    n_centers : int or None, default=None
        See :class:`~kncontrol.learning.edmd.KernelEDMD`.
    n_neighbors : int, default=64
        Neighbours inside the kernels' support with ``solver="sparse"``; see
        :class:`~kncontrol.learning.edmd.KernelEDMD`.

    Attributes
    ----------
    X_, W_, Y_ : the data used (``W_`` holds the actions), including the
        equilibrium datum if it was added (``solver="nystrom"``: the centres' rows).
    Theta_, C_, P_, GXY_ : fitted matrices (see the module docstring); with
        ``solver="nystrom"`` only ``C_`` and ``P_`` (over the centres), and ``A_``, ``nystrom_``.
    equilibrium_index_ : int or None
        Row of ``X_`` holding the ``(0, 0) -> 0`` datum, or ``None``.
    x_bounds_, a_bounds_ : (n, 2) arrays
        The sampling box of the data (``snapshots.meta["box"]``, else the
        data's bounding box); the Koopman MPC takes its action box from here.
    fit_info_ : :class:`~kncontrol.learning.edmd.FitInfo`

    Examples
    --------
    >>> from kncontrol import sample_open_loop
    >>> from kncontrol.kernels import RadialKernel
    >>> from models import cstr
    >>> p = cstr.plant()
    >>> data = sample_open_loop(p, 300, method="sobol", seed=0)
    >>> model = InputStateKoopman().fit(data)
    >>> x1 = model.predict([0.1, -0.1], [0.2])
    >>> bool(np.abs(x1 - p.step([0.1, -0.1], [0.2])).max() < 1e-3)
    True
    >>> model.rollout([0.1, -0.1], np.zeros((5, 1))).shape   # (n, steps + 1, n_states)
    (1, 6, 2)
    >>> radial = InputStateKoopman(state_kernel=RadialKernel(k=2), scales="sparsity",
    ...                            regularization=1e-8).fit(data)
    >>> radial.equilibrium_index_, radial.X_[-1].tolist(), radial.Y_[-1].tolist()
    (300, [0.0, 0.0], [0.0, 0.0])
    """

    _input_name = "a"
    _input_kernel_param = "action_kernel"
    _parameter_constraints = {
        **{k: v for k, v in KernelEDMD._parameter_constraints.items() if k != "input_kernel"},
        "action_kernel": [None, RadialKernel],
        "add_equilibrium": [None, "boolean"],
        # No rank-r option: the composed recursion of evaluate() cannot share a
        # per-policy matrix, and a compressed P is amplified by |C| (the cost errors
        # this gave: docs/concepts/kernel-edmd.md, "Rank"), so only the full model is offered.
        "rank": [None],
        # no validation orbits for open-loop data, so no multi-step selection
        "selection": [Options(("auto", "loo"))],
    }
    _chunk_columns = 2048

    # -------------------------------------------------- what the model can do (kncontrol.protocols.CostModel)
    #: The operator is indexed by actions: a policy family is composed with it, so it has no policy kernel.
    policy_indexed = False
    #: The formulations ``evaluate`` runs (besides ``"auto"``).
    formulations = ("lifted", "relift")
    #: No cross-fitted cost ensemble: ``evaluate(..., return_std=True)`` is refused.
    predicts_cost_std = False

    def resolve_formulation(self, horizon: int) -> str:
        """The formulation ``evaluate(formulation="auto")`` runs: the composed lifted recursion, or relift
        for a fit without a propagator (``solver="sparse"``, where a lifted step is a sparse solve).
        The horizon does not enter.

        Parameters
        ----------
        horizon : int
            The cost horizon (not used).
        """
        self._check_fitted()
        return "lifted" if self.estimate_.forms_propagator else "relift"

    def support_count(self, v) -> None:
        """``None``: every policy is composed with the same operator; no policy kernel limits its support.

        Parameters
        ----------
        v : array_like
            A policy parameter vector (not used).
        """
        return None

    def spectral_radius(self, v) -> None:
        """``None``: the composed recursion's propagator depends on the predicted states, not on ``v`` alone.

        Parameters
        ----------
        v : array_like
            A policy parameter vector (not used).
        """
        return None

    def __init__(self, *, state_kernel=None, action_kernel=None, regularization="auto", rank=None,
                 reduced_rank=False, scales="auto", sparsity_target=0.5, scale_factors=(0.5, 1.0, 2.0, 4.0, 8.0),
                 regularization_grid=(1e-10, 1e-7, 1e-4), drop_origin=True, selection_subsample=600,
                 seed=0, selection="auto", add_equilibrium=None, solver="dense", n_centers=None,
                 n_neighbors=DEFAULT_N_NEIGHBORS):
        store_params(self, locals())

    @property
    def action_kernel_(self):
        """The fitted action kernel (alias of ``input_kernel_``)."""
        return self.input_kernel_

    # ---------------------------------------------------------------- fit
    def _inputs(self, snapshots):
        if snapshots.kind != "open-loop":
            raise ValueError("InputStateKoopman needs open-loop snapshots (x, a, y), e.g. from "
                             "sample_open_loop; got closed-loop data (x, v, y). Use KoopmanNemytskii "
                             "for closed-loop data.")
        return snapshots.a

    def _resolve_kernels(self):
        sk = self.state_kernel if self.state_kernel is not None else LinearRadialKernel(k=2)
        if not isinstance(sk, (RadialKernel, LinearRadialKernel)):
            raise TypeError("state_kernel must be a RadialKernel or a LinearRadialKernel; "
                            f"got {type(sk).__name__}")
        if self.action_kernel is not None and not isinstance(self.action_kernel, RadialKernel):
            raise TypeError(f"action_kernel must be a RadialKernel; got {type(self.action_kernel).__name__}")
        add = self.add_equilibrium
        if add is None:
            add = isinstance(sk, RadialKernel)
        elif not isinstance(add, (bool, np.bool_)):
            raise TypeError(f"add_equilibrium must be True, False or None; got {add!r}")
        elif add and isinstance(sk, LinearRadialKernel):
            raise ValueError("add_equilibrium=True has no effect with a linear-radial state kernel: "
                             "kappa(0, .) = 0 makes the datum (0, 0) a zero row of the Gram matrix, and "
                             "every prediction is already exactly 0 at x = 0. Use a RadialKernel or "
                             "add_equilibrium=None/False.")
        return bool(add)

    def fit(self, snapshots):
        """Learn the operator from open-loop snapshots; returns ``self``.

        Parameters
        ----------
        snapshots : Snapshots
            Open-loop snapshots ``(x, a, y)`` (:func:`~kncontrol.sample_open_loop`).

        Examples
        --------
        >>> from kncontrol import sample_open_loop
        >>> from models import cstr
        >>> p = cstr.plant()
        >>> data = sample_open_loop(p, 200, method="sobol", seed=0)
        >>> model = InputStateKoopman().fit(data)              # scales and beta by leave-one-out
        >>> model.n_samples_, model.equilibrium_index_, model.x_bounds_.tolist(), model.a_bounds_.tolist()
        (200, None, [[-0.25, 0.25], [-0.25, 0.25]], [[-1.0, 1.0]])
        >>> model.data_hash_ == data.data_hash()
        True
        >>> X, A = np.array([[0.1, -0.2], [0.2, 0.1]]), np.array([[0.3], [-0.5]])
        >>> bool(np.abs(model.predict(X, A) - p.step(X, A)).max() < 2e-2)
        True
        """
        from kncontrol.data.snapshots import Snapshots

        if not isinstance(snapshots, Snapshots):
            raise TypeError(f"snapshots must be a kncontrol.Snapshots; got {type(snapshots).__name__}")
        self._inputs(snapshots)
        add = self._resolve_kernels()
        data = snapshots
        if add:
            zx = ~np.any(snapshots.x != 0.0, axis=1) & ~np.any(snapshots.a != 0.0, axis=1) & \
                ~np.any(snapshots.y != 0.0, axis=1)
            if not np.any(zx):
                nx, na = snapshots.x.shape[1], snapshots.a.shape[1]
                data = Snapshots(np.vstack([snapshots.x, np.zeros((1, nx))]), None,
                                 np.vstack([snapshots.a, np.zeros((1, na))]),
                                 np.vstack([snapshots.y, np.zeros((1, nx))]), "open-loop",
                                 dict(snapshots.meta, equilibrium_datum=True))
        self._validate_params()
        self._fit(data)
        self.data_hash_ = snapshots.data_hash()
        nx = snapshots.x.shape[1]
        box = snapshots.meta.get("box")
        box = np.asarray(box, dtype=float) if box is not None else None
        if box is None or box.shape != (nx + snapshots.a.shape[1], 2):
            Z = np.hstack([snapshots.x, snapshots.a])
            box = np.stack([Z.min(axis=0), Z.max(axis=0)], axis=1)
        self.x_bounds_, self.a_bounds_ = box[:nx].copy(), box[nx:].copy()
        idx = None
        if add:
            hit = np.flatnonzero(~np.any(self.X_ != 0.0, axis=1) & ~np.any(self.W_ != 0.0, axis=1))
            idx = int(hit[-1]) if hit.size else None
        self.equilibrium_index_ = idx
        return self

    # --------------------------------------------------------- prediction
    def predict(self, x, a) -> np.ndarray:
        """One-step successors ``x_hat+ = F_hat(x, a)`` for paired rows: ``(n, n_states)``.

        A single ``a`` is broadcast to every ``x``; a single ``x`` gives a single row.

        Parameters
        ----------
        x : array_like, shape (n, n_states) or (n_states,)
            States.
        a : array_like, shape (n, n_actions) or (n_actions,)
            Actions, one per state or one for all.

        Examples
        --------
        The first step of :meth:`rollout`; exactly 0 at ``x = 0`` (linear–radial kernel):

        >>> from kncontrol import sample_open_loop
        >>> from models import cstr
        >>> model = InputStateKoopman(scales="sparsity", regularization=1e-8).fit(
        ...     sample_open_loop(cstr.plant(), 200, method="sobol", seed=0))
        >>> X = np.array([[0.1, -0.2], [0.2, 0.1]])
        >>> x1 = model.predict(X, [0.3])                           # one action for both states
        >>> x1.shape, bool(np.allclose(x1, model.rollout(X, [[0.3]])[:, 1]))
        ((2, 2), True)
        >>> model.predict([0.1, -0.2], [0.3]).shape, model.predict([0.0, 0.0], [0.7]).tolist()
        ((2,), [0.0, 0.0])
        """
        return self._predict_pairs(x, a, "a")

    def _check_actions(self, actions, n_x0: int, steps=None, name: str = "actions"):
        """``(n, steps, n_actions)`` from ``(n, steps, n_actions)`` or ``(steps, n_actions)``."""
        arr = as_array(actions, name, "a numeric array")
        na = self.n_inputs_
        if arr.ndim == 1 and na == 1:
            arr = arr[:, None]
        if arr.ndim == 2:
            arr = arr[None]
        if arr.ndim != 3:
            raise ValueError(f"{name} must have shape (n, steps, {na}) or (steps, {na}); got shape {arr.shape}")
        if arr.shape[2] != na:
            raise ValueError(f"{name} has the wrong width: expected {na} action components (last axis) "
                             f"instead of {arr.shape[2]} (shape {arr.shape})")
        if arr.shape[1] == 0:
            raise ValueError(f"{name} must hold at least one step; got shape {arr.shape}")
        if steps is not None:
            steps = int(check_positive(steps, "steps", integer=True))
            if arr.shape[1] != steps:
                raise ValueError(f"{name} has the wrong length: expected {steps} steps instead of "
                                 f"{arr.shape[1]} (shape {arr.shape})")
        if arr.shape[0] not in (1, n_x0) and n_x0 != 1:
            raise ValueError(f"{name} must hold 1 or {n_x0} sequences (one per initial state); "
                             f"got {arr.shape[0]} (shape {arr.shape})")
        check_finite(arr, name)
        return arr

    def _rollout_inputs(self, x0, actions, steps):
        self._check_fitted()
        X0, _ = self._state_batch(x0, "x0")
        A = self._check_actions(actions, X0.shape[0], steps)
        n = max(X0.shape[0], A.shape[0])
        if X0.shape[0] != n:
            X0 = np.repeat(X0, n, axis=0)
        if A.shape[0] != n:
            A = np.repeat(A, n, axis=0)
        return X0, A

    def lift(self, x) -> np.ndarray:
        """Lifted initial coefficients ``b^0 = k_X(x)``: shape ``(m, n)`` (one column per state).

        Parameters
        ----------
        x : array_like, shape (n, n_states)
            States, one per row.

        Examples
        --------
        One step of the lifted model, ``x_hat+ = C (k_A(a) ∘ b^0)``, is :meth:`predict`:

        >>> from kncontrol import sample_open_loop
        >>> from models import cstr
        >>> model = InputStateKoopman(scales="sparsity", regularization=1e-8).fit(
        ...     sample_open_loop(cstr.plant(), 200, method="sobol", seed=0))
        >>> X, A = np.array([[0.1, -0.2], [0.2, 0.1]]), np.array([[0.3], [-0.5]])
        >>> b0 = model.lift(X)
        >>> b0.shape
        (200, 2)
        >>> x1 = (model.C_ @ (model.action_kernel_.gram(model.W_, A) * b0)).T
        >>> bool(np.allclose(x1, model.predict(X, A)))
        True
        """
        self._check_fitted()
        X, _ = self._state_batch(x)
        return self.state_kernel_.gram(self.X_, X)

    def rollout(self, x0, actions, steps: int | None = None) -> np.ndarray:
        r"""Multi-step prediction for given action sequences by the operator recursion.

        :math:`\alpha^1 = \Theta(k_A(a_0) \circ k_X(x_0))`,
        :math:`\alpha^{t+1} = \Theta(k_A(a_t) \circ (G_{XY}\alpha^t))`,
        :math:`\hat x_t = Y^\top\alpha^t` (computed as ``x_hat_{t+1} = C c^t``,
        ``b^{t+1} = P c^t``, ``c^t = k_A(a_t) ∘ b^t``).

        Parameters
        ----------
        x0 : array_like, shape (n, n_states) or (n_states,)
            Initial states.
        actions : array_like
            (n, steps, n_actions) or (steps, n_actions), shared by all ``x0``
            (or one initial state shared by all sequences).
        steps : int or None, default=None
            If given, ``actions`` must hold exactly this many steps.

        Returns
        -------
        ndarray, shape (n, steps + 1, n_states); ``[:, 0]`` is ``x0``.

        Examples
        --------
        Against the recursion on ``alpha`` written out with ``Theta`` and ``G_XY``:

        >>> from kncontrol import sample_open_loop
        >>> from models import cstr
        >>> model = InputStateKoopman(scales="sparsity", regularization=1e-8).fit(
        ...     sample_open_loop(cstr.plant(), 200, method="sobol", seed=0))
        >>> A = np.array([[0.3], [-0.1], [0.5], [0.0]])
        >>> traj = model.rollout([0.1, -0.2], A)
        >>> ka = lambda a: model.action_kernel_.gram(model.W_, a[None])
        >>> alpha = model.Theta_ @ (ka(A[0]) * model.lift([0.1, -0.2]))
        >>> hand = []
        >>> for t in range(4):
        ...     hand.append((model.Y_.T @ alpha).ravel())
        ...     if t < 3:
        ...         alpha = model.Theta_ @ (ka(A[t + 1]) * (model.GXY_ @ alpha))
        >>> traj.shape, bool(np.allclose(traj[0, 1:], hand))
        ((1, 5, 2), True)
        """
        X0, A = self._rollout_inputs(x0, actions, steps)
        n, T = A.shape[0], A.shape[1]
        out = np.empty((n, T + 1, self.n_states_))
        out[:, 0] = X0
        out[:, 1:] = self.estimate_.rollout_open_loop(X0, A, self._chunk_columns)
        return out

    def rollout_relift(self, x0, actions, steps: int | None = None) -> np.ndarray:
        """The re-lifting predictor ``x_hat_{t+1} = F_hat(x_hat_t, a_t)`` (not the operator recursion).

        Arguments and shape as :meth:`rollout`.

        Parameters
        ----------
        x0 : array_like, shape (n, n_states) or (n_states,)
            Initial states, as :meth:`rollout`.
        actions : array_like
            Action sequences, as :meth:`rollout`.
        steps : int or None, default=None
            Number of steps, as :meth:`rollout`.

        Examples
        --------
        Against :meth:`predict` applied step by step:

        >>> from kncontrol import sample_open_loop
        >>> from models import cstr
        >>> model = InputStateKoopman(scales="sparsity", regularization=1e-8).fit(
        ...     sample_open_loop(cstr.plant(), 200, method="sobol", seed=0))
        >>> A = np.array([[0.3], [-0.1], [0.5]])
        >>> x, hand = np.array([0.1, -0.2]), [np.array([0.1, -0.2])]
        >>> for a in A:
        ...     x = model.predict(x, a)
        ...     hand.append(x)
        >>> bool(np.allclose(model.rollout_relift([0.1, -0.2], A)[0], hand))
        True
        """
        X0, A = self._rollout_inputs(x0, actions, steps)
        n, T = A.shape[0], A.shape[1]
        out = np.empty((n, T + 1, self.n_states_))
        out[:, 0] = X0
        for t in range(T):
            out[:, t + 1] = self._features(out[:, t], A[:, t]) @ self.C_.T
        return out

    # ------------------------------------------------------------- CasADi
    def to_casadi(self, name: str = "koopman_surrogate"):
        """The learned one-step surrogate ``(x, a) -> x_hat+`` as a CasADi Function (MX).

        Kernel centres and ``C`` are DM constants built once; the kernel
        columns are evaluated with matrix operations (no per-centre graphs).

        Parameters
        ----------
        name : str, default="koopman_surrogate"
            Name of the CasADi Function.

        Examples
        --------
        >>> from kncontrol import sample_open_loop
        >>> from models import cstr
        >>> model = InputStateKoopman(scales="sparsity", regularization=1e-8).fit(
        ...     sample_open_loop(cstr.plant(), 200, method="sobol", seed=0))
        >>> F = model.to_casadi()
        >>> x, a = np.array([0.1, -0.2]), np.array([0.3])
        >>> bool(np.allclose(np.asarray(F(x, a)).ravel(), model.predict(x, a), rtol=1e-10, atol=1e-13))
        True
        """
        import casadi as ca

        self._check_fitted()
        x, a = ca.MX.sym("x", self.n_states_), ca.MX.sym("a", self.n_inputs_)
        feat = self.state_kernel_.casadi(x, self.X_) * self.input_kernel_.casadi(a, self.W_)
        return ca.Function(name, [x, a], [ca.mtimes(ca.DM(self.C_), feat)], ["x", "a"], ["x_next"])

    def to_casadi_lifted(self, name: str = "koopman_lifted"):
        """The lifted model in CasADi: ``(lift, step)`` Functions.

        ``lift: x -> b^0 = k_X(x)`` (``m x 1``) and
        ``step: (b, a) -> (b_next, x_next)`` with ``c = k_A(a) ∘ b``,
        ``b_next = P c``, ``x_next = C c``. ``P`` and ``C`` are DM constants
        stored once inside ``step``; calling ``step`` ``N`` times in an MX graph
        does not copy them.

        Parameters
        ----------
        name : str, default="koopman_lifted"
            Prefix of the two Functions' names (``<name>_lift``, ``<name>_step``).

        Examples
        --------
        >>> from kncontrol import sample_open_loop
        >>> from models import cstr
        >>> model = InputStateKoopman(scales="sparsity", regularization=1e-8).fit(
        ...     sample_open_loop(cstr.plant(), 200, method="sobol", seed=0))
        >>> lift, step = model.to_casadi_lifted()
        >>> b = lift([0.1, -0.2])
        >>> xs = []
        >>> for a in (0.3, -0.1):
        ...     b, x = step(b, a)
        ...     xs.append(np.asarray(x).ravel())
        >>> ref = model.rollout([0.1, -0.2], [[0.3], [-0.1]])[0, 1:]
        >>> bool(np.allclose(np.array(xs), ref, rtol=1e-9, atol=1e-12))
        True
        """
        import casadi as ca

        self._check_fitted()
        if not self.estimate_.forms_propagator:
            raise ValueError(f"to_casadi_lifted needs the m x m propagator P = G_XY Theta, which solver={self.solver_!r} "
                             "does not form; use to_casadi (the one-step surrogate) or solver='dense'/'nystrom'")
        m = self.X_.shape[0]                   # the samples (solver="nystrom": the centres) the model runs on
        x = ca.MX.sym("x", self.n_states_)
        lift = ca.Function(f"{name}_lift", [x], [self.state_kernel_.casadi(x, self.X_)], ["x"], ["b"])
        b, a = ca.MX.sym("b", m), ca.MX.sym("a", self.n_inputs_)
        c = self.input_kernel_.casadi(a, self.W_) * b
        step = ca.Function(f"{name}_step", [b, a], [ca.mtimes(ca.DM(self.P_), c), ca.mtimes(ca.DM(self.C_), c)],
                           ["b", "a"], ["b_next", "x_next"])
        return lift, step

    # -------------------------------------------------- policy evaluation
    @declare_params(EVALUATE_CONSTRAINTS)
    def evaluate(self, cost, V, X0, family=None, action_cost: str | None = None,
                 batch_size: int | None = None, progress: bool = False, method: str = "auto",
                 formulation: str = "auto", return_std: bool = False) -> np.ndarray:
        r"""Predicted accumulated cost of each policy from each initial state: ``(n_policies, n_x0)``.

        Open-loop Koopman synthesis (paper strategies 5–6): each policy is
        composed with the lifted model, :math:`a_t = u(\hat x_t \mid v)`,
        :math:`\hat x_0 = x_0`, :math:`c^t = k_A(a_t) \circ b^t`,
        :math:`\hat x_{t+1} = C c^t`, :math:`b^{t+1} = P c^t`, and
        ``psi = sum_{t<T} gamma^t (x_t'Q x_t + a_t'R a_t) + x_T'Qf x_T``,
        ``T = cost.horizon`` (the cost of :meth:`KoopmanNemytskii.evaluate`).

        Parameters
        ----------
        cost : QuadraticCost
            The accumulated cost to predict.
        V : array_like, shape (n_policies, n_params)
            Policy parameters (inside the family's box).
        X0 : array_like, shape (n_x0, n_states)
            Initial states.
        family : PolicyFamily or None, default=None
            Required (the operator itself knows no policies); ``n_states`` and
            ``n_actions`` must match the model.
        action_cost : {"plugin", "observable"} or None, default=None
            How ``r(a_t)`` is read for ``t >= 1`` (``None``: ``"plugin"``): ``"plugin"`` uses the action
            fed to the model, ``u(x_hat_t | v)``; ``"observable"`` the operator's
            prediction of the observable ``u(. | v)``,
            ``sum_i alpha^t_i u(y_i | v)``. The action fed to the model is
            ``u(x_hat_t | v)`` in both cases.
        batch_size : int or None, default=None
            Policies per chunk (default ``None``: 64; all of a chunk's policies ×
            initial states are propagated as one matrix product per step).
        progress : bool, default=False
            Show a progress bar over the batches of policies.
        method : {"auto", "batched", "reference"}, default="auto"
            ``"batched"`` (= ``"auto"``, alias ``"exact"``) is the batched lifted recursion;
            ``"reference"`` (alias ``"loop"``) the literal per-policy, per-state recursion
            :math:`\alpha^{t+1} = \Theta(k_A(a_t) \circ (G_{XY}\alpha^t))` (a
            reference, slow).
        formulation : {"auto", "lifted", "relift"}, default="auto"
            ``"lifted"`` (= ``"auto"``, the default: the paper's composition) propagates the RKHS
            coefficients as above. ``"relift"`` composes the policy with the
            one-step surrogate instead, :math:`\hat x_{t+1} = \hat F(\hat x_t,
            u(\hat x_t \mid v))` (:meth:`rollout_relift`): ``O(m)`` per pair and
            step instead of ``O(m^2)``, and it does not carry the lifted
            recursion's error growth (see the comparison study); only
            ``action_cost="plugin"`` and ``method="auto"`` apply.
        return_std : bool, default=False
            Not available for this model: ``True`` raises ``ValueError``.

        Notes
        -----
        Unlike the Koopman–Nemytskii evaluation, where a policy's kernel
        vector is shared by all initial states (so the recursion can run on
        the readout side, independent of ``n_x0``), here the action kernel
        vector depends on each predicted state: every (policy, initial
        state) pair carries its own ``m``-vector, and a step costs one
        ``m x m`` matrix product per pair, ``2 m^2 n_policies n_x0`` flops.

        ``return_std`` is in the signature shared with :meth:`KoopmanNemytskii.evaluate`; the
        input–state operator states no uncertainty (it has no cost ensemble), so ``True`` is refused
        with a ``ValueError`` and :func:`~kncontrol.synthesize` minimises its mean.

        Examples
        --------
        >>> from kncontrol import QuadraticCost, sample_open_loop
        >>> from models import cstr
        >>> model = InputStateKoopman(scales="sparsity", regularization=1e-8).fit(
        ...     sample_open_loop(cstr.plant(), 200, method="sobol", seed=0))
        >>> cost = QuadraticCost.create(2, 1, Q=1.0, R=1.0, Qf=3.0, horizon=10)
        >>> V = [[-0.5, 0.1], [-0.2, 0.0]]
        >>> X0 = [[0.2, -0.1], [-0.1, 0.2], [0.1, 0.1]]
        >>> J = model.evaluate(cost, V, X0, family=cstr.policy_family(2))
        >>> J.shape
        (2, 3)
        >>> bool(np.allclose(J, model.evaluate(cost, V, X0, family=cstr.policy_family(2), method="reference")))
        True
        """
        return open_loop_evaluation.evaluate(self, cost, V, X0, family, action_cost, batch_size, progress, method,
                                             formulation, return_std)

    def _evaluate_relift(self, cost, Vc, X0, family, rows: int = 256):
        """The policy composed with the one-step surrogate (:func:`.open_loop_evaluation.relift_costs`)."""
        return open_loop_evaluation.relift_costs(self, cost, Vc, X0, family, rows)
