"""Synthesis end to end, and explicit-law export (JSON, CasADi, compiled C)."""
import ctypes
import shutil
import subprocess

import numpy as np
import pytest

from kncontrol import ExplicitController, KoopmanNemytskii, NotFittedError, QuadraticCost, sample_snapshots, synthesize
from kncontrol.learning.diagnostics import true_costs
from models import cstr, tank


@pytest.fixture(scope="module")
def tank_setup():
    p, f = tank.plant(), tank.policy_family()
    model = KoopmanNemytskii().fit(sample_snapshots(p, f, 400, seed=0), family=f)
    cost = QuadraticCost.create(1, 1, Q=1, R=1, horizon=15, discount=0.9)
    X0 = np.linspace(-1.9, 1.9, 12)[:, None]
    return p, f, model, cost, X0


def test_synthesis_finds_the_true_optimum_on_the_tank(tank_setup):
    from scipy.optimize import minimize_scalar

    p, f, model, cost, X0 = tank_setup
    res = synthesize(model, f, cost, X0, n_candidates=128, seed=1)
    truth = minimize_scalar(lambda v: true_costs(p, f, cost, [[v]], X0).mean(), bounds=(-1, 1), method="bounded",
                            options={"xatol": 1e-8})
    J_star = true_costs(p, f, cost, [res.params], X0).mean()
    assert J_star / truth.fun - 1 < 2e-3
    assert res.candidates.shape == (128, 1) and res.candidate_costs.shape == (128,)
    assert res.predicted_cost <= res.candidate_costs.min() + 1e-12
    assert res.optimizer_result.converged
    # the controller is the family at v*
    np.testing.assert_allclose(res.controller(X0), f(X0, res.params), rtol=0, atol=0)
    assert res.controller.metadata["data_hash"] == model.data_hash_


def test_synthesis_is_deterministic(tank_setup):
    _, f, model, cost, X0 = tank_setup
    a = synthesize(model, f, cost, X0, n_candidates=64, seed=3)
    b = synthesize(model, f, cost, X0, n_candidates=64, seed=3)
    np.testing.assert_array_equal(a.params, b.params)


def test_synthesis_bad_input(tank_setup):
    p, f, model, cost, X0 = tank_setup
    with pytest.raises(ValueError, match="acts on 2 states"):
        synthesize(model, cstr.policy_family(2), cost, X0)
    with pytest.raises(ValueError, match="x0 has 1 of 2 rows outside the box"):
        synthesize(model, f, cost, [[0.5], [3.0]])
    with pytest.raises(ValueError, match="the cost is for 2 states"):
        synthesize(model, f, QuadraticCost.create(2, 1, horizon=5), X0)
    with pytest.raises(NotFittedError, match="is not fitted yet"):
        synthesize(KoopmanNemytskii(), f, cost, X0)
    with pytest.raises(ValueError, match="optimizer must be one of"):
        synthesize(model, f, cost, X0, optimizer="cma")
    with pytest.raises(TypeError, match="unexpected keyword"):
        synthesize(model, f, cost, X0, n_candiates=10)
    with pytest.raises(TypeError, match="evaluate_options must be a dict of model.evaluate keywords; got str"):
        synthesize(model, f, cost, X0, evaluate_options="relift")
    with pytest.raises(ValueError, match="polish_iterations must be > 0; got 0"):
        synthesize(model, f, cost, X0, polish_iterations=0)
    with pytest.raises(TypeError, match="unexpected keyword argument 'frobnicate'"):
        synthesize(model, f, cost, X0, n_candidates=8, evaluate_options={"frobnicate": 1})
    with pytest.raises(ValueError, match="formulation must be one of"):
        synthesize(model, f, cost, X0, n_candidates=8, evaluate_options={"formulation": "koopman"})


def test_controller_json_casadi_and_compiled_c_agree(tmp_path):
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler")
    c = cstr.policy_family(3).fixed([-0.502, 0.0654, -0.506], name="kn3", metadata={"source": "test"})
    out = c.generate_c(tmp_path)
    lib = tmp_path / "libkn3.so"
    subprocess.run([cc, "-O2", "-shared", "-fPIC", "-o", str(lib), str(out["c"])], check=True)
    so = ctypes.CDLL(str(lib))
    fn = getattr(so, f"{out['function']}_eval")
    fn.argtypes = [ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_double)]
    X = np.random.default_rng(0).uniform(-0.25, 0.25, (100, 2))
    py = c(X)[:, 0]
    a = np.zeros(1)
    for x, ref in zip(X, py):
        xc = np.ascontiguousarray(x)
        fn(xc.ctypes.data_as(ctypes.POINTER(ctypes.c_double)), a.ctypes.data_as(ctypes.POINTER(ctypes.c_double)))
        assert abs(a[0] - ref) <= 1e-12 * max(1.0, abs(ref))
    # JSON round trip is bit for bit; the CasADi Function matches
    c2 = ExplicitController.load(c.save(tmp_path / "kn3.json"))
    np.testing.assert_array_equal(c2(X), c(X))
    np.testing.assert_allclose(np.asarray(c.to_casadi()(X.T)).ravel(), py, rtol=0, atol=1e-15)
    assert f"void {out['function']}_eval(const double* x, double* a);" in out["h"].read_text()
