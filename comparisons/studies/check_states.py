"""Study: which rows of ``x0`` should the budgeted refinement's checks run from?

A check runs one law on the plant from a few *check states* and its measured cost stands in for
the law's mean cost over all of ``x0``. What matters is that two laws are ranked as their mean
costs rank them, above all for laws close to each other (near the optimum). For each plant, three
sets of 24 Sobol laws (within 10% of the box width about the family's optimum, about the box
centre, and within 20% about their midpoint) are run on the plant from 50 initial states; every
choice of check states then ranks them, and the study prints the Spearman rank correlation of
that ranking with the mean over all 50 states, and the regret (to the set's best) of the law the
checks would pick:

- ``extremeN``: farthest-point sampling from the most extreme state (standardised coordinates);
- ``near_meanN``: the N states nearest the mean;
- ``medoidN``: :func:`kncontrol.synthesis.adaptive.check_states` (k-means medoids, weighted by the
  share of ``x0`` each stands for), what ``refine_synthesis(budget=...)`` uses;
- ``randomN``: N states drawn at random, the rank correlation averaged over 200 draws.

Usage: ``python comparisons/studies/check_states.py [--plants a,b] [--json]``
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

SETS = (("near_optimum", 0.1), ("near_centre", 0.1), ("midway", 0.2))


def _extreme(Z, n):
    rows = [int(np.argmax(np.sum(Z ** 2, axis=1)))]
    d = np.sum((Z - Z[rows[0]]) ** 2, axis=1)
    while len(rows) < n:
        i = int(np.argmax(d))
        rows.append(i)
        d = np.minimum(d, np.sum((Z - Z[i]) ** 2, axis=1))
    return np.array(rows)


def study(name, n_states=50, n_laws=24, seed=0) -> dict:
    from scipy.stats import spearmanr

    from comparisons.studies.synthesis_suite import problems
    from kncontrol import best_in_family
    from kncontrol.data.snapshots import sample_box
    from kncontrol.learning.diagnostics import true_costs
    from kncontrol.synthesis.adaptive import check_states

    pb = problems()[name]
    X0 = sample_box(pb.x0_box, n_states, "uniform", seed + 1)
    fb = np.asarray(pb.family.bounds, float)
    w = fb[:, 1] - fb[:, 0]
    best = best_in_family(pb.plant, pb.family, pb.cost, X0, seed=seed, extra_starts=fb.mean(axis=1)[None]).params
    sd = X0.std(axis=0)
    Z = (X0 - X0.mean(axis=0)) / np.where(sd > 0, sd, 1.0)
    rng = np.random.default_rng(seed)
    out = {}
    for label, r in SETS:
        c = {"near_optimum": best, "near_centre": fb.mean(axis=1), "midway": 0.5 * (best + fb.mean(axis=1))}[label]
        box = np.stack([np.maximum(c - r * w, fb[:, 0]), np.minimum(c + r * w, fb[:, 1])], axis=1)
        V = sample_box(box, n_laws, "sobol", seed + 3)
        with np.errstate(all="ignore"):
            J = true_costs(pb.plant, pb.family, pb.cost, V, X0)
        J = np.where(np.isfinite(J), J, np.inf)
        mean = J.mean(axis=1)
        row = {"spread": float(mean.max() / mean.min() - 1)}
        for n in (2, 4):
            rows_m, wm = check_states(X0, n)
            for key, est in ((f"extreme{n}", J[:, _extreme(Z, n)].mean(axis=1)),
                             (f"near_mean{n}", J[:, np.argsort(np.sum(Z ** 2, axis=1))[:n]].mean(axis=1)),
                             (f"medoid{n}", J[:, rows_m] @ wm)):
                row[key] = {"rank_correlation": float(spearmanr(est, mean)[0]),
                            "pick_regret": float(mean[int(np.argmin(est))] / mean.min() - 1)}
            row[f"random{n}"] = {"rank_correlation": float(np.mean(
                [spearmanr(J[:, rng.choice(n_states, n, replace=False)].mean(axis=1), mean)[0] for _ in range(200)]))}
        out[label] = row
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plants", default="maglev,friction_drive,cart_pole_friction")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    res = {}
    for name in [p.strip() for p in args.plants.split(",") if p.strip()]:
        res[name] = study(name)
        if not args.json:
            for label, row in res[name].items():
                cells = ", ".join(f"{k} {v['rank_correlation']:+.2f}" for k, v in row.items() if isinstance(v, dict))
                print(f"{name} {label} (spread {row['spread']:.1%}): {cells}", flush=True)
    if args.json:
        print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
