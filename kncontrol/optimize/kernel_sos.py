r"""Kernel sum-of-squares global minimisation (Rudi, Marteau-Ferey & Bach; paper §5.2).

Given samples :math:`u_1, \dots, u_n` of a box and values :math:`f_j = J(u_j)`,
the problem of the paper's eq. (rudi) is

.. math::

    \max_{c,\ B \succeq 0}\ c - \lambda \operatorname{tr} B
    \quad \text{s.t.} \quad f_j - c = \Phi_j^\top B \Phi_j, \quad j = 1..n,

with kernel features :math:`K = \Phi^\top \Phi`; ``c`` estimates
:math:`\min J` (to :math:`O(\lambda)` for :math:`J \in H^s`, :math:`s > d/2 + 2`:
the paper's theorem on the accuracy of kernel-based optimisation).
Eq. (rudi.2) adds a parabola of curvature :math:`\nu` and centre :math:`z`:
:math:`f_j - c - \tfrac{\nu}{2}|u_j|^2 + \nu u_j^\top z = \Phi_j^\top B \Phi_j`,
i.e. :math:`J(u_j) \ge m + \tfrac{\nu}{2}|u_j - z|^2` with :math:`m = c - \tfrac{\nu}{2}|z|^2`,
so :math:`z` (``sos_centre``) estimates the minimiser and :math:`m` the minimum; a local
polish of a kernel interpolant of the samples, started from :math:`z` and from the best
sample, refines it (``minimizer`` is the better of the two on the interpolant).

Both are solved through the dual (algorithms.md §3) with the log-det barrier
:math:`t = \varepsilon / n`:

.. math::

    \min_{\mathbf 1^\top \alpha = 1}\ \sum_j \alpha_j f_j
    - \tfrac{\nu}{2}\Big(\sum_j \alpha_j |u_j|^2 - \big|\sum_j \alpha_j u_j\big|^2\Big)
    - t \log\det\big(\Phi \operatorname{diag}(\alpha) \Phi^\top + \lambda I\big),

by damped Newton steps with the equality constraint eliminated. With
:math:`W = \Phi^\top M^{-1} \Phi`, the gradient is
:math:`f - t \operatorname{diag} W - \tfrac{\nu}{2}|u|^2 + \nu U z` and the
Hessian :math:`t\, W \circ W + \nu U U^\top`. No step divides by
:math:`\alpha_j`, so weights at or below zero are fine (``alpha`` is not sign
constrained). Two exact forms of :math:`W` are implemented:

* ``"inverse"`` (for a well-conditioned, full-rank ``K``): with
  :math:`\Phi` the square Cholesky factor,
  :math:`W = (\operatorname{diag}(\alpha) + \lambda K^{-1})^{-1}`
  (push-through identity); one Cholesky factorisation and one inverse per
  step, about :math:`n^3` flops for :math:`W` instead of about
  :math:`5 n^3` with square features;
* ``"features"``: :math:`\Phi` from a pivoted Cholesky factorisation of ``K``
  truncated at a relative residual ``rank_tol`` (rank :math:`r \le n`), one
  :math:`r \times r` Cholesky of :math:`M` and triangular solves per step.
  It is the fallback for ill-conditioned kernel matrices.

The step is the damped Newton step :math:`1 / (1 + \sqrt{\delta^\top H
\delta / t})` of self-concordance theory, as in newton-sos; with
``tol = eps`` both take the same iterates.

Order of solves: eq. (rudi) (``nu = 0``) first, from :math:`\alpha = 1/n`;
its bound :math:`c_0` is the reference of the checks below and its
:math:`\alpha` the warm start of eq. (rudi.2), which then needs fewer Newton steps than from
scratch.

Choice of ``nu`` (``nu=None``): eq. (rudi.2) needs
:math:`J(u) - J^\star \ge \tfrac{\nu}{2}|u - u^\star|^2` on the whole box;
:func:`estimate_nu` measures the right-hand side's largest admissible
:math:`\nu` on the samples (secant curvature around the best sample) and
takes half of it. After the solve, three checks decide whether ``z`` is in
the basin of the best sample: ``z`` inside ``bounds``; the vertex value
:math:`m` at most 1% of the value range below :math:`c_0`; and descent on
the nearest-neighbour graph of the samples from ``z`` ending at the best
sample. If a check fails, ``nu`` is divided by 4 (up to 3 times, then 0):
``z`` is accurate up to about the true curvature bound and degrades quickly
beyond it, which the checks flag. After the final solve one more
check compares ``z`` with the best sample on a kernel interpolant of the
samples (``z_not_worse``); it is reported, and enters ``success``, but does
not change ``nu``. What ``success`` claims is spelled out in
:class:`KernelSOSResult`.

Values (robust handling, before the solve):

1. samples whose value is NaN or inf are left out (``n_nonfinite``);
2. samples whose value lies above the outlier fence
   :math:`Q_3 + k\,\mathrm{IQR}` of the finite values (``outlier_fence = k``,
   default 10; the 10-90% range, above :math:`Q_{90}`, stands in for a zero
   IQR) are left out too (``n_outliers``, ``outlier_level``). A value that
   far out (an unstable candidate policy, say) carries no information on
   where the minimum is, but scaled by the raw range it flattens every
   other value (in effect it raises ``lam`` by the same factor). Only the
   upper tail is cut: low values are candidate minima. Why leave them out
   rather than clip them to the fence: a lone sample set to the fence is a
   spike that the certificate must reproduce exactly (the constraints are
   equalities), and its trace cost pulls ``c`` down;
3. with ``normalize=True`` (the default) the remaining values are mapped to
   :math:`(f - \min f) / (\max f - \min f)`, so that ``lam``, ``eps`` and
   ``tol`` are relative to their range (at most :math:`Q_3 - \min f +
   k\,\mathrm{IQR}`: robust; and the plain range when nothing is cut, as
   before the fence existed). All reported values (``minimum``,
   ``lower_bound``, ``nu``, residuals) are in the caller's units.

At least ``max(dim + 1, 2)`` samples must remain, else a ``ValueError``
naming ``values``.

Why ``k = 10`` and not Tukey's 3: the fence is there to stop far-out values
from flattening the others, not to trim legitimate tails. Smooth functions
have long upper tails, which ``k = 10`` leaves whole, so that results on such
data are those of the plain range scaling, while the costs of unstable
policies lie orders of magnitude further out; ``k = 3`` is a reasonable choice
too, but it changes the answer on ordinary data.

The measurements behind these rules (the warm start, the secant estimate of
``nu``, the outlier fence and its ``k``) are on the docs page
``docs/concepts/kernel-sos.md`` ("What the defaults rest on").

Points are centred internally (the problem is translation invariant).

Modules: this one (the entry point), :mod:`~kncontrol.optimize.dual` (the
Newton solver and the two forms of :math:`W`), :mod:`~kncontrol.optimize.result`
(:class:`~kncontrol.optimize.result.KernelSOSResult`),
:mod:`~kncontrol.optimize.parameters` (the automatic kernel scale and ``nu``),
:mod:`~kncontrol.optimize.checks` (the basin checks),
:mod:`~kncontrol.optimize.interpolant` (the interpolant and the polish) and
:mod:`~kncontrol.optimize.inputs` (input handling).
"""
from __future__ import annotations

import time
import warnings

import numpy as np
from scipy.spatial import cKDTree

from kncontrol._blas import blas_threads as limit_blas_threads
from kncontrol._params import Interval, Options, declare_params
from kncontrol._validation import as_box, check_in_box, find_stack_level
from kncontrol.optimize.checks import Z_TOL, in_box, nu_check
from kncontrol.optimize.dual import prepare_form, solve_dual
from kncontrol.optimize.inputs import (as_points, as_values, check_duplicates, kernel_function, kernel_matrix,
                                       outlier_fence)
from kncontrol.optimize.interpolant import Interpolant, polish as polish_interpolant
from kncontrol.optimize.parameters import (NU_FRACTION, NU_RADIUS_FACTOR, SCALE_QUANTILE, default_kernel_scale,
                                           estimate_nu, loo_kernel_scale, secant_curvature)
from kncontrol.optimize.result import KernelSOSResult

__all__ = [
    "KernelSOSResult",
    "kernel_sos_minimize",
    "default_kernel_scale",
    "estimate_nu",
    "NU_FRACTION",
    "NU_RADIUS_FACTOR",
    "SCALE_QUANTILE",
    "OUTLIER_FENCE",
]

#: Automatic nu: factor applied to nu after a failed basin check, and how often.
NU_SHRINK = 0.25
NU_RETRIES = 3
#: A nu > 0 solve is stopped early when its vertex estimate falls this far below
#: the nu = 0 bound (share of the value range).
_ABORT_GAP = 0.1
#: Default outlier fence multiple: samples with values above
#: ``Q3 + OUTLIER_FENCE * IQR`` are left out of the solve (module docstring).
OUTLIER_FENCE = 10.0

_POSITIVE = Interval(float, 0, None, closed="neither")
_NON_NEGATIVE = Interval(float, 0, None, closed="left")
#: :func:`kernel_sos_minimize`'s declared checks (the arrays, the bounds and the kernel are checked in the body).
#: ``linalg``'s options are listed one by one, so that the message reads "'auto', 'inverse' or 'features'".
SOS_CONSTRAINTS = {
    "kernel_scale": [None, Options(("median",)), Options(("loo",)), _POSITIVE],
    "lam": [_POSITIVE], "eps": [_POSITIVE], "nu": [None, Options(("auto",)), _NON_NEGATIVE],
    "max_iter": [Interval(int, 0, None, closed="neither")], "tol": [None, _POSITIVE],
    "normalize": ["boolean"], "polish": ["boolean"],
    "linalg": [Options(("auto",)), Options(("inverse",)), Options(("features",))],
    "rank_tol": [Interval(float, 0, 1, closed="neither")],
    "blas_threads": [None, Interval(int, 0, None, closed="neither")], "outlier_fence": [None, _NON_NEGATIVE],
}


@declare_params(SOS_CONSTRAINTS)
def kernel_sos_minimize(points, values, kernel=None, *, kernel_scale=None,
                        lam: float = 1e-3, eps: float = 1e-2,
                        nu=None, max_iter: int = 300, tol: float | None = None, bounds=None,
                        normalize: bool = True, polish: bool = True, linalg: str = "auto",
                        rank_tol: float = 1e-10, blas_threads: int | None = 1,
                        outlier_fence: float | None = OUTLIER_FENCE) -> KernelSOSResult:
    r"""Global minimum (and minimiser) of sampled values by kernel sum-of-squares.

    Solves the paper's eq. (rudi) (``nu = 0``) or eq. (rudi.2) (``nu > 0``)
    through its dual by damped Newton steps (see the module docstring).

    Parameters
    ----------
    points : array_like, shape (n, dim)
        Sample locations ``u_j`` (shape ``(n,)`` for ``dim = 1``); distinct,
        ``n >= dim + 1``.
    values : array_like, shape (n,)
        ``J(u_j)``. NaN and inf values are left out of the solve (counted
        in ``n_nonfinite``); at least ``max(dim + 1, 2)`` must be finite.
    kernel : object, callable or None, default=None
        An object with ``gram(X, Y)``, or a callable ``k(X, Y) -> (n_X, n_Y)``.
        ``None``: Wendland :class:`~kncontrol.kernels.RadialKernel` with
        ``k = 2`` (native space :math:`H^{(d+1)/2+2}`, so the theorem's
        :math:`s > d/2 + 2` holds) and support radius given by ``kernel_scale``.
    kernel_scale : None, "median", "loo" or float, default=None
        Support radius of the default kernel (only with ``kernel=None``).
        ``None``/``"median"``: :func:`default_kernel_scale` (the median
        pairwise distance, the paper's sparsity rule). ``"loo"``: the
        candidate among ``(0.5, 0.7, 1, 1.4, 2, 2.8, 4)`` times the median
        distance, capped at the diameter of the points, with the smallest
        leave-one-out error of a kernel interpolant of the values
        (:func:`kncontrol.kernels.scales.loo_scale_search`, ridge ``1e-8``). On
        smooth objectives it picks wider supports and a more accurate ``z``; on
        strongly oscillating ones the median rule is safer (figures:
        ``docs/concepts/kernel-sos.md``). A number is used as the radius.
    lam : float, default=0.001
        Trace penalty :math:`\lambda > 0` (typically 1e-3..1e-2); the
        certificate is :math:`O(\lambda)`-accurate. Relative to the value
        range when ``normalize``.
    eps : float, default=0.01
        Barrier precision; the barrier weight is ``t = eps / n`` (typically
        1e-3..1e-1; smaller is more precise but needs more Newton steps).
    nu : None, "auto" or float >= 0, default=None
        Parabola curvature, in the caller's units. ``0`` solves eq. (rudi)
        (no parabola centre). ``None``/``"auto"``: ``nu = estimate_nu(points,
        values)`` (half the secant curvature of the samples around the best
        one); if the solution fails the basin checks, ``nu`` is multiplied by
        ``NU_SHRINK = 1/4`` and the problem re-solved (warm start), at most
        ``NU_RETRIES = 3`` times, then ``nu = 0``. A given ``nu > 0`` is
        checked the same way but never changed: a failure gives
        ``success = False`` and a warning.
    max_iter : int, default=300
        Maximum Newton steps per solve.
    tol : float or None, default=None
        Stop when the squared Newton decrement :math:`\delta^\top H \delta \le`
        ``tol`` (normalised units). Default ``1e-14 * t``, well inside the
        quadratic-convergence region (the primal residual is then at rounding
        level); with the default the solve also stops, converged, once the
        decrement is below ``1e-6 * t`` and rounding keeps it from falling.
        ``tol = eps`` (i.e. ``t n``) is newton-sos's criterion.
    bounds : array_like, shape (dim, 2) or None, default=None
        Box of the parameters (default: bounding box of ``points``); the
        points must lie in it, ``z`` is checked against it and the polish
        stays in it.
    normalize : bool, default=True
        Solve for ``(values - min) / (max - min)`` of the values kept (finite,
        not above the fence) and map back (reported as ``value_offset``,
        ``value_scale``). With ``False`` they are used as they are, and
        ``lam``, ``eps``, ``tol`` are in their units.
    polish : bool, default=True
        Also minimise a kernel interpolant of the samples locally (L-BFGS-B
        within ``bounds`` and within 10% of the box width of the start),
        from ``sos_centre`` (or ``dual_mean``) and from the best sample; the
        better of its result and ``sos_centre`` on the interpolant is ``minimizer``.
    linalg : {"auto", "inverse", "features"}, default="auto"
        Form of the Newton step. ``"auto"``: ``"inverse"`` if ``K`` is
        positive definite with condition number at most 1e10, else
        ``"features"`` (pivoted Cholesky truncated at ``rank_tol``).
    rank_tol : float, default=1e-10
        Relative residual (to ``max K_jj``) at which the pivoted Cholesky stops.
    blas_threads : int or None, default=1
        Limit the BLAS thread pool to this many threads during the call
        (``threadpoolctl``, restored on return; no limit if it is not
        installed). ``None`` keeps the process's setting. Why 1: every Newton
        step is a handful of mid-size BLAS and LAPACK calls, which a
        multi-threaded pool slows down a great deal on a machine shared with
        other jobs and speeds up little on an idle one (timings:
        ``docs/performance.md``, "Kernel sum-of-squares").
    outlier_fence : float >= 0 or None, default=10.0
        Fence multiple ``k``: samples with values above ``Q3 + k * IQR`` of
        the finite values are left out of the solve (see the module
        docstring; ``n_outliers``, ``outlier_level``). Default
        ``OUTLIER_FENCE = 10``. ``None``: no fence.

    Returns
    -------
    KernelSOSResult

    Raises
    ------
    ValueError, TypeError
        Bad input, naming the argument: fewer than ``max(dim + 1, 2)``
        finite values, duplicate points (among those with finite values),
        mismatched lengths, fewer than ``dim + 1`` points, points outside
        ``bounds``, a kernel whose matrix is not symmetric or has too low a
        numerical rank.
    SolverError
        ``linalg="inverse"`` with a singular kernel matrix.

    Warns
    -----
    RuntimeWarning
        When ``success`` is False (Newton did not converge, the certificate
        residual exceeded ``lam``, a given ``nu`` failed the basin checks,
        or ``z`` is no better than the best sample on the interpolant);
        ``status`` gives the reason and ``failed_checks`` names the checks.

    Examples
    --------
    A double well tilted to the left: the global minimum is
    :math:`J(-1.035579) = -0.305428`, the other well is at :math:`u \approx 0.96`.

    >>> J = lambda u: (u ** 2 - 1) ** 2 + 0.3 * u
    >>> u = np.linspace(-2.0, 2.0, 81)
    >>> res = kernel_sos_minimize(u, J(u), bounds=[(-2.0, 2.0)])
    >>> res.success, res.nu_rule
    (True, 'auto')
    >>> round(res.minimum, 2), np.round(res.sos_centre, 2).tolist()   # parabola: m and z
    (-0.31, [-1.03])
    >>> np.round(res.minimizer, 4).tolist(), res.minimizer_source, round(res.polished_minimum, 4)
    ([-1.0356], 'polish', -0.3054)
    >>> res.failed_checks, res.z_not_worse, bool(res.z_value_vs_best_sample < 0)
    ([], True, True)

    An outlier (an unstable candidate, say) and a NaN are left out, and the
    answer does not move.

    >>> f = J(u)
    >>> f[70], f[3] = 1e4, np.nan
    >>> out = kernel_sos_minimize(u, f, bounds=[(-2.0, 2.0)])
    >>> out.success, out.n_nonfinite, out.n_outliers, out.outlier_index.tolist()
    (True, 1, 1, [70])
    >>> round(out.minimum, 2), np.round(out.minimizer, 4).tolist()
    (-0.31, [-1.0356])
    """
    with limit_blas_threads(None if blas_threads is None else int(blas_threads)):
        return _minimize(points, values, kernel, kernel_scale, lam, eps, nu, max_iter, tol,
                         bounds, normalize, polish, linalg, rank_tol, outlier_fence)


def _checked_arguments(points, values, lam, eps, max_iter, tol, rank_tol, fence, nu, bounds):
    """:func:`kernel_sos_minimize`'s arguments checked: ``(X_in, f_in, lam, eps, max_iter, tol, rank_tol, fence,
    nu, nu_rule, box)``, the box the points' bounding box (padded where flat) when ``bounds`` is ``None``."""
    X_in = as_points(points, "points")
    n_in, d = X_in.shape
    if n_in < d + 1:
        raise ValueError(f"points must have at least dim + 1 = {d + 1} rows for dim = {d}; got {n_in}")
    if n_in < 2:
        raise ValueError(f"points must have at least 2 rows; got {n_in}")
    f_in = as_values(values, n_in, finite=False)
    # the scalars passed the declared checks (SOS_CONSTRAINTS); what they are used as
    lam, eps, max_iter, rank_tol = float(lam), float(eps), int(max_iter), float(rank_tol)
    tol = None if tol is None else float(tol)
    fence = None if fence is None else float(fence)
    nu_rule = "auto" if nu is None or isinstance(nu, str) else "given"
    nu = float(nu) if nu_rule == "given" else nu
    if bounds is None:
        lo, hi = X_in.min(axis=0), X_in.max(axis=0)
        pad = np.where(hi > lo, 0.0, 0.5)
        box = np.column_stack([lo - pad, hi + pad])
    else:
        box = as_box(bounds, "bounds", d)
        check_in_box(X_in, box, "points", tol=1e-12 * float(np.max(np.abs(box))) + 1e-12)
    return X_in, f_in, lam, eps, max_iter, tol, rank_tol, fence, nu, nu_rule, box


def _kept_values(X_in, f_in, fence, normalize):
    """The points and values kept (finite, at or below the outlier fence), with what was left out and the
    normalisation: ``(X, f, nonfinite, outliers, level, spread, spread_rule, offset, scale, f_s)``."""
    n_in, d = X_in.shape
    # Values: leave out non-finite ones and those above the outlier fence,
    # then map [min, max] of the rest to [0, 1] (all reported).
    finite = np.isfinite(f_in)
    nonfinite = np.flatnonzero(~finite)
    if finite.any():
        level, spread, spread_rule, above = outlier_fence(f_in[finite], fence)
    else:
        level, spread, spread_rule, above = np.inf, np.nan, "none", np.zeros(0, bool)
    outliers = np.flatnonzero(finite)[above]
    kept = np.flatnonzero(finite)[~above]
    need = max(d + 1, 2)
    if kept.size < need:
        n_nan = int(np.count_nonzero(np.isnan(f_in)))
        raise ValueError(
            f"values must have at least max(dim + 1, 2) = {need} finite entries at or below the "
            f"outlier fence for dim = {d}; got {kept.size} of {n_in} ({n_nan} NaN, "
            f"{nonfinite.size - n_nan} inf, {outliers.size} above the fence {level:.6g})")
    X, f = X_in[kept], f_in[kept]
    check_duplicates(X)
    if normalize:
        offset = float(np.min(f))
        scale = float(np.max(f) - offset)
        scale = scale if scale > 0 else 1.0
    else:
        offset, scale = 0.0, 1.0
    f_s = (f - offset) / scale
    return X, f, nonfinite, outliers, level, spread, spread_rule, offset, scale, f_s


def _default_kernel(kernel, kernel_scale, X, f_s):
    """The kernel given, or the default radial Wendland kernel with its scale (``"median"``, ``"loo"`` or a
    number): ``(kernel, kernel_scale)``."""
    d = X.shape[1]
    if kernel is None:
        from kncontrol.kernels.radial import RadialKernel
        if kernel_scale is None or (isinstance(kernel_scale, str) and kernel_scale == "median"):
            kernel_scale = default_kernel_scale(X)
        elif isinstance(kernel_scale, str):                        # "loo" (SOS_CONSTRAINTS)
            kernel_scale = loo_kernel_scale(X, f_s)
        else:
            kernel_scale = float(kernel_scale)
        kernel = RadialKernel(dim=d, k=2, scale=kernel_scale)
    elif kernel_scale is not None:
        raise TypeError("kernel_scale applies to the default kernel only; got a kernel and "
                        f"kernel_scale={kernel_scale!r} (set the scale on the kernel itself)")
    return kernel, kernel_scale


def _solve_parabola(form, f_s, U, t, X, centre, box, tree, sol0, max_iter, tol_, stall, nu_rule, nu, scale):
    """Eq. (rudi.2) with ``nu > 0`` from the warm start of eq. (rudi), ``nu`` reduced after failed basin checks
    (``nu_rule="auto"``): ``(sol, nu_s, passed, reason, history, total_iterations)``."""
    history = [{"nu": 0.0, "iterations": sol0.iterations, "converged": sol0.converged,
                "passed": True, "reason": sol0.status}]
    total = sol0.iterations
    if nu_rule == "auto":
        nu_s = NU_FRACTION * secant_curvature(X, f_s, None)
    else:
        nu_s = nu / scale
    sol, passed, reason = sol0, True, ""
    if nu_s > 0 and sol0.converged:
        attempt = 0
        while True:
            sol = solve_dual(form, f_s, U, nu_s, t, sol0.alpha, max_iter, tol_,
                             floor=sol0.c - _ABORT_GAP, stall_tol=stall)
            total += sol.iterations
            z_c = U.T @ sol.alpha
            m_s = sol.c - 0.5 * nu_s * float(z_c @ z_c)
            passed, reason = False, sol.status
            if sol.converged:
                passed, reason = nu_check(X, f_s, z_c + centre, m_s, sol0.c, box, tree)
            history.append({"nu": nu_s * scale, "iterations": sol.iterations,
                            "converged": sol.converged, "passed": passed, "reason": reason})
            if nu_rule == "given" or passed:
                break
            attempt += 1
            if attempt > NU_RETRIES:
                # Give up on the parabola: report eq. (rudi).
                sol, nu_s, passed, reason = sol0, 0.0, True, (
                    f"nu reduced {NU_RETRIES} times without passing the basin checks; "
                    "fell back to nu = 0")
                break
            nu_s *= NU_SHRINK
    elif not sol0.converged:
        nu_s = 0.0      # the nu > 0 problem is not attempted
    return sol, nu_s, passed, reason, history, total


def _status(sol0, sol, nu_rule, nu, nu_s, scale, X, f_s, passed, reason, history, converged, certificate_ok,
            residual_s, lam, has_z, z_ok, z_gap, z_tol, f_best, outliers, nonfinite, level) -> str:
    """The result's ``status``: what was solved, what failed and what was left out."""
    if not sol0.converged:
        status = f"eq. (rudi) solve (nu = 0): {sol0.status}" + (
            "; the nu > 0 problem was not attempted" if nu_rule == "auto" or nu > 0 else "")
    elif not sol.converged:
        status = (f"eq. (rudi.2) solve with nu = {nu_s * scale:.4g}: {sol.status}. A nu above the "
                  "curvature bound J(u) - J* >= nu/2 |u - u*|^2 makes the dual drift; the samples "
                  f"suggest nu <= {secant_curvature(X, f_s, None) * scale:.4g} "
                  "(estimate_nu with fraction=1)")
    elif not passed:
        status = f"{sol.status}; but nu = {nu_s * scale:.4g} looks too large: {reason}"
    else:
        status = sol.status + (f"; {reason}" if sol is not sol0 else "")
        if nu_rule == "auto" and len(history) > 2:
            status += f" (nu reduced {len(history) - 2} time(s) after failed basin checks)"
    if converged and not certificate_ok:
        status += (f"; certificate check failed: primal residual {residual_s:.3g} > lam = {lam:g} "
                   "(normalised units)")
    if has_z and sol.converged and passed:
        if z_ok is None:
            status += ("; the kernel interpolant could not be built, so z was not compared with "
                       "the best sample")
        elif not z_ok:
            status += (f"; but z is no better than the best sample: the kernel interpolant at z is "
                       f"{z_gap:.4g} above the best sample value {float(f_best):.6g} (tolerance "
                       f"{z_tol:.3g})")
    if outliers.size or nonfinite.size:
        status += (f"; left out {nonfinite.size} non-finite value(s) and {outliers.size} above the "
                   f"outlier fence {level:.6g}")
    jit = max(sol0.max_jitter, sol.max_jitter)
    if jit > 0:
        status += f"; Hessian jitter up to {jit:.2g} was needed"
    return status


def _centre_checks(z, box, passed, sol, interp, offset, scale, f_best, spread):
    """The checks of the parabola centre ``z``: in the box, in the basin, and no worse than the best sample on
    the kernel interpolant: ``(z_in, basin, z_val, z_gap, z_tol, z_ok)`` (the last four ``None`` without an
    interpolant)."""
    z_val = z_gap = z_tol = z_ok = None
    z_in = in_box(z, box)
    basin = bool(passed and sol.converged)
    if interp.ok:
        z_val_s = interp(np.clip(z, box[:, 0], box[:, 1]))
        z_val = offset + scale * z_val_s
        z_gap = z_val - float(f_best)
        z_tol = Z_TOL * (spread if spread > 0 else scale)
        z_ok = bool(z_gap <= z_tol)
    return z_in, basin, z_val, z_gap, z_tol, z_ok


def _polished(polish, interp, z, has_z, x_best, box, offset, scale, z_val):
    """The local polish on the interpolant (from ``z`` and the best sample) and the best estimate: the polished
    point unless ``z`` is better on the interpolant. ``(pol_x, pol_v, pol_start, sos_centre, best_x, source)``."""
    pol_x = pol_v = pol_start = None
    if polish and interp.ok:
        width = box[:, 1] - box[:, 0]
        first = ("sos_centre" if has_z else "dual_mean", z)
        starts = [first] if np.linalg.norm(z - x_best) == 0 else [first, ("best_sample", x_best)]
        out = polish_interpolant(interp, starts, box, 0.1 * width)
        pol_x, pol_v, pol_start = out[0], offset + scale * out[1], out[2]
    sos_centre = z.copy() if has_z else None
    if pol_x is not None and (sos_centre is None or z_val is None or pol_v <= z_val):
        return pol_x, pol_v, pol_start, sos_centre, pol_x, "polish"
    return pol_x, pol_v, pol_start, sos_centre, sos_centre, None if sos_centre is None else "sos_centre"


def _minimize(points, values, kernel, kernel_scale, lam, eps, nu, max_iter, tol, bounds,
              normalize, polish, linalg, rank_tol, fence) -> KernelSOSResult:
    """The solve of :func:`kernel_sos_minimize` (arguments documented there): checks, the kept values, the
    kernel form, eq. (rudi) then eq. (rudi.2), the centre's checks, the polish and the result."""
    t_start = time.perf_counter()
    X_in, f_in, lam, eps, max_iter, tol, rank_tol, fence, nu, nu_rule, box = _checked_arguments(
        points, values, lam, eps, max_iter, tol, rank_tol, fence, nu, bounds)
    n_in, d = X_in.shape
    X, f, nonfinite, outliers, level, spread, spread_rule, offset, scale, f_s = _kept_values(X_in, f_in, fence,
                                                                                             normalize)
    n = X.shape[0]
    kernel, kernel_scale = _default_kernel(kernel, kernel_scale, X, f_s)
    kfn = kernel_function(kernel)
    K = kernel_matrix(kfn, X)
    form, cond = prepare_form(K, lam, linalg, rank_tol)

    t = eps / n
    # default: far inside the quadratic-convergence region, stopped when rounding stalls the decrement
    tol_, stall = (1e-14 * t, 1e-6 * t) if tol is None else (tol, None)
    centre = X.mean(axis=0)
    U = X - centre

    # eq. (rudi) first: its bound c0 is the nu checks' reference, its alpha eq. (rudi.2)'s warm start
    tree = cKDTree(X)
    sol0 = solve_dual(form, f_s, U, 0.0, t, np.full(n, 1.0 / n), max_iter, tol_, stall_tol=stall)
    sol, nu_s, passed, reason, history, total = _solve_parabola(form, f_s, U, t, X, centre, box, tree, sol0, max_iter,
                                                                tol_, stall, nu_rule, nu, scale)
    z_c = U.T @ sol.alpha
    z = z_c + centre
    m_s = sol.c - 0.5 * nu_s * float(z_c @ z_c)
    has_z = nu_s > 0
    converged = bool(sol0.converged and sol.converged)
    residual_s = float(np.max(np.abs(sol.residual)))
    # the certificate is exact for f_j - r_j (r: primal residual): within O(lam) when max |r| <= lam
    certificate_ok = bool(np.isfinite(residual_s) and residual_s <= lam)

    # the kernel interpolant of the normalised values: its value at z (z_not_worse) and the polish
    interp = Interpolant(X, f_s, K, kfn) if (has_z or polish) else None
    b = int(np.argmin(f))
    z_in = basin = z_val = z_gap = z_tol = z_ok = None
    if has_z:
        z_in, basin, z_val, z_gap, z_tol, z_ok = _centre_checks(z, box, passed, sol, interp, offset, scale, f[b],
                                                                spread)
    success = bool(converged and certificate_ok
                   and (not has_z or (z_in and basin and z_ok is True)))

    status = _status(sol0, sol, nu_rule, nu, nu_s, scale, X, f_s, passed, reason, history, converged, certificate_ok,
                     residual_s, lam, has_z, z_ok, z_gap, z_tol, f[b], outliers, nonfinite, level)

    minimum = offset + scale * m_s
    nu_out = nu_s * scale
    # The paper's c in the caller's coordinates: m + nu/2 |z|^2.
    lower_bound = minimum + 0.5 * nu_out * float(z @ z)

    pol_x, pol_v, pol_start, sos_centre, best_x, best_source = _polished(polish, interp, z, has_z, X[b], box, offset,
                                                                         scale, z_val)

    result = KernelSOSResult(
        minimum=float(minimum), lower_bound=float(lower_bound),
        minimizer=best_x, sos_centre=sos_centre, minimizer_source=best_source,
        polished_minimizer=pol_x, polished_minimum=None if pol_v is None else float(pol_v),
        nu0_minimum=float(offset + scale * sol0.c),
        alpha=sol.alpha, dual_mean=z.copy(), nu=float(nu_out), nu_rule=nu_rule, nu_history=history,
        iterations=sol.iterations, total_iterations=total, converged=converged, success=success,
        newton_decrement=sol.lam2, status=status,
        primal_residual=float(scale * residual_s),
        lam=lam, eps=eps, tol=tol_, t=t, value_offset=offset, value_scale=scale,
        kernel=kernel, kernel_scale=kernel_scale, linalg=form.name, rank=form.rank,
        kernel_condition=float(cond), sample_minimum=float(f[b]), sample_minimizer=X[b].copy(),
        bounds=box, time_s=time.perf_counter() - t_start, points=X, values=f,
        certificate_ok=certificate_ok, z_in_bounds=z_in, basin_ok=basin,
        z_interpolant_value=None if z_val is None else float(z_val),
        z_value_vs_best_sample=None if z_gap is None else float(z_gap),
        z_tolerance=None if z_tol is None else float(z_tol), z_not_worse=z_ok,
        polish_start=pol_start, n_input=n_in, n_nonfinite=int(nonfinite.size), nonfinite_index=nonfinite,
        outlier_fence=fence, outlier_level=float(level), value_spread=float(spread),
        spread_rule=spread_rule, n_outliers=int(outliers.size), outlier_index=outliers,
    )
    if not success:
        warnings.warn(f"kernel_sos_minimize: {status}", RuntimeWarning, stacklevel=find_stack_level())
    return result
