"""The condensed Koopman MPC problem: predicted states, exact gradient and Hessians in the actions.

The horizon's actions ``u = (a_0, .., a_{N-1})`` are the only decision
variables (single shooting); the predicted states come from one of two
formulations of the learned :class:`~kncontrol.InputStateKoopman`:

- :class:`LiftedOCP`, the operator recursion on RKHS coefficients
  ``b_0 = k_X(x)``, ``c_t = k_A(a_t) ∘ b_t``, ``x_{t+1} = C c_t``,
  ``b_{t+1} = P c_t``;
- :class:`ReliftOCP`, the one-step surrogate applied recursively,
  ``x_{t+1} = F_hat(x_t, a_t)``.

Each offers ``evaluate`` (trajectory and objective), ``gradient`` (one
adjoint sweep) and ``linearize`` (trajectory, exact gradient and a
Gauss–Newton or exact Hessian from forward sensitivities), used by
:class:`~kncontrol.control.koopman_sqp.CondensedSQP`.
"""
from __future__ import annotations

import numpy as np

from kncontrol.learning.input_state import kernel_derivatives

__all__ = ["CondensedOCP", "LiftedOCP", "ReliftOCP", "Trajectory", "action_derivatives"]


class Trajectory:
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


class CondensedOCP:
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


class LiftedOCP(CondensedOCP):
    """The lifted (operator-recursion) prediction model."""

    hessians = ("exact", "gauss-newton")

    def __init__(self, model, cost, N):
        super().__init__(model, cost, N)
        self.P, self.C = model.P_, model.C_
        self.m = self.P.shape[0]
        self._scratch = None

    def _buffers(self):
        """The forward pass's scratch ``(M, R)``, column-major ``(m, 1 + n_var)``, made once.

        They never leave :meth:`linearize` (everything returned is a fresh array), so every
        call reuses them instead of allocating (and page-faulting) two ``m x (1 + n_var)`` arrays.
        """
        if self._scratch is None:
            shape = (self.m, 1 + self.n_var)
            self._scratch = (np.empty(shape, order="F"), np.empty(shape, order="F"))
        return self._scratch

    def evaluate(self, x0, U):
        mdl, N = self.model, self.N
        K, dK = action_derivatives(mdl, U)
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
        return Trajectory(x0=x0, U=U, J=self._objective(x0, X, U), X=X, K=K, dK=dK, B=B)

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
        K, dK = action_derivatives(mdl, U)
        # stage t's kernel column and gradients as contiguous rows (the same numbers as K[:, t],
        # dK[:, t, :]; the products below are elementwise, so their layout does not change them)
        KT = np.ascontiguousarray(K.T)
        dKT = np.ascontiguousarray(dK.transpose(1, 0, 2))
        X = np.empty((N + 1, nx))
        X[0] = x0
        BT = np.empty((N, m))                 # b_t as rows; tr.B is its (m, N) view
        Gx = np.zeros((N, nx, self.n_var))
        # column-major buffers: R = [b_t | S_t], M = [c_t | dc_t/du]; column blocks are contiguous
        M, R = self._buffers()
        P, C = self.P, self.C
        cross_rows = [] if second else None
        R[:, 0] = mdl.state_kernel_.gram(mdl.X_, x0[None])[:, 0]
        for t in range(N):
            k = t * na
            cols = 1 + k + na
            BT[t] = R[:, 0]
            if second:
                cross_rows.append(R[:, 1:1 + k].copy())
            np.multiply(R[:, :1 + k], KT[t, :, None], out=M[:, :1 + k])
            np.multiply(dKT[t], R[:, :1], out=M[:, 1 + k:cols])
            out = C @ M[:, :cols]
            X[t + 1] = out[:, 0]
            Gx[t, :, :k + na] = out[:, 1:]
            if t < N - 1:
                # the same product, with the same operands and column count, as ever: the rounding of
                # each column depends on how many columns the BLAS call has (its kernel's remainders)
                np.matmul(P, M[:, :cols], out=R[:, :cols])
        Bm = BT.T
        tr = Trajectory(x0=x0, U=U, J=self._objective(x0, X, U), X=X, K=K, dK=dK, B=Bm)
        tr.jac = Gx
        g = np.concatenate([2.0 * self.Wa[t] @ U[t] for t in range(N)])
        for t in range(N):
            g += Gx[t].T @ (2.0 * self.Wx[t + 1] @ X[t + 1])
        H = self._condensed_gn(Gx)
        if second:
            self.gradient(tr)                                   # the adjoint mu
            _, _, d2K = action_derivatives(mdl, U, order=2)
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


class ReliftOCP(CondensedOCP):
    """The re-lifting prediction model ``x_{t+1} = F_hat(x_t, a_t)``."""

    hessians = ("gauss-newton",)

    def evaluate(self, x0, U):
        mdl, N, nx, na = self.model, self.N, self.nx, self.na
        KA, dKA = action_derivatives(mdl, U)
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
        tr = Trajectory(x0=x0, U=U, J=self._objective(x0, X, U), X=X, K=A_t, dK=B_t, B=None)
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


def action_derivatives(model, U, order=1):
    """Action-kernel columns ``k_A(a_t)`` and their derivatives at the rows of ``U`` (see ``kernel_derivatives``)."""
    return kernel_derivatives(model.input_kernel_, model.W_, U, order=order)
