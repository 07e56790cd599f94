"""The seed sweep of one benchmark: :func:`compare` once per seed, aggregated (``kncontrol compare --sweep``).

It sits above :mod:`~comparisons.engine.api` (it calls :func:`compare`) and
:mod:`~comparisons.engine.outputs` (the aggregate and the files); neither imports it.
"""
from __future__ import annotations

from kncontrol._progress import progress_bar
from comparisons.engine.api import compare
from comparisons.engine.outputs import aggregate_sweep, prepare_out, sweep_markdown, write_json, write_text

__all__ = ["sweep"]


def sweep(seeds, out, benchmark="cstr", **kwargs) -> dict:
    """Run the comparison for each seed and aggregate the cost ratios to LQR (:func:`aggregate_sweep`);
    writes ``sweep.json`` and ``sweep.md`` and one folder per seed. ``kwargs`` go to :func:`compare`."""
    out = prepare_out(out)
    per_seed = {}
    for s in progress_bar(seeds, desc="seeds"):
        r = compare(benchmark, out=out / f"seed-{s}", seed=s, **kwargs)
        per_seed[s] = {row.key: row for row in r.rows}
    agg = aggregate_sweep(per_seed)
    write_json(out / "sweep.json", {"seeds": list(seeds), "strategies": agg})
    text = sweep_markdown(agg)
    write_text(out / "sweep.md", text)
    print(text)
    return {"seeds": list(seeds), "strategies": agg}
