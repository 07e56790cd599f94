"""ExplicitController's one-state path (the law's Python translation) against CasADi; its checks and stats.

The translation runs the CasADi Function's instructions in CasADi's order on IEEE
doubles and calls the same C library for elementary functions, so one-state results
must equal the CasADi Function's bit for bit (``assert_array_equal``). Where another
evaluation order is compared (batches through the basis, NumPy), the tolerance is the
rounding bound of the sum: two recursive sums of ``p`` rounded terms ``c_j`` differ by at
most ``2 gamma_{p-1} sum |c_j|``, ``gamma_k = k u / (1 - k u)``, ``u = eps / 2``.
"""
import json
import math
import timeit

import casadi as ca
import numpy as np
import pytest

from kncontrol import ExplicitController, PolicyFamily
from kncontrol.policies import LawStats
from kncontrol.policies.pycode import MAX_INSTRUCTIONS, SUPPORTED_OPS, python_law
from kncontrol.protocols import Controller, ControllerStats
from models import cstr, tank

U = np.finfo(float).eps / 2
V_STAR = [-0.502, 0.0654, -0.506]


def gamma(k):
    return k * U / (1 - k * U)


def casadi_one(c, x):
    """The exported CasADi Function on one state, DM in and out (the reference)."""
    return np.asarray(c.to_casadi()(np.asarray(x, float)), dtype=float).ravel()


def rich_families(chunk=10):
    """Dictionary families that together use every operation the translation supports."""
    x = ca.SX.sym("x", 2)
    a, b = x[0], x[1]
    basis = [ca.exp(a), ca.log(1 + b ** 2), ca.sqrt(2 + a), ca.fabs(a) ** 2.5, (2 + b) ** a,
             ca.sin(a), ca.cos(b), ca.tan(a / 2), ca.asin(a / 2), ca.acos(b / 2), ca.atan(a), ca.sinh(a),
             ca.cosh(b), ca.tanh(3 * a), ca.asinh(b), ca.acosh(2 + b ** 2), ca.atanh(a / 2), ca.erf(b),
             ca.log1p(a ** 2), ca.expm1(b), ca.atan2(a, b), ca.fmod(a, 0.3), ca.copysign(a, b), ca.sign(b),
             ca.floor(4 * a), ca.ceil(4 * b), ca.fmin(a, b), ca.fmax(a, b), ca.if_else(a < b, a, 0),
             a <= b, a == b, a != b, ca.logic_and(a < 0, b > 0), ca.logic_or(a > 0.5, b < -0.5),
             ca.logic_not(a > 0), ca.exp(1 / (3 + a)), ca.sin(-b), 2 * a, a - b, a * b / (2 - b)]
    return [PolicyFamily.dictionary(x, basis[i:i + chunk], [(-2, 2)] * len(basis[i:i + chunk]), name=f"rich-{i}")
            for i in range(0, len(basis), chunk)]


def laws():
    """(controller, state sampler) pairs: smooth, rational, saturated, multi-action, every op."""
    rng_v = np.random.default_rng(7)
    K = np.array([[-0.5, 0.1, 2.0], [0.2, -1.0, 0.7]])
    rich = rich_families()
    return {
        "cstr-3": (cstr.policy_family(3).fixed(V_STAR), (-1.0, 1.0, 2)),
        "linear, gains exactly 1 and 0": (PolicyFamily.linear(2, [(-2, 2)] * 2).fixed([1.0, 0.0]), (-1.0, 1.0, 2)),
        "tank tanh": (tank.policy_family().fixed([0.3]), (-2.0, 2.0, 1)),
        "saturated linear": (PolicyFamily.linear(2, [(-10, 10)] * 2, saturation=[(-1, 1)]).fixed([4.0, -3.0]),
                             (-1.0, 1.0, 2)),
        "saturated 2 actions": (PolicyFamily.linear_around(K, 0.25, saturation=[(-0.5, 0.5)] * 2).fixed(K.ravel()),
                                (-1.0, 1.0, 3)),
        **{f"every op, part {i}": (f.fixed(rng_v.uniform(-2, 2, f.n_params)), (-0.9, 0.9, 2))
           for i, f in enumerate(rich)},
    }


def states(spec, n, seed):
    lo, hi, dim = spec
    return np.random.default_rng(seed).uniform(lo, hi, (n, dim))


@pytest.mark.parametrize("key", list(laws()))
def test_one_state_is_bit_for_bit_the_casadi_function(key):
    c, spec = laws()[key]
    assert c.evaluator_used == "python"
    v = c.params
    for x in states(spec, 300, seed=1):
        a = c(x)
        assert a.shape == (c.n_actions,) and a.dtype == np.float64
        np.testing.assert_array_equal(a, casadi_one(c, x))
        # and the family's Function with v as an input (what the translation was made from)
        np.testing.assert_array_equal(a, np.asarray(c.family.function(x, v), dtype=float).ravel())
    # the same through evaluator="casadi" (the buffered CasADi call)
    slow = ExplicitController(c.family, v, evaluator="casadi")
    assert slow.evaluator_used == "casadi"
    for x in states(spec, 50, seed=2):
        np.testing.assert_array_equal(c(x), slow(x))


def test_the_rich_families_use_every_supported_operation():
    used = set()
    for fam in rich_families():
        f = fam.function
        assert f.n_instructions() <= MAX_INSTRUCTIONS and python_law(f) is not None
        used |= {f.instruction_id(k) for k in range(f.n_instructions())}
    assert SUPPORTED_OPS - used == set(), sorted(SUPPORTED_OPS - used)


def test_saturation_against_the_closed_form_on_both_bounds():
    c, spec = laws()["saturated linear"]
    X = states(spec, 400, seed=3)
    ref = np.clip(4.0 * X[:, 0] - 3.0 * X[:, 1], -1.0, 1.0)    # elementwise: CasADi's order of operations
    one = np.array([c(x)[0] for x in X])
    np.testing.assert_array_equal(one, ref)
    assert (ref == -1).sum() > 50 and (ref == 1).sum() > 50 and (np.abs(ref) < 1).sum() > 50
    np.testing.assert_array_equal(c(X)[:, 0], ref)              # the batch path (mapped Function)


def test_two_action_saturation_against_the_closed_form():
    c, spec = laws()["saturated 2 actions"]
    K = c.params.reshape(2, 3)
    for x in states(spec, 200, seed=4):
        raw = np.array([(K[i, 0] * x[0] + K[i, 1] * x[1]) + K[i, 2] * x[2] for i in range(2)])
        np.testing.assert_array_equal(c(x), np.clip(raw, -0.5, 0.5))


def test_fmin_fmax_ties_and_signed_zeros_as_casadi():
    x, v = ca.SX.sym("x", 2), ca.SX.sym("v", 1)
    expr = ca.vertcat(ca.fmin(x[0], x[1]), ca.fmax(x[0], x[1]), v[0] * ca.sign(x[0]), ca.fmin(x[1], x[0]))
    fam = PolicyFamily(x, v, expr, [(-2, 2)], name="ties")
    c = fam.fixed([1.0])
    signs = set()
    for s in ([-0.0, 0.0], [0.0, -0.0], [-0.0, -0.0], [0.0, 0.0]):
        a, ref = c(np.array(s)), np.asarray(fam.function(s, [1.0]), dtype=float).ravel()
        np.testing.assert_array_equal(a, ref)
        assert np.signbit(a).tolist() == np.signbit(ref).tolist()
        signs |= set(np.signbit(a).tolist())
    assert signs == {True, False}                 # both signs of zero occur: the check has teeth


def test_batch_against_the_casadi_function_within_the_rounding_of_the_sum():
    c, spec = laws()["cstr-3"]
    X = states(spec, 500, seed=5)
    A = c(X)
    assert A.shape == (500, 1)
    ref = np.asarray(c.to_casadi().map(500)(X.T), dtype=float).ravel()
    terms = np.abs(np.column_stack([X[:, 0], X[:, 1], 3 * X[:, 0] / (3 + 2 * X[:, 0])]) * V_STAR)
    tol = 2 * gamma(2) * terms.sum(axis=1)                     # p = 3 terms
    assert np.all(np.abs(A[:, 0] - ref) <= tol)
    one = np.array([c(x)[0] for x in X])
    assert np.all(np.abs(one - A[:, 0]) <= tol)


@pytest.mark.parametrize("basis, x, expect", [
    (lambda a: 1 / a, 0.0, math.inf),            # ZeroDivisionError in Python, inf in CasADi
    (lambda a: ca.log(a), 0.0, -math.inf),       # ValueError (domain) in Python
    (lambda a: ca.exp(a), 800.0, math.inf),      # OverflowError in Python
    (lambda a: ca.sqrt(a), -1.0, math.nan),      # ValueError (domain)
])
def test_arithmetic_exceptions_give_casadis_inf_and_nan(basis, x, expect):
    s = ca.SX.sym("x", 1)
    c = PolicyFamily.dictionary(s, [basis(s[0])], [(-1, 1)], name="edge").fixed([0.5])
    assert c.evaluator_used == "python"
    a, ref = c(np.array([x])), casadi_one(c, [x])
    np.testing.assert_array_equal(a, ref)
    np.testing.assert_array_equal(a, [0.5 * expect])
    assert c.stats.steps == 1


def test_large_or_untranslatable_laws_use_the_buffered_casadi_call():
    big = PolicyFamily.linear(12, [(-1, 1)] * 96, n_actions=8)
    assert big.function.n_instructions() > MAX_INSTRUCTIONS
    K = np.random.default_rng(6).uniform(-1, 1, (8, 12))
    c = big.fixed(K.ravel())
    assert c.evaluator_used == "casadi"
    for x in np.random.default_rng(8).uniform(-1, 1, (20, 12)):
        a = c(x)
        np.testing.assert_array_equal(a, casadi_one(c, x))
        assert np.all(np.abs(a - K @ x) <= 2 * gamma(11) * np.abs(K) @ np.abs(x))
    s = ca.SX.sym("x", 2)
    rem = PolicyFamily.dictionary(s, [ca.remainder(s[0], 0.3), s[1]], [(-1, 1)] * 2).fixed([0.5, 0.25])
    assert rem.evaluator_used == "casadi"
    x = np.array([0.7, -0.2])
    np.testing.assert_allclose(rem(x), [0.5 * math.remainder(0.7, 0.3) + 0.25 * -0.2], rtol=0, atol=4 * U)


def test_cheap_checks_still_name_the_argument():
    c = cstr.policy_family(3).fixed(V_STAR)
    with pytest.raises(ValueError, match=r"x must be finite; it contains 1 NaN or inf entries"):
        c(np.array([0.1, np.nan]))
    with pytest.raises(ValueError, match=r"x must be finite; it contains 2 NaN or inf entries"):
        c(np.array([np.inf, -np.inf]))
    with pytest.raises(ValueError, match=r"x must have shape \(n, 2\) or \(2,\); got shape \(3,\)"):
        c(np.zeros(3))
    with pytest.raises(ValueError, match="expected 2 instead of 3"):
        c(np.zeros((4, 3)))
    with pytest.raises(TypeError, match="x must be real"):
        c(np.array([0.1 + 1j, 0.0]))
    assert c.stats.steps == 0                      # a refused call is not counted
    # lists and other dtypes take the general path: the same terms, summed through the basis (einsum)
    def terms(x0, x1):
        return [V_STAR[0] * x0, V_STAR[1] * x1, V_STAR[2] * (3 * x0 / (3 + 2 * x0))]

    for arg, (x0, x1) in (([0.1, -0.2], (0.1, -0.2)), (np.array([1, -2]), (1.0, -2.0))):
        c_j = terms(x0, x1)
        assert abs(c(arg)[0] - sum(c_j)) <= 2 * gamma(2) * sum(map(abs, c_j))
    # a strided float64 view takes the fast path: bit for bit
    view = np.array([[0.1, 9.0], [-0.2, 9.0]])[:, 0]
    np.testing.assert_array_equal(c(view), casadi_one(c, [0.1, -0.2]))


def test_controller_protocol_and_stats():
    c = cstr.policy_family(3).fixed(V_STAR, name="kn3")
    assert isinstance(c, Controller) and isinstance(c.stats, LawStats) and isinstance(c.stats, ControllerStats)
    assert (c.n_states, c.n_actions, c.name, c.supports_batch) == (2, 1, "kn3", True)
    X = states((-0.25, 0.25, 2), 5, seed=9)
    for x in X[:3]:
        c(x)
    c(X)
    c([0.1, 0.2])
    st = c.stats
    assert (st.steps, len(st), st.failures, st.fallbacks, st.iterations) == (5, 5, 0, 0, 0)
    assert [r["rows"] for r in st] == [1, 1, 1, 5, 1] and [r["step"] for r in st] == [0, 1, 2, 3, 4]
    assert st[-2]["success"] and st[-2]["fallback"] is None and math.isnan(st[0]["time_s"])
    assert math.isnan(st.median_time_s)
    d = json.loads(json.dumps(st.to_dict()))
    assert d["steps"] == 5 and d["states"] == 9 and d["batch_calls"] == 1 and d["median_time_s"] is None
    assert str(st) == "5 calls (1 batch, 9 states), no failure; times not recorded"
    rec = st.record(time_s=1e-3, success=False, fallback="zero", status="forced")
    assert st[-1] == rec and st.failures == 1 and st.fallbacks == 1 and st.fallback_counts() == {"zero": 1}
    c.reset()
    assert c.stats is st and st.steps == 0 and list(st) == [] and str(st) == "0 calls"
    np.testing.assert_array_equal(c(X[0]), casadi_one(c, X[0]))      # the translation survives reset()
    with pytest.raises(IndexError, match="out of range for 1 calls"):
        st[1]


def test_recorded_times():
    c = cstr.policy_family(3).fixed(V_STAR, record_times=True)
    X = states((-0.25, 0.25, 2), 4, seed=10)
    for x in X:
        c(x)
    c(X)
    t = c.stats.times_s
    assert t.shape == (5,) and np.all(np.isfinite(t)) and np.all(t > 0) and np.all(t < 1.0)
    assert c.stats.median_time_s == float(np.median(t)) and c.stats.max_time_s == float(t.max())
    assert c.stats[2]["time_s"] == t[2] and c.stats.to_dict()["median_time_s"] == float(np.median(t))


def test_options_and_read_only_params():
    fam = cstr.policy_family(3)
    c = fam.fixed(V_STAR)
    with pytest.raises(ValueError, match="read-only"):
        c.params[0] = 0.0
    with pytest.raises(TypeError, match=r"PolicyFamily.fixed got unexpected keyword argument\(s\) \['timed'\]"):
        fam.fixed(V_STAR, timed=True)
    with pytest.raises(ValueError, match=r"evaluator must be one of \['auto', 'casadi'\]; got 'fast'"):
        fam.fixed(V_STAR, evaluator="fast")
    with pytest.raises(TypeError, match="record_times must be True or False; got 1"):
        fam.fixed(V_STAR, record_times=1)


def test_one_state_call_is_within_twice_a_hand_written_numpy_evaluation():
    """The target: the Python call on one state <= 2x NumPy of the same law, timed interleaved."""
    c = cstr.policy_family(3).fixed(V_STAR)
    v = np.array(V_STAR)
    x = np.array([0.1, -0.2])

    def numpy_law():
        return v @ np.array([x[0], x[1], 3 * x[0] / (3 + 2 * x[0])])

    def law():
        return c(x)

    best = {"law": math.inf, "numpy": math.inf}
    for _ in range(7):                               # interleaved; the minimum is the least disturbed
        best["law"] = min(best["law"], timeit.timeit(law, number=5000))
        best["numpy"] = min(best["numpy"], timeit.timeit(numpy_law, number=5000))
    assert best["law"] <= 2 * best["numpy"], best
