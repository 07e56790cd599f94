r"""The Nyström solver of the estimators: :func:`~kncontrol.learning.nystrom.nystrom_fit` on the selected
kernels, the centres in the place of the data.

Fitted state (:class:`NystromEstimate`): ``X``, ``W``, ``Y`` (the centres' snapshots), ``C``, ``P``,
``A`` (over the centres), ``nystrom`` (the :class:`~kncontrol.learning.nystrom.NystromFit`) and the
data ``(X, W, Y)`` of all ``m`` samples, which the one-step coefficients and observable readouts
still read. No ``Theta`` or ``GXY`` (``m x m``) is formed.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from kncontrol.learning import nystrom as ny
from kncontrol.learning import streaming
from kncontrol.learning.reduced_rank import compress_kernel
from kncontrol.learning.solvers.base import Problem, PropagatorEstimate, Selection
from kncontrol.learning.solvers.dense import search

__all__ = ["NystromEstimate", "fit_nystrom", "select_nystrom"]


@dataclass(eq=False, kw_only=True)
class NystromEstimate(PropagatorEstimate):
    """The Nyström fit: ``C``, ``P``, ``A`` over the ``M`` centres, and all ``m`` data in ``all_data``."""

    name = "nystrom"

    A: np.ndarray
    nystrom: ny.NystromFit
    all_data: tuple

    @property
    def data(self) -> tuple:
        return self.all_data

    @property
    def center_indices(self) -> np.ndarray:
        return self.nystrom.center_indices

    @property
    def n_centers(self) -> int:
        return int(self.nystrom.center_indices.size)

    def coefficients(self, X, W) -> np.ndarray:
        Xd, Wd, _ = self.all_data
        return ny.nystrom_coefficients(self.nystrom, Xd, Wd, X, W, self.state_kernel, self.input_kernel)

    def readout(self, values: np.ndarray) -> np.ndarray:
        """``A K_mC^T g(Y)``: one pass over the data."""
        Xd, Wd, _ = self.all_data
        return ny.nystrom_readout(self.nystrom, Xd, Wd, values, self.state_kernel, self.input_kernel)


def select_nystrom(problem: Problem) -> Selection:
    """The Nyström solver's selection: the dense search over ``scale_factors`` and 2x to 16x its largest.

    The leave-one-out optimum often lies beyond the dense range (wide, low-rank kernels), where the
    ``m x m`` Gram is too ill-conditioned for a stable lifted recursion but the pivoted-Cholesky
    centres keep the Nyström system well posed. The ridge is chosen again on all data by the fit
    (:func:`fit_nystrom`).
    """
    factors = problem.options["scale_factors"]
    top = max(float(f) for f in factors)
    extra = [top * 2.0 ** k for k in range(1, ny.NYSTROM_EXTRA_DOUBLINGS + 1)]
    return search(problem, tuple(factors) + tuple(f for f in extra if f not in factors))


def _betas(problem: Problem, sel: Selection):
    """With ``regularization="auto"``: the ridges the subsample search tried at the chosen scales.

    The search (``selection_subsample`` samples) picks the scales; the ridge is then chosen again
    among the same candidates on all the data (a hold-out in the same pass, :func:`nystrom_fit`):
    a ridge that suits a few hundred samples is a bias at ``10^5``.
    """
    if not (problem.auto_regularization and problem.options["regularization"] == "auto"):
        return None
    sx, sw = float(np.max(sel.state_kernel.scale)), float(np.max(sel.input_kernel.scale))
    grid = sorted({r["regularization"] for r in sel.rows
                   if r.get("state_scale") == sx and r.get("input_scale") == sw})
    return grid if len(grid) > 1 else None


def fit_nystrom(problem: Problem) -> NystromEstimate:
    """The Nyström solver: :func:`select_nystrom`, then :func:`~kncontrol.learning.nystrom.nystrom_fit`."""
    sel = select_nystrom(problem)
    X, W, Y, kx, kw = problem.X, problem.W, problem.Y, sel.state_kernel, sel.input_kernel
    opt, family, owner = problem.options, problem.family, problem.owner
    m = X.shape[0]
    M = min(m, ny.DEFAULT_N_CENTERS if opt["n_centers"] is None else int(opt["n_centers"]))
    linear = family is not None and family.linear_in_params
    rr = opt["rank"] if opt["reduced_rank"] else None
    if problem.lazy:
        if opt["rank"] is not None and not opt["reduced_rank"]:
            raise ValueError(f"{owner}: rank={opt['rank']} without reduced_rank factorises the state kernel on all "
                             "successors at once; with lazy snapshots use reduced_rank=True (or rank=None)")
        # the family's basis is evaluated chunk by chunk, in the pass
        fit = streaming.nystrom_fit_chunks(X, W, Y, kx, kw, sel.regularization, n_centers=M, seed=problem.seed,
                                           observables=streaming.FamilyBasis(family) if linear else None,
                                           betas=_betas(problem, sel), reduced_rank=rr, executor=problem.executor)
        basis_shape = family.basis_values(np.zeros((1, X.shape[1]))).shape[1:] if linear else None
    else:
        # the readout of the family's basis (the observable action cost) in the same pass over the data
        basis = family.basis_values(Y) if linear else None
        basis_shape = None if basis is None else basis.shape[1:]
        fit = ny.nystrom_fit(X, W, Y, kx, kw, sel.regularization, n_centers=M, seed=problem.seed,
                             observables=None if basis is None else basis.reshape(m, -1),
                             betas=_betas(problem, sel), reduced_rank=rr)
    idx = fit.center_indices
    if fit.jitter > 0 or fit.kcc_jitter > 0:
        warnings.warn(f"{owner} (solver='nystrom'): jitter {fit.kcc_jitter:.3g} on K_CC and "
                      f"{fit.jitter:.3g} on Phi^T Phi + m beta I were needed to factorise them",
                      RuntimeWarning, stacklevel=5)
    factors, residual = None, None
    if fit.propagator_factors is not None:
        # the reduced-rank estimate is of rank r itself: P = U V^T exactly
        factors, residual = fit.propagator_factors + (None,), 0.0
    elif opt["rank"] is not None:
        # G_{X_C Y} ~= Phi_C Phi_Y^T (pivoted Cholesky of the state kernel on the centres and all
        # successors), so P ~= Phi_C (A K_mC^T Phi_Y)^T: one more pass over the data
        Z = np.vstack([X[idx], Y])
        Phi, residual = compress_kernel(kx, Z, int(opt["rank"]))
        factors = (Phi[: idx.size], ny.nystrom_readout(fit, X, W, Phi[idx.size:], kx, kw), None)
    if fit.condition_system > 1e12:
        warnings.warn(f"{owner}: the Nyström system Phi^T Phi + m beta I is ill-conditioned "
                      f"(condition number {fit.condition_system:.2e}); consider a larger regularization",
                      RuntimeWarning, stacklevel=5)
    est = NystromEstimate(
        state_kernel=kx, input_kernel=kw, X=fit.centers_x, W=fit.centers_w, Y=ny.take_rows((Y,), idx)[0], C=fit.C, P=fit.P, A=fit.A, nystrom=fit,
        all_data=(X, W, Y), regularization=fit.regularization + fit.jitter / m, jitter=fit.jitter + fit.kcc_jitter,
        condition=fit.condition_system, sparsity=fit.kmc_sparsity, selection=sel.with_regularization(fit.regularization),
        reduced_rank=fit.reduced_rank, propagator_factors=factors, rank_residual=residual)
    if basis_shape is not None:
        est.cache["action_readout"] = (family, None, fit.readouts.reshape((idx.size,) + basis_shape))
    return est
