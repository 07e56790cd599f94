r"""Compactly supported Gram matrices without an ``m x m`` array (``solver="sparse"``).

The Wendland kernels of the package vanish outside their support: :math:`\kappa(x, x') = 0` once
:math:`|(x - x')/\sigma_x| \ge 1`, and likewise for the policy (or action) kernel. The product kernel
:math:`\kappa\varkappa` is nonzero only where *both* scaled distances are below 1, so every such
pair lies in the ball of radius :math:`\sqrt{2}` in the joint scaled coordinates
:math:`[x/\sigma_x, w/\sigma_w]`. :class:`Support` keeps a k-d tree of the data in those
coordinates; it proposes the candidate pairs (``cKDTree.sparse_distance_matrix``) and the kernels
are evaluated on them only, with the operations of the dense ``gram`` (``pair_values``), so the
sparse matrix holds exactly the nonzero entries of the dense one.

:func:`neighbour_factor` chooses one common factor of the kernels' radii so that the mean number of
data points inside the product kernel's support of a datum (itself included) is a target
``n_neighbors``, on a seeded subsample of the data.

:class:`SparseSystem` is :math:`H = G + m\beta I` with its solves: a CHOLMOD factor (scikit-sparse),
or Jacobi-preconditioned conjugate gradients when scikit-sparse is missing or CHOLMOD's symbolic
analysis (:func:`cholmod_symbolic`) predicts a factor over ``FACTOR_BUDGET_BYTES`` or
``FACTOR_FLOP_BUDGET``; :class:`SparseFit` is what the fit reports (``sparse_``).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import time
import warnings
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.spatial import cKDTree

from kncontrol._results import Result
from kncontrol._validation import check_positive
from kncontrol.exceptions import SolverError

__all__ = ["PAIR_BLOCK", "NEIGHBOUR_QUERIES", "Support", "radii", "neighbour_factor", "mean_support_count",
           "SparseFit", "SparseSystem", "cholmod_symbolic", "holdout_ridge", "timer", "FACTOR_BUDGET_BYTES",
           "FACTOR_FLOP_BUDGET", "CG_RTOL", "CG_MAXITER", "GXY_BUDGET_BYTES", "LIFTED_BUDGET_BYTES", "HOLDOUT_FRACTION"]

#: query rows per block of the assembly are chosen so that a block proposes about this many pairs
PAIR_BLOCK = 1 << 20
#: data points the neighbour count is measured on (a seeded subsample when ``m`` is larger)
NEIGHBOUR_QUERIES = 2000
# the tree's distance is not the kernels' (another summation order): a margin keeps every pair
_MARGIN = 1.0 + 1e-12


def radii(kernel, dim: int) -> np.ndarray:
    """The support radius of ``kernel`` (its radial factor's ``scale``) per coordinate: ``(dim,)``."""
    scale = getattr(kernel, "radial", kernel).scale
    return np.broadcast_to(np.asarray(scale, dtype=float), (dim,)).copy()


class Support:
    """Points ``(Z_1, ..., Z_k)`` (one block per kernel) and a k-d tree of them in scaled coordinates.

    ``matrix(queries)`` is the sparse ``(n_q, n)`` matrix of ``prod_l kernel_l(q_l, Z_l)`` over the
    pairs inside every kernel's support; exact zeros are not stored.

    Parameters
    ----------
    kernels : sequence of kernels with ``pair_values`` and a (radial) ``scale``.
    points : sequence of arrays ``(n, d_l)``, one per kernel.
    """

    def __init__(self, kernels, points):
        self.kernels = tuple(kernels)
        self.points = tuple(np.ascontiguousarray(p, dtype=float) for p in points)
        self.radii = tuple(radii(k, p.shape[1]) for k, p in zip(self.kernels, self.points))
        self.n = self.points[0].shape[0]
        self.ball = float(np.sqrt(len(self.kernels))) * _MARGIN
        self.tree = cKDTree(self._scaled(self.points), balanced_tree=False)
        self._per_point = None

    def _scaled(self, points):
        return np.hstack([p / r for p, r in zip(points, self.radii)])

    def _pairs(self, queries):
        """Candidate pairs ``(rows, cols)`` (query, point) within the joint ball."""
        Zq = self._scaled(queries)
        pairs = cKDTree(Zq, balanced_tree=False).sparse_distance_matrix(self.tree, self.ball,
                                                                       output_type="ndarray")
        return pairs["i"].astype(np.intp), pairs["j"].astype(np.intp)

    def _rows_per_block(self, n_q: int) -> int:
        if self._per_point is None:                # candidates per query, measured on a few points
            k = min(self.n, 64)
            probe = [p[np.linspace(0, self.n - 1, k).astype(int)] for p in self.points]
            self._per_point = max(1.0, self._pairs(probe)[0].size / k)
        return max(1, min(n_q, int(PAIR_BLOCK / self._per_point)))

    def matrix(self, queries=None, *, symmetric_upper: bool = False) -> sp.csr_matrix:
        """Sparse ``(n_q, n)`` product-kernel matrix of the query rows (default: the points themselves).

        ``symmetric_upper``: only with ``queries=None``; keep the pairs ``i <= j`` (the upper triangle).
        """
        queries = self.points if queries is None else tuple(np.asarray(q, dtype=float) for q in queries)
        n_q = queries[0].shape[0]
        rows_blk = self._rows_per_block(n_q)
        R, Cc, V = [], [], []
        for s in range(0, n_q, rows_blk):
            block = [q[s:s + rows_blk] for q in queries]
            r, c = self._pairs(block)
            if symmetric_upper:
                keep = r + s <= c
                r, c = r[keep], c[keep]
            vals = None
            for kern, q, p in zip(self.kernels, block, self.points):
                v = kern.pair_values(q[r], p[c])
                vals = v if vals is None else vals * v
            nz = vals != 0.0
            R.append((r[nz] + s).astype(np.int32))
            Cc.append(c[nz].astype(np.int32))
            V.append(vals[nz])
        rows = np.concatenate(R) if R else np.zeros(0, np.intp)
        G = sp.csr_matrix((np.concatenate(V) if V else np.zeros(0), (rows, np.concatenate(Cc) if Cc else rows)),
                          shape=(n_q, self.n))
        G.sort_indices()
        return G

    def counts(self, queries) -> np.ndarray:
        """Number of points inside every kernel's support (scaled distance ``< 1``) of each query row."""
        queries = tuple(np.asarray(q, dtype=float) for q in queries)
        r, c = self._pairs(queries)
        inside = np.ones(r.size, dtype=bool)
        for q, p, rad in zip(queries, self.points, self.radii):
            d = (q[r] - p[c]) / rad
            inside &= np.einsum("ij,ij->i", d, d) < 1.0
        return np.bincount(r[inside], minlength=queries[0].shape[0])


def _max_scaled_distance(Zq, Z, r, c, split):
    """``max(|dx|, |dw|)`` of the pairs ``(r, c)`` in the base-scaled coordinates."""
    dx = Zq[r, :split] - Z[c, :split]
    dw = Zq[r, split:] - Z[c, split:]
    return np.sqrt(np.maximum(np.einsum("ij,ij->i", dx, dx), np.einsum("ij,ij->i", dw, dw)))


def neighbour_factor(X, W, rx0, rw0, n_neighbors: int, seed: int = 0, n_queries: int = NEIGHBOUR_QUERIES):
    r"""The factor ``f`` of the radii ``(f rx0, f rw0)`` for ``n_neighbors`` points in the product support.

    A datum ``j`` is inside the support of the query ``i`` at factor ``f`` when
    :math:`t_{ij} = \max(|(x_i - x_j)/r_{x0}|, |(w_i - w_j)/r_{w0}|) < f`. On ``n_queries`` data points
    (a seeded subsample), the count is bracketed by steps that multiply it by about 4
    (:math:`2^{2/D}`, ``D = d_x + d_w``), and ``f`` is then the order statistic of the bracket's
    :math:`t_{ij}` that puts exactly ``n_neighbors * n_queries`` pairs inside (each query counts
    itself): the mean count on the subsample is ``n_neighbors`` exactly (ties aside), without
    bisection.

    Returns
    -------
    factor : float
    measured : float
        The mean count on the subsample at ``factor``.

    Examples
    --------
    With every point a query, the mean count is the target exactly; by brute force:

    >>> rng = np.random.default_rng(0)
    >>> X, W = rng.random((500, 1)), rng.random((500, 1))
    >>> f, mean = neighbour_factor(X, W, np.ones(1), np.ones(1), 7, n_queries=500)
    >>> t = np.maximum(np.abs(X - X.T), np.abs(W - W.T))
    >>> mean, float(np.count_nonzero(t < f) / 500)
    (7.0, 7.0)
    """
    X, W = np.asarray(X, float), np.asarray(W, float)
    m = X.shape[0]
    n_neighbors = int(check_positive(n_neighbors, "n_neighbors", integer=True))
    if n_neighbors > m:
        raise ValueError(f"n_neighbors must be at most the number of samples ({m}); got {n_neighbors}")
    Z = np.hstack([X / rx0, W / rw0])
    split, D = X.shape[1], Z.shape[1]
    q = np.arange(m) if m <= n_queries else np.sort(np.random.default_rng(seed).choice(m, n_queries, replace=False))
    Zq, tree = Z[q], cKDTree(Z, balanced_tree=False)
    qtree = cKDTree(Zq, balanced_tree=False)
    target = n_neighbors * q.size
    # first guess: the data fill a unit box of the scaled coordinates
    f, step = float((n_neighbors / m) ** (1.0 / D)), 2.0 ** (2.0 / D)

    def inside(f):
        p = qtree.sparse_distance_matrix(tree, f * np.sqrt(2.0) * _MARGIN, output_type="ndarray")
        t = _max_scaled_distance(Zq, Z, p["i"], p["j"], split)
        return t[t < f]

    t = inside(f)
    while t.size > 16 * target:
        f /= step
        t = inside(f)
    while t.size < target:
        f *= step
        t = inside(f)
    t = np.sort(t)
    hi = t[target] if t.size > target else f
    factor = 0.5 * (t[target - 1] + hi) if hi > t[target - 1] else float(np.nextafter(t[target - 1], np.inf))
    return float(factor), float(np.count_nonzero(t < factor) / q.size)


def mean_support_count(support: Support, queries=None, seed: int = 0, n_queries: int = NEIGHBOUR_QUERIES):
    """Mean of :meth:`Support.counts` over the points (or a seeded subsample of ``n_queries``), and its sd."""
    pts = support.points if queries is None else queries
    n = pts[0].shape[0]
    idx = np.arange(n) if n <= n_queries else np.random.default_rng(seed).choice(n, n_queries, replace=False)
    c = support.counts(tuple(p[idx] for p in pts))
    return float(c.mean()), float(c.std())


try:                                                    # optional: pip install kncontrol[sparse]
    from sksparse.cholmod import CholmodNotPositiveDefiniteError, analyze
except ImportError:                                     # pragma: no cover - then conjugate gradients
    analyze, CholmodNotPositiveDefiniteError = None, None

#: largest predicted CHOLMOD factor (values and row indices, 12 bytes per nonzero); above it: CG
FACTOR_BUDGET_BYTES = 3 << 30
#: largest predicted factorisation work (``sum_j c_j^2`` over the factor's column counts); above it: CG
FACTOR_FLOP_BUDGET = 1.5e12
#: relative residual and iteration limit of each conjugate-gradient solve
CG_RTOL, CG_MAXITER = 1e-10, 3000
#: G_XY is kept in the fitted state below this predicted size (bytes)
GXY_BUDGET_BYTES = 1 << 30
#: the lifted recursion's dense ``m x columns`` blocks (coefficients, right-hand sides) stay below this
LIFTED_BUDGET_BYTES = 1 << 28
#: share of the data held out to choose the ridge (regularization="auto")
HOLDOUT_FRACTION = 0.1
_JITTERS = range(-12, 3, 2)


@dataclass(frozen=True)
class SparseFit(Result):
    """What the sparse fit built and measured (kept as ``sparse_``).

    Attributes
    ----------
    backend : ``"cholmod"`` or ``"cg"``; ``reason`` says why CG was used.
    n_samples, gram_nnz : ``m`` and the nonzeros of ``G`` (``mean_neighbors = gram_nnz / m``).
    n_neighbors, neighbour_factor : the target and the common radius factor it gave (``None`` with
        ``scales="fixed"``).
    factor_nnz, predicted_factor_nnz, factor_flops : nonzeros of the CHOLMOD factor ``L`` (numeric and
        from the symbolic analysis) and the predicted factorisation work; ``fill = factor_nnz / nnz(tril G)``.
    condition_number, condition_method : 2-norm condition of ``H`` by Lanczos (``"lanczos"``: both
        extreme eigenvalues, CHOLMOD solves for the smallest) or the bound ``||H||_1 / (m beta)``
        (``"bound"``, an upper bound: ``G`` is positive semi-definite).
    cg_iterations, cg_residual : largest iteration count and relative residual of the fit's CG solves.
    selection : ``{beta: held-out one-step RMSE}`` (regularization="auto").
    gxy_nnz_estimate : predicted nonzeros of ``G_XY`` (from a subsample's state-kernel neighbour count).
    linear_baseline_rmse : held-out one-step RMSE, on the same rows as ``selection``, of a least-squares fit
        of ``y`` on ``[1, x, w, x w^T]`` (:func:`linear_baseline_rmse`); the fit warns when the sparse
        model does worse than it.
    """

    backend: str
    n_samples: int
    gram_nnz: int
    n_neighbors: int | None
    neighbour_factor: float | None
    regularization: float
    jitter: float = 0.0
    factor_nnz: int | None = None
    predicted_factor_nnz: int | None = None
    factor_flops: float | None = None
    condition_number: float = float("nan")
    condition_method: str = "bound"
    cg_iterations: int = 0
    cg_residual: float = 0.0
    gxy_nnz_estimate: int | None = None
    reason: str = ""
    linear_baseline_rmse: float | None = None
    selection: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)

    # to_dict(): the scalars, then the two derived ones, then the ridge selection and timings
    _dict_fields = ("backend", "n_samples", "gram_nnz", "n_neighbors", "neighbour_factor", "regularization", "jitter",
                    "factor_nnz", "predicted_factor_nnz", "factor_flops", "condition_number", "condition_method",
                    "cg_iterations", "cg_residual", "gxy_nnz_estimate", "reason", "linear_baseline_rmse",
                    "mean_neighbors", "fill", "selection", "timings")

    @property
    def mean_neighbors(self) -> float:
        """Mean nonzeros per row of ``G``."""
        return self.gram_nnz / max(self.n_samples, 1)

    @property
    def fill(self) -> float:
        """``nnz(L) / nnz(tril G)`` (NaN without a factor)."""
        tril = 0.5 * (self.gram_nnz + self.n_samples)
        return float("nan") if self.factor_nnz is None else self.factor_nnz / tril

    def summary(self) -> str:
        """One line: backend, sizes, fill, conditioning, time."""
        fac = (f"factor nnz {self.factor_nnz:.4g} (fill {self.fill:.3g})" if self.factor_nnz is not None
               else f"CG ({self.cg_iterations} iterations, residual {self.cg_residual:.2g}; {self.reason})")
        return (f"sparse ({self.backend}) m = {self.n_samples}: G nnz {self.gram_nnz:.4g} "
                f"({self.mean_neighbors:.1f} per row), {fac}, cond {self.condition_number:.3g} "
                f"({self.condition_method}); {self.timings.get('total_s', float('nan')):.2f} s")


# ----------------------------------------------------------- CHOLMOD's symbolic analysis
class _CSparse(ctypes.Structure):
    _fields_ = [("nrow", ctypes.c_size_t), ("ncol", ctypes.c_size_t), ("nzmax", ctypes.c_size_t),
                ("p", ctypes.c_void_p), ("i", ctypes.c_void_p), ("nz", ctypes.c_void_p), ("x", ctypes.c_void_p),
                ("z", ctypes.c_void_p), ("stype", ctypes.c_int), ("itype", ctypes.c_int), ("xtype", ctypes.c_int),
                ("dtype", ctypes.c_int), ("sorted", ctypes.c_int), ("packed", ctypes.c_int)]


class _CFactor(ctypes.Structure):                       # the leading members of cholmod_factor
    _fields_ = [("n", ctypes.c_size_t), ("minor", ctypes.c_size_t), ("Perm", ctypes.c_void_p),
                ("ColCount", ctypes.c_void_p), ("IPerm", ctypes.c_void_p)]


def _libcholmod():
    name = ctypes.util.find_library("cholmod")
    try:
        lib = ctypes.CDLL(name or "libcholmod.so.3")
    except OSError:
        return None
    lib.cholmod_analyze.restype = ctypes.POINTER(_CFactor)
    return lib


def cholmod_symbolic(A):
    """CHOLMOD's symbolic analysis of the pattern of ``A``: ``(nnz(L), sum of column counts squared)``.

    ``cholmod_analyze`` (the call scikit-sparse's ``analyze`` makes, with the same default ordering)
    through the shared library; its column counts give the factor's size *before* the numeric
    factorisation, which scikit-sparse does not expose. ``None`` if the library cannot be loaded.
    """
    lib = _libcholmod() if analyze is not None else None
    if lib is None:
        return None
    L = sp.tril(A, format="csc")
    L.sort_indices()
    p, i = np.ascontiguousarray(L.indptr, np.int32), np.ascontiguousarray(L.indices, np.int32)
    common = ctypes.create_string_buffer(1 << 16)       # larger than cholmod_common
    lib.cholmod_start(common)
    try:
        S = _CSparse(L.shape[0], L.shape[1], L.nnz, p.ctypes.data, i.ctypes.data, None, None, None,
                     -1, 0, 0, 0, 1, 1)                 # lower triangle, int indices, pattern only
        F = lib.cholmod_analyze(ctypes.byref(S), common)
        if not F:
            return None
        cc = np.ctypeslib.as_array(ctypes.cast(F.contents.ColCount, ctypes.POINTER(ctypes.c_int32)),
                                   (int(F.contents.n),)).astype(np.float64)
        lib.cholmod_free_factor(ctypes.byref(F), common)
    finally:
        lib.cholmod_finish(common)
    return int(cc.sum()), float(np.sum(cc * cc))


class SparseSystem:
    """``H = G + shift I`` for a sparse symmetric ``G``, and solves with it.

    ``backend="auto"``: CHOLMOD if scikit-sparse is installed and the predicted factor is within
    ``FACTOR_BUDGET_BYTES`` and ``FACTOR_FLOP_BUDGET``, else CG; ``reason`` says which and why. The
    symbolic analysis is kept, so :meth:`factor` at another shift is a numeric factorisation only.
    """

    def __init__(self, G, backend: str = "auto"):
        self.G = sp.csc_matrix(G)
        self.m = self.G.shape[0]
        self.reason, self.predicted = "", None
        if backend == "auto":
            if analyze is None:
                backend, self.reason = "cg", "scikit-sparse (CHOLMOD) is not installed"
            else:
                self.predicted = cholmod_symbolic(self.G)
                if self.predicted is not None:
                    nnz, flops = self.predicted
                    if 12 * nnz > FACTOR_BUDGET_BYTES or flops > FACTOR_FLOP_BUDGET:
                        backend = "cg"
                        self.reason = (f"CHOLMOD's analysis predicts a factor of {nnz:.3g} nonzeros "
                                       f"({12 * nnz / 2 ** 20:.0f} MB) and {flops:.3g} flops, over the budget "
                                       f"({FACTOR_BUDGET_BYTES / 2 ** 20:.0f} MB, {FACTOR_FLOP_BUDGET:.3g} flops)")
                backend = "cholmod" if backend == "auto" else backend
        if backend not in ("cholmod", "cg"):
            raise ValueError(f"backend must be 'auto', 'cholmod' or 'cg'; got {backend!r}")
        if backend == "cholmod" and analyze is None:
            raise ImportError("backend='cholmod' needs scikit-sparse: pip install 'kncontrol[sparse]'")
        self.backend = backend
        self._symbolic = analyze(self.G) if backend == "cholmod" else None
        self.shift = self.jitter = None
        self.cg_iterations, self.cg_residual = 0, 0.0

    def factor(self, shift: float) -> "SparseSystem":
        """Factorise (CHOLMOD) or set up (CG) ``G + shift I``; a jitter is added if CHOLMOD needs one."""
        self.shift, self.jitter = float(shift), 0.0
        if self.backend == "cg":
            self.H = (self.G + self.shift * sp.eye(self.m, format="csc")).tocsr()
            d = self.H.diagonal()
            self._precond = spla.LinearOperator(self.H.shape, matvec=lambda x: x / d if x.ndim == 1 else x / d[:, None])
            return self
        base = float(np.mean(np.abs(self.G.diagonal()))) + self.shift
        for e in (None, *_JITTERS):
            self.jitter = 0.0 if e is None else base * 10.0 ** e
            try:
                self._symbolic.cholesky_inplace(self.G, beta=self.shift + self.jitter)
                return self
            except CholmodNotPositiveDefiniteError:
                continue
        raise SolverError(f"G + {self.shift:.3g} I is not positive definite even with a jitter of {self.jitter:.3g} "
                          "(CHOLMOD); increase regularization")

    @property
    def factor_nnz(self):
        return int(self._symbolic.L().nnz) if self.backend == "cholmod" else None

    def solve(self, B, x0=None, strict: bool = False) -> np.ndarray:
        """``H^{-1} B`` for ``B`` of shape ``(m,)`` or ``(m, k)`` (dense or sparse); dense result.

        CG: each column to the relative residual ``CG_RTOL`` within ``CG_MAXITER`` iterations; one that
        does not converge raises :class:`~kncontrol.SolverError` if ``strict``, else warns (with its
        residual and iteration count).
        """
        B = B.toarray() if sp.issparse(B) else np.asarray(B, dtype=float)
        if self.backend == "cholmod":
            return self._symbolic(B)
        cols = B.reshape(self.m, -1)
        out = np.empty_like(cols)
        for j in range(cols.shape[1]):
            it = [0]
            x, info = spla.cg(self.H, cols[:, j], x0=None if x0 is None else x0.reshape(self.m, -1)[:, j],
                              rtol=CG_RTOL, maxiter=CG_MAXITER, M=self._precond,
                              callback=lambda _: it.__setitem__(0, it[0] + 1))
            nb = float(np.linalg.norm(cols[:, j]))
            res = float(np.linalg.norm(self.H @ x - cols[:, j]) / nb) if nb > 0 else 0.0
            self.cg_iterations, self.cg_residual = max(self.cg_iterations, it[0]), max(self.cg_residual, res)
            if info != 0:
                msg = (f"conjugate gradients on G + {self.shift:.3g} I did not converge: relative residual {res:.3g} "
                       f"after {it[0]} iterations (tolerance {CG_RTOL:g}, limit {CG_MAXITER}); a larger "
                       "regularization, a smaller n_neighbors or scikit-sparse's CHOLMOD would help")
                if strict:
                    raise SolverError(msg)
                warnings.warn(msg, RuntimeWarning, stacklevel=3)
            out[:, j] = x
        return out.reshape(B.shape)

    def condition(self):
        """``(estimate, method)``: Lanczos on ``H`` and ``H^{-1}`` (CHOLMOD), else ``||H||_1 / shift``."""
        H = (self.G + (self.shift + self.jitter) * sp.eye(self.m, format="csc"))
        bound = float(abs(H).sum(axis=0).max()) / (self.shift + self.jitter)
        if self.backend != "cholmod" or self.m < 3:
            return bound, "bound"
        try:
            top = spla.eigsh(H, k=1, which="LA", tol=1e-3, maxiter=2000, return_eigenvectors=False)[0]
            inv = spla.LinearOperator(H.shape, matvec=lambda x: self._symbolic(x), dtype=float)
            low = spla.eigsh(inv, k=1, which="LA", tol=1e-3, maxiter=2000, return_eigenvectors=False)[0]
            return float(top * low), "lanczos"
        except spla.ArpackNoConvergence:                 # pragma: no cover - clustered spectra
            return bound, "bound"


def holdout_ridge(G, Y, shifts_of, grid, seed: int, backend: str):
    """The ridge of ``grid`` with the smallest held-out one-step RMSE, and every score.

    A seeded ``HOLDOUT_FRACTION`` of the rows is held out; the fit on the others (``G_FF``) predicts them
    through ``G_HF`` (their rows of ``G``: the product-kernel features of data points). ``shifts_of(beta,
    m_fit)`` is the diagonal shift. The symbolic analysis of ``G_FF`` is made once; ridges are tried
    from the largest, and on the CG backend the search stops at the first that does not converge.
    """
    m = G.shape[0]
    n_h = max(1, int(round(HOLDOUT_FRACTION * m)))
    held = np.zeros(m, dtype=bool)
    held[np.random.default_rng([seed, 1]).choice(m, n_h, replace=False)] = True
    G = sp.csr_matrix(G)
    GFF, GHF = G[~held][:, ~held], G[held][:, ~held]
    system = SparseSystem(GFF, backend)
    scores = {}
    for beta in sorted(grid, reverse=True):
        try:
            coef = system.factor(shifts_of(beta, m - n_h)).solve(Y[~held], strict=True)
        except SolverError:
            scores[beta] = float("inf")
            if system.backend == "cg":
                break
            continue
        scores[beta] = float(np.sqrt(np.mean(np.sum((GHF @ coef - Y[held]) ** 2, axis=1))))
    best = min(scores, key=scores.get)
    if not np.isfinite(scores[best]):
        raise SolverError(f"no ridge of {sorted(grid)} gave a solvable hold-out system ({system.backend}); "
                          "use larger regularization_grid values")
    return best, scores


def linear_baseline_rmse(X, W, Y, seed: int) -> float:
    """Held-out one-step RMSE of least squares of ``y`` on ``[1, x, w, x w^T]`` (the rows of :func:`holdout_ridge`).

    A bilinear model: exact for a linear plant under linear feedback ``u = K(w) x`` with ``K`` affine
    in ``w``. A kernel model that predicts worse than it on held-out data is not to be trusted.
    """
    m = X.shape[0]
    held = np.zeros(m, dtype=bool)
    held[np.random.default_rng([seed, 1]).choice(m, max(1, int(round(HOLDOUT_FRACTION * m))), replace=False)] = True
    F = np.hstack([np.ones((m, 1)), X, W, (X[:, :, None] * W[:, None, :]).reshape(m, -1)])
    coef = np.linalg.lstsq(F[~held], Y[~held], rcond=None)[0]
    return float(np.sqrt(np.mean(np.sum((F[held] @ coef - Y[held]) ** 2, axis=1))))


def timer():
    """Seconds since the call, as a callable."""
    t0 = time.perf_counter()
    return lambda: time.perf_counter() - t0
