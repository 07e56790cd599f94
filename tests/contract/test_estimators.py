"""The estimator contract, parametrised over every estimator (after pykoop's tests/test_sklearn.py).

Each estimator: keyword-only ``__init__`` that only stores its arguments; ``get_params``/``set_params`` by
signature introspection; ``clone`` gives an equivalent estimator; one declared constraint table checked by
one validator at ``fit``; ``NotFittedError`` from every fitted-state method when unfitted; an informative
``repr``. Plus data that knows its origin: ``fit(snapshots)`` remembers the family the snapshots carry.
"""
from __future__ import annotations

import dataclasses
import inspect

import numpy as np
import pytest

from kncontrol import (InputStateKoopman, KoopmanNemytskii, NotFittedError, QuadraticCost, sample_open_loop,
                       sample_snapshots)
from kncontrol._params import ParamsMixin, clone
from kncontrol.kernels import LinearRadialKernel, RadialKernel
from models import cstr

PLANT = cstr.plant()
FAMILY = cstr.policy_family(2)
COST = QuadraticCost.create(2, 1, Q=1, R=1, Qf=3, horizon=6)
X0 = np.array([[0.1, -0.1], [-0.2, 0.15]])
V = np.array([[-0.3, 0.05], [-0.1, -0.2]])

# every estimator, with the data it learns from and a cheap, fully specified configuration
ESTIMATORS = {
    "KoopmanNemytskii": (KoopmanNemytskii, lambda: sample_snapshots(PLANT, FAMILY, 120, method="sobol", seed=0),
                         dict(scales="fixed", state_kernel=LinearRadialKernel(scale=0.6),
                              policy_kernel=RadialKernel(scale=1.5), regularization=1e-8)),
    "InputStateKoopman": (InputStateKoopman, lambda: sample_open_loop(PLANT, 120, method="sobol", seed=0),
                          dict(scales="fixed", state_kernel=LinearRadialKernel(scale=0.6),
                               action_kernel=RadialKernel(scale=1.5), regularization=1e-8)),
}
IDS = sorted(ESTIMATORS)


def _evaluate(model):
    return model.evaluate(COST, V, X0, family=FAMILY)


@pytest.fixture(scope="module", params=IDS)
def case(request):
    cls, data, params = ESTIMATORS[request.param]
    return cls, data(), params


def test_init_is_keyword_only_and_only_stores(case):
    cls, _, params = case
    sig = inspect.signature(cls.__init__)
    kinds = {p.kind for name, p in sig.parameters.items() if name != "self"}
    assert kinds == {inspect.Parameter.KEYWORD_ONLY}
    with pytest.raises(TypeError):
        cls(None)                                              # positional arguments are refused
    bad = cls(regularization=-1.0, scales="paper")             # stored, not checked, until fit
    assert bad.regularization == -1.0 and bad.scales == "paper"
    est = cls(**params)
    assert all(getattr(est, k) is v for k, v in params.items())


def test_get_params_is_the_signature_and_round_trips(case):
    cls, _, params = case
    est = cls(**params)
    names = [n for n in inspect.signature(cls.__init__).parameters if n != "self"]
    got = est.get_params()
    assert list(got) == names
    assert all(got[k] is v for k, v in params.items())
    other = cls().set_params(**got)
    assert other.get_params() == got
    with pytest.raises(ValueError, match="unknown parameter 'nonsense'"):
        est.set_params(nonsense=1)


def test_clone_fits_to_the_same_model(case):
    cls, data, params = case
    est = cls(**params).fit(data)
    twin = clone(est)
    assert not hasattr(twin, "n_samples_")                    # unfitted
    assert twin.get_params() == est.get_params()
    twin.fit(data)
    np.testing.assert_array_equal(twin.C_, est.C_)             # same operations, same numbers
    np.testing.assert_array_equal(_evaluate(twin), _evaluate(est))


@pytest.mark.parametrize("method, args", [
    ("predict", ([[0.1, 0.1]], [[0.0, 0.0]])), ("coefficients", ([[0.1, 0.1]], [[0.0, 0.0]])),
    ("evaluate", (COST, V, X0)),
])
def test_unfitted_estimator_raises_not_fitted(case, method, args):
    cls, _, params = case
    est = cls(**params)
    kwargs = {"family": FAMILY} if method == "evaluate" else {}
    if method != "evaluate" and cls is InputStateKoopman:
        args = (args[0], [[0.0]])
    with pytest.raises(NotFittedError, match=f"this {cls.__name__} is not fitted yet"):
        getattr(est, method)(*args, **kwargs)
    assert issubclass(NotFittedError, ValueError) and issubclass(NotFittedError, AttributeError)


def test_repr_shows_only_the_non_default_parameters(case):
    cls, _, _ = case
    assert repr(cls()) == f"{cls.__name__}()"
    assert repr(cls(seed=3, regularization=1e-6)) == f"{cls.__name__}(regularization=1e-06, seed=3)"


def test_both_operators_share_their_option_names():
    kn = set(inspect.signature(KoopmanNemytskii.__init__).parameters) - {"self", "policy_kernel"}
    isk = set(inspect.signature(InputStateKoopman.__init__).parameters) - {"self", "action_kernel",
                                                                          "add_equilibrium"}
    assert kn == isk
    ev_kn = list(inspect.signature(KoopmanNemytskii.evaluate).parameters)
    ev_is = list(inspect.signature(InputStateKoopman.evaluate).parameters)
    assert ev_kn == ev_is
    for cls in (KoopmanNemytskii, InputStateKoopman):
        assert issubclass(cls, ParamsMixin)


def test_method_names_are_shared_and_aliases_compute_the_same():
    cls, data, params = ESTIMATORS["KoopmanNemytskii"]
    kn = cls(**params).fit(data())
    np.testing.assert_array_equal(kn.evaluate(COST, V, X0, formulation="lifted", method="batched"),
                                  kn.evaluate(COST, V, X0, formulation="lifted", method="reduced"))
    np.testing.assert_array_equal(kn.evaluate(COST, V, X0, method="reference"),
                                  kn.evaluate(COST, V, X0, method="dense"))
    cls, data, params = ESTIMATORS["InputStateKoopman"]
    isk = cls(**params).fit(data())
    np.testing.assert_array_equal(isk.evaluate(COST, V, X0, family=FAMILY, method="reference"),
                                  isk.evaluate(COST, V, X0, family=FAMILY, method="loop"))


def test_fit_remembers_the_family_the_snapshots_carry():
    cls, data, params = ESTIMATORS["KoopmanNemytskii"]
    snaps = data()
    assert snaps.family is FAMILY
    model = cls(**params).fit(snaps)
    assert model.family_ is FAMILY
    np.testing.assert_array_equal(model.evaluate(COST, V, X0), model.evaluate(COST, V, X0, family=FAMILY))
    bare = cls(**params).fit(dataclasses.replace(snaps, family=None))
    with pytest.raises(ValueError, match="needs the policy family"):
        bare.evaluate(COST, V, X0)
