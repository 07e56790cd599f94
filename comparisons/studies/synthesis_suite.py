"""Benchmark: Koopman–Nemytskii synthesis with default settings, against each family's true optimum.

For every plant it learns the KN operator from ``m`` closed-loop snapshots
(:func:`kncontrol.sample_snapshots`, :class:`kncontrol.KoopmanNemytskii` with
its defaults) and synthesises a law (:func:`kncontrol.synthesize`, defaults: the
upper-bound objective, with ``plant=`` so that the answer is checked on the plant: that changes no
law, but sets the ``trust_warning`` column from the measured error, and its ``n_x0 * horizon``
transitions are not counted in ``m``). At the **same total** of ``m`` plant transitions it then
runs the budgeted adaptive refinement (:func:`kncontrol.refine_synthesis` with
``budget=m``), and optionally at larger budgets (``--budgets``). The SINDy peer
tuned on the identified model (``comparisons.peers.sindy.build_sindy_tuned``) gets
the same snapshots. The
reference is :func:`kncontrol.best_in_family`: the family's optimum by direct
simulation of the true plant, on *test* initial states other than the synthesis
states. ``regret = true_cost / best_cost - 1`` on those test states. The LQR
gain of the plant's linearisation and the centre of the family's box are scored
the same way, where the family holds them.

Usage: ``python comparisons/studies/synthesis_suite.py [--json] [--plants a,b] [--no-refine] [--no-sindy]
[--budgets 4000]``
"""
from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from dataclasses import dataclass
from typing import Callable

import numpy as np

PLANTS = ("quadruple_tank", "ball_beam", "pendulum", "van_der_pol", "cstr_2", "cstr_3", "tank", "ball_beam_offset",
          "maglev", "friction_drive", "cart_pole_friction")
#: The hard plants (the robust-synthesis issue): open-loop unstable in SI units with a saturating
#: actuator, Coulomb friction with a dead zone, and a four-state mechanism with friction.
HARD_PLANTS = ("maglev", "friction_drive", "cart_pole_friction")


@dataclass
class Problem:
    name: str
    plant: object
    family: object
    cost: object
    x0_box: np.ndarray
    m: int
    lqr_params: Callable | None = None


def _lqr_linear(plant, Q, R):
    """``v`` of the discrete LQR gain in a ``PolicyFamily.linear`` family (row by row, ``a = K0 x``)."""
    import control

    lin = plant.linearize()
    K, _, _ = control.dlqr(np.asarray(lin.A), np.asarray(lin.B), Q, R)
    return (-np.asarray(K)).ravel()


def problems() -> dict:
    from kncontrol import QuadraticCost
    from models import ball_beam, cstr, pendulum, quadruple_tank, tank, van_der_pol

    out = {}
    qt = quadruple_tank.plant()
    out["quadruple_tank"] = Problem("quadruple_tank", qt, quadruple_tank.default_family(), quadruple_tank.default_cost(),
                                    np.asarray(quadruple_tank.X0_BOUNDS, float), 2000,
                                    lambda: quadruple_tank.lqr_gain(qt)[0].ravel())
    bb = ball_beam.plant()
    out["ball_beam"] = Problem("ball_beam", bb, ball_beam.default_family(), ball_beam.default_cost(),
                               np.asarray(ball_beam.X0_BOUNDS, float), 2000,
                               lambda: np.asarray(ball_beam.lqr_gain(bb)[0]).ravel())
    # the same plant with a family box off the LQR gain (its centre has ~15% regret): here the
    # synthesis has to find the optimum, not merely stay at the box centre
    K0 = np.asarray(ball_beam.lqr_gain(bb)[0]).ravel()
    from kncontrol import PolicyFamily

    off = PolicyFamily.linear_around(K0 * np.array([1.3, 0.75, 1.25, 0.8]), 0.35 * np.abs(K0), name="ball-beam-offset")
    out["ball_beam_offset"] = Problem("ball_beam_offset", bb, off, ball_beam.default_cost(),
                                      np.asarray(ball_beam.X0_BOUNDS, float), 2000, None)
    for mod, name in ((pendulum, "pendulum"), (van_der_pol, "van_der_pol")):
        p = mod.plant()
        cost = QuadraticCost.create(2, 1, Q=1.0, R=1.0, Qf=3.0, horizon=40)
        out[name] = Problem(name, p, mod.default_family(), cost, np.asarray(p.x_bounds, float), 1000,
                            (lambda p=p: _lqr_linear(p, np.eye(2), np.eye(1))))
    c = cstr.plant()
    cost = QuadraticCost.create(2, 1, Q=1.0, R=1.0, Qf=3.0, horizon=25)
    # the paper's LQR gain is the continuous one (Q = I, R = 1): [-0.546, 0.050]
    lqr_c = lambda: np.array([-0.546, 0.050])  # noqa: E731  (paper §5.3; tests/test_baselines.py recomputes it)
    out["cstr_2"] = Problem("cstr_2", c, cstr.policy_family(2), cost, np.asarray(c.x_bounds, float), 1000, lqr_c)
    out["cstr_3"] = Problem("cstr_3", c, cstr.policy_family(3), cost, np.asarray(c.x_bounds, float), 1000,
                            lambda: np.append(lqr_c(), 0.0))
    import importlib

    for name in HARD_PLANTS:
        mod = importlib.import_module(f"models.{name}")
        hp = mod.plant()
        fam = mod.default_family()

        def lq(mod=mod, n=fam.n_params):     # the module's LQR gain (of its friction-free model where it has
            K = np.asarray(mod.lqr_gain()[0], float).ravel()   # one), any extra parameter (compensation) at 0
            return np.concatenate([K, np.zeros(n - K.size)])
        out[name] = Problem(name, hp, fam, mod.default_cost(), np.asarray(mod.X0_BOUNDS, float), 2000, lq)
    t = tank.plant()
    out["tank"] = Problem("tank", t, tank.policy_family(), QuadraticCost.create(1, 1, Q=1.0, R=1.0, Qf=0.0, horizon=40),
                          np.asarray(t.x_bounds, float), 1000, None)
    return out


def _in_box(v, box) -> bool:
    return bool(np.all(v >= box[:, 0] - 1e-12) and np.all(v <= box[:, 1] + 1e-12))


def _trust_reasons(caught):
    from kncontrol import TrustWarning

    return [str(w.message) for w in caught if issubclass(w.category, TrustWarning)]


def run_problem(pb: Problem, refine: bool = True, seed: int = 0, sindy: bool = True, budgets=()) -> dict:
    from kncontrol import KoopmanNemytskii, best_in_family, refine_synthesis, regret, sample_snapshots, synthesize
    from kncontrol.learning.diagnostics import true_costs
    from kncontrol.data.snapshots import sample_box

    X_syn = sample_box(pb.x0_box, 50, "uniform", seed + 1)
    X_test = sample_box(pb.x0_box, 50, "uniform", seed + 2)
    mean_true = lambda v: float(true_costs(pb.plant, pb.family, pb.cost, np.atleast_2d(v), X_test).mean())  # noqa: E731

    t0 = time.perf_counter()
    data = sample_snapshots(pb.plant, pb.family, pb.m, seed=seed)
    model = KoopmanNemytskii().fit(data, family=pb.family)
    fit_s = time.perf_counter() - t0
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        t1 = time.perf_counter()
        res = synthesize(model, pb.family, pb.cost, X_syn, plant=pb.plant)   # the answer checked on the plant
        synth_s = time.perf_counter() - t1
    trust = _trust_reasons(caught)
    starts = [res.params]
    adaptive = {}
    for B in ((pb.m,) if refine else ()) + tuple(b for b in budgets if b != pb.m):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            t2 = time.perf_counter()
            ref = refine_synthesis(pb.plant, pb.family, pb.cost, X_syn, budget=B, seed=seed, progress=False)
            adaptive[B] = {"result": ref, "seconds": time.perf_counter() - t2, "trust": _trust_reasons(caught)}
        starts.append(ref.params)
    sindy_row = None
    if sindy:
        try:
            from comparisons.peers.sindy import build_sindy_tuned

            t4 = time.perf_counter()
            _, info = build_sindy_tuned(pb.plant, pb.cost, pb.family, data, seed=seed, x0=X_syn)
            sindy_row = {"params": np.asarray(info["params"], float), "seconds": time.perf_counter() - t4}
            starts.append(sindy_row["params"])
        except Exception as exc:  # noqa: BLE001 - a peer that fails is a recorded failure, not a crash
            sindy_row = {"error": f"{type(exc).__name__}: {exc}"}
    try:
        lqr_v = pb.lqr_params() if pb.lqr_params is not None else None
    except ValueError:                 # no stabilising LQR of this plant: the row has no LQR reference
        lqr_v = None
    centre = pb.family.bounds.mean(axis=1)
    extra = [s for s in starts + ([lqr_v] if lqr_v is not None and _in_box(lqr_v, pb.family.bounds) else [])]
    t3 = time.perf_counter()
    best = best_in_family(pb.plant, pb.family, pb.cost, X_test, seed=seed, extra_starts=np.array(extra))
    best_s = time.perf_counter() - t3
    # the floor that the choice of synthesis states sets: the family's optimum on the synthesis
    # states, scored on the test states (no synthesis can do better than this on average)
    floor = best_in_family(pb.plant, pb.family, pb.cost, X_syn, seed=seed, extra_starts=np.array(extra))  # noqa
    floor_regret = float(regret(mean_true(floor.params), best.cost))
    true_cost = mean_true(res.params)
    # the prediction is for the synthesis states; its error is judged there (the regret on the test states)
    true_syn = float(true_costs(pb.plant, pb.family, pb.cost, res.params[None], X_syn).mean())
    a_main = adaptive.get(pb.m)
    row = {
        "name": pb.name, "n_states": pb.plant.n_states, "n_actions": pb.plant.n_actions,
        "n_params": pb.family.n_params, "m": pb.m, "budget": pb.m, "fit_s": fit_s, "synth_s": synth_s,
        "predicted_cost": float(res.predicted_cost), "true_cost": true_cost, "true_cost_synthesis_states": true_syn,
        "prediction_error": float(res.predicted_cost / true_syn - 1), "best_cost": float(best.cost),
        "regret": float(regret(true_cost, best.cost)), "trust_warning": bool(trust), "trust_reasons": trust,
        "objective": res.objective, "upper_bound": res.upper_bound, "std_at_v": res.predicted_std,
        "adaptive_regret": None if a_main is None else float(regret(mean_true(a_main["result"].params), best.cost)),
        "adaptive_s": None if a_main is None else a_main["seconds"],
        "adaptive_snapshots": None if a_main is None else int(a_main["result"].rounds[-1].n_snapshots),
        "adaptive_trust_warning": None if a_main is None else bool(a_main["trust"]),
        "adaptive_stage": None if a_main is None else a_main["result"].stage,
        "adaptive_chosen_by": None if a_main is None else a_main["result"].rounds[-1].chosen_by,
        "adaptive_checks": None if a_main is None else len(a_main["result"].rounds[-1].checked),
        "budgets": {str(B): {"regret": float(regret(mean_true(a["result"].params), best.cost)),
                             "seconds": a["seconds"], "snapshots": int(a["result"].rounds[-1].n_snapshots),
                             "trust_warning": bool(a["trust"])} for B, a in adaptive.items()},
        "sindy_tuned_regret": (None if sindy_row is None or "error" in sindy_row
                               else float(regret(mean_true(sindy_row["params"]), best.cost))),
        "sindy_error": None if sindy_row is None else sindy_row.get("error"),
        "lqr_regret": (float(regret(mean_true(lqr_v), best.cost))
                       if lqr_v is not None and _in_box(lqr_v, pb.family.bounds) else None),
        "box_centre_regret": float(regret(mean_true(centre), best.cost)),
        "state_sampling_floor": floor_regret,
        "formulation": res.diagnostics.formulation, "stage": res.stage,
        "params": res.params.tolist(), "best_params": best.params.tolist(), "best_s": best_s,
        "diagnostics": res.diagnostics.to_dict(),
    }
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--plants", default=",".join(PLANTS), help=f"comma-separated subset of {PLANTS}")
    ap.add_argument("--no-refine", action="store_true", help="skip the budgeted refine_synthesis at the same total")
    ap.add_argument("--no-sindy", action="store_true", help="skip the SINDy-tuned peer")
    ap.add_argument("--budgets", default="", help="comma-separated extra budgets for refine_synthesis, e.g. 4000")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--markdown", metavar="PATH", help="also write the table as Markdown to PATH")
    ap.add_argument("--save-json", metavar="PATH", help="also write the JSON to PATH (after every plant)")
    args = ap.parse_args(argv)
    names = [n.strip() for n in args.plants.split(",") if n.strip()]
    unknown = sorted(set(names) - set(PLANTS))
    if unknown:
        ap.error(f"unknown plant(s) {unknown}: expected names from {PLANTS}")
    probs = problems()
    rows = []
    for n in names:
        try:
            row = run_problem(probs[n], refine=not args.no_refine, seed=args.seed, sindy=not args.no_sindy,
                              budgets=tuple(int(b) for b in args.budgets.split(",") if b.strip()))
        except Exception as exc:  # noqa: BLE001 - a long job records a failure and goes on
            row = {"name": n, "error": f"{type(exc).__name__}: {exc}"}
        rows.append(row)
        if args.save_json:
            from pathlib import Path

            tmp = Path(args.save_json).with_suffix(".tmp")
            tmp.write_text(json.dumps({"plants": rows}, indent=1))
            tmp.replace(args.save_json)
        if not args.json:
            if "error" in row:
                print(f"{n}: FAILED {row['error']}", flush=True)
            else:
                pc = lambda v: "n/a" if v is None else f"{v:.3%}"  # noqa: E731
                rr, lq, sr = pc(row["adaptive_regret"]), pc(row["lqr_regret"]), pc(row["sindy_tuned_regret"])
                extra = "".join(f"; budget {b}: {pc(d['regret'])}" for b, d in row["budgets"].items()
                                if int(b) != row["budget"])
                print(f"{n}: regret {row['regret']:.3%} (adaptive at the same {row['budget']}: {rr}{extra}; "
                      f"SINDy-tuned {sr}; LQR {lq}; box centre "
                      f"{row['box_centre_regret']:.3%}); predicted {row['predicted_cost']:.4g} vs true "
                      f"{row['true_cost_synthesis_states']:.4g} ({row['prediction_error']:+.1%}); trust warning "
                      f"{row['trust_warning']}; {row['formulation']}, {row['stage']}; fit {row['fit_s']:.1f} s, "
                      f"synth {row['synth_s']:.1f} s, adaptive {row['adaptive_s'] or 0:.1f} s", flush=True)
    if args.json:
        print(json.dumps({"plants": rows}, indent=1))
    if args.markdown:
        from pathlib import Path

        shown, skip = [], False
        for a in list(argv or sys.argv[1:]):          # the table names the command, not this run's output paths
            if skip:
                skip = False
                continue
            if a in ("--markdown", "--save-json"):
                skip = True
                continue
            shown.append(a)
        text = to_markdown(rows, " ".join(["python comparisons/studies/synthesis_suite.py"] + shown))
        tmp = Path(args.markdown).with_suffix(".tmp")
        tmp.write_text(text)
        tmp.replace(args.markdown)
    return 0


def to_markdown(rows, command: str) -> str:
    """The suite's table (regrets in percent), with the command that printed it."""
    pct = lambda v: "n/a" if v is None else f"{100 * v:.3g}%"  # noqa: E731
    lines = [f"Printed by `{command}`.", "",
             "| plant | n_x, n_a, n_v | m | regret | adaptive regret, same total (snapshots) | SINDy-tuned regret | "
             "floor | LQR regret | box-centre regret | predicted vs true | std at v* | TrustWarning (one-shot, "
             "adaptive) | formulation, stage | fit + synth (s) | adaptive (s) | larger budgets: regret (s) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['name']} | failed: {r['error']} |||||||||||||||")
            continue
        ref = "n/a" if r["adaptive_regret"] is None else f"{pct(r['adaptive_regret'])} ({r['adaptive_snapshots']})"
        yn = lambda b: "n/a" if b is None else ("yes" if b else "no")  # noqa: E731
        std = "n/a" if r["std_at_v"] is None else f"{r['std_at_v'] / abs(r['predicted_cost']):.2%}"
        ad_s = "n/a" if r["adaptive_s"] is None else f"{r['adaptive_s']:.0f}"
        larger = "; ".join(f"{b}: {pct(d['regret'])} ({d['seconds']:.0f})" for b, d in r.get("budgets", {}).items()
                           if int(b) != r["budget"]) or "n/a"
        lines.append(f"| {r['name']} | {r['n_states']}, {r['n_actions']}, {r['n_params']} | {r['m']} | "
                     f"{pct(r['regret'])} | {ref} | {pct(r['sindy_tuned_regret'])} | "
                     f"{pct(r.get('state_sampling_floor'))} | {pct(r['lqr_regret'])} | "
                     f"{pct(r['box_centre_regret'])} | {r['prediction_error']:+.1%} | {std} | "
                     f"{yn(r['trust_warning'])}, {yn(r['adaptive_trust_warning'])} | "
                     f"{r['formulation']}, {r['stage']} | {r['fit_s'] + r['synth_s']:.0f} | "
                     f"{ad_s} | {larger} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
