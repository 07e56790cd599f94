"""The estimator contract, after scikit-learn's ``base.py`` and ``_param_validation.py``.

- :class:`ParamsMixin` gives ``get_params(deep=True)`` / ``set_params(**p)`` by
  introspecting ``__init__`` (whose parameters are keyword-only and only stored),
  an informative ``__repr__`` that shows the non-default parameters, and
  ``_validate_params()``, which checks the class's declared
  ``_parameter_constraints`` table with :func:`validate_params`.
- :func:`check_is_fitted` is the one "is it fitted" check.

Constraints are lists of accepted alternatives, each one of: ``None``; a type
(``int`` means an integer that is not a bool); an :class:`Options` set of
allowed values; an :class:`Interval` (``Interval(float, 0, None, closed="left")``);
``"boolean"``; ``"positive sequence"`` / ``"non-negative sequence"`` (a non-empty
tuple/list of finite numbers > 0 / >= 0).
"""
from __future__ import annotations

import functools
import inspect
import numbers
import reprlib
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from kncontrol.exceptions import NotFittedError

__all__ = ["Interval", "Keywords", "Options", "ParamsMixin", "check_arguments", "check_is_fitted", "clone",
           "declare_params", "store_params", "validate_params"]


@dataclass(frozen=True)
class Options:
    """One of a finite set of values."""

    values: tuple
    ignore_case: bool = False        # a string is compared lower-cased (the values are given lower-case)

    def accepts(self, value) -> bool:
        if self.ignore_case and isinstance(value, str):
            value = value.lower()
        return isinstance(value, (str, int, float, bool, type(None))) and value in self.values

    def __str__(self) -> str:
        if len(self.values) == 1:
            return repr(self.values[0])
        return "one of " + ", ".join(repr(v) for v in self.values)


@dataclass(frozen=True)
class Interval:
    """A real or integer number in ``[left, right]`` (``None`` = unbounded), closed as stated."""

    kind: type
    left: float | None
    right: float | None
    closed: str = "both"             # "both", "left", "right" or "neither"

    def accepts(self, value) -> bool:
        if isinstance(value, (bool, np.bool_)):
            return False
        if self.kind is int:
            if not isinstance(value, (numbers.Integral, np.integer)):
                return False
        elif not isinstance(value, (numbers.Real, np.floating, np.integer)):
            return False
        v = float(value)
        if not np.isfinite(v):
            return False
        lo_ok = self.left is None or (v >= self.left if self.closed in ("both", "left") else v > self.left)
        hi_ok = self.right is None or (v <= self.right if self.closed in ("both", "right") else v < self.right)
        return lo_ok and hi_ok

    def __str__(self) -> str:
        if self.kind is int and self.left == 1 and self.right is None and self.closed in ("both", "left"):
            return "a positive integer"
        what = "an integer" if self.kind is int else "a finite number"
        lo = "" if self.left is None else ("[" if self.closed in ("both", "left") else "(") + f"{self.left:g}"
        hi = "" if self.right is None else f"{self.right:g}" + ("]" if self.closed in ("both", "right") else ")")
        if self.left is not None and self.right is not None:
            return f"in {lo}, {hi}" if self.kind is not int else f"{what} in {lo}, {hi}"
        if self.left is not None:
            return f"{what} {'>=' if self.closed in ('both', 'left') else '>'} {self.left:g}"
        if self.right is not None:
            return f"{what} {'<=' if self.closed in ('both', 'right') else '<'} {self.right:g}"
        return what


@dataclass(frozen=True)
class Keywords:
    """Keyword arguments passed on to ``target``: a dict, or ``None`` for none."""

    target: str

    def accepts(self, value) -> bool:
        return value is None or isinstance(value, dict)

    def __str__(self) -> str:
        return f"a dict of {self.target} keywords"


def _accepts(constraint, value) -> bool:
    if constraint is None:
        return value is None
    if isinstance(constraint, (Options, Interval, Keywords)):
        return constraint.accepts(value)
    if constraint == "boolean":
        return isinstance(value, (bool, np.bool_))
    if constraint in ("positive sequence", "non-negative sequence"):
        if not isinstance(value, (tuple, list, np.ndarray)):
            return False
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            return False
        ok = arr > 0 if constraint == "positive sequence" else arr >= 0
        return arr.ndim == 1 and arr.size > 0 and bool(np.all(np.isfinite(arr))) and bool(np.all(ok))
    if isinstance(constraint, type):
        if constraint is int:
            return isinstance(value, (numbers.Integral, np.integer)) and not isinstance(value, (bool, np.bool_))
        return isinstance(value, constraint)
    raise TypeError(f"unknown parameter constraint {constraint!r}")  # pragma: no cover - a coding error


def _describe(constraint) -> str:
    if constraint is None:
        return "None"
    if constraint == "boolean":
        return "True or False"
    if constraint == "positive sequence":
        return "a non-empty sequence of finite numbers > 0"
    if constraint == "non-negative sequence":
        return "a non-empty sequence of finite numbers >= 0"
    if isinstance(constraint, type):
        return "an integer" if constraint is int else f"a {constraint.__name__}"
    return str(constraint)


def validate_params(constraints: dict, params: dict, caller: str) -> None:
    """Check every parameter against its declared alternatives; raise naming the first that fails.

    A value that is none of the accepted kinds raises ``TypeError`` when no
    alternative matches its type at all, ``ValueError`` when the type fits but
    the value does not (an out-of-range number, an unknown option).

    Examples
    --------
    >>> validate_params({"rank": [None, Interval(int, 1, None)]}, {"rank": 0}, "KoopmanNemytskii")
    Traceback (most recent call last):
        ...
    ValueError: KoopmanNemytskii: rank must be None or a positive integer; got 0
    """
    for name, value in params.items():
        alternatives = constraints.get(name)
        if alternatives is None:
            continue
        if any(_accepts(c, value) for c in alternatives):
            continue
        words = [_describe(c) for c in alternatives]
        expected = words[0] if len(words) == 1 else ", ".join(words[:-1]) + " or " + words[-1]
        numeric = isinstance(value, (numbers.Real, np.number)) and not isinstance(value, (bool, np.bool_))
        type_fits = any(
            (isinstance(c, Interval) and numeric)
            or (isinstance(c, Options) and isinstance(value, str))
            or (c in ("positive sequence", "non-negative sequence") and isinstance(value, (tuple, list, np.ndarray)))
            for c in alternatives)
        if type_fits:
            raise ValueError(f"{caller}: {name} must be {expected}; got {value!r}")
        raise TypeError(f"{caller}: {name} must be {expected}; got {type(value).__name__} {value!r}")


# ------------------------------------------------------------------ declared checks of free functions
def _is_number(value, integer: bool) -> bool:
    """Whether ``value`` is of an interval's kind: an integer (not a bool), or any real number."""
    if isinstance(value, (bool, np.bool_)):
        return False
    if integer:
        return isinstance(value, (numbers.Integral, np.integer))
    return isinstance(value, (numbers.Real, np.floating, np.integer))


def _bound(interval: Interval) -> str:
    """The interval's bounds as a message states them: ``"> 0"``, ``">= 0"``, ``"in (0.5, 1)"``."""
    lo_in, hi_in = interval.closed in ("both", "left"), interval.closed in ("both", "right")
    if interval.left is not None and interval.right is not None:
        return f"in {'[' if lo_in else '('}{interval.left:g}, {interval.right:g}{']' if hi_in else ')'}"
    if interval.left is not None:
        return f"{'>=' if lo_in else '>'} {interval.left:g}"
    if interval.right is not None:
        return f"{'<=' if hi_in else '<'} {interval.right:g}"
    return "finite"


def _words(constraint, bounds: bool) -> list:
    """How one alternative is named in a message (an interval with its bounds when ``bounds``)."""
    if isinstance(constraint, Interval):
        kind = "an integer" if constraint.kind is int else "a number"
        bound = _bound(constraint)
        return [f"{kind} {bound}" if bounds and bound != "finite" else kind]
    if isinstance(constraint, Options):
        values = constraint.values
        return [repr(values[0])] if len(values) == 1 else [f"one of {values!r}"]
    if isinstance(constraint, str) and constraint == "boolean":
        return ["True", "False"]
    return [_describe(constraint)]


def _kind_fits(constraint, value) -> bool:
    """Whether ``value`` is of the kind ``constraint`` takes, so that its failure is one of value, not of type."""
    if isinstance(constraint, Interval):
        return _is_number(value, constraint.kind is int)
    if isinstance(constraint, Options):
        return isinstance(value, str) and any(isinstance(v, str) for v in constraint.values)
    if isinstance(constraint, str) and constraint in ("positive sequence", "non-negative sequence"):
        return isinstance(value, (tuple, list, np.ndarray))
    return False


def _joined(words: list) -> str:
    return words[0] if len(words) == 1 else ", ".join(words[:-1]) + " or " + words[-1]


def check_arguments(constraints: dict, arguments: dict, caller: str | None = None) -> None:
    """Check each argument against its declared alternatives (as :func:`validate_params`), in the words of
    the free functions' checks; the first that fails raises, naming ``caller``, the argument, what was
    expected and what came in.

    The constraint language is :func:`validate_params`'s (``None``, a type, :class:`Options`,
    :class:`Interval`, ``"boolean"``, the two sequences) and :class:`Keywords`. The exception says
    what failed:

    - the value is of no accepted kind: ``TypeError`` naming the kinds (an interval is ``"an integer"``
      or ``"a number"``); a value that should be an object is shown by its type's name, a scalar by
      its ``repr``;
    - a number of the kind of an interval, outside it: ``ValueError`` stating its bounds (``"> 0"``,
      ``">= 0"``, ``"in (0.5, 1)"``), or ``"finite"`` for NaN and infinities;
    - a string that is no option (or another value of the right kind): ``ValueError`` naming every
      alternative, an :class:`Options` of one value by its value, of several as ``"one of (...)"``.

    Arguments without a constraint are not checked. :func:`declare_params` calls it before the body of
    the function it decorates.

    Examples
    --------
    >>> table = {"n": [Interval(int, 0, None, closed="neither")], "nu": [None, Options(("auto",)),
    ...          Interval(float, 0, None, closed="left")]}
    >>> check_arguments(table, {"n": 2.5}, "f")
    Traceback (most recent call last):
        ...
    TypeError: f: n must be an integer; got 2.5
    >>> check_arguments(table, {"nu": -1.0}, "f")
    Traceback (most recent call last):
        ...
    ValueError: f: nu must be >= 0; got -1.0
    >>> check_arguments(table, {"nu": "big"}, "f")
    Traceback (most recent call last):
        ...
    ValueError: f: nu must be None, 'auto' or a number >= 0; got 'big'
    """
    where = f"{caller}: " if caller else ""
    for name, value in arguments.items():
        alternatives = constraints.get(name)
        if alternatives is None or any(_accepts(c, value) for c in alternatives):
            continue
        numeric = [c for c in alternatives if isinstance(c, Interval) and _is_number(value, c.kind is int)]
        if len(numeric) == 1:
            integral = isinstance(value, (numbers.Integral, np.integer))
            bound = _bound(numeric[0]) if integral or np.isfinite(value) else "finite"
            raise ValueError(f"{where}{name} must be {bound}; got {value!r}")
        if numeric or any(_kind_fits(c, value) for c in alternatives):
            words = [w for c in alternatives for w in _words(c, bounds=True)]
            raise ValueError(f"{where}{name} must be {_joined(words)}; got {value!r}")
        objects = all(c is None or isinstance(c, Keywords) or (isinstance(c, type) and c not in (int, float, str))
                      for c in alternatives)
        got = type(value).__name__ if objects else reprlib.repr(value)
        raise TypeError(f"{where}{name} must be {_joined([w for c in alternatives for w in _words(c, False)])}; "
                        f"got {got}")


def declare_params(constraints: dict):
    """Decorator (after scikit-learn's ``@validate_params``): check a function's arguments against a
    declared table of constraints before its body runs.

    ``constraints`` maps parameter names to lists of accepted alternatives, in the language of
    :func:`check_arguments`. At each call the arguments are bound to the signature
    (``inspect.signature(func).bind``; an unknown or missing argument raises the ``TypeError`` Python
    raises for the undecorated function), the defaults are applied, and every declared argument is checked, defaults included;
    a failure names the function (``Class.method`` for a method), the argument, what was expected and
    what came in. Arrays, and checks that depend on other arguments (shapes, boxes, the model's
    dimensions), stay in the body.

    The wrapper keeps the function's name, docstring, ``__wrapped__`` and ``__signature__``, and
    holds the table, read-only, as ``_parameter_constraints`` (as an estimator class does).

    Examples
    --------
    >>> @declare_params({"n": [Interval(int, 0, None, closed="neither")], "method": [Options(("a", "b"))]})
    ... def f(n, method="a"):
    ...     return n
    >>> f(3), list(inspect.signature(f).parameters)
    (3, ['n', 'method'])
    >>> f(0)
    Traceback (most recent call last):
        ...
    ValueError: f: n must be > 0; got 0
    >>> f(3, method="c")
    Traceback (most recent call last):
        ...
    ValueError: f: method must be one of ('a', 'b'); got 'c'
    """
    def decorate(func):
        sig = inspect.signature(func)
        names = [p.name for p in sig.parameters.values() if p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)]
        unknown = sorted(set(constraints) - set(names))
        if unknown:                                                   # a coding error, caught at import
            raise TypeError(f"declare_params: {func.__qualname__} has no parameter(s) {unknown}")
        for alternatives in constraints.values():
            for c in alternatives:
                _accepts(c, None)                                     # an unknown kind of constraint raises
        is_method = bool(names) and names[0] == "self"

        @functools.wraps(func)
        def checked(*args, **kwargs):
            try:
                bound = sig.bind(*args, **kwargs)
            except TypeError:
                func(*args, **kwargs)           # the call does not bind either: Python's own TypeError
                raise
            bound.apply_defaults()
            owner = f"{type(bound.arguments['self']).__name__}." if is_method else ""
            check_arguments(constraints, bound.arguments, owner + func.__name__)
            return func(*args, **kwargs)

        checked.__signature__ = sig
        checked._parameter_constraints = MappingProxyType(dict(constraints))
        return checked

    return decorate


def check_is_fitted(estimator, attribute: str = "n_samples_") -> None:
    """Raise :class:`~kncontrol.NotFittedError` unless ``estimator`` has the fitted ``attribute``.

    Examples
    --------
    >>> from kncontrol import KoopmanNemytskii
    >>> check_is_fitted(KoopmanNemytskii())
    Traceback (most recent call last):
        ...
    kncontrol.exceptions.NotFittedError: this KoopmanNemytskii is not fitted yet; call fit(snapshots) first
    """
    if not hasattr(estimator, attribute):
        raise NotFittedError(f"this {type(estimator).__name__} is not fitted yet; call fit(snapshots) first")


class ParamsMixin:
    """``get_params`` / ``set_params`` / ``__repr__`` by introspection of ``__init__``."""

    _parameter_constraints: dict = {}

    @classmethod
    def _param_names(cls) -> list[str]:
        sig = inspect.signature(cls.__init__)
        names = []
        for p in sig.parameters.values():
            if p.name == "self":
                continue
            if p.kind in (p.VAR_KEYWORD, p.VAR_POSITIONAL):      # pragma: no cover - a coding error
                raise TypeError(f"{cls.__name__}.__init__ must not take *args or **kwargs")
            names.append(p.name)
        return names

    @classmethod
    def _param_defaults(cls) -> dict:
        sig = inspect.signature(cls.__init__)
        return {p.name: p.default for p in sig.parameters.values() if p.name != "self"}

    def get_params(self, deep: bool = True) -> dict:
        """The constructor parameters as a dict (``deep`` includes nested ``get_params``).

        Parameters
        ----------
        deep : bool, default=True
            Include the parameters of nested objects that have ``get_params``.
        """
        out = {}
        for name in self._param_names():
            value = getattr(self, name)
            if deep and isinstance(value, ParamsMixin):
                for k, v in value.get_params().items():
                    out[f"{name}__{k}"] = v
            out[name] = value
        return out

    def set_params(self, **params):
        """Set constructor parameters; returns ``self``. Unknown names raise ``ValueError``.

        Parameters
        ----------
        **params
            Constructor parameters and their new values.
        """
        valid = set(self._param_names())
        for name, value in params.items():
            if name not in valid:
                raise ValueError(f"{type(self).__name__}.set_params: unknown parameter {name!r}; "
                                 f"valid parameters are {sorted(valid)}")
            setattr(self, name, value)
        return self

    def _validate_params(self) -> None:
        validate_params(self._parameter_constraints, self.get_params(deep=False), type(self).__name__)

    def __repr__(self) -> str:
        defaults = self._param_defaults()
        shown = []
        for name in self._param_names():
            value = getattr(self, name)
            default = defaults.get(name, inspect.Parameter.empty)
            try:
                same = value is default or bool(value == default)
            except Exception:            # arrays and kernels without __eq__ semantics
                same = False
            if not same:
                shown.append(f"{name}={value!r}")
        return f"{type(self).__name__}({', '.join(shown)})"


def clone(estimator):
    """A new unfitted estimator with the same constructor parameters (scikit-learn's ``clone``).

    Examples
    --------
    >>> from kncontrol import KoopmanNemytskii
    >>> clone(KoopmanNemytskii(rank=50, seed=3))
    KoopmanNemytskii(rank=50, seed=3)
    """
    if not isinstance(estimator, ParamsMixin):
        raise TypeError(f"estimator must follow the estimator contract (get_params/set_params); "
                        f"got {type(estimator).__name__}")
    return type(estimator)(**estimator.get_params(deep=False))


def store_params(estimator, arguments: dict) -> None:
    """The whole body of an estimator's ``__init__``: store each argument under its own name.

    Call it as ``store_params(self, locals())`` first thing in ``__init__``, so that the
    constructor only stores its arguments (scikit-learn's contract) and
    :meth:`ParamsMixin.get_params` finds each one by the signature's name.
    """
    for name, value in arguments.items():
        if name not in ("self", "__class__"):
            setattr(estimator, name, value)
