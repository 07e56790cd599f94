"""What ``formulation="auto"`` measures on each registered plant (docs: concepts/recursion.md).

For each plant and family it fits ``KoopmanNemytskii()`` with its defaults on 1000 closed-loop
snapshots (seed 0) and prints the lifted-relift gap statistics of
:meth:`kncontrol.KoopmanNemytskii.formulation_for` at the horizon, and the formulation chosen.

Usage: ``python comparisons/investigations/formulation_check.py [--json]``
"""
from __future__ import annotations

import argparse
import json
import warnings


def main(argv=None) -> int:
    from kncontrol import KoopmanNemytskii, sample_snapshots
    from models import ball_beam, cstr, pendulum, quadruple_tank, tank, van_der_pol

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    cases = [("cstr", cstr, cstr.policy_family(2), 25), ("cstr", cstr, cstr.policy_family(3), 25),
             ("tank", tank, tank.policy_family(), 24), ("tank", tank, tank.policy_family(), 64),
             ("pendulum", pendulum, pendulum.policy_family(), 40),
             ("van_der_pol", van_der_pol, van_der_pol.policy_family(), 40),
             ("quadruple_tank", quadruple_tank, quadruple_tank.default_family(), 40),
             ("ball_beam", ball_beam, ball_beam.default_family(), 40)]
    rows = []
    for name, mod, fam, T in cases:
        p = mod.plant()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            m = KoopmanNemytskii().fit(sample_snapshots(p, fam, 1000, seed=0), family=fam)
            form = m.formulation_for(T)
        c = m.formulation_checks_[T]
        rows.append({"plant": name, "family": fam.name, "horizon": T, "formulation": form,
                     "median_gap": c.median_gap, "q90_gap": c.q90_gap, "max_gap": c.max_gap})
        if not args.json:
            print(f"{name} {fam.name} T={T}: {form} (gap median {c.median_gap:.2%}, 90% {c.q90_gap:.2%}, "
                  f"max {c.max_gap:.2%})", flush=True)
    if args.json:
        print(json.dumps({"results": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
