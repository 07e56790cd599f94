"""Tutorial: your own plant and policy family, from CasADi to a synthesised controller.

A double-well (Duffing) oscillator, written here from scratch in CasADi:

    dx1/dt = x2
    dx2/dt = x1 - x1^3 - 0.5 x2 + a

Under a = 0 the origin is unstable and x = (+-1, 0) are stable. We learn the
Koopman-Nemytskii operator over the linear feedback laws a = v1 x1 + v2 x2,
synthesise the gains by kernel sum-of-squares, and compare the result with LQR
and a nonlinear MPC on the true model by simulating all three.

Run from the repository root:  python docs/tutorials/custom_plant.py
It prints one "name: value" line per result (tests/test_docs.py reads them) and
takes about 20 s on a 2-core machine.
"""
import time
import warnings

import casadi as ca
import numpy as np

from kncontrol import KoopmanNemytskii, Plant, PolicyFamily, QuadraticCost, sample_snapshots, synthesize
from kncontrol.control import NonlinearMPC, lqr
from kncontrol.learning.diagnostics import sector_bound, single_step_rmse, true_costs

t_start = time.perf_counter()


def report(name, value, fmt="{:.6g}"):
    """One result per line, "name: value"."""
    if isinstance(value, (list, tuple, np.ndarray)):
        text = "[" + ", ".join(fmt.format(float(v)) for v in np.ravel(value)) + "]"
    else:
        text = fmt.format(value) if isinstance(value, (float, np.floating)) else str(value)
    print(f"{name}: {text}")


# --- 1. The plant: a CasADi vector field, discretised by the toolbox ----------
# Plant.continuous builds the zero-order-hold map x+ = F(x, a) over dt with
# fixed-step RK4 (here 2 substeps), checks that the origin is an equilibrium,
# and keeps the state box X (the sampling region) and the action box A.
x, a = ca.SX.sym("x", 2), ca.SX.sym("a")
rhs = ca.vertcat(x[1], x[0] - x[0] ** 3 - 0.5 * x[1] + a)
plant = Plant.continuous(x, a, rhs, dt=0.1, x_bounds=[(-1.0, 1.0), (-1.0, 1.0)],
                         a_bounds=(-8.0, 8.0), name="duffing", substeps=2)
report("plant", plant)
report("open-loop eigenvalues (discrete)", np.linalg.eigvals(plant.linearize().A), "{:.4f}")

# --- 2. The policy family: any CasADi expression in x and v -----------------
# u(x | v) = v1 x1 + v2 x2 with v in V = [-4, -1] x [-3.5, -0.5], a box around
# the LQR gain. PolicyFamily detects that the law is linear in v and then
# evaluates it by matrix products.
xs, v = ca.SX.sym("x", 2), ca.SX.sym("v", 2)
family = PolicyFamily(xs, v, v[0] * xs[0] + v[1] * xs[1], bounds=[(-4.0, -1.0), (-3.5, -0.5)],
                      name="linear-gain")
report("family", family)

# --- 3. Learn the Koopman-Nemytskii operator --------------------------------
# Closed-loop snapshots (x, v, y = F(x, u(x | v))) on X x V (scrambled Sobol).
data = sample_snapshots(plant, family, 512, method="sobol", seed=0)
# Default kernels: linear-radial Wendland (k = 2) on states, radial Wendland
# (k = 2) on policy parameters. scales="auto" (the default) picks the support
# radii and the regularisation by leave-one-out error of the one-step
# prediction. rank=60 compresses the multi-step propagator (Concepts > Policy
# evaluation): policy evaluation becomes a 60 x 60 recursion per policy.
t0 = time.perf_counter()
model = KoopmanNemytskii(rank=60)
with warnings.catch_warnings():          # wide supports make the Gram matrix ill-conditioned
    warnings.simplefilter("ignore", RuntimeWarning)
    model.fit(data, family=family)
report("fit seconds", time.perf_counter() - t0, "{:.2f}")
info = model.fit_info_
report("support radii (state, policy)", [info.state_scale, info.input_scale], "{:.3f}")
report("regularization", info.regularization, "{:.3g}")
report("condition number", info.condition_number, "{:.3g}")
# To experiment quickly, freeze what "auto" chose and skip the search:
#   KoopmanNemytskii(state_kernel=model.state_kernel_, policy_kernel=model.policy_kernel_,
#                    regularization=model.regularization_, scales="fixed", rank=60)

test = sample_snapshots(plant, family, 500, method="uniform", seed=1)
report("one-step RMSE", single_step_rmse(model, test), "{:.3e}")
report("sector bound max", sector_bound(model, test).max, "{:.4f}")
report("prediction at the origin", model.predict([0.0, 0.0], [-2.0, -1.5]), "{:.1f}")

# Multi-step prediction: the operator recursion and re-lifting, against the truth.
x0_check = np.array([[0.6, -0.4], [-0.5, 0.5], [0.3, 0.7]])
v_check = np.array([-2.0, -1.5])
truth = plant.simulate(x0_check, family.fixed(v_check), 30).states
report("30-step error, operator recursion",
       np.abs(model.rollout(x0_check, v_check, 30) - truth).max(), "{:.3e}")
report("30-step error, re-lifting",
       np.abs(model.rollout_relift(x0_check, v_check, 30) - truth).max(), "{:.3e}")

# --- 4. Synthesise -------------------------------------------------------------
# Minimise the predicted cost sum_{t<40} (|x_t|^2 + a_t^2), averaged over 30
# initial states, over the family: 128 Sobol candidates, kernel sum-of-squares,
# then a local polish on the model's prediction.
cost = QuadraticCost.create(2, 1, Q=1.0, R=1.0, Qf=0.0, horizon=40)
X0 = np.random.default_rng(3).uniform(-0.8, 0.8, (30, 2))
V_probe = family.bounds[:, 0] + np.random.default_rng(4).random((8, 2)) * np.ptp(family.bounds, axis=1)
J_rank = model.evaluate(cost, V_probe, X0).mean(1)
J_exact = model.evaluate(cost, V_probe, X0, method="batched").mean(1)
report("rank-60 vs exact evaluation, max rel diff", np.max(np.abs(J_rank / J_exact - 1)), "{:.2e}")

t0 = time.perf_counter()
result = synthesize(model, family, cost, X0, n_candidates=128, seed=0)
report("synthesis seconds", time.perf_counter() - t0, "{:.2f}")
report("v* (KN synthesis)", result.params, "{:.4f}")
report("v* (kernel SoS, before polish)", result.sos_params, "{:.4f}")
report("predicted cost at v*", result.predicted_cost, "{:.5f}")

# The same cost on the true plant, and the true optimum over the family.
J_true = lambda vv: float(true_costs(plant, family, cost, np.atleast_2d(vv), X0).mean())  # noqa: E731
report("true cost at v*", J_true(result.params), "{:.5f}")
from scipy.optimize import minimize  # noqa: E402

opt = minimize(J_true, result.params, method="Nelder-Mead", bounds=list(map(tuple, family.bounds)),
               options={"xatol": 1e-6, "fatol": 1e-10})
report("true optimum over the family", opt.x, "{:.4f}")
report("regret of v*", J_true(result.params) / opt.fun - 1, "{:.2e}")

# --- 5. Compare with LQR and NMPC on the true plant --------------------------
# LQR: continuous-time Riccati on the linearisation (Q = I, R = 1), a = -K x.
# NMPC: multiple shooting on the plant's own RK4 map, Gauss-Newton SQP + OSQP,
# same stage cost and horizon.
lqr_law = lqr(plant, Q=1.0, R=1.0)
report("v (LQR)", lqr_law.params, "{:.4f}")
nmpc = NonlinearMPC(plant, cost, 40, backend="casadi")
X_test = np.random.default_rng(5).uniform(-0.8, 0.8, (8, 2))     # not the synthesis states
steps = 60
for name, controller in (("KN synthesis", result.controller), ("LQR", lqr_law), ("NMPC", nmpc)):
    costs, times = [], []
    for x0 in X_test:
        if hasattr(controller, "reset"):
            controller.reset()          # MPC: forget the previous orbit's warm start
        sim = plant.simulate(x0, controller, steps)
        costs.append(sim.total_cost()[0])   # sum_{t<60} |x_t|^2 + a_t^2
        times.append(sim.compute_times.mean())
    report(f"closed-loop cost, {name}", float(np.mean(costs)), "{:.5f}")
    report(f"time per step, {name} (ms)", 1e3 * float(np.mean(times)), "{:.3g}")

report("total seconds", time.perf_counter() - t_start, "{:.1f}")
