"""The IPOPT back end of :class:`~kncontrol.control.nmpc.NonlinearMPC`: multiple shooting on ``F``.

The NLP is built once in CasADi (SX when the plant's map is SX, so the
Hessian is exact); IPOPT is warm-started in both primal and dual
variables from the shifted previous solution.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from kncontrol.control.mpc_base import SolveOutcome
from kncontrol.control.ocp_qp import shift_rows
from kncontrol.control.solver_options import (check_options_dict, ipopt_pair, jit_options, run_ipopt,
                                              silent_ipopt_options)
from kncontrol.control.warm_start import WarmStart

__all__ = ["ShootingIpopt"]


class ShootingIpopt:
    """Multiple shooting on ``F`` with IPOPT; exact Hessian from SX; primal-dual warm start."""

    def __init__(self, mpc, ipopt_options=None, jit: bool = False):
        self.mpc = mpc
        p, c, N = mpc.plant, mpc.cost, mpc.horizon
        nx, na = p.n_states, p.n_actions
        user = check_options_dict(ipopt_options, "ipopt_options")
        sym = ca.SX if p.F.is_a("SXFunction") else ca.MX
        X, U, P = sym.sym("X", nx, N + 1), sym.sym("U", na, N), sym.sym("x0", nx)
        g = [X[:, 0] - P]
        J = 0
        for k in range(N):
            g.append(p.F(X[:, k], U[:, k]) - X[:, k + 1])
            J += c.discount ** k * (ca.bilin(ca.DM(c.Q), X[:, k]) + ca.bilin(ca.DM(c.R), U[:, k]))
        J += ca.bilin(ca.DM(c.Qf), X[:, N])
        self.nlp = {"x": ca.vertcat(ca.vec(X), ca.vec(U)), "f": J, "g": ca.vertcat(*g), "p": P}
        nxv = nx * (N + 1)
        lbx, ubx = np.full(nxv + na * N, -np.inf), np.full(nxv + na * N, np.inf)
        lbx[nxv:] = np.tile(mpc.a_bounds[:, 0], N)
        ubx[nxv:] = np.tile(mpc.a_bounds[:, 1], N)
        if mpc.state_constraints:
            lbx[nx:nxv] = np.tile(p.x_bounds[:, 0], N)
            ubx[nx:nxv] = np.tile(p.x_bounds[:, 1], N)
        self.lbx, self.ubx = lbx, ubx
        options = silent_ipopt_options(mpc.tol, mpc.max_iter, user)
        options.update(jit_options(jit, p))
        self.cold, self.warm = ipopt_pair("nmpc", self.nlp, options, user)
        self._duals = None

    def reset(self):
        self._duals = None

    def save(self):
        return self._duals

    def restore(self, st):
        self._duals = st

    def solve(self, x, warm_start: WarmStart):
        """Solve from ``x``, starting from ``warm_start`` (the shifted plan, an override or a cold guess)."""
        mpc = self.mpc
        nx, na, N = mpc.n_states, mpc.n_actions, mpc.horizon
        X, U, warm = mpc.guess(x, warm_start)
        z0 = np.concatenate([X.ravel(), U.ravel()])
        kw = dict(x0=z0, p=x, lbx=self.lbx, ubx=self.ubx, lbg=0.0, ubg=0.0)
        S = self.cold
        if warm and self._duals is not None:
            s = warm_start.shift
            lx, lg = self._duals
            lxX = shift_rows(lx[: nx * (N + 1)].reshape(N + 1, nx), s)
            lxU = shift_rows(lx[nx * (N + 1):].reshape(N, na), s)
            lgd = shift_rows(lg[nx:].reshape(N, nx), s)
            kw.update(lam_x0=np.concatenate([lxX.ravel(), lxU.ravel()]),
                      lam_g0=np.concatenate([lg[:nx], lgd.ravel()]))
            S = self.warm
        r, st = run_ipopt(S, **kw)
        z = np.asarray(r["x"]).ravel()
        ok = bool(st.get("success", False))
        if ok:
            self._duals = (np.asarray(r["lam_x"]).ravel(), np.asarray(r["lam_g"]).ravel())
        return SolveOutcome(actions=z[nx * (N + 1):].reshape(N, na), states=z[: nx * (N + 1)].reshape(N + 1, nx),
                            success=ok, status=str(st.get("return_status", "")),
                            iterations=int(st.get("iter_count", 0)), objective=float(r["f"]),
                            solver_time_s=float(st.get("t_wall_total", np.nan)))
