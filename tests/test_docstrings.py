"""Every public signature agrees with its numpydoc ``Parameters`` section.

After python-control's ``control/tests/docstrings_test.py``: the docstrings are parsed by
numpydoc's own parser (:mod:`numpydoc.docscrape`), not by a hand-written one, and compared with
:func:`inspect.signature`. The public callables are every name in ``kncontrol.__all__`` and in the
``__all__`` of each public subpackage (``kncontrol.SUBMODULES``): the functions, the exported
classes (their constructor, documented in the class docstring) and the public methods of the
exported classes (``__call__`` included), inherited ones included (each function object is checked
once).

For each of them the ``Parameters`` section must

* list exactly the signature's parameters, by name and in order (``self``/``cls`` excluded,
  ``*args``/``**kwargs`` written with their stars and only where the signature has them);
* give each one as ``name : type`` when the parameter has no default, and as
  ``name : type, default=<value>`` when it has one, where ``<value>`` is a Python literal equal to
  the signature's default (``default=0``, ``default="auto"``, ``default=None``,
  ``default=(0.5, 1.0)``), or, for a default that has no literal (``inf``, a dataclass factory),
  the default's ``repr`` (``default=inf``) or, for a dataclass field built by a factory, the
  factory's call (``default=dict()``, ``default=list()``);
* when the type lists the choices (``{"auto", "dense"}``), include the default among them.

A dataclass or a named tuple may document its fields in an ``Attributes`` section instead (its
fields are its constructor's parameters); they are then checked in the same way. A callable
without parameters needs no ``Parameters`` section. There is no exemption table.
"""
from __future__ import annotations

import ast
import dataclasses
import importlib
import inspect
import math
import re
import warnings

import numpy as np
import pytest
from numpydoc.docscrape import NumpyDocString

import kncontrol

_DEFAULT = re.compile(r",\s*default\s*=\s*(?P<value>.+?)\s*$")
_SKIP_ARGS = ("self", "cls")


# ---------------------------------------------------------------------------------------------
# what is public
# ---------------------------------------------------------------------------------------------
def _public_modules():
    mods = [kncontrol]
    for name in kncontrol.SUBMODULES:
        if name == "baselines":      # a deprecated alias of kncontrol.control, whose objects are walked there
            continue
        mod = importlib.import_module(f"kncontrol.{name}")
        if getattr(mod, "__all__", None) is not None:
            mods.append(mod)
    return mods


def _own_constructor(cls) -> bool:
    """Whether ``cls`` has a constructor written in kncontrol (not object's, an exception's or typing's)."""
    for klass in cls.__mro__:
        if klass is object:
            return False
        for meth in ("__init__", "__new__"):
            fn = klass.__dict__.get(meth)
            if fn is None:
                continue
            module = getattr(fn, "__module__", None) or ""
            if module == "typing":            # Protocol's placeholder __init__
                return False
            if module.startswith("kncontrol") or dataclasses.is_dataclass(klass) or (
                    meth == "__new__" and hasattr(klass, "_fields")):   # dataclass / namedtuple
                return klass.__module__.startswith("kncontrol")
            return False
    return False


def _methods(cls):
    """``(qualified name, function)`` of the public methods of ``cls``, inherited ones included."""
    for name in sorted(dir(cls)):
        if name.startswith("_") and name != "__call__":
            continue
        raw = inspect.getattr_static(cls, name)
        fn = raw.__func__ if isinstance(raw, (staticmethod, classmethod)) else raw
        if not inspect.isfunction(fn) or not (fn.__module__ or "").startswith("kncontrol"):
            continue
        yield f"{fn.__module__}.{fn.__qualname__}", fn


def public_callables():
    """``[(qualified name, object)]`` of every public callable, each object once."""
    out, seen = [], set()

    def add(name, obj):
        key = obj.__func__ if hasattr(obj, "__func__") else obj
        if id(key) not in seen:
            seen.add(id(key))
            out.append((name, obj))

    for mod in _public_modules():
        for name in mod.__all__:
            obj = getattr(mod, name)
            if inspect.isclass(obj):
                if _own_constructor(obj):
                    add(f"{obj.__module__}.{obj.__qualname__}", obj)
                for qual, fn in _methods(obj):
                    add(qual, fn)
            elif callable(obj) and not inspect.ismodule(obj):
                target = inspect.unwrap(obj)
                add(f"{target.__module__}.{target.__qualname__}", obj)
    return out


# ---------------------------------------------------------------------------------------------
# the check
# ---------------------------------------------------------------------------------------------
def _signature_params(obj):
    sig = inspect.signature(obj)
    params = list(sig.parameters.values())
    if not inspect.isclass(obj) and params and params[0].name in _SKIP_ARGS:
        params = params[1:]                       # a method's self / a classmethod's cls
    return params


def _written_name(p: inspect.Parameter) -> str:
    if p.kind is p.VAR_POSITIONAL:
        return f"*{p.name}"
    if p.kind is p.VAR_KEYWORD:
        return f"**{p.name}"
    return p.name


def _is_record(obj) -> bool:
    """A dataclass or a named tuple: its fields are its constructor's parameters."""
    return inspect.isclass(obj) and (dataclasses.is_dataclass(obj) or
                                     (issubclass(obj, tuple) and hasattr(obj, "_fields")))


def _dataclass_factory(obj, name):
    if inspect.isclass(obj) and dataclasses.is_dataclass(obj):
        for f in dataclasses.fields(obj):
            if f.name == name and f.default_factory is not dataclasses.MISSING:
                return f.default_factory
    return None


def _same(a, b) -> bool:
    if type(a) is not type(b) and not (isinstance(a, float) and isinstance(b, float)):
        return False
    if isinstance(a, float) and math.isnan(a):
        return math.isnan(b)
    if isinstance(a, (tuple, list)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, np.ndarray):
        return np.array_equal(a, b)
    return a == b


def default_matches(written: str, actual, factory=None) -> bool:
    """Whether the docstring's ``default=<written>`` names the signature's default ``actual``."""
    if factory is not None:
        return written.replace(" ", "") in (f"{factory.__name__}()", f"{factory.__module__}.{factory.__name__}()")
    try:
        value = ast.literal_eval(written)
    except (ValueError, SyntaxError):
        return written == repr(actual)
    return _same(value, actual)


def check(obj) -> list[str]:
    """The problems of ``obj``'s docstring against its signature (empty when they agree)."""
    try:
        params = _signature_params(obj)
    except (TypeError, ValueError):
        return []
    text = inspect.getdoc(obj) or ""
    with warnings.catch_warnings():
        warnings.simplefilter("error")        # a malformed section is a problem, not a warning
        try:
            doc = NumpyDocString(text)
        except Exception as err:            # numpydoc raises ValueError or warns on bad sections
            return [f"numpydoc cannot parse the docstring: {err}"]
    section = doc["Parameters"]
    if not section and _is_record(obj):
        section = doc["Attributes"]           # a record's fields are its constructor's parameters
    entries = []
    for entry in section:
        for name in entry.name.split(","):
            entries.append((name.strip().replace("\\*", "*"), entry.type))
    want = [_written_name(p) for p in params]
    got = [name for name, _ in entries]
    problems = []
    if got != want:
        problems.append(f"Parameters lists {got}, the signature has {want}")
    by_name = dict(entries)
    for p in params:
        name = _written_name(p)
        if name not in by_name:
            continue
        typ = by_name[name]
        m = _DEFAULT.search(typ)
        base = typ[:m.start()].strip() if m else typ.strip()
        if not base and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD):
            problems.append(f"{name}: no type (write `{name} : type`)")
        if p.default is p.empty:
            if m:
                problems.append(f"{name}: has no default, but the docstring says default={m['value']}")
        elif m is None:
            problems.append(f"{name}: default {p.default!r} is not written (`{name} : type, default=...`)")
        elif not default_matches(m["value"], p.default, _dataclass_factory(obj, p.name)):
            problems.append(f"{name}: docstring says default={m['value']}, the signature has {p.default!r}")
        choices = _choices(base)
        if choices is not None and p.default is not p.empty and p.default is not None \
                and p.default not in choices:
            problems.append(f"{name}: the default {p.default!r} is not among the choices {base}")
    return problems


def _choices(typ: str):
    """The literals of a ``{"a", "b"}`` type (``None`` if the type does not start with one)."""
    m = re.match(r"^\{(.*?)\}", typ)
    if m is None:
        return None
    try:
        return ast.literal_eval(f"[{m[1]}]")
    except (ValueError, SyntaxError):
        return None


# ---------------------------------------------------------------------------------------------
# tests
# ---------------------------------------------------------------------------------------------
_CALLABLES = public_callables()


def test_the_walk_covers_the_package():
    """The walk finds the exported functions, classes and methods (a vacuous walk would pass)."""
    names = {name for name, _ in _CALLABLES}
    for expected in ("kncontrol.synthesis.synthesizer.synthesize",
                     "kncontrol.learning.koopman_nemytskii.KoopmanNemytskii",
                     "kncontrol.learning.policy_evaluation.PolicyEvaluation.evaluate",
                     "kncontrol.policies.family.PolicyFamily.__call__",
                     "kncontrol.systems.plant.Plant.simulate",
                     "kncontrol.control.lqr.lqr"):
        assert expected in names, expected
    assert len(_CALLABLES) > 150


@pytest.mark.parametrize("name, obj", _CALLABLES, ids=[n for n, _ in _CALLABLES])
def test_parameters_match_signature(name, obj):
    problems = check(obj)
    assert not problems, f"{name}:\n  " + "\n  ".join(problems)


# ---------------------------------------------------------------------------------------------
# the check catches planted mistakes
# ---------------------------------------------------------------------------------------------
def _good(x, y=0, *, mode="auto", tol=1e-8, box=(0.5, 2.0), out=None, **options):
    """Planted.

    Parameters
    ----------
    x : ndarray
        A.
    y : int, default=0
        B.
    mode : {"auto", "dense"}, default="auto"
        C.
    tol : float, default=1e-8
        D.
    box : tuple of float, default=(0.5, 2.0)
        E.
    out : str or None, default=None
        F.
    **options
        G.
    """


def _with_doc(doc):
    def f(x, y=0, *, mode="auto", tol=1e-8, box=(0.5, 2.0), out=None, **options):
        pass
    f.__doc__ = doc
    return f


def test_planted_good_docstring_passes():
    assert check(_good) == []


@pytest.mark.parametrize("old, new, message", [
    ("y : int, default=0", "y : int, default=1", "docstring says default=1, the signature has 0"),
    ("y : int, default=0", "y : int, default=False", "docstring says default=False, the signature has 0"),
    ('default="auto"', 'default="dense"', "docstring says default=\"dense\", the signature has 'auto'"),
    ("default=1e-8", "default=1e-6", "the signature has 1e-08"),
    ("default=(0.5, 2.0)", "default=(0.5, 4.0)", "the signature has (0.5, 2.0)"),
    ("out : str or None, default=None", "out : str or None", "default None is not written"),
    ("x : ndarray", "x : ndarray, default=None", "x: has no default"),
    ("x : ndarray", "x :", "x: no type"),
    ('{"auto", "dense"}, default="auto"', '{"dense", "sparse"}, default="auto"', "not among the choices"),
    ("    y : int, default=0\n        B.\n", "", "Parameters lists ['x', 'mode'"),
    ("    **options\n        G.\n", "", "the signature has ['x', 'y', 'mode', 'tol', 'box', 'out', '**options']"),
])
def test_planted_bad_docstring_is_caught(old, new, message):
    doc = _good.__doc__
    assert old in doc
    problems = check(_with_doc(doc.replace(old, new, 1)))
    assert any(message in p for p in problems), problems


def test_planted_wrong_order_and_extra_parameter_are_caught():
    swapped = _good.__doc__.replace("    x : ndarray\n        A.\n    y : int, default=0\n        B.\n",
                                    "    y : int, default=0\n        B.\n    x : ndarray\n        A.\n")
    assert check(_with_doc(swapped))[0].startswith("Parameters lists ['y', 'x'")
    extra = _good.__doc__.replace("    **options\n", "    *args\n        H.\n    **options\n")
    assert "'*args'" in check(_with_doc(extra))[0]


def test_planted_method_skips_self_and_dataclass_factory():
    @dataclasses.dataclass
    class Planted:
        """Planted.

        Parameters
        ----------
        a : int
            A.
        meta : dict, default=dict()
            B.
        """
        a: int
        meta: dict = dataclasses.field(default_factory=dict)

        def run(self, n=3):
            """Run.

            Parameters
            ----------
            n : int, default=2
                Wrong on purpose.
            """

    assert check(Planted) == []
    assert check(Planted.run) == ["n: docstring says default=2, the signature has 3"]
