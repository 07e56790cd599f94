"""Bad input, fuzzed: every public entry point succeeds or raises a *named* error.

The contract (the reliability issue, part 3): a call either returns, or raises a
``ValueError``, a ``TypeError`` or one of the package's own errors
(:mod:`kncontrol._validation`: ``KNControlError``, ``NotFittedError``,
``SolverError``) whose message names the argument that was wrong. It never raises
``IndexError``, ``KeyError``, ``ZeroDivisionError``, ``numpy.linalg.LinAlgError``
(a ``ValueError`` subclass, refused explicitly), a raw CasADi ``RuntimeError``,
never casts complex input to real with only a ``ComplexWarning``, and never hangs
(each call runs under a ``SIGALRM`` limit of :data:`CALL_LIMIT_S`).

One table-driven harness:

* :func:`assert_named_error` runs one call and checks the contract.
* Every row of :data:`CASES` is an entry point with its valid keyword arguments and,
  per argument, a hypothesis strategy of bad values (wrong shapes, NaN/inf, empty
  arrays, inverted or zero-width boxes, strings, objects, complex, bool, unknown
  names, unknown keywords, unfitted estimators). Each example breaks one argument
  (or none: then the call must succeed), so the message must name *that* argument.
  ``Bad(must=True)`` values must be refused; ``must=False`` ones may also succeed.
* Rows whose failure lies in a module another engineer owns are ``xfail(strict=True)``
  with the file and function that must change; their inputs are listed exactly.

Expensive objects (fitted models, MPC controllers) are built once per module in
:func:`ctx`, on tiny data (m = 40). The number of examples tried per entry point
is printed at the end of the module (terminal summary, no ``-s`` needed) and, if
``KNCONTROL_FUZZ_COUNTS`` names a file, written there as JSON. Hypothesis runs derandomised
(no example database); ``KNCONTROL_FUZZ_SCALE=10`` multiplies every example budget for a deeper run.

The file-writing contract has its own tests at the end: corrupt controller files,
writes interrupted by ``KeyboardInterrupt`` or a full disk (``OSError(ENOSPC)``
raised in the middle of the write), and ``kncontrol compare cstr --out`` into a
folder that cannot be written (this machine runs the tests as root, for whom
``chmod`` does not stop writes: the folder is a path under a regular *file*, or
``os.access`` is monkeypatched to say "not writable").
"""
from __future__ import annotations

import collections
import contextlib
import errno
import io
import json
import os
import re
import signal
import string
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import casadi as ca
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import array_shapes, arrays

from kncontrol import (
    ExplicitController,
    InputStateKoopman,
    KNControlError,
    KoopmanNemytskii,
    Plant,
    PolicyFamily,
    QuadraticCost,
    kernel_sos_minimize,
    sample_open_loop,
    sample_snapshots,
    synthesize,
)
from kncontrol.kernels import (
    LinearRadialKernel,
    ProductKernel,
    RadialKernel,
    Wendland,
    kernel_from_dict,
    wendland_by_recursion,
)
from kncontrol.data.snapshots import Snapshots
from models import cstr, tank

# ===================================================================== the contract
ALLOWED = (ValueError, TypeError, KNControlError)
FORBIDDEN = (IndexError, KeyError, ZeroDivisionError, np.linalg.LinAlgError)
CALL_LIMIT_S = 20.0
# Examples per entry point are the table's numbers times this factor: KNCONTROL_FUZZ_SCALE=10 fuzzes
# ten times deeper (minutes); the default keeps the whole file near 25 s on one idle core.
FUZZ_SCALE = float(os.environ.get("KNCONTROL_FUZZ_SCALE", "1"))
COUNTS: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)


class Hang(BaseException):
    """A call ran longer than CALL_LIMIT_S (BaseException: library code cannot swallow it)."""


@contextlib.contextmanager
def _time_limit(seconds: float):
    def on_alarm(signum, frame):
        raise Hang(f"the call did not return within {seconds} s")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def _names_in(names, message: str) -> bool:
    """True if one of ``names`` occurs in ``message`` as a whole word (``x`` is not in ``expected``)."""
    return any(re.search(rf"(?<![A-Za-z0-9_]){re.escape(n)}(?![A-Za-z0-9_])", message) for n in names)


def assert_named_error(call, *args, arg_name=None, must_raise: bool = False, entry: str | None = None,
                       allow: tuple = (), **kwargs):
    """Run ``call(*args, **kwargs)`` and check the bad-input contract; return the result or the exception.

    ``arg_name`` (a name or a tuple of acceptable names) is the argument that was made
    bad; ``None`` means the input is valid and the call must succeed. A raised exception
    must be one of :data:`ALLOWED` (plus ``allow``), none of :data:`FORBIDDEN`, and name
    ``arg_name`` in its message. ``must_raise`` refuses success. A ``ComplexWarning``
    (complex input silently made real) is turned into an error, and so fails.
    """
    entry = entry or getattr(call, "__qualname__", repr(call))
    names = () if arg_name is None else ((arg_name,) if isinstance(arg_name, str) else tuple(arg_name))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            warnings.simplefilter("error", np.exceptions.ComplexWarning)
            with _time_limit(CALL_LIMIT_S):
                result = call(*args, **kwargs)
    except Hang:
        COUNTS[entry]["hang"] += 1
        pytest.fail(f"{entry}: no answer within {CALL_LIMIT_S} s for bad {names or 'no'} argument")
    except Exception as exc:  # noqa: BLE001 - classified below
        kind = type(exc).__name__
        COUNTS[entry][kind] += 1
        if isinstance(exc, FORBIDDEN):
            raise AssertionError(f"{entry} raised the forbidden {kind} for bad {names or 'no'} argument: "
                                 f"{exc}") from exc
        if not names:
            raise AssertionError(f"{entry} raised {kind} on valid input: {exc}") from exc
        if not isinstance(exc, ALLOWED + tuple(allow)):
            raise AssertionError(f"{entry} raised {kind} (not ValueError/TypeError/KNControlError) for bad "
                                 f"{names}: {exc}") from exc
        if not _names_in(names, str(exc)):
            raise AssertionError(f"{entry}: the {kind} for bad {names} does not name it: {exc}") from exc
        return exc
    COUNTS[entry]["ok"] += 1
    if must_raise:
        raise AssertionError(f"{entry} accepted the bad {names} without an error")
    return result


# ===================================================================== strategies
@dataclass(frozen=True, eq=False)
class Bad:
    """One bad value; ``must``: the call must refuse it; ``name``: the word the message must hold."""

    value: Any
    must: bool = True
    name: Any = None


@dataclass(frozen=True)
class Ref:
    """A value of the module context (built once), resolved at call time."""

    attr: str


def bads(*values, must=True, name=None):
    return st.sampled_from([Bad(v, must, name) for v in values])


NONFINITE = st.sampled_from([np.nan, np.inf, -np.inf])
SMALL = st.floats(-0.2, 0.2, allow_nan=False)


@st.composite
def with_nonfinite(draw, shape):
    """A float array of ``shape`` with at least one NaN or infinity."""
    arr = draw(arrays(np.float64, shape, elements=SMALL))
    flat = arr.reshape(-1)
    for i in draw(st.lists(st.integers(0, flat.size - 1), min_size=1, max_size=3)):
        flat[i] = draw(NONFINITE)
    return Bad(flat.reshape(shape), True)


def wrong_dtypes(shape):
    """Complex, strings (numeric ones too), objects, None: refused. Booleans: numpy's 0/1, allowed."""
    z = np.zeros(shape)
    return st.sampled_from([
        Bad(z + 0.1j), Bad(z.astype(complex)), Bad(np.full(shape, "0.1")), Bad(np.full(shape, "a")),
        Bad(np.full(shape, None, dtype=object)), Bad(z.tolist() if z.ndim else 0.0, False),
        Bad(np.zeros(shape, dtype=bool), False), Bad(None), Bad("abc"), Bad(object()), Bad({"a": 1}),
    ])


@st.composite
def shapes_for(draw, width: int, rows_ok=None):
    """A finite array of a random shape; ``must`` when no batch reading of width ``width`` accepts it.

    Accepted: ``(n, width)`` with n >= 1 (and n in ``rows_ok`` if given), ``(width,)``, and for
    ``width == 1`` a scalar or ``(n,)``.
    """
    shape = draw(array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=4))
    arr = draw(arrays(np.float64, shape, elements=SMALL))
    if len(shape) == 0:
        rows = 1 if width == 1 else None
    elif len(shape) == 1:
        rows = 1 if shape[0] == width else (shape[0] if width == 1 and shape[0] >= 1 else None)
    elif len(shape) == 2:
        rows = shape[0] if shape[1] == width and shape[0] >= 1 else None
    else:
        rows = None
    ok = rows is not None and (rows_ok is None or rows in rows_ok)
    return Bad(arr, not ok)


def batch_bad(width: int, rows: int = 3, rows_ok=None, name=None):
    """Bad batches for an argument that wants ``(n, width)`` points."""
    return st.one_of(with_nonfinite((rows, width)), with_nonfinite((width,)), wrong_dtypes((rows, width)),
                     shapes_for(width, rows_ok), st.just(Bad(np.zeros((0, width)))),
                     st.just(Bad(np.zeros((rows, width, 1))))).map(
        lambda b: Bad(b.value, b.must, name) if name else b)


def box_bad(dim: int, name=None):
    """Boxes that are no box: inverted, zero-width, NaN, inf, wrong count or shape, wrong types."""
    good = [(-1.0, 1.0)] * dim
    fixed = [
        [(1.0, -1.0)] + good[1:], good[:-1] + [(0.5, 0.5)], [(np.nan, 1.0)] + good[1:], good[:-1] + [(-1.0, np.inf)],
        good + [(-1.0, 1.0)], [(-1.0, 0.0, 1.0)] * dim, [("a", "b")] * dim, np.array(good) + 1j,
        None, 5.0, [], "(-1, 1)", [[(-1.0, 1.0)]] * dim,
    ]
    if dim > 1:
        fixed.append(good[:-1])

    @st.composite
    def random_inverted(draw):
        box = [list(p) for p in good]
        i = draw(st.integers(0, dim - 1))
        lo = draw(st.floats(-1e6, 1e6))
        box[i] = [lo, draw(st.floats(-1e6, lo))]            # high <= low
        return box

    return st.one_of(st.sampled_from(fixed), random_inverted()).map(lambda v: Bad(v, True, name))


def pos_int_bad():
    return bads(0, -1, -(2 ** 40), 1.5, 2.0, "3", True, None, np.nan, [3], 1 + 0j)


def pos_float_bad():
    return bads(0.0, -1.0, -1e-300, np.nan, np.inf, -np.inf, "0.1", None, True, 1j, [0.1], np.complex128(0.1))


def choice_bad(choices):
    texts = st.text(alphabet=string.ascii_letters + "-_ ", max_size=8).filter(lambda t: t not in choices)
    return st.one_of(texts.map(Bad), bads(None, 3, ["x"], b"bytes"))


def bool_bad():
    return bads("yes", "False", 1, 0.0, None, [True])


def unknown_keyword():
    return st.text(alphabet=string.ascii_lowercase, min_size=1, max_size=6).map(lambda t: Bad("zz_" + t))


UNKNOWN = "**"          # key of the unknown-keyword strategy in a case's ``bad`` table


# ===================================================================== the module context
class Context:
    """Everything expensive, built once for the module (models fitted on tiny data)."""

    def __init__(self, tmp: Path):
        self.tmp = tmp
        self.x, self.a = ca.SX.sym("x", 2), ca.SX.sym("a")
        self.v = ca.SX.sym("v", 2)
        self.rhs = cstr.rhs(self.x, self.a)
        self.basis = [self.x[0], self.x[1] * self.x[0]]
        self.x_next = ca.vertcat(0.5 * self.x[0] + self.a, 0.8 * self.x[1] + 0.1 * self.x[0] * self.a)
        self.plant = cstr.plant()
        self.tank = tank.plant()
        self.family = cstr.policy_family(2)
        self.family3 = cstr.policy_family(3)
        self.tank_family = tank.policy_family()
        self.snaps = sample_snapshots(self.plant, self.family, 40, seed=0)
        self.open = sample_open_loop(self.plant, 40, seed=0)
        self.kn = KoopmanNemytskii(scales="sparsity", regularization=1e-8).fit(self.snaps, family=self.family)
        self.isk = InputStateKoopman(scales="sparsity", regularization=1e-8).fit(self.open)
        self.kn_unfitted, self.isk_unfitted = KoopmanNemytskii(), InputStateKoopman()
        self.cost = QuadraticCost.create(2, 1, Q=1.0, R=1.0, Qf=3.0, horizon=5)
        self.cost3 = QuadraticCost.create(3, 1, horizon=5)
        self.cost_r0 = QuadraticCost.create(2, 1, R=0.0, horizon=5)
        self.cost_discounted = QuadraticCost.create(2, 1, horizon=5, discount=0.9)
        self.X0 = np.random.default_rng(0).uniform(-0.2, 0.2, (3, 2))
        self.V = np.array([[-0.5, 0.1], [-0.2, 0.0]])
        self.law = self.family.fixed([-0.5, 0.1], name="law")
        self.law_file = self.law.save(tmp / "law.json")
        self.a_file = tmp / "a-regular-file"
        self.a_file.write_text("not a folder")
        from kncontrol.control import KoopmanMPC, LinearMPC, NonlinearMPC

        self.nmpc = NonlinearMPC(self.plant, self.cost)
        self.lmpc = LinearMPC(self.plant, self.cost)
        self.kmpc = KoopmanMPC(self.isk, self.cost)
        self.sos_points = np.linspace(-1.0, 1.0, 12)
        self.sos_values = (self.sos_points - 0.3) ** 2

    def resolve(self, value):
        if isinstance(value, Ref):
            return getattr(self, value.attr)
        if isinstance(value, Bad):
            return self.resolve(value.value)
        return value


@pytest.fixture(scope="module")
def ctx(tmp_path_factory):
    return Context(tmp_path_factory.mktemp("fuzz"))


@pytest.fixture(scope="module", autouse=True)
def _report_counts(request):
    yield
    lines = ["", "fuzz examples per entry point (outcomes):"]
    for entry in sorted(COUNTS):
        c = COUNTS[entry]
        detail = ", ".join(f"{k} {v}" for k, v in sorted(c.items(), key=lambda kv: -kv[1]))
        lines.append(f"  {entry:42s} {sum(c.values()):5d}  ({detail})")
    lines.append(f"  {'total':42s} {sum(sum(c.values()) for c in COUNTS.values()):5d}")
    rep = request.config.pluginmanager.getplugin("terminalreporter")
    capman = request.config.pluginmanager.getplugin("capturemanager")
    with capman.global_and_fixture_disabled() if capman else contextlib.nullcontext():
        for line in lines:
            if rep is not None:
                rep.write_line(line)
            else:  # pragma: no cover
                print(line)
    target = os.environ.get("KNCONTROL_FUZZ_COUNTS")
    if target:
        Path(target).write_text(json.dumps({k: dict(v) for k, v in COUNTS.items()}, indent=2, sort_keys=True))


# ===================================================================== the table
@dataclass
class Case:
    """One entry point: ``call(ctx, **kwargs)`` with ``valid`` keywords and per-argument bad values."""

    entry: str
    call: Callable
    valid: dict
    bad: dict
    examples: int = 60
    allow: tuple = ()
    xfail: str | None = None
    include_valid: bool = True
    id: str = ""

    def param(self):
        marks = [pytest.mark.xfail(strict=True, reason=self.xfail)] if self.xfail else []
        return pytest.param(self, marks=marks, id=self.id or self.entry)


def _draw_example(case: Case):
    keys = ([None] if case.include_valid else []) + list(case.bad)

    @st.composite
    def draw(d):
        key = d(st.sampled_from(keys))
        kwargs = dict(case.valid)
        if key is None:
            return kwargs, None, False
        bad = d(case.bad[key])
        if key == UNKNOWN:
            kwargs[bad.value] = 1
            return kwargs, bad.value, True
        kwargs[key] = bad.value
        return kwargs, bad.name or key, bad.must

    return draw()


def run_case(case: Case, ctx: Context):
    n = case.examples if case.xfail else max(1, round(case.examples * FUZZ_SCALE))

    @settings(max_examples=n, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    @given(_draw_example(case))
    def example(drawn):
        kwargs, name, must = drawn
        kwargs = {k: ctx.resolve(v) for k, v in kwargs.items()}
        assert_named_error(case.call, ctx, arg_name=name, must_raise=must,
                           entry=case.entry + (" (xfail)" if case.xfail else ""), allow=case.allow, **kwargs)

    example()


# ------------------------------------------------------------------ Plant
PLANT_C = dict(x=Ref("x"), a=Ref("a"), rhs=Ref("rhs"), dt=0.2, x_bounds=cstr.X_BOUNDS, a_bounds=cstr.A_BOUNDS)
PLANT_D = dict(x=Ref("x"), a=Ref("a"), x_next=Ref("x_next"), x_bounds=cstr.X_BOUNDS, a_bounds=cstr.A_BOUNDS)
SYM_BAD = bads(ca.DM([1.0, 2.0]), [1.0, 2.0], None, "x", 3.0)
PLANT_COMMON_BAD = {
    "x": st.one_of(SYM_BAD, bads(ca.SX.sym("x", 1, 2), ca.SX.sym("x", 3))),
    "a": st.one_of(SYM_BAD, bads(ca.SX.sym("a", 1, 2))),
    "x_bounds": box_bad(2), "a_bounds": box_bad(1),
    "equilibrium": bads(5, (1, 2, 3), ([0.0, 0.0, 0.0], [0.0]), ([0.0], [0.0, 0.0]), ([np.nan, 0.0], [0.0]),
                        ([0.1, 0.0], [0.0])),
    "name": bads(None, 5, ["plant"], must=False),
    UNKNOWN: unknown_keyword(),
}


def _plant_continuous(ctx, **kw):
    return Plant.continuous(**kw)


def _plant_discrete(ctx, **kw):
    return Plant.discrete(**kw)


CASES = [
    Case("Plant.continuous", _plant_continuous, PLANT_C, {
        **PLANT_COMMON_BAD,
        "rhs": bads(None, "x", 5.0, ca.SX.sym("x", 2)[0], ca.vertcat(1.0, 2.0, 3.0)),
        "dt": pos_float_bad(), "integrator": choice_bad(("rk4", "cvodes")), "substeps": pos_int_bad(),
    }, examples=120),
    Case("Plant.discrete", _plant_discrete, PLANT_D, {
        **PLANT_COMMON_BAD,
        "x_next": bads(None, "x", 5.0, ca.SX(1.0), ca.vertcat(1.0, 2.0, 3.0)),
        "dt": pos_float_bad(),
    }, examples=100),
]
# Exact inputs that once reached CasADi or numpy unnamed: a non-symbolic x, expressions in free symbols,
# tol NaN/a string/negative, on_out_of_bounds unchecked until the first step, a string equilibrium.
CASES += [
    Case("Plant.continuous", _plant_continuous, PLANT_C, {
        "x": bads(2 * ca.SX.sym("x", 2)), "rhs": bads(cstr.rhs(ca.SX.sym("x", 2), ca.SX.sym("a"))),
        "a": bads(ca.SX.sym("x", 2)[0], name=("x", "a"))},       # a sharing a symbol with x
         include_valid=False, examples=6, id="Plant.continuous-non-symbolic-x-or-free-symbols"),
    Case("Plant.discrete", _plant_discrete, PLANT_D, {
        "x_next": bads(ca.SX.sym("z", 2)), "x": bads(ca.vertcat(ca.SX.sym("p"), ca.SX(1.0)))},
         include_valid=False, examples=5, id="Plant.discrete-free-symbols"),
    Case("Plant.continuous", _plant_continuous, PLANT_C, {
        "tol": bads(np.nan, "1e-9", None, -1.0), "on_out_of_bounds": bads("bogus", None, 5),
        "equilibrium": bads((["a", "b"], [0.0]), name="equilibrium")},
         include_valid=False, examples=10, id="Plant.continuous-tol-on_out_of_bounds-equilibrium"),
]

# ------------------------------------------------------------------ PolicyFamily
FAMILY_VALID = dict(x=Ref("x"), v=Ref("v"), expr=ca.SX(0.0), bounds=cstr.V_BOUNDS_2)


def _family(ctx, **kw):
    if isinstance(kw.get("expr"), ca.SX) and kw["expr"].is_zero():
        kw["expr"] = ca.dot(ctx.v, ctx.x)
    return PolicyFamily(**kw)


def _family_call(ctx, **kw):
    return ctx.family(**kw)


def _check_params(ctx, **kw):
    return ctx.family.check_params(**kw)


def _fixed(ctx, **kw):
    return ctx.family.fixed(**kw)


OUT_OF_BOX = bads(np.array([[5.0, 0.0]]), np.array([0.0, -1.5]), np.array([[0.0, 0.0], [0.0, 1.0 + 1e-6]]))
CASES += [
    Case("PolicyFamily", _family, FAMILY_VALID, {
        "x": st.one_of(SYM_BAD, bads(2 * ca.SX.sym("x", 2), ca.SX.sym("x", 1, 2))),
        "v": st.one_of(SYM_BAD, bads(2 * ca.SX.sym("v", 2))),
        "expr": bads("abc", object(), ca.SX.sym("q") + 1.0, name=("expr",)),
        "bounds": box_bad(2), "saturation": box_bad(1).filter(lambda b: b.value is not None),
        UNKNOWN: unknown_keyword(),
    }, examples=100),
    Case("PolicyFamily.linear", lambda ctx, **kw: PolicyFamily.linear(**kw),
         dict(n_states=2, bounds=cstr.V_BOUNDS_2), {
             "n_states": pos_int_bad(), "bounds": box_bad(2),
             "saturation": box_bad(1).filter(lambda b: b.value is not None), UNKNOWN: unknown_keyword(),
         }, examples=100),
    Case("PolicyFamily.dictionary", lambda ctx, **kw: PolicyFamily.dictionary(**kw),
         dict(x=Ref("x"), basis_exprs=Ref("basis"), bounds=cstr.V_BOUNDS_2), {
             "x": SYM_BAD, "basis_exprs": bads([]), "bounds": box_bad(2), UNKNOWN: unknown_keyword(),
         }, examples=60),
    Case("PolicyFamily.with_saturation", lambda ctx, **kw: ctx.family.with_saturation(**kw),
         dict(saturation=[(-1.0, 1.0)]), {"saturation": box_bad(1).filter(lambda b: b.value is not None)},
         examples=60),
    Case("PolicyFamily.check_params", _check_params, dict(v=[0.5, -0.5]), {
        "v": st.one_of(batch_bad(2), OUT_OF_BOX), "on_violation": choice_bad(("error", "warn", "ignore")),
        "name": bads(None, 5, must=False, name="v"),
    }, examples=120),
    Case("PolicyFamily.__call__", _family_call, dict(x=Ref("X0"), v=[0.5, -0.5]), {
        "x": batch_bad(2), "v": st.one_of(batch_bad(2, rows_ok={1, 3}), OUT_OF_BOX),
        UNKNOWN: unknown_keyword(),
    }, examples=150),
    Case("PolicyFamily.fixed", _fixed, dict(v=[0.5, -0.5]), {
        # one parameter vector: several rows (in the box or not) are refused, never cut to the first
        "v": st.one_of(batch_bad(2, rows_ok={1}), OUT_OF_BOX).map(lambda b: Bad(b.value, b.must, ("v", "params"))),
        "name": bads(5, None, must=False), UNKNOWN: unknown_keyword(),
    }, examples=100),
]
CASES += [
    Case("PolicyFamily.dictionary", lambda ctx, **kw: PolicyFamily.dictionary(**kw),
         dict(x=Ref("x"), basis_exprs=[ca.SX(1.0)], bounds=[(-1.0, 1.0)]), {
             "basis_exprs": bads(None, 5, ["x0"], [object()], name="basis_exprs")},
         include_valid=False, examples=8, id="PolicyFamily.dictionary-basis_exprs"),
    Case("PolicyFamily.fixed", _fixed, dict(v=[0.5, -0.5]), {
        "v": bads(np.zeros((2, 2)), np.array([[0.1, 0.2], [0.3, 0.4], [0.5, 0.6]]), name=("v", "params")),
        "metadata": bads(5, [1, 2], "ab", name="metadata")},
         include_valid=False, examples=10, id="PolicyFamily.fixed-rows-metadata"),
]

# ------------------------------------------------------------------ snapshots
CASES += [
    Case("sample_snapshots", lambda ctx, **kw: sample_snapshots(**kw),
         dict(plant=Ref("plant"), family=Ref("family"), n=20), {
             "plant": bads(None, "cstr", Ref("tank"), name=("plant", "family")),
             "family": bads(None, "linear", Ref("tank_family"), Ref("law"), name=("plant", "family")),
             "n": pos_int_bad(), "method": choice_bad(("uniform", "sobol", "halton", "grid")),
             "x_bounds": box_bad(2).filter(lambda b: b.value is not None),
             "v_bounds": box_bad(2).filter(lambda b: b.value is not None),
             "seed": bads(0, 7, None, must=False), UNKNOWN: unknown_keyword(),
         }, examples=120),
    Case("sample_open_loop", lambda ctx, **kw: sample_open_loop(**kw), dict(plant=Ref("plant"), n=20), {
        "n": pos_int_bad(), "method": choice_bad(("uniform", "sobol", "halton", "grid")),
        "x_bounds": box_bad(2).filter(lambda b: b.value is not None),
        "a_bounds": box_bad(1).filter(lambda b: b.value is not None), UNKNOWN: unknown_keyword(),
    }, examples=100),
]

_S = sample_snapshots(cstr.plant(), cstr.policy_family(2), 40, seed=0)
CASES += [
    Case("sample_snapshots", lambda ctx, **kw: sample_snapshots(**kw),
         dict(plant=Ref("plant"), family=Ref("family"), n=20), {
             "seed": bads("a", 1.5, -1, True, np.float64(2.0), name="seed")},
         include_valid=False, examples=8, id="sample_snapshots-seed"),
    Case("sample_open_loop", lambda ctx, **kw: sample_open_loop(**kw), dict(plant=Ref("plant"), n=20), {
        "plant": bads(None, "cstr", Ref("family"), name="plant"), "seed": bads("a", -1, name="seed")},
         include_valid=False, examples=6, id="sample_open_loop-plant-seed"),
    # a list is read as an array (kncontrol._validation.as_array); complex and strings are refused
    Case("Snapshots", lambda ctx, **kw: Snapshots(**kw),
         dict(x=_S.x, v=_S.v, a=_S.a, y=_S.y), {
             "x": bads(_S.x.tolist(), must=False, name=("x", "Snapshots.x")),
             "v": bads(_S.v[:, :1] + 1j, _S.v + 1j, np.full(_S.v.shape, "0.1"), name=("v", "Snapshots.v")),
             "y": bads(_S.y.astype(complex), [[0.1, 0.2]] * 39 + [[0.1]], name=("y", "Snapshots.y"))},
         include_valid=False, examples=8, id="Snapshots-lists-complex"),
]


# ------------------------------------------------------------------ KoopmanNemytskii
_DEFAULT = object()


def _kn_fit(ctx, *, params=None, snapshots=_DEFAULT, **fit_kw):
    model = KoopmanNemytskii(**(params or {}))
    return model.fit(ctx.snaps if snapshots is _DEFAULT else snapshots, **fit_kw)


@st.composite
def random_closed_loop(draw, m_min=8, m_max=30):
    """Random finite closed-loop data with distinct rows (values in [-1, 1])."""
    m = draw(st.integers(m_min, m_max))
    uniq = arrays(np.float64, (m, 2), elements=st.floats(-1, 1, allow_subnormal=False), unique=True)
    X, V, Y = draw(uniq), draw(uniq), draw(arrays(np.float64, (m, 2), elements=st.floats(-1, 1)))
    return Bad(Snapshots(X, V, V[:, :1], Y), False)


def _snap(x, v, a, y, kind="closed-loop"):
    return Snapshots(np.asarray(x, float), None if v is None else np.asarray(v, float), np.asarray(a, float),
                     np.asarray(y, float), kind)


_BAD_SNAPSHOTS = bads(
    None, "snapshots", _S.x, sample_open_loop(cstr.plant(), 10, seed=0),
    _snap(np.where(np.arange(80).reshape(40, 2) == 3, np.nan, _S.x), _S.v, _S.a, _S.y),
    _snap(_S.x, _S.v, _S.a, np.where(np.arange(80).reshape(40, 2) == 5, np.inf, _S.y)),
    _snap(np.zeros((5, 2)), np.zeros((5, 2)), np.zeros((5, 1)), np.zeros((5, 2))),
    _snap(_S.x[:1], _S.v[:1], _S.a[:1], _S.y[:1]),
    name=("snapshots", "snapshots.x", "snapshots.y", "Snapshots"))

KN_PARAMS_BAD = st.one_of(
    bads({"regularization": np.nan}, {"regularization": -1.0}, {"regularization": np.inf},
         {"regularization": "x"}, {"regularization": None}, name="regularization"),
    bads({"rank": 0}, {"rank": 1.5}, {"rank": True}, {"rank": -3}, {"rank": "3"}, name="rank"),
    bads({"scales": "paper"}, {"scales": None}, {"scales": 1}, name="scales"),
    bads({"sparsity_target": 0.0}, {"sparsity_target": 1.0}, {"sparsity_target": np.nan},
         {"sparsity_target": -0.5}, name="sparsity_target"),
    unknown_keyword().map(lambda b: Bad({b.value: 1}, True, b.value)),
)
CASES += [
    Case("KoopmanNemytskii.fit", _kn_fit, dict(family=Ref("family")), {
        "params": KN_PARAMS_BAD, "snapshots": st.one_of(_BAD_SNAPSHOTS, random_closed_loop()),
        "family": bads("linear", Ref("family3"), Ref("tank_family"), Ref("law"), name="family"),
        UNKNOWN: unknown_keyword(),
    }, examples=120),
]
CASES += [
    Case("KoopmanNemytskii.fit", _kn_fit, dict(family=Ref("family")), {
        "params": bads({"sparsity_target": "x"}, {"scale_factors": ()}, {"scale_factors": "ab"},
                       {"scale_factors": (-1.0,)}, {"regularization_grid": ()}, {"regularization_grid": (-1.0,)},
                       {"regularization_grid": (np.nan,)}, {"drop_origin": "x"}, {"state_kernel": "x"},
                       {"policy_kernel": 5},
                       name=("sparsity_target", "scale_factors", "regularization_grid", "drop_origin",
                             "state_kernel", "policy_kernel"))},
         include_valid=False, examples=20, id="KoopmanNemytskii-constructor-params"),
    # five identical snapshots (distance quantile 0), states near 1e200 (distances overflow), two snapshots
    # (the sparsity radius is their only distance, where the kernel is 0): each named as degenerate data
    Case("KoopmanNemytskii.fit", _kn_fit, dict(family=Ref("family")), {
        "snapshots": bads(_snap(np.full((5, 2), 0.1), np.zeros((5, 2)), np.zeros((5, 1)), np.full((5, 2), 0.1)),
                          _snap(_S.x * 1e200, _S.v, _S.a, _S.y),
                          _snap([[0.0, 1.0], [0.5, 0.25]], [[0.0, 0.125], [1.0, 0.5]], [[0.0], [1.0]],
                                np.zeros((2, 2))),
                          name=("snapshots", "snapshots.x"))},
         include_valid=False, examples=6, id="KoopmanNemytskii.fit-duplicate-huge-or-two-point-data"),
]


def _kn_method(method):
    def call(ctx, model=None, **kw):
        return getattr(ctx.kn if model is None else model, method)(**kw)

    call.__qualname__ = f"KoopmanNemytskii.{method}"
    return call


UNFITTED_KN = bads(Ref("kn_unfitted"), name=("fit",))
CASES += [
    Case("KoopmanNemytskii.predict", _kn_method("predict"), dict(x=Ref("X0"), v=[0.5, -0.5]), {
        "model": UNFITTED_KN, "x": batch_bad(2), "v": batch_bad(2, rows_ok={1, 3}), UNKNOWN: unknown_keyword(),
    }, examples=120),
    Case("KoopmanNemytskii.rollout", _kn_method("rollout"), dict(x0=Ref("X0"), v=[0.5, -0.5], steps=3), {
        "model": UNFITTED_KN, "x0": batch_bad(2), "v": batch_bad(2, rows_ok={1, 3}), "steps": pos_int_bad(),
        UNKNOWN: unknown_keyword(),
    }, examples=120),
    Case("KoopmanNemytskii.rollout_relift", _kn_method("rollout_relift"),
         dict(x0=Ref("X0"), v=[0.5, -0.5], steps=3), {
             "model": UNFITTED_KN, "x0": batch_bad(2), "v": batch_bad(2, rows_ok={1, 3}), "steps": pos_int_bad(),
             UNKNOWN: unknown_keyword(),
         }, examples=100),
    Case("KoopmanNemytskii.evaluate", _kn_method("evaluate"), dict(cost=Ref("cost"), V=Ref("V"), X0=Ref("X0")), {
        "model": UNFITTED_KN, "cost": bads(None, "cost", Ref("cost3"), name="cost"),
        "V": st.one_of(batch_bad(2), OUT_OF_BOX), "X0": batch_bad(2),
        "family": bads(Ref("family3"), Ref("tank_family"), name="family"),
        "action_cost": choice_bad(("observable", "plugin")).filter(lambda b: b.value is not None),
        "method": choice_bad(("auto", "batched", "reference", "reduced", "dense", "exact", "loop")),
        "batch_size": bads(0, -1, 1.5, "a", True, name="batch_size"),
        UNKNOWN: unknown_keyword(),
    }, examples=120),
]


# ------------------------------------------------------------------ InputStateKoopman
def _is_fit(ctx, *, params=None, snapshots=_DEFAULT, **fit_kw):
    return InputStateKoopman(**(params or {})).fit(ctx.open if snapshots is _DEFAULT else snapshots, **fit_kw)


def _is_method(method):
    def call(ctx, model=None, **kw):
        return getattr(ctx.isk if model is None else model, method)(**kw)

    call.__qualname__ = f"InputStateKoopman.{method}"
    return call


_O = sample_open_loop(cstr.plant(), 40, seed=0)
IS_PARAMS_BAD = st.one_of(
    bads({"regularization": np.nan}, {"regularization": "x"}, name="regularization"),
    bads({"scales": "paper"}, name="scales"),
    bads({"add_equilibrium": "yes"}, {"add_equilibrium": 1},
         {"add_equilibrium": True, "state_kernel": LinearRadialKernel()}, name="add_equilibrium"),
    bads({"state_kernel": 5}, {"state_kernel": "radial"}, {"state_kernel": ProductKernel(RadialKernel(dim=1),
                                                                                        RadialKernel(), 1)},
         name="state_kernel"),
    bads({"action_kernel": 5}, {"action_kernel": LinearRadialKernel()}, name="action_kernel"),
    bads({"rank": 3}, name="rank"),
    unknown_keyword().map(lambda b: Bad({b.value: 1}, True, b.value)),
)
UNFITTED_IS = bads(Ref("isk_unfitted"), name=("fit",))
ACTIONS_BAD = st.one_of(
    with_nonfinite((3, 4, 1)), with_nonfinite((4, 1)), wrong_dtypes((4, 1)),
    bads(np.zeros((0, 1)), np.zeros((4, 2)), np.zeros((1, 4, 1, 1)), np.zeros((2, 4, 1)), [[0.1], [0.1, 0.2]]),
    arrays(np.float64, array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=4), elements=SMALL).map(
        lambda a: Bad(a, False)),
)
CASES += [
    Case("InputStateKoopman.fit", _is_fit, {}, {
        "params": IS_PARAMS_BAD,
        "snapshots": bads(None, "open", Ref("snaps"), _snap(np.where(np.arange(80).reshape(40, 2) == 7, np.nan, _O.x),
                                                            None, _O.a, _O.y, "open-loop"),
                          _snap(_O.x[:1], None, _O.a[:1], _O.y[:1], "open-loop"),
                          name=("snapshots", "snapshots.x", "Snapshots")),
        UNKNOWN: unknown_keyword(),
    }, examples=100),
    Case("InputStateKoopman.predict", _is_method("predict"), dict(x=Ref("X0"), a=[0.3]), {
        "model": UNFITTED_IS, "x": batch_bad(2), "a": batch_bad(1, rows_ok={1, 3}), UNKNOWN: unknown_keyword(),
    }, examples=120),
    Case("InputStateKoopman.rollout", _is_method("rollout"), dict(x0=Ref("X0"), actions=np.zeros((4, 1))), {
        "model": UNFITTED_IS, "x0": batch_bad(2), "actions": ACTIONS_BAD,
        "steps": pos_int_bad().filter(lambda b: b.value is not None), UNKNOWN: unknown_keyword(),
    }, examples=120),
    Case("InputStateKoopman.rollout_relift", _is_method("rollout_relift"),
         dict(x0=Ref("X0"), actions=np.zeros((4, 1))), {
             "model": UNFITTED_IS, "x0": batch_bad(2), "actions": ACTIONS_BAD,
             "steps": pos_int_bad().filter(lambda b: b.value is not None),
         }, examples=80),
    Case("InputStateKoopman.evaluate", _is_method("evaluate"),
         dict(cost=Ref("cost"), V=Ref("V"), X0=Ref("X0"), family=Ref("family")), {
             "model": UNFITTED_IS, "cost": bads(None, "cost", Ref("cost3"), name="cost"),
             "V": st.one_of(batch_bad(2), OUT_OF_BOX), "X0": batch_bad(2),
             "family": bads(None, "f", Ref("tank_family"), name="family"),
             "action_cost": choice_bad(("observable", "plugin")).filter(lambda b: b.value is not None),
             "method": choice_bad(("auto", "batched", "reference", "reduced", "dense", "exact", "loop")),
             "formulation": choice_bad(("auto", "lifted", "relift")),
             "batch_size": bads(0, -1, 1.5, "a", True, name="batch_size"),
             UNKNOWN: unknown_keyword(),
         }, examples=120),
]
CASES += [
    Case("InputStateKoopman.fit", _is_fit, {}, {
        "params": bads({"sparsity_target": "x"}, {"scale_factors": ()}, {"regularization_grid": ()},
                       {"drop_origin": "x"},
                       name=("sparsity_target", "scale_factors", "regularization_grid", "drop_origin"))},
         include_valid=False, examples=8, id="InputStateKoopman-constructor-params"),
]


# ------------------------------------------------------------------ synthesis and kernel SoS
SYN_VALID = dict(model=Ref("kn"), family=Ref("family"), cost=Ref("cost"), x0=Ref("X0"), n_candidates=16,
                 polish_evaluations=16, polish_iterations=2)
CASES += [
    Case("synthesize", lambda ctx, **kw: synthesize(**kw), SYN_VALID, {
        "model": st.one_of(bads(None, "model", Ref("family"), name="model"), UNFITTED_KN),
        "family": bads(None, "f", Ref("family3"), Ref("tank_family"), name="family"),
        "cost": bads(None, "cost", Ref("cost3"), name="cost"),
        "x0": st.one_of(batch_bad(2), bads(np.array([[0.2, 0.3]]), np.array([1.0, 0.0]))),
        "n_candidates": st.one_of(pos_int_bad(), bads(1, 2, 3)),
        "optimizer": choice_bad(("kernel-sos", "best-sample")), "polish": choice_bad(("model", "none")),
        "seed": bads("a", 1.5, name="seed"),
        "polish_evaluations": pos_int_bad(), "polish_iterations": pos_int_bad(),
        # (duplicate or too few candidates are reported as 'points': the xfail row below)
        "candidates": st.one_of(with_nonfinite((8, 2)), wrong_dtypes((8, 2)),
                                bads(np.zeros((8, 3)), np.zeros((0, 2)), np.zeros((8, 2, 1)), np.zeros(3)),
                                OUT_OF_BOX).filter(lambda b: b.must and b.value is not None).map(
            lambda b: Bad(b.value, b.must, "candidates")),
        "sos_options": bads({"zz_bogus": 1}, {"lam": -1.0}, {"linalg": "qr"}, name=("sos_options", "zz_bogus", "lam",
                                                                                   "linalg")),
        "evaluate_options": bads(5, "relift", {"zz_bogus": 1}, {"family": None},
                                 name=("evaluate_options", "zz_bogus", "family")),
        UNKNOWN: unknown_keyword(),
    }, examples=80),
]


@st.composite
def random_sos_data(draw):
    """Distinct random points in [-1, 1]^d with random finite values."""
    d = draw(st.integers(1, 2))
    n = draw(st.integers(d + 1, 14))
    X = draw(arrays(np.float64, (n, d), elements=st.floats(-1, 1, allow_subnormal=False), unique=True))
    f = draw(arrays(np.float64, (n,), elements=st.floats(-1e3, 1e3)))
    return X, f


def _sos(ctx, *, data=None, **kw):
    if data is not None:
        kw["points"], kw["values"] = data
    return kernel_sos_minimize(**kw)


SOS_VALID = dict(points=Ref("sos_points"), values=Ref("sos_values"), max_iter=60)
CASES += [
    Case("kernel_sos_minimize", _sos, SOS_VALID, {
        "data": random_sos_data().map(lambda d: Bad(d, False, ("points", "values"))),
        "points": st.one_of(with_nonfinite((12,)), bads(np.zeros(12), np.linspace(0, 1, 12)[:, None, None],
                                                         np.zeros((0, 1)), None, "abc")),
        "values": st.one_of(with_nonfinite((12,)).map(lambda b: Bad(b.value, False)),    # left out, reported
                            bads(np.zeros(11), np.zeros((12, 2)), None, "abc")),
        "kernel": bads(5, "wendland", lambda X, Y: np.zeros((2, 2)), lambda X, Y: np.full((len(X), len(Y)), np.nan),
                       lambda X, Y: np.zeros((len(X), len(Y))), name="kernel"),
        "kernel_scale": bads(-1.0, 0.0, np.nan, "widest", [0.5], name="kernel_scale"),
        "lam": pos_float_bad(), "eps": pos_float_bad(), "nu": bads(-1.0, np.inf, np.nan, "x", name="nu"),
        "max_iter": pos_int_bad(), "tol": pos_float_bad().filter(lambda b: b.value is not None),
        "bounds": st.one_of(box_bad(1), bads([(0.2, 0.5)], name=("bounds", "points"))).filter(
            lambda b: b.value is not None),
        "normalize": bool_bad(), "polish": bool_bad(),
        "linalg": choice_bad(("auto", "inverse", "features")), "rank_tol": bads(0.0, 1.0, 2.0, np.nan, "x",
                                                                                 name="rank_tol"),
        "blas_threads": bads(0, 1.5, -2, "2", name="blas_threads"),
        UNKNOWN: unknown_keyword(),
    }, examples=120),
]
CASES += [
    Case("kernel_sos_minimize", _sos, SOS_VALID, {
        "points": bads(np.linspace(-1, 1, 12) + 0.5j, np.linspace(-1, 1, 12).astype(str), name="points"),
        "values": bads(np.linspace(0, 1, 12) + 1j, np.full(12, "0.1"), name="values")},
         include_valid=False, examples=6, id="kernel_sos_minimize-complex-strings"),
]


# ------------------------------------------------------------------ ExplicitController files
def _load_text(ctx, *, text):
    path = ctx.tmp / "candidate.json"
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text)
    return ExplicitController.load(path)


def _law_dict():
    return cstr.policy_family(2).fixed([-0.5, 0.1], name="law").to_dict()


_LAW_TEXT = json.dumps(_law_dict(), indent=2)
JSON_SCALARS = st.one_of(st.none(), st.booleans(), st.integers(-5, 100), st.floats(allow_nan=True),
                         st.text(max_size=12))
JSON_VALUES = st.recursive(JSON_SCALARS, lambda inner: st.one_of(st.lists(inner, max_size=3),
                                                                 st.dictionaries(st.text(max_size=5), inner,
                                                                                 max_size=3)), max_leaves=8)


@st.composite
def edited_law(draw):
    """A controller file with one top-level or family field replaced by a random JSON value."""
    d = _law_dict()
    where = draw(st.sampled_from(["format", "name", "family", "params", "params_hex",
                                  "family.name", "family.bounds", "family.saturation", "family.n_states",
                                  "family.n_params", "family.n_actions", "family.casadi"]))
    if where == "family.casadi":
        s = d["family"]["casadi"]
        value = draw(st.sampled_from(["", "garbage", s[: len(s) // 2], s[:-7], "x" + s[1:], s.upper()]))
    else:
        value = draw(JSON_VALUES)
    if where.startswith("family."):
        d["family"][where.split(".", 1)[1]] = value
    else:
        d[where] = value
    return Bad(json.dumps(d), False)


CASES += [
    Case("ExplicitController.load", _load_text, dict(text=_LAW_TEXT), {
        "text": st.one_of(
            st.integers(0, len(_LAW_TEXT) - 1).map(lambda n: Bad(_LAW_TEXT[:n])),                 # truncated
            edited_law(),
            bads(_LAW_TEXT.replace("explicit-controller/1", "explicit-controller/2"), "[1, 2]", "null", "",
                 b"\xff\xfe\x00", _LAW_TEXT.replace('"params_hex"', '"params_hx"'),
                 json.dumps({**_law_dict(), "params_hex": ["zz", "0x1p0"]}),
                 json.dumps({**_law_dict(), "params_hex": ["0x1p5", "0x0p0"]}),
                 json.dumps({**_law_dict(), "params_hex": ["nan", "0x0p0"]}),
                 json.dumps({**_law_dict(), "params_hex": ["0x1p-1"]})),
        ).map(lambda b: Bad(b.value, b.must, ("controller file",))),
    }, examples=150),
]
CASES += [
    Case("ExplicitController.load", _load_text, dict(text=_LAW_TEXT), {
        "text": bads(json.dumps({**_law_dict(), "metadata": [1, 2]}), json.dumps({**_law_dict(), "metadata": "ab"}),
                     json.dumps({**_law_dict(), "metadata": 5}), json.dumps({**_law_dict(), "metadata": None}),
                     name=("controller file",))},
         include_valid=False, examples=5, id="ExplicitController.load-metadata"),
]


# ------------------------------------------------------------------ baselines
def _lqr(ctx, **kw):
    from kncontrol.control import lqr

    return lqr(**kw)


def _lqr_gain(ctx, **kw):
    from kncontrol.control import lqr_gain

    return lqr_gain(**kw)


def WEIGHT_BAD(name, n):
    """Weights that are no symmetric PSD (n, n) matrix: NaN, negative, strings, complex, wrong shape,
    asymmetric, 3-D, None, ragged."""
    asymmetric = np.triu(np.ones((n, n))) if n > 1 else np.ones((1, 2))
    return bads(np.nan, -1.0, "1", np.eye(n) * (1 + 1j), np.eye(n + 1), asymmetric, np.zeros((n, n, 1)), None,
                [[1.0], [1.0, 2.0]], name=name)


def _nmpc(ctx, **kw):
    from kncontrol.control import NonlinearMPC

    return NonlinearMPC(**kw)


def _lmpc(ctx, **kw):
    from kncontrol.control import LinearMPC

    return LinearMPC(**kw)


def _kmpc(ctx, **kw):
    from kncontrol.control import KoopmanMPC

    return KoopmanMPC(**kw)


def _mpc_call(attr):
    def call(ctx, *, x):
        mpc = getattr(ctx, attr)
        mpc.reset()
        return mpc(x)

    call.__qualname__ = f"{attr}.__call__"
    return call


MPC_COMMON_BAD = {
    "plant": bads(None, "cstr", Ref("family"), name="plant"),
    "cost": bads(None, "cost", Ref("cost3"), Ref("cost_r0"), name=("cost", "cost.R")),
    "horizon": pos_int_bad().map(lambda b: Bad(b.value, b.value is not None, "horizon")),
    "fallback": choice_bad(("shift", "lqr", "zero")),
    UNKNOWN: unknown_keyword(),
}
MPC_VALID = dict(plant=Ref("plant"), cost=Ref("cost"))
ONE_STATE = batch_bad(2, rows=1, rows_ok={1}).map(lambda b: Bad(b.value, b.must or np.ndim(b.value) == 2
                                                              and np.shape(b.value)[0] != 1, "x"))
CASES += [
    Case("lqr", _lqr, dict(plant=Ref("plant")), {
        "plant": bads(None, "cstr", Ref("family"), name="plant"), "Q": WEIGHT_BAD("Q", 2), "R": st.one_of(
            WEIGHT_BAD("R", 1), bads(0.0, 1e-300, name="R")), "kind": choice_bad(("continuous", "discrete")),
        UNKNOWN: unknown_keyword(),
    }, examples=100),
    Case("lqr_gain", _lqr_gain, dict(plant=Ref("plant")), {
        "Q": WEIGHT_BAD("Q", 2), "R": WEIGHT_BAD("R", 1), "kind": choice_bad(("continuous", "discrete")),
        UNKNOWN: unknown_keyword(),
    }, examples=60),
    Case("NonlinearMPC(casadi, sqp)", _nmpc, MPC_VALID, {
        **MPC_COMMON_BAD,
        "backend": choice_bad(("casadi", "do-mpc")), "solver": choice_bad(("sqp", "ipopt")).filter(
            lambda b: b.value is not None),
        "initial_guess": choice_bad(("lqr", "zero")), "tol": pos_float_bad(),
        "max_iter": pos_int_bad().filter(lambda b: b.value is not None),
        "state_constraints": bool_bad(), "warm_start": bool_bad(), "line_search": bool_bad(),
        "jit": bads("yes", 1, None, name="jit"),
        "qp_options": bads(5, "eps_abs=1", {"zz_bogus": 1}, {"eps_abs": -1.0}, {"max_iter": 0},
                           name=("qp_options",)),
    }, examples=80),
    Case("NonlinearMPC(casadi, ipopt)", _nmpc, dict(MPC_VALID, solver="ipopt"), {
        **MPC_COMMON_BAD, "tol": pos_float_bad(), "max_iter": pos_int_bad().filter(lambda b: b.value is not None),
        "ipopt_options": bads(5, {"zz_bogus": 1}, name=("ipopt_options", "IPOPT options")),
    }, examples=40),
    Case("NonlinearMPC(do-mpc)", _nmpc, dict(MPC_VALID, backend="do-mpc"), {
        "cost": bads(Ref("cost3"), Ref("cost_r0"), Ref("cost_discounted"), name=("cost", "cost.R", "discount")),
        "collocation_deg": bads(0, -1, 1.5, "2", True, name="collocation_deg"),
        "collocation_ni": bads(0, "1", name="collocation_ni"),
        "model": choice_bad(("continuous", "discrete")).filter(lambda b: b.value is not None),
        "ipopt_options": bads(5, {"zz_bogus": 1}, name=("ipopt_options", "IPOPT options")),
        "solver": bads("sqp", name="solver"), "tol": pos_float_bad(), UNKNOWN: unknown_keyword(),
    }, examples=30),
    Case("LinearMPC", _lmpc, MPC_VALID, {
        **MPC_COMMON_BAD,
        "eps_abs": bads(-1.0, np.nan, np.inf, "a", None, name="eps_abs"),
        "eps_rel": bads(-1.0, np.nan, "a", name="eps_rel"),
        "max_iter": pos_int_bad(), "polish": bool_bad(), "state_constraints": bool_bad(),
        "osqp_options": bads(5, {"zz_bogus": 1}, {"rho": -1.0}, {"sigma": "x"}, name="osqp_options"),
    }, examples=100),
    Case("KoopmanMPC", _kmpc, dict(model=Ref("isk"), cost=Ref("cost")), {
        "model": st.one_of(bads(None, Ref("kn"), "model", name="model"), UNFITTED_IS),
        "cost": bads(None, Ref("cost3"), Ref("cost_r0"), name=("cost", "cost.R")),
        "horizon": pos_int_bad().map(lambda b: Bad(b.value, b.value is not None, "horizon")),
        "formulation": choice_bad(("lifted", "relift")), "solver": choice_bad(("sqp", "ipopt")),
        "hessian": choice_bad(("gauss-newton", "exact")).filter(lambda b: b.value is not None),
        "tol": pos_float_bad().filter(lambda b: b.value is not None),
        "max_iter": pos_int_bad().filter(lambda b: b.value is not None),
        "cold_max_iter": pos_int_bad().filter(lambda b: b.value is not None),
        "warm_start": bool_bad(), "initial_guess": choice_bad(("lqr", "zero")),
        "plant": bads("cstr", Ref("tank"), name="plant"), "a_bounds": box_bad(1).filter(lambda b: b.value is not None),
        "blas_threads": bads(0, 1.5, True, "1", name="blas_threads"), "line_search": bads("x", 2, name="line_search"),
        "fallback": choice_bad(("shift", "lqr", "zero")), UNKNOWN: unknown_keyword(),
    }, examples=80),
    Case("NonlinearMPC.__call__", _mpc_call("nmpc"), dict(x=[0.1, -0.1]), {"x": ONE_STATE}, examples=60),
    Case("LinearMPC.__call__", _mpc_call("lmpc"), dict(x=[0.1, -0.1]), {"x": ONE_STATE}, examples=60),
    Case("KoopmanMPC.__call__", _mpc_call("kmpc"), dict(x=[0.1, -0.1]), {"x": ONE_STATE}, examples=60),
]


# ------------------------------------------------------------------ QuadraticCost
@st.composite
def random_square(draw, n):
    return Bad(draw(arrays(np.float64, (n, n), elements=st.floats(-10, 10))), False)


CASES += [
    Case("QuadraticCost.create", lambda ctx, **kw: QuadraticCost.create(**kw), dict(n_states=2, n_actions=1), {
        "n_states": pos_int_bad(), "n_actions": pos_int_bad(),
        "Q": st.one_of(WEIGHT_BAD("Q", 2), random_square(2).map(lambda b: Bad(b.value, False, "Q"))),
        "R": st.one_of(WEIGHT_BAD("R", 1), random_square(1).map(lambda b: Bad(b.value, False, "R"))),
        "Qf": WEIGHT_BAD("Qf", 2), "horizon": pos_int_bad(),
        "discount": bads(0.0, -1.0, 1.5, np.nan, np.inf, "0.5", True, None, 1j, name="discount"),
        UNKNOWN: unknown_keyword(),
    }, examples=200),
    Case("QuadraticCost", lambda ctx, **kw: QuadraticCost(**kw),
         dict(Q=np.eye(2), R=np.eye(1), Qf=np.eye(2), horizon=5), {
             "Q": bads(1.0, np.nan, "1", -np.eye(2), name=("Q", "Qf"), must=False),
             "R": bads(np.nan, "1", None, name="R"), "Qf": bads(np.eye(3), None, np.nan, name="Qf"),
             "horizon": pos_int_bad(), "discount": bads(0.0, 1.5, np.nan, "0.5", True, name="discount"),
         }, examples=80),
]

# ------------------------------------------------------------------ kernels
GRAM_X = np.random.default_rng(1).uniform(-1, 1, (4, 2))
CASES += [
    Case("Wendland", lambda ctx, **kw: Wendland(**kw), dict(dim=2, k=2), {
        "dim": pos_int_bad(), "k": bads(4, -1, "2", 1.5, True, None, name="k"),
    }, examples=60),
    Case("Wendland.__call__", lambda ctx, r: Wendland(2, 2)(r), dict(r=0.5), {
        "r": st.one_of(with_nonfinite((5,)), wrong_dtypes((5,)), bads(-0.5, np.array([0.1, -1e-12])),
                       arrays(np.float64, array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=3),
                              elements=st.floats(0, 3)).map(lambda a: Bad(a, False))),
    }, examples=80),
    Case("Wendland.casadi", lambda ctx, r2: Wendland(2, 1).casadi(r2), dict(r2=0.25), {
        "r2": bads("a", None, -1.0, np.nan, 1j, [[["x"]]], np.zeros((2, 2, 2)), name="r2"),
    }, examples=40),
    Case("wendland_by_recursion", lambda ctx, **kw: wendland_by_recursion(**kw), dict(dim=2, k=1, r=[0.5]), {
        "dim": pos_int_bad(), "k": bads(-1, 1.5, "1", True, None, name="k"),
        "r": st.one_of(with_nonfinite((3,)), wrong_dtypes((3,)), bads(-0.5, name="r")),
    }, examples=60),
    Case("RadialKernel", lambda ctx, **kw: RadialKernel(**kw), dict(dim=2, k=2, scale=0.5), {
        "dim": pos_int_bad().filter(lambda b: b.value is not None), "k": bads(4, -1, "2", 1.5, True, None, name="k"),
        "scale": st.one_of(pos_float_bad(), bads([0.5, 0.5, 0.5], [0.5, -1.0], [[0.5, 0.5]], [], [True, True],
                                                  np.array([0.5 + 1j, 0.5]), name="scale")),
        UNKNOWN: unknown_keyword(),
    }, examples=100),
    Case("LinearRadialKernel", lambda ctx, **kw: LinearRadialKernel(**kw), {}, {
        "radial": bads(5, "radial", LinearRadialKernel(), name="radial"),
        "scale": pos_float_bad().filter(lambda b: not isinstance(b.value, list)),
        "k": bads(7, "1", name="k"), UNKNOWN: unknown_keyword(),
    }, examples=60),
    Case("ProductKernel", lambda ctx, **kw: ProductKernel(**kw),
         dict(first=RadialKernel(dim=2), second=RadialKernel(dim=1), split=2), {
             "first": bads(5, "k", None, name="first"), "second": bads(5, None, name="second"),
             "split": st.one_of(pos_int_bad(), bads(3, name=("split", "dim"))),
         }, examples=60),
]


def _gram(kernel):
    def call(ctx, **kw):
        return kernel.gram(**kw)

    call.__qualname__ = f"{type(kernel).__name__}.gram"
    return call


def _casadi_kernel(ctx, **kw):
    return RadialKernel(dim=2, scale=0.5).casadi(**kw)


CASES += [
    Case("RadialKernel.gram", _gram(RadialKernel(dim=2, scale=0.5)), dict(X=GRAM_X), {
        "X": batch_bad(2).filter(lambda b: not (isinstance(b.value, np.ndarray) and b.value.size == 0)),
        "Y": batch_bad(2).filter(lambda b: b.value is not None and not (isinstance(b.value, np.ndarray)
                                                                         and b.value.size == 0)),
        "sparse": bads("yes", 1, None, name="sparse"), UNKNOWN: unknown_keyword(),
    }, examples=120),
    Case("LinearRadialKernel.gram", _gram(LinearRadialKernel(dim=2, scale=0.5)), dict(X=GRAM_X), {
        "X": batch_bad(2).filter(lambda b: not (isinstance(b.value, np.ndarray) and b.value.size == 0)),
        "Y": batch_bad(2).filter(lambda b: b.value is not None and not (isinstance(b.value, np.ndarray)
                                                                         and b.value.size == 0)),
    }, examples=80),
    Case("ProductKernel.gram", _gram(ProductKernel(RadialKernel(dim=2), RadialKernel(dim=1), 2)),
         dict(Z=np.random.default_rng(2).uniform(-1, 1, (4, 3))), {
             "Z": batch_bad(3).filter(lambda b: not (isinstance(b.value, np.ndarray) and b.value.size == 0)),
             "Z2": batch_bad(3).filter(lambda b: b.value is not None and not (isinstance(b.value, np.ndarray)
                                                                               and b.value.size == 0)),
         }, examples=80),
    Case("RadialKernel.casadi", _casadi_kernel, dict(x=ca.SX.sym("x", 2), centres=GRAM_X), {
        "x": bads(ca.SX.sym("x", 3), "x", None, np.array([0.1 + 1j, 0.0]), ca.SX.sym("x", 2, 2), name="x"),
        "centres": st.one_of(with_nonfinite((4, 2)), wrong_dtypes((4, 2)), bads(np.zeros((4, 3)),
                                                                                 np.zeros((4, 2, 1)))).map(
            lambda b: Bad(b.value, b.must, "centres")),
    }, examples=80),
    Case("kernel_from_dict", lambda ctx, d: kernel_from_dict(d), dict(d=RadialKernel(dim=2).to_dict()), {
        "d": st.one_of(
            bads(None, [1], "RadialKernel", {"type": "Gaussian"}, {"type": "RadialKernel", "zz_bogus": 1},
                 {"type": "LinearRadialKernel"}, {"type": "LinearRadialKernel", "radial": 5},
                 {"type": "ProductKernel", "first": {"type": "RadialKernel"}, "second": 5, "split": 1},
                 {"type": "RadialKernel", "scale": -1.0}, {"type": "RadialKernel", "k": "2"}),
            st.dictionaries(st.sampled_from(["type", "dim", "k", "scale", "radial", "split"]), JSON_VALUES,
                            max_size=4).map(lambda d: Bad(d, False)),
        ).map(lambda b: Bad(b.value, b.must, ("kernel parameters", "type", "scale", "dim", "k", "split",
                                              "radial", "zz_bogus"))),
    }, examples=120),
]


# ------------------------------------------------------------------ command line
class WorkStarted(Exception):
    """Raised by the stubbed execution: the arguments were accepted and the work would start now."""


class UsageExit(ValueError):
    """``kncontrol`` exited with a usage error (status 2); the message is what it printed."""


def _stub_work(monkeypatch):
    import comparisons.studies.cstr_synthesis as s1
    import comparisons.studies.landau_stuart as s2
    import comparisons.studies.tank as s3

    def started(*args, **kwargs):
        raise WorkStarted()

    import comparisons.engine.scheduler as scheduler

    monkeypatch.setattr(scheduler, "execute", started)
    for mod in (s1, s2, s3):
        monkeypatch.setattr(mod, "run", started)


def run_cli(argv):
    """``kncontrol.cli.main(argv)``: returns ``"started"``/the exit status, or raises :class:`UsageExit`."""
    from kncontrol.cli import main

    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            return main(list(argv))
    except WorkStarted:
        return "started"
    except SystemExit as exc:
        if exc.code in (0, None):
            return 0
        raise UsageExit(err.getvalue().strip()) from None


COUNT_FLAGS = ("--orbits", "--steps", "--m", "--candidates", "--workers")
BAD_COUNTS = ("0", "-1", "1.5", "abc", "", "1e3", "0x10", "2 3")


@st.composite
def argv_compare(draw, ctx_paths):
    """``compare cstr`` with valid options, and at most one bad option (its flag is returned)."""
    out_ok, bad_out = ctx_paths
    opts = {"--out": str(out_ok), "--only": "lqr"}
    for flag in draw(st.lists(st.sampled_from(COUNT_FLAGS + ("--seed",)), max_size=3, unique=True)):
        opts[flag] = str(draw(st.integers(1, 5)))
    kind = draw(st.sampled_from(["none", "count", "seed", "only", "extended", "sweep", "dask", "out", "cache",
                                 "unknown", "model"]))
    extra, name = [], None
    if kind == "count":
        name = draw(st.sampled_from(COUNT_FLAGS))
        opts[name] = draw(st.sampled_from(BAD_COUNTS))
    elif kind == "seed":
        name, opts["--seed"] = "--seed", draw(st.sampled_from(("-1", "x", "1.0", "")))
    elif kind == "only":
        name, opts["--only"] = "--only", draw(st.sampled_from(("", ",", "foo", "lqr,foo", " ,lqr_x")))
    elif kind == "extended":
        name = "--extended"
        extra.append("--extended")
    elif kind == "sweep":
        name, opts["--sweep"] = "--sweep", draw(st.sampled_from(("x", "seeds=3:1", "seeds=-1:2", "seeds=a:b",
                                                                   "foo=0:2", "seeds=1", "")))
    elif kind == "dask":
        name, opts["--dask"] = "--dask", draw(st.sampled_from(("", "  ")))
    elif kind in ("out", "cache"):
        name = f"--{kind}"
        opts[name] = draw(st.sampled_from([str(bad_out), str(bad_out / "sub"), ""]))
    elif kind == "unknown":
        name = draw(st.text(alphabet=string.ascii_lowercase, min_size=1, max_size=5).map(lambda t: "--zz-" + t))
        extra.append(name)
    elif kind == "model":
        name = ("model", "benchmark")
        model = draw(st.sampled_from(["tankk", "CSTR", "", "cstr2", "nosuch.py:bench"]))
        argv = ["compare", model] + [t for kv in opts.items() for t in kv]
        return argv, name
    argv = ["compare", "cstr"] + [t for kv in opts.items() for t in kv] + extra
    return argv, name


@st.composite
def argv_other(draw, ctx_paths):
    out_ok, bad_out = ctx_paths
    kind = draw(st.sampled_from(["study", "study-bad-name", "study-m", "study-seed", "study-out", "models",
                                 "command", "none"]))
    if kind == "study":
        return ["study", draw(st.sampled_from(["tank", "cstr-synthesis", "landau-stuart"])), "--out",
                str(out_ok)], None
    if kind == "study-bad-name":
        return ["study", draw(st.sampled_from(["Tank", "", "cstr", "zz"]))], "name"
    if kind == "study-m":
        return ["study", "tank", "--m", draw(st.sampled_from(BAD_COUNTS))], "--m"
    if kind == "study-seed":
        return ["study", "tank", "--seed", draw(st.sampled_from(("-1", "x")))], "--seed"
    if kind == "study-out":
        return ["study", "tank", "--out", draw(st.sampled_from([str(bad_out / "x"), str(bad_out), ""]))], "--out"
    if kind == "models":
        return ["models"], None
    if kind == "command":
        return [draw(st.sampled_from(["compair", "Models", "run", "--zz"]))], ("COMMAND", "--zz")
    return [], "COMMAND"


def test_cli_arguments_are_named(ctx, monkeypatch):
    """``kncontrol.cli.main([...])``: valid arguments reach the (stubbed) work, bad ones are usage errors
    naming the flag, printed before any work starts."""
    _stub_work(monkeypatch)
    paths = (ctx.tmp / "cli-out", ctx.a_file)

    @settings(max_examples=max(1, round(400 * FUZZ_SCALE)), deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    @given(st.one_of(argv_compare(paths), argv_other(paths)))
    def example(drawn):
        argv, name = drawn
        out = assert_named_error(run_cli, argv, arg_name=name, must_raise=name is not None, entry="cli.main")
        if name is None:
            assert out in ("started", 0), (argv, out)

    example()


# ===================================================================== the harness over the table
# Rows once xfailed (known failures, each with its inputs), kept as ordinary cases since they were fixed.
XFAIL_CASES = [
    Case("KoopmanNemytskii.evaluate", _kn_method("evaluate"), dict(cost=Ref("cost"), V=Ref("V"), X0=Ref("X0")), {
        "family": bads("f", 5, name="family")},
         include_valid=False, examples=4, id="KoopmanNemytskii.evaluate-family"),
    Case("synthesize", lambda ctx, **kw: synthesize(**kw), SYN_VALID, {
        "seed": bads(-1, name="seed"),
        "sos_options": bads(5, "lam", name="sos_options"),
        "candidates": bads(np.zeros((8, 2)), np.array([[0.1, 0.2], [0.3, 0.4]]), name="candidates")},
         include_valid=False, examples=10, id="synthesize-seed-sos_options-candidates"),
]


def test_synthesize_with_an_unstable_open_loop_model_raises_no_linalg_error():
    """Valid input (an input-state model fitted on m = 120 open-loop snapshots, the 3-parameter family):
    synthesize must return, or raise a named error, never numpy's LinAlgError."""
    from kncontrol.systems.cost import QuadraticCost

    def mpc_cost(horizon):                       # the CSTR's cost: |x|^2 + a^2 per stage, 3|x|^2 terminal
        return QuadraticCost.create(2, 1, Q=1.0, R=1.0, Qf=3.0, horizon=horizon)

    model = InputStateKoopman(state_kernel=LinearRadialKernel(k=2)).fit(
        sample_open_loop(cstr.plant(), 120, seed=7))
    X0 = np.random.default_rng(1).uniform(-0.25, 0.25, (50, 2))
    assert_named_error(synthesize, model, cstr.policy_family(3), mpc_cost(25), X0, n_candidates=16, seed=0,
                       polish_evaluations=16, polish_iterations=4, entry="synthesize (xfail)")


@pytest.mark.parametrize("case", [c.param() for c in CASES + XFAIL_CASES])
def test_entry_point_bad_input_is_named(case, ctx):
    run_case(case, ctx)


def test_assert_named_error_catches_what_it_should():
    """The harness itself: it must fail on each kind of violation (else every test above is vacuous)."""
    def raises(exc):
        def f():
            raise exc
        return f

    check = dict(entry="harness self-test")
    assert isinstance(assert_named_error(raises(ValueError("x must be finite")), arg_name="x", **check), ValueError)
    assert assert_named_error(lambda: 7, **check) == 7
    for exc, name in [(IndexError("x"), "x"), (KeyError("x"), "x"), (ZeroDivisionError("x"), "x"),
                      (np.linalg.LinAlgError("x singular"), "x"), (RuntimeError("x: casadi"), "x"),
                      (AttributeError("x"), "x"), (ValueError("expected finite values"), "x"),
                      (ValueError("x bad"), None)]:
        with pytest.raises(AssertionError):
            assert_named_error(raises(exc), arg_name=name, **check)
    with pytest.raises(AssertionError, match="accepted the bad"):
        assert_named_error(lambda: 1, arg_name="x", must_raise=True, **check)
    with pytest.raises(AssertionError, match="ComplexWarning"):
        assert_named_error(lambda: np.asarray(np.array([1 + 1j]), dtype=float), arg_name="x", **check)
    global CALL_LIMIT_S
    old, CALL_LIMIT_S = CALL_LIMIT_S, 0.05
    try:
        with pytest.raises(pytest.fail.Exception, match="no answer"):
            assert_named_error(lambda: [None for _ in iter(int, 1)], arg_name="x", **check)   # never ends
    finally:
        CALL_LIMIT_S = old
    COUNTS.pop("harness self-test")


# ===================================================================== files
def test_truncated_controller_files_are_refused_at_every_length(ctx):
    """Every proper prefix of a saved controller is refused with a 'controller file' error, never loaded."""
    text = ctx.law_file.read_text()
    for n in range(0, len(text), max(1, len(text) // 120)):
        exc = assert_named_error(_load_text, ctx, text=text[:n], arg_name="controller file", must_raise=True,
                                 entry="ExplicitController.load")
        assert str(ctx.tmp / "candidate.json") in str(exc)
    back = _load_text(ctx, text=text)
    np.testing.assert_array_equal(back.params, ctx.law.params)


def test_controller_save_to_an_impossible_path_names_it(ctx):
    """``save`` into a path under a regular file, or onto a folder: an ``OSError`` (the standard answer
    of file functions) naming the path, and nothing created in the folder."""
    before = _folder_state(ctx.a_file.parent)
    for path in (ctx.a_file / "law.json", ctx.a_file / "sub" / "law.json", ctx.tmp / "folder"):
        if path.name == "folder":
            path.mkdir()
        assert_named_error(ctx.law.save, path, arg_name=str(path), must_raise=True,
                           allow=(OSError,), entry="ExplicitController.save")
        if path.name == "folder":
            assert list(path.iterdir()) == []
            path.rmdir()
    assert _folder_state(ctx.a_file.parent) == before
    assert_named_error(ctx.law.save, ctx.tmp / "fine.json", entry="ExplicitController.save")
    assert ExplicitController.load(ctx.tmp / "fine.json").params.tolist() == ctx.law.params.tolist()
    (ctx.tmp / "fine.json").unlink()


def _partial_writer(fail_with):
    """A replacement of ``Path.write_text``/``write_bytes``: writes half the data, then raises."""
    def write(self, data, *args, **kwargs):
        with open(self, "wb" if isinstance(data, bytes) else "w") as fh:
            fh.write(data[: len(data) // 2])
        raise fail_with
    return write


def _break_file_writes(monkeypatch, fail_with):
    """Every file opened for writing through ``pathlib`` writes half of what it is given, then raises
    ``fail_with``: ``Path.open`` (so :func:`comparisons.engine.cache.atomic_write`) returns a :class:`_HalfWriter`,
    and ``Path.write_text``/``write_bytes`` write half the data. Whatever way a writer goes, it is stopped
    with bytes on disk."""
    real_open = Path.open

    def open_half(self, mode="r", *args, **kwargs):
        fh = real_open(self, mode, *args, **kwargs)
        return _HalfWriter(fh, fail_with) if any(c in mode for c in "wax+") else fh

    monkeypatch.setattr(Path, "open", open_half)
    monkeypatch.setattr(Path, "write_text", _partial_writer(fail_with))
    monkeypatch.setattr(Path, "write_bytes", _partial_writer(fail_with))


def _folder_state(folder: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


INTERRUPTS = [pytest.param(KeyboardInterrupt(), id="KeyboardInterrupt"),
              pytest.param(OSError(errno.ENOSPC, "No space left on device"), id="ENOSPC")]


@pytest.mark.parametrize("interrupt", INTERRUPTS)
def test_interrupted_controller_serialiser_leaves_no_file(ctx, tmp_path, monkeypatch, interrupt):
    """The serialiser itself interrupted (before any byte is written): nothing on disk, old file intact."""
    target = tmp_path / "law.json"
    ctx.law.save(target)
    before = _folder_state(tmp_path)

    def broken(self):
        raise interrupt

    monkeypatch.setattr(ExplicitController, "to_dict", broken)
    with pytest.raises(type(interrupt)):
        ctx.law.save(target)
    assert _folder_state(tmp_path) == before


@pytest.mark.parametrize("interrupt", INTERRUPTS)
def test_controller_write_interrupted_mid_file_leaves_no_partial_file(ctx, tmp_path, monkeypatch, interrupt):
    """``save`` stopped with half the JSON on disk: the old file, whole, and nothing else."""
    target = tmp_path / "law.json"
    ctx.law.save(target)
    before = _folder_state(tmp_path)
    _break_file_writes(monkeypatch, interrupt)
    with pytest.raises(type(interrupt)):
        ctx.law.save(target)
    monkeypatch.undo()
    assert _folder_state(tmp_path) == before           # the old file, and nothing else
    assert ExplicitController.load(target).params.tolist() == ctx.law.params.tolist()


def test_controller_save_onto_a_folder_leaves_nothing_behind(ctx, tmp_path):
    """The rename onto a folder fails after the whole file was written: its temporary is removed."""
    (tmp_path / "folder").mkdir()
    with pytest.raises(OSError, match=re.escape(str(tmp_path / "folder"))):
        ctx.law.save(tmp_path / "folder")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["folder"]
    assert list((tmp_path / "folder").iterdir()) == []


@pytest.mark.parametrize("interrupt", INTERRUPTS)
def test_study_json_write_interrupted_leaves_no_partial_file(tmp_path, monkeypatch, interrupt):
    from comparisons.engine.outputs import write_json

    write_json(tmp_path / "results.json", {"a": 1})
    before = _folder_state(tmp_path)
    _break_file_writes(monkeypatch, interrupt)
    with pytest.raises(type(interrupt)):
        write_json(tmp_path / "results.json", {"a": 2})
    monkeypatch.undo()
    assert _folder_state(tmp_path) == before
    assert json.loads((tmp_path / "results.json").read_text()) == {"a": 1}
    write_json(tmp_path / "results.json", {"a": 2, "b": np.float64(0.5), "c": float("nan")})
    assert json.loads((tmp_path / "results.json").read_text()) == {"a": 2, "b": 0.5, "c": None}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.json"]


@pytest.mark.parametrize("interrupt", INTERRUPTS)
def test_snapshots_write_interrupted_leaves_no_partial_file(ctx, tmp_path, monkeypatch, interrupt):
    """``Snapshots.save`` stopped after 100 bytes of the archive (whether ``np.savez`` is given a path or
    a file), and with every ``pathlib`` write broken: the old archive, whole, and nothing else."""
    ctx.snaps.save(tmp_path / "s.npz")
    before = _folder_state(tmp_path)
    real = np.savez

    def half(file, *args, **kwargs):
        buf = io.BytesIO()
        real(buf, *args, **kwargs)
        if hasattr(file, "write"):
            file.write(buf.getvalue()[:100])
            file.flush()
        else:
            with open(file, "wb") as fh:
                fh.write(buf.getvalue()[:100])
        raise interrupt

    for broken in ("savez", "pathlib"):
        if broken == "savez":
            monkeypatch.setattr(np, "savez", half)
        else:
            _break_file_writes(monkeypatch, interrupt)
        with pytest.raises(type(interrupt)):
            ctx.snaps.save(tmp_path / "s.npz")
        monkeypatch.undo()
        assert _folder_state(tmp_path) == before, broken
    back = Snapshots.load(tmp_path / "s.npz")
    assert back.data_hash() == ctx.snaps.data_hash()


def test_snapshots_read_lists_as_arrays_and_refuse_complex():
    """Lists are read with ``as_array`` (the same float64 arrays); complex or string fields are refused."""
    back = Snapshots(_S.x.tolist(), _S.v.tolist(), _S.a.tolist(), _S.y.tolist())
    for k in "xvay":
        assert getattr(back, k).dtype == np.float64
        np.testing.assert_array_equal(getattr(back, k), getattr(_S, k))
    assert back.data_hash() == _S.data_hash()
    with pytest.raises(TypeError, match=r"Snapshots\.v must be real"):
        Snapshots(_S.x, _S.v + 1j, _S.a, _S.y)
    with pytest.raises(TypeError, match=r"Snapshots\.a must be numeric"):
        Snapshots(_S.x, _S.v, _S.a.astype(str), _S.y)


@pytest.mark.parametrize("interrupt", INTERRUPTS)
def test_atomic_write_interrupted_mid_file_keeps_the_old_file(tmp_path, interrupt):
    from kncontrol._io import atomic_write

    target = tmp_path / "table.csv"
    target.write_text("old\n")

    def writer(fh):
        fh.write("new, half")
        fh.flush()                     # bytes really on disk in the temporary file
        raise interrupt

    with pytest.raises(type(interrupt)):
        atomic_write(target, writer)
    assert _folder_state(tmp_path) == {"table.csv": b"old\n"}
    atomic_write(target, lambda fh: fh.write("new\n"))
    assert _folder_state(tmp_path) == {"table.csv": b"new\n"}


@pytest.mark.parametrize("interrupt", INTERRUPTS)
def test_cache_put_interrupted_mid_pickle_leaves_no_entry(tmp_path, monkeypatch, interrupt):
    import pickle

    from comparisons.engine.cache import ArtefactCache

    cache = ArtefactCache(tmp_path)
    key = cache.key("kn_synthesis_2", "abc", {"m": 10})
    cache.put(key, {"params": [1.0]})
    before = _folder_state(tmp_path)
    real = pickle.dump

    def half(obj, fh, *args, **kwargs):
        fh.write(pickle.dumps(obj)[:5])
        fh.flush()
        raise interrupt

    monkeypatch.setattr(pickle, "dump", half)
    with pytest.raises(type(interrupt)):
        cache.put(key, {"params": [2.0]})
    monkeypatch.setattr(pickle, "dump", real)
    assert _folder_state(tmp_path) == before
    assert cache.get(key) == {"params": [1.0]}


class _HalfWriter:
    """A file object whose ``write`` writes half of what it is given, then raises ``interrupt``."""

    def __init__(self, fh, interrupt):
        self._fh, self._interrupt = fh, interrupt

    def write(self, data):
        self._fh.write(data[: max(1, len(data) // 2)])
        self._fh.flush()
        raise self._interrupt

    def __getattr__(self, name):
        return getattr(self._fh, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._fh.close()
        return False


@pytest.mark.parametrize("interrupt", INTERRUPTS)
def test_compare_outputs_interrupted_mid_file_leave_no_partial_file(tmp_path, monkeypatch, interrupt):
    """``write_outputs`` of ``kncontrol compare`` stopped half-way through each of its files in turn (a
    full disk, Ctrl-C): every file is then the previous run's, complete; nothing else is left."""
    from comparisons import compare
    from comparisons.engine.outputs import write_outputs

    res = compare("cstr", orbits=2, steps=3, strategies=["lqr"], figures=True, progress=False, workers=1)
    write_outputs(res, tmp_path / "second", True, ["second run"])
    second = _folder_state(tmp_path / "second")
    folder = tmp_path / "out"
    real_open = Path.open
    for victim in sorted(second):
        write_outputs(res, folder, True, ["first run"])
        first = _folder_state(folder)
        assert sorted(first) == ["orbits.png", "results.json", "run.log", "run_log.json", "table.csv", "table.md"]

        def open_half(self, mode="r", *args, _victim=victim, **kwargs):
            fh = real_open(self, mode, *args, **kwargs)
            if "w" in mode and (self.name == _victim or self.name.startswith(f".{_victim}.")):
                return _HalfWriter(fh, interrupt)
            return fh

        monkeypatch.setattr(Path, "open", open_half)
        with pytest.raises(type(interrupt)):
            write_outputs(res, folder, True, ["second run"])
        monkeypatch.undo()
        now = _folder_state(folder)
        assert sorted(now) == sorted(first), (victim, sorted(now))          # no temporary left
        assert now[victim] == first[victim], victim                          # the old file, whole
        for name, data in now.items():                                       # the others: old or new, whole
            if name == "orbits.png":
                assert data.startswith(b"\x89PNG") and data.endswith(b"IEND\xaeB`\x82"), name
            elif name == "run_log.json":                                     # holds times: parse it
                assert json.loads(data)["log"] in (["first run"], ["second run"]), name
            else:
                assert data in (first[name], second[name]), name


def test_compare_out_under_a_regular_file_fails_before_any_work(ctx, monkeypatch):
    """``kncontrol compare cstr --out FILE/sub``: a usage error naming --out, and the work never starts.

    Run as root, a chmod-ed folder would still be writable; a path under a regular file cannot be
    created by anyone."""
    _stub_work(monkeypatch)
    for out in (ctx.a_file / "sub", ctx.a_file, ctx.a_file / "a" / "b"):
        with pytest.raises(UsageExit, match=r"--out: expected a writable folder"):
            run_cli(["compare", "cstr", "--out", str(out)])
    assert run_cli(["compare", "cstr", "--out", str(ctx.tmp / "fresh" / "out")]) == "started"
    assert not (ctx.tmp / "fresh").exists()          # checking creates nothing


def test_compare_out_in_a_read_only_folder_fails_before_any_work(ctx, monkeypatch, tmp_path):
    """A folder without write permission, simulated with ``os.access`` (root ignores chmod)."""
    _stub_work(monkeypatch)
    ro = tmp_path / "read-only"
    ro.mkdir()
    real_access = os.access

    def access(path, mode, *args, **kwargs):
        if Path(path) == ro and mode & os.W_OK:
            return False
        return real_access(path, mode, *args, **kwargs)

    monkeypatch.setattr(os, "access", access)
    for out in (ro, ro / "sub"):
        with pytest.raises(UsageExit, match=r"--out: expected a writable folder.*not writable"):
            run_cli(["compare", "cstr", "--out", str(out)])
        with pytest.raises(UsageExit, match=r"--cache: expected a writable folder"):
            run_cli(["compare", "cstr", "--cache", str(out)])
    with pytest.raises(UsageExit, match=r"--out: expected a writable folder"):
        run_cli(["study", "tank", "--out", str(ro / "tank")])
    from comparisons import compare

    with pytest.raises(ValueError, match=r"out: expected a writable folder"):
        compare("cstr", strategies=["lqr"], out=ro / "x", progress=False)
    assert list(ro.iterdir()) == []
