"""Cost uncertainty, pessimistic synthesis, the budgeted refinement and the selection grid's edges.

Each test checks a value against an independent computation: the std against a brute-force
ensemble built through the public API and a hand-written Gaussian-process posterior, the
calibration factor against the conformal quantile computed by hand, the budget against a plant
that counts every transition it is asked for.
"""
import re
import warnings

import numpy as np
import pytest

from kncontrol import (KoopmanNemytskii, QuadraticCost, SelectionEdgeWarning, Snapshots, TrustWarning,
                       refine_synthesis, sample_snapshots, sample_trajectories, synthesize)
from kncontrol.kernels.scales import pairwise_distance_quantile
from kncontrol.learning.diagnostics import true_costs
from kncontrol.learning import uncertainty as unc
from models import tank

COST = QuadraticCost.create(1, 1, horizon=10)
X0 = np.array([[-1.5], [1.0], [1.8]])


@pytest.fixture(scope="module")
def tank_pf():
    return tank.plant(), tank.policy_family()


def _gappy_data(p, f):
    """Policies dense on [-1, 0.4] and only 3 on (0.4, 1]: the corner v = 1 is unsupported."""
    a = sample_snapshots(p, f, 300, seed=0, v_bounds=[(-1.0, 0.4)])
    b = sample_snapshots(p, f, 3, seed=1, v_bounds=[(0.4, 1.0)])
    box = np.vstack([p.x_bounds, f.bounds]).tolist()
    return Snapshots(np.vstack([a.x, b.x]), np.vstack([a.v, b.v]), np.vstack([a.a, b.a]), np.vstack([a.y, b.y]),
                     "closed-loop", {"box": box}, family=f)


def _brute_force_std(model, f, V, X0):
    """The jackknife over hand-made folds plus the support term, written out with numpy."""
    X, W, Y = model.X_, model.W_, model.Y_
    m, K = X.shape[0], unc.N_MEMBERS
    folds = np.array_split(np.random.default_rng(model.seed).permutation(m), K)
    Js = []
    for fold in folds:
        keep = np.setdiff1d(np.arange(m), fold)
        mb = KoopmanNemytskii(state_kernel=model.state_kernel_, policy_kernel=model.input_kernel_,
                              scales="fixed", regularization=model.regularization_, drop_origin=False)
        mb.fit(Snapshots(X[keep], W[keep], np.zeros((keep.size, 1)), Y[keep], "closed-loop", {}), family=f)
        Js.append(mb.evaluate(COST, V, X0, formulation=model.formulation_for(COST.horizon)))
    Js = np.array(Js)
    J = model.evaluate(COST, V, X0)
    spread2 = (K - 1) / K * ((Js - Js.mean(0)) ** 2).sum(0)
    # the product kernel's relative posterior variance, the policy radius capped at the sparsity rule's
    kw = model.input_kernel_
    r0 = pairwise_distance_quantile(W, 1 - model.sparsity_target, scale_weights=1.0)
    kw = kw.with_scale(min(float(np.max(kw.scale)), r0))
    G = model.state_kernel_.gram(X) * kw.gram(W)
    H = G + m * model.regularization_ * np.eye(m) + (0 if kw is model.input_kernel_ else
                                                       1e-10 * np.mean(np.diag(G)) * np.eye(m))
    rho = np.empty_like(J)
    for i, v in enumerate(V):
        for j, x0 in enumerate(X0):
            kb = model.state_kernel_.gram(X, x0[None])[:, 0] * kw.gram(W, v[None])[:, 0]
            prior = float(x0 @ x0)
            rho[i, j] = np.clip(1 - kb @ np.linalg.solve(H, kb) / prior, 0, 1)
    d = unc.SUPPORT_DEADBAND
    support = np.maximum(rho - d, 0) / (1 - d) * np.abs(J)
    return J, np.sqrt(spread2 + support ** 2 + (unc.RELATIVE_FLOOR * np.abs(J)) ** 2)


def test_std_equals_a_brute_force_ensemble(tank_pf):
    p, f = tank_pf
    model = KoopmanNemytskii().fit(_gappy_data(p, f), family=f)
    V = np.array([[-0.5], [0.0], [0.7], [1.0]])
    J, std = model.evaluate(COST, V, X0, return_std=True)
    J_ref, std_ref = _brute_force_std(model, f, V, X0)
    assert not model.cost_ensemble(COST).calibrated          # no held-out orbits: the factor is 1
    np.testing.assert_allclose(J, J_ref, rtol=1e-12)
    # the two paths are the same operations up to the order of a few sums: a few ulps of the cost
    np.testing.assert_allclose(std, std_ref, rtol=1e-6, atol=1e-9 * np.abs(J).max())
    # the unsupported policies carry a std over an order of magnitude above the supported one
    assert std[2:].mean(axis=1).min() > 10 * std[0].mean()


def test_calibration_factor_is_the_conformal_quantile(tank_pf):
    p, f = tank_pf
    data = sample_snapshots(p, f, 250, seed=3)
    val = sample_trajectories(p, f, n_orbits=12, steps=10, seed=4)
    model = KoopmanNemytskii().fit(data, family=f, validation=val)
    ens = model.cost_ensemble(COST)
    assert ens.calibrated and ens.n_calibration == 12 and ens.calibration_horizon == 10
    batch = val.orbit_batch(10)
    truth = COST.of_trajectory(batch.states, batch.actions)
    z = 1.6448536269514722
    scores = []
    for v, x0, jt in zip(batch.v, batch.x0, truth):
        J, s_raw = model.evaluate(COST, v[None], x0[None], return_std=True)
        scores.append(abs(J[0, 0] - jt) / (z * s_raw[0, 0] / ens.calibration))
    n = len(scores)
    q = np.sort(scores)[int(np.ceil((n + 1) * 0.9)) - 1]      # the split-conformal order statistic
    assert ens.raw_quantile == pytest.approx(q, rel=1e-9)
    assert ens.calibration == pytest.approx(max(q, 1.0), rel=1e-9)
    # on the calibration orbits themselves, the stated 90% interval covers at least 90%
    assert np.mean(np.array(scores) <= ens.calibration) >= 0.9


def test_upper_bound_moves_off_an_unsupported_corner(tank_pf):
    p, f = tank_pf
    model = KoopmanNemytskii().fit(_gappy_data(p, f), family=f)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TrustWarning)
        mean = synthesize(model, f, COST, X0, objective="mean", n_candidates=64)
        upper = synthesize(model, f, COST, X0, n_candidates=64)
    assert mean.params[0] > 0.9                        # the mean's answer sits in the gap ...
    assert upper.params[0] < 0.4                       # ... the bound's where the data are
    t_mean, t_upper = (float(true_costs(p, f, COST, r.params[None], X0).mean()) for r in (mean, upper))
    assert t_upper < t_mean - 5.0                       # 19.5 against 25.0 on the plant
    assert mean.predicted_cost < t_mean - 5.0           # the mean was fooled by the gap
    assert upper.objective == "upper" and mean.objective == "mean" and mean.upper_bound is None
    assert upper.upper_bound == pytest.approx(upper.predicted_cost + 1.2815515655446004 * upper.predicted_std)
    # what the bound gave up is stated: the law it chose is predicted to cost more than the cheapest it
    # screened, which is at most the mean's answer (one of the screened laws)
    said = [w for w in upper.diagnostics.warnings if w.startswith("the upper bound chose")]
    assert len(said) == 1 and not any(w.startswith("the upper bound chose") for w in mean.diagnostics.warnings)
    chosen, cheapest = (float(x) for x in re.search(r"\(([\d.e+-]+) against ([\d.e+-]+);", said[0]).groups())
    assert chosen == pytest.approx(upper.predicted_cost, rel=5e-4)                # printed to 4 digits
    assert cheapest <= mean.predicted_cost * (1 + 5e-4) and chosen > 1.05 * cheapest
    assert any("about the cheaper law" in r for r in upper.diagnostics.remedies)


def test_a_law_that_is_not_vouched_for_names_a_remedy(tank_pf):
    p, f = tank_pf
    model = KoopmanNemytskii().fit(_gappy_data(p, f), family=f)
    with pytest.warns(TrustWarning, match="remedy"):
        res = synthesize(model, f, COST, X0, objective="mean", n_candidates=64)
    assert any("more snapshots in the policy box" in r for r in res.diagnostics.remedies)
    assert any("validation=sample_trajectories" in r for r in res.diagnostics.remedies)
    assert "remedy:" in res.diagnostics.summary()


class CountingPlant:
    """A plant-like rig that counts every transition it is asked for."""

    def __init__(self, plant):
        self.plant, self.rows = plant, 0
        self.x_bounds, self.a_bounds = plant.x_bounds, plant.a_bounds
        self.n_states, self.n_actions, self.name = plant.n_states, plant.n_actions, "counting"

    def step(self, x, a):
        x = np.atleast_2d(x)
        self.rows += x.shape[0]
        return self.plant.step(x, a)


@pytest.mark.parametrize("budget", [777])
def test_refine_synthesis_respects_its_budget_exactly(tank_pf, budget):
    from kncontrol.synthesis.adaptive import _plan, check_states

    p, f = tank_pf
    rig = CountingPlant(p)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = refine_synthesis(rig, f, COST, X0, budget=budget, rounds=2, n_candidates=32, progress=False)
    n_val, L_val, n_c, steps, m0, rounds, _ = _plan(budget, COST.horizon, X0.shape[0], f.n_params, 2)
    assert rig.rows <= budget
    assert rig.rows == res.rounds[-1].n_snapshots
    # nothing is left but the price of a check skipped as a repeat of one already run
    assert rig.rows >= budget - n_c * steps
    assert len(res.rounds) == 3 and res.rounds[0].n_snapshots < res.rounds[1].n_snapshots
    # round 0 minimises the upper bound over the whole box; the trust-region rounds, whose answers the plant
    # checks, minimise the mean and fit no cost ensemble
    assert res.rounds[0].predicted_std is not None and res.rounds[0].upper_bound is not None
    assert all(r.predicted_std is None and r.upper_bound is None for r in res.rounds[1:])
    checked = res.rounds[-1].checked
    assert checked[0].label == "centre" and np.array_equal(checked[0].params, f.bounds.mean(axis=1))
    # every check ran the whole horizon from the same check states: its measured cost is the true
    # cost of the policy from those states, computed here independently on the plant
    rows_c, w = check_states(X0, n_c)
    Xc = X0[rows_c]
    assert steps == COST.horizon and np.array_equal(res.rounds[-1].check_states, Xc)
    assert np.array_equal(res.rounds[-1].check_weights, w) and w.sum() == pytest.approx(1.0, abs=1e-15)
    for c in checked:
        ref = true_costs(p, f, COST, c.params[None], Xc)[0] @ w      # the shares of x0 the states stand for
        assert c.measured_cost == pytest.approx(ref, rel=1e-12)
        assert c.corrected_cost == pytest.approx(c.predicted_cost + c.measured_error, rel=1e-12)
    # the answer is one of the checked policies: the smallest corrected cost where the model predicted
    # every check within 20% before that check's orbits joined its data, else the smallest measured cost
    within = all(abs(c.predicted_cost_before_check - c.measured_cost) <= 0.2 * c.measured_cost
                 for c in checked)
    key = "corrected_cost" if within else "measured_cost"
    assert res.rounds[-1].chosen_by == key.split("_")[0]
    # a TrustWarning comes from the refinement itself exactly when the measured costs ranked the laws
    ours = [w for w in caught if issubclass(w.category, TrustWarning) and str(w.message).startswith("refine_")]
    assert len(ours) == (0 if within else 1)
    assert not [w for w in caught if issubclass(w.category, TrustWarning) and str(w.message).startswith("synth")]
    np.testing.assert_array_equal(res.params, min(checked, key=lambda c: getattr(c, key)).params)


def test_refine_synthesis_warns_when_its_checks_contradict_the_model(tank_pf):
    """A model template with a ridge so large that it predicts a fraction of the cost: the checks see it."""
    p, f = tank_pf
    biased = KoopmanNemytskii(scales="fixed", regularization=10.0)
    with pytest.warns(TrustWarning, match="off by .* on the plant's check orbits"):
        res = refine_synthesis(p, f, COST, X0, budget=777, rounds=1, n_candidates=32, progress=False, model=biased)
    checked = res.rounds[-1].checked
    chosen = next(c for c in checked if np.array_equal(c.params, res.params))
    assert abs(chosen.measured_error) > 0.2 * chosen.measured_cost
    # a model that far off does not rank the checks: their measured costs do
    assert res.rounds[-1].chosen_by == "measured"
    assert chosen.measured_cost == min(c.measured_cost for c in checked)


def _check(measured, before, params=0.0):
    from kncontrol.synthesis.adaptive import _Check

    return _Check(np.array([params]), np.array([measured]), 10, "round", np.array([1.0]), before)


def test_checks_are_ranked_by_the_model_only_where_it_predicted_them_out_of_sample():
    """The final model has been fitted on the check orbits, so it matches them in sample (rows[2] equals the
    measurement below) while its corrected costs put the worse law first; only the predictions made before
    each check may let it rank them."""
    from kncontrol.synthesis.adaptive import _ranking

    rows = [(5.0, 5.0, 10.0), (9.0, 9.0, 8.0)]          # (corrected, over x0, on the check states), final model
    fooled = [_check(10.0, 10.5, 0.0), _check(8.0, 2.0, 1.0)]    # the second was predicted 75% off beforehand
    key, by = _ranking(rows, fooled, 0.2)
    assert by == "measured" and key.tolist() == [10.0, 8.0] and int(np.argmin(key)) == 1
    vouched = [_check(10.0, 10.5, 0.0), _check(8.0, 8.9, 1.0)]   # 5% and 11.25% off: within 20%
    key, by = _ranking(rows, vouched, 0.2)
    assert by == "corrected" and key.tolist() == [5.0, 9.0]
    diverged = [_check(np.inf, 3.0, 0.0), _check(8.0, 8.0, 1.0)]
    key, by = _ranking(rows, diverged, 0.2)
    assert by == "measured" and key.tolist() == [np.inf, 8.0]


def test_mean_without_confidence_fits_no_ensemble_and_keeps_the_law(tank_pf):
    p, f = tank_pf
    data = sample_snapshots(p, f, 300, seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TrustWarning)
        bare = KoopmanNemytskii().fit(data, family=f)
        res = synthesize(bare, f, COST, X0, objective="mean", confidence=None, n_candidates=64)
        assert not bare.__dict__.get("cost_ensembles_")                   # no member was fitted
        stated = synthesize(KoopmanNemytskii().fit(data, family=f), f, COST, X0, objective="mean",
                            n_candidates=64)
    np.testing.assert_array_equal(res.params, stated.params)
    assert res.predicted_cost == stated.predicted_cost
    assert res.predicted_std is None and stated.predicted_std is not None and res.confidence is None
    with pytest.raises(ValueError, match="confidence=None states no uncertainty.*got objective='upper'"):
        synthesize(bare, f, COST, X0, confidence=None, n_candidates=64)


def test_refine_synthesis_refuses_a_budget_too_small(tank_pf):
    p, f = tank_pf
    with pytest.raises(ValueError, match="budget=100 is too small"):
        refine_synthesis(p, f, COST, X0, budget=100)
    with pytest.raises(ValueError, match="budget"):
        refine_synthesis(p, f, COST, X0, budget=0)


def test_selection_extends_past_the_grid_with_validation_and_records_it(tank_pf):
    p, f = tank_pf
    data = sample_snapshots(p, f, 200, seed=5)
    val = sample_trajectories(p, f, n_orbits=8, steps=10, seed=6)
    grid = (0.25, 0.5)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SelectionEdgeWarning)
        loo = KoopmanNemytskii(scale_factors=grid).fit(data, family=f)
        ms = KoopmanNemytskii(scale_factors=grid).fit(data, family=f, validation=val)
    loo_edges = {e["parameter"]: e for e in loo.fit_info_.grid_edges}
    # leave-one-out sits on the grid's upper end and is not extended: every scale tried is on the grid
    assert loo_edges["state_scale"]["end"] == "upper" and loo_edges["state_scale"]["extensions"] == 0
    ms_edges = {e["parameter"]: e for e in ms.fit_info_.grid_edges if e["parameter"].endswith("scale")}
    assert ms_edges, "the multi-step choice on a two-point grid should sit on an end"
    for e in ms_edges.values():
        assert e["extensions"] >= 1
    tried = {row["state_scale"] for row in ms.fit_info_.selection} | {row["input_scale"] for row in
                                                                      ms.fit_info_.selection}
    assert len(tried) > len({row["state_scale"] for row in loo.fit_info_.selection} |
                            {row["input_scale"] for row in loo.fit_info_.selection})


def test_return_std_bad_input(tank_pf):
    p, f = tank_pf
    model = KoopmanNemytskii().fit(sample_snapshots(p, f, 60, seed=0), family=f)
    with pytest.raises(TypeError, match="return_std must be True or False"):
        model.evaluate(COST, [[0.0]], X0, return_std="yes")
    with pytest.raises(ValueError, match="return_std=True takes the default"):
        model.evaluate(COST, [[0.0]], X0, return_std=True, method="reference")
    with pytest.raises(ValueError, match="objective must be one of"):
        synthesize(model, f, COST, X0, objective="median")
    with pytest.raises(ValueError, match="confidence must be in"):
        synthesize(model, f, COST, X0, confidence=0.4)
