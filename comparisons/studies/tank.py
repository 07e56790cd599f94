"""The liquid-storage-tank study of the paper's §4.3.

``kncontrol study tank --out DIR`` learns the Koopman–Nemytskii operator from
``m = 1000`` snapshots and measures, on an independent test sample: single-step
RMSE, the sector bound ``|x_hat+ - x+| <= c |x|``, multi-step errors for
``t = 2..64`` and the 24-step discounted (``gamma = 0.85``) cost prediction.
It runs two configurations: the paper's (Wendland ``k = 1``, scales by the
0.5-sparsity rule) and the toolbox default (``k = 2``, scales by leave-one-out).
"""
from __future__ import annotations

import time

import numpy as np

from kncontrol.systems.cost import QuadraticCost
from kncontrol.learning.diagnostics import cost_prediction_errors, multistep_errors, sector_bound, single_step_rmse
from kncontrol.kernels import LinearRadialKernel, RadialKernel
from kncontrol.learning.koopman_nemytskii import KoopmanNemytskii
from kncontrol.data.snapshots import sample_box, sample_snapshots
from comparisons.engine.outputs import environment, prepare_out, pyplot, write_json

PAPER = {"single_step_rmse": 9.16e-3, "sector_bound": 0.189, "m": 1000}
TIMES = (2, 4, 8, 16, 32, 64)


def configurations():
    return {
        "paper": KoopmanNemytskii(state_kernel=LinearRadialKernel(k=1), policy_kernel=RadialKernel(k=1),
                                  scales="sparsity", sparsity_target=0.5, regularization=1e-8),
        "default": KoopmanNemytskii(),
        # one-step leave-one-out favours the smallest regularisation, which can make
        # the 32-64-step recursion unstable on the tank; a floor of 1e-6 keeps it stable
        "default_reg_floor": KoopmanNemytskii(regularization_grid=(1e-6, 1e-4)),
    }


def run(out="results/tank", seed: int = 0, m: int = 1000, figures: bool = True, n_test: int = 1000,
        verbose: bool = True) -> dict:
    from models import tank

    t_start = time.perf_counter()
    out = prepare_out(out)
    plant, family = tank.plant(), tank.policy_family()
    train = sample_snapshots(plant, family, m, method="uniform", seed=seed)
    test = sample_snapshots(plant, family, n_test, method="uniform", seed=seed + 1)
    cost = QuadraticCost.create(1, 1, Q=1.0, R=1.0, Qf=0.0, horizon=25, discount=0.85)
    xg = np.linspace(-2, 2, 41)[:, None]
    vg = np.linspace(-1, 1, 21)[:, None]
    metrics = {"paper": PAPER, "m": m, "n_test": n_test, "seed": seed,
               "cost": "sum_{t=0}^{24} 0.85^t (x_t^2 + a_t^2)", "configurations": {}}
    models = {}
    for name, model in configurations().items():
        t0 = time.perf_counter()
        model.fit(train, family=family)
        fit_s = time.perf_counter() - t0
        sb = sector_bound(model, test)
        X0 = test.x[:200]
        V0 = test.v[:200]
        ms = multistep_errors(model, plant, family, X0, V0, TIMES)
        x0n = np.abs(X0[:, 0])
        multi = {str(t): {"max_error": float(e.max()), "rmse": float(np.sqrt(np.mean(e ** 2))),
                          "max_ratio_to_initial_state": float(np.max(e[x0n > 1e-3] / x0n[x0n > 1e-3]))}
                 for t, e in ms.items()}
        cp = cost_prediction_errors(model, plant, family, cost, vg, xg)
        info = model.fit_info_
        metrics["configurations"][name] = {
            "single_step_rmse": single_step_rmse(model, test),
            "sector_bound_max": sb.max, "sector_bound_p99": sb.quantile,
            "multistep": multi,
            "cost_prediction": {k: cp[k] for k in ("max_abs_error", "rmse", "max_rel_error")},
            "kernels": {"state": model.state_kernel_.to_dict(), "policy": model.policy_kernel_.to_dict()},
            "regularization": info.regularization, "gram_sparsity": info.gram_sparsity,
            "condition_number": info.condition_number, "fit_seconds": fit_s,
        }
        models[name] = (model, ms, cp, X0, V0)
        if verbose:
            c = metrics["configurations"][name]
            print(f"[tank/{name}] RMSE {c['single_step_rmse']:.3e}  sector max {c['sector_bound_max']:.3f} "
                  f"p99 {c['sector_bound_p99']:.3f}  cost max rel err {c['cost_prediction']['max_rel_error']:.2e}  "
                  f"(fit {fit_s:.1f} s)")
    # headline keys (the default configuration) for scripts
    d = metrics["configurations"]["default"]
    metrics.update({"single_step_rmse": d["single_step_rmse"], "sector_bound_max": d["sector_bound_max"],
                    "sector_bound_p99": d["sector_bound_p99"], "multistep": d["multistep"],
                    "cost_prediction": d["cost_prediction"]})
    metrics["environment"] = environment()
    metrics["seconds"] = time.perf_counter() - t_start
    if figures:
        _figures(out, plant, family, train, test, models, xg, vg)
    write_json(out / "metrics.json", metrics)
    if verbose:
        print(f"[tank] wrote {out / 'metrics.json'} in {metrics['seconds']:.1f} s")
    return metrics


def _figures(out, plant, family, train, test, models, xg, vg):
    plt = pyplot()
    model, ms, cp, X0, V0 = models["default"]
    pred = model.predict(test.x, test.v)
    err = pred[:, 0] - test.y[:, 0]
    fig, ax = plt.subplots(2, 2, figsize=(10, 8))
    ax[0, 0].scatter(train.x[:, 0], train.v[:, 0], s=3, label="training", alpha=0.6)
    ax[0, 0].scatter(test.x[:, 0], test.v[:, 0], s=3, label="testing", alpha=0.6)
    ax[0, 0].set(xlabel="x", ylabel="v", title="data points")
    ax[0, 0].legend(loc="upper right", fontsize=8)
    ax[0, 1].scatter(test.y[:, 0], pred[:, 0], s=3)
    ax[0, 1].plot([-2.2, 2.2], [-2.2, 2.2], "k--", lw=0.8)
    ax[0, 1].set(xlabel="true x+", ylabel="predicted x+", title="one-step prediction")
    ax[1, 0].scatter(test.x[:, 0], err, s=3, c=test.v[:, 0], cmap="viridis")
    ax[1, 0].set(xlabel="x", ylabel="x_hat+ - x+", title="prediction error")
    sb = sector_bound(model, test)
    ax[1, 1].scatter(np.abs(test.x[:, 0]), np.abs(err) + 1e-300, s=3, c=test.v[:, 0], cmap="viridis")
    xs = np.linspace(1e-3, 2, 50)
    ax[1, 1].plot(xs, sb.max * xs, "r--", lw=1, label=f"|x_hat+ - x+| = {sb.max:.3g} |x|")
    ax[1, 1].set(xscale="log", yscale="log", xlabel="|x|", ylabel="|x_hat+ - x+|", title="error vs |x| (log)")
    ax[1, 1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "single_step.png", dpi=120)
    plt.close(fig)

    fig, axs = plt.subplots(2, 3, figsize=(12, 7), sharex=True)
    for a, t in zip(axs.ravel(), TIMES):
        sc = a.scatter(np.abs(X0[:, 0]), ms[t], s=4, c=V0[:, 0], cmap="viridis", vmin=-1, vmax=1)
        a.set(title=f"t = {t}", xlabel="|x_0|", ylabel="|x_hat_t - x_t|")
    fig.colorbar(sc, ax=axs, label="v")
    fig.savefig(out / "multi_step.png", dpi=120)
    plt.close(fig)

    fig, axs = plt.subplots(1, 3, figsize=(14, 4))
    Xg, Vg = np.meshgrid(xg[:, 0], vg[:, 0])
    levels = np.linspace(0, max(cp["true"].max(), cp["predicted"].max()), 21)
    for a, Z, title in ((axs[0], cp["true"], "true cost"), (axs[1], cp["predicted"], "predicted cost")):
        c = a.contourf(Xg, Vg, Z, levels=levels, cmap="viridis")
        a.set(xlabel="x_0", ylabel="v", title=title)
        fig.colorbar(c, ax=a)
    c = axs[2].contourf(Xg, Vg, cp["predicted"] - cp["true"], 21, cmap="RdBu_r")
    axs[2].set(xlabel="x_0", ylabel="v", title="predicted - true")
    fig.colorbar(c, ax=axs[2])
    fig.tight_layout()
    fig.savefig(out / "cost_surfaces.png", dpi=120)
    plt.close(fig)
