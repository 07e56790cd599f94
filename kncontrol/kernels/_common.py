"""Plumbing shared by the kernel classes: argument checks, point sets, CasADi points, serialisation.

Private module with public names (no module imports a ``_private`` name from
another one): :mod:`kncontrol.kernels.wendland`, :mod:`~kncontrol.kernels.radial`
and :mod:`~kncontrol.kernels.product` import from here.

Serialisation: every kernel class derives from :class:`KernelBase` and is
registered with :func:`register_kernel` (its fields and a builder);
``kernel.to_dict()`` gives a JSON-able dict holding a ``"type"`` key (the class
name) and the constructor arguments, and :func:`kernel_from_dict` (or
``Class.from_dict``) rebuilds the kernel from it.
"""
from __future__ import annotations

import json
from typing import Any, Callable

import casadi as ca
import numpy as np
import scipy.sparse as sp

from kncontrol._io import jsonable
from kncontrol._validation import as_array, as_batch, check_no_kwargs, check_positive

__all__ = [
    "KernelBase",
    "as_point_pair",
    "as_points",
    "casadi_centres",
    "casadi_point",
    "check_dim",
    "check_k",
    "check_scale",
    "check_sparse_flag",
    "finish_sparse",
    "kernel_from_dict",
    "register_kernel",
]

# "type" name -> (class, allowed keys besides "type", builder(fields, name)); register_kernel fills it.
_KERNEL_TYPES: dict[str, tuple[type, tuple, Callable]] = {}


# --------------------------------------------------------------------------- argument checks
def check_dim(dim, name: str = "dim") -> int:
    """A space dimension (or a split index): an integer ``>= 1``, named ``name`` in errors."""
    return int(check_positive(dim, name, integer=True))


def check_k(k) -> int:
    """The Wendland smoothness index: an integer in ``0..3`` (the closed forms implemented).

    Examples
    --------
    >>> check_k(2)
    2
    >>> check_k(4)
    Traceback (most recent call last):
        ...
    ValueError: k must be in 0..3 (closed forms are implemented for these); got 4
    """
    # Not check_positive: its messages would not say 0..3 (and a negative k would be "k must be >= 0").
    if isinstance(k, (bool, np.bool_)) or not isinstance(k, (int, np.integer)):
        raise TypeError(f"k must be an integer in 0..3; got {k!r}")
    if not 0 <= k <= 3:
        raise ValueError(f"k must be in 0..3 (closed forms are implemented for these); got {k}")
    return int(k)


def check_scale(scale, dim: int | None):
    """Return ``(scale, dim)`` with scale a float or a read-only 1-D array of length ``dim``."""
    if isinstance(scale, (bool, np.bool_, str, bytes, complex, np.complexfloating)) or scale is None:
        raise TypeError(f"scale must be a positive number or array; got {scale!r}")
    if np.ndim(scale) == 0:
        try:
            value = float(scale)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"scale must be a positive number or array; got {scale!r}") from exc
        if not np.isfinite(value) or value <= 0:
            raise ValueError(f"scale (support radius) must be finite and > 0; got {value!r}")
        return value, dim
    arr = np.array(as_array(scale, "scale", "a positive number or array"), dtype=float)
    if np.asarray(scale).dtype.kind == "b":
        raise TypeError(f"scale must be a positive number or array; got booleans {scale!r}")
    if arr.ndim != 1 or arr.size == 0:
        raise ValueError(f"scale must be a scalar or a 1-D array of length dim; got shape {arr.shape}")
    if dim is not None and arr.size != dim:
        raise ValueError(f"scale must have length dim={dim}; got length {arr.size}: {arr.tolist()}")
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ValueError(f"scale (support radii) must be finite and > 0; got {arr.tolist()}")
    arr.setflags(write=False)
    return arr, arr.size if dim is None else dim


def check_sparse_flag(sparse):
    """Return ``"auto"``, True or False (numpy booleans become Python ones)."""
    if isinstance(sparse, str) and sparse == "auto":
        return "auto"
    if isinstance(sparse, (bool, np.bool_)):
        return bool(sparse)
    raise TypeError(f"sparse must be True, False or 'auto'; got {sparse!r}")


# --------------------------------------------------------------------------- point sets
def as_points(values, name: str, width: int | None, ref: tuple[str, tuple] | None = None) -> np.ndarray:
    """Coerce to a finite ``(n, width)`` array; ``width=None`` takes the data's width.

    ``ref = (other_name, other_shape)`` names the array whose width is expected,
    so that a mismatch reports both shapes.
    """
    arr = as_array(values, name)
    if arr.ndim > 2:
        raise ValueError(f"{name} must be 1-D or 2-D; got {arr.ndim}-D shape {arr.shape}")
    if width is None:
        width = arr.shape[1] if arr.ndim == 2 else 1
        if width == 0:
            raise ValueError(f"{name} must have at least one column; got shape {arr.shape}")
    if arr.ndim == 2 and arr.shape[1] != width:
        expected = f"as {ref[0]} (shape {ref[1]})" if ref else "(the kernel's dim)"
        raise ValueError(f"{name} has the wrong number of columns; expected {width} {expected} "
                         f"instead of {arr.shape[1]} (shape {arr.shape})")
    return as_batch(arr, name, width, min_rows=0)[0]    # an empty point set has an empty Gram matrix


def as_point_pair(X, Y, dim: int | None):
    """Validate a pair of point sets ``X``, ``Y`` (``Y`` may be ``None``) of the same width."""
    Xa = as_points(X, "X", dim)
    if Y is None:
        return Xa, None
    return Xa, as_points(Y, "Y", Xa.shape[1], ref=("X", Xa.shape))


def finish_sparse(rows, cols, vals, shape, sparse):
    """CSR matrix from nonzero entries; its dense form if ``sparse == "auto"`` and over 1/4 is nonzero."""
    G = sp.csr_matrix((vals, (rows, cols)), shape=shape)
    G.sort_indices()
    if sparse == "auto" and G.nnz > 0.25 * shape[0] * shape[1]:
        return G.toarray()
    return G


# --------------------------------------------------------------------------- CasADi points
def casadi_point(x, name: str, dim: int | None):
    """A CasADi column of length dim (a row of that length is transposed)."""
    if isinstance(x, (ca.SX, ca.MX, ca.DM)):
        xc = x
    else:
        try:
            xc = ca.DM(as_array(x, name).reshape(-1, 1))
        except (TypeError, ValueError, NotImplementedError) as exc:
            raise TypeError(f"{name} must be a CasADi SX/MX/DM column or numeric array; "
                            f"got {type(x).__name__}") from exc
    shape = xc.shape
    if shape[0] == 1 and shape[1] != 1:
        xc = xc.T                                  # a row is accepted as a point too
    if xc.shape[1] != 1 or (dim is not None and xc.shape[0] != dim):
        raise ValueError(f"{name} must be a column of shape ({dim if dim is not None else 'dim'}, 1); "
                         f"got shape {shape}")
    return xc


def casadi_centres(centres, name: str, dim: int):
    """Centres as a CasADi (n, dim) matrix; numpy input becomes one DM constant."""
    if isinstance(centres, (ca.SX, ca.MX, ca.DM)):
        if centres.shape[1] != dim:
            raise ValueError(f"{name} must have {dim} columns (one row per centre); "
                             f"got shape {centres.shape}")
        return centres
    return ca.DM(as_points(centres, name, dim))


# --------------------------------------------------------------------------- base class, serialisation
class KernelBase:
    """Shared plumbing of the kernels: call, equality and hash on :meth:`to_dict`, serialisation.

    A subclass defines ``gram``, ``casadi``, ``diag`` and :meth:`to_dict`, and
    is made known to :func:`kernel_from_dict` by :func:`register_kernel`.
    """

    def __call__(self, X, Y=None):
        """The Gram matrix, as :meth:`gram`.

        Parameters
        ----------
        X : array_like, shape (n, dim)
            Points.
        Y : array_like or None, default=None
            Second points, ``(n_Y, dim)``; ``None`` for ``X``.
        """
        return self.gram(X, Y)

    def __eq__(self, other) -> bool:
        return type(self) is type(other) and self.to_dict() == other.to_dict()

    def __hash__(self) -> int:
        return hash(json.dumps(self.to_dict(), sort_keys=True))

    def to_dict(self) -> dict[str, Any]:
        """JSON-able description: ``{"type": class name, <constructor arguments>}``.

        The arguments are the ``fields`` the class was registered with (:func:`register_kernel`), nested
        kernels by their own ``to_dict()``; :meth:`from_dict` (or :func:`kernel_from_dict`) rebuilds it.

        Examples
        --------
        >>> from kncontrol.kernels import RadialKernel
        >>> RadialKernel(dim=2, k=1, scale=[0.5, 2]).to_dict()
        {'type': 'RadialKernel', 'dim': 2, 'k': 1, 'scale': [0.5, 2.0]}
        >>> RadialKernel.from_dict({'type': 'RadialKernel', 'dim': 2, 'k': 1, 'scale': 0.5})
        RadialKernel(dim=2, k=1, scale=0.5)
        """
        kind = type(self).__name__
        if kind not in _KERNEL_TYPES:
            raise NotImplementedError(f"{kind} is not registered (register_kernel): it has no to_dict")
        return {"type": kind, **{f: jsonable(getattr(self, f), nonfinite_as_none=False)
                                 for f in _KERNEL_TYPES[kind][1]}}

    @classmethod
    def from_dict(cls, d: dict, *, name: str = "kernel parameters"):
        """Rebuild a kernel of this class (or a subclass) from :meth:`to_dict` output.

        ``name`` names ``d`` in error messages. See :func:`kernel_from_dict`.

        Parameters
        ----------
        d : dict
            The output of :meth:`to_dict`.
        name : str, default="kernel parameters"
            Name of ``d`` in error messages.

        Raises
        ------
        TypeError, ValueError
            As :func:`kernel_from_dict`; also ``ValueError`` if ``d`` describes
            a registered kernel of another class.
        """
        kind = d.get("type") if isinstance(d, dict) else None
        if kind in _KERNEL_TYPES and not issubclass(_KERNEL_TYPES[kind][0], cls):
            raise ValueError(f"{name} describe a {kind}, not a {cls.__name__}")
        return kernel_from_dict(d, name=name)


def register_kernel(cls: type, fields, build: Callable) -> None:
    """Make the kernel class ``cls`` known to :func:`kernel_from_dict`.

    ``fields``: the keys of ``cls().to_dict()`` besides ``"type"`` (any other
    key is refused); ``build(fields, name)`` returns the kernel from the dict
    without its ``"type"``, ``name`` naming the dict in error messages.
    """
    if not (isinstance(cls, type) and issubclass(cls, KernelBase)):
        raise TypeError(f"cls must be a KernelBase subclass; got {cls!r}")
    _KERNEL_TYPES[cls.__name__] = (cls, tuple(fields), build)


def kernel_from_dict(d: dict, *, name: str = "kernel parameters"):
    """Rebuild a kernel from its :meth:`~KernelBase.to_dict` output (e.g. after a JSON round trip).

    Parameters
    ----------
    d : dict
        ``{"type": "RadialKernel" | "LinearRadialKernel" | "ProductKernel", ...}``
        with the keys that kernel's ``to_dict`` gives (a missing ``dim``,
        ``k`` or ``scale`` of a ``RadialKernel`` takes the constructor's default).
    name : str, default="kernel parameters"
        How ``d`` is named in error messages (nested kernels get ``name['first']`` etc.).

    Raises
    ------
    TypeError
        ``d`` (or a nested kernel) is not a dict, or holds unknown keys.
    ValueError
        Unknown ``"type"``, a missing key, or an argument the kernel refuses.

    Examples
    --------
    >>> from kncontrol.kernels import LinearRadialKernel, ProductKernel, RadialKernel
    >>> kern = ProductKernel(LinearRadialKernel(dim=2, scale=[0.5, 1.0]), RadialKernel(dim=1), split=2)
    >>> kernel_from_dict(json.loads(json.dumps(kern.to_dict()))) == kern
    True
    >>> kernel_from_dict({"type": "LinearRadialKernel", "radial": 5})
    Traceback (most recent call last):
        ...
    TypeError: kernel parameters['radial'] must be a dict; got int
    """
    if not isinstance(d, dict):
        raise TypeError(f"{name} must be a dict; got {type(d).__name__}")
    kind = d.get("type")
    if kind not in _KERNEL_TYPES:
        raise ValueError(f"{name}: unknown kernel type {kind!r}; expected one of {sorted(_KERNEL_TYPES)}")
    _, fields, build = _KERNEL_TYPES[kind]
    rest = {key: val for key, val in d.items() if key != "type"}
    try:
        check_no_kwargs(rest, f"{name} ({kind})", allowed=fields)
        return build(rest, name)
    except KeyError as exc:
        raise ValueError(f"{name} ({kind}) are missing the key {exc.args[0]!r}; got {sorted(d)}") from None
