"""The sparse OSQP form of a finite-horizon problem with affine dynamics.

The linear MPC solves it once per step; the SQP back end of the nonlinear
MPC once per iteration. Conventions as in :mod:`kncontrol.control.mpc_base`:
the plan holds states ``x_0..x_N`` and actions ``a_0..a_{N-1}``; the
objective is ``sum_{k<N} d^k (x_k'Q x_k + a_k'R a_k) + x_N'Qf x_N``.
"""
from __future__ import annotations

import numpy as np

__all__ = ["SparseOCPQP", "shift_rows"]


class SparseOCPQP:
    """Sparse OSQP form of a finite-horizon problem with affine dynamics.

    Variables ``z = [x_0, ..., x_N, a_0, ..., a_{N-1}]``. Minimise the
    quadratic cost (see the module docstring) subject to ``x_0 = x_init``,
    ``x_{k+1} = A_k x_k + B_k a_k + c_k``, the action box, and optionally the
    state box on ``x_1..x_N``. The sparsity is fixed at construction: every
    ``A_k``, ``B_k`` block is structurally dense, so later calls only
    :meth:`update` numbers. OSQP is set up once and warm-started.

    Parameters
    ----------
    n_states : int
        Number of states.
    n_actions : int
        Number of actions.
    horizon : int
        Horizon ``N``.
    Q : array_like or float
        Stage state weight.
    R : array_like or float
        Stage action weight.
    Qf : array_like or float
        Terminal state weight.
    a_bounds : array_like, shape (n_actions, 2)
        Action box.
    x_bounds : array_like or None, default=None
        State box on ``x_1..x_N`` (``None``: unconstrained).
    A : array_like
        Initial dynamics blocks ``A_k``, ``(n_states, n_states)`` (shared by all stages) or a stack ``(N, n_states, n_states)``.
    B : array_like
        Initial dynamics blocks ``B_k``, ``(n_states, n_actions)`` (shared by all stages) or a stack ``(N, n_states, n_actions)``.
    discount : float, default=1.0
        Stage discount.
    settings : dict or None, default=None
        OSQP settings (defaults: ``eps_abs = eps_rel = 1e-8``,
        ``polish = True``, ``max_iter = 20000``, quiet).
    settings_name : str, default="settings"
        Name of ``settings`` in error messages.

    Examples
    --------
    >>> import numpy as np
    >>> qp = SparseOCPQP(1, 1, 1, Q=[[1.0]], R=[[1.0]], Qf=[[1.0]], a_bounds=np.array([[-1.0, 1.0]]),
    ...                  x_bounds=None, A=[[1.0]], B=[[1.0]])
    >>> sol = qp.solve(np.array([1.0]))  # min 1 + a^2 + (1 + a)^2: a = -1/2
    >>> sol["status"], round(float(sol["actions"][0, 0]), 9), round(sol["objective"], 9)
    ('solved', -0.5, 1.5)
    """

    DEFAULTS = {"eps_abs": 1e-8, "eps_rel": 1e-8, "polishing": True, "max_iter": 20000,
                "verbose": False, "warm_starting": True}

    def __init__(self, n_states, n_actions, horizon, *, Q, R, Qf, a_bounds, x_bounds=None,
                 A, B, discount: float = 1.0, settings: dict | None = None,
                 settings_name: str = "settings"):
        import osqp
        import scipy.sparse as sp

        nx, na, N = int(n_states), int(n_actions), int(horizon)
        self.nx, self.na, self.N = nx, na, N
        self.n_var = nx * (N + 1) + na * N
        self._ix = lambda k: nx * k                 # offset of x_k
        self._iu = lambda k: nx * (N + 1) + na * k  # offset of a_k
        w = discount ** np.arange(N)
        blocks = [w[k] * np.asarray(Q, float) for k in range(N)] + [np.asarray(Qf, float)] + \
                 [w[k] * np.asarray(R, float) for k in range(N)]
        P = sp.block_diag([2.0 * b for b in blocks], format="csc")
        self.P = sp.triu(P, format="csc")
        # constraint rows: [x_0 = x_init (nx)] [dynamics (N nx)] [a box (N na)] [x box (N nx)]
        # dyn[e] >= 0: entry e holds element dyn[e] of -[A_k | B_k] flattened over (k, i, j)
        rows, cols, dyn = [], [], []

        def add(r_, c_, d_=-1):
            rows.append(r_); cols.append(c_); dyn.append(d_)

        for i in range(nx):
            add(i, i)
        r, d = nx, 0
        for k in range(N):
            for i in range(nx):
                add(r + i, self._ix(k + 1) + i)
                for j in range(nx):
                    add(r + i, self._ix(k) + j, d); d += 1
                for j in range(na):
                    add(r + i, self._iu(k) + j, d); d += 1
            r += nx
        self._row_dyn = (nx, nx + N * nx)
        for k in range(N):
            for j in range(na):
                add(r + j, self._iu(k) + j)
            r += na
        self.state_box = x_bounds is not None
        if self.state_box:
            for k in range(1, N + 1):
                for i in range(nx):
                    add(r + i, self._ix(k) + i)
                r += nx
        self.n_con = r
        rows, cols, dyn = np.asarray(rows), np.asarray(cols), np.asarray(dyn)
        # position of each entry in the CSC data array (column-major, rows sorted)
        order = np.lexsort((rows, cols))
        pos = np.empty_like(order)
        pos[order] = np.arange(order.size)
        is_dyn = dyn >= 0
        self._dyn_pos = np.empty(int(is_dyn.sum()), int)
        self._dyn_pos[dyn[is_dyn]] = pos[is_dyn]
        Amat = sp.csc_matrix((np.ones(rows.size), (rows, cols)), shape=(self.n_con, self.n_var))
        if Amat.nnz != rows.size:
            raise RuntimeError("internal error: the QP constraint pattern lost entries")
        Amat.sort_indices()
        self._Adata = Amat.data.copy()
        self.a_bounds = np.asarray(a_bounds, float)
        self.x_bounds = None if x_bounds is None else np.asarray(x_bounds, float)
        self.l = np.zeros(self.n_con)
        self.u = np.zeros(self.n_con)
        ra = self._row_dyn[1]
        self.l[ra:ra + N * na] = np.tile(self.a_bounds[:, 0], N)
        self.u[ra:ra + N * na] = np.tile(self.a_bounds[:, 1], N)
        if self.state_box:
            rx = ra + N * na
            self.l[rx:] = np.tile(self.x_bounds[:, 0], N)
            self.u[rx:] = np.tile(self.x_bounds[:, 1], N)
        self.settings = dict(self.DEFAULTS)
        self.settings.update(settings or {})
        self._set_dynamics_data(A, B)
        Amat.data[:] = self._Adata
        self.solver = osqp.OSQP()
        try:
            self.solver.setup(self.P, np.zeros(self.n_var), Amat, self.l, self.u, **self.settings)
        except Exception as exc:  # noqa: BLE001 - osqp raises TypeError, ValueError or its own OSQPException
            given = {k: v for k, v in self.settings.items() if k not in self.DEFAULTS or
                     self.DEFAULTS[k] != v}
            raise ValueError(f"{settings_name}: invalid OSQP settings {given} "
                             f"({type(exc).__name__}: {exc})") from None
        self._osqp = osqp

    def _set_dynamics_data(self, A, B) -> None:
        N, nx, na = self.N, self.nx, self.na
        A = np.asarray(A, float)
        B = np.asarray(B, float)
        if A.ndim == 2:
            A = np.broadcast_to(A, (N, nx, nx))
        if B.ndim == 2:
            B = np.broadcast_to(B, (N, nx, na))
        # entries in insertion order: for k, for i: A[k, i, :], B[k, i, :]
        vals = -np.concatenate([A, B], axis=2).reshape(-1)
        self._Adata[self._dyn_pos] = vals

    def update(self, *, A=None, B=None, c=None) -> None:
        """New dynamics blocks ``A_k``, ``B_k`` (same sparsity) and offsets ``c_k`` ``(N, n_states)``.

        Parameters
        ----------
        A : array_like or None, default=None
            New ``A_k`` blocks (``None``: keep).
        B : array_like or None, default=None
            New ``B_k`` blocks (``None``: keep).
        c : array_like or None, default=None
            New offsets ``c_k`` (``None``: keep).
        """
        if A is not None or B is not None:
            if A is None or B is None:
                raise ValueError("update needs both A and B")
            self._set_dynamics_data(A, B)
            self.solver.update(Ax=self._Adata)
        if c is not None:
            c = np.asarray(c, float).reshape(self.N * self.nx)
            r0, r1 = self._row_dyn
            self.l[r0:r1] = c
            self.u[r0:r1] = c

    def warm_start(self, z=None, y=None) -> None:
        """Warm-start OSQP with a primal point ``z`` and duals ``y`` (either may be ``None``).

        Parameters
        ----------
        z : ndarray or None, default=None
            Primal point, as :meth:`pack` returns it.
        y : ndarray or None, default=None
            Duals, as :meth:`pack_duals` returns them.
        """
        self.solver.warm_start(x=z, y=y)

    def solve(self, x_init: np.ndarray) -> dict:
        """Solve for ``x_0 = x_init``; returns plan, status, iterations, objective, duals.

        Parameters
        ----------
        x_init : ndarray
            The initial state.
        """
        nx, na, N = self.nx, self.na, self.N
        self.l[:nx] = x_init
        self.u[:nx] = x_init
        self.solver.update(l=self.l, u=self.u)
        res = self.solver.solve(raise_error=False)
        info = res.info
        ok = info.status_val == int(self._osqp.SolverStatus.OSQP_SOLVED)
        z = np.asarray(res.x, float) if res.x is not None else np.full(self.n_var, np.nan)
        return {
            "z": z,
            "y": None if res.y is None else np.asarray(res.y, float),
            "states": z[: nx * (N + 1)].reshape(N + 1, nx),
            "actions": z[nx * (N + 1):].reshape(N, na),
            "success": bool(ok and np.all(np.isfinite(z))),
            "status": str(info.status),
            "iterations": int(info.iter),
            "objective": float(info.obj_val),
            "solve_time_s": float(info.run_time),
            "polish": int(info.status_polish),
        }

    def pack(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """The variable vector ``z = [x_0, ..., x_N, a_0, ..., a_{N-1}]`` of a plan.

        Parameters
        ----------
        states : ndarray, shape (N + 1, n_states)
            The plan's states.
        actions : ndarray, shape (N, n_actions)
            The plan's actions.
        """
        return np.concatenate([np.asarray(states, float).ravel(), np.asarray(actions, float).ravel()])

    def unpack_duals(self, y: np.ndarray) -> dict:
        """The duals ``y`` split by constraint block: ``init``, ``dynamics``, ``a_box`` (and ``x_box``).

        Parameters
        ----------
        y : ndarray
            OSQP's dual vector.
        """
        nx, na, N = self.nx, self.na, self.N
        r0, r1 = self._row_dyn
        out = {"init": y[:r0], "dynamics": y[r0:r1].reshape(N, nx), "a_box": y[r1:r1 + N * na].reshape(N, na)}
        if self.state_box:
            out["x_box"] = y[r1 + N * na:].reshape(N, nx)
        return out

    def pack_duals(self, init, dynamics, a_box, x_box=None) -> np.ndarray:
        """The dual vector from its blocks (the inverse of :meth:`unpack_duals`).

        Parameters
        ----------
        init : array_like, shape (n_states,)
            Duals of ``x_0 = x_init``.
        dynamics : array_like, shape (N, n_states)
            Duals of the dynamics rows.
        a_box : array_like, shape (N, n_actions)
            Duals of the action box.
        x_box : array_like or None, default=None
            Duals of the state box (zeros when ``None``; used only with a state box).
        """
        parts = [np.ravel(init), np.ravel(dynamics), np.ravel(a_box)]
        if self.state_box:
            parts.append(np.zeros(self.N * self.nx) if x_box is None else np.ravel(x_box))
        return np.concatenate(parts)

    def shifted_duals(self, y: np.ndarray, s: int) -> np.ndarray:
        """The duals ``y`` of a plan moved ``s`` steps forward (stage rows shifted, the last repeated).

        Parameters
        ----------
        y : ndarray
            The duals of the plan.
        s : int
            Steps to shift.
        """
        du = self.unpack_duals(y)
        return self.pack_duals(du["init"], shift_rows(du["dynamics"], s), shift_rows(du["a_box"], s),
                               None if "x_box" not in du else shift_rows(du["x_box"], s))


def shift_rows(arr: np.ndarray, s: int) -> np.ndarray:
    """``arr[s:]`` padded at the end by repeating the last row, same shape."""
    if s <= 0:
        return arr.copy()
    if s >= arr.shape[0]:
        return np.repeat(arr[-1:], arr.shape[0], axis=0)
    return np.vstack([arr[s:], np.repeat(arr[-1:], s, axis=0)])
