"""The experiments layer, sorted by kind: ``engine/`` (the benchmark engine, its registry, cache and suite),
``peers/`` (the pipelines a user would pick instead), ``studies/`` (the paper's studies and the suites that
score synthesis), ``benchmarks/`` (timings against a reference), ``investigations/`` (one script per docs
page it backs). Developer tools live outside the package, in the repository's ``tools/``.

``comparisons.compare(benchmark, ...)`` (:func:`comparisons.engine.api.compare`) runs a table;
``comparisons.BENCHMARKS`` holds the registered benchmarks; ``comparisons.Benchmark`` describes a new
one. Names are imported on first use.
"""
from __future__ import annotations

import importlib

_LAZY = {
    "compare": "comparisons.engine.api",
    "Benchmark": "comparisons.engine.benchmark",
    "BENCHMARKS": "comparisons.engine.registry",
    "ComparisonRow": "comparisons.engine.rows",
    "ComparisonResult": "comparisons.engine.api",
    "Strategy": "comparisons.engine.strategies",
    "LearnTask": "comparisons.engine.tasks",
    "run_suite": "comparisons.engine.suite",
    "SuiteResult": "comparisons.engine.suite",
}

__all__ = sorted(_LAZY)


def __getattr__(name):
    mod = _LAZY.get(name)
    if mod is None:
        raise AttributeError(f"module 'comparisons' has no attribute {name!r}")
    value = getattr(importlib.import_module(mod), name)
    globals()[name] = value
    return value


def __dir__():
    return __all__
