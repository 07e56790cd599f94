"""One base for the result objects: :class:`Result` gives ``to_dict()`` from the fields.

A frozen result dataclass inherits :class:`Result` and declares, at class level, what its JSON form
leaves out or adds; ``to_dict()`` then converts every value with :func:`~kncontrol._io.jsonable`
(arrays as lists, numpy scalars as Python ones, nested results by their own ``to_dict()``). The
declarations:

- ``_exclude``: fields left out (the large arrays, kept on the object);
- ``_dict_fields``: the keys in order, replacing the fields (``None``: the dataclass fields);
- ``_dict_extra``: keys appended after them;
- ``_none_if_nonfinite``: ``True`` (every value) or the keys whose non-finite floats become ``None``.

An entry of ``_dict_fields`` or ``_dict_extra`` is a name, or a pair ``(key, path)``: ``path`` is an
attribute, a dotted path (``"settings.orbits"``) or a method to call (``"fallback_counts()"``).
Float dictionary keys are written with ``.6g`` (a ridge grid's ``1e-06``).
"""
from __future__ import annotations

import dataclasses
from typing import ClassVar

from kncontrol._io import jsonable

__all__ = ["Result"]


def _read(obj, path: str):
    """The value at ``path`` on ``obj``: ``"a"``, ``"a.b"`` or ``"a()"``."""
    for part in path.split("."):
        call = part.endswith("()")
        obj = getattr(obj, part[:-2] if call else part)
        if call:
            obj = obj()
    return obj


class Result:
    """``to_dict()`` from the dataclass fields and the class's declarations (see the module docstring).

    Examples
    --------
    >>> import numpy as np
    >>> @dataclasses.dataclass(frozen=True)
    ... class Fit(Result):
    ...     _exclude = ("weights",)
    ...     _dict_extra = (("n_weights", "weights.size"),)
    ...     _none_if_nonfinite = ("error",)
    ...     rank: int
    ...     error: float
    ...     weights: np.ndarray
    >>> Fit(np.int64(2), float("inf"), np.zeros(5)).to_dict()
    {'rank': 2, 'error': None, 'n_weights': 5}
    """

    _exclude: ClassVar[tuple] = ()
    _dict_fields: ClassVar[tuple | None] = None
    _dict_extra: ClassVar[tuple] = ()
    _none_if_nonfinite: ClassVar[bool | tuple] = False

    def _dict_entries(self):
        names = self._dict_fields
        if names is None:
            names = tuple(f.name for f in dataclasses.fields(self))
        names = tuple(n for n in names if n not in self._exclude)
        for entry in (*names, *self._dict_extra):
            yield (entry, entry) if isinstance(entry, str) else entry

    def to_dict(self) -> dict:
        """The JSON-ready form: the declared keys, their values made plain by ``jsonable``."""
        nonfinite = self._none_if_nonfinite
        return {key: jsonable(_read(self, path), nonfinite_as_none=nonfinite is True or key in (nonfinite or ()),
                              key_format=".6g", other=repr)
                for key, path in self._dict_entries()}
