"""The CSTR benchmark: the paper's Table 1 (§5.3), its 11 rows and reference numbers, unchanged.

The rows, their names, learning tasks and settings are those of the CSTR job
before it became an engine; ``kncontrol compare cstr`` gives the same table
(apart from times). The relift rows come with ``--extended`` and the peers'
rows with ``--peers``.
"""
from __future__ import annotations

from functools import partial

from comparisons.engine.strategies import (OPEN_LOOP, CLOSED_LOOP, TRUE_MODEL, Strategy, build_explicit,
                                           build_koopman_mpc, build_linear_mpc, build_lqr, build_nmpc,
                                           needs_continuous, needs_do_mpc, peer_strategies)
from comparisons.engine.tasks import input_state_task, kn_task, ol_synthesis_task

__all__ = ["cstr_benchmark", "PAPER_TABLE", "PAPER_LQR_COST", "PAPER_PARAMS"]

# Paper Table 1 (cost: geometric mean over 12 orbits of sum_{t=0}^{50} |x_t|^2 + a_t^2; time per step)
PAPER_TABLE = {
    "nmpc_do_mpc": (0.236, 296e-3), "lqr": (0.065, 13.8e-6),
    "koopman_mpc_radial": (0.309, 155.0), "koopman_mpc_linear_radial": (0.028, 195.0),
    "ol_synthesis_2": (0.065, 13.7e-6), "ol_synthesis_3": (0.065, 10.5e-6),
    "kn_synthesis_2": (0.066, 14.4e-6), "kn_synthesis_3": (0.072, 20.6e-6),
}
PAPER_LQR_COST = 0.065
PAPER_PARAMS = {"kn_synthesis_2": [-0.549, 0.175], "kn_synthesis_3": [-0.502, 0.0654, -0.506],
                "ol_synthesis_2": [-0.500, 0.200], "ol_synthesis_3": [-0.485, -0.018, -0.539],
                "lqr": [-0.546, 0.050]}


def _koopman(key, name, kernel, formulation, weight, extended=False):
    return Strategy(key, name, partial(build_koopman_mpc, model=f"ol_{kernel}", formulation=formulation),
                    needs=(input_state_task(kernel),), data=OPEN_LOOP, weight=weight, extended=extended)


def _ol(n, relift=False):
    key = f"ol_synthesis_{n}" + ("_relift" if relift else "")
    name = (f"Open-loop Koopman synthesis, relift ({n}-par.)" if relift
            else f"Open-loop Koopman synthesis ({n}-par.)")
    task = ol_synthesis_task(str(n), "relift" if relift else "lifted", key=key, weight=15.0 if relift else 20.0)
    return Strategy(key, name, partial(build_explicit, task=key, family=str(n)), needs=(task,), family=str(n),
                    data=OPEN_LOOP, weight=0.1, extended=relift)


def _kn(n):
    key = f"kn_synthesis_{n}"
    return Strategy(key, f"Koopman-Nemytskii synthesis ({n}-par.)", partial(build_explicit, task=key, family=str(n)),
                    needs=(kn_task(str(n), weight=10.0 if n == 3 else 7.0),), family=str(n), data=CLOSED_LOOP,
                    weight=0.1)


def cstr_strategies(bench) -> list:
    """The paper's rows in the paper's order, then the extras, the relift rows and the peers' rows."""
    return [
        Strategy("nmpc_do_mpc", "NMPC, true model (do-mpc)", partial(build_nmpc, backend="do-mpc"),
                 applicable=needs_do_mpc, data=TRUE_MODEL, weight=10.0),
        Strategy("lqr", "LQR (continuous-time gain)", partial(build_lqr, kind="continuous"),
                 applicable=needs_continuous, data=TRUE_MODEL, weight=0.1),
        _koopman("koopman_mpc_radial", "Open-loop Koopman MPC (radial)", "radial", "lifted", 45.0),
        _koopman("koopman_mpc_linear_radial", "Open-loop Koopman MPC (lin.-rad.)", "linear_radial", "lifted", 45.0),
        _ol(2), _ol(3), _kn(2), _kn(3),
        Strategy("nmpc_casadi", "NMPC, true model (native CasADi)", partial(build_nmpc, backend="casadi"),
                 data=TRUE_MODEL, weight=2.0),
        Strategy("linear_mpc_osqp", "Linear MPC (OSQP)", build_linear_mpc, data=TRUE_MODEL, weight=0.5),
        Strategy("lqr_discrete", "LQR (discrete-time gain)", partial(build_lqr, kind="discrete"), data=TRUE_MODEL,
                 weight=0.1),
        # the open-loop rows again with the one-step surrogate composed step by step (relift)
        # instead of the lifted coefficient recursion: the same learned models
        _koopman("koopman_mpc_radial_relift", "Open-loop Koopman MPC (radial, relift)", "radial", "relift", 25.0,
                 extended=True),
        _koopman("koopman_mpc_linear_radial_relift", "Open-loop Koopman MPC (lin.-rad., relift)", "linear_radial",
                 "relift", 25.0, extended=True),
        _ol(2, relift=True), _ol(3, relift=True),
    ] + peer_strategies(bench)


def cstr_benchmark():
    """The CSTR of paper §5.3: 12 orbits of 50 steps from ``[-1/4, 1/4]^2``, horizon 25, terminal cost 3|x|^2."""
    from kncontrol.systems.cost import QuadraticCost
    from models import cstr

    from comparisons.engine.benchmark import Benchmark

    paper = {k: {"cost": c, "time_per_step_s": t, "params": PAPER_PARAMS.get(k)} for k, (c, t) in PAPER_TABLE.items()}
    bench = Benchmark(
        plant=cstr.plant(), cost=QuadraticCost.create(2, 1, Q=1.0, R=1.0, Qf=3.0, horizon=25),
        families={"2": cstr.policy_family(2), "3": cstr.policy_family(3)}, x0_box=[(-0.25, 0.25), (-0.25, 0.25)],
        name="cstr", orbits=12, steps=50, m=1000, seed=0, paper=paper, default_peers=False, notes=cstr_notes,
        description="CSTR, series reaction (paper Table 1): the paper's 11 rows; --peers adds the peers' rows",
        plant_factory=cstr.plant_factory, nominal_params=cstr.nominal_params())
    object.__setattr__(bench, "strategies", tuple(cstr_strategies(bench)))
    return bench


# ------------------------------------------------------------------ notes
def _fmt_time(t) -> str:
    from comparisons.engine.rows import fmt_time

    return fmt_time(t)


def cstr_notes(res) -> str:
    """The CSTR table's notes: what the cost is, which LQR, and where this run differs from the paper."""
    s = res.settings
    return (
        f"\nCost: geometric mean over {s.orbits} orbits of sum_(t=0..{s.steps}) |x_t|^2 + a_t^2 on the true CSTR "
        f"(RK4, 4 substeps per 0.2), seed {s.seed}; learned models use m = {s.m} snapshots. Times are wall-clock "
        "per controller call on this machine (2 cores); the paper's are from a 14-core laptop.\n\n"
        "Which LQR: `lqr` is the paper's continuous-time gain (python-control `lqr` on (Ac, Bc), Q = I, R = 1) "
        "applied with zero-order hold; `lqr_discrete` is the discrete-time gain of the sampled linearisation "
        "(`dlqr` on (A, B)), which is the optimal linear law for the sampled cost.\n\n"
        + _differences(res)
        + "\nRegret: mean orbit cost / the family's optimum on the same initial states and cost "
          "(kncontrol.best_in_family) - 1; the synthesis rows against their own family, the others against "
          "the 2-parameter family.\n"
    )


def _differences(res) -> str:
    """Where this run differs from the paper, stated from this run's numbers."""
    rows = {r.key: r for r in res.rows if r.cost is not None}
    out = ["Differences from the paper (computed from this run; see docs/studies/compare.md):\n"]
    if "nmpc_do_mpc" in rows and "lqr" in rows:
        ratio = rows["nmpc_do_mpc"].cost / rows["lqr"].cost
        verdict = "does not lose to" if ratio <= 1.0 + 1e-3 else "loses to"
        out.append(f"- NMPC vs LQR: the converged do-mpc NMPC on the true model (horizon {res.settings.horizon}, "
                   f"terminal cost 3|x|^2) costs {ratio:.3f}x LQR here, i.e. it {verdict} LQR; the paper reports "
                   f"{0.236 / 0.065:.2f}x. docs/nmpc_vs_lqr.md tests horizon, terminal cost and initial guess.")
    for key, label in (("koopman_mpc_radial", "radial"), ("koopman_mpc_linear_radial", "linear-radial")):
        if key in rows and "lqr" in rows:
            r = rows[key]
            out.append(f"- Koopman MPC ({label}): cost {r.cost / rows['lqr'].cost:.3f}x LQR (paper "
                       f"{PAPER_TABLE[key][0] / PAPER_LQR_COST:.2f}x), {_fmt_time(r.time_per_step_s)} per step "
                       f"(paper {_fmt_time(PAPER_TABLE[key][1])}): the MPC optimises over the horizon's actions "
                       "only, with exact sensitivities of the coefficient recursion, instead of carrying the "
                       "m x horizon coefficients as decision variables.")
    info = res.info
    rho = {k: info[k]["lifted_spectral_radius"] for k in ("ol_radial", "ol_linear_radial")
           if k in info and "lifted_spectral_radius" in info[k]}
    if rho:
        plant_rho = next(iter(info[k]["plant_spectral_radius"] for k in rho))
        txt = ", ".join(f"{k.removeprefix('ol_').replace('_', '-')} {v:.3f}" for k, v in rho.items())
        out.append(f"- Lifted recursion: the spectral radius of the propagator P diag(k_A(0)) of the learned "
                   f"input-state models is {txt} in this run, against {plant_rho:.3f} for the plant's sampled "
                   "linearisation. Above 1, the lifted multi-step predictions of the Koopman MPC and open-loop "
                   "synthesis rows grow along spurious modes.")
        sensitive = [f"`koopman_mpc_{k.removeprefix('ol_')}`" for k, v in rho.items()
                     if v > 1 and f"koopman_mpc_{k.removeprefix('ol_')}" in rows]
        if sensitive:
            out.append(f"- Sensitive to rounding: {', '.join(sensitive)} (a lifted recursion with spectral radius "
                       "above 1) moves with the machine's BLAS kernel, e.g. 1.005, 1.49 and 1.04 times LQR under "
                       "OpenBLAS's SkylakeX, Prescott and Haswell kernels on seed 0 "
                       "(python comparisons/investigations/blas_spread.py); the other rows agree to 2e-8 or better.")
    pairs = [(k, k + "_relift") for k in ("koopman_mpc_radial", "koopman_mpc_linear_radial", "ol_synthesis_2",
                                          "ol_synthesis_3")]
    pairs = [(a, b) for a, b in pairs if a in rows and b in rows]
    if pairs and "lqr" in rows:
        lq = rows["lqr"].cost
        txt = "; ".join(f"`{a}` {rows[a].cost / lq:.3f} vs relift {rows[b].cost / lq:.3f}" for a, b in pairs)
        out.append(f"- Lifted vs relift (cost / LQR, same learned models): {txt}. The paper's open-loop rows "
                   "propagate the RKHS coefficients (lifted); the relift rows feed each predicted state back "
                   "through the one-step surrogate. Over seeds the lifted rows are fragile (their 25-step "
                   "predictions can diverge from the truth), the relift ones are not: see "
                   "docs/studies/compare.md.")
    if "lqr" in rows:
        out.append(f"- Absolute costs differ from the paper's because the 12 initial states are not published "
                   f"(ours: uniform in X, seed {res.settings.seed}); compare the cost / LQR columns.")
    return "\n".join(out) + "\n"
