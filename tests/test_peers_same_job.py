"""The same-job peers (issue 24): DeePC (deepctools), GP dynamics + CMA-ES policy search, Bayesian optimisation.

Each against an independent value: DeePC with exact data against kncontrol's linear MPC on the true
model, the GP-tuned gain against the true family optimum, Bayesian optimisation against the closed-form
optimum of a one-parameter quadratic cost.
"""
from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from kncontrol import Plant, PolicyFamily, QuadraticCost, best_in_family, sample_open_loop
from kncontrol.control import LinearMPC
from comparisons.peers import (PEERS, PeerInputError, build_deepc, build_direct_search, build_gp_tuned, fit_gp,
                               sample_trajectories_open_loop)
from comparisons.peers.deepc import mosaic_hankel
from comparisons.peers.gp_policy import gp_rollout_cost
from comparisons.peers.policy_search import closed_loop_cost


def linear_plant():
    A = np.array([[0.95, 0.1], [-0.05, 0.9]])
    B = np.array([[0.0], [0.2]])
    x, a = ca.SX.sym("x", 2), ca.SX.sym("a")
    p = Plant.discrete(x, a, ca.mtimes(ca.DM(A), x) + ca.mtimes(ca.DM(B), a),
                       x_bounds=[(-1, 1), (-1, 1)], a_bounds=(-0.5, 0.5), name="linear")
    return p, A, B


# ------------------------------------------------------------------------------------------ DeePC
def test_deepc_with_exact_data_is_the_mpc_on_the_true_model():
    p, A, B = linear_plant()
    cost = QuadraticCost.create(2, 1, Q=1, R=1, Qf=2, horizon=10)
    tol = 1e-10
    ctrl, info = build_deepc(p, cost, budget=200, regularized=False, tol=tol, seed=0)
    # exact, persistently exciting data (i.i.d. uniform actions): the Hankel matrix has the rank of the
    # behaviour of the delayed-input system, n_actions L + n_states (fundamental lemma), and no more
    assert ctrl.g_dim == 1 * 11 + 2 and ctrl.pe_warnings == []
    assert info["data"] == "200 open-loop transitions (5 trajectories)"
    ref = LinearMPC(p, cost)
    # both solve the same strongly convex QP (Hessian in the actions >= 2 R = 2 I): OSQP polished is exact on
    # its active set, IPOPT stops at KKT error tol; the contracting closed loop does not amplify it over 20
    # steps, so the actions agree to a small multiple of tol
    for x0 in (np.array([1.0, 1.0]), np.array([0.0, -1.0]), np.array([0.05, -0.04])):
        ctrl.reset(), ref.reset()
        r1 = p.simulate(x0, ctrl, 20, batch=False)
        r2 = p.simulate(x0, ref, 20, batch=False)
        np.testing.assert_allclose(r1.actions, r2.actions, rtol=0, atol=10 * tol)
        assert ctrl.stats.failures == 0 and ctrl.stats.steps == 20
    assert np.abs(r1.actions).max() < 0.5          # last orbit: unsaturated; the first: saturated
    ctrl.reset()
    assert ctrl(np.array([1.0, 1.0]))[0] == pytest.approx(-0.5, abs=10 * tol)


def test_deepc_trajectories_and_hankel_columns():
    p, A, B = linear_plant()
    trajs = sample_trajectories_open_loop(p, 70, trajectory_length=30, seed=3)
    assert [a.shape[0] for _, a in trajs] == [30, 30, 10]           # the budget, cut to 70 transitions
    for X, U in trajs:                                                # each a true open-loop trajectory
        np.testing.assert_allclose(X[1:], X[:-1] @ A.T + U @ B.T, rtol=0, atol=1e-15)
    H = mosaic_hankel(trajs, 5)
    assert H.shape == ((1 + 2) * 5, (30 - 4) * 2 + (10 - 4))
    X, U = trajs[0]
    # column 0: actions a_0..a_4 (the one before each y), then states x_1..x_5
    np.testing.assert_array_equal(H[:5, 0], U[:5, 0])
    np.testing.assert_array_equal(H[5:, 0], X[1:6].ravel())


def test_deepc_bad_input_and_too_little_data():
    p, A, B = linear_plant()
    cost = QuadraticCost.create(2, 1, horizon=10)
    s = sample_open_loop(p, 20, seed=0)
    with pytest.raises(PeerInputError, match="snapshots must be None"):
        build_deepc(p, cost, None, s)
    with pytest.raises(PeerInputError, match="excitation must be in"):
        build_deepc(p, cost, excitation=2.0)
    with pytest.raises(PeerInputError, match="x0_box must be a box inside"):
        build_deepc(p, cost, x0_box=[(-2, 2), (-1, 1)])
    # 40 transitions: 2 x 10 columns of depth 11, fewer than the 33 rows
    with pytest.raises(PeerInputError, match="give 20 Hankel columns of depth 11, fewer than its 33 rows"):
        build_deepc(p, cost, budget=40, trajectory_length=20)
    ctrl, _ = build_deepc(p, cost, budget=200)
    with pytest.raises(PeerInputError, match=r"x must have shape \(2,\)"):
        ctrl(np.zeros((3, 2)))


# ----------------------------------------------------------------------------------- GP + CMA-ES
def test_gp_policy_search_reaches_the_true_family_optimum():
    x, a = ca.SX.sym("x"), ca.SX.sym("a")
    p = Plant.discrete(x, a, 0.9 * x + 0.5 * a, x_bounds=(-1, 1), a_bounds=(-1, 1), name="scalar")
    s = sample_open_loop(p, 40, seed=0)
    fam = PolicyFamily.linear(1, bounds=[(-1.5, 0.5)])
    cost = QuadraticCost.create(1, 1, Q=1, R=1, Qf=1, horizon=8)
    X0 = np.array([[0.8], [-0.5]])
    model = fit_gp(p, s, seed=0)
    # the GP recovers the dynamics on the box: one-step error against the true map on a grid
    G = np.linspace(-1, 1, 21)
    XX, AA = np.meshgrid(G, G)
    err = np.abs(model.predict(XX.reshape(-1, 1), AA.reshape(-1, 1))[:, 0]
                 - (0.9 * XX + 0.5 * AA).ravel()).max()
    assert err < 1e-3
    ctrl, info = build_gp_tuned(p, cost, fam, model=model, x0=X0, budget=300, seed=0)
    best = best_in_family(p, fam, cost, X0, budget=300)
    v = info["params"]
    grid = np.linspace(-1.5, 0.5, 401)
    J_gp = np.array([gp_rollout_cost(model, fam, cost, [g], X0, p.a_bounds) for g in grid])
    J = np.array([closed_loop_cost(p, fam, cost, [g], X0) for g in grid])
    sup = np.abs(J_gp - J).max()
    # CMA-ES found the model's optimum (to the grid's resolution) ...
    assert info["model_cost"] <= J_gp.min() + 1e-12
    # ... so J(v) - J* <= |J - J_gp|(v) + [J_gp(v) - J_gp(v*)] + |J_gp - J|(v*) <= 2 sup |J_gp - J| (+ the
    # grid's sup missing the true one, bounded by the grid spacing times the slope of J - J_gp)
    slope = np.abs(np.diff(J_gp - J)).max()
    regret = closed_loop_cost(p, fam, cost, v, X0) - best.cost
    assert -1e-12 <= regret <= 2 * (sup + slope)
    # quadratic growth about the optimum, J'' measured by a central difference: |v - v*| <= sqrt(2 regret / J'')
    h = 1e-3
    curv = (closed_loop_cost(p, fam, cost, best.params + h, X0) - 2 * best.cost
            + closed_loop_cost(p, fam, cost, best.params - h, X0)) / h ** 2
    assert abs(v[0] - best.params[0]) <= np.sqrt(2 * 2 * (sup + slope) / curv) + 1e-6
    assert sup < 1e-3 * best.cost                 # and the model's cost is that close to the plant's
    assert info["data"] == "40 snapshots" and ctrl.name == "gp-tuned"
    assert np.isclose(ctrl(np.array([0.5]))[0], 0.5 * v[0])


def test_gp_bad_input():
    x, a = ca.SX.sym("x"), ca.SX.sym("a")
    p = Plant.discrete(x, a, 0.9 * x + 0.5 * a, x_bounds=(-1, 1), a_bounds=(-1, 1), name="scalar")
    fam = PolicyFamily.linear(1, bounds=[(-1.5, 0.5)])
    cost = QuadraticCost.create(1, 1, horizon=5)
    with pytest.raises(PeerInputError, match="snapshots are required"):
        build_gp_tuned(p, cost, fam)
    with pytest.raises(TypeError, match="model must be a GPModel"):
        build_gp_tuned(p, cost, fam, model="gp")
    with pytest.raises(PeerInputError, match="family is required"):
        build_gp_tuned(p, cost, None, sample_open_loop(p, 10, seed=0))


# ------------------------------------------------------------------------- Bayesian optimisation
def test_bayesian_optimisation_reaches_the_closed_form_optimum():
    x, a = ca.SX.sym("x"), ca.SX.sym("a")
    p = Plant.discrete(x, a, x + a, x_bounds=(-1, 1), a_bounds=(-2, 2), name="integrator")
    fam = PolicyFamily.linear(1, bounds=[(-2.0, 1.0)])
    cost = QuadraticCost.create(1, 1, Q=1, R=1, Qf=1, horizon=5)
    X0 = np.array([[0.8], [-0.5]])

    # closed form: x_t = (1 + v)^t x0 (no clipping), J = mean x0^2 [(1 + v^2) sum_{t<5} r^t + r^5], r = (1 + v)^2
    def J(v):
        r = (1 + v) ** 2
        return float(np.mean(X0 ** 2) * ((1 + v ** 2) * sum(r ** t for t in range(5)) + r ** 5))

    opt = minimize_scalar(J, bounds=(-2.0, 1.0), method="bounded", options={"xatol": 1e-10})
    ctrl, info = build_direct_search(p, cost, fam, x0=X0, budget=32, method="bo", seed=0)
    # the stated tolerance: 16 evaluations of expected improvement come within 0.01% of the optimum
    assert info["evaluations"] == 16 and info["rollouts"] == 32
    assert J(info["params"][0]) == pytest.approx(info["search_cost"], rel=1e-12)
    assert 0 <= info["search_cost"] / opt.fun - 1 <= 1e-4
    curv = (J(opt.x + 1e-4) - 2 * opt.fun + J(opt.x - 1e-4)) / 1e-8
    assert abs(info["params"][0] - opt.x) <= np.sqrt(2 * 1e-4 * opt.fun / curv) * 1.01
    assert ctrl.name == "direct-bo" and len(info["history"]) == 16
    again = PEERS["direct-bo"](p, cost, fam, x0=X0, budget=32, seed=0)[1]["params"]
    assert np.array_equal(again, info["params"])             # seeded


def test_sample_efficiency_curve_and_first_hit():
    from comparisons.studies.sample_efficiency import curve, first_within

    reg = curve([2.0, np.inf, 1.5, 1.009, 1.2, 1.0], 1.0)       # best so far / J* - 1, a diverged one in it
    np.testing.assert_allclose(reg, [1.0, 1.0, 0.5, 0.009, 0.009, 0.0], rtol=0, atol=1e-15)
    assert first_within(reg) == 4 and first_within(reg, 0.0) == 6 and first_within(reg[:3]) is None
