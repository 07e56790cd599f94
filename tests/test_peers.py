"""Peers' pipelines (comparisons.peers) on small problems, each against an independent reference.

The peer libraries (pysindy, pykoop, optuna, cma) come with the ``peers`` extra,
which the ``test`` extra includes: these tests run in CI and fail if it is missing.
"""
from __future__ import annotations

import casadi as ca
import control
import numpy as np
import pytest

from kncontrol import Plant, PolicyFamily, QuadraticCost, best_in_family, sample_open_loop
from kncontrol.control import LinearMPC, NonlinearMPC, lqr_gain
from comparisons.peers import (PEERS, PeerInputError, build_direct_search, build_edmdc_lqr, build_edmdc_mpc,
                               build_sindy_lqr, build_sindy_nmpc, build_sindy_tuned, fit_edmdc, fit_sindy)

EPS = np.finfo(float).eps

# x1+ = 0.9 x1 + 0.1 x2^2 + 0.5 a,  x2+ = 0.8 x2 - 0.2 x1 a   (powers of (x1, x2, a) -> coefficient)
TRUE_TERMS = [{(1, 0, 0): 0.9, (0, 2, 0): 0.1, (0, 0, 1): 0.5},
              {(0, 1, 0): 0.8, (1, 0, 1): -0.2}]


def polynomial_plant() -> Plant:
    x, a = ca.SX.sym("x", 2), ca.SX.sym("a")
    x_next = ca.vertcat(0.9 * x[0] + 0.1 * x[1] ** 2 + 0.5 * a, 0.8 * x[1] - 0.2 * x[0] * a)
    return Plant.discrete(x, a, x_next, x_bounds=[(-1, 1), (-1, 1)], a_bounds=(-1, 1), name="poly")


def linear_plant():
    A = np.array([[0.95, 0.1], [-0.05, 0.9]])
    B = np.array([[0.0], [0.2]])
    x, a = ca.SX.sym("x", 2), ca.SX.sym("a")
    p = Plant.discrete(x, a, ca.mtimes(ca.DM(A), x) + ca.mtimes(ca.DM(B), a),
                       x_bounds=[(-1, 1), (-1, 1)], a_bounds=(-0.5, 0.5), name="linear")
    return p, A, B


def monomials(Z, powers):
    return np.prod(Z[:, None, :] ** powers[None, :, :], axis=2)


@pytest.fixture(scope="module")
def poly():
    p = polynomial_plant()
    s = sample_open_loop(p, 150, seed=0)
    return p, s, fit_sindy(p, s, degree=2, seed=0)


# ---------------------------------------------------------------------------------------- SINDy
def test_sindy_recovers_the_true_coefficients(poly):
    p, s, m = poly
    powers = np.asarray(m.model.feature_library.powers_, int)
    Xi_true = np.array([[terms.get(tuple(pw), 0.0) for pw in powers] for terms in TRUE_TERMS])
    # noise-free data: least squares on the true support is exact up to rounding, cond(Theta) eps |Xi|
    Theta = monomials(np.hstack([s.x, s.a]), powers)
    tol = 10 * np.linalg.cond(Theta) * EPS * np.abs(Xi_true).max()
    assert np.array_equal(m.coefficients != 0, Xi_true != 0), m.coefficients
    np.testing.assert_allclose(m.coefficients, Xi_true, rtol=0, atol=tol)
    assert m.threshold > 0 and m.n_terms == 5


def test_sindy_plant_step_equals_pysindy_predict(poly):
    p, s, m = poly
    rng = np.random.default_rng(3)
    X, A = rng.uniform(-1, 1, (40, 2)), rng.uniform(-1, 1, (40, 1))
    ref = np.asarray(m.model.predict(X, u=A), float)
    # the same polynomial summed in another order: n_features eps sum_j |xi_j theta_j| per row
    Theta = monomials(np.hstack([X, A]), np.asarray(m.model.feature_library.powers_, int))
    bound = Theta.shape[1] * EPS * (np.abs(Theta) @ np.abs(m.coefficients).T)
    assert np.all(np.abs(m.plant.step(X, A) - ref) <= bound + EPS)
    assert (m.plant.x_bounds == p.x_bounds).all() and (m.plant.a_bounds == p.a_bounds).all()


def test_sindy_lqr_equals_the_true_plants_discrete_lqr(poly):
    p, s, m = poly
    cost = QuadraticCost.create(2, 1, Q=1, R=1, Qf=3, horizon=10)
    ctrl, info = build_sindy_lqr(p, cost, model=m)
    K_true = lqr_gain(p, 1.0, 1.0, kind="discrete")[0]
    # the model's Jacobian at 0 is exact up to the coefficients' error (previous test); the DARE is
    # well conditioned here, so the gain agrees to a few hundred ulps
    np.testing.assert_allclose(info["K"], K_true, rtol=0, atol=1e3 * EPS)
    x = np.array([0.3, -0.2])
    np.testing.assert_allclose(ctrl(x), -K_true @ x, rtol=0, atol=1e3 * EPS)
    assert info["data"] == "150 snapshots" and ctrl.name == "sindy-lqr" and info["learn_s"] >= 0


def test_sindy_nmpc_plans_as_the_true_plants_nmpc(poly):
    p, s, m = poly
    cost = QuadraticCost.create(2, 1, Q=1, R=0.1, Qf=3, horizon=8)
    ctrl, info = build_sindy_nmpc(p, cost, model=m)
    ref = NonlinearMPC(p, cost)
    # both SQP solves stop at step size tol = 1e-8 on models equal to rounding: actions agree to ~tol
    for x in (np.array([0.9, -0.8]), np.array([-0.5, 0.6])):      # the first saturates a_0 = -1
        ctrl.reset(), ref.reset()
        np.testing.assert_allclose(ctrl(x), ref(x), rtol=0, atol=1e-7)
    assert ctrl.failures == 0 and ctrl.name == "sindy-nmpc"


def test_sindy_tuned_reaches_the_true_family_optimum(poly):
    p, s, m = poly
    fam = PolicyFamily.linear(2, bounds=[(-1, 0.5), (-1, 0.5)])
    cost = QuadraticCost.create(2, 1, Q=1, R=1, Qf=1, horizon=6)
    X0 = np.array([[0.8, -0.6], [-0.5, 0.7], [0.3, 0.3]])
    ctrl, info = build_sindy_tuned(p, cost, fam, model=m, x0=X0, budget=300)
    best = best_in_family(p, fam, cost, X0, budget=300)
    # exact model: the same objective up to rounding, so the same optimum up to the optimiser's tolerance
    np.testing.assert_allclose(info["params"], best.params, rtol=0, atol=1e-6)
    res = p.simulate(X0, ctrl, cost.horizon)
    J = float(np.mean(cost.of_trajectory(res.states, res.actions)))
    assert J == pytest.approx(best.cost, rel=1e-10)
    assert info["model_evaluations"] <= 300 and np.array_equal(ctrl(X0[0]), fam(X0[:1], info["params"])[0])


# --------------------------------------------------------------------------------------- pykoop
def test_pykoop_lqr_on_a_linear_plant_equals_dlqr():
    p, A, B = linear_plant()
    s = sample_open_loop(p, 60, seed=1)
    cost = QuadraticCost.create(2, 1, Q=[[2.0, 0.0], [0.0, 1.0]], R=0.5, horizon=10)
    ctrl, info = build_edmdc_lqr(p, cost, snapshots=s, lifting="polynomial", order=1)
    m = info["model"]
    # order 1 lifts nothing (DMDc): noise-free least squares recovers (A, B) to cond * eps
    D = np.hstack([s.x, s.a])
    tol_ab = 10 * np.linalg.cond(D) * EPS
    assert m.alpha == 0.0 and m.n_lifted == 2 and np.array_equal(m.C, np.eye(2))
    np.testing.assert_allclose(m.A, A, rtol=0, atol=tol_ab)
    np.testing.assert_allclose(m.B, B, rtol=0, atol=tol_ab)
    K = np.asarray(control.dlqr(A, B, cost.Q, cost.R)[0])
    # sensitivity of the gain to (A, B), measured by a finite difference in the test itself
    h = 1e-6
    kappa = np.abs(np.asarray(control.dlqr(A + h, B + h, cost.Q, cost.R)[0]) - K).max() / h
    tol_k = 10 * kappa * tol_ab + 100 * EPS * np.abs(K).max()
    np.testing.assert_allclose(info["K"], K, rtol=0, atol=tol_k)
    X = np.array([[0.4, -0.3], [-0.1, 0.8]])
    np.testing.assert_allclose(ctrl(X), -X @ K.T, rtol=0, atol=tol_k)
    assert ctrl.supports_batch and info["data"] == "60 snapshots"


def test_edmdc_mpc_on_a_linear_plant_matches_closed_form_and_linear_mpc():
    p, A, B = linear_plant()
    s = sample_open_loop(p, 60, seed=1)
    cost = QuadraticCost.create(2, 1, Q=1, R=1, Qf=2, horizon=10)
    ctrl, info = build_edmdc_mpc(p, cost, snapshots=s, lifting="polynomial", order=1)
    mpc = ctrl.inner
    # unconstrained solve (small state): the cost is quadratic in U; its minimiser in closed form,
    # with the prediction X(U) built here by rolling the true (A, B) out for unit actions
    x, N = np.array([0.05, -0.04]), 10

    def rollout(U):
        xs, z = [], x
        for k in range(N):
            z = A @ z + B[:, 0] * U[k]
            xs.append(z)
        return np.concatenate(xs)

    X_free = rollout(np.zeros(N))
    G = np.column_stack([rollout(e) - X_free for e in np.eye(N)])
    W = np.kron(np.diag([1.0] * (N - 1) + [2.0]), np.eye(2))       # Q = I for x_1..x_9, Qf = 2 I for x_10
    U = -np.linalg.solve(G.T @ W @ G + np.eye(N), G.T @ W @ X_free)
    assert np.all(np.abs(U) < 0.5)
    # saturated solves against kncontrol's sparse LinearMPC on the true plant (OSQP, polished: exact on
    # its active set); ours stops at residuals 1e-10 with P >= 2 I, so the actions agree to ~1e-10
    ref = LinearMPC(p, cost)
    for x in (np.array([1.0, 1.0]), np.array([0.0, -1.0])):
        ctrl.reset(), ref.reset()
        a, a_ref = ctrl(x), ref(x)
        assert abs(a_ref[0]) == pytest.approx(0.5)                   # the action bound is active
        np.testing.assert_allclose(a, a_ref, rtol=0, atol=1e-9)
    assert mpc.failures == 0 and info["horizon"] == 10


def test_edmdc_rbf_lifting_keeps_the_state_and_predicts_a_linear_plant():
    p, A, B = linear_plant()
    s = sample_open_loop(p, 200, seed=2)
    m = fit_edmdc(p, s, lifting="rbf", n_centers=10, seed=0)
    Z = m.lift(s.x)
    np.testing.assert_array_equal(Z[:, :2], s.x)
    # the true model lies in the span (x coordinates): the least-squares fit recovers it up to
    # cond([Z, a]) eps, and predicts the state to that times the size of the lifted features
    D = np.hstack([Z, s.a])
    tol = 10 * np.linalg.cond(D) * EPS * np.abs(D).max()
    assert m.alpha == 0.0
    rng = np.random.default_rng(0)
    X, U = rng.uniform(-1, 1, (20, 2)), rng.uniform(-0.5, 0.5, (20, 1))
    np.testing.assert_allclose(m.predict(X, U), X @ A.T + U @ B.T, rtol=0, atol=tol)


# ------------------------------------------------------------------------------- direct search
def _scalar_problem():
    x, a = ca.SX.sym("x"), ca.SX.sym("a")
    p = Plant.discrete(x, a, x + a, x_bounds=(-1, 1), a_bounds=(-2, 2), name="integrator")
    fam = PolicyFamily.linear(1, bounds=[(-2.0, 1.0)])
    cost = QuadraticCost.create(1, 1, Q=1, R=1, Qf=1, horizon=5)
    return p, fam, cost


@pytest.mark.parametrize("method", ["tpe", "cma"])
def test_direct_search_finds_the_grid_optimum(method):
    p, fam, cost = _scalar_problem()
    X0 = np.array([[0.8], [-0.5]])
    # closed form: x_t = (1 + v)^t x0 (|v x| <= 2: no clipping), J = mean x0^2 [sum_{t<5} r^t (1 + v^2) + r^5]
    grid = np.linspace(-2.0, 1.0, 61)
    r = (1 + grid) ** 2
    J = np.mean(X0 ** 2) * ((1 + grid ** 2) * sum(r ** t for t in range(5)) + r ** 5)
    v_grid, spacing = grid[np.argmin(J)], grid[1] - grid[0]
    ctrl, info = build_direct_search(p, cost, fam, x0=X0, budget=160, method=method, seed=0)
    assert abs(info["params"][0] - v_grid) <= spacing
    assert info["rollouts"] <= 160 and info["rollouts"] == 2 * info["evaluations"]
    assert info["data"] == f"{info['rollouts']} rollouts of 5 steps"
    assert ctrl.name == f"direct-{method}" and np.isclose(ctrl(np.array([0.5]))[0], 0.5 * info["params"][0])


def test_direct_search_is_reproducible():
    p, fam, cost = _scalar_problem()
    a = PEERS["direct-tpe"](p, cost, fam, x0=[[0.5]], budget=30, seed=4)[1]["params"]
    b = PEERS["direct-tpe"](p, cost, fam, x0=[[0.5]], budget=30, seed=4)[1]["params"]
    assert np.array_equal(a, b)


# ------------------------------------------------------------------------------------ bad input
def test_bad_input_raises_named_errors(poly):
    p, s, m = poly
    cost = QuadraticCost.create(2, 1, horizon=5)
    fam = PolicyFamily.linear(2, bounds=[(-1, 1), (-1, 1)])
    with pytest.raises(PeerInputError, match="snapshots are required"):
        build_sindy_lqr(p, cost)
    with pytest.raises(PeerInputError, match="snapshots are required"):
        build_edmdc_mpc(p, cost, snapshots=None)
    with pytest.raises(PeerInputError, match="budget must be an integer >= 1; got 0"):
        build_direct_search(p, cost, fam, budget=0)
    with pytest.raises(PeerInputError, match="budget must be an integer >= 1; got -5"):
        build_sindy_tuned(p, cost, fam, model=m, budget=-5)
    with pytest.raises(PeerInputError, match="budget must be None"):
        build_sindy_nmpc(p, cost, model=m, budget=100)
    with pytest.raises(PeerInputError, match="family is required"):
        build_direct_search(p, cost, None)
    with pytest.raises(PeerInputError, match="snapshots must be None"):
        build_direct_search(p, cost, fam, s)
    with pytest.raises(PeerInputError, match="method must be one of"):
        build_direct_search(p, cost, fam, method="random")
    with pytest.raises(PeerInputError, match="inside the plant's state box"):
        build_direct_search(p, cost, fam, x0=[[2.0, 0.0]])
    with pytest.raises(PeerInputError, match="lifting must be one of"):
        fit_edmdc(p, s, lifting="fourier")
    with pytest.raises(PeerInputError, match="cost is for 1 states"):
        build_sindy_lqr(p, QuadraticCost.create(1, 1), snapshots=s)
    with pytest.raises(TypeError, match="model must be a SindyModel"):
        build_sindy_lqr(p, cost, model="sindy")
    with pytest.raises(PeerInputError, match="thresholds must be"):
        fit_sindy(p, s, thresholds=[-1.0])
    with pytest.raises(PeerInputError, match="budget .* must cover at least one evaluation"):
        build_direct_search(p, cost, fam, x0=np.zeros((4, 2)), budget=3)
    mpc, _ = build_edmdc_mpc(p, cost, snapshots=s, lifting="polynomial", order=1)
    with pytest.raises(PeerInputError, match=r"x must have shape \(2,\) \(one state per call\); got \(3, 2\)"):
        mpc(np.zeros((3, 2)))


def test_every_peer_has_the_uniform_signature():
    import inspect

    for name, fn in PEERS.items():
        params = list(inspect.signature(fn).parameters.values())
        assert [q.name for q in params[:4]] == ["plant", "cost", "family", "snapshots"], name
        kw = {q.name: q for q in params if q.kind is q.KEYWORD_ONLY}
        assert "seed" in kw and kw["seed"].default == 0 and "budget" in kw, name
