r"""MPC on the learned input–state Koopman model (paper strategies 3–4, "open-loop Koopman MPC").

The optimal control problem at each step, from the measured ``x``, has the
horizon's actions as its only decision variables (single shooting, condensed)::

    min_{a_0..a_{N-1} in A}  sum_{t<N} d^t (x_t'Q x_t + a_t'R a_t) + x_N'Qf x_N,   x_0 = x

with the predicted states ``x_t`` of one of two formulations:

``formulation="lifted"`` (the paper's model)
    the operator recursion on RKHS coefficients,
    ``b_0 = k_X(x)``, ``c_t = k_A(a_t) ∘ b_t``, ``x_{t+1} = C c_t``,
    ``b_{t+1} = P c_t`` (:meth:`InputStateKoopman.rollout`). The paper
    carried the ``m x N`` coefficients as optimisation variables (25 000 for
    ``m = 1000``); here they are eliminated: they are a function of the
    actions, evaluated by ``N`` matrix–vector products.
``formulation="relift"``
    the one-step surrogate applied recursively, ``x_{t+1} = F_hat(x_t, a_t)``
    (:meth:`InputStateKoopman.rollout_relift`).

Solvers
-------
``solver="sqp"`` (default): sequential quadratic programming on the
condensed problem. The recursion is bilinear in ``(k_A(a_t), b_t)``, so its
derivatives are matrix products: one forward pass computes the trajectory
together with the forward sensitivities ``S_t = db_t/du`` (column 0 of each
product with ``P`` is the trajectory, the others the sensitivities, up to
``N n_actions`` columns), which give the exact gradient and the
Gauss–Newton Hessian; ``d k_A/da`` comes from the Wendland profile. The
box-constrained QP in the ``N n_actions`` actions is solved exactly (primal
active set) and an Armijo step is taken on the true objective.

- ``hessian="gauss-newton"`` (default): positive definite by construction.
- ``hessian="exact"``: adds the second-order terms (one adjoint sweep for
  ``mu_t = dJ/dc_t``); quadratic convergence near a solution, but the lifted
  objective is not convex away from it, so it is meant for converged solves
  from good starts (indefinite Hessians are floored at the curvature of the
  action penalty).

Lifted default: a *real-time iteration* (``max_iter=1``): one Gauss–Newton QP
per sampling instant, from the previous plan shifted by one step, and
``cold_max_iter=3`` iterations after a reset. Because the gradient is exact,
the fixed points of the iteration are the KKT points of the NLP; with
``max_iter`` large and ``tol`` small it is a converged solver (it matches
IPOPT to ``1e-9`` in the tests). Relift problems cost ``O(N m)`` per pass and
are iterated to convergence by default.

``solver="ipopt"``: the straightforward reference: single shooting in CasADi
(MX, with ``P``, ``C`` and the centres as DM constants inside one lifted
step Function called ``N`` times), exact Hessian by CasADi's AD, IPOPT with
tolerance ``1e-10``, warm-started with the shifted plan and bound multipliers
(``warm_start_init_point``, ``mu_init = 1e-6``, as the NMPC baseline does).

Matrix products with the dense ``m x m`` matrix ``P`` are memory bound for
few columns; on a loaded machine multi-threaded BLAS is many times slower
for them than one thread, so the SQP limits BLAS to ``blas_threads`` threads
(default 1, via ``threadpoolctl`` when it is installed) during each solve.
See ``docs/koopman_mpc.md`` for measured times.

Reduced propagator
------------------
``propagator="reduced"`` (lifted, SQP): the coefficient recursion's empirical balanced truncation
(:mod:`~kncontrol.control.koopman_reduced`): the order is the smallest whose neglected Hankel
singular values are at most ``hankel_tol`` of their sum; after the exact first step every product
runs in the ``r`` reduced coordinates, and each condensed Gauss–Newton QP is solved by OSQP
(polished on its active set). ``"full"`` (default) keeps the ``m x m`` propagator.

Modules: the condensed problems are in :mod:`~kncontrol.control.koopman_ocp`,
the SQP and its box QP in :mod:`~kncontrol.control.koopman_sqp`, the IPOPT
reference in :mod:`~kncontrol.control.koopman_ipopt`. The controller predicts
with the learned model as a :class:`~kncontrol.protocols.PredictionModel`
(:mod:`kncontrol.learning.surrogate`): no stand-in plant is built.
"""
from __future__ import annotations

import time

import numpy as np
import scipy.linalg as sla

from kncontrol._blas import blas_threads as limit_blas_threads
from kncontrol._validation import as_box, check_bool, check_positive
from kncontrol.control.checks import check_iterations, validate_options
from kncontrol.control.koopman_ipopt import KoopmanIpopt
from kncontrol.control.koopman_ocp import LiftedOCP, ReliftOCP
from kncontrol.control.koopman_reduced import DEFAULT_HANKEL_TOL, OsqpBoxQP, ReducedLiftedOCP, balanced_reduction
from kncontrol.control.koopman_sqp import CondensedSQP, box_qp
from kncontrol.control.mpc_base import MPCController, SolveOutcome
from kncontrol.learning.input_state import InputStateKoopman
from kncontrol.systems.plant import Plant

__all__ = ["KoopmanMPC", "box_qp"]

_FORMULATIONS = ("lifted", "relift")
_SOLVERS = ("sqp", "ipopt")
_HESSIANS = ("gauss-newton", "exact")
_GUESSES = ("lqr", "zero")
_PROPAGATORS = ("full", "reduced")
_ALLOWED = {"sqp": ("line_search",), "ipopt": ("ipopt_options", "hessian_approximation")}


def _check_construction(model, formulation, solver, options, propagator, plant, nx, na):
    """:class:`KoopmanMPC`'s checks of the formulation, solver, its options, the propagator and the plant."""
    if formulation not in _FORMULATIONS:
        raise ValueError(f"formulation must be one of {_FORMULATIONS}; got {formulation!r}")
    if solver not in _SOLVERS:
        raise ValueError(f"solver must be one of {_SOLVERS}; got {solver!r}")
    if formulation == "lifted" and not model.estimate_.forms_propagator:
        raise ValueError("formulation='lifted' needs the model's propagator P_, which an InputStateKoopman fitted "
                         "with solver='sparse' does not form; use formulation='relift', or fit with "
                         "solver='dense' or 'nystrom'")
    validate_options(options, f"KoopmanMPC(solver={solver!r})", _ALLOWED[solver])
    if propagator not in _PROPAGATORS:
        raise ValueError(f"propagator must be one of {_PROPAGATORS}; got {propagator!r}")
    if propagator == "reduced" and (formulation, solver) != ("lifted", "sqp"):
        raise ValueError("propagator='reduced' reduces the lifted recursion for the SQP: it needs "
                         f"formulation='lifted' and solver='sqp'; got formulation={formulation!r}, "
                         f"solver={solver!r}")
    if plant is not None and not isinstance(plant, Plant):
        raise TypeError(f"plant must be a kncontrol.Plant or None; got {type(plant).__name__}")
    if plant is not None and (plant.n_states, plant.n_actions) != (nx, na):
        raise ValueError(f"plant {plant.name!r} has {plant.n_states} states and {plant.n_actions} actions; "
                         f"the model has {nx} and {na}")


class KoopmanMPC(MPCController):
    """MPC on a learned :class:`~kncontrol.InputStateKoopman` model; ``mpc(x) -> a``.

    Parameters
    ----------
    model : InputStateKoopman
        The fitted input–state model.
    cost : QuadraticCost
        Stage ``Q``, ``R`` (positive definite), terminal ``Qf``, discount.
    horizon : int or None, default=None
        Overrides ``cost.horizon``.
    formulation : {"lifted", "relift"}, default="lifted"
        The prediction model (see the module docstring).
    solver : {"sqp", "ipopt"}, default="sqp"
        ``"sqp"`` (Gauss–Newton SQP with OSQP) or ``"ipopt"``.
    hessian : {"gauss-newton", "exact"} or None, default=None
        SQP Hessian model (``"exact"``: lifted formulation only); ``None`` means ``"gauss-newton"``.
    max_iter : int or None, default=None
        SQP iterations per warm-started step: default 1 for ``"lifted"`` (a
        real-time iteration: one Gauss–Newton QP per sampling instant, from
        the shifted previous plan) and 50 for ``"relift"``. IPOPT: its
        iteration limit.
    cold_max_iter : int or None, default=None
        SQP iterations on a cold start (first call after :meth:`reset`, or
        ``warm_start=False``); default 3 (lifted) or 50 (relift).
    tol : float or None, default=None
        SQP: stop when the QP step ``max |d|`` is below ``tol`` (default
        ``1e-6``); IPOPT: its ``tol`` (default ``1e-10``).
    warm_start : bool, default=True
        Start from the previous plan shifted by one step, padded with the
        learned model's LQR loop (:meth:`MPCController.shifted_guess`).
    initial_guess : {"lqr", "zero"}, default="lqr"
        Cold-start actions: the LQR loop of the learned surrogate's
        linearisation at the origin, or zeros.
    plant : Plant or None, default=None
        Only its action box and ``dt`` are used; the prediction model is the
        learned one. Default box: the action box of the training data
        (``model.a_bounds``).
    a_bounds : array_like, shape (n_actions, 2), or None, default=None
        The action box; overrides ``plant``.
    blas_threads : int or None, default=1
        BLAS threads during an SQP solve (``None`` leaves them alone).
    fallback : {"shift", "lqr", "zero"}, default="shift"
        See :class:`MPCController`; the LQR fallback uses the learned
        surrogate's linearisation, not the plant's.
    name : str or None, default=None
        Name of the controller (``None``: ``"koopman-mpc-<formulation>"``, with ``"-ipopt"`` for IPOPT).
    propagator : {"full", "reduced"}, default="full"
        ``"reduced"`` (lifted formulation, SQP only): the lifted recursion's empirical balanced
        truncation (:mod:`~kncontrol.control.koopman_reduced`), with its order ``r`` chosen by
        ``hankel_tol``, and each condensed Gauss–Newton QP solved by OSQP
        (:class:`~kncontrol.control.koopman_reduced.OsqpBoxQP`); ``"full"``: the ``m x m``
        propagator and the exact active-set QP.
    hankel_tol : float, default=1e-05
        ``"reduced"``: keep the smallest order whose neglected Hankel singular values sum to at most
        this share of their total (the same rule picks the action-kernel expansion's size).
    snapshot_orbits : int, default=32
        ``"reduced"``: sampled predictions behind the empirical Gramians.
    reduction_seed : int, default=0
        ``"reduced"``: seed of those samples.
    **options
        SQP: ``line_search``: ``"auto"`` (default) checks every step with an
        Armijo line search except the last step of a warm-started solve, which
        is taken as the QP gives it (the real-time iteration: with
        ``max_iter=1`` one pass over the recursion per sampling instant);
        ``True`` checks every step (one more forward sweep per solve), ``False``
        none of the last steps. IPOPT: ``ipopt_options``,
        ``hessian_approximation`` (``"exact"``, the default, or
        ``"limited-memory"``).

    Attributes
    ----------
    stats, last_plan, failures, summary(), reset() : see :class:`MPCController`; SQP
        records also hold ``function_evaluations`` and ``hessian_evaluations``.
    model : InputStateKoopman
        The prediction model: the fitted ``InputStateKoopman`` itself (a
        :class:`~kncontrol.protocols.PredictionModel`).
    plant : Plant or None
        The plant given, if any; ``dt`` is its sampling time (else the model's).
    engine : CondensedSQP or KoopmanIpopt
        The solver back end.
    reduction : BalancedReduction or None
        ``propagator="reduced"``: the balancing bases, order and Hankel singular values.

    Examples
    --------
    >>> from kncontrol import InputStateKoopman, QuadraticCost, sample_open_loop
    >>> from models import cstr
    >>> model = InputStateKoopman(scales="sparsity", regularization=1e-8).fit(
    ...     sample_open_loop(cstr.plant(), 200, method="sobol", seed=0))
    >>> mpc = KoopmanMPC(model, QuadraticCost.create(2, 1, Q=1, R=1, Qf=3), horizon=10)
    >>> a = mpc([0.2, -0.2])
    >>> a.shape, mpc.failures
    ((1,), 0)
    """

    def __init__(self, model, cost, horizon=None, formulation: str = "lifted", *, solver: str = "sqp",
                 hessian: str | None = None, max_iter: int | None = None, cold_max_iter: int | None = None,
                 tol: float | None = None, warm_start: bool = True, initial_guess: str = "lqr", plant=None,
                 a_bounds=None, blas_threads: int | None = 1, fallback: str = "shift", name: str | None = None,
                 propagator: str = "full", hankel_tol: float = DEFAULT_HANKEL_TOL, snapshot_orbits: int = 32,
                 reduction_seed: int = 0, **options):
        if not isinstance(model, InputStateKoopman):
            raise TypeError(f"model must be an InputStateKoopman; got {type(model).__name__}")
        predictor = model
        nx, na = predictor.n_states, predictor.n_actions          # NotFittedError before fit
        _check_construction(model, formulation, solver, options, propagator, plant, nx, na)
        if a_bounds is not None:
            box = as_box(a_bounds, "a_bounds", na)
        else:
            box = plant.a_bounds if plant is not None else predictor.a_bounds
        default_name = f"koopman-mpc-{formulation}" + ("-ipopt" if solver == "ipopt" else "")
        super().__init__(predictor, cost, horizon, fallback=fallback, name=name or default_name, a_bounds=box)
        self.plant = plant
        self.dt = plant.dt if plant is not None else predictor.dt
        self.formulation, self.solver = formulation, solver
        if initial_guess not in _GUESSES:
            raise ValueError(f"initial_guess must be one of {_GUESSES}; got {initial_guess!r}")
        self.initial_guess, self.warm_start = initial_guess, check_bool(warm_start, "warm_start")
        if tol is None:
            tol = 1e-6 if solver == "sqp" else 1e-10
        tol = check_positive(tol, "tol")
        max_iter = check_iterations(max_iter, "max_iter")
        cold_max_iter = check_iterations(cold_max_iter, "cold_max_iter")
        if blas_threads is not None and (isinstance(blas_threads, bool) or
                                         not isinstance(blas_threads, (int, np.integer)) or blas_threads < 1):
            raise ValueError(f"blas_threads must be a positive integer or None; got {blas_threads!r}")
        self.tol, self.blas_threads = tol, blas_threads
        self._x_end = None
        N = self.horizon
        self.propagator, self.reduction = propagator, None
        qp = None
        if propagator == "reduced":
            if hessian == "exact":
                raise ValueError("hessian='exact' is not available with propagator='reduced'; use 'gauss-newton'")
            with limit_blas_threads(self.blas_threads):
                self.reduction = balanced_reduction(self.model, self.cost, N, tol=hankel_tol,
                                                    n_orbits=snapshot_orbits, seed=reduction_seed)
                problem = ReducedLiftedOCP(self.model, self.cost, N, self.reduction, seed=reduction_seed)
            qp = OsqpBoxQP(N * na)
        if solver == "sqp":
            if propagator == "full":
                problem = (LiftedOCP if formulation == "lifted" else ReliftOCP)(self.model, self.cost, N)
            hessian = "gauss-newton" if hessian is None else hessian
            if hessian not in _HESSIANS:
                raise ValueError(f"hessian must be one of {_HESSIANS}; got {hessian!r}")
            if hessian not in problem.hessians:
                raise ValueError(f"hessian={hessian!r} is not available for formulation={formulation!r}; "
                                 f"use one of {problem.hessians}")
            lifted = formulation == "lifted"
            self.max_iter = max_iter if max_iter is not None else (1 if lifted else 50)
            cold = cold_max_iter if cold_max_iter is not None else (3 if lifted else 50)
            self.cold_max_iter = max(self.max_iter, cold)
            self.hessian = hessian
            ls = options.get("line_search", "auto")
            if ls not in (True, False, "auto"):
                raise ValueError(f"line_search must be True, False or 'auto'; got {ls!r}")
            self.line_search = ls
            self.engine = CondensedSQP(problem, np.tile(self.a_bounds[:, 0], N), np.tile(self.a_bounds[:, 1], N),
                                       hessian, self.max_iter, tol, qp=qp)
        else:
            if hessian is not None or cold_max_iter is not None:
                raise ValueError("hessian= and cold_max_iter= are SQP options; for IPOPT use "
                                 "hessian_approximation= and max_iter=")
            self.max_iter, self.cold_max_iter, self.hessian = max_iter, max_iter, None
            self.engine = KoopmanIpopt(self, **options)

    # ---------------------------------------------------- learned-model LQR
    @property
    def lqr_gain(self) -> np.ndarray:
        r"""Discrete LQR gain ``K`` (``a = -K x``) of the learned surrogate linearised at the origin.

        A linear–radial state kernel has :math:`\kappa(0, \cdot) = 0`, so the surrogate's ``B`` at
        the origin is exactly zero: where its ``A`` is unstable too, the Riccati equation has no
        stabilising solution. The gain (used only to pad warm starts) is then zero, and
        :attr:`lqr_note` says why.
        """
        if self._K is None:
            lin = self.model.linearize()
            A, B = lin.A, lin.B
            Q, R = self.cost.Q, self.cost.R
            self.lqr_note = None
            if not np.any(B):
                # no action reaches the state at the origin: the optimal gain is zero
                self._K = np.zeros((self.n_actions, self.n_states))
                self.lqr_note = "the surrogate's B is zero at the origin; LQR gain set to zero"
            else:
                try:
                    S = sla.solve_discrete_are(A, B, Q, R)
                    K = np.linalg.solve(R + B.T @ S @ B, B.T @ S @ A)
                except (np.linalg.LinAlgError, ValueError) as exc:
                    K = np.zeros((self.n_actions, self.n_states))
                    self.lqr_note = f"no stabilising Riccati solution for the surrogate's linearisation ({exc}); " \
                                    "LQR gain set to zero"
                self._K = K if np.all(np.isfinite(K)) else np.zeros((self.n_actions, self.n_states))
        return self._K

    # ------------------------------------------------------------- solving
    def _guess(self, x):
        """``(actions, shift)``: the last plan shifted by ``shift >= 1`` steps and padded with the
        learned model's LQR loop from the plan's predicted final state (as
        :meth:`MPCController.shifted_guess`, without re-simulating the plan), or the cold
        guess (``shift = 0``)."""
        if self.warm_start and self.has_plan() and self._x_end is not None:
            s = self.last_plan.shift
            _, pad = self.lqr_rollout(self._x_end, s)
            return np.vstack([self.last_plan.actions[s:], pad]), s
        return self.cold_guess(x, self.initial_guess)[1], 0

    def _reset_solver(self) -> None:
        self._x_end = None
        self.engine.reset()

    def _solve(self, x: np.ndarray) -> SolveOutcome:
        U0, shift = self._guess(x)
        cold = shift == 0
        t0 = time.perf_counter()
        if self.solver == "ipopt":
            U, X, J, st = self.engine.solve(x, U0, shift)
            self._x_end = X[-1].copy()
            return SolveOutcome(actions=U, states=X, success=bool(st.get("success", False)),
                                status=str(st.get("return_status", "")), iterations=int(st.get("iter_count", 0)),
                                objective=J, solver_time_s=time.perf_counter() - t0)
        with limit_blas_threads(self.blas_threads):
            check = self.line_search is True or (self.line_search == "auto" and cold)
            U, tr, info = self.engine.solve(x, U0, max_iter=self.cold_max_iter if cold else None, check_last=check)
        if info["success"]:
            # predicted final state of the plan (of the last evaluated iterate when the last
            # real-time step was not evaluated): where the next warm start is padded from
            self._x_end = info["x_end"]
        return SolveOutcome(actions=U, states=None if tr is None else tr.X, success=info["success"],
                            status=info["status"], iterations=info["iterations"], objective=info["objective"],
                            solver_time_s=time.perf_counter() - t0,
                            extra={"function_evaluations": info["function_evaluations"],
                                   "hessian_evaluations": info["hessian_evaluations"]})

    def predict(self, x, actions) -> np.ndarray:
        """States ``(steps + 1, n_states)`` this controller's formulation predicts for a plan from ``x``.

        Parameters
        ----------
        x : array_like, shape (n_states,)
            The initial state.
        actions : array_like, shape (steps, n_actions)
            The plan's actions.
        """
        if self.propagator == "reduced":
            return self.engine.problem.rollout(x, actions)
        if self.formulation == "lifted":
            return self.model.rollout(x, actions)[0]
        return self.model.rollout_relift(x, actions)[0]
