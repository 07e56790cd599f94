"""The files of a comparison run (table, CSV, JSON, logs, orbit figure), the seed sweep's aggregate, and
the plumbing every command shares (output folder, run-log environment, the Agg backend).

Every file is written to a temporary file and renamed (:func:`kncontrol._io.atomic_write`):
an interrupted or failed write (a full disk, Ctrl-C) leaves the previous file or none,
never half of one.
"""
from __future__ import annotations

import json
import math
import textwrap
from pathlib import Path

import numpy as np

from kncontrol._io import atomic_write, jsonable
from comparisons.engine.rows import fmt, write_csv

__all__ = ["jsonable", "write_outputs", "orbit_figure", "write_text", "write_json", "parse_sweep", "aggregate_sweep",
           "sweep_markdown", "prepare_out", "environment", "pyplot"]


def prepare_out(out) -> Path:
    """The output folder ``out``, created with its parents if missing."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    return out


def environment() -> dict:
    """Versions and machine, for run logs."""
    import os
    import platform
    import sys
    import time

    import casadi
    import scipy

    from kncontrol import __version__

    info = {"kncontrol": __version__, "python": sys.version.split()[0], "numpy": np.__version__,
            "scipy": scipy.__version__, "casadi": casadi.__version__, "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
            "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    from importlib.metadata import PackageNotFoundError, version

    for dist in ("control", "do-mpc", "osqp", "matplotlib", "tqdm"):
        try:  # metadata only: importing do-mpc would print warnings
            info[dist] = version(dist)
        except PackageNotFoundError:
            info[dist] = None
    return info


def pyplot():
    """``matplotlib.pyplot`` on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def write_text(path, text: str) -> Path:
    return atomic_write(path, lambda fh: fh.write(text))


def write_json(path, data) -> Path:
    """JSON (non-finite floats as null), serialised first (a bad value writes nothing), written atomically."""
    text = json.dumps(jsonable(data), indent=2) + "\n"
    return write_text(path, text)


def write_outputs(res, out, figures: bool, log_lines: list) -> Path:
    """Write ``table.md``, ``table.csv``, ``results.json``, ``run_log.json``, ``run.log`` and ``orbits.png``."""
    out = prepare_out(out)
    write_text(out / "table.md", res.to_markdown())
    robust = bool(getattr(res.settings, "robustness", False))
    atomic_write(out / "table.csv", lambda fh: write_csv(fh, res.rows, paper=res.benchmark.paper is not None,
                                                         robustness=robust))
    write_json(out / "results.json", res.to_dict())
    s = res.settings
    write_json(out / "run_log.json", {"benchmark": res.benchmark.name, "settings": s.__dict__,
                                      "environment": environment(), "seconds": res.seconds,
                                      "learning_seconds": res.timings, "learning_info": res.info,
                                      "learning_warnings": res.warnings, "log": log_lines})
    write_text(out / "run.log", "\n".join(log_lines) + "\n")
    if figures:
        orbit_figure(res, out / "orbits.png")
    return out


def orbit_figure(res, path):
    """Phase portraits of every row (two-state plants), else the state norm over time."""
    plt = pyplot()
    fig = orbit_axes(res, plt)
    try:
        atomic_write(path, lambda fh: fig.savefig(fh, format="png", dpi=110), binary=True)
    finally:
        plt.close(fig)


def orbit_axes(res, plt):
    """The figure of :func:`orbit_figure` (one panel per row, its name as the title, wrapped to fit)."""
    keys = [k for k in res.orbits if "states" in res.orbits[k]]
    n = len(keys)
    cols = 4
    nrows = max(1, math.ceil(n / cols))
    phase = res.benchmark.plant.n_states == 2
    fig, axs = plt.subplots(nrows, cols, figsize=(4 * cols, 3.6 * nrows), squeeze=False, sharex=True,
                            sharey=phase)
    names = {r.key: r.name for r in res.rows}
    box = res.benchmark.x0_box
    for a, k in zip(axs.ravel(), keys):
        X = res.orbits[k]["states"]
        for o in range(X.shape[0]):
            if phase:
                a.plot(X[o, :, 0], X[o, :, 1], lw=0.9)
                a.plot(X[o, 0, 0], X[o, 0, 1], "k.", ms=3)
            else:
                a.semilogy(np.linalg.norm(X[o], axis=1) + 1e-300, lw=0.9)
        if phase:
            a.plot(0, 0, "r+", ms=8)
            a.set_xlim(1.08 * box[0, 0], 1.08 * box[0, 1])
            a.set_ylim(1.08 * box[1, 0], 1.08 * box[1, 1])
        # a long row name wraps onto a second line instead of running past the panel
        a.set_title(textwrap.fill(names.get(k, k), 44), fontsize=9)
    for a in axs.ravel()[n:]:
        a.axis("off")
    for a in axs[-1]:
        a.set_xlabel("x1" if phase else "step")
    for a in axs[:, 0]:
        a.set_ylabel("x2" if phase else "|x_t|")
    fig.tight_layout()
    return fig


# -------------------------------------------------------------------- sweep
def parse_sweep(text: str) -> range:
    """``seeds=A:B`` as ``range(A, B)`` (not a list: a huge range is a long run, not a MemoryError).

    Examples
    --------
    >>> parse_sweep("seeds=3:6")
    range(3, 6)
    >>> parse_sweep("seeds=-1:2")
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


def aggregate_sweep(per_seed: dict) -> list:
    """Per strategy over seeds: mean and standard deviation of the cost ratio to LQR with the
    Student-t 95% interval of the mean, and the geometric mean ratio with its 95% interval
    (Student t on the log ratios: always positive, and not dominated by one diverging seed).

    ``per_seed`` maps ``seed -> {key: row}`` (rows as in ``results.json``). ``warn_seeds``: the seeds
    whose row had status ``warn`` (a TrustWarning; their ratios are averaged like the others).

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
                 "cost_vs_lqr_geomean_ci95": None, "cost_vs_lqr_per_seed": ratios.tolist(),
                 "warn_seeds": [s for s in seeds if k in per_seed[s] and _status(per_seed[s][k]) == "warn"]}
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


def _status(row):
    """A row's status (a ComparisonRow, or a results.json dict; an old dict without it: ``None``)."""
    return row.get("status") if isinstance(row, dict) else getattr(row, "status", None)


def sweep_markdown(agg: list) -> str:
    """The table of :func:`aggregate_sweep` as Markdown."""
    def ci(c):
        return "—" if c is None else f"[{c[0]:.3f}, {c[1]:.3f}]"

    lines = ["| key | n (dropped) | mean cost | mean cost / LQR | std | 95% CI of the mean "
             "| geometric mean cost / LQR | 95% CI (log scale) | max |",
             "|---|---|---|---|---|---|---|---|---|"]
    for a in agg:
        per = a.get("cost_vs_lqr_per_seed") or []
        lines.append(f"| `{a['key']}` | {a['n']} ({a.get('n_dropped', 0)}) | {fmt(a['cost_mean'])} | "
                     f"{fmt(a['cost_vs_lqr_mean'], '.3f')} | {fmt(a['cost_vs_lqr_std'], '.3f')} | "
                     f"{ci(a['cost_vs_lqr_ci95'])} | {fmt(a.get('cost_vs_lqr_geomean'), '.3f')} | "
                     f"{ci(a.get('cost_vs_lqr_geomean_ci95'))} | {fmt(max(per) if per else None, '.3f')} |")
    warned = [f"`{a['key']}` (seeds {', '.join(map(str, a['warn_seeds']))})" for a in agg if a.get("warn_seeds")]
    if warned:
        lines += ["", "Status `warn` (a TrustWarning: the learned model cannot vouch for the law) on: "
                  + "; ".join(warned) + "."]
    return "\n".join(lines) + "\n"
