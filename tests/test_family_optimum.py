"""best_in_family: the family's true optimum, against closed forms and independent optimisers."""
import json

import casadi as ca
import numpy as np
import pytest
from scipy.optimize import brentq, minimize
from scipy.stats import qmc

from kncontrol import Plant, PolicyFamily, QuadraticCost
from kncontrol.learning.diagnostics import true_costs
from kncontrol.synthesis.family_optimum import FTOL, FamilyOptimum, _ClosedLoopCost, best_in_family, regret

EPS = np.finfo(float).eps

# --------------------------------------------------------------------------- a scalar linear plant
# x+ = A x + B a, a = v x: x_t = c^t x0 with c = A + B v, so the cost is a closed form in v:
#   J(v) = mean(x0^2) [ (q + r v^2) S(h) + qf c^(2T) ],  h = d c^2,  S(h) = sum_{t<T} h^t = (1 - h^T) / (1 - h).
A, B, q, r, qf, T, d = 1.2, 0.5, 1.0, 0.5, 3.0, 25, 0.9
X0_SCALAR = np.array([[-0.8], [0.3], [0.5], [1.0]])
M2 = float(np.mean(X0_SCALAR ** 2))
V_BOX = (-4.0, 1.0)


def J_closed(v):
    c = A + B * v
    h = d * c * c
    return M2 * ((q + r * v * v) * (1 - h ** T) / (1 - h) + qf * c ** (2 * T))


def dJ_closed(v):
    c = A + B * v
    h = d * c * c
    S = (1 - h ** T) / (1 - h)
    dS = (-T * h ** (T - 1) * (1 - h) + (1 - h ** T)) / (1 - h) ** 2
    return M2 * (2 * r * v * S + (q + r * v * v) * dS * 2 * d * c * B + qf * 2 * T * c ** (2 * T - 1) * B)


V_STAR = brentq(dJ_closed, -4.0, 0.0, xtol=1e-15)             # the root of the derivative
J2_STAR = (dJ_closed(V_STAR + 1e-5) - dJ_closed(V_STAR - 1e-5)) / 2e-5   # J''(v*)


def step_tolerance(res, J2, width, gtol):
    """How far from the minimiser a converged 1-D L-BFGS-B run on log J can stop, by its stopping test.

    Projected gradient: |J'(v)| width <= gtol J, so |v - v*| <= |J'| / J'' = gtol J / (width J'') to
    first order (factor 2 for the rest). Relative reduction: log J fell by less than
    FTOL max(|log J|, 1) in the last step, which leaves |v - v*| ~ sqrt(2 FTOL max(|log J|, 1) J / J'').
    """
    if "PROJECTED GRADIENT" in res.message:
        return 2 * gtol * res.cost / (width * J2) + 1e-12
    assert "RELATIVE REDUCTION" in res.message
    return np.sqrt(2 * FTOL * max(abs(np.log(res.cost)), 1.0) * res.cost / J2)


def scalar_problem(a_bounds=(-1e8, 1e8)):
    x, a = ca.SX.sym("x"), ca.SX.sym("a")
    plant = Plant.discrete(x, a, A * x + B * a, x_bounds=(-1, 1), a_bounds=a_bounds, name="scalar")
    family = PolicyFamily.linear(1, bounds=[V_BOX])
    cost = QuadraticCost.create(1, 1, Q=q, R=r, Qf=qf, horizon=T, discount=d)
    return plant, family, cost


def test_closed_form_reference_is_consistent():
    # The closed form against the simulated cost, and v* is a minimum inside the box.
    plant, family, cost = scalar_problem()
    V = np.array([[-3.0], [V_STAR], [0.5]])
    assert np.allclose(true_costs(plant, family, cost, V, X0_SCALAR).mean(1), [J_closed(v) for v in V[:, 0]],
                       rtol=1e-13)
    assert V_BOX[0] < V_STAR < V_BOX[1] and J2_STAR > 0


@pytest.mark.parametrize("gtol", [1e-6, 1e-10])
def test_scalar_linear_plant_matches_closed_form_minimiser(gtol):
    plant, family, cost = scalar_problem()
    res = best_in_family(plant, family, cost, X0_SCALAR, gtol=gtol)
    assert isinstance(res, FamilyOptimum) and res.success and res.method == "L-BFGS-B"
    tol_v = step_tolerance(res, J2_STAR, V_BOX[1] - V_BOX[0], gtol)
    assert abs(res.params[0] - V_STAR) <= tol_v
    # The cost at v differs from J* by J'' dv^2 / 2 plus the rounding of a 25-term sum.
    assert abs(res.cost - J_closed(V_STAR)) <= J2_STAR * tol_v ** 2 + 64 * EPS * J_closed(V_STAR)
    # The reported cost is the simulated cost at the reported parameters, to rounding.
    assert res.cost == pytest.approx(true_costs(plant, family, cost, res.params[None], X0_SCALAR).mean(),
                                     rel=64 * EPS)


def test_powell_and_the_derivative_free_fallback():
    plant, family, cost = scalar_problem()
    res = best_in_family(plant, family, cost, X0_SCALAR, method="powell", n_screen=32, n_starts=1)
    assert res.method == "Powell" and res.success
    # Powell stops when log J decreases by less than gtol (relative): J - J* is of order gtol J.
    assert res.cost - J_closed(V_STAR) <= 10 * 1e-10 * J_closed(V_STAR)
    assert abs(res.params[0] - V_STAR) <= np.sqrt(2 * 10 * 1e-10 * J_closed(V_STAR) / J2_STAR)

    class Linear(ca.Callback):       # a plant map CasADi cannot differentiate
        def __init__(self):
            ca.Callback.__init__(self)
            self.construct("linear_callback", {})

        def get_n_in(self):
            return 2

        def get_n_out(self):
            return 1

        def get_sparsity_in(self, i):
            return ca.Sparsity.dense(1, 1)

        def get_sparsity_out(self, i):
            return ca.Sparsity.dense(1, 1)

        def eval(self, arg):
            return [A * arg[0] + B * arg[1]]

    cb = Linear()
    black_box = Plant(cb, dt=1.0, x_bounds=(-1, 1), a_bounds=(-1e8, 1e8), name="black-box")
    with pytest.raises(RuntimeError):
        best_in_family(black_box, family, cost, X0_SCALAR, method="l-bfgs-b", n_screen=4, n_starts=0)
    fb = best_in_family(black_box, family, cost, X0_SCALAR, n_screen=16, n_starts=0)
    assert fb.method == "Powell"
    assert fb.cost - J_closed(V_STAR) <= 10 * 1e-10 * J_closed(V_STAR)


def test_actions_are_clipped_as_plant_simulate_does():
    # a_bounds = [-0.3, 0.3]: strong gains saturate. clip=True is Plant.simulate's closed loop (and
    # true_costs', which clips as simulate does); clip=False is the unsaturated law.
    plant, family, cost = scalar_problem(a_bounds=(-0.3, 0.3))
    V = np.array([[-3.5], [-1.0], [0.8]])
    clipped = _ClosedLoopCost(plant, family, cost, X0_SCALAR, True, 10, False).values(V)
    raw = _ClosedLoopCost(plant, family, cost, X0_SCALAR, False, 10, False).values(V)
    sim = [plant.simulate(X0_SCALAR, family.fixed(v), T).states for v in V]
    # The simulated orbits' cost, by hand (discounted stages + undiscounted terminal):
    acts = [np.clip(v[0] * s[:, :-1, 0], -0.3, 0.3) for v, s in zip(V, sim)]
    hand = [np.mean(sum(d ** t * (q * s[:, t, 0] ** 2 + r * u[:, t] ** 2) for t in range(T)) + qf * s[:, T, 0] ** 2)
            for s, u in zip(sim, acts)]
    assert np.allclose(clipped, hand, rtol=1e-13)
    assert np.allclose(clipped, true_costs(plant, family, cost, V, X0_SCALAR).mean(1), rtol=1e-13)
    assert np.all(np.abs(raw - clipped) > 1e-3 * raw)            # saturation is active at every V
    # The optimum with saturation differs from the unsaturated closed form, and equals its own simulation.
    res = best_in_family(plant, family, cost, X0_SCALAR)
    sim = plant.simulate(X0_SCALAR, family.fixed(res.params), T)
    u = sim.actions[..., 0]
    hand = np.mean(sum(d ** t * (q * sim.states[:, t, 0] ** 2 + r * u[:, t] ** 2) for t in range(T))
                   + qf * sim.states[:, T, 0] ** 2)
    assert res.cost == pytest.approx(hand, rel=1e-13)
    assert res.cost > J_closed(V_STAR) * (1 + 1e-6)


# --------------------------------------------------------------------------- two basins
def two_basin_family():
    # u = (v* + p(s)) x with p(s) = 2 s^3 - 3 s^2 + 1.3: p' = 6 s (s - 1), so the gain has a local maximum
    # at s = 0 and a local minimum at s = 1 (gain v* + 0.3 > v*). J(s) = J_closed(v* + p(s)) has its
    # global minimum where p(s0) = 0 (s0 < 0, gain v*) and a worse local minimum at s = 1.
    x, s = ca.SX.sym("x"), ca.SX.sym("s")
    return PolicyFamily(x, s, (V_STAR + 2 * s ** 3 - 3 * s ** 2 + 1.3) * x, bounds=[(-1.5, 2.0)], name="two-basin")


def test_restarts_find_the_global_basin():
    plant, _, cost = scalar_problem()
    family = two_basin_family()
    roots = np.roots([2.0, -3.0, 0.0, 1.3])
    s0 = float(roots[(np.abs(roots.imag) < 1e-12) & (roots.real < 0)].real[0])
    J_local = J_closed(V_STAR + 0.3)
    assert J_local > J_closed(V_STAR) * 1.05
    # From the box centre (s = 0.25, right of the hump at s = 0) alone: the worse minimum at s = 1.
    centre_only = best_in_family(plant, family, cost, X0_SCALAR, n_screen=0, n_starts=0)
    assert len(centre_only.starts) == 1 and centre_only.starts[0, 0] == 0.25
    assert centre_only.params[0] == pytest.approx(1.0, abs=1e-6)
    assert centre_only.cost == pytest.approx(J_local, rel=1e-12)
    # With the Sobol screening and restarts: the global minimum, closed form to the optimiser's tolerance.
    res = best_in_family(plant, family, cost, X0_SCALAR)
    J2_s = J2_STAR * (6 * s0 * (s0 - 1)) ** 2                # J''(s0) = J''(v*) p'(s0)^2
    tol_s = step_tolerance(res, J2_s, 3.5, 1e-10)
    assert abs(res.params[0] - s0) <= tol_s
    assert res.cost == pytest.approx(J_closed(V_STAR), rel=1e-12)
    assert res.start_costs[0] == pytest.approx(J_local, rel=1e-12)      # the centre's run was the bad one
    assert res.start_costs.min() == res.cost


# --------------------------------------------------------------------------- CSTR
@pytest.fixture(scope="module")
def cstr_problem():
    from models import cstr

    plant, family = cstr.plant(), cstr.policy_family(2)
    cost = QuadraticCost.create(2, 1, Q=1, R=1, Qf=3, horizon=25)
    X0 = np.random.default_rng(0).uniform(-0.25, 0.25, (50, 2))
    return plant, family, cost, X0, best_in_family(plant, family, cost, X0)


def test_cstr_beats_sobol_and_lqr_and_is_stationary(cstr_problem):
    plant, family, cost, X0, res = cstr_problem
    J = lambda V: true_costs(plant, family, cost, np.atleast_2d(V), X0).mean(1)  # noqa: E731
    assert res.success and res.n_evaluations <= 2000
    assert res.cost == pytest.approx(J(res.params)[0], rel=64 * EPS)
    # Better than every point of an independent Sobol batch (another seed) and than the LQR gain.
    S = qmc.scale(qmc.Sobol(2, scramble=True, seed=12345).random(256), family.bounds[:, 0], family.bounds[:, 1])
    J_S = J(S)
    assert res.cost <= np.nanmin(J_S)
    assert res.cost <= J([-0.546, 0.050])[0]
    # Better than (or equal to) an independent derivative-free optimiser on true_costs, from the LQR gain.
    nm = minimize(lambda v: J(v)[0], [-0.546, 0.050], method="Nelder-Mead", bounds=family.bounds,
                  options={"xatol": 1e-7, "fatol": 1e-15, "maxfev": 2000})
    assert res.cost <= nm.fun * (1 + 1e-12)
    assert np.allclose(res.params, nm.x, atol=1e-4)
    # Interior, and stationary: central differences of true_costs (Richardson-extrapolated, error
    # O(h^4) + O(eps J / h)) give a gradient whose Newton step would gain < 1e-12 of the cost.
    lo, hi = family.bounds[:, 0], family.bounds[:, 1]
    assert np.all(res.params - lo > 1e-2 * (hi - lo)) and np.all(hi - res.params > 1e-2 * (hi - lo))
    h, E = 1e-3, np.eye(2)

    def grad(step):
        return np.array([(J(res.params + step * e)[0] - J(res.params - step * e)[0]) / (2 * step) for e in E])

    g = (4 * grad(h / 2) - grad(h)) / 3
    H = np.array([[(J(res.params + h * (ei + ej))[0] - J(res.params + h * (ei - ej))[0]
                    - J(res.params - h * (ei - ej))[0] + J(res.params - h * (ei + ej))[0]) / (4 * h * h)
                   for ej in E] for ei in E])
    assert np.all(np.linalg.eigvalsh(H) > 0)                        # a minimum
    assert 0.5 * g @ np.linalg.solve(H, g) <= 1e-12 * res.cost
    assert np.linalg.norm(np.linalg.solve(H, g)) <= 1e-5


def test_cstr_extra_starts_and_serialisation(cstr_problem):
    plant, family, cost, X0, res = cstr_problem
    d = json.loads(json.dumps(res.to_dict()))
    assert d["params"] == res.params.tolist() and d["cost"] == res.cost and d["n_x0"] == 50
    assert d["n_rollouts"] == 50 * d["n_evaluations"] and len(d["starts"]) == len(d["start_costs"]) == 5
    assert "L-BFGS-B" in res.summary() and f"{res.n_evaluations} of 2000" in res.summary()
    # A synthesised v* given as an extra start is the second start, screened and polished.
    extra = best_in_family(plant, family, cost, X0, extra_starts=[[-0.549, 0.175]], n_screen=16, n_starts=1)
    assert extra.starts[1].tolist() == [-0.549, 0.175]
    assert extra.cost == pytest.approx(res.cost, rel=1e-9)


# --------------------------------------------------------------------------- budget, determinism
@pytest.mark.parametrize("budget", [1, 2, 7, 40, 150])
def test_budget_is_respected_and_counted(budget, monkeypatch):
    calls = {"n": 0}
    orig = {name: getattr(_ClosedLoopCost, name) for name in ("values", "value", "value_and_grad")}

    def counting(name, cost_of):
        def wrapper(self, arg):
            out = orig[name](self, arg)      # counts only calls that ran (the original raises first)
            calls["n"] += cost_of(arg)
            return out
        return wrapper

    monkeypatch.setattr(_ClosedLoopCost, "values", counting("values", lambda V: V.shape[0]))
    monkeypatch.setattr(_ClosedLoopCost, "value", counting("value", lambda v: 1))
    monkeypatch.setattr(_ClosedLoopCost, "value_and_grad", counting("value_and_grad", lambda v: 2))
    plant, family, cost = scalar_problem()
    res = best_in_family(plant, family, cost, X0_SCALAR, budget=budget)
    assert res.n_evaluations == calls["n"] <= budget
    assert res.n_rollouts == res.n_evaluations * 4
    assert V_BOX[0] <= res.params[0] <= V_BOX[1]
    assert res.cost == pytest.approx(true_costs(plant, family, cost, res.params[None], X0_SCALAR).mean(),
                                     rel=64 * EPS)
    if budget == 1:                   # only the centre could be evaluated
        assert res.params[0] == -1.5 and not res.success and res.n_screened == 0
    if budget >= 40:
        assert res.n_screened == budget // 2 - 1


def test_same_seed_same_answer_other_seed_same_optimum():
    plant, _, cost = scalar_problem()
    family = two_basin_family()
    a = best_in_family(plant, family, cost, X0_SCALAR, seed=3, n_screen=64)
    b = best_in_family(plant, family, cost, X0_SCALAR, seed=3, n_screen=64)
    c = best_in_family(plant, family, cost, X0_SCALAR, seed=4, n_screen=64)
    assert np.array_equal(a.params, b.params) and a.cost == b.cost
    assert a.n_evaluations == b.n_evaluations and np.array_equal(a.starts, b.starts)
    assert np.array_equal(a.start_costs, b.start_costs)
    assert not np.array_equal(a.starts[1:], c.starts[1:])          # other Sobol points ...
    assert c.cost == pytest.approx(a.cost, rel=1e-12)               # ... the same optimum


# --------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("change, exc, match", [
    ({"plant": "cstr"}, TypeError, "plant must be a kncontrol Plant; got str"),
    ({"family": None}, TypeError, "family must be a kncontrol PolicyFamily; got NoneType"),
    ({"cost": {"Q": 1}}, TypeError, "cost must be a kncontrol QuadraticCost; got dict"),
    ({"cost": QuadraticCost.create(2, 1)}, ValueError, "cost: the cost is for 2 states"),
    ({"family": PolicyFamily.linear(2, bounds=[(-1, 1)] * 2)}, ValueError, "maps 2 states to 1 actions"),
    ({"x0": [[0.5], [np.nan]]}, ValueError, "x0 must be finite"),
    ({"x0": [[0.5], [1.5]]}, ValueError, r"x0 has 1 of 2 rows outside the box \[\[-1.0, 1.0\]\]"),
    ({"x0": np.zeros((2, 2))}, ValueError, "x0 has the wrong number of columns; expected 1 instead of 2"),
    ({"x0": "a"}, TypeError, "x0 must be numeric"),
    ({"budget": 0}, ValueError, "budget must be > 0; got 0"),
    ({"budget": 10.0}, TypeError, "budget must be an integer; got 10.0"),
    ({"seed": -1}, ValueError, "seed must be >= 0; got -1"),
    ({"seed": None}, TypeError, "seed must be an integer; got None"),
    ({"n_screen": -4}, ValueError, "n_screen must be >= 0"),
    ({"n_starts": 1.5}, TypeError, "n_starts must be an integer"),
    ({"gtol": 0.0}, ValueError, "gtol must be > 0"),
    ({"gtol": float("nan")}, ValueError, "gtol must be finite"),
    ({"clip": "yes"}, TypeError, "clip must be True or False; got 'yes'"),
    ({"method": "bfgs"}, ValueError, "method must be one of .*; got 'bfgs'"),
    ({"extra_starts": [[5.0]]}, ValueError, "extra_starts has 1 of 1 rows outside the box"),
    ({"extra_starts": [[np.nan]]}, ValueError, "extra_starts must be finite"),
    ({"maxiter": 5}, TypeError, r"best_in_family got unexpected keyword argument\(s\) \['maxiter'\]"),
])
def test_bad_input_names_the_argument(change, exc, match):
    plant, family, cost = scalar_problem()
    args = {"plant": plant, "family": family, "cost": cost, "x0": X0_SCALAR}
    args.update(change)
    with pytest.raises(exc, match=match):
        best_in_family(args.pop("plant"), args.pop("family"), args.pop("cost"), args.pop("x0"), **args)


def test_regret():
    assert regret(0.0663, 0.065) == pytest.approx(0.0663 / 0.065 - 1, rel=1e-15)
    assert regret(0.065, 0.065) == 0.0
    assert np.array_equal(regret(np.array([0.13, np.inf]), 0.065), [1.0, np.inf])
    assert regret(0.06, 0.065) < 0                                     # best_cost was not optimal
    for bad_best in (0.0, -1.0, np.inf, np.nan):
        with pytest.raises(ValueError, match="best_cost must be finite and > 0"):
            regret(0.07, bad_best)
    for bad_true in (0.0, -0.1, np.nan):
        with pytest.raises(ValueError, match="true_cost must be > 0"):
            regret(bad_true, 0.065)
    with pytest.raises(TypeError, match="true_cost and best_cost must be numbers"):
        regret("high", 0.065)
