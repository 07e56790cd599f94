"""NMPC baselines on the CSTR: do-mpc (the paper's setup) against the native CasADi backend.

Usage (from the repository root)::

    python comparisons/benchmarks/mpc.py            # side-by-side table
    python comparisons/benchmarks/mpc.py --json     # one JSON object
    python comparisons/benchmarks/mpc.py --study    # NMPC vs LQR study (docs/nmpc_vs_lqr.md)

Setup (paper §5.3): CSTR sampled at 0.2 (RK4, 4 substeps), stage cost
``|x|^2 + a^2``, terminal ``3 |x|^2``, horizon 25, action box [-1, 1], initial
states uniform in [-0.25, 0.25]^2 from a seeded generator. The closed-loop
cost of an orbit is ``sum_{t=0}^{50} (|x_t|^2 + a_t^2)``, where ``a_50`` is the
controller's answer at ``x_50``; costs are aggregated by geometric mean over
orbits, times per step by the median over all calls. The controllers are
interleaved orbit by orbit so that both see the same machine load.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

try:
    import kncontrol  # noqa: F401
    import models  # noqa: F401
except ImportError:  # run from a checkout without installation
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from kncontrol import QuadraticCost  # noqa: E402
from kncontrol.control import LinearMPC, MPCController, NonlinearMPC, lqr, lqr_gain  # noqa: E402
from models import cstr  # noqa: E402
from comparisons.engine.registry import BENCHMARKS  # noqa: E402


def closed_loop(plant, controller, x0, steps):
    """States, actions (including the final ``a_T``) and the paper's cost of one orbit."""
    if hasattr(controller, "reset"):
        controller.reset()
    res = plant.simulate(x0, controller, steps, on_error="record")
    xs, acts = res.states[0], res.actions[0]
    aT = np.asarray(controller(xs[-1]), float).reshape(-1)
    aT = plant.clip_actions(aT[None])[0]
    acts = np.vstack([acts, aT])
    cost = float(np.sum(xs ** 2) + np.sum(acts ** 2))
    return xs, acts, cost


def geomean(v):
    return float(np.exp(np.mean(np.log(np.asarray(v, float)))))


def run(controllers: dict, plant, X0, steps):
    """Interleaved closed loops; per controller: costs, per-call wall and CPU times, summaries."""
    out = {k: {"costs": [], "times": [], "cpu": [], "failures": 0, "iterations": []} for k in controllers}
    for x0 in X0:
        for key, c in controllers.items():
            cpu0 = time.process_time()
            _, _, J = closed_loop(plant, c, x0, steps)
            cpu = time.process_time() - cpu0
            o = out[key]
            o["costs"].append(J)
            if isinstance(c, MPCController):            # solver statistics: the MPCs record every solve
                o["times"] += [r["time_s"] for r in c.stats]
                o["iterations"] += [r["iterations"] for r in c.stats]
                o["failures"] += c.stats.failures
                o["cpu"].append(cpu / len(c.stats))
    return out


def benchmark(n_orbits=4, steps=50, horizon=25, seed=0, jit=False, extra=True):
    plant = cstr.plant()
    cost = QuadraticCost.create(2, 1, Q=1.0, R=1.0, Qf=3.0, horizon=horizon)
    from kncontrol.control.nmpc_dompc import import_do_mpc

    t0 = time.perf_counter()
    import_do_mpc()  # several seconds, once per process: not part of the setup time
    t_import = time.perf_counter() - t0
    t0 = time.perf_counter()
    dompc = NonlinearMPC(plant, cost, backend="do-mpc")
    t_dompc = time.perf_counter() - t0
    t0 = time.perf_counter()
    native = NonlinearMPC(plant, cost, backend="casadi", jit=jit)
    t_native = time.perf_counter() - t0
    ctrls = {"do-mpc": dompc, "casadi": native}
    if extra:
        ctrls["casadi-ipopt"] = NonlinearMPC(plant, cost, backend="casadi", solver="ipopt")
        ctrls["linear-mpc"] = LinearMPC(plant, cost)
        ctrls["lqr"] = lqr(plant)
    # warm-up call (imports, first factorisations) outside the measurement
    for c in ctrls.values():
        c(np.array([0.01, 0.01]))
    X0 = BENCHMARKS["cstr"].initial_states(n_orbits, seed)
    res = run(ctrls, plant, X0, steps)
    g = {k: geomean(v["costs"]) for k, v in res.items()}
    med = {k: float(np.median(v["times"])) if v["times"] else float("nan") for k, v in res.items()}
    cpu = {k: float(np.median(v["cpu"])) if v["cpu"] else float("nan") for k, v in res.items()}
    per_orbit = np.abs(np.array(res["casadi"]["costs"]) / np.array(res["do-mpc"]["costs"]) - 1)
    summary = {
        "do_mpc_time_per_step_s": med["do-mpc"],
        "casadi_time_per_step_s": med["casadi"],
        "speedup": med["do-mpc"] / med["casadi"],
        "cost_rel_diff": abs(g["casadi"] / g["do-mpc"] - 1),
        "speedup_cpu": cpu["do-mpc"] / cpu["casadi"],
        "cost_rel_diff_max_orbit": float(per_orbit.max()),
        "do_mpc_cost_geomean": g["do-mpc"],
        "casadi_cost_geomean": g["casadi"],
        "do_mpc_cpu_per_step_s": cpu["do-mpc"],
        "casadi_cpu_per_step_s": cpu["casadi"],
        "do_mpc_import_s": t_import,
        "do_mpc_setup_s": t_dompc,
        "casadi_setup_s": t_native,
        "do_mpc_failures": res["do-mpc"]["failures"],
        "casadi_failures": res["casadi"]["failures"],
        "casadi_iterations_mean": float(np.mean(res["casadi"]["iterations"])),
        "do_mpc_iterations_mean": float(np.mean(res["do-mpc"]["iterations"])),
        "n_orbits": n_orbits, "steps": steps, "horizon": horizon, "seed": seed, "jit": jit,
        "casadi_solver": "sqp (Gauss-Newton, OSQP)",
        "do_mpc_discretisation": "radau collocation, degree 2, 1 element per step",
    }
    if extra:
        for k in ("casadi-ipopt", "linear-mpc", "lqr"):
            summary[f"{k.replace('-', '_')}_cost_geomean"] = g[k]
            if k != "lqr":
                summary[f"{k.replace('-', '_')}_time_per_step_s"] = med[k]
    return summary, res


# --------------------------------------------------------------- the study
def study(n_orbits=12, steps=50, seed=1):
    """Closed-loop costs of NMPC variants against LQR (docs/nmpc_vs_lqr.md)."""
    plant = cstr.plant()
    X0 = BENCHMARKS["cstr"].initial_states(n_orbits, seed)
    S = lqr_gain(plant, 1.0, 1.0, kind="discrete")[1]
    rows = []
    ref = {}

    def add(label, ctrl):
        times, fails = [], 0
        costs = []
        for x0 in X0:
            costs.append(closed_loop(plant, ctrl, x0, steps)[2])
            if hasattr(ctrl, "stats"):
                times += [r["time_s"] for r in ctrl.stats]
                fails += ctrl.failures
        G = geomean(costs)
        if label.startswith("LQR, continuous"):
            ref["lqr"] = G
        ratio = G / ref.get("lqr", float("nan"))
        t = float(np.median(times)) * 1e3 if times else float("nan")
        rows.append((label, G, ratio, t, fails))
        print(f"| {label} | {G:.6f} | {ratio:.4f} | {t:.2f} | {fails} |", flush=True)

    print(f"{n_orbits} orbits, seed {seed}, x0 uniform in [-0.25, 0.25]^2, {steps} steps; "
          "cost = geometric mean of sum_(t=0..50) |x_t|^2 + a_t^2\n")
    print("| controller | cost | cost / LQR | median time per step (ms) | failed solves |\n"
          "|---|---|---|---|---|")

    class Zero:
        name = "zero"

        def __call__(self, x):
            return np.zeros(1)

    add("LQR, continuous-time gain (paper)", lqr(plant))
    add("no control (a = 0)", Zero())
    add("LQR, discrete-time gain", lqr(plant, kind="discrete"))

    def cost(N, Qf):
        return QuadraticCost.create(2, 1, Q=1.0, R=1.0, Qf=Qf, horizon=N)

    add("NMPC do-mpc, N=25, Qf=3I (paper setup)", NonlinearMPC(plant, cost(25, 3.0), backend="do-mpc"))
    add("NMPC do-mpc, N=25, Qf=3I, zero initial guess",
        NonlinearMPC(plant, cost(25, 3.0), backend="do-mpc", initial_guess="zero"))
    add("NMPC casadi, N=25, Qf=3I", NonlinearMPC(plant, cost(25, 3.0)))
    add("NMPC casadi, N=25, Qf=3I, cold start every step from a = 0",
        NonlinearMPC(plant, cost(25, 3.0), initial_guess="zero", warm_start=False))
    add("linear MPC (OSQP), N=25, Qf=3I", LinearMPC(plant, cost(25, 3.0)))
    for N in (1, 2, 5, 10, 25, 50):
        for label, Qf in (("0", 0.0), ("3I", 3.0), ("S (DARE)", S)):
            add(f"NMPC casadi, N={N}, Qf={label}", NonlinearMPC(plant, cost(N, Qf)))
    # a model with the wrong sampling time: the NMPC predicts with dt = 1 while the plant steps 0.2
    import casadi as ca
    from kncontrol import Plant

    x, a = ca.SX.sym("x", 2), ca.SX.sym("a")
    wrong = Plant.continuous(x, a, cstr.rhs(x, a), 1.0, cstr.X_BOUNDS, cstr.A_BOUNDS, name="cstr-dt1",
                             substeps=20)

    add("NMPC casadi, N=25, Qf=3I, model sampled at dt = 1 (mismatch)",
        NonlinearMPC(wrong, cost(25, 3.0)))
    # an unconverged solver: IPOPT stopped after k iterations, its iterate applied as is
    for k in (1, 2, 3):
        add(f"NMPC casadi-ipopt, N=25, Qf=3I, max_iter={k}, iterate applied",
            _AcceptInexact(plant, cost(25, 3.0), max_iter=k))
    # what it takes to lose to LQR by the paper's factor: setup errors, not local minima
    add("NMPC casadi, N=25, Qf=3I, action applied one step late",
        _Wrapped(NonlinearMPC(plant, cost(25, 3.0)), delay=True))
    add("NMPC casadi, N=25, Qf=3I, action multiplied by 5", _Wrapped(NonlinearMPC(plant, cost(25, 3.0)), gain=5.0))
    add("NMPC casadi, N=25, Qf=3I, action with flipped sign",
        _Wrapped(NonlinearMPC(plant, cost(25, 3.0)), gain=-1.0))
    multistart(plant, cost(25, 3.0), X0, seed)
    return rows


class _Wrapped:
    """A deliberately mis-applied controller: ``gain * a``, optionally one step late."""

    def __init__(self, inner, gain=1.0, delay=False):
        self.inner, self.gain, self.delay = inner, gain, delay
        self.prev = None

    @property
    def stats(self):
        return self.inner.stats

    @property
    def failures(self):
        return self.inner.failures

    def reset(self):
        self.inner.reset()
        self.prev = None

    def __call__(self, x):
        a = self.gain * self.inner(x)
        if self.delay:
            a, self.prev = (np.zeros_like(a) if self.prev is None else self.prev), a
        return a


def multistart(plant, cost, X0, seed, n_starts=10):
    """Local minima? Solve the N=25 problem at each x0 from random initial guesses (IPOPT)."""
    mpc = NonlinearMPC(plant, cost, backend="casadi", solver="ipopt")
    rng = np.random.default_rng(seed + 100)
    N = cost.horizon
    dJ, da, fails, n = 0.0, 0.0, 0, 0
    for x0 in X0:
        ref = mpc.plan(x0)
        for i in range(n_starts):
            U = rng.uniform(-1, 1, (N, 1))
            if i % 2 == 0:  # a feasible start: the rollout of random actions
                Xg = np.empty((N + 1, 2))
                Xg[0] = x0
                for k in range(N):
                    Xg[k + 1] = mpc.model_step(Xg[k], U[k])
            else:  # an infeasible start: random shooting nodes in [-1, 1]^2
                Xg = rng.uniform(-1, 1, (N + 1, 2))
                Xg[0] = x0
            out = mpc.plan(x0, (Xg, U))
            n += 1
            if not out.success:
                fails += 1
                continue
            dJ = max(dJ, abs(out.objective / ref.objective - 1))
            da = max(da, float(np.abs(out.actions[0] - ref.actions[0]).max()))
    print(f"\nmulti-start (IPOPT, N={N}, Qf=3I): {n} solves from random guesses at the {len(X0)} initial "
          f"states, {fails} failed; max relative difference of the optimal value {dJ:.2e}, "
          f"max difference of the first action {da:.2e}")
    return dJ, da, fails


class _AcceptInexact(NonlinearMPC):
    """IPOPT NMPC that applies the last iterate even when IPOPT stopped early (no fallback)."""

    def __init__(self, plant, cost, max_iter):
        super().__init__(plant, cost, backend="casadi", solver="ipopt", max_iter=max_iter,
                         initial_guess="zero", warm_start=False)

    def _solve(self, x):
        out = super()._solve(x)
        out.success = bool(np.all(np.isfinite(out.actions)))
        return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--orbits", type=int, default=4)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--horizon", type=int, default=25)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jit", action="store_true", help="compile the CasADi model functions")
    ap.add_argument("--study", action="store_true", help="NMPC vs LQR study (12 orbits)")
    args = ap.parse_args(argv)
    if args.study:
        study(seed=args.seed if args.seed else 1)
        return 0
    summary, res = benchmark(args.orbits, args.steps, args.horizon, args.seed, args.jit, extra=not args.json)
    if args.json:
        print(json.dumps(summary))
        return 0
    print(f"CSTR, {args.orbits} orbits (seed {args.seed}), {args.steps} steps, horizon {args.horizon}, "
          "Q = I, R = 1, Qf = 3I\n")
    print("| controller | cost (geo. mean) | median time per step | failures |\n|---|---|---|---|")
    for k, v in res.items():
        t = np.median(v["times"]) * 1e3 if v["times"] else float("nan")
        print(f"| {k} | {geomean(v['costs']):.6f} | {t:.3f} ms | {v['failures']} |")
    print()
    for k in ("do_mpc_time_per_step_s", "casadi_time_per_step_s", "speedup", "cost_rel_diff",
              "do_mpc_cpu_per_step_s", "casadi_cpu_per_step_s"):
        print(f"{k} = {summary[k]:.4g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
