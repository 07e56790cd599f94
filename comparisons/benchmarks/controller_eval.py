"""Benchmark: time per evaluation of an explicit KN law, Python vs CasADi vs compiled C.

The law is the CSTR 3-parameter family ``v1 x1 + v2 x2 + v3 * 3 x1 / (3 + 2 x1)``
at the paper's ``v*``. It measures, as medians of repeats:

* ``python_s``: ``ExplicitController.__call__`` on one state (the interface the
  comparison table uses);
* ``casadi_s``: the exported CasADi Function called on one state;
* ``c_s``: the C code from ``generate_c``, compiled with ``cc -O3``, timed by a
  C driver looping over 10^6 states (no Python in the loop);
* ``c_ctypes_s``: the same compiled function called from Python through ctypes.

The paper reports 14.4 µs per step for its KN 2-parameter law (Python).
Usage: ``python comparisons/benchmarks/controller_eval.py [--json]``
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
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        times.append((time.perf_counter() - t0) / n)
    return float(np.median(times))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    from models import cstr

    ctrl = cstr.policy_family(3).fixed([-0.502, 0.0654, -0.506], name="kn3")
    x = np.array([0.1, -0.2])
    py = per_call(lambda: ctrl(x))
    f = ctrl.to_casadi()
    cas = per_call(lambda: f(x))
    cc = shutil.which("cc") or shutil.which("gcc")
    out = {"python_s": py, "casadi_s": cas, "c_s": None, "c_ctypes_s": None, "paper_python_s": 14.4e-6}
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
            out["c_ctypes_s"] = per_call(lambda: fn(xp, ap_))
            assert abs(a[0] - ctrl(x)[0]) < 1e-12
    out["python_over_c"] = py / out["c_s"] if out["c_s"] else None
    if args.json:
        print(json.dumps(out))
        return
    print(f"python call   {py * 1e6:8.3f} µs   (paper, Python: 14.4 µs)")
    print(f"CasADi call   {cas * 1e6:8.3f} µs")
    if out["c_s"]:
        print(f"compiled C    {out['c_s'] * 1e6:8.4f} µs   ({out['python_over_c']:.0f}x faster than the Python call)")
        print(f"C via ctypes  {out['c_ctypes_s'] * 1e6:8.3f} µs")


if __name__ == "__main__":
    main()
