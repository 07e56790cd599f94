"""Which rows of the CSTR table are bit-reproducible across BLAS kernels, and how far the others move.

Runs ``kncontrol compare cstr`` (default settings, seed 0) once per OpenBLAS core type, each
in its own process with ``OPENBLAS_CORETYPE`` set (``machine`` = the machine's own kernel),
and prints, per row, the cost under each, whether the orbit costs are identical to the last
bit, and the relative spread of the cost.

Usage: ``python comparisons/investigations/blas_spread.py [--core-types machine,Prescott,Haswell] [--json]``
or, on runs already made, ``--from DIR1,DIR2,...`` (each holding a ``results.json``).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path


def run(core_type: str, out: Path) -> Path:
    env = dict(os.environ)
    if core_type != "machine":
        env["OPENBLAS_CORETYPE"] = core_type
    subprocess.run([sys.executable, "-m", "kncontrol.cli", "compare", "cstr", "--out", str(out)], env=env,
                   check=True, capture_output=True, text=True)
    return out


def spread(results: dict) -> list:
    """``results``: label -> parsed results.json. One dict per row."""
    labels = list(results)
    rows = []
    for s in results[labels[0]]["strategies"]:
        key = s["key"]
        per = {lab: next(r for r in results[lab]["strategies"] if r["key"] == key) for lab in labels}
        costs = {lab: per[lab]["cost"] for lab in labels}
        orbit = [tuple(per[lab].get("orbit_costs") or ()) for lab in labels]
        vals = [c for c in costs.values() if c is not None]
        rel = (max(vals) - min(vals)) / min(vals) if vals and min(vals) > 0 else None
        rows.append({"key": key, "costs": costs, "cost_vs_lqr": {lab: per[lab]["cost_vs_lqr"] for lab in labels},
                     "bit_identical": all(o == orbit[0] for o in orbit) and len(set(costs.values())) == 1,
                     "relative_spread": rel})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--core-types", default="machine,Prescott,Haswell")
    ap.add_argument("--from", dest="dirs", help="comma-separated result folders instead of new runs")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.dirs:
        dirs = {Path(d).name: Path(d) for d in args.dirs.split(",")}
    else:
        tmp = Path(tempfile.mkdtemp(prefix="blas-spread-"))
        dirs = {ct: run(ct, tmp / ct) for ct in args.core_types.split(",")}
    results = {lab: json.loads((d / "results.json").read_text()) for lab, d in dirs.items()}
    rows = spread(results)
    if args.json:
        print(json.dumps({"core_types": list(dirs), "rows": rows}, indent=1))
        return 0
    labs = list(dirs)
    print("| row | " + " | ".join(f"cost/LQR ({lab})" for lab in labs) + " | bit-identical | relative spread |")
    print("|---|" + "---|" * (len(labs) + 2))
    for r in rows:
        cells = " | ".join("—" if r["cost_vs_lqr"][lab] is None else f"{r['cost_vs_lqr'][lab]:.4f}" for lab in labs)
        sp = "—" if r["relative_spread"] is None else f"{r['relative_spread']:.2e}"
        print(f"| `{r['key']}` | {cells} | {'yes' if r['bit_identical'] else 'no'} | {sp} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
