"""Policy families u(x|v) and explicit feedback laws with their export."""
from __future__ import annotations

from kncontrol.policies.family import PolicyFamily  # noqa: F401
from kncontrol.policies.explicit import ExplicitController, FORMAT  # noqa: F401
from kncontrol.policies.stats import LawStats, SolveStats  # noqa: F401

__all__ = ["ExplicitController", "FORMAT", "LawStats", "PolicyFamily", "SolveStats"]
