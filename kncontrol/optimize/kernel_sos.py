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
so :math:`z` estimates the minimiser and :math:`m` the minimum.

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
:math:`\alpha` the warm start of eq. (rudi.2) (5-20 extra steps, instead of
2-3 times as many from scratch).

Choice of ``nu`` (``nu=None``): eq. (rudi.2) needs
:math:`J(u) - J^\star \ge \tfrac{\nu}{2}|u - u^\star|^2` on the whole box;
:func:`estimate_nu` measures the right-hand side's largest admissible
:math:`\nu` on the samples (secant curvature around the best sample) and
takes half of it. After the solve, three checks decide whether ``z`` is in
the basin of the best sample: ``z`` inside ``bounds``; the vertex value
:math:`m` at most 1% of the value range below :math:`c_0`; and descent on
the nearest-neighbour graph of the samples from ``z`` ending at the best
sample. If a check fails, ``nu`` is divided by 4 (up to 3 times, then 0).
On the test functions of tests/test_kernel_sos.py the secant estimate was
within 0.5-1.1x of the true bound, ``z`` was accurate up to about the
bound and degraded quickly beyond it (twice the bound: errors of 10-20% of
the box width), which the checks flag. After the final solve one more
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
   other value: one value of 1e4 among values of order 1 made ``lam``
   effectively 1e4 times larger and, with ``success=True``, moved the
   polished minimiser of a 2-D quadratic 45% of the box width away. Only the
   upper tail is cut: low values are candidate minima. Why leave them out
   rather than clip them to the fence: a lone sample set to the fence is a
   spike that the certificate must reproduce exactly (the constraints are
   equalities), and its trace cost pulls ``c`` down. For the tilted double
   well of the Examples (81 points, true minimum -0.305), one sample of 1e4
   clipped to the fence gave ``c`` between -17 and -25 and a Newton solve
   that needed 370-500 steps; left out, ``c = -0.3067`` in 20-30 steps. On
   the CSTR candidate costs (12-17% unstable candidates, contiguous) both
   gave parabola centres of about the same regret;
3. with ``normalize=True`` (the default) the remaining values are mapped to
   :math:`(f - \min f) / (\max f - \min f)`, so that ``lam``, ``eps`` and
   ``tol`` are relative to their range (at most :math:`Q_3 - \min f +
   k\,\mathrm{IQR}`: robust; and the plain range when nothing is cut, as
   before the fence existed). All reported values (``minimum``,
   ``lower_bound``, ``nu``, residuals) are in the caller's units.

At least ``max(dim + 1, 2)`` samples must remain, else a ``ValueError``
naming ``values``.

Why ``k = 10`` and not Tukey's 3: the fence is there to stop far-out values
from flattening the others, not to trim legitimate tails. Smooth test
functions have long ones ((max - Q3)/IQR: 8.4 for the Forrester function on
128 points, 2-3.3 for the other test functions and for quadratics and
quartics in 2-4 dimensions), and with ``k = 10`` none of them loses a sample,
so results on such data are those of the plain range scaling; candidate
costs of unstable CSTR policies lie up to 1e6 IQR out. ``k = 3`` left 2-13
samples out of three of the test functions and 50 of 512 CSTR 2-parameter
candidates; it did no harm there (the parabola centre's regret on the CSTR
candidates was 1.5-5x smaller than with ``k = 10``), so it is a reasonable
choice too, but it changes the answer on ordinary data.

Points are centred internally (the problem is translation invariant).
"""
from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from scipy.linalg import lapack
from scipy.spatial import cKDTree

from kncontrol._validation import SolverError, as_array, as_batch, as_box, check_finite, check_in_box, check_positive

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

#: Safety fraction of the secant curvature estimate used as the automatic ``nu``.
NU_FRACTION = 0.5
#: Samples closer than this many mean nearest-neighbour distances to the best
#: sample are left out of the secant estimate (they measure sampling error,
#: not curvature).
NU_RADIUS_FACTOR = 3.0
#: Automatic nu: factor applied to nu after a failed basin check, and how often.
NU_SHRINK = 0.25
NU_RETRIES = 3
#: Default kernel scale: quantile of the pairwise distances (the paper's rule:
#: half of the Gram entries are exact zeros; see :func:`default_kernel_scale`).
SCALE_QUANTILE = 0.5
#: ``linalg="auto"`` uses the inverse form when the estimated 1-norm condition
#: number of K is below this.
_INVERSE_COND_LIMIT = 1e10
#: nu check: the parabola's vertex value may lie at most this share of the value
#: range below the nu = 0 bound (compliant nu gave < 0.003 on the test functions,
#: twice the curvature bound typically 0.02-0.2).
_GAP_TOL = 0.01
#: A nu > 0 solve is stopped early when its vertex estimate falls this far below
#: the nu = 0 bound (share of the value range).
_ABORT_GAP = 0.1
#: nu check: end of the nearest-neighbour descent from z may exceed the best
#: sample value by this share of the value range and still count as its basin.
_BASIN_TOL = 1e-3
#: z_not_worse check: the kernel interpolant at z may exceed the best sample
#: value by this share of the value range.
_Z_TOL = 1e-3
#: Default outlier fence multiple: samples with values above
#: ``Q3 + OUTLIER_FENCE * IQR`` are left out of the solve (module docstring).
OUTLIER_FENCE = 10.0


# --------------------------------------------------------------------------- #
# Result
# --------------------------------------------------------------------------- #
@dataclass(repr=False)
class KernelSOSResult:
    """Outcome of :func:`kernel_sos_minimize`; all values are in the caller's units.

    What ``success`` claims, exactly: every check in ``checks`` that
    applies passed, i.e.

    * ``converged``: every Newton solve that produced the answer (eq. rudi,
      then eq. rudi.2 when ``nu > 0``) reached its stopping rule
      (squared Newton decrement ``<= tol``, see ``newton_decrement``);
    * ``certificate_ok``: the largest primal residual of the certificate is
      at most ``lam`` (normalised units; ``primal_residual <= lam *
      value_scale`` in the caller's units), so the certificate is exact for
      values that differ from the solved ones by less than the method's own
      :math:`O(\\lambda)` accuracy;

    and, when a minimiser is reported (``nu > 0``):

    * ``z_in_bounds``: the parabola centre ``z`` lies in ``bounds``;
    * ``basin_ok``: the ``nu`` checks passed (the parabola vertex ``m`` is at
      most 1% of the value range below the ``nu = 0`` bound, and steepest
      descent on the nearest-neighbour graph of the samples from ``z`` ends
      at the best sample, within 1e-3 of the value range);
    * ``z_not_worse``: the kernel interpolant of the samples (the one the
      polish minimises) is at ``z`` at most ``z_tolerance`` above the best
      sample value.

    Nothing more. ``success`` does not certify that ``z`` or ``minimum`` are
    close to the minimiser or the minimum of the function that was sampled:
    all checks use the samples and models of them. ``z_not_worse`` is only
    as good as the interpolant: on the 4-D test function of
    tests/test_kernel_sos.py (512 Sobol points, seed 2, default kernel
    scale) it passed a ``z`` whose true value was 20% above the best
    sample's, the interpolant putting it 0.007 below (tolerance 0.001).
    A minimum on the boundary of the box (outside the theorem's
    assumptions) is not detected either. With ``nu = 0`` there is no
    minimiser, and ``success`` only means ``converged`` and
    ``certificate_ok``.

    Attributes
    ----------
    minimum : float
        Estimate of :math:`\\min J`: ``c`` for ``nu = 0``; the vertex value
        :math:`m = c - \\tfrac{\\nu}{2}|z|^2` of the certified parabola for ``nu > 0``.
        It is below every solved sample value up to ``primal_residual``:
        :math:`f_j \\ge m + \\tfrac{\\nu}{2}|u_j - z|^2 - r_j` (see ``lower_bound``).
    lower_bound : float
        The paper's ``c`` (eq. rudi, resp. rudi.2, in the caller's
        coordinates; equal to ``minimum`` for ``nu = 0``). What it bounds,
        and what it does not: the certificate states
        :math:`f_j = c + \\tfrac{\\nu}{2}|u_j|^2 - \\nu u_j^\\top z +
        \\Phi_j^\\top B \\Phi_j + r_j` with :math:`B \\succeq 0` for the
        solved values :math:`f_j` (``values``: finite, below the fence) and residuals
        :math:`r_j` (``primal_residual`` = max :math:`|r_j|`). So for
        ``nu = 0`` every solved value is at least ``c - primal_residual``,
        and ``c`` is a strict lower bound of the kernel sum-of-squares
        function :math:`h(u) = c + \\varphi(u)^\\top B \\varphi(u)`, which
        matches the samples up to :math:`r`. It is not a lower bound of
        :math:`J` between the samples, nor of the interpolant the polish
        minimises (another function). That :math:`|c - \\min J| \\lesssim
        \\lambda` is the paper's accuracy theorem, under its assumptions
        (:math:`J \\in H^s`, :math:`s > d/2 + 2`; finitely many isolated
        interior minimisers with positive definite Hessians; enough random
        samples; :math:`\\lambda` large enough for them): a two-sided error
        estimate, not a guaranteed bound. For ``nu > 0``, ``c`` depends on
        the origin of the coordinates; the bound on the samples is
        ``minimum``. Samples left out (non-finite, above the fence) are
        bounded by nothing.
    minimizer : ndarray (dim,) or None
        Parabola centre ``z = sum_j alpha_j u_j`` (``nu > 0``); ``None`` for ``nu = 0``.
    polished_minimizer, polished_minimum : ndarray (dim,), float, or None
        Local minimum (within ``bounds``) of a kernel interpolant of the
        samples the solver used, started from ``minimizer`` (or
        ``dual_mean``) and from the best sample, and the interpolant's value
        there (not a value of the sampled function, and not checked against
        it: the caller should evaluate it); ``None`` with ``polish=False``.
    polish_start : str or None
        Which start gave ``polished_minimizer``: ``"minimizer"`` (``z``),
        ``"dual_mean"`` (``nu = 0``) or ``"best_sample"``.
    nu0_minimum : float
        ``c`` of eq. (rudi) (``nu = 0``), which is always solved first; the
        reference of the ``nu`` checks. Equals ``minimum`` when ``nu = 0``.
    alpha : ndarray (n,)
        Dual solution of the final solve (sums to 1, not sign constrained),
        one weight per row of ``points`` (the samples with finite values).
    dual_mean : ndarray (dim,)
        ``sum_j alpha_j u_j`` for every ``nu`` (equals ``minimizer`` when ``nu > 0``).
    nu : float
        Curvature used (caller's units: value per squared point unit).
    nu_rule : str
        ``"given"``, or ``"auto"`` (secant rule, see :func:`estimate_nu`).
    nu_history : list of dict
        One entry per solve (the first is ``nu = 0``): ``nu``, ``iterations``,
        ``converged``, ``passed``, ``reason``.
    iterations : int
        Newton steps of the final solve.
    total_iterations : int
        Newton steps over all solves (``nu = 0``, then each ``nu > 0`` tried).
    converged : bool
        The eq. (rudi) solve and the final solve reached ``newton_decrement
        <= tol`` (or, with the default ``tol``, a decrement below ``1e-6 t``
        that rounding stopped from falling).
    success : bool
        All checks that apply passed (see above); ``failed_checks``
        names the ones that did not.
    certificate_ok : bool
        ``primal_residual <= lam * value_scale``.
    z_in_bounds, basin_ok, z_not_worse : bool or None
        The minimiser checks (above); ``None`` when there is no minimiser
        (``nu = 0``), and ``z_not_worse`` also when the interpolant could
        not be factorised.
    z_interpolant_value : float or None
        The kernel interpolant at ``z`` (clipped to ``bounds``).
    z_value_vs_best_sample : float or None
        ``z_interpolant_value - sample_minimum``; negative: the interpolant
        puts ``z`` below the best sample.
    z_tolerance : float or None
        Threshold of ``z_not_worse``: ``1e-3 * value_spread`` (the range
        scale if the spread is 0).
    newton_decrement : float
        Final squared Newton decrement :math:`\\delta^\\top H \\delta` (normalised
        value units), the quantity compared with ``tol``.
    status : str
        Human-readable outcome, with the reason on failure.
    primal_residual : float
        :math:`\\max_j |f_j - c - \\tfrac{\\nu}{2}|u_j|^2 + \\nu u_j^\\top z - \\Phi_j^\\top B \\Phi_j|`
        with :math:`B = t M(\\alpha)^{-1}`.
    lam, eps, tol, t : float
        Regularisation, barrier precision, stopping tolerance (normalised units)
        and barrier weight ``t = eps / n`` (normalised units).
    value_offset, value_scale : float
        The solver saw ``(values - value_offset) / value_scale``:
        ``value_offset`` is the smallest finite value and ``value_scale`` the
        range of the values the solver used (at most ``outlier_level - min f``),
        both 0 and 1 with ``normalize=False``.
    n_input : int
        Rows of ``points`` given.
    n_nonfinite, nonfinite_index : int, ndarray of int
        Samples whose value was NaN or inf, left out of the solve (indices
        into the input rows).
    outlier_fence : float or None
        The fence multiple ``k`` used (``None``: no fence).
    outlier_level : float
        Samples with values above it were left out (``inf``: no fence).
        ``Q3 + k * value_spread`` (or ``Q90 + k * value_spread`` with the
        10-90% rule), quantiles of the finite values.
    value_spread : float
        Robust spread of the finite values: the interquartile range, or the
        10-90% range if the IQR is 0 (``spread_rule`` says which).
    spread_rule : str
    n_outliers, outlier_index : int, ndarray of int
        How many samples were above the fence, and which (indices into the
        input rows).
    kernel : object or callable
        The kernel used (the default :class:`~kncontrol.kernels.wendland.RadialKernel` included).
    kernel_scale : float or None
        Support radius of the default kernel (``None`` for a caller's kernel).
    linalg : str
        ``"inverse"`` or ``"features"``.
    rank : int
        Number of kernel features (``n`` unless truncated).
    kernel_condition : float
        Estimated 1-norm condition number of ``K`` (``inf`` if it is singular).
    sample_minimum, sample_minimizer : float, ndarray
        Best sample (among the finite values), for reference.
    bounds : ndarray (dim, 2)
    time_s : float
        Wall time of the whole call.
    points, values : ndarray
        The samples the solver used: the rows with finite values at or below
        ``outlier_level`` (used by :meth:`certificate`).
    """

    minimum: float
    lower_bound: float
    minimizer: np.ndarray | None
    polished_minimizer: np.ndarray | None
    polished_minimum: float | None
    nu0_minimum: float
    alpha: np.ndarray
    dual_mean: np.ndarray
    nu: float
    nu_rule: str
    nu_history: list
    iterations: int
    total_iterations: int
    converged: bool
    success: bool
    newton_decrement: float
    status: str
    primal_residual: float
    lam: float
    eps: float
    tol: float
    t: float
    value_offset: float
    value_scale: float
    kernel: Any
    kernel_scale: float | None
    linalg: str
    rank: int
    kernel_condition: float
    sample_minimum: float
    sample_minimizer: np.ndarray
    bounds: np.ndarray
    time_s: float
    points: np.ndarray = field(default=None)  # type: ignore[assignment]
    values: np.ndarray = field(default=None)  # type: ignore[assignment]
    # Checks behind ``success`` (None: not applicable, see the class docstring).
    certificate_ok: bool = False
    z_in_bounds: bool | None = None
    basin_ok: bool | None = None
    z_interpolant_value: float | None = None
    z_value_vs_best_sample: float | None = None
    z_tolerance: float | None = None
    z_not_worse: bool | None = None
    polish_start: str | None = None
    # Robust value handling.
    n_input: int = 0
    n_nonfinite: int = 0
    nonfinite_index: np.ndarray = field(default=None)  # type: ignore[assignment]
    outlier_fence: float | None = None
    outlier_level: float = np.inf
    value_spread: float = np.nan
    spread_rule: str = ""
    n_outliers: int = 0
    outlier_index: np.ndarray = field(default=None)  # type: ignore[assignment]

    @property
    def checks(self) -> dict:
        """The checks behind ``success``: name -> ``True``/``False`` (``None``: not applicable).

        ``success`` is ``True`` exactly when no entry is ``False`` and none of
        the minimiser checks is missing for ``nu > 0``.
        """
        return {"converged": self.converged, "certificate_ok": self.certificate_ok,
                "z_in_bounds": self.z_in_bounds, "basin_ok": self.basin_ok,
                "z_not_worse": self.z_not_worse}

    @property
    def failed_checks(self) -> list:
        """Names of the checks in ``checks`` that failed (empty when ``success``).

        For ``nu > 0`` a minimiser check that could not be made (``None``)
        counts as failed.
        """
        out = [k for k, v in self.checks.items() if v is False]
        if self.nu > 0:
            out += [k for k in ("z_in_bounds", "basin_ok", "z_not_worse") if self.checks[k] is None]
        return out

    def summary(self) -> str:
        """A few lines: outcome, estimates and solver statistics.

        Examples
        --------
        >>> u = np.linspace(-1.0, 1.0, 21)
        >>> res = kernel_sos_minimize(u, (u - 0.3) ** 2 + 0.1, nu=0, polish=False)
        >>> lines = res.summary().splitlines()
        >>> lines[0].startswith("KernelSOSResult(success: converged"), len(lines)
        (True, 6)
        >>> lines[5].strip()
        'checks behind success: converged, certificate_ok passed; none failed; 0 non-finite, 0 outliers'
        >>> f"minimum     = {res.minimum:.6g}" in lines[1], lines[2].strip()
        (True, 'minimizer   = None')
        >>> bool(0.09 < res.minimum <= res.sample_minimum)      # a lower bound, O(lam) below the best sample
        True
        """
        def vec(v):
            return "None" if v is None else np.array2string(np.asarray(v), precision=6, separator=", ")
        pol = ("" if self.polished_minimizer is None else
               f"\n  polished    = {vec(self.polished_minimizer)} (value {self.polished_minimum:.6g})")
        return (
            f"KernelSOSResult({'success' if self.success else 'FAILED'}: {self.status})\n"
            f"  minimum     = {self.minimum:.6g} (lower_bound c = {self.lower_bound:.6g}; "
            f"best sample {self.sample_minimum:.6g})\n"
            f"  minimizer   = {vec(self.minimizer)}{pol}\n"
            f"  nu = {self.nu:.4g} ({self.nu_rule}), lam = {self.lam:g}, eps = {self.eps:g}, "
            f"n = {self.alpha.size}, linalg = {self.linalg} (rank {self.rank}, "
            f"cond {self.kernel_condition:.2g})\n"
            f"  iterations = {self.iterations} (total {self.total_iterations}), "
            f"newton_decrement = {self.newton_decrement:.3g}, primal_residual = "
            f"{self.primal_residual:.3g}, time = {self.time_s:.3f} s\n"
            f"  checks behind success: {', '.join(k for k, v in self.checks.items() if v) or 'none'} passed; "
            f"{', '.join(self.failed_checks) or 'none'} failed; {self.n_nonfinite} non-finite, "
            f"{self.n_outliers} outliers"
            + ("" if not self.n_outliers else f" above {self.outlier_level:.6g} left out")
        )

    __repr__ = summary

    def certificate(self):
        r"""Rebuild the SOS certificate: features ``Phi`` and the PSD matrix ``B``.

        Uses the stored kernel on the stored points, the factor ``K = Phi^T Phi``
        (Cholesky, or pivoted Cholesky if ``K`` is not numerically positive
        definite) and :math:`B = t\, s\, (\Phi \operatorname{diag}(\alpha) \Phi^\top
        + \lambda I)^{-1}` with ``s = value_scale``.

        Returns
        -------
        Phi : ndarray (r, n)
        B : ndarray (r, r)
        residual : ndarray (n,)
            ``values - lower_bound - nu/2 |u|^2 + nu u^T z - diag(Phi^T B Phi)``
            (caller's units; ``z = 0`` terms vanish for ``nu = 0``).

        Examples
        --------
        ``B`` is positive semidefinite and the certificate reproduces the values:

        >>> u = np.linspace(-1.0, 1.0, 21)
        >>> f = (u - 0.3) ** 2 + 0.1
        >>> res = kernel_sos_minimize(u, f, bounds=[(-1.0, 1.0)], polish=False)
        >>> Phi, B, resid = res.certificate()
        >>> Phi.shape, B.shape, bool(res.nu > 0)
        ((21, 21), (21, 21), True)
        >>> bool(np.linalg.eigvalsh(B).min() >= 0), bool(np.abs(resid).max() < 1e-8)
        (True, True)
        >>> z = res.minimizer
        >>> lhs = f - res.lower_bound - res.nu / 2 * u ** 2 + res.nu * u * z[0]
        >>> bool(np.allclose(lhs, np.diag(Phi.T @ B @ Phi), atol=1e-8))
        True
        """
        K = _gram(_kernel_function(self.kernel), self.points)
        Lk, info = lapack.dpotrf(K, lower=1, clean=1)
        if info == 0:
            Phi = np.ascontiguousarray(Lk.T)
        else:
            Phi = _pivoted_features(K, 1e-12)
        M = (Phi * self.alpha) @ Phi.T
        M[np.diag_indices_from(M)] += self.lam
        B = self.t * self.value_scale * np.linalg.inv(M)
        B = 0.5 * (B + B.T)
        quad = np.einsum("ij,ij->j", Phi, B @ Phi)
        resid = self.values - self.lower_bound - quad
        if self.nu > 0:
            z = self.minimizer
            resid = resid - 0.5 * self.nu * np.sum(self.points ** 2, axis=1) + self.nu * self.points @ z
        return Phi, B, resid


# --------------------------------------------------------------------------- #
# Public helpers: default scale and automatic nu
# --------------------------------------------------------------------------- #
def _mean_nn_distance(X: np.ndarray) -> float:
    dist, _ = cKDTree(X).query(X, k=2)
    return float(np.mean(dist[:, 1]))


def default_kernel_scale(points, quantile: float = SCALE_QUANTILE,
                         min_neighbours: int | None = None) -> float:
    r"""Support radius of the default Wendland kernel, from the sample geometry.

    :math:`\sigma` is the ``quantile`` of the pairwise distances of the
    points (:func:`kncontrol.kernels.scales.pairwise_distance_quantile`), raised if
    needed so that every point's support holds at least ``min_neighbours``
    other points (default ``10 dim``): :math:`\sigma \ge \max_j
    d_{(N)}(u_j)`, the largest distance to the ``N``-th nearest neighbour.

    The default ``quantile = 0.5`` is the paper's rule (§4.3): half of the
    off-diagonal Gram entries are exact zeros, so a sample's support holds
    about half of the others. Why so wide: the certificate
    :math:`J - c = \langle \varphi, A \varphi \rangle` couples only samples
    within a support radius, and on multimodal test functions in 1–3
    dimensions (tests/test_kernel_sos.py) the parabola centre and the
    polished minimiser got steadily more accurate as the support grew from
    a few nearest-neighbour distances to this width (e.g. for a 2-D bowl
    with 300 Sobol points the minimiser error fell from 1.4% to 0.2% of the
    box width between the 0.1- and the 0.5-quantile), while the Newton
    iteration count did not grow. Wider supports make ``K`` more
    ill-conditioned; ``linalg="auto"`` then switches to pivoted-Cholesky
    features.

    Parameters
    ----------
    points : array_like (n, dim)
    quantile : float
        Quantile level in ``(0, 1]``.
    min_neighbours : int, optional
        Minimum neighbour count per support (capped at ``n - 1``).

    Returns
    -------
    float

    Examples
    --------
    >>> x = np.linspace(0.0, 1.0, 101)[:, None]
    >>> round(default_kernel_scale(x), 3)     # median distance on [0, 1]: 1 - 1/sqrt(2) = 0.293
    0.3
    """
    from kncontrol.kernels.scales import pairwise_distance_quantile

    X = _as_points(points, "points")
    n, d = X.shape
    if n < 2:
        raise ValueError(f"points must have at least 2 rows; got {n}")
    quantile = check_positive(quantile, "quantile")
    if quantile > 1:
        raise ValueError(f"quantile must be in (0, 1]; got {quantile!r}")
    if min_neighbours is None:
        min_neighbours = 10 * d
    min_neighbours = int(check_positive(min_neighbours, "min_neighbours", integer=True))
    sigma = pairwise_distance_quantile(X, quantile)
    k = min(min_neighbours, n - 1)
    dist, _ = cKDTree(X).query(X, k=k + 1)
    # Strictly beyond the N-th neighbour, so that it is inside the open support.
    sigma = max(sigma, float(np.max(dist[:, k])) * (1 + 1e-9))
    if sigma <= 0:
        raise ValueError("points has duplicate rows: the distance quantile is 0")
    return float(sigma)


def estimate_nu(points, values, fraction: float = NU_FRACTION, radius: float | None = None) -> float:
    r"""Automatic parabola curvature: a safe fraction of the secant curvature.

    Eq. (rudi.2) needs :math:`J(u) - J^\star \ge \tfrac{\nu}{2} |u - u^\star|^2`
    on the whole domain, i.e. :math:`\nu \le \inf_u 2 (J(u) - J^\star) / |u - u^\star|^2`.
    This is estimated from the samples with the best sample
    :math:`(u_b, f_b)` in place of :math:`(u^\star, J^\star)`:

    .. math::

        \hat\nu = \min_{j:\ |u_j - u_b| \ge \rho} \frac{2 (f_j - f_b)}{|u_j - u_b|^2},
        \qquad \nu = \text{fraction} \cdot \hat\nu .

    It covers both the local curvature (samples at distance about
    :math:`\rho` around :math:`u_b`) and other basins (far samples with
    values close to :math:`f_b`). Samples closer than
    :math:`\rho = 3 \bar h` (``NU_RADIUS_FACTOR`` mean nearest-neighbour
    distances) are skipped: there :math:`u_b \ne u^\star` dominates the ratio
    (for a quadratic bowl the ratio at distance :math:`D` is at least
    :math:`\kappa (1 - 2 h / D)`). Using :math:`f_b \ge J^\star` makes the
    ratio conservative. If every sample is within :math:`\rho`, all are used.

    Parameters
    ----------
    points : array_like (n, dim)
    values : array_like (n,)
    fraction : float
        Safety fraction in ``(0, 1]``; default ``NU_FRACTION = 0.5``.
    radius : float, optional
        :math:`\rho`; default ``NU_RADIUS_FACTOR`` times the mean nearest-neighbour distance.

    Returns
    -------
    float
        ``nu`` in the units of ``values`` per squared unit of ``points``
        (0 if another sample ties the best value far away: no unique minimiser).

    Examples
    --------
    >>> u = np.linspace(-1.0, 1.0, 41)[:, None]
    >>> round(estimate_nu(u, 2.0 * u[:, 0] ** 2), 6)    # J = (4/2) u^2: curvature 4
    2.0
    """
    X = _as_points(points, "points")
    f = _as_values(values, X.shape[0])
    fraction = check_positive(fraction, "fraction")
    if fraction > 1:
        raise ValueError(f"fraction must be in (0, 1]; got {fraction!r}")
    return fraction * _secant_curvature(X, f, radius)


def _secant_curvature(X: np.ndarray, f: np.ndarray, radius: float | None) -> float:
    b = int(np.argmin(f))
    dist = np.linalg.norm(X - X[b], axis=1)
    rho = NU_RADIUS_FACTOR * _mean_nn_distance(X) if radius is None else check_positive(radius, "radius")
    far = dist >= rho
    if not np.any(far):
        far = dist > 0
    ratio = 2.0 * (f[far] - f[b]) / dist[far] ** 2
    return float(max(np.min(ratio), 0.0))


# --------------------------------------------------------------------------- #
# Input handling
# --------------------------------------------------------------------------- #
def _as_points(points, name: str) -> np.ndarray:
    # as_array: complex (an imaginary part a float cast would drop) and strings are refused, naming name
    arr = as_array(points, name, "a real numeric array of shape (n, dim)")
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2 or arr.shape[1] == 0:
        raise ValueError(f"{name} must have shape (n, dim) or (n,); got shape {arr.shape}")
    return as_batch(arr, name, arr.shape[1])[0]


def _as_values(values, n: int, finite: bool = True) -> np.ndarray:
    arr = as_array(values, "values", "a real numeric array of shape (n,)")
    if arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.ndim != 1:
        raise ValueError(f"values must have shape (n,) or (n, 1); got shape {arr.shape}")
    if arr.shape[0] != n:
        raise ValueError(f"values must have one entry per row of points: expected {n} entries, "
                         f"got {arr.shape[0]}")
    return check_finite(arr, "values") if finite else arr


def _outlier_fence(f: np.ndarray, k: float | None):
    """Upper outlier fence ``Q3 + k * IQR`` of ``f`` and the mask of the values above it.

    Returns ``(level, spread, rule, above)``. The spread is the interquartile
    range; if it is 0 (a plateau holding half the values), the 10-90% range,
    with the fence ``Q90 + k * spread``; if that is 0 too, there is no fence.
    Only the upper tail is cut: a low value is a candidate minimum.
    """
    q10, q25, q75, q90 = np.quantile(f, [0.10, 0.25, 0.75, 0.90])
    if q75 > q25:
        spread, rule, top = float(q75 - q25), "IQR", float(q75)
    elif q90 > q10:
        spread, rule, top = float(q90 - q10), "10-90% range", float(q90)
    else:
        spread, rule, top = 0.0, "none (one value from the 10% to the 90% quantile)", np.inf
    if k is None or not np.isfinite(top):
        return np.inf, spread, rule if k is not None else "fence disabled", np.zeros(f.size, bool)
    level = top + k * spread
    return float(level), spread, rule, f > level


def _check_duplicates(X: np.ndarray) -> None:
    diam = float(np.linalg.norm(np.ptp(X, axis=0)))
    pairs = cKDTree(X).query_pairs(1e-9 * diam if diam > 0 else 0.0, output_type="ndarray")
    if pairs.size:
        i, j = (int(v) for v in pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))][0])
        raise ValueError(
            f"points has {pairs.shape[0]} pair(s) of duplicate rows (closer than 1e-9 x the "
            f"diameter {diam:.3g}); first: rows {i} and {j} = {X[i].tolist()}. The kernel matrix "
            "would be singular: remove duplicates or merge them (e.g. average their values)")


def _kernel_function(kernel) -> Callable:
    gram = getattr(kernel, "gram", None)
    if callable(gram):
        return gram
    if callable(kernel):
        return kernel
    raise TypeError("kernel must be None, an object with a gram(X, Y) method, or a callable "
                    f"k(X, Y) -> (n_X, n_Y) array; got {type(kernel).__name__}")


def _gram(fn: Callable, X: np.ndarray, Y: np.ndarray | None = None) -> np.ndarray:
    Y_ = X if Y is None else Y
    G = fn(X, Y_)
    if hasattr(G, "toarray"):
        G = G.toarray()
    try:
        G = np.array(G, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"kernel must return a numeric array; got {type(G).__name__}") from exc
    if G.shape != (X.shape[0], Y_.shape[0]):
        raise ValueError(f"kernel(X, Y) must return shape ({X.shape[0]}, {Y_.shape[0]}); "
                         f"got shape {G.shape}")
    return G


def _kernel_matrix(fn: Callable, X: np.ndarray) -> np.ndarray:
    K = _gram(fn, X)
    if not np.all(np.isfinite(K)):
        raise ValueError("kernel matrix K = kernel(points, points) must be finite; it has "
                         f"{int(np.size(K) - np.count_nonzero(np.isfinite(K)))} NaN or inf entries")
    scale = float(np.max(np.abs(K)))
    asym = float(np.max(np.abs(K - K.T)))
    if asym > 1e-8 * max(scale, np.finfo(float).tiny):
        raise ValueError(f"kernel matrix K = kernel(points, points) must be symmetric; "
                         f"max |K - K^T| = {asym:.3g} (max |K| = {scale:.3g})")
    if np.any(np.diag(K) <= 0):
        i = int(np.argmin(np.diag(K)))
        raise ValueError(f"kernel matrix must have a positive diagonal; K[{i}, {i}] = {K[i, i]!r}")
    return 0.5 * (K + K.T)


# --------------------------------------------------------------------------- #
# Linear algebra of the dual
# --------------------------------------------------------------------------- #
def _symmetrize_lower(A: np.ndarray) -> np.ndarray:
    """Full symmetric matrix from the lower triangle of a LAPACK output."""
    L = np.tril(A)
    return L + np.tril(L, -1).T


def _pivoted_features(K: np.ndarray, rank_tol: float) -> np.ndarray:
    """Features ``Phi`` (r, n) with ``K ~ Phi^T Phi`` by pivoted Cholesky."""
    n = K.shape[0]
    tol = rank_tol * float(np.max(np.diag(K)))
    c, piv, rank, info = lapack.dpstrf(K, tol=tol, lower=1)
    if info < 0:  # pragma: no cover - LAPACK argument error
        raise SolverError(f"pivoted Cholesky (dpstrf) failed with info = {info}")
    rank = int(rank)
    L = np.tril(c[:, :rank])
    Phi = np.empty((rank, n))
    Phi[:, piv - 1] = L.T
    return Phi


class _InverseForm:
    r"""``W = (diag(alpha) + lam K^{-1})^{-1}``: exact when ``K = R^T R`` is full rank."""

    name = "inverse"

    def __init__(self, K: np.ndarray, Lk: np.ndarray, lam: float):
        Kinv, info = lapack.dpotri(Lk, lower=1)
        if info != 0:  # pragma: no cover - Lk came from a successful dpotrf
            raise SolverError(f"inverting the kernel matrix failed (dpotri info = {info})")
        self.lKinv = lam * _symmetrize_lower(Kinv)
        self.rank = K.shape[0]
        self._diag = np.diag_indices(K.shape[0])

    def factor(self, alpha: np.ndarray):
        S = self.lKinv.copy(order="F")
        S[self._diag] += alpha
        L, info = lapack.dpotrf(S, lower=1, overwrite_a=1)
        if info != 0:
            return None
        return L, 2.0 * float(np.sum(np.log(np.diag(L))))

    def W(self, fac) -> np.ndarray:
        Winv, info = lapack.dpotri(fac[0], lower=1, overwrite_c=1)
        if info != 0:  # pragma: no cover
            raise SolverError(f"inverting S(alpha) failed (dpotri info = {info})")
        return _symmetrize_lower(Winv)


class _FeatureForm:
    """``W = Phi^T M^{-1} Phi`` with ``M = Phi diag(alpha) Phi^T + lam I`` (r x r)."""

    name = "features"

    def __init__(self, Phi: np.ndarray, lam: float):
        self.Phi = np.asfortranarray(Phi)
        self.lam = lam
        self.rank = Phi.shape[0]
        self._diag = np.diag_indices(Phi.shape[0])

    def factor(self, alpha: np.ndarray):
        M = (self.Phi * alpha) @ self.Phi.T
        M[self._diag] += self.lam
        L, info = lapack.dpotrf(M, lower=1, overwrite_a=1)
        if info != 0:
            return None
        return L, 2.0 * float(np.sum(np.log(np.diag(L))))

    def W(self, fac) -> np.ndarray:
        V, info = lapack.dtrtrs(fac[0], self.Phi, lower=1)
        if info != 0:  # pragma: no cover
            raise SolverError(f"triangular solve failed (dtrtrs info = {info})")
        return V.T @ V


def _prepare_form(K: np.ndarray, lam: float, linalg: str, rank_tol: float):
    """Choose and build the linear-algebra form; returns ``(form, cond)``."""
    n = K.shape[0]
    Lk, info = lapack.dpotrf(K, lower=1, clean=1)
    cond = np.inf
    if info == 0:
        anorm = float(np.max(np.sum(np.abs(K), axis=0)))
        rcond, _ = lapack.dpocon(Lk, anorm, uplo="L")
        cond = 1.0 / rcond if rcond > 0 else np.inf
    if linalg == "inverse" and info != 0:
        raise SolverError("linalg='inverse' needs a positive definite kernel matrix, but its "
                          f"Cholesky factorisation failed at column {info}; use linalg='features' "
                          "or 'auto' (pivoted Cholesky)")
    if linalg == "inverse" or (linalg == "auto" and info == 0 and cond <= _INVERSE_COND_LIMIT):
        return _InverseForm(K, Lk, lam), cond
    Phi = _pivoted_features(K, rank_tol)
    r = Phi.shape[0]
    if r * (r + 1) // 2 + 1 < n:
        raise ValueError(
            f"kernel matrix has numerical rank {r} (pivoted Cholesky, relative tolerance "
            f"rank_tol = {rank_tol:g}), so an {r} x {r} PSD matrix B cannot meet the n = {n} "
            f"equality constraints (needs r (r + 1) / 2 + 1 >= n); use a kernel with a smaller "
            "scale/bandwidth, fewer points, or a smaller rank_tol")
    return _FeatureForm(Phi, lam), cond


def _cholesky_jitter(H: np.ndarray):
    """Cholesky of the Newton Hessian, adding a growing jitter if needed."""
    L, info = lapack.dpotrf(H, lower=1, overwrite_a=0)
    if info == 0:
        return L, 0.0
    base = float(np.mean(np.diag(H)))
    if not np.isfinite(base) or base <= 0:
        return None, np.nan
    for exponent in range(-14, -5, 2):
        jitter = base * 10.0 ** exponent
        Hj = H.copy()
        Hj[np.diag_indices_from(Hj)] += jitter
        L, info = lapack.dpotrf(Hj, lower=1, overwrite_a=1)
        if info == 0:
            return L, jitter
    return None, np.nan


@dataclass
class _DualSolution:
    alpha: np.ndarray
    c: float
    lam2: float
    iterations: int
    converged: bool
    status: str
    residual: np.ndarray
    max_jitter: float


def _solve_dual(form, f: np.ndarray, U: np.ndarray, nu: float, t: float, alpha0: np.ndarray,
                max_iter: int, tol: float, floor: float | None = None,
                stall_tol: float | None = None) -> _DualSolution:
    """Damped Newton on the dual with the constraint ``sum(alpha) = 1`` eliminated.

    Converged when the squared decrement is ``<= tol``, or ``<= stall_tol``
    and no longer falling (by 4x per step: rounding level). ``floor``: stop
    (not converged) once the vertex estimate ``c - nu/2 |z|^2`` falls below
    it, after at least 5 steps.
    """
    n = f.size
    ones = np.ones(n)
    sq = np.einsum("ij,ij->i", U, U) if nu > 0 else None
    UUt = nu * (U @ U.T) if nu > 0 else None

    alpha = alpha0.copy()
    fac = form.factor(alpha)
    if fac is None:
        raise SolverError("the starting point alpha is not in the domain M(alpha) > 0")
    c, lam2, residual = np.nan, np.inf, np.full(n, np.nan)
    lam2_prev = np.inf
    status, converged, max_jitter = "", False, 0.0
    steps = 0
    while True:
        W = form.W(fac)
        g = f - t * np.diag(W)
        if nu > 0:
            g = g - 0.5 * nu * sq + nu * (U @ (U.T @ alpha))
        H = W * W
        H *= t
        if nu > 0:
            H += UUt
        Lh, jitter = _cholesky_jitter(H)
        if Lh is None:
            status = "Newton Hessian t (W o W) + nu U U^T is not positive definite even with jitter"
            break
        max_jitter = max(max_jitter, jitter)
        sol, _ = lapack.dpotrs(Lh, np.column_stack([g, ones]), lower=1)
        u, w = sol[:, 0], sol[:, 1]
        c = float(u.sum() / w.sum())
        delta = u - c * w
        residual = g - c
        lam2 = float(delta @ residual)
        if not np.isfinite(lam2) or not np.isfinite(c):
            status = "Newton system produced non-finite values"
            break
        if lam2 < 0:
            status = f"Newton decrement is negative ({lam2:.3g}): Hessian numerically indefinite"
            break
        if lam2 <= tol:
            converged = True
            status = f"converged: Newton decrement {lam2:.3g} <= tol {tol:.3g}"
            break
        if stall_tol is not None and lam2 <= stall_tol and lam2 > 0.25 * lam2_prev:
            converged = True
            status = (f"converged to rounding: Newton decrement {lam2:.3g} <= {stall_tol:.3g} "
                      "stopped decreasing")
            break
        lam2_prev = lam2
        if steps >= max_iter:
            status = (f"maximum number of iterations ({max_iter}) reached; Newton decrement "
                      f"{lam2:.3g} > tol {tol:.3g}")
            break
        if floor is not None and steps >= 5:
            z = U.T @ alpha
            vertex = c - 0.5 * nu * float(z @ z)
            if vertex < floor:
                status = (f"stopped after {steps} steps: the parabola vertex estimate {vertex:.4g} "
                          f"fell below {floor:.4g} (normalised units), far under the nu = 0 bound")
                break
        # Damped step of self-concordance theory (the dual divided by t is
        # self-concordant): it stays inside M(alpha) > 0 and decreases the dual.
        # Longer steps (Armijo backtracking from the full step) were tried and
        # often needed more iterations.
        s = 1.0 / (1.0 + np.sqrt(lam2 / t))
        for _ in range(60):
            a_new = alpha - s * delta
            fac_new = form.factor(a_new)
            if fac_new is not None:
                break
            s *= 0.5          # only by rounding: the damped step stays in the domain
        else:
            status = "damped Newton step left the domain M(alpha) > 0"
            break
        alpha, fac = a_new, fac_new
        steps += 1
    return _DualSolution(alpha, c, lam2, steps, converged, status, residual, max_jitter)


# --------------------------------------------------------------------------- #
# nu checks and polish
# --------------------------------------------------------------------------- #
def _descend(X: np.ndarray, f: np.ndarray, start: np.ndarray, tree: cKDTree, k: int) -> int:
    """Steepest descent on the k-nearest-neighbour graph, from the sample nearest ``start``."""
    _, i = tree.query(start)
    i = int(i)
    _, nbrs = tree.query(X, k=min(k + 1, X.shape[0]))
    for _ in range(X.shape[0]):
        j = int(nbrs[i][np.argmin(f[nbrs[i]])])
        if f[j] >= f[i]:
            return i
        i = j
    return i  # pragma: no cover


def _in_box(z: np.ndarray, box: np.ndarray) -> bool:
    """``z`` inside ``box`` (closed; rounding slack ``1e-12`` of the width)."""
    slack = 1e-12 * (box[:, 1] - box[:, 0])
    return bool(np.all(z >= box[:, 0] - slack) and np.all(z <= box[:, 1] + slack))


def _nu_check(X, f_s, z, m_s, c0_s, box, tree) -> tuple[bool, str]:
    """Checks that the parabola centre ``z`` is in the basin of the best sample.

    Three tests, in normalised value units: ``z`` in ``box``; the parabola's
    vertex value ``m`` not more than ``_GAP_TOL`` below the ``nu = 0`` bound
    ``c0`` (both estimate ``min J``; a too-large ``nu`` pushes the parabola
    down); and steepest descent on the nearest-neighbour graph of the samples,
    started at the sample nearest ``z``, ending at a sample within
    ``_BASIN_TOL`` of the best value.
    """
    d = X.shape[1]
    if not _in_box(z, box):
        return False, f"the parabola centre z = {np.round(z, 6).tolist()} lies outside bounds"
    gap = float(c0_s - m_s)
    if gap > _GAP_TOL:
        return False, (f"the parabola vertex lies {gap:.3g} of the value range below the nu = 0 "
                       f"bound (more than {_GAP_TOL:g}), so the parabola does not touch the data")
    b = int(np.argmin(f_s))
    end = _descend(X, f_s, z, tree, k=max(2 * d + 2, 8))
    if f_s[end] - f_s[b] > _BASIN_TOL:
        return False, (f"z = {np.round(z, 6).tolist()} lies in the basin of the local minimum at sample "
                       f"{end} ({np.round(X[end], 6).tolist()}), not in that of the best sample {b}")
    return True, "z is in the basin of the best sample"


class _Interpolant:
    """Kernel interpolant of the (normalised) sample values, ``base + k(u, X) beta``.

    It interpolates the deviation from the best sample value, so that near
    the minimum the interpolated values are small (accurate), and where a
    compactly supported kernel leaves gaps the interpolant returns to the
    best value, not below it (no spurious minima in gaps). Ridge ``1e-10
    mean(diag K)``, raised tenfold (up to 8 times) until the Cholesky
    factorisation succeeds.
    """

    def __init__(self, X, f_s, K, kfn):
        n = X.shape[0]
        self.X, self.kfn = X, kfn
        self.base = float(np.min(f_s))
        ridge = 1e-10 * float(np.mean(np.diag(K)))
        A = K.copy()
        A[np.diag_indices(n)] += ridge
        self.beta = None
        for _ in range(8):
            L, info = lapack.dpotrf(A, lower=1)
            if info == 0:
                self.beta = lapack.dpotrs(L, (f_s - self.base)[:, None], lower=1)[0][:, 0]
                break
            A[np.diag_indices(n)] += 10 * ridge
            ridge *= 10
        self.ok = self.beta is not None

    def __call__(self, u) -> float:
        return self.base + float(_gram(self.kfn, np.asarray(u, float)[None, :], self.X)[0] @ self.beta)


def _polish(interp: _Interpolant, starts, box, radius):
    """Minimise the kernel interpolant locally, from each ``(label, start)``, inside ``box``.

    Returns ``(x, value, label)`` of the best local minimum (L-BFGS-B within
    ``box`` and within ``radius`` of the start).
    """
    from scipy.optimize import minimize

    best = None
    for label, start in starts:
        x0 = np.clip(start, box[:, 0], box[:, 1])
        lo = np.maximum(box[:, 0], x0 - radius)
        hi = np.minimum(box[:, 1], x0 + radius)
        res = minimize(interp, x0, method="L-BFGS-B", bounds=list(zip(lo, hi)),
                       options={"maxiter": 200, "ftol": 1e-14, "gtol": 1e-10})
        val = float(res.fun)
        if best is None or val < best[1]:
            best = (np.asarray(res.x, dtype=float), val, label)
    return best


# --------------------------------------------------------------------------- #
# Main entry point
# --------------------------------------------------------------------------- #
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
    points : array_like (n, dim)
        Sample locations ``u_j`` (shape ``(n,)`` for ``dim = 1``); distinct,
        ``n >= dim + 1``.
    values : array_like (n,)
        ``J(u_j)``. NaN and inf values are left out of the solve (counted
        in ``n_nonfinite``); at least ``max(dim + 1, 2)`` must be finite.
    kernel : None, object with ``gram(X, Y)``, or callable ``k(X, Y) -> (n_X, n_Y)``
        Default: Wendland :class:`~kncontrol.kernels.wendland.RadialKernel` with
        ``k = 2`` (native space :math:`H^{(d+1)/2+2}`, so the theorem's
        :math:`s > d/2 + 2` holds) and support radius given by ``kernel_scale``.
    kernel_scale : None, "median", "loo" or float
        Support radius of the default kernel (only with ``kernel=None``).
        ``None``/``"median"``: :func:`default_kernel_scale` (the median
        pairwise distance, the paper's sparsity rule). ``"loo"``: the
        candidate among ``(0.5, 0.7, 1, 1.4, 2, 2.8, 4)`` times the median
        distance, capped at the diameter of the points, with the smallest
        leave-one-out error of a kernel interpolant of the values
        (:func:`kncontrol.kernels.scales.loo_scale_search`, ridge ``1e-8``). On
        smooth objectives it picks wider supports and a more accurate ``z``
        (2-D, 256 Sobol points: mean ``z`` error 0.2-0.7% instead of 1.6-2.4%
        of the box width); on strongly oscillating ones the median rule was
        safer. A number is used as the radius.
    lam : float
        Trace penalty :math:`\lambda > 0` (typically 1e-3..1e-2); the
        certificate is :math:`O(\lambda)`-accurate. Relative to the value
        range when ``normalize``.
    eps : float
        Barrier precision; the barrier weight is ``t = eps / n`` (typically
        1e-3..1e-1; smaller is more precise but needs more Newton steps).
    nu : None, "auto" or float >= 0
        Parabola curvature, in the caller's units. ``0`` solves eq. (rudi)
        (no minimiser). ``None``/``"auto"``: ``nu = estimate_nu(points,
        values)`` (half the secant curvature of the samples around the best
        one); if the solution fails the basin checks, ``nu`` is multiplied by
        ``NU_SHRINK = 1/4`` and the problem re-solved (warm start), at most
        ``NU_RETRIES = 3`` times, then ``nu = 0``. A given ``nu > 0`` is
        checked the same way but never changed: a failure gives
        ``success = False`` and a warning.
    max_iter : int
        Maximum Newton steps per solve.
    tol : float, optional
        Stop when the squared Newton decrement :math:`\delta^\top H \delta \le`
        ``tol`` (normalised units). Default ``1e-14 * t``, well inside the
        quadratic-convergence region (the primal residual is then at rounding
        level); with the default the solve also stops, converged, once the
        decrement is below ``1e-6 * t`` and rounding keeps it from falling.
        ``tol = eps`` (i.e. ``t n``) is newton-sos's criterion.
    bounds : array_like (dim, 2), optional
        Box of the parameters (default: bounding box of ``points``); the
        points must lie in it, ``z`` is checked against it and the polish
        stays in it.
    normalize : bool
        Solve for ``(values - min) / (max - min)`` of the values kept (finite,
        not above the fence) and map back (reported as ``value_offset``,
        ``value_scale``). With ``False`` they are used as they are, and
        ``lam``, ``eps``, ``tol`` are in their units.
    outlier_fence : float >= 0 or None
        Fence multiple ``k``: samples with values above ``Q3 + k * IQR`` of
        the finite values are left out of the solve (see the module
        docstring; ``n_outliers``, ``outlier_level``). Default
        ``OUTLIER_FENCE = 10``. ``None``: no fence.
    polish : bool
        Also minimise a kernel interpolant of the samples locally (L-BFGS-B
        within ``bounds`` and within 10% of the box width of the start),
        from ``minimizer`` (or ``dual_mean``) and from the best sample.
    linalg : {"auto", "inverse", "features"}
        Form of the Newton step. ``"auto"``: ``"inverse"`` if ``K`` is
        positive definite with condition number at most 1e10, else
        ``"features"`` (pivoted Cholesky truncated at ``rank_tol``).
    rank_tol : float
        Relative residual (to ``max K_jj``) at which the pivoted Cholesky stops.
    blas_threads : int or None
        Limit the BLAS thread pool to this many threads during the call
        (``threadpoolctl``, restored on return; no limit if it is not
        installed). ``None`` keeps the process's setting. The default 1 is a
        measured choice: every Newton step is a handful of mid-size BLAS and
        LAPACK calls, and on the 2-core development machine shared with other
        jobs the 2-thread pool made the solve 3 to 30 times slower (n = 512:
        3.3 s with 1 thread, 8 to 140 s with 2), while an idle machine gains
        at most about 1.6x from the second core.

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
    >>> round(res.minimum, 2), np.round(res.minimizer, 2).tolist()   # parabola: m and z
    (-0.31, [-1.03])
    >>> np.round(res.polished_minimizer, 4).tolist(), round(res.polished_minimum, 4)
    ([-1.0356], -0.3054)
    >>> res.failed_checks, res.z_not_worse, bool(res.z_value_vs_best_sample < 0)
    ([], True, True)

    An outlier (an unstable candidate, say) and a NaN are left out, and the
    answer does not move.

    >>> f = J(u)
    >>> f[70], f[3] = 1e4, np.nan
    >>> out = kernel_sos_minimize(u, f, bounds=[(-2.0, 2.0)])
    >>> out.success, out.n_nonfinite, out.n_outliers, out.outlier_index.tolist()
    (True, 1, 1, [70])
    >>> round(out.minimum, 2), np.round(out.polished_minimizer, 4).tolist()
    (-0.31, [-1.0356])
    """
    threadpool_limits = None
    if blas_threads is not None:
        blas_threads = int(check_positive(blas_threads, "blas_threads", integer=True))
        try:
            from threadpoolctl import threadpool_limits
        except ImportError:  # pragma: no cover - threadpoolctl ships with scikit-learn
            threadpool_limits = None
    if threadpool_limits is not None:
        with threadpool_limits(limits=blas_threads, user_api="blas"):
            return _minimize(points, values, kernel, kernel_scale, lam, eps, nu, max_iter, tol,
                             bounds, normalize, polish, linalg, rank_tol, outlier_fence)
    return _minimize(points, values, kernel, kernel_scale, lam, eps, nu, max_iter, tol, bounds,
                     normalize, polish, linalg, rank_tol, outlier_fence)


_LOO_MULTIPLES = (0.5, 0.7, 1.0, 1.4, 2.0, 2.8, 4.0)


def _loo_scale(X: np.ndarray, f_s: np.ndarray) -> float:
    """Support radius by leave-one-out over multiples of the median distance (capped)."""
    from scipy.spatial.distance import pdist

    from kncontrol.kernels.wendland import RadialKernel
    from kncontrol.kernels.scales import loo_scale_search

    median = default_kernel_scale(X)
    diam = float(np.max(pdist(X)))
    cands = [m * median for m in _LOO_MULTIPLES if m * median <= diam * (1 + 1e-12)] or [median]
    kern = RadialKernel(dim=X.shape[1], k=2, scale=1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)       # jitter notices of wide supports
        best, _ = loo_scale_search(lambda s: kern.with_scale(s).gram(X), f_s, 1e-8, cands)
    return float(best)


def _minimize(points, values, kernel, kernel_scale, lam, eps, nu, max_iter, tol, bounds,
              normalize, polish, linalg, rank_tol, fence) -> KernelSOSResult:
    t_start = time.perf_counter()
    X_in = _as_points(points, "points")
    n_in, d = X_in.shape
    if n_in < d + 1:
        raise ValueError(f"points must have at least dim + 1 = {d + 1} rows for dim = {d}; got {n_in}")
    if n_in < 2:
        raise ValueError(f"points must have at least 2 rows; got {n_in}")
    f_in = _as_values(values, n_in, finite=False)
    lam = check_positive(lam, "lam")
    eps = check_positive(eps, "eps")
    max_iter = int(check_positive(max_iter, "max_iter", integer=True))
    if tol is not None:
        tol = check_positive(tol, "tol")
    rank_tol = check_positive(rank_tol, "rank_tol")
    if rank_tol >= 1:
        raise ValueError(f"rank_tol must be in (0, 1); got {rank_tol!r}")
    if linalg not in ("auto", "inverse", "features"):
        raise ValueError(f"linalg must be 'auto', 'inverse' or 'features'; got {linalg!r}")
    for flag, name in ((normalize, "normalize"), (polish, "polish")):
        if not isinstance(flag, (bool, np.bool_)):
            raise TypeError(f"{name} must be True or False; got {flag!r}")
    if fence is not None:
        fence = check_positive(fence, "outlier_fence", strict=False)
    if nu is None or (isinstance(nu, str) and nu == "auto"):
        nu_rule = "auto"
    elif isinstance(nu, str):
        raise ValueError(f"nu must be None, 'auto' or a number >= 0; got {nu!r}")
    else:
        nu = check_positive(nu, "nu", strict=False)
        nu_rule = "given"
    if bounds is None:
        lo, hi = X_in.min(axis=0), X_in.max(axis=0)
        pad = np.where(hi > lo, 0.0, 0.5)
        box = np.column_stack([lo - pad, hi + pad])
    else:
        box = as_box(bounds, "bounds", d)
        check_in_box(X_in, box, "points", tol=1e-12 * float(np.max(np.abs(box))) + 1e-12)

    # Values: leave out non-finite ones and those above the outlier fence,
    # then map [min, max] of the rest to [0, 1] (all reported).
    finite = np.isfinite(f_in)
    nonfinite = np.flatnonzero(~finite)
    if finite.any():
        level, spread, spread_rule, above = _outlier_fence(f_in[finite], fence)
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
    n = X.shape[0]
    _check_duplicates(X)
    if normalize:
        offset = float(np.min(f))
        scale = float(np.max(f) - offset)
        scale = scale if scale > 0 else 1.0
    else:
        offset, scale = 0.0, 1.0
    f_s = (f - offset) / scale

    # Kernel and linear algebra.
    if kernel is None:
        from kncontrol.kernels.wendland import RadialKernel
        if kernel_scale is None or (isinstance(kernel_scale, str) and kernel_scale == "median"):
            kernel_scale = default_kernel_scale(X)
        elif isinstance(kernel_scale, str) and kernel_scale == "loo":
            kernel_scale = _loo_scale(X, f_s)
        elif isinstance(kernel_scale, str):
            raise ValueError(f"kernel_scale must be None, 'median', 'loo' or a positive number; "
                             f"got {kernel_scale!r}")
        else:
            kernel_scale = check_positive(kernel_scale, "kernel_scale")
        kernel = RadialKernel(dim=d, k=2, scale=kernel_scale)
    elif kernel_scale is not None:
        raise TypeError("kernel_scale applies to the default kernel only; got a kernel and "
                        f"kernel_scale={kernel_scale!r} (set the scale on the kernel itself)")
    kfn = _kernel_function(kernel)
    K = _kernel_matrix(kfn, X)
    form, cond = _prepare_form(K, lam, linalg, rank_tol)

    t = eps / n
    # Default: far inside the quadratic-convergence region (the residual is
    # then at rounding level), with a stop when rounding stalls the decrement.
    tol_, stall = (1e-14 * t, 1e-6 * t) if tol is None else (tol, None)
    centre = X.mean(axis=0)
    U = X - centre

    # Eq. (rudi) first: its bound c0 is the reference of the nu checks, and its
    # alpha a warm start for eq. (rudi.2) (a few Newton steps instead of many).
    tree = cKDTree(X)
    sol0 = _solve_dual(form, f_s, U, 0.0, t, np.full(n, 1.0 / n), max_iter, tol_, stall_tol=stall)
    history = [{"nu": 0.0, "iterations": sol0.iterations, "converged": sol0.converged,
                "passed": True, "reason": sol0.status}]
    total = sol0.iterations
    if nu_rule == "auto":
        nu_s = NU_FRACTION * _secant_curvature(X, f_s, None)
    else:
        nu_s = nu / scale
    sol, passed, reason = sol0, True, ""
    if nu_s > 0 and sol0.converged:
        attempt = 0
        while True:
            sol = _solve_dual(form, f_s, U, nu_s, t, sol0.alpha, max_iter, tol_,
                              floor=sol0.c - _ABORT_GAP, stall_tol=stall)
            total += sol.iterations
            z_c = U.T @ sol.alpha
            m_s = sol.c - 0.5 * nu_s * float(z_c @ z_c)
            passed, reason = False, sol.status
            if sol.converged:
                passed, reason = _nu_check(X, f_s, z_c + centre, m_s, sol0.c, box, tree)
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

    z_c = U.T @ sol.alpha
    z = z_c + centre
    m_s = sol.c - 0.5 * nu_s * float(z_c @ z_c)
    has_z = nu_s > 0
    converged = bool(sol0.converged and sol.converged)
    residual_s = float(np.max(np.abs(sol.residual)))
    # Certificate check: the certificate is exact for the values f_j - r_j
    # (r = primal residual), so it is within the method's own O(lam) accuracy
    # when max |r| <= lam (normalised units).
    certificate_ok = bool(np.isfinite(residual_s) and residual_s <= lam)

    # Kernel interpolant of the (normalised) values: its value at z (the
    # z_not_worse check) and the polish.
    interp = _Interpolant(X, f_s, K, kfn) if (has_z or polish) else None
    b = int(np.argmin(f))
    z_in = basin = z_val = z_gap = z_tol = z_ok = None
    if has_z:
        z_in = _in_box(z, box)
        basin = bool(passed and sol.converged)
        if interp.ok:
            z_val_s = interp(np.clip(z, box[:, 0], box[:, 1]))
            z_val = offset + scale * z_val_s
            z_gap = z_val - float(f[b])
            z_tol = _Z_TOL * (spread if spread > 0 else scale)
            z_ok = bool(z_gap <= z_tol)
    success = bool(converged and certificate_ok
                   and (not has_z or (z_in and basin and z_ok is True)))

    if not sol0.converged:
        status = f"eq. (rudi) solve (nu = 0): {sol0.status}" + (
            "; the nu > 0 problem was not attempted" if nu_rule == "auto" or nu > 0 else "")
    elif not sol.converged:
        status = (f"eq. (rudi.2) solve with nu = {nu_s * scale:.4g}: {sol.status}. A nu above the "
                  "curvature bound J(u) - J* >= nu/2 |u - u*|^2 makes the dual drift; the samples "
                  f"suggest nu <= {_secant_curvature(X, f_s, None) * scale:.4g} "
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
                       f"{z_gap:.4g} above the best sample value {float(f[b]):.6g} (tolerance "
                       f"{z_tol:.3g})")
    if outliers.size or nonfinite.size:
        status += (f"; left out {nonfinite.size} non-finite value(s) and {outliers.size} above the "
                   f"outlier fence {level:.6g}")
    jit = max(sol0.max_jitter, sol.max_jitter)
    if jit > 0:
        status += f"; Hessian jitter up to {jit:.2g} was needed"

    minimum = offset + scale * m_s
    nu_out = nu_s * scale
    # The paper's c in the caller's coordinates: m + nu/2 |z|^2.
    lower_bound = minimum + 0.5 * nu_out * float(z @ z)

    pol_x = pol_v = pol_start = None
    if polish and interp.ok:
        width = box[:, 1] - box[:, 0]
        first = ("minimizer" if has_z else "dual_mean", z)
        starts = [first] if np.linalg.norm(z - X[b]) == 0 else [first, ("best_sample", X[b])]
        out = _polish(interp, starts, box, 0.1 * width)
        pol_x, pol_v, pol_start = out[0], offset + scale * out[1], out[2]

    result = KernelSOSResult(
        minimum=float(minimum), lower_bound=float(lower_bound),
        minimizer=z.copy() if has_z else None,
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
        warnings.warn(f"kernel_sos_minimize: {status}", RuntimeWarning, stacklevel=3)
    return result
