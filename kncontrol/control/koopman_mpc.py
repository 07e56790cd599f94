r"""MPC on the learned input–state Koopman model (paper strategies 3–4, "open-loop Koopman MPC").

The optimal control problem at each step, from the measured ``x``, has the
horizon's actions as its only decision variables (single shooting, condensed)::

    min_{a_0..a_{N-1} in A}  sum_{t<N} d^t (x_t'Q x_t + a_t'R a_t) + x_N'Qf x_N,   x_0 = x

with the predicted states ``x_t`` of one of two formulations:

``formulation="lifted"`` (the paper's model)
    the operator recursion on RKHS coefficients,
    ``b_0 = k_X(x)``, ``c_t = k_A(a_t) ∘ b_t``, ``x_{t+1} = C c_t``,
    ``b_{t+1} = P c_t`` (:meth:`InputStateKoopman.rollout`). The paper
    carried the ``m x N`` coefficients as optimisation variables (25 000 for
    ``m = 1000``); here they are eliminated: they are a function of the
    actions, evaluated by ``N`` matrix–vector products.
``formulation="relift"``
    the one-step surrogate applied recursively, ``x_{t+1} = F_hat(x_t, a_t)``
    (:meth:`InputStateKoopman.rollout_relift`).

Solvers
-------
``solver="sqp"`` (default): sequential quadratic programming on the
condensed problem. The recursion is bilinear in ``(k_A(a_t), b_t)``, so its
derivatives are matrix products: one forward pass computes the trajectory
together with the forward sensitivities ``S_t = db_t/du`` (column 0 of each
product with ``P`` is the trajectory, the others the sensitivities, up to
``N n_actions`` columns), which give the exact gradient and the
Gauss–Newton Hessian; ``d k_A/da`` comes from the Wendland profile. The
box-constrained QP in the ``N n_actions`` actions is solved exactly (primal
active set) and an Armijo step is taken on the true objective.

- ``hessian="gauss-newton"`` (default): positive definite by construction.
- ``hessian="exact"``: adds the second-order terms (one adjoint sweep for
  ``mu_t = dJ/dc_t``); quadratic convergence near a solution, but the lifted
  objective is not convex away from it, so it is meant for converged solves
  from good starts (indefinite Hessians are floored at the curvature of the
  action penalty).

Lifted default: a *real-time iteration* (``max_iter=1``): one Gauss–Newton QP
per sampling instant, from the previous plan shifted by one step, and
``cold_max_iter=3`` iterations after a reset. Because the gradient is exact,
the fixed points of the iteration are the KKT points of the NLP; with
``max_iter`` large and ``tol`` small it is a converged solver (it matches
IPOPT to ``1e-9`` in the tests). Relift problems cost ``O(N m)`` per pass and
are iterated to convergence by default.

``solver="ipopt"``: the straightforward reference: single shooting in CasADi
(MX, with ``P``, ``C`` and the centres as DM constants inside one lifted
step Function called ``N`` times), exact Hessian by CasADi's AD, IPOPT with
tolerance ``1e-10``, warm-started with the shifted plan and bound multipliers
(``warm_start_init_point``, ``mu_init = 1e-6``, as the NMPC baseline does).

Matrix products with the dense ``m x m`` matrix ``P`` are memory bound for
few columns; on a loaded machine multi-threaded BLAS is many times slower
for them than one thread, so the SQP limits BLAS to ``blas_threads`` threads
(default 1, via ``threadpoolctl`` when it is installed) during each solve.
See ``docs/koopman_mpc.md`` for measured times.
"""
from __future__ import annotations

import time
import warnings

import numpy as np
import scipy.linalg as sla

from kncontrol._blas import blas_threads
from kncontrol._validation import NotFittedError, SolverError, check_bool, check_positive
from kncontrol.control.mpc_base import MPCController, SolveOutcome, validate_options

__all__ = ["KoopmanMPC", "box_qp"]

_FORMULATIONS = ("lifted", "relift")
_SOLVERS = ("sqp", "ipopt")
_HESSIANS = ("gauss-newton", "exact")
_GUESSES = ("lqr", "zero")
_ALLOWED = {"sqp": ("line_search",), "ipopt": ("ipopt_options", "hessian_approximation")}


# ------------------------------------------------------------------ box QP
def box_qp(H: np.ndarray, g: np.ndarray, lo: np.ndarray, hi: np.ndarray, x0=None,
           max_iter: int | None = None) -> tuple[np.ndarray, int]:
    """Exact solution of ``min g'x + x'Hx / 2`` s.t. ``lo <= x <= hi`` (``H`` positive definite).

    A primal active-set method: returns ``(x, iterations)``. Finite
    termination; for the small dense QPs of a condensed MPC (tens of
    variables) it is exact to rounding and faster than a general QP solver.

    Examples
    --------
    >>> H = np.array([[2.0, 0.5], [0.5, 1.0]]); g = np.array([-4.0, 1.0])
    >>> x, _ = box_qp(H, g, np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
    >>> x.round(6).tolist()    # x_0 at its upper bound, x_1 = -(1 + 0.5) / 1
    [1.0, -1.0]
    """
    n = g.size
    x = np.zeros(n) if x0 is None else np.clip(np.asarray(x0, float), lo, hi)
    x = np.clip(x, lo, hi)
    grad = g + H @ x
    W = np.zeros(n, dtype=int)                      # 0 free, -1 at lo, +1 at hi
    W[(x <= lo) & (grad > 0)] = -1
    W[(x >= hi) & (grad < 0)] = 1
    scale = 1.0 + float(np.abs(g).max(initial=0.0)) + float(np.abs(H).max(initial=0.0))
    limit = max_iter if max_iter is not None else 10 * n + 20
    for it in range(1, limit + 1):
        F = W == 0
        target = x.copy()
        if F.any():
            Fi = np.flatnonzero(F)
            rhs = -(g[Fi] + H[np.ix_(Fi, np.flatnonzero(~F))] @ x[~F])
            target[Fi] = sla.solve(H[np.ix_(Fi, Fi)], rhs, assume_a="pos", check_finite=False)
        p = target - x
        if np.abs(p).max(initial=0.0) <= 1e-15 * (1.0 + np.abs(x).max(initial=0.0)):
            grad = g + H @ x
            viol = np.where(W == -1, -grad, np.where(W == 1, grad, 0.0))
            i = int(np.argmax(viol))
            if viol[i] <= 1e-13 * scale:
                return x, it
            W[i] = 0
            continue
        alpha, block, side = 1.0, -1, 0
        for i in np.flatnonzero(F & (p < 0)):
            a = (lo[i] - x[i]) / p[i]
            if a < alpha:
                alpha, block, side = a, i, -1
        for i in np.flatnonzero(F & (p > 0)):
            a = (hi[i] - x[i]) / p[i]
            if a < alpha:
                alpha, block, side = a, i, 1
        x = x + max(alpha, 0.0) * p
        if block >= 0:
            W[block] = side
            x[block] = lo[block] if side < 0 else hi[block]
        x = np.clip(x, lo, hi)
    raise SolverError(f"box_qp did not terminate in {limit} iterations")


def _positive_definite(H: np.ndarray, floor: float) -> np.ndarray:
    """``H`` with its eigenvalues below ``floor`` raised to ``floor`` (unchanged if they are not)."""
    H = 0.5 * (H + H.T)
    ev, V = np.linalg.eigh(H)
    if ev[0] >= floor:
        return H
    return (V * np.maximum(ev, floor)) @ V.T


# ------------------------------------------------------------ the two problems
class _Traj:
    """One evaluation of the condensed problem at ``(x0, U)``: objective ``J``, states ``X``.

    Lifted: ``K``, ``dK`` are the action kernel columns and their gradients,
    ``B`` the coefficients ``b_t``, ``mu`` the adjoint. Relift: ``K``, ``dK``
    hold the stage Jacobians ``A_t = dF/dx``, ``B_t = dF/da``. ``jac`` holds
    ``d x_{t+1} / du`` once computed.
    """

    __slots__ = ("x0", "U", "J", "X", "K", "dK", "B", "mu", "jac")

    def __init__(self, **kw):
        self.mu = self.jac = None
        for k, v in kw.items():
            setattr(self, k, v)


class _Condensed:
    """Shared weights of the condensed OCP: ``Wx[t]`` for ``x_t`` (``t = 1..N``), ``Wa[t]`` for ``a_t``."""

    def __init__(self, model, cost, N):
        self.model = model
        self.N, self.nx, self.na = N, model.n_states_, model.n_inputs_
        w = cost.discount ** np.arange(N)
        self.Q0 = w[0] * cost.Q
        self.Wx = [None] + [w[t] * cost.Q for t in range(1, N)] + [cost.Qf]
        self.Wa = [w[t] * cost.R for t in range(N)]
        self.n_var = N * self.na

    def _objective(self, x0, X, U):
        J = float(x0 @ self.Q0 @ x0)
        for t in range(self.N):
            J += float(X[t + 1] @ self.Wx[t + 1] @ X[t + 1] + U[t] @ self.Wa[t] @ U[t])
        return J

    def _condensed_gn(self, Gx):
        """``2 sum_t G_t' W_t G_t + 2 blkdiag(Wa)`` from ``Gx[t] = d x_{t+1} / d u`` ``(N, nx, n_var)``."""
        na = self.na
        H = np.zeros((self.n_var, self.n_var))
        for t in range(self.N):
            H[t * na:(t + 1) * na, t * na:(t + 1) * na] += 2.0 * self.Wa[t]
            G = Gx[t]
            H += 2.0 * G.T @ self.Wx[t + 1] @ G
        return H


class _LiftedOCP(_Condensed):
    """The lifted (operator-recursion) prediction model."""

    hessians = ("exact", "gauss-newton")

    def __init__(self, model, cost, N):
        super().__init__(model, cost, N)
        self.P, self.C = model.P_, model.C_
        self.m = self.P.shape[0]

    def evaluate(self, x0, U):
        mdl, N = self.model, self.N
        K, dK = _action_derivatives(mdl, U)
        B = np.empty((self.m, N))
        X = np.empty((N + 1, self.nx))
        X[0] = x0
        b = mdl.state_kernel_.gram(mdl.X_, x0[None])[:, 0]
        c = np.empty(self.m)
        for t in range(N):
            B[:, t] = b
            np.multiply(K[:, t], b, out=c)
            X[t + 1] = self.C @ c
            if t < N - 1:
                b = self.P @ c
        return _Traj(x0=x0, U=U, J=self._objective(x0, X, U), X=X, K=K, dK=dK, B=B)

    def gradient(self, tr):
        """Adjoint sweep: ``mu_t = dJ/dc_t``, ``g_t = 2 Wa a_t + dK_t' (mu_t ∘ b_t)``."""
        N, na = self.N, self.na
        g = np.empty((N, na))
        mu = np.empty((self.m, N))
        lam = None
        for t in range(N - 1, -1, -1):
            m_t = self.C.T @ (2.0 * self.Wx[t + 1] @ tr.X[t + 1])
            if lam is not None:
                m_t += self.P.T @ lam
            mu[:, t] = m_t
            g[t] = 2.0 * self.Wa[t] @ tr.U[t] + tr.dK[:, t, :].T @ (m_t * tr.B[:, t])
            lam = tr.K[:, t] * m_t
        tr.mu = mu
        return g.ravel()

    def linearize(self, x0, U, kind="gauss-newton"):
        """Trajectory, exact gradient and Hessian (``kind``) from one forward pass with sensitivities.

        Column 0 of each product with ``P`` is ``c_t`` (the forward sweep),
        the others ``dc_t/du = [k_t ∘ S_t | dK_t ∘ b_t]`` with
        ``S_{t+1} = P dc_t/du`` (``S_t = db_t/du``). With ``G_t = C dc_t/du``
        the gradient ``2 Wa a + sum_t G_t' 2 W x_{t+1}`` is exact and the
        Gauss–Newton Hessian is ``2 Wa + sum_t 2 G_t' W G_t``. ``kind="exact"``
        adds the second-order terms, which need the adjoint ``mu_t = dJ/dc_t``
        (one more sweep): ``mu_t' (d2K_t ∘ b_t)`` on the diagonal block of
        ``a_t`` and the cross terms ``(mu_t ∘ dK_t)' S_t``.
        """
        mdl, N, na, m, nx = self.model, self.N, self.na, self.m, self.nx
        second = kind == "exact"
        K, dK = _action_derivatives(mdl, U)
        X = np.empty((N + 1, nx))
        X[0] = x0
        Bm = np.empty((m, N))
        Gx = np.zeros((N, nx, self.n_var))
        # column-major buffers: R = [b_t | S_t], M = [c_t | dc_t/du]; column blocks are contiguous
        M = np.empty((m, 1 + self.n_var), order="F")
        R = np.empty((m, 1 + self.n_var), order="F")
        cross_rows = [] if second else None
        R[:, 0] = mdl.state_kernel_.gram(mdl.X_, x0[None])[:, 0]
        for t in range(N):
            k = t * na
            cols = 1 + k + na
            Bm[:, t] = R[:, 0]
            if second:
                cross_rows.append(R[:, 1:1 + k].copy())
            np.multiply(R[:, :1 + k], K[:, t, None], out=M[:, :1 + k])
            np.multiply(dK[:, t, :], R[:, :1], out=M[:, 1 + k:cols])
            out = self.C @ M[:, :cols]
            X[t + 1] = out[:, 0]
            Gx[t, :, :k + na] = out[:, 1:]
            if t < N - 1:
                np.matmul(self.P, M[:, :cols], out=R[:, :cols])
        tr = _Traj(x0=x0, U=U, J=self._objective(x0, X, U), X=X, K=K, dK=dK, B=Bm)
        tr.jac = Gx
        g = np.concatenate([2.0 * self.Wa[t] @ U[t] for t in range(N)])
        for t in range(N):
            g += Gx[t].T @ (2.0 * self.Wx[t + 1] @ X[t + 1])
        H = self._condensed_gn(Gx)
        if second:
            self.gradient(tr)                                   # the adjoint mu
            _, _, d2K = _action_derivatives(mdl, U, order=2)
            for t in range(N):
                k = t * na
                mb = tr.mu[:, t] * Bm[:, t]
                H[k:k + na, k:k + na] += np.einsum("j,jab->ab", mb, d2K[:, t])
                if k:
                    cross = (tr.mu[:, t, None] * dK[:, t, :]).T @ cross_rows[t]        # (na, k)
                    H[k:k + na, :k] += cross
                    H[:k, k:k + na] += cross.T
        return tr, g, H

    def hessian(self, tr, kind):
        """The Hessian of ``kind`` at the trajectory ``tr`` (recomputes the sensitivities)."""
        return self.linearize(tr.x0, tr.U, kind)[2]


class _ReliftOCP(_Condensed):
    """The re-lifting prediction model ``x_{t+1} = F_hat(x_t, a_t)``."""

    hessians = ("gauss-newton",)

    def evaluate(self, x0, U):
        from kncontrol.learning.input_state import kernel_derivatives

        mdl, N, nx, na = self.model, self.N, self.nx, self.na
        KA, dKA = _action_derivatives(mdl, U)
        X = np.empty((N + 1, nx))
        X[0] = x0
        A_t = np.empty((N, nx, nx))
        B_t = np.empty((N, nx, na))
        C = mdl.C_
        for t in range(N):
            kx, dkx = kernel_derivatives(mdl.state_kernel_, mdl.X_, X[t][None])
            kx, dkx = kx[:, 0], dkx[:, 0, :]
            X[t + 1] = C @ (kx * KA[:, t])
            A_t[t] = C @ (KA[:, t, None] * dkx)
            B_t[t] = C @ (kx[:, None] * dKA[:, t, :])
        tr = _Traj(x0=x0, U=U, J=self._objective(x0, X, U), X=X, K=A_t, dK=B_t, B=None)
        return tr

    def gradient(self, tr):
        N, na = self.N, self.na
        g = np.empty((N, na))
        lam = 2.0 * self.Wx[N] @ tr.X[N]                    # dJ/dx_N
        for t in range(N - 1, -1, -1):
            g[t] = 2.0 * self.Wa[t] @ tr.U[t] + tr.dK[t].T @ lam
            if t > 0:
                lam = 2.0 * self.Wx[t] @ tr.X[t] + tr.K[t].T @ lam
        return g.ravel()

    def linearize(self, x0, U, kind="gauss-newton"):
        tr = self.evaluate(x0, U)
        return tr, self.gradient(tr), self.hessian(tr, kind)

    def hessian(self, tr, kind):
        N, nx, na = self.N, self.nx, self.na
        Gx = np.zeros((N, nx, self.n_var))
        for t in range(N):
            if t:
                Gx[t] = tr.K[t] @ Gx[t - 1]
            Gx[t, :, t * na:(t + 1) * na] += tr.dK[t]
        tr.jac = Gx
        return self._condensed_gn(Gx)


def _action_derivatives(model, U, order=1):
    from kncontrol.learning.input_state import kernel_derivatives

    return kernel_derivatives(model.input_kernel_, model.W_, U, order=order)


# ------------------------------------------------------------------ SQP
class _SQP:
    """SQP on the condensed problem: exact gradient, Gauss–Newton or exact Hessian, exact box QP.

    Each iteration solves ``min g'd + d'Hd/2`` over the action box and takes
    an Armijo step on the true objective; the trial point is evaluated
    together with its derivatives (one pass), so an accepted step costs no
    extra pass. ``check_last=False`` takes the last iteration's QP step as it
    is, without evaluating it (a pure real-time iteration).
    """

    def __init__(self, problem, lo, hi, hessian, max_iter, tol):
        self.problem = problem
        self.lo, self.hi = lo, hi
        self.hessian = hessian
        self.max_iter = max_iter
        self.tol = tol

    def _model(self, x0, u):
        """Trajectory, exact gradient and Hessian at ``u``."""
        return self.problem.linearize(x0, u.reshape(-1, self.problem.na), self.hessian)

    def solve(self, x0, U0, max_iter=None, check_last=True):
        pb = self.problem
        na = pb.na
        max_iter = self.max_iter if max_iter is None else max_iter
        u = np.clip(U0.ravel(), self.lo, self.hi)
        tr, g, H = self._model(x0, u)
        n_f = n_h = 1
        status, ok, it = "iteration limit", True, 0
        # eigenvalue floor: half the curvature of the action penalty alone (the Gauss-Newton
        # Hessian is never below it); it only acts on an indefinite exact Hessian
        floor = min(float(np.linalg.eigvalsh(w)[0]) for w in pb.Wa)
        noise = 1e-13 * (1.0 + abs(tr.J))
        states_valid = True
        for it in range(1, max_iter + 1):
            H = _positive_definite(H, floor)
            d, _ = box_qp(H, g, self.lo - u, self.hi - u)
            step = float(np.abs(d).max(initial=0.0))
            slope = float(g @ d)
            if step <= self.tol or -slope <= noise:
                status = "converged"
                break
            last = it == max_iter
            if last and not check_last:
                u = u + d                      # real-time iteration: the QP step as it is
                states_valid = False
                break
            full = not last
            t = 1.0
            while True:
                cand = np.clip(u + t * d, self.lo, self.hi)
                if full:
                    tr_new, g_new, H_new = self._model(x0, cand)
                    n_h += 1
                else:
                    tr_new = pb.evaluate(x0, cand.reshape(-1, na))
                n_f += 1
                if tr_new.J <= tr.J + 1e-4 * t * slope + noise:
                    break
                t *= 0.5
                full = False                   # after a rejection, evaluate the trials cheaply
                if t < 1e-8:
                    break
            if t < 1e-8:
                # no decrease along a descent direction: the iterate is at the noise floor of the
                # objective (the lifted recursion loses digits to the conditioning of Theta)
                status, ok = "stalled", it > 1
                break
            if not full and not last:
                tr_new, g_new, H_new = self._model(x0, cand)
                n_f += 1
                n_h += 1
            u, tr = cand, tr_new
            if not last:
                g, H = g_new, H_new
        if not (np.isfinite(tr.J) and np.all(np.isfinite(u))):
            ok, status = False, "non-finite iterate"
        return u.reshape(-1, na), (tr if states_valid else None), {
            "x_end": tr.X[-1].copy(),
            "status": status, "success": ok, "iterations": it, "function_evaluations": n_f,
            "hessian_evaluations": n_h, "objective": tr.J if states_valid else float("nan")}


# ------------------------------------------------------------------ IPOPT
class _Ipopt:
    """Single shooting in CasADi with IPOPT (the converged reference)."""

    def __init__(self, mpc, ipopt_options=None, hessian_approximation="exact"):
        import casadi as ca

        mdl, c, N = mpc.model, mpc.cost, mpc.horizon
        nx, na = mdl.n_states_, mdl.n_inputs_
        if ipopt_options is not None and not isinstance(ipopt_options, dict):
            raise TypeError(f"ipopt_options must be a dict; got {type(ipopt_options).__name__}")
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
        opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False, "ipopt.tol": float(mpc.tol),
                "ipopt.hessian_approximation": hessian_approximation}
        if mpc.max_iter is not None:
            opts["ipopt.max_iter"] = int(mpc.max_iter)
        for k, v in (ipopt_options or {}).items():
            opts[k if k.startswith("ipopt.") or k in ("print_time",) else f"ipopt.{k}"] = v
        warm = dict(opts)
        for k, v in {"ipopt.warm_start_init_point": "yes", "ipopt.warm_start_bound_push": 1e-9,
                     "ipopt.warm_start_mult_bound_push": 1e-9, "ipopt.mu_init": 1e-6}.items():
            warm.setdefault(k, v)
        nlp = {"x": ca.vec(U), "p": x0, "f": J}
        try:
            self.cold = ca.nlpsol("koopman_mpc_cold", "ipopt", nlp, opts)
            self.warm = ca.nlpsol("koopman_mpc_warm", "ipopt", nlp, warm)
        except RuntimeError as exc:
            raise ValueError(f"invalid IPOPT options {sorted(ipopt_options or {})}: {exc}") from exc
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
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            r = S(**kw)
        st = S.stats()
        u = np.asarray(r["x"]).ravel()
        if st.get("success", False):
            self._lam = np.asarray(r["lam_x"]).ravel()
        X = np.asarray(self.states(u, x)).T
        return u.reshape(-1, self.mpc.n_actions), X, float(r["f"]), st


# ------------------------------------------------------------------ controller
class KoopmanMPC(MPCController):
    """MPC on a learned :class:`~kncontrol.InputStateKoopman` model; ``mpc(x) -> a``.

    Parameters
    ----------
    model : InputStateKoopman (fitted)
    cost : QuadraticCost
        Stage ``Q``, ``R`` (positive definite), terminal ``Qf``, discount.
    horizon : int, optional
        Overrides ``cost.horizon``.
    formulation : {"lifted", "relift"}, default "lifted"
        The prediction model (see the module docstring).
    solver : {"sqp", "ipopt"}, default "sqp"
    hessian : {"gauss-newton", "exact"}, default "gauss-newton"
        SQP Hessian model (``"exact"``: lifted formulation only).
    max_iter : int, optional
        SQP iterations per warm-started step: default 1 for ``"lifted"`` (a
        real-time iteration: one Gauss–Newton QP per sampling instant, from
        the shifted previous plan) and 50 for ``"relift"``. IPOPT: its
        iteration limit.
    cold_max_iter : int, optional
        SQP iterations on a cold start (first call after :meth:`reset`, or
        ``warm_start=False``); default 3 (lifted) or 50 (relift).
    tol : float, optional
        SQP: stop when the QP step ``max |d|`` is below ``tol`` (default
        ``1e-6``); IPOPT: its ``tol`` (default ``1e-10``).
    warm_start : bool, default True
        Start from the previous plan shifted by one step, padded with the
        learned model's LQR loop (:meth:`MPCController.shifted_guess`).
    initial_guess : {"lqr", "zero"}, default "lqr"
        Cold-start actions: the LQR loop of the learned surrogate's
        linearisation at the origin, or zeros.
    plant : Plant, optional
        Only its action box and ``dt`` are used; the prediction model is the
        learned one. Default box: the action box of the training data
        (``model.a_bounds_``).
    a_bounds : (n_actions, 2), optional
        The action box; overrides ``plant``.
    blas_threads : int or None, default 1
        BLAS threads during an SQP solve (``None`` leaves them alone).
    fallback : {"shift", "lqr", "zero"}, default "shift"
        See :class:`MPCController`; the LQR fallback uses the learned
        surrogate's linearisation, not the plant's.
    name : str, optional
    **options
        SQP: ``line_search``: ``"auto"`` (default) checks every step with an
        Armijo line search except the last step of a warm-started solve, which
        is taken as the QP gives it (the real-time iteration: with
        ``max_iter=1`` one pass over the recursion per sampling instant);
        ``True`` checks every step (one more forward sweep per solve), ``False``
        none of the last steps. IPOPT: ``ipopt_options``,
        ``hessian_approximation`` (``"exact"``, the default, or
        ``"limited-memory"``).

    Attributes
    ----------
    stats, failures, summary(), reset() : see :class:`MPCController`; SQP
        records also hold ``function_evaluations`` and ``hessian_evaluations``.

    Examples
    --------
    >>> from kncontrol import InputStateKoopman, QuadraticCost, sample_open_loop
    >>> from models import cstr
    >>> model = InputStateKoopman(scales="sparsity", regularization=1e-8).fit(
    ...     sample_open_loop(cstr.plant(), 200, method="sobol", seed=0))
    >>> mpc = KoopmanMPC(model, QuadraticCost.create(2, 1, Q=1, R=1, Qf=3), horizon=10)
    >>> a = mpc([0.2, -0.2])
    >>> a.shape, mpc.failures
    ((1,), 0)
    """

    def __init__(self, model, cost, horizon=None, formulation: str = "lifted", *, solver: str = "sqp",
                 hessian: str | None = None, max_iter: int | None = None, cold_max_iter: int | None = None,
                 tol: float | None = None, warm_start: bool = True, initial_guess: str = "lqr", plant=None,
                 a_bounds=None, blas_threads: int | None = 1, fallback: str = "shift", name: str | None = None,
                 **options):
        from kncontrol.learning.input_state import InputStateKoopman
        from kncontrol.systems.plant import Plant
        from kncontrol._validation import as_box

        if not isinstance(model, InputStateKoopman):
            raise TypeError(f"model must be an InputStateKoopman; got {type(model).__name__}")
        if not hasattr(model, "Theta_"):
            raise NotFittedError("the InputStateKoopman model is not fitted yet; call fit(snapshots) first")
        if formulation not in _FORMULATIONS:
            raise ValueError(f"formulation must be one of {_FORMULATIONS}; got {formulation!r}")
        if solver not in _SOLVERS:
            raise ValueError(f"solver must be one of {_SOLVERS}; got {solver!r}")
        validate_options(options, f"KoopmanMPC(solver={solver!r})", _ALLOWED[solver])
        if plant is not None and not isinstance(plant, Plant):
            raise TypeError(f"plant must be a kncontrol.Plant or None; got {type(plant).__name__}")
        if plant is not None and (plant.n_states, plant.n_actions) != (model.n_states_, model.n_inputs_):
            raise ValueError(f"plant {plant.name!r} has {plant.n_states} states and {plant.n_actions} actions; "
                             f"the model has {model.n_states_} and {model.n_inputs_}")
        na = model.n_inputs_
        if a_bounds is not None:
            box = as_box(a_bounds, "a_bounds", na)
        else:
            box = plant.a_bounds if plant is not None else model.a_bounds_
        x_box = plant.x_bounds if plant is not None else model.x_bounds_
        surrogate = Plant(model.to_casadi("koopman_surrogate"), dt=plant.dt if plant is not None else 1.0,
                          x_bounds=x_box, a_bounds=box, name="koopman-surrogate",
                          on_out_of_bounds="ignore", source="InputStateKoopman one-step surrogate")
        default_name = f"koopman-mpc-{formulation}" + ("-ipopt" if solver == "ipopt" else "")
        super().__init__(surrogate, cost, horizon, fallback=fallback, name=name or default_name)
        self.model, self.formulation, self.solver = model, formulation, solver
        self.a_bounds = np.asarray(box, float)
        if initial_guess not in _GUESSES:
            raise ValueError(f"initial_guess must be one of {_GUESSES}; got {initial_guess!r}")
        self.initial_guess, self.warm_start = initial_guess, check_bool(warm_start, "warm_start")
        if tol is None:
            tol = 1e-6 if solver == "sqp" else 1e-10
        tol = check_positive(tol, "tol")
        for nm, v in (("max_iter", max_iter), ("cold_max_iter", cold_max_iter)):
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1):
                raise ValueError(f"{nm} must be an integer >= 1 or None; got {v!r}")
        if blas_threads is not None and (isinstance(blas_threads, bool) or
                                         not isinstance(blas_threads, (int, np.integer)) or blas_threads < 1):
            raise ValueError(f"blas_threads must be a positive integer or None; got {blas_threads!r}")
        self.tol, self.blas_threads = tol, blas_threads
        self._x_end = None
        N = self.horizon
        if solver == "sqp":
            problem = (_LiftedOCP if formulation == "lifted" else _ReliftOCP)(model, self.cost, N)
            hessian = "gauss-newton" if hessian is None else hessian
            if hessian not in _HESSIANS:
                raise ValueError(f"hessian must be one of {_HESSIANS}; got {hessian!r}")
            if hessian not in problem.hessians:
                raise ValueError(f"hessian={hessian!r} is not available for formulation={formulation!r}; "
                                 f"use one of {problem.hessians}")
            lifted = formulation == "lifted"
            self.max_iter = max_iter if max_iter is not None else (1 if lifted else 50)
            cold = cold_max_iter if cold_max_iter is not None else (3 if lifted else 50)
            self.cold_max_iter = max(self.max_iter, cold)
            self.hessian = hessian
            ls = options.get("line_search", "auto")
            if ls not in (True, False, "auto"):
                raise ValueError(f"line_search must be True, False or 'auto'; got {ls!r}")
            self.line_search = ls
            self._impl = _SQP(problem, np.tile(self.a_bounds[:, 0], N), np.tile(self.a_bounds[:, 1], N),
                              hessian, self.max_iter, tol)
        else:
            if hessian is not None or cold_max_iter is not None:
                raise ValueError("hessian= and cold_max_iter= are SQP options; for IPOPT use "
                                 "hessian_approximation= and max_iter=")
            self.max_iter, self.cold_max_iter, self.hessian = max_iter, max_iter, None
            self._impl = _Ipopt(self, **options)

    # ---------------------------------------------------- learned-model LQR
    @property
    def lqr_gain(self) -> np.ndarray:
        r"""Discrete LQR gain ``K`` (``a = -K x``) of the learned surrogate linearised at the origin.

        A linear–radial state kernel has :math:`\kappa(0, \cdot) = 0`, so the surrogate's ``B`` at
        the origin is exactly zero: where its ``A`` is unstable too, the Riccati equation has no
        stabilising solution. The gain (used only to pad warm starts) is then zero, and
        :attr:`lqr_note` says why.
        """
        if self._K is None:
            from kncontrol.learning.input_state import kernel_derivatives

            mdl = self.model
            z, za = np.zeros((1, self.n_states)), np.zeros((1, self.n_actions))
            kx, dkx = kernel_derivatives(mdl.state_kernel_, mdl.X_, z)
            ka, dka = kernel_derivatives(mdl.input_kernel_, mdl.W_, za)
            A = mdl.C_ @ (ka[:, 0, None] * dkx[:, 0, :])
            B = mdl.C_ @ (kx[:, 0, None] * dka[:, 0, :])
            Q, R = self.cost.Q, self.cost.R
            self.lqr_note = None
            if not np.any(B):
                # no action reaches the state at the origin: the optimal gain is zero
                self._K = np.zeros((self.n_actions, self.n_states))
                self.lqr_note = "the surrogate's B is zero at the origin; LQR gain set to zero"
            else:
                try:
                    S = sla.solve_discrete_are(A, B, Q, R)
                    K = np.linalg.solve(R + B.T @ S @ B, B.T @ S @ A)
                except (np.linalg.LinAlgError, ValueError) as exc:
                    K = np.zeros((self.n_actions, self.n_states))
                    self.lqr_note = f"no stabilising Riccati solution for the surrogate's linearisation ({exc}); " \
                                    "LQR gain set to zero"
                self._K = K if np.all(np.isfinite(K)) else np.zeros((self.n_actions, self.n_states))
        return self._K

    def model_step(self, x: np.ndarray, a: np.ndarray) -> np.ndarray:
        """One step of the learned one-step surrogate ``F_hat(x, a)`` (used to pad warm starts)."""
        with np.errstate(all="ignore"):
            feat = self.model._features(np.asarray(x, float)[None], np.asarray(a, float).reshape(1, -1))
            return feat[0] @ self.model.C_.T

    # ------------------------------------------------------------- solving
    def _guess(self, x):
        """``(actions, shift)``: the last plan shifted by ``shift >= 1`` steps and padded with the
        learned model's LQR loop from the plan's predicted final state (as
        :meth:`MPCController.shifted_guess`, without re-simulating the plan), or the cold
        guess (``shift = 0``)."""
        if self.warm_start and self.has_plan() and self._x_end is not None:
            s = self._plan_age + 1
            _, pad = self.lqr_rollout(self._x_end, s)
            return np.vstack([self._plan_actions[s:], pad]), s
        return self.cold_guess(x, self.initial_guess)[1], 0

    def _reset_solver(self) -> None:
        self._x_end = None
        if self.solver == "ipopt":
            self._impl.reset()

    def _solve(self, x: np.ndarray) -> SolveOutcome:
        U0, shift = self._guess(x)
        cold = shift == 0
        t0 = time.perf_counter()
        if self.solver == "ipopt":
            U, X, J, st = self._impl.solve(x, U0, shift)
            self._x_end = X[-1].copy()
            return SolveOutcome(actions=U, states=X, success=bool(st.get("success", False)),
                                status=str(st.get("return_status", "")), iterations=int(st.get("iter_count", 0)),
                                objective=J, solver_time_s=time.perf_counter() - t0)
        with blas_threads(self.blas_threads):
            check = self.line_search is True or (self.line_search == "auto" and cold)
            U, tr, info = self._impl.solve(x, U0, max_iter=self.cold_max_iter if cold else None, check_last=check)
        if info["success"]:
            # predicted final state of the plan (of the last evaluated iterate when the last
            # real-time step was not evaluated): where the next warm start is padded from
            self._x_end = info["x_end"]
        return SolveOutcome(actions=U, states=None if tr is None else tr.X, success=info["success"],
                            status=info["status"], iterations=info["iterations"], objective=info["objective"],
                            solver_time_s=time.perf_counter() - t0,
                            extra={"function_evaluations": info["function_evaluations"],
                                   "hessian_evaluations": info["hessian_evaluations"]})

    def predict(self, x, actions) -> np.ndarray:
        """States ``(steps + 1, n_states)`` this controller's formulation predicts for a plan from ``x``."""
        if self.formulation == "lifted":
            return self.model.rollout(x, actions)[0]
        return self.model.rollout_relift(x, actions)[0]
