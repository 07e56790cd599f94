"""The result base, the two ControllerStats implementations, the deprecation helper and the new result dataclasses."""
from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from kncontrol._io import jsonable
from kncontrol._results import Result
from kncontrol.policies.stats import LawStats, SolveStats
from kncontrol.protocols import ControllerStats

ROOT = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------ the result base
@dataclasses.dataclass(frozen=True)
class _Fit(Result):
    _exclude = ("weights",)
    _dict_extra = (("n_weights", "weights.size"), ("total", "total()"))
    _none_if_nonfinite = ("error",)
    rank: int
    error: float
    weights: np.ndarray
    grid: dict
    nested: object = None

    def total(self):
        return float(self.weights.sum())


def test_result_base_writes_fields_minus_declared_arrays_in_order():
    inner = _Fit(1, 0.5, np.ones(2), {})
    fit = _Fit(np.int64(3), float("inf"), np.arange(4.0), {1e-6: np.float64(np.nan), "a": (np.bool_(True),)}, inner)
    d = fit.to_dict()
    # by hand: fields in order without ``weights``, then the extras; inf -> None only for ``error``, NaN kept
    # elsewhere; the float key written .6g; the nested result by its own to_dict
    assert list(d) == ["rank", "error", "grid", "nested", "n_weights", "total"]
    assert d["rank"] == 3 and type(d["rank"]) is int and d["error"] is None
    assert list(d["grid"]) == ["1e-06", "a"] and math.isnan(d["grid"]["1e-06"]) and d["grid"]["a"] == [True]
    assert d["nested"] == {"rank": 1, "error": 0.5, "grid": {}, "nested": None, "n_weights": 2, "total": 2.0}
    assert d["n_weights"] == 4 and d["total"] == 6.0
    assert json.dumps(inner.to_dict()) == ('{"rank": 1, "error": 0.5, "grid": {}, "nested": null, '
                                           '"n_weights": 2, "total": 2.0}')


def test_jsonable_is_the_one_helper_with_its_options():
    value = {"x": np.array([1.0, np.inf]), 0.1 + 0.2: 1}
    assert jsonable(value) == {"x": [1.0, None], "0.30000000000000004": 1}
    assert jsonable(value, nonfinite_as_none=False, key_format=".6g") == {"x": [1.0, math.inf], "0.3": 1}
    obj = object()
    assert jsonable([obj]) == [obj] and jsonable([obj], other=repr) == [repr(obj)]


def test_at_most_six_to_dict_definitions_remain():
    """The result base, the kernels' base, a family's and a law's file format, the stats protocol's member and
    the suite's nested table: every other result gets ``to_dict`` from the base."""
    defs = [f"{p.relative_to(ROOT)}" for pkg in ("kncontrol", "comparisons", "models")
            for p in sorted((ROOT / pkg).rglob("*.py")) if "def to_dict" in p.read_text(encoding="utf-8")]
    count = sum(p.read_text(encoding="utf-8").count("def to_dict")
                for pkg in ("kncontrol", "comparisons", "models") for p in (ROOT / pkg).rglob("*.py"))
    assert count <= 6, defs


def test_kernel_sos_result_dict_is_its_fields_then_kernel_and_checks():
    from kncontrol.optimize import kernel_sos_minimize

    u = np.linspace(-1.0, 1.0, 21)
    res = kernel_sos_minimize(u, (u - 0.3) ** 2, bounds=[(-1.0, 1.0)])
    d = json.loads(json.dumps(res.to_dict()))
    names = [f.name for f in dataclasses.fields(res) if f.name != "kernel"]
    assert list(d) == [*names, "kernel", "checks", "failed_checks"]
    assert d["kernel"] == res.kernel.to_dict() and d["checks"] == res.checks and d["failed_checks"] == []
    assert d["alpha"] == res.alpha.tolist() and d["outlier_level"] == (None if not np.isfinite(res.outlier_level)
                                                                      else res.outlier_level)


# ------------------------------------------------------------------ ControllerStats: a protocol, two classes
def test_controller_stats_is_a_runtime_protocol_with_two_independent_implementations():
    assert getattr(ControllerStats, "_is_protocol", False) and getattr(ControllerStats, "_is_runtime_protocol", False)
    solve, law = SolveStats(), LawStats()
    assert isinstance(solve, ControllerStats) and isinstance(law, ControllerStats)
    assert not isinstance([], ControllerStats) and not isinstance({"steps": 0}, ControllerStats)
    # neither inherits from the other, nor any behaviour from the protocol
    assert SolveStats not in LawStats.__mro__ and LawStats not in SolveStats.__mro__
    assert ControllerStats not in SolveStats.__mro__ and ControllerStats not in LawStats.__mro__
    assert bool(solve) and bool(law)                            # empty stats are still stats objects


def test_solve_stats_values_by_hand():
    s = SolveStats()
    s.record(time_s=2e-3, iterations=4)
    s.record(time_s=6e-3, iterations=9, success=False, fallback="shift", status="max_iter", objective=1.5)
    s.record(time_s=4e-3, iterations=1, fallback="lqr")
    assert (s.steps, s.failures, s.fallbacks, s.iterations) == (3, 1, 2, 14)
    assert s.median_time_s == 4e-3 and s.max_time_s == 6e-3 and s[1]["objective"] == 1.5
    assert s.to_dict() == {"steps": 3, "failures": 1, "fallbacks": 2, "fallback_counts": {"shift": 1, "lqr": 1},
                           "iterations": 14, "median_time_s": 4e-3, "max_time_s": 6e-3}
    s.clear()
    assert len(s) == 0 and s.to_dict()["median_time_s"] is None and str(s) == "0 steps"


def test_law_stats_values_by_hand():
    t = LawStats(record_times=True)
    t.count(1e-6)
    t.count(3e-6, rows=10)
    t.record(time_s=5e-6, fallback="zero", success=False)
    assert (t.steps, t.failures, t.fallbacks, t.iterations, t.batch_calls, t.states) == (3, 1, 1, 0, 1, 12)
    assert t.to_dict() == {"steps": 3, "failures": 1, "fallbacks": 1, "fallback_counts": {"zero": 1},
                           "iterations": 0, "batch_calls": 1, "states": 12, "median_time_s": 3e-6,
                           "max_time_s": 5e-6}
    assert [r["rows"] for r in t] == [1, 10, 1] and t[-1]["fallback"] == "zero"
    u = LawStats()
    u.count()
    assert u.to_dict()["median_time_s"] is None and math.isnan(u.median_time_s)
    assert str(u) == "1 call, no failure; times not recorded"


# ------------------------------------------------------------------ aliases through one helper
def test_method_aliases_warn_and_compute_the_same():
    from kncontrol.learning._common import METHOD_ALIASES, resolve_method

    for old, new in METHOD_ALIASES.items():
        with pytest.warns(FutureWarning, match=f"method='{old}' is a deprecated alias of method='{new}'"):
            assert resolve_method(old) == new
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert resolve_method("batched") == "batched"              # a new name does not warn


def test_baselines_module_warns_and_gives_the_control_objects():
    import kncontrol.baselines as baselines
    import kncontrol.control as control

    with pytest.warns(FutureWarning, match=r"kncontrol\.baselines\.LinearMPC is a deprecated alias of "
                                           r"kncontrol\.control\.LinearMPC"):
        assert baselines.LinearMPC is control.LinearMPC
    with pytest.warns(FutureWarning, match="kncontrol.control.lqr"):
        from kncontrol.baselines import lqr
    assert lqr is control.lqr


def test_cli_only_warns_and_runs_as_strategies():
    from comparisons.engine.cli import _keys

    class Args:
        strategies, only = None, "lqr, nmpc_casadi"

    with pytest.warns(FutureWarning, match="--only is a deprecated alias of --strategies"):
        assert _keys(Args) == ("--only", ["lqr", "nmpc_casadi"])
    Args.strategies, Args.only = "lqr, nmpc_casadi", None
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert _keys(Args) == ("--strategies", ["lqr", "nmpc_casadi"])


def test_cli_only_prints_the_warning():
    run = subprocess.run([sys.executable, "-m", "kncontrol.cli", "compare", "cstr", "--only", "warp_drive"],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert run.returncode == 2
    assert "FutureWarning: --only is a deprecated alias of --strategies; use --strategies" in run.stderr
    assert "--only: unknown strategy key(s) ['warp_drive']" in run.stderr


# ------------------------------------------------------------------ sector bound, formulation check
def test_sector_bound_is_a_result_with_attributes():
    from kncontrol import Snapshots
    from kncontrol.learning.diagnostics import SectorBound, sector_bound

    X = np.array([[0.0], [0.5], [-1.0], [2.0], [4.0]])

    class Off:                                   # error 0.1 |x| + 0.2 |x|^2 on each state: ratio 0.1 + 0.2 |x|
        def predict(self, x, v):
            return x + 0.1 * x + 0.2 * x * np.abs(x)

    sb = sector_bound(Off(), Snapshots(X, np.zeros((5, 1)), np.zeros((5, 1)), X), percentile=50)
    ratios = 0.1 + 0.2 * np.array([0.5, 1.0, 2.0, 4.0])
    assert isinstance(sb, SectorBound) and sb.n == 4 and sb.percentile == 50.0
    assert sb.max == pytest.approx(ratios.max(), rel=1e-15) and sb.quantile == pytest.approx(np.median(ratios), rel=1e-15)
    assert sb.to_dict() == {"max": sb.max, "quantile": sb.quantile, "percentile": 50.0, "n": 4}


# ------------------------------------------------------------------ the one pivoted Cholesky
def _column_loop_reference(kernel, Z, r):
    """The greedy loop as it was written in reduced_rank.compress_kernel (factor columns, not rows)."""
    d = np.asarray(kernel.diag(Z), dtype=float).copy()
    total, L, piv = float(d.sum()), np.zeros((Z.shape[0], r)), []
    for i in range(r):
        p = int(np.argmax(d))
        if d[p] <= 0:
            return L[:, :i], float(d.sum() / total), piv
        L[:, i] = (kernel.gram(Z, Z[p:p + 1])[:, 0] - L[:, :i] @ L[p, :i]) / np.sqrt(d[p])
        d = np.maximum(d - L[:, i] ** 2, 0.0)
        piv.append(p)
    return L, float(d.sum() / total), piv


@pytest.mark.parametrize("n, r", [(300, 25), (200, 200)])
def test_compress_kernel_is_the_one_pivoted_cholesky_and_matches_the_old_loop(n, r):
    from kncontrol._linalg import pivoted_cholesky
    from kncontrol.kernels import RadialKernel
    from kncontrol.learning.reduced_rank import compress_kernel

    Z = np.random.default_rng(1).uniform(-1, 1, (n, 2))
    kern = RadialKernel(dim=2, k=2, scale=1.5)
    K = kern.gram(Z)
    L, res = compress_kernel(kern, Z, r)
    LT, piv, res2 = pivoted_cholesky(kern.diag(Z), lambda p: K[:, p], r, rtol=0.0)
    np.testing.assert_array_equal(L, LT.T)
    assert res == res2
    L0, res0, piv0 = _column_loop_reference(kern, Z, r)
    assert piv.tolist() == piv0
    # the two loops sum the same i products in another order: each entry of L L^T moves by at most
    # ~ r eps sqrt(K_jj K_kk) (Cauchy-Schwarz on the rows of L), so the product by r n eps max K_jj in norm
    bound = r * n * np.finfo(float).eps * float(np.max(np.diag(K)))
    assert np.linalg.norm(L @ L.T - L0 @ L0.T) <= bound
    assert abs(np.linalg.norm(L @ L.T - K) - np.linalg.norm(L0 @ L0.T - K)) <= bound
    assert abs(res - res0) <= n * np.finfo(float).eps


def test_full_matrix_path_dpstrf_agrees_with_the_column_loop():
    from kncontrol._linalg import pivoted_cholesky, pivoted_cholesky_matrix
    from kncontrol.kernels import RadialKernel
    from kncontrol.optimize.dual import pivoted_features

    Z = np.random.default_rng(2).uniform(-1, 1, (150, 1))
    K = RadialKernel(dim=1, k=1, scale=0.8).gram(Z)           # numerically rank-deficient
    LT, piv, res = pivoted_cholesky_matrix(K, 1e-10)
    LT2, piv2, res2 = pivoted_cholesky(np.diag(K), lambda p: K[:, p], K.shape[0], rtol=1e-10)
    np.testing.assert_array_equal(pivoted_features(K, 1e-10), LT)
    # both stop once the largest residual is below 1e-10 max K_jj: the error is at most n times that
    tol = 1e-10 * float(np.max(np.diag(K)))
    assert np.max(np.abs(LT.T @ LT - K)) <= K.shape[0] * tol and np.max(np.abs(LT2.T @ LT2 - K)) <= K.shape[0] * tol
    k = min(piv.size, piv2.size)
    assert abs(piv.size - piv2.size) <= 2 and piv[: k // 2].tolist() == piv2[: k // 2].tolist()
    eps = K.shape[0] * np.finfo(float).eps                    # the residual's own round-off
    assert -eps <= res <= K.shape[0] * tol / np.trace(K) + eps and 0 <= res2 <= K.shape[0] * tol / np.trace(K)


def test_rank_compressed_costs_match_the_old_loop_within_the_conditioning(monkeypatch):
    """Downstream of the factor: the dense ``rank=r`` model's predicted costs with the one pivoted Cholesky and
    with the old column loop. The factors differ in the last bits; ``Theta`` (condition number ``kappa``)
    can amplify that to ``kappa r eps`` relative, which bounds the change."""
    from kncontrol import KoopmanNemytskii, QuadraticCost, sample_snapshots
    from kncontrol.learning.solvers import dense
    from models import cstr

    plant, fam = cstr.plant(), cstr.policy_family(2)
    data = sample_snapshots(plant, fam, 200, seed=0)
    cost = QuadraticCost.create(2, 1, Q=1, R=1, Qf=3, horizon=10)
    V = np.array([[-0.5, 0.1], [-0.2, -0.3], [-0.9, 0.4]])
    X0 = np.random.default_rng(0).uniform(-0.25, 0.25, (6, 2))
    model = KoopmanNemytskii(rank=15, regularization=1e-8).fit(data)
    J = model.evaluate(cost, V, X0, formulation="lifted")
    monkeypatch.setattr(dense, "compress_kernel", lambda k, Z, r: _column_loop_reference(k, Z, r)[:2])
    J0 = KoopmanNemytskii(rank=15, regularization=1e-8).fit(data).evaluate(cost, V, X0, formulation="lifted")
    kappa = model.fit_info_.condition_number
    assert np.all(np.isfinite(J)) and np.max(np.abs(J / J0 - 1)) <= kappa * 15 * np.finfo(float).eps
