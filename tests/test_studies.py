"""Study building blocks against independent references (the full studies are `slow`)."""
import json

import numpy as np
import pytest

from comparisons.studies import landau_stuart as ls


def test_eigenfunction_satisfies_the_eigen_equation():
    # F(x) psi'(x) = lambda psi(x) away from equilibria, checked by finite differences
    k = 3.0
    F = lambda s: ls.vector_field(s, ls.feedback(k)(s))  # noqa: E731
    x = np.linspace(-1, 1, 20001)
    psi = ls.eigenfunction(F, x)
    dpsi = np.gradient(psi, x)
    inner = (np.abs(x) > 0.05) & (np.abs(x) < 0.95)
    np.testing.assert_allclose(F(x[inner]) * dpsi[inner], -psi[inner], rtol=2e-3)
    near = np.argmin(np.abs(x - 1e-3))
    assert 0 < psi[near] < 0.1 < psi[np.argmin(np.abs(x - 0.2))]   # tends to 0 at the stable origin


def test_cost_of_gain_matches_a_closed_form_for_the_unsaturated_linear_part():
    # For |k x0| <= 1 and small x0 the closed loop is dx/dt ~ (1 - k) x: J ~ (4 + k^2) x0^2 / (2 (k - 1)).
    # Check J(k) against a direct solve_ivp reference at one x0 instead (independent code path).
    from scipy.integrate import solve_ivp

    k = 2.5
    def rhs(t, z):
        a = -np.clip(k * z[0], -1, 1)
        return [ls.vector_field(z[0], a), 4 * z[0] ** 2 + a ** 2]
    g, w = np.polynomial.legendre.leggauss(8)
    ref = 0.0
    for gi, wi in zip(g, w):
        sol = solve_ivp(rhs, (0, 60), [0.5 * (gi + 1), 0.0], rtol=1e-11, atol=1e-13)
        ref += 0.5 * wi * sol.y[1, -1]
    assert ls.cost_of_gain(k, nodes=8) == pytest.approx(ref, rel=1e-7)


def test_optimal_gain_is_in_the_flat_valley():
    Js = {k: ls.cost_of_gain(k, nodes=16) for k in (1.5, 2.6, 5.0)}
    assert Js[2.6] < Js[1.5] and Js[2.6] < Js[5.0]


@pytest.mark.slow
def test_landau_stuart_study_end_to_end(tmp_path):
    res = ls.run(out=tmp_path, figures=True, verbose=False)
    assert 2.0 < res["k_star"] < 3.2 and res["accuracy_check"]["abs_k_difference"] < 1e-3
    assert (tmp_path / "landau_stuart.png").exists()
    assert json.loads((tmp_path / "metrics.json").read_text())["k_star"] == pytest.approx(res["k_star"])


@pytest.mark.slow
def test_tank_study_end_to_end(tmp_path):
    from comparisons.studies import tank

    res = tank.run(out=tmp_path, m=1000, verbose=False)
    d = json.loads((tmp_path / "metrics.json").read_text())
    for key in ("single_step_rmse", "sector_bound_max", "sector_bound_p99", "multistep", "cost_prediction"):
        assert key in d
    assert set(d["multistep"]) == {"2", "4", "8", "16", "32", "64"}
    assert d["single_step_rmse"] < 9.16e-3          # the paper's RMSE
    for f in ("single_step.png", "multi_step.png", "cost_surfaces.png"):
        assert (tmp_path / f).exists()
