"""Controllers that act on a plant: LQR, the MPCs and Koopman MPC (the top library layer).

- :func:`lqr` — LQR on the linearisation (continuous- or discrete-time Riccati),
  an explicit linear law.
- :class:`NonlinearMPC` — MPC on the true model: do-mpc (collocation, IPOPT),
  as in the paper, or a native CasADi multiple-shooting formulation (SQP with
  OSQP, or IPOPT).
- :class:`LinearMPC` — MPC on the discrete linearisation, a sparse QP solved
  by OSQP.
- :class:`KoopmanMPC` — MPC on a learned input–state kernel Koopman model.

Every MPC controller derives from :class:`MPCController` (statistics,
``reset()``, ``summary()``, fallback on a failed solve). Submodules are
imported on first use, so ``import kncontrol.control`` is cheap.
"""
from __future__ import annotations

import importlib

# ``lqr`` names both a submodule and its function. The submodule is imported now (it needs only
# numpy), so that ``kncontrol.control.lqr`` is the function whatever is imported first: a later
# first import of the submodule (an MPC's LQR fallback imports it) would otherwise rebind the
# package attribute to the module, and ``from kncontrol.control import lqr`` would give a module.
from kncontrol.control.lqr import lqr, lqr_gain  # noqa: E402,F401

_LAZY = {
    "NonlinearMPC": "nmpc",
    "LinearMPC": "linear_mpc",
    "KoopmanMPC": "koopman_mpc",
    "MPCController": "mpc_base",
    "SolveOutcome": "mpc_base",
    "SparseOCPQP": "mpc_base",
}

__all__ = sorted([*_LAZY, "lqr", "lqr_gain"])


def __getattr__(name):
    mod = _LAZY.get(name)
    if mod is None:
        raise AttributeError(f"module 'kncontrol.control' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{mod}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return __all__
