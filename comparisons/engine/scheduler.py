"""The task graph and its scheduler: learning and simulation as one graph, on a local pool or dask.

Nodes are ``(job, "learn", task)`` and ``(job, "run", strategy)``; a job is one
benchmark of a run (the suite runs several in one graph). A task starts as soon
as its inputs are learned (a Koopman MPC row runs while the explicit laws are
still being synthesised), longest chains first, at most ``capacity`` at a time.
A learning task that raises is recorded and the rows that need it are reported as
failed; the run goes on. Workers rebuild each benchmark from its
:class:`~comparisons.engine.benchmark.BenchmarkSource` and run every task on one
BLAS thread (:func:`blas_limit`), so the same seed gives the same table for any
worker count, in-process, in a pool or on dask. The TrustWarnings a task or a row raises are
recorded where it runs and come back with its result (:func:`~comparisons.engine.tasks.trust_warnings`):
``job.art["warnings"]`` by task, ``job.results[key]["warnings"]`` by row.
"""
from __future__ import annotations

import time
import traceback
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from kncontrol._progress import progress_bar
from comparisons.engine.strategies import all_tasks, row_warnings, strategy_set
from comparisons.engine.targets import load_source
from comparisons.engine.tasks import Artefacts, best_task, geomean, run_learning, run_orbits, table_orbit_costs

__all__ = ["Settings", "Job", "task_graph", "execute", "default_workers", "tasks_for", "status_line"]


@dataclass
class Settings:
    """The sizes and switches of a run (a benchmark's defaults, overridden by the caller)."""

    orbits: int = 12
    steps: int = 50
    seed: int = 0
    m: int = 1000
    n_candidates: int = 512
    n_x0_synthesis: int = 50
    horizon: int = 25
    n_candidates_open_loop: int = 64
    workers: int = 1
    only: tuple | None = None
    dask: str | None = None
    cache: str | None = None
    benchmark: str = "cstr"
    peers: bool = False
    extended: bool = False
    regret: bool = True
    peer_budget: int | None = None
    full_propagator: bool = False
    regularization: float | str = "auto"      # the input-state models' ridge beta (kncontrol compare --regularization)
    robustness: bool = False                  # each row on perturbed plants too (kncontrol compare --robustness)
    perturb: float = 0.1
    robustness_plants: int = 16


@dataclass
class Job:
    """One benchmark's share of a run: the strategies to simulate and the tasks they need."""

    id: object
    source: object
    bench: object
    settings: Settings
    strategies: list
    tasks: dict
    X0: np.ndarray
    selection: list = field(default_factory=list)
    art: dict = field(default_factory=lambda: {"values": {}, "timings": {}, "cpu": {}, "info": {}, "kinds": {},
                                               "warnings": {}})
    results: dict = field(default_factory=dict)
    label: str = ""                 # the job's name in log lines (default: the benchmark's name)

    def row_warnings(self, key: str) -> list:
        """The TrustWarnings behind row ``key``: its learning tasks' (dependencies included), then its own."""
        strategy = next((s for s in list(self.strategies) + list(self.selection) if s.key == key), None)
        return row_warnings(strategy, self.art.get("warnings", {}), self.results.get(key))


def job_tag(job, many: bool) -> str:
    """The job's prefix in log lines when a run has several jobs (``many``): its label or benchmark name."""
    return (job.label or job.bench.name) if many else ""


class InProcess:
    """A benchmark that cannot leave this process (not picklable): only the in-process scheduler uses it."""

    def __init__(self, bench):
        self.bench = bench

    def load(self):
        return self.bench

    def label(self):
        return f"{self.bench.name} (in process)"


@dataclass
class _Failed:
    """A learning task that raised: the strategies that need it become failed rows."""

    task: str
    error: str
    traceback: str = ""


_TASKS: dict = {}


def tasks_for(bench) -> dict:
    """``key -> LearnTask`` of every task the benchmark's strategies can need, with the reference tasks."""
    hit = _TASKS.get(id(bench))
    if hit is None or hit[0] is not bench:
        tasks = all_tasks(strategy_set(bench))
        for f in bench.families:
            t = best_task(f)
            tasks[t.key] = t
        hit = _TASKS[id(bench)] = (bench, tasks)
    return hit[1]


def blas_limit(settings):
    """One BLAS thread while a task runs, wherever it runs (in-process, a pool or dask), restored
    afterwards.

    In a pool, two processes x two threads on two cores oversubscribe the machine and slow
    dense algebra several-fold. In-process it is the same limit on purpose: a threaded GEMM
    splits its sums differently, so the learned rows would change in their last bits with
    the worker count (and, through the ill-conditioned lifted recursion, by percent). With
    one thread everywhere the same seed gives the same table for every ``--workers`` and
    ``--dask``.
    """
    from kncontrol._blas import blas_threads

    del settings
    return blas_threads(1)


def _learn_task(source, task: str, settings, deps: Artefacts) -> dict:
    """One unit of learning (runs in a worker process when ``workers > 1``)."""
    with blas_limit(settings):
        bench = load_source(source)
        return run_learning(tasks_for(bench)[task], bench, settings, deps)


def _worker(args):
    """One row: build the controller and simulate it from every initial state."""
    source, key, art, settings, X0 = args
    with blas_limit(settings):
        bench = load_source(source)
        strategy = {s.key: s for s in strategy_set(bench)}[key]
        return run_orbits(strategy, bench, art, settings, X0)


def task_graph(jobs) -> dict:
    """``node -> dependencies`` of the jobs' strategies and tasks (reference tasks included)."""
    graph: dict = {}
    for job in jobs:
        def add(t, job=job):
            node = (job.id, "learn", t.key)
            if node not in graph:
                graph[node] = tuple((job.id, "learn", d.key) for d in t.deps)
                for d in t.deps:
                    add(d)

        for t in job.tasks.values():
            add(t)
        for s in job.strategies:
            graph[(job.id, "run", s.key)] = tuple((job.id, "learn", t.key) for t in s.needs)
    return graph


def ranks(jobs, graph) -> dict:
    """Longest chain (summed weights) from each node to the end of the graph: the scheduling priority."""
    weight, order = {}, {}
    for j, job in enumerate(jobs):
        for i, s in enumerate(job.strategies):
            weight[(job.id, "run", s.key)] = s.weight
            order[(job.id, "run", s.key)] = (j, i)
        for t in job.tasks.values():
            weight[(job.id, "learn", t.key)] = t.weight
            order.setdefault((job.id, "learn", t.key), (j, -1))
    children: dict = {n: [] for n in graph}
    for n, deps in graph.items():
        for d in deps:
            children[d].append(n)
    tail: dict = {}

    def length(n):
        if n not in tail:
            tail[n] = weight.get(n, 1.0) + max((length(c) for c in children[n]), default=0.0)
        return tail[n]

    return {n: (-length(n), order.get(n, (0, 0))) for n in graph}


class _LocalPool:
    """Futures on a local process pool (spawned: CasADi and BLAS state are not fork-safe)."""

    def __init__(self, workers: int):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        self.capacity = workers
        self._new = lambda: ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"))
        self._pool = self._new()

    def submit(self, fn, *args):
        from concurrent.futures.process import BrokenProcessPool

        try:
            return self._pool.submit(fn, *args)
        except BrokenProcessPool:
            # a worker died (its tasks are already failed rows): a fresh pool for the rest
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = self._new()
            return self._pool.submit(fn, *args)

    def wait_any(self, futures):
        from concurrent.futures import FIRST_COMPLETED, wait

        return wait(futures, return_when=FIRST_COMPLETED)[0]

    def close(self):
        self._pool.shutdown(wait=True, cancel_futures=True)


class _DaskPool:
    """Futures on a dask.distributed cluster at ``address`` (the optional ``dask`` extra)."""

    def __init__(self, address: str):
        try:
            from distributed import Client
        except ImportError:
            raise ImportError("--dask needs the optional extra: pip install 'kncontrol[dask]'") from None
        self._client = Client(address)
        self.capacity = max(1, sum(self._client.nthreads().values()))

    def submit(self, fn, *args):
        return self._client.submit(fn, *args, pure=False)

    def wait_any(self, futures):
        from distributed import wait

        return wait(list(futures), return_when="FIRST_COMPLETED").done

    def close(self):
        self._client.close()


class _Serial:
    """Runs each task when it is submitted (``workers = 1``)."""

    capacity = 1

    def submit(self, fn, *args):
        from concurrent.futures import Future

        f = Future()
        try:
            f.set_result(fn(*args))
        except Exception as exc:  # noqa: BLE001 - reported like a worker's exception
            f.set_exception(exc)
        return f

    def wait_any(self, futures):
        return set(futures)

    def close(self):
        pass


def status_line(r: dict, orbit_cost, warnings=()) -> str:
    """A row's progress line (and run.log line): its cost under the benchmark's orbit cost ``orbit_cost``
    (``bench.orbit_cost``, the table's :func:`~comparisons.engine.tasks.table_orbit_costs`), and its
    TrustWarnings, if any."""
    if r.get("skipped"):
        return f"{r['key']}: skipped: {r['reason']}"
    if "error" in r:
        return f"{r['key']}: FAILED to build: {r['error']}"
    line = (f"{r['key']}: cost {geomean(table_orbit_costs(r, orbit_cost)):.4f}, "
            f"{np.mean(r['times']) * 1e3:.3g} ms/step, {r['failures']} failures")
    if warnings:
        line += f"; warn (TrustWarning): {'; '.join(warnings)}"
    return line


def execute(jobs, log: Callable[[str], None], *, workers: int = 1, dask: str | None = None) -> None:
    """Learn the artefacts and simulate the strategies of every job as one task graph.

    Fills each job's ``art`` (``values``, ``timings``, ``cpu``, ``info``, ``kinds``) and
    ``results`` (``key -> simulation dict``).
    """
    graph = task_graph(jobs)
    by_id = {job.id: job for job in jobs}
    done: set = set()
    in_process = any(isinstance(job.source, InProcess) for job in jobs)
    if in_process and (dask or workers > 1):
        log("a benchmark cannot be sent to worker processes (it does not pickle): running in this process")
    if dask and not in_process:
        pool = _DaskPool(dask)
    elif workers > 1 and len(graph) > 1 and not in_process:
        pool = _LocalPool(workers)
    else:
        pool = _Serial()
    priority = ranks(jobs, graph)
    waiting = sorted(graph, key=priority.__getitem__)
    running: dict = {}
    bar = progress_bar(total=len(graph), desc="compare", unit="task")
    many = len(jobs) > 1

    def tag(job, name):
        return f"{job_tag(job, True)}/{name}" if many else name

    def fail(node, msg: str, tb: str = ""):
        jid, kind, name = node
        job = by_id[jid]
        if kind == "learn":
            job.art["values"][name] = _Failed(name, msg, tb)
            log(f"learning {tag(job, name)} FAILED: {msg}")
        else:
            job.results[name] = {"key": name, "error": msg, "traceback": tb}
            log(status_line({**job.results[name], "key": tag(job, name)}, job.bench.orbit_cost))
        done.add(node)
        bar.update()

    def start(node):
        jid, kind, name = node
        job = by_id[jid]
        vals = job.art["values"]
        inputs = Artefacts({d[2]: vals[d[2]] for d in graph[node]},
                           {d[2]: job.art["info"].get(d[2], {}) for d in graph[node]})
        failed = [v for v in inputs.values() if isinstance(v, _Failed)]
        if failed:
            return fail(node, f"learning {failed[0].task} failed: {failed[0].error}")
        fn, args = ((_learn_task, (job.source, name, job.settings, inputs)) if kind == "learn"
                    else (_worker, ((job.source, name, inputs, job.settings, job.X0),)))
        try:
            running[pool.submit(fn, *args)] = node
        except Exception as exc:  # noqa: BLE001 - e.g. a pool broken by a crashed worker
            fail(node, f"could not start: {type(exc).__name__}: {exc}", traceback.format_exc())

    try:
        while waiting or running:
            for node in [n for n in waiting if all(d in done for d in graph[n])]:
                if len(running) >= pool.capacity:
                    break
                waiting.remove(node)
                start(node)
            if not running:
                continue
            for fut in pool.wait_any(list(running)):
                node = running.pop(fut)
                jid, kind, name = node
                job = by_id[jid]
                try:
                    r = fut.result()
                except Exception as exc:  # noqa: BLE001 - a failed task is a table row, not a crash
                    fail(node, f"{type(exc).__name__}: {exc}", traceback.format_exc())
                    continue
                if kind == "learn":
                    art = job.art
                    art["values"][name] = r["value"]
                    art["timings"][name] = r["seconds"]
                    art["cpu"][name] = r.get("cpu_s")
                    art["kinds"][name] = r.get("kind", "learn")
                    art["warnings"][name] = list(r.get("warnings") or ())
                    if r.get("info"):
                        art["info"][name] = r["info"]
                    v = r["value"]
                    extra = f"v* = {np.round(v['params'], 4).tolist()} " if isinstance(v, dict) and "params" in v \
                        else ""
                    if r.get("info", {}).get("lifted_spectral_radius") is not None:
                        extra += f"lifted spectral radius at a = 0: {r['info']['lifted_spectral_radius']:.3f} "
                    src = ", from the cache" if r.get("cached") else ""
                    verb = "computed" if r.get("kind") == "reference" else "learned"
                    log(f"{verb} {tag(job, name)}: {extra}({r['seconds']:.1f} s{src})")
                    for w in art["warnings"][name]:
                        log(f"TrustWarning in {tag(job, name)}: {w}")
                else:
                    job.results[name] = r
                    log(status_line({**r, "key": tag(job, name)}, job.bench.orbit_cost, job.row_warnings(name)))
                done.add(node)
                bar.update()
    finally:
        bar.close()
        pool.close()


def default_workers() -> int:
    import os

    return max(1, min(2, os.cpu_count() or 1))
