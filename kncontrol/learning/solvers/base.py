r"""What every solver of the kernel-EDMD estimators shares: the problem it is given, the selection it
makes, and the fit object it returns.

A fit object (:class:`Estimate`) is the whole fitted state of one solver. The estimators hold one
(``estimate_``) and read their public fitted attributes (``C_``, ``P_``, ``X_``, ...) from it; a refit
replaces it whole. Its small protocol:

* ``features(X, W)``: :math:`k_X(x) \circ k_W(w)` over the estimate's rows (the data, or the centres);
* ``coefficients(X, W)``: the one-step coefficients :math:`\alpha` over all ``m`` data;
* ``readout(values)``: :math:`\Theta^\top g(Y)` (or its Nyström and sparse forms) for observable values
  ``g(y_i)`` on the ``successors``;
* ``propagate(c)``: :math:`P c`, and the recursions built on it (``forward``, ``relift``,
  ``rollout_open_loop``, ``spectral_radius``);
* ``successors``: the data's ``y_i``, all ``m`` of them.

:class:`PropagatorEstimate` implements the recursions on the propagator :math:`P` for the dense and
Nyström fits; the sparse fit, which forms no :math:`P`, implements its own.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from kncontrol.learning._common import RELIFT_BLOCK

__all__ = ["Problem", "Selection", "Estimate", "PropagatorEstimate", "ARPACK_RESTARTS"]

#: Arnoldi restarts for the spectral radius of a large support before a full eigendecomposition.
ARPACK_RESTARTS = 300


@dataclass(frozen=True)
class Problem:
    """What a solver is given: the data, the base kernels, the search and the estimator's options.

    ``base`` holds the sparsity rule's radii ``(s_x, s_w)`` (``None``: ``scales="fixed"``);
    ``candidates`` the kernel pairs to score (``None``: the grid search around ``base``);
    ``multistep`` the multi-step score ``(X, W, Y, kx, kw, G, ridge) -> dict`` of held-out orbits, or
    ``None`` for the one-step criteria.
    """

    X: np.ndarray
    W: np.ndarray
    Y: np.ndarray
    state_kernel: object
    input_kernel: object
    base: tuple | None
    candidates: list | None
    options: dict
    owner: str
    input_name: str
    family: object = None
    multistep: object = None
    #: where the pass over lazy data runs: ``None`` (an active ``distributed.Client``, else in process),
    #: a scheduler address or a ``distributed.Client`` (``fit(..., dask=...)``)
    executor: object = None

    @property
    def lazy(self) -> bool:
        """The data are lazy (dask arrays over a store, from :meth:`Snapshots.open`)."""
        return not isinstance(self.X, np.ndarray)

    def rows(self, idx=None) -> tuple:
        """``(X, W, Y)`` at the rows ``idx`` (all rows: ``None``) in memory; lazy data are read."""
        arrays = (self.X, self.W, self.Y) if idx is None else (self.X[idx], self.W[idx], self.Y[idx])
        if not self.lazy:
            return arrays
        import dask

        return dask.compute(*arrays, scheduler="sync")

    @property
    def auto_regularization(self) -> bool:
        return isinstance(self.options["regularization"], str)

    @property
    def seed(self) -> int:
        return 0 if self.options["seed"] is None else int(self.options["seed"])


@dataclass(frozen=True)
class Selection:
    """The kernels and ridge a solver chose, the score and criterion it chose them by, every row scored."""

    state_kernel: object
    input_kernel: object
    regularization: float
    score: float | None
    criterion: str
    rows: list = field(default_factory=list)
    edges: list = field(default_factory=list)

    def with_regularization(self, beta: float) -> "Selection":
        return dataclasses.replace(self, regularization=float(beta))


@dataclass(eq=False, kw_only=True)
class Estimate:
    """The fitted state of one solver (see the module docstring); subclasses add their own arrays."""

    name: ClassVar[str] = "dense"
    #: the estimate forms the propagator ``P`` (and so the recursions on it)
    forms_propagator: ClassVar[bool] = True
    #: its refits on folds form a cross-fitted cost ensemble (the std of a predicted cost)
    states_cost_std: ClassVar[bool] = True
    #: (policy, state) rows per block of the input-state relift evaluation
    relift_block: ClassVar[int] = 256

    state_kernel: object
    input_kernel: object
    X: np.ndarray
    W: np.ndarray
    Y: np.ndarray
    C: np.ndarray
    regularization: float
    jitter: float
    condition: float
    sparsity: float
    selection: Selection
    reduced_rank: object = None
    # per-fit caches (formulation checks, cost ensembles, observable readouts): a new estimate starts empty
    cache: dict = field(default_factory=dict, init=False, repr=False)

    @property
    def data(self) -> tuple:
        """The ``(X, W, Y)`` arrays of all ``m`` data the estimate was fitted on."""
        return self.X, self.W, self.Y

    @property
    def successors(self) -> np.ndarray:
        """The data's successors ``y_i`` (all ``m``)."""
        return self.data[2]

    def features(self, X, W) -> np.ndarray:
        """``k_X(x) ∘ k_W(w)`` for paired rows against the estimate's rows: ``(n, rows)``."""
        return self.state_kernel.gram(X, self.X) * self.input_kernel.gram(W, self.W)

    def recursion_readout(self, values: np.ndarray) -> np.ndarray:
        """The readout of observable values that the operator recursion reads (default :meth:`readout`)."""
        return self.readout(values)

    def ridge_inverse(self):
        """``(G + m beta I)^{-1}`` over ``X`` when the fit formed it (else ``None``)."""
        return None

    def require_dense(self, what: str, owner: str) -> None:
        """Refuse a plain ``m x m`` reference path: this fit forms no ``m x m`` matrix."""
        raise ValueError(f"{what} is the plain m x m recursion on Theta; this {owner} was fitted with "
                         f"solver={self.name!r}, which forms no m x m matrix: use the default method")

    def replace(self, **changes) -> "Estimate":
        """A new estimate with ``changes`` (its caches start empty)."""
        return dataclasses.replace(self, **changes)


@dataclass(eq=False, kw_only=True)
class PropagatorEstimate(Estimate):
    """An estimate with a propagator ``P`` over its rows: the recursions of the dense and Nyström fits.

    ``propagator_factors`` is ``(U, V, None)`` with ``P ~= U V^T`` (``rank=r``), ``rank_residual`` the
    relative trace residual of that compression (0 when exact).
    """

    P: np.ndarray
    propagator_factors: tuple | None = None
    rank_residual: float | None = None

    def propagate(self, c: np.ndarray) -> np.ndarray:
        """``P c`` using only the rows where ``c`` is nonzero (compact support of the second kernel)."""
        rows = np.flatnonzero(np.any(c != 0.0, axis=1))
        if rows.size > 0.8 * c.shape[0]:
            return self.P @ c
        return self.P[:, rows] @ c[rows]

    def forward(self, X0: np.ndarray, v_row: np.ndarray, steps: int, readout: np.ndarray) -> np.ndarray:
        """Reduced operator recursion for one policy; returns ``(n_x0, steps, q)``.

        ``readout`` is ``Theta @ g(Y)`` (``(m, q)``), so that the output at step ``t+1`` is
        ``readout[S].T @ (k_S ∘ b^t)``.
        """
        kv = self.input_kernel.gram(v_row[None, :], self.W)[0]
        S = np.flatnonzero(kv)
        out = np.zeros((X0.shape[0], steps, readout.shape[1]))
        if S.size == 0:
            return out
        kS = kv[S][:, None]
        PSS = self.P[np.ix_(S, S)]
        RS = readout[S].T
        b = self.state_kernel.gram(self.X[S], X0)          # b^0 = k_X(x0)[S]
        for t in range(steps):
            c = kS * b
            out[:, t] = (RS @ c).T
            b = PSS @ c
        return out

    def relift_rows(self, X0: np.ndarray, KV: np.ndarray, steps: int) -> np.ndarray:
        """Relift states ``(n, steps, n_states)`` for rows ``X0`` with second-kernel rows ``KV`` (n, rows).

        ``x_{t+1} = C (k_X(x_t) ∘ k_W(w))`` restricted to the columns where some row's second kernel
        is nonzero (the others contribute exact zeros), one matrix product per step for all rows.
        """
        U = np.flatnonzero(np.any(KV != 0, axis=0))
        out = np.zeros((X0.shape[0], steps, self.C.shape[0]))
        if U.size == 0:
            return out
        XU, CU = self.X[U], self.C[:, U].T
        # Row blocks of about 2^18 kernel entries: the block's temporaries stay in cache and on
        # the heap (whole-batch temporaries of 10^7 entries went through fresh pages every step,
        # and their page faults cost more than the arithmetic). Each row is computed by the same
        # operations whatever the block size.
        rows = max(1, RELIFT_BLOCK // U.size)
        with np.errstate(over="ignore", invalid="ignore"):
            for s in range(0, X0.shape[0], rows):
                KU = KV[s:s + rows][:, U]
                x = X0[s:s + rows]
                for t in range(steps):
                    bad = ~np.all(np.isfinite(x), axis=1)     # an overflowed row stays NaN, the others go on
                    F = self.state_kernel.gram(np.where(bad[:, None], 0.0, x) if bad.any() else x, XU)
                    F *= KU
                    x = F @ CU
                    x[bad] = np.nan
                    out[s:s + rows, t] = x
        return out

    def relift(self, X0: np.ndarray, Wq: np.ndarray, steps: int) -> np.ndarray:
        """The relift predictor for paired rows ``(X0, Wq)``: ``(n, steps, n_states)``."""
        return self.relift_rows(X0, self.input_kernel.gram(Wq, self.W), steps)

    def relift_policies(self, X0: np.ndarray, V: np.ndarray, steps: int) -> np.ndarray:
        """Relift of every (policy, initial state) pair, policy-major: ``(n_p * n_x0, steps, n_states)``."""
        KV = np.repeat(self.input_kernel.gram(V, self.W), X0.shape[0], axis=0)
        return self.relift_rows(np.tile(X0, (V.shape[0], 1)), KV, steps)

    def rollout_open_loop(self, X0: np.ndarray, A: np.ndarray, chunk: int) -> np.ndarray:
        """The operator recursion for given action sequences ``A (n, T, n_a)``: states ``(n, T, n_x)``."""
        n, T = A.shape[0], A.shape[1]
        out = np.empty((n, T, self.C.shape[0]))
        for s in range(0, n, chunk):
            sl = slice(s, s + chunk)
            b = self.state_kernel.gram(self.X, X0[sl])
            for t in range(T):
                c = self.input_kernel.gram(self.W, A[sl, t]) * b
                out[sl, t] = (self.C @ c).T
                if t < T - 1:
                    b = self.propagate(c)
        return out

    def spectral_radius(self, v_row: np.ndarray) -> float:
        r""":math:`\rho(P_{SS} \operatorname{diag} k_S)` on the support ``S`` of ``k_W(v)``."""
        kv = self.input_kernel.gram(v_row[None, :], self.W)[0]
        S = np.flatnonzero(kv)
        if S.size == 0:
            return 0.0
        M = self.P[np.ix_(S, S)] * kv[S][None, :]
        if S.size <= 400:
            return float(np.abs(np.linalg.eigvals(M)).max())
        # Large supports: the dominant eigenvalue by Arnoldi (ARPACK), O(|S|^2) per product
        # instead of the O(|S|^3) of a full eigendecomposition.
        from scipy.sparse.linalg import ArpackNoConvergence, eigs

        try:
            # a dominant pair that will not separate (clustered moduli) stalls Arnoldi: after ARPACK_RESTARTS
            # restarts, the full decomposition is the cheaper way to the same number
            lam = eigs(M, k=1, which="LM", tol=1e-10, ncv=min(S.size - 1, 40), maxiter=ARPACK_RESTARTS,
                       v0=np.ones(S.size), return_eigenvectors=False)
        except ArpackNoConvergence:
            lam = np.linalg.eigvals(M)
        return float(np.abs(lam).max())

    def action_readout(self, UY: np.ndarray) -> np.ndarray:
        """The readouts ``Theta u(Y | v)`` of per-policy action values ``UY (n_p, m, n_a)``: ``(n_p, rows, n_a)``
        (the input-state evaluation's observable action cost)."""
        n_p, n_d, na = UY.shape
        th = self.readout(UY.transpose(1, 0, 2).reshape(n_d, -1))
        return th.reshape(-1, n_p, na).transpose(1, 0, 2)
