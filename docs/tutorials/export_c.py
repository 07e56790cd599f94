"""Tutorial: export a synthesised controller to JSON, CasADi and C, and use it elsewhere.

The controller is the 3-parameter law of the paper's CSTR (paper §5.3),

    a = v1 x1 + v2 x2 + v3 * 3 x1 / (3 + 2 x1),

with the gains that `kncontrol study cstr-synthesis` synthesised (its
results/cstr-synthesis/controller_3param.json can be loaded the same way with
ExplicitController.load). The script

1. saves the controller as JSON and loads it back (bit-identical actions);
2. generates C code (ExplicitController.generate_c), writes a small C main,
   compiles both with the system C compiler (cc), runs the program on a few
   states and compares its actions with Python's;
3. uses the controller as a CasADi Function (to_casadi): a closed-loop map
   built symbolically, and its eigenvalues at the origin;
4. drives a do-mpc Simulator with it, the way a do-mpc loop calls an MPC.

Run from the repository root:  python docs/tutorials/export_c.py [--out DIR]
It prints one "name: value" line per result (tests/test_docs.py reads them).
"""
import argparse
import shutil
import subprocess
import tempfile
import time
import warnings
from pathlib import Path

import casadi as ca
import numpy as np

from kncontrol import ExplicitController
from models import cstr

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--out", default=None, help="folder for the generated files (default: a temporary one)")
args = parser.parse_args()
out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="kncontrol-export-"))
out.mkdir(parents=True, exist_ok=True)


def report(name, value, fmt="{:.6g}"):
    if isinstance(value, (list, tuple, np.ndarray)):
        text = "[" + ", ".join(fmt.format(float(v)) for v in np.ravel(value)) + "]"
    else:
        text = fmt.format(value) if isinstance(value, (float, np.floating)) else str(value)
    print(f"{name}: {text}")


plant = cstr.plant()
family = cstr.policy_family(3)
law = family.fixed([-0.3681, 0.0407, -0.1225], name="kn_cstr_3param",
                   metadata={"source": "kncontrol study cstr-synthesis, seed 0"})
report("controller", law)
states = np.array([[0.2, -0.15], [-0.25, 0.25], [0.05, 0.1], [0.0, 0.0], [0.25, 0.25]])
a_python = law(states)[:, 0]                      # batch-major: (n, n_states) -> (n, n_actions)
report("actions (Python)", a_python, "{:.10f}")

# --- 1. JSON -------------------------------------------------------------------
path = law.save(out / "kn_cstr_3param.json")
loaded = ExplicitController.load(path)
report("JSON round trip bit-identical", bool(np.array_equal(loaded(states), law(states))))

# --- 2. C ------------------------------------------------------------------------
# generate_c writes <name>.c and <name>.h through CasADi's code generator. The
# header declares CasADi's entry point and a wrapper void <name>_eval(x, a).
files = law.generate_c(out / "c")
fname = files["function"]
report("generated", f"{files['c'].name}, {files['h'].name}")

MAIN_C = r"""
/* Read states "x1 x2" from stdin, print the action of each, then time the call. */
#include <stdio.h>
#include <time.h>
#include "NAME.h"

int main(void) {
  double xs[64][2], a[1];
  int n = 0;
  while (n < 64 && scanf("%lf %lf", &xs[n][0], &xs[n][1]) == 2) {
    NAME_eval(xs[n], a);
    printf("%.17g\n", a[0]);
    n++;
  }
  if (n == 0) return 1;
  /* timing: 10^6 calls, cycling over the states read */
  const long calls = 1000000;
  volatile double sink = 0.0;
  struct timespec t0, t1;
  clock_gettime(CLOCK_MONOTONIC, &t0);
  for (long i = 0; i < calls; i++) {
    NAME_eval(xs[i % n], a);
    sink += a[0];
  }
  clock_gettime(CLOCK_MONOTONIC, &t1);
  double ns = ((t1.tv_sec - t0.tv_sec) * 1e9 + (t1.tv_nsec - t0.tv_nsec)) / calls;
  printf("ns_per_call %.3f\n", ns);
  return 0;
}
""".replace("NAME", fname)
(out / "c" / "main.c").write_text(MAIN_C)

cc = shutil.which("cc")
if cc is None:
    report("C compiler", "not found: skipped the C part")
else:
    exe = out / "c" / "controller_demo"
    cmd = [cc, "-O2", "-o", str(exe), str(out / "c" / "main.c"), str(files["c"]), "-lm"]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    report("compiled with", " ".join(["cc", "-O2", "-o", "controller_demo", "main.c", files["c"].name, "-lm"]))
    stdin = "\n".join(f"{x1:.17g} {x2:.17g}" for x1, x2 in states) + "\n"
    run = subprocess.run([str(exe)], input=stdin, check=True, capture_output=True, text=True)
    lines = run.stdout.split()
    a_c = np.array([float(s) for s in lines[: len(states)]])
    report("actions (C)", a_c, "{:.10f}")
    report("max |C - Python|", float(np.max(np.abs(a_c - a_python))), "{:.3g}")
    report("C time per call (ns)", float(lines[-1]), "{:.1f}")

# --- 3. CasADi ------------------------------------------------------------------
# to_casadi() is a Function a = f(x) with the gains baked in: it composes with
# any CasADi expression, here the plant's own map, into the closed loop.
f = law.to_casadi()
report("CasADi function", f)
report("max |CasADi - Python|", float(np.max(np.abs(f(states.T).full().ravel() - a_python))), "{:.3g}")
x = ca.SX.sym("x", 2)
closed_loop = ca.Function("closed_loop", [x], [plant.F(x, f(x))])   # x+ = F(x, u(x))
A_cl = ca.Function("closed_loop_jacobian", [x], [ca.jacobian(closed_loop(x), x)])(np.zeros(2)).full()
report("closed-loop eigenvalues at 0", np.sort(np.abs(np.linalg.eigvals(A_cl))), "{:.4f}")
f.save(str(out / "kn_cstr_3param.casadi"))                           # and ca.Function.load(...)
reloaded = ca.Function.load(str(out / "kn_cstr_3param.casadi"))
report("CasADi file reloads", bool(np.array_equal(reloaded(states.T).full(), f(states.T).full())))

# --- 4. In a do-mpc loop ---------------------------------------------------------
# do-mpc code calls u0 = mpc.make_step(x0); x0 = simulator.make_step(u0). An
# explicit law takes the MPC's place: it is a function of the state.
t0 = time.perf_counter()
with warnings.catch_warnings():
    warnings.simplefilter("ignore")           # do-mpc warns about optional dependencies
    import do_mpc
simulator = do_mpc.simulator.Simulator(plant.to_do_mpc())   # continuous model, do-mpc's integrator
simulator.set_param(t_step=plant.dt)
simulator.setup()
x0 = np.array([0.2, -0.15])
simulator.x0 = x0.reshape(-1, 1)
xk, xs_dompc = x0, [x0]
for k in range(50):
    ak = law(xk).reshape(-1, 1)
    xk = np.asarray(simulator.make_step(ak)).ravel()        # all states are measured
    xs_dompc.append(xk)
xs_dompc = np.array(xs_dompc)
xs_kn = plant.simulate(x0, law, 50).states[0]              # the toolbox's RK4 map
report("do-mpc loop final state", xs_dompc[-1], "{:.3e}")
report("max |do-mpc - plant.simulate|", float(np.max(np.abs(xs_dompc - xs_kn))), "{:.2e}")
report("do-mpc part seconds", time.perf_counter() - t0, "{:.1f}")
report("output folder", out if args.out else "(temporary)")
