"""What a cost model says it can do (kncontrol.protocols.CostModel), the one argument check of both
``evaluate`` methods, and the warning category that replaces a message-text filter."""
import warnings

import numpy as np
import pytest

from kncontrol import (InputStateKoopman, KoopmanNemytskii, NonFiniteCostWarning, QuadraticCost, sample_open_loop,
                       sample_snapshots)
from kncontrol.kernels import RadialKernel
from kncontrol.learning._common import report_non_finite
from kncontrol.protocols import COST_MODEL_MEMBERS, CostModel, is_cost_model
from models import cstr, tank


@pytest.fixture(scope="module")
def models():
    p, f = tank.plant(), tank.policy_family()
    kn = KoopmanNemytskii(scales="fixed", regularization=1e-8,
                          policy_kernel=RadialKernel(k=2, scale=0.3)).fit(
        sample_snapshots(p, f, 120, method="sobol", seed=0), family=f)
    c = cstr.plant()
    ol = InputStateKoopman(scales="sparsity", regularization=1e-8).fit(sample_open_loop(c, 150, method="sobol", seed=0))
    return kn, f, ol, cstr.policy_family(2)


def test_both_operators_are_cost_models_and_say_what_they_are(models):
    kn, _, ol, _ = models
    for m in (kn, ol):
        assert is_cost_model(m) and isinstance(m, CostModel)
        assert all(hasattr(m, name) for name in COST_MODEL_MEMBERS)
    assert (kn.policy_indexed, ol.policy_indexed) == (True, False)
    assert kn.formulations == ol.formulations == ("lifted", "relift")
    assert (kn.predicts_cost_std, ol.predicts_cost_std) == (True, False)
    # an unfitted estimator's class is still a cost model (its fitted members raise NotFittedError when read)
    assert is_cost_model(KoopmanNemytskii()) and not is_cost_model(object())


def test_resolve_formulation_is_what_auto_runs(models):
    kn, f, ol, f2 = models
    cost = QuadraticCost.create(1, 1, horizon=6)
    V, X0 = np.array([[0.1], [-0.4]]), np.array([[1.0], [-1.2]])
    form = kn.resolve_formulation(6)
    assert form == kn.formulation_for(6)
    assert np.array_equal(kn.evaluate(cost, V, X0), kn.evaluate(cost, V, X0, formulation=form))
    cost2 = QuadraticCost.create(2, 1, horizon=6)
    V2, X02 = [[-0.5, 0.1]], [[0.2, -0.1]]
    assert ol.resolve_formulation(6) == "lifted"       # a dense fit forms the propagator
    assert np.array_equal(ol.evaluate(cost2, V2, X02, family=f2),
                          ol.evaluate(cost2, V2, X02, family=f2, formulation="lifted"))


def test_support_count_counts_the_policies_inside_the_kernel_radius(models):
    """Against a count by hand: data policies closer than the Wendland kernel's support radius."""
    kn, _, ol, _ = models
    scale = float(np.asarray(kn.input_kernel_.scale).ravel()[0])
    for v in (0.0, 0.37, -0.9, 5.0):
        hand = int(np.count_nonzero(np.abs(kn.W_[:, 0] - v) / scale < 1.0))
        assert kn.support_count([v]) == hand
    assert kn.support_count([5.0]) == 0                 # far outside the sampled policies
    with pytest.raises(ValueError, match="one policy parameter vector"):
        kn.support_count([[0.1], [0.2]])
    assert ol.support_count([0.1, 0.0]) is None and ol.spectral_radius([0.1, 0.0]) is None


@pytest.mark.parametrize("bad, exc, match", [
    (dict(formulation="exact"), ValueError, r"formulation must be one of \('auto', 'lifted', 'relift'\); got 'exact'"),
    (dict(action_cost="both"), ValueError, r"action_cost must be one of \('observable', 'plugin'\) or None"),
    (dict(method="fast"), ValueError, r"method must be one of"),
    (dict(batch_size=0), ValueError, r"batch_size"),
    (dict(cost="quadratic"), TypeError, r"cost must be a QuadraticCost; got str"),
])
def test_both_evaluate_methods_reject_the_same_bad_argument_the_same_way(models, bad, exc, match):
    kn, f, ol, f2 = models
    calls = [(kn, QuadraticCost.create(1, 1, horizon=4), [[0.1]], [[1.0]], f),
             (ol, QuadraticCost.create(2, 1, horizon=4), [[-0.5, 0.1]], [[0.2, -0.1]], f2)]
    for model, cost, V, X0, fam in calls:
        kw = dict(family=fam)
        kw.update({k: v for k, v in bad.items() if k != "cost"})
        with pytest.raises(exc, match=match):
            model.evaluate(bad.get("cost", cost), V, X0, **kw)


def test_non_finite_costs_warn_by_category_in_both_operators(models):
    kn, f, ol, f2 = models
    big = 1e200                                        # x0' Q x0 overflows: the cost is inf whatever the model
    for model, cost, V, X0, fam in ((kn, QuadraticCost.create(1, 1, horizon=3), [[0.1]], [[big], [1.0]], f),
                                    (ol, QuadraticCost.create(2, 1, horizon=3), [[-0.5, 0.1]],
                                     [[big, 0.0], [0.1, 0.1]], f2)):
        with pytest.warns(NonFiniteCostWarning, match=rf"{type(model).__name__}\.evaluate: 1 of 2 predicted costs"):
            with np.errstate(all="ignore"):
                J = model.evaluate(cost, V, X0, family=fam)
        assert not np.isfinite(J[0, 0]) and np.isfinite(J[0, 1])
    assert issubclass(NonFiniteCostWarning, RuntimeWarning)


def test_report_non_finite_leaves_the_values_and_is_silent_when_all_are_finite():
    J = np.array([[1.0, np.inf], [np.nan, 2.0]])
    with pytest.warns(NonFiniteCostWarning, match=r"Owner\.evaluate: 2 of 4 predicted costs are not finite \(the "
                                                  r"relift prediction"):
        out = report_non_finite(J, "relift", "Owner")
    assert out is J
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        report_non_finite(np.ones(3), "lifted")
