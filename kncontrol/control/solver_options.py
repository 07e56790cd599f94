"""Solver options shared by the MPC back ends: IPOPT (silenced, warm-started), OSQP dicts, CasADi JIT.

One home for what the NMPC (multiple shooting, do-mpc) and the Koopman MPC
(single shooting) would otherwise each spell out: the silent IPOPT options
with the ``ipopt.`` prefix made optional, the warm-start variant, building
the cold/warm pair of ``nlpsol`` objects with a clear error for bad
options, and one quiet IPOPT call.
"""
from __future__ import annotations

import warnings

from kncontrol._validation import check_bool

__all__ = ["IPOPT_WARM_START", "check_options_dict", "ipopt_pair", "jit_options", "run_ipopt",
           "silent_ipopt_options"]

#: IPOPT options added (unless given) to the warm-started solver: start from the
#: given primal-dual point, barely pushed off the bounds, with a small barrier.
IPOPT_WARM_START = {"ipopt.warm_start_init_point": "yes", "ipopt.warm_start_bound_push": 1e-9,
                    "ipopt.warm_start_mult_bound_push": 1e-9, "ipopt.mu_init": 1e-6}

# CasADi nlpsol options (not IPOPT's) that may be given without a prefix
_CASADI_KEYS = ("print_time", "expand")


def check_options_dict(options, name: str) -> dict:
    """``options`` as a dict (``None`` is empty); anything else is a ``TypeError`` naming ``name``.

    Examples
    --------
    >>> check_options_dict(None, "ipopt_options")
    {}
    >>> check_options_dict([1], "qp_options")
    Traceback (most recent call last):
    ...
    TypeError: qp_options must be a dict; got list
    """
    if options is None:
        return {}
    if not isinstance(options, dict):
        raise TypeError(f"{name} must be a dict; got {type(options).__name__}")
    return options


def silent_ipopt_options(tol: float, max_iter: int | None = None, extra: dict | None = None, **fixed) -> dict:
    """Silent IPOPT options for ``casadi.nlpsol``.

    ``fixed`` are IPOPT options of the caller (without prefix), ``extra``
    the user's (``{"name": value}``; the ``ipopt.`` prefix is optional,
    ``print_time`` and ``expand`` are CasADi's own).

    Examples
    --------
    >>> silent_ipopt_options(1e-8, 50, {"linear_solver": "mumps", "expand": True}, hessian_approximation="exact")
    ... # doctest: +NORMALIZE_WHITESPACE
    {'ipopt.print_level': 0, 'ipopt.sb': 'yes', 'print_time': False, 'ipopt.tol': 1e-08,
     'ipopt.hessian_approximation': 'exact', 'ipopt.max_iter': 50, 'ipopt.linear_solver': 'mumps',
     'expand': True}
    """
    opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False, "ipopt.tol": float(tol)}
    opts.update({f"ipopt.{k}": v for k, v in fixed.items()})
    if max_iter is not None:
        opts["ipopt.max_iter"] = int(max_iter)
    for k, v in (extra or {}).items():
        opts[k if k.startswith("ipopt.") or k in _CASADI_KEYS else f"ipopt.{k}"] = v
    return opts


def ipopt_pair(name: str, nlp: dict, options: dict, user_options: dict | None = None):
    """``(cold, warm)`` IPOPT solvers of ``nlp``; ``warm`` adds :data:`IPOPT_WARM_START`.

    Invalid options (CasADi raises ``RuntimeError``) are a ``ValueError``
    naming the user's options.
    """
    import casadi as ca

    warm = dict(options)
    for k, v in IPOPT_WARM_START.items():
        warm.setdefault(k, v)
    try:
        return (ca.nlpsol(f"{name}_cold", "ipopt", nlp, options),
                ca.nlpsol(f"{name}_warm", "ipopt", nlp, warm))
    except RuntimeError as exc:
        raise ValueError(f"invalid IPOPT options {sorted(user_options or {})}: {exc}") from exc


def run_ipopt(solver, **kwargs):
    """One call of an ``nlpsol`` object with IPOPT's warnings silenced: ``(result, stats)``."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = solver(**kwargs)
    return result, solver.stats()


def jit_options(jit, plant=None) -> dict:
    """CasADi options that compile a Function with the C compiler (``jit=True``), else ``{}``.

    ``plant``, if given, must have an SX map ``F`` (RK4): CVODES maps cannot be compiled.
    """
    if not check_bool(jit, "jit"):
        return {}
    if plant is not None and not plant.F.is_a("SXFunction"):
        raise ValueError(f"jit=True needs a plant whose map F is an SX Function (RK4); {plant.name!r} "
                         f"uses {plant.integrator!r}")
    return {"jit": True, "compiler": "shell", "jit_options": {"flags": ["-O2"], "verbose": False}}
