"""Multi-input policy families, their export, and the baselines and learning on a 2-action plant."""
import ctypes
import shutil
import subprocess

import casadi as ca
import numpy as np
import pytest

from kncontrol import ExplicitController, KoopmanNemytskii, PolicyFamily, sample_snapshots, synthesize
from kncontrol.learning.diagnostics import true_costs
from kncontrol.data.snapshots import sample_box
from models import quadruple_tank

RNG = np.random.default_rng(20240601)
K_TEST = np.array([[-1.0, 0.5, 0.2, -0.3], [0.25, -2.0, 0.1, 0.7]])


# ------------------------------------------------------------ PolicyFamily.linear
@pytest.mark.parametrize("n_states,n_actions", [(1, 1), (3, 1), (2, 3), (4, 2)])
def test_linear_is_K_times_x_row_by_row(n_states, n_actions):
    fam = PolicyFamily.linear(n_states, [(-5, 5)] * (n_states * n_actions), n_actions=n_actions)
    assert (fam.n_states, fam.n_actions, fam.n_params) == (n_states, n_actions, n_states * n_actions)
    assert fam.linear_in_params
    X = RNG.uniform(-1, 1, (7, n_states))
    V = RNG.uniform(-5, 5, (7, n_states * n_actions))
    hand = np.array([[sum(v[i * n_states + j] * x[j] for j in range(n_states)) for i in range(n_actions)]
                     for x, v in zip(X, V)])
    np.testing.assert_allclose(fam(X, V), hand, rtol=1e-14, atol=1e-15)
    # the basis path and the CasADi function agree
    direct = np.column_stack([np.asarray(fam.function(x, v)).ravel() for x, v in zip(X, V)]).T
    np.testing.assert_allclose(direct, hand, rtol=1e-14, atol=1e-15)
    # basis values: Psi(x) = I_{n_actions} kron x'
    Psi = fam.basis_values(X)
    for x, P in zip(X, Psi):
        np.testing.assert_array_equal(P, np.kron(np.eye(n_actions), x[None, :]))
    # outer product against the paired evaluation
    U = fam.outer(X, V[:3])
    for k in range(3):
        np.testing.assert_allclose(U[k], X @ V[k].reshape(n_actions, n_states).T, rtol=1e-14, atol=1e-15)


def test_linear_single_action_is_unchanged():
    """n_actions=1 builds the same expression as before (v . x), bit for bit."""
    x, v = ca.SX.sym("x", 3), ca.SX.sym("v", 3)
    old = PolicyFamily(x, v, ca.dot(v, x), [(-1, 1)] * 3, name="linear")
    new = PolicyFamily.linear(3, [(-1, 1)] * 3)
    X, V = RNG.uniform(-1, 1, (20, 3)), RNG.uniform(-1, 1, (20, 3))
    np.testing.assert_array_equal(new(X, V), old(X, V))
    assert str(new.expr) == str(old.expr)


def test_linear_bad_input():
    with pytest.raises(ValueError, match="bounds must have 6 .low, high. pairs; got 3"):
        PolicyFamily.linear(3, [(-1, 1)] * 3, n_actions=2)
    with pytest.raises(TypeError, match="n_actions must be an integer; got 2.0"):
        PolicyFamily.linear(3, [(-1, 1)] * 6, n_actions=2.0)
    with pytest.raises(ValueError, match="n_actions must be > 0; got 0"):
        PolicyFamily.linear(3, [(-1, 1)] * 3, n_actions=0)
    with pytest.raises(ValueError, match="n_states must be > 0; got 0"):
        PolicyFamily.linear(0, [(-1, 1)])


# ------------------------------------------------------- PolicyFamily.linear_around
def test_linear_around_box():
    w = 0.5 * np.abs(K_TEST) + 0.1
    fam = PolicyFamily.linear_around(K_TEST, w, name="box")
    assert (fam.n_states, fam.n_actions, fam.n_params, fam.name) == (4, 2, 8, "box")
    np.testing.assert_array_equal(fam.bounds[:, 0], (K_TEST - w).ravel())
    np.testing.assert_array_equal(fam.bounds[:, 1], (K_TEST + w).ravel())
    x = RNG.uniform(-1, 1, 4)
    np.testing.assert_allclose(fam.fixed(K_TEST.ravel())(x), K_TEST @ x, rtol=1e-14)
    # a scalar width, and a one-action gain given as a vector
    sc = PolicyFamily.linear_around(K_TEST, 0.25)
    np.testing.assert_allclose(sc.bounds - K_TEST.ravel()[:, None], [[-0.25, 0.25]] * 8, atol=1e-15)
    one = PolicyFamily.linear_around([2.0, -1.0], [0.5, 0.25])
    assert one.n_actions == 1 and one.bounds.tolist() == [[1.5, 2.5], [-1.25, -0.75]]
    # a width shaped like the (n_states,) K0 of one action, or like (1, n_states)
    assert PolicyFamily.linear_around([2.0, -1.0], [[0.5, 0.25]]).bounds.tolist() == one.bounds.tolist()


@pytest.mark.parametrize("K0,width,exc,match", [
    ([[1.0, np.nan]], 0.1, ValueError, r"K0 must be finite"),
    ([[1.0, np.inf]], 0.1, ValueError, r"K0 must be finite"),
    (np.zeros((2, 2, 2)), 0.1, ValueError, r"K0 must have shape \(n_actions, n_states\) or \(n_states,\); got shape \(2, 2, 2\)"),
    ([], 0.1, ValueError, r"K0 must have shape .* got shape \(0,\)"),
    ("gain", 0.1, TypeError, r"K0 must be a numeric gain matrix"),
    ([[1.0, 2.0]], 0.0, ValueError, r"width must be > 0 in every entry; got 0.0 at index \(0, 0\)"),
    ([[1.0, 2.0]], [0.1, -0.1], ValueError, r"width must be > 0 in every entry; got -0.1 at index \(0, 1\)"),
    ([[1.0, 2.0]], [0.1, np.nan], ValueError, r"width must be > 0 in every entry; got nan"),
    ([[1.0, 2.0]], np.inf, ValueError, r"width must be > 0 in every entry; got inf"),
    ([[1.0, 2.0], [3.0, 4.0]], [0.1, 0.2], ValueError, r"width must be a scalar or shaped like K0 \(2, 2\); got shape \(2,\)"),
    ([[1.0, 2.0]], "wide", TypeError, r"width must be a number or an array shaped like K0"),
])
def test_linear_around_bad_input(K0, width, exc, match):
    with pytest.raises(exc, match=match):
        PolicyFamily.linear_around(K0, width)


# ------------------------------------------------------------------- export
@pytest.fixture(scope="module")
def two_action_law():
    fam = PolicyFamily.linear_around(K_TEST, 0.5 * np.abs(K_TEST) + 0.1, name="mimo gain")
    return fam.fixed(K_TEST.ravel(), metadata={"source": "test"})


def test_multi_input_python_and_casadi(two_action_law):
    c = two_action_law
    X = RNG.uniform(-2, 2, (50, 4))
    ref = X @ K_TEST.T                                   # numpy, by hand
    np.testing.assert_allclose(c(X), ref, rtol=1e-14, atol=1e-15)
    for x, r in zip(X[:5], ref[:5]):                     # one state: the buffered CasADi path
        a = c(x)
        assert a.shape == (2,)
        np.testing.assert_allclose(a, r, rtol=1e-14, atol=1e-15)
    assert c([0.1, 0.2, 0.3, 0.4]).shape == (2,)         # a list is one state too
    F = c.to_casadi()
    assert (F.size1_in(0), F.size1_out(0)) == (4, 2)
    np.testing.assert_allclose(np.asarray(F(X.T)).T, ref, rtol=1e-14, atol=1e-15)


def test_multi_input_json_round_trip(two_action_law, tmp_path):
    c = two_action_law
    back = ExplicitController.load(c.save(tmp_path / "mimo.json"))
    X = RNG.uniform(-2, 2, (50, 4))
    assert back.n_actions == 2 and back.params.tolist() == c.params.tolist()
    np.testing.assert_array_equal(back(X), c(X))
    np.testing.assert_allclose(back(X), X @ K_TEST.T, rtol=1e-14, atol=1e-15)
    np.testing.assert_array_equal(back.family.bounds, c.family.bounds)
    assert back.metadata["source"] == "test"


def test_multi_input_compiled_c(two_action_law, tmp_path):
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler")
    c = two_action_law
    out = c.generate_c(tmp_path)
    assert (out["function"], out["n_states"], out["n_actions"]) == ("mimo_gain", 4, 2)
    lib = tmp_path / "libmimo.so"
    subprocess.run([cc, "-O2", "-shared", "-fPIC", "-o", str(lib), str(out["c"])], check=True)
    fn = getattr(ctypes.CDLL(str(lib)), f"{out['function']}_eval")
    dbl = ctypes.POINTER(ctypes.c_double)
    fn.argtypes = [dbl, dbl]
    X = RNG.uniform(-2, 2, (100, 4))
    ref = X @ K_TEST.T
    a = np.full(3, np.nan)                               # one guard entry: the law writes exactly 2
    for x, r in zip(X, ref):
        xc = np.ascontiguousarray(x)
        fn(xc.ctypes.data_as(dbl), a.ctypes.data_as(dbl))
        np.testing.assert_allclose(a[:2], r, rtol=1e-13, atol=1e-15)
        assert np.isnan(a[2])


# ------------------------------------------------- baselines on the quadruple tank
@pytest.fixture(scope="module")
def qt():
    return quadruple_tank.plant(), quadruple_tank.default_cost()


def test_lqr_two_actions_equals_python_control(qt):
    import control

    from kncontrol.control import lqr, lqr_gain

    p, c = qt
    lin = p.linearize()
    Kd, Sd, _ = control.dlqr(lin.A, lin.B, c.Q, c.R)
    K, S, _ = lqr_gain(p, c.Q, c.R, kind="discrete")
    np.testing.assert_allclose(K, Kd, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(S, Sd, rtol=1e-12)
    Kc, _, _ = control.lqr(lin.Ac, lin.Bc, c.Q, c.R)
    np.testing.assert_allclose(lqr_gain(p, c.Q, c.R)[0], Kc, rtol=1e-12, atol=1e-14)
    law = lqr(p, c.Q, c.R, kind="discrete")
    X = RNG.uniform(-1, 1, (10, 4))
    np.testing.assert_allclose(law(X), -X @ Kd.T, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(law(X[0]), -Kd @ X[0], rtol=1e-12, atol=1e-15)
    # the model's default family is centred on the same gain
    np.testing.assert_allclose(quadruple_tank.default_family().bounds.mean(axis=1), (-Kd).ravel(), rtol=1e-12)


def test_linear_mpc_two_actions_is_the_lqr_law(qt):
    """With the Riccati terminal weight and inactive bounds, linear MPC's first action is -K x exactly."""
    import control

    from kncontrol.control import LinearMPC

    p, c = qt
    lin = p.linearize()
    K, _, _ = control.dlqr(lin.A, lin.B, c.Q, c.R)
    mpc = LinearMPC(p, c)
    x0 = np.array([1.0, -0.5, 0.2, -0.1])
    res = p.simulate(x0, mpc, 3)
    assert mpc.failures == 0
    for t in range(3):
        np.testing.assert_allclose(res.actions[0, t], -K @ res.states[0, t], atol=1e-7)


@pytest.mark.parametrize("backend,solver", [("casadi", "sqp"), ("casadi", "ipopt"), ("do-mpc", None)])
def test_nmpc_two_actions_agrees_with_lqr_to_second_order(qt, backend, solver):
    """NMPC on the true plant (with the LQR's terminal weight) differs from -K x by O(|x|^2)."""
    import control

    from kncontrol.control import NonlinearMPC

    p, c = qt
    lin = p.linearize()
    K, _, _ = control.dlqr(lin.A, lin.B, c.Q, c.R)
    kw = {} if solver is None else {"solver": solver}
    mpc = NonlinearMPC(p, c, backend=backend, **kw)
    x = np.array([1.0, -0.5, 0.2, -0.1])
    gaps = []
    for s in (0.2, 0.1):
        mpc.reset()
        gaps.append(np.abs(mpc(s * x) + K @ (s * x)).max())
    assert mpc.failures == 0
    # halving the state divides the nonlinear part of the action by about 4
    assert 3.0 < gaps[0] / gaps[1] < 5.0, gaps
    assert gaps[0] < 1e-3
    mpc.reset()
    res = p.simulate(x, mpc, 3)
    assert mpc.failures == 0 and np.all(np.isfinite(res.states))
    assert np.linalg.norm(res.states[0, -1]) < np.linalg.norm(x)


def test_nmpc_backends_agree_on_two_actions(qt):
    """The native SQP and IPOPT solve the same problem: equal actions; do-mpc's collocation is close."""
    from kncontrol.control import NonlinearMPC

    p, c = qt
    x = np.array([1.0, -0.5, 0.2, -0.1])
    a_sqp = NonlinearMPC(p, c)(x)
    a_ipopt = NonlinearMPC(p, c, solver="ipopt")(x)
    a_dompc = NonlinearMPC(p, c, backend="do-mpc")(x)
    np.testing.assert_allclose(a_sqp, a_ipopt, atol=1e-7)
    np.testing.assert_allclose(a_dompc, a_sqp, atol=1e-4)   # collocation vs RK4 discretisation


# ------------------------------------------- learning and synthesis with 2 actions
@pytest.fixture(scope="module")
def qt_model():
    p, f, c = quadruple_tank.plant(), quadruple_tank.default_family(), quadruple_tank.default_cost()
    model = KoopmanNemytskii().fit(sample_snapshots(p, f, 400, seed=0), family=f)
    X0 = sample_box(np.array(quadruple_tank.X0_BOUNDS), 8, "uniform", 0)
    return p, f, c, model, X0


def test_kn_evaluate_two_actions(qt_model):
    p, f, c, model, X0 = qt_model
    V = sample_box(f.bounds, 6, "sobol", 1)
    J = model.evaluate(c, V, X0, family=f)
    truth = true_costs(p, f, c, V, X0)
    assert J.shape == (6, 8) and np.all(np.isfinite(J))
    # the mean predicted cost per policy is within 20% of the truth (measured: within 10%)
    np.testing.assert_allclose(J.mean(axis=1), truth.mean(axis=1), rtol=0.2)


@pytest.mark.filterwarnings("ignore:kernel_sos_minimize")
def test_kn_synthesis_two_actions(qt_model):
    p, f, c, model, X0 = qt_model
    res = synthesize(model, f, c, X0, n_candidates=16, seed=0)
    assert res.params.shape == (8,) and np.isfinite(res.predicted_cost)
    assert res.controller.n_actions == 2
    x = X0[0]
    np.testing.assert_allclose(res.controller(x), res.params.reshape(2, 4) @ x, rtol=1e-13, atol=1e-15)
    J = true_costs(p, f, c, [res.params], X0).mean()
    J0 = true_costs(p, f, c, [f.bounds.mean(axis=1)], X0).mean()
    # the whole box costs within 15% of the LQR centre on this plant: the synthesised law is a stabilising one
    assert np.isfinite(J) and J < 1.15 * J0
