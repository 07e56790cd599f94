"""Nonlinear MPC on the true model: do-mpc (as in the paper) or a native CasADi formulation.

The optimal control problem solved at each step, from the measured ``x``::

    min   sum_{k<N} d^k (x_k'Q x_k + a_k'R a_k) + x_N'Qf x_N
    s.t.  x_0 = x,  x_{k+1} = F(x_k, a_k),  a_k in A  (optionally x_k in X, k >= 1)

Backends
--------
``backend="casadi"`` (default), multiple shooting on the plant's own map
``F`` (the same RK4 or CVODES map the comparison simulates), with

- ``solver="sqp"`` (default): a Gauss–Newton SQP. The cost is quadratic, so
  the Gauss–Newton Hessian is the constant ``blkdiag(Q, .., Qf, R, ..)``; each
  iteration evaluates ``F`` and its Jacobians in one mapped CasADi call and
  solves the linearised problem with OSQP (set up once, values updated, warm
  started), with an l1-merit backtracking line search. Its fixed points are
  the KKT points of the NLP, so a converged solve is the NLP's solution, not
  an approximation of it.
- ``solver="ipopt"``: IPOPT with the exact Hessian from SX, warm-started in
  both primal and dual variables.

``backend="do-mpc"``: :class:`do_mpc.controller.MPC` on ``plant.to_do_mpc()``,
orthogonal collocation (Radau, degree ``collocation_deg``) for continuous
plants, IPOPT silenced. ``model="discrete"`` gives do-mpc the plant's map
``F`` instead, so that it solves exactly the NLP of the CasADi backend.

The back ends live in :mod:`~kncontrol.control.nmpc_sqp`,
:mod:`~kncontrol.control.nmpc_ipopt` and :mod:`~kncontrol.control.nmpc_dompc`;
each gets the controller's :class:`~kncontrol.control.warm_start.WarmStart`
(the last plan, its age, an override) as an argument.

All backends warm-start from the previous plan (the CasADi ones shift it by
one step and pad it with the LQR loop; do-mpc reuses its last solution, as
do-mpc does). A cold start (first call after :meth:`reset`) uses the LQR
loop as initial guess (``initial_guess="lqr"``) or the do-mpc default of
constant states and zero actions (``"zero"``).
"""
from __future__ import annotations

import numpy as np

from kncontrol._casadi import BufferedFunction
from kncontrol._validation import as_batch, check_bool, check_positive
from kncontrol.control.checks import check_iterations, check_plant, validate_options
from kncontrol.control.mpc_base import MPCController, SolveOutcome
from kncontrol.control.nmpc_dompc import DoMPCBackend, import_do_mpc
from kncontrol.control.nmpc_ipopt import ShootingIpopt
from kncontrol.control.nmpc_sqp import GaussNewtonSQP
from kncontrol.control.warm_start import WarmStart

__all__ = ["NonlinearMPC"]

_BACKENDS = ("casadi", "do-mpc")
_SOLVERS = ("sqp", "ipopt")
_GUESSES = ("lqr", "zero")
_COMMON = ("state_constraints", "initial_guess", "warm_start", "tol", "max_iter", "fallback", "name",
           "solver")
# the old private name, for comparisons/benchmarks/mpc.py until it imports
# kncontrol.control.nmpc_dompc.import_do_mpc (then delete this line)
_import_do_mpc = import_do_mpc

_ENGINES = {("casadi", "sqp"): GaussNewtonSQP, ("casadi", "ipopt"): ShootingIpopt, ("do-mpc", None): DoMPCBackend}
_ALLOWED = {
    ("casadi", "sqp"): _COMMON + ("qp_options", "line_search", "jit"),
    ("casadi", "ipopt"): _COMMON + ("ipopt_options", "jit"),
    ("do-mpc", None): _COMMON + ("ipopt_options", "collocation_deg", "collocation_ni", "model"),
}


class NonlinearMPC(MPCController):
    """Nonlinear MPC on the true model; ``mpc(x) -> a``.

    Parameters
    ----------
    plant : Plant
        The plant, whose model is the prediction model.
    cost : QuadraticCost
        Stage ``Q``, ``R`` (``R`` positive definite), terminal ``Qf``,
        discount (the do-mpc backend needs ``discount = 1``).
    horizon : int or None, default=None
        Overrides ``cost.horizon``.
    backend : {"casadi", "do-mpc"}, default="casadi"
        ``"casadi"`` (multiple shooting, SQP or IPOPT) or ``"do-mpc"`` (see the module docstring).
    solver : {"sqp", "ipopt"} or None, default=None
        CasADi backend only; ``None`` means ``"sqp"``.
    state_constraints : bool, default=False
        Impose ``plant.x_bounds`` on the predicted states ``x_1..x_N`` (hard;
        do-mpc also bounds the collocation points inside each interval). The
        paper's NMPC has no state constraints; ``x_bounds`` is a sampling region.
    initial_guess : {"lqr", "zero"}, default="lqr"
        Cold-start guess (see the module docstring).
    warm_start : bool, default=True
        Start each solve from the previous plan; ``False`` starts every
        solve from ``initial_guess`` (to check that the answer does not
        depend on the start).
    tol : float, default=1e-08
        SQP: bound on the last step ``max |dz|``; IPOPT: its ``tol``.
    max_iter : int or None, default=None
        SQP iterations (default 50) or IPOPT iterations (IPOPT's default 3000).
    fallback : {"shift", "lqr", "zero"}, default="shift"
        Action when a solve fails (see :class:`MPCController`).
    name : str or None, default=None
        Defaults to ``"nmpc-casadi"``, ``"nmpc-casadi-ipopt"`` or ``"nmpc-do-mpc"``.
    **options
        Backend options; anything else is a ``TypeError``.

        - SQP: ``qp_options`` (OSQP settings; defaults ``eps_abs = eps_rel =
          1e-8``, ``polish=True``, ``check_termination=5``), ``line_search``
          (default True), ``jit``.
        - IPOPT (casadi): ``ipopt_options`` (``{"name": value}``, the
          ``ipopt.`` prefix is optional), ``jit``.
        - do-mpc: ``ipopt_options``, ``collocation_deg`` (default 2),
          ``collocation_ni`` (default 1), ``model`` (``"continuous"``, the
          default for continuous plants, or ``"discrete"``).

        ``jit=True`` compiles the model functions with the C compiler
        (a few seconds once; faster steps).

    Attributes
    ----------
    stats, last_plan, failures, summary(), reset() : see :class:`MPCController`.
    engine : GaussNewtonSQP, ShootingIpopt or DoMPCBackend
        The solver back end.

    Examples
    --------
    >>> from kncontrol import QuadraticCost
    >>> from models import cstr
    >>> p = cstr.plant()
    >>> mpc = NonlinearMPC(p, QuadraticCost.create(2, 1, Q=1, R=1, Qf=3), horizon=10)
    >>> a = mpc([0.2, -0.2])
    >>> a.shape, mpc.failures, mpc.stats[0]["status"]
    ((1,), 0, 'converged')
    """

    def __init__(self, plant, cost, horizon=None, backend: str = "casadi", *,
                 solver: str | None = None, state_constraints: bool = False,
                 initial_guess: str = "lqr", warm_start: bool = True,
                 tol: float = 1e-8, max_iter: int | None = None,
                 fallback: str = "shift", name: str | None = None, **options):
        if backend not in _BACKENDS:
            raise ValueError(f"backend must be one of {_BACKENDS}; got {backend!r}")
        if backend == "casadi":
            solver = "sqp" if solver is None else solver
            if solver not in _SOLVERS:
                raise ValueError(f"solver must be one of {_SOLVERS} for backend='casadi'; got {solver!r}")
            key = (backend, solver)
        else:
            if solver not in (None, "ipopt"):
                raise ValueError(f"backend='do-mpc' always uses IPOPT; got solver={solver!r}")
            key = (backend, None)
        validate_options(options, f"NonlinearMPC(backend={backend!r}"
                         + (f", solver={solver!r})" if backend == "casadi" else ")"),
                         set(_ALLOWED[key]) - set(_COMMON))
        default_name = {("casadi", "sqp"): "nmpc-casadi", ("casadi", "ipopt"): "nmpc-casadi-ipopt",
                        ("do-mpc", None): "nmpc-do-mpc"}[key]
        super().__init__(check_plant(plant), cost, horizon, fallback=fallback, name=name or default_name)
        self.plant = plant
        if initial_guess not in _GUESSES:
            raise ValueError(f"initial_guess must be one of {_GUESSES}; got {initial_guess!r}")
        tol = check_positive(tol, "tol")
        max_iter = check_iterations(max_iter, "max_iter")
        self.backend, self.solver = backend, solver
        self.state_constraints = check_bool(state_constraints, "state_constraints")
        self.initial_guess = initial_guess
        self.warm_start = check_bool(warm_start, "warm_start")
        self.tol, self.max_iter = tol, max_iter
        self._F1 = None
        #: the solver back end; ``engine.solve(x, warm_start)`` returns a SolveOutcome
        self.engine = _ENGINES[key](self, **options)
        # the LQR gain of cold starts and plan padding, solved now: otherwise the first control
        # call pays for importing python-control and the Riccati solve; if the
        # linearisation has none, lqr_action falls back to zeros (lqr_note says why)
        try:
            self.lqr_gain
        except Exception as exc:  # noqa: BLE001 - any failure means "no gain", as in lqr_action
            self.lqr_note = f"no discrete LQR gain: {type(exc).__name__}: {exc}"

    def _solve(self, x):
        return self.engine.solve(x, self.last_plan)

    def _reset_solver(self):
        self.engine.reset()

    def model_step(self, x: np.ndarray, a: np.ndarray) -> np.ndarray:
        """One step of the plant's map ``F(x, a)`` (NaN if the evaluation fails), zero-copy.

        Parameters
        ----------
        x : ndarray
            State.
        a : ndarray
            Action.
        """
        if self._F1 is None:
            self._F1 = BufferedFunction(self.plant.F)
        try:
            with np.errstate(all="ignore"):
                return self._F1(x, a)[0][:, 0].copy()
        except Exception:  # noqa: BLE001 - an integrator failure: let the caller see NaN
            return np.full(self.n_states, np.nan)

    def guess(self, x, warm_start: WarmStart | None = None):
        """Initial guess for a solve from ``x``: ``(states, actions, warm)``.

        The override of ``warm_start`` (default :attr:`last_plan`) if it has
        one, else its plan shifted to now (``warm=True``), else the cold
        guess (``initial_guess``).

        Parameters
        ----------
        x : ndarray
            The current state.
        warm_start : WarmStart or None, default=None
            The warm start (default :attr:`last_plan`).
        """
        ws = self.last_plan if warm_start is None else warm_start
        if ws.override is not None:
            return ws.override[0], ws.override[1], False
        g = self.shifted_guess(x, ws) if self.warm_start else None
        if g is not None:
            return g[0], g[1], True
        xs, us = self.cold_guess(x, self.initial_guess)
        return xs, us, False

    def plan(self, x, guess=None) -> SolveOutcome:
        """Solve the optimal control problem once from ``x``, outside the closed loop.

        Nothing is recorded in :attr:`stats` and the warm start of the
        closed loop is left as it was.

        Parameters
        ----------
        x : array_like, shape (n_states,)
            The initial state.
        guess : tuple or None, default=None
            Initial guess ``(states (N + 1, n_states), actions (N, n_actions))``; ``None``: the
            cold-start guess (``initial_guess``).

        Returns
        -------
        SolveOutcome
            ``actions``, ``states`` (the optimal plan), ``success``,
            ``status``, ``iterations``, ``objective``.
        """
        X, single = as_batch(x, "x", self.n_states, allow_1d_as="point")
        if not single:
            raise ValueError(f"x must be one state of shape ({self.n_states},) for plan; got shape {np.shape(x)}")
        x = X[0]
        N = self.horizon
        if guess is None:
            guess = self.cold_guess(x, self.initial_guess)
        try:
            gx, gu = guess
        except (TypeError, ValueError) as exc:
            raise TypeError("guess must be a pair (states, actions)") from exc
        gx, gu = np.asarray(gx, float), np.asarray(gu, float).reshape(N, self.n_actions)
        if gx.shape != (N + 1, self.n_states):
            raise ValueError(f"guess states must have shape ({N + 1}, {self.n_states}); got {gx.shape}")
        saved = self.engine.save()
        try:
            return self.engine.solve(x, WarmStart(override=(gx, gu)))
        finally:
            self.engine.restore(saved)
