"""Why the lifted open-loop rows of the comparison fail on some seeds (docs/studies/compare.md).

For each seed, the two input–state models of ``kncontrol compare cstr`` (same
snapshots: ``sample_open_loop(m, "uniform", seed + 7)``) and the spectral
radius of their lifted propagator at ``a = 0``; then, on ``--detail-seed``,
the 25-step synthesis cost (50 states, seed + 10000) of a good and of a
destabilising 2-parameter law predicted by the lifted and by the relift
composition, against the true plant.

    python comparisons/investigations/lifted_recursion.py [--seeds 0:5] [--detail-seed 2] [--json]
"""
from __future__ import annotations

import argparse
import json
import warnings

import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0:5", help="seed range A:B (default 0:5)")
    ap.add_argument("--detail-seed", type=int, default=2)
    ap.add_argument("--m", type=int, default=1000)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    from models import cstr

    from kncontrol import InputStateKoopman, sample_open_loop
    from kncontrol.learning.diagnostics import lifted_spectral_radius, true_costs
    from kncontrol.kernels import LinearRadialKernel, RadialKernel
    from comparisons.engine.registry import BENCHMARKS
    from comparisons.studies.cstr_synthesis import cstr_cost

    warnings.simplefilter("ignore", RuntimeWarning)      # the radial models' conditioning warning
    plant = cstr.plant()
    lo, hi = (int(v) for v in args.seeds.split(":"))
    out = {"plant_spectral_radius": float(np.abs(np.linalg.eigvals(plant.linearize().A)).max()), "seeds": []}
    models = {}
    for seed in range(lo, hi):
        data = sample_open_loop(plant, args.m, method="uniform", seed=seed + 7)
        row = {"seed": seed}
        for name, kernel in (("radial", RadialKernel(k=2)), ("linear_radial", LinearRadialKernel(k=2))):
            model = InputStateKoopman(state_kernel=kernel).fit(data)
            models[seed, name] = model
            row[name] = {"lifted_spectral_radius": lifted_spectral_radius(model),
                         "condition_number": model.fit_info_.condition_number}
        out["seeds"].append(row)
    s = args.detail_seed
    if (s, "linear_radial") not in models:
        data = sample_open_loop(plant, args.m, method="uniform", seed=s + 7)
        models[s, "linear_radial"] = InputStateKoopman(state_kernel=LinearRadialKernel(k=2)).fit(data)
    model, fam, cost = models[s, "linear_radial"], cstr.policy_family(2), cstr_cost()
    X0 = BENCHMARKS["cstr"].synthesis_states(s)          # 50 states in [-1/4, 1/4]^2, seed s + 10000
    V = np.array([[-0.5, 0.04], [0.988, 0.086]])
    out["detail"] = {"seed": s, "policies": V.tolist(),
                     "lifted": model.evaluate(cost, V, X0, family=fam).mean(1).tolist(),
                     "relift": model.evaluate(cost, V, X0, family=fam, formulation="relift").mean(1).tolist(),
                     "true": true_costs(plant, fam, cost, V, X0).mean(1).tolist()}
    if args.json:
        print(json.dumps(out, indent=1))
        return out
    print(f"plant's sampled linearisation: spectral radius {out['plant_spectral_radius']:.3f}")
    print("| seed | radial: rho, cond | linear-radial: rho, cond |\n|---|---|---|")
    for r in out["seeds"]:
        print(f"| {r['seed']} | {r['radial']['lifted_spectral_radius']:.3f}, {r['radial']['condition_number']:.1e} | "
              f"{r['linear_radial']['lifted_spectral_radius']:.3f}, {r['linear_radial']['condition_number']:.1e} |")
    d = out["detail"]
    print(f"\nseed {s}, linear-radial model, mean 25-step cost:")
    for v, a, b, c in zip(d["policies"], d["lifted"], d["relift"], d["true"]):
        print(f"  v = {v}: lifted {a:.4g}, relift {b:.4g}, true {c:.4g}")
    return out


if __name__ == "__main__":
    main()
