"""Explicit-law synthesis: kernel-SoS search over a family, refinement, and the family optimum."""
from __future__ import annotations

from kncontrol.synthesis.synthesizer import synthesize, SynthesisResult, TrustDiagnostics, OPTIMIZERS, TRUST_LIMITS  # noqa: F401
from kncontrol.synthesis.refinement import refine_synthesis  # noqa: F401
from kncontrol.synthesis.family_optimum import best_in_family, FamilyOptimum, regret, METHODS  # noqa: F401

__all__ = ["FamilyOptimum", "METHODS", "OPTIMIZERS", "SynthesisResult", "TRUST_LIMITS", "TrustDiagnostics", "best_in_family", "refine_synthesis", "regret", "synthesize"]
