"""The do-mpc back end of :class:`~kncontrol.control.nmpc.NonlinearMPC`, set up as in the paper.

:class:`do_mpc.controller.MPC` on ``plant.to_do_mpc()``: orthogonal
collocation (Radau, degree ``collocation_deg``) for continuous plants, IPOPT
silenced. ``model="discrete"`` gives do-mpc the plant's map ``F`` instead,
so that it solves exactly the NLP of the CasADi back ends. do-mpc
warm-starts from its own last solution; a cold start uses the controller's
cold guess (or the override of :meth:`NonlinearMPC.plan`).
"""
from __future__ import annotations

import time
import warnings

import casadi as ca
import numpy as np

from kncontrol.control.mpc_base import SolveOutcome
from kncontrol.control.solver_options import check_options_dict, silent_ipopt_options
from kncontrol.control.warm_start import WarmStart

__all__ = ["DoMPCBackend", "discrete_do_mpc_model", "import_do_mpc"]


def import_do_mpc():
    """``do_mpc``, imported with its import-time warnings silenced."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import do_mpc
    return do_mpc


def discrete_do_mpc_model(plant):
    """A set-up discrete ``do_mpc.model.Model`` of the plant's map ``F`` (states ``x``, inputs ``a``)."""
    do_mpc = import_do_mpc()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = do_mpc.model.Model("discrete", "SX")
        x = model.set_variable("_x", "x", shape=(plant.n_states, 1))
        a = model.set_variable("_u", "a", shape=(plant.n_actions, 1))
        model.set_rhs("x", plant.F(x, a))
        model.setup()
    return model


class DoMPCBackend:
    """do-mpc's MPC (collocation for continuous models), as the paper set it up."""

    def __init__(self, mpc, ipopt_options=None, collocation_deg: int = 2,
                 collocation_ni: int = 1, model: str | None = None):
        self.mpc = mpc
        p, c, N = mpc.plant, mpc.cost, mpc.horizon
        if c.discount != 1.0:
            raise ValueError(f"backend='do-mpc' needs an undiscounted cost (discount = 1); got {c.discount}")
        user = check_options_dict(ipopt_options, "ipopt_options")
        if model is None:
            model = "continuous" if p.rhs is not None else "discrete"
        if model not in ("continuous", "discrete"):
            raise ValueError(f"model must be 'continuous' or 'discrete'; got {model!r}")
        if model == "continuous" and p.rhs is None:
            raise ValueError(f"model='continuous' needs a continuous-time plant; {p.name!r} is discrete")
        for nm, v in (("collocation_deg", collocation_deg), ("collocation_ni", collocation_ni)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{nm} must be an integer >= 1; got {v!r}")
        self.model_kind = model
        do_mpc = import_do_mpc()
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            dm = p.to_do_mpc() if model == "continuous" else discrete_do_mpc_model(p)
            ctrl = do_mpc.controller.MPC(dm)
            s = ctrl.settings
            s.n_horizon = N
            s.t_step = p.dt
            s.state_discretization = "collocation"
            s.collocation_type = "radau"
            s.collocation_deg = int(collocation_deg)
            s.collocation_ni = int(collocation_ni)
            s.store_full_solution = False
            s.store_lagr_multiplier = False
            s.store_solver_stats = []
            s.nlpsol_opts = silent_ipopt_options(mpc.tol, mpc.max_iter, user)
            xs, a = dm.x["x"], dm.u["a"]
            lterm = ca.bilin(ca.DM(c.Q), xs) + ca.bilin(ca.DM(c.R), a)
            mterm = ca.bilin(ca.DM(c.Qf), xs)
            ctrl.set_objective(mterm=mterm, lterm=lterm)
            ctrl.set_rterm(a=0.0)
            ctrl.bounds["lower", "_u", "a"] = mpc.a_bounds[:, 0]
            ctrl.bounds["upper", "_u", "a"] = mpc.a_bounds[:, 1]
            if mpc.state_constraints:
                ctrl.bounds["lower", "_x", "x"] = p.x_bounds[:, 0]
                ctrl.bounds["upper", "_x", "x"] = p.x_bounds[:, 1]
            try:
                ctrl.setup()
            except RuntimeError as exc:
                raise ValueError(f"do-mpc setup failed (invalid IPOPT options "
                                 f"{sorted(user)}?): {exc}") from exc
        self.setup_time_s = time.perf_counter() - t0
        self.ctrl = ctrl
        self._index()
        self._good = None
        self._started = False

    def reset(self):
        self._started = False
        self._good = None
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.ctrl.reset_history()

    def _index(self):
        """Flat indices of ``a_k``, ``x_k`` (end points) and all collocation points in ``opt_x``."""
        f, N = self.ctrl.opt_x_num.f, self.mpc.horizon
        self._iu = np.array([f["_u", k, 0] for k in range(N)], int)                 # (N, na)
        self._ix = np.array([f["_x", k, 0, -1] for k in range(N + 1)], int)         # (N+1, nx)
        self._ixc = [np.array(f["_x", k, 0], int).reshape(-1, self.mpc.n_states)   # (n_pts, nx)
                     for k in range(N + 1)]

    def save(self):
        return self._started, self._good, ca.DM(self.ctrl.opt_x_num.master)

    def restore(self, st):
        self._started, self._good, master = st
        self.ctrl.opt_x_num.master = master

    def _cold_start(self, x, warm_start: WarmStart):
        mpc, ctrl = self.mpc, self.ctrl
        forced = warm_start.override is not None
        X, U = warm_start.override if forced else mpc.cold_guess(x, mpc.initial_guess)
        ctrl.x0 = x
        ctrl.u0 = U[0]
        ctrl.set_initial_guess()
        if mpc.initial_guess == "lqr" or forced:  # collocation points of interval k at x_k
            w = np.asarray(ctrl.opt_x_num.master, float).ravel()
            for k in range(mpc.horizon + 1):
                w[self._ixc[k]] = X[k]
            w[self._iu] = U
            ctrl.opt_x_num.master = ca.DM(w)
        ctrl.flags["initial_run"] = False  # do not pass stale multipliers to IPOPT
        self._started = True

    def solve(self, x, warm_start: WarmStart):
        """One do-mpc step from ``x``: cold start after a reset, without warm starts or with an override."""
        mpc, ctrl = self.mpc, self.ctrl
        if not self._started or not mpc.warm_start or warm_start.override is not None:
            self._cold_start(x, warm_start)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ctrl.make_step(x.reshape(-1, 1))
        st = ctrl.solver_stats
        ok = bool(st.get("success", False))
        w = np.asarray(ctrl.opt_x_num_unscaled.master, float).ravel()
        U, X = w[self._iu], w[self._ix]
        if ok:
            self._good = ca.DM(ctrl.opt_x_num.master)
        elif self._good is not None:  # do not warm-start the next step from a failed iterate
            ctrl.opt_x_num.master = ca.DM(self._good)
        return SolveOutcome(actions=U, states=X, success=ok, status=str(st.get("return_status", "")),
                            iterations=int(st.get("iter_count", 0)),
                            objective=float(mpc.cost.of_trajectory(X, U)),
                            solver_time_s=float(st.get("t_wall_total", np.nan)))
