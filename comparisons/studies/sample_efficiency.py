"""Sample efficiency: how much plant data each way of tuning a family's gains needs to come within 1% of its optimum.

For a benchmark (plant, family, orbit cost), the objective is the table's:
``J(v)``, the mean orbit cost ``sum_{t=0}^{steps} x_t'Q x_t + a_t'R a_t`` of
``u(. | v)`` on the true plant from the table's initial states ``X0``, and
its optimum ``J*`` is :func:`kncontrol.best_in_family` (exact gradients).

- **Black-box search on the simulator** (:func:`comparisons.peers.build_direct_search`):
  Bayesian optimisation (bayesian-optimization, GP + expected improvement),
  optuna's TPE and CMA-ES, each evaluation one batch of ``len(X0)`` rollouts
  of ``steps + 1`` steps. The curve is the best-so-far regret
  ``min_{i<=k} J(v_i) / J* - 1`` against the rollouts spent, and against the
  transitions (``rollouts x (steps + 1)``).
- **Koopman–Nemytskii** (the engine's KN row): ``m`` closed-loop snapshots, the
  KN operator and :func:`kncontrol.synthesize` from the benchmark's synthesis
  states; each snapshot is one transition, so its point on the curve is
  ``(m, J(v_KN) / J* - 1)``, for several ``m``.

The figure: the transitions each needs for 1% regret.

Run::

    python -m comparisons.studies.sample_efficiency --benchmarks cstr,quadruple_tank --json out.json
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np

__all__ = ["curve", "first_within", "kn_points", "search_curves", "study", "summary", "markdown", "main"]

METHODS = ("bo", "tpe", "cma")
TARGET = 0.01


def curve(history, J_star: float) -> np.ndarray:
    """Best-so-far regret ``min_{i<=k} J_i / J* - 1`` after each evaluation (``inf`` for diverged ones)."""
    h = np.where(np.isfinite(history), np.asarray(history, float), np.inf)
    return np.minimum.accumulate(h) / J_star - 1.0


def first_within(regret, target: float = TARGET):
    """Evaluations (1-based) until the regret is within ``target``, or ``None`` if never."""
    hit = np.flatnonzero(np.asarray(regret) <= target)
    return None if hit.size == 0 else int(hit[0]) + 1


def search_curves(bench, fam, oc, X0, J_star, *, budgets: dict, seed: int) -> dict:
    from comparisons.peers import build_direct_search

    out = {}
    per_eval = X0.shape[0]
    for method, evals in budgets.items():
        if evals == 0:              # this method left out of the run
            continue
        t0 = time.perf_counter()
        _, info = build_direct_search(bench.plant, oc, fam, x0=X0, budget=evals * per_eval, method=method,
                                      seed=seed)
        reg = curve(info["history"], J_star)
        k = first_within(reg)
        out[method] = {"regret": reg.tolist(), "evaluations": int(info["evaluations"]),
                       "rollouts_per_evaluation": per_eval, "evaluations_to_1pct": k,
                       "rollouts_to_1pct": None if k is None else k * per_eval,
                       "transitions_to_1pct": None if k is None else k * per_eval * oc.horizon,
                       "final_regret": float(reg[-1]), "seconds": time.perf_counter() - t0}
    return out


def kn_points(bench, fam, oc, X0, J_star, *, ms, seed: int, n_candidates: int = 512) -> list:
    from kncontrol.data.snapshots import sample_snapshots
    from kncontrol.learning.koopman_nemytskii import KoopmanNemytskii
    from kncontrol.synthesis.synthesizer import synthesize
    from comparisons.peers.policy_search import closed_loop_cost

    pts = []
    for m in ms:
        t0 = time.perf_counter()
        data = sample_snapshots(bench.plant, fam, m, method="uniform", seed=seed + fam.n_params)
        model = KoopmanNemytskii().fit(data, family=fam)
        res = synthesize(model, fam, bench.cost, bench.synthesis_states(seed), n_candidates=n_candidates, seed=seed)
        J = closed_loop_cost(bench.plant, fam, oc, res.params, X0)
        pts.append({"m": int(m), "transitions": int(m), "regret": float(J / J_star - 1.0),
                    "seconds": time.perf_counter() - t0})
    return pts


def study(name: str, *, seed: int = 0, budgets=None, ms=(250, 500, 1000), n_candidates: int = 512) -> dict:
    """The curves of one registered benchmark (its first family, its orbits, steps and seed)."""
    import warnings

    from kncontrol import best_in_family
    from comparisons import BENCHMARKS

    bench = BENCHMARKS[name]
    fam_name, fam = next(iter(bench.families.items()))
    X0 = bench.initial_states(bench.orbits, seed)
    oc = bench.reference_cost(bench.steps)
    best = best_in_family(bench.plant, fam, oc, X0, seed=seed)
    budgets = dict(budgets or {"bo": 60, "tpe": 200, "cma": 200})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")      # out-of-box warnings of diverging candidates
        curves = search_curves(bench, fam, oc, X0, best.cost, budgets=budgets, seed=seed)
        kn = kn_points(bench, fam, oc, X0, best.cost, ms=ms, seed=seed, n_candidates=n_candidates)
    return {"benchmark": name, "family": fam_name, "n_params": int(fam.n_params), "seed": seed,
            "orbits": int(X0.shape[0]), "steps": int(bench.steps), "transitions_per_rollout": int(oc.horizon),
            "J_star": float(best.cost), "best_in_family_rollouts": int(best.n_rollouts),
            "search": curves, "kn": kn}


def summary(r: dict) -> str:
    lines = [f"{r['benchmark']} ({r['family']}, {r['n_params']} parameters, seed {r['seed']}): J* = {r['J_star']:.6g}, "
             f"{r['orbits']} rollouts of {r['transitions_per_rollout']} steps per evaluation"]
    for m, c in r["search"].items():
        k = c["evaluations_to_1pct"]
        reach = ("never within 1%" if k is None else
                 f"within 1% after {k} evaluations = {c['rollouts_to_1pct']} rollouts = "
                 f"{c['transitions_to_1pct']} transitions")
        lines.append(f"  {m:4s}: {reach}; regret after {c['evaluations']} evaluations {c['final_regret']:.3g} "
                     f"({c['seconds']:.0f} s)")
    for p in r["kn"]:
        lines.append(f"  KN  : m = {p['m']} snapshots = {p['transitions']} transitions, regret {p['regret']:.3g} "
                     f"({p['seconds']:.0f} s)")
    return "\n".join(lines)


def markdown(results, marks=(1, 5, 10, 20, 40, 60, 100, 200)) -> str:
    """The curves as markdown: best-so-far regret after ``marks`` evaluations, and each method's 1% point."""
    out = []
    for r in results:
        per, steps = r["orbits"], r["transitions_per_rollout"]
        out.append(f"**{r['benchmark']}** ({r['family']}, {r['n_params']} parameters, seed {r['seed']}; "
                   f"one evaluation = {per} rollouts of {steps} steps = {per * steps} transitions)\n")
        out.append("| method | " + " | ".join(f"{k} ev." for k in marks) + " | transitions to 1% |")
        out.append("|---|" + "---|" * (len(marks) + 1))
        for m, c in r["search"].items():
            reg = c["regret"]
            cells = [f"{reg[k - 1]:.3g}" if k <= len(reg) else "" for k in marks]
            t = c["transitions_to_1pct"]
            out.append(f"| {m} | " + " | ".join(cells) + f" | {'not reached' if t is None else t} |")
        out.append("")
        out.append("| KN snapshots (= transitions) | " + " | ".join(str(p["m"]) for p in r["kn"]) + " |")
        out.append("|---|" + "---|" * len(r["kn"]))
        out.append("| regret | " + " | ".join(f"{p['regret']:.3g}" for p in r["kn"]) + " |")
        out.append("")
    return "\n".join(out)


def main(argv=None) -> int:
    from comparisons.engine.outputs import write_json

    ap = argparse.ArgumentParser(prog="python -m comparisons.studies.sample_efficiency", description=__doc__.split("\n")[0])
    ap.add_argument("--benchmarks", default="cstr,quadruple_tank", help="comma-separated registered benchmarks")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--bo", type=int, default=60, help="Bayesian-optimisation evaluations")
    ap.add_argument("--tpe", type=int, default=200, help="TPE evaluations")
    ap.add_argument("--cma", type=int, default=200, help="CMA-ES evaluations")
    ap.add_argument("--m", default="250,500,1000", help="KN snapshot counts (empty: no KN points)")
    ap.add_argument("--candidates", type=int, default=512, help="KN synthesis candidates")
    ap.add_argument("--json", default=None, help="write the results here")
    ap.add_argument("--markdown", default=None, help="write the tables of the docs page here")
    a = ap.parse_args(argv)
    if a.seed < 0:
        ap.error(f"--seed must be >= 0; got {a.seed}")
    for nm in ("bo", "tpe", "cma"):
        if getattr(a, nm) < 0:
            ap.error(f"--{nm} must be >= 0 evaluations (0 leaves the method out); got {getattr(a, nm)}")
    out = []
    for name in [s for s in a.benchmarks.split(",") if s]:
        r = study(name, seed=a.seed, budgets={"bo": a.bo, "tpe": a.tpe, "cma": a.cma},
                  ms=[int(m) for m in a.m.split(",") if m], n_candidates=a.candidates)
        print(summary(r), flush=True)
        out.append(r)
    if a.json:
        write_json(a.json, {"results": out})
    if a.markdown:
        with open(a.markdown, "w", encoding="utf-8") as fh:
            fh.write(markdown(out) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
