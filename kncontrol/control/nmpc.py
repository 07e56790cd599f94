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

All backends warm-start from the previous plan (the CasADi ones shift it by
one step and pad it with the LQR loop; do-mpc reuses its last solution, as
do-mpc does). A cold start (first call after :meth:`reset`) uses the LQR
loop as initial guess (``initial_guess="lqr"``) or the do-mpc default of
constant states and zero actions (``"zero"``).
"""
from __future__ import annotations

import time
import warnings

import casadi as ca
import numpy as np

from kncontrol._validation import as_batch, check_bool, check_positive
from kncontrol.control.mpc_base import (BufferedFunction, MPCController, SolveOutcome, SparseOCPQP, shift_rows,
                          validate_options)

__all__ = ["NonlinearMPC"]

_BACKENDS = ("casadi", "do-mpc")
_SOLVERS = ("sqp", "ipopt")
_GUESSES = ("lqr", "zero")
_COMMON = ("state_constraints", "initial_guess", "warm_start", "tol", "max_iter", "fallback", "name",
           "solver")
_ALLOWED = {
    ("casadi", "sqp"): _COMMON + ("qp_options", "line_search", "jit"),
    ("casadi", "ipopt"): _COMMON + ("ipopt_options", "jit"),
    ("do-mpc", None): _COMMON + ("ipopt_options", "collocation_deg", "collocation_ni", "model"),
}


def _silent_ipopt(tol, max_iter, extra):
    opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False, "ipopt.tol": float(tol)}
    if max_iter is not None:
        opts["ipopt.max_iter"] = int(max_iter)
    for k, v in (extra or {}).items():
        opts[k if k.startswith("ipopt.") or k in ("print_time", "expand") else f"ipopt.{k}"] = v
    return opts


class NonlinearMPC(MPCController):
    """Nonlinear MPC on the true model; ``mpc(x) -> a``.

    Parameters
    ----------
    plant : Plant
    cost : QuadraticCost
        Stage ``Q``, ``R`` (``R`` positive definite), terminal ``Qf``,
        discount (the do-mpc backend needs ``discount = 1``).
    horizon : int, optional
        Overrides ``cost.horizon``.
    backend : {"casadi", "do-mpc"}, default "casadi"
    solver : {"sqp", "ipopt"}, default "sqp"
        CasADi backend only.
    state_constraints : bool, default False
        Impose ``plant.x_bounds`` on the predicted states ``x_1..x_N`` (hard;
        do-mpc also bounds the collocation points inside each interval). The
        paper's NMPC has no state constraints; ``x_bounds`` is a sampling region.
    initial_guess : {"lqr", "zero"}, default "lqr"
        Cold-start guess (see the module docstring).
    warm_start : bool, default True
        Start each solve from the previous plan; ``False`` starts every
        solve from ``initial_guess`` (to check that the answer does not
        depend on the start).
    tol : float, default 1e-8
        SQP: bound on the last step ``max |dz|``; IPOPT: its ``tol``.
    max_iter : int, optional
        SQP iterations (default 50) or IPOPT iterations (IPOPT's default 3000).
    fallback : {"shift", "lqr", "zero"}, default "shift"
        Action when a solve fails (see :class:`MPCController`).
    name : str, optional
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
    stats, failures, summary(), reset() : see :class:`MPCController`.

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
        super().__init__(plant, cost, horizon, fallback=fallback, name=name or default_name)
        if initial_guess not in _GUESSES:
            raise ValueError(f"initial_guess must be one of {_GUESSES}; got {initial_guess!r}")
        tol = check_positive(tol, "tol")
        if max_iter is not None and (isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer))
                                     or max_iter < 1):
            raise ValueError(f"max_iter must be an integer >= 1 or None; got {max_iter!r}")
        self.backend, self.solver = backend, solver
        self.state_constraints = check_bool(state_constraints, "state_constraints")
        self.initial_guess = initial_guess
        self.warm_start = check_bool(warm_start, "warm_start")
        self.tol, self.max_iter = tol, max_iter
        self._override = None
        if key == ("casadi", "sqp"):
            self._impl = _SQP(self, **options)
        elif key == ("casadi", "ipopt"):
            self._impl = _Ipopt(self, **options)
        else:
            self._impl = _DoMPC(self, **options)
        # the LQR gain of cold starts and plan padding, solved now: otherwise the first control
        # call pays for importing python-control and the Riccati solve (about 2 s)
        try:
            self.lqr_gain
        except Exception:  # noqa: BLE001 - lqr_action then falls back to zeros, as before
            pass

    def _solve(self, x):
        return self._impl.solve(x)

    def _reset_solver(self):
        self._impl.reset()

    def guess(self, x):
        """Initial guess for a solve from ``x``: shifted plan or cold guess; ``(states, actions, warm)``."""
        if self._override is not None:
            return self._override[0], self._override[1], False
        g = self.shifted_guess(x) if self.warm_start else None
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
        x : (n_states,)
        guess : (states (N + 1, n_states), actions (N, n_actions)), optional
            Initial guess; by default the cold-start guess (``initial_guess``).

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
        saved = (self._plan_states, self._plan_actions, self._plan_age, self._impl.save())
        self._override = (gx, gu)
        try:
            return self._impl.solve(x)
        finally:
            self._override = None
            self._plan_states, self._plan_actions, self._plan_age, st = saved
            self._impl.restore(st)


# --------------------------------------------------------------------- SQP
def _jit_opts(jit, plant=None):
    if not check_bool(jit, "jit"):
        return {}
    if plant is not None and not plant.F.is_a("SXFunction"):
        raise ValueError(f"jit=True needs a plant whose map F is an SX Function (RK4); {plant.name!r} "
                         f"uses {plant.integrator!r}")
    return {"jit": True, "compiler": "shell", "jit_options": {"flags": ["-O2"], "verbose": False}}


class _SQP:
    """Gauss–Newton SQP on multiple shooting; one OSQP QP per iteration."""

    def __init__(self, mpc: NonlinearMPC, qp_options=None, line_search: bool = True, jit: bool = False):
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
        opts.update(_jit_opts(jit, p))
        # per stage: F and its Jacobian [A_k | B_k], mapped over the horizon, evaluated in place
        stage = ca.Function("sqp_stage", [x, a], [fx, ca.densify(jac)], ["x", "a"], ["x_next", "jac"], opts)
        self.stage = BufferedFunction(stage.map(N, "serial"))
        self.fmap = BufferedFunction(ca.Function("sqp_F", [x, a], [fx], opts).map(N, "serial"))
        settings = {"eps_abs": 1e-8, "eps_rel": 1e-8, "polishing": True, "max_iter": 20000,
                    "check_termination": 5}
        if qp_options is not None:
            if not isinstance(qp_options, dict):
                raise TypeError(f"qp_options must be a dict of OSQP settings; got {type(qp_options).__name__}")
            settings.update(qp_options)
        lin = p.linearize()
        self.qp = SparseOCPQP(nx, na, N, Q=c.Q, R=c.R, Qf=c.Qf, discount=c.discount,
                              a_bounds=p.a_bounds, x_bounds=p.x_bounds if mpc.state_constraints else None,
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

    def solve(self, x):
        mpc, qp = self.mpc, self.qp
        nx, na, N = mpc.n_states, mpc.n_actions, mpc.horizon
        X, U, warm = mpc.guess(x)
        X, U = X.copy(), U.copy()
        if warm and self._y is not None:
            s = mpc._plan_age + 1
            du = qp.unpack_duals(self._y)
            y = qp.pack_duals(du["init"], shift_rows(du["dynamics"], s), shift_rows(du["a_box"], s),
                              None if "x_box" not in du else shift_rows(du["x_box"], s))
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
        p = self.mpc.plant
        v = float(np.abs(self._defect(X, U)).sum())
        v += float(np.maximum(p.a_bounds[:, 0] - U, 0).sum() + np.maximum(U - p.a_bounds[:, 1], 0).sum())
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


# ------------------------------------------------------------------- IPOPT
class _Ipopt:
    """Multiple shooting on ``F`` with IPOPT; exact Hessian from SX; primal-dual warm start."""

    def __init__(self, mpc: NonlinearMPC, ipopt_options=None, jit: bool = False):
        self.mpc = mpc
        p, c, N = mpc.plant, mpc.cost, mpc.horizon
        nx, na = p.n_states, p.n_actions
        if ipopt_options is not None and not isinstance(ipopt_options, dict):
            raise TypeError(f"ipopt_options must be a dict; got {type(ipopt_options).__name__}")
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
        lbx[nxv:] = np.tile(p.a_bounds[:, 0], N)
        ubx[nxv:] = np.tile(p.a_bounds[:, 1], N)
        if mpc.state_constraints:
            lbx[nx:nxv] = np.tile(p.x_bounds[:, 0], N)
            ubx[nx:nxv] = np.tile(p.x_bounds[:, 1], N)
        self.lbx, self.ubx = lbx, ubx
        base = _silent_ipopt(mpc.tol, mpc.max_iter, ipopt_options)
        base.update(_jit_opts(jit, p))
        warm = dict(base)
        for k, v in {"ipopt.warm_start_init_point": "yes", "ipopt.warm_start_bound_push": 1e-9,
                     "ipopt.warm_start_mult_bound_push": 1e-9, "ipopt.mu_init": 1e-6}.items():
            warm.setdefault(k, v)
        try:
            self.cold = ca.nlpsol("nmpc_cold", "ipopt", self.nlp, base)
            self.warm = ca.nlpsol("nmpc_warm", "ipopt", self.nlp, warm)
        except RuntimeError as exc:
            raise ValueError(f"invalid IPOPT options {sorted(ipopt_options or {})}: {exc}") from exc
        self._duals = None

    def reset(self):
        self._duals = None

    def save(self):
        return self._duals

    def restore(self, st):
        self._duals = st

    def solve(self, x):
        mpc = self.mpc
        nx, na, N = mpc.n_states, mpc.n_actions, mpc.horizon
        X, U, warm = mpc.guess(x)
        z0 = np.concatenate([X.ravel(), U.ravel()])
        kw = dict(x0=z0, p=x, lbx=self.lbx, ubx=self.ubx, lbg=0.0, ubg=0.0)
        S = self.cold
        if warm and self._duals is not None:
            s = mpc._plan_age + 1
            lx, lg = self._duals
            lxX = shift_rows(lx[: nx * (N + 1)].reshape(N + 1, nx), s)
            lxU = shift_rows(lx[nx * (N + 1):].reshape(N, na), s)
            lgd = shift_rows(lg[nx:].reshape(N, nx), s)
            kw.update(lam_x0=np.concatenate([lxX.ravel(), lxU.ravel()]),
                      lam_g0=np.concatenate([lg[:nx], lgd.ravel()]))
            S = self.warm
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            r = S(**kw)
        st = S.stats()
        z = np.asarray(r["x"]).ravel()
        ok = bool(st.get("success", False))
        if ok:
            self._duals = (np.asarray(r["lam_x"]).ravel(), np.asarray(r["lam_g"]).ravel())
        return SolveOutcome(actions=z[nx * (N + 1):].reshape(N, na), states=z[: nx * (N + 1)].reshape(N + 1, nx),
                            success=ok, status=str(st.get("return_status", "")),
                            iterations=int(st.get("iter_count", 0)), objective=float(r["f"]),
                            solver_time_s=float(st.get("t_wall_total", np.nan)))


# ------------------------------------------------------------------ do-mpc
def _import_do_mpc():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import do_mpc
    return do_mpc


def _discrete_do_mpc_model(plant):
    do_mpc = _import_do_mpc()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = do_mpc.model.Model("discrete", "SX")
        x = model.set_variable("_x", "x", shape=(plant.n_states, 1))
        a = model.set_variable("_u", "a", shape=(plant.n_actions, 1))
        model.set_rhs("x", plant.F(x, a))
        model.setup()
    return model


class _DoMPC:
    """do-mpc's MPC (collocation for continuous models), as the paper set it up."""

    def __init__(self, mpc: NonlinearMPC, ipopt_options=None, collocation_deg: int = 2,
                 collocation_ni: int = 1, model: str | None = None):
        self.mpc = mpc
        p, c, N = mpc.plant, mpc.cost, mpc.horizon
        if c.discount != 1.0:
            raise ValueError(f"backend='do-mpc' needs an undiscounted cost (discount = 1); got {c.discount}")
        if ipopt_options is not None and not isinstance(ipopt_options, dict):
            raise TypeError(f"ipopt_options must be a dict; got {type(ipopt_options).__name__}")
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
        do_mpc = _import_do_mpc()
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            dm = p.to_do_mpc() if model == "continuous" else _discrete_do_mpc_model(p)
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
            s.nlpsol_opts = _silent_ipopt(mpc.tol, mpc.max_iter, ipopt_options)
            xs, a = dm.x["x"], dm.u["a"]
            lterm = ca.bilin(ca.DM(c.Q), xs) + ca.bilin(ca.DM(c.R), a)
            mterm = ca.bilin(ca.DM(c.Qf), xs)
            ctrl.set_objective(mterm=mterm, lterm=lterm)
            ctrl.set_rterm(a=0.0)
            ctrl.bounds["lower", "_u", "a"] = p.a_bounds[:, 0]
            ctrl.bounds["upper", "_u", "a"] = p.a_bounds[:, 1]
            if mpc.state_constraints:
                ctrl.bounds["lower", "_x", "x"] = p.x_bounds[:, 0]
                ctrl.bounds["upper", "_x", "x"] = p.x_bounds[:, 1]
            try:
                ctrl.setup()
            except RuntimeError as exc:
                raise ValueError(f"do-mpc setup failed (invalid IPOPT options "
                                 f"{sorted(ipopt_options or {})}?): {exc}") from exc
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

    def _cold_start(self, x):
        mpc, ctrl = self.mpc, self.ctrl
        if mpc._override is not None:
            X, U = mpc._override
        else:
            X, U = mpc.cold_guess(x, mpc.initial_guess)
        ctrl.x0 = x
        ctrl.u0 = U[0]
        ctrl.set_initial_guess()
        if mpc.initial_guess == "lqr" or mpc._override is not None:  # collocation points of interval k at x_k
            w = np.asarray(ctrl.opt_x_num.master, float).ravel()
            for k in range(mpc.horizon + 1):
                w[self._ixc[k]] = X[k]
            w[self._iu] = U
            ctrl.opt_x_num.master = ca.DM(w)
        ctrl.flags["initial_run"] = False  # do not pass stale multipliers to IPOPT
        self._started = True

    def solve(self, x):
        mpc, ctrl = self.mpc, self.ctrl
        if not self._started or not mpc.warm_start or mpc._override is not None:
            self._cold_start(x)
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
