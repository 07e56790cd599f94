"""What every receding-horizon controller in a comparison shares.

:class:`MPCController` is the base class: it validates the plant, the cost
and the horizon, times every call, keeps one statistics record per call,
and replaces the action of a failed solve by a fallback (the shifted
previous plan, then the LQR action) instead of raising. Subclasses fill one
hook, :meth:`MPCController._solve`, which returns a :class:`SolveOutcome`.

:class:`SparseOCPQP` is the sparse OSQP formulation of a finite-horizon
problem with affine (possibly time-varying) dynamics, quadratic stage and
terminal costs and box constraints. The linear MPC solves it once per step;
the SQP backend of the nonlinear MPC once per iteration.

Conventions: the horizon is ``N``; the plan holds states ``x_0..x_N``
(shape ``(N + 1, n_states)``) and actions ``a_0..a_{N-1}`` (shape
``(N, n_actions)``); the objective is
``sum_{k<N} d^k (x_k'Q x_k + a_k'R a_k) + x_N'Qf x_N`` with ``d`` the cost's
discount (the terminal term is not discounted, as in :class:`QuadraticCost`).
"""
from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field, replace

import numpy as np

from kncontrol._validation import as_batch, check_no_kwargs
from kncontrol.systems.cost import QuadraticCost, _psd

__all__ = ["MPCController", "SolveOutcome", "SparseOCPQP", "BufferedFunction", "check_weight",
           "resolve_cost", "check_horizon", "FALLBACKS"]

FALLBACKS = ("shift", "lqr", "zero")


# ------------------------------------------------------------------ checks
def check_weight(M, n: int, name: str, *, definite: bool = False) -> np.ndarray:
    """A symmetric PSD (or, with ``definite``, positive definite) ``(n, n)`` weight.

    A scalar stands for a multiple of the identity.

    Examples
    --------
    >>> check_weight(2.0, 2, "Q").tolist()
    [[2.0, 0.0], [0.0, 2.0]]
    >>> check_weight(0.0, 1, "R", definite=True)
    Traceback (most recent call last):
    ...
    ValueError: R must be positive definite; its smallest eigenvalue is 0
    """
    M = _psd(M, n, name)
    if definite:
        ev = float(np.linalg.eigvalsh(M).min())
        if ev <= 1e-12 * max(1.0, float(np.abs(M).max())):
            raise ValueError(f"{name} must be positive definite; its smallest eigenvalue is {ev:.3g}")
    return M


def check_horizon(horizon) -> int:
    """A prediction horizon: an integer >= 1."""
    if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)):
        raise TypeError(f"horizon must be an integer >= 1; got {horizon!r}")
    if horizon < 1:
        raise ValueError(f"horizon must be an integer >= 1; got {horizon!r}")
    return int(horizon)


def resolve_cost(cost, plant, horizon) -> QuadraticCost:
    """Check ``cost`` against ``plant`` and override its horizon if ``horizon`` is given."""
    if not isinstance(cost, QuadraticCost):
        raise TypeError(f"cost must be a kncontrol.QuadraticCost; got {type(cost).__name__}")
    cost.check_dims(plant.n_states, plant.n_actions, "cost")
    if np.linalg.eigvalsh(cost.R).min() <= 0:
        raise ValueError("cost.R must be positive definite for a well-posed MPC problem; "
                         f"its eigenvalues are {np.linalg.eigvalsh(cost.R).tolist()}")
    h = cost.horizon if horizon is None else check_horizon(horizon)
    return cost if h == cost.horizon else replace(cost, horizon=h)


def _check_plant(plant):
    from kncontrol.systems.plant import Plant

    if not isinstance(plant, Plant):
        raise TypeError(f"plant must be a kncontrol.Plant; got {type(plant).__name__}")
    return plant


from kncontrol._casadi import BufferedFunction  # noqa: E402,F401 - re-exported for the MPC modules


# ----------------------------------------------------------------- outcome
@dataclass
class SolveOutcome:
    """What one solve returns to :class:`MPCController`.

    ``states`` ``(N + 1, n_states)`` and ``actions`` ``(N, n_actions)`` are the
    optimal plan (``None`` if unavailable); ``success`` is the solver's own
    verdict; ``status`` its message; ``objective`` the optimal value.
    """

    actions: np.ndarray | None
    states: np.ndarray | None = None
    success: bool = True
    status: str = "ok"
    iterations: int = 0
    objective: float = float("nan")
    solver_time_s: float = float("nan")
    extra: dict = field(default_factory=dict)


# -------------------------------------------------------------- controller
class MPCController:
    """Base class of the receding-horizon baselines: ``mpc(x) -> a`` with statistics.

    Parameters
    ----------
    plant : Plant
    cost : QuadraticCost
        Stage weights ``Q``, ``R`` (``R`` positive definite), terminal ``Qf``
        and discount.
    horizon : int, optional
        Overrides ``cost.horizon``.
    fallback : {"shift", "lqr", "zero"}
        Action used when a solve fails. ``"shift"`` takes the next action of
        the last successful plan and, once that plan is used up (or if there
        is none), the discrete LQR action ``-K x`` (``Q``, ``R`` of the cost,
        on ``plant.linearize()``), clipped to the action box. ``"lqr"`` always
        takes the LQR action; ``"zero"`` the zero action.
    name : str

    Attributes
    ----------
    stats : list of dict
        One record per call: ``time_s`` (wall time of the call),
        ``solver_time_s``, ``iterations``, ``status``, ``success``,
        ``objective``, ``fallback`` (``None`` or which fallback was used)
        and ``message`` (the exception text, if one was caught).
    supports_batch : False
        MPC controllers are called one state at a time.

    Notes
    -----
    A failed solve is recorded, never raised: a comparison over many orbits
    must not die on one bad step. Bad *input* (a state of the wrong shape,
    NaN) still raises ``ValueError``.
    Subclasses implement ``_solve(x) -> SolveOutcome`` and may override
    ``_reset_solver()``; the base keeps the last successful plan and offers
    :meth:`shifted_guess` / :meth:`cold_guess` for warm and cold starts.
    Guesses are rolled out with :meth:`model_step` (the plant's ``F``); a
    controller that predicts with another model (e.g. a learned one)
    overrides it.
    """

    supports_batch = False

    def __init__(self, plant, cost, horizon=None, *, fallback: str = "shift", name: str = "mpc"):
        self.plant = _check_plant(plant)
        self.cost = resolve_cost(cost, plant, horizon)
        self.horizon = self.cost.horizon
        if fallback not in FALLBACKS:
            raise ValueError(f"fallback must be one of {FALLBACKS}; got {fallback!r}")
        self.fallback = fallback
        self.name = str(name)
        self.n_states, self.n_actions = plant.n_states, plant.n_actions
        self.stats: list[dict] = []
        self._K = None
        self.lqr_note = None          # why the LQR gain was replaced, if it was
        self._F1 = None
        self._plan_states: np.ndarray | None = None
        self._plan_actions: np.ndarray | None = None
        self._plan_age = 0

    # ---------------------------------------------------------- interface
    def __call__(self, x) -> np.ndarray:
        """The action for one state ``(n_states,)``, shape ``(n_actions,)``."""
        X, single = as_batch(x, "x", self.n_states, allow_1d_as="point")
        if not single:
            raise ValueError(f"x must be one state of shape ({self.n_states},): {type(self).__name__} "
                             f"solves one state at a time (supports_batch = False); got shape {np.shape(x)}")
        x = X[0]
        t0 = time.perf_counter()
        rec = {"step": len(self.stats), "success": False, "status": "", "iterations": 0,
               "objective": float("nan"), "solver_time_s": float("nan"), "fallback": None,
               "message": ""}
        try:
            out = self._solve(x)
            rec.update(success=bool(out.success), status=str(out.status),
                       iterations=int(out.iterations), objective=float(out.objective),
                       solver_time_s=float(out.solver_time_s))
            rec.update(out.extra)
            a = None if out.actions is None else np.asarray(out.actions, float).reshape(-1, self.n_actions)
            if out.success and (a is None or not np.all(np.isfinite(a))):
                rec.update(success=False, status=f"{out.status} (non-finite plan)")
        except Exception as exc:  # noqa: BLE001 - recorded, see Notes
            out, a = None, None
            rec.update(success=False, status="exception", message=f"{type(exc).__name__}: {exc}")
        if rec["success"]:
            self._plan_actions = a
            self._plan_states = None if out.states is None else np.asarray(out.states, float)
            self._plan_age = 0
            action = a[0].copy()
        else:
            action, rec["fallback"] = self._fallback_action(x)
            self._plan_age += 1
        rec["time_s"] = time.perf_counter() - t0
        self.stats.append(rec)
        return action

    def reset(self) -> None:
        """Forget the warm start and the statistics (call before each new orbit)."""
        self.stats = []
        self._plan_states = self._plan_actions = None
        self._plan_age = 0
        self._reset_solver()

    @property
    def failures(self) -> int:
        """Number of calls whose solve failed (and used the fallback)."""
        return sum(1 for r in self.stats if not r["success"])

    def summary(self) -> dict:
        """Aggregate statistics: counts, wall time per call, iterations, statuses."""
        t = np.array([r["time_s"] for r in self.stats])
        it = np.array([r["iterations"] for r in self.stats])
        fb = Counter(r["fallback"] for r in self.stats if r["fallback"])
        empty = t.size == 0
        return {
            "name": self.name,
            "steps": int(t.size),
            "failures": self.failures,
            "fallbacks": dict(fb),
            "time_median_s": float("nan") if empty else float(np.median(t)),
            "time_mean_s": float("nan") if empty else float(t.mean()),
            "time_max_s": float("nan") if empty else float(t.max()),
            "iterations_mean": float("nan") if empty else float(it.mean()),
            "iterations_max": 0 if empty else int(it.max()),
            "status_counts": dict(Counter(r["status"] for r in self.stats)),
        }

    # ------------------------------------------------------------ helpers
    @property
    def lqr_gain(self) -> np.ndarray:
        """Discrete LQR gain ``K`` (``a = -K x``) for the cost's ``Q``, ``R`` on the linearisation."""
        if self._K is None:
            from kncontrol.control.lqr import lqr_gain

            self._K = lqr_gain(self.plant, self.cost.Q, self.cost.R, kind="discrete")[0]
        return self._K

    def lqr_action(self, x: np.ndarray) -> np.ndarray:
        """``clip(-K x)`` to the action box; zero if the linearisation has no LQR solution."""
        try:
            K = self.lqr_gain
        except Exception:  # noqa: BLE001 - e.g. an unstabilisable linearisation
            return np.zeros(self.n_actions)
        return self.plant.clip_actions(-(K @ x))

    def _fallback_action(self, x: np.ndarray):
        if self.fallback == "zero":
            return np.zeros(self.n_actions), "zero"
        if self.fallback == "shift" and self._plan_actions is not None:
            k = self._plan_age + 1
            if k < self._plan_actions.shape[0]:
                return self._plan_actions[k].copy(), "shift"
        return self.lqr_action(x), "lqr"

    def lqr_rollout(self, x: np.ndarray, steps: int):
        """States ``(steps + 1, n_states)`` and actions ``(steps, n_actions)`` of the clipped LQR loop."""
        xs = np.empty((steps + 1, self.n_states))
        us = np.empty((steps, self.n_actions))
        xs[0] = x
        for k in range(steps):
            us[k] = self.lqr_action(xs[k])
            xs[k + 1] = self.model_step(xs[k], us[k])
            if not np.all(np.isfinite(xs[k + 1])):
                xs[k + 1:] = xs[k]
                us[k:] = 0.0
                break
        return xs, us

    def model_step(self, x: np.ndarray, a: np.ndarray) -> np.ndarray:
        """One step of the plant's map ``F(x, a)`` (NaN if the evaluation fails)."""
        if self._F1 is None:
            self._F1 = BufferedFunction(self.plant.F)
        try:
            with np.errstate(all="ignore"):
                return self._F1(x, a)[0][:, 0].copy()
        except Exception:  # noqa: BLE001 - an integrator failure: let the caller see NaN
            return np.full(self.n_states, np.nan)

    def has_plan(self) -> bool:
        return self._plan_actions is not None and self._plan_age + 1 < self.horizon

    def shifted_guess(self, x: np.ndarray):
        """Warm start: the last successful plan shifted to now, padded with the LQR loop.

        Returns ``(states (N + 1, n_states), actions (N, n_actions), shift)``
        with ``states[0] = x`` (the measurement), or ``None`` without a usable
        plan. ``shift`` is how many steps the plan was moved.
        """
        if not self.has_plan():
            return None
        s = self._plan_age + 1
        N = self.horizon
        acts = self._plan_actions[s:]
        if self._plan_states is not None:
            sts = self._plan_states[s:]
        else:  # roll the remaining actions out from x
            sts = np.empty((acts.shape[0] + 1, self.n_states))
            sts[0] = x
            for k in range(acts.shape[0]):
                sts[k + 1] = self.model_step(sts[k], acts[k])
        pad_x, pad_a = self.lqr_rollout(sts[-1], N - acts.shape[0])
        states = np.vstack([sts, pad_x[1:]])
        actions = np.vstack([acts, pad_a])
        states[0] = x
        return states, actions, s

    def cold_guess(self, x: np.ndarray, kind: str):
        """Initial guess without a plan: ``"lqr"`` (the LQR loop) or ``"zero"`` (``x_k = x``, ``a = 0``)."""
        if kind == "lqr":
            return self.lqr_rollout(x, self.horizon)
        return np.tile(x, (self.horizon + 1, 1)), np.zeros((self.horizon, self.n_actions))

    # -------------------------------------------------------------- hooks
    def _solve(self, x: np.ndarray) -> SolveOutcome:  # pragma: no cover - abstract
        raise NotImplementedError

    def _reset_solver(self) -> None:
        """Subclass hook: drop solver-side warm-start data."""

    def __repr__(self) -> str:
        return (f"{type(self).__name__}({self.name!r}, plant={self.plant.name!r}, "
                f"horizon={self.horizon}, steps so far={len(self.stats)})")


# ------------------------------------------------------------------ the QP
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
    n_states, n_actions, horizon : sizes.
    Q, R, Qf : weights; ``discount`` the stage discount.
    a_bounds : ``(n_actions, 2)``; x_bounds : ``(n_states, 2)`` or ``None``.
    A, B : initial dynamics blocks, ``(n_states, n_states)``/``(n_states, n_actions)``
        (shared by all stages) or stacks ``(N, ...)``.
    settings : OSQP settings (defaults: ``eps_abs = eps_rel = 1e-8``,
        ``polish = True``, ``max_iter = 20000``, quiet).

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
        """New dynamics blocks ``A_k``, ``B_k`` (same sparsity) and offsets ``c_k`` ``(N, n_states)``."""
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
        self.solver.warm_start(x=z, y=y)

    def solve(self, x_init: np.ndarray) -> dict:
        """Solve for ``x_0 = x_init``; returns plan, status, iterations, objective, duals."""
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
        return np.concatenate([np.asarray(states, float).ravel(), np.asarray(actions, float).ravel()])

    def unpack_duals(self, y: np.ndarray) -> dict:
        nx, na, N = self.nx, self.na, self.N
        r0, r1 = self._row_dyn
        out = {"init": y[:r0], "dynamics": y[r0:r1].reshape(N, nx), "a_box": y[r1:r1 + N * na].reshape(N, na)}
        if self.state_box:
            out["x_box"] = y[r1 + N * na:].reshape(N, nx)
        return out

    def pack_duals(self, init, dynamics, a_box, x_box=None) -> np.ndarray:
        parts = [np.ravel(init), np.ravel(dynamics), np.ravel(a_box)]
        if self.state_box:
            parts.append(np.zeros(self.N * self.nx) if x_box is None else np.ravel(x_box))
        return np.concatenate(parts)


def shift_rows(arr: np.ndarray, s: int) -> np.ndarray:
    """``arr[s:]`` padded at the end by repeating the last row, same shape."""
    if s <= 0:
        return arr.copy()
    if s >= arr.shape[0]:
        return np.repeat(arr[-1:], arr.shape[0], axis=0)
    return np.vstack([arr[s:], np.repeat(arr[-1:], s, axis=0)])


def validate_options(options: dict, where: str, allowed) -> None:
    """Unknown options are a ``TypeError`` naming them and the allowed ones."""
    check_no_kwargs(options, where, allowed)
