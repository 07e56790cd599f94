"""The Python API: :func:`compare` runs one benchmark and returns a :class:`ComparisonResult`.

Examples
--------
>>> from comparisons import BENCHMARKS, compare
>>> res = compare(BENCHMARKS["tank"], ["lqr", "lqr_discrete"], orbits=2, steps=3, workers=1, progress=False)
>>> [(r.key, r.status) for r in res.rows]
[('lqr', 'skipped'), ('lqr_discrete', 'ok')]
>>> res.row("lqr").reason
'the plant is discrete-time: it has no continuous-time linearisation (see lqr_discrete)'
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kncontrol._results import Result
from kncontrol._validation import check_bool, check_positive, check_writable_folder
from comparisons.engine.benchmark import Benchmark, source_of
from comparisons.engine.targets import load_target
from comparisons.engine.rows import ComparisonRow, robustness_notes, to_markdown, warning_notes
from comparisons.engine import scheduler
from comparisons.engine.scheduler import Job, Settings, InProcess, default_workers, status_line
from comparisons.engine.strategies import Strategy, all_tasks, reference_family, select
from comparisons.engine.tasks import best_task, geomean, run_orbits, table_orbit_costs

__all__ = ["compare", "ComparisonResult", "prepare_job", "make_rows", "make_logger"]

#: A synthesis row (``*synthesis*``) whose regret on the true plant is above this is a ``warn`` row.
REGRET_WARN = 0.05


@dataclass(frozen=True, eq=False)
class ComparisonResult(Result):
    """What :func:`compare` returns.

    Attributes
    ----------
    benchmark : Benchmark
    settings : Settings
    rows : tuple of ComparisonRow
        In table order (skipped, failed and ``warn`` rows included).
    artefacts, info, timings : dict
        Learned values, their diagnostics and seconds, by learning task.
    orbits : dict
        Per row: the simulated ``states``, ``actions`` and ``times`` arrays.
    seconds : dict
        ``learning_task_s``, ``reference_task_s`` and ``controller_time_s`` (summed over workers),
        their CPU seconds, ``wall`` and ``total``.
    log : tuple of str
    initial_states : ndarray
    warnings : dict
        The TrustWarnings each learning task raised (``task key -> list of str``; reference tasks too).
    """

    benchmark: Benchmark
    settings: Settings
    rows: tuple
    artefacts: dict
    info: dict
    timings: dict
    orbits: dict
    seconds: dict
    log: tuple = ()
    initial_states: np.ndarray = field(default=None, repr=False)
    warnings: dict = field(default_factory=dict)

    # to_dict(): results.json -- the benchmark's name, the run's settings, one entry per row, the initial states
    _dict_fields = (("benchmark", "benchmark.name"), ("orbits", "settings.orbits"), ("steps", "settings.steps"),
                    ("seed", "settings.seed"), ("m", "settings.m"), ("strategies", "strategy_entries"),
                    "initial_states")

    @property
    def strategy_entries(self) -> list:
        """Each row's entry of ``results.json`` (:func:`~comparisons.engine.rows.row_json`)."""
        from comparisons.engine.rows import row_json

        return [row_json(r, robustness=bool(getattr(self.settings, "robustness", False))) for r in self.rows]

    def row(self, key: str) -> ComparisonRow:
        for r in self.rows:
            if r.key == key:
                return r
        raise KeyError(f"no strategy {key!r} in this comparison; have {[r.key for r in self.rows]}")

    def table(self):
        """The rows as a ``pandas.DataFrame`` (indexed by key) if pandas is installed, else a list of dicts."""
        from comparisons.engine.rows import row_json

        records = [row_json(r) for r in self.rows]
        try:
            import pandas as pd
        except ImportError:
            return records
        return pd.DataFrame.from_records(records).set_index("key")

    def to_markdown(self) -> str:
        """The table and its notes, as ``table.md`` (then the rows with a TrustWarning and their reasons)."""
        notes = self.benchmark.notes if self.benchmark.notes is not None else default_notes
        robust = bool(getattr(self.settings, "robustness", False))
        text = to_markdown(self.rows, paper=self.benchmark.paper is not None, robustness=robust) + notes(self)
        return text + warning_notes(self.rows) + (robustness_notes(self.rows, self.settings) if robust else "")

    def save(self, out, figures: bool = True, log_lines=None) -> Path:
        """Write ``table.md``, ``table.csv``, ``results.json``, ``run.log``, ``run_log.json`` and
        (``figures``) ``orbits.png`` to ``out``; each file atomically."""
        from comparisons.engine.outputs import write_outputs

        return write_outputs(self, out, figures, list(self.log if log_lines is None else log_lines))

    def summary(self) -> str:
        n = {st: sum(r.status == st for r in self.rows) for st in ("ok", "warn", "skipped", "failed")}
        best = min((r for r in self.rows if r.cost is not None and np.isfinite(r.cost)), key=lambda r: r.cost,
                   default=None)
        head = (f"{self.benchmark.name}: {len(self.rows)} rows ({n['ok']} ok, {n['warn']} warn, {n['skipped']} "
                f"skipped, {n['failed']} failed)")
        return head + ("" if best is None else f"; cheapest {best.key} ({best.cost:.4g})")

def default_notes(res) -> str:
    """What the columns mean, for a benchmark without its own notes."""
    s, b = res.settings, res.benchmark
    fam = next(iter(b.families), None)
    txt = (f"\nCost: geometric mean over {s.orbits} orbits of sum_(t=0..{s.steps}) x_t'Q x_t + a_t'R a_t on the "
           f"true plant {b.plant.name!r}, initial states uniform in the benchmark's box, seed {s.seed}; learned "
           f"models use m = {s.m} snapshots. cost / LQR: against the continuous-time LQR row (the discrete one "
           "if the plant is discrete-time). Regret: mean orbit cost / the family's optimum "
           "(kncontrol.best_in_family on the same initial states and cost) - 1"
           + (f", against the row's own family, else {fam!r}" if fam else "") +
           ". Times are wall-clock per controller call on this machine.\n")
    notes = [f"- `{r.key}`: {r.note}" for r in res.rows if r.note]
    skipped = [f"- `{r.key}` skipped: {r.reason}" for r in res.rows if r.skipped]
    failed = [f"- `{r.key}` failed: {r.error}" for r in res.rows if r.error is not None and not r.skipped]
    for title, lines in (("Formulations", notes), ("Skipped rows", skipped), ("Failed rows", failed)):
        if lines:
            txt += f"\n{title}:\n\n" + "\n".join(lines) + "\n"
    return txt


def make_logger(lines: list, t_start: float, progress: bool, prefix: str = "compare"):
    def log(msg: str):
        lines.append(f"[{time.perf_counter() - t_start:7.1f} s] {msg}")
        if progress:
            from tqdm.auto import tqdm

            tqdm.write(f"[{prefix}] {msg}")      # above the progress bar, not through it
    return log


def resolve(benchmark) -> Benchmark:
    if isinstance(benchmark, Benchmark):
        return benchmark
    if isinstance(benchmark, str):
        return load_target(benchmark)
    raise TypeError(f"benchmark must be a comparisons.Benchmark, a registered name or 'path/file.py:function'; "
                    f"got {type(benchmark).__name__}")


def prepare_job(benchmark, strategies="default", *, job_id=0, peers=False, extended=False, orbits=None,
                steps=None, m=None, seed=None, n_candidates=512, workers=1, dask=None, cache=None,
                regret=True, peer_budget=None, full_propagator=False, regularization="auto", robustness=False,
                perturb=0.1, robustness_plants=16, name="strategies") -> tuple:
    """Check the arguments and plan one benchmark's run: ``(job, skipped rows)``."""
    bench = resolve(benchmark)
    orbits = bench.orbits if orbits is None else orbits
    steps = bench.steps if steps is None else steps
    m = bench.m if m is None else m
    seed = bench.seed if seed is None else seed
    for nm, val in (("orbits", orbits), ("steps", steps), ("m", m), ("n_candidates", n_candidates)):
        check_positive(val, nm, integer=True)
    check_positive(seed, "seed", strict=False, integer=True)
    if not (isinstance(regularization, str) and regularization == "auto"):
        if isinstance(regularization, (str, bool)) or not isinstance(regularization, (int, float, np.floating)) \
                or not np.isfinite(regularization) or regularization <= 0:
            raise ValueError(f"regularization: expected 'auto' or a positive finite ridge beta for the input-state "
                             f"models; got {regularization!r}")
        regularization = float(regularization)
    for nm, val in (("peers", peers), ("extended", extended), ("regret", regret), ("robustness", robustness),
                     ("full_propagator", full_propagator)):
        check_bool(val, nm)
    if isinstance(perturb, (bool, str)) or not isinstance(perturb, (int, float, np.floating)) \
            or not 0.0 <= perturb < 1.0:
        raise ValueError(f"perturb: expected a number in [0, 1) (each parameter's relative spread); got {perturb!r}")
    check_positive(robustness_plants, "robustness_plants", integer=True)
    if robustness and bench.plant_factory is None:
        raise ValueError(f"robustness=True needs a benchmark with plant_factory and nominal_params; "
                         f"{bench.name!r} has none")
    if isinstance(strategies, str):
        if strategies != "default":
            raise TypeError(f"{name} must be 'default' or a list of strategy keys, not a string; got "
                            f"{strategies!r} (write {name}=[{strategies!r}])")
        keys = None
    else:
        keys = list(strategies)
        if not keys:
            raise ValueError(f"{name}: expected at least one strategy key; got an empty list")
        if extended:
            raise ValueError(f"extended=True adds the extended rows to the default table; with {name}=, list "
                             f"the rows you want instead; got {name}={keys}")
        bad = [k for k in keys if not isinstance(k, str)]
        if bad:
            raise TypeError(f"{name}: expected strategy keys (strings); got {bad!r}")
    selection = select(bench, keys, peers=peers, extended=extended, name=name)
    skipped, run = {}, []
    for s in selection:
        reason = s.why_not(bench)
        if reason is None:
            run.append(s)
        else:
            skipped[s.key] = {"key": s.key, "skipped": True, "reason": reason}
    settings = Settings(orbits=orbits, steps=steps, seed=seed, m=m, n_candidates=n_candidates,
                        n_candidates_open_loop=max(16, n_candidates // 8), horizon=bench.cost.horizon,
                        workers=workers, only=tuple(s.key for s in selection), dask=dask,
                        cache=None if cache is None else str(cache), benchmark=bench.name, peers=peers,
                        extended=extended, regret=regret, peer_budget=peer_budget, full_propagator=full_propagator,
                        regularization=regularization, robustness=robustness, perturb=float(perturb),
                        robustness_plants=robustness_plants)
    tasks = all_tasks(run)
    if regret:
        for f in sorted({reference_family(bench, s) for s in run} - {None}, key=list(bench.families).index):
            t = best_task(f)
            tasks[t.key] = t
    source = source_of(bench) or InProcess(bench)
    job = Job(job_id, source, bench, settings, run, tasks, bench.initial_states(orbits, seed), selection=selection)
    return job, skipped


def compare(benchmark, strategies="default", out=None, workers=None, dask=None, cache=None, progress=True, *,
            peers: bool = False, extended: bool = False, orbits: int | None = None, steps: int | None = None,
            m: int | None = None, seed: int | None = None, n_candidates: int = 512, figures: bool = True,
            regret: bool = True, extra_strategies: dict | None = None, peer_budget: int | None = None,
            full_propagator: bool = False, regularization="auto", robustness: bool = False, perturb: float = 0.1,
            robustness_plants: int = 16) -> ComparisonResult:
    """Run a benchmark's strategies side by side and return the table.

    Parameters
    ----------
    benchmark : Benchmark, or str
        A :class:`Benchmark`, a name of :data:`comparisons.BENCHMARKS` or ``"path/file.py:function"``.
    strategies : "default" or list of str
        The default rows (see :func:`~comparisons.engine.strategies.select`) or these keys.
    out : path, optional
        Write the table, ``results.json``, the logs and the orbit figure there.
    workers : int, optional
        Local worker processes (default ``min(2, CPU count)``).
    dask : str, optional
        A dask.distributed scheduler address: run the task graph there.
    cache : path, optional
        Reuse learned artefacts stored there (:class:`comparisons.engine.cache.ArtefactCache`).
    progress : bool
        Print the log lines and a progress bar.
    peers, extended : bool
        Add the peers' rows (the CSTR's default leaves them out) and the extended rows.
    orbits, steps, m, seed : int, optional
        Override the benchmark's sizes.
    n_candidates : int
        Candidate policies per KN synthesis (open-loop synthesis: an eighth, at least 16).
    figures, regret : bool
        Draw ``orbits.png``; compute the regret (one :func:`kncontrol.best_in_family` per family).
    full_propagator : bool
        Koopman MPC rows on the full ``m x m`` propagator (the paper's exact rows) instead of its
        balanced truncation where the lifted recursion is stable (see ``build_koopman_mpc``).
    extra_strategies : dict, optional
        ``key -> (name, controller)``: extra rows run in this process after the graph.
    regularization : "auto" or float
        The ridge ``beta`` of the input-state (open-loop Koopman) models, ``InputStateKoopman(regularization=)``;
        ``"auto"`` (the default) chooses it by leave-one-out.
    robustness, perturb, robustness_plants : bool, float, int
        Also run every row on ``robustness_plants`` plants of the benchmark's ``plant_factory`` with each
        nominal parameter scaled by a factor uniform in ``[1 - perturb, 1 + perturb]``
        (:func:`kncontrol.robustness`, in the row's task): the columns ``cost_p90_perturbed``,
        ``unstable_share`` and ``disk_margin``.
    """
    t_start = time.perf_counter()
    if workers is not None:
        check_positive(workers, "workers", integer=True)
    check_bool(figures, "figures")
    check_bool(progress, "progress")
    if dask is not None and (not isinstance(dask, str) or not dask.strip()):
        raise ValueError(f"dask: expected a scheduler address (e.g. 'tcp://host:8786') or None; got {dask!r}")
    if out is not None:
        check_writable_folder(out, "out")    # a bad output folder fails now, not after minutes of work
    if extra_strategies is not None and not isinstance(extra_strategies, dict):
        raise TypeError(f"extra_strategies must be a dict key -> (name, controller); "
                        f"got {type(extra_strategies).__name__}")
    if cache is not None:
        from comparisons.engine.cache import ArtefactCache

        ArtefactCache(cache)          # a bad folder fails here, not after minutes of learning
    workers = default_workers() if workers is None else workers
    job, skipped = prepare_job(benchmark, strategies, peers=peers, extended=extended, orbits=orbits, steps=steps,
                               m=m, seed=seed, n_candidates=n_candidates, workers=workers, dask=dask, cache=cache,
                               regret=regret, peer_budget=peer_budget, full_propagator=full_propagator,
                               regularization=regularization, robustness=robustness, perturb=perturb,
                               robustness_plants=robustness_plants)
    lines: list = []
    log = make_logger(lines, t_start, progress)
    s = job.settings
    log(f"settings: orbits={s.orbits} steps={s.steps} seed={s.seed} m={s.m} workers={workers} "
        f"strategies={list(s.only)}")
    for k, r in skipped.items():
        log(f"{k}: skipped: {r['reason']}")
    t0 = time.perf_counter()
    scheduler.execute([job], log, workers=workers, dask=dask)
    for key, (nm, ctrl) in (extra_strategies or {}).items():
        st = Strategy(key, nm, build=lambda *a, c=ctrl: c)
        job.results[key] = run_orbits(st, job.bench, {}, s, job.X0, controller=ctrl)
        job.results[key]["name"] = nm
        job.selection.append(st)
        log(_extra_status(job.results[key], job.bench))
    return finish(job, skipped, lines, t_start, t0, out, figures, log)


def _extra_status(r, bench):
    return status_line(r, bench.orbit_cost, r.get("warnings") or ())


def finish(job, skipped, lines, t_start, t0, out, figures, log) -> ComparisonResult:
    """Rows, timings and outputs of a finished job."""
    rows = make_rows(job, skipped)
    art, res = job.art, job.results
    kinds = art["kinds"]
    learn_s = float(sum(v for k, v in art["timings"].items() if kinds.get(k) != "reference"))
    learn_s += float(sum(r.get("learn_s") or 0.0 for r in res.values()))
    ref_s = float(sum(v for k, v in art["timings"].items() if kinds.get(k) == "reference"))
    sim_s = float(sum(np.sum(r["times"]) for r in res.values() if "times" in r))
    cpu_learn = float(sum(v or 0.0 for k, v in art["cpu"].items() if kinds.get(k) != "reference"))
    cpu_rows = float(sum(r.get("cpu_s") or 0.0 for r in res.values()))
    seconds = {"learning_task_s": learn_s, "reference_task_s": ref_s, "controller_time_s": sim_s,
               "learning_cpu_s": cpu_learn, "rows_cpu_s": cpu_rows,
               "wall": time.perf_counter() - t0, "total": time.perf_counter() - t_start}
    w = "dask" if job.settings.dask else job.settings.workers
    log(f"done in {seconds['total']:.1f} s wall ({w} workers): learning tasks {learn_s:.1f} s, controller calls "
        f"{sim_s:.1f} s (summed over workers); reference optima {ref_s:.1f} s; CPU: learning {cpu_learn:.1f} s, "
        f"rows {cpu_rows:.1f} s")
    values = {k: v for k, v in art["values"].items()}
    result = ComparisonResult(job.bench, job.settings, tuple(rows), values, dict(art["info"]),
                              dict(art["timings"]), res, seconds, tuple(lines), job.X0,
                              {k: list(v) for k, v in art.get("warnings", {}).items() if v})
    if out is not None:
        result.save(out, figures, lines)
    return result


def make_rows(job, skipped: dict) -> list:
    """The table's rows, in the order of the strategies, from the simulations."""
    bench, settings, res = job.bench, job.settings, job.results
    costs = {k: table_orbit_costs(r, bench.orbit_cost) for k, r in res.items() if "states" in r}
    lqr_key = "lqr" if ("lqr" in res and "lqr" not in skipped) else "lqr_discrete"
    lqr_cost = None
    if lqr_key in costs and "error" not in res[lqr_key]:
        lqr_cost = geomean(costs[lqr_key])
    finite = [geomean(c) for c in costs.values()]
    finite = [c for c in finite if np.isfinite(c)]
    best = min(finite) if finite else None
    rows = []
    for s in job.selection:
        key = s.key
        paper = (bench.paper or {}).get(key)
        if paper is not None:
            ref = (bench.paper or {}).get("lqr", {}).get("cost")
            paper = {"cost": paper.get("cost"), "time_per_step_s": paper.get("time_per_step_s"),
                     "cost_vs_paper_lqr": (paper["cost"] / ref) if ref and paper.get("cost") is not None else None,
                     "params": paper.get("params")}
        base = dict(key=key, name=s.name, paper=paper)
        if key in skipped or res.get(key, {}).get("skipped"):
            reason = (skipped.get(key) or res[key])["reason"]
            rows.append(ComparisonRow(**base, skipped=True, reason=reason))
            continue
        r = res.get(key)
        warned = job.row_warnings(key)
        if r is None or "error" in r:
            rows.append(ComparisonRow(**base, error="not run" if r is None else r["error"], warnings=warned))
            continue
        oc = costs[key]
        cost = geomean(oc)
        fam = reference_family(bench, s) if job.settings.regret else None
        ref = job.art["values"].get(f"best_{fam}") if fam else None
        regret = None
        if isinstance(ref, dict) and np.all(np.isfinite(oc)) and ref.get("cost"):
            regret = float(np.mean(oc) / ref["cost"] - 1.0)
        error = None
        bad = int(np.count_nonzero(~np.isfinite(oc)))
        if bad:
            # a named condition, never a silent inf or NaN in the table
            error = (f"numerical fault: the orbit cost is not finite on {bad} of {oc.size} orbits "
                     "(the closed loop diverged, or a prediction overflowed)")
        if regret is not None and regret > REGRET_WARN and "synthesis" in key:
            # a synthesised law that misses its family's optimum on the true plant is never "ok", with
            # or without a TrustWarning of the model: the table has the truth, and says so
            warned = list(warned) + [f"the law's regret against its family's optimum (best_in_family on the true "
                                     f"plant) is {regret:.1%}, over {REGRET_WARN:.0%}"]
        rows.append(ComparisonRow(
            **{**base, "name": r.get("name") or s.name}, cost=cost,
            cost_vs_lqr=(cost / lqr_cost) if lqr_cost else None,
            cost_vs_best=(cost / best) if best and np.isfinite(cost) else None, regret=regret,
            time_per_step_s=float(np.mean(r["times"])), max_time_per_step_s=float(np.max(r["times"])),
            failures=int(r["failures"]), params=r.get("params"),
            data=r.get("data") or s.data_text(bench, settings), error=error, family=fam if regret is not None else None,
            note=r.get("note"), orbit_costs=oc.tolist(), failure_messages=list(r.get("messages") or []),
            warnings=warned, robustness=r.get("robustness")))
    return rows
