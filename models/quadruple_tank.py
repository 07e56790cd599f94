"""Quadruple-tank process, minimum-phase setting P- (two pumps, four levels).

K. H. Johansson, "The quadruple-tank process: a multivariable laboratory
process with an adjustable zero", IEEE Transactions on Control Systems
Technology 8(3):456-465, 2000, eq. (1) and Table I (setting P-). Pump 1 feeds
tank 1 (fraction ``gamma1``) and tank 4 (``1 - gamma1``); pump 2 feeds tank 2
(``gamma2``) and tank 3 (``1 - gamma2``); tanks 3 and 4 drain into tanks 1
and 2::

    dh1/dt = -a1/A1 sqrt(2 g h1) + a3/A1 sqrt(2 g h3) + gamma1 k1/A1 v1
    dh2/dt = -a2/A2 sqrt(2 g h2) + a4/A2 sqrt(2 g h4) + gamma2 k2/A2 v2
    dh3/dt = -a3/A3 sqrt(2 g h3) + (1 - gamma2) k2/A3 v2
    dh4/dt = -a4/A4 sqrt(2 g h4) + (1 - gamma1) k1/A4 v1

with ``A1 = A3 = 28``, ``A2 = A4 = 32`` cm^2, ``a1 = a3 = 0.071``,
``a2 = a4 = 0.057`` cm^2, ``g = 981`` cm/s^2, and in P- ``k1 = 3.33``,
``k2 = 3.35`` cm^3/(V s), ``gamma1 = 0.70``, ``gamma2 = 0.60`` at the pump
voltages ``v0 = (3.00, 3.00)`` V (``kc = 0.50`` V/cm is the level sensor gain;
it does not enter the state equations). The paper's table rounds the
operating levels to ``(12.4, 12.7, 1.8, 1.4)`` cm; the levels at which the
equations above are exactly at rest under ``v0`` are :data:`H0` =
``(12.263, 12.783, 1.634, 1.409)`` cm, within 0.17 cm of the printed ones
(the tank time constants there, ``A_i/a_i sqrt(2 h_i/g)``, are ``(62, 91, 23, 30)`` s).

State ``x = h - H0`` (cm), action ``a = v - v0`` (V). Zero-order hold over
``DT = 10`` s (RK4, 2 substeps); the slowest closed-loop mode of the default
LQR has a time constant of about 62 s, so the ``HORIZON = 40`` steps (400 s)
cover the transient. The state box keeps every level positive (the square
roots are guarded by ``fmax(h, 1e-3)`` so that CasADi stays finite anyway).
The cost weights ``Q = R = 0.1 I`` (per cm^2 and V^2) make the 40-step cost
from :data:`X0_BOUNDS` of order one.
"""
import casadi as ca
import numpy as np

from kncontrol import Plant, PolicyFamily, QuadraticCost

from ._lqr_box import discrete_lqr, lqr_box

# Johansson (2000), Table I and the P- column of Table II
AREA = (28.0, 32.0, 28.0, 32.0)            # A1..A4, cm^2
OUTLET = (0.071, 0.057, 0.071, 0.057)      # a1..a4, cm^2
G = 981.0                                   # cm/s^2
KC = 0.50                                   # V/cm (sensor gain; outputs y = kc h)
K_PUMP = (3.33, 3.35)                       # k1, k2, cm^3/(V s)
GAMMA = (0.70, 0.60)                        # gamma1, gamma2
V0 = (3.00, 3.00)                           # pump voltages at the operating point, V
H0_PAPER = (12.4, 12.7, 1.8, 1.4)           # operating levels as printed (rounded), cm
H_MIN = 1e-3                                # sqrt guard, cm


def equilibrium_levels(v=V0) -> np.ndarray:
    """The levels (cm) at which the model is at rest under the pump voltages ``v``.

    From ``a3 sqrt(2 g h3) = (1 - gamma2) k2 v2``, ``a4 sqrt(2 g h4) = (1 - gamma1) k1 v1``,
    ``a1 sqrt(2 g h1) = gamma1 k1 v1 + (1 - gamma2) k2 v2`` and likewise for ``h2``.

    Examples
    --------
    >>> np.round(equilibrium_levels(), 3).tolist()
    [12.263, 12.783, 1.634, 1.409]
    """
    v1, v2 = (float(u) for u in v)
    (k1, k2), (g1, g2) = K_PUMP, GAMMA
    flows = np.array([g1 * k1 * v1 + (1 - g2) * k2 * v2, g2 * k2 * v2 + (1 - g1) * k1 * v1,
                      (1 - g2) * k2 * v2, (1 - g1) * k1 * v1])
    return (flows / np.array(OUTLET)) ** 2 / (2 * G)


H0 = tuple(float(h) for h in equilibrium_levels())  # cm

DT = 10.0
SUBSTEPS = 2
X_BOUNDS = [(-4.0, 4.0), (-4.0, 4.0), (-1.2, 1.2), (-1.2, 1.2)]     # h - H0, cm (h3, h4 stay >= 0.2 cm)
A_BOUNDS = [(-3.0, 3.0), (-3.0, 3.0)]                               # v - v0, V (pumps in [0, 6] V)
X0_BOUNDS = [(-2.0, 2.0), (-2.0, 2.0), (-0.5, 0.5), (-0.5, 0.5)]
HORIZON = 40
Q_WEIGHT = 0.1
R_WEIGHT = 0.1


def level_rhs(h, v):
    """Johansson's eq. (1) in absolute levels ``h`` (cm) and voltages ``v`` (V), as CasADi."""
    A, a = AREA, OUTLET
    (k1, k2), (g1, g2) = K_PUMP, GAMMA
    q = [ca.sqrt(2 * G * ca.fmax(h[i], H_MIN)) for i in range(4)]
    return ca.vertcat(-a[0] / A[0] * q[0] + a[2] / A[0] * q[2] + g1 * k1 / A[0] * v[0],
                      -a[1] / A[1] * q[1] + a[3] / A[1] * q[3] + g2 * k2 / A[1] * v[1],
                      -a[2] / A[2] * q[2] + (1 - g2) * k2 / A[2] * v[1],
                      -a[3] / A[3] * q[3] + (1 - g1) * k1 / A[3] * v[0])


def rhs(x, a):
    """The vector field in deviation variables ``x = h - H0``, ``a = v - v0``."""
    return level_rhs(ca.DM(H0) + x, ca.DM(V0) + a)


def plant(integrator: str = "rk4", substeps: int = SUBSTEPS) -> Plant:
    """The sampled quadruple tank (``DT = 10`` s), 4 states and 2 actions, at rest at the origin.

    Examples
    --------
    >>> p = plant()
    >>> p.n_states, p.n_actions, p.dt
    (4, 2, 10.0)
    >>> float(np.abs(p.step(np.zeros(4), np.zeros(2))).max()) < 1e-14
    True
    """
    x, a = ca.SX.sym("x", 4), ca.SX.sym("a", 2)
    return Plant.continuous(x, a, rhs(x, a), DT, X_BOUNDS, A_BOUNDS, name="quadruple_tank",
                            integrator=integrator, substeps=substeps, tol=1e-12,
                            source="Johansson (2000), IEEE TCST 8(3), eq. (1), setting P-")


def lqr_gain(p: Plant | None = None):
    """Discrete LQR of the sampled linearisation for ``Q = Q_WEIGHT I``, ``R = R_WEIGHT I``.

    Returns ``(K0, S)``: the gain in the convention ``a = K0 x`` (python-control's
    ``dlqr`` gain negated), shape ``(2, 4)``, and the Riccati solution.

    Examples
    --------
    >>> K0, S = lqr_gain()
    >>> np.round(K0, 2).tolist()
    [[-0.5, 0.01, -0.23, -0.12], [-0.02, -0.54, -0.17, -0.22]]
    """
    return discrete_lqr(p or plant(), Q_WEIGHT * np.eye(4), R_WEIGHT * np.eye(2))


def policy_family(rel_width: float = 0.5, floor: float = 0.05) -> PolicyFamily:
    """Linear feedback ``a = K x`` in the box ``K0 +- (rel_width |K0| + floor max|K0|)`` (elementwise).

    ``K0`` is :func:`lqr_gain`; the floor keeps near-zero entries from giving
    degenerate intervals. 8 parameters, the gain row by row.

    Examples
    --------
    >>> fam = policy_family()
    >>> K0, _ = lqr_gain()
    >>> fam.n_params, bool(np.allclose(fam.bounds.mean(axis=1), K0.ravel()))
    (8, True)
    """
    return lqr_box(lqr_gain()[0], rel_width, floor)


def default_family() -> PolicyFamily:
    return policy_family()


def default_cost() -> QuadraticCost:
    """``Q = R = 0.1 I``, terminal weight the discrete Riccati solution ``S``, horizon 40.

    Examples
    --------
    >>> c = default_cost()
    >>> c.horizon, float(c.Q[0, 0]), c.R.shape, bool(np.allclose(c.Qf, lqr_gain()[1]))
    (40, 0.1, (2, 2), True)
    """
    _, S = lqr_gain()
    return QuadraticCost.create(4, 2, Q=Q_WEIGHT, R=R_WEIGHT, Qf=(S + S.T) / 2, horizon=HORIZON)


# ------------------------------------------------------------------ perturbed plants (robustness)
def nominal_params() -> np.ndarray:
    """``(k1, k2, gamma1, gamma2, a1, a2, a3, a4)``: pump gains (cm^3/(V s)), valve splits and outlet areas (cm^2)."""
    return np.array([*K_PUMP, *GAMMA, *OUTLET])


def plant_factory(theta) -> Plant:
    """The quadruple tank for ``theta`` (:func:`nominal_params`), in the nominal deviation variables
    ``x = h - H0``, ``a = v - v0``: with other values the levels ``H0`` are not at rest.

    Examples
    --------
    >>> p, q = plant(), plant_factory(nominal_params())
    >>> x0 = [1.0, -0.5, 0.2, -0.1]
    >>> bool(np.allclose(p.step(x0, [0.3, -0.2]), q.step(x0, [0.3, -0.2]), rtol=1e-13, atol=1e-13))
    True
    """
    from models._perturbed import check_theta, continuous

    k1, k2, g1, g2, *out = check_theta(theta, 8, ("k1", "k2", "gamma1", "gamma2", "a1", "a2", "a3", "a4"),
                                       "quadruple_tank")
    x, u = ca.SX.sym("x", 4), ca.SX.sym("a", 2)
    h, v, A = ca.DM(H0) + x, ca.DM(V0) + u, AREA
    q = [ca.sqrt(2 * G * ca.fmax(h[i], H_MIN)) for i in range(4)]
    rhs_theta = ca.vertcat(-out[0] / A[0] * q[0] + out[2] / A[0] * q[2] + g1 * k1 / A[0] * v[0],
                           -out[1] / A[1] * q[1] + out[3] / A[1] * q[3] + g2 * k2 / A[1] * v[1],
                           -out[2] / A[2] * q[2] + (1 - g2) * k2 / A[2] * v[1],
                           -out[3] / A[3] * q[3] + (1 - g1) * k1 / A[3] * v[0])
    return continuous(x, u, rhs_theta, DT, X_BOUNDS, A_BOUNDS, "quadruple_tank", substeps=SUBSTEPS)
