"""The input–state (open-loop) Koopman operator against exact references."""
import casadi as ca
import numpy as np
import pytest

from kncontrol import (InputStateKoopman, NotFittedError, Plant, QuadraticCost, Snapshots, sample_open_loop,
                       sample_snapshots)
from kncontrol.learning.input_state import kernel_derivatives
from kncontrol.kernels import LinearRadialKernel, ProductKernel, RadialKernel
from models import cstr
from tolerances import dot_condition, reassociation_rtol

A_LIN = np.array([[0.9, 0.2], [-0.1, 0.8]])
N_LIN = np.array([[0.0, 0.1], [0.1, -0.1]])


@pytest.fixture(scope="module")
def cstr_data():
    return sample_open_loop(cstr.plant(), 300, method="sobol", seed=0)


@pytest.fixture(scope="module")
def model(cstr_data):
    """Fixed scales and a moderate ridge: condition number ~4e3, so that two exact
    implementations agree to ~cond * eps."""
    m = InputStateKoopman(state_kernel=LinearRadialKernel(k=2, scale=0.6), action_kernel=RadialKernel(k=2, scale=2.0),
                          scales="fixed", regularization=1e-6).fit(cstr_data)
    assert m.fit_info_.condition_number < 1e5
    return m


def state_linear_plant():
    """x+ = (A + a N) x: linear in the state for every action (an input-bilinear plant)."""
    x, a = ca.SX.sym("x", 2), ca.SX.sym("a")
    return Plant.discrete(x, a, ca.mtimes(ca.DM(A_LIN) + a * ca.DM(N_LIN), x), [(-1, 1)] * 2, (-1, 1),
                          name="state-linear")


def true_rollout(plant, X0, U):
    out = np.empty((X0.shape[0], U.shape[1] + 1, X0.shape[1]))
    out[:, 0] = X0
    for t in range(U.shape[1]):
        out[:, t + 1] = plant.step(out[:, t], U[:, t])
    return out


# ------------------------------------------------------------------ exactness
def test_state_linear_plant_lifted_rollout_matches_truth():
    # x+ = (A + a N) x. Every component of the successor is x . w(a) with w affine
    # in a, a function of the linear-radial x radial product RKHS (x . x') phi(x - x') psi(a - a'),
    # and so are the successor features kappa(x_j, x+) as functions of (x, a), which the
    # operator recursion propagates. The lifted rollout is then exact up to the kernel
    # interpolation error of these smooth functions, which decays with the fill distance:
    # measured 6e-3, 1.1e-3, 4e-4 for m = 100, 200, 400 over 10 steps from |x0| <= 0.8.
    # (A plant x+ = A x + B a with B a != 0 is *not* in this RKHS: every function of it
    # vanishes at x = 0; see the next test.)
    p = state_linear_plant()
    rng = np.random.default_rng(1)
    X0, U = rng.uniform(-0.8, 0.8, (5, 2)), rng.uniform(-0.6, 0.6, (5, 10, 1))
    truth = true_rollout(p, X0, U)
    errs = []
    for n in (100, 400):
        m = InputStateKoopman(state_kernel=LinearRadialKernel(k=2, scale=3.0),
                              action_kernel=RadialKernel(k=2, scale=3.0), scales="fixed",
                              regularization=1e-10).fit(sample_open_loop(p, n, "sobol", seed=0))
        errs.append(np.abs(m.rollout(X0, U) - truth).max())
    assert errs[1] < 1.5e-3
    assert errs[1] < errs[0] / 4                  # the error is the interpolation error: it shrinks with m


def test_linear_radial_surrogate_cannot_actuate_at_the_origin():
    x, a = ca.SX.sym("x", 2), ca.SX.sym("a")
    p = Plant.discrete(x, a, ca.mtimes(ca.DM(A_LIN), x) + ca.DM([[0.0], [0.5]]) * a, [(-1, 1)] * 2, (-1, 1))
    m = InputStateKoopman(scales="sparsity", regularization=1e-8).fit(sample_open_loop(p, 200, "sobol", seed=0))
    assert np.all(m.predict(np.zeros((3, 2)), [[-0.5], [0.2], [0.9]]) == 0.0)   # kappa(0, .) = 0
    assert p.step([0.0, 0.0], [0.9])[1] == pytest.approx(0.45)


def test_rollout_is_the_literal_operator_recursion(model):
    m = model
    rng = np.random.default_rng(2)
    x0, U = np.array([0.2, -0.15]), rng.uniform(-0.8, 0.8, (9, 1))
    alpha = m.Theta_ @ (m.action_kernel_.gram(m.W_, U[:1]) * m.state_kernel_.gram(m.X_, x0[None]))
    lit = [m.Y_.T @ alpha]
    for t in range(1, 9):
        alpha = m.Theta_ @ (m.action_kernel_.gram(m.W_, U[t:t + 1]) * (m.GXY_ @ alpha))
        lit.append(m.Y_.T @ alpha)
    roll = m.rollout(x0, U)
    assert roll.shape == (1, 10, 2)
    np.testing.assert_array_equal(roll[0, 0], x0)
    np.testing.assert_allclose(roll[0, 1:], np.hstack(lit).T, rtol=1e-9, atol=1e-12)


def test_rollout_shapes_and_broadcasting(model):
    rng = np.random.default_rng(3)
    X0, U = rng.uniform(-0.25, 0.25, (4, 2)), rng.uniform(-1, 1, (4, 6, 1))
    full = model.rollout(X0, U)
    assert full.shape == (4, 7, 2)
    # one column against a batch of four: the same sums, ordered by another BLAS kernel (GEMV against
    # GEMM), so they agree to the fixture's cond * eps per step (see the fixture), not bit for bit
    rtol = 6 * model.fit_info_.condition_number * np.finfo(float).eps
    for i in range(4):
        np.testing.assert_allclose(model.rollout(X0[i], U[i]), full[i:i + 1], rtol=rtol, atol=1e-15)
    np.testing.assert_allclose(model.rollout(X0, U[0]), model.rollout(X0, np.repeat(U[:1], 4, 0)), rtol=1e-12)
    np.testing.assert_allclose(model.rollout(X0[0], U)[:, 1], model.predict(np.repeat(X0[:1], 4, 0), U[:, 0]),
                               rtol=1e-10, atol=1e-14)
    assert model.rollout_relift(X0, U).shape == (4, 7, 2)
    np.testing.assert_array_equal(model.rollout(X0[0], U[0, :, 0], steps=6), model.rollout(X0[0], U[0]))  # (steps,)


def test_lifted_and_relifting_predictors_differ_on_the_cstr(model):
    rng = np.random.default_rng(4)
    x0, U = np.array([0.2, -0.1]), rng.uniform(-0.5, 0.5, (15, 1))
    lifted, relift = model.rollout(x0, U), model.rollout_relift(x0, U)
    np.testing.assert_allclose(lifted[0, 1], relift[0, 1], rtol=1e-12)   # one step: the same map
    assert np.abs(lifted - relift).max() > 1e-3                          # then different predictors


def test_lifted_and_relifting_predictors_agree_when_dynamics_lie_in_the_span():
    p = state_linear_plant()
    m = InputStateKoopman(state_kernel=LinearRadialKernel(k=2, scale=3.0), action_kernel=RadialKernel(k=2, scale=3.0),
                          scales="fixed", regularization=1e-10).fit(sample_open_loop(p, 400, "sobol", seed=0))
    rng = np.random.default_rng(1)
    X0, U = rng.uniform(-0.8, 0.8, (5, 2)), rng.uniform(-0.6, 0.6, (5, 10, 1))
    # both are exact up to the interpolation error (< 1.5e-3, previous test), and they
    # agree more closely still; on the CSTR they differ by 1e-2 (previous test)
    assert np.abs(m.rollout(X0, U) - m.rollout_relift(X0, U)).max() < 3e-4


def test_predictors_coincide_exactly_along_an_interpolated_training_trajectory():
    # If (x_t, a_t) is a training pair and the estimator interpolates, alpha = Theta G e_j = e_j,
    # so x_hat = y_j and b = G_XY e_j = k_X(y_j) = k_X(x_hat): the lifted state *is* the
    # lifted prediction, and the two predictors (and the data) coincide.
    p = cstr.plant()
    rng = np.random.default_rng(0)
    T = 12
    U = rng.uniform(-0.5, 0.5, (T, 1))
    traj = true_rollout(p, np.array([[0.1, -0.1]]), U[None])[0]
    extra = sample_open_loop(p, 60, "sobol", seed=1)
    data = Snapshots(np.vstack([traj[:-1], extra.x]), None, np.vstack([U, extra.a]), np.vstack([traj[1:], extra.y]),
                     "open-loop")
    m = InputStateKoopman(state_kernel=LinearRadialKernel(k=2, scale=0.05), action_kernel=RadialKernel(k=2, scale=0.3),
                          scales="fixed", regularization=1e-15).fit(data)
    lifted, relift = m.rollout(traj[0], U), m.rollout_relift(traj[0], U)
    np.testing.assert_allclose(lifted[0], traj, atol=1e-9)
    np.testing.assert_allclose(relift[0], traj, atol=1e-9)


# ---------------------------------------------------------------- CasADi export
def test_casadi_exports_match_numpy(model):
    F = model.to_casadi()
    lift, step = model.to_casadi_lifted()
    rng = np.random.default_rng(5)
    x0, U = rng.uniform(-0.25, 0.25, 2), rng.uniform(-1, 1, (5, 1))
    np.testing.assert_allclose(np.asarray(F(x0, U[0])).ravel(), model.predict(x0, U[0]), rtol=1e-11, atol=1e-14)
    b, xs = lift(x0), []
    for u in U:
        b, x = step(b, u)
        xs.append(np.asarray(x).ravel())
    np.testing.assert_allclose(np.array(xs), model.rollout(x0, U)[0, 1:], rtol=1e-9, atol=1e-12)
    # derivatives of the export are finite at a centre (x, a) = a training pair
    xs_, as_ = ca.MX.sym("x", 2), ca.MX.sym("a")
    J = ca.Function("J", [xs_, as_], [ca.jacobian(F(xs_, as_), ca.vertcat(xs_, as_))])
    assert np.all(np.isfinite(np.asarray(J(model.X_[3], model.W_[3]))))


def test_kernel_derivatives_against_finite_differences():
    rng = np.random.default_rng(6)
    h = 1e-5
    for kern in (RadialKernel(dim=1, k=2, scale=0.9), RadialKernel(dim=2, k=2, scale=[0.7, 1.3]),
                 RadialKernel(dim=2, k=3, scale=1.1), LinearRadialKernel(dim=2, k=2, scale=0.8)):
        d = kern.dim
        C, A = rng.uniform(-1, 1, (9, d)), rng.uniform(-1, 1, (4, d))
        A[0] = C[0]                                              # the centre itself
        K, dK = kernel_derivatives(kern, C, A)
        np.testing.assert_allclose(K, kern.gram(C, A), rtol=1e-13, atol=1e-15)
        fd = np.stack([(kern.gram(C, A + h * e) - kern.gram(C, A - h * e)) / (2 * h) for e in np.eye(d)], -1)
        np.testing.assert_allclose(dK, fd, atol=1e-8)
        if isinstance(kern, RadialKernel):
            _, _, d2K = kernel_derivatives(kern, C, A, order=2)
            fd2 = np.stack([(kernel_derivatives(kern, C, A + h * e)[1] - kernel_derivatives(kern, C, A - h * e)[1])
                            / (2 * h) for e in np.eye(d)], -1)
            np.testing.assert_allclose(d2K, fd2, atol=1e-6)


# ------------------------------------------------------------ policy evaluation
@pytest.mark.parametrize("n_params", [2, 3])
def test_evaluate_agrees_with_the_literal_per_policy_loop(model, n_params, monkeypatch):
    fam = cstr.policy_family(n_params)
    rng = np.random.default_rng(7)
    V = rng.uniform(-1, 1, (5, n_params))
    X0 = rng.uniform(-0.25, 0.25, (4, 2))
    cost = QuadraticCost.create(2, 1, Q=1.0, R=0.5, Qf=3.0, horizon=8, discount=0.95)
    for reading in ("plugin", "observable"):
        J = model.evaluate(cost, V, X0, family=fam, action_cost=reading, batch_size=2)  # chunks 2, 2, 1
        J_loop = model.evaluate(cost, V, X0, family=fam, action_cost=reading, method="reference")
        np.testing.assert_allclose(J, J_loop, rtol=1e-9, atol=0)
    # the plug-in reading is the cost of the composed rollout a_t = u(x_hat_t | v)
    v, x0 = V[0], X0[1]
    xs, acts, x = [x0], [], x0
    alpha = None
    for t in range(cost.horizon):
        a = fam(x[None], v)[0]
        acts.append(a)
        ka = model.action_kernel_.gram(model.W_, a[None])
        b = model.state_kernel_.gram(model.X_, x0[None]) if alpha is None else model.GXY_ @ alpha
        alpha = model.Theta_ @ (ka * b)
        x = (model.Y_.T @ alpha)[:, 0]
        xs.append(x)
    ref = cost.of_trajectory(np.array(xs), np.array(acts))
    assert model.evaluate(cost, v, x0, family=fam)[0, 0] == pytest.approx(ref, rel=1e-9)


def test_evaluate_readings_coincide_only_for_laws_linear_in_the_state(model):
    rng = np.random.default_rng(8)
    X0 = rng.uniform(-0.25, 0.25, (3, 2))
    cost = QuadraticCost.create(2, 1, Q=1.0, R=1.0, Qf=3.0, horizon=6)
    f2, f3 = cstr.policy_family(2), cstr.policy_family(3)
    V2, V3 = rng.uniform(-1, 1, (3, 2)), rng.uniform(-1, 1, (3, 3))
    d2 = model.evaluate(cost, V2, X0, family=f2) - model.evaluate(cost, V2, X0, family=f2, action_cost="observable")
    d3 = model.evaluate(cost, V3, X0, family=f3) - model.evaluate(cost, V3, X0, family=f3, action_cost="observable")
    # a linear law u = v . x: sum_i alpha_i u(y_i) = v . sum_i alpha_i y_i = u(x_hat)
    assert np.abs(d2).max() < 1e-12
    assert np.abs(d3).max() > 1e-9



def test_relift_evaluate_is_the_cost_of_the_composed_surrogate(model):
    """``formulation="relift"``: x_{t+1} = F_hat(x_t, u(x_t | v)) with ``predict``, summed by hand;
    and on the CSTR it differs from the lifted composition."""
    fam = cstr.policy_family(3)
    rng = np.random.default_rng(9)
    V, X0 = rng.uniform(-1, 1, (3, 3)), rng.uniform(-0.25, 0.25, (4, 2))
    cost = QuadraticCost.create(2, 1, Q=1.0, R=0.5, Qf=3.0, horizon=8, discount=0.9)
    J = model.evaluate(cost, V, X0, family=fam, formulation="relift", batch_size=2)
    ref = np.empty_like(J)
    for p, v in enumerate(V):
        for i, x0 in enumerate(X0):
            xs, acts, x = [x0], [], x0
            for _ in range(cost.horizon):
                a = fam(x[None], v)[0]
                acts.append(a)
                x = model.predict(x, a)
                xs.append(x)
            ref[p, i] = cost.of_trajectory(np.array(xs), np.array(acts))
    np.testing.assert_allclose(J, ref, rtol=1e-12, atol=0)
    # Blocks of 5 rows against one block: the same sums in another order (BLAS picks its kernel by
    # the block's shape), so they agree to the reassociation bound of the length-m sums over T steps.
    F = model._features(X0, fam(X0, V[0]))
    rtol = reassociation_rtol(model.n_samples_, cost.horizon, dot_condition(F, model.C_.T))
    np.testing.assert_allclose(model._evaluate_relift(cost, V, X0, fam, rows=5), J, rtol=rtol, atol=0)
    lifted = model.evaluate(cost, V, X0, family=fam)
    assert np.abs(lifted - J).max() > 1e-6 * np.abs(J).max()
    with pytest.raises(ValueError, match="formulation='relift' has no lifted coefficients.*action_cost='observable'"):
        model.evaluate(cost, V, X0, family=fam, formulation="relift", action_cost="observable")
    with pytest.raises(ValueError, match="formulation must be one of \\('auto', 'lifted', 'relift'\\); got 'koopman'"):
        model.evaluate(cost, V, X0, family=fam, formulation="koopman")


# ------------------------------------------------------------ equilibrium datum
def test_equilibrium_datum_for_radial_kernels(cstr_data):
    on = InputStateKoopman(state_kernel=RadialKernel(k=2), scales="sparsity", regularization=1e-8).fit(cstr_data)
    i = on.equilibrium_index_
    assert on.n_samples_ == cstr_data.n + 1 and i == cstr_data.n
    assert np.all(on.X_[i] == 0) and np.all(on.W_[i] == 0) and np.all(on.Y_[i] == 0)
    off = InputStateKoopman(state_kernel=RadialKernel(k=2), scales="sparsity", regularization=1e-8,
                            add_equilibrium=False).fit(cstr_data)
    assert off.equilibrium_index_ is None and off.n_samples_ == cstr_data.n
    assert not np.any(np.all(off.X_ == 0, axis=1) & np.all(off.W_ == 0, axis=1))
    # the datum makes the surrogate (nearly: ridge) exact at the equilibrium
    assert np.abs(on.predict([0.0, 0.0], [0.0])).max() < 1e-6 < np.abs(off.predict([0.0, 0.0], [0.0])).max()
    assert on.data_hash_ == off.data_hash_ == cstr_data.data_hash()
    lr = InputStateKoopman(scales="sparsity", regularization=1e-8).fit(cstr_data)
    assert lr.equilibrium_index_ is None and lr.n_samples_ == cstr_data.n
    with pytest.raises(ValueError, match="no effect with a linear-radial"):
        InputStateKoopman(add_equilibrium=True).fit(cstr_data)


def test_default_fits_on_the_cstr(cstr_data):
    p = cstr.plant()
    rng = np.random.default_rng(9)
    Xq, Aq = rng.uniform(-0.25, 0.25, (50, 2)), rng.uniform(-1, 1, (50, 1))
    radial = InputStateKoopman(state_kernel=RadialKernel(k=2)).fit(cstr_data)
    assert np.abs(radial.predict(Xq, Aq) - p.step(Xq, Aq)).max() < 2e-3
    # The linear-radial model predicts x+ = 0 at x = 0 for every action, but the CSTR is
    # actuated there (f1(0) = [3/4, -1/4]): its one-step error near the origin is of the order
    # of |F(0, a)|, whatever m is. A property of the kernel (paper sec. 2.2), not of the fit.
    lr = InputStateKoopman().fit(cstr_data)
    gap = np.abs(p.step(np.zeros((5, 2)), np.linspace(-1, 1, 5)[:, None])).max()
    assert np.all(lr.predict(np.zeros((5, 2)), np.linspace(-1, 1, 5)[:, None]) == 0.0) and gap > 0.1
    for m in (radial, lr):
        np.testing.assert_allclose(m.a_bounds_, [[-1.0, 1.0]])
        np.testing.assert_allclose(m.x_bounds_, cstr.X_BOUNDS)


# ------------------------------------------------------------------ bad input
def test_bad_input_gives_clear_errors(model, cstr_data):
    x0 = np.array([0.1, 0.1])
    with pytest.raises(ValueError, match="wrong length: expected 5 steps instead of 4"):
        model.rollout(x0, np.zeros((4, 1)), steps=5)
    with pytest.raises(ValueError, match="wrong width: expected 1 action"):
        model.rollout(x0, np.zeros((4, 2)))
    with pytest.raises(ValueError, match="at least one step"):
        model.rollout(x0, np.zeros((0, 1)))
    with pytest.raises(ValueError, match="finite"):
        model.rollout(x0, np.array([[0.1], [np.nan]]))
    with pytest.raises(ValueError, match="finite"):
        model.rollout([np.nan, 0.0], np.zeros((3, 1)))
    with pytest.raises(ValueError, match="1 or 3 sequences"):
        model.rollout(np.zeros((3, 2)), np.zeros((2, 4, 1)))
    with pytest.raises(ValueError, match=r"x must have shape \(n, 2\)"):
        model.predict([0.1, 0.1, 0.1], [0.0])
    with pytest.raises(TypeError, match="integer"):
        model.rollout(x0, np.zeros((3, 1)), steps=2.5)
    fresh = InputStateKoopman()
    for call in (lambda: fresh.predict(x0, [0.0]), lambda: fresh.rollout(x0, np.zeros((2, 1))),
                 lambda: fresh.to_casadi(), lambda: fresh.lift(x0),
                 lambda: fresh.evaluate(QuadraticCost.create(2, 1), [[0.0, 0.0]], [x0], family=cstr.policy_family())):
        with pytest.raises(NotFittedError, match="not fitted"):
            call()
    closed = sample_snapshots(cstr.plant(), cstr.policy_family(), 20, seed=0)
    with pytest.raises(ValueError, match="needs open-loop snapshots"):
        InputStateKoopman().fit(closed)
    with pytest.raises(TypeError, match="Snapshots"):
        InputStateKoopman().fit((cstr_data.x, cstr_data.a, cstr_data.y))
    with pytest.raises(TypeError, match="unexpected keyword"):
        InputStateKoopman(policy_kernel=RadialKernel())
    with pytest.raises(TypeError, match="unexpected keyword"):
        InputStateKoopman().fit(cstr_data, family=cstr.policy_family())
    with pytest.raises(TypeError, match="add_equilibrium"):
        InputStateKoopman(state_kernel=RadialKernel(), add_equilibrium="yes").fit(cstr_data)
    with pytest.raises(TypeError, match="state_kernel must be"):
        InputStateKoopman(state_kernel=ProductKernel(RadialKernel(dim=1), RadialKernel(dim=1), 1)).fit(cstr_data)
    with pytest.raises(TypeError, match="action_kernel must be a RadialKernel"):
        InputStateKoopman(action_kernel=LinearRadialKernel()).fit(cstr_data)
    cost = QuadraticCost.create(2, 1, horizon=5)
    with pytest.raises(ValueError, match="needs the policy family"):
        model.evaluate(cost, [[0.0, 0.0]], [x0])
    with pytest.raises(ValueError, match="method must be"):
        model.evaluate(cost, [[0.0, 0.0]], [x0], family=cstr.policy_family(), method="fast")
    with pytest.raises(ValueError, match="action_cost must be"):
        model.evaluate(cost, [[0.0, 0.0]], [x0], family=cstr.policy_family(), action_cost="kernel")
    with pytest.raises(ValueError, match="outside the box"):
        model.evaluate(cost, [[3.0, 0.0]], [x0], family=cstr.policy_family())
    with pytest.raises(ValueError, match="the cost is for 3 states"):
        model.evaluate(QuadraticCost.create(3, 1), [[0.0, 0.0]], [x0], family=cstr.policy_family())


def test_lifted_spectral_radius_bad_input(model):
    from kncontrol import KoopmanNemytskii
    from kncontrol.learning.diagnostics import lifted_spectral_radius

    assert lifted_spectral_radius(model) == pytest.approx(lifted_spectral_radius(model, [0.0]), rel=1e-14)
    with pytest.raises(TypeError, match="model must be an InputStateKoopman; got KoopmanNemytskii"):
        lifted_spectral_radius(KoopmanNemytskii())
    with pytest.raises(ValueError, match="action must be 1 finite numbers; got"):
        lifted_spectral_radius(model, [0.0, 1.0])
    with pytest.raises(ValueError, match="action must be 1 finite numbers"):
        lifted_spectral_radius(model, [np.nan])
