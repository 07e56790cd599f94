"""The result of :func:`~kncontrol.optimize.kernel_sos_minimize`: :class:`KernelSOSResult`."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.linalg import lapack

from kncontrol._results import Result
from kncontrol.optimize.dual import pivoted_features
from kncontrol.optimize.inputs import gram, kernel_function

__all__ = ["KernelSOSResult"]


@dataclass(frozen=True, repr=False)
class KernelSOSResult(Result):
    """Outcome of :func:`~kncontrol.optimize.kernel_sos_minimize`; all values are in the caller's units.

    Frozen (its arrays are not copied: treat them as read-only); :meth:`summary`
    (also its ``repr``) and :meth:`to_dict` (JSON-able) describe it.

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

    and, when a parabola centre is reported (``nu > 0``):

    * ``z_in_bounds``: the parabola centre ``z`` (``sos_centre``) lies in ``bounds``;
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
    as good as the interpolant: where the interpolant is wrong at ``z`` it
    can pass a ``z`` whose true value is well above the best sample's (an
    example is on the docs page ``docs/concepts/kernel-sos.md``).
    A minimum on the boundary of the box (outside the theorem's
    assumptions) is not detected either. With ``nu = 0`` there is no
    parabola centre, and ``success`` only means ``converged`` and
    ``certificate_ok``. Nor does ``success`` speak for the polished point
    (the interpolant's minimiser), which ``minimizer`` holds when the polish
    ran and was at least as good as ``z`` on the interpolant.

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
    minimizer : ndarray, shape (dim,), or None
        The best estimate of the minimiser (``minimizer_source`` says which):
        ``polished_minimizer`` when the polish ran and its interpolant value
        is at most the interpolant's value at ``sos_centre`` (or there is no
        ``sos_centre``), else ``sos_centre``; ``None`` when neither exists
        (``nu = 0`` and ``polish=False``). Neither is checked against the
        sampled function: the caller should evaluate it.
    sos_centre : ndarray, shape (dim,), or None
        Parabola centre ``z = sum_j alpha_j u_j`` of eq. (rudi.2) (``nu > 0``),
        the point the checks behind ``success`` are about; ``None`` for ``nu = 0``.
    polished_minimizer : ndarray, shape (dim,), or None
        Local minimum (within ``bounds``) of a kernel interpolant of the
        samples the solver used, started from ``sos_centre`` (or
        ``dual_mean``) and from the best sample, and the interpolant's value
        there (not a value of the sampled function, and not checked against
        it: the caller should evaluate it); ``None`` with ``polish=False``.
    polished_minimum : float or None
        The interpolant's value at ``polished_minimizer`` (not a value of the sampled
        function); ``None`` with ``polish=False``.
    nu0_minimum : float
        ``c`` of eq. (rudi) (``nu = 0``), which is always solved first; the
        reference of the ``nu`` checks. Equals ``minimum`` when ``nu = 0``.
    alpha : ndarray, shape (n,)
        Dual solution of the final solve (sums to 1, not sign constrained),
        one weight per row of ``points`` (the samples with finite values).
    dual_mean : ndarray, shape (dim,)
        ``sum_j alpha_j u_j`` for every ``nu`` (equals ``sos_centre`` when ``nu > 0``).
    nu : float
        Curvature used (caller's units: value per squared point unit).
    nu_rule : str
        ``"given"``, or ``"auto"`` (secant rule, see :func:`~kncontrol.optimize.estimate_nu`).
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
    newton_decrement : float
        Final squared Newton decrement :math:`\\delta^\\top H \\delta` (normalised
        value units), the quantity compared with ``tol``.
    status : str
        Human-readable outcome, with the reason on failure.
    primal_residual : float
        :math:`\\max_j |f_j - c - \\tfrac{\\nu}{2}|u_j|^2 + \\nu u_j^\\top z - \\Phi_j^\\top B \\Phi_j|`
        with :math:`B = t M(\\alpha)^{-1}`.
    lam : float
        Regularisation ``lambda``.
    eps : float
        Barrier precision.
    tol : float
        Stopping tolerance on the squared Newton decrement (normalised units).
    t : float
        Barrier weight ``t = eps / n`` (normalised units).
    value_offset : float
        The solver saw ``(values - value_offset) / value_scale``:
        ``value_offset`` is the smallest finite value and ``value_scale`` the
        range of the values the solver used (at most ``outlier_level - min f``),
        both 0 and 1 with ``normalize=False``.
    value_scale : float
        See ``value_offset``.
    kernel : object or callable
        The kernel used (the default :class:`~kncontrol.kernels.RadialKernel` included).
    kernel_scale : float or None
        Support radius of the default kernel (``None`` for a caller's kernel).
    linalg : str
        ``"inverse"`` or ``"features"``.
    rank : int
        Number of kernel features (``n`` unless truncated).
    kernel_condition : float
        Estimated 1-norm condition number of ``K`` (``inf`` if it is singular).
    sample_minimum : float
        Best sampled value (among the finite values), for reference.
    sample_minimizer : ndarray, shape (dim,)
        The point of ``sample_minimum``.
    bounds : ndarray, shape (dim, 2)
        The search box.
    time_s : float
        Wall time of the whole call.
    points : ndarray or None, default=None
        The samples the solver used: the rows with finite values at or below
        ``outlier_level`` (used by :meth:`certificate`).
    values : ndarray or None, default=None
        Their values.
    certificate_ok : bool, default=False
        ``primal_residual <= lam * value_scale``.
    z_in_bounds : bool or None, default=None
        Check on ``sos_centre`` (above): ``z`` lies in ``bounds``; ``None`` when there is no
        ``sos_centre`` (``nu = 0``).
    basin_ok : bool or None, default=None
        Check on ``sos_centre`` (above): the ``nu`` checks passed; ``None`` when there is no
        ``sos_centre``.
    z_interpolant_value : float or None, default=None
        The kernel interpolant at ``z`` (clipped to ``bounds``).
    z_value_vs_best_sample : float or None, default=None
        ``z_interpolant_value - sample_minimum``; negative: the interpolant
        puts ``z`` below the best sample.
    z_tolerance : float or None, default=None
        Threshold of ``z_not_worse``: ``1e-3 * value_spread`` (the range
        scale if the spread is 0).
    z_not_worse : bool or None, default=None
        Check on ``sos_centre`` (above): the interpolant at ``z`` is at most ``z_tolerance``
        above the best sample value; ``None``
        when there is no ``sos_centre``, or when the interpolant could not be factorised.
    polish_start : str or None, default=None
        Which start gave ``polished_minimizer``: ``"sos_centre"`` (``z``),
        ``"dual_mean"`` (``nu = 0``) or ``"best_sample"``.
    minimizer_source : str or None, default=None
        ``"polish"``, ``"sos_centre"`` or ``None`` (no ``minimizer``).
    n_input : int, default=0
        Rows of ``points`` given.
    n_nonfinite : int, default=0
        How many samples had a NaN or inf value (left out of the solve).
    nonfinite_index : ndarray of int or None, default=None
        Which (indices into the input rows).
    outlier_fence : float or None, default=None
        The fence multiple ``k`` used (``None``: no fence).
    outlier_level : float, default=inf
        Samples with values above it were left out (``inf``: no fence).
        ``Q3 + k * value_spread`` (or ``Q90 + k * value_spread`` with the
        10-90% rule), quantiles of the finite values.
    value_spread : float, default=nan
        Robust spread of the finite values: the interquartile range, or the
        10-90% range if the IQR is 0 (``spread_rule`` says which).
    spread_rule : str, default=""
        Which spread ``value_spread`` is: the interquartile range or the 10-90% range.
    n_outliers : int, default=0
        How many samples were above the fence.
    outlier_index : ndarray of int or None, default=None
        Which (indices into the input rows).
    """

    minimum: float
    lower_bound: float
    minimizer: np.ndarray | None
    sos_centre: np.ndarray | None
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
    minimizer_source: str | None = None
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

    # to_dict(): every field (non-finite numbers as None), the kernel last (its to_dict(), else its repr),
    # then the checks
    _exclude = ("kernel",)
    _dict_extra = ("kernel", "checks", "failed_checks")
    _none_if_nonfinite = True

    @property
    def checks(self) -> dict:
        """The checks behind ``success``: name -> ``True``/``False`` (``None``: not applicable).

        ``success`` is ``True`` exactly when no entry is ``False`` and none of
        the checks on ``sos_centre`` is missing for ``nu > 0``.
        """
        return {"converged": self.converged, "certificate_ok": self.certificate_ok,
                "z_in_bounds": self.z_in_bounds, "basin_ok": self.basin_ok,
                "z_not_worse": self.z_not_worse}

    @property
    def failed_checks(self) -> list:
        """Names of the checks in ``checks`` that failed (empty when ``success``).

        For ``nu > 0`` a check on ``sos_centre`` that could not be made
        (``None``) counts as failed.
        """
        out = [k for k, v in self.checks.items() if v is False]
        if self.nu > 0:
            out += [k for k in ("z_in_bounds", "basin_ok", "z_not_worse") if self.checks[k] is None]
        return out

    def summary(self) -> str:
        """A few lines: outcome, estimates and solver statistics.

        Examples
        --------
        >>> from kncontrol.optimize import kernel_sos_minimize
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
        if self.minimizer_source == "polish":
            source = f" (polished from {self.polish_start}: interpolant value {self.polished_minimum:.6g})"
        elif self.minimizer_source == "sos_centre":
            source = " (the SoS parabola centre)"
        else:
            source = ""
        extra = ""
        if self.sos_centre is not None and self.minimizer_source != "sos_centre":
            extra += f"\n  sos_centre  = {vec(self.sos_centre)}"
        if self.polished_minimizer is not None and self.minimizer_source != "polish":
            extra += f"\n  polished    = {vec(self.polished_minimizer)} (value {self.polished_minimum:.6g})"
        return (
            f"KernelSOSResult({'success' if self.success else 'FAILED'}: {self.status})\n"
            f"  minimum     = {self.minimum:.6g} (lower_bound c = {self.lower_bound:.6g}; "
            f"best sample {self.sample_minimum:.6g})\n"
            f"  minimizer   = {vec(self.minimizer)}{source}{extra}\n"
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
        Phi : ndarray, shape (r, n)
        B : ndarray, shape (r, r)
        residual : ndarray, shape (n,)
            ``values - lower_bound - nu/2 |u|^2 + nu u^T z - diag(Phi^T B Phi)``
            (caller's units; ``z = 0`` terms vanish for ``nu = 0``).

        Examples
        --------
        ``B`` is positive semidefinite and the certificate reproduces the values:

        >>> from kncontrol.optimize import kernel_sos_minimize
        >>> u = np.linspace(-1.0, 1.0, 21)
        >>> f = (u - 0.3) ** 2 + 0.1
        >>> res = kernel_sos_minimize(u, f, bounds=[(-1.0, 1.0)], polish=False)
        >>> Phi, B, resid = res.certificate()
        >>> Phi.shape, B.shape, bool(res.nu > 0)
        ((21, 21), (21, 21), True)
        >>> bool(np.linalg.eigvalsh(B).min() >= 0), bool(np.abs(resid).max() < 1e-8)
        (True, True)
        >>> z = res.sos_centre
        >>> lhs = f - res.lower_bound - res.nu / 2 * u ** 2 + res.nu * u * z[0]
        >>> bool(np.allclose(lhs, np.diag(Phi.T @ B @ Phi), atol=1e-8))
        True
        """
        K = gram(kernel_function(self.kernel), self.points)
        Lk, info = lapack.dpotrf(K, lower=1, clean=1)
        if info == 0:
            Phi = np.ascontiguousarray(Lk.T)
        else:
            Phi = pivoted_features(K, 1e-12)
        M = (Phi * self.alpha) @ Phi.T
        M[np.diag_indices_from(M)] += self.lam
        B = self.t * self.value_scale * np.linalg.inv(M)
        B = 0.5 * (B + B.T)
        quad = np.einsum("ij,ij->j", Phi, B @ Phi)
        resid = self.values - self.lower_bound - quad
        if self.nu > 0:
            z = self.sos_centre
            resid = resid - 0.5 * self.nu * np.sum(self.points ** 2, axis=1) + self.nu * self.points @ z
        return Phi, B, resid

