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
"""
from __future__ import annotations

import csv
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kncontrol._io import atomic_write
from kncontrol._validation import check_bool, check_positive, check_writable_folder
from comparisons.engine import scheduler
from comparisons.engine.api import finish, make_logger, prepare_job
from comparisons.engine.outputs import environment, prepare_out, pyplot, write_json, write_text
from comparisons.engine.rows import fmt, fmt_pct, fmt_time

__all__ = ["run_suite", "SuiteResult", "SUITE_FIELDS"]

CAP = 3.0          # the heat map's colour scale ends at 3 times the best row
SUITE_FIELDS = ("strategy", "cost", "cost_vs_best", "regret", "time_per_step_s", "status", "reason")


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


def _suite_row(r) -> dict:
    """``status`` ok, warn, skipped or failed; ``reason``: why it was skipped, failed or warned."""
    reason = r.reason if r.skipped else (r.error if r.error is not None else ("; ".join(r.warnings) or None))
    return {"strategy": r.key, "cost": r.cost, "cost_vs_best": r.cost_vs_best, "regret": r.regret,
            "time_per_step_s": r.time_per_step_s, "status": r.status, "reason": reason}


@dataclass(frozen=True, eq=False)
class SuiteResult:
    """The suite: one :class:`~comparisons.engine.api.ComparisonResult` per benchmark."""

    results: tuple
    seconds: dict
    log: tuple = ()

    def to_dict(self) -> dict:
        """``{"benchmarks": [{"name": ..., "rows": [{strategy, cost, cost_vs_best, regret,
        time_per_step_s, status, reason}, ...]}, ...]}`` (``suite.json``)."""
        return {"benchmarks": [{"name": res.benchmark.name, "rows": [_suite_row(r) for r in res.rows]}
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
               "\nEach benchmark's own table: " + ", ".join(f"[{n}]({n}/table.md)" for n in names) + ".\n"]
        warned = [f"- {res.benchmark.name} / `{r.key}`: " + "; ".join(r.warnings)
                  for res in self.results for r in res.rows if r.status == "warn"]
        if warned:
            out.append("\nRows with status `warn` (TrustWarning):\n\n" + "\n".join(warned) + "\n")
        return "\n".join(out)

    def save(self, out, figures: bool = True) -> Path:
        """``suite.md``, ``suite.csv``, ``suite.json``, ``suite_log.json`` and (``figures``) ``suite.png``."""
        out = prepare_out(out)
        write_text(out / "suite.md", self.to_markdown())

        def table_csv(fh):
            w = csv.writer(fh)
            w.writerow(("benchmark",) + SUITE_FIELDS)
            for b in self.to_dict()["benchmarks"]:
                for r in b["rows"]:
                    w.writerow([b["name"]] + ["" if r[k] is None else r[k] for k in SUITE_FIELDS])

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


def run_suite(benchmarks=None, out=None, workers=None, dask=None, cache=None, progress=True, *, figures: bool = True,
              orbits=None, steps=None, m=None, n_candidates: int = 512, regret: bool = True, strategies=None,
              peer_budget=None) -> SuiteResult:
    """Run benchmarks (default: every registered one) with their default strategies, in one task graph.

    ``benchmarks``: names, ``file.py:function`` targets or :class:`Benchmark` objects;
    ``orbits``, ``steps``, ``m`` override every benchmark's sizes (for quick runs);
    ``strategies``: a list of keys run on every benchmark that offers them (default: each
    benchmark's default set).
    """
    from comparisons.engine.api import resolve
    from comparisons.engine.strategies import strategy_set

    from comparisons.engine.registry import BENCHMARKS

    t_start = time.perf_counter()
    if workers is not None:
        check_positive(workers, "workers", integer=True)
    for nm, v in (("figures", figures), ("progress", progress), ("regret", regret)):
        check_bool(v, nm)
    if dask is not None and (not isinstance(dask, str) or not dask.strip()):
        raise ValueError(f"dask: expected a scheduler address (e.g. 'tcp://host:8786') or None; got {dask!r}")
    if out is not None:
        check_writable_folder(out, "out")
    if cache is not None:
        from comparisons.engine.cache import ArtefactCache

        ArtefactCache(cache)
    targets = list(BENCHMARKS) if benchmarks is None else list(benchmarks)
    if not targets:
        raise ValueError("benchmarks: expected at least one benchmark; got an empty list")
    workers = scheduler.default_workers() if workers is None else workers
    jobs, skipped = [], {}
    for i, b in enumerate(targets):
        b = resolve(b)
        keys = "default"
        if strategies is not None:
            offered = {s.key for s in strategy_set(b)}
            keys = [k for k in strategies if k in offered]
            if not keys:
                raise ValueError(f"strategies: none of {list(strategies)} is offered by benchmark {b.name!r}")
        job, sk = prepare_job(b, keys, job_id=i, orbits=orbits, steps=steps, m=m, n_candidates=n_candidates,
                              workers=workers, dask=dask, cache=cache, regret=regret, peer_budget=peer_budget)
        jobs.append(job)
        skipped[i] = sk
    names = [j.bench.name for j in jobs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"benchmarks: names must be unique (they name the output folders); {dup} appear twice")
    lines: list = []
    log = make_logger(lines, t_start, progress, prefix="suite")
    log(f"suite: {len(jobs)} benchmarks {names}, workers={'dask' if dask else workers}")
    t0 = time.perf_counter()
    scheduler.execute(jobs, log, workers=workers, dask=dask)
    results = []
    for job in jobs:
        name = job.bench.name
        sub = None if out is None else Path(out) / name
        # the benchmark's own run.log: the suite's first line and the lines about this benchmark
        own = list(lines) if len(jobs) == 1 else \
            lines[:1] + [ln for ln in lines[1:] if f" {name}/" in ln or f"] {name}: " in ln]

        def job_log(msg, name=name, own=own):
            log(f"{name}: {msg}")
            own.append(lines[-1])

        results.append(finish(job, skipped[job.id], own, t_start, t0, sub, figures, job_log))
    seconds = {"wall": time.perf_counter() - t0, "total": time.perf_counter() - t_start,
               "learning_task_s": sum(r.seconds["learning_task_s"] for r in results),
               "reference_task_s": sum(r.seconds["reference_task_s"] for r in results),
               "controller_time_s": sum(r.seconds["controller_time_s"] for r in results)}
    log(f"suite done in {seconds['total']:.1f} s wall: learning tasks {seconds['learning_task_s']:.1f} s, "
        f"controller calls {seconds['controller_time_s']:.1f} s, reference optima {seconds['reference_task_s']:.1f} s")
    suite = SuiteResult(tuple(results), seconds, tuple(lines))
    if out is not None:
        suite.save(out, figures)
    return suite
