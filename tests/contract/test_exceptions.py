"""One table of bad parameters and the exception each gives (after pykoop's tests/test_exceptions.py).

Every row: ``(callable, kwargs, exception type, message fragment)``. The exception must subclass a
built-in, and its message must name the argument and say what was expected.
"""
from __future__ import annotations

import numpy as np
import pytest

from kncontrol import (InputStateKoopman, KNControlError, KoopmanNemytskii, NotFittedError, PolicyFamily,
                       QuadraticCost, sample_open_loop, sample_snapshots, sample_trajectories, synthesize)
from kncontrol.kernels import LinearRadialKernel
from models import cstr

PLANT = cstr.plant()
FAMILY = cstr.policy_family(2)
DATA = sample_snapshots(PLANT, FAMILY, 60, method="sobol", seed=0)
OPEN = sample_open_loop(PLANT, 60, method="sobol", seed=0)
COST = QuadraticCost.create(2, 1, horizon=5)


def kn_fit(**params):
    return KoopmanNemytskii(**params).fit(DATA)


def is_fit(**params):
    return InputStateKoopman(**params).fit(OPEN)


def synth_unfitted(**kw):
    return synthesize(KoopmanNemytskii(), FAMILY, COST, np.zeros((2, 2)) + 0.1, **kw)


BAD = [
    # estimator constructor parameters, checked by the declared constraint table at fit
    (kn_fit, {"regularization": -1.0}, ValueError, "regularization must be 'auto' or a finite number >= 0; got -1.0"),
    (kn_fit, {"regularization": "big"}, ValueError, "regularization must be"),
    (kn_fit, {"regularization": None}, TypeError, "regularization must be"),
    (kn_fit, {"rank": 0}, ValueError, "rank must be None or a positive integer; got 0"),
    (kn_fit, {"rank": 2.5}, ValueError, "rank must be None or a positive integer"),
    (kn_fit, {"rank": True}, TypeError, "rank must be None or a positive integer; got bool True"),
    (kn_fit, {"scales": "paper"}, ValueError, "scales must be one of 'auto', 'sparsity', 'fixed'; got 'paper'"),
    (kn_fit, {"sparsity_target": 1.5}, ValueError, "sparsity_target must be in (0, 1); got 1.5"),
    (kn_fit, {"scale_factors": ()}, ValueError, "scale_factors must be a non-empty sequence of finite numbers > 0"),
    (kn_fit, {"scale_factors": "ab"}, TypeError, "scale_factors must be"),
    (kn_fit, {"regularization_grid": (-1.0,)}, ValueError, "regularization_grid must be a non-empty sequence of finite numbers >= 0"),
    (kn_fit, {"drop_origin": "yes"}, TypeError, "drop_origin must be True or False; got str 'yes'"),
    (kn_fit, {"selection": "best"}, ValueError, "selection must be one of 'auto', 'loo', 'multistep'"),
    (kn_fit, {"selection_subsample": 1}, ValueError, "selection_subsample must be an integer >= 2; got 1"),
    (kn_fit, {"seed": -1}, ValueError, "seed must be None or an integer >= 0; got -1"),
    (kn_fit, {"state_kernel": "wendland"}, TypeError,
     "state_kernel must be None, a RadialKernel or a LinearRadialKernel; got str 'wendland'"),
    (kn_fit, {"policy_kernel": 5}, TypeError, "policy_kernel must be None, a RadialKernel or a LinearRadialKernel"),
    (is_fit, {"action_kernel": LinearRadialKernel()}, TypeError, "action_kernel must be"),
    (is_fit, {"rank": 10}, TypeError, "InputStateKoopman: rank must be None; got int 10"),
    (is_fit, {"selection": "multistep"}, ValueError, "selection must be one of 'auto', 'loo'; got 'multistep'"),
    (is_fit, {"add_equilibrium": "yes"}, TypeError, "add_equilibrium must be"),
    # fit and evaluate arguments
    (lambda: KoopmanNemytskii().fit(OPEN), {}, ValueError, "KoopmanNemytskii needs closed-loop snapshots"),
    (lambda: InputStateKoopman().fit(DATA), {}, ValueError, "InputStateKoopman needs open-loop snapshots"),
    (lambda: KoopmanNemytskii().fit(DATA.x), {}, TypeError, "snapshots must be a kncontrol.Snapshots; got ndarray"),
    (lambda **kw: KoopmanNemytskii().fit(DATA, **kw), {"families": FAMILY}, TypeError, "families"),
    (lambda: KoopmanNemytskii().fit(DATA, family=cstr.policy_family(3)), {}, ValueError,
     "has 3 parameters and 2 states; the snapshots have 2 and 2"),
    (lambda: KoopmanNemytskii().fit(DATA, validation=DATA), {}, TypeError,
     "validation must be closed-loop trajectory Snapshots with an orbit index"),
    # unfitted use
    (lambda: KoopmanNemytskii().predict([[0.1, 0.1]], [[0.0, 0.0]]), {}, NotFittedError, "is not fitted yet"),
    (synth_unfitted, {}, NotFittedError, "this KoopmanNemytskii is not fitted yet"),
    # samplers
    (sample_snapshots, {"plant": PLANT, "family": FAMILY, "n": 0}, ValueError, "n must be"),
    (sample_snapshots, {"plant": PLANT, "family": FAMILY, "n": 10, "method": "lhs"}, ValueError, "method must be one of"),
    (sample_trajectories, {"plant": PLANT, "family": FAMILY, "n_orbits": 2, "steps": -1}, ValueError, "steps"),
    # empty, inverted or non-finite boxes
    (PolicyFamily.linear, {"n_states": 2, "bounds": [(1.0, -1.0), (0.0, 1.0)]}, ValueError, "bounds"),
    (PolicyFamily.linear, {"n_states": 2, "bounds": [(np.nan, 1.0), (0.0, 1.0)]}, ValueError, "bounds"),
    (QuadraticCost.create, {"n_states": 2, "n_actions": 1, "horizon": 0}, ValueError, "horizon"),
    (QuadraticCost.create, {"n_states": 2, "n_actions": 1, "Q": [[1.0, 2.0], [2.0, 1.0]]}, ValueError, "Q"),
]


@pytest.mark.parametrize("fn, kwargs, exc, fragment", BAD,
                         ids=[f"{i}-{getattr(r[0], '__name__', 'lambda')}-{'-'.join(r[1]) or r[3][:24]}"
                              for i, r in enumerate(BAD)])
def test_bad_parameter_raises_a_named_builtin_error(fn, kwargs, exc, fragment):
    with pytest.raises(exc) as info:
        fn(**kwargs)
    assert fragment in str(info.value), f"message {str(info.value)!r} lacks {fragment!r}"
    assert isinstance(info.value, (ValueError, TypeError, RuntimeError, KNControlError))


def test_unknown_keyword_arguments_are_errors_not_silence():
    with pytest.raises(TypeError, match="unexpected keyword argument 'regularisation'"):
        KoopmanNemytskii(regularisation=1e-6)
    with pytest.raises(TypeError, match="unexpected keyword argument 'rankk'"):
        InputStateKoopman(rankk=3)
    with pytest.raises(TypeError, match="unexpected keyword argument 'fmaily'"):
        KoopmanNemytskii().fit(DATA, fmaily=FAMILY)
