"""Learning tasks as objects, and what a task or a row does when it runs.

A :class:`LearnTask` has a ``key``, its dependencies (other tasks), a ``run``
function ``run(benchmark, settings, deps, cached) -> (value, info)`` and a
scheduling weight. The tasks of the default strategies:

- ``kn_synthesis_<family>``: the KN operator on ``m`` closed-loop snapshots of the
  family (seed ``seed + n_params``), then :func:`kncontrol.synthesize`;
- ``ol_radial``, ``ol_linear_radial``: input–state models on ``m`` open-loop
  snapshots (seed ``seed + 7``), with the lifted spectral radius as a diagnostic;
- ``ol_synthesis_<family>[_relift]``: open-loop synthesis on ``ol_linear_radial``;
- ``best_<family>`` (a *reference* task): :func:`kncontrol.best_in_family` on the
  orbits' initial states and the orbit cost, for the rows' regret.

:func:`run_orbits` simulates one row on the true plant from every initial state.

A :class:`kncontrol.TrustWarning` raised while a task or a row runs (the learned model cannot
vouch for the law) is recorded where it runs, in a worker process or on dask
(:func:`trust_warnings`), and comes back in the task's or the row's result (``"warnings"``):
the row's status is then ``warn``. A cached artefact keeps the warnings of its computation.
"""
from __future__ import annotations

import hashlib
import json
import time
import traceback
import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from functools import partial
from typing import Callable

import numpy as np

from kncontrol.exceptions import KNControlError

__all__ = ["LearnTask", "Artefacts", "StrategyNotApplicable", "kn_task", "input_state_task", "ol_synthesis_task",
           "best_task", "run_learning", "run_orbits", "trust_warnings", "table_orbit_costs", "orbit_costs",
           "geomean", "KERNELS"]

KERNELS = ("radial", "linear_radial")
# the layout of an artefact-cache entry: {"value": ..., "trust_warnings": [...]} (part of the cache key,
# so that an entry written before the warnings were stored is never read as one without warnings)
CACHE_ENTRY = "value+trust_warnings"


class StrategyNotApplicable(KNControlError, ValueError):
    """Raised by a strategy's ``build`` when it finds that it cannot apply: the row is skipped with the reason."""


class Artefacts(dict):
    """The learned artefacts a row or a learning task receives: ``task key -> value``;
    :attr:`info` holds each task's diagnostics (``task key -> dict``)."""

    def __init__(self, values=(), info=None):
        super().__init__(values)
        self.info = dict(info or {})


def as_controller_and_info(built):
    """A strategy build's answer as ``(controller, info)``."""
    if isinstance(built, tuple) and len(built) == 2 and isinstance(built[1], dict):
        return built
    return built, {}


def array_or_none(v):
    return None if v is None else [float(p) for p in np.ravel(v)]


@dataclass(frozen=True)
class LearnTask:
    """One unit of learning (or of reference computation, ``kind="reference"``).

    ``run(benchmark, settings, deps, cached) -> (value, info)``: ``deps`` are the
    :class:`~comparisons.engine.strategies.Artefacts` of the tasks in ``deps``;
    ``cached(data_hash, compute, context)`` returns ``(compute(), False)`` or the stored value
    ``(value, True)`` when an artefact cache is in use.
    """

    key: str
    run: Callable
    deps: tuple = ()
    weight: float = 1.0
    kind: str = "learn"


def _summary(res, model) -> dict:
    # the synthesis's own record of its TrustWarnings (what it warned about, whatever the warnings filters)
    trust = getattr(getattr(res, "diagnostics", None), "warnings", None) or ()
    return {"params": res.params, "predicted_cost": res.predicted_cost, "data_hash": model.data_hash_,
            "sos_params": res.sos_params, "trust_warnings": [str(w) for w in trust]}


def _context(*parts) -> str:
    """A short hash of what, besides the data, changes a task's result (family, cost, states)."""
    h = hashlib.sha256()
    for p in parts:
        if isinstance(p, np.ndarray):
            h.update(np.ascontiguousarray(p, float).tobytes())
        else:
            h.update(json.dumps(p, sort_keys=True, default=str).encode())
    return h.hexdigest()[:16]


def _cost_id(cost) -> list:
    return [np.asarray(cost.Q).tolist(), np.asarray(cost.R).tolist(), np.asarray(cost.Qf).tolist(),
            int(cost.horizon), float(cost.discount)]


def _family_id(fam) -> list:
    return [fam.name, np.asarray(fam.bounds).tolist(), int(fam.n_params)]


# ------------------------------------------------------------------ the tasks
def learn_kn(bench, settings, deps, cached, *, family):
    from kncontrol.data.snapshots import sample_snapshots
    from kncontrol.learning.koopman_nemytskii import KoopmanNemytskii
    from kncontrol.synthesis.synthesizer import synthesize

    fam = bench.families[family]
    X0_syn = bench.synthesis_states(settings.seed)
    data = sample_snapshots(bench.plant, fam, settings.m, method="uniform", seed=settings.seed + fam.n_params)

    def compute():
        model = KoopmanNemytskii().fit(data, family=fam)
        res = synthesize(model, fam, bench.cost, X0_syn, n_candidates=settings.n_candidates, seed=settings.seed)
        return _summary(res, model)

    out, hit = cached(data.data_hash(), compute, _context(_family_id(fam), _cost_id(bench.cost), X0_syn))
    return out, {}, hit


def learn_input_state(bench, settings, deps, cached, *, kernel):
    from kncontrol.data.snapshots import sample_open_loop
    from kncontrol.kernels import LinearRadialKernel, RadialKernel
    from kncontrol.learning.diagnostics import lifted_spectral_radius
    from kncontrol.learning.input_state import InputStateKoopman

    data = sample_open_loop(bench.plant, settings.m, method="uniform", seed=settings.seed + 7)
    k = RadialKernel(k=2) if kernel == "radial" else LinearRadialKernel(k=2)
    beta = getattr(settings, "regularization", "auto")
    # the default's context is the one it always had, so that existing cache entries still match
    ctx = _context(kernel) if isinstance(beta, str) else _context(kernel, float(beta))
    out, hit = cached(data.data_hash(), lambda: fit_input_state(InputStateKoopman(state_kernel=k, regularization=beta),
                                                                 data, f"ol_{kernel}"), ctx)
    # spurious growing modes of the lifted recursion (the plant's sampled linearisation has its own radius);
    # a diagnostic: if it fails, the model is still good
    try:
        info = {"lifted_spectral_radius": lifted_spectral_radius(out),
                "plant_spectral_radius": float(np.abs(np.linalg.eigvals(bench.plant.linearize().A)).max())}
    except Exception as exc:  # noqa: BLE001
        info = {"lifted_spectral_radius": None, "diagnostic_error": f"{type(exc).__name__}: {exc}"}
    return out, info, hit


ILL_CONDITIONED = "ill-conditioned"


def fit_input_state(model, data, task: str):
    """``model.fit(data)``, with the fit's ill-conditioned-Gram RuntimeWarning re-issued so that it names
    the option that acts on it: ``InputStateKoopman(regularization=...)`` from Python, ``kncontrol compare
    --regularization BETA`` on the command line (the ridge the fit used is in the message)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RuntimeWarning)
        fitted = model.fit(data)
    for w in caught:
        msg = str(w.message)
        if issubclass(w.category, RuntimeWarning) and ILL_CONDITIONED in msg:
            beta = getattr(fitted, "regularization_", None)
            used = "" if beta is None else f" (this fit used beta = {beta:.3g}"
            used += "" if not used else (", chosen by leave-one-out)" if model.regularization == "auto" else ")")
            warnings.warn(f"{task}: {msg}{used}: pass a larger regularization=BETA to InputStateKoopman, or "
                          f"run kncontrol compare with --regularization BETA (e.g. 1e-8) for the input-state rows",
                          RuntimeWarning, stacklevel=2)
        else:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return fitted


def learn_ol_synthesis(bench, settings, deps, cached, *, family, formulation, model="ol_linear_radial"):
    from kncontrol.synthesis.synthesizer import synthesize

    mdl = deps.get(model)
    if mdl is None:
        raise ValueError(f"ol_synthesis_{family} needs the fitted {model} model in deps")
    fam = bench.families[family]
    X0_syn = bench.synthesis_states(settings.seed)
    info = {}
    if formulation == "auto":
        rho = deps.info.get(model, {}).get("lifted_spectral_radius")
        formulation = "lifted" if rho is not None and rho < 1.0 else "relift"
        info["formulation"] = formulation
    # the lifted composition costs ~100x a KN evaluation (2 m^2 flops per policy, state and step): a smaller
    # candidate set and a 4-iteration polish; relift gets the same budget, so the two differ only there
    options = {"formulation": "relift"} if formulation == "relift" else None

    def compute():
        budget = settings.n_candidates_open_loop
        res = synthesize(mdl, fam, bench.cost, X0_syn, n_candidates=budget, seed=settings.seed,
                         polish_evaluations=budget, polish_iterations=4, evaluate_options=options)
        return _summary(res, mdl)

    ctx = _context(_family_id(fam), _cost_id(bench.cost), X0_syn, formulation)
    out, hit = cached(mdl.data_hash_, compute, ctx)
    return out, info, hit


def reference_best(bench, settings, deps, cached, *, family):
    """The family's optimum on the orbits' initial states and the orbit cost (the regret's yardstick)."""
    from kncontrol.synthesis.family_optimum import best_in_family

    fam = bench.families[family]
    X0 = bench.initial_states(settings.orbits, settings.seed)
    cost = bench.reference_cost(settings.steps)

    def compute():
        r = best_in_family(bench.plant, fam, cost, X0, seed=settings.seed)
        return {"params": r.params, "cost": float(r.cost), "n_evaluations": int(r.n_evaluations),
                "n_rollouts": int(r.n_rollouts), "message": r.message}

    out, hit = cached(_context(X0, settings.steps), compute, _context(_family_id(fam), _cost_id(cost)))
    return out, {}, hit


def peer_snapshots(bench, settings):
    """The peers' data: the ``m`` closed-loop snapshots of the KN row of the first family (same seed),
    or ``m`` open-loop snapshots (seed ``seed + 7``) for a benchmark without a family."""
    from kncontrol.data.snapshots import sample_open_loop, sample_snapshots

    fam = next(iter(bench.families.values()), None)
    if fam is None:
        return sample_open_loop(bench.plant, settings.m, method="uniform", seed=settings.seed + 7)
    return sample_snapshots(bench.plant, fam, settings.m, method="uniform", seed=settings.seed + fam.n_params)


def learn_peer_model(bench, settings, deps, cached, *, fit):
    """A peer's model (``comparisons.peers.fit_sindy`` or ``fit_edmdc``), fitted once for its rows."""
    import comparisons.peers as peers

    data = peer_snapshots(bench, settings)
    out, hit = cached(data.data_hash(), lambda: getattr(peers, fit)(bench.plant, data, seed=settings.seed),
                      _context(fit))
    return out, {"data": f"{data.n} snapshots"}, hit


def kn_task(family: str, weight: float = 10.0) -> LearnTask:
    return LearnTask(f"kn_synthesis_{family}", partial(learn_kn, family=family), weight=weight)


def input_state_task(kernel: str, weight: float = 2.0) -> LearnTask:
    if kernel not in KERNELS:
        raise ValueError(f"kernel must be one of {KERNELS}; got {kernel!r}")
    return LearnTask(f"ol_{kernel}", partial(learn_input_state, kernel=kernel), weight=weight)


def ol_synthesis_task(family: str, formulation: str = "auto", key: str | None = None,
                      weight: float = 20.0) -> LearnTask:
    key = key or f"ol_synthesis_{family}"
    return LearnTask(key, partial(learn_ol_synthesis, family=family, formulation=formulation),
                     deps=(input_state_task("linear_radial"),), weight=weight)


def best_task(family: str, weight: float = 3.0) -> LearnTask:
    return LearnTask(f"best_{family}", partial(reference_best, family=family), weight=weight, kind="reference")


# ------------------------------------------------------------------ running
@contextmanager
def trust_warnings():
    """Record every :class:`kncontrol.TrustWarning` raised inside (whatever the caller's filters: a
    warning already shown in this process is recorded again) in the list it yields, each message once,
    in order; other warnings are shown as they would have been.

    The list is filled when the block ends (also when it raises). It runs where the task runs (a
    worker process, a dask worker, this process), so the warnings travel back with the task's result
    instead of going to the worker's stderr. ``warnings.catch_warnings`` is process-wide: on a dask
    worker with several threads, the warnings of tasks running at the same moment can be mixed up (the
    synthesis tasks also carry their own record, ``trust_warnings`` in their value).
    """
    from kncontrol.exceptions import TrustWarning

    found: list = []
    caught: list = []
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", TrustWarning)
            yield found
    finally:
        for w in caught:
            if issubclass(w.category, TrustWarning):
                msg = str(w.message)
                if msg not in found:
                    found.append(msg)
            else:        # already through the filters: shown (or recorded by an outer catch) as before
                warnings.showwarning(w.message, w.category, w.filename, w.lineno, w.file, w.line)


def merge_warnings(own, caught) -> list:
    """``own`` (a synthesis's reasons), then each caught message that does not repeat one of them."""
    own = [str(w) for w in own or ()]
    out = list(dict.fromkeys(own))
    for msg in caught:
        if msg not in out and not any(r and r in msg for r in own):
            out.append(msg)
    return out


def run_learning(task: LearnTask, bench, settings, deps) -> dict:
    """Run one task (with the artefact cache of ``settings.cache``, if any).

    Returns ``{"task", "kind", "value", "seconds", "cpu_s", "cached", "info", "warnings"}``;
    ``warnings``: the TrustWarnings the task raised (or raised when its cached value was computed).
    """
    t0, c0 = time.perf_counter(), time.process_time()
    cache = None
    if settings.cache:
        from comparisons.engine.cache import ArtefactCache

        cache = ArtefactCache(settings.cache)
    from_cache: list = []          # TrustWarnings of the cached computations (stored with their values)

    def cached(data_hash: str, compute, context: str = ""):
        """``compute()``, or its stored value for this task, data hash and settings."""
        if cache is None:
            return compute(), False
        key = cache.key(task.key, data_hash, {"m": settings.m, "seed": settings.seed,
                                              "n_candidates": settings.n_candidates,
                                              "n_candidates_open_loop": settings.n_candidates_open_loop,
                                              "n_x0_synthesis": settings.n_x0_synthesis,
                                              "benchmark": bench.name, "context": context,
                                              "entry": CACHE_ENTRY})
        hit = cache.get(key)
        if isinstance(hit, dict) and set(hit) == {"value", "trust_warnings"}:
            from_cache.extend(hit["trust_warnings"])
            return hit["value"], True
        with trust_warnings() as found:
            value = compute()
        from_cache.extend(found)
        try:
            cache.put(key, {"value": value, "trust_warnings": list(found)})
        except Exception as exc:  # noqa: BLE001 - the cache is an optimisation: keep the result
            warnings.warn(f"could not store {task.key} in the cache {cache.folder} ({type(exc).__name__}: {exc})",
                          RuntimeWarning, stacklevel=2)
        return value, False

    with trust_warnings() as caught:
        value, info, hit = task.run(bench, settings, deps, cached)
    own = value.get("trust_warnings") if isinstance(value, dict) else None
    return {"task": task.key, "kind": task.kind, "value": value, "seconds": time.perf_counter() - t0,
            "cpu_s": time.process_time() - c0, "cached": hit, "info": info,
            "warnings": merge_warnings(own, from_cache + caught)}


def _solve_failures(ctrl) -> int:
    """Failed solves recorded in a Controller's ``stats`` (a ControllerStats or a list of record dicts)."""
    from kncontrol.protocols import ControllerStats

    stats = ctrl.stats
    if isinstance(stats, ControllerStats):
        return int(stats.failures)
    return sum(1 for r in stats if not r.get("success", True))


def run_orbits(strategy, bench, art, settings, X0: np.ndarray, controller=None) -> dict:
    """Simulate one strategy on the true plant from each initial state.

    Runs ``steps + 1`` controller calls per orbit so that the orbit cost
    ``sum_{t=0}^{steps} x_t'Q x_t + a_t'R a_t`` has its final action. A build that raises
    is a failed row; a build that raises :class:`StrategyNotApplicable` a skipped one. The
    TrustWarnings raised by the build (e.g. a synthesis or a refinement inside it) or the
    simulation are in ``"warnings"``.
    """
    with trust_warnings() as found:
        out = _simulate_row(strategy, bench, art, settings, X0, controller)
    out["warnings"] = list(found)
    return out


def _simulate_row(strategy, bench, art, settings, X0, controller) -> dict:
    from kncontrol.policies.explicit import ExplicitController
    from kncontrol.protocols import Controller

    key = strategy if isinstance(strategy, str) else strategy.key
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        built = controller if controller is not None else strategy.build(art, bench, settings)
        ctrl, info = as_controller_and_info(built)
    except StrategyNotApplicable as exc:
        return {"key": key, "skipped": True, "reason": str(exc)}
    except Exception as exc:  # noqa: BLE001 - a strategy that cannot be built is a table row
        return {"key": key, "error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc()}
    build_s = time.perf_counter() - t0
    protocol = isinstance(ctrl, Controller)
    plant = bench.plant
    states, actions, times, failures, messages = [], [], [], 0, []
    for x0 in X0:
        if protocol:
            ctrl.reset()
        sim = plant.simulate(x0, ctrl, settings.steps + 1, on_error="record", batch=False)
        states.append(sim.states[0, : settings.steps + 1])
        actions.append(sim.actions[0])
        times.append(sim.compute_times[0])
        failures += sim.failures
        messages += sim.messages
        if protocol:
            failures += _solve_failures(ctrl)
    params = info.get("params")
    if params is None and isinstance(ctrl, ExplicitController):
        params = ctrl.params
    out = {"key": key, "states": np.array(states), "actions": np.array(actions), "times": np.array(times),
           "failures": failures, "messages": messages[:20], "params": array_or_none(params),
           "data": info.get("data"), "learn_s": info.get("learn_s"), "name": info.get("name"),
           "note": info.get("note"), "build_s": build_s}
    if getattr(settings, "robustness", False):
        out["robustness"] = row_robustness(ctrl, bench, settings, X0)
    out["cpu_s"] = time.process_time() - c0
    return out


def row_robustness(ctrl, bench, settings, X0) -> dict:
    """The row's controller on ``settings.robustness_plants`` plants of ``bench.plant_factory`` with the
    nominal parameters scaled by factors uniform in ``1 +- settings.perturb`` (seed ``settings.seed``), from
    the table's initial states and with its orbit cost (:func:`kncontrol.robustness`), in the row's task."""
    from kncontrol.control.robust import robustness

    if bench.plant_factory is None:
        return {"note": f"benchmark {bench.name!r} has no plant_factory"}
    t0 = time.perf_counter()
    try:
        res = robustness(ctrl, bench.plant_factory, bench.nominal_params, bench.orbit_cost, X0,
                         perturb=settings.perturb, n=settings.robustness_plants, seed=settings.seed,
                         steps=settings.steps)
    except Exception as exc:  # noqa: BLE001 - a row whose robustness cannot be run keeps its table row
        return {"error": f"{type(exc).__name__}: {exc}"}
    d = res.to_dict()
    d["seconds"] = time.perf_counter() - t0
    return d


# ------------------------------------------------------------------ costs
def table_orbit_costs(r: dict, orbit_cost) -> np.ndarray:
    """The orbit costs of a row's simulation ``r`` under the benchmark's orbit cost (``bench.orbit_cost``,
    a QuadraticCost: its ``Q`` and ``R``): the one function behind every cost the engine prints (the
    table, the progress lines, run.log)."""
    return orbit_costs(r, cost_weights(orbit_cost))


def cost_weights(orbit_cost):
    """``(Lq, Lr)`` of the orbit cost's ``Q = Lq Lq'`` and ``R = Lr Lr'`` (:func:`weight_factor`), or ``None``
    when both are the identity."""
    w = (weight_factor(orbit_cost.Q), weight_factor(orbit_cost.R))
    return None if w[0] is None and w[1] is None else w


def orbit_costs(r: dict, weights=None) -> np.ndarray:
    """``sum_t x_t'Q x_t + a_t'R a_t`` per orbit; ``weights = (Lq, Lr)`` with ``Q = Lq Lq'`` (None: identity).

    The low-level sum: to print or tabulate a row's cost use :func:`table_orbit_costs`, which takes
    the weights from the benchmark's orbit cost."""
    x, a = r["states"], r["actions"]
    if weights is not None:
        Lq, Lr = weights
        x = x if Lq is None else x @ Lq
        a = a if Lr is None else a @ Lr
    return np.einsum("oti,oti->o", x, x) + np.einsum("oti,oti->o", a, a)


def weight_factor(W: np.ndarray):
    """``L`` with ``W = L L'`` (``None`` for the identity: the sums are then taken on the raw states)."""
    W = np.asarray(W, float)
    if np.array_equal(W, np.eye(W.shape[0])):
        return None
    if np.array_equal(W, np.diag(np.diag(W))):
        return np.diag(np.sqrt(np.diag(W)))
    ev, V = np.linalg.eigh(0.5 * (W + W.T))
    return V * np.sqrt(np.clip(ev, 0.0, None))


def geomean(c) -> float:
    c = np.asarray(c, float)
    if np.any(c <= 0) or not np.all(np.isfinite(c)):
        return float("nan")
    return float(np.exp(np.mean(np.log(c))))

