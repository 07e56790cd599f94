"""The Koopman–Nemytskii estimator against independent references."""
import casadi as ca
import numpy as np
import pytest

from kncontrol import KoopmanNemytskii, NotFittedError, Plant, PolicyFamily, QuadraticCost, sample_snapshots
from kncontrol.learning.diagnostics import true_costs
from kncontrol.kernels import LinearRadialKernel, RadialKernel
from models import cstr, tank


@pytest.fixture(scope="module")
def conditioned_model():
    """A fixed-scale model with condition number ~1e5, for implementation cross-checks:
    two exact implementations agree only to about cond * eps."""
    p, f = cstr.plant(), cstr.policy_family(2)
    data = sample_snapshots(p, f, 300, method="sobol", seed=0)
    m = fixed_model(data, f, beta=1e-5)
    assert m.fit_info_.condition_number < 1e7
    return m


@pytest.fixture(scope="module")
def cstr_model():
    p, f = cstr.plant(), cstr.policy_family(2)
    data = sample_snapshots(p, f, 400, method="sobol", seed=0)
    return p, f, data, KoopmanNemytskii().fit(data, family=f)


def fixed_model(data, f, beta=1e-6, sx=0.6, sv=2.0, **kw):
    return KoopmanNemytskii(state_kernel=LinearRadialKernel(k=2, scale=sx), policy_kernel=RadialKernel(k=2, scale=sv),
                            scales="fixed", regularization=beta, **kw).fit(data, family=f)


def test_interpolates_training_successors_when_regularisation_vanishes():
    p, f = tank.plant(), tank.policy_family()
    data = sample_snapshots(p, f, 150, seed=2)
    m = KoopmanNemytskii(state_kernel=LinearRadialKernel(k=1, scale=1.0), policy_kernel=RadialKernel(k=1, scale=0.5),
                         scales="fixed", regularization=1e-14).fit(data)
    np.testing.assert_allclose(m.predict(data.x, data.v), data.y, atol=1e-7)
    assert m.fit_info_.regularization == 1e-14


def test_prediction_at_origin_is_exactly_zero(cstr_model):
    _, _, _, m = cstr_model
    out = m.predict(np.zeros((3, 2)), [[-0.5, 0.1], [0.0, 0.0], [1.0, -1.0]])
    assert np.all(out == 0.0)
    roll = m.rollout(np.zeros(2), [-0.5, 0.1], 10)
    assert np.all(roll == 0.0)


def test_linear_plant_linear_policy_rollout_matches_truth():
    # x+ = A x + B a, a = v.x: the closed loop is linear in x for each v and the
    # linear-radial RKHS contains every linear function, so the learned operator
    # reproduces the closed-loop trajectory up to the fit accuracy.
    x, a = ca.SX.sym("x", 2), ca.SX.sym("a")
    A = np.array([[0.9, 0.2], [0.0, 0.7]]); B = np.array([[0.0], [0.5]])
    p = Plant.discrete(x, a, ca.DM(A) @ x + ca.DM(B) @ a, [(-1, 1)] * 2, (-2, 2), name="linear")
    f = PolicyFamily.linear(2, [(-0.6, 0.0), (-0.6, 0.0)])
    data = sample_snapshots(p, f, 600, method="sobol", seed=1)
    m = KoopmanNemytskii().fit(data, family=f)
    X0 = np.array([[0.8, -0.5], [-0.3, 0.9], [0.5, 0.5]])
    V = np.array([[-0.3, -0.2], [-0.1, -0.5], [-0.5, -0.05]])
    pred = m.rollout(X0, V, 20)
    for i in range(3):
        xt, Acl = X0[i].copy(), A + B @ V[i][None, :]
        for t in range(21):
            assert np.linalg.norm(pred[i, t] - xt) <= 1e-3 * np.linalg.norm(X0[i])
            xt = Acl @ xt


def test_one_step_matches_sklearn_kernel_ridge_on_the_same_gram(conditioned_model):
    from sklearn.kernel_ridge import KernelRidge

    m = conditioned_model
    X, V, Y = m.X_, m.W_, m.Y_
    G = m.state_kernel_.gram(X) * m.policy_kernel_.gram(V)
    kr = KernelRidge(alpha=m.n_samples_ * m.regularization_, kernel="precomputed").fit(G, Y)
    rng = np.random.default_rng(5)
    Xq, Vq = rng.uniform(-0.25, 0.25, (40, 2)), rng.uniform(-1, 1, (40, 2))
    Gq = m.state_kernel_.gram(Xq, X) * m.policy_kernel_.gram(Vq, V)
    np.testing.assert_allclose(m.predict(Xq, Vq), kr.predict(Gq), atol=1e-10, rtol=0)


def test_rollout_is_the_operator_recursion_not_relifting(conditioned_model):
    m = conditioned_model
    x0, v = np.array([[0.2, -0.15]]), np.array([-0.6, 0.3])
    # literal recursion on the coefficients
    alpha = m.Theta_ @ (m.policy_kernel_.gram(v[None], m.W_)[0][:, None] * m.state_kernel_.gram(m.X_, x0))
    kv = m.policy_kernel_.gram(v[None], m.W_)[0][:, None]
    lit = []
    for _ in range(8):
        lit.append(m.Y_.T @ alpha)
        alpha = m.Theta_ @ (kv * (m.GXY_ @ alpha))
    roll = m.rollout(x0, v, 8)[0, 1:]
    np.testing.assert_allclose(roll, np.hstack(lit).T, rtol=1e-8, atol=1e-12)
    relift = m.rollout_relift(x0, v, 8)[0, 1:]
    np.testing.assert_allclose(relift[0], roll[0], rtol=1e-12)  # identical after one step
    # relift is the one-step map applied again to its own prediction (not the operator recursion)
    np.testing.assert_allclose(relift[1], m.predict(m.predict(x0, v), v)[0], rtol=1e-12)


def test_reduced_recursion_agrees_with_dense_recursion(monkeypatch):
    monkeypatch.setattr(KoopmanNemytskii, "_union_chunk", 7)   # several chunks, uneven last one
    p, f = cstr.plant(), cstr.policy_family(2)
    data = sample_snapshots(p, f, 300, seed=3)
    m = fixed_model(data, f)
    cost = QuadraticCost.create(2, 1, Q=1, R=1, Qf=3, horizon=15)
    rng = np.random.default_rng(0)
    V, X0 = rng.uniform(-1, 1, (24, 2)), rng.uniform(-0.25, 0.25, (9, 2))
    for reading in ("observable", "plugin"):
        J_red = m.evaluate(cost, V, X0, action_cost=reading, formulation="lifted")
        J_dense = m.evaluate(cost, V, X0, action_cost=reading, method="reference")
        np.testing.assert_allclose(J_red, J_dense, rtol=1e-10, atol=0)
    # a linear law: the two action readings coincide
    np.testing.assert_allclose(m.evaluate(cost, V, X0, formulation="lifted"),
                               m.evaluate(cost, V, X0, action_cost="plugin", formulation="lifted"), rtol=1e-10)


def test_nonlinear_family_readings_differ_and_both_match_dense():
    p, f = cstr.plant(), cstr.policy_family(3)
    f_sat = PolicyFamily.linear(2, [(-1, 1), (-1, 1)], saturation=(-0.05, 0.05))
    data = sample_snapshots(p, f_sat, 300, seed=3)
    m = fixed_model(data, f_sat)
    cost = QuadraticCost.create(2, 1, Q=1, R=1, Qf=3, horizon=10)
    V, X0 = np.array([[-0.9, 0.5], [-0.4, -0.2]]), np.array([[0.25, 0.2], [-0.2, 0.1]])
    Jo = m.evaluate(cost, V, X0, formulation="lifted")
    Jp = m.evaluate(cost, V, X0, action_cost="plugin", formulation="lifted")
    np.testing.assert_allclose(Jo, m.evaluate(cost, V, X0, method="reference"), rtol=1e-10)
    np.testing.assert_allclose(Jp, m.evaluate(cost, V, X0, method="reference", action_cost="plugin"), rtol=1e-10)
    assert np.max(np.abs(Jo - Jp)) > 1e-8


def test_predicted_cost_close_to_true_cost(cstr_model):
    p, f, _, m = cstr_model
    cost = QuadraticCost.create(2, 1, Q=1, R=1, Qf=3, horizon=25)
    rng = np.random.default_rng(1)
    V = rng.uniform([-0.75, -0.75], [0.0, 0.75], (12, 2))
    X0 = rng.uniform(-0.25, 0.25, (20, 2))
    pred, true = m.evaluate(cost, V, X0).mean(1), true_costs(p, f, cost, V, X0).mean(1)
    np.testing.assert_allclose(pred, true, rtol=5e-3)


def test_rank_option_approximates_the_full_evaluation():
    p, f = cstr.plant(), cstr.policy_family(2)
    data = sample_snapshots(p, f, 400, seed=4)
    full = KoopmanNemytskii().fit(data, family=f)
    low = KoopmanNemytskii(rank=40, scales="fixed", state_kernel=full.state_kernel_,
                           policy_kernel=full.policy_kernel_, regularization=full.regularization_).fit(data, family=f)
    cost = QuadraticCost.create(2, 1, Q=1, R=1, Qf=3, horizon=25)
    rng = np.random.default_rng(2)
    V, X0 = rng.uniform(-1, 1, (30, 2)), rng.uniform(-0.25, 0.25, (10, 2))
    J_full = full.evaluate(cost, V, X0, formulation="lifted")
    np.testing.assert_allclose(low.evaluate(cost, V, X0, formulation="lifted").mean(1), J_full.mean(1), rtol=1e-2)
    # at full rank the factorisation reproduces G_XY, so the rank-r recursion is the exact one up to
    # rounding amplified by Theta's conditioning over the horizon
    exact = KoopmanNemytskii(rank=2 * full.n_samples_, scales="fixed", state_kernel=full.state_kernel_,
                             policy_kernel=full.policy_kernel_, regularization=full.regularization_).fit(data, family=f)
    assert exact.rank_residual_ < 1e-12
    rtol = cost.horizon * full.fit_info_.condition_number * np.finfo(float).eps
    np.testing.assert_allclose(exact.evaluate(cost, V, X0, formulation="lifted"), J_full, rtol=rtol)


def test_predict_observable_callable_and_casadi(cstr_model):
    _, _, _, m = cstr_model
    x0, v = np.array([[0.1, 0.2], [-0.2, 0.05]]), np.array([[-0.5, 0.2], [0.3, -0.1]])
    g = lambda X: X[:, 0] * X[:, 1]  # noqa: E731
    xs = ca.SX.sym("x", 2)
    gc = ca.Function("g", [xs], [xs[0] * xs[1]])
    one = m.predict_observable(g, x0, v)
    np.testing.assert_allclose(one, m.predict_observable(gc, x0, v), rtol=1e-14)
    np.testing.assert_allclose(one[:, 0], m.coefficients(x0, v) @ (m.Y_[:, 0] * m.Y_[:, 1]), rtol=1e-12)
    # the identity observable reproduces the state rollout
    # (the same operations as rollout's readout C = Y^T Theta, so equal bit for bit on any BLAS)
    ident = m.predict_observable(lambda X: X, x0, v, steps=5)
    np.testing.assert_array_equal(ident, m.rollout(x0, v, 5))


def test_auto_scales_beat_the_sparsity_rule_on_held_out_data():
    p, f = tank.plant(), tank.policy_family()
    data, test = sample_snapshots(p, f, 400, seed=0), sample_snapshots(p, f, 400, seed=1)
    auto = KoopmanNemytskii().fit(data)
    rule = KoopmanNemytskii(scales="sparsity").fit(data)
    rmse = lambda m: np.sqrt(np.mean((m.predict(test.x, test.v) - test.y) ** 2))  # noqa: E731
    assert rmse(auto) < rmse(rule)
    info = auto.fit_info_
    # the chosen scales and ridge are the leave-one-out argmin of the recorded search
    best = min(info.selection, key=lambda r: r["loo_rmse"])
    assert info.loo_rmse == best["loo_rmse"] and info.regularization == best["regularization"]
    assert info.state_scale == best["state_scale"] and info.input_scale == best["input_scale"]
    d = np.mean(np.diag(auto.state_kernel_.gram(auto.X_) * auto.policy_kernel_.gram(auto.W_)))
    m_sel = min(auto.selection_subsample, auto.n_samples_)
    assert {round(r["regularization"] * m_sel / d, 12) for r in info.selection} == set(auto.regularization_grid)
    G = auto.state_kernel_.gram(auto.X_) * auto.policy_kernel_.gram(auto.W_)
    assert info.gram_sparsity == np.mean(G == 0.0)


def test_bad_input():
    p, f = cstr.plant(), cstr.policy_family(2)
    data = sample_snapshots(p, f, 60, seed=0)
    with pytest.raises(NotFittedError, match="not fitted"):
        KoopmanNemytskii().predict([[0.1, 0.1]], [[0.0, 0.0]])
    m = fixed_model(data, f)
    with pytest.raises(ValueError, match="expected 2 instead of 3"):
        m.predict(np.zeros((2, 3)), [[0.0, 0.0]])
    with pytest.raises(ValueError, match="1 or 4 rows"):
        m.predict(np.zeros((4, 2)), np.zeros((3, 2)))
    bad = sample_snapshots(p, f, 60, seed=0)
    bad.y[3, 1] = np.nan
    with pytest.raises(ValueError, match="snapshots.y must be finite"):
        KoopmanNemytskii().fit(bad)
    with pytest.raises(ValueError, match="so small that the Gram matrix has no nonzero off-diagonal"):
        fixed_model(data, f, sx=1e-9, sv=1e-9)
    with pytest.raises(ValueError, match="scales must be one of"):
        KoopmanNemytskii(scales="magic").fit(data)
    with pytest.raises(ValueError, match="rank must be None or a positive integer"):
        KoopmanNemytskii(rank=0).fit(data)
    with pytest.raises(TypeError, match="unexpected keyword"):
        KoopmanNemytskii(sigma=1.0)
    with pytest.raises(TypeError, match="unexpected keyword"):
        KoopmanNemytskii().fit(data, familly=f)
    cost = QuadraticCost.create(2, 1, horizon=5)
    with pytest.raises(ValueError, match="outside the box"):
        m.evaluate(cost, [[2.0, 0.0]], [[0.1, 0.1]])
    with pytest.raises(ValueError, match="the cost is for 1 states"):
        m.evaluate(QuadraticCost.create(1, 1, horizon=5), [[0.0, 0.0]], [[0.1, 0.1]])
    # snapshots that do not know their family (built by hand): evaluate must be told
    import dataclasses

    unf = KoopmanNemytskii(scales="fixed", state_kernel=LinearRadialKernel(scale=0.5),
                           policy_kernel=RadialKernel(scale=1.0), regularization=1e-6).fit(
        dataclasses.replace(data, family=None))
    with pytest.raises(ValueError, match="needs the policy family"):
        unf.evaluate(cost, [[0.0, 0.0]], [[0.1, 0.1]])
