"""Benchmark: dense against Nyström and sparse Koopman–Nemytskii estimates from 10^3 to 10^5 snapshots.

For each plant (the CSTR with its 2-parameter family and the quadruple tank with its 8-parameter
family, set up as in :mod:`comparisons.studies.synthesis_suite`), each solver and each ``m``:
``sample_snapshots(plant, family, m, seed=0)``, ``KoopmanNemytskii(solver=...).fit`` (defaults
otherwise), then

- ``fit_s``, ``fit_peak_rss_mb`` (peak RSS of the row's process after the fit) and ``peak_rss_mb``
  (at the end of the row): every row runs in its own subprocess, so these are that row's;
- ``eval_s``: ``model.evaluate`` of 1000 policies x 50 states x 25 steps (the formulation
  ``evaluate`` picks, named in ``formulation``; its one-off measurement is ``formulation_s``);
- ``one_step_rmse`` on 2000 held-out snapshots;
- ``cost_rel_error``: median ``|J_hat - J| / J`` over 100 held-out policies x 20 states against the
  true plant (:func:`kncontrol.learning.diagnostics.true_costs`), with the plant's cost;
- ``regret``: ``synthesize`` (defaults) on 50 states, its law's true cost on 50 other states over the
  family's optimum there (:func:`kncontrol.best_in_family`, computed once per plant), minus 1.

Sparse rows (``solver="sparse"``, default ``n_neighbors``): ``sparse`` holds the fit's
:class:`~kncontrol.learning.sparse_gram.SparseFit` (backend ``cholmod`` or ``cg`` and why, Gram and
factor nonzeros, fill); their evaluation is relift (the lifted recursion is a sparse solve per step,
so ``cost_rel_error_lifted`` is measured only up to ``--sparse-lifted-max`` snapshots). A row that
fails (a CG solve that does not converge, a time-out after ``--row-timeout`` seconds) is recorded
with its ``error``.

``nystrom-dask`` rows: the snapshots are sampled onto disk in chunks of 10^5 rows
(``sample_snapshots(..., out=...)``, a zarr store), opened lazily, and fitted by the streamed Nyström
fit over a ``LocalCluster`` of 2 one-thread worker processes (``fit(..., dask=client)``); besides the
row's own ``peak_rss_mb`` they record each worker's (``peak_rss_mb_workers``), the store's size and the
fit's ``nystrom.timings`` (``chunk_s_median``: one chunk's share of the pass; ``partial_mb``: the size of
one worker's partial sum, which is all the reduction sends).

The evaluation's arithmetic: the lifted recursion runs, per chunk of 48 policies sharing the union
``U`` of their policy-kernel supports, ``L <- L P_UU`` with ``48 (n_x + n_a)`` rows, and ``L B^0``
for the ``n_0`` states: ``2 (n_x + n_a)(|U|^2 / n_0 + |U|)`` flops per (policy, state, step)
(``lifted_flops_per_pss``), compared with a measured single-thread GEMM rate (``gemm_gflops``).

Usage: ``python comparisons/benchmarks/scale.py [--json] [--plants cstr,quadruple_tank]
[--sizes 1000,10000,30000,100000] [--solvers dense,nystrom,sparse,nystrom-dask] [--n-centers 1000] [--figure PATH]
[--save-json PATH] [--from-json PATH] [--no-regret] [--row-timeout 1800] [--sparse-lifted-max 3000]
[--reduced-rank R] [--from-json PATH --project 1e8]``
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np

PLANTS = ("cstr", "quadruple_tank")
SOLVERS = ("dense", "nystrom", "sparse", "nystrom-dask")
DASK_WORKERS, DASK_CHUNK = 2, 100_000       # nystrom-dask rows: a LocalCluster of 2 one-thread workers
SIZES = (1000, 10_000, 30_000, 100_000)
DENSE_MAX = 10_000                      # dense rows only up to here (m^2 memory, m^3 time)
N_POLICIES, N_STATES, EVAL_STEPS = 1000, 50, 25
_SUITE_NAME = {"cstr": "cstr_2", "quadruple_tank": "quadruple_tank"}


def _problem(plant: str):
    from comparisons.studies.synthesis_suite import problems

    return problems()[_SUITE_NAME[plant]]


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0      # Linux: kB


def gemm_gflops(n: int = 1500, reps: int = 3) -> float:
    """Median rate of an ``n x n`` float64 matrix product on this process's BLAS threads."""
    rng = np.random.default_rng(0)
    A, B = rng.standard_normal((n, n)), rng.standard_normal((n, n))
    A @ B
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        A @ B
        times.append(time.perf_counter() - t)
    return 2.0 * n ** 3 / float(np.median(times)) / 1e9


def _held_out(pb):
    from kncontrol.data.snapshots import sample_box

    return (sample_box(pb.family.bounds, 100, "uniform", 21), sample_box(pb.x0_box, 20, "uniform", 22))


def best_cost(plant: str, seed: int = 0) -> dict:
    """The family's optimum on the regret's test states (once per plant)."""
    from kncontrol import best_in_family
    from kncontrol.data.snapshots import sample_box

    pb = _problem(plant)
    X_test = sample_box(pb.x0_box, 50, "uniform", seed + 2)
    extra = []
    if pb.lqr_params is not None:
        v = np.asarray(pb.lqr_params(), float)
        if np.all(v >= pb.family.bounds[:, 0]) and np.all(v <= pb.family.bounds[:, 1]):
            extra.append(v)
    t = time.perf_counter()
    best = best_in_family(pb.plant, pb.family, pb.cost, X_test, seed=seed,
                          extra_starts=np.array(extra) if extra else None)
    return {"plant": plant, "best_cost": float(best.cost), "best_params": np.asarray(best.params).tolist(),
            "best_s": time.perf_counter() - t}


def _union_sizes(model, V) -> float:
    """Mean union support ``|U|`` of the policy kernel over the evaluation's chunks of policies."""
    order = np.lexsort(V.T[::-1])
    chunk = getattr(model, "_union_chunk", 48)
    sizes = []
    for s in range(0, V.shape[0], chunk):
        KV = model.input_kernel_.gram(V[order[s:s + chunk]], model.W_)
        sizes.append(int(np.count_nonzero(np.any(KV != 0, axis=0))))
    return float(np.mean(sizes))


def run_row(plant: str, solver: str, m: int, n_centers: int | None, regret: bool, best: float | None,
            seed: int = 0, lifted_max: int | None = None, reduced_rank: int | None = None) -> dict:
    """One row, in this process (the parent runs each in its own subprocess)."""
    from kncontrol import KoopmanNemytskii, QuadraticCost, regret as regret_of, sample_snapshots, synthesize
    from kncontrol.data.snapshots import sample_box
    from kncontrol.learning.diagnostics import true_costs

    warnings.simplefilter("ignore")
    pb = _problem(plant)
    p, f, cost = pb.plant, pb.family, pb.cost
    row = {"plant": plant, "solver": solver, "m": int(m), "n_states": p.n_states, "n_params": f.n_params,
           "load_before": os.getloadavg()[0]}
    rr = {} if reduced_rank is None else {"rank": int(reduced_rank), "reduced_rank": True}
    if solver == "nystrom-dask":
        model = _dask_fit(row, p, f, m, seed, n_centers, rr)
    else:
        t = time.perf_counter()
        data = sample_snapshots(p, f, m, seed=seed)
        row["sample_s"] = time.perf_counter() - t
        t = time.perf_counter()
        model = KoopmanNemytskii(solver=solver, n_centers=n_centers, **rr).fit(data, family=f)
        row["fit_s"] = time.perf_counter() - t
    row["reduced_rank"] = reduced_rank
    row["fit_peak_rss_mb"] = _rss_mb()
    fi = model.fit_info_
    row.update(state_scale=fi.state_scale, input_scale=fi.input_scale, regularization=fi.regularization,
               condition_number=fi.condition_number, n_centers=int(getattr(model, "n_centers_", model.n_samples_)),
               smoothness=float(model.state_kernel_.smoothness))
    if solver in ("nystrom", "nystrom-dask"):
        row["nystrom"] = model.nystrom_.to_dict()
    if solver == "sparse":
        row["sparse"] = model.sparse_.to_dict()
        row["factor_nnz"] = row["sparse"]["factor_nnz"]
    test = sample_snapshots(p, f, 2000, seed=seed + 7)
    err = model.predict(test.x, test.v) - test.y
    row["one_step_rmse"] = float(np.sqrt(np.mean(np.sum(err ** 2, axis=1))))

    # timing: 1000 policies x 50 states x 25 steps
    V = sample_box(f.bounds, N_POLICIES, "uniform", 11)
    X0 = sample_box(pb.x0_box, N_STATES, "uniform", 12)
    c25 = QuadraticCost.create(p.n_states, p.n_actions, Q=cost.Q, R=cost.R, Qf=cost.Qf, horizon=EVAL_STEPS)
    t = time.perf_counter()
    row["formulation"] = model.formulation_for(EVAL_STEPS)
    row["formulation_s"] = time.perf_counter() - t
    t = time.perf_counter()
    model.evaluate(c25, V, X0)
    row["eval_s"] = time.perf_counter() - t
    U = _union_sizes(model, V)
    n_out = p.n_states + p.n_actions
    row["union_support"] = U
    row["lifted_flops_per_pss"] = 2.0 * n_out * (U * U / N_STATES + U)
    row["eval_gflops"] = None if solver == "sparse" else (row["lifted_flops_per_pss"] * N_POLICIES * N_STATES * EVAL_STEPS / row["eval_s"] / 1e9
                          if row["formulation"] == "lifted" else None)
    row["gemm_gflops"] = gemm_gflops()

    # cost prediction error on held-out policies and states, with the plant's own cost
    Vh, Xh = _held_out(pb)
    J = true_costs(p, f, cost, Vh, Xh)
    row["cost_formulation"] = model.formulation_for(cost.horizon)
    for name, kw in (("cost_rel_error", {}), ("cost_rel_error_lifted", {"formulation": "lifted"}),
                     ("cost_rel_error_relift", {"formulation": "relift"})):
        if solver == "sparse" and name.endswith("lifted") and m > (lifted_max or 0):
            row[name] = None                     # a sparse solve per lifted step: hours at this size
            continue
        Jh = model.evaluate(cost, Vh, Xh, **kw)
        row[name] = float(np.median(np.abs(Jh - J) / J))
    if regret and best is not None:
        X_syn = sample_box(pb.x0_box, 50, "uniform", seed + 1)
        X_test = sample_box(pb.x0_box, 50, "uniform", seed + 2)
        t = time.perf_counter()
        res = synthesize(model, f, cost, X_syn)
        row["synth_s"] = time.perf_counter() - t
        row["params"] = np.asarray(res.params).tolist()
        row["regret"] = float(regret_of(float(true_costs(p, f, cost, res.params[None], X_test).mean()), best))
    else:
        row["regret"] = None
    row["peak_rss_mb"] = _rss_mb()
    if "store_path" in row:
        import shutil

        shutil.rmtree(row.pop("store_path"), ignore_errors=True)
    return row


def _worker_peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _dask_fit(row: dict, p, f, m: int, seed: int, n_centers, rr: dict):
    """``nystrom-dask``: the snapshots sampled onto disk (a zarr store, chunks of ``DASK_CHUNK`` rows), then
    the streamed Nyström fit over a ``LocalCluster`` of ``DASK_WORKERS`` one-thread worker processes. The
    store stays until the row ends (the fitted model reads its rows: probes, the cost ensemble's refits).

    ``fit_s`` is the fit alone (the cluster is up before it); ``peak_rss_mb_workers`` each worker's peak
    RSS after the fit; ``store_mb`` the store's size on disk.
    """
    import tempfile

    from distributed import Client, LocalCluster

    from kncontrol import KoopmanNemytskii, sample_snapshots

    folder = Path(tempfile.mkdtemp(prefix="kncontrol-scale-"))
    t = time.perf_counter()
    data = sample_snapshots(p, f, m, seed=seed, out=folder / "snapshots", chunk=DASK_CHUNK)
    row["sample_s"] = time.perf_counter() - t
    row["store_mb"] = sum(q.stat().st_size for q in data.path.rglob("*") if q.is_file()) / 2.0 ** 20
    row["chunk"], row["dask_workers"] = DASK_CHUNK, DASK_WORKERS
    env = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    with LocalCluster(n_workers=DASK_WORKERS, threads_per_worker=1, processes=True, dashboard_address=None,
                      env=env) as cluster, Client(cluster) as client:
        t = time.perf_counter()
        model = KoopmanNemytskii(solver="nystrom", n_centers=n_centers, **rr).fit(data, family=f, dask=client)
        row["fit_s"] = time.perf_counter() - t
        row["peak_rss_mb_workers"] = sorted(client.run(_worker_peak_rss_mb).values())
    row["store_path"] = str(folder)           # removed at the end of the row: the model reads its data
    return model


def _child(args: list[str], timeout: float | None = None) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    try:
        out = subprocess.run([sys.executable, str(Path(__file__).resolve())] + args, capture_output=True, text=True,
                             env=env, timeout=timeout)
    except subprocess.TimeoutExpired:
        raise TimeoutError(f"the row did not finish within {timeout:g} s") from None
    if out.returncode != 0:
        raise RuntimeError(out.stderr.strip().splitlines()[-1] if out.stderr.strip() else f"exit {out.returncode}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def figure(rows: list[dict], path: str) -> None:
    """Cost error, one-step RMSE and fit time against m (log-log), with the rate eta^(s - d_x/2)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from kncontrol._io import atomic_write

    ok = [r for r in rows if "error" not in r]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6))
    styles = {"dense": ("o", "-"), "nystrom": ("s", "--"), "sparse": ("^", "-."), "nystrom-dask": ("D", ":")}
    for ip, plant in enumerate(sorted({r["plant"] for r in ok})):
        col = f"C{ip}"
        for solver in SOLVERS:
            rs = sorted((r for r in ok if r["plant"] == plant and r["solver"] == solver), key=lambda r: r["m"])
            if not rs:
                continue
            m = np.array([r["m"] for r in rs], float)
            lab = f"{plant}, {solver}"
            mk, ls = styles[solver]
            axes[0].loglog(m, [r["cost_rel_error"] for r in rs], color=col, marker=mk, ls=ls, label=lab)
            axes[1].loglog(m, [r["one_step_rmse"] for r in rs], color=col, marker=mk, ls=ls, label=lab)
            axes[2].loglog(m, [r["fit_s"] for r in rs], color=col, marker=mk, ls=ls, label=f"{lab}: fit")
            axes[2].loglog(m, [r["eval_s"] for r in rs], color=col, marker=mk, ls=":", alpha=0.5,
                           label=f"{lab}: evaluate 1000x50x25")
        # the paper's rate eta^(s - d_x/2), eta ~ m^(-1/(d_x + d_v)), through the first dense point
        ref = sorted((r for r in ok if r["plant"] == plant), key=lambda r: (r["m"], r["solver"] != "dense"))[0]
        dx, dv, s = ref["n_states"], ref["n_params"], ref["smoothness"]
        rate = (s - dx / 2) / (dx + dv)
        mm = np.geomspace(min(r["m"] for r in ok), max(r["m"] for r in ok), 20)
        for ax, key in ((axes[0], "cost_rel_error"), (axes[1], "one_step_rmse")):
            ax.loglog(mm, ref[key] * (mm / ref["m"]) ** (-rate), color=col, lw=0.8, alpha=0.5,
                      label=f"{plant}: eta^(s-d_x/2) ~ m^-{rate:.3g} (s={s:g}, d_x={dx}, d_v={dv})")
    axes[0].set(xlabel="snapshots m", ylabel="median |J_hat - J| / J", title="cost prediction error")
    axes[1].set(xlabel="snapshots m", ylabel="RMSE", title="one-step error (held out)")
    axes[2].set(xlabel="snapshots m", ylabel="seconds", title="time")
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=6, loc="best", framealpha=0.7)
    fig.tight_layout()
    atomic_write(path, lambda fh: fig.savefig(fh, format="png", dpi=130), binary=True)
    plt.close(fig)


def projection(row: dict, m_target: float = 1e8, seconds: float = 3600.0, link_mb_s: float = 125.0,
               scan_s: float | None = None) -> dict:
    """Workers to fit ``m_target`` snapshots in ``seconds``, projected from a measured ``nystrom-dask`` row.

    Measured (the row): the pass's wall time ``pass_s`` on its ``P`` workers, so ``pass_s P`` worker-seconds
    per ``m`` rows (idle and communication included: an upper bound on the work); the rest of the fit
    ``fit_s - pass_s`` (selection on a 600-row subsample, centres from a 10 M pool, the ``M^3`` solve, and
    the scan of the data for finiteness and origin rows); the size of one partial sum ``partial_mb``; the
    store's size. Projected: the pass's work scales with the rows (``m_target / m`` times); the scan too
    (it reads every row, in the fitting process); the rest does not depend on ``m``. The reduction sends
    one partial sum per worker up a pairwise tree (``ceil(log2 P)`` rounds of ``partial_mb``) and the
    centres' constants to each (``M^2`` floats), at ``link_mb_s`` (1 Gbit/s). ``workers_cpu`` is the same
    from one chunk's measured CPU seconds (``chunk_cpu_s_median``: a worker with a core of its own).
    """
    m, P = row["m"], row["dask_workers"]
    t = row["nystrom"]["timings"]
    scale = m_target / m
    work = t["pass_s"] * P * scale                                     # worker-seconds of the pass at m_target
    scan_s = row.get("scan_s") if scan_s is None else scan_s           # the scan at m (measured apart)
    scan = None if scan_s is None else scan_s * scale
    fixed = row["fit_s"] - t["pass_s"] - (scan_s or 0.0)
    const_mb = 8.0 * row["n_centers"] ** 2 / 2.0 ** 20
    budget = seconds - fixed - (scan or 0.0)

    def workers_for(total: float):
        for n in range(1, 100_000):
            comm = (np.ceil(np.log2(n)) if n > 1 else 0) * t["partial_mb"] / link_mb_s + n * const_mb / link_mb_s
            if total / n + comm <= budget:
                return n
        return None

    # the same from the CPU seconds of one chunk's share (what a worker with a core of its own would take;
    # without the hold-out's second pass over a tenth of the rows)
    cpu = t.get("chunk_cpu_s_median")
    work_cpu = None if cpu is None else cpu * scale * t["chunks"]
    return {"m_target": m_target, "seconds": seconds, "pass_worker_s": work, "scan_s": scan, "fixed_s": fixed,
            "partial_mb": t["partial_mb"], "const_mb": const_mb, "chunks": scale * t["chunks"],
            "store_gb": row.get("store_mb", float("nan")) * scale / 1024.0, "workers": workers_for(work),
            "pass_cpu_worker_s": work_cpu, "workers_cpu": None if work_cpu is None else workers_for(work_cpu),
            "chunk_s_median": t["chunk_s_median"], "chunk_cpu_s_median": cpu}


def _save(rows, path, meta):
    if path:
        from kncontrol._io import atomic_write

        atomic_write(path, lambda fh: fh.write(json.dumps({"results": rows, **meta}, indent=1)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object {'results': [...]}")
    ap.add_argument("--plants", default=",".join(PLANTS))
    ap.add_argument("--sizes", default=",".join(str(s) for s in SIZES))
    ap.add_argument("--solvers", default=",".join(SOLVERS))
    ap.add_argument("--n-centers", type=int, default=None, help="Nyström centres (default: the estimator's)")
    ap.add_argument("--dense-max", type=int, default=DENSE_MAX, help="largest m of a dense row")
    ap.add_argument("--no-regret", action="store_true", help="skip synthesis and the family optimum")
    ap.add_argument("--figure", metavar="PATH", help="write the log-log figure (PNG)")
    ap.add_argument("--save-json", metavar="PATH", help="also write the JSON to PATH (after every row)")
    ap.add_argument("--from-json", metavar="PATH", help="only draw --figure from saved results")
    ap.add_argument("--row-timeout", type=float, default=1800.0, help="seconds a row may take (then its error)")
    ap.add_argument("--sparse-lifted-max", type=int, default=3000,
                    help="largest m of a sparse row whose lifted cost error is measured")
    ap.add_argument("--reduced-rank", type=int, metavar="R",
                    help="rank=R, reduced_rank=True: the reduced-rank regression (dense and nystrom rows)")
    ap.add_argument("--project", type=float, metavar="M",
                    help="with --from-json: workers to fit M snapshots in an hour, from the nystrom-dask rows")
    ap.add_argument("--scan-s", type=float, metavar="S", help="with --project: the data scan's seconds at the row's m")
    ap.add_argument("--row", help=argparse.SUPPRESS)
    ap.add_argument("--best", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.row:                                     # child: one row
        spec = json.loads(args.row)
        print(json.dumps(run_row(**spec)))
        return 0
    if args.best:                                    # child: the family optimum of one plant
        print(json.dumps(best_cost(args.best)))
        return 0
    if args.from_json:
        rows = json.loads(Path(args.from_json).read_text())["results"]
        if args.figure:
            figure(rows, args.figure)
        if args.project:
            for r in rows:
                if r.get("solver") == "nystrom-dask" and "error" not in r:
                    print(json.dumps({"m": r["m"], **projection(r, args.project, scan_s=args.scan_s)}, indent=1))
        return 0
    plants = [s.strip() for s in args.plants.split(",") if s.strip()]
    solvers = [s.strip() for s in args.solvers.split(",") if s.strip()]
    sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
    for bad, allowed, what in ((set(plants) - set(PLANTS), PLANTS, "plant"), (set(solvers) - set(SOLVERS), SOLVERS,
                                                                             "solver")):
        if bad:
            ap.error(f"unknown {what}(s) {sorted(bad)}: expected names from {allowed}")
    meta = {"loadavg_start": open("/proc/loadavg").read().split()[:3], "gemm_gflops_parent": gemm_gflops(),
            "n_policies": N_POLICIES, "n_states": N_STATES, "eval_steps": EVAL_STEPS, "bests": {}}
    rows: list[dict] = []
    for plant in plants:
        best = None
        if not args.no_regret:
            try:
                meta["bests"][plant] = _child(["--best", plant])
                best = meta["bests"][plant]["best_cost"]
            except Exception as exc:  # noqa: BLE001 - a long job records a failure and goes on
                meta["bests"][plant] = {"error": str(exc)}
        for m in sizes:
            for solver in solvers:
                if solver == "dense" and m > args.dense_max:
                    continue
                spec = {"plant": plant, "solver": solver, "m": m, "n_centers": args.n_centers,
                        "regret": not args.no_regret, "best": best, "lifted_max": args.sparse_lifted_max,
                        "reduced_rank": args.reduced_rank}
                t = time.perf_counter()
                try:
                    row = _child(["--row", json.dumps(spec)], timeout=args.row_timeout)
                except Exception as exc:  # noqa: BLE001
                    row = {"plant": plant, "solver": solver, "m": m, "error": f"{type(exc).__name__}: {exc}"}
                row["row_s"] = time.perf_counter() - t
                rows.append(row)
                _save(rows, args.save_json, meta)
                if not args.json:
                    if "error" in row:
                        print(f"{plant} {solver} m={m}: FAILED {row['error']}", flush=True)
                    else:
                        rg = "n/a" if row["regret"] is None else f"{row['regret']:.3%}"
                        print(f"{plant} {solver:7s} m={m:>6d} M={row['n_centers']:>6d}: fit {row['fit_s']:6.1f} s, "
                              f"peak {row['peak_rss_mb']:7.0f} MB, eval {row['eval_s']:6.2f} s ({row['formulation']}), "
                              f"rmse {row['one_step_rmse']:.2e}, cost err {row['cost_rel_error']:.2e}, regret {rg}",
                              flush=True)
    meta["loadavg_end"] = open("/proc/loadavg").read().split()[:3]
    _save(rows, args.save_json, meta)
    if args.json:
        print(json.dumps({"results": rows, **meta}, indent=1))
    if args.figure:
        figure(rows, args.figure)
    return 0


if __name__ == "__main__":
    sys.exit(main())
