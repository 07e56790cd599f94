"""One typed row per strategy, and the table in Markdown, CSV and JSON from one column list.

:class:`ComparisonRow` keeps the fields of ``results.json`` as the CSTR job wrote
them (``key``, ``name``, ``cost``, ``cost_vs_lqr``, ``time_per_step_s``,
``max_time_per_step_s``, ``failures``, ``params``, ``paper``, ``error``) and adds
``cost_vs_best``, ``regret``, ``data``, ``skipped``, ``reason``, ``status`` and ``warnings``.
:data:`COLUMNS` says, for each column, its header in Markdown and CSV and how it
is formatted; :func:`to_markdown`, :func:`write_csv` and :func:`row_json` read it.
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from kncontrol._results import Result

__all__ = ["ComparisonRow", "Column", "COLUMNS", "ROBUSTNESS_COLUMNS", "robustness_notes", "to_markdown", "write_csv", "row_json", "warning_notes", "fmt_time",
           "fmt"]


@dataclass(frozen=True)
class ComparisonRow(Result):
    """One strategy's result.

    ``cost`` is the geometric mean over the orbits of the orbit cost; ``cost_vs_lqr``
    its ratio to the LQR row (the continuous-time one, else the discrete one);
    ``cost_vs_best`` to the cheapest row; ``regret`` is ``mean orbit cost / best_cost - 1``
    against :func:`kncontrol.best_in_family` of ``family`` on the same initial states and
    cost (``None`` without a family). A failed row has ``error`` and no cost; a skipped
    row has ``skipped=True`` and the ``reason``.
    """

    key: str
    name: str
    cost: float | None = None
    cost_vs_lqr: float | None = None
    cost_vs_best: float | None = None
    regret: float | None = None
    time_per_step_s: float | None = None
    max_time_per_step_s: float | None = None
    failures: int | None = None
    params: list | None = None
    data: str | None = None
    paper: dict | None = None
    error: str | None = None
    skipped: bool = False
    reason: str | None = None
    family: str | None = None
    note: str | None = None
    orbit_costs: list | None = None
    failure_messages: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    robustness: dict | None = None

    # the robustness columns (``compare(..., robustness=True)``; None without it)
    @property
    def cost_p90_perturbed(self) -> float | None:
        """The 90% quantile of the row's cost over the perturbed plants."""
        return (self.robustness or {}).get("cost_p90")

    @property
    def unstable_share(self) -> float | None:
        """The share of perturbed plants on which an orbit diverged or ended outside the state box."""
        return (self.robustness or {}).get("unstable_share")

    @property
    def disk_margin(self) -> dict | None:
        """The balanced disk margin of the nominal loop (``alpha``, ``gain_min``, ``gain_max``,
        ``phase_margin_deg``), or None (see ``robustness["margin_note"]``)."""
        return (self.robustness or {}).get("disk_margin")

    @property
    def status(self) -> str:
        """``"ok"``, ``"warn"`` (it ran, with a TrustWarning: see :attr:`warnings`), ``"skipped"`` or
        ``"failed"``."""
        if self.skipped:
            return "skipped"
        if self.error is not None:
            return "failed"
        return "warn" if self.warnings else "ok"

    def __getitem__(self, name):
        """``row["cost"]``: the field (as the CSTR job's row dicts read)."""
        if name not in self.__dataclass_fields__:
            raise KeyError(f"ComparisonRow has no field {name!r}")
        return getattr(self, name)

    def get(self, name, default=None):
        return getattr(self, name, default) if name in self.__dataclass_fields__ else default

    def summary(self) -> str:
        if self.skipped:
            return f"{self.key}: skipped ({self.reason})"
        if self.error is not None:
            return f"{self.key}: FAILED ({self.error})"
        reg = "" if self.regret is None else f", regret {100 * self.regret:.3g}%"
        warn = f"; warn: {'; '.join(self.warnings)}" if self.warnings else ""
        return f"{self.key}: cost {fmt(self.cost)}{reg}, {fmt_time(self.time_per_step_s)}/step{warn}"


# ------------------------------------------------------------------ formatting
def fmt_time(t) -> str:
    if t is None or not np.isfinite(t):
        return "—"
    if t >= 1:
        return f"{t:.3g} s"
    if t >= 1e-3:
        return f"{t * 1e3:.3g} ms"
    return f"{t * 1e6:.3g} µs"


def fmt(x, spec=".4f") -> str:
    return "—" if x is None or (isinstance(x, float) and not np.isfinite(x)) else format(x, spec)


def fmt_pct(x) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "—"
    return f"{100 * x:.3g}%"


def _short(text: str, n: int = 60) -> str:
    return text if len(text) <= n else text[: n - 1] + "…"


def warn_text(warnings, n: int = 60) -> str:
    """The first warning, shortened, and how many more (a table cell's reason)."""
    more = f" (+{len(warnings) - 1} more)" if len(warnings) > 1 else ""
    return _short(warnings[0], n) + more


def _md_cost(r: ComparisonRow) -> str:
    if r.skipped:
        return f"skipped: {(r.reason or '')[:60]}"
    if r.error is not None:
        return f"FAILED: {r.error[:60]}"
    if r.warnings:                    # the cost is measured on the true plant; the law is not vouched for
        return f"{fmt(r.cost)} (warn: {warn_text(r.warnings)})"
    return fmt(r.cost)


def warning_notes(rows) -> str:
    """The rows with a TrustWarning and every reason, under the table (empty if none)."""
    lines = [f"- `{r.key}` warn: " + "; ".join(r.warnings) for r in rows if r.status == "warn"]
    if not lines:
        return ""
    return ("\nRows with a TrustWarning (status `warn`: the learned model cannot vouch for the law; its cost "
            "is measured on the true plant):\n\n" + "\n".join(lines) + "\n")


def md_margin(r) -> str:
    """A row's disk margin in the table: ``[gain_min, gain_max], phase°``; ``n/a`` (with a note) or ``—``."""
    rb = r.robustness or {}
    dm = rb.get("disk_margin")
    if dm is None:
        return "—" if not rb else ("n/a" if rb.get("margin_note") else "—")
    hi = "inf" if dm.get("gain_max") is None else f"{dm['gain_max']:.3g}"
    return f"[{dm['gain_min']:.3g}, {hi}], {dm['phase_margin_deg']:.3g}°"


def csv_margin(dm) -> str:
    """A disk margin dict as ``gain_min gain_max phase_deg`` (``inf`` for no upper gain limit)."""
    if not dm:
        return ""
    hi = "inf" if dm.get("gain_max") is None else f"{dm['gain_max']:.6g}"
    return f"{dm['gain_min']:.6g} {hi} {dm['phase_margin_deg']:.6g}"


def robustness_notes(rows, settings) -> str:
    """What the robustness columns mean, and the rows without a disk margin (with the reason)."""
    txt = (f"\nRobustness: each row's controller, unchanged, on {settings.robustness_plants} plants of the "
           f"benchmark's plant_factory with every nominal parameter scaled by its own factor uniform in "
           f"[{1 - settings.perturb:g}, {1 + settings.perturb:g}] (seed {settings.seed}), from the same initial "
           "states (kncontrol.robustness). cost p90 (perturbed): the 90% quantile over those plants of the "
           "geometric-mean orbit cost; unstable: the share of plants on which an orbit diverged or ended "
           "outside the state box; disk margin: the balanced (skew 0) disk margin of the nominal loop linearised at the "
           "origin and broken at the plant input (python-control disk_margins): the gain interval and the "
           "phase margin it guarantees.\n")
    lines = []
    for r in rows:
        rb = r.robustness or {}
        if rb.get("margin_note"):
            lines.append(f"- `{r.key}`: no disk margin: {rb['margin_note']}")
        if rb.get("failed_solve_share"):
            lines.append(f"- `{r.key}`: a failed solve on {rb['failed_solve_share']:.0%} of the perturbed plants")
        if rb.get("error") or (rb.get("note") and not rb.get("n")):
            lines.append(f"- `{r.key}`: robustness not run: {rb.get('error') or rb.get('note')}")
    return txt + ("\n" + "\n".join(lines) + "\n" if lines else "")


def _md_params(p) -> str:
    return "—" if p is None else "(" + ", ".join(f"{v:.4f}" for v in p) + ")"


def _csv_params(p) -> str:
    return "" if p is None else " ".join(f"{v:.6g}" for v in p)


def _paper(name):
    return lambda r: (r.paper or {}).get(name)


@dataclass(frozen=True)
class Column:
    """A table column: its field (or ``get(row)``), its Markdown and CSV headers and formats.

    ``md=None``: not in the Markdown table; ``csv=None``: not in the CSV; ``paper``: only for
    benchmarks with reference numbers.
    """

    field: str
    md: str | None
    csv: str | None
    md_fmt: Callable = str
    csv_fmt: Callable = lambda v: v
    get: Callable | None = None
    paper: bool = False
    robust: bool = False

    def value(self, r: ComparisonRow):
        return self.get(r) if self.get is not None else getattr(r, self.field)


def _none_dash(f):
    return lambda v: "—" if v is None else f(v)


COLUMNS = (
    Column("name", "Strategy", "name"),
    Column("key", "key", "key", md_fmt=lambda v: f"`{v}`"),
    Column("cost", "cost", "cost", get=lambda r: r),
    Column("cost_vs_lqr", "cost / LQR", "cost_vs_lqr", md_fmt=lambda v: fmt(v, ".3f")),
    Column("regret", "regret", "regret", md_fmt=fmt_pct),
    Column("cost_vs_best", None, "cost_vs_best"),
    Column("time_per_step_s", "time/step (mean)", "time_per_step_s", md_fmt=fmt_time),
    Column("max_time_per_step_s", "time/step (max)", "max_time_per_step_s", md_fmt=fmt_time),
    Column("failures", "failures", "failures", md_fmt=_none_dash(str)),
    Column("params", "parameters", "params", md_fmt=_md_params, csv_fmt=_csv_params),
    Column("data", "data", "data", md_fmt=_none_dash(str), csv_fmt=lambda v: v or ""),
    Column("paper_cost", "paper cost", "paper_cost", md_fmt=lambda v: fmt(v, ".3f"), get=_paper("cost"),
           paper=True),
    Column("paper_time_per_step_s", "paper time", "paper_time_per_step_s", md_fmt=fmt_time,
           get=_paper("time_per_step_s"), paper=True),
    Column("paper_cost_vs_paper_lqr", "paper cost / paper LQR", "paper_cost_vs_paper_lqr",
           md_fmt=lambda v: fmt(v, ".2f"), get=_paper("cost_vs_paper_lqr"), paper=True),
    Column("error", None, "error", csv_fmt=lambda v: v or ""),
    Column("status", None, "status", get=lambda r: r.status),
    Column("reason", None, "reason", csv_fmt=lambda v: v or ""),
    Column("warnings", None, "warnings", csv_fmt=lambda v: "; ".join(v or ())),
)
# the robustness columns (``compare(..., robustness=True)``), placed after the "data" column
ROBUSTNESS_COLUMNS = (
    Column("cost_p90_perturbed", "cost p90 (perturbed)", "cost_p90_perturbed", md_fmt=fmt,
           get=lambda r: r.cost_p90_perturbed, robust=True),
    Column("unstable_share", "unstable", "unstable_share", md_fmt=fmt_pct, get=lambda r: r.unstable_share,
           robust=True),
    Column("disk_margin", "disk margin (gain, phase)", "disk_margin", md_fmt=lambda v: v,
           csv_fmt=csv_margin, get=lambda r: r, robust=True),
)
# the per-row fields of results.json, in order (the CSTR job's, then the new ones)
JSON_FIELDS = ("key", "name", "cost", "cost_vs_lqr", "time_per_step_s", "max_time_per_step_s", "failures", "params",
               "paper", "error", "cost_vs_best", "regret", "family", "data", "skipped", "reason", "note", "status",
               "warnings")


# with ``robustness``: the robustness fields of results.json, after JSON_FIELDS
ROBUSTNESS_JSON_FIELDS = ("cost_p90_perturbed", "unstable_share", "disk_margin", "robustness")


def _columns(paper: bool, robustness: bool = False):
    cols = []
    for c in COLUMNS:
        if paper or not c.paper:
            cols.append(c)
        if robustness and c.field == "data":
            cols.extend(ROBUSTNESS_COLUMNS)
    return cols


def to_markdown(rows, paper: bool = False, robustness: bool = False) -> str:
    """The rows as a Markdown table (with the paper's columns when ``paper``, the robustness columns when
    ``robustness``)."""
    cols = [c for c in _columns(paper, robustness) if c.md is not None]
    head = "| " + " | ".join(c.md for c in cols) + " |\n|" + "---|" * len(cols) + "\n"
    body = []
    for r in rows:
        cells = [_md_cost(r) if c.field == "cost" else md_margin(r) if c.field == "disk_margin"
                 else c.md_fmt(c.value(r)) for c in cols]
        body.append("| " + " | ".join(cells) + " |")
    return head + "\n".join(body) + "\n"


def write_csv(fh, rows, paper: bool = False, robustness: bool = False) -> None:
    cols = sorted((c for c in _columns(paper, robustness) if c.csv is not None), key=lambda c: c.field != "key")
    w = csv.writer(fh)
    w.writerow([c.csv for c in cols])
    for r in rows:
        w.writerow([c.csv_fmt(r.cost if c.field == "cost" else r.disk_margin if c.field == "disk_margin"
                              else c.value(r)) for c in cols])


def row_json(r: ComparisonRow, robustness: bool = False) -> dict:
    """The row's entry of ``results.json`` (with its ``status`` and ``warnings``; with ``robustness``, the
    robustness columns and the whole :meth:`kncontrol.RobustnessResult.to_dict` as ``robustness``)."""
    out = {k: list(r.warnings) if k == "warnings" else getattr(r, k) for k in JSON_FIELDS}
    if robustness:
        out.update({k: getattr(r, k) for k in ROBUSTNESS_JSON_FIELDS})
    return out
