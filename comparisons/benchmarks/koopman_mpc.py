"""Koopman MPC on the learned input–state model: fast SQP against a converged IPOPT solve.

Usage (from the repository root)::

    python comparisons/benchmarks/koopman_mpc.py            # table
    python comparisons/benchmarks/koopman_mpc.py --json     # one JSON object
    python comparisons/benchmarks/koopman_mpc.py --kernel radial --m 500
    python comparisons/benchmarks/koopman_mpc.py --reduced-only --json   # part C only

Setup (paper §5.3): CSTR sampled at 0.2 (RK4, 4 substeps), ``m`` open-loop
Sobol snapshots (seed 0), :class:`~kncontrol.InputStateKoopman` with default
(leave-one-out) scales, stage cost ``|x|^2 + a^2``, terminal ``3 |x|^2``,
horizon 25, action box [-1, 1], the lifted formulation (the operator
recursion on RKHS coefficients).

Two controllers solve the same problem on the same model:

- ours: :class:`~kncontrol.control.KoopmanMPC` defaults (real-time
  Gauss–Newton SQP, condensed, exact derivatives of the recursion);
- reference: ``solver="ipopt"``, single shooting in CasADi, exact Hessian by
  AD, ``tol = 1e-8`` (the objective itself is only accurate to about 1e-11),
  at most ``--ref-max-iter`` (60) iterations, warm-started with the shifted
  plan and multipliers.

Part A (the required comparison): from the same initial states, a few MPC
steps of each controller in its own closed loop on the true plant; reported
are the time per step of each, their ratio, the closed-loop cost
``sum_{k<S} (|x_k|^2 + a_k^2) + |x_S|^2`` and its relative difference, and
the largest difference of the applied actions.

Part B (``--orbits``, default 1): full 50-step orbits of ours against our own
SQP run to convergence (exact Hessian, ``tol = 1e-10``; it agrees with IPOPT
to 1e-9 in the tests and is much faster than IPOPT), with the paper's
orbit cost ``sum_{t=0}^{50} (|x_t|^2 + a_t^2)``.

Part C (``--reduced-orbits``, default 2): the reduced propagator (``propagator="reduced"``, the
balanced truncation of the lifted recursion with its condensed QP in OSQP) against the full one
(the defaults above), both real-time iterations, in the same run on the same ``steps``-step orbits:
time per step of each and their ratio, the orbit costs' relative difference, the order kept, and
the one-off time of the reduction. ``--reduced-only`` runs part C alone.

BLAS runs on one thread in our controller (``blas_threads=1``): on this
shared 2-core machine that is several times faster than two threads for the
memory-bound matrix–vector products. The default run takes about 4 minutes,
most of it in IPOPT.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

try:
    import kncontrol  # noqa: F401
    import models  # noqa: F401
except ImportError:  # run from a checkout without installation
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from kncontrol import InputStateKoopman, QuadraticCost, sample_open_loop  # noqa: E402
from kncontrol.control.koopman_mpc import KoopmanMPC  # noqa: E402
from kncontrol.kernels import LinearRadialKernel, RadialKernel  # noqa: E402
from models import cstr  # noqa: E402


class _Timed:
    """Records the process CPU time of each call (wall time is in ``controller.stats``)."""

    def __init__(self, controller):
        self.controller, self.cpu = controller, []

    def __call__(self, x):
        t0 = time.process_time()
        a = self.controller(x)
        self.cpu.append(time.process_time() - t0)
        return a


def closed_loop(plant, controller, x0, steps, cpu=None):
    """States ``(steps + 1, 2)``, actions ``(steps, 1)`` and per-call wall times of one orbit."""
    controller.reset()
    timed = _Timed(controller)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")           # the plant warns when a state leaves its box
        res = plant.simulate(x0, timed, steps, on_error="record")
    if cpu is not None:
        cpu += timed.cpu
    times = [r["time_s"] for r in controller.stats]
    return res.states[0], res.actions[0], times


def short_cost(xs, us):
    return float(np.sum(xs[:-1] ** 2) + np.sum(us ** 2) + np.sum(xs[-1] ** 2))


def orbit_cost(plant, controller, xs, us):
    """The paper's ``sum_{t=0}^{T} (|x_t|^2 + a_t^2)``, ``a_T`` the controller's answer at ``x_T``."""
    aT = plant.clip_actions(np.asarray(controller(xs[-1]), float).reshape(1, -1))[0]
    return float(np.sum(xs ** 2) + np.sum(us ** 2) + np.sum(aT ** 2))


def reduced_part(plant, model, cost, fast, X0, steps, hankel_tol, say):
    """Part C: reduced against full propagator on the same orbits, timed in the same run."""
    t0 = time.perf_counter()
    red = KoopmanMPC(model, cost, plant=plant, propagator="reduced", hankel_tol=hankel_tol)
    build_s = time.perf_counter() - t0
    out = {"full_times": [], "reduced_times": [], "full_cpu": [], "reduced_cpu": [], "costs": [], "cost_rel_diff": []}
    for x0 in X0:
        costs = []
        for key, ctrl in (("full", fast), ("reduced", red)):
            cpu = []
            xs, us, t = closed_loop(plant, ctrl, x0, steps, cpu)
            costs.append(orbit_cost(plant, ctrl, xs, us))
            out[f"{key}_times"] += t
            out[f"{key}_cpu"] += cpu
        out["costs"].append(costs)
        out["cost_rel_diff"].append(abs(costs[1] - costs[0]) / costs[0])
        say(f"part C, x0 = {np.round(x0, 3).tolist()}: orbit cost {costs[0]:.6f} (full) vs {costs[1]:.6f} (reduced), "
            f"{np.median(out['full_times'][-steps:]) * 1e3:.1f} vs {np.median(out['reduced_times'][-steps:]) * 1e3:.2f} "
            "ms/step")
    tf, tr = float(np.median(out["full_times"])), float(np.median(out["reduced_times"]))
    R, pb = red.reduction, red.engine.problem
    return {"order": int(R.order), "m": int(R.V.shape[0]), "action_terms": int(pb.q), "hankel_tol": float(hankel_tol),
            "neglected_hankel_share": float(R.neglected), "build_s": build_s,
            "full_time_per_step_s": tf, "reduced_time_per_step_s": tr, "speedup": tf / tr,
            "full_cpu_per_step_s": float(np.median(out["full_cpu"])),
            "reduced_cpu_per_step_s": float(np.median(out["reduced_cpu"])),
            "orbit_costs": out["costs"], "cost_rel_diff": float(max(out["cost_rel_diff"])),
            "reduced_failures": int(red.failures), "orbits": int(len(X0)), "steps": int(steps)}


def benchmark(kernel="linear-radial", m=1000, horizon=25, ref_orbits=1, ref_steps=2, orbits=1, steps=50,
              seed=0, ref_max_iter=60, progress=None, reduced_orbits=2, reduced_only=False, hankel_tol=1e-5):
    say = progress or (lambda *a: None)
    plant = cstr.plant()
    cost = QuadraticCost.create(2, 1, Q=1.0, R=1.0, Qf=3.0, horizon=horizon)
    t0 = time.perf_counter()
    data = sample_open_loop(plant, m, method="sobol", seed=seed)
    sk = LinearRadialKernel(k=2) if kernel == "linear-radial" else RadialKernel(k=2)
    model = InputStateKoopman(state_kernel=sk).fit(data)
    fit_s = time.perf_counter() - t0
    say(f"fit: m = {model.n_samples_}, {fit_s:.1f} s, condition number {model.fit_info_.condition_number:.2e}")
    fast = KoopmanMPC(model, cost, plant=plant)
    rng = np.random.default_rng(seed)
    X0 = rng.uniform(-0.25, 0.25, (max(ref_orbits, orbits, reduced_orbits), 2))
    C = reduced_part(plant, model, cost, fast, X0[:reduced_orbits], steps, hankel_tol, say) if reduced_orbits else None
    if reduced_only:
        return {"kernel": kernel, "m": int(model.n_samples_), "horizon": horizon, "fit_s": fit_s,
                "load_average_1min": float(os.getloadavg()[0]), "reduced": C}

    # ---- part A: ours against IPOPT, a few steps each, same initial states
    t0 = time.perf_counter()
    ref = KoopmanMPC(model, cost, plant=plant, solver="ipopt", tol=1e-8, max_iter=ref_max_iter)
    ref_setup_s = time.perf_counter() - t0
    A = {"fast_times": [], "ref_times": [], "cost_rel_diff": [], "action_diff": [], "ref_iterations": [],
         "ref_status": []}
    cpu = []
    for x0 in X0[:ref_orbits]:
        xs_f, us_f, t_f = closed_loop(plant, fast, x0, ref_steps, cpu)
        xs_r, us_r, t_r = closed_loop(plant, ref, x0, ref_steps)
        Jf, Jr = short_cost(xs_f, us_f), short_cost(xs_r, us_r)
        A["fast_times"] += t_f
        A["ref_times"] += t_r
        A["cost_rel_diff"].append(abs(Jf - Jr) / Jr)
        A["action_diff"].append(float(np.abs(us_f - us_r).max()))
        A["ref_iterations"] += [r["iterations"] for r in ref.stats]
        A["ref_status"] += [r["status"] for r in ref.stats]
        say(f"part A, x0 = {np.round(x0, 3).tolist()}: cost {Jf:.6f} (ours) vs {Jr:.6f} (IPOPT), "
            f"max |da| {A['action_diff'][-1]:.1e}, IPOPT {np.mean(t_r):.1f} s/step")

    # ---- part B: full orbits, ours against our converged SQP
    B = {"fast_times": [], "cost_rel_diff": [], "costs": [], "conv_times": []}
    if orbits:
        conv = KoopmanMPC(model, cost, plant=plant, hessian="exact", max_iter=50, cold_max_iter=50, tol=1e-10)
        for x0 in X0[:orbits]:
            xs_f, us_f, t_f = closed_loop(plant, fast, x0, steps, cpu)
            Jf = orbit_cost(plant, fast, xs_f, us_f)
            xs_c, us_c, t_c = closed_loop(plant, conv, x0, steps)
            Jc = orbit_cost(plant, conv, xs_c, us_c)
            B["fast_times"] += t_f
            B["conv_times"] += t_c
            B["costs"].append((Jf, Jc))
            B["cost_rel_diff"].append(abs(Jf - Jc) / Jc)
            say(f"part B, x0 = {np.round(x0, 3).tolist()}: orbit cost {Jf:.6f} (ours) vs {Jc:.6f} (converged), "
                f"{np.median(t_f) * 1e3:.1f} ms/step")
    all_fast = np.array(A["fast_times"] + B["fast_times"])
    t_fast, t_ref = float(np.median(all_fast)), float(np.median(A["ref_times"]))
    return {
        "kernel": kernel, "m": int(model.n_samples_), "horizon": horizon, "fit_s": fit_s,
        "time_per_step_s": t_fast,
        "time_per_step_mean_s": float(all_fast.mean()),
        "time_per_step_max_s": float(all_fast.max()),
        "cpu_time_per_step_s": float(np.median(cpu)),
        "load_average_1min": float(os.getloadavg()[0]),
        "reference_time_per_step_s": t_ref,
        "reference_setup_s": ref_setup_s,
        "speedup": t_ref / t_fast,
        "cost_rel_diff": float(max(A["cost_rel_diff"])),
        "max_action_diff": float(max(A["action_diff"])),
        "reference_iterations_mean": float(np.mean(A["ref_iterations"])),
        "reference_status": sorted(set(A["ref_status"])),
        "orbit_cost_rel_diff": float(max(B["cost_rel_diff"])) if B["cost_rel_diff"] else None,
        "orbit_costs": B["costs"],
        "converged_time_per_step_s": float(np.median(B["conv_times"])) if B["conv_times"] else None,
        "ref_orbits": ref_orbits, "ref_steps": ref_steps, "orbits": orbits, "steps": steps,
        "paper_time_per_step_s": {"radial": 155.0, "linear-radial": 195.0},
        "reduced": C,
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--kernel", choices=("linear-radial", "radial"), default="linear-radial")
    ap.add_argument("--m", type=int, default=1000, help="open-loop snapshots (default 1000)")
    ap.add_argument("--horizon", type=int, default=25)
    ap.add_argument("--ref-orbits", type=int, default=1, help="initial states compared with IPOPT")
    ap.add_argument("--ref-steps", type=int, default=2, help="MPC steps per IPOPT comparison")
    ap.add_argument("--orbits", type=int, default=1, help="50-step orbits against the converged SQP (0: skip)")
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ref-max-iter", type=int, default=60,
                    help="IPOPT iteration limit (its objective noise can keep it from meeting tol)")
    ap.add_argument("--reduced-orbits", type=int, default=2, help="orbits of part C, reduced vs full (0: skip)")
    ap.add_argument("--reduced-only", action="store_true", help="run part C only")
    ap.add_argument("--hankel-tol", type=float, default=1e-5, help="the reduction's budget (KoopmanMPC hankel_tol)")
    args = ap.parse_args(argv)
    say = None if args.json else (lambda *a: print(*a, flush=True))
    out = benchmark(args.kernel, args.m, args.horizon, args.ref_orbits, args.ref_steps, args.orbits, args.steps,
                    args.seed, args.ref_max_iter, progress=say, reduced_orbits=args.reduced_orbits,
                    reduced_only=args.reduced_only, hankel_tol=args.hankel_tol)
    if args.json:
        print(json.dumps(out))
        return
    C = out["reduced"]
    if C is not None:
        print()
        print(f"Reduced vs full propagator, CSTR, {args.kernel} kernel, m = {out['m']}, {C['orbits']} orbits x "
              f"{C['steps']} steps (same run)")
        print(f"  full propagator           {C['full_time_per_step_s'] * 1e3:9.2f} ms/step  "
              f"(CPU {C['full_cpu_per_step_s'] * 1e3:.2f} ms)")
        print(f"  reduced, order {C['order']:4d} of {C['m']} {C['reduced_time_per_step_s'] * 1e3:7.2f} ms/step  "
              f"(CPU {C['reduced_cpu_per_step_s'] * 1e3:.2f} ms; {C['action_terms']} action terms; reduction "
              f"{C['build_s']:.1f} s once)")
        print(f"  ratio full / reduced      {C['speedup']:9.1f} x")
        print(f"  orbit cost rel. diff      {C['cost_rel_diff']:9.2e}  (neglected Hankel share "
              f"{C['neglected_hankel_share']:.1e}, budget {C['hankel_tol']:.0e})")
    if args.reduced_only:
        return
    paper = out["paper_time_per_step_s"][args.kernel]
    print()
    print(f"Koopman MPC, CSTR, {args.kernel} kernel, m = {out['m']}, horizon {out['horizon']} (lifted)")
    print(f"  ours (real-time GN-SQP)   {out['time_per_step_s'] * 1e3:9.1f} ms/step  "
          f"(mean {out['time_per_step_mean_s'] * 1e3:.1f}, max {out['time_per_step_max_s'] * 1e3:.1f}; "
          f"CPU {out['cpu_time_per_step_s'] * 1e3:.1f} ms; load average {out['load_average_1min']:.1f})")
    print(f"  IPOPT, exact Hessian      {out['reference_time_per_step_s']:9.1f} s/step   "
          f"({out['reference_iterations_mean']:.1f} iterations, {out['reference_status']})")
    print(f"  paper (do-mpc, 14 cores)  {paper:9.1f} s/step")
    print(f"  speedup over IPOPT        {out['speedup']:9.0f} x")
    print(f"  closed-loop cost, {args.ref_steps} steps: rel. diff {out['cost_rel_diff']:.2e}, "
          f"max |a - a_ref| {out['max_action_diff']:.1e}")
    if out["orbit_cost_rel_diff"] is not None:
        print(f"  {args.steps}-step orbit cost vs converged SQP: rel. diff {out['orbit_cost_rel_diff']:.2e} "
              f"(converged SQP {out['converged_time_per_step_s']:.2f} s/step)")


if __name__ == "__main__":
    main()
