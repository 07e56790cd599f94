"""``comparisons.compare``: the engine's entry point, and the CSTR job's names from before the engine.

This module is callable: ``comparisons.compare(benchmark, strategies="default", out=None,
workers=None, dask=None, cache=None, progress=True, ...)`` is
:func:`comparisons.engine.api.compare` and returns a
:class:`~comparisons.engine.api.ComparisonResult`. ``kncontrol compare cstr`` is that call on
the registered ``cstr`` benchmark (:mod:`comparisons.engine.cstr`). The module keeps the
CSTR job's entry points: :func:`run_comparison`, :func:`sweep`, :data:`KEYS`, :data:`DEFAULT_KEYS`,
:func:`initial_states`, :func:`mpc_cost`, :func:`run_orbits`, :func:`write_outputs`
and :func:`table_markdown`. New code should use :mod:`comparisons` directly.
"""
from __future__ import annotations

import numpy as np

from comparisons.engine.api import ComparisonResult, compare
from comparisons.engine.cli import UsageError, run_from_cli
from comparisons.engine.cstr import PAPER_LQR_COST, PAPER_PARAMS, PAPER_TABLE
from comparisons.engine.outputs import aggregate_sweep, parse_sweep, sweep_markdown
from comparisons.engine.scheduler import Settings, default_workers

__all__ = ["run_comparison", "sweep", "aggregate_sweep", "sweep_markdown", "ComparisonResult", "STRATEGIES", "KEYS",
           "DEFAULT_KEYS", "PAPER_TABLE", "PAPER_LQR_COST", "PAPER_PARAMS", "Settings", "initial_states",
           "mpc_cost", "run_orbits", "write_outputs", "table_markdown", "task_graph", "UsageError", "run_from_cli",
           "parse_sweep", "default_workers"]

_LAZY = ("STRATEGIES", "KEYS", "DEFAULT_KEYS")


def __getattr__(name):
    """``STRATEGIES``, ``KEYS`` and ``DEFAULT_KEYS`` of the CSTR (built on first use: it builds the plant)."""
    if name not in _LAZY:
        raise AttributeError(f"module 'comparisons.compare' has no attribute {name!r}")
    from comparisons.engine.registry import BENCHMARKS
    from comparisons.engine.strategies import select, strategy_set

    bench = BENCHMARKS["cstr"]
    values = {"STRATEGIES": [s for s in strategy_set(bench) if not s.peer],
              "DEFAULT_KEYS": [s.key for s in select(bench)]}
    values["KEYS"] = [s.key for s in values["STRATEGIES"]]
    globals().update(values)
    return values[name]


def run_comparison(orbits: int = 12, steps: int = 50, seed: int = 0, m: int = 1000, workers: int | None = None,
                   only=None, out=None, figures: bool = True, n_candidates: int = 512, dask: str | None = None,
                   verbose: bool = True, extra_strategies: dict | None = None, cache=None,
                   extended: bool = False, peers: bool = False, regret: bool = True) -> ComparisonResult:
    """The CSTR comparison (:func:`comparisons.compare` on ``BENCHMARKS["cstr"]``) with the job's old keywords.

    ``only``: the strategy keys to run (default: the paper's 11 rows, plus the relift rows
    with ``extended=True``); ``verbose``: print the log lines.
    """
    if only is not None and isinstance(only, str):
        raise TypeError(f"only must be a list of strategy keys, not a string; got {only!r} (write only=[{only!r}])")
    return compare("cstr", strategies="default" if only is None else list(only), out=out, workers=workers, dask=dask,
                   cache=cache, progress=verbose, peers=peers, extended=extended, orbits=orbits, steps=steps, m=m,
                   seed=seed, n_candidates=n_candidates, figures=figures, regret=regret,
                   extra_strategies=extra_strategies, _name="only")


def sweep(seeds, out, **kwargs) -> dict:
    """:func:`comparisons.engine.outputs.sweep` of the CSTR, with :func:`run_comparison`'s keywords."""
    from comparisons.engine.outputs import sweep as _sweep

    only = kwargs.pop("only", None)
    verbose = kwargs.pop("verbose", True)
    return _sweep(seeds, out, "cstr", strategies="default" if only is None else list(only), progress=verbose,
                  **kwargs)


def initial_states(orbits: int, seed: int) -> np.ndarray:
    """The CSTR orbits' initial states: uniform in ``X = [-1/4, 1/4]^2``, seeded."""
    from comparisons.engine.registry import BENCHMARKS

    return BENCHMARKS["cstr"].initial_states(orbits, seed)


def mpc_cost(horizon: int):
    """The CSTR's MPC and synthesis cost: ``|x|^2 + a^2`` per stage, ``3|x|^2`` terminal."""
    from kncontrol.systems.cost import QuadraticCost

    return QuadraticCost.create(2, 1, Q=1.0, R=1.0, Qf=3.0, horizon=horizon)


def run_orbits(key: str, art: dict, settings: Settings, X0: np.ndarray, controller=None) -> dict:
    """One CSTR row simulated from each initial state (``controller``: a given controller instead)."""
    from comparisons.engine.registry import BENCHMARKS
    from comparisons.engine.strategies import Artefacts, strategy_set
    from comparisons.engine.tasks import run_orbits as _run

    bench = BENCHMARKS["cstr"]
    strategy = {s.key: s for s in strategy_set(bench)}.get(key, key)
    if isinstance(strategy, str) and controller is None:
        raise ValueError(f"unknown strategy key {key!r}")
    art = art if isinstance(art, Artefacts) else Artefacts(art)
    return _run(strategy, bench, art, settings, X0, controller=controller)


def write_outputs(res: ComparisonResult, out, figures: bool, log_lines: list):
    """Write the table (Markdown, CSV), ``results.json``, the run logs and the orbit figure, atomically."""
    from comparisons.engine.outputs import write_outputs as _write

    return _write(res, out, figures, log_lines)


def table_markdown(res: ComparisonResult) -> str:
    """``table.md``: the table and its notes."""
    return res.to_markdown()


def task_graph(only_keys) -> dict:
    """``("learn" | "run", key) -> dependencies`` of the CSTR strategies ``only_keys`` (regret tasks left out)."""
    from comparisons.engine.api import prepare_job
    from comparisons.engine.scheduler import task_graph as _graph

    job, _ = prepare_job("cstr", list(only_keys), regret=False)
    return {n[1:]: tuple(d[1:] for d in deps) for n, deps in _graph([job]).items()}


class _CallableModule(type(np)):
    """The module ``comparisons.compare`` is also the function :func:`comparisons.engine.api.compare`."""

    def __call__(self, benchmark, strategies="default", out=None, workers=None, dask=None, cache=None,
                 progress=True, **kwargs):
        return compare(benchmark, strategies, out, workers, dask, cache, progress, **kwargs)


__import__("sys").modules[__name__].__class__ = _CallableModule
