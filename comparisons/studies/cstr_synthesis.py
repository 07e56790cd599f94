"""Koopman–Nemytskii synthesis on the CSTR (paper §5.3), with regret against the true optimum.

``kncontrol study cstr-synthesis --out DIR`` learns the KN operator from
``m = 1000`` snapshots for the 2- and 3-parameter families, predicts the cost
``sum_{t<25} (|x_t|^2 + a_t^2) + 3 |x_25|^2`` averaged over 50 random initial
states, synthesises ``v*`` by kernel sum-of-squares (+ local polish), and
measures ``regret = J_true(v*) / min_v J_true(v) - 1`` where ``J_true``
simulates the true plant and its minimum comes from a direct optimisation
over the family (multi-start Nelder–Mead on the simulated cost).
"""
from __future__ import annotations

import time

import numpy as np

from kncontrol.systems.cost import QuadraticCost
from kncontrol.learning.diagnostics import true_costs
from kncontrol.learning.koopman_nemytskii import KoopmanNemytskii
from kncontrol.data.snapshots import sample_snapshots
from kncontrol.synthesis.synthesizer import synthesize
from comparisons.engine.outputs import environment, prepare_out, pyplot, write_json
from comparisons.engine.registry import BENCHMARKS

PAPER_PARAMS = {"two_param": [-0.549, 0.175], "three_param": [-0.502, 0.0654, -0.506]}
GOALS = {"two_param": 0.002, "three_param": 0.005}


def cstr_cost() -> QuadraticCost:
    """The paper's synthesis cost: q = |x|^2, r = a^2, q_f = 3|x|^2, tau = 25, gamma = 1."""
    return QuadraticCost.create(2, 1, Q=1.0, R=1.0, Qf=3.0, horizon=25, discount=1.0)


def true_optimum(plant, family, cost, X0, starts) -> tuple[np.ndarray, float]:
    """``argmin_v J_true(v)`` by multi-start bounded Nelder–Mead on the simulated cost."""
    from scipy.optimize import minimize

    lo, hi = family.bounds[:, 0], family.bounds[:, 1]

    def J(v):
        return float(true_costs(plant, family, cost, np.clip(v, lo, hi)[None, :], X0).mean())

    best = None
    for s in starts:
        r = minimize(J, np.clip(s, lo, hi), method="Nelder-Mead", bounds=list(map(tuple, family.bounds)),
                     options={"xatol": 1e-8, "fatol": 1e-13, "maxfev": 4000})
        if best is None or r.fun < best.fun:
            best = r
    return np.clip(best.x, lo, hi), float(best.fun)


def synthesize_family(n_params: int, m: int = 1000, seed: int = 0, n_candidates: int = 512,
                      model: KoopmanNemytskii | None = None, verbose: bool = True) -> dict:
    """Learn, synthesise and score one family; returns the entry of ``synthesis.json``."""
    from models import cstr

    plant, family = cstr.plant(), cstr.policy_family(n_params)
    cost, X0 = cstr_cost(), BENCHMARKS["cstr"].synthesis_states(seed)
    t0 = time.perf_counter()
    data = sample_snapshots(plant, family, m, method="uniform", seed=seed)
    model = (model or KoopmanNemytskii()).fit(data, family=family)
    t_fit = time.perf_counter() - t0
    res = synthesize(model, family, cost, X0, n_candidates=n_candidates, seed=seed)
    J_of = lambda v: float(true_costs(plant, family, cost, np.atleast_2d(v), X0).mean())  # noqa: E731
    starts = [res.params, np.asarray(PAPER_PARAMS[_key(n_params)]), np.full(n_params, -0.25)]
    v_opt, J_opt = true_optimum(plant, family, cost, X0, starts)
    J_star = J_of(res.params)
    entry = {
        "params": res.params, "predicted_cost": res.predicted_cost, "true_cost": J_star,
        "regret": J_star / J_opt - 1.0, "goal_regret": GOALS[_key(n_params)],
        "kernel_sos": {"params": res.sos_params, "predicted_cost": res.sos_predicted_cost,
                       "true_cost": J_of(res.sos_params), "regret": J_of(res.sos_params) / J_opt - 1.0,
                       "status": getattr(res.optimizer_result, "status", None),
                       "nu": getattr(res.optimizer_result, "nu", None),
                       "lam": getattr(res.optimizer_result, "lam", None),
                       "eps": getattr(res.optimizer_result, "eps", None)},
        "true_optimum": {"params": v_opt, "cost": J_opt},
        "paper": {"params": PAPER_PARAMS[_key(n_params)], "true_cost": J_of(PAPER_PARAMS[_key(n_params)]),
                  "regret": J_of(PAPER_PARAMS[_key(n_params)]) / J_opt - 1.0},
        "model": {"state_kernel": model.state_kernel_.to_dict(), "policy_kernel": model.policy_kernel_.to_dict(),
                  "regularization": model.regularization_, "loo_rmse": model.fit_info_.loo_rmse,
                  "condition_number": model.fit_info_.condition_number, "m": m, "data_hash": model.data_hash_},
        "n_candidates": n_candidates, "seconds": {"fit": t_fit, **res.seconds},
    }
    if verbose:
        p = ", ".join(f"{x:.4f}" for x in res.params)
        print(f"[cstr/{n_params}-param] v* = ({p})  predicted {res.predicted_cost:.6f}  true {J_star:.6f}  "
              f"regret {entry['regret']:.2e} (goal {GOALS[_key(n_params)]:.1e}); paper v* regret "
              f"{entry['paper']['regret']:.2e}; kernel-SoS z regret {entry['kernel_sos']['regret']:.2e}")
    entry["_objects"] = (plant, family, model, cost, X0, res)
    return entry


def _key(n_params: int) -> str:
    return {2: "two_param", 3: "three_param"}[n_params]


def run(out="results/cstr-synthesis", seed: int = 0, m: int = 1000, figures: bool = True,
        n_candidates: int = 512, verbose: bool = True) -> dict:
    t0 = time.perf_counter()
    out = prepare_out(out)
    result = {"m": m, "seed": seed, "n_x0": 50, "cost": "sum_{t<25}(|x_t|^2 + a_t^2) + 3|x_25|^2"}
    objects = {}
    for n_params in (2, 3):
        entry = synthesize_family(n_params, m=m, seed=seed, n_candidates=n_candidates, verbose=verbose)
        objects[n_params] = entry.pop("_objects")
        result[_key(n_params)] = entry
    result["environment"] = environment()
    result["seconds"] = time.perf_counter() - t0
    if figures:
        _figures(out, objects, result)
    for n_params, obj in objects.items():
        obj[5].controller.save(out / f"controller_{n_params}param.json")
    write_json(out / "synthesis.json", result)
    if verbose:
        print(f"[cstr-synthesis] wrote {out / 'synthesis.json'} in {result['seconds']:.1f} s")
    return result


def _figures(out, objects, result, n_grid: int = 31):
    plt = pyplot()
    v1, v2 = np.linspace(-0.75, 0.0, n_grid), np.linspace(-0.75, 0.75, n_grid)
    G1, G2 = np.meshgrid(v1, v2)
    fig, axs = plt.subplots(2, 2, figsize=(11, 9))
    panels = []
    plant, family, model, cost, X0, res = objects[2]
    V = np.column_stack([G1.ravel(), G2.ravel()])
    panels.append((model.evaluate(cost, V, X0, family=family).mean(1), true_costs(plant, family, cost, V, X0).mean(1),
                   res.params, result["two_param"], "2-parameter"))
    plant3, family3, model3, cost3, X03, res3 = objects[3]
    V3 = np.column_stack([G1.ravel(), G2.ravel(), np.full(G1.size, res3.params[2])])
    panels.append((model3.evaluate(cost3, V3, X03, family=family3).mean(1),
                   true_costs(plant3, family3, cost3, V3, X03).mean(1), res3.params, result["three_param"],
                   f"3-parameter, slice v3 = {res3.params[2]:.3f}"))
    for row, (pred, true, vstar, entry, title) in enumerate(panels):
        levels = np.quantile(np.concatenate([pred, true]), np.linspace(0, 1, 25))
        levels = np.unique(levels)
        for col, (Z, what) in enumerate(((pred, "predicted"), (true, "actual"))):
            a = axs[row, col]
            c = a.contourf(G1, G2, Z.reshape(G1.shape), levels=levels, cmap="viridis")
            a.plot(vstar[0], vstar[1], "r*", ms=14, label="KN synthesis v*")
            vo = entry["true_optimum"]["params"]
            a.plot(vo[0], vo[1], "wx", ms=9, mew=2, label="true optimum")
            pp = entry["paper"]["params"]
            a.plot(pp[0], pp[1], "o", mfc="none", mec="orange", ms=9, label="paper v*")
            a.set(xlabel="v1", ylabel="v2", title=f"{what} cost, {title}")
            fig.colorbar(c, ax=a)
        axs[row, 0].legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(out / "cost_contours.png", dpi=120)
    plt.close(fig)
