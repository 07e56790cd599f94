"""Tutorial: the comparison table for a plant the toolbox has never seen.

A tilting platform with a state-dependent actuator gain, written here in CasADi:

    dx1/dt = x2
    dx2/dt = 2 sin(x1) - 0.4 x2 + (1 + 0.5 x1^2) a

The origin is unstable. The function ``benchmark()`` below returns a
``comparisons.Benchmark`` (plant, cost, policy family, initial-state box, sizes);
that is all the engine needs. Run the default table from the command line,

    kncontrol compare docs/tutorials/benchmark_your_plant.py:benchmark --out results/platform

or, as this script does, from Python. Every default strategy is built from the
plant, the cost and the family: LQR, NMPC (native CasADi and do-mpc), linear
MPC, KN and open-loop synthesis, Koopman MPC and the peers' pipelines (SINDy,
EDMDc, direct policy search).

Run from the repository root:  python docs/tutorials/benchmark_your_plant.py [--out DIR]
It prints one "name: value" line per result (tests/test_docs.py reads them) and
takes about 30 s on a 2-core machine.
"""
import argparse
import tempfile
import time
import warnings

import casadi as ca
import numpy as np

from kncontrol import Plant, PolicyFamily, QuadraticCost
from kncontrol.control import lqr_gain
from comparisons import Benchmark, compare


def benchmark() -> Benchmark:
    """The tilting platform as a benchmark: everything the comparison table needs."""
    # --- the plant: a CasADi vector field, zero-order hold by RK4 --------------
    x, a = ca.SX.sym("x", 2), ca.SX.sym("a")
    rhs = ca.vertcat(x[1], 2 * ca.sin(x[0]) - 0.4 * x[1] + (1 + 0.5 * x[0] ** 2) * a)
    plant = Plant.continuous(x, a, rhs, dt=0.05, x_bounds=[(-0.8, 0.8), (-2.0, 2.0)], a_bounds=(-6.0, 6.0),
                             name="platform", substeps=2)
    # --- the cost: its horizon is the MPC and synthesis horizon -----------------
    cost = QuadraticCost.create(2, 1, Q=1.0, R=0.1, Qf=5.0, horizon=30)
    # --- the family: saturated linear laws in a box about the LQR gain ----------
    K, _, _ = lqr_gain(plant, cost.Q, cost.R, kind="discrete")
    v0 = -K.ravel()
    family = PolicyFamily.linear(2, np.column_stack([v0 - 0.5 * np.abs(v0), v0 + 0.5 * np.abs(v0)]),
                                 name="gain", saturation=[(-6.0, 6.0)])
    # --- the orbits: 8 initial states in a box inside X, 60 steps; m snapshots per learned model --
    return Benchmark(plant, cost, {"gain": family}, x0_box=[(-0.5, 0.5), (-1.0, 1.0)], orbits=8, steps=60,
                     m=1000, description="tilting platform, state-dependent actuator gain")


def report(name, value, fmt="{:.6g}"):
    """One result per line, "name: value"."""
    if isinstance(value, (list, tuple, np.ndarray)):
        text = "[" + ", ".join(fmt.format(float(v)) for v in np.ravel(value)) + "]"
    else:
        text = fmt.format(value) if isinstance(value, (float, np.floating)) else str(value)
    print(f"{name}: {text}")


def hand_lqr_cost(bench, X0, steps):
    """The discrete LQR row by hand: python-control's gain, clip, step; sum over t = 0..steps."""
    import control

    lin = bench.plant.linearize()
    K, _, _ = control.dlqr(lin.A, lin.B, bench.cost.Q, bench.cost.R)
    costs = []
    for x in X0:
        c = 0.0
        for _ in range(steps + 1):
            u = bench.plant.clip_actions(-(np.asarray(K) @ x))
            c += x @ bench.cost.Q @ x + u @ bench.cost.R @ u
            x = bench.plant.step(x, u)
        costs.append(c)
    return float(np.exp(np.mean(np.log(costs))))


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="output folder (default: a temporary folder)")
    args = ap.parse_args()
    out = args.out or tempfile.mkdtemp(prefix="platform-")
    t0 = time.perf_counter()
    bench = benchmark()
    report("benchmark", bench.summary())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")            # TrustWarnings are in the table's rows: status warn
        res = compare(bench, out=out, workers=2, progress=False)
    report("output folder", args.out or "a temporary folder (--out DIR keeps it)")
    report("rows", len(res.rows))
    report("failed rows", sum(r.status == "failed" for r in res.rows))
    report("skipped rows", sum(r.status == "skipped" for r in res.rows))
    report("warn rows", ", ".join(r.key for r in res.rows if r.status == "warn") or "none")
    for r in res.rows:
        report(f"cost, {r.key}", r.cost, "{:.5f}")
        report(f"regret, {r.key}", r.regret, "{:.3e}")
        report(f"time per step (ms), {r.key}", None if r.time_per_step_s is None else 1e3 * r.time_per_step_s,
               "{:.3g}")
    best = min((r for r in res.rows if r.cost is not None), key=lambda r: r.cost)
    report("cheapest row", best.key)
    report("v* (KN synthesis)", res.row("kn_synthesis_gain").params, "{:.4f}")
    report("best law of the family", res.artefacts["best_gain"]["params"], "{:.4f}")
    report("hand-simulated cost, lqr_discrete", hand_lqr_cost(bench, res.initial_states, bench.steps), "{:.5f}")
    report("data, sindy_tuned", res.row("sindy_tuned").data)
    report("data, direct_cma", res.row("direct_cma").data)
    report("total seconds", time.perf_counter() - t0, "{:.1f}")
