"""Benchmark: kernel sum-of-squares solver against newton-sos on the same problems.

For each ``n`` in 100, 250, 500, 1000: ``n`` Sobol points in ``[-1, 1]^2``,
values of a two-basin test function, ``nu = 0`` (eq. rudi, the problem
newton-sos solves), the Laplacian kernel ``exp(-|x - y| / s)`` (one of
newton-sos's native kernels; ours gets it as a callable), ``lam = 1e-2``,
``eps = 1e-1`` and newton-sos's stopping rule (squared Newton decrement
``< eps``; ``tol=eps`` for us), without value normalisation. Both solvers take
the same damped Newton iterates, so the iteration counts agree and ``c``
agrees to rounding (reported as ``c_diff``).

Timed (median of ``--repeats`` runs; the machine is shared and noisy):

* ours: the whole ``kernel_sos_minimize`` call with ``polish=False``
  (validation, kernel matrix, factorisation, Newton, checks);
* newton-sos: ``initialize_native_kernel`` + ``solve``.

Also timed: ours with the default tight tolerance (``tol = 1e-6 t``,
``default_tol_time_s``/``default_tol_iterations``).

newton-sos runs with its own (rayon) thread pool; our solver with its
default ``blas_threads=1`` unless ``--blas-threads`` says otherwise
(``0``: the process's BLAS setting, 2 threads on the development machine).

Run ``python comparisons/benchmarks/kernel_sos.py [--json] [--repeats R]
[--sizes 100,250] [--blas-threads T]``. With ``--json`` it prints
``{"results": [{"n", "time_s", "iterations", "newton_sos_time_s",
"newton_sos_iterations", "ratio", ...}, ...]}``; ``ratio`` is
``time_s / newton_sos_time_s``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

from comparisons.benchmarks import median_time


def _problem(n: int, seed: int = 0):
    from scipy.stats import qmc

    import warnings

    with warnings.catch_warnings():          # n need not be a power of 2 here
        warnings.simplefilter("ignore", UserWarning)
        X = qmc.Sobol(2, scramble=True, seed=seed).random(n) * 2.0 - 1.0
    f = np.sin(3.0 * X[:, 0]) + np.cos(2.0 * X[:, 1]) ** 2 + X[:, 0] ** 2
    return X, f


def _laplacian(bandwidth: float):
    from scipy.spatial.distance import cdist

    def kernel(A, B):
        return np.exp(-cdist(A, B) / bandwidth)
    return kernel


def run(sizes=(100, 250, 500, 1000), repeats: int = 3, lam: float = 1e-2, eps: float = 1e-1,
        bandwidth: float = 0.5, blas_threads: int | None = None) -> list[dict]:
    import warnings

    import newton_sos

    from kncontrol.optimize import kernel_sos_minimize

    kernel = _laplacian(bandwidth)
    # blas_threads: None -> the solver's default (1); 0 -> no limit (process setting).
    threads = {} if blas_threads is None else {"blas_threads": blas_threads or None}
    rows = []
    for n in sizes:
        X, f = _problem(n)
        t = eps / n

        def ours(tol=eps):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                return kernel_sos_minimize(X, f, kernel, lam=lam, eps=eps, nu=0.0, tol=tol,
                                           normalize=False, polish=False, **threads)

        def theirs():
            problem = newton_sos.Problem(lam, t, X, f[:, None])
            problem.initialize_native_kernel("laplacian", bandwidth)
            return newton_sos.solve(problem, max_iter=500, method="partial_piv_lu")

        ours()                                    # warm-up (imports, BLAS threads)
        time_s, res = median_time(ours, repeats)
        ns_time, ns_res = median_time(theirs, repeats)
        tight_time, tight = median_time(lambda: ours(None), repeats)
        rows.append({
            "n": n,
            "time_s": time_s,
            "iterations": res.iterations,
            "newton_sos_time_s": ns_time,
            "newton_sos_iterations": int(ns_res.iterations),
            "ratio": time_s / ns_time,
            "c": res.lower_bound,
            "newton_sos_c": float(ns_res.cost),
            "c_diff": res.lower_bound - float(ns_res.cost),
            "converged": bool(res.converged and ns_res.converged),
            "linalg": res.linalg,
            "default_tol_time_s": tight_time,
            "default_tol_iterations": tight.iterations,
            "default_tol_c": tight.lower_bound,
            "repeats": repeats,
            "blas_threads": "default (1)" if blas_threads is None else (blas_threads or "process"),
        })
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print results as JSON")
    parser.add_argument("--repeats", type=int, default=3, help="repeats per timing (median)")
    parser.add_argument("--sizes", default="100,250,500,1000", help="comma-separated n values")
    parser.add_argument("--blas-threads", type=int, default=None,
                        help="BLAS threads of our solver (default: its default, 1; 0: no limit)")
    args = parser.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",") if s]
    rows = run(sizes, repeats=args.repeats, blas_threads=args.blas_threads)
    if args.json:
        print(json.dumps({"results": rows}, indent=1))
        return 0
    print(f"{'n':>6} {'ours [s]':>10} {'iters':>6} {'newton-sos [s]':>15} {'iters':>6} "
          f"{'ratio':>7} {'c diff':>10} {'tight tol [s]':>14} {'iters':>6}")
    for r in rows:
        print(f"{r['n']:>6} {r['time_s']:>10.3f} {r['iterations']:>6} {r['newton_sos_time_s']:>15.3f} "
              f"{r['newton_sos_iterations']:>6} {r['ratio']:>7.2f} {r['c_diff']:>10.1e} "
              f"{r['default_tol_time_s']:>14.3f} {r['default_tol_iterations']:>6}")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
    raise SystemExit(main())
