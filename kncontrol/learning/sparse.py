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

The fit and these paths are :mod:`kncontrol.learning.solvers.sparse`.
"""
from __future__ import annotations

__all__ = ["DEFAULT_N_NEIGHBORS", "RELIFT_ROWS"]

#: default ``n_neighbors``: mean data points inside the product kernel's support of a datum
DEFAULT_N_NEIGHBORS = 64
#: (state, policy) rows of one block of the sparse relift
RELIFT_ROWS = 8192
