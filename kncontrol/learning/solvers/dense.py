r"""The dense solver: the ``m x m`` estimate :math:`\Theta = (G + m\beta I)^{-1}`, and the scale search.

:func:`search` is the leave-one-out (or multi-step) search over kernel scales and ridges that the dense
and Nyström solvers share (the Nyström one over more scale factors); :func:`fit_dense` is the dense
solver: its selection, then :math:`\Theta`, :math:`C = Y^\top\Theta`, :math:`G_{XY}`,
:math:`P = G_{XY}\Theta`, with the reduced-rank regression or the ``rank=r`` compression as options.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from kncontrol._linalg import NotPositiveDefiniteError, cholesky_with_jitter
from kncontrol.learning.reduced_rank import compress_kernel, reduced_rank_dense
from kncontrol.learning.selection_edges import extend_at_edges, loo_edges, ridge_edge
from kncontrol.learning.solvers.base import Problem, PropagatorEstimate, Selection

__all__ = ["DenseEstimate", "fit_dense", "search", "select_dense", "loo_score"]


def _factor(H: np.ndarray):
    """Cholesky of the regularised Gram with a jitter fallback: returns (factor, jitter)."""
    try:
        return cholesky_with_jitter(H, range(-12, 3, 2), what="the regularised Gram matrix")
    except NotPositiveDefiniteError as exc:
        raise NotPositiveDefiniteError(f"{exc}; increase regularization") from None


def _condition_estimate(H: np.ndarray, factor) -> float:
    """1-norm condition number of the SPD matrix ``H`` from its Cholesky factor (LAPACK ``pocon``).

    An O(m^2) estimate (Hager–Higham) on the matrix actually factorised, instead of an
    O(m^3) eigendecomposition; it is exact to within a small factor, and never below 1.
    """
    L, lower = factor
    anorm = float(np.max(np.sum(np.abs(H), axis=0)))
    rcond, info = sla.lapack.dpocon(L, anorm, uplo="L" if lower else "U")
    if info != 0 or not rcond > 0:
        return float("inf")
    return float(1.0 / rcond)


def loo_score(G, Y, ridge):
    """Closed-form leave-one-out RMSE of kernel ridge: ``r_i = alpha_i / (H^{-1})_ii``."""
    H = G + ridge * np.eye(G.shape[0])
    c, info = sla.lapack.dpotrf(H, lower=1, clean=1)
    if info != 0:
        return np.inf
    alpha = sla.cho_solve((c, True), Y, check_finite=False)
    Hinv, info = sla.lapack.dpotri(c, lower=1)   # inverse from the factor: 2/3 of a full solve
    if info != 0:
        return np.inf
    res = alpha / np.diag(Hinv)[:, None]
    return float(np.sqrt(np.mean(res ** 2)))


def _grid(results, score, skx, skw, base, factors):
    """The coordinate search: state scale (input at the rule), input scale, state scale again."""
    sx0, sw0 = base
    kw0 = skw.with_scale(sw0)
    for f in factors:
        results.append((score(skx.with_scale(f * sx0), kw0), skx.with_scale(f * sx0), kw0))
    (_, _), kx_best, _ = min(results, key=lambda r: r[0][0])
    for f in factors:
        if f == 1.0:
            continue
        kw = skw.with_scale(f * sw0)
        results.append((score(kx_best, kw), kx_best, kw))
    # one more pass over the state scale at the chosen input scale
    (_, _), _, kw_best = min(results, key=lambda r: r[0][0])
    if kw_best is not kw0:
        for f in factors:
            kx = skx.with_scale(f * sx0)
            results.append((score(kx, kw_best), kx, kw_best))


def search(problem: Problem, factors) -> Selection:
    """Leave-one-out (or multi-step) search: over the state scale (with the input scale at the
    sparsity rule), then over the input scale, each with the regularisation grid."""
    opt, auto_reg, multistep = problem.options, problem.auto_regularization, problem.multistep
    criterion = "multistep" if multistep is not None else "loo"
    candidates = problem.candidates
    if candidates is not None and len(candidates) == 1 and not auto_reg:
        kx, kw = candidates[0]
        return Selection(kx, kw, float(opt["regularization"]), None,
                         "multistep" if multistep is not None else "none")
    m, idx = problem.X.shape[0], None
    if opt["selection_subsample"] and m > opt["selection_subsample"]:
        # The leave-one-out search costs O(m^3) per candidate; run it on a
        # seeded subsample and refit on all data with the chosen scales.
        idx = np.sort(np.random.default_rng(opt["seed"]).choice(m, opt["selection_subsample"], replace=False))
    X, W, Y = problem.rows(idx)
    m = X.shape[0]
    regs = list(opt["regularization_grid"]) if auto_reg else [float(opt["regularization"])]
    selection = []

    def score(kx, kw):
        G = kx.gram(X) * kw.gram(W)
        if np.count_nonzero(G) <= np.count_nonzero(np.diag(G)):
            return np.inf, None
        d = float(np.mean(np.diag(G)))
        best = (np.inf, None)
        for r in regs:
            # grid values are relative to the mean Gram diagonal when auto
            beta = r * d / m if auto_reg else r
            row = {"state_scale": float(np.max(kx.scale)), "input_scale": float(np.max(kw.scale)),
                   "regularization": beta}
            if multistep is not None:
                errs = multistep(X, W, Y, kx, kw, G, m * beta)
                row.update(errs)
                s = min(errs.values())
            else:
                s = loo_score(G, Y, m * beta)
                row["loo_rmse"] = s
            selection.append(row)
            if s < best[0]:
                best = (s, beta)
        return best

    score.rows = selection                          # the extensions tag the rows they add
    base = None if candidates is not None else problem.base
    edges = []
    if candidates is not None:
        results = [(score(kx, kw), kx, kw) for kx, kw in candidates]
    else:
        results = []
        _grid(results, score, problem.state_kernel, problem.input_kernel, base, factors)
        results += (extend_at_edges(problem.owner, results, score, problem.state_kernel, problem.input_kernel, base,
                                    factors, edges) if multistep is not None
                    else loo_edges(results, problem.state_kernel, problem.input_kernel, base, factors, edges))
    (loo, beta), kx, kw = min(results, key=lambda r: r[0][0])
    if beta is None or not np.isfinite(loo):
        raise ValueError("no candidate kernel scale gave a usable Gram matrix: the scales are so small "
                         "that every point only sees itself; give larger scales or more data")
    if auto_reg and len(regs) > 1:
        loo, beta = ridge_edge(problem.owner, score, kx, kw, regs, loo, beta, X, W, edges)
    return Selection(kx, kw, beta, loo, criterion, selection, edges)


def select_dense(problem: Problem) -> Selection:
    """The dense solver's selection: :func:`search` over ``scale_factors``."""
    return search(problem, problem.options["scale_factors"])


@dataclass(eq=False, kw_only=True)
class DenseEstimate(PropagatorEstimate):
    """The dense fit: ``Theta`` (``m x m``), ``GXY`` and ``P = GXY Theta`` over all ``m`` data."""

    name = "dense"

    Theta: np.ndarray
    GXY: np.ndarray

    def coefficients(self, X, W) -> np.ndarray:
        return self.features(X, W) @ self.Theta

    def readout(self, values: np.ndarray) -> np.ndarray:
        # Theta^T g(Y): the reduced-rank Theta is not symmetric (the full one is, and keeps its product)
        return (self.Theta if self.reduced_rank is None else self.Theta.T) @ values

    def recursion_readout(self, values: np.ndarray) -> np.ndarray:
        # (g(Y)^T Theta)^T, the same operations as the state readout C = Y^T Theta: for the
        # identity observable the recursion is then bit for bit that of rollout.
        return (values.T @ self.Theta).T

    def action_readout(self, UY: np.ndarray) -> np.ndarray:
        return np.einsum("ij,pja->pia", self.Theta, UY)           # Theta u(Y | v)

    def ridge_inverse(self):
        return self.Theta if self.reduced_rank is None else None

    def require_dense(self, what: str, owner: str) -> None:
        return None


def fit_dense(problem: Problem) -> DenseEstimate:
    """The dense solver: :func:`select_dense`, then the ``m x m`` estimate on all data."""
    sel = select_dense(problem)
    X, W, Y, kx, kw, beta = problem.X, problem.W, problem.Y, sel.state_kernel, sel.input_kernel, sel.regularization
    m, owner, rank = X.shape[0], problem.owner, problem.options["rank"]
    G = kx.gram(X) * kw.gram(W)
    offdiag = np.count_nonzero(G) - np.count_nonzero(np.diag(G))
    if offdiag == 0:
        raise ValueError(
            f"the kernel scales (state {np.max(kx.scale):.3g}, {problem.input_name} {np.max(kw.scale):.3g}) "
            "are so small that the Gram matrix has no nonzero off-diagonal entry: each sample only "
            "sees itself. Use larger scales.")
    sparsity = float(np.mean(G == 0.0))
    H = G + m * beta * np.eye(m)
    c, jitter = _factor(H)
    if jitter > 0:
        # the matrix factorised is H + jitter I: the jitter is an extra ridge, reported as such
        H[np.diag_indices(m)] += jitter
        warnings.warn(f"{owner}: G + m beta I was not numerically positive definite; a jitter "
                      f"of {jitter:.3g} was added to its diagonal (an extra regularization of "
                      f"{jitter / m:.3g}, included in regularization_; see jitter_)", RuntimeWarning, stacklevel=5)
    Theta = sla.cho_solve(c, np.eye(m), check_finite=False)
    Theta = 0.5 * (Theta + Theta.T)
    rr = (reduced_rank_dense(G, kx.gram(Y), m * beta + jitter, rank) if problem.options["reduced_rank"]
          else None)
    Theta = Theta if rr is None else rr.left @ rr.right.T
    cond = _condition_estimate(H, c)
    GXY = kx.gram(X, Y)                        # G_XY[j, i] = kappa(x_j, y_i)
    factors, residual = None, None
    if rr is not None:
        factors, residual = (GXY @ rr.left, rr.right, None), 0.0
    elif rank is not None:
        # G_XY ~= Phi_X Phi_Y^T (pivoted Cholesky of the state kernel on X and Y),
        # so P ~= Phi_X (Theta Phi_Y)^T: the error is that of the state-kernel
        # approximation, not of the ill-conditioned Theta.
        Phi, residual = compress_kernel(kx, np.vstack([X, Y]), int(min(rank, 2 * m)))
        factors = (Phi[:m], Theta @ Phi[m:], None)
    if cond > 1e12:
        warnings.warn(f"{owner}: the regularised Gram matrix is ill-conditioned "
                      f"(condition number {cond:.2e}); consider a larger regularization", RuntimeWarning, stacklevel=5)
    return DenseEstimate(state_kernel=kx, input_kernel=kw, X=X, W=W, Y=Y, C=Y.T @ Theta, Theta=Theta, GXY=GXY,
                         P=GXY @ Theta, regularization=beta + jitter / m, jitter=jitter, condition=cond,
                         sparsity=sparsity, selection=sel, reduced_rank=rr, propagator_factors=factors,
                         rank_residual=residual)
