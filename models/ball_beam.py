"""Ball and beam, with the beam's angular acceleration as input.

J. Hauser, S. Sastry and P. Kokotović, "Nonlinear control via approximate
input-output linearization: the ball and beam example", IEEE Transactions on
Automatic Control 37(3):392-398, 1992. With the beam torque
feedback-linearised to ``theta_ddot = u``, the state ``x = (r, r_dot, theta,
theta_dot)`` (ball position on the beam, its velocity, beam angle and angular
velocity) follows::

    dr/dt         = r_dot
    d r_dot/dt    = B (r theta_dot^2 - G sin theta)
    d theta/dt    = theta_dot
    d theta_dot/dt = u

with ``B = M / (J_b / R^2 + M) = 0.7143`` (a solid ball rolling without
slipping, 5/7) and ``G = 9.81`` m/s^2, the paper's values. The equilibrium is
the ball at rest at the centre of a level beam, the origin.

Zero-order hold over ``DT = 0.1`` s (RK4, 2 substeps). Boxes: ``|r| <= 1`` m,
``|r_dot| <= 1`` m/s, ``|theta| <= 0.5`` rad, ``|theta_dot| <= 2`` rad/s, and
the actuator limit ``|u| <= 10`` rad/s^2. The cost weights
``Q = diag(1, 0.1, 1, 0.1)``, ``R = 0.01`` give a discrete LQR whose slowest
closed-loop time constant is about 0.6 s, so the ``HORIZON = 40`` steps (4 s)
cover the transient from :data:`X0_BOUNDS`, without saturating the actuator
from its corners.
"""
import casadi as ca
import numpy as np

from kncontrol import Plant, PolicyFamily, QuadraticCost

from ._lqr_box import discrete_lqr, lqr_box

B = 0.7143
G = 9.81

DT = 0.1
SUBSTEPS = 2
X_BOUNDS = [(-1.0, 1.0), (-1.0, 1.0), (-0.5, 0.5), (-2.0, 2.0)]
A_BOUNDS = [(-10.0, 10.0)]
X0_BOUNDS = [(-0.5, 0.5), (-0.25, 0.25), (-0.1, 0.1), (-0.25, 0.25)]
HORIZON = 40
Q_DIAG = (1.0, 0.1, 1.0, 0.1)
R_WEIGHT = 0.01


def rhs(x, a):
    """The vector field of Hauser, Sastry & Kokotović (1992) as a CasADi expression."""
    return ca.vertcat(x[1], B * (x[0] * x[3] ** 2 - G * ca.sin(x[2])), x[3], a[0])


def plant(integrator: str = "rk4", substeps: int = SUBSTEPS) -> Plant:
    """The sampled ball and beam (``DT = 0.1`` s), 4 states and 1 action.

    Examples
    --------
    >>> p = plant()
    >>> p.n_states, p.n_actions, p.dt
    (4, 1, 0.1)
    >>> np.round(p.linearize().Ac[1], 4).tolist()         # d r_ddot / dx at 0: -B G on theta
    [0.0, 0.0, -7.0073, 0.0]
    """
    x, a = ca.SX.sym("x", 4), ca.SX.sym("a", 1)
    return Plant.continuous(x, a, rhs(x, a), DT, X_BOUNDS, A_BOUNDS, name="ball_beam",
                            integrator=integrator, substeps=substeps, tol=1e-12,
                            source="Hauser, Sastry & Kokotovic (1992), IEEE TAC 37(3)")


def lqr_gain(p: Plant | None = None):
    """Discrete LQR of the sampled linearisation for ``Q = diag(Q_DIAG)``, ``R = R_WEIGHT``.

    Returns ``(K0, S)``: the gain in the convention ``a = K0 x`` (python-control's
    ``dlqr`` gain negated), shape ``(1, 4)``, and the Riccati solution.

    Examples
    --------
    >>> K0, S = lqr_gain()
    >>> np.round(K0, 2).tolist()
    [[6.36, 7.14, -25.86, -7.17]]
    """
    return discrete_lqr(p or plant(), np.diag(Q_DIAG), R_WEIGHT * np.eye(1))


def policy_family(rel_width: float = 0.3, floor: float = 0.05) -> PolicyFamily:
    """Linear feedback ``a = K x`` in the box ``K0 +- (rel_width |K0| + floor max|K0|)`` (elementwise).

    ``K0`` is :func:`lqr_gain`. 4 parameters. The default half-width is 30%
    of ``|K0|``: the four gains act along a chain of integrators, and at
    +-50% about a quarter of the box (62% of its vertices) no longer
    stabilises the linearisation; at +-30% 97% of it does.

    Examples
    --------
    >>> fam = policy_family()
    >>> K0, _ = lqr_gain()
    >>> fam.n_params, bool(np.allclose(fam.bounds.mean(axis=1), K0.ravel()))
    (4, True)
    """
    return lqr_box(lqr_gain()[0], rel_width, floor)


def default_family() -> PolicyFamily:
    return policy_family()


def default_cost() -> QuadraticCost:
    """``Q = diag(1, 0.1, 1, 0.1)``, ``R = 0.01``, terminal weight the Riccati solution, horizon 40.

    Examples
    --------
    >>> c = default_cost()
    >>> c.horizon, np.diag(c.Q).tolist(), float(c.R[0, 0]), bool(np.allclose(c.Qf, lqr_gain()[1]))
    (40, [1.0, 0.1, 1.0, 0.1], 0.01, True)
    """
    _, S = lqr_gain()
    return QuadraticCost.create(4, 1, Q=np.diag(Q_DIAG), R=R_WEIGHT, Qf=(S + S.T) / 2, horizon=HORIZON)


# ------------------------------------------------------------------ perturbed plants (robustness)
def nominal_params() -> np.ndarray:
    """``(B, G) = (0.7143, 9.81)``: the ball's inertia ratio ``m / (m + J / r^2)`` and gravity."""
    return np.array([B, G])


def plant_factory(theta) -> Plant:
    """The ball and beam for ``theta = (B, G)`` (:func:`nominal_params`); the origin stays at rest.

    Examples
    --------
    >>> p, q = plant(), plant_factory(nominal_params())
    >>> x0 = [0.1, -0.2, 0.05, 0.1]
    >>> bool(np.allclose(p.step(x0, [0.3]), q.step(x0, [0.3]), rtol=1e-14, atol=1e-15))
    True
    """
    from models._perturbed import check_theta, continuous

    b, g = check_theta(theta, 2, ("inertia ratio B", "gravity G"), "ball_beam")
    x, a = ca.SX.sym("x", 4), ca.SX.sym("a", 1)
    rhs_theta = ca.vertcat(x[1], b * (x[0] * x[3] ** 2 - g * ca.sin(x[2])), x[3], a[0])
    return continuous(x, a, rhs_theta, DT, X_BOUNDS, A_BOUNDS, "ball_beam", substeps=SUBSTEPS)
