"""``kncontrol suite``: every registered benchmark with its default strategies, in one task graph.

Writes ``suite.md``, ``suite.csv`` and ``suite.json`` (per benchmark and strategy:
cost, cost relative to the benchmark's cheapest row, regret, time per step,
status and reason), each benchmark's own table in ``<out>/<name>/`` and
``suite.png``, a heat map of cost relative to the best row (strategies x
benchmarks). A row with status ``warn`` (it ran, but a TrustWarning says the
learned model cannot vouch for its law) is marked ``warn`` in the cost and regret
tables and outlined in the heat map; its ``reason`` is the warnings. The
benchmarks' tasks share one scheduler, so ``--dask`` spreads benchmarks and
strategies over the cluster.

``--robustness`` adds, for every benchmark with a ``plant_factory``, the robustness columns of
``kncontrol compare --robustness`` (``cost_p90_perturbed``, ``unstable_share``, ``disk_margin``),
run inside each row's task. ``--seeds A:B`` (:func:`sweep_suite`) runs every benchmark over the seeds as
one task graph, aggregates each benchmark's rows over the seeds as ``kncontrol compare --sweep`` does, and
states the throughput in rows per second.
"""
from __future__ import annotations

import csv
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kncontrol._io import atomic_write
from kncontrol._results import Result
from kncontrol._validation import check_bool, check_positive, check_writable_folder
from comparisons.engine import scheduler
from comparisons.engine.api import finish, make_logger, prepare_job
from comparisons.engine.outputs import (aggregate_sweep, environment, prepare_out, pyplot, sweep_markdown,
                                        write_json, write_text)
from comparisons.engine.rows import csv_margin, fmt, fmt_pct, fmt_time, md_margin

__all__ = ["run_suite", "sweep_suite", "SuiteResult", "SuiteSweepResult", "SUITE_FIELDS", "ROBUSTNESS_FIELDS"]

CAP = 3.0          # the heat map's colour scale ends at 3 times the best row
SUITE_FIELDS = ("strategy", "cost", "cost_vs_best", "regret", "time_per_step_s", "status", "reason")
#: with ``robustness``: after SUITE_FIELDS (``None`` on the rows of a benchmark without a plant_factory)
ROBUSTNESS_FIELDS = ("cost_p90_perturbed", "unstable_share", "disk_margin")


def suite_label(bench, key: str) -> str:
    """The row's label in the summary table: the key, with the first family's name dropped from the
    family rows (``kn_synthesis_linear`` -> ``kn_synthesis``), so that plants share rows."""
    first = next(iter(bench.families), None)
    for stem in ("kn_synthesis", "ol_synthesis"):
        if first is not None and key == f"{stem}_{first}":
            return stem
    return key


def fmt_ratio(x) -> str:
    """``1.234``, ``17.29``, or ``3.21e+78`` for a ratio of a diverged row."""
    if x is None or not np.isfinite(x) or x < 10:
        return fmt(x, ".3f")
    return fmt(x, ".2f") if x < 1e3 else fmt(x, ".3g")


def _suite_row(r, robust: bool = False) -> dict:
    """``status`` ok, warn, skipped or failed; ``reason``: why it was skipped, failed or warned."""
    reason = r.reason if r.skipped else (r.error if r.error is not None else ("; ".join(r.warnings) or None))
    row = {"strategy": r.key, "cost": r.cost, "cost_vs_best": r.cost_vs_best, "regret": r.regret,
           "time_per_step_s": r.time_per_step_s, "status": r.status, "reason": reason}
    if robust:
        row.update(cost_p90_perturbed=r.cost_p90_perturbed, unstable_share=r.unstable_share,
                   disk_margin=r.disk_margin)
    return row


@dataclass(frozen=True, eq=False)
class SuiteResult:
    """The suite: one :class:`~comparisons.engine.api.ComparisonResult` per benchmark."""

    results: tuple
    seconds: dict
    log: tuple = ()

    @property
    def robust(self) -> bool:
        """Whether the robustness columns were run (on the benchmarks with a plant_factory)."""
        return any(getattr(res.settings, "robustness", False) for res in self.results)

    def to_dict(self) -> dict:
        """``{"benchmarks": [{"name": ..., "rows": [{strategy, cost, cost_vs_best, regret,
        time_per_step_s, status, reason}, ...]}, ...]}`` (``suite.json``); with the robustness columns
        also ``cost_p90_perturbed``, ``unstable_share`` and ``disk_margin``."""
        return {"benchmarks": [{"name": res.benchmark.name, "rows": [_suite_row(r, self.robust) for r in res.rows]}
                               for res in self.results]}

    def strategies(self) -> list:
        """Every row label, in first-seen order over the benchmarks (see :func:`suite_label`)."""
        keys: list = []
        for res in self.results:
            keys += [k for k in (suite_label(res.benchmark, r.key) for r in res.rows) if k not in keys]
        return keys

    def by_label(self) -> dict:
        """``benchmark name -> {label: row}``."""
        return {res.benchmark.name: {suite_label(res.benchmark, r.key): r for r in res.rows} for res in self.results}

    def to_markdown(self) -> str:
        names = [res.benchmark.name for res in self.results]
        by = self.by_label()
        head = "| strategy | " + " | ".join(names) + " |\n|---|" + "---|" * len(names) + "\n"

        def table(cell):
            lines = []
            for k in self.strategies():
                cells = [cell(by[n].get(k)) for n in names]
                lines.append(f"| `{k}` | " + " | ".join(cells) + " |")
            return head + "\n".join(lines) + "\n"

        def status(r, text, warn=True):
            if r is None:
                return ""
            marks = {"skipped": "skipped", "failed": "failed", "warn": f"{text} warn" if warn else text}
            return marks.get(r.status, text)

        out = ["# Benchmark suite\n",
               "Cost relative to the cheapest row of each benchmark (1.000 = the best row); "
               "`skipped`: the strategy does not apply (see the benchmark's table for why); `failed`: it raised; "
               "`warn`: it ran, but a TrustWarning says the learned model cannot vouch for its law (the number is "
               "measured on the true plant; the reasons are listed below). "
               "`kn_synthesis` and `ol_synthesis` are the rows of each benchmark's first family "
               "(the CSTR's 2-parameter one).\n",
               table(lambda r: status(r, fmt_ratio(r.cost_vs_best) if r else "")),
               "\nRegret against the best law of the family (kncontrol.best_in_family on the same initial states "
               "and cost; negative: better than every law of the family):\n",
               table(lambda r: status(r, fmt_pct(r.regret) if r else "")),
               "\nTime per controller call (mean):\n",
               table(lambda r: status(r, fmt_time(r.time_per_step_s) if r else "", warn=False)),
               *(self._robustness_tables(table) if self.robust else []),
               "\nEach benchmark's own table: " + ", ".join(f"[{n}]({n}/table.md)" for n in names) + ".\n"]
        warned = [f"- {res.benchmark.name} / `{r.key}`: " + "; ".join(r.warnings)
                  for res in self.results for r in res.rows if r.status == "warn"]
        if warned:
            out.append("\nRows with status `warn` (TrustWarning):\n\n" + "\n".join(warned) + "\n")
        return "\n".join(out)

    def _robustness_tables(self, table) -> list:
        robust = [res for res in self.results if getattr(res.settings, "robustness", False)]
        s = robust[0].settings
        without = [res.benchmark.name for res in self.results if res not in robust]
        head = (f"\nRobustness: each row's controller, unchanged, on {s.robustness_plants} plants of the benchmark's "
                f"plant_factory with every nominal parameter scaled by its own factor uniform in "
                f"[{1 - s.perturb:g}, {1 + s.perturb:g}], from the table's initial states (kncontrol.robustness, "
                "as `kncontrol compare --robustness`). Cost p90 (perturbed), the 90% quantile over those plants "
                "of the geometric-mean orbit cost")
        if without:
            head += f" (benchmarks without a plant_factory, so without these columns: {', '.join(without)})"
        return [head + ":\n", table(lambda r: fmt(r.cost_p90_perturbed, ".4g") if r else ""),
                "\nUnstable: the share of perturbed plants on which an orbit diverged or ended outside the state "
                "box:\n", table(lambda r: fmt_pct(r.unstable_share) if r else ""),
                "\nDisk margin of the nominal loop linearised at the origin, broken at the plant input (gain "
                "interval, phase margin; n/a: it does not apply, the benchmark's table says why):\n",
                table(lambda r: md_margin(r) if r else "")]

    def save(self, out, figures: bool = True) -> Path:
        """``suite.md``, ``suite.csv``, ``suite.json``, ``suite_log.json`` and (``figures``) ``suite.png``."""
        out = prepare_out(out)
        write_text(out / "suite.md", self.to_markdown())

        fields = SUITE_FIELDS + (ROBUSTNESS_FIELDS if self.robust else ())

        def cell(r, k):
            return csv_margin(r[k]) if k == "disk_margin" else "" if r[k] is None else r[k]

        def table_csv(fh):
            w = csv.writer(fh)
            w.writerow(("benchmark",) + fields)
            for b in self.to_dict()["benchmarks"]:
                for r in b["rows"]:
                    w.writerow([b["name"]] + [cell(r, k) for k in fields])

        atomic_write(out / "suite.csv", table_csv)
        write_json(out / "suite.json", self.to_dict())
        write_json(out / "suite_log.json", {"seconds": self.seconds, "environment": environment(),
                                            "benchmarks": {res.benchmark.name: res.seconds for res in self.results},
                                            "log": list(self.log)})
        if figures:
            heat_map(self, out / "suite.png")
        return out

    def summary(self) -> str:
        return "; ".join(res.summary() for res in self.results)


def cell_label(r) -> str:
    """A heat-map cell's text: ``skip``, ``fail``, the cost ratio, and ``warn`` under it for a warn row."""
    if r is None:
        return ""
    if r.skipped:
        return "skip"
    if r.error is not None:
        return "fail"
    text = "—" if r.cost_vs_best is None else fmt_ratio(r.cost_vs_best).replace("e+", "e")
    return f"{text}\nwarn" if r.warnings else text


def heat_map(suite: SuiteResult, path) -> None:
    """Strategies x benchmarks, colour = log10(cost / best row); skipped and failed cells grey, labelled;
    ``warn`` cells (a TrustWarning) coloured by their cost, labelled ``warn`` and outlined in red, hatched."""
    plt = pyplot()
    from matplotlib.colors import Normalize
    from matplotlib.patches import Rectangle

    names = [res.benchmark.name for res in suite.results]
    keys = suite.strategies()
    by = suite.by_label()
    Z = np.full((len(keys), len(names)), np.nan)
    for j, n in enumerate(names):
        for i, k in enumerate(keys):
            r = by[n].get(k)
            if r is not None and r.cost_vs_best is not None and np.isfinite(r.cost_vs_best):
                Z[i, j] = math.log10(max(r.cost_vs_best, 1.0))
    top = math.log10(CAP)                 # colours saturate at CAP times the best row (diverged rows are 1e70)
    fig, ax = plt.subplots(figsize=(1.3 * len(names) + 3.5, 0.38 * len(keys) + 1.8))
    cmap = plt.get_cmap("viridis_r").with_extremes(bad="0.85")
    im = ax.imshow(np.ma.masked_invalid(Z), aspect="auto", cmap=cmap, norm=Normalize(0.0, top))
    n_warn = 0
    for j, n in enumerate(names):
        for i, k in enumerate(keys):
            r = by[n].get(k)
            text = cell_label(r)
            warn = r is not None and r.status == "warn"
            if warn:
                n_warn += 1
                ax.add_patch(Rectangle((j - 0.48, i - 0.48), 0.96, 0.96, fill=False, edgecolor="red", lw=1.5,
                                       hatch="//", alpha=0.6))
            ax.text(j, i, text, ha="center", va="center", fontsize=6 if warn else 7,
                    color="white" if np.isfinite(Z[i, j]) and Z[i, j] > 0.6 * top and not warn else "black",
                    bbox=dict(boxstyle="round,pad=0.15", fc="white", ec="red", lw=0.8) if warn else None)
    ax.set_xticks(range(len(names)), names, rotation=30, ha="right", fontsize=8)
    ax.set_yticks(range(len(keys)), keys, fontsize=8)
    warn_txt = "\nred, hatched: warn (a TrustWarning: the model cannot vouch for the law)" if n_warn else ""
    ax.set_title(f"cost / best row of each benchmark (colour: log10, saturated at {CAP:g}x){warn_txt}", fontsize=9)
    fig.colorbar(im, ax=ax, label="log10(cost / best)", extend="max")
    fig.tight_layout()
    try:
        atomic_write(path, lambda fh: fig.savefig(fh, format="png", dpi=110), binary=True)
    finally:
        plt.close(fig)


def _check_run(workers, dask, out, cache, figures, progress, regret, robustness):
    if workers is not None:
        check_positive(workers, "workers", integer=True)
    for nm, v in (("figures", figures), ("progress", progress), ("regret", regret), ("robustness", robustness)):
        check_bool(v, nm)
    if dask is not None and (not isinstance(dask, str) or not dask.strip()):
        raise ValueError(f"dask: expected a scheduler address (e.g. 'tcp://host:8786') or None; got {dask!r}")
    if out is not None:
        check_writable_folder(out, "out")
    if cache is not None:
        from comparisons.engine.cache import ArtefactCache

        ArtefactCache(cache)


def plan_jobs(benchmarks, seeds, *, strategies=None, robustness=False, **job_kwargs) -> tuple:
    """One job per benchmark and seed (``seeds=None``: each benchmark's own seed): ``(jobs, skipped rows
    by job id)``. ``robustness`` applies to the benchmarks with a ``plant_factory`` only."""
    from comparisons.engine.api import resolve
    from comparisons.engine.registry import BENCHMARKS
    from comparisons.engine.strategies import strategy_set

    targets = list(BENCHMARKS) if benchmarks is None else list(benchmarks)
    if not targets:
        raise ValueError("benchmarks: expected at least one benchmark; got an empty list")
    benches = [resolve(b) for b in targets]
    names = [b.name for b in benches]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"benchmarks: names must be unique (they name the output folders); {dup} appear twice")
    jobs, skipped = [], {}
    for seed in ([None] if seeds is None else list(seeds)):
        for b in benches:
            keys = "default"
            if strategies is not None:
                offered = {s.key for s in strategy_set(b)}
                keys = [k for k in strategies if k in offered]
                if not keys:
                    raise ValueError(f"strategies: none of {list(strategies)} is offered by benchmark {b.name!r}")
            job, sk = prepare_job(b, keys, job_id=len(jobs), seed=seed,
                                  robustness=robustness and b.plant_factory is not None, **job_kwargs)
            if seed is not None:
                job.label = f"{b.name}@seed{seed}"
            jobs.append(job)
            skipped[job.id] = sk
    return jobs, skipped


def _own_lines(lines, job, many: bool) -> list:
    """The suite's first line and the lines about this job (tagged ``name/`` or ``name: ``)."""
    if not many:
        return list(lines)
    tag = scheduler.job_tag(job, True)
    return lines[:1] + [ln for ln in lines[1:] if f" {tag}/" in ln or f"] {tag}: " in ln]


def _finish_all(jobs, skipped, lines, log, t_start, t0, out_of, figures) -> list:
    results = []
    for job in jobs:
        tag = scheduler.job_tag(job, len(jobs) > 1)
        own = _own_lines(lines, job, len(jobs) > 1)

        def job_log(msg, tag=tag, own=own):
            log(f"{tag}: {msg}")
            own.append(lines[-1])

        results.append(finish(job, skipped[job.id], own, t_start, t0, out_of(job), figures, job_log))
    return results


def _seconds(results, t0, t_start) -> dict:
    return {"wall": time.perf_counter() - t0, "total": time.perf_counter() - t_start,
            "learning_task_s": sum(r.seconds["learning_task_s"] for r in results),
            "reference_task_s": sum(r.seconds["reference_task_s"] for r in results),
            "controller_time_s": sum(r.seconds["controller_time_s"] for r in results)}


def run_suite(benchmarks=None, out=None, workers=None, dask=None, cache=None, progress=True, *, figures: bool = True,
              orbits=None, steps=None, m=None, n_candidates: int = 512, regret: bool = True, strategies=None,
              peer_budget=None, robustness: bool = False, perturb: float = 0.1,
              robustness_plants: int = 16) -> SuiteResult:
    """Run benchmarks (default: every registered one) with their default strategies, in one task graph.

    ``benchmarks``: names, ``file.py:function`` targets or :class:`Benchmark` objects;
    ``orbits``, ``steps``, ``m`` override every benchmark's sizes (for quick runs);
    ``strategies``: a list of keys run on every benchmark that offers them (default: each
    benchmark's default set); ``robustness``, ``perturb``, ``robustness_plants``: the robustness
    columns of :func:`~comparisons.engine.api.compare`, on every benchmark with a ``plant_factory``.
    """
    t_start = time.perf_counter()
    _check_run(workers, dask, out, cache, figures, progress, regret, robustness)
    workers = scheduler.default_workers() if workers is None else workers
    jobs, skipped = plan_jobs(benchmarks, None, strategies=strategies, robustness=robustness, orbits=orbits,
                              steps=steps, m=m, n_candidates=n_candidates, workers=workers, dask=dask, cache=cache,
                              regret=regret, peer_budget=peer_budget, perturb=perturb,
                              robustness_plants=robustness_plants)
    names = [j.bench.name for j in jobs]
    lines: list = []
    log = make_logger(lines, t_start, progress, prefix="suite")
    log(f"suite: {len(jobs)} benchmarks {names}, workers={'dask' if dask else workers}")
    t0 = time.perf_counter()
    scheduler.execute(jobs, log, workers=workers, dask=dask)
    results = _finish_all(jobs, skipped, lines, log, t_start, t0,
                          lambda job: None if out is None else Path(out) / job.bench.name, figures)
    seconds = _seconds(results, t0, t_start)
    log(f"suite done in {seconds['total']:.1f} s wall: learning tasks {seconds['learning_task_s']:.1f} s, "
        f"controller calls {seconds['controller_time_s']:.1f} s, reference optima {seconds['reference_task_s']:.1f} s")
    suite = SuiteResult(tuple(results), seconds, tuple(lines))
    if out is not None:
        suite.save(out, figures)
    return suite


@dataclass(frozen=True, eq=False)
class SuiteSweepResult(Result):
    """The suite over seeds (:func:`sweep_suite`): every benchmark's tables, one per seed, their aggregate
    over the seeds, and the throughput of the one task graph that ran them.

    Attributes
    ----------
    seeds : tuple of int
    results : dict
        ``benchmark name -> {seed: ComparisonResult}``.
    aggregates : dict
        ``benchmark name -> aggregate_sweep(...)`` (cost ratios to LQR over the seeds).
    rows : int
        Rows simulated (the graph's row tasks; skipped rows are not run and not counted).
    tasks : int
        All tasks of the graph (learning, reference optima and rows).
    seconds : dict
        ``graph`` (the task graph's wall time), ``total``, and the summed task seconds.
    """

    seeds: tuple
    results: dict
    aggregates: dict
    rows: int
    tasks: int
    seconds: dict
    where: str
    log: tuple = ()

    # to_dict(): suite_sweep.json -- the run's sizes and throughput, then each benchmark's aggregate
    _dict_fields = ("seeds", "rows", "tasks", "where", "rows_per_second", "seconds",
                    ("benchmarks", "benchmark_strategies"))

    @property
    def benchmark_strategies(self) -> dict:
        """``benchmark name -> {"strategies": aggregate}`` (the aggregate of :func:`sweep_suite`)."""
        return {n: {"strategies": agg} for n, agg in self.aggregates.items()}

    @property
    def rows_per_second(self) -> float:
        """Rows simulated per second of the task graph's wall time."""
        return self.rows / self.seconds["graph"]

    def throughput(self) -> str:
        return (f"{len(self.results)} benchmarks x {len(self.seeds)} seeds: {self.rows} rows ({self.tasks} tasks) "
                f"in {self.seconds['graph']:.1f} s wall on {self.where}: {self.rows_per_second:.3g} rows/s")

    def to_markdown(self) -> str:
        parts = [f"# Benchmark suite over seeds {self.seeds[0]}..{self.seeds[-1]}\n",
                 f"Throughput: {self.throughput()}.\n"]
        for name, agg in self.aggregates.items():
            parts.append(f"\n## {name}\n\n" + sweep_markdown(agg))
        return "\n".join(parts)

    def save(self, out, figures: bool = True) -> Path:
        """``suite_sweep.md``, ``suite_sweep.json``; each benchmark's ``sweep.md``/``sweep.json`` and its
        per-seed tables in ``<out>/<name>/seed-<s>/`` (written by the run)."""
        out = prepare_out(out)
        write_text(out / "suite_sweep.md", self.to_markdown())
        write_json(out / "suite_sweep.json", self.to_dict())
        for name, agg in self.aggregates.items():
            write_json(prepare_out(out / name) / "sweep.json", {"seeds": list(self.seeds), "strategies": agg})
            write_text(out / name / "sweep.md", sweep_markdown(agg))
        write_json(out / "suite_log.json", {"seconds": self.seconds, "environment": environment(),
                                            "log": list(self.log)})
        return out


def sweep_suite(seeds, benchmarks=None, out=None, workers=None, dask=None, cache=None, progress=True, *,
                figures: bool = False, orbits=None, steps=None, m=None, n_candidates: int = 512,
                regret: bool = True, strategies=None, peer_budget=None) -> SuiteSweepResult:
    """Every benchmark over ``seeds`` as one task graph (on a local pool or a dask cluster), each
    benchmark's rows aggregated over the seeds (:func:`~comparisons.engine.outputs.aggregate_sweep`),
    and the rows per second of the graph. The other arguments are :func:`run_suite`'s.
    """
    t_start = time.perf_counter()
    seeds = list(seeds)
    if not seeds:
        raise ValueError("seeds: expected at least one seed; got an empty range")
    for sd in seeds:
        check_positive(sd, "seeds", strict=False, integer=True)
    _check_run(workers, dask, out, cache, figures, progress, regret, False)
    workers = scheduler.default_workers() if workers is None else workers
    jobs, skipped = plan_jobs(benchmarks, seeds, strategies=strategies, orbits=orbits, steps=steps, m=m,
                              n_candidates=n_candidates, workers=workers, dask=dask, cache=cache, regret=regret,
                              peer_budget=peer_budget)
    lines: list = []
    log = make_logger(lines, t_start, progress, prefix="suite")
    where = f"dask {dask}" if dask else f"{workers} local worker{'s' if workers > 1 else ''}"
    log(f"suite over seeds {seeds}: {len(jobs)} jobs, {where}")
    graph = scheduler.task_graph(jobs)
    t0 = time.perf_counter()
    scheduler.execute(jobs, log, workers=workers, dask=dask)
    t_graph = time.perf_counter() - t0
    results = _finish_all(jobs, skipped, lines, log, t_start, t0,
                          lambda job: None if out is None else Path(out) / job.bench.name / f"seed-{job.settings.seed}",
                          figures)
    by_name: dict = {}
    for job, res in zip(jobs, results):
        by_name.setdefault(job.bench.name, {})[job.settings.seed] = res
    aggregates = {n: aggregate_sweep({sd: {r.key: r for r in res.rows} for sd, res in per.items()})
                  for n, per in by_name.items()}
    seconds = {**_seconds(results, t0, t_start), "graph": t_graph}
    rows = sum(1 for n in graph if n[1] == "run")
    sweep = SuiteSweepResult(tuple(seeds), by_name, aggregates, rows, len(graph), seconds, where, tuple(lines))
    log(sweep.throughput())
    if out is not None:
        sweep.save(out, figures)
    return sweep
