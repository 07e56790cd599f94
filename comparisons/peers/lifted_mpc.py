"""Korda–Mezić linear MPC on a lifted model: the condensed (dense) QP, solved by OSQP.

For ``z+ = A z + B a``, ``x = C z`` and a horizon ``N``, the predicted states
are affine in the stacked actions ``U = (a_0, ..., a_{N-1})``::

    X = Phi z_0 + Gamma U,   X = (x_1, ..., x_N),
    Phi_k = C A^k,   Gamma_{k,j} = C A^{k-1-j} B  (j < k),

so the cost ``sum_{k<N} d^k (x_k'Q x_k + a_k'R a_k) + x_N'Qf x_N`` is the
quadratic ``U'(Gamma' Qb Gamma + Rb) U + 2 z_0' Phi' Qb Gamma U + const`` in
``N n_actions`` variables whatever the lifted dimension ``p`` (Korda & Mezić,
Automatica 93, 2018, §5: "the computational cost ... is independent of the
number of lifting functions"). The Hessian and the map ``z_0 -> q`` are
formed once; each step updates only the linear term and warm-starts OSQP.
"""
from __future__ import annotations

import time

import numpy as np

__all__ = ["CondensedLiftedMPC"]


class CondensedLiftedMPC:
    """``mpc(z0) -> a_0``: receding-horizon control of a lifted linear model.

    Parameters
    ----------
    A, B, C : ndarray
        ``(p, p)``, ``(p, m)``, ``(n, p)``.
    Q, R, Qf : ndarray
        ``(n, n)``, ``(m, m)`` (positive definite), ``(n, n)``: weights on the
        original state ``x = C z`` and the action.
    horizon : int
    a_bounds : ndarray (m, 2)
        The action box.
    discount : float, default 1
    settings : dict, optional
        OSQP settings (defaults ``eps_abs = eps_rel = 1e-10``, no polishing).
    name : str

    Attributes
    ----------
    stats : list of dict
        Per call: ``time_s``, ``status``, ``iterations``, ``success``, ``fallback``.
    failures : int
        Solves that did not succeed (their action is the next one of the last
        plan, or zero without a plan).
    """

    # No polishing: OSQP 1.x prints "Polishing not needed" whatever ``verbose`` says whenever no action
    # bound is active (the usual case here); tight tolerances instead (a 25-variable dense QP takes
    # a few dozen ADMM iterations to reach them).
    DEFAULTS = {"eps_abs": 1e-10, "eps_rel": 1e-10, "polishing": False, "max_iter": 20000, "verbose": False,
                "warm_starting": True}

    def __init__(self, A, B, C, Q, R, Qf, horizon: int, a_bounds, *, discount: float = 1.0,
                 settings: dict | None = None, name: str = "lifted-mpc"):
        import osqp
        import scipy.sparse as sp

        A, B, C = (np.asarray(M, float) for M in (A, B, C))
        Q, R, Qf = (np.atleast_2d(np.asarray(M, float)) for M in (Q, R, Qf))
        p, m, n, N = A.shape[0], B.shape[1], C.shape[0], int(horizon)
        self.p, self.m, self.N, self.name = p, m, N, str(name)
        powers = [np.eye(p)]
        for _ in range(N):
            powers.append(A @ powers[-1])
        Phi = np.vstack([C @ powers[k] for k in range(1, N + 1)])              # (N n, p)
        CAB = [C @ powers[i] @ B for i in range(N)]                            # C A^i B
        Gamma = np.zeros((N * n, N * m))
        for k in range(1, N + 1):
            for j in range(k):
                Gamma[(k - 1) * n:k * n, j * m:(j + 1) * m] = CAB[k - 1 - j]
        w = discount ** np.arange(N)
        Qb = sp.block_diag([w[k] * Q for k in range(1, N)] + [Qf]).toarray()
        Rb = sp.block_diag([w[k] * R for k in range(N)]).toarray()
        H = Gamma.T @ Qb @ Gamma + Rb
        H = H + H.T                         # OSQP's P: the cost is U'HU, OSQP minimises U'PU / 2
        self._G = 2.0 * Gamma.T @ Qb @ Phi                                      # q = G z0
        self.Phi, self.Gamma = Phi, Gamma
        lo = np.tile(np.asarray(a_bounds, float)[:, 0], N)
        hi = np.tile(np.asarray(a_bounds, float)[:, 1], N)
        self.settings = dict(self.DEFAULTS)
        self.settings.update(settings or {})
        self._osqp = osqp
        self.solver = osqp.OSQP()
        self.solver.setup(sp.triu(sp.csc_matrix(H), format="csc"), np.zeros(N * m),
                          sp.identity(N * m, format="csc"), lo, hi, **self.settings)
        self.stats: list[dict] = []
        self._plan = None
        self._age = 0

    @property
    def failures(self) -> int:
        return sum(not s["success"] for s in self.stats)

    def reset(self) -> None:
        """Drop the warm start and the last plan (the statistics are kept)."""
        self._plan, self._age = None, 0
        self.solver.warm_start(x=np.zeros(self.N * self.m), y=np.zeros(self.N * self.m))

    def plan(self, z0) -> dict:
        """Solve once from the lifted state ``z0``: ``actions (N, m)``, ``success``, ``status``, ``iterations``."""
        z0 = np.asarray(z0, float).reshape(self.p)
        self.solver.update(q=self._G @ z0)
        res = self.solver.solve(raise_error=False)
        ok = res.info.status_val == int(self._osqp.SolverStatus.OSQP_SOLVED)
        U = np.asarray(res.x, float) if res.x is not None else np.full(self.N * self.m, np.nan)
        return {"actions": U.reshape(self.N, self.m), "success": bool(ok and np.all(np.isfinite(U))),
                "status": str(res.info.status), "iterations": int(res.info.iter)}

    def __call__(self, z0) -> np.ndarray:
        t0 = time.perf_counter()
        if self._plan is not None:
            shifted = np.vstack([self._plan[1:], self._plan[-1:]])
            self.solver.warm_start(x=shifted.ravel())
        sol = self.plan(z0)
        fallback = None
        if sol["success"]:
            self._plan, self._age = sol["actions"], 0
            a = sol["actions"][0].copy()
        else:
            self._age += 1
            if self._plan is not None and self._age < self.N:
                a, fallback = self._plan[self._age].copy(), "shift"
            else:
                a, fallback = np.zeros(self.m), "zero"
        self.stats.append({"time_s": time.perf_counter() - t0, "status": sol["status"],
                           "iterations": sol["iterations"], "success": sol["success"], "fallback": fallback})
        return a
