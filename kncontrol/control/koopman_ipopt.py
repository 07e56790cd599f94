"""The IPOPT reference solver of the Koopman MPC: single shooting in CasADi.

The predicted states are built in CasADi (MX, with ``P``, ``C`` and the
centres as DM constants inside one lifted step Function called ``N``
times); CasADi's AD gives the exact Hessian. IPOPT (tolerance ``1e-10``) is
warm-started with the shifted plan and bound multipliers.
"""
from __future__ import annotations

import numpy as np

from kncontrol.control.solver_options import check_options_dict, ipopt_pair, run_ipopt, silent_ipopt_options

__all__ = ["KoopmanIpopt"]


class KoopmanIpopt:
    """Single shooting in CasADi with IPOPT (the converged reference)."""

    def __init__(self, mpc, ipopt_options=None, hessian_approximation="exact"):
        import casadi as ca

        mdl, c, N = mpc.model, mpc.cost, mpc.horizon
        nx, na = mdl.n_states_, mdl.n_inputs_
        user = check_options_dict(ipopt_options, "ipopt_options")
        if hessian_approximation not in ("exact", "limited-memory"):
            raise ValueError("hessian_approximation must be 'exact' or 'limited-memory'; "
                             f"got {hessian_approximation!r}")
        U = ca.MX.sym("U", na, N)
        x0 = ca.MX.sym("x0", nx)
        w = c.discount ** np.arange(N)
        J = ca.bilin(ca.DM(w[0] * c.Q), x0)
        xs = [x0]
        if mpc.formulation == "lifted":
            lift, step = mdl.to_casadi_lifted()
            b = lift(x0)
            for t in range(N):
                b, x = step(b, U[:, t])
                xs.append(x)
        else:
            F = mdl.to_casadi()
            x = x0
            for t in range(N):
                x = F(x, U[:, t])
                xs.append(x)
        for t in range(N):
            Wx = c.Qf if t == N - 1 else w[t + 1] * c.Q
            J += ca.bilin(ca.DM(Wx), xs[t + 1]) + ca.bilin(ca.DM(w[t] * c.R), U[:, t])
        self.states = ca.Function("koopman_mpc_states", [ca.vec(U), x0], [ca.horzcat(*xs)])
        opts = silent_ipopt_options(mpc.tol, mpc.max_iter, user, hessian_approximation=hessian_approximation)
        self.cold, self.warm = ipopt_pair("koopman_mpc", {"x": ca.vec(U), "p": x0, "f": J}, opts, user)
        lo, hi = mpc.a_bounds[:, 0], mpc.a_bounds[:, 1]
        self.lbx, self.ubx = np.tile(lo, N), np.tile(hi, N)
        self.mpc = mpc
        self._lam = None

    def reset(self):
        self._lam = None

    def solve(self, x, U0, shift):
        """Cold, or warm-started in the primal and (shifted) bound multipliers when ``shift > 0``."""
        kw = dict(x0=np.clip(U0.ravel(), self.lbx, self.ubx), p=x, lbx=self.lbx, ubx=self.ubx)
        S = self.cold
        if shift > 0 and self._lam is not None:
            na = self.mpc.n_actions
            lam = self._lam.reshape(-1, na)
            kw["lam_x0"] = np.vstack([lam[shift:], np.zeros((min(shift, lam.shape[0]), na))]).ravel()
            S = self.warm
        r, st = run_ipopt(S, **kw)
        u = np.asarray(r["x"]).ravel()
        if st.get("success", False):
            self._lam = np.asarray(r["lam_x"]).ravel()
        X = np.asarray(self.states(u, x)).T
        return u.reshape(-1, self.mpc.n_actions), X, float(r["f"]), st
