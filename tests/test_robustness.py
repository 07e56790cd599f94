"""kncontrol.robustness against a hand Monte-Carlo on a linear plant, and disk margins against closed forms."""
import math

import casadi as ca
import numpy as np
import pytest

import kncontrol
from kncontrol import Plant, QuadraticCost
from kncontrol.control import LinearMPC, lqr, lqr_gain
from kncontrol.control.robust import DiskMargin, RobustnessResult, disk_interval, disk_margin, robustness

DT = 0.1
X_BOX = [(-3.0, 3.0), (-3.0, 3.0)]
A_BOX = (-2.0, 2.0)


def spring_mass(theta):
    """Euler-sampled mass-spring-damper, theta = (mass, stiffness, damping): linear, origin at rest."""
    m, k, c = (float(t) for t in theta)
    x, a = ca.SX.sym("x", 2), ca.SX.sym("a")
    x_next = ca.vertcat(x[0] + DT * x[1], x[1] + DT * (-k * x[0] - c * x[1] + a) / m)
    return Plant.discrete(x, a, x_next, X_BOX, A_BOX, dt=DT, name="spring_mass")


def hand_matrices(theta):
    m, k, c = theta
    return np.array([[1.0, DT], [-DT * k / m, 1.0 - DT * c / m]]), np.array([[0.0], [DT / m]])


NOMINAL = np.array([1.0, -0.5, 0.1])           # a negative stiffness: open-loop unstable
COST = QuadraticCost.create(2, 1, Q=[[2.0, 0.0], [0.0, 0.5]], R=0.3, horizon=30)
X0 = np.array([[1.0, 0.0], [-0.5, 0.8], [0.3, -1.0]])


def hand_monte_carlo(K, perturb, n, seed, steps):
    """The same draws (numpy default_rng(seed).uniform(1 - p, 1 + p, (n, 3))) simulated by hand."""
    f = np.random.default_rng(seed).uniform(1 - perturb, 1 + perturb, (n, 3))
    costs, unstable, left = [], [], []
    for row in f:
        A, B = hand_matrices(NOMINAL * row)
        oc, out, end = [], False, False
        for x in X0:
            c = 0.0
            for t in range(steps + 1):
                out |= bool(np.any(np.abs(x) > 3.0))
                end |= t == steps and bool(np.any(np.abs(x) > 3.0) or not np.all(np.isfinite(x)))
                u = np.clip(-K @ x, *A_BOX)
                c += x @ COST.Q @ x + u @ COST.R @ u
                if t < steps:
                    x = A @ x + B @ u
            oc.append(c)
        costs.append(math.exp(np.mean(np.log(oc))))
        unstable.append(end)
        left.append(out)
    return f, np.array(costs), (np.array(unstable), np.array(left))


@pytest.fixture(scope="module")
def law():
    return lqr(spring_mass(NOMINAL), COST.Q, COST.R, kind="discrete")


def test_robustness_equals_a_hand_monte_carlo(law):
    K = np.asarray(law.metadata["K"], float)
    res = robustness(law, spring_mass, NOMINAL, COST, X0, perturb=0.6, n=24, seed=5, steps=40)
    f, costs, unstable = hand_monte_carlo(K, 0.6, 24, 5, 40)
    np.testing.assert_array_equal(res.factors, f)                                  # the same draws
    np.testing.assert_allclose(res.costs, costs, rtol=1e-10)
    np.testing.assert_array_equal(res.unstable, unstable[0])
    np.testing.assert_array_equal(res.left_box, unstable[1])
    assert res.cost_median == pytest.approx(np.quantile(costs, 0.5), rel=1e-10)
    assert res.cost_p90 == pytest.approx(np.quantile(costs, 0.9), rel=1e-10)
    assert res.cost_worst == pytest.approx(costs.max(), rel=1e-10)
    assert res.unstable_share == unstable[0].mean() and res.left_box_share == unstable[1].mean()
    assert res.failed_solve_share is None and res.failed_solves is None          # an explicit law: no solves
    # the nominal plant's own cost, and a zero spread reproduces it on every draw
    _, c0, _ = hand_monte_carlo(K, 0.0, 1, 0, 40)
    assert res.nominal_cost == pytest.approx(c0[0], rel=1e-10)
    flat = robustness(law, spring_mass, NOMINAL, COST, X0, perturb=0.0, n=3, seed=1, steps=40, margins=False)
    np.testing.assert_allclose(flat.costs, c0[0], rtol=1e-12)
    # the same seed gives the same result, another seed other draws
    again = robustness(law, spring_mass, NOMINAL, COST, X0, perturb=0.6, n=24, seed=5, steps=40)
    np.testing.assert_array_equal(again.costs, res.costs)
    other = robustness(law, spring_mass, NOMINAL, COST, X0, perturb=0.6, n=24, seed=6, steps=40, margins=False)
    assert not np.array_equal(other.factors, res.factors)


def test_a_weak_law_is_unstable_on_part_of_the_plants():
    """Gain 0.55 against the negative stiffness 0.5: the loop's stiffness k + 0.55 changes sign for some draws."""
    x = ca.SX.sym("x", 2)
    weak = ca.Function("weak", [x], [-(0.55 * x[0] + 0.6 * x[1])])
    res = robustness(weak, spring_mass, NOMINAL, COST, X0, perturb=0.5, n=32, seed=0, steps=150, margins=False)
    K = np.array([[0.55, 0.6]])
    _, costs, unstable = hand_monte_carlo(K, 0.5, 32, 0, 150)
    np.testing.assert_array_equal(res.unstable, unstable[0])
    np.testing.assert_array_equal(res.left_box, unstable[1])
    assert 0.0 < res.unstable_share < 1.0 and res.unstable_share == unstable[0].mean()
    np.testing.assert_allclose(res.costs, costs, rtol=1e-10)


def test_the_lqr_disk_margin_keeps_the_discrete_return_difference_guarantee(law):
    """Discrete LQR: (I + L)^*(R + B'PB)(I + L) = R + G^* Q G >= R, so |1 + L(e^{jw})| >= sqrt(R / (R + B'PB)).

    At skew 1 the disk margin is min_w |1 + L|: at least that bound; the gain interval is [1/(1+alpha),
    1/(1-alpha)] and the phase margin 2 arcsin(alpha/2) (the unit circle points inside |1 + L| >= alpha)."""
    plant = spring_mass(NOMINAL)
    A, B = hand_matrices(NOMINAL)
    K, P, _ = lqr_gain(plant, COST.Q, COST.R, kind="discrete")
    R = float(COST.R[0, 0])
    bound = math.sqrt(R / (R + (B.T @ P @ B).item()))
    dm = disk_margin(law, plant, skew=1.0)
    assert isinstance(dm, DiskMargin) and dm.channels == 1
    # min |1 + L| on the unit circle by hand, on a fine grid refined about its minimum
    w = np.linspace(0.0, math.pi, 200_001)
    z = np.exp(1j * w)
    L = np.array([(K @ np.linalg.solve(zi * np.eye(2) - A, B))[0, 0] for zi in z[::50]])
    i = int(np.argmin(np.abs(1 + L))) * 50
    zz = z[max(0, i - 50): i + 51]
    hand = min(abs(1 + (K @ np.linalg.solve(zi * np.eye(2) - A, B))[0, 0]) for zi in zz)
    assert dm.alpha >= bound
    # python-control's grid (2000 frequencies) can only miss the minimum upwards, by O(h^2); where both
    # grids hold the minimum's frequency (here the Nyquist one) the two paths evaluate the same point by
    # different operations (CasADi's Jacobians against the hand matrices), so they may differ by the
    # rounding of the 2 x 2 solve: a few ulps times its condition number at that point
    zmin = zz[int(np.argmin([abs(1 + (K @ np.linalg.solve(zi * np.eye(2) - A, B))[0, 0]) for zi in zz]))]
    rounding = 16 * np.finfo(float).eps * np.linalg.cond(zmin * np.eye(2) - A)
    assert hand * (1 - rounding) <= dm.alpha <= hand * (1 + 1e-4)
    assert dm.gain_min == pytest.approx(1 / (1 + dm.alpha), rel=1e-12)
    assert dm.gain_max == pytest.approx(1 / (1 - dm.alpha), rel=1e-12)
    assert dm.phase_margin_deg == pytest.approx(math.degrees(2 * math.asin(dm.alpha / 2)), rel=1e-12)


def test_the_continuous_lqr_guarantee_in_the_fast_sampling_limit():
    """Continuous-time SISO LQR: |1 + L(jw)| >= 1, gain margin [1/2, inf), phase margin >= 60 degrees. The
    sampled loop of a continuous LQR gain at dt = 1 ms keeps it up to the bound sqrt(R / (R + B'PB)) -> 1."""
    xs, a = ca.SX.sym("x", 2), ca.SX.sym("a")
    plant = Plant.continuous(xs, a, ca.vertcat(xs[1], 0.5 * xs[0] - 0.1 * xs[1] + a), dt=1e-3,
                             x_bounds=X_BOX, a_bounds=(-50.0, 50.0))
    law = lqr(plant, COST.Q, COST.R, kind="discrete")
    _, P, _ = lqr_gain(plant, COST.Q, COST.R, kind="discrete")
    lin = plant.linearize()
    R = float(COST.R[0, 0])
    bound = math.sqrt(R / (R + (lin.B.T @ P @ lin.B).item()))
    assert bound > 0.99
    dm = disk_margin(law, plant, skew=1.0)
    g0, _, pm = disk_interval(bound, 1.0)
    assert dm.alpha >= bound and dm.gain_min <= g0 <= 1 / 1.99 and pm >= 59.0 and dm.phase_margin_deg >= pm
    # the limit itself, alpha = 1 at skew 1
    assert disk_interval(1.0, 1.0)[:2] == (0.5, math.inf)
    assert disk_interval(1.0, 1.0)[2] == pytest.approx(60.0, abs=1e-12)


def test_balanced_margin_against_python_control_on_a_hand_built_loop(law):
    import control

    plant = spring_mass(NOMINAL)
    A, B = hand_matrices(NOMINAL)
    K = np.asarray(law.metadata["K"], float)
    omega = np.linspace(1e-6, math.pi / DT, 4001)
    ref, ref_db, ref_pm = control.disk_margins(control.ss(A, B, K, 0, DT), omega, skew=0.0)
    dm = disk_margin(law, plant)
    assert dm.skew == 0.0
    assert dm.alpha == pytest.approx(ref, rel=1e-4)
    assert dm.gain_margin_db == pytest.approx(ref_db, rel=1e-3)
    assert dm.phase_margin_deg == pytest.approx(ref_pm, rel=1e-3)
    # balanced disk: [(2 - alpha) / (2 + alpha), (2 + alpha) / (2 - alpha)]
    assert dm.gain_min == pytest.approx((2 - dm.alpha) / (2 + dm.alpha), rel=1e-12)
    assert dm.gain_max == pytest.approx((2 + dm.alpha) / (2 - dm.alpha), rel=1e-12)


def test_an_mpc_row_has_no_margin_and_counts_failed_solves():
    plant = spring_mass(NOMINAL)
    mpc = LinearMPC(plant, QuadraticCost.create(2, 1, Q=COST.Q, R=COST.R, horizon=8))
    res = robustness(mpc, spring_mass, NOMINAL, COST, X0[:2], perturb=0.3, n=4, seed=0, steps=10)
    assert res.disk_margin is None and "LinearMPC solves an optimisation" in res.margin_note
    assert res.failed_solve_share == 0.0 and res.failed_solves.tolist() == [0, 0, 0, 0]
    assert res.unstable_share == 0.0
    d = res.to_dict()
    assert d["disk_margin"] is None and d["failed_solve_share"] == 0.0 and len(d["costs"]) == 4
    assert "no disk margin" in res.summary()


def test_exports_and_result_objects(law):
    assert kncontrol.robustness is robustness and kncontrol.RobustnessResult is RobustnessResult
    assert kncontrol.disk_margin is disk_margin
    res = robustness(law, spring_mass, NOMINAL, COST, X0, n=2)
    with pytest.raises(AttributeError):
        res.n = 3                                                            # frozen
    d = res.to_dict()
    assert d["n"] == 2 and d["perturb"] == 0.1 and d["disk_margin"]["skew"] == 0.0
    assert "2 plants" in res.summary() and "disk margin" in res.summary()


@pytest.mark.parametrize("kwargs, exc, match", [
    (dict(perturb=1.0), ValueError, r"perturb: expected a number in \[0, 1\)"),
    (dict(perturb=-0.1), ValueError, r"perturb: expected a number in \[0, 1\)"),
    (dict(perturb="0.1"), TypeError, r"perturb: expected a number"),
    (dict(n=0), ValueError, r"n must be > 0"),
    (dict(n=2.0), TypeError, r"n must be an integer"),
    (dict(seed=-1), ValueError, r"seed must be >= 0"),
    (dict(nominal=[[1.0, 2.0]]), ValueError, r"nominal: expected a non-empty 1-D array"),
    (dict(nominal=[1.0, np.nan, 0.1]), ValueError, r"nominal: expected a non-empty 1-D array of finite"),
    (dict(nominal=[]), ValueError, r"nominal: expected a non-empty 1-D array"),
    (dict(cost="Q"), TypeError, r"cost: expected a kncontrol.QuadraticCost"),
    (dict(plant_factory=3), TypeError, r"plant_factory: expected a callable"),
    (dict(plant_factory=lambda th: "plant"), TypeError, r"plant_factory: expected it to return a kncontrol.Plant"),
    (dict(controller=None), TypeError, r"controller: expected a callable"),
    (dict(x0=[[1.0, 0.0, 0.0]]), ValueError, r"x0"),
    (dict(skew=2.0), ValueError, r"skew: expected a number in \[-1, 1\]"),
])
def test_bad_input(law, kwargs, exc, match):
    args = dict(controller=law, plant_factory=spring_mass, nominal=NOMINAL, cost=COST, x0=X0)
    args.update(kwargs)
    extra = {k: args.pop(k) for k in ("perturb", "n", "seed", "skew") if k in args}
    with pytest.raises(exc, match=match):
        robustness(args["controller"], args["plant_factory"], args["nominal"], args["cost"], args["x0"], **extra)


def test_margins_do_not_apply_to_an_unstable_loop_or_a_law_away_from_zero():
    from kncontrol.control.robust import MarginsNotApplicable

    plant = spring_mass(NOMINAL)
    x = ca.SX.sym("x", 2)
    with pytest.raises(MarginsNotApplicable, match=r"the linearised closed loop is unstable"):
        disk_margin(ca.Function("zero", [x], [0 * x[0]]), plant)
    with pytest.raises(MarginsNotApplicable, match=r"the law is not zero at the equilibrium"):
        disk_margin(ca.Function("offset", [x], [0.1 - x[0]]), plant)
    with pytest.raises(MarginsNotApplicable, match=r"disk margins apply to explicit laws"):
        disk_margin(lambda s: -s[:1], plant)
