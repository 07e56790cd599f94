"""The SQP of the Koopman MPC: exact box QP, Armijo steps, real-time iterations.

:func:`box_qp` solves the dense box-constrained QP of each iteration
exactly (primal active set); :class:`CondensedSQP` iterates it on a
condensed problem of :mod:`kncontrol.control.koopman_ocp`.
"""
from __future__ import annotations

import numpy as np
import scipy.linalg as sla

from kncontrol.exceptions import SolverError

__all__ = ["CondensedSQP", "box_qp", "positive_definite"]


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


def positive_definite(H: np.ndarray, floor: float) -> np.ndarray:
    """``H`` with its eigenvalues below ``floor`` raised to ``floor`` (unchanged if they are not)."""
    H = 0.5 * (H + H.T)
    ev, V = np.linalg.eigh(H)
    if ev[0] >= floor:
        return H
    return (V * np.maximum(ev, floor)) @ V.T


class CondensedSQP:
    """SQP on the condensed problem: exact gradient, Gauss–Newton or exact Hessian, exact box QP.

    Each iteration solves ``min g'd + d'Hd/2`` over the action box and takes
    an Armijo step on the true objective; the trial point is evaluated
    together with its derivatives (one pass), so an accepted step costs no
    extra pass. ``check_last=False`` takes the last iteration's QP step as it
    is, without evaluating it (a pure real-time iteration).
    """

    def __init__(self, problem, lo, hi, hessian, max_iter, tol, qp=None):
        self.problem = problem
        self.qp = box_qp if qp is None else qp          # qp(H, g, lo, hi) -> (d, iterations)
        self.lo, self.hi = lo, hi
        self.hessian = hessian
        self.max_iter = max_iter
        self.tol = tol
        # eigenvalue floor: half the curvature of the action penalty alone (the Gauss-Newton
        # Hessian is never below it); it only acts on an indefinite exact Hessian. The weights
        # are fixed, so it is computed once, not per solve.
        self.floor = min(float(np.linalg.eigvalsh(w)[0]) for w in problem.Wa)

    def reset(self):
        """Nothing to forget: every solve starts from the guess it is given."""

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
        floor = self.floor
        noise = 1e-13 * (1.0 + abs(tr.J))
        states_valid = True
        for it in range(1, max_iter + 1):
            H = positive_definite(H, floor)
            d, _ = self.qp(H, g, self.lo - u, self.hi - u)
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
