"""Controllers that act on a plant: LQR, the MPCs and Koopman MPC (the top library layer).

- :func:`lqr` — LQR on the linearisation (continuous- or discrete-time Riccati),
  an explicit linear law.
- :class:`NonlinearMPC` — MPC on the true model: do-mpc (collocation, IPOPT),
  as in the paper, or a native CasADi multiple-shooting formulation (SQP with
  OSQP, or IPOPT).
- :class:`LinearMPC` — MPC on the discrete linearisation, a sparse QP solved
  by OSQP.
- :class:`KoopmanMPC` — MPC on a learned input–state kernel Koopman model.

Every MPC controller derives from :class:`MPCController`, which predicts
with any :class:`~kncontrol.protocols.PredictionModel` and implements
:class:`~kncontrol.protocols.Controller` (``stats``, ``reset()``,
``summary()``, fallback on a failed solve); its warm start is a
:class:`WarmStart`. Submodules are imported on first use, so
``import kncontrol.control`` is cheap.

Modules: ``lqr``; ``mpc_base`` (the base class), ``warm_start``,
``checks`` (argument checks), ``solver_options`` (IPOPT/OSQP/JIT options),
``ocp_qp`` (the sparse OSQP problem); ``linear_mpc``; ``nmpc`` with its
back ends ``nmpc_sqp``, ``nmpc_ipopt``, ``nmpc_dompc``; ``koopman_mpc``
with ``koopman_ocp``, ``koopman_sqp``, ``koopman_ipopt``.
"""
from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

# ``lqr`` names both a submodule and its function. The submodule is imported now (it needs
# numpy and the argument checks), so that ``kncontrol.control.lqr`` is the function whatever is imported first: a later
# first import of the submodule (an MPC's LQR fallback imports it) would otherwise rebind the
# package attribute to the module, and ``from kncontrol.control import lqr`` would give a module.
from kncontrol.control.lqr import lqr, lqr_gain  # noqa: E402,F401

_LAZY = {
    "NonlinearMPC": "nmpc",
    "LinearMPC": "linear_mpc",
    "KoopmanMPC": "koopman_mpc",
    "MPCController": "mpc_base",
    "SolveOutcome": "mpc_base",
    "SparseOCPQP": "ocp_qp",
    "WarmStart": "warm_start",
}

__all__ = sorted([*_LAZY, "lqr", "lqr_gain"])

if TYPE_CHECKING:  # for type checkers and the API reference (griffe); at run time they load lazily
    from kncontrol.control.koopman_mpc import KoopmanMPC
    from kncontrol.control.linear_mpc import LinearMPC
    from kncontrol.control.mpc_base import MPCController, SolveOutcome
    from kncontrol.control.nmpc import NonlinearMPC
    from kncontrol.control.ocp_qp import SparseOCPQP
    from kncontrol.control.warm_start import WarmStart


def __getattr__(name):
    mod = _LAZY.get(name)
    if mod is None:
        raise AttributeError(f"module 'kncontrol.control' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{mod}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return __all__
