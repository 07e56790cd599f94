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

import inspect
import numbers
from dataclasses import dataclass

import numpy as np

from kncontrol.exceptions import NotFittedError

__all__ = ["Interval", "Options", "ParamsMixin", "check_is_fitted", "clone", "store_params", "validate_params"]


@dataclass(frozen=True)
class Options:
    """One of a finite set of values."""

    values: tuple

    def accepts(self, value) -> bool:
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


def _accepts(constraint, value) -> bool:
    if constraint is None:
        return value is None
    if isinstance(constraint, (Options, Interval)):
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
