"""Koopman MPC on the learned input–state model: derivatives, QP, agreement with IPOPT, interface."""
import numpy as np
import pytest

from kncontrol import InputStateKoopman, NotFittedError, QuadraticCost, SolverError, sample_open_loop
from kncontrol.control.koopman_mpc import KoopmanMPC, box_qp
from kncontrol.control.koopman_ocp import LiftedOCP, ReliftOCP
from kncontrol.kernels import LinearRadialKernel, RadialKernel
from kncontrol.learning.surrogate import SurrogateModel
from models import cstr

X0S = np.array([[0.2, -0.2], [-0.15, 0.1], [0.05, 0.22]])


@pytest.fixture(scope="module")
def data():
    return sample_open_loop(cstr.plant(), 300, method="sobol", seed=0)


@pytest.fixture(scope="module", params=["linear-radial", "radial"])
def model(request, data):
    sk = LinearRadialKernel(k=2, scale=0.6) if request.param == "linear-radial" else RadialKernel(k=2, scale=0.6)
    return InputStateKoopman(state_kernel=sk, action_kernel=RadialKernel(k=2, scale=2.0), scales="fixed",
                             regularization=1e-6).fit(data)


def cost(horizon, **kw):
    return QuadraticCost.create(2, 1, Q=1.0, R=1.0, Qf=3.0, horizon=horizon, **kw)


def converged(model, c, formulation="lifted"):
    return KoopmanMPC(model, c, formulation=formulation, hessian="exact" if formulation == "lifted" else None,
                      max_iter=50, cold_max_iter=50, tol=1e-10)


# ------------------------------------------------------------------ box QP
def test_box_qp_satisfies_the_kkt_conditions_and_matches_osqp():
    import osqp
    import scipy.sparse as sp

    rng = np.random.default_rng(0)
    for trial in range(20):
        n = int(rng.integers(1, 12))
        M = rng.normal(size=(n, n))
        H = M @ M.T + 0.1 * np.eye(n)
        g = rng.normal(size=n) * 3
        lo, hi = -rng.uniform(0.1, 1, n), rng.uniform(0.1, 1, n)
        x, _ = box_qp(H, g, lo, hi, x0=rng.uniform(lo, hi))
        grad = g + H @ x
        assert np.all(x >= lo) and np.all(x <= hi)
        free = (x > lo + 1e-12) & (x < hi - 1e-12)
        assert np.abs(grad[free]).max(initial=0) < 1e-10
        assert np.all(grad[x <= lo + 1e-12] >= -1e-10) and np.all(grad[x >= hi - 1e-12] <= 1e-10)
        solver = osqp.OSQP()
        solver.setup(sp.csc_matrix(np.triu(H)), g, sp.csc_matrix(np.eye(n)), lo, hi, eps_abs=1e-10, eps_rel=1e-10,
                     polishing=True, verbose=False)
        np.testing.assert_allclose(x, solver.solve(raise_error=True).x, atol=1e-6)


# ------------------------------------------------------------ derivatives
@pytest.mark.parametrize("problem", [LiftedOCP, ReliftOCP])
def test_gradient_and_hessians_against_finite_differences(model, problem):
    N = 6
    pb = problem(model, cost(N, discount=0.9), N)
    x0 = np.array([0.2, -0.1])
    U = np.random.default_rng(1).uniform(-0.5, 0.5, (N, 1))
    tr, g, H_gn = pb.linearize(x0, U)
    h = 1e-5
    E = h * np.eye(N)[:, :, None]
    fd_g = np.array([(pb.evaluate(x0, U + e).J - pb.evaluate(x0, U - e).J) / (2 * h) for e in E])
    np.testing.assert_allclose(g, fd_g, atol=1e-7 * max(1.0, np.abs(g).max()))
    tr2 = pb.evaluate(x0, U)
    np.testing.assert_allclose(pb.gradient(tr2), g, atol=1e-12)             # adjoint == sensitivities
    # Jacobian of the predicted states, and the Gauss-Newton Hessian built from it
    fd_x = np.stack([(pb.evaluate(x0, U + e).X - pb.evaluate(x0, U - e).X) / (2 * h) for e in E], -1)
    np.testing.assert_allclose(tr.jac, fd_x[1:], atol=1e-7)
    W = [w for w in pb.Wx[1:]]
    gn = 2 * np.diag([w[0, 0] for w in pb.Wa]) + sum(2 * fd_x[t + 1].T @ W[t] @ fd_x[t + 1] for t in range(N))
    np.testing.assert_allclose(H_gn, gn, atol=1e-6)
    if "exact" in pb.hessians:
        H = pb.linearize(x0, U, "exact")[2]
        fd_H = np.array([(pb.linearize(x0, U + e)[1] - pb.linearize(x0, U - e)[1]) / (2 * h) for e in E])
        np.testing.assert_allclose(H, 0.5 * (fd_H + fd_H.T), atol=1e-6)
        assert np.abs(H - H_gn).max() > 1e-3                  # the second-order terms matter


def test_learned_lqr_gain_uses_the_surrogate_linearisation(model):
    import casadi as ca
    import scipy.linalg as sla

    mpc = KoopmanMPC(model, cost(5))
    F = model.to_casadi()
    x, a = ca.MX.sym("x", 2), ca.MX.sym("a")
    jac = ca.Function("j", [x, a], [ca.jacobian(F(x, a), x), ca.jacobian(F(x, a), a)])
    A, B = (np.asarray(M) for M in jac(np.zeros(2), 0.0))
    if isinstance(model.state_kernel_, LinearRadialKernel):
        # kappa(0, .) = 0: no action reaches the state at the origin, so B = 0 exactly and the gain is 0
        # (the Riccati equation has no stabilising solution when A is unstable: no reference to call)
        assert not np.any(B)
        np.testing.assert_array_equal(mpc.lqr_gain, np.zeros((1, 2)))
        assert "B is zero" in mpc.lqr_note
        return
    S = sla.solve_discrete_are(A, B, np.eye(2), np.eye(1))
    np.testing.assert_allclose(mpc.lqr_gain, np.linalg.solve(1 + B.T @ S @ B, B.T @ S @ A), rtol=1e-8, atol=1e-12)


# ------------------------------------------------------- agreement with IPOPT
@pytest.mark.parametrize("formulation", ["lifted", "relift"])
def test_sqp_agrees_with_ipopt_on_the_same_model(model, formulation):
    c = cost(8)
    ref = KoopmanMPC(model, c, formulation=formulation, solver="ipopt")
    conv = converged(model, c, formulation)
    rti = KoopmanMPC(model, c, formulation=formulation)
    for x0 in X0S:
        for mpc in (ref, conv, rti):
            mpc.reset()
        a_ref = ref(x0)
        assert ref.stats[-1]["success"], ref.stats[-1]["status"]
        np.testing.assert_allclose(conv(x0), a_ref, atol=1e-8 if formulation == "lifted" else 1e-6)
        assert conv.stats[-1]["status"] == "converged"
        assert conv.stats[-1]["objective"] == pytest.approx(ref.stats[-1]["objective"], rel=1e-9)
        # the default (cold start: 3 Gauss-Newton iterations for lifted)
        np.testing.assert_allclose(rti(x0), a_ref, atol=1e-3)
        np.testing.assert_allclose(conv.last_plan.states, ref.last_plan.states, atol=1e-6)


def test_real_time_iteration_closed_loop_cost_within_one_percent_of_converged(model):
    p, c = cstr.plant(), cost(10)
    fast, conv = KoopmanMPC(model, c, plant=p), converged(model, c)
    for x0 in X0S[:2]:
        J = []
        for mpc in (conv, fast):
            mpc.reset()
            r = p.simulate(x0, mpc, 15)
            J.append(c.of_trajectory(r.states[0, :11], r.actions[0, :10]))
            assert mpc.failures == 0
        assert abs(J[1] - J[0]) <= 0.01 * J[0]
        assert max(r["iterations"] for r in fast.stats) <= 3             # cold start 3, then 1 per step


# ------------------------------------------------------------------ interface
def test_controller_interface_statistics_and_fallback(model, monkeypatch):
    p = cstr.plant()
    mpc = KoopmanMPC(model, cost(6), plant=p, name="kmpc")
    a = mpc(X0S[0])
    assert a.shape == (1,) and -1 <= a[0] <= 1
    rec = mpc.stats[-1]
    assert rec["success"] and rec["fallback"] is None and rec["hessian_evaluations"] >= 1
    assert mpc.predict(X0S[0], mpc.last_plan.actions).shape == (7, 2)
    assert mpc.name == "kmpc" and mpc.stats.steps == 1 and mpc.stats.failures == 0
    assert mpc.summary().startswith("kmpc (KoopmanMPC, horizon 6): 1 step, 0 failed solves")

    def boom(*args, **kwargs):
        raise SolverError("forced")

    monkeypatch.setattr(mpc.engine, "solve", boom)
    b = mpc(X0S[0])
    assert mpc.failures == 1 and mpc.stats[-1]["fallback"] == "shift" and "forced" in mpc.stats[-1]["message"]
    np.testing.assert_allclose(b, mpc.last_plan.actions[1])           # the shifted plan's next action
    mpc.reset()
    assert len(mpc.stats) == 0 and mpc.failures == 0
    # a narrower action box is respected
    tight = KoopmanMPC(model, cost(6), a_bounds=[(-0.01, 0.01)])
    assert abs(tight([0.25, -0.25])[0]) <= 0.01 + 1e-12


def test_bad_arguments_give_clear_errors(model, data):
    c = cost(5)
    with pytest.raises(ValueError, match="horizon must be an integer >= 1"):
        KoopmanMPC(model, c, horizon=0)
    with pytest.raises(ValueError, match="horizon must be an integer >= 1"):
        KoopmanMPC(model, c, horizon=-3)
    with pytest.raises(TypeError, match="horizon must be an integer"):
        KoopmanMPC(model, c, horizon=2.5)
    with pytest.raises(NotFittedError, match="not fitted"):
        KoopmanMPC(InputStateKoopman(), c)
    with pytest.raises(TypeError, match="InputStateKoopman"):
        KoopmanMPC("model", c)
    with pytest.raises(ValueError, match="formulation must be"):
        KoopmanMPC(model, c, formulation="dense")
    with pytest.raises(ValueError, match="solver must be"):
        KoopmanMPC(model, c, solver="osqp")
    with pytest.raises(ValueError, match="not available for formulation='relift'"):
        KoopmanMPC(model, c, formulation="relift", hessian="exact")
    with pytest.raises(ValueError, match="hessian must be"):
        KoopmanMPC(model, c, hessian="bfgs")
    with pytest.raises(TypeError, match="unexpected keyword"):
        KoopmanMPC(model, c, ipopt_options={})
    with pytest.raises(ValueError, match="SQP options"):
        KoopmanMPC(model, c, solver="ipopt", hessian="exact")
    with pytest.raises(ValueError, match="max_iter must be"):
        KoopmanMPC(model, c, max_iter=0)
    with pytest.raises(ValueError, match="inverted"):
        KoopmanMPC(model, c, a_bounds=[(1.0, -1.0)])
    with pytest.raises(ValueError, match="the cost is for 3 states"):
        KoopmanMPC(model, QuadraticCost.create(3, 1))
    with pytest.raises(ValueError, match="R must be positive definite"):
        KoopmanMPC(model, QuadraticCost.create(2, 1, R=0.0))
    mpc = KoopmanMPC(model, c)
    with pytest.raises(ValueError, match="one state of shape"):
        mpc(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="finite"):
        mpc([np.nan, 0.0])


# ------------------------------------------------------- the learned model as a PredictionModel
_SurrogateKoopman = InputStateKoopman          # it derives from the PredictionModel mixin


def test_surrogate_is_a_prediction_model_with_the_casadi_maps_values(data):
    from kncontrol.protocols import PredictionModel

    unfitted = _SurrogateKoopman()
    with pytest.raises(NotFittedError, match="not fitted"):
        unfitted.n_states
    m = _SurrogateKoopman(state_kernel=RadialKernel(k=2, scale=0.6), action_kernel=RadialKernel(k=2, scale=2.0),
                          scales="fixed", regularization=1e-6).fit(data)
    assert isinstance(m, PredictionModel) and (m.n_states, m.n_actions, m.dt) == (2, 1, 1.0)
    np.testing.assert_array_equal(m.x_bounds, m.x_bounds_)
    np.testing.assert_array_equal(m.a_bounds, m.a_bounds_)
    X = np.random.default_rng(3).uniform(-0.25, 0.25, (4, 2))
    A = np.random.default_rng(4).uniform(-1, 1, (4, 1))
    F = m.to_casadi()
    ref = np.array([np.asarray(F(x, a)).ravel() for x, a in zip(X, A)])
    np.testing.assert_allclose(m.step(X, A), ref, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(m.step(X[0], A[0]), ref[0], rtol=1e-12, atol=1e-15)
    # the linearisation at the origin against CasADi's AD of the same map
    import casadi as ca

    x, a = ca.MX.sym("x", 2), ca.MX.sym("a")
    jac = ca.Function("surrogate_jac", [x, a], [ca.jacobian(F(x, a), x), ca.jacobian(F(x, a), a)])
    A0, B0 = (np.asarray(M) for M in jac(np.zeros(2), 0.0))
    lin = m.linearize()
    np.testing.assert_allclose(lin.A, A0, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(lin.B, B0, rtol=1e-10, atol=1e-13)
    assert lin.Ac is None and lin.dt == 1.0


def test_koopman_mpc_predicts_with_the_model_itself(model):
    """KoopmanMPC predicts with the fitted InputStateKoopman (a SurrogateModel): no stand-in plant."""
    assert issubclass(InputStateKoopman, SurrogateModel)
    mpc = KoopmanMPC(model, cost(6))
    assert mpc.model is model


def test_linear_mpc_on_the_surrogate_is_the_finite_horizon_lqr_of_its_linearisation(data):
    """MPCController takes any PredictionModel: LinearMPC on the learned map."""
    from kncontrol.control import LinearMPC

    m = _SurrogateKoopman(state_kernel=RadialKernel(k=2, scale=0.6), action_kernel=RadialKernel(k=2, scale=2.0),
                          scales="fixed", regularization=1e-6).fit(data)
    lin = m.linearize()
    c = cost(6)
    S = c.Qf
    for _ in range(6):                                   # Riccati recursion for K_0
        K = np.linalg.solve(c.R + lin.B.T @ S @ lin.B, lin.B.T @ S @ lin.A)
        S = c.Q + lin.A.T @ S @ (lin.A - lin.B @ K)
    x = np.array([0.02, -0.01])                          # small: the action box stays inactive
    mpc = LinearMPC(m, c)
    np.testing.assert_allclose(mpc(x), -K @ x, atol=1e-9)
    assert mpc.failures == 0 and repr(mpc).startswith("LinearMPC('linear-mpc', model='InputStateKoopman'")
