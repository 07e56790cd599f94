r"""Nyström (Falkon-style) estimate of the Koopman–Nemytskii and input–state operators.

The dense estimate (:mod:`kncontrol.learning.edmd`, algorithms.md §2) factorises the
``m x m`` matrix :math:`G + m\beta I`. Here the estimator is restricted to the span of
``M << m`` kernel sections at *centres* :math:`z_c = (x_c, w_c)`, ``c in C``, chosen
among the data. With the product kernel :math:`\bar k = \kappa \varkappa`,

* :math:`K_{mC} = (K_X)_{:, C} \circ (K_W)_{:, C}` (``m x M``), :math:`K_{CC}` (``M x M``),
* the one-step kernel ridge regression over that span (the ``1/m``-normalised loss
  plus :math:`\beta \|f\|^2`) has the normal equations
  :math:`(K_{mC}^\top K_{mC} + m\beta K_{CC})\, a = K_{mC}^\top Y`, so with
  :math:`A = (K_{mC}^\top K_{mC} + m\beta K_{CC})^{-1}` the coefficients over the data are
  :math:`\alpha(x, w) = K_{mC} A\, k_C(x, w)`, :math:`k_C(x, w) = \kappa(X_C, x) \circ \varkappa(W_C, w)`;
* readout :math:`C = Y^\top K_{mC} A` (``n x M``) and multi-step propagator
  :math:`P = G_{X_C Y} K_{mC} A` (``M x M``), :math:`G_{X_C Y}[c, i] = \kappa(x_c, y_i)`.

The recursion :math:`b^{t+1} = P_{SS}(k_S \circ b^t)`, :math:`\hat x = C_{:,S}(k_S \circ b^t)`
is then the dense one with the centres in the place of the data.

Numerics: with :math:`K_{CC} = L L^\top` (Cholesky, jitter fallback; the factor Falkon uses in
its preconditioner, Rudi et al. 2017, here for a direct solve instead of conjugate gradients) the
Nyström features are :math:`\Phi = K_{mC} L^{-\top}` (``m x M``), and

.. math:: A = L^{-\top} S^{-1} L^{-1}, \qquad S = \Phi^\top \Phi + m\beta I,

so :math:`C^\top = L^{-\top} S^{-1} \Phi^\top Y` and
:math:`P^\top = L^{-\top} S^{-1} (G_{X_C Y}\Phi)^\top`. The data are visited in row blocks;
only :math:`\Phi^\top\Phi`, :math:`\Phi^\top Y` and :math:`G_{X_C Y}\Phi` (all ``M x M`` or
``M x n``) are accumulated, so memory is :math:`O(M^2 + bM)` for blocks of ``b`` rows and no
``m x m`` (nor ``m x M``) array is formed. Time: :math:`O(mM^2 + M^3)` flops and ``3 m M``
kernel evaluations. Solving with :math:`S` (condition at most :math:`1 + \lambda_{\max}(G)/(m\beta)`,
as :math:`\Phi\Phi^\top \preceq G`) avoids the explicit inverse the dense path multiplies by;
kooplearn's Nyström estimators (Meanti et al. 2023) take eigen-decompositions instead. At
``M = m`` this is the dense estimate (:math:`K_{mC} A = \Theta`).

Centres come from a pivoted Cholesky factorisation of the product kernel on a seeded
candidate subsample: ``"greedy"`` (largest residual first: quasi-uniform centres and a
well-conditioned :math:`K_{CC}`), ``"rpcholesky"`` (randomly pivoted, Chen et al. 2023,
pivots drawn with probability proportional to the residual diagonal) or ``"uniform"``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla

from kncontrol._linalg import PIVOT_RTOL, cholesky_with_jitter, pivoted_cholesky  # noqa: F401 (re-exported)
from kncontrol._results import Result
from kncontrol._validation import as_array, check_finite, check_positive
from kncontrol.learning.reduced_rank import ReducedRankFit, check_rank, reduced_rank_nystrom

__all__ = ["NystromFit", "CENTER_METHODS", "SOLVERS", "pivoted_cholesky", "select_centers",
           "nystrom_fit", "nystrom_readout", "nystrom_coefficients", "choose_centers", "centre_factor",
           "held_out_rows", "new_accumulators", "accumulate_blocks", "solve_system", "hold_out_coefficients",
           "held_out_squares", "ridge_scores", "take_rows", "rows_per_block"]

CENTER_METHODS = ("greedy", "rpcholesky", "uniform")
#: entries of one ``(rows x M)`` block of the streaming pass (2 MB of float64)
BLOCK_ELEMENTS = 1 << 18
#: default candidate pool of the pivoted Cholesky, per centre (see :func:`select_centers`)
CANDIDATES_PER_CENTER = 10
#: the ``solver`` options of the kernel-EDMD estimators
SOLVERS = ("dense", "nystrom", "sparse", "auto")
#: solver="auto" uses the Nyström estimate above this many samples (the dense fit is O(m^3) time and
#: O(m^2) memory; timings: docs/performance.md, "Large m", and comparisons/benchmarks/scale.py)
AUTO_NYSTROM_ABOVE = 5000
#: centres when n_centers is None (fit O(m M^2), evaluation O(M^2) per policy and step)
DEFAULT_N_CENTERS = 1000
#: solver="nystrom" also searches 2x, 4x, 8x and 16x the largest scale factor (see KernelEDMD, ``solver``):
#: the leave-one-out optimum of a wide, low-rank kernel can lie beyond two doublings (the quadruple
#: tank's figures before and after: docs/performance.md, "Large m").
NYSTROM_EXTRA_DOUBLINGS = 4


@dataclass(frozen=True)
class NystromFit(Result):
    """The Nyström estimate: centres, readout ``C``, propagator ``P`` and their factors.

    Attributes
    ----------
    centers_x, centers_w : ndarray, shapes ``(M, n_x)`` and ``(M, n_w)``
        The centres :math:`(x_c, w_c)`, in the order in which they were chosen.
    center_indices : ndarray of int, shape ``(M,)``
        Their rows in the data.
    C : ndarray, shape ``(n_y, M)``
        Readout :math:`Y^\\top K_{mC} A`.
    P : ndarray, shape ``(M, M)``
        Propagator :math:`G_{X_C Y} K_{mC} A`.
    A : ndarray, shape ``(M, M)``
        :math:`(K_{mC}^\\top K_{mC} + m\\beta K_{CC})^{-1}` (symmetric).
    readouts : ndarray, shape ``(M, q)``, or None
        :math:`A K_{mC}^\\top g(Y)` for the extra observable values given to the fit.
    kcc_factor : ndarray, shape ``(M, M)``
        Lower Cholesky factor ``L`` of :math:`K_{CC}` (+ ``kcc_jitter`` I).
    system_factor : ndarray, shape ``(M, M)``
        Lower Cholesky factor of :math:`S = \\Phi^\\top\\Phi + m\\beta I` (+ ``jitter`` I).
    regularization : float
        :math:`\\beta` as given.
    jitter, kcc_jitter : float
        Diagonal shifts the two factorisations needed (0 if none).
    pivot_residual : float
        Relative trace residual :math:`\\operatorname{tr}(K - \\Phi\\Phi^\\top)/\\operatorname{tr} K` of the
        pivoted Cholesky on the candidates (``nan`` for ``"uniform"``).
    trace_residual : float
        The same over all data: :math:`1 - \\|\\Phi\\|_F^2 / \\operatorname{tr} G`.
    condition_kcc, condition_system : float
        1-norm condition estimates (LAPACK ``pocon``) of :math:`K_{CC}` and ``S``.
    kmc_sparsity : float
        Share of exact zeros in :math:`K_{mC}` (compact supports).
    validation : dict
        Held-out one-step RMSE of each candidate ridge (``betas`` of :func:`nystrom_fit`), or empty.
    reduced_rank : ReducedRankFit or None
        With ``reduced_rank=r`` (:mod:`~kncontrol.learning.reduced_rank`): the kept singular values.
    propagator_factors : tuple or None
        ``(U, V)`` with ``P = U @ V.T`` exactly (``M x r`` each), with ``reduced_rank``.
    n_samples : int
        ``m``.
    method : str
        The centre rule.
    timings : dict
        Seconds spent choosing centres, in the streaming pass, in the ``M x M`` solves, in total.
    """

    centers_x: np.ndarray
    centers_w: np.ndarray
    center_indices: np.ndarray
    C: np.ndarray
    P: np.ndarray
    A: np.ndarray
    readouts: np.ndarray | None
    kcc_factor: np.ndarray = field(repr=False)
    system_factor: np.ndarray = field(repr=False)
    regularization: float = 0.0
    jitter: float = 0.0
    kcc_jitter: float = 0.0
    pivot_residual: float = float("nan")
    trace_residual: float = float("nan")
    condition_kcc: float = float("nan")
    condition_system: float = float("nan")
    kmc_sparsity: float = float("nan")
    n_samples: int = 0
    method: str = "greedy"
    timings: dict = field(default_factory=dict)
    validation: dict = field(default_factory=dict)
    reduced_rank: ReducedRankFit | None = None
    propagator_factors: tuple | None = field(default=None, repr=False)

    # to_dict(): scalar diagnostics (the arrays stay on the object)
    _dict_fields = ("n_centers", "n_samples", "method", "regularization", "jitter", "kcc_jitter", "pivot_residual",
                    "trace_residual", "condition_kcc", "condition_system", "kmc_sparsity", "validation",
                    "reduced_rank", "timings")

    @property
    def n_centers(self) -> int:
        """``M``."""
        return int(self.center_indices.size)

    def summary(self) -> str:
        """One line: sizes, residuals, conditioning and time."""
        t = self.timings
        return (f"Nyström ({self.method}) M = {self.n_centers} of m = {self.n_samples}: trace residual "
                f"{self.trace_residual:.2e}, cond(K_CC) {self.condition_kcc:.2e}, cond(S) "
                f"{self.condition_system:.2e}, jitter {self.jitter:.2g}/{self.kcc_jitter:.2g}; "
                f"{t.get('total_s', float('nan')):.2f} s (centres {t.get('centers_s', float('nan')):.2f}, "
                f"pass {t.get('pass_s', float('nan')):.2f}, solve {t.get('solve_s', float('nan')):.2f})")


# ------------------------------------------------------------------ helpers
def _product_column(kx, kw, X, W, p: int) -> np.ndarray:
    return kx.gram(X, X[p:p + 1])[:, 0] * kw.gram(W, W[p:p + 1])[:, 0]


def _product_gram(kx, kw, X, W, XC, WC) -> np.ndarray:
    K = kx.gram(X, XC)
    K *= kw.gram(W, WC)
    return K


def _condition(L: np.ndarray, A: np.ndarray) -> float:
    """1-norm condition estimate of SPD ``A`` from its lower Cholesky factor (``dpocon``)."""
    rcond, info = sla.lapack.dpocon(L, float(np.max(np.sum(np.abs(A), axis=0))), uplo="L")
    return float(1.0 / rcond) if info == 0 and rcond > 0 else float("inf")


def rows_per_block(n_centers: int, block_elements: int) -> int:
    return max(1, int(block_elements) // max(1, n_centers))


def take_rows(arrays, idx) -> list:
    """The rows ``idx`` of each array, in memory (lazy dask arrays are read, chunk by chunk)."""
    if all(isinstance(a, np.ndarray) for a in arrays):
        return [a[idx] for a in arrays]
    import dask

    return list(dask.compute(*[a[idx] for a in arrays], scheduler="sync"))


def _check_data(X, W, Y=None):
    if not isinstance(X, np.ndarray) and hasattr(X, "chunks"):
        # lazy rows (dask): checked for finiteness when opened for the fit; only the shapes here
        if X.ndim != 2 or W.ndim != 2 or X.shape[0] != W.shape[0] or (Y is not None and Y.shape[0] != X.shape[0]):
            raise ValueError(f"X, W (and Y) must be 2-D with one row per sample; got shapes {X.shape} and {W.shape}")
        return X, W, Y
    X = check_finite(as_array(X, "X"), "X")
    W = check_finite(as_array(W, "W"), "W")
    if X.ndim != 2 or W.ndim != 2 or X.shape[0] != W.shape[0]:
        raise ValueError(f"X and W must be 2-D with one row per sample; got shapes {X.shape} and {W.shape}")
    if Y is not None:
        Y = check_finite(as_array(Y, "Y"), "Y")
        if Y.ndim != 2 or Y.shape[0] != X.shape[0]:
            raise ValueError(f"Y must be 2-D with {X.shape[0]} rows (one per sample); got shape {Y.shape}")
    return X, W, Y


# ------------------------------------------------------------ centre choice
def select_centers(X, W, kx, kw, n_centers: int, method: str = "greedy", n_candidates: int | None = None,
                   seed: int = 0):
    """Choose centres among the rows of ``(X, W)`` for the product kernel ``kx * kw``.

    Parameters
    ----------
    X, W : ndarray, shapes ``(m, n_x)`` and ``(m, n_w)``
    kx, kw : kernels with ``gram`` and ``diag`` (e.g. :class:`~kncontrol.kernels.RadialKernel`).
    n_centers : int
        ``M`` (at most ``m``). Fewer are returned if the residual vanishes first
        (pivot below ``PIVOT_RTOL`` times the largest diagonal).
    method : ``"greedy"``, ``"rpcholesky"`` or ``"uniform"``.
    n_candidates : int, optional
        Size of the seeded candidate subsample the factorisation runs on (default
        ``min(m, max(CANDIDATES_PER_CENTER M, 4000))``); the cost is ``O(n_candidates M^2)``.
        A smaller pool gives worse centres and larger lifted cost errors, a larger one no better
        (the pool sizes compared: ``docs/performance.md``, "Large m").
    seed : int
        Seeds the candidate subsample and the random pivots.

    Returns
    -------
    indices : ndarray of int, shape ``(M',)``
        Rows of the data, in pivot order.
    residual : float
        Relative trace residual on the candidates (``nan`` for ``"uniform"``).

    Examples
    --------
    Greedy pivoting on the 1-D kernel picks the point farthest from those already chosen:

    >>> from kncontrol.kernels import RadialKernel
    >>> X = np.array([[0.0], [0.1], [1.0], [0.55]])
    >>> k = RadialKernel(dim=1, k=1, scale=2.0)
    >>> one = RadialKernel(dim=1, k=1, scale=1.0)
    >>> idx, res = select_centers(X, np.zeros((4, 1)), k, one, 3)
    >>> idx.tolist()
    [0, 2, 3]
    """
    if method not in CENTER_METHODS:
        raise ValueError(f"method must be one of {CENTER_METHODS}; got {method!r}")
    X, W, _ = _check_data(X, W)
    m = X.shape[0]
    M = int(check_positive(n_centers, "n_centers", integer=True))
    if M > m:
        raise ValueError(f"n_centers must be at most the number of samples ({m}); got {M}")
    rng = np.random.default_rng(seed)
    if method == "uniform":
        return np.sort(rng.choice(m, M, replace=False)), float("nan")
    pool = max(CANDIDATES_PER_CENTER * M, 4000)
    nc = min(m, pool) if n_candidates is None else int(check_positive(n_candidates, "n_candidates", integer=True))
    if nc < M:
        raise ValueError(f"n_candidates must be at least n_centers ({M}); got {nc}")
    cand = np.arange(m) if nc >= m else np.sort(rng.choice(m, nc, replace=False))
    Xc, Wc = take_rows((X, W), cand)
    diag = np.asarray(kx.diag(Xc), float) * np.asarray(kw.diag(Wc), float)
    _, piv, residual = pivoted_cholesky(diag, lambda p: _product_column(kx, kw, Xc, Wc, p), M, method, rng)
    return cand[piv], residual


# ------------------------------------------------------------------- fit
def nystrom_fit(X, W, Y, kx, kw, beta: float, n_centers: int | None = None, seed: int = 0,
                method: str = "greedy", centers=None, n_candidates: int | None = None,
                observables=None, block_elements: int = BLOCK_ELEMENTS, betas=None,
                validation_fraction: float = 0.1, reduced_rank: int | None = None) -> NystromFit:
    """Nyström estimate of the one-step regression ``(x, w) -> y`` and of its propagator.

    Parameters
    ----------
    X, W, Y : ndarray, shapes ``(m, n_x)``, ``(m, n_w)``, ``(m, n_y)``
        States, second inputs (policy parameters or actions) and successors.
    kx, kw : state kernel and second kernel (``gram``, ``diag``); ``kx`` also gives
        :math:`G_{X_C Y}`, so ``n_y == n_x`` for the propagator to be meaningful.
    beta : float
        :math:`\\beta >= 0` of the ``1/m``-normalised ridge, as in the dense ``Theta``.
    n_centers : int
        ``M``; required unless ``centers`` is given.
    seed : int
        Seeds the centre choice.
    method : ``"greedy"``, ``"rpcholesky"`` or ``"uniform"`` (see :func:`select_centers`).
    centers : array of int, optional
        Explicit centre rows (then ``method`` and ``n_centers`` are not used).
    n_candidates : int, optional
        Candidate subsample of the pivoted Cholesky.
    observables : ndarray, shape ``(m, q)``, optional
        Values ``g(y_i)`` of extra observables; their readouts
        :math:`A K_{mC}^\\top g(Y)` are returned in ``readouts``.
    block_elements : int
        Entries of one ``(rows x M)`` block of the streaming pass.
    betas : sequence of float, optional
        Candidate ridges: each is fitted on the data without a seeded hold-out share
        ``validation_fraction`` (rows ``np.random.default_rng([seed, 1]).choice(m, round(fraction m),
        replace=False)``; from the same pass, ``F`` and ``B`` of the two parts kept apart) and
        scored by its one-step RMSE on the held-out rows (a second pass over those rows only); the
        best is refitted on all data (``beta`` is then not used). The scores are in ``validation``.
    validation_fraction : float
        Held-out share for ``betas``.
    reduced_rank : int, optional
        ``r``: the reduced-rank regression of Kostic et al. over the centres' span
        (:func:`~kncontrol.learning.reduced_rank.reduced_rank_nystrom`, the output Gram sketched on
        the centres' successors), instead of the ridge solution: ``S^{-1}`` becomes
        :math:`V_r V_r^\top`, and ``P = U V^T`` exactly (``propagator_factors``). The ridge is chosen
        (``betas``) by the ridge solution's hold-out score. At ``r = M`` with every sample a centre
        it is the dense reduced-rank regression.

    Returns
    -------
    NystromFit

    Examples
    --------
    With every sample a centre, the Nyström readout is the dense ``Y^T Theta``:

    >>> from kncontrol.kernels import RadialKernel
    >>> rng = np.random.default_rng(0)
    >>> X, W = rng.uniform(-1, 1, (40, 1)), rng.uniform(-1, 1, (40, 1))
    >>> Y = np.sin(X) + 0.1 * W
    >>> kx, kw = RadialKernel(dim=1, k=1, scale=0.7), RadialKernel(dim=1, k=1, scale=0.9)
    >>> fit = nystrom_fit(X, W, Y, kx, kw, beta=1e-4, centers=np.arange(40))
    >>> G = kx.gram(X) * kw.gram(W)
    >>> Theta = np.linalg.inv(G + 40 * 1e-4 * np.eye(40))
    >>> bool(np.allclose(fit.C, Y.T @ Theta, atol=1e-9)), bool(np.allclose(fit.P, kx.gram(X, Y) @ Theta, atol=1e-9))
    (True, True)
    """
    t0 = time.perf_counter()
    X, W, Y = _check_data(X, W, Y)
    m = X.shape[0]
    beta = float(check_positive(beta, "beta", strict=False))
    Gv = None
    rr = None if reduced_rank is None else check_rank(reduced_rank, m, "reduced_rank")
    if observables is not None:
        Gv = check_finite(as_array(observables, "observables"), "observables")
        Gv = Gv[:, None] if Gv.ndim == 1 else Gv
        if Gv.ndim != 2 or Gv.shape[0] != m:
            raise ValueError(f"observables must have {m} rows (one per sample); got shape {Gv.shape}")
    idx, method, p_res = choose_centers(X, W, kx, kw, n_centers, method, centers, n_candidates, seed)
    t1 = time.perf_counter()
    XC, WC = X[idx], W[idx]
    L, kcc_jitter, cond_kcc = centre_factor(kx, kw, XC, WC)

    # streaming pass: F = Phi^T Phi, B = Phi^T [Y, g(Y)], Q = G_{X_C Y} Phi (F, B of held-out rows apart)
    grid, held = held_out_rows(m, betas, validation_fraction, seed)
    V = Y if Gv is None else np.hstack([Y, Gv])
    acc = new_accumulators(idx.size, V.shape[1], rr is not None)
    rows = rows_per_block(idx.size, block_elements)
    accumulate_blocks(acc, kx, kw, L, XC, WC, Y[idx], X, W, V, Y, held, rows)
    validation = {}
    if held.any():
        F0 = np.tril(acc["F"][0]) + np.tril(acc["F"][0], -1).T
        beta, validation = _hold_out_beta(F0, acc["B"][0][:, : Y.shape[1]], m - int(held.sum()), grid, L, kx, kw,
                                          XC, WC, X[held], W[held], Y[held], block_elements)
    elif grid is not None:
        beta = grid[0]
    t2 = time.perf_counter()
    return solve_system(acc, beta, L, kx, Y[idx], rr, n_y=Y.shape[1], has_observables=Gv is not None,
                        centers=(XC, WC, idx), m=m, method=method, p_res=p_res, kcc=(kcc_jitter, cond_kcc),
                        validation=validation, times=(t0, t1, t2))


def choose_centers(X, W, kx, kw, n_centers, method, centers, n_candidates, seed):
    """The centre rows ``(indices, method, pivot residual)``: ``centers`` checked, or :func:`select_centers`."""
    m = X.shape[0]
    if centers is not None:
        idx = np.asarray(centers)
        if idx.ndim != 1 or idx.size == 0 or not np.issubdtype(idx.dtype, np.integer):
            raise TypeError(f"centers must be a non-empty 1-D array of row indices; got {centers!r}")
        if idx.min() < 0 or idx.max() >= m or np.unique(idx).size != idx.size:
            raise ValueError(f"centers must be distinct rows in [0, {m}); got min {idx.min()}, max {idx.max()}, "
                             f"{idx.size - np.unique(idx).size} repeated")
        return idx, "given", float("nan")
    if n_centers is None:
        raise TypeError("nystrom_fit needs n_centers (or explicit centers)")
    idx, p_res = select_centers(X, W, kx, kw, n_centers, method, n_candidates, seed)
    return idx, method, p_res


def centre_factor(kx, kw, XC, WC):
    """``(L, jitter, condition)``: the lower Cholesky factor of the centres' Gram ``K_CC`` (jitter fallback)."""
    KCC = _product_gram(kx, kw, XC, WC, XC, WC)
    KCC = 0.5 * (KCC + KCC.T)
    (L, _), kcc_jitter = cholesky_with_jitter(KCC, what="the centres' Gram matrix K_CC")
    L = np.tril(L)
    return L, kcc_jitter, _condition(L, KCC + kcc_jitter * np.eye(XC.shape[0]))


def held_out_rows(m: int, betas, validation_fraction: float, seed: int):
    """``(grid, held)``: the candidate ridges (or ``None``) and the seeded hold-out mask over the ``m`` rows."""
    grid = None if betas is None else [float(check_positive(b, "betas", strict=False)) for b in betas]
    held = np.zeros(m, dtype=bool)
    if grid is not None and len(grid) > 1:
        n_v = int(round(float(validation_fraction) * m))
        if not 0 < n_v < m:
            raise ValueError(f"validation_fraction must leave 1 to {m - 1} of the {m} samples held out; "
                             f"got {validation_fraction!r}")
        held[np.random.default_rng([seed, 1]).choice(m, n_v, replace=False)] = True
    return grid, held


def new_accumulators(M: int, q: int, reduced: bool) -> dict:
    """Zero accumulators of the pass: ``F`` and ``B`` (fit rows, held-out rows), ``Q``, ``QY``, traces, zeros."""
    return {"F": [np.zeros((M, M), order="F"), np.zeros((M, M), order="F")],
            "B": [np.zeros((M, q)), np.zeros((M, q))], "Q": np.zeros((M, M)),
            "QY": np.zeros((M, M)) if reduced else None, "tr_g": 0.0, "tr_phi": 0.0, "n_zero": 0}


def accumulate_blocks(acc: dict, kx, kw, L, XC, WC, YC, X, W, V, Y, held, rows: int) -> dict:
    """Add the rows ``X, W, V, Y`` (with their hold-out mask) to the pass's accumulators, ``rows`` at a time.

    ``F += Phi_b^T Phi_b`` (lower triangle, ``dsyrk``), ``B += Phi_b^T V_b`` (fit and held-out rows
    apart), ``Q += G_{X_C Y_b} Phi_b``, ``QY += G_{Y_C Y_b} Phi_b`` (reduced rank), and the traces of
    ``G`` and ``Phi Phi^T``; ``Phi_b^T = L^{-1} K_{C b}``.
    """
    F, B = acc["F"], acc["B"]
    for s in range(0, X.shape[0], rows):
        sl = slice(s, s + rows)
        K = _product_gram(kx, kw, XC, WC, X[sl], W[sl])                       # (M, b) = K_Cb
        acc["n_zero"] += K.size - int(np.count_nonzero(K))
        PhiT = sla.solve_triangular(L, K, lower=True, check_finite=False)     # L^{-1} K_Cb
        h = held[sl]
        for part, cols in ((0, ~h), (1, h)) if h.any() else ((0, slice(None)),):
            Pc = PhiT[:, cols]
            if Pc.shape[1]:
                F[part] = sla.blas.dsyrk(1.0, Pc, beta=1.0, c=F[part], lower=1, overwrite_c=1)
                B[part] += Pc @ V[sl][cols]
        acc["Q"] += kx.gram(XC, Y[sl]) @ PhiT.T
        if acc["QY"] is not None:
            acc["QY"] += kx.gram(YC, Y[sl]) @ PhiT.T
        acc["tr_g"] += float(np.sum(np.asarray(kx.diag(X[sl])) * np.asarray(kw.diag(W[sl]))))
        acc["tr_phi"] += float(np.einsum("ij,ij->", PhiT, PhiT))
    return acc


def solve_system(acc, beta, L, kx, YC, rr, *, n_y, has_observables, centers, m, method, p_res, kcc,
                 validation, times) -> NystromFit:
    """The :class:`NystromFit` from the pass's accumulators: factor ``S = F + m beta I``, then ``C``, ``P``, ``A``."""
    t0, t1, t2 = times
    XC, WC, idx = centers
    M = idx.size
    S = np.tril(acc["F"][0]) + np.tril(acc["F"][0], -1).T + (np.tril(acc["F"][1]) + np.tril(acc["F"][1], -1).T)
    B, Q = acc["B"][0] + acc["B"][1], acc["Q"]
    S[np.diag_indices(M)] += m * beta
    (Ls, _), jitter = cholesky_with_jitter(S, what="the Nyström system Phi^T Phi + m beta I")
    Ls = np.tril(Ls)
    cond_s = _condition(Ls, S + jitter * np.eye(M))
    Lt = lambda Z: sla.solve_triangular(L, Z, lower=True, trans="T", check_finite=False)  # noqa: E731
    rr_fit, factors = None, None
    if rr is None:
        Sinv = lambda Z: sla.cho_solve((Ls, True), Z, check_finite=False)    # noqa: E731
    else:
        rr_fit = reduced_rank_nystrom(Ls, acc["QY"], kx.gram(YC), rr)
        Vr = rr_fit.right
        Sinv = lambda Z: Vr @ (Vr.T @ Z)                                       # noqa: E731
        factors = (np.ascontiguousarray(Q @ Vr), np.ascontiguousarray(Lt(Vr)))  # P = (Q V_r)(L^{-T} V_r)^T
    R = Lt(Sinv(B))                                                          # A K_mC^T [Y, g(Y)]
    PT = Lt(Sinv(Q.T))                                                       # (G_{X_C Y} K_mC A)^T
    Linv = sla.solve_triangular(L, np.eye(M), lower=True, check_finite=False)
    A = Lt(Sinv(Linv))
    A = 0.5 * (A + A.T)
    t3 = time.perf_counter()
    tr_g, tr_phi = acc["tr_g"], acc["tr_phi"]
    return NystromFit(
        centers_x=XC, centers_w=WC, center_indices=np.asarray(idx, dtype=np.intp), C=np.ascontiguousarray(R[:, :n_y].T),
        P=np.ascontiguousarray(PT.T), A=A, readouts=np.ascontiguousarray(R[:, n_y:]) if has_observables else None,
        kcc_factor=L, system_factor=Ls, regularization=beta, jitter=float(jitter), kcc_jitter=float(kcc[0]),
        pivot_residual=p_res, trace_residual=float(1.0 - tr_phi / tr_g) if tr_g > 0 else float("nan"),
        condition_kcc=kcc[1], condition_system=cond_s, kmc_sparsity=acc["n_zero"] / float(m * M), n_samples=m,
        method=method, validation=validation, reduced_rank=rr_fit, propagator_factors=factors,
        timings={"centers_s": t1 - t0, "pass_s": t2 - t1, "solve_s": t3 - t2, "total_s": t3 - t0})


def hold_out_coefficients(F, B, m_fit: int, grid) -> np.ndarray:
    """``[c_1 .. c_k]``, ``c = (F + m_fit beta I)^{-1} B`` for each ridge of ``grid``: ``(M, n_y k)``."""
    M = F.shape[0]
    coefs = []
    for b in grid:
        S = F.copy()
        S[np.diag_indices(M)] += m_fit * b
        (Ls, _), _ = cholesky_with_jitter(S, what="the Nyström system of the hold-out fit")
        coefs.append(sla.cho_solve((Ls, True), B, check_finite=False))
    return np.hstack(coefs)


def held_out_squares(Cs, n_grid: int, L, kx, kw, XC, WC, Xh, Wh, Yh, rows: int) -> np.ndarray:
    """Sum of squared one-step errors of each ridge's fit on the held-out rows ``(Xh, Wh, Yh)``: ``(n_grid,)``."""
    n_y = Yh.shape[1]
    sq = np.zeros(n_grid)
    for s in range(0, Xh.shape[0], rows):
        sl = slice(s, s + rows)
        PhiT = sla.solve_triangular(L, _product_gram(kx, kw, XC, WC, Xh[sl], Wh[sl]), lower=True,
                                    check_finite=False)
        pred = (PhiT.T @ Cs).reshape(-1, n_grid, n_y)
        sq += np.sum((pred - Yh[sl][:, None, :]) ** 2, axis=(0, 2))
    return sq


def _hold_out_beta(F, B, m_fit, grid, L, kx, kw, XC, WC, Xh, Wh, Yh, block_elements):
    """The ridge of ``grid`` with the smallest one-step RMSE on the held-out rows, and every score.

    Fitted on the other ``m_fit`` rows (``F``, ``B``): ``c = (F + m_fit beta I)^{-1} B`` predicts
    ``Phi_h c``; the held-out features are recomputed in one pass over those rows only.
    """
    Cs = hold_out_coefficients(F, B, m_fit, grid)
    sq = held_out_squares(Cs, len(grid), L, kx, kw, XC, WC, Xh, Wh, Yh, rows_per_block(F.shape[0], block_elements))
    return ridge_scores(grid, sq, Xh.shape[0])


def ridge_scores(grid, sq, n_held: int):
    """``(best ridge, {ridge: RMSE})`` from the held-out sums of squares."""
    rmse = np.sqrt(sq / max(n_held, 1))
    return float(grid[int(np.argmin(rmse))]), {float(b): float(e) for b, e in zip(grid, rmse)}


# ---------------------------------------------------- after the fit
def nystrom_readout(fit: NystromFit, X, W, values, kx, kw, block_elements: int = BLOCK_ELEMENTS) -> np.ndarray:
    """Readout :math:`A K_{mC}^\\top g(Y)` of observable values ``g(y_i)`` (``(m, q)``): shape ``(M, q)``.

    One streaming pass over the data ``(X, W)`` the fit was made from, in the factored form
    :math:`L^{-\\top} S^{-1}\\Phi^\\top g(Y)` (for ``g`` the identity this is ``fit.C.T``).
    """
    X, W, _ = _check_data(X, W)
    G = check_finite(as_array(values, "values"), "values")
    G = G[:, None] if G.ndim == 1 else G
    if G.ndim != 2 or G.shape[0] != X.shape[0] or X.shape[0] != fit.n_samples:
        raise ValueError(f"values must have one row per sample of the fit ({fit.n_samples}); got shape {G.shape} "
                         f"for {X.shape[0]} samples")
    L, M = fit.kcc_factor, fit.n_centers
    B = np.zeros((M, G.shape[1]))
    for sl, Xb, Wb in _data_blocks(X, W, rows_per_block(M, block_elements)):
        K = _product_gram(kx, kw, fit.centers_x, fit.centers_w, Xb, Wb)
        B += sla.solve_triangular(L, K, lower=True, check_finite=False) @ G[sl]
    Z = sla.cho_solve((fit.system_factor, True), B, check_finite=False)
    return sla.solve_triangular(L, Z, lower=True, trans="T", check_finite=False)


def nystrom_coefficients(fit: NystromFit, X, W, Xq, Wq, kx, kw,
                         block_elements: int = BLOCK_ELEMENTS) -> np.ndarray:
    """One-step coefficients over the data, :math:`\\alpha = K_{mC} A k_C(x, w)`, for paired query rows: ``(n, m)``.

    ``(X, W)`` are the data the fit was made from; the output is ``n x m`` (the caller's size).
    """
    X, W, _ = _check_data(X, W)
    Xq, Wq, _ = _check_data(Xq, Wq)
    kq = _product_gram(kx, kw, fit.centers_x, fit.centers_w, Xq, Wq)            # (M, n)
    U = sla.solve_triangular(fit.kcc_factor, kq, lower=True, check_finite=False)
    U = sla.cho_solve((fit.system_factor, True), U, check_finite=False)        # S^{-1} L^{-1} k_C
    out = np.empty((Xq.shape[0], X.shape[0]))
    for sl, Xb, Wb in _data_blocks(X, W, rows_per_block(fit.n_centers, block_elements)):
        PhiT = sla.solve_triangular(fit.kcc_factor, _product_gram(kx, kw, fit.centers_x, fit.centers_w,
                                                                 Xb, Wb), lower=True, check_finite=False)
        out[:, sl] = U.T @ PhiT
    return out


def _data_blocks(X, W, rows: int):
    """``(slice, X block, W block)`` of ``rows`` rows; lazy (dask) data are read one chunk at a time."""
    if isinstance(X, np.ndarray):
        for s in range(0, X.shape[0], rows):
            sl = slice(s, s + rows)
            yield sl, X[sl], W[sl]
        return
    import dask

    start = 0
    for k in X.chunks[0]:
        Xc, Wc = dask.compute(X[start:start + k], W[start:start + k], scheduler="sync")
        for s in range(0, k, rows):
            yield slice(start + s, start + min(s + rows, k)), Xc[s:s + rows], Wc[s:s + rows]
        start += k
