"""MPC on the discrete-time linearisation, as one sparse QP per step (OSQP).

The QP (see :class:`~kncontrol.control.mpc_base.SparseOCPQP`) is set up
once; each step only changes the initial-state rows of the bounds and
warm-starts OSQP from the shifted previous solution (primal and dual).
"""
from __future__ import annotations

import numpy as np

from kncontrol._validation import check_bool, check_positive
from kncontrol.control.checks import validate_options
from kncontrol.control.mpc_base import MPCController, SolveOutcome
from kncontrol.control.ocp_qp import SparseOCPQP
from kncontrol.control.solver_options import check_options_dict

__all__ = ["LinearMPC"]


class LinearMPC(MPCController):
    """Receding-horizon control of ``x+ = A x + B a`` (the plant's linearisation at 0).

    Parameters
    ----------
    plant : Plant or PredictionModel
        Its :meth:`~kncontrol.Plant.linearize` gives the discrete ``A``, ``B``
        (a learned surrogate's linearisation works too).
    cost : QuadraticCost
        ``Q``, ``R`` (positive definite), ``Qf`` and discount.
    horizon : int or None, default=None
        Overrides ``cost.horizon``.
    state_constraints : bool, default=False
        Also impose ``plant.x_bounds`` on the predicted ``x_1..x_N`` (hard
        constraints: an infeasible QP is a failed solve).
    eps_abs : float, default=1e-08
        OSQP's absolute tolerance.
    eps_rel : float, default=1e-08
        OSQP's relative tolerance.
    polish : bool, default=True
        OSQP's solution polishing, which makes the solution exact on its active set.
    max_iter : int, default=20000
        OSQP iterations.
    osqp_options : dict or None, default=None
        Further OSQP settings.
    fallback : {"shift", "lqr", "zero"}, default="shift"
        See :class:`MPCController`.
    name : str, default="linear-mpc"
        Name of the controller.
    **kwargs
        No keyword is accepted: an unknown one raises ``TypeError``.

    Examples
    --------
    >>> from kncontrol import QuadraticCost
    >>> from models import cstr
    >>> p = cstr.plant()
    >>> mpc = LinearMPC(p, QuadraticCost.create(2, 1, Q=1, R=1, Qf=3, horizon=25))
    >>> a = mpc([0.1, -0.1])
    >>> a.shape, mpc.failures, mpc.stats[0]["status"]
    ((1,), 0, 'solved')
    """

    def __init__(self, plant, cost, horizon=None, *, state_constraints: bool = False,
                 eps_abs: float = 1e-8, eps_rel: float = 1e-8, polish: bool = True,
                 max_iter: int = 20000, osqp_options: dict | None = None,
                 fallback: str = "shift", name: str = "linear-mpc", **kwargs):
        validate_options(kwargs, "LinearMPC", ())
        super().__init__(plant, cost, horizon, fallback=fallback, name=name)
        self.plant = self.model
        osqp_options = check_options_dict(osqp_options, "osqp_options")
        self.state_constraints = check_bool(state_constraints, "state_constraints")
        eps_abs = check_positive(eps_abs, "eps_abs", strict=False)
        eps_rel = check_positive(eps_rel, "eps_rel", strict=False)
        if eps_abs == 0 and eps_rel == 0:
            raise ValueError("eps_abs and eps_rel cannot both be 0: OSQP would never stop")
        max_iter = int(check_positive(max_iter, "max_iter", integer=True))
        lin = plant.linearize()
        self.A, self.B = lin.A, lin.B
        settings = {"eps_abs": eps_abs, "eps_rel": eps_rel, "polishing": check_bool(polish, "polish"),
                    "max_iter": max_iter}
        settings.update(osqp_options)
        c = self.cost
        self.qp = SparseOCPQP(self.n_states, self.n_actions, self.horizon, Q=c.Q, R=c.R, Qf=c.Qf,
                              discount=c.discount, a_bounds=self.a_bounds,
                              x_bounds=plant.x_bounds if self.state_constraints else None,
                              A=self.A, B=self.B, settings=settings,
                              settings_name="osqp_options (with eps_abs, eps_rel, polish, max_iter)")
        self._last = None  # (z, y) of the last successful solve

    def model_step(self, x, a):
        """The prediction model ``A x + B a`` (used for warm-start padding).

        Parameters
        ----------
        x : ndarray
            State.
        a : ndarray
            Action.
        """
        return self.A @ x + self.B @ a

    def _reset_solver(self) -> None:
        self._last = None
        self.qp.warm_start(z=np.zeros(self.qp.n_var), y=np.zeros(self.qp.n_con))

    def _solve(self, x: np.ndarray) -> SolveOutcome:
        qp = self.qp
        if self._last is not None and self.has_plan():
            states, actions, s = self.shifted_guess(x)
            qp.warm_start(z=qp.pack(states, actions), y=qp.shifted_duals(self._last[1], s))
        sol = qp.solve(x)
        if sol["success"]:
            self._last = (sol["z"], sol["y"])
        return SolveOutcome(actions=sol["actions"], states=sol["states"], success=sol["success"],
                            status=sol["status"], iterations=sol["iterations"],
                            objective=sol["objective"], solver_time_s=sol["solve_time_s"])
