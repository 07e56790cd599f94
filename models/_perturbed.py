"""What the models' ``plant_factory(theta)`` functions share: a plant whose origin need not be at rest.

A plant built for other parameter values keeps the nominal plant's coordinates (the deviation
variables about the nominal operating point), as a real plant that differs from its model does:
its origin need not be an equilibrium any more, so :meth:`kncontrol.Plant.continuous`'s equilibrium
check is relaxed (``tol``), and the controller meets the offset it would meet in practice.
"""
from __future__ import annotations

import numpy as np

from kncontrol import Plant

ANY_RESIDUAL = 1e300          # Plant's tolerance on |rhs(0, 0)|: any finite residual


def check_theta(theta, n: int, names: tuple, model: str) -> np.ndarray:
    """``theta`` as a float vector of ``n`` finite positive parameters (named in the error)."""
    th = np.asarray(theta, dtype=float).ravel()
    if th.shape != (n,) or not np.all(np.isfinite(th)) or np.any(th <= 0):
        raise ValueError(f"{model}.plant_factory: theta must be {n} finite positive numbers {names}; got "
                         f"{np.asarray(theta).tolist()!r}")
    return th


def continuous(x, a, rhs, dt, x_bounds, a_bounds, name, substeps=1) -> Plant:
    return Plant.continuous(x, a, rhs, dt, x_bounds, a_bounds, name=name, substeps=substeps, tol=ANY_RESIDUAL)
