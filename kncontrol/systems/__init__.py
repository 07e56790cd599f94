"""Plants and costs: the bottom layer (imports only the shared helpers)."""
from __future__ import annotations

from kncontrol.systems.plant import Plant, Linearization, SimulationResult  # noqa: F401
from kncontrol.systems.cost import QuadraticCost  # noqa: F401

__all__ = ["Linearization", "Plant", "QuadraticCost", "SimulationResult"]
