"""Benchmark: time per evaluation of an explicit KN law, Python vs NumPy vs CasADi vs compiled C.

The law is the CSTR 3-parameter family ``v1 x1 + v2 x2 + v3 * 3 x1 / (3 + 2 x1)``
at the paper's ``v*``. It measures, as medians of interleaved repeats (every
repeat times each candidate once, in turn, so that machine load hits all alike):

* ``python_s``: ``ExplicitController.__call__`` on one state (the interface the
  comparison table uses; the law's Python translation);
* ``python_timed_s``: the same with ``record_times=True`` (stats keep each call's time);
* ``python_casadi_s``: the same with ``evaluator="casadi"`` (the path of laws with
  no Python translation: a buffered CasADi call);
* ``numpy_s``: the reference, the same law written by hand in NumPy as one would
  write ``np.clip(K @ x, lo, hi)``: ``v @ np.array([x[0], x[1], 3 x[0] / (3 + 2 x[0])])``;
* ``numpy_scalar_s``: a stricter hand-written reference, scalar arithmetic on
  ``x[0]``, ``x[1]`` wrapped in ``np.array([...])``;
* ``casadi_s``: the exported CasADi Function called on one state (``DM`` in and out);
* ``table_step_s``: median per-step time of the law inside the comparison table's
  path (``comparisons.engine.tasks.run_orbits``: ``Plant.simulate(..., batch=False)``,
  12 orbits of 51 steps), with ``table_step_mean_s``, the table's statistic;
* ``c_s``: the C code from ``generate_c``, compiled with ``cc -O3``, timed by a
  C driver looping over 10^6 states (no Python in the loop);
* ``c_ctypes_s``: the same compiled function called from Python through ctypes.

Every candidate is first checked against the CasADi Function on the benchmark state.
The paper reports 14.4 µs per step for its KN 2-parameter law (Python).
Usage: ``python comparisons/benchmarks/controller_eval.py [--json] [--repeats N]``
"""
from __future__ import annotations

import argparse
import ctypes
import json
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

DRIVER = r"""
#include <stdio.h>
#include <time.h>
#include "%(h)s"
int main(void) {
  const long n = %(n)d; double x[2], a[1], acc = 0.0;
  struct timespec t0, t1;
  for (int rep = 0; rep < 5; ++rep) {
    clock_gettime(CLOCK_MONOTONIC, &t0);
    for (long i = 0; i < n; ++i) {
      x[0] = -0.25 + 0.5 * (double)(i %% 1000) / 1000.0; x[1] = 0.25 - 0.5 * (double)(i %% 997) / 997.0;
      %(f)s_eval(x, a); acc += a[0];
    }
    clock_gettime(CLOCK_MONOTONIC, &t1);
    printf("%%.6e\n", ((t1.tv_sec - t0.tv_sec) + 1e-9 * (t1.tv_nsec - t0.tv_nsec)) / n);
  }
  fprintf(stderr, "checksum %%.17g\n", acc);
  return 0;
}
"""


def per_call(fn, n=20000, repeats=7):
    """Median over ``repeats`` of the mean seconds per call of ``fn()`` over ``n`` calls."""
    return per_call_interleaved({"f": fn}, n, repeats)["f"]


def per_call_interleaved(fns: dict, n=20000, repeats=7) -> dict:
    """:func:`per_call` of several functions, each repeat timing every function once, in turn."""
    times = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            for _ in range(n):
                fn()
            times[k].append((time.perf_counter() - t0) / n)
    return {k: float(np.median(v)) for k, v in times.items()}


def table_path(ctrl) -> tuple[float, float]:
    """Median and mean per-step seconds of ``ctrl`` in the comparison table's simulation path."""
    from comparisons.engine.registry import BENCHMARKS
    from comparisons.engine.scheduler import Settings
    from comparisons.engine.strategies import Artefacts, strategy_set
    from comparisons.engine.tasks import run_orbits

    bench, settings = BENCHMARKS["cstr"], Settings()
    strategy = {s.key: s for s in strategy_set(bench)}["kn_synthesis_3"]
    out = run_orbits(strategy, bench, Artefacts({}), settings, bench.initial_states(settings.orbits, settings.seed),
                     controller=ctrl)
    return float(np.median(out["times"])), float(np.mean(out["times"]))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--repeats", type=int, default=7, help="interleaved repeats (default 7)")
    args = ap.parse_args(argv)
    from models import cstr

    V_STAR = [-0.502, 0.0654, -0.506]
    fam = cstr.policy_family(3)
    ctrl = fam.fixed(V_STAR, name="kn3")
    timed = fam.fixed(V_STAR, name="kn3", record_times=True)
    via_casadi = fam.fixed(V_STAR, name="kn3", evaluator="casadi")
    v = np.array(V_STAR)
    v1, v2, v3 = V_STAR

    def numpy_law(x):
        return v @ np.array([x[0], x[1], 3 * x[0] / (3 + 2 * x[0])])

    def numpy_scalar_law(x):
        return np.array([v1 * x[0] + v2 * x[1] + v3 * (3 * x[0] / (3 + 2 * x[0]))])

    x = np.array([0.1, -0.2])
    f = ctrl.to_casadi()
    ref = float(f(x))
    # the translation runs CasADi's operations in CasADi's order: bit for bit
    assert ctrl(x).tolist() == [ref] and timed(x).tolist() == [ref] and via_casadi(x).tolist() == [ref]
    # the NumPy references sum in another order: within 3 roundings of the largest term
    tol = 3 * np.finfo(float).eps * float(np.sum(np.abs(v * [x[0], x[1], 3 * x[0] / (3 + 2 * x[0])])))
    assert abs(float(numpy_law(x)) - ref) <= tol and abs(float(numpy_scalar_law(x)[0]) - ref) <= tol
    med = per_call_interleaved({"python_s": lambda: ctrl(x), "python_timed_s": lambda: timed(x),
                                "python_casadi_s": lambda: via_casadi(x), "numpy_s": lambda: numpy_law(x),
                                "numpy_scalar_s": lambda: numpy_scalar_law(x), "casadi_s": lambda: f(x)},
                               repeats=args.repeats)
    py = med["python_s"]
    out = {**med, "python_over_numpy": py / med["numpy_s"], "python_over_numpy_scalar": py / med["numpy_scalar_s"],
           "evaluator": ctrl.evaluator_used, "c_s": None, "c_ctypes_s": None, "paper_python_s": 14.4e-6}
    out["table_step_s"], out["table_step_mean_s"] = table_path(fam.fixed(V_STAR, name="kn_synthesis_3"))
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc:
        with tempfile.TemporaryDirectory() as d:
            d = Path(d)
            gen = ctrl.generate_c(d)
            (d / "driver.c").write_text(DRIVER % {"h": gen["h"].name, "f": gen["function"], "n": 1_000_000})
            subprocess.run([cc, "-O3", "-o", str(d / "bench"), str(d / "driver.c"), str(gen["c"]), "-lm"], check=True)
            lines = subprocess.run([str(d / "bench")], check=True, capture_output=True, text=True).stdout.split()
            out["c_s"] = float(np.median([float(v) for v in lines]))
            subprocess.run([cc, "-O3", "-shared", "-fPIC", "-o", str(d / "lib.so"), str(gen["c"])], check=True)
            lib = ctypes.CDLL(str(d / "lib.so"))
            fn = getattr(lib, f"{gen['function']}_eval")
            fn.argtypes = [ctypes.POINTER(ctypes.c_double)] * 2
            xp = np.ascontiguousarray(x).ctypes.data_as(ctypes.POINTER(ctypes.c_double))
            a = np.zeros(1)
            ap_ = a.ctypes.data_as(ctypes.POINTER(ctypes.c_double))
            out["c_ctypes_s"] = per_call(lambda: fn(xp, ap_), repeats=args.repeats)
            assert abs(a[0] - ctrl(x)[0]) < 1e-12
    out["python_over_c"] = py / out["c_s"] if out["c_s"] else None
    if args.json:
        print(json.dumps(out))
        return
    us = 1e6
    print(f"python call   {py * us:8.3f} µs   (evaluator {out['evaluator']}; paper, Python: 14.4 µs)")
    print(f"  with times  {med['python_timed_s'] * us:8.3f} µs   (record_times=True)")
    print(f"  via CasADi  {med['python_casadi_s'] * us:8.3f} µs   (evaluator='casadi')")
    print(f"NumPy by hand {med['numpy_s'] * us:8.3f} µs   (python / numpy = {out['python_over_numpy']:.2f})")
    print(f"  scalar      {med['numpy_scalar_s'] * us:8.3f} µs   (python / numpy = {out['python_over_numpy_scalar']:.2f})")
    print(f"CasADi call   {med['casadi_s'] * us:8.3f} µs")
    print(f"table path    {out['table_step_s'] * us:8.3f} µs   median per step (mean {out['table_step_mean_s'] * us:.3f} µs)")
    if out["c_s"]:
        print(f"compiled C    {out['c_s'] * us:8.4f} µs   ({out['python_over_c']:.0f}x faster than the Python call)")
        print(f"C via ctypes  {out['c_ctypes_s'] * us:8.3f} µs")


if __name__ == "__main__":
    main()
