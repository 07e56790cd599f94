"""The experiments layer: the benchmark engine, the registered benchmarks, studies, the artefact cache, the suite.

``comparisons.compare(benchmark, ...)`` runs a table (the module :mod:`comparisons.compare` is
callable, and keeps the CSTR job's old names); ``comparisons.BENCHMARKS`` holds the registered
benchmarks; ``comparisons.Benchmark`` describes a new one. Names are imported on first use.
"""
from __future__ import annotations

import importlib

_LAZY = {
    "Benchmark": "comparisons.engine.benchmark",
    "BENCHMARKS": "comparisons.engine.registry",
    "ComparisonRow": "comparisons.engine.rows",
    "ComparisonResult": "comparisons.engine.api",
    "Strategy": "comparisons.engine.strategies",
    "LearnTask": "comparisons.engine.tasks",
    "run_suite": "comparisons.engine.suite",
    "SuiteResult": "comparisons.engine.suite",
}

__all__ = sorted([*_LAZY, "compare"])


def __getattr__(name):
    if name == "compare":                 # the callable module (importing it binds the attribute)
        return importlib.import_module("comparisons.compare")
    mod = _LAZY.get(name)
    if mod is None:
        raise AttributeError(f"module 'comparisons' has no attribute {name!r}")
    value = getattr(importlib.import_module(mod), name)
    globals()[name] = value
    return value


def __dir__():
    return __all__
