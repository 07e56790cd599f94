r"""The sparse solver of the estimators (``solver="sparse"``; the method is described in
:mod:`kncontrol.learning.sparse`): radii for ``n_neighbors``, a sparse Gram, a sparse factor or
conjugate gradients, and the prediction and evaluation paths of a sparse model.

Fitted state (:class:`SparseEstimate`): the data ``X``, ``W``, ``Y`` (all ``m``), ``C = (H^{-1} Y)^T``,
``sparse`` (the :class:`~kncontrol.learning.sparse_gram.SparseFit` report), the system ``H`` with its
solves, the supports of the product kernel, of the second kernel and of the state kernel between the
data and their successors (``GXY``, built at the first lifted use when its predicted size is within
``GXY_BUDGET_BYTES``). No ``Theta`` or ``P``.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from kncontrol.exceptions import TrustWarning
from kncontrol.learning import sparse_gram as sg
from kncontrol.learning._common import accumulate_cost
from kncontrol.learning.sparse import RELIFT_ROWS
from kncontrol.learning.solvers.base import Estimate, Problem, Selection

__all__ = ["SparseEstimate", "fit_sparse", "select_sparse"]


@dataclass(eq=False, kw_only=True)
class SparseEstimate(Estimate):
    """The sparse fit (see the module docstring)."""

    name = "sparse"
    forms_propagator = False
    states_cost_std = False
    relift_block = 8192

    sparse: sg.SparseFit
    system: sg.SparseSystem
    support: sg.Support
    second_support: sg.Support
    gxy_support: sg.Support
    gxy_per_row: float

    @property
    def GXY(self):
        """The sparse ``G_XY`` once a lifted recursion has built it (``None`` before, or over budget)."""
        return self.cache.get("GXY")

    # --------------------------------------------------------- one step, relift
    def features(self, X, W) -> sp.csr_matrix:
        """``k_X(x) ∘ k_W(w)`` for paired rows, sparse ``(n, m)``."""
        return self.support.matrix((X, W))

    def coefficients(self, X, W) -> np.ndarray:
        return self.system.solve(self.features(X, W).T).T

    def readout(self, values: np.ndarray) -> np.ndarray:
        """``H^{-1} g(Y)`` through the sparse factor."""
        return self.system.solve(values)

    def relift(self, X0, Wq, steps: int) -> np.ndarray:
        """``x_{t+1} = C (k_X(x_t) ∘ k_W(w))`` for paired rows: ``(n, steps, n_states)``; overflowed rows stay NaN."""
        out = np.empty((X0.shape[0], steps, self.C.shape[0]))
        with np.errstate(over="ignore", invalid="ignore"):
            for s in range(0, X0.shape[0], RELIFT_ROWS):
                x, w = X0[s:s + RELIFT_ROWS], Wq[s:s + RELIFT_ROWS]
                for t in range(steps):
                    bad = ~np.all(np.isfinite(x), axis=1)
                    x = self.features(np.where(bad[:, None], 0.0, x), w) @ self.C.T
                    x[bad] = np.nan
                    out[s:s + RELIFT_ROWS, t] = x
        return out

    def relift_policies(self, X0, V, steps: int) -> np.ndarray:
        """Relift of every (policy, initial state) pair, policy-major: ``(n_p * n_x0, steps, n_states)``."""
        return self.relift(np.tile(X0, (V.shape[0], 1)), np.repeat(V, X0.shape[0], axis=0), steps)

    # --------------------------------------------------------- operator recursion
    def lifted_columns(self, per_group: int) -> int:
        """Columns of one lifted batch (a multiple of ``per_group``, one policy's states); ValueError if none fit."""
        m = self.X.shape[0]
        per_col = 3 * 8 * m
        n = sg.LIFTED_BUDGET_BYTES // per_col
        if n < per_group:
            raise ValueError(f"the lifted recursion of this sparse model needs {per_col * per_group / 2 ** 20:.0f} MB "
                             f"for one policy's {per_group} initial states (m = {m}), over "
                             f"LIFTED_BUDGET_BYTES = {sg.LIFTED_BUDGET_BYTES / 2 ** 20:.0f} MB: evaluate fewer states "
                             "at once, or use formulation='relift'")
        return int(n // per_group) * per_group

    def gxy(self):
        """``GXY``, built at the first lifted use if ``sparse.gxy_nnz_estimate`` is within ``GXY_BUDGET_BYTES``."""
        if self.GXY is None and 12 * self.sparse.gxy_nnz_estimate <= sg.GXY_BUDGET_BYTES:
            self.cache["GXY"] = self.gxy_support.matrix((self.X,))
        return self.GXY

    def gxy_times(self, U: np.ndarray, alpha: np.ndarray) -> np.ndarray:
        """``G_XY[U, :] @ alpha``, from ``GXY`` or in row blocks of the state kernel's sparse rows."""
        if self.gxy() is not None:
            return self.GXY[U] @ alpha
        rows = max(1, int(sg.PAIR_BLOCK / self.gxy_per_row))
        return np.vstack([self.gxy_support.matrix((self.X[U[s:s + rows]],)) @ alpha
                          for s in range(0, U.size, rows)]) if U.size else np.zeros((0, alpha.shape[1]))

    def recursion(self, c, next_rows, T: int, readout=None, extra=None):
        r"""The recursion on sparse ``c^t = k_W^t ∘ (G_XY \alpha^t)`` (rows are columns of the paper's).

        ``c`` is ``(n, m)`` sparse (``c^0 = k_X(x_0) ∘ k_W(w_0)``); ``next_rows(t, out_{t-1})`` gives the
        second kernel's sparse rows at step ``t``; outputs ``c^t @ readout`` (default ``C^T``: states) for
        ``t = 0..T-1`` and, with ``extra(alpha)``, readings of :math:`\alpha^{t+1} = H^{-1} c^t` for
        ``t < T - 1``. Returns ``(out (n, T, q), extra (n, T-1, p) or None)``.
        """
        readout = self.C.T if readout is None else readout
        n = c.shape[0]
        out, ext = np.empty((n, T, readout.shape[1])), None
        for t in range(T):
            out[:, t] = c @ readout
            if t == T - 1:
                break
            alpha = self.system.solve(c.T)                                 # (m, n)
            if extra is not None:
                e = extra(alpha)
                ext = np.empty((n, T - 1, e.shape[1])) if ext is None else ext
                ext[:, t] = e
            K = next_rows(t + 1, out[:, t]).tocoo()
            U = np.unique(K.col)
            B = self.gxy_times(U, alpha)                                   # (|U|, n)
            vals = K.data * B[np.searchsorted(U, K.col), K.row]
            c = sp.csr_matrix((vals, (K.row, K.col)), shape=(n, self.X.shape[0]))
        return out, ext

    def forward(self, X0, v_row, steps: int, readout) -> np.ndarray:
        """The operator recursion for one policy: ``(n_x0, steps, q)``."""
        out = np.empty((X0.shape[0], steps, readout.shape[1]))
        cols = self.lifted_columns(1)
        for s in range(0, X0.shape[0], cols):
            X = X0[s:s + cols]
            V = np.repeat(v_row[None], X.shape[0], axis=0)
            KV = self.second_support.matrix((V,))
            out[s:s + cols] = self.recursion(self.features(X, V), lambda t, o: KV, steps, readout)[0]
        return out

    def rollout_open_loop(self, X0, A, chunk: int) -> np.ndarray:
        """The operator recursion for given action sequences ``A (n, T, n_a)``: states ``(n, T, n_x)``."""
        out = np.empty((X0.shape[0], A.shape[1], self.C.shape[0]))
        cols = self.lifted_columns(1)
        for s in range(0, X0.shape[0], cols):
            a = A[s:s + cols]
            out[s:s + cols] = self.recursion(
                self.features(X0[s:s + cols], a[:, 0]),
                lambda t, o: self.second_support.matrix((a[:, t],)), A.shape[1])[0]
        return out

    def lifted_costs(self, cost, Vb, X0, family, action_cost, closed_loop: bool) -> np.ndarray:
        """Lifted costs of every (policy, state) pair: KN (``closed_loop``, ``w = v``) or input–state (``w = u(x|v)``)."""
        T, n0, nx, na, m = cost.horizon, X0.shape[0], self.C.shape[0], family.n_actions, self.X.shape[0]
        per = self.lifted_columns(n0) // n0
        out = np.empty((Vb.shape[0], n0))
        order = np.lexsort(Vb.T[::-1])                     # neighbouring policies share supports
        for s in range(0, Vb.shape[0], per):
            idx = order[s:s + per]
            Vc, n_p = Vb[idx], idx.size
            Vr, Xr = np.repeat(Vc, n0, axis=0), np.tile(X0, (n_p, 1))
            if closed_loop:
                KV = self.second_support.matrix((Vr,))
                c0, rows = self.features(Xr, Vr), (lambda t, o, KV=KV: KV)
            else:
                c0 = self.features(Xr, family.eval_unchecked(Xr, Vr))
                rows = (lambda t, o, Vr=Vr: self.second_support.matrix((family.eval_unchecked(o, Vr),)))
            extra = None
            if action_cost == "observable" and T > 1:
                UY = family.outer_unchecked(self.Y, Vc)                            # (n_p, m, n_a)
                extra = (lambda a, UY=UY, n_p=n_p: np.einsum("pja,jpn->pna", UY, a.reshape(m, n_p, n0))
                         .reshape(n_p * n0, na))
            with np.errstate(over="ignore", invalid="ignore"):
                Xh, Ah = self.recursion(c0, rows, T, extra=extra)
            Xhat = Xh.reshape(n_p, n0, T, nx).transpose(0, 2, 1, 3)
            Ahat = (np.zeros((n_p, max(T - 1, 0), n0, na)) if Ah is None
                    else Ah.reshape(n_p, n0, T - 1, na).transpose(0, 2, 1, 3))
            out[idx] = accumulate_cost(cost, family, Vc, X0, Xhat, Ahat, action_cost)
        return out

    def spectral_radius(self, v_row) -> float:
        """``rho(P_SS diag k_S)`` with ``P_SS = G_XY[S, :] H^{-1}[:, S]``, by Arnoldi on the solves."""
        from scipy.sparse.linalg import ArpackNoConvergence, LinearOperator, eigs

        kv = self.second_support.matrix((v_row[None],)).toarray()[0]
        S = np.flatnonzero(kv)
        if S.size == 0:
            return 0.0
        GS = self.GXY[S] if self.gxy() is not None else self.gxy_support.matrix((self.X[S],))
        m = self.X.shape[0]

        def matvec(x):
            rhs = np.zeros((m, np.shape(x)[1] if np.ndim(x) == 2 else 1))
            rhs[S] = (kv[S] * np.reshape(x, (S.size, -1)).T).T
            return GS @ self.system.solve(rhs)

        if S.size <= 64:
            return float(np.abs(np.linalg.eigvals(matvec(np.eye(S.size)))).max())
        try:
            lam = eigs(LinearOperator((S.size, S.size), matvec=matvec, dtype=float), k=1, which="LM", tol=1e-8,
                       ncv=min(S.size - 1, 30), maxiter=20 * S.size, v0=np.ones(S.size), return_eigenvectors=False)
        except ArpackNoConvergence as exc:  # pragma: no cover
            lam = exc.eigenvalues
        return float(np.abs(lam).max())


def select_sparse(problem: Problem):
    """Radii for ``n_neighbors`` (unless ``base`` is None: fixed scales), the sparse Gram, the ridge by hold-out.

    Returns the :class:`~kncontrol.learning.solvers.base.Selection` and what the fit goes on with
    (support, Gram, system, neighbour count and factor, hold-out scores, timings, clock).
    """
    clock = sg.timer()
    opt, name, X, W, Y = problem.options, problem.owner, problem.X, problem.W, problem.Y
    if opt["rank"] is not None:
        raise ValueError(f"{name}: rank={opt['rank']} compresses the m x m propagator, which solver='sparse' "
                         "does not form; use rank=None")
    if problem.multistep is not None:
        raise ValueError(f"{name}: solver='sparse' selects by a held-out one-step error; validation orbits "
                         "(multi-step selection) need solver='dense' or 'nystrom'")
    m, seed = X.shape[0], problem.seed
    nb = factor = None
    skx, skw = problem.state_kernel, problem.input_kernel
    if problem.base is None:
        kx, kw = skx, skw
    else:
        nb = int(opt["n_neighbors"])
        if nb > m:
            raise ValueError(f"n_neighbors must be at most the number of usable samples ({m}); got {nb}")
        sx0, sw0 = problem.base
        rx0 = sg.radii(skx.with_scale(sx0), X.shape[1])
        rw0 = sg.radii(skw.with_scale(sw0), W.shape[1])
        factor, _ = sg.neighbour_factor(X, W, rx0, rw0, nb, seed=seed)
        kx, kw = skx.with_scale(factor * sx0), skw.with_scale(factor * sw0)
    support = sg.Support((kx, kw), (X, W))
    G = support.matrix()
    diag = G.diagonal()
    if G.nnz <= np.count_nonzero(diag):
        raise ValueError(f"the kernel scales (state {np.max(kx.scale):.3g}, {problem.input_name} "
                         f"{np.max(kw.scale):.3g}) are so small that the Gram matrix has no nonzero "
                         "off-diagonal entry: each sample only sees itself. Use larger scales or n_neighbors")
    system = sg.SparseSystem(G)
    t_gram = clock()
    rows, scores = [], {}
    if problem.auto_regularization:
        d = float(np.mean(diag))
        beta, scores = sg.holdout_ridge(G, Y, lambda b, m_fit: m_fit * b,
                                        [r * d / m for r in opt["regularization_grid"]], seed, system.backend)
        rows = [{"state_scale": float(np.max(kx.scale)), "input_scale": float(np.max(kw.scale)),
                 "regularization": b, "holdout_rmse": e} for b, e in sorted(scores.items())]
    else:
        beta = float(opt["regularization"])
    score = scores.get(beta)
    sel = Selection(kx, kw, beta, score, "none" if score is None else "holdout", rows)
    return sel, (support, G, system, nb, factor, scores, {"gram_s": t_gram, "selection_s": clock() - t_gram}, clock)


def fit_sparse(problem: Problem) -> SparseEstimate:
    """The sparse solver: :func:`select_sparse`, then the factorisation of ``H`` and ``C = (H^{-1} Y)^T``."""
    sel, (support, G, system, nb, factor, scores, timings, clock) = select_sparse(problem)
    X, W, Y, kx, kw, beta = problem.X, problem.W, problem.Y, sel.state_kernel, sel.input_kernel, sel.regularization
    m, name = X.shape[0], problem.owner
    t0 = clock()
    system.factor(m * beta)
    C = system.solve(Y, strict=True).T
    timings["factor_solve_s"] = clock() - t0
    if system.jitter > 0:
        warnings.warn(f"{name} (solver='sparse'): G + m beta I was not numerically positive definite; a jitter "
                      f"of {system.jitter:.3g} was added to its diagonal", RuntimeWarning, stacklevel=5)
    cond, how = system.condition()
    ysup = sg.Support((kx,), (Y,))
    per_row, _ = sg.mean_support_count(ysup, (X,), seed=0)
    timings["total_s"] = clock()
    pred = system.predicted
    baseline = sg.linear_baseline_rmse(X, W, Y, problem.seed) if scores else None
    report = sg.SparseFit(
        backend=system.backend, n_samples=m, gram_nnz=int(G.nnz), n_neighbors=nb, neighbour_factor=factor,
        regularization=beta, jitter=system.jitter, factor_nnz=system.factor_nnz,
        predicted_factor_nnz=None if pred is None else pred[0], factor_flops=None if pred is None else pred[1],
        condition_number=cond, condition_method=how, cg_iterations=system.cg_iterations,
        cg_residual=system.cg_residual, gxy_nnz_estimate=int(per_row * m), reason=system.reason,
        linear_baseline_rmse=baseline, selection=scores, timings=timings)
    if baseline is not None and scores[beta] > baseline:
        warnings.warn(f"{name} (solver='sparse'): its held-out one-step RMSE {scores[beta]:.3g} is worse than "
                      f"a linear least-squares fit's ({baseline:.3g}, on [1, x, {problem.input_name}, "
                      f"x {problem.input_name}^T]): supports of {nb} neighbours are too small to interpolate "
                      "between the data. Raise n_neighbors, or use solver='nystrom'", TrustWarning, stacklevel=5)
    if cond > 1e12:
        warnings.warn(f"{name}: the regularised sparse Gram matrix is ill-conditioned (condition number "
                      f"{cond:.2e}, {how}); consider a larger regularization", RuntimeWarning, stacklevel=5)
    return SparseEstimate(
        state_kernel=kx, input_kernel=kw, X=X, W=W, Y=Y, C=np.ascontiguousarray(C),
        regularization=beta + system.jitter / m, jitter=system.jitter, condition=cond,
        sparsity=1.0 - G.nnz / float(m) ** 2, selection=sel, sparse=report, system=system, support=support,
        second_support=sg.Support((kw,), (W,)), gxy_support=ysup, gxy_per_row=max(per_row, 1.0))
