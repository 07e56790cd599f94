"""kncontrol: controller synthesis with the Koopman–Nemytskii operator.

Pipeline: :class:`Plant` -> :func:`sample_snapshots` -> :class:`KoopmanNemytskii`
-> :func:`synthesize` (kernel sum-of-squares) -> :class:`ExplicitController`.
Heavy or noisy modules (do-mpc, matplotlib) are imported lazily.
"""
from __future__ import annotations

import importlib

__version__ = "0.1.0"

_LAZY = {
    "Plant": "systems", "Linearization": "systems", "SimulationResult": "systems", "QuadraticCost": "systems",
    "PolicyFamily": "policies", "ExplicitController": "policies", "LawStats": "policies",
    "SolveStats": "policies",
    "Controller": "protocols", "ControllerStats": "protocols", "PredictionModel": "protocols",
    "Snapshots": "data", "sample_snapshots": "data", "sample_open_loop": "data",
    "sample_trajectories": "data", "Orbit": "data",
    "KoopmanNemytskii": "learning", "InputStateKoopman": "learning",
    "kernel_sos_minimize": "optimize", "KernelSOSResult": "optimize",
    "synthesize": "synthesis", "SynthesisResult": "synthesis", "TrustDiagnostics": "synthesis",
    "refine_synthesis": "synthesis", "best_in_family": "synthesis", "FamilyOptimum": "synthesis",
    "regret": "synthesis",
    "robustness": "control.robust", "RobustnessResult": "control.robust", "disk_margin": "control.robust",
    "DiskMargin": "control.robust",
    "NotFittedError": "exceptions", "SolverError": "exceptions", "StateOutOfBoundsWarning": "exceptions",
    "KNControlError": "exceptions", "TrustWarning": "exceptions", "SelectionEdgeWarning": "exceptions",
    "NonFiniteCostWarning": "exceptions",
    "StoreVersionError": "exceptions",
}

# the layers, imported on first attribute access (``kncontrol.control``, ``kncontrol.baselines``, ...)
SUBMODULES = ("systems", "policies", "data", "kernels", "learning", "optimize", "synthesis", "control",
              "baselines", "exceptions", "protocols", "cli")

__all__ = sorted(_LAZY) + ["__version__"]


def __getattr__(name):
    if name in SUBMODULES:
        return importlib.import_module(f".{name}", __name__)
    mod = _LAZY.get(name)
    if mod is None:
        raise AttributeError(f"module 'kncontrol' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{mod}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(__all__) | set(SUBMODULES))
