"""The side-by-side comparison of control strategies on the CSTR (paper Table 1).

``kncontrol compare cstr`` learns every data-driven model from scratch
(``m = 1000`` snapshots each), synthesises the explicit laws, builds the
baselines on the same CasADi plant, simulates every strategy from the same
initial states, and writes ``table.md``, ``table.csv``, ``results.json``, the
orbit figure and a run log. Every strategy is a controller ``controller(x) -> a``;
a failed MPC step is recorded and the run goes on.
"""
from __future__ import annotations

import csv
import json
import math
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from kncontrol._progress import progress_bar
from kncontrol._validation import check_bool, check_positive, check_writable_folder
from kncontrol._io import atomic_write
from comparisons.studies._common import _jsonable, environment, prepare_out, pyplot

__all__ = ["STRATEGIES", "KEYS", "DEFAULT_KEYS", "run_comparison", "ComparisonResult", "PAPER_TABLE"]

# Paper Table 1 (cost: geometric mean over 12 orbits of sum_{t=0}^{50} |x_t|^2 + a_t^2; time per step)
PAPER_TABLE = {
    "nmpc_do_mpc": (0.236, 296e-3), "lqr": (0.065, 13.8e-6),
    "koopman_mpc_radial": (0.309, 155.0), "koopman_mpc_linear_radial": (0.028, 195.0),
    "ol_synthesis_2": (0.065, 13.7e-6), "ol_synthesis_3": (0.065, 10.5e-6),
    "kn_synthesis_2": (0.066, 14.4e-6), "kn_synthesis_3": (0.072, 20.6e-6),
}
PAPER_LQR_COST = 0.065
PAPER_PARAMS = {"kn_synthesis_2": [-0.549, 0.175], "kn_synthesis_3": [-0.502, 0.0654, -0.506],
                "ol_synthesis_2": [-0.500, 0.200], "ol_synthesis_3": [-0.485, -0.018, -0.539],
                "lqr": [-0.546, 0.050]}


@dataclass(frozen=True)
class Strategy:
    key: str
    name: str
    needs: tuple = ()          # learned artefacts it uses
    stateful: bool = False     # MPC: reset per orbit, one state at a time
    extended: bool = False     # only with extended=True (--extended): not in the default table


STRATEGIES = [
    Strategy("nmpc_do_mpc", "NMPC, true model (do-mpc)", stateful=True),
    Strategy("lqr", "LQR (continuous-time gain)"),
    Strategy("koopman_mpc_radial", "Open-loop Koopman MPC (radial)", ("ol_radial",), stateful=True),
    Strategy("koopman_mpc_linear_radial", "Open-loop Koopman MPC (lin.-rad.)", ("ol_linear_radial",), stateful=True),
    Strategy("ol_synthesis_2", "Open-loop Koopman synthesis (2-par.)", ("ol_synthesis_2",)),
    Strategy("ol_synthesis_3", "Open-loop Koopman synthesis (3-par.)", ("ol_synthesis_3",)),
    Strategy("kn_synthesis_2", "Koopman-Nemytskii synthesis (2-par.)", ("kn_synthesis_2",)),
    Strategy("kn_synthesis_3", "Koopman-Nemytskii synthesis (3-par.)", ("kn_synthesis_3",)),
    Strategy("nmpc_casadi", "NMPC, true model (native CasADi)", stateful=True),
    Strategy("linear_mpc_osqp", "Linear MPC (OSQP)", stateful=True),
    Strategy("lqr_discrete", "LQR (discrete-time gain)"),
    # the open-loop rows again with the one-step surrogate composed step by step (relift)
    # instead of the lifted coefficient recursion: the same learned models
    Strategy("koopman_mpc_radial_relift", "Open-loop Koopman MPC (radial, relift)", ("ol_radial",), stateful=True,
             extended=True),
    Strategy("koopman_mpc_linear_radial_relift", "Open-loop Koopman MPC (lin.-rad., relift)", ("ol_linear_radial",),
             stateful=True, extended=True),
    Strategy("ol_synthesis_2_relift", "Open-loop Koopman synthesis, relift (2-par.)", ("ol_synthesis_2_relift",),
             extended=True),
    Strategy("ol_synthesis_3_relift", "Open-loop Koopman synthesis, relift (3-par.)", ("ol_synthesis_3_relift",),
             extended=True),
]
KEYS = [s.key for s in STRATEGIES]
DEFAULT_KEYS = [s.key for s in STRATEGIES if not s.extended]


@dataclass
class Settings:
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


@dataclass
class ComparisonResult:
    settings: Settings
    rows: list
    artefacts: dict
    orbits: dict
    seconds: dict = field(default_factory=dict)

    def row(self, key: str) -> dict:
        for r in self.rows:
            if r["key"] == key:
                return r
        raise KeyError(f"no strategy {key!r} in this comparison; have {[r['key'] for r in self.rows]}")


# ------------------------------------------------------------------ context
def mpc_cost(horizon: int):
    from kncontrol.systems.cost import QuadraticCost

    return QuadraticCost.create(2, 1, Q=1.0, R=1.0, Qf=3.0, horizon=horizon)


def initial_states(orbits: int, seed: int) -> np.ndarray:
    """The orbits' initial states: uniform in ``X = [-1/4, 1/4]^2``, seeded."""
    return np.random.default_rng(seed).uniform(-0.25, 0.25, (orbits, 2))


# learning tasks that need another learned artefact: open-loop synthesis runs on the fitted
# linear–radial input–state model (fitted once, shared with its Koopman MPC row)
LEARN_DEPS = {t: ("ol_linear_radial",) for t in ("ol_synthesis_2", "ol_synthesis_3", "ol_synthesis_2_relift",
                                                  "ol_synthesis_3_relift")}
# scheduling order of ready tasks, longest chains first, so that two workers stay busy
# (estimated on this machine: Koopman MPC rows ~45 s, open-loop synthesis ~20 s, KN ~12 s,
# do-mpc ~10 s, the rest seconds)
PRIORITY = [("learn", "ol_radial"), ("learn", "ol_linear_radial"), ("run", "koopman_mpc_radial"),
            ("run", "koopman_mpc_linear_radial"), ("learn", "ol_synthesis_3"), ("learn", "ol_synthesis_2"),
            ("run", "nmpc_do_mpc"), ("learn", "kn_synthesis_3"), ("learn", "kn_synthesis_2"),
            ("run", "koopman_mpc_linear_radial_relift"), ("run", "koopman_mpc_radial_relift"),
            ("learn", "ol_synthesis_3_relift"), ("learn", "ol_synthesis_2_relift"),
            ("run", "nmpc_casadi"), ("run", "linear_mpc_osqp")]


def _learn_task(task: str, settings: Settings, deps: dict | None = None) -> dict:
    """One unit of learning (runs in a worker process when ``workers > 1``); see :func:`_learn`."""
    with _blas_limit(settings):
        return _learn(task, settings, deps)


def _learn(task: str, settings: Settings, deps: dict | None = None) -> dict:
    """One unit of learning.

    ``kn_synthesis_N``: KN model on the N-parameter family + synthesis;
    ``ol_radial`` / ``ol_linear_radial``: the input–state models;
    ``ol_synthesis_N``: open-loop synthesis on the linear–radial input–state
    model ``deps["ol_linear_radial"]`` (lifted composition);
    ``ol_synthesis_N_relift``: the same with the relift composition.
    """
    from models import cstr

    from kncontrol.learning.input_state import InputStateKoopman
    from kncontrol.kernels.wendland import LinearRadialKernel, RadialKernel
    from kncontrol.learning.koopman_nemytskii import KoopmanNemytskii
    from kncontrol.data.snapshots import sample_open_loop, sample_snapshots
    from comparisons.studies.cstr_synthesis import cstr_cost
    from kncontrol.synthesis.synthesizer import synthesize

    t0 = time.perf_counter()
    plant = cstr.plant()
    X0_syn = np.random.default_rng(settings.seed + 10_000).uniform(-0.25, 0.25, (settings.n_x0_synthesis, 2))
    cost = cstr_cost()
    info: dict = {}
    cache = None
    if settings.cache:
        from comparisons.cache import ArtefactCache

        cache = ArtefactCache(settings.cache)

    def cached(data_hash: str, compute):
        """``compute()``, or its stored value for this task, data hash and settings."""
        if cache is None:
            return compute(), False
        key = cache.key(task, data_hash, {"m": settings.m, "seed": settings.seed,
                                          "n_candidates": settings.n_candidates,
                                          "n_candidates_open_loop": settings.n_candidates_open_loop,
                                          "n_x0_synthesis": settings.n_x0_synthesis})
        hit = cache.get(key)
        if hit is not None:
            return hit, True
        value = compute()
        try:
            cache.put(key, value)
        except Exception as exc:  # noqa: BLE001 - the cache is an optimisation: keep the result
            import warnings

            warnings.warn(f"could not store {task} in the cache {cache.folder} ({type(exc).__name__}: {exc})",
                          RuntimeWarning, stacklevel=2)
        return value, False

    def synthesis_summary(res, model):
        return {"params": res.params, "predicted_cost": res.predicted_cost, "data_hash": model.data_hash_,
                "sos_params": res.sos_params}

    if task.startswith("kn_synthesis_"):
        n = family_size(task)
        fam = cstr.policy_family(n)
        data = sample_snapshots(plant, fam, settings.m, method="uniform", seed=settings.seed + n)

        def compute():
            model = KoopmanNemytskii().fit(data, family=fam)
            res = synthesize(model, fam, cost, X0_syn, n_candidates=settings.n_candidates, seed=settings.seed)
            return synthesis_summary(res, model)

        out, hit = cached(data.data_hash(), compute)
    elif task in ("ol_radial", "ol_linear_radial"):
        data = sample_open_loop(plant, settings.m, method="uniform", seed=settings.seed + 7)
        kernel = RadialKernel(k=2) if task == "ol_radial" else LinearRadialKernel(k=2)
        out, hit = cached(data.data_hash(), lambda: InputStateKoopman(state_kernel=kernel).fit(data))
        from kncontrol.learning.diagnostics import lifted_spectral_radius

        # spurious growing modes of the lifted recursion (the plant's sampled linearisation: ~0.9);
        # a diagnostic: if it fails, the model is still good
        try:
            info = {"lifted_spectral_radius": lifted_spectral_radius(out),
                    "plant_spectral_radius": float(np.abs(np.linalg.eigvals(plant.linearize().A)).max())}
        except Exception as exc:  # noqa: BLE001
            info = {"lifted_spectral_radius": None, "diagnostic_error": f"{type(exc).__name__}: {exc}"}
    elif task.startswith("ol_synthesis_"):
        model = (deps or {}).get("ol_linear_radial")
        if model is None:
            raise ValueError(f"{task} needs the fitted ol_linear_radial model in deps")
        fam = cstr.policy_family(family_size(task))
        # the lifted composition costs ~100x a KN evaluation (2 m^2 flops per policy, state and
        # step): a smaller candidate set and a 4-iteration polish; the relift rows get the same
        # budget, so that the two differ only in the composition
        options = {"formulation": "relift"} if task.endswith("_relift") else None

        def compute():
            budget = settings.n_candidates_open_loop
            res = synthesize(model, fam, cost, X0_syn, n_candidates=budget, seed=settings.seed,
                             polish_evaluations=budget, polish_iterations=4, evaluate_options=options)
            return synthesis_summary(res, model)

        out, hit = cached(model.data_hash_, compute)
    else:
        raise ValueError(f"unknown learning task {task!r}; expected one of {sorted(_LEARN_TASKS)}")
    return {"task": task, "value": out, "seconds": time.perf_counter() - t0, "cached": hit, "info": info}


_LEARN_TASKS = ("kn_synthesis_2", "kn_synthesis_3", "ol_radial", "ol_linear_radial", "ol_synthesis_2",
                "ol_synthesis_3", "ol_synthesis_2_relift", "ol_synthesis_3_relift")


def family_size(key: str) -> int:
    """Number of policy parameters of a synthesis row: ``kn_synthesis_3`` -> 3."""
    return int(key.split("_")[2])



def _blas_limit(settings: Settings):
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


@dataclass
class _Failed:
    """A learning task that raised: the strategies that need it become failed rows."""

    task: str
    error: str
    traceback: str = ""


def task_graph(only_keys) -> dict:
    """``node -> dependencies`` for the strategies ``only_keys``; nodes are
    ``("learn", task)`` and ``("run", key)``."""
    graph: dict = {}

    def add_learn(t):
        if ("learn", t) not in graph:
            graph[("learn", t)] = tuple(("learn", d) for d in LEARN_DEPS.get(t, ()))
            for d in LEARN_DEPS.get(t, ()):
                add_learn(d)

    for s in STRATEGIES:
        if s.key in only_keys:
            for t in s.needs:
                add_learn(t)
            graph[("run", s.key)] = tuple(("learn", t) for t in s.needs)
    return graph


def _rank(node) -> int:
    """Scheduling rank: :data:`PRIORITY`, then the table order, then anything else."""
    if node in PRIORITY:
        return PRIORITY.index(node)
    return len(PRIORITY) + (KEYS.index(node[1]) if node[1] in KEYS else len(KEYS))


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


def execute(settings: Settings, only_keys, X0: np.ndarray, log: Callable[[str], None]) -> tuple[dict, dict]:
    """Learn the artefacts and simulate the strategies as one task graph.

    A task starts as soon as its inputs are learned (a Koopman MPC row runs
    while the explicit laws are still being synthesised), in :data:`PRIORITY`
    order, at most ``capacity`` at a time. A learning task that raises is
    recorded and the rows that need it are reported as failed; the run goes on.
    Returns ``(artefacts, results)``.
    """
    graph = task_graph(only_keys)
    art: dict = {"timings": {}, "info": {}}
    results: dict = {}
    done: set = set()
    if settings.dask:
        pool = _DaskPool(settings.dask)
    elif settings.workers > 1 and len(graph) > 1:
        pool = _LocalPool(settings.workers)
    else:
        pool = _Serial()
    waiting = sorted(graph, key=_rank)
    running: dict = {}
    bar = progress_bar(total=len(graph), desc="compare", unit="task")

    def fail(node, msg: str, tb: str = ""):
        kind, name = node
        if kind == "learn":
            art[name] = _Failed(name, msg, tb)
            log(f"learning {name} FAILED: {msg}")
        else:
            results[name] = {"key": name, "error": msg, "traceback": tb}
            log(_status(results[name]))
        done.add(node)
        bar.update()

    def start(node):
        kind, name = node
        inputs = {d[1]: art[d[1]] for d in graph[node]}
        failed = [v for v in inputs.values() if isinstance(v, _Failed)]
        if failed:
            return fail(node, f"learning {failed[0].task} failed: {failed[0].error}")
        fn, args = ((_learn_task, (name, settings, inputs)) if kind == "learn"
                    else (_worker, ((name, inputs, settings, X0),)))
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
                kind, name = node
                try:
                    r = fut.result()
                except Exception as exc:  # noqa: BLE001 - a failed task is a table row, not a crash
                    fail(node, f"{type(exc).__name__}: {exc}", traceback.format_exc())
                    continue
                if kind == "learn":
                    art[name] = r["value"]
                    art["timings"][name] = r["seconds"]
                    if r.get("info"):
                        art["info"][name] = r["info"]
                    v = r["value"]
                    extra = f"v* = {np.round(v['params'], 4).tolist()} " if isinstance(v, dict) else ""
                    if r.get("info", {}).get("lifted_spectral_radius") is not None:
                        extra += f"lifted spectral radius at a = 0: {r['info']['lifted_spectral_radius']:.3f} "
                    src = ", from the cache" if r.get("cached") else ""
                    log(f"learned {name}: {extra}({r['seconds']:.1f} s{src})")
                else:
                    results[name] = r
                    log(_status(r))
                done.add(node)
                bar.update()
    finally:
        bar.close()
        pool.close()
    return art, results


def build_controller(key: str, art: dict, settings: Settings):
    """The controller of one strategy (in the calling process)."""
    from models import cstr

    from kncontrol.baselines import LinearMPC, NonlinearMPC, lqr

    plant = cstr.plant()
    if key == "lqr":
        return lqr(plant, np.eye(2), np.eye(1), kind="continuous")
    if key == "lqr_discrete":
        return lqr(plant, np.eye(2), np.eye(1), kind="discrete")
    if "_synthesis_" in key:
        n = family_size(key)
        return cstr.policy_family(n).fixed(art[key]["params"], name=key,
                                           metadata={"data_hash": art[key]["data_hash"]})
    cost = mpc_cost(settings.horizon)
    if key == "nmpc_do_mpc":
        return NonlinearMPC(plant, cost, settings.horizon, backend="do-mpc")
    if key == "nmpc_casadi":
        return NonlinearMPC(plant, cost, settings.horizon, backend="casadi")
    if key == "linear_mpc_osqp":
        return LinearMPC(plant, cost, settings.horizon)
    if key.startswith("koopman_mpc_"):
        from kncontrol.control.koopman_mpc import KoopmanMPC

        model = art["ol_linear_radial" if "linear_radial" in key else "ol_radial"]
        return KoopmanMPC(model, cost, settings.horizon,
                          formulation="relift" if key.endswith("_relift") else "lifted")
    raise ValueError(f"unknown strategy key {key!r}; expected one of {KEYS}")


def run_orbits(key: str, art: dict, settings: Settings, X0: np.ndarray, controller=None) -> dict:
    """Simulate one strategy on the true plant from each initial state.

    Runs ``steps + 1`` controller calls per orbit so that the cost
    ``sum_{t=0}^{steps} |x_t|^2 + a_t^2`` has its final action.
    """
    from models import cstr

    plant = cstr.plant()
    try:
        ctrl = controller if controller is not None else build_controller(key, art, settings)
    except Exception as exc:  # noqa: BLE001 - a strategy that cannot be built is a table row
        return {"key": key, "error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc()}
    states, actions, times, failures, messages = [], [], [], 0, []
    for x0 in X0:
        if hasattr(ctrl, "reset"):
            ctrl.reset()
        sim = plant.simulate(x0, ctrl, settings.steps + 1, on_error="record", batch=False)
        states.append(sim.states[0, : settings.steps + 1])
        actions.append(sim.actions[0])
        times.append(sim.compute_times[0])
        failures += sim.failures
        messages += sim.messages
        stats_fail = getattr(ctrl, "failures", 0)
        if isinstance(stats_fail, (int, np.integer)):
            failures += int(stats_fail)
    return {"key": key, "states": np.array(states), "actions": np.array(actions), "times": np.array(times),
            "failures": failures, "messages": messages[:20],
            "params": getattr(ctrl, "params", None)}


def _worker(args):
    key, art, settings, X0 = args
    with _blas_limit(settings):
        return run_orbits(key, art, settings, X0)


def default_workers() -> int:
    import os

    return max(1, min(2, os.cpu_count() or 1))


def run_comparison(orbits: int = 12, steps: int = 50, seed: int = 0, m: int = 1000, workers: int | None = None,
                   only=None, out=None, figures: bool = True, n_candidates: int = 512, dask: str | None = None,
                   verbose: bool = True, extra_strategies: dict | None = None,
                   cache=None, extended: bool = False) -> ComparisonResult:
    """Run the comparison; see the module docstring.

    ``only``: the strategy keys to run (default: :data:`DEFAULT_KEYS`, plus the
    relift rows with ``extended=True``). ``cache``: a folder of learned artefacts (:class:`~comparisons.cache.ArtefactCache`),
    reused when the task, the data hash and the settings match; ``None``
    (default) learns everything from scratch. ``extra_strategies`` maps
    ``key -> (name, controller)`` for user-supplied rows (e.g. a test's failing one).
    """
    t_start = time.perf_counter()
    for nm, val in (("orbits", orbits), ("steps", steps), ("m", m), ("n_candidates", n_candidates)):
        check_positive(val, nm, integer=True)
    check_positive(seed, "seed", strict=False, integer=True)
    if workers is not None:
        check_positive(workers, "workers", integer=True)
    check_bool(figures, "figures")
    check_bool(extended, "extended")
    if dask is not None and (not isinstance(dask, str) or not dask.strip()):
        raise ValueError(f"dask: expected a scheduler address (e.g. 'tcp://host:8786') or None; got {dask!r}")
    if out is not None:
        check_writable_folder(out, "out")    # a bad output folder fails now, not after minutes of work
    if extra_strategies is not None and not isinstance(extra_strategies, dict):
        raise TypeError(f"extra_strategies must be a dict key -> (name, controller); "
                        f"got {type(extra_strategies).__name__}")
    workers = default_workers() if workers is None else workers
    if only is None:
        only_keys = tuple(KEYS if extended else DEFAULT_KEYS)
    else:
        if isinstance(only, str):
            raise TypeError(f"only must be a list of strategy keys, not a string; got {only!r} "
                            f"(write only=[{only!r}])")
        only_keys = tuple(only)
        if not only_keys:
            raise ValueError(f"only: expected at least one strategy key of {KEYS}; got an empty list")
        if extended:
            raise ValueError("extended=True adds the relift rows to the default table; with only=, list the "
                             f"rows you want instead; got only={list(only_keys)}")
    if cache is not None:
        from comparisons.cache import ArtefactCache

        ArtefactCache(cache)          # a bad folder fails here, not after minutes of learning
    bad = sorted(set(only_keys) - set(KEYS))
    if bad:
        raise ValueError(f"only: unknown strategy key(s) {bad}; expected a subset of {KEYS}")
    settings = Settings(orbits=orbits, steps=steps, seed=seed, m=m, n_candidates=n_candidates,
                        n_candidates_open_loop=max(16, n_candidates // 8), workers=workers, only=only_keys, dask=dask,
                        cache=None if cache is None else str(cache))
    lines: list[str] = []

    def log(msg: str):
        lines.append(f"[{time.perf_counter() - t_start:7.1f} s] {msg}")
        if verbose:
            from tqdm.auto import tqdm

            tqdm.write(f"[compare] {msg}")      # above the progress bar, not through it

    log(f"settings: orbits={orbits} steps={steps} seed={seed} m={m} workers={workers} strategies={list(only_keys)}")
    X0 = initial_states(orbits, seed)
    t0 = time.perf_counter()
    art, results = execute(settings, only_keys, X0, log)
    results = {k: results[k] for k in KEYS if k in results}       # table order, whatever finished first
    for key, (name, ctrl) in (extra_strategies or {}).items():
        results[key] = run_orbits(key, art, settings, X0, controller=ctrl)
        results[key]["name"] = name
        log(_status(results[key]))
    rows = _rows(results, art, settings)
    # learning and simulation overlap: their seconds are summed task times (worker-seconds)
    t_learn = float(sum(art["timings"].values()))
    t_sim = float(sum(np.sum(r["times"]) for r in results.values() if "times" in r))
    res = ComparisonResult(settings, rows, art, results,
                           {"learning_task_s": t_learn, "controller_time_s": t_sim,
                            "wall": time.perf_counter() - t0, "total": time.perf_counter() - t_start})
    log(f"done in {res.seconds['total']:.1f} s wall ({settings.workers if not dask else 'dask'} workers): "
        f"learning tasks {t_learn:.1f} s, controller calls {t_sim:.1f} s (summed over workers)")
    if out is not None:
        write_outputs(res, out, figures, lines)
    return res


def _status(r: dict) -> str:
    if "error" in r:
        return f"{r['key']}: FAILED to build: {r['error']}"
    c = _orbit_costs(r)
    return (f"{r['key']}: cost {_geomean(c):.4f}, {np.mean(r['times']) * 1e3:.3g} ms/step, "
            f"{r['failures']} failures")


def _orbit_costs(r: dict) -> np.ndarray:
    x, a = r["states"], r["actions"]
    return np.einsum("oti,oti->o", x, x) + np.einsum("oti,oti->o", a, a)


def _geomean(c) -> float:
    c = np.asarray(c, float)
    if np.any(c <= 0) or not np.all(np.isfinite(c)):
        return float("nan")
    return float(np.exp(np.mean(np.log(c))))


def _rows(results: dict, art: dict, settings: Settings) -> list:
    names = {s.key: s.name for s in STRATEGIES}
    lqr_cost = None
    if "lqr" in results and "error" not in results["lqr"]:
        lqr_cost = _geomean(_orbit_costs(results["lqr"]))
    rows = []
    ordered = [k for k in KEYS if k in results] + [k for k in results if k not in KEYS]
    for key in ordered:
        r = results[key]
        paper = PAPER_TABLE.get(key)
        row = {"key": key, "name": r.get("name", names.get(key, key))}
        if "error" in r:
            row.update({"cost": None, "cost_vs_lqr": None, "time_per_step_s": None, "max_time_per_step_s": None,
                        "failures": None, "params": None, "error": r["error"]})
        else:
            cost = _geomean(_orbit_costs(r))
            params = r.get("params")
            row.update({
                "cost": cost, "cost_vs_lqr": (cost / lqr_cost) if lqr_cost else None,
                "time_per_step_s": float(np.mean(r["times"])), "max_time_per_step_s": float(np.max(r["times"])),
                "failures": int(r["failures"]),
                "params": None if params is None else [float(p) for p in np.ravel(params)],
                "orbit_costs": _orbit_costs(r).tolist(), "error": None,
            })
            if r["messages"]:
                row["failure_messages"] = r["messages"]
            oc = _orbit_costs(r)
            bad = int(np.count_nonzero(~np.isfinite(oc)))
            if bad:
                # a named condition, never a silent inf or NaN in the table
                row["error"] = (f"numerical fault: the orbit cost is not finite on {bad} of {oc.size} orbits "
                                "(the closed loop diverged, or a prediction overflowed)")
        row["paper"] = None if paper is None else {
            "cost": paper[0], "time_per_step_s": paper[1], "cost_vs_paper_lqr": paper[0] / PAPER_LQR_COST,
            "params": PAPER_PARAMS.get(key)}
        rows.append(row)
    return rows


# ------------------------------------------------------------------ output
def _fmt_time(t) -> str:
    if t is None or not np.isfinite(t):
        return "—"
    if t >= 1:
        return f"{t:.3g} s"
    if t >= 1e-3:
        return f"{t * 1e3:.3g} ms"
    return f"{t * 1e6:.3g} µs"


def _fmt(x, spec=".4f") -> str:
    return "—" if x is None or (isinstance(x, float) and not np.isfinite(x)) else format(x, spec)


def table_markdown(res: ComparisonResult) -> str:
    head = ("| Strategy | key | cost | cost / LQR | time/step (mean) | time/step (max) | failures | parameters "
            "| paper cost | paper time | paper cost / paper LQR |\n|---|---|---|---|---|---|---|---|---|---|---|\n")
    body = []
    for r in res.rows:
        p = r["paper"] or {}
        params = "—" if r.get("params") is None else "(" + ", ".join(f"{v:.4f}" for v in r["params"]) + ")"
        cost = _fmt(r["cost"]) if r.get("error") is None else f"FAILED: {r['error'][:60]}"
        body.append(f"| {r['name']} | `{r['key']}` | {cost} | {_fmt(r['cost_vs_lqr'], '.3f')} | "
                    f"{_fmt_time(r['time_per_step_s'])} | {_fmt_time(r['max_time_per_step_s'])} | "
                    f"{'—' if r['failures'] is None else r['failures']} | {params} | {_fmt(p.get('cost'), '.3f')} | "
                    f"{_fmt_time(p.get('time_per_step_s'))} | {_fmt(p.get('cost_vs_paper_lqr'), '.2f')} |")
    s = res.settings
    notes = (
        f"\nCost: geometric mean over {s.orbits} orbits of sum_(t=0..{s.steps}) |x_t|^2 + a_t^2 on the true CSTR "
        f"(RK4, 4 substeps per 0.2), seed {s.seed}; learned models use m = {s.m} snapshots. Times are wall-clock "
        "per controller call on this machine (2 cores); the paper's are from a 14-core laptop.\n\n"
        "Which LQR: `lqr` is the paper's continuous-time gain (python-control `lqr` on (Ac, Bc), Q = I, R = 1) "
        "applied with zero-order hold; `lqr_discrete` is the discrete-time gain of the sampled linearisation "
        "(`dlqr` on (A, B)), which is the optimal linear law for the sampled cost.\n\n"
        + _differences(res)
    )
    return head + "\n".join(body) + "\n" + notes


def _differences(res: ComparisonResult) -> str:
    """Where this run differs from the paper, stated from this run's numbers."""
    rows = {r["key"]: r for r in res.rows if r.get("cost") is not None}
    out = ["Differences from the paper (computed from this run; see docs/studies/compare.md):\n"]
    if "nmpc_do_mpc" in rows and "lqr" in rows:
        ratio = rows["nmpc_do_mpc"]["cost"] / rows["lqr"]["cost"]
        verdict = "does not lose to" if ratio <= 1.0 + 1e-3 else "loses to"
        out.append(f"- NMPC vs LQR: the converged do-mpc NMPC on the true model (horizon {res.settings.horizon}, "
                   f"terminal cost 3|x|^2) costs {ratio:.3f}x LQR here, i.e. it {verdict} LQR; the paper reports "
                   f"{0.236 / 0.065:.2f}x. docs/nmpc_vs_lqr.md tests horizon, terminal cost and initial guess.")
    for key, label in (("koopman_mpc_radial", "radial"), ("koopman_mpc_linear_radial", "linear-radial")):
        if key in rows and "lqr" in rows:
            r = rows[key]
            out.append(f"- Koopman MPC ({label}): cost {r['cost'] / rows['lqr']['cost']:.3f}x LQR (paper "
                       f"{PAPER_TABLE[key][0] / PAPER_LQR_COST:.2f}x), {_fmt_time(r['time_per_step_s'])} per step "
                       f"(paper {_fmt_time(PAPER_TABLE[key][1])}): the MPC optimises over the horizon's actions "
                       "only, with exact sensitivities of the coefficient recursion, instead of carrying the "
                       "m x horizon coefficients as decision variables.")
    info = res.artefacts.get("info", {})
    rho = {k: info[k]["lifted_spectral_radius"] for k in ("ol_radial", "ol_linear_radial") if k in info}
    if rho:
        plant_rho = next(iter(info[k]["plant_spectral_radius"] for k in rho))
        txt = ", ".join(f"{k.removeprefix('ol_').replace('_', '-')} {v:.3f}" for k, v in rho.items())
        out.append(f"- Lifted recursion: the spectral radius of the propagator P diag(k_A(0)) of the learned "
                   f"input-state models is {txt} in this run, against {plant_rho:.3f} for the plant's sampled "
                   "linearisation. Above 1, the lifted multi-step predictions of the Koopman MPC and open-loop "
                   "synthesis rows grow along spurious modes.")
        sensitive = [f"`koopman_mpc_{k.removeprefix('ol_')}`" for k, v in rho.items()
                     if v > 1 and f"koopman_mpc_{k.removeprefix('ol_')}" in rows]
        if sensitive:
            out.append(f"- Sensitive to rounding: {', '.join(sensitive)} (a lifted recursion with spectral radius "
                       "above 1) moves with the machine's BLAS kernel, e.g. 1.005, 1.49 and 1.04 times LQR under "
                       "OpenBLAS's SkylakeX, Prescott and Haswell kernels on seed 0 "
                       "(python comparisons/blas_spread.py); the other rows agree to 2e-8 or better.")
    pairs = [(k, k + "_relift") for k in ("koopman_mpc_radial", "koopman_mpc_linear_radial", "ol_synthesis_2",
                                          "ol_synthesis_3")]
    pairs = [(a, b) for a, b in pairs if a in rows and b in rows]
    if pairs and "lqr" in rows:
        lq = rows["lqr"]["cost"]
        txt = "; ".join(f"`{a}` {rows[a]['cost'] / lq:.3f} vs relift {rows[b]['cost'] / lq:.3f}" for a, b in pairs)
        out.append(f"- Lifted vs relift (cost / LQR, same learned models): {txt}. The paper's open-loop rows "
                   "propagate the RKHS coefficients (lifted); the relift rows feed each predicted state back "
                   "through the one-step surrogate. Over seeds the lifted rows are fragile (their 25-step "
                   "predictions can diverge from the truth), the relift ones are not: see "
                   "docs/studies/compare.md.")
    if "lqr" in rows:
        out.append(f"- Absolute costs differ from the paper's because the 12 initial states are not published "
                   f"(ours: uniform in X, seed {res.settings.seed}); compare the cost / LQR columns.")
    return "\n".join(out) + "\n"


def _write_text(path, text: str) -> Path:
    return atomic_write(path, lambda fh: fh.write(text))


def _write_json(path, data) -> Path:
    """JSON (non-finite floats as null), written atomically like every output of a run."""
    return _write_text(path, json.dumps(_jsonable(data), indent=2) + "\n")


def write_outputs(res: ComparisonResult, out, figures: bool, log_lines: list) -> Path:
    """Write the table (Markdown, CSV), ``results.json``, the run log and the orbit figure.

    Each file is written to a temporary file and renamed (:func:`~comparisons.cache.atomic_write`):
    an interrupted or failed write (a full disk, Ctrl-C) leaves the previous file or none, never
    half of one.
    """
    out = prepare_out(out)
    _write_text(out / "table.md", table_markdown(res))
    cols = ["key", "name", "cost", "cost_vs_lqr", "time_per_step_s", "max_time_per_step_s", "failures", "params",
            "paper_cost", "paper_time_per_step_s", "paper_cost_vs_paper_lqr", "error"]

    def table_csv(fh):
        w = csv.writer(fh)
        w.writerow(cols)
        for r in res.rows:
            p = r["paper"] or {}
            w.writerow([r["key"], r["name"], r["cost"], r["cost_vs_lqr"], r["time_per_step_s"],
                        r["max_time_per_step_s"], r["failures"],
                        "" if r.get("params") is None else " ".join(f"{v:.6g}" for v in r["params"]),
                        p.get("cost"), p.get("time_per_step_s"), p.get("cost_vs_paper_lqr"), r.get("error") or ""])

    atomic_write(out / "table.csv", table_csv)
    s = res.settings
    results = {"orbits": s.orbits, "steps": s.steps, "seed": s.seed, "m": s.m,
               "strategies": [{k: r.get(k) for k in ("key", "name", "cost", "cost_vs_lqr", "time_per_step_s",
                                                     "max_time_per_step_s", "failures", "params", "paper", "error")}
                              for r in res.rows],
               "initial_states": initial_states(s.orbits, s.seed).tolist()}
    _write_json(out / "results.json", results)
    _write_json(out / "run_log.json", {"settings": s.__dict__, "environment": environment(),
                                       "seconds": res.seconds, "learning_seconds": res.artefacts.get("timings"),
                                       "learning_info": res.artefacts.get("info"),
                                       "log": log_lines})
    _write_text(out / "run.log", "\n".join(log_lines) + "\n")
    if figures:
        orbit_figure(res, out / "orbits.png")
    return out


def orbit_figure(res: ComparisonResult, path):
    plt = pyplot()
    keys = [k for k in res.orbits if "error" not in res.orbits[k]]
    n = len(keys)
    cols = 4
    rows = max(1, math.ceil(n / cols))
    fig, axs = plt.subplots(rows, cols, figsize=(4 * cols, 3.6 * rows), squeeze=False, sharex=True, sharey=True)
    names = {r["key"]: r["name"] for r in res.rows}
    for a, k in zip(axs.ravel(), keys):
        X = res.orbits[k]["states"]
        for o in range(X.shape[0]):
            a.plot(X[o, :, 0], X[o, :, 1], lw=0.9)
            a.plot(X[o, 0, 0], X[o, 0, 1], "k.", ms=3)
        a.plot(0, 0, "r+", ms=8)
        a.set_title(names.get(k, k), fontsize=9)
        a.set_xlim(-0.27, 0.27)
        a.set_ylim(-0.27, 0.27)
    for a in axs.ravel()[n:]:
        a.axis("off")
    for a in axs[-1]:
        a.set_xlabel("x1")
    for a in axs[:, 0]:
        a.set_ylabel("x2")
    fig.tight_layout()
    try:
        atomic_write(path, lambda fh: fig.savefig(fh, format="png", dpi=110), binary=True)
    finally:
        plt.close(fig)


# -------------------------------------------------------------------- CLI
def _parse_sweep(text: str) -> range:
    """``seeds=A:B`` as ``range(A, B)`` (not a list: a huge range is a long run, not a MemoryError).

    Examples
    --------
    >>> _parse_sweep("seeds=3:6")
    range(3, 6)
    >>> _parse_sweep("seeds=-1:2")
    Traceback (most recent call last):
        ...
    ValueError: --sweep must look like seeds=A:B with 0 <= A < B; got 'seeds=-1:2'
    """
    try:
        name, rng = text.split("=", 1)
        a, b = rng.split(":", 1)
        lo, hi = int(a), int(b)
    except ValueError:
        raise ValueError(f"--sweep must look like seeds=A:B (e.g. seeds=0:20); got {text!r}") from None
    if name.strip() != "seeds" or hi <= lo or lo < 0:
        raise ValueError(f"--sweep must look like seeds=A:B with 0 <= A < B; got {text!r}")
    return range(lo, hi)


def sweep(seeds: list[int], out, **kwargs) -> dict:
    """Run the comparison for each seed and aggregate the cost ratios to LQR
    (:func:`aggregate_sweep`); writes ``sweep.json`` and ``sweep.md`` and one folder per seed."""
    out = prepare_out(out)
    per_seed = {}
    for s in progress_bar(seeds, desc="seeds"):
        r = run_comparison(seed=s, out=out / f"seed-{s}", **kwargs)
        per_seed[s] = {row["key"]: row for row in r.rows}
    agg = aggregate_sweep(per_seed)
    _write_json(out / "sweep.json", {"seeds": list(seeds), "strategies": agg})
    text = sweep_markdown(agg)
    _write_text(out / "sweep.md", text)
    print(text)
    return {"seeds": list(seeds), "strategies": agg}


def aggregate_sweep(per_seed: dict) -> list:
    """Per strategy over seeds: mean and standard deviation of the cost ratio to LQR with the
    Student-t 95% interval of the mean, and the geometric mean ratio with its 95% interval
    (Student t on the log ratios: always positive, and not dominated by one diverging seed).

    ``per_seed`` maps ``seed -> {key: row}`` (rows as in ``results.json``).

    Examples
    --------
    >>> agg = aggregate_sweep({0: {"a": {"cost": 1.0, "cost_vs_lqr": 1.0}},
    ...                        1: {"a": {"cost": 4.0, "cost_vs_lqr": 4.0}}})
    >>> agg[0]["cost_vs_lqr_mean"], agg[0]["cost_vs_lqr_geomean"]
    (2.5, 2.0)
    """
    from scipy import stats

    seeds = list(per_seed)
    keys = list(next(iter(per_seed.values())).keys())
    agg = []
    for k in keys:
        rows = [per_seed[s][k] for s in seeds if k in per_seed[s]]
        ratios = np.array([r["cost_vs_lqr"] for r in rows if r.get("cost_vs_lqr") is not None], float)
        costs = np.array([r["cost"] for r in rows if r.get("cost") is not None], float)
        # a seed whose cost is not finite (a diverged orbit) or missing (a failed row) is counted, not averaged
        dropped = len(seeds) - int(np.isfinite(ratios).sum())
        ratios, costs = ratios[np.isfinite(ratios)], costs[np.isfinite(costs)]
        n = ratios.size
        entry = {"key": k, "n": int(n), "n_dropped": dropped, "cost_mean": float(costs.mean()) if costs.size else None,
                 "cost_vs_lqr_mean": float(ratios.mean()) if n else None,
                 "cost_vs_lqr_std": None, "cost_vs_lqr_ci95": None,
                 "cost_vs_lqr_geomean": float(np.exp(np.mean(np.log(ratios)))) if n and np.all(ratios > 0) else None,
                 "cost_vs_lqr_geomean_ci95": None, "cost_vs_lqr_per_seed": ratios.tolist()}
        if n >= 2:
            t = stats.t.ppf(0.975, n - 1)
            half = t * ratios.std(ddof=1) / np.sqrt(n)
            entry["cost_vs_lqr_std"] = float(ratios.std(ddof=1))
            entry["cost_vs_lqr_ci95"] = [float(ratios.mean() - half), float(ratios.mean() + half)]
            if np.all(ratios > 0):
                lr = np.log(ratios)
                hl = t * lr.std(ddof=1) / np.sqrt(n)
                entry["cost_vs_lqr_geomean_ci95"] = [float(np.exp(lr.mean() - hl)), float(np.exp(lr.mean() + hl))]
        agg.append(entry)
    return agg


def sweep_markdown(agg: list) -> str:
    """The table of :func:`aggregate_sweep` as Markdown."""
    def ci(c):
        return "—" if c is None else f"[{c[0]:.3f}, {c[1]:.3f}]"

    lines = ["| key | n (dropped) | mean cost | mean cost / LQR | std | 95% CI of the mean "
             "| geometric mean cost / LQR | 95% CI (log scale) | max |",
             "|---|---|---|---|---|---|---|---|---|"]
    for a in agg:
        per = a.get("cost_vs_lqr_per_seed") or []
        lines.append(f"| `{a['key']}` | {a['n']} ({a.get('n_dropped', 0)}) | {_fmt(a['cost_mean'])} | {_fmt(a['cost_vs_lqr_mean'], '.3f')} | "
                     f"{_fmt(a['cost_vs_lqr_std'], '.3f')} | {ci(a['cost_vs_lqr_ci95'])} | "
                     f"{_fmt(a.get('cost_vs_lqr_geomean'), '.3f')} | {ci(a.get('cost_vs_lqr_geomean_ci95'))} | "
                     f"{_fmt(max(per) if per else None, '.3f')} |")
    return "\n".join(lines) + "\n"


class UsageError(ValueError):
    """A command-line argument that cannot be run; the CLI turns it into a usage message."""


def run_from_cli(args) -> int:
    """Run ``kncontrol compare`` from parsed arguments; every argument is checked before any work starts.

    A bad argument raises :class:`UsageError` naming it (the CLI prints it as a usage error):
    an empty or unknown ``--only``, ``--extended`` with ``--only``, a malformed ``--sweep``, an
    empty ``--dask`` address, or an ``--out``/``--cache`` folder that cannot be written (a path
    under a regular file, or a folder without write permission).
    """
    only = None
    if args.only is not None:
        only = [k.strip() for k in args.only.split(",") if k.strip()]
        if not only:
            raise UsageError(f"--only: expected a comma-separated list of strategy keys from {KEYS}; "
                             f"got {args.only!r}")
        bad = sorted(set(only) - set(KEYS))
        if bad:
            raise UsageError(f"--only: unknown strategy key(s) {bad}; expected a comma-separated subset of {KEYS}")
    if only and args.extended:
        raise UsageError("--extended adds the relift rows to the default table; with --only, list the rows "
                         "you want instead")
    if args.sweep is not None:
        try:
            _parse_sweep(args.sweep)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    if args.dask is not None and not args.dask.strip():
        raise UsageError(f"--dask: expected a scheduler address (e.g. tcp://host:8786); got {args.dask!r}")
    for flag, folder in (("--out", args.out), ("--cache", args.cache)):
        if folder is not None:
            try:
                check_writable_folder(folder, flag)
            except ValueError as exc:
                raise UsageError(str(exc)) from None
    kwargs = dict(orbits=args.orbits, steps=args.steps, m=args.m, workers=args.workers, only=only,
                  extended=args.extended,
                  figures=not args.no_figures, dask=args.dask, n_candidates=args.candidates, cache=args.cache)
    if args.sweep is not None:
        seeds = _parse_sweep(args.sweep)
        sweep(seeds, args.out, **kwargs)
        return 0
    res = run_comparison(seed=args.seed, out=args.out, **kwargs)
    print(table_markdown(res))
    print(f"[compare] wrote {Path(args.out) / 'table.md'}, table.csv, results.json, orbits.png, run.log "
          f"({res.seconds['total']:.1f} s)")
    return 0
