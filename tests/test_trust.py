"""Robust KN synthesis: formulations, multi-step selection, data-aware search, trust diagnostics,
refinement, each against an independent reference."""
import warnings

import numpy as np
import pytest
import scipy.linalg as sla

from kncontrol import (KoopmanNemytskii, PolicyFamily, QuadraticCost, TrustWarning, best_in_family, refine_synthesis,
                       regret, sample_snapshots, sample_trajectories, synthesize)
from kncontrol.learning.diagnostics import true_costs
from kncontrol.synthesis.trust import TRUST_LIMITS
from kncontrol.kernels import LinearRadialKernel, RadialKernel
from kncontrol.data.snapshots import sample_box
from models import cstr
from tolerances import dot_condition, reassociation_rtol

CSTR_COST = QuadraticCost.create(2, 1, Q=1.0, R=1.0, Qf=3.0, horizon=25)


@pytest.fixture(scope="module")
def cstr_fit():
    p, f = cstr.plant(), cstr.policy_family(2)
    data = sample_snapshots(p, f, 1000, seed=0)
    X0 = sample_box(np.asarray(p.x_bounds), 20, "uniform", 1)
    return p, f, KoopmanNemytskii().fit(data, family=f), X0


# --------------------------------------------------------------- formulations
def test_relift_evaluation_is_the_sum_along_predict(cstr_fit):
    """formulation='relift' against a literal loop of one-step predictions (plugin actions)."""
    p, f, m, X0 = cstr_fit
    V = np.array([[-0.5, 0.1], [-0.9, 0.6], [0.3, -0.4]])
    cost = QuadraticCost.create(2, 1, Q=1.0, R=0.5, Qf=3.0, horizon=12, discount=0.95)
    J = m.evaluate(cost, V, X0[:5], formulation="relift")
    ref = np.empty_like(J)
    for i, v in enumerate(V):
        for j, x in enumerate(X0[:5]):
            xs, acts = [x], []
            for _ in range(cost.horizon):
                acts.append(f(xs[-1][None], v)[0])
                xs.append(m.predict(xs[-1][None], v)[0])
            ref[i, j] = cost.of_trajectory(np.array(xs), np.array(acts))
    F = m._features(X0[:5], np.repeat(V[:1], 5, 0))
    rtol = reassociation_rtol(m.n_samples_, cost.horizon, dot_condition(F, m.C_.T))
    np.testing.assert_allclose(J, ref, rtol=rtol, atol=0)
    with pytest.raises(ValueError, match="formulation='relift' has no lifted coefficients"):
        m.evaluate(cost, V, X0, formulation="relift", action_cost="observable")
    with pytest.raises(ValueError, match="formulation must be one of"):
        m.evaluate(cost, V, X0, formulation="koopman")


def test_stable_model_lifted_and_relift_agree_and_match_the_plant(cstr_fit):
    """On the CSTR the learned recursion is stable: both formulations are within 1% of the true costs,
    and 'auto' measures that and keeps the fast lifted recursion."""
    p, f, m, X0 = cstr_fit
    V = sample_box(np.array([[-0.9, 0.0], [-0.5, 0.6]]), 16, "sobol", 4)
    true = true_costs(p, f, CSTR_COST, V, X0).mean(1)
    lifted = m.evaluate(CSTR_COST, V, X0, formulation="lifted").mean(1)
    relift = m.evaluate(CSTR_COST, V, X0, formulation="relift").mean(1)
    assert np.max(np.abs(lifted / true - 1)) < 0.01
    assert np.max(np.abs(relift / true - 1)) < 0.01
    assert m.formulation_for(25) == "lifted" and m.formulation_checks_[25].max_gap < 0.05
    np.testing.assert_array_equal(m.evaluate(CSTR_COST, V, X0), m.evaluate(CSTR_COST, V, X0, formulation="lifted"))


def test_auto_picks_relift_where_the_two_recursions_disagree():
    """The measured criterion, recomputed through the public API: the probes' lifted-relift gaps
    (largest state-norm gap along the orbit, relative) and the 90% quantile against the tolerance."""
    from models import tank

    p, f = tank.plant(), tank.policy_family()
    m = KoopmanNemytskii(scales="sparsity", regularization=1e-8).fit(sample_snapshots(p, f, 300, seed=0), family=f)
    form = m.formulation_for(64)
    chk = m.formulation_checks_[64]
    rng = np.random.default_rng(m.seed)
    Vp = m.W_[rng.choice(m.n_samples_, 8, replace=False)]
    Xp = m.X_[rng.choice(m.n_samples_, 16, replace=False)]
    gaps = []
    for v in Vp:
        lif, rel = m.rollout(Xp, v, 64)[:, 1:], m.rollout_relift(Xp, v, 64)[:, 1:]
        scale = np.maximum(np.linalg.norm(rel, axis=2).max(1), np.linalg.norm(Xp, axis=1))
        gaps.append(np.linalg.norm(lif - rel, axis=2).max(1) / scale)
    gaps = np.concatenate(gaps)
    np.testing.assert_allclose(chk.q90_gap, np.quantile(gaps, 0.9), rtol=1e-6)
    np.testing.assert_allclose(chk.max_gap, gaps.max(), rtol=1e-6)
    assert chk.q90_gap > 0.05 and form == "relift"
    cost = QuadraticCost.create(1, 1, horizon=64)
    X0 = np.linspace(-1.8, 1.8, 5)[:, None]
    np.testing.assert_array_equal(m.evaluate(cost, [[0.2]], X0), m.evaluate(cost, [[0.2]], X0, formulation="relift"))


def test_spectral_radius_large_support_matches_dense_eigenvalues():
    p, f = cstr.plant(), cstr.policy_family(2)
    m = KoopmanNemytskii(scales="sparsity", regularization=1e-6).fit(sample_snapshots(p, f, 700, seed=0), family=f)
    v = np.array([-0.4, 0.1])
    kv = m.policy_kernel_.gram(v[None], m.W_)[0]
    S = np.flatnonzero(kv)
    assert S.size > 400                               # the Arnoldi path
    dense = np.abs(np.linalg.eigvals(m.P_[np.ix_(S, S)] * kv[S])).max()
    np.testing.assert_allclose(m.spectral_radius(v), dense, rtol=1e-8)


# ----------------------------------------------------------- model selection
def test_multistep_selection_scores_what_it_reports():
    p, f = cstr.plant(), cstr.policy_family(2)
    data = sample_snapshots(p, f, 300, seed=0)
    val = sample_trajectories(p, f, 8, 20, seed=3)
    m = KoopmanNemytskii(scale_factors=(1.0, 2.0), regularization_grid=(1e-8, 1e-5)).fit(data, family=f, validation=val)
    info = m.fit_info_
    assert info.criterion == "multistep" and info.loo_rmse is None
    scores = [min(r["lifted_error"], r["relift_error"]) for r in info.selection]
    assert info.multistep_error == pytest.approx(min(scores), rel=0, abs=0)
    # the reported validation errors of the final model, recomputed through the public API
    b = val.orbit_batch(20)
    relift = np.stack([m.rollout_relift(x0[None], v, 20)[0, 1:] for x0, v in zip(b.x0, b.v)])
    lifted = np.stack([m.rollout(x0[None], v, 20)[0, 1:] for x0, v in zip(b.x0, b.v)])
    truth = b.states[:, 1:]
    rel = lambda pred: np.sqrt(np.sum((pred - truth) ** 2) / np.sum(truth ** 2))  # noqa: E731
    # two computations of the same orbits (batched vs one orbit at a time) through (G + m beta I)^{-1}:
    # they agree to the rounding that the factorisation's condition number amplifies
    tol = max(1e-9, 10 * info.condition_number * np.finfo(float).eps)
    np.testing.assert_allclose(m.validation_errors_["relift"], rel(relift), rtol=tol)
    np.testing.assert_allclose(m.validation_errors_["lifted"], rel(lifted), rtol=tol)
    want = "lifted" if m.validation_errors_["lifted"] <= m.validation_errors_["relift"] else "relift"
    assert m.formulation_for(25) == want
    with pytest.raises(ValueError, match="selection='multistep' needs validation orbits"):
        KoopmanNemytskii(selection="multistep").fit(data, family=f)
    with pytest.raises(TypeError, match="validation must be closed-loop trajectory Snapshots"):
        KoopmanNemytskii().fit(data, family=f, validation=data)
    with pytest.raises(ValueError, match="selection must be one of"):
        KoopmanNemytskii(selection="cv").fit(data)


def test_per_coordinate_scale_is_kept_as_the_support_shape():
    p, f = cstr.plant(), cstr.policy_family(2)
    data = sample_snapshots(p, f, 200, seed=0)
    with pytest.warns(UserWarning, match=r"per-coordinate scale \[1.0, 3.0\] is kept as the shape"):
        m = KoopmanNemytskii(policy_kernel=RadialKernel(k=2, scale=[1.0, 3.0])).fit(data, family=f)
    s = np.asarray(m.policy_kernel_.scale)
    np.testing.assert_allclose(s[1] / s[0], 3.0, rtol=1e-14)


def test_unequal_data_spreads_give_proportional_radii():
    p = cstr.plant()
    f = PolicyFamily.linear(2, [(-1.0, 0.0), (-0.1, 0.1)])          # sides 1 and 0.2
    data = sample_snapshots(p, f, 300, seed=0)
    m = KoopmanNemytskii(scales="sparsity", regularization=1e-8).fit(data, family=f)
    s = np.asarray(m.policy_kernel_.scale)
    np.testing.assert_allclose(s / s[0], [1.0, 0.2], rtol=1e-12)       # the sampling box's sides
    # equal sides keep the isotropic (scalar) radius of the paper's examples
    iso = KoopmanNemytskii(scales="sparsity", regularization=1e-8).fit(
        sample_snapshots(p, cstr.policy_family(2), 300, seed=0))
    assert np.ndim(iso.policy_kernel_.scale) == 0 and np.ndim(iso.state_kernel_.radial.scale) == 0


# --------------------------------------------------------------- numerics
def test_jitter_is_reported_as_regularization():
    p, f = cstr.plant(), cstr.policy_family(2)
    d = sample_snapshots(p, f, 60, seed=0)
    dup = type(d)(np.vstack([d.x, d.x]), np.vstack([d.v, d.v]), np.vstack([d.a, d.a]), np.vstack([d.y, d.y]),
                  "closed-loop", dict(d.meta))
    with pytest.warns(RuntimeWarning, match="jitter"):
        m = KoopmanNemytskii(state_kernel=LinearRadialKernel(k=2, scale=0.6), policy_kernel=RadialKernel(k=2, scale=2.0),
                             scales="fixed", regularization=0.0).fit(dup, family=f)
    assert m.jitter_ > 0 and m.regularization_ == pytest.approx(m.jitter_ / m.n_samples_, rel=1e-15)
    # Theta is the inverse of the matrix actually factorised, G + jitter I
    G = m.state_kernel_.gram(m.X_) * m.policy_kernel_.gram(m.W_)
    H = G + m.jitter_ * np.eye(m.n_samples_)
    resid = np.abs(H @ m.Theta_ - np.eye(m.n_samples_)).max()
    assert resid < 1e3 * np.finfo(float).eps * np.linalg.cond(H)


def test_condition_number_is_a_pocon_estimate_of_the_factorised_matrix(cstr_fit):
    _, _, m, _ = cstr_fit
    G = m.state_kernel_.gram(m.X_) * m.policy_kernel_.gram(m.W_)
    H = G + m.n_samples_ * m.regularization_ * np.eye(m.n_samples_)
    exact_1 = np.linalg.norm(H, 1) * np.linalg.norm(sla.inv(H), 1)
    est = m.fit_info_.condition_number
    # pocon is a lower estimate of the 1-norm condition number, in practice within a factor 3
    assert exact_1 / 3 <= est <= exact_1 * (1 + 1e-6)


# ------------------------------------------------------- data-aware search
@pytest.fixture(scope="module")
def out_of_data():
    """The issue's example: CSTR snapshots with v in [-1, 0]^2, synthesis on the family box [-1, 1]^2."""
    p, f = cstr.plant(), cstr.policy_family(2)
    data = sample_snapshots(p, f, 400, seed=0, v_bounds=[(-1.0, 0.0), (-1.0, 0.0)])
    X0 = sample_box(np.asarray(p.x_bounds), 30, "uniform", 1)
    return p, f, KoopmanNemytskii().fit(data, family=f), X0


def test_search_stays_in_the_data_and_says_so(out_of_data):
    p, f, m, X0 = out_of_data
    with pytest.warns(TrustWarning, match="box was cut to the data's policy box"):
        res = synthesize(m, f, CSTR_COST, X0, n_candidates=128)
    d = res.diagnostics
    assert d.box_shrunk and d.in_support
    np.testing.assert_array_equal(d.search_box, [[-1.0, 0.0], [-1.0, 0.0]])
    assert np.all(res.params <= 0.0)
    best = best_in_family(p, f.with_bounds([(-1.0, 0.0), (-1.0, 0.0)]), CSTR_COST, X0)
    assert regret(true_costs(p, f, CSTR_COST, res.params[None], X0).mean(), best.cost) < 0.01


def test_outside_the_data_the_law_is_flagged(out_of_data):
    """Without the cut the optimiser may pick a policy with no data; it must not come silently."""
    p, f, m, X0 = out_of_data
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = synthesize(m, f, CSTR_COST, X0, n_candidates=128, restrict_to_data=False)
    true = true_costs(p, f, CSTR_COST, res.params[None], X0).mean()
    off = abs(res.predicted_cost / true - 1)
    trust = [w for w in caught if issubclass(w.category, TrustWarning)]
    if off > 0.2 or np.any(res.params > 0):
        assert trust, (res.params, res.predicted_cost, true)
        assert not res.diagnostics.trusted


class _Analytic(KoopmanNemytskii):
    """A fitted model whose predicted cost is a given function of v (the optimiser's input, exactly)."""

    def __init__(self, fn, base):
        self.__dict__.update(base.__dict__)
        self._fn = fn

    def evaluate(self, cost, V, X0, family=None, **kw):
        V = np.atleast_2d(V)
        return np.repeat(self._fn(V)[:, None], np.atleast_2d(X0).shape[0], axis=1)

    def formulation_for(self, horizon, **kw):
        return "lifted"

    def cost_ensemble(self, cost, formulation="auto"):
        return None          # an exact function of v: no uncertainty to state


@pytest.fixture(scope="module")
def three_param_base():
    p, f = cstr.plant(), cstr.policy_family(3)
    m = KoopmanNemytskii(scales="sparsity", regularization=1e-6).fit(sample_snapshots(p, f, 200, seed=0), family=f)
    return p, f, m


def test_absurd_and_non_finite_candidates_are_excluded_and_counted(three_param_base):
    _, f, base = three_param_base
    v_opt = np.array([-0.3, 0.2, 0.1])
    fn = lambda V: np.where(V[:, 0] > 0.6, np.inf, np.where(V[:, 1] > 0.8, 1e30, 1.0 + np.sum((V - v_opt) ** 2, 1)))  # noqa: E731
    m = _Analytic(fn, base)
    X0 = np.array([[0.1, 0.1], [-0.1, 0.2]])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TrustWarning)
        res = synthesize(m, f, CSTR_COST, X0, n_candidates=256)
    V = res.candidates
    expected = int(np.count_nonzero((V[:, 0] > 0.6) | (V[:, 1] > 0.8)))
    assert res.diagnostics.n_excluded == expected > 0
    np.testing.assert_allclose(res.params, v_opt, atol=1e-3)
    assert res.predicted_cost == res.stage_costs[res.stage] == min(res.stage_costs.values())


def test_kernel_sos_matters_in_three_parameters(three_param_base):
    """With no model polish, the kernel-SoS answer beats the best sample on a smooth 3-parameter cost;
    replacing kernel SoS by 'best of the samples' fails this test."""
    _, f, base = three_param_base
    v_opt = np.array([0.37, -0.21, 0.44])
    A = np.array([[2.0, 0.3, 0.0], [0.3, 1.0, 0.2], [0.0, 0.2, 1.5]])
    fn = lambda V: 1.0 + np.einsum("ni,ij,nj->n", V - v_opt, A, V - v_opt) + 0.05 * np.sin(3 * V[:, 0])  # noqa: E731
    from scipy.optimize import minimize

    ref = minimize(lambda v: fn(v[None])[0], v_opt, method="Nelder-Mead", options={"xatol": 1e-10, "fatol": 1e-14})
    m = _Analytic(fn, base)
    X0 = np.array([[0.1, 0.1]])
    for seed in (0, 1, 2):
        sos = synthesize(m, f, CSTR_COST, X0, n_candidates=128, polish="none", seed=seed)
        best = synthesize(m, f, CSTR_COST, X0, n_candidates=128, polish="none", optimizer="best-sample", seed=seed)
        err_sos = np.linalg.norm(sos.params - ref.x)
        err_best = np.linalg.norm(best.params - ref.x)
        assert sos.stage in ("kernel-sos", "sos-interpolant")
        assert err_sos < 0.5 * err_best, (seed, err_sos, err_best)
        assert fn(sos.params[None])[0] - ref.fun < 0.25 * (fn(best.params[None])[0] - ref.fun)


# ---------------------------------------------------------------- refinement
class _Rig:
    """A 'lab rig': no kncontrol.Plant, only step/x_bounds/a_bounds/n_states/n_actions."""

    n_states, n_actions = 2, 1
    x_bounds = [(-1.0, 1.0), (-1.0, 1.0)]
    a_bounds = [(-2.0, 2.0)]
    A = np.array([[1.0, 0.1], [0.0, 1.0]])
    B = np.array([[0.005], [0.1]])

    def step(self, x, a):
        x = np.atleast_2d(x)
        return x @ self.A.T + np.atleast_2d(a) @ self.B.T - 0.05 * x ** 3


def _rig_cost(plant, X0, horizon, v):
    """The mean cost |x|^2 + 0.1 a^2 (terminal |x|^2) of ``a = clip(v x, -2, 2)`` from ``X0``, by hand on a rig."""
    x, tot = X0.copy(), 0.0
    for t in range(horizon):
        a = np.clip(x @ v[:, None], -2, 2)
        tot = tot + np.sum(x ** 2, 1) + 0.1 * a[:, 0] ** 2
        x = plant.step(x, a)
    return float(np.mean(tot + np.sum(x ** 2, 1)))


def test_refinement_on_a_rig_improves_towards_the_family_optimum():
    rig = _Rig()
    f = PolicyFamily.linear(2, [(-8.0, 0.0), (-8.0, 0.0)])
    cost = QuadraticCost.create(2, 1, Q=1.0, R=0.1, Qf=1.0, horizon=30)
    X0 = sample_box(np.array([[-0.6, 0.6], [-0.6, 0.6]]), 20, "uniform", 0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TrustWarning)
        res = refine_synthesis(rig, f, cost, X0, rounds=2, m_per_round=300, n_candidates=64)
    assert [r.n_snapshots for r in res.rounds] == [300, 600, 900]
    assert [r.round for r in res.rounds] == [0, 1, 2]
    # true costs recomputed here by hand on the rig
    def J(v):
        return _rig_cost(rig, X0, cost.horizon, v)
    for r in res.rounds:
        assert r.true_cost == pytest.approx(J(r.params), rel=1e-12)
    # later rounds search a box around the incumbent, inside the family's box
    for r in res.rounds[1:]:
        box = r.box
        assert np.all(box[:, 0] >= f.bounds[:, 0]) and np.all(box[:, 1] <= f.bounds[:, 1])
        assert np.all(box[:, 1] - box[:, 0] < f.bounds[:, 1] - f.bounds[:, 0])
    from scipy.optimize import minimize

    grid = sample_box(f.bounds, 256, "sobol", 0)
    v0 = grid[int(np.argmin([J(v) for v in grid]))]
    ref = minimize(lambda v: J(v), v0, method="Nelder-Mead", options={"xatol": 1e-6, "fatol": 1e-10})
    assert J(res.params) <= min(r.true_cost for r in res.rounds) + 1e-12
    assert J(res.params) / ref.fun - 1 < 0.01
    with pytest.raises(TypeError, match="lacks"):
        refine_synthesis(object(), f, cost, X0)
    with pytest.raises(ValueError, match="shrink must be in"):
        refine_synthesis(rig, f, cost, X0, shrink=1.5)


def test_four_state_regret_against_the_family_optimum():
    """Ball and beam (4 states), a family box off the LQR gain (its centre has 15% regret): one-shot
    synthesis from 600 snapshots lands within a few percent of best_in_family on other initial states."""
    from models import ball_beam

    p, cost = ball_beam.plant(), ball_beam.default_cost()
    K0 = np.asarray(ball_beam.lqr_gain(p)[0]).ravel()
    f = PolicyFamily.linear_around(K0 * np.array([1.3, 0.75, 1.25, 0.8]), 0.35 * np.abs(K0))
    box = np.asarray(ball_beam.X0_BOUNDS)
    X_syn, X_test = sample_box(box, 20, "uniform", 1), sample_box(box, 20, "uniform", 2)
    best = best_in_family(p, f, cost, X_test)
    J = lambda v: true_costs(p, f, cost, np.atleast_2d(v), X_test).mean()  # noqa: E731
    centre_regret = regret(J(f.bounds.mean(axis=1)), best.cost)
    model = KoopmanNemytskii().fit(sample_snapshots(p, f, 600, seed=0), family=f)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TrustWarning)
        res = synthesize(model, f, cost, X_syn, n_candidates=128, polish_evaluations=128)
    assert res.diagnostics.formulation == "relift"
    r = regret(J(res.params), best.cost)
    assert centre_regret > 0.1
    assert r < 0.05 and r < 0.3 * centre_regret, (r, centre_regret)


def test_overflow_is_a_named_condition(cstr_fit):
    """An operator whose lifted recursion grows without bound (P scaled by 50): rollout and evaluate say so."""
    import copy

    p, f, m, X0 = cstr_fit
    bad = copy.deepcopy(m)
    bad.P_ = 50.0 * m.P_
    cost = QuadraticCost.create(2, 1, horizon=400)
    with pytest.warns(RuntimeWarning, match=r"predicted costs are not finite \(the lifted prediction overflowed\)"):
        J = bad.evaluate(cost, [[-0.5, 0.1]], X0[:3], formulation="lifted")
    assert not np.any(np.isfinite(J))
    with pytest.warns(RuntimeWarning, match="the operator recursion overflowed for 3 of 3 initial states"):
        bad.rollout(X0[:3], [-0.5, 0.1], 400)


class _DriftedRig(_Rig):
    """The same rig after its actuator lost half its gain: the model fitted on the first is wrong here."""

    B = 0.5 * _Rig.B


def test_synthesize_checks_its_answer_on_a_given_plant():
    """``plant=``: the law's cost is measured on the plant (against a hand simulation) and a model that is
    wrong about that plant is flagged with the plant's figures; a right one is not."""
    from kncontrol.synthesis.plant_data import box_snapshots

    rig = _Rig()
    f = PolicyFamily.linear(2, [(-8.0, -1.0), (-8.0, -1.0)])
    cost = QuadraticCost.create(2, 1, Q=1.0, R=0.1, Qf=1.0, horizon=30)
    X0 = sample_box(np.array([[-0.6, 0.6], [-0.6, 0.6]]), 12, "uniform", 0)
    model = KoopmanNemytskii().fit(box_snapshots(rig, f, 600, f.bounds, 0, method="sobol"), family=f)

    def J(plant, v):
        return _rig_cost(plant, X0, cost.horizon, v)

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = synthesize(model, f, cost, X0, n_candidates=64, plant=rig)
    d = res.diagnostics
    assert d.plant_cost == pytest.approx(J(rig, res.params), rel=1e-12)
    assert d.plant_cost_error == pytest.approx(abs(res.predicted_cost - d.plant_cost) / d.plant_cost, rel=1e-12)
    assert d.plant_cost_error <= TRUST_LIMITS["holdout_cost_error"]
    assert not [w for w in caught if "on the plant" in str(w.message)]
    assert d.to_dict()["plant_cost"] == d.plant_cost
    drifted = _DriftedRig()
    with pytest.warns(TrustWarning, match=r"on the plant, the law's mean cost from x0 is .* off by \d+%.*remedy: "
                                          r"refine_synthesis"):
        res2 = synthesize(model, f, cost, X0, n_candidates=64, plant=drifted)
    assert np.array_equal(res2.params, res.params)          # the same model proposes the same law
    assert res2.diagnostics.plant_cost == pytest.approx(J(drifted, res.params), rel=1e-12)
    assert res2.diagnostics.plant_cost_error > TRUST_LIMITS["holdout_cost_error"]
    with pytest.raises(TypeError, match="plant must have step"):
        synthesize(model, f, cost, X0, n_candidates=64, plant="rig")
