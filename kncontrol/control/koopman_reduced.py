r"""A reduced propagator for the lifted Koopman MPC: empirical balanced truncation of the coefficient recursion.

The lifted recursion of :class:`~kncontrol.InputStateKoopman` is a bilinear system in the
``m`` RKHS coefficients,

.. math:: b_{t+1} = P\,(k_A(a_t) \circ b_t), \qquad x_{t+1} = C\,(k_A(a_t) \circ b_t),
   \qquad b_0 = k_X(x),

and every step of the full model multiplies the dense ``m x m`` propagator ``P``, which takes most
of a solve's time (docs/performance.md, "Koopman MPC"). Its coefficients after the first step lie in the range of ``P``,
and only the part of them that the predicted states can see matters. Balanced truncation keeps
exactly the directions that are both reached and seen:

- *reached*: the empirical reachability Gramian :math:`W_c = \frac1n \sum b_t b_t^\top` over the
  coefficients ``b_1..b_{N-1}`` of ``n`` sampled predictions (initial states uniform in the
  model's state box, actions uniform in its action box, seeded);
- *seen*: the empirical observability Gramian :math:`W_o = \frac1n \sum \mu_t \mu_t^\top` of
  the adjoint coefficients of the same predictions, probed with random outputs:
  :math:`\mu_t = k_A(a_t) \circ (C^\top L_{t+1} \xi_{t+1} + P^\top \mu_{t+1})` with
  :math:`L_t L_t^\top` the stage weight of ``x_t`` and independent standard normal
  :math:`\xi_t`, so that :math:`E[\mu_t \mu_t^\top]` is the sum over the horizon of
  :math:`\Phi^\top C^\top Q C \Phi` along the sampled actions (the cross terms vanish).

Balanced POD (Rowley 2005; Lall, Marsden and Glavaški 2002 for the empirical Gramians) gives the
balancing transformation from the snapshot matrices ``Xs`` (reached) and ``Ys`` (seen) alone:
:math:`Y_s^\top X_s = U \Sigma V^\top`, whose singular values are the Hankel singular values,
:math:`V_r = X_s V_{:r} \Sigma_r^{-1/2}` and :math:`W_r = Y_s U_{:r} \Sigma_r^{-1/2}`
(:math:`W_r^\top V_r = I`). The reduced recursion is

.. math:: z_1 = W_r^\top P (k_A(a_0) \circ b_0), \qquad z_{t+1} = (W_r^\top P)\,(k_A(a_t) \circ V_r z_t),
   \qquad x_{t+1} = C\,(k_A(a_t) \circ V_r z_t),

``2 r m`` flops per column instead of ``m^2``; the first step is exact. **Order rule**: the
smallest ``r`` whose neglected Hankel singular values sum to at most ``tol`` times their total
(for a linear time-invariant system, twice that tail bounds the H-infinity error of the
truncation). ``tol`` is one relative budget for every plant, not a per-plant constant.

:class:`ReducedLiftedOCP` is the condensed problem on the reduced recursion (the same
interface as :class:`~kncontrol.control.koopman_ocp.LiftedOCP`: trajectory, exact gradient of
the reduced model, Gauss–Newton Hessian), and :class:`OsqpBoxQP` the condensed box QP solved by
OSQP, set up once and warm-started.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kncontrol._results import Result
from kncontrol.control.koopman_ocp import CondensedOCP, Trajectory, action_derivatives

__all__ = ["BalancedReduction", "balanced_reduction", "ReducedLiftedOCP", "OsqpBoxQP", "DEFAULT_HANKEL_TOL"]

DEFAULT_HANKEL_TOL = 1e-5
DEFAULT_SNAPSHOT_ORBITS = 32


@dataclass(frozen=True)
class BalancedReduction(Result):
    """The balancing bases of an empirical balanced truncation and its Hankel singular values.

    Attributes
    ----------
    V, W : ndarray, shape ``(m, r)``
        ``b ≈ V z`` and ``z = W' b`` (``W' V = I``).
    WP : ndarray, shape ``(r, m)``
        ``W' P``, the reduced propagator's rows.
    hankel_singular_values : ndarray
        All of them (the kept ones first), from the snapshots' ``Y' X``.
    order : int
        ``r``, by the rule of the module docstring.
    tol : float
        The relative budget of the neglected Hankel singular values.
    neglected : float
        Their sum relative to the total (``<= tol``).
    """

    V: np.ndarray
    W: np.ndarray
    WP: np.ndarray
    hankel_singular_values: np.ndarray
    order: int
    tol: float
    neglected: float

    # to_dict(): the order, the budget and the Hankel singular values up to the first one dropped
    _dict_fields = ("order", "full_order", "tol", ("neglected_hankel_share", "neglected"),
                    ("hankel_singular_values", "kept_hankel_singular_values"))

    @property
    def full_order(self) -> int:
        """The lifted state's dimension before truncation."""
        return int(self.V.shape[0])

    @property
    def kept_hankel_singular_values(self) -> np.ndarray:
        """``hankel_singular_values[: order + 1]``: the kept ones and the first one dropped."""
        return np.asarray(self.hankel_singular_values[: self.order + 1], dtype=float)

    def summary(self) -> str:
        return (f"balanced truncation: order {self.order} of {self.V.shape[0]}; neglected Hankel singular values "
                f"{self.neglected:.1e} of their sum (budget {self.tol:.0e})")


def hankel_order(sigma: np.ndarray, tol: float) -> tuple[int, float]:
    """The smallest ``r`` with ``sum(sigma[r:]) <= tol * sum(sigma)``, and that share.

    >>> hankel_order(np.array([1.0, 0.1, 0.01, 0.001]), 0.01)
    (2, 0.0099...)
    """
    sigma = np.asarray(sigma, float)
    total = float(sigma.sum())
    if total <= 0.0:
        return 1, 0.0
    tail = np.concatenate([np.cumsum(sigma[::-1])[::-1], [0.0]]) / total     # tail[r] = sum(sigma[r:]) / total
    r = int(np.flatnonzero(tail <= tol)[0])
    return max(r, 1), float(tail[max(r, 1)])


def _sample_plans(model, N: int, n: int, seed: int):
    rng = np.random.default_rng(seed)
    xb, ab = np.asarray(model.x_bounds_, float), np.asarray(model.a_bounds_, float)
    X0 = rng.uniform(xb[:, 0], xb[:, 1], (n, xb.shape[0]))
    A = rng.uniform(ab[:, 0], ab[:, 1], (N, n, ab.shape[0]))
    return X0, A, rng


def balanced_reduction(model, cost, N: int, *, tol: float = DEFAULT_HANKEL_TOL,
                       n_orbits: int = DEFAULT_SNAPSHOT_ORBITS, seed: int = 0) -> BalancedReduction:
    """Empirical balanced truncation of ``model``'s lifted recursion over ``N`` steps (module docstring).

    ``n_orbits`` sampled predictions (seeded by ``seed``) give ``n_orbits (N - 1)`` reached and as
    many seen snapshots; costs ``4 (N - 1) n_orbits m^2`` flops and one SVD of that size, once.
    """
    if not (isinstance(tol, (float, int)) and 0.0 < float(tol) < 1.0):
        raise ValueError(f"hankel_tol must be a number in (0, 1); got {tol!r}")
    if isinstance(n_orbits, bool) or not isinstance(n_orbits, (int, np.integer)) or n_orbits < 1:
        raise ValueError(f"snapshot_orbits must be a positive integer; got {n_orbits!r}")
    P, C = model.P_, model.C_
    nx = C.shape[0]
    X0, A, rng = _sample_plans(model, N, int(n_orbits), seed)
    K = np.stack([model.input_kernel_.gram(model.W_, A[t]) for t in range(N)])      # (N, m, n)
    b = model.state_kernel_.gram(model.X_, X0)
    reached = []
    for t in range(N - 1):
        b = P @ (K[t] * b)
        reached.append(b)                                                          # b_{t+1}
    # weights of x_1..x_N, as in the condensed objective
    w = cost.discount ** np.arange(N)
    Wx = [w[t] * cost.Q for t in range(1, N)] + [cost.Qf]
    seen, mu = [], None
    for t in range(N - 1, 0, -1):                                                  # mu_t for t = N-1 .. 1
        L = _sqrt_psd(Wx[t])                                                        # weight of x_{t+1}
        nu = C.T @ (L @ rng.standard_normal((nx, X0.shape[0])))
        if mu is not None:
            nu += P.T @ mu
        mu = K[t] * nu
        seen.append(mu)
    Xs = np.hstack(reached) / np.sqrt(X0.shape[0])
    Ys = np.hstack(seen) / np.sqrt(X0.shape[0])
    U, s, Vt = np.linalg.svd(Ys.T @ Xs)
    r, neglected = hankel_order(s, float(tol))
    r = min(r, int(np.count_nonzero(s > s[0] * 1e-14)))
    root = 1.0 / np.sqrt(s[:r])
    V = Xs @ (Vt[:r].T * root)
    W = Ys @ (U[:, :r] * root)
    return BalancedReduction(V=V, W=W, WP=np.ascontiguousarray(W.T @ P), hankel_singular_values=s, order=r,
                             tol=float(tol), neglected=neglected)


def _block_diag(blocks) -> np.ndarray:
    n = sum(b.shape[0] for b in blocks)
    out, i = np.zeros((n, n)), 0
    for b in blocks:
        out[i:i + b.shape[0], i:i + b.shape[0]] = b
        i += b.shape[0]
    return out


def _sqrt_psd(M: np.ndarray) -> np.ndarray:
    ev, Q = np.linalg.eigh(0.5 * (M + M.T))
    return Q * np.sqrt(np.maximum(ev, 0.0))


class ReducedLiftedOCP(CondensedOCP):
    """The condensed problem on the balanced-truncated lifted recursion (same interface as ``LiftedOCP``).

    After the first (exact) step, every product runs in the ``r`` reduced coordinates: the action
    kernel column is expanded in its leading left singular vectors ``u_j`` over the action box,
    :math:`k_A(a) \\approx \\sum_{j<q} h_j(a) u_j` with :math:`h(a) = U_q^\\top k_A(a)` (``q`` by the
    same relative rule on the singular values of ``k_A`` over the box), so that the step matrix is
    :math:`[C; W'P] \\operatorname{diag}(k_A(a)) V \\approx \\sum_j h_j(a) T_j` with the ``q``
    matrices :math:`T_j = [C; W'P] \\operatorname{diag}(u_j) V` made once. A step then costs
    ``q (r + n_x) r`` flops plus ``(r + n_x) r`` per column, independent of ``m``.
    """

    hessians = ("gauss-newton",)

    def __init__(self, model, cost, N, reduction: BalancedReduction, *, seed: int = 0):
        super().__init__(model, cost, N)
        self.reduction = reduction
        CWP = np.vstack([model.C_, reduction.WP])                          # [C; W'P]: (nx + r, m)
        self.CWP = np.ascontiguousarray(CWP)
        self.Ua, self.action_singular_values, self.q = action_basis(model, reduction.tol, seed)
        V = reduction.V
        self.T = np.stack([CWP @ (self.Ua[:, j, None] * V) for j in range(self.q)])   # (q, nx + r, r)
        self._Tflat = self.T.reshape(self.q, -1)
        self._Lx = np.stack([_sqrt_psd(W) for W in self.Wx[1:]])          # Wx[t] = L L'
        self._Ha = 2.0 * _block_diag(self.Wa)

    def _pass(self, x0, U, sens: bool):
        """States ``(steps + 1, nx)`` and, with ``sens``, ``Gx[t] = d x_{t+1} / du``, by the reduced recursion."""
        mdl, na, nx = self.model, self.na, self.nx
        N = U.shape[0]
        K, dK = action_derivatives(mdl, U)                                # (m, N), (m, N, na)
        b0 = mdl.state_kernel_.gram(mdl.X_, x0[None])                     # (m, 1): b_0, exact
        X = np.empty((N + 1, nx))
        X[0] = x0
        rn = self.T.shape[1]
        if sens:
            # per step, the weights of [A_t | dA_t/da] = sum_j [h_j | dh_j/da] T_j: one product for all of them
            hd = np.concatenate([K[:, :, None], dK], axis=2).reshape(K.shape[0], -1)   # (m, N (1 + na))
            coef = (self.Ua.T @ hd).reshape(self.q, N, 1 + na)
            Gx = np.zeros((N, nx, N * na))
            out = self.CWP @ np.hstack([K[:, :1] * b0, dK[:, 0, :] * b0])  # step 0 with the exact kernel columns
            Gx[0, :, :na] = out[:nx, 1:]
        else:
            coef = (self.Ua.T @ K)[:, :, None]
            Gx = None
            out = self.CWP @ (K[:, :1] * b0)
        X[1] = out[:nx, 0]
        Z = out[nx:]                                                      # [z_1 | dz_1/du]
        for t in range(1, N):
            AD = (coef[:, t, :].T @ self._Tflat).reshape(-1, rn, self.T.shape[2])   # (1 + na, nx + r, r)
            if sens:
                k = t * na
                out = np.empty((rn, 1 + k + na))
                np.matmul(AD[0], Z, out=out[:, :1 + k])
                out[:, 1 + k:] = (AD[1:] @ Z[:, 0]).T
                Gx[t, :, :k + na] = out[:nx, 1:]
            else:
                out = AD[0] @ Z
            X[t + 1] = out[:nx, 0]
            Z = out[nx:]
        return X, Gx

    def _condensed_gn(self, Gx):
        """``2 sum_t G_t' W_t G_t + 2 blkdiag(Wa)`` as one product of the stacked ``L_t' G_t``."""
        LG = np.einsum("tji,tjm->tim", self._Lx, Gx).reshape(-1, Gx.shape[2])
        return 2.0 * (LG.T @ LG) + self._Ha

    def evaluate(self, x0, U):
        X, _ = self._pass(x0, U, False)
        return Trajectory(x0=x0, U=U, J=self._objective(x0, X, U), X=X, K=None, dK=None, B=None)

    def linearize(self, x0, U, kind="gauss-newton"):
        """Trajectory, exact gradient of the reduced model and its Gauss–Newton Hessian."""
        X, Gx = self._pass(x0, U, True)
        tr = Trajectory(x0=x0, U=U, J=self._objective(x0, X, U), X=X, K=None, dK=None, B=None)
        tr.jac = Gx
        g = 2.0 * np.einsum("tab,tb->ta", np.asarray(self.Wa), U).ravel()
        g += np.einsum("tim,ti->m", Gx, 2.0 * np.einsum("tij,tj->ti", np.asarray(self.Wx[1:]), X[1:]))
        return tr, g, self._condensed_gn(Gx)

    def hessian(self, tr, kind):
        return self.linearize(tr.x0, tr.U, kind)[2]

    def rollout(self, x0, U) -> np.ndarray:
        """The reduced model's predicted states ``(steps + 1, nx)`` for the actions ``U`` ``(steps, na)``."""
        return self._pass(np.asarray(x0, float).reshape(self.nx), np.asarray(U, float).reshape(-1, self.na), False)[0]


def action_basis(model, tol: float, seed: int = 0, n_samples: int = 256):
    """Leading left singular vectors ``U_q`` of the action kernel columns over the action box, their
    singular values, and ``q`` (the smallest whose neglected singular values are at most ``tol`` of the sum).

    One action: an even grid of ``n_samples + 1`` points; several: ``n_samples`` per action, uniform (seeded).
    """
    ab = np.asarray(model.a_bounds_, float)
    if ab.shape[0] == 1:
        A = np.linspace(ab[0, 0], ab[0, 1], n_samples + 1)[:, None]
    else:
        A = np.random.default_rng(seed).uniform(ab[:, 0], ab[:, 1], (n_samples * ab.shape[0], ab.shape[0]))
    Ka = model.input_kernel_.gram(model.W_, A)
    U, s, _ = np.linalg.svd(Ka, full_matrices=False)
    q, _ = hankel_order(s, tol)
    return np.ascontiguousarray(U[:, :q]), s, q


class OsqpBoxQP:
    """``min g'd + d'Hd/2`` s.t. ``lo <= d <= hi`` by OSQP: dense ``H``, set up once, warm-started, then polished.

    OSQP (ADMM) stops at its residual tolerances ``eps_abs = eps_rel = 1e-6`` (``settings``); its
    answer is then polished as OSQP's own polishing does, without its console message: the bounds
    it holds active (``d`` within ``10 eps`` of a bound) are fixed, the free part solves
    ``H_FF d_F = -(g_F + H_FA d_A)``, and the polished point is kept when it is feasible and every
    active bound's multiplier has the right sign (the KKT conditions, to rounding); else OSQP's
    point is returned. Called as :func:`~kncontrol.control.koopman_sqp.box_qp`:
    ``qp(H, g, lo, hi) -> (d, iterations)``; :attr:`last_status` is OSQP's status and
    :attr:`last_polished` whether the polish was kept.

    Examples
    --------
    >>> H = np.array([[2.0, 0.5], [0.5, 1.0]]); g = np.array([-4.0, 1.0])
    >>> qp = OsqpBoxQP(2)
    >>> d, _ = qp(H, g, np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
    >>> d.tolist(), qp.last_polished    # d_0 at its upper bound, d_1 = -(1 + 0.5) / 1
    ([1.0, -1.0], True)
    """

    DEFAULTS = {"eps_abs": 1e-6, "eps_rel": 1e-6, "polishing": False, "max_iter": 20000, "verbose": False,
                "warm_starting": True}

    def __init__(self, n: int, settings: dict | None = None):
        import osqp
        import scipy.sparse as sp

        self.n = int(n)
        self.settings = {**self.DEFAULTS, **(settings or {})}
        self._triu = np.tril_indices(self.n)        # of H.T: the upper triangle of H in CSC order
        self._osqp = osqp
        self.solver = osqp.OSQP()
        self.solver.setup(sp.triu(np.ones((self.n, self.n)), format="csc"), np.zeros(self.n),
                          sp.identity(self.n, format="csc"), -np.ones(self.n), np.ones(self.n), **self.settings)
        self.last_status, self.last_polished = None, False

    def __call__(self, H, g, lo, hi, x0=None):
        from kncontrol.exceptions import SolverError

        self.solver.update(Px=np.ascontiguousarray(H.T[self._triu]), q=g, l=lo, u=hi)
        if x0 is not None:                  # else OSQP starts from its last solution (warm_starting)
            self.solver.warm_start(x=np.clip(x0, lo, hi))
        res = self.solver.solve(raise_error=False)
        self.last_status = str(res.info.status)
        if res.info.status_val != int(self._osqp.SolverStatus.OSQP_SOLVED) or res.x is None:
            raise SolverError(f"OSQP did not solve the condensed QP: {res.info.status}")
        d = np.clip(np.asarray(res.x, float), lo, hi)
        polished = self._polish(H, g, lo, hi, d)
        self.last_polished = polished is not None
        return (d if polished is None else polished), int(res.info.iter)

    def _polish(self, H, g, lo, hi, d):
        """The KKT point of the active set OSQP's answer suggests, or ``None`` if it is not one."""
        eps = 10.0 * self.settings["eps_abs"] * (1.0 + np.abs(d).max(initial=0.0))
        at_lo, at_hi = d - lo <= eps, hi - d <= eps
        free = ~(at_lo | at_hi)
        x = np.where(at_lo, lo, np.where(at_hi, hi, d))
        if free.any():
            F, A = np.flatnonzero(free), np.flatnonzero(~free)
            try:
                x[F] = np.linalg.solve(H[np.ix_(F, F)], -(g[F] + H[np.ix_(F, A)] @ x[A]))
            except np.linalg.LinAlgError:
                return None
        grad = g + H @ x
        tol = 1e-9 * (1.0 + np.abs(g).max(initial=0.0) + np.abs(H).max(initial=0.0) * (1.0 + np.abs(x).max()))
        if np.any(x < lo - tol) or np.any(x > hi + tol) or np.any(grad[at_lo] < -tol) or np.any(grad[at_hi] > tol):
            return None
        return np.clip(x, lo, hi)
