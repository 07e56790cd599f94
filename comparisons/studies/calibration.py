"""Benchmark: is the stated uncertainty of a predicted cost calibrated against the truth?

For each plant it learns the KN operator from ``m`` closed-loop snapshots with held-out orbits
(``fit(..., validation=sample_trajectories(...))``), draws ``n_policies`` random policies from the
family's box (none of them in the data), and predicts each one's cost with its std
(``evaluate(..., return_std=True)``; the std of the mean over the initial states, as synthesis uses
it). The true costs come from simulating the plant. It prints, per plant:

- ``coverage_90``: the share of policies whose true cost lies in the stated 90% interval
  ``J_hat +- 1.645 std`` (the target is 0.9);
- ``spearman_std_error``: the rank correlation of the stated std with the actual error ``|J_hat - J|``;
- ``calibration_factor``: the factor the held-out orbits put on the ensemble's spread;
- the time of ``evaluate(return_std=True)`` against plain ``evaluate`` in the same run (``std_overhead``,
  the ratio), medians over ``--repeat`` runs.

Usage: ``python comparisons/studies/calibration.py [--json] [--plants a,b] [--policies 200] [--repeat 3]``
"""
from __future__ import annotations

import argparse
import json
import sys
import time
import warnings

import numpy as np

PLANTS = ("cstr_2", "pendulum", "quadruple_tank", "maglev", "friction_drive", "cart_pole_friction")


def _problem(name):
    from comparisons.studies.synthesis_suite import problems  # the same plants, families and costs

    return problems()[name]


def run(name: str, n_policies: int = 200, n_x0: int = 10, repeat: int = 3, seed: int = 0) -> dict:
    from scipy.stats import spearmanr

    from kncontrol import KoopmanNemytskii, sample_snapshots, sample_trajectories
    from kncontrol.data.snapshots import sample_box
    from kncontrol.learning.diagnostics import true_costs
    from kncontrol.learning.uncertainty import calibrated_std

    pb = _problem(name)
    data = sample_snapshots(pb.plant, pb.family, pb.m, seed=seed)
    val = sample_trajectories(pb.plant, pb.family, n_orbits=10, steps=min(pb.cost.horizon, 50), seed=seed + 7,
                              x_bounds=pb.x0_box)
    t0 = time.perf_counter()
    model = KoopmanNemytskii().fit(data, family=pb.family, validation=val)
    fit_s = time.perf_counter() - t0
    V = sample_box(pb.family.bounds, n_policies, "uniform", seed + 11)
    X0 = sample_box(pb.x0_box, n_x0, "uniform", seed + 12)
    form = model.formulation_for(pb.cost.horizon)
    t_plain, t_std = [], []
    for _ in range(repeat):
        t1 = time.perf_counter()
        J = model.evaluate(pb.cost, V, X0, formulation=form)
        t_plain.append(time.perf_counter() - t1)
        t2 = time.perf_counter()
        ens = model.cost_ensemble(pb.cost, formulation=form)
        sd = calibrated_std(ens, J, pb.cost, V, X0, pb.family, form, mean_over_x0=True)
        t_std.append(time.perf_counter() - t2 + t_plain[-1])
        model.__dict__.pop("cost_ensembles_", None)        # time the ensemble's fit every repeat
    truth = true_costs(pb.plant, pb.family, pb.cost, V, X0).mean(axis=1)
    pred = J.mean(axis=1)
    err = np.abs(pred - truth)
    ok = np.isfinite(err) & np.isfinite(sd)
    inside = err[ok] <= 1.6448536269514722 * sd[ok]
    rho = spearmanr(sd[ok], err[ok]).correlation if ok.sum() > 2 else float("nan")
    return {"name": name, "m": pb.m, "n_policies": int(n_policies), "n_x0": int(n_x0), "formulation": form,
            "coverage_90": float(np.mean(inside)) if inside.size else None,
            "spearman_std_error": float(rho), "median_rel_error": float(np.median(err[ok] / np.abs(truth[ok]))),
            "median_rel_std": float(np.median(sd[ok] / np.abs(pred[ok]))),
            "calibration_factor": float(ens.calibration), "calibrated": bool(ens.calibrated),
            "n_non_finite": int((~ok).sum()), "fit_s": fit_s,
            "evaluate_s": float(np.median(t_plain)), "evaluate_with_std_s": float(np.median(t_std)),
            "std_overhead": float(np.median(t_std) / np.median(t_plain))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--plants", default=",".join(PLANTS))
    ap.add_argument("--policies", type=int, default=200)
    ap.add_argument("--x0", type=int, default=10)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    rows = []
    for n in [p.strip() for p in args.plants.split(",") if p.strip()]:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                row = run(n, args.policies, args.x0, args.repeat, args.seed)
        except Exception as exc:  # noqa: BLE001 - a long job records a failure and goes on
            row = {"name": n, "error": f"{type(exc).__name__}: {exc}"}
        rows.append(row)
        if not args.json:
            if "error" in row:
                print(f"{n}: FAILED {row['error']}", flush=True)
            else:
                print(f"{n}: 90% interval covers {row['coverage_90']:.1%} of {row['n_policies']} random policies; "
                      f"rank correlation of std with error {row['spearman_std_error']:.2f}; median relative error "
                      f"{row['median_rel_error']:.2%}, std {row['median_rel_std']:.2%}; calibration factor "
                      f"{row['calibration_factor']:.3g}; evaluate with std {row['evaluate_with_std_s']:.2f} s vs "
                      f"{row['evaluate_s']:.2f} s (ratio {row['std_overhead']:.1f})", flush=True)
    if args.json:
        print(json.dumps({"plants": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
