"""The Gauss–Newton SQP back end of :class:`~kncontrol.control.nmpc.NonlinearMPC` (multiple shooting, OSQP).

The cost is quadratic, so the Gauss–Newton Hessian is the constant
``blkdiag(Q, .., Qf, R, ..)``; each iteration evaluates ``F`` and its
Jacobians in one mapped CasADi call and solves the linearised problem with
OSQP (:class:`~kncontrol.control.ocp_qp.SparseOCPQP`, set up once, values
updated, warm started), with an l1-merit backtracking line search. Its
fixed points are the KKT points of the NLP.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from kncontrol._casadi import BufferedFunction
from kncontrol._validation import check_bool
from kncontrol.control.mpc_base import SolveOutcome
from kncontrol.control.ocp_qp import SparseOCPQP
from kncontrol.control.solver_options import check_options_dict, jit_options
from kncontrol.control.warm_start import WarmStart

__all__ = ["GaussNewtonSQP"]

#: OSQP settings of the SQP's QPs (``qp_options`` overrides them)
QP_DEFAULTS = {"eps_abs": 1e-8, "eps_rel": 1e-8, "polishing": True, "max_iter": 20000, "check_termination": 5}


class GaussNewtonSQP:
    """Gauss–Newton SQP on multiple shooting; one OSQP QP per iteration."""

    def __init__(self, mpc, qp_options=None, line_search: bool = True, jit: bool = False):
        self.mpc = mpc
        p, c, N = mpc.plant, mpc.cost, mpc.horizon
        nx, na = p.n_states, p.n_actions
        self.max_iter = 50 if mpc.max_iter is None else int(mpc.max_iter)
        self.line_search = check_bool(line_search, "line_search")
        self.local_step = 1e-3  # full steps without a merit check below this step size (warm starts)
        sym = ca.SX if p.F.is_a("SXFunction") else ca.MX
        x, a = sym.sym("x", nx), sym.sym("a", na)
        fx = p.F(x, a)
        jac = ca.jacobian(fx, ca.vertcat(x, a))
        opts = {"cse": True} if sym is ca.SX else {}
        opts.update(jit_options(jit, p))
        # per stage: F and its Jacobian [A_k | B_k], mapped over the horizon, evaluated in place
        stage = ca.Function("sqp_stage", [x, a], [fx, ca.densify(jac)], ["x", "a"], ["x_next", "jac"], opts)
        self.stage = BufferedFunction(stage.map(N, "serial"))
        self.fmap = BufferedFunction(ca.Function("sqp_F", [x, a], [fx], opts).map(N, "serial"))
        settings = dict(QP_DEFAULTS)
        settings.update(check_options_dict(qp_options, "qp_options"))
        lin = p.linearize()
        self.qp = SparseOCPQP(nx, na, N, Q=c.Q, R=c.R, Qf=c.Qf, discount=c.discount,
                              a_bounds=mpc.a_bounds, x_bounds=p.x_bounds if mpc.state_constraints else None,
                              A=lin.A, B=lin.B, settings=settings, settings_name="qp_options")
        w = c.discount ** np.arange(N)
        self._wQ = w[:, None, None] * c.Q
        self._wR = w[:, None, None] * c.R
        self._y = None  # QP duals of the last successful solve
        self._mu = 0.0

    def reset(self):
        self._y = None
        self._mu = 0.0

    def save(self):
        return self._y, self._mu

    def restore(self, st):
        self._y, self._mu = st

    def _cost(self, X, U):
        c = self.mpc.cost
        return float(np.einsum("ki,kij,kj->", X[:-1], self._wQ, X[:-1])
                     + np.einsum("ki,kij,kj->", U, self._wR, U) + X[-1] @ c.Qf @ X[-1])

    def _defect(self, X, U):
        return self.fmap(X[:-1].T, U.T)[0].T - X[1:]

    def solve(self, x, warm_start: WarmStart):
        """Solve from ``x``, starting from ``warm_start`` (the shifted plan, an override or a cold guess)."""
        mpc, qp = self.mpc, self.qp
        nx, na, N = mpc.n_states, mpc.n_actions, mpc.horizon
        X, U, warm = mpc.guess(x, warm_start)
        X, U = X.copy(), U.copy()
        if warm and self._y is not None:
            y = qp.shifted_duals(self._y, warm_start.shift)
        else:
            y = np.zeros(qp.n_con)
        qp_iters, t_qp, status, ok = 0, 0.0, "max_iter", False
        it, prev_step = 0, None
        for it in range(1, self.max_iter + 1):
            Fk, J = self.stage(X[:-1].T, U.T)
            Fk = Fk.T.copy()
            J = J.reshape(nx, N, nx + na).transpose(1, 0, 2)
            Ak, Bk = J[:, :, :nx], J[:, :, nx:]
            c = Fk - np.einsum("kij,kj->ki", Ak, X[:-1]) - np.einsum("kij,kj->ki", Bk, U)
            qp.update(A=Ak, B=Bk, c=c)
            qp.warm_start(z=qp.pack(X, U), y=y)
            sol = qp.solve(x)
            qp_iters += sol["iterations"]
            t_qp += sol["solve_time_s"]
            if not sol["success"]:
                status = f"qp {sol['status']}"
                break
            dX, dU = sol["states"] - X, sol["actions"] - U
            step = max(float(np.abs(dX).max()), float(np.abs(dU).max()))
            t = 1.0
            if self.line_search and step > mpc.tol and (step > self.local_step or not warm):
                t = self._line_search(X, U, dX, dU, sol["y"])
            X, U = X + t * dX, U + t * dU
            y = sol["y"] if t == 1.0 else y + t * (sol["y"] - y)
            if t == 1.0:
                # Converged when the step, or the error left after it, is below tol.
                # Gauss-Newton converges linearly: with the observed rate
                # rho = |dz_k| / |dz_{k-1}|, the remaining error is about
                # rho / (1 - rho) |dz_k| (the usual test of Newton iterations).
                rho = step / prev_step if prev_step else 1.0
                if step <= mpc.tol or (rho < 0.5 and rho / (1 - rho) * step <= mpc.tol):
                    status, ok = "converged", True
                    break
                prev_step = step
            else:
                prev_step = None
            if t < 1e-8:
                status = "line search failed"
                break
        if not (np.all(np.isfinite(X)) and np.all(np.isfinite(U))):
            ok, status = False, "non-finite iterate"
        if ok:
            self._y = y
        return SolveOutcome(actions=U, states=X, success=ok, status=status, iterations=it,
                            objective=self._cost(X, U), solver_time_s=t_qp,
                            extra={"qp_iterations": qp_iters})

    def _violation(self, X, U):
        """l1 norm of the dynamics defects and of the box violations (the QP's linearised constraints)."""
        p, box = self.mpc.plant, self.mpc.a_bounds
        v = float(np.abs(self._defect(X, U)).sum())
        v += float(np.maximum(box[:, 0] - U, 0).sum() + np.maximum(U - box[:, 1], 0).sum())
        if self.mpc.state_constraints:
            Xs = X[1:]
            v += float(np.maximum(p.x_bounds[:, 0] - Xs, 0).sum() + np.maximum(Xs - p.x_bounds[:, 1], 0).sum())
        return v

    def _line_search(self, X, U, dX, dU, y_new):
        """Backtracking on the l1 merit ``f + mu |violation|_1`` (Nocedal & Wright, Alg. 18.3).

        The violation counts the dynamics defects and the box violations, all
        of which the QP step removes to first order, so the step is a descent
        direction of the merit once ``mu`` exceeds the multipliers.
        """
        nx = self.mpc.n_states
        lam = np.abs(y_new[nx:]).max(initial=0.0)
        self._mu = max(self._mu, 2.0 * lam + 1e-8)
        mu = self._mu
        f0 = self._cost(X, U)
        with np.errstate(all="ignore"):
            h0 = self._violation(X, U)
        c = self.mpc.cost
        # directional derivative of the merit along the SQP step: grad f . d - mu |c|_1
        gX = 2 * np.einsum("kij,kj->ki", self._wQ, X[:-1])
        gd = float((gX * dX[:-1]).sum() + 2 * X[-1] @ c.Qf @ dX[-1]
                   + (2 * np.einsum("kij,kj->ki", self._wR, U) * dU).sum())
        D = gd - mu * h0
        m0 = f0 + mu * h0
        t = 1.0
        while t >= 1e-8:
            Xt, Ut = X + t * dX, U + t * dU
            with np.errstate(all="ignore"):
                mt = self._cost(Xt, Ut) + mu * self._violation(Xt, Ut)
            if np.isfinite(mt) and mt <= m0 + 1e-4 * t * min(D, 0.0) + 1e-14 * max(1.0, abs(m0)):
                return t
            t *= 0.5
        return t
