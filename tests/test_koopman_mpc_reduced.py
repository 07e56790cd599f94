"""The reduced Koopman MPC (``propagator="reduced"``) against the full one on a linear plant.

The reduction is an empirical balanced truncation of the lifted recursion
(:mod:`kncontrol.control.koopman_reduced`). The tolerances are derived, not tuned:

- predictions: balanced truncation's error bound, twice the sum of the neglected Hankel singular
  values (the sampled predictions behind the Gramians are the unit inputs), plus the same bound for
  the neglected singular values of the action-kernel expansion;
- one Gauss–Newton QP from the same guess: for two strongly convex QPs over the same box,
  ``|d_r - d_f| <= (|g_r - g_f| + |H_r - H_f| |d_r|) / lambda_min(H_f)`` (the variational inequality
  of the first, tested with the second's solution), plus OSQP's stopping residual
  ``eps_abs + eps_rel max(|H d|, |g|)`` per component, divided by the same ``lambda_min``.
"""
import casadi as ca
import numpy as np
import pytest

from kncontrol import InputStateKoopman, Plant, QuadraticCost, sample_open_loop
from kncontrol.control.koopman_mpc import KoopmanMPC
from kncontrol.control.koopman_reduced import OsqpBoxQP, balanced_reduction, hankel_order
from kncontrol.control.koopman_sqp import box_qp
from kncontrol.kernels import LinearRadialKernel, RadialKernel

A = np.array([[0.9, 0.2], [-0.1, 0.8]])
B = np.array([[0.0], [0.5]])
N = 8


@pytest.fixture(scope="module")
def linear():
    x, a = ca.SX.sym("x", 2), ca.SX.sym("a", 1)
    plant = Plant.discrete(x, a, ca.mtimes(ca.DM(A), x) + ca.mtimes(ca.DM(B), a), x_bounds=[(-1, 1), (-1, 1)],
                           a_bounds=[(-1, 1)], name="linear")
    data = sample_open_loop(plant, 80, method="sobol", seed=0)
    model = InputStateKoopman(state_kernel=LinearRadialKernel(k=2, scale=1.5), action_kernel=RadialKernel(k=2, scale=3.0),
                              scales="fixed", regularization=1e-6).fit(data)
    cost = QuadraticCost.create(2, 1, Q=1.0, R=1.0, Qf=3.0, horizon=N)
    return plant, model, cost


def _bound(mpc):
    """``2 (sum of neglected Hankel singular values + neglected share of the action expansion x sigma_1)``."""
    red, pb = mpc.reduction, mpc.engine.problem
    s, sa = red.hankel_singular_values, pb.action_singular_values
    return 2.0 * (s[red.order:].sum() + s.sum() * sa[pb.q:].sum() / sa.sum())


@pytest.mark.parametrize("tol", [1e-12, 1e-8, 1e-5])
def test_reduced_predictions_and_qp_steps_agree_with_the_full_propagator(linear, tol):
    plant, model, cost = linear
    full = KoopmanMPC(model, cost)
    red = KoopmanMPC(model, cost, propagator="reduced", hankel_tol=tol)
    R = red.reduction
    assert R.neglected <= tol and R.order <= model.n_samples_
    if tol == 1e-12:
        assert R.order == model.n_samples_          # nothing but rounding is neglected: the full order
    bound = _bound(red)
    qp = OsqpBoxQP(N)
    eps = qp.settings["eps_abs"]
    rng = np.random.default_rng(1)
    for _ in range(4):
        x0, U = rng.uniform(-0.8, 0.8, 2), rng.uniform(-1.0, 1.0, (N, 1))
        trf, gf, Hf = full.engine.problem.linearize(x0, U)
        trr, gr, Hr = red.engine.problem.linearize(x0, U)
        assert np.abs(trr.X - trf.X).max() <= bound + 1e-12
        # the same recursion without the sensitivity columns (other product shapes: rounding only)
        np.testing.assert_allclose(red.predict(x0, U), trr.X, rtol=1e-12, atol=1e-14)
        # one QP on the same box: OSQP on the reduced model against the exact active set on the full one
        lo, hi = -1.0 - U.ravel(), 1.0 - U.ravel()
        d_f, _ = box_qp(Hf, gf, lo, hi)
        d_r, _ = qp(Hr, gr, lo, hi)
        lam = np.linalg.eigvalsh(Hf)[0]
        osqp_res = np.sqrt(N) * (eps + eps * max(np.abs(Hr @ d_r).max(), np.abs(gr).max()))
        qp_bound = (np.linalg.norm(gr - gf) + np.linalg.norm(Hr - Hf, 2) * np.linalg.norm(d_r) + osqp_res) / lam
        assert np.linalg.norm(d_r - d_f) <= qp_bound


def test_reduced_mpc_actions_agree_on_the_linear_plant_within_the_derived_bound(linear):
    """One Gauss–Newton QP per call from the same cold guess (the learned model's LQR loop): the applied
    actions differ by at most the QP bound of the module docstring."""
    plant, model, cost = linear
    kw = dict(max_iter=1, cold_max_iter=1)
    full = KoopmanMPC(model, cost, **kw)
    red = KoopmanMPC(model, cost, propagator="reduced", **kw)
    rng = np.random.default_rng(2)
    for x0 in rng.uniform(-0.8, 0.8, (6, 2)):
        full.reset(), red.reset()
        a_f, a_r = full(x0), red(x0)
        U0 = red.cold_guess(x0, "lqr")[1]
        trf, gf, Hf = full.engine.problem.linearize(x0, U0)
        trr, gr, Hr = red.engine.problem.linearize(x0, U0)
        lam = np.linalg.eigvalsh(Hf)[0]
        eps = red.engine.qp.settings["eps_abs"]
        bound = (np.linalg.norm(gr - gf) + np.linalg.norm(Hr - Hf, 2) * np.sqrt(N) * 2.0
                 + np.sqrt(N) * eps * (1.0 + max(np.abs(Hr).sum(1).max() * 2.0, np.abs(gr).max()))) / lam
        assert np.abs(a_r - a_f).max() <= bound
        assert red.failures == full.failures == 0
    # and the closed loop: the orbits' costs agree to well within the table's 0.5%
    costs = []
    for mpc in (full, red):
        mpc.reset()
        sim = plant.simulate(np.array([0.7, -0.5]), mpc, 15)
        costs.append(float(np.sum(sim.states ** 2) + np.sum(sim.actions ** 2)))
    assert abs(costs[1] / costs[0] - 1.0) <= 5e-3


def test_hankel_order_rule_and_osqp_box_qp_against_the_active_set_solver():
    # the rule: the smallest r whose neglected singular values are at most tol of the sum
    s = np.array([4.0, 2.0, 1.0, 0.5, 0.25])              # sum 7.75
    assert hankel_order(s, 0.75 / 7.75)[0] == 3             # 0.5 + 0.25 = 0.75 exactly
    assert hankel_order(s, 0.7 / 7.75)[0] == 4
    rng = np.random.default_rng(0)
    qp = OsqpBoxQP(12)
    for _ in range(5):
        M = rng.normal(size=(12, 12))
        H, g = M @ M.T + np.eye(12), 6.0 * rng.normal(size=12)
        lo, hi = -np.ones(12), np.ones(12)
        d, _ = qp(H, g, lo, hi)
        np.testing.assert_allclose(d, box_qp(H, g, lo, hi)[0], rtol=0, atol=1e-12)
        assert qp.last_polished


def test_reduced_propagator_bad_arguments(linear):
    _, model, cost = linear
    with pytest.raises(ValueError, match="propagator must be one of"):
        KoopmanMPC(model, cost, propagator="tiny")
    with pytest.raises(ValueError, match="needs formulation='lifted' and solver='sqp'"):
        KoopmanMPC(model, cost, formulation="relift", propagator="reduced")
    with pytest.raises(ValueError, match="hankel_tol must be a number in"):
        balanced_reduction(model, cost, N, tol=1.5)
    with pytest.raises(ValueError, match="snapshot_orbits must be a positive integer"):
        balanced_reduction(model, cost, N, n_orbits=0)
    with pytest.raises(ValueError, match="hessian='exact' is not available"):
        KoopmanMPC(model, cost, propagator="reduced", hessian="exact")
