"""Every peer row on the CSTR: true closed-loop cost, regret, time per step, learning time, data.

Usage (from the repository root)::

    python -m comparisons.peers.cstr_table            # the table
    python -m comparisons.peers.cstr_table --budgets  # and direct search against its rollout budget

Setup: ``models.cstr`` (RK4, 4 substeps), family ``cstr.policy_family(2)``,
cost ``QuadraticCost.create(2, 1, Q=1, R=1, Qf=3, horizon=25)``, ``m = 1000``
snapshots ``sample_snapshots(plant, family, 1000, seed=0)``, 12 initial states
uniform in ``[-0.25, 0.25]^2`` (``default_rng(0)``). Every row is scored by the
true closed-loop cost over 50 steps, ``replace(cost, horizon=50)`` (``Qf`` at
``x_50``), averaged over the initial states, and its regret against
``best_in_family`` of that 50-step cost from the same states. The MPC rows
predict over 25 steps; the tuning rows (``sindy-tuned``, ``direct-*``) are
given the 50-step cost and the evaluation states themselves (their best case).
Times per step are medians over all controller calls (a batch call counts
as its time over the batch size).
"""
from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np

from kncontrol import QuadraticCost, best_in_family, regret, sample_snapshots
from kncontrol.control import NonlinearMPC, lqr
from models import cstr

from . import PEERS, fit_edmdc, fit_sindy
from ._common import initial_states

TUNING = ("sindy-tuned", "direct-tpe", "direct-cma")


def evaluate(plant, controller, X0, cost):
    """Mean true cost over the rows of ``X0`` and the median time per controller call."""
    if getattr(controller, "supports_batch", False):
        controller.reset() if hasattr(controller, "reset") else None
        res = plant.simulate(X0, controller, cost.horizon)
        return float(np.mean(cost.of_trajectory(res.states, res.actions))), float(np.median(res.compute_times))
    costs, times = [], []
    for x in X0:
        controller.reset()
        res = plant.simulate(x, controller, cost.horizon)
        costs.append(cost.of_trajectory(res.states, res.actions)[0])
        times.extend(res.compute_times.ravel())
    return float(np.mean(costs)), float(np.median(times))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--budgets", action="store_true", help="also direct search at 120 .. 12000 rollouts")
    args = ap.parse_args(argv)
    p, f = cstr.plant(), cstr.policy_family(2)
    cost = QuadraticCost.create(2, 1, Q=1, R=1, Qf=3, horizon=25)
    cost50 = replace(cost, horizon=50)
    s = sample_snapshots(p, f, 1000, seed=0)
    X0 = initial_states([(-0.25, 0.25), (-0.25, 0.25)], 12, 0)
    best = best_in_family(p, f, cost50, X0)
    print(f"best_in_family over 50 steps: v* = {np.round(best.params, 4).tolist()}, J* = {best.cost:.6f} "
          f"({best.n_rollouts} rollouts, {best.seconds:.1f} s)")
    rows = []
    for name, ctrl in (("lqr (true, continuous)", lqr(p)), ("lqr-discrete (true)", lqr(p, kind="discrete")),
                       ("nmpc-casadi (true model)", NonlinearMPC(p, cost))):
        J, tps = evaluate(p, ctrl, X0, cost50)
        rows.append((name, J, tps, 0.0, "the model"))
    sm, em = fit_sindy(p, s, seed=0), fit_edmdc(p, s, seed=0)
    print(f"fit_sindy: threshold {sm.threshold}, {sm.n_terms} terms, {sm.learn_s:.2f} s; fit_edmdc: alpha "
          f"{em.alpha}, {em.n_lifted} lifted states, residual at 0 {em.origin_residual:.1e}, {em.learn_s:.2f} s")
    for name, fn in PEERS.items():
        kw = {"x0": X0} if name in TUNING else {}
        if name.startswith("direct"):
            kw["budget"] = 2400
        else:
            kw["snapshots"] = s
        ctrl, info = fn(p, cost50 if name in TUNING else cost, f, seed=0, **kw)
        J, tps = evaluate(p, ctrl, X0, cost50)
        rows.append((name, J, tps, info["learn_s"], info["data"]))
    print(f"{'row':26s} {'J (50 steps)':>12s} {'regret':>9s} {'time/step':>11s} {'learn':>7s}  data")
    for name, J, tps, learn, data in rows:
        print(f"{name:26s} {J:12.6f} {100 * regret(J, best.cost):8.3f}% {1e6 * tps:9.1f}us {learn:6.2f}s  {data}")
    if args.budgets:
        for method in ("tpe", "cma"):
            for B in (120, 600, 2400, 12000):
                t0 = time.perf_counter()
                ctrl, info = PEERS[f"direct-{method}"](p, cost50, f, seed=0, x0=X0, budget=B)
                J, _ = evaluate(p, ctrl, X0, cost50)
                print(f"direct-{method} budget {B:6d}: {info['rollouts']:6d} rollouts used, J {J:.6f}, regret "
                      f"{100 * regret(J, best.cost):7.3f}%, {time.perf_counter() - t0:.2f} s")


if __name__ == "__main__":
    main()
