"""The quadruple tank (Johansson 2000) and the ball and beam (Hauser, Sastry & Kokotović 1992)."""
import itertools
from math import factorial

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from kncontrol import QuadraticCost
from kncontrol.learning.diagnostics import true_costs
from models import ball_beam, get_model, quadruple_tank

MODELS = [quadruple_tank, ball_beam]

# ---------------------------------------------------------------- the published equations, in numpy
# Johansson (2000), eq. (1), P- parameters
QT_A, QT_a = np.array([28.0, 32.0, 28.0, 32.0]), np.array([0.071, 0.057, 0.071, 0.057])
QT_k, QT_gamma, QT_g = (3.33, 3.35), (0.70, 0.60), 981.0


def quadruple_tank_levels(h, v):
    """dh/dt in absolute levels (cm) and pump voltages (V)."""
    (k1, k2), (g1, g2) = QT_k, QT_gamma
    q = QT_a * np.sqrt(2 * QT_g * np.asarray(h))
    return np.array([(-q[0] + q[2] + g1 * k1 * v[0]) / QT_A[0],
                     (-q[1] + q[3] + g2 * k2 * v[1]) / QT_A[1],
                     (-q[2] + (1 - g2) * k2 * v[1]) / QT_A[2],
                     (-q[3] + (1 - g1) * k1 * v[0]) / QT_A[3]])


def quadruple_tank_numpy(x, a):
    return quadruple_tank_levels(np.array(quadruple_tank.H0) + x, np.array([3.0, 3.0]) + a)


def ball_beam_numpy(x, a):
    B, G = 0.7143, 9.81
    return np.array([x[1], B * (x[0] * x[3] ** 2 - G * np.sin(x[2])), x[3], a[0]])


NUMPY_RHS = {"quadruple_tank": quadruple_tank_numpy, "ball_beam": ball_beam_numpy}


def hand_jacobians(mod):
    """Continuous-time Jacobians at the origin, derived by hand from the published equations."""
    if mod is quadruple_tank:
        h0 = np.array(quadruple_tank.H0)
        T = QT_A / QT_a * np.sqrt(2 * h0 / QT_g)           # Johansson's time constants
        (k1, k2), (g1, g2) = QT_k, QT_gamma
        A = np.array([[-1 / T[0], 0, QT_A[2] / (QT_A[0] * T[2]), 0],
                      [0, -1 / T[1], 0, QT_A[3] / (QT_A[1] * T[3])],
                      [0, 0, -1 / T[2], 0],
                      [0, 0, 0, -1 / T[3]]])
        B = np.array([[g1 * k1 / QT_A[0], 0], [0, g2 * k2 / QT_A[1]],
                      [0, (1 - g2) * k2 / QT_A[2]], [(1 - g1) * k1 / QT_A[3], 0]])
        return A, B
    BG = 0.7143 * 9.81
    A = np.array([[0, 1, 0, 0], [0, 0, -BG, 0], [0, 0, 0, 1], [0, 0, 0, 0.0]])
    return A, np.array([[0.0], [0.0], [0.0], [1.0]])


# ---------------------------------------------------------------------------------- tests
@pytest.mark.parametrize("mod", MODELS, ids=lambda m: m.__name__)
def test_registered_and_declared(mod):
    name = mod.__name__.split(".")[-1]
    assert get_model(name) is mod
    p = mod.plant()
    assert p.name == name and mod.HORIZON == 40
    X, X0 = np.array(mod.X_BOUNDS), np.array(mod.X0_BOUNDS)
    np.testing.assert_array_equal(p.x_bounds, X)
    assert np.all(X0[:, 0] >= X[:, 0]) and np.all(X0[:, 1] <= X[:, 1])
    c = mod.default_cost()
    assert isinstance(c, QuadraticCost) and c.horizon == 40
    assert c.check_dims(p.n_states, p.n_actions) is None
    assert mod.default_family().n_params == p.n_states * p.n_actions


def test_quadruple_tank_equilibrium():
    h0, v0 = np.array(quadruple_tank.H0), np.array(quadruple_tank.V0)
    # the stated voltages hold the published equations at rest at H0, to rounding
    np.testing.assert_allclose(quadruple_tank_levels(h0, v0), 0.0, atol=1e-15)
    # and H0 is the paper's rounded operating point (12.4, 12.7, 1.8, 1.4) cm to within 0.2 cm
    np.testing.assert_allclose(h0, [12.4, 12.7, 1.8, 1.4], atol=0.2)
    p = quadruple_tank.plant()
    np.testing.assert_allclose(np.asarray(p.rhs(np.zeros(4), np.zeros(2))).ravel(), 0.0, atol=1e-15)
    np.testing.assert_allclose(p.step(np.zeros(4), np.zeros(2)), 0.0, atol=1e-14)
    # every level in the state box is positive: the sqrt guard is never active there
    assert np.all(h0 + np.array(quadruple_tank.X_BOUNDS)[:, 0] > 0.2)


def test_ball_beam_equilibrium():
    p = ball_beam.plant()
    np.testing.assert_array_equal(np.asarray(p.rhs(np.zeros(4), np.zeros(1))).ravel(), 0.0)
    np.testing.assert_array_equal(p.step(np.zeros(4), np.zeros(1)), 0.0)


def _taylor_tail(M, order: int = 4) -> float:
    """sum_{k > order} |M|^k / k!: a bound on |expm(M) - (the RK4 polynomial of M)|."""
    r = np.linalg.norm(M, 2)
    return float(np.exp(r) - sum(r ** k / factorial(k) for k in range(order + 1)))


@pytest.mark.parametrize("mod", MODELS, ids=lambda m: m.__name__)
def test_linearisation_matches_hand_jacobian(mod):
    p = mod.plant()
    lin = p.linearize()
    Ac, Bc = hand_jacobians(mod)
    np.testing.assert_allclose(lin.Ac, Ac, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(lin.Bc, Bc, rtol=1e-12, atol=1e-15)
    # discrete Jacobians: the zero-order hold expm([[Ac, Bc], [0, 0]] dt), to the RK4 truncation error
    n, m = Bc.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = Ac, Bc
    E = expm(M * p.dt)
    h = p.dt / p.substeps
    if np.allclose(np.linalg.matrix_power(M, n + m), 0):
        tol = 1e-12     # nilpotent (ball and beam: a chain of integrators): expm is a quartic, RK4 exact
    else:
        tol = p.substeps * _taylor_tail(M * h) * np.linalg.norm(E, 2) + 1e-13
    np.testing.assert_allclose(lin.A, E[:n, :n], rtol=0, atol=tol)
    np.testing.assert_allclose(lin.B, E[:n, n:], rtol=0, atol=tol)
    # sharper: the RK4 error estimated by Richardson extrapolation against twice the substeps
    fine = mod.plant(substeps=2 * p.substeps).linearize()
    for got, f2, ref in ((lin.A, fine.A, E[:n, :n]), (lin.B, fine.B, E[:n, n:])):
        assert np.all(np.abs(got - ref) <= 2 * 16 / 15 * np.abs(got - f2) + 1e-13)


@pytest.mark.parametrize("mod", MODELS, ids=lambda m: m.__name__)
def test_one_step_against_solve_ivp(mod):
    """RK4 steps against an adaptive solution of the numpy equations, to the RK4 error.

    The RK4 error of the plant's step is estimated by Richardson extrapolation
    (``|F_h - F_{h/2}| * 16/15``); the reference itself is solved to 1e-12.
    """
    p, fine = mod.plant(), mod.plant(substeps=2 * mod.SUBSTEPS)
    rng = np.random.default_rng(1)
    X = rng.uniform(*np.array(mod.X_BOUNDS).T, size=(6, p.n_states))
    A = rng.uniform(*np.array(mod.A_BOUNDS).T, size=(6, p.n_actions))
    Y, Yf = p.step(X, A), fine.step(X, A)
    f = NUMPY_RHS[mod.__name__.split(".")[-1]]
    for x, a, y, yf in zip(X, A, Y, Yf):
        ref = solve_ivp(lambda t, z: f(z, a), (0.0, p.dt), x, method="DOP853", rtol=1e-12, atol=1e-12).y[:, -1]
        est = 16 / 15 * np.abs(y - yf)
        assert np.all(np.abs(y - ref) <= 2 * est + 1e-10), (np.abs(y - ref), est)
    # the error estimate is small against the step itself: RK4 resolves the dynamics at this dt
    assert np.max(16 / 15 * np.abs(Y - Yf)) < 1e-4 * np.max(np.abs(Y - X))


@pytest.mark.parametrize("mod", MODELS, ids=lambda m: m.__name__)
def test_default_family_contains_the_dlqr_gain(mod):
    import control

    p, f, c = mod.plant(), mod.default_family(), mod.default_cost()
    lin = p.linearize()
    K, S, E = control.dlqr(lin.A, lin.B, c.Q, c.R)
    K0 = -np.asarray(K)
    np.testing.assert_allclose(f.bounds.mean(axis=1), K0.ravel(), rtol=1e-12, atol=1e-14)
    f.check_params(K0.ravel())                                   # inside the box
    width = f.bounds[:, 1] - f.bounds[:, 0]
    assert np.all(width >= 0.1 * np.abs(K0).max() - 1e-12)         # the floor: no degenerate interval
    assert np.max(np.abs(E)) < 1
    np.testing.assert_allclose(c.Qf, S, rtol=1e-10)                # terminal weight: the Riccati solution
    law = f.fixed(K0.ravel())
    x = np.array(mod.X0_BOUNDS)[:, 1]
    np.testing.assert_allclose(law(x), K0 @ x, rtol=1e-13)


@pytest.mark.parametrize("mod", MODELS, ids=lambda m: m.__name__)
def test_lqr_stabilises_from_the_corners(mod):
    import control

    p, f, c = mod.plant(), mod.default_family(), mod.default_cost()
    lin = p.linearize()
    K, S, _ = control.dlqr(lin.A, lin.B, c.Q, c.R)
    K0 = -np.asarray(K)
    corners = np.array(list(itertools.product(*mod.X0_BOUNDS)))
    sim = p.simulate(corners, f.fixed(K0.ravel()), mod.HORIZON)
    # the true cost is finite; the horizon covers the transient (|x_40| under 2% of |x_0|; measured:
    # at most 0.3% on the quadruple tank, 1.1% on the ball and beam), and the orbits stay in the box
    J = sim.total_cost(c.Q, c.R, c.Qf)
    assert np.all(np.isfinite(J))
    norms = np.linalg.norm(sim.states, axis=2)
    assert np.all(norms[:, -1] < 0.02 * norms[:, 0])
    assert np.all(norms[:, -10:].max(axis=1) < 0.1 * norms[:, 0])
    lo, hi = p.x_bounds[:, 0], p.x_bounds[:, 1]
    assert np.all((sim.states >= lo) & (sim.states <= hi))
    assert np.all(np.abs(sim.actions) < p.a_bounds[:, 1])           # no saturation from X0
    # true_costs (no clipping) agrees, since nothing saturates
    np.testing.assert_allclose(true_costs(p, f, c, [K0.ravel()], corners)[0], J, rtol=1e-12)
    # near the origin the 40-step cost with terminal weight S is x0' S x0 (LQ theory), up to O(|x0|)
    small = 1e-3 * corners
    Js = true_costs(p, f, c, [K0.ravel()], small)[0]
    np.testing.assert_allclose(Js, np.einsum("ni,ij,nj->n", small, S, small), rtol=1e-3)
