"""Where a benchmark comes from: a registered name, ``path/to/file.py:function``, or a worker's source.

:func:`load_target` turns what the user typed into a :class:`~comparisons.engine.benchmark.Benchmark`;
:func:`load_source` rebuilds one in a worker process from its
:class:`~comparisons.engine.benchmark.BenchmarkSource`. This module sits above the registry (it looks
names up there); the registry and the benchmark module do not import it.
"""
from __future__ import annotations

import difflib
import hashlib
import importlib.util
import pickle
import sys
from contextlib import contextmanager
from pathlib import Path

from kncontrol.exceptions import KNControlError
from comparisons.engine.benchmark import Benchmark, BenchmarkSource, loaded, with_source
from comparisons.engine.registry import BENCHMARKS

__all__ = ["BenchmarkTargetError", "load_target", "load_source"]


class BenchmarkTargetError(KNControlError, ValueError):
    """A benchmark name or ``file.py:function`` target that cannot be loaded (one line, naming it)."""


def load_source(source) -> Benchmark:
    """The benchmark of ``source`` (a :class:`BenchmarkSource`, built once per process, or an object
    with ``load()`` such as the scheduler's in-process holder)."""
    if not isinstance(source, BenchmarkSource):
        return source.load()
    hit = loaded(source)
    if hit is not None:
        return hit
    if source.kind == "registry":
        hit = BENCHMARKS[source.ref]
    elif source.kind == "file":
        hit = load_target(f"{source.ref[0]}:{source.ref[1]}")
    elif source.kind == "pickle":
        hit = pickle.loads(source.ref)
    else:
        raise ValueError(f"BenchmarkSource: kind must be 'registry', 'file' or 'pickle'; got {source.kind!r}")
    return with_source(hit, source)


def load_target(target: str) -> Benchmark:
    """A registered benchmark name, or ``path/to/file.py:function`` (called with no argument).

    The file is loaded the way ``python file.py`` would run it: its own directory is first on
    ``sys.path`` while the file runs and while the function is called, so it can import a module
    beside it (``sys.path`` is restored afterwards; worker processes load it the same way).

    Raises :class:`BenchmarkTargetError` with one line naming the file or the function and
    what was expected.

    Examples
    --------
    >>> load_target("nosuch.py:bench")
    Traceback (most recent call last):
        ...
    comparisons.engine.targets.BenchmarkTargetError: benchmark file 'nosuch.py' does not exist (expected path/to/file.py:function)
    """
    if not isinstance(target, str) or not target.strip():
        raise BenchmarkTargetError(f"benchmark: expected a registered name or path/to/file.py:function; "
                                   f"got {target!r}")
    target = target.strip()
    path, sep, func = target.rpartition(":")
    if not sep or not path or "/" in func or "\\" in func:
        if target.endswith(".py"):
            raise BenchmarkTargetError(f"benchmark {target!r}: expected path/to/file.py:function (the function "
                                       "that returns the Benchmark is missing)")
        return _registered(target)
    if not func.isidentifier():
        raise BenchmarkTargetError(f"benchmark target {target!r}: {func!r} is not a function name "
                                   "(expected path/to/file.py:function)")
    file = Path(path)
    if file.suffix != ".py":
        raise BenchmarkTargetError(f"benchmark target {target!r}: expected a .py file before ':'; got {path!r}")
    if not file.is_file():
        raise BenchmarkTargetError(f"benchmark file {path!r} does not exist (expected path/to/file.py:function)")
    resolved = file.resolve()
    modname = "kncontrol_benchmark_" + hashlib.sha256(str(resolved).encode()).hexdigest()[:12]
    module = sys.modules.get(modname)
    if module is None:
        spec = importlib.util.spec_from_file_location(modname, resolved)
        module = importlib.util.module_from_spec(spec)
        sys.modules[modname] = module
        try:
            with _file_directory_first(resolved):
                spec.loader.exec_module(module)
        except Exception as exc:  # noqa: BLE001 - the user's file: one line naming it
            del sys.modules[modname]
            raise BenchmarkTargetError(f"benchmark file {path!r} could not be loaded: "
                                       f"{type(exc).__name__}: {_one_line(exc)}") from exc
    fn = getattr(module, func, None)
    if fn is None:
        have = sorted(n for n, v in vars(module).items() if callable(v) and not n.startswith("_")
                      and getattr(v, "__module__", None) == modname)
        raise BenchmarkTargetError(f"benchmark file {path!r} has no function {func!r} "
                                   f"(it defines {', '.join(have) or 'no function'})")
    if not callable(fn):
        raise BenchmarkTargetError(f"benchmark target {target!r}: {func!r} is a {type(fn).__name__}, "
                                   "expected a function returning a comparisons.Benchmark")
    try:
        with _file_directory_first(resolved):       # a lazy import inside the function finds its siblings too
            bench = fn()
    except Exception as exc:  # noqa: BLE001
        raise BenchmarkTargetError(f"benchmark function {func!r} of {path!r} raised "
                                   f"{type(exc).__name__}: {_one_line(exc)}") from exc
    if not isinstance(bench, Benchmark):
        raise BenchmarkTargetError(f"benchmark function {func!r} of {path!r} returned a {type(bench).__name__}; "
                                   "expected a comparisons.Benchmark")
    return with_source(bench, BenchmarkSource("file", (str(resolved), func)))


@contextmanager
def _file_directory_first(file: Path):
    """The file's own directory first on ``sys.path`` (as ``python file.py`` runs it), for the block only:
    ``sys.path`` is restored afterwards (a module imported from there stays in ``sys.modules``)."""
    saved = list(sys.path)
    sys.path.insert(0, str(file.parent))
    try:
        yield
    finally:
        sys.path[:] = saved


def _registered(name: str) -> Benchmark:
    key = name.replace("-", "_")
    if key not in BENCHMARKS:
        close = difflib.get_close_matches(key.lower(), list(BENCHMARKS), n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise BenchmarkTargetError(f"benchmark: unknown name {name!r}; expected one of {sorted(BENCHMARKS)} "
                                   f"or path/to/file.py:function{hint}")
    return BENCHMARKS[key]


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text if len(text) <= 200 else text[:197] + "..."
