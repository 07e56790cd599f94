"""The declared argument checks of the free functions: ``kncontrol._params.declare_params``.

The decorator itself on planted functions (each failure's exception type and whole message, defaults
checked, the signature kept), then every decorated public function: its table is the one its module
declares, and a bad argument is refused before the body runs (the body would have refused another
argument first, with another error).
"""
from __future__ import annotations

import inspect
import warnings

import numpy as np
import pytest

from kncontrol import (InputStateKoopman, KoopmanNemytskii, QuadraticCost, best_in_family, kernel_sos_minimize,
                       refine_synthesis, sample_open_loop, sample_snapshots, sample_trajectories, synthesize)
from kncontrol._params import Interval, Keywords, Options, check_arguments, declare_params

TABLE = {
    "n": [Interval(int, 0, None, closed="neither")],
    "rate": [Interval(float, 0, 1, closed="neither")],
    "nu": [None, Options(("auto",)), Interval(float, 0, None, closed="left")],
    "method": [Options(("fast", "exact"))],
    "flag": ["boolean"],
    "options": [Keywords("planted")],
}


def _planted(n, rate=0.5, nu=None, method="fast", flag=True, options=None):
    """A planted function: it counts its calls."""
    _planted.calls += 1
    return n


_planted.calls = 0
planted = declare_params(TABLE)(_planted)


@pytest.mark.parametrize("kwargs, exc, message", [
    ({"n": 2.5}, TypeError, "_planted: n must be an integer; got 2.5"),
    ({"n": True}, TypeError, "_planted: n must be an integer; got True"),
    ({"n": "3"}, TypeError, "_planted: n must be an integer; got '3'"),
    ({"n": 0}, ValueError, "_planted: n must be > 0; got 0"),
    ({"n": np.int64(-2)}, ValueError, "_planted: n must be > 0; got np.int64(-2)"),
    ({"n": 1, "rate": 1.0}, ValueError, "_planted: rate must be in (0, 1); got 1.0"),
    ({"n": 1, "rate": float("nan")}, ValueError, "_planted: rate must be finite; got nan"),
    ({"n": 1, "rate": 1j}, TypeError, "_planted: rate must be a number; got 1j"),
    ({"n": 1, "nu": -1.0}, ValueError, "_planted: nu must be >= 0; got -1.0"),
    ({"n": 1, "nu": "big"}, ValueError, "_planted: nu must be None, 'auto' or a number >= 0; got 'big'"),
    ({"n": 1, "nu": [1.0]}, TypeError, "_planted: nu must be None, 'auto' or a number; got [1.0]"),
    ({"n": 1, "method": "slow"}, ValueError, "_planted: method must be one of ('fast', 'exact'); got 'slow'"),
    ({"n": 1, "method": 3}, TypeError, "_planted: method must be one of ('fast', 'exact'); got 3"),
    ({"n": 1, "flag": 1}, TypeError, "_planted: flag must be True or False; got 1"),
    ({"n": 1, "options": "x"}, TypeError, "_planted: options must be a dict of planted keywords; got str"),
])
def test_each_failure_raises_the_builtin_and_names_function_argument_expected_and_got(kwargs, exc, message):
    before = _planted.calls
    with pytest.raises(exc) as info:
        planted(**kwargs)
    assert type(info.value) is exc and str(info.value) == message
    assert _planted.calls == before                         # the body never ran


def test_valid_arguments_reach_the_body_unchanged():
    before = _planted.calls
    assert planted(np.int64(3), rate=np.float32(0.25), nu="auto", method="exact", flag=np.True_, options={"a": 1}) == 3
    assert planted(1, nu=0.0, options=None) == 1
    assert _planted.calls == before + 2


def test_defaults_are_checked_too():
    def g(n=0, method="fast"):
        return n

    checked = declare_params({"n": TABLE["n"], "method": TABLE["method"]})(g)
    with pytest.raises(ValueError) as info:
        checked()
    assert str(info.value) == "g: n must be > 0; got 0"
    assert checked(4) == 4


def test_the_wrapper_keeps_signature_doc_name_and_wrapped():
    assert inspect.signature(planted) == inspect.signature(_planted)
    assert planted.__wrapped__ is _planted
    assert planted.__doc__ == _planted.__doc__ and planted.__name__ == "_planted"
    assert planted.__module__ == __name__
    assert dict(planted._parameter_constraints) == TABLE
    with pytest.raises(TypeError):
        planted._parameter_constraints["n"] = []            # read-only


def test_a_call_that_does_not_bind_raises_pythons_own_type_error():
    """An unknown keyword or a missing argument: the very ``TypeError`` the undecorated function raises."""
    for args, kwargs in (((1,), {"frobnicate": 2}), ((), {}), ((1, 0.5, None, "fast", True, None, 7), {})):
        with pytest.raises(TypeError) as plain:
            _planted(*args, **kwargs)
        with pytest.raises(TypeError) as checked:
            planted(*args, **kwargs)
        assert str(checked.value) == str(plain.value)


def test_a_method_is_named_by_the_class_of_its_instance():
    class Base:
        @declare_params({"k": [Interval(int, 0, None, closed="neither")]})
        def run(self, k=1):
            return k

    class Child(Base):
        pass

    assert Child().run(2) == 2
    with pytest.raises(ValueError) as info:
        Child().run(k=-1)
    assert str(info.value) == "Child.run: k must be > 0; got -1"


def test_coding_errors_in_a_table_fail_at_decoration():
    with pytest.raises(TypeError, match=r"has no parameter\(s\) \['m'\]"):
        declare_params({"m": ["boolean"]})(_planted)
    with pytest.raises(TypeError, match="unknown parameter constraint"):
        declare_params({"n": ["an integer"]})(_planted)


def test_check_arguments_without_a_caller_and_the_constraint_kinds():
    with pytest.raises(TypeError) as info:
        check_arguments({"cost": [QuadraticCost]}, {"cost": {"Q": 1}})
    assert str(info.value) == "cost must be a QuadraticCost; got dict"
    check_arguments({"cost": [QuadraticCost]}, {"other": 1})          # undeclared: not checked
    assert Options(("l-bfgs-b", "powell"), ignore_case=True).accepts("L-BFGS-B")
    assert not Options(("l-bfgs-b", "powell")).accepts("L-BFGS-B")
    assert Keywords("x").accepts(None) and Keywords("x").accepts({}) and not Keywords("x").accepts([("a", 1)])


def test_a_warning_under_a_decorated_function_names_the_callers_line():
    """The wrapper is one more frame: the library's warnings count their stack level to the first frame
    outside ``kncontrol`` (``find_stack_level``), so this file is named, not ``_params.py``."""
    u = np.linspace(-1.0, 1.0, 12)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        line = inspect.currentframe().f_lineno + 1
        kernel_sos_minimize(u, np.sin(9 * u), nu=50.0, max_iter=5)      # a given nu too large: success False
    mine = [w for w in caught if issubclass(w.category, RuntimeWarning) and "kernel_sos_minimize" in str(w.message)]
    assert mine and {(w.filename, w.lineno) for w in mine} == {(__file__, line)}


# ------------------------------------------------------------------ the decorated public functions
COST = QuadraticCost.create(1, 1, horizon=3)
# (function, its module's declared table, a call with one bad argument and other arguments the body would
# refuse first, the exception, its message)
DECORATED = [
    (synthesize, "kncontrol.synthesis.synthesis_steps:SYNTHESIZE_CONSTRAINTS",
     lambda: synthesize(object(), object(), COST, None, optimizer="cma"), ValueError,
     "synthesize: optimizer must be one of ('kernel-sos', 'best-sample'); got 'cma'"),
    (kernel_sos_minimize, "kncontrol.optimize.kernel_sos:SOS_CONSTRAINTS",
     lambda: kernel_sos_minimize(None, None, lam=0.0), ValueError, "kernel_sos_minimize: lam must be > 0; got 0.0"),
    (best_in_family, "kncontrol.synthesis.family_optimum:FAMILY_OPTIMUM_CONSTRAINTS",
     lambda: best_in_family(None, None, None, None, n_starts=1.5), TypeError,
     "best_in_family: n_starts must be an integer; got 1.5"),
    (refine_synthesis, "kncontrol.synthesis.refinement:REFINE_CONSTRAINTS",
     lambda: refine_synthesis(None, None, COST, None, shrink=1.5), ValueError,
     "refine_synthesis: shrink must be in (0, 1); got 1.5"),
    (sample_snapshots, "kncontrol.data.snapshots:SAMPLER_CONSTRAINTS",
     lambda: sample_snapshots(None, None, 10, method="lhs"), ValueError,
     "sample_snapshots: method must be one of ('uniform', 'sobol', 'halton', 'grid'); got 'lhs'"),
    (sample_trajectories, "kncontrol.data.snapshots:SAMPLER_CONSTRAINTS",
     lambda: sample_trajectories(None, None, 3, 2.5), TypeError, "sample_trajectories: steps must be an integer; got 2.5"),
    (sample_open_loop, "kncontrol.data.snapshots:SAMPLER_CONSTRAINTS",
     lambda: sample_open_loop(None, 0), ValueError, "sample_open_loop: n must be > 0; got 0"),
    (KoopmanNemytskii.evaluate, "kncontrol.learning.evaluation_args:EVALUATE_CONSTRAINTS",
     lambda: KoopmanNemytskii().evaluate(COST, None, None, formulation="koopman"), ValueError,
     "KoopmanNemytskii.evaluate: formulation must be one of ('auto', 'lifted', 'relift'); got 'koopman'"),
    (InputStateKoopman.evaluate, "kncontrol.learning.evaluation_args:EVALUATE_CONSTRAINTS",
     lambda: InputStateKoopman().evaluate(COST, None, None, batch_size=True), TypeError,
     "InputStateKoopman.evaluate: batch_size must be None or an integer; got True"),
]


@pytest.mark.parametrize("fn, table, call, exc, message", DECORATED, ids=[r[0].__qualname__ for r in DECORATED])
def test_every_decorated_function_declares_its_table_and_checks_it_first(fn, table, call, exc, message):
    import importlib

    module, name = table.split(":")
    declared = getattr(importlib.import_module(module), name)
    own = dict(fn._parameter_constraints)
    assert own and all(own[k] is declared[k] for k in own)          # the module's table (or its part)
    assert set(own) <= set(inspect.signature(fn.__wrapped__).parameters)
    assert inspect.signature(fn) == inspect.signature(fn.__wrapped__)
    with pytest.raises(exc) as info:
        call()
    assert type(info.value) is exc and str(info.value) == message
