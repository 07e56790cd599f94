r"""The ``solver="sparse"`` estimate of the Koopman–Nemytskii and input–state operators.

The dense estimate (:mod:`kncontrol.learning.edmd`) factorises the ``m x m`` matrix
:math:`H = G + m\beta I`. Here the compactly supported (Wendland) kernels get radii for a target
neighbour count: the sparsity rule's radii (with their per-coordinate shape) times one common factor
such that a datum has on average ``n_neighbors`` data points (itself included) inside the product
kernel's support (:func:`~kncontrol.learning.sparse_gram.neighbour_factor`, on a seeded subsample;
``scales="fixed"`` keeps the given kernels). :math:`G = K_X \circ K_W` is assembled on the pairs
inside that support only, and :math:`H` is factorised by CHOLMOD, or solved by preconditioned
conjugate gradients when scikit-sparse is missing or the predicted factor is over budget
(:class:`~kncontrol.learning.sparse_gram.SparseSystem`). With ``regularization="auto"`` the ridge is
chosen from ``regularization_grid`` (relative to the mean Gram diagonal, as for the dense solver) by
the one-step RMSE on a seeded 10% of the data held out (``fit_info_.selection``). No ``m x m`` dense
array is formed.

Fitted state: the data ``X_``, ``W_``, ``Y_`` (all ``m``), ``C_ = (H^{-1} Y)^T`` (``n_x x m``),
``sparse_`` (:class:`~kncontrol.learning.sparse_gram.SparseFit`: backend, nonzeros, fill, conditioning,
hold-out scores, timings) and ``GXY_``, the sparse state-kernel matrix between the data and their
successors: ``None`` after the fit (the state kernel alone has many more neighbours than the product,
and relift does not need it), built at the first lifted use when its predicted size
(``sparse_.gxy_nnz_estimate``) is within ``GXY_BUDGET_BYTES``, else formed in row blocks at each step.
No ``Theta_`` or ``P_``.

Costs. One-step prediction and *relift* (:math:`x_{t+1} = C(k_X(x_t) \circ k_W(w))`) need only the
sparse kernel rows of the query points, found by k-d tree queries: about ``n_neighbors`` kernel
evaluations per (state, step). It is the large-``m`` path, and ``formulation="auto"`` uses it. The
operator (lifted) recursion :math:`\alpha^{t+1} = H^{-1}(k_W(w_t) \circ (G_{XY}\alpha^t))` needs a
sparse solve per step, ``4 nnz(L)`` flops per column with CHOLMOD (``sparse_.factor_nnz``; a CG run
per column otherwise), and ``8 m`` bytes for each of its dense ``m``-vectors: the columns of a batch
are limited to ``LIFTED_BUDGET_BYTES``, and a ``ValueError`` names the size when one policy's initial
states already need more.
"""
from __future__ import annotations

import warnings

import numpy as np
import scipy.sparse as sp

from kncontrol.exceptions import TrustWarning
from kncontrol.learning import sparse_gram as sg

__all__ = ["SparseSolver", "DEFAULT_N_NEIGHBORS", "RELIFT_ROWS"]

#: default ``n_neighbors``: mean data points inside the product kernel's support of a datum
DEFAULT_N_NEIGHBORS = 64
#: (state, policy) rows of one block of the sparse relift
RELIFT_ROWS = 8192
_DENSE_STATE = ("Theta_", "P_", "A_", "nystrom_", "_nystrom_data", "center_indices_", "n_centers_",
                "propagator_factors_", "rank_residual_")


class SparseSolver:
    """Mixin of :class:`~kncontrol.learning.edmd.KernelEDMD`: the ``solver="sparse"`` fit and the
    prediction and evaluation paths of a sparse model (see the module docstring)."""

    @property
    def _is_sparse(self) -> bool:
        return getattr(self, "solver_", "dense") == "sparse"

    def _successors(self) -> np.ndarray:
        return self.Y_ if self._is_sparse else super()._successors()

    def _observable_readout(self, values: np.ndarray) -> np.ndarray:
        """``H^{-1} g(Y)`` through the sparse factor (dense: ``Theta g(Y)``)."""
        return self._sparse_system.solve(values) if self._is_sparse else super()._observable_readout(values)

    def _reference_only_dense(self, what: str) -> None:
        if self._is_sparse:
            raise ValueError(f"{what} is the plain m x m recursion on Theta; this {type(self).__name__} was fitted "
                             "with solver='sparse', which forms no m x m matrix: use the default method")
        super()._reference_only_dense(what)

    def _forget_sparse(self) -> None:
        for name in ("sparse_", "_sparse_system", "_support", "_second_support", "_gxy_support"):
            self.__dict__.pop(name, None)

    # ---------------------------------------------------------------- fit
    def _sparse_select(self, X, W, Y, skx, skw, base, auto_reg):
        """Radii for ``n_neighbors`` (unless ``base`` is None: fixed scales), the sparse Gram, the ridge."""
        clock = sg.timer()
        name = type(self).__name__
        if self.rank is not None:
            raise ValueError(f"{name}: rank={self.rank} compresses the m x m propagator, which solver='sparse' "
                             "does not form; use rank=None")
        if self._multistep:
            raise ValueError(f"{name}: solver='sparse' selects by a held-out one-step error; validation orbits "
                             "(multi-step selection) need solver='dense' or 'nystrom'")
        m, seed = X.shape[0], 0 if self.seed is None else int(self.seed)
        nb = factor = None
        if base is None:
            kx, kw = skx, skw
        else:
            nb = int(self.n_neighbors)
            if nb > m:
                raise ValueError(f"n_neighbors must be at most the number of usable samples ({m}); got {nb}")
            sx0, sw0 = base
            rx0 = sg.radii(skx.with_scale(sx0), X.shape[1])
            rw0 = sg.radii(skw.with_scale(sw0), W.shape[1])
            factor, _ = sg.neighbour_factor(X, W, rx0, rw0, nb, seed=seed)
            kx, kw = skx.with_scale(factor * sx0), skw.with_scale(factor * sw0)
        support = sg.Support((kx, kw), (X, W))
        G = support.matrix()
        diag = G.diagonal()
        if G.nnz <= np.count_nonzero(diag):
            raise ValueError(f"the kernel scales (state {np.max(kx.scale):.3g}, {self._input_name} "
                             f"{np.max(kw.scale):.3g}) are so small that the Gram matrix has no nonzero "
                             "off-diagonal entry: each sample only sees itself. Use larger scales or n_neighbors")
        system = sg.SparseSystem(G)
        t_gram = clock()
        rows, scores = [], {}
        if auto_reg:
            d = float(np.mean(diag))
            beta, scores = sg.holdout_ridge(G, Y, lambda b, m_fit: m_fit * b,
                                            [r * d / m for r in self.regularization_grid], seed, system.backend)
            rows = [{"state_scale": float(np.max(kx.scale)), "input_scale": float(np.max(kw.scale)),
                     "regularization": b, "holdout_rmse": e} for b, e in sorted(scores.items())]
        else:
            beta = float(self.regularization)
        self._sparse_build = (support, G, system, nb, factor, scores,
                              {"gram_s": t_gram, "selection_s": clock() - t_gram}, clock)
        return kx, kw, beta, scores.get(beta), rows

    def _finish_fit_sparse(self, X, W, Y, kx, kw, beta):
        support, G, system, nb, factor, scores, timings, clock = self._sparse_build
        del self._sparse_build
        for nm in _DENSE_STATE:
            self.__dict__.pop(nm, None)
        m, name = X.shape[0], type(self).__name__
        t0 = clock()
        system.factor(m * beta)
        C = system.solve(Y, strict=True).T
        timings["factor_solve_s"] = clock() - t0
        if system.jitter > 0:
            warnings.warn(f"{name} (solver='sparse'): G + m beta I was not numerically positive definite; a jitter "
                          f"of {system.jitter:.3g} was added to its diagonal", RuntimeWarning, stacklevel=4)
        cond, how = system.condition()
        ysup = sg.Support((kx,), (Y,))
        per_row, _ = sg.mean_support_count(ysup, (X,), seed=0)
        timings["total_s"] = clock()
        self.state_kernel_, self.input_kernel_ = kx, kw
        self.X_, self.W_, self.Y_, self.C_, self.GXY_ = X, W, Y, np.ascontiguousarray(C), None
        self._sparse_system, self._support, self._gxy_support = system, support, ysup
        self._second_support, self._gxy_per_row = sg.Support((kw,), (W,)), max(per_row, 1.0)
        self._readout_cache = None
        self._jitter, self._cond, self._sparsity = system.jitter, cond, 1.0 - G.nnz / float(m) ** 2
        self.regularization_, self.jitter_ = beta + system.jitter / m, system.jitter
        pred = system.predicted
        baseline = sg.linear_baseline_rmse(X, W, Y, 0 if self.seed is None else int(self.seed)) if scores else None
        self.sparse_ = sg.SparseFit(
            backend=system.backend, n_samples=m, gram_nnz=int(G.nnz), n_neighbors=nb, neighbour_factor=factor,
            regularization=beta, jitter=system.jitter, factor_nnz=system.factor_nnz,
            predicted_factor_nnz=None if pred is None else pred[0], factor_flops=None if pred is None else pred[1],
            condition_number=cond, condition_method=how, cg_iterations=system.cg_iterations,
            cg_residual=system.cg_residual, gxy_nnz_estimate=int(per_row * m), reason=system.reason,
            linear_baseline_rmse=baseline,
            selection=scores, timings=timings)
        self.n_states_, self.n_inputs_, self.n_samples_ = X.shape[1], W.shape[1], m
        if baseline is not None and scores[beta] > baseline:
            warnings.warn(f"{name} (solver='sparse'): its held-out one-step RMSE {scores[beta]:.3g} is worse than "
                          f"a linear least-squares fit's ({baseline:.3g}, on [1, x, {self._input_name}, "
                          f"x {self._input_name}^T]): supports of {nb} neighbours are too small to interpolate "
                          "between the data. Raise n_neighbors, or use solver='nystrom'", TrustWarning, stacklevel=4)
        if cond > 1e12:
            warnings.warn(f"{name}: the regularised sparse Gram matrix is ill-conditioned (condition number "
                          f"{cond:.2e}, {how}); consider a larger regularization", RuntimeWarning, stacklevel=4)

    # --------------------------------------------------------- one step, relift
    def _sparse_features(self, X, Wq) -> sp.csr_matrix:
        """``k_X(x) ∘ k_W(w)`` for paired rows, sparse ``(n, m)``."""
        return self._support.matrix((X, Wq))

    def _sparse_relift(self, X0, Wq, steps: int) -> np.ndarray:
        """``x_{t+1} = C (k_X(x_t) ∘ k_W(w))`` for paired rows: ``(n, steps, n_states)``; overflowed rows stay NaN."""
        out = np.empty((X0.shape[0], steps, self.n_states_))
        with np.errstate(over="ignore", invalid="ignore"):
            for s in range(0, X0.shape[0], RELIFT_ROWS):
                x, w = X0[s:s + RELIFT_ROWS], Wq[s:s + RELIFT_ROWS]
                for t in range(steps):
                    bad = ~np.all(np.isfinite(x), axis=1)
                    x = self._sparse_features(np.where(bad[:, None], 0.0, x), w) @ self.C_.T
                    x[bad] = np.nan
                    out[s:s + RELIFT_ROWS, t] = x
        return out

    # --------------------------------------------------------- operator recursion
    def _lifted_columns(self, per_group: int) -> int:
        """Columns of one lifted batch (a multiple of ``per_group``, one policy's states); ValueError if none fit."""
        per_col = 3 * 8 * self.n_samples_
        n = sg.LIFTED_BUDGET_BYTES // per_col
        if n < per_group:
            raise ValueError(f"the lifted recursion of this sparse model needs {per_col * per_group / 2 ** 20:.0f} MB "
                             f"for one policy's {per_group} initial states (m = {self.n_samples_}), over "
                             f"LIFTED_BUDGET_BYTES = {sg.LIFTED_BUDGET_BYTES / 2 ** 20:.0f} MB: evaluate fewer states "
                             "at once, or use formulation='relift'")
        return int(n // per_group) * per_group

    def _gxy(self):
        """``GXY_``, built at the first lifted use if ``sparse_.gxy_nnz_estimate`` is within ``GXY_BUDGET_BYTES``."""
        if self.GXY_ is None and 12 * self.sparse_.gxy_nnz_estimate <= sg.GXY_BUDGET_BYTES:
            self.GXY_ = self._gxy_support.matrix((self.X_,))
        return self.GXY_

    def _gxy_times(self, U: np.ndarray, alpha: np.ndarray) -> np.ndarray:
        """``G_XY[U, :] @ alpha``, from ``GXY_`` or in row blocks of the state kernel's sparse rows."""
        if self._gxy() is not None:
            return self.GXY_[U] @ alpha
        rows = max(1, int(sg.PAIR_BLOCK / self._gxy_per_row))
        return np.vstack([self._gxy_support.matrix((self.X_[U[s:s + rows]],)) @ alpha
                          for s in range(0, U.size, rows)]) if U.size else np.zeros((0, alpha.shape[1]))

    def _sparse_recursion(self, c, next_rows, T: int, readout=None, extra=None):
        r"""The recursion on sparse ``c^t = k_W^t ∘ (G_XY \alpha^t)`` (rows are columns of the paper's).

        ``c`` is ``(n, m)`` sparse (``c^0 = k_X(x_0) ∘ k_W(w_0)``); ``next_rows(t, out_{t-1})`` gives the
        second kernel's sparse rows at step ``t``; outputs ``c^t @ readout`` (default ``C^T``: states) for
        ``t = 0..T-1`` and, with ``extra(alpha)``, readings of :math:`\alpha^{t+1} = H^{-1} c^t` for
        ``t < T - 1``. Returns ``(out (n, T, q), extra (n, T-1, p) or None)``.
        """
        readout = self.C_.T if readout is None else readout
        n = c.shape[0]
        out, ext = np.empty((n, T, readout.shape[1])), None
        for t in range(T):
            out[:, t] = c @ readout
            if t == T - 1:
                break
            alpha = self._sparse_system.solve(c.T)                         # (m, n)
            if extra is not None:
                e = extra(alpha)
                ext = np.empty((n, T - 1, e.shape[1])) if ext is None else ext
                ext[:, t] = e
            K = next_rows(t + 1, out[:, t]).tocoo()
            U = np.unique(K.col)
            B = self._gxy_times(U, alpha)                                  # (|U|, n)
            vals = K.data * B[np.searchsorted(U, K.col), K.row]
            c = sp.csr_matrix((vals, (K.row, K.col)), shape=(n, self.n_samples_))
        return out, ext

    def _sparse_forward(self, X0, v_row, steps: int, readout) -> np.ndarray:
        """The operator recursion for one policy (``KoopmanNemytskii._forward``): ``(n_x0, steps, q)``."""
        out = np.empty((X0.shape[0], steps, readout.shape[1]))
        cols = self._lifted_columns(1)
        for s in range(0, X0.shape[0], cols):
            X = X0[s:s + cols]
            V = np.repeat(v_row[None], X.shape[0], axis=0)
            KV = self._second_support.matrix((V,))
            out[s:s + cols] = self._sparse_recursion(self._sparse_features(X, V), lambda t, o: KV, steps, readout)[0]
        return out

    def _sparse_rollout_open_loop(self, X0, A) -> np.ndarray:
        """The operator recursion for given action sequences ``A (n, T, n_a)``: states ``(n, T, n_x)``."""
        out = np.empty((X0.shape[0], A.shape[1], self.n_states_))
        cols = self._lifted_columns(1)
        for s in range(0, X0.shape[0], cols):
            a = A[s:s + cols]
            out[s:s + cols] = self._sparse_recursion(
                self._sparse_features(X0[s:s + cols], a[:, 0]),
                lambda t, o: self._second_support.matrix((a[:, t],)), A.shape[1])[0]
        return out

    def _sparse_lifted_costs(self, cost, Vb, X0, family, action_cost, closed_loop: bool) -> np.ndarray:
        """Lifted costs of every (policy, state) pair: KN (``closed_loop``, ``w = v``) or input–state (``w = u(x|v)``)."""
        T, n0, nx, na, m = cost.horizon, X0.shape[0], self.n_states_, family.n_actions, self.n_samples_
        per = self._lifted_columns(n0) // n0
        out = np.empty((Vb.shape[0], n0))
        order = np.lexsort(Vb.T[::-1])                     # neighbouring policies share supports
        for s in range(0, Vb.shape[0], per):
            idx = order[s:s + per]
            Vc, n_p = Vb[idx], idx.size
            Vr, Xr = np.repeat(Vc, n0, axis=0), np.tile(X0, (n_p, 1))
            if closed_loop:
                KV = self._second_support.matrix((Vr,))
                c0, rows = self._sparse_features(Xr, Vr), (lambda t, o, KV=KV: KV)
            else:
                c0 = self._sparse_features(Xr, family.eval_unchecked(Xr, Vr))
                rows = (lambda t, o, Vr=Vr: self._second_support.matrix((family.eval_unchecked(o, Vr),)))
            extra = None
            if action_cost == "observable" and T > 1:
                UY = family.outer_unchecked(self.Y_, Vc)                           # (n_p, m, n_a)
                extra = (lambda a, UY=UY, n_p=n_p: np.einsum("pja,jpn->pna", UY, a.reshape(m, n_p, n0))
                         .reshape(n_p * n0, na))
            with np.errstate(over="ignore", invalid="ignore"):
                Xh, Ah = self._sparse_recursion(c0, rows, T, extra=extra)
            Xhat = Xh.reshape(n_p, n0, T, nx).transpose(0, 2, 1, 3)
            Ahat = (np.zeros((n_p, max(T - 1, 0), n0, na)) if Ah is None
                    else Ah.reshape(n_p, n0, T - 1, na).transpose(0, 2, 1, 3))
            out[idx] = self._accumulate(cost, family, Vc, X0, Xhat, Ahat, action_cost)
        return out

    def _sparse_spectral_radius(self, v_row) -> float:
        """``rho(P_SS diag k_S)`` with ``P_SS = G_XY[S, :] H^{-1}[:, S]``, by Arnoldi on the solves."""
        from scipy.sparse.linalg import ArpackNoConvergence, LinearOperator, eigs

        kv = self._second_support.matrix((v_row[None],)).toarray()[0]
        S = np.flatnonzero(kv)
        if S.size == 0:
            return 0.0
        GS = self.GXY_[S] if self._gxy() is not None else self._gxy_support.matrix((self.X_[S],))

        def matvec(x):
            rhs = np.zeros((self.n_samples_, np.shape(x)[1] if np.ndim(x) == 2 else 1))
            rhs[S] = (kv[S] * np.reshape(x, (S.size, -1)).T).T
            return GS @ self._sparse_system.solve(rhs)

        if S.size <= 64:
            return float(np.abs(np.linalg.eigvals(matvec(np.eye(S.size)))).max())
        try:
            lam = eigs(LinearOperator((S.size, S.size), matvec=matvec, dtype=float), k=1, which="LM", tol=1e-8,
                       ncv=min(S.size - 1, 30), maxiter=20 * S.size, v0=np.ones(S.size), return_eigenvectors=False)
        except ArpackNoConvergence as exc:  # pragma: no cover
            lam = exc.eigenvalues
        return float(np.abs(lam).max())
