"""Baselines: LQR, nonlinear MPC (do-mpc and CasADi backends), linear MPC (OSQP).

References are computed here, independently of the code under test:
finite-horizon LQR by a Riccati recursion, the constrained linear problem by
L-BFGS-B on the condensed cost, the discrete LQR by scipy's DARE solver, and
the Radau IIA collocation map (do-mpc's discretisation) by Newton's method.
"""
import shutil
from collections import Counter
import subprocess
import sys

import casadi as ca
import numpy as np
import pytest
from scipy.linalg import solve_discrete_are
from scipy.optimize import fsolve, minimize

from kncontrol import Plant, QuadraticCost
from kncontrol.control import LinearMPC, NonlinearMPC, lqr, lqr_gain
from models import cstr

A_LIN = np.array([[1.05, 0.2], [-0.1, 0.9]])  # open-loop unstable
B_LIN = np.array([[0.0], [0.4]])
Q_LIN = np.diag([1.0, 2.0])
R_LIN = np.array([[0.5]])
QF_LIN = np.array([[3.0, 0.5], [0.5, 1.0]])


def linear_plant(a_max=100.0, x_max=100.0):
    x, a = ca.SX.sym("x", 2), ca.SX.sym("a")
    return Plant.discrete(x, a, ca.mtimes(ca.DM(A_LIN), x) + ca.mtimes(ca.DM(B_LIN), a),
                          [(-x_max, x_max)] * 2, [(-a_max, a_max)], name="linear")


def riccati_first_gain(A, B, Q, R, Qf, N, discount=1.0):
    """K_0 of the finite-horizon LQR: min sum_k d^k (x'Qx + a'Ra) + x_N'Qf x_N."""
    P = Qf
    for k in reversed(range(N)):
        w = discount ** k
        K = np.linalg.solve(w * R + B.T @ P @ B, B.T @ P @ A)
        P = w * Q + A.T @ P @ (A - B @ K)
    return K


@pytest.fixture(scope="module")
def cstr_plant():
    return cstr.plant()


def paper_cost(horizon):
    return QuadraticCost.create(2, 1, Q=1.0, R=1.0, Qf=3.0, horizon=horizon)


# ----------------------------------------------------------------- LQR
def test_lqr_gain_is_the_papers(cstr_plant):
    c = lqr(cstr_plant, Q=np.eye(2), R=1.0)
    assert c.name == "lqr"
    assert np.round(c.params, 3).tolist() == [-0.546, 0.050]
    K = np.array(c.metadata["K"])
    x = np.array([0.1, -0.2])
    np.testing.assert_allclose(c(x), -K @ x, atol=1e-15)
    # the parameter box contains -K with a margin of |K| + 1
    assert np.all(c.family.bounds[:, 0] < c.params) and np.all(c.params < c.family.bounds[:, 1])


def test_lqr_discrete_matches_scipy_dare(cstr_plant):
    lin = cstr_plant.linearize()
    P = solve_discrete_are(lin.A, lin.B, np.eye(2), np.eye(1))
    K_ref = np.linalg.solve(1.0 + lin.B.T @ P @ lin.B, lin.B.T @ P @ lin.A)
    c = lqr(cstr_plant, kind="discrete")
    assert c.name == "lqr-discrete"
    np.testing.assert_allclose(-c.params, K_ref.ravel(), rtol=1e-10)
    K, S, E = lqr_gain(cstr_plant, 1.0, 1.0, kind="discrete")
    np.testing.assert_allclose(S, P, rtol=1e-10)
    assert np.all(np.abs(E) < 1)


def test_lqr_several_actions():
    x, a = ca.SX.sym("x", 2), ca.SX.sym("a", 2)
    A, B = np.array([[1.0, 0.1], [0.0, 1.0]]), np.array([[0.1, 0.0], [0.0, 0.2]])
    p = Plant.discrete(x, a, ca.mtimes(ca.DM(A), x) + ca.mtimes(ca.DM(B), a), [(-1, 1)] * 2, [(-1, 1)] * 2)
    P = solve_discrete_are(A, B, np.eye(2), np.diag([1.0, 2.0]))
    K_ref = np.linalg.solve(np.diag([1.0, 2.0]) + B.T @ P @ B, B.T @ P @ A)
    c = lqr(p, R=np.diag([1.0, 2.0]), kind="discrete")
    np.testing.assert_allclose(c([0.3, -0.4]), -K_ref @ [0.3, -0.4], atol=1e-12)


# ----------------------------------------- MPC = finite-horizon LQR (linear)
def _mpc(kind, plant, cost, **kw):
    if kind == "linear":
        return LinearMPC(plant, cost, **kw)
    if kind == "sqp":
        return NonlinearMPC(plant, cost, backend="casadi", **kw)
    if kind == "ipopt":
        return NonlinearMPC(plant, cost, backend="casadi", solver="ipopt", **kw)
    return NonlinearMPC(plant, cost, backend="do-mpc", **kw)  # a discrete plant: do-mpc's discrete model


# OSQP (polished) and the SQP solve the QP to ~1e-12; IPOPT stops at tol = 1e-8
# on its scaled KKT error, which leaves ~1e-8 in the actions.
@pytest.mark.parametrize("kind,atol", [("linear", 1e-9), ("sqp", 1e-9), ("ipopt", 1e-7), ("do-mpc", 1e-7)])
def test_mpc_equals_finite_horizon_lqr_on_linear_plant(kind, atol):
    N = 6
    plant = linear_plant()
    cost = QuadraticCost(Q_LIN, R_LIN, QF_LIN, horizon=N)
    K0 = riccati_first_gain(A_LIN, B_LIN, Q_LIN, R_LIN, QF_LIN, N)
    mpc = _mpc(kind, plant, cost)
    x = np.array([0.8, -0.5])
    for _ in range(4):  # receding horizon: the same K_0 at every step, warm-started
        a = mpc(x)
        np.testing.assert_allclose(a, -K0 @ x, atol=atol, rtol=0)
        x = A_LIN @ x + B_LIN @ a
    assert mpc.failures == 0 and len(mpc.stats) == 4
    assert np.all(np.abs(mpc.last_plan.actions) < 100)  # no constraint was active


@pytest.mark.parametrize("kind", ["linear", "sqp"])
def test_discounted_cost_matches_discounted_riccati(kind):
    N, d = 8, 0.7
    cost = QuadraticCost(Q_LIN, R_LIN, QF_LIN, horizon=N, discount=d)
    K0 = riccati_first_gain(A_LIN, B_LIN, Q_LIN, R_LIN, QF_LIN, N, discount=d)
    x = np.array([-0.3, 0.6])
    np.testing.assert_allclose(_mpc(kind, linear_plant(), cost)(x), -K0 @ x, atol=1e-9)


def test_constrained_linear_problem_against_lbfgsb():
    """An active action box: OSQP, the SQP and IPOPT agree with a condensed L-BFGS-B solve."""
    N = 6
    plant = linear_plant(a_max=0.3)
    cost = QuadraticCost(Q_LIN, R_LIN, QF_LIN, horizon=N)
    x0 = np.array([0.9, -0.8])

    def J(u):
        x, tot = x0, 0.0
        for k in range(N):
            tot += x @ Q_LIN @ x + R_LIN[0, 0] * u[k] ** 2
            x = A_LIN @ x + B_LIN[:, 0] * u[k]
        return tot + x @ QF_LIN @ x

    ref = minimize(J, np.zeros(N), method="L-BFGS-B", bounds=[(-0.3, 0.3)] * N,
                   options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 10000}).x
    assert np.isclose(abs(ref[0]), 0.3)  # the bound is active
    for kind, atol in (("linear", 1e-6), ("sqp", 1e-6), ("ipopt", 1e-6)):
        mpc = _mpc(kind, plant, cost)
        mpc(x0)
        np.testing.assert_allclose(mpc.last_plan.actions[:, 0], ref, atol=atol, err_msg=kind)


def test_linear_mpc_state_constraints_hold():
    N = 6
    plant = linear_plant(a_max=100.0, x_max=0.6)
    cost = QuadraticCost(Q_LIN, 10 * R_LIN, QF_LIN, horizon=N)  # expensive actions: the state drifts
    x0 = np.array([0.45, 0.5])
    free = LinearMPC(linear_plant(), cost)
    free(x0)
    assert np.abs(free.last_plan.states[1:]).max() > 0.6  # the unconstrained plan leaves the box
    mpc = LinearMPC(plant, cost, state_constraints=True)
    mpc(x0)
    assert mpc.failures == 0
    assert np.abs(mpc.last_plan.states[1:]).max() <= 0.6 + 1e-7


def test_nmpc_state_constraints_sqp_and_ipopt_agree(cstr_plant):
    """x0 outside the box: the plan must bring x_1 back in; both CasADi solvers agree."""
    cost = paper_cost(5)
    x0 = np.array([0.3, 0.1])
    plans = []
    for solver in ("sqp", "ipopt"):
        mpc = NonlinearMPC(cstr_plant, cost, solver=solver, state_constraints=True)
        mpc(x0)
        assert mpc.failures == 0
        assert np.all(np.abs(mpc.last_plan.states[1:]) <= 0.25 + 1e-7)
        plans.append(mpc.last_plan.actions)
    assert np.isclose(plans[0][0, 0], -0.180983, atol=1e-6)  # unconstrained: -0.121
    np.testing.assert_allclose(plans[0], plans[1], atol=1e-6)  # IPOPT's interior-point tol 1e-8


# ------------------------------------------------ the two NMPC backends, CSTR
def radau2_step(x, a, h=cstr.DT):
    """Radau IIA, 2 stages (= do-mpc's collocation of degree 2, one element) on the CSTR."""
    A = np.array([[5 / 12, -1 / 12], [3 / 4, 1 / 4]])
    b = np.array([3 / 4, 1 / 4])
    f = lambda z: np.asarray(cstr.rhs(ca.DM(z), a)).ravel()  # noqa: E731

    def res(k):
        K = k.reshape(2, 2)
        return np.concatenate([K[i] - f(x + h * (A[i] @ K)) for i in range(2)])

    K = fsolve(res, np.tile(f(x), 2), xtol=1e-12).reshape(2, 2)
    return x + h * (b @ K)


def test_nmpc_backends_agree_on_cstr(cstr_plant):
    N = 8
    cost = paper_cost(N)
    ref = NonlinearMPC(cstr_plant, cost, backend="casadi")
    same_model = NonlinearMPC(cstr_plant, cost, backend="do-mpc", model="discrete")
    colloc = NonlinearMPC(cstr_plant, cost, backend="do-mpc")  # Radau collocation, degree 2
    x = np.array([0.25, -0.25])
    d_same, d_colloc, delta = [], [], 0.0
    for _ in range(4):
        a = ref(x)
        d_same.append(np.abs(same_model(x) - a).max())
        d_colloc.append(np.abs(colloc(x) - a).max())
        # discretisation gap along the optimal plan: RK4 (4 substeps) vs Radau IIA
        for xk, ak in zip(ref.last_plan.states[:-1], ref.last_plan.actions):
            delta = max(delta, np.abs(cstr_plant.step(xk, ak) - radau2_step(xk, float(ak[0]))).max())
        x = cstr_plant.step(x, a)
    # Same NLP (do-mpc on F): agreement to the IPOPT tolerance.
    assert max(d_same) < 1e-6
    # Collocation: the two backends optimise over models that differ by delta per
    # step (~1e-6 here); the first action moves by at most a few delta (the plan's
    # sensitivity to a model perturbation is O(1) on this stable plant). 10 delta
    # is a conservative bound that is still far below the 1e-4 of a real bug.
    assert 1e-8 < delta < 1e-5
    assert max(d_colloc) < 10 * delta
    assert ref.failures == same_model.failures == colloc.failures == 0


def test_sqp_and_ipopt_agree_on_cstr(cstr_plant):
    cost = paper_cost(10)
    a, b = NonlinearMPC(cstr_plant, cost), NonlinearMPC(cstr_plant, cost, solver="ipopt")
    x = np.array([-0.2, 0.25])
    for _ in range(3):
        ua, ub = a(x), b(x)
        np.testing.assert_allclose(ua, ub, atol=1e-7)
        x = cstr_plant.step(x, ua)


@pytest.mark.skipif(shutil.which("gcc") is None, reason="jit needs a C compiler")
def test_jit_compiled_sqp_gives_the_same_actions(cstr_plant):
    cost = paper_cost(10)
    a, b = NonlinearMPC(cstr_plant, cost), NonlinearMPC(cstr_plant, cost, jit=True)
    x = np.array([0.15, -0.25])
    for _ in range(2):
        ua = a(x)
        np.testing.assert_allclose(b(x), ua, atol=1e-12)
        x = cstr_plant.step(x, ua)


def test_nmpc_does_not_lose_to_lqr_on_cstr(cstr_plant):
    """The paper's NMPC row (3.6x LQR) is not what a converged NMPC gives."""
    mpc = NonlinearMPC(cstr_plant, paper_cost(25))
    K = lqr(cstr_plant)
    for x0 in ([0.25, -0.25], [-0.2, 0.15]):
        costs = []
        for ctrl in (mpc, K):
            ctrl.reset()
            r = cstr_plant.simulate(x0, ctrl, 50)
            costs.append(float(np.sum(r.states ** 2) + np.sum(r.actions ** 2) + np.sum(ctrl(r.states[0, -1]) ** 2)))
        assert costs[0] <= costs[1] * (1 + 1e-6)
    assert mpc.failures == 0


def test_nmpc_multistart_finds_one_optimum(cstr_plant):
    mpc = NonlinearMPC(cstr_plant, paper_cost(15), solver="ipopt")
    x0 = np.array([0.25, 0.25])
    ref = mpc.plan(x0)
    rng = np.random.default_rng(0)
    for _ in range(3):
        out = mpc.plan(x0, (rng.uniform(-1, 1, (16, 2)), rng.uniform(-1, 1, (15, 1))))
        assert out.success
        np.testing.assert_allclose(out.actions, ref.actions, atol=1e-7)
    assert len(mpc.stats) == 0  # plan() records nothing


# ------------------------------------------------------ failures, stats
def test_solver_exception_is_recorded_and_falls_back(cstr_plant, monkeypatch):
    mpc = NonlinearMPC(cstr_plant, paper_cost(10))
    x = np.array([0.2, -0.1])

    def boom(*args, **kwargs):
        raise RuntimeError("solver exploded")

    good = mpc.engine.qp.solve
    monkeypatch.setattr(mpc.engine.qp, "solve", boom)
    a0 = mpc(x)  # no plan yet: the LQR action
    np.testing.assert_allclose(a0, -mpc.lqr_gain @ x, atol=1e-14)
    rec = mpc.stats[-1]
    assert (rec["success"], rec["status"], rec["fallback"]) == (False, "exception", "lqr")
    assert "solver exploded" in rec["message"]
    monkeypatch.setattr(mpc.engine.qp, "solve", good)
    mpc(x)
    plan = mpc.last_plan.actions.copy()
    monkeypatch.setattr(mpc.engine.qp, "solve", boom)
    a2 = mpc(x)  # the next action of the last plan
    np.testing.assert_allclose(a2, plan[1])
    assert mpc.stats[-1]["fallback"] == "shift"
    assert mpc.failures == 2 and mpc.stats.fallback_counts() == {"lqr": 1, "shift": 1}
    # a closed loop with a failing solver runs to the end
    r = cstr_plant.simulate(x, mpc, 3)
    assert r.failures == 0 and mpc.failures == 5


@pytest.mark.parametrize("backend,solver,status", [
    ("casadi", "sqp", "max_iter"),
    ("casadi", "ipopt", "Maximum_Iterations_Exceeded"),
    ("do-mpc", None, "Maximum_Iterations_Exceeded"),
])
def test_max_iter_one_is_a_recorded_failure(cstr_plant, backend, solver, status):
    mpc = NonlinearMPC(cstr_plant, paper_cost(5), backend=backend, solver=solver, max_iter=1,
                       initial_guess="zero")
    a = mpc([0.25, -0.25])
    assert mpc.failures == 1
    assert mpc.stats[0]["status"] == status and mpc.stats[0]["fallback"] == "lqr"
    np.testing.assert_allclose(a, -mpc.lqr_gain @ [0.25, -0.25], atol=1e-14)


def test_infeasible_linear_mpc_is_recorded():
    plant = linear_plant(a_max=0.01, x_max=0.5)
    mpc = LinearMPC(plant, QuadraticCost(Q_LIN, R_LIN, QF_LIN, horizon=4), state_constraints=True,
                    fallback="zero")
    a = mpc([0.5, 0.5])  # x_1 cannot get back into the box with |a| <= 0.01
    assert mpc.failures == 1 and "infeasible" in mpc.stats[0]["status"]
    assert a.tolist() == [0.0] and mpc.stats[0]["fallback"] == "zero"


def test_reset_summary_and_interface(cstr_plant):
    mpc = NonlinearMPC(cstr_plant, paper_cost(10))
    assert mpc.supports_batch is False and mpc.name == "nmpc-casadi"
    x0 = np.array([0.1, 0.2])
    first = mpc(x0)
    assert first.shape == (1,)
    cstr_plant.simulate(x0, mpc, 3)
    s = mpc.stats
    assert s.steps == 4 and s.failures == 0 and Counter(r["status"] for r in s) == {"converged": 4}
    assert s.median_time_s > 0 and s.iterations >= s.steps
    assert mpc.summary().startswith("nmpc-casadi (NonlinearMPC, horizon 10): 4 steps, 0 failed solves")
    assert {"time_s", "iterations", "status", "success", "objective"} <= set(mpc.stats[0])
    mpc.reset()
    assert len(mpc.stats) == 0 and mpc.last_plan.actions is None
    np.testing.assert_allclose(mpc(x0), first, atol=1e-12)  # cold start again
    with pytest.raises(ValueError, match="one state of shape"):
        mpc(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="wrong number of columns|shape"):
        mpc([0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match="finite"):
        mpc([np.nan, 0.0])


def test_linear_mpc_close_to_nmpc_near_origin(cstr_plant):
    cost = paper_cost(25)
    lin, nl = LinearMPC(cstr_plant, cost), NonlinearMPC(cstr_plant, cost)
    x = np.array([1e-3, -1e-3])
    np.testing.assert_allclose(lin(x), nl(x), rtol=1e-2)  # nonlinearity O(|x|^2)
    assert lin.stats[0]["status"] == "solved" and lin.name == "linear-mpc"


# ------------------------------------------------------------- bad input
def test_bad_input_is_reported(cstr_plant):
    cost = paper_cost(5)
    with pytest.raises(ValueError, match="horizon must be an integer >= 1"):
        NonlinearMPC(cstr_plant, cost, horizon=0)
    with pytest.raises(ValueError, match="horizon must be an integer >= 1"):
        LinearMPC(cstr_plant, cost, horizon=-3)
    with pytest.raises(TypeError, match="horizon must be an integer"):
        NonlinearMPC(cstr_plant, cost, horizon=2.5)
    with pytest.raises(ValueError, match="cost is for 3 states"):
        LinearMPC(cstr_plant, QuadraticCost.create(3, 1))
    with pytest.raises(ValueError, match="positive semidefinite"):
        QuadraticCost(np.diag([1.0, -1.0]), np.eye(1), np.zeros((2, 2)), horizon=5)
    with pytest.raises(ValueError, match="R must be positive definite"):
        NonlinearMPC(cstr_plant, QuadraticCost.create(2, 1, R=0.0))
    with pytest.raises(TypeError, match="QuadraticCost"):
        NonlinearMPC(cstr_plant, {"Q": 1})
    with pytest.raises(ValueError, match="Q must have shape \\(2, 2\\)"):
        lqr(cstr_plant, Q=np.eye(3))
    with pytest.raises(ValueError, match="Q must be positive semidefinite"):
        lqr(cstr_plant, Q=-np.eye(2))
    with pytest.raises(ValueError, match="R must be positive definite"):
        lqr(cstr_plant, R=0.0)
    with pytest.raises(ValueError, match="kind must be one of"):
        lqr(cstr_plant, kind="z")
    with pytest.raises(ValueError, match="needs a continuous-time plant"):
        lqr(linear_plant())
    with pytest.raises(TypeError, match="unexpected keyword"):
        lqr(cstr_plant, q=1)
    with pytest.raises(ValueError, match="backend must be one of"):
        NonlinearMPC(cstr_plant, cost, backend="acados")
    with pytest.raises(ValueError, match="solver must be one of"):
        NonlinearMPC(cstr_plant, cost, solver="snopt")
    with pytest.raises(TypeError, match=r"unexpected keyword argument\(s\) \['collocation_deg'\]"):
        NonlinearMPC(cstr_plant, cost, collocation_deg=3)
    with pytest.raises(TypeError, match=r"unexpected keyword argument\(s\) \['horizn'\]"):
        NonlinearMPC(cstr_plant, cost, horizn=3)
    with pytest.raises(TypeError, match="unexpected keyword"):
        LinearMPC(cstr_plant, cost, solver="ipopt")
    with pytest.raises(ValueError, match="No such IPOPT option"):
        NonlinearMPC(cstr_plant, cost, solver="ipopt", ipopt_options={"not_an_option": 1})
    with pytest.raises(ValueError, match="invalid OSQP settings"):
        LinearMPC(cstr_plant, cost, osqp_options={"not_an_option": 1})
    with pytest.raises(ValueError, match="fallback must be one of"):
        LinearMPC(cstr_plant, cost, fallback="panic")
    with pytest.raises(ValueError, match="initial_guess must be one of"):
        NonlinearMPC(cstr_plant, cost, initial_guess="random")
    with pytest.raises(ValueError, match="max_iter must be"):
        NonlinearMPC(cstr_plant, cost, max_iter=0)
    with pytest.raises(ValueError, match="discount = 1"):
        NonlinearMPC(cstr_plant, QuadraticCost.create(2, 1, discount=0.9, horizon=5), backend="do-mpc")
    with pytest.raises(TypeError, match="plant must be a kncontrol.Plant"):
        LinearMPC("cstr", cost)


def test_import_is_lazy_and_silent():
    code = ("import sys, kncontrol.control as b; "
            "assert not {'do_mpc', 'osqp', 'control'} & set(sys.modules), sorted(sys.modules); "
            "assert b.__all__; print('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout == "ok\n" and out.stderr == ""
