"""Tests of the kernel sum-of-squares optimiser (kncontrol.optimize: kernel_sos, dual, result, ...).

Layers: exact references (multimodal test functions with known global minima
in 1-3 dimensions, a 4-D function with a known minimiser where the method
beats the best sample), cross-method agreement (newton-sos on the same kernel
matrix, the two linear-algebra forms against each other, a solve without the
left-out samples), properties of the certificate (primal residual, B PSD,
invariances), the automatic nu rule, robust value handling (outliers,
non-finite values), the checks behind ``success``, and every error path.
"""
from __future__ import annotations

import dataclasses
import json
import warnings

import newton_sos
import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist
from scipy.stats import qmc

import kncontrol
from kncontrol.optimize import kernel_sos as ks
from kncontrol.optimize import KernelSOSResult, default_kernel_scale, estimate_nu, kernel_sos_minimize
from kncontrol.optimize.checks import GAP_TOL
from kncontrol.optimize.inputs import outlier_fence
from kncontrol.optimize.parameters import LOO_MULTIPLES


# --------------------------------------------------------------------------- #
# Test functions (literature minimisers, refined to full precision below)
# --------------------------------------------------------------------------- #
def forrester(x):            # [0, 1]; two basins, global min 0.757249 -> -6.02074
    x = x[:, 0]
    return (6 * x - 2) ** 2 * np.sin(12 * x - 4)


def gramacy_lee(x):          # [0.5, 2.5]; ~10 basins, global min 0.548563 -> -0.869011
    x = x[:, 0]
    return np.sin(10 * np.pi * x) / (2 * x) + (x - 1) ** 4


def styblinski_tang(x):      # [-5, 5]^d; 2^d basins, global min -2.903534 (each) -> -39.16617 d
    return 0.5 * np.sum(x ** 4 - 16 * x ** 2 + 5 * x, axis=1)


_SHIFT = np.array([0.37, -0.61])


def rastrigin_shifted(x):    # [-2, 2]^2; 16 basins, global min _SHIFT -> -2
    y = x - _SHIFT
    return np.sum(y ** 2 - np.cos(2 * np.pi * y), axis=1)


_A3, _B3 = np.array([0.3, -0.2, 0.25]), np.array([-0.5, 0.5, -0.4])


def two_basin(x):            # [-1, 1]^3; global basin near _A3, second basin near _B3
    return (1.0 - np.exp(-np.sum((x - _A3) ** 2, 1) / 0.32)
            - 0.7 * np.exp(-np.sum((x - _B3) ** 2, 1) / 0.18) + 0.2 * np.sum(x ** 2, 1))


def _bowl(x):                # downstream-like: one smooth, anisotropic basin in [-1, 1]^2
    y = x - np.array([0.31, -0.42])
    q = 3 * y[:, 0] ** 2 + y[:, 1] ** 2 + y[:, 0] * y[:, 1]
    return np.log1p(q) + 0.05 * np.sin(3 * x[:, 0])


# name: function, box, literature minimiser, (tol minimum [share of value range],
#       tol minimizer z, tol polished [share of box width]), log2(n)
CASES = {
    "forrester-1d": (forrester, [(0.0, 1.0)], [0.757249], (2e-3, 0.01, 1e-3), 7),
    "gramacy-lee-1d": (gramacy_lee, [(0.5, 2.5)], [0.548563], (2e-3, 0.01, 1e-3), 7),
    "styblinski-tang-2d": (styblinski_tang, [(-5.0, 5.0)] * 2, [-2.903534] * 2, (5e-3, 0.03, 4e-3), 8),
    "rastrigin-2d": (rastrigin_shifted, [(-2.0, 2.0)] * 2, _SHIFT, (0.02, 0.04, 4e-3), 8),
    "two-basin-3d": (two_basin, [(-1.0, 1.0)] * 3, _A3, (0.07, 0.1, 0.015), 8),
}


def _sobol(box, m, seed=0):
    box = np.asarray(box, dtype=float)
    u = qmc.Sobol(box.shape[0], scramble=True, seed=seed).random_base2(m)
    return box[:, 0] + u * (box[:, 1] - box[:, 0])


def _truth(fun, x0):
    res = minimize(lambda x: fun(np.atleast_2d(x))[0], np.asarray(x0, float), method="Nelder-Mead",
                   options={"xatol": 1e-12, "fatol": 1e-14, "maxiter": 20000})
    return res.x, float(res.fun)


@pytest.fixture(scope="module", params=sorted(CASES))
def case(request):
    fun, box, x0, tols, m = CASES[request.param]
    X = _sobol(box, m)
    f = fun(X)
    xstar, fstar = _truth(fun, x0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = kernel_sos_minimize(X, f, bounds=box)
    # It warns exactly when it does not succeed (z_not_worse fails on two cases).
    assert any(issubclass(w.category, RuntimeWarning) for w in caught) == (not res.success)
    return request.param, X, f, np.asarray(box), xstar, fstar, tols, res


# --------------------------------------------------------------------------- #
# Exact references: known global minima
# --------------------------------------------------------------------------- #
def test_known_global_minima(case):
    name, X, f, box, xstar, fstar, (tol_min, tol_z, tol_pol), res = case
    fun = CASES[name][0]
    assert X.shape[0] <= 300
    # Every check but z_not_worse passes on every case; z_not_worse says whether
    # the interpolant puts z at or below the best sample, and on these cases it
    # agrees with the true function (styblinski-tang-2d and two-basin-3d: z is
    # truly worse than the best sample, by 0.08 and 0.011 > z_tolerance).
    assert res.converged and res.certificate_ok and res.z_in_bounds and res.basin_ok, res.status
    true_gap = fun(res.sos_centre[None, :])[0] - f.min()
    assert res.z_not_worse == bool(true_gap <= res.z_tolerance), (name, true_gap, res.z_tolerance)
    assert res.success == res.z_not_worse
    assert res.n_outliers == 0 and res.n_nonfinite == 0
    assert res.nu_rule == "auto" and res.nu > 0
    rng, width = np.ptp(f), np.max(box[:, 1] - box[:, 0])
    assert abs(res.minimum - fstar) <= tol_min * rng, name
    assert abs(res.nu0_minimum - fstar) <= tol_min * rng, name
    assert np.linalg.norm(res.sos_centre - xstar) <= tol_z * width, name
    assert np.linalg.norm(res.polished_minimizer - xstar) <= tol_pol * width, name
    assert abs(res.polished_minimum - fstar) <= tol_min * rng, name
    # eq. (rudi) certifies values - c >= 0 at the samples: c is below the best sample.
    assert res.nu0_minimum < res.sample_minimum


def test_result_carries_units_and_diagnostics(case):
    name, X, f, box, xstar, fstar, tols, res = case
    assert isinstance(res, KernelSOSResult)
    assert res.value_offset == pytest.approx(f.min())
    assert res.value_scale == pytest.approx(np.ptp(f))
    assert res.alpha.shape == (X.shape[0],)
    assert res.alpha.sum() == pytest.approx(1.0, abs=1e-10)
    np.testing.assert_allclose(res.dual_mean, X.T @ res.alpha, atol=1e-12)
    np.testing.assert_allclose(res.sos_centre, res.dual_mean)
    assert res.newton_decrement <= res.tol
    assert res.iterations <= res.total_iterations
    # lower_bound is the paper's c of eq. (rudi.2) in the caller's coordinates.
    z = res.sos_centre
    assert res.lower_bound == pytest.approx(res.minimum + 0.5 * res.nu * z @ z, rel=1e-12, abs=1e-12)
    text = repr(res)
    for key in ("minimum", "minimizer", "polished", "nu =", "iterations", "success"):
        assert key in text


@pytest.mark.parametrize("kernel_scale, tol_z", [(None, 0.035), ("loo", 0.012)])
def test_downstream_bowl_minimizer_precision(kernel_scale, tol_z):
    """Single smooth basin, 2-D box, 256 Sobol points (spacing 6% of the width).

    The parabola centre is about half a sample spacing accurate with the
    median-distance kernel, better with the leave-one-out scale; the polish
    on the kernel interpolant reaches 1e-3 of the box width either way.
    """
    box = [(-1.0, 1.0)] * 2
    X = _sobol(box, 8, seed=3)
    xstar, fstar = _truth(_bowl, [0.3, -0.4])
    res = kernel_sos_minimize(X, _bowl(X), kernel_scale=kernel_scale, bounds=box)
    assert res.success, res.status
    assert np.linalg.norm(res.sos_centre - xstar) <= tol_z * 2.0
    assert np.linalg.norm(res.polished_minimizer - xstar) <= 1e-3 * 2.0
    assert abs(res.polished_minimum - fstar) <= 1e-4


def test_loo_kernel_scale_is_a_candidate_within_the_diameter():
    from scipy.spatial.distance import pdist

    box = [(-1.0, 1.0)] * 2
    X = _sobol(box, 7)
    res = kernel_sos_minimize(X, _bowl(X), kernel_scale="loo", nu=0.0, polish=False)
    median = default_kernel_scale(X)
    assert min(abs(res.kernel_scale / median - m) for m in LOO_MULTIPLES) < 1e-9
    assert res.kernel_scale <= pdist(X).max()
    fixed = kernel_sos_minimize(X, _bowl(X), kernel_scale=0.7, nu=0.0, polish=False)
    assert fixed.kernel_scale == 0.7 and float(fixed.kernel.scale) == 0.7


# A 4-D function with an exactly known minimiser: a convex quadratic (eigenvalues
# 0.6..2) plus 0.1 sum(1 - cos 3 y_i), whose curvature 0.9 cos(3 y_i) makes the sum
# non-convex where cos(3 y_i) < -2/3 along the flattest direction. Both terms are
# >= 0 and vanish only at y = 0, so x* = _X4 is the unique global minimiser, J* = 0.
_X4 = np.array([0.31, -0.27, 0.18, -0.42])
_Q4 = np.linalg.qr(np.random.default_rng(1).standard_normal((4, 4)))[0]
_A4 = _Q4 @ np.diag(np.linspace(0.6, 2.0, 4)) @ _Q4.T


def _quad_cos_4d(x):
    y = x - _X4
    return 0.5 * np.einsum("ij,jk,ik->i", y, _A4, y) + 0.1 * np.sum(1.0 - np.cos(3.0 * y), axis=1)


def test_reference_4d_function_is_nonconvex_with_known_minimum():
    """The reference itself: J(x*) = 0 <= J elsewhere, and the Hessian is indefinite somewhere."""
    G = _sobol([(-1.0, 1.0)] * 4, 14, seed=7)
    assert _quad_cos_4d(_X4[None, :])[0] == 0.0
    assert _quad_cos_4d(G).min() > 0.0
    # Hessian A + diag(0.9 cos(3 y)): its smallest eigenvalue at y = pi/3 (cos = -1) is 0.6 - 0.9 < 0.
    assert np.linalg.eigvalsh(_A4 + np.diag(np.full(4, -0.9))).min() < 0.0


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_kernel_sos_beats_the_best_sample_in_4d(seed):
    """Where the method matters: 256 Sobol points in [-1, 1]^4 (mean nearest-neighbour
    distance 0.35-0.37), so the best sample is 0.31-0.41 from x*.

    The parabola centre z alone is closer to x* than the best sample and has a
    lower true value; the polished point (the interpolant minimised from z and
    from the best sample) is 4x closer and its true value 10x lower. Measured
    over these seeds: |z - x*| / |u_b - x*| = 0.60-0.90, |p - x*| / |u_b - x*| =
    0.11-0.23, J(p) / J(u_b) = 0.012-0.043 (J* = 0). Replacing the optimiser by
    the best sample (or returning it as z) fails every assertion on the margins.
    (With the default median kernel scale instead of "loo", the polish reaches
    0.26-0.64 of the best sample's distance on the same points.)
    """
    X = _sobol([(-1.0, 1.0)] * 4, 8, seed=seed)
    f = _quad_cos_4d(X)
    res = kernel_sos_minimize(X, f, kernel_scale="loo", bounds=[(-1.0, 1.0)] * 4)
    assert res.success, res.status
    e_best = np.linalg.norm(res.sample_minimizer - _X4)
    np.testing.assert_array_equal(res.sample_minimizer, X[np.argmin(f)])
    assert res.sample_minimum == f.min() > 0.0
    e_z = np.linalg.norm(res.sos_centre - _X4)
    assert e_z < e_best
    assert _quad_cos_4d(res.sos_centre[None, :])[0] < f.min()
    e_pol = np.linalg.norm(res.polished_minimizer - _X4)
    assert e_pol <= 0.25 * e_best
    assert _quad_cos_4d(res.polished_minimizer[None, :])[0] <= 0.1 * f.min()


# --------------------------------------------------------------------------- #
# Robust value handling: outliers and non-finite values
# --------------------------------------------------------------------------- #
_X3 = np.array([0.3, -0.25, 0.1])


def _bowl3(x):               # smooth, convex, minimiser _X3 (value 0)
    y = x - _X3
    return np.sum(y ** 2, axis=1) + 0.5 * y[:, 0] * y[:, 1]


def test_outlier_fence_matches_a_hand_computation():
    rng = np.random.default_rng(5)
    f = rng.standard_normal(101)
    f[[7, 40]] = [50.0, 1e6]
    q1, q3 = np.percentile(f, [25, 75])
    level, spread, rule, above = outlier_fence(f, 10.0)
    assert rule == "IQR" and spread == pytest.approx(q3 - q1) and level == pytest.approx(q3 + 10 * (q3 - q1))
    assert np.flatnonzero(above).tolist() == [7, 40]
    # Zero IQR (a plateau on 80% of the samples): the 10-90% range, above Q90.
    g = np.concatenate([np.zeros(80), np.linspace(1.0, 4.0, 20)])
    level, spread, rule, above = outlier_fence(g, 10.0)
    q10, q90 = np.percentile(g, [10, 90])
    assert rule == "10-90% range" and level == pytest.approx(q90 + 10 * (q90 - q10)) and not above.any()
    # One value from the 10% to the 90% quantile: no fence.
    h = np.concatenate([np.zeros(90), [1.0, 1e9]])
    assert outlier_fence(h, 10.0)[0] == np.inf
    assert outlier_fence(f, None)[0] == np.inf


@pytest.mark.parametrize("rank", [0, 128, 255])
def test_one_outlier_value_is_left_out(rank):
    """One value replaced by 1e4 (at the best, the median and the worst sample).

    Reference: the same call on the data without that sample. Distance to x*
    within the sample spacing (mean nearest-neighbour distance h = 0.235 here):
    z within h, the polished point within h / 2 (measured: z 0.08-0.13, polish
    0.03-0.08). Without the fence the same data give a polished point more
    than h away (0.33-0.77 measured; z 0.08-0.53), and success=True in two of
    the three cases: the interpolant behind z_not_worse is spoiled by the
    spike too, so the checks cannot replace the fence.
    """
    box = [(-1.0, 1.0)] * 3
    X = _sobol(box, 8)
    f = _bowl3(X)
    h = float(np.mean(cKDTree(X).query(X, k=2)[0][:, 1]))
    i = int(np.argsort(f)[rank])
    g = f.copy()
    g[i] = 1e4
    res = kernel_sos_minimize(X, g, bounds=box)
    assert res.n_outliers == 1 and res.outlier_index.tolist() == [i]
    assert res.n_nonfinite == 0 and res.points.shape[0] == X.shape[0] - 1
    q1, q3 = np.percentile(g, [25, 75])
    assert res.outlier_level == pytest.approx(q3 + ks.OUTLIER_FENCE * (q3 - q1))
    assert res.value_spread == pytest.approx(q3 - q1) and res.spread_rule == "IQR"
    assert res.value_scale == pytest.approx(np.ptp(np.delete(f, i)))
    keep = np.arange(X.shape[0]) != i
    ref = kernel_sos_minimize(X[keep], f[keep], bounds=box)
    np.testing.assert_allclose(res.sos_centre, ref.sos_centre, rtol=0, atol=1e-12)
    np.testing.assert_allclose(res.polished_minimizer, ref.polished_minimizer, rtol=0, atol=1e-9)
    assert res.minimum == pytest.approx(ref.minimum, abs=1e-12)
    assert res.success == ref.success
    assert np.linalg.norm(res.sos_centre - _X3) <= h
    assert np.linalg.norm(res.polished_minimizer - _X3) <= 0.5 * h
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        raw = kernel_sos_minimize(X, g, bounds=box, outlier_fence=None)
    assert raw.n_outliers == 0 and raw.value_scale == pytest.approx(1e4 - f.min())
    assert np.linalg.norm(raw.polished_minimizer - _X3) > h


def test_outlier_free_data_give_the_plain_range_scaling():
    """Nothing above the fence: the same operations as without a fence."""
    X = _sobol([(-1.0, 1.0)] * 2, 7)
    f = _bowl(X)
    a = kernel_sos_minimize(X, f, polish=False)
    b = kernel_sos_minimize(X, f, polish=False, outlier_fence=None)
    assert a.n_outliers == 0 and a.outlier_level < np.inf and b.outlier_level == np.inf
    assert a.value_scale == b.value_scale == np.ptp(f)
    np.testing.assert_array_equal(a.sos_centre, b.sos_centre)
    assert a.minimum == b.minimum


def test_nonfinite_values_are_left_out_and_counted():
    box = [(-1.0, 1.0)] * 3
    X = _sobol(box, 7)
    f = _bowl3(X)
    g = f.copy()
    bad = [3, 17, 90]
    g[bad] = [np.nan, np.inf, -np.inf]
    res = kernel_sos_minimize(X, g, bounds=box)
    assert res.n_nonfinite == 3 and res.nonfinite_index.tolist() == bad
    assert res.n_input == X.shape[0] and res.points.shape[0] == X.shape[0] - 3
    assert "3 non-finite" in res.status
    keep = np.setdiff1d(np.arange(X.shape[0]), bad)
    ref = kernel_sos_minimize(X[keep], f[keep], bounds=box)
    np.testing.assert_allclose(res.sos_centre, ref.sos_centre, rtol=0, atol=1e-12)
    assert res.minimum == pytest.approx(ref.minimum, abs=1e-12)
    assert res.value_offset == pytest.approx(f[keep].min())


# --------------------------------------------------------------------------- #
# success: exactly the checks, each visible
# --------------------------------------------------------------------------- #
def test_success_false_names_the_failed_check_max_iter():
    X = _sobol([(0.0, 1.0)], 6)
    with pytest.warns(RuntimeWarning, match="maximum number of iterations"):
        res = kernel_sos_minimize(X, forrester(X), max_iter=1, polish=False)
    assert not res.success and not res.converged and "converged" in res.failed_checks
    assert res.sos_centre is None and res.minimizer is None and res.z_in_bounds is None   # nu > 0 never attempted


def test_success_false_names_the_failed_check_nu_too_large():
    """nu twice the curvature bound: converged, but the vertex gap check fails."""
    X = _sobol([(0.0, 1.0)], 7)
    f = forrester(X)
    with pytest.warns(RuntimeWarning, match="too large"):
        res = kernel_sos_minimize(X, f, nu=2.0 * estimate_nu(X, f, fraction=1.0), polish=False)
    assert res.converged and res.certificate_ok and res.z_in_bounds
    assert res.basin_ok is False and "basin_ok" in res.failed_checks and not res.success
    # The parabola vertex m lies below the nu = 0 bound by more than 1% of the range.
    assert (res.nu0_minimum - res.minimum) / np.ptp(f) > GAP_TOL


def test_success_false_names_the_failed_check_z_outside_bounds():
    """No minimum inside the box: a bowl centred at (1.5, 0), outside [-1, 1]^2.

    With nu at the full secant curvature the parabola centre leaves the box
    (z_1 = 1.0013), and the check says so. (The automatic nu shrinks nu twice
    and ends with z = (0.999, -0.044), next to the box minimiser (1, 0):
    success=True then, since the checks are about the samples, and a minimum
    on the boundary, outside the theorem's assumptions, is not detected.)
    """
    box = [(-1.0, 1.0)] * 2
    X = _sobol(box, 7)
    f = np.sum((X - np.array([1.5, 0.0])) ** 2, axis=1)
    with pytest.warns(RuntimeWarning, match="lies outside bounds"):
        res = kernel_sos_minimize(X, f, nu=estimate_nu(X, f, fraction=1.0), bounds=box)
    assert res.converged and res.certificate_ok
    assert res.sos_centre[0] > 1.0
    assert res.z_in_bounds is False and "z_in_bounds" in res.failed_checks and not res.success


def test_success_false_when_z_is_worse_than_the_best_sample():
    """two-basin-3d: z is in the right basin but 0.08 of the box width off; its true value
    is 0.011 above the best sample's, and the interpolant says so (0.0113)."""
    fun, box, x0, _, m = CASES["two-basin-3d"]
    X = _sobol(box, m)
    f = fun(X)
    with pytest.warns(RuntimeWarning, match="no better than the best sample"):
        res = kernel_sos_minimize(X, f, bounds=box)
    assert res.failed_checks == ["z_not_worse"] and not res.success
    true_gap = fun(res.sos_centre[None, :])[0] - f.min()
    assert true_gap > res.z_tolerance
    assert res.z_value_vs_best_sample == pytest.approx(true_gap, rel=0.1)
    assert res.z_tolerance == pytest.approx(1e-3 * res.value_spread)
    assert res.z_interpolant_value == pytest.approx(res.sample_minimum + res.z_value_vs_best_sample)


def test_checks_and_summary_line():
    u = np.linspace(-1.0, 1.0, 21)
    res = kernel_sos_minimize(u, (u - 0.3) ** 2, bounds=[(-1.0, 1.0)])
    assert res.success and res.failed_checks == []
    assert res.checks == {"converged": True, "certificate_ok": True, "z_in_bounds": True,
                          "basin_ok": True, "z_not_worse": True}
    assert res.primal_residual <= res.lam * res.value_scale
    zero = kernel_sos_minimize(u, (u - 0.3) ** 2, nu=0.0, polish=False)
    assert zero.success and zero.checks["z_in_bounds"] is None and zero.polish_start is None
    assert "checks behind success" in repr(res)


# --------------------------------------------------------------------------- #
# The result: best estimate, frozen, to_dict
# --------------------------------------------------------------------------- #
def test_minimizer_is_the_better_of_the_polish_and_the_parabola_centre(case):
    """``minimizer`` is the polished point when its interpolant value is at most z's, else z.

    On every test function the polish won, and it is the better point on the true function
    too: measured J(minimizer) - J* = 4e-14..0.02 against J(z) - J* = 6e-4..0.22, and
    |minimizer - x*| <= tol_pol * width (asserted in test_known_global_minima).
    """
    name, X, f, box, xstar, fstar, tols, res = case
    fun = CASES[name][0]
    assert res.polished_minimum <= res.z_interpolant_value
    assert res.minimizer_source == "polish" and res.minimizer is res.polished_minimizer
    assert fun(res.minimizer[None, :])[0] < fun(res.sos_centre[None, :])[0]
    lines = res.summary().splitlines()
    assert lines[2].startswith("  minimizer   = [") and f"polished from {res.polish_start}" in lines[2]
    assert lines[3].startswith("  sos_centre  = [")


def test_minimizer_without_polish_is_the_parabola_centre_and_with_nu_zero_the_polished_point():
    u = np.linspace(-1.0, 1.0, 21)
    f = (u - 0.3) ** 2
    raw = kernel_sos_minimize(u, f, bounds=[(-1.0, 1.0)], polish=False)
    assert raw.minimizer_source == "sos_centre" and raw.polished_minimizer is None
    np.testing.assert_array_equal(raw.minimizer, raw.sos_centre)
    np.testing.assert_allclose(raw.sos_centre, raw.alpha @ u[:, None], rtol=0, atol=1e-15)
    zero = kernel_sos_minimize(u, f, bounds=[(-1.0, 1.0)], nu=0.0)
    assert zero.sos_centre is None and zero.minimizer_source == "polish"
    assert zero.polish_start in ("dual_mean", "best_sample")
    # x* = 0.3: the interpolant's minimiser lies within 1% of the grid spacing 0.1 (measured 7.8e-4)
    assert abs(zero.minimizer[0] - 0.3) <= 1e-3


def test_result_is_frozen():
    u = np.linspace(-1.0, 1.0, 21)
    res = kernel_sos_minimize(u, (u - 0.3) ** 2, nu=0.0, polish=False)
    with pytest.raises(dataclasses.FrozenInstanceError):
        res.minimum = 0.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        res.minimizer = np.zeros(1)


def test_to_dict_is_json_and_holds_every_field():
    from kncontrol.kernels import kernel_from_dict

    X = _sobol([(-1.0, 1.0)] * 2, 6)
    f = _bowl(X)
    f[[4, 9]] = [np.nan, 1e6]
    res = kernel_sos_minimize(X, f, bounds=[(-1.0, 1.0)] * 2)
    d = json.loads(json.dumps(res.to_dict(), allow_nan=False))
    names = {fld.name for fld in dataclasses.fields(res)}
    assert set(d) == names | {"checks", "failed_checks"}
    assert d["minimum"] == res.minimum and d["nu"] == res.nu and d["status"] == res.status
    assert d["alpha"] == res.alpha.tolist() and d["points"] == res.points.tolist()
    assert d["minimizer"] == res.minimizer.tolist() and d["sos_centre"] == res.sos_centre.tolist()
    assert d["nonfinite_index"] == [4] and d["outlier_index"] == [9] and d["bounds"] == [[-1.0, 1.0]] * 2
    assert d["checks"] == res.checks and d["failed_checks"] == res.failed_checks
    assert d["nu_history"] == json.loads(json.dumps(res.nu_history))
    assert kernel_from_dict(d["kernel"]) == res.kernel
    # Non-finite numbers become None (JSON has none): no fence -> outlier_level inf.
    free = kernel_sos_minimize(X[:20], _bowl(X[:20]), nu=0.0, polish=False, outlier_fence=None)
    d0 = free.to_dict()
    assert free.outlier_level == np.inf and d0["outlier_level"] is None and d0["minimizer"] is None
    # A callable kernel has no to_dict: its repr is stored.
    kern = lambda A, B: np.exp(-cdist(A, B) / 0.5)        # noqa: E731
    assert kernel_sos_minimize(X[:20], _bowl(X[:20]), kern, nu=0.0, polish=False).to_dict()["kernel"] == repr(kern)


# --------------------------------------------------------------------------- #
# Cross-method agreement
# --------------------------------------------------------------------------- #
def _laplacian(s):
    return lambda A, B: np.exp(-cdist(A, B) / s)


def _gaussian(s):
    return lambda A, B: np.exp(-cdist(A, B, "sqeuclidean") / (2 * s * s))


@pytest.mark.parametrize("kind, bandwidth, expected_linalg", [
    ("laplacian", 0.5, "inverse"),
    ("gaussian", 0.2, "inverse"),
    ("gaussian", 0.3, "features"),      # cond(K) ~ 2e10: pivoted-Cholesky features
])
def test_lower_bound_matches_newton_sos(kind, bandwidth, expected_linalg):
    ns = newton_sos
    rng = np.random.default_rng(1)
    n = 150
    X = rng.uniform(-1, 1, (n, 2))
    f = np.sin(3 * X[:, 0]) + np.sum(X ** 2, axis=1)
    lam, eps = 1e-2, 1e-1
    problem = ns.Problem(lam, eps / n, X, f[:, None])
    problem.initialize_native_kernel(kind, bandwidth)
    ref = ns.solve(problem, max_iter=500, method="partial_piv_lu")
    assert ref.converged
    kern = _laplacian(bandwidth) if kind == "laplacian" else _gaussian(bandwidth)
    np.testing.assert_allclose(kern(X, X), problem.K, atol=1e-14)
    # Same kernel, lam, eps and stopping rule: the same damped-Newton iterates.
    # At newton-sos's stopping rule the primal residual of the certificate is
    # still about 2 (2/3 of the value range), far above lam: not certified.
    with pytest.warns(RuntimeWarning, match="certificate check failed"):
        same = kernel_sos_minimize(X, f, kern, lam=lam, eps=eps, nu=0.0, tol=eps, normalize=False,
                                   polish=False)
    assert same.converged and not same.certificate_ok and not same.success
    assert same.failed_checks == ["certificate_ok"]
    assert same.primal_residual > lam
    assert same.n_outliers == 0
    assert same.linalg == expected_linalg
    assert same.iterations == ref.iterations
    assert same.lower_bound == pytest.approx(ref.cost, abs=1e-9)
    # Our default stops much later (tol = 1e-6 t); the bound moves by less than 1e-3 of the range.
    tight = kernel_sos_minimize(X, f, kern, lam=lam, eps=eps, nu=0.0, normalize=False, polish=False)
    assert tight.converged and tight.certificate_ok and tight.success
    assert abs(tight.lower_bound - ref.cost) <= 1e-3 * np.ptp(f)
    assert tight.primal_residual <= 1e-3 * abs(same.primal_residual) + 1e-6


def test_inverse_and_feature_forms_agree():
    X = _sobol([(-1.0, 1.0)] * 2, 7)
    f = styblinski_tang(2.5 * X)
    kw = dict(nu=0.0, polish=False)
    a = kernel_sos_minimize(X, f, linalg="inverse", **kw)
    b = kernel_sos_minimize(X, f, linalg="features", **kw)
    assert (a.linalg, b.linalg) == ("inverse", "features")
    assert b.rank == X.shape[0]                # well-conditioned K: no truncation
    assert a.lower_bound == pytest.approx(b.lower_bound, abs=1e-8 * np.ptp(f))
    np.testing.assert_allclose(a.alpha, b.alpha, atol=1e-6)


# --------------------------------------------------------------------------- #
# Certificate properties
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize("nu", [0.0, None])
def test_certificate_residual_small_and_B_psd(nu):
    X = _sobol([(0.0, 1.0)], 6)
    f = forrester(X)
    res = kernel_sos_minimize(X, f, nu=nu, polish=False)
    assert res.success, res.status
    Phi, B, resid = res.certificate()
    assert Phi.shape[1] == X.shape[0]
    np.testing.assert_allclose(Phi.T @ Phi, res.kernel.gram(X), atol=1e-10)
    eig = np.linalg.eigvalsh(B)
    assert eig.min() > 0                       # B = t M^{-1}, M > 0
    assert np.max(np.abs(resid)) <= 1e-6 * np.ptp(f)
    assert res.primal_residual <= 1e-6 * np.ptp(f)
    assert np.max(np.abs(resid)) == pytest.approx(res.primal_residual, rel=0.05, abs=1e-9 * np.ptp(f))


def test_alpha_near_zero_and_negative_is_fine():
    """The feature form never divides by alpha_j: weights cross zero without trouble."""
    X = _sobol([(-5.0, 5.0)] * 2, 8)
    res = kernel_sos_minimize(X, styblinski_tang(X), nu=0.0, polish=False)
    assert res.converged
    assert res.alpha.min() < 0 < res.alpha.max()
    assert np.min(np.abs(res.alpha)) < 1e-4


def test_value_normalisation_is_equivariant():
    X = _sobol([(0.0, 1.0)], 6)
    f = forrester(X)
    a = kernel_sos_minimize(X, f, polish=False)
    b = kernel_sos_minimize(X, 1e6 * f - 3e7, polish=False)
    assert b.value_scale == pytest.approx(1e6 * a.value_scale)
    assert b.minimum == pytest.approx(1e6 * a.minimum - 3e7, rel=1e-9)
    assert b.nu == pytest.approx(1e6 * a.nu, rel=1e-9)
    np.testing.assert_allclose(a.sos_centre, b.sos_centre, atol=1e-9)
    assert b.primal_residual <= 1e-6 * b.value_scale and a.primal_residual <= 1e-6 * a.value_scale


def test_translation_invariance_of_the_minimizer():
    X = _sobol([(-1.0, 1.0)] * 2, 7)
    f = _bowl(X)
    shift = np.array([10.0, -7.0])
    a = kernel_sos_minimize(X, f, nu=1.0, polish=False)
    b = kernel_sos_minimize(X + shift, f, nu=1.0, polish=False)
    np.testing.assert_allclose(b.sos_centre, a.sos_centre + shift, atol=1e-8)
    assert b.minimum == pytest.approx(a.minimum, abs=1e-10)


def test_default_kernel_is_wendland_k2_with_sobolev_order_above_d_over_2_plus_2():
    from kncontrol.kernels import RadialKernel

    for d in (1, 2, 3):
        X = _sobol([(-1.0, 1.0)] * d, 5)
        res = kernel_sos_minimize(X, np.sum(X ** 2, axis=1), nu=0.0, polish=False)
        assert isinstance(res.kernel, RadialKernel)
        assert res.kernel.k == 2 and res.kernel.dim == d
        assert res.kernel.smoothness > d / 2 + 2          # (d + 1)/2 + 2
        assert res.kernel_scale == pytest.approx(default_kernel_scale(X))
        assert float(res.kernel.scale) == pytest.approx(res.kernel_scale)


def test_default_kernel_scale_rule():
    from kncontrol.kernels import pairwise_distance_quantile, sparsity
    from kncontrol.kernels import RadialKernel

    X = _sobol([(0.0, 1.0)] * 2, 8)
    s = default_kernel_scale(X)
    assert s == pytest.approx(pairwise_distance_quantile(X, 0.5))
    # The paper's rule: about half of the Gram entries are exact zeros.
    zeros = sparsity(RadialKernel(dim=2, k=2, scale=s).gram(X), off_diagonal=True)
    assert zeros == pytest.approx(0.5, abs=0.01)
    # Clustered design: the neighbour floor takes over, every support holds >= 10 d neighbours.
    rng = np.random.default_rng(0)
    clusters = np.vstack([c + 1e-3 * rng.standard_normal((15, 2)) for c in ([0, 0], [1, 1], [5, 5])])
    s2 = default_kernel_scale(clusters)
    counts = (cdist(clusters, clusters) < s2).sum(axis=1) - 1
    assert counts.min() >= 20
    assert s2 > pairwise_distance_quantile(clusters, 0.5)
    with pytest.raises(ValueError, match="quantile"):
        default_kernel_scale(X, quantile=1.5)


def test_custom_kernel_object_and_callable_agree():
    from kncontrol.kernels import RadialKernel

    X = _sobol([(0.0, 1.0)], 6)
    f = forrester(X)
    kern = RadialKernel(dim=1, k=2, scale=0.4)
    a = kernel_sos_minimize(X, f, kern, nu=0.0, polish=False)
    b = kernel_sos_minimize(X, f, lambda A, B: kern.gram(A, B), nu=0.0, polish=False)
    assert a.lower_bound == pytest.approx(b.lower_bound, abs=1e-12)
    assert a.kernel_scale is None


def test_blas_threads_limit_gives_the_same_answer():
    pytest.importorskip("threadpoolctl")
    X = _sobol([(0.0, 1.0)], 6)
    f = forrester(X)
    a = kernel_sos_minimize(X, f, polish=False, blas_threads=None)
    b = kernel_sos_minimize(X, f, polish=False, blas_threads=2)
    c = kernel_sos_minimize(X, f, polish=False)                   # default: 1 thread
    assert a.minimum == pytest.approx(b.minimum, abs=1e-10)
    assert a.minimum == pytest.approx(c.minimum, abs=1e-10)


def test_package_level_export():
    assert kncontrol.kernel_sos_minimize is kernel_sos_minimize
    assert kncontrol.KernelSOSResult is KernelSOSResult


# --------------------------------------------------------------------------- #
# Automatic nu
# --------------------------------------------------------------------------- #
def test_estimate_nu_is_exact_for_a_quadratic():
    u = np.linspace(-1.0, 1.0, 41)[:, None]
    for kappa in (0.5, 4.0, 30.0):
        assert estimate_nu(u, 0.5 * kappa * u[:, 0] ** 2, fraction=1.0) == pytest.approx(kappa)
        assert estimate_nu(u, 0.5 * kappa * u[:, 0] ** 2) == pytest.approx(ks.NU_FRACTION * kappa)


@pytest.mark.parametrize("name", ["forrester-1d", "styblinski-tang-2d", "two-basin-3d"])
def test_estimate_nu_tracks_the_global_curvature_bound(name):
    """nu_hat ~ inf_u 2 (J(u) - J*) / |u - u*|^2, the largest admissible nu (dense check)."""
    fun, box, x0, _, m = CASES[name]
    X = _sobol(box, m)
    xstar, fstar = _truth(fun, x0)
    box = np.asarray(box)
    G = box[:, 0] + np.random.default_rng(0).random((100_000, box.shape[0])) * (box[:, 1] - box[:, 0])
    dist = np.linalg.norm(G - xstar, axis=1)
    keep = dist > 1e-3 * np.max(box[:, 1] - box[:, 0])
    nu_max = np.min(2 * (fun(G[keep]) - fstar) / dist[keep] ** 2)
    nu_hat = estimate_nu(X, fun(X), fraction=1.0)
    assert 0.5 * nu_max <= nu_hat <= 1.1 * nu_max
    # The default rule takes half of it: safely admissible.
    assert estimate_nu(X, fun(X)) <= 0.55 * nu_max


def test_auto_nu_uses_the_rule_and_records_it(case):
    name, X, f, box, xstar, fstar, tols, res = case
    assert res.nu == pytest.approx(estimate_nu(X, f))
    assert [h["nu"] for h in res.nu_history][:1] == [0.0]
    assert res.nu_history[-1]["passed"]


def test_auto_nu_shrinks_after_a_failed_basin_check(monkeypatch):
    """A too-large first guess (8x the secant curvature) is reduced until z passes."""
    monkeypatch.setattr(ks, "NU_FRACTION", 8.0)
    X = _sobol([(0.0, 1.0)], 7)
    f = forrester(X)
    res = kernel_sos_minimize(X, f, polish=False)
    tried = [h["nu"] for h in res.nu_history[1:]]
    assert len(tried) >= 2 and not res.nu_history[1]["passed"]
    np.testing.assert_allclose(np.array(tried[1:]) / np.array(tried[:-1]), ks.NU_SHRINK)
    assert res.success and res.nu == pytest.approx(tried[-1])
    assert abs(res.sos_centre[0] - 0.757249) < 0.01
    assert "reduced" in res.status


def test_two_equal_basins_give_nu_zero():
    """No unique minimiser: the secant rule returns 0 and eq. (rudi) is solved."""
    u = np.linspace(-1.5, 1.5, 61)
    res = kernel_sos_minimize(u, (u ** 2 - 1) ** 2, polish=False)
    assert res.nu == 0.0 and res.sos_centre is None and res.minimizer is None
    assert res.success
    assert res.minimum == pytest.approx(0.0, abs=2e-3)


# --------------------------------------------------------------------------- #
# Too large a nu, non-convergence: flagged, never silent
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize("factor", [4.0, 100.0])
def test_given_nu_far_above_the_curvature_bound_is_flagged(factor):
    X = _sobol([(0.0, 1.0)], 7)
    f = forrester(X)
    nu = factor * estimate_nu(X, f, fraction=1.0)
    with pytest.warns(RuntimeWarning, match="nu"):
        res = kernel_sos_minimize(X, f, nu=nu, polish=False)
    assert not res.success
    assert res.nu == pytest.approx(nu) and res.nu_rule == "given"
    assert "nu" in res.status and ("too large" in res.status or "curvature bound" in res.status)


def test_given_nu_twice_the_bound_is_caught_by_the_gap_check():
    X = _sobol([(0.0, 1.0)], 7)
    f = forrester(X)
    with pytest.warns(RuntimeWarning, match="too large"):
        res = kernel_sos_minimize(X, f, nu=2.0 * estimate_nu(X, f, fraction=1.0), polish=False)
    assert res.converged and not res.success
    assert "below the nu = 0 bound" in res.status


def test_max_iter_reached_is_reported():
    X = _sobol([(0.0, 1.0)], 6)
    with pytest.warns(RuntimeWarning, match="maximum number of iterations"):
        res = kernel_sos_minimize(X, forrester(X), nu=0.0, max_iter=3, polish=False)
    assert not res.converged and not res.success
    assert res.iterations == 3


# --------------------------------------------------------------------------- #
# Bad input
# --------------------------------------------------------------------------- #
def _small():
    X = _sobol([(0.0, 1.0)] * 2, 5)
    return X, np.sum(X ** 2, axis=1)


def test_too_few_finite_values_rejected():
    X, f = _small()                     # 32 points in 2-D: at least 3 finite values needed
    f[2:] = np.nan
    f[5] = np.inf
    with pytest.raises(ValueError, match=r"values must have at least max\(dim \+ 1, 2\) = 3 finite "
                                         r"entries .* got 2 of 32 \(29 NaN, 1 inf, 0 above"):
        kernel_sos_minimize(X, f)
    with pytest.raises(ValueError, match=r"got 0 of 32 \(32 NaN, 0 inf, 0 above"):
        kernel_sos_minimize(X, np.full(32, np.nan))
    # Enough finite values, but the one above the fence (Q3 + 0.5 IQR = 7.5e5) leaves too few.
    g = np.full(32, np.nan)
    g[:3] = [0.0, 0.1, 1e6]
    with pytest.raises(ValueError, match=r"got 2 of 32 \(29 NaN, 0 inf, 1 above the fence 750000\)"):
        kernel_sos_minimize(X, g, outlier_fence=0.5)


def test_nan_points_rejected():
    X, f = _small()
    X[0, 1] = np.inf
    with pytest.raises(ValueError, match="points must be finite"):
        kernel_sos_minimize(X, f)


def test_duplicate_points_rejected():
    X, f = _small()
    X[7] = X[2]
    with pytest.raises(ValueError, match=r"duplicate rows.*rows 2 and 7"):
        kernel_sos_minimize(X, f)


def test_mismatched_lengths_rejected():
    X, f = _small()
    with pytest.raises(ValueError, match=r"one entry per row of points: expected 32 entries, got 31"):
        kernel_sos_minimize(X, f[:-1])
    with pytest.raises(ValueError, match=r"values must have shape \(n,\)"):
        kernel_sos_minimize(X, np.ones((32, 2)))


def test_fewer_points_than_dimensions_rejected():
    X = np.array([[0.0, 0.0, 0.0], [1.0, 0.5, 0.2], [0.3, 0.9, 0.1]])
    with pytest.raises(ValueError, match=r"at least dim \+ 1 = 4 rows for dim = 3; got 3"):
        kernel_sos_minimize(X, np.arange(3.0))


@pytest.mark.parametrize("kwargs, exc, match", [
    (dict(lam=0.0), ValueError, "lam must be > 0"),
    (dict(eps=-1.0), ValueError, "eps must be > 0"),
    (dict(nu=-0.5), ValueError, "nu must be >= 0"),
    (dict(nu="big"), ValueError, "nu must be None, 'auto' or a number"),
    (dict(max_iter=2.5), TypeError, "max_iter must be an integer"),
    (dict(tol=0.0), ValueError, "tol must be > 0"),
    (dict(linalg="lu"), ValueError, "linalg must be 'auto', 'inverse' or 'features'"),
    (dict(polish="yes"), TypeError, "polish must be True or False"),
    (dict(bounds=[(0.0, 1.0)]), ValueError, "bounds must have 2"),
    (dict(bounds=[(0.0, 0.5), (0.0, 1.0)]), ValueError, "points has .* rows outside the box"),
    (dict(rank_tol=2.0), ValueError, "rank_tol must be in"),
    (dict(blas_threads=0), ValueError, "blas_threads must be > 0"),
    (dict(outlier_fence=-1.0), ValueError, "outlier_fence must be >= 0"),
    (dict(outlier_fence="iqr"), TypeError, "outlier_fence"),
    (dict(kernel_scale="wide"), ValueError, "kernel_scale must be None, 'median', 'loo'"),
    (dict(kernel_scale=-1.0), ValueError, "kernel_scale must be > 0"),
    (dict(kernel=lambda A, B: A @ B.T, kernel_scale=0.5), TypeError, "kernel_scale applies to the default"),
])
def test_bad_arguments_named(kwargs, exc, match):
    X, f = _small()
    with pytest.raises(exc, match=match):
        kernel_sos_minimize(X, f, **kwargs)


def test_unknown_keyword_rejected():
    X, f = _small()
    with pytest.raises(TypeError, match="unexpected keyword"):
        kernel_sos_minimize(X, f, lambda_=1e-3)


def test_bad_kernels_rejected():
    X, f = _small()
    with pytest.raises(TypeError, match="kernel must be None, an object with a gram"):
        kernel_sos_minimize(X, f, kernel="wendland")
    with pytest.raises(ValueError, match=r"must return shape \(32, 32\); got shape \(32, 31\)"):
        kernel_sos_minimize(X, f, kernel=lambda A, B: np.ones((A.shape[0], B.shape[0] - 1)))
    with pytest.raises(ValueError, match="must be symmetric"):
        kernel_sos_minimize(X, f, kernel=lambda A, B: np.exp(-cdist(A, B)) + np.triu(np.ones((32, 32)), 1))
    with pytest.raises(ValueError, match="NaN or inf"):
        kernel_sos_minimize(X, f, kernel=lambda A, B: np.full((A.shape[0], B.shape[0]), np.nan))


def test_low_rank_kernel_rejected_with_reason():
    """A linear kernel has rank 2 in 2-D: no 2 x 2 PSD B can meet 32 constraints."""
    X, f = _small()
    with pytest.raises(ValueError, match=r"numerical rank 2 .* smaller\s+scale"):
        kernel_sos_minimize(X + 1.0, f, kernel=lambda A, B: A @ B.T)
    with pytest.raises(kncontrol.SolverError, match="linalg='inverse' needs a positive definite"):
        kernel_sos_minimize(X + 1.0, f, kernel=lambda A, B: A @ B.T, linalg="inverse")
