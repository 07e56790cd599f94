"""Kernel EDMD: the Koopman-Nemytskii and input-state operators, and their diagnostics."""
from __future__ import annotations

from kncontrol.learning.edmd import KernelEDMD, FitInfo  # noqa: F401
from kncontrol.learning.koopman_nemytskii import KoopmanNemytskii, ACTION_COST_READINGS, FORMULATIONS  # noqa: F401
from kncontrol.learning.input_state import InputStateKoopman, kernel_derivatives  # noqa: F401
from kncontrol.learning.diagnostics import SectorBound, single_step_rmse, sector_bound, multistep_errors, cost_prediction_errors, true_costs, lifted_spectral_radius  # noqa: F401



def default_estimator():
    """The estimator :func:`~kncontrol.refine_synthesis` fits when it is given none: ``KoopmanNemytskii()``.

    Examples
    --------
    >>> default_estimator()
    KoopmanNemytskii()
    """
    return KoopmanNemytskii()


__all__ = ["ACTION_COST_READINGS", "default_estimator", "FORMULATIONS", "FitInfo", "InputStateKoopman", "KernelEDMD", "KoopmanNemytskii", "cost_prediction_errors", "kernel_derivatives", "lifted_spectral_radius", "multistep_errors", "SectorBound", "sector_bound", "single_step_rmse", "true_costs"]
