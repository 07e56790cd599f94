"""Can a rank-r model screen synthesis candidates for the exact reduced recursion? (performance page, "Rank-r screening")

For each plant of the synthesis suite named, this fits the default :class:`~kncontrol.KoopmanNemytskii`
and ``KoopmanNemytskii(rank=r)`` on the same Sobol snapshots. It then evaluates the same Sobol
candidates from the same synthesis states with the lifted formulation: the exact reduced recursion for
the first, the rank-r recursion for the second.

It prints, per rank:
- the evaluation time and its ratio to the exact one;
- the Spearman rank correlation of the two mean costs;
- whether the exact argmin is among the rank-r model's ``--top`` best;
- the relative excess of the best exact cost among those over the exact minimum.

This backs the note on screening in ``docs/performance.md``: a fixed rank is not safe on every plant.

Usage: ``python comparisons/investigations/rank_screening.py [--plants friction_drive,maglev,quadruple_tank]
[--ranks 50,100,200,400] [--candidates 512] [--top 32] [--json]``
"""
from __future__ import annotations

import argparse
import json
import time
import warnings

import numpy as np
from scipy.stats import spearmanr

from comparisons.studies.synthesis_suite import problems
from kncontrol import KoopmanNemytskii, sample_snapshots
from kncontrol.data.snapshots import sample_box


def _mean_costs(model, pb, V, X0):
    t = time.perf_counter()
    J = model.evaluate(pb.cost, V, X0, family=pb.family, formulation="lifted").mean(axis=1)
    return J, time.perf_counter() - t


def screen(name: str, ranks, n_candidates: int, top: int, seed: int = 0) -> dict:
    """The exact and rank-r mean costs of ``n_candidates`` Sobol policies on suite plant ``name``, compared."""
    pb = problems()[name]
    X0 = sample_box(pb.x0_box, 50, "uniform", 1)            # the suite's synthesis states
    data = sample_snapshots(pb.plant, pb.family, pb.m, seed=seed)
    V = sample_box(pb.family.bounds, n_candidates, "sobol", seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")                      # the trust warnings are not what is measured
        J, t_exact = _mean_costs(KoopmanNemytskii().fit(data, family=pb.family), pb, V, X0)
        rows = []
        for r in ranks:
            Jr, t_r = _mean_costs(KoopmanNemytskii(rank=int(r)).fit(data, family=pb.family), pb, V, X0)
            best = np.argsort(Jr)[:top]
            rows.append({"rank": int(r), "seconds": t_r, "speedup": t_exact / t_r,
                         "spearman": float(spearmanr(J, Jr)[0]), "argmin_in_top": bool(np.argmin(J) in best),
                         "top_excess": float(J[best].min() / J.min() - 1.0)})
    return {"plant": name, "m": int(pb.m), "horizon": int(pb.cost.horizon), "candidates": int(n_candidates),
            "top": int(top), "exact_seconds": t_exact, "ranks": rows}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plants", default="friction_drive,maglev,quadruple_tank")
    ap.add_argument("--ranks", default="50,100,200,400")
    ap.add_argument("--candidates", type=int, default=512)
    ap.add_argument("--top", type=int, default=32)
    ap.add_argument("--json", action="store_true", help="print the results as JSON")
    args = ap.parse_args(argv)
    ranks = [int(r) for r in args.ranks.split(",")]
    out = []
    for name in args.plants.split(","):
        res = screen(name, ranks, args.candidates, args.top)
        out.append(res)
        if not args.json:
            print(f"{name} (m = {res['m']}, horizon {res['horizon']}): exact {res['exact_seconds']:.1f} s", flush=True)
            for r in res["ranks"]:
                print(f"  rank {r['rank']:4d}: {r['seconds']:6.2f} s ({r['speedup']:.0f}x), spearman "
                      f"{r['spearman']:.3f}, exact argmin in top {args.top}: {r['argmin_in_top']}, "
                      f"best of the top over the minimum: {r['top_excess']:.2e}", flush=True)
    if args.json:
        print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
