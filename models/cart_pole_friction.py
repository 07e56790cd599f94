"""The cart-pole about upright, with Coulomb friction on the cart and a dead zone on the actuator force.

The mechanics and parameters are those of A. G. Barto, R. S. Sutton and C. W. Anderson,
"Neuronlike adaptive elements that can solve difficult learning control problems", IEEE
Transactions on Systems, Man, and Cybernetics 13(5):834-846, 1983: cart mass ``mc = 1.0`` kg,
pole mass ``mp = 0.1`` kg, pole half-length ``l = 0.5`` m (a uniform rod, so ``I = mp l^2 / 3``
about its centre), ``g = 9.8`` m/s^2, pivot friction ``mu_p = 2e-6`` N m s, force limit ``+-10`` N
and time step ``0.02`` s.

The friction model is the corrected one of R. V. Florian, "Correct equations for the dynamics of
the cart-pole system", Center for Cognitive and Neural Studies (Coneural), Romania, technical
report, 2007. The cart's Coulomb friction is ``-mu_c N_c sgn(N_c x_dot)``, where the normal force
``N_c = (mc + mp) g - mp l (theta_ddot sin theta + theta_dot^2 cos theta)`` depends on the
pole's motion. With ``theta`` measured from upright (positive when the tip moves towards ``+x``),
the equations of motion are::

    (mc + mp) x_ddot + mp l (theta_ddot cos theta - theta_dot^2 sin theta) = F - mu_c N_c s
    mp l cos theta x_ddot + (4/3) mp l^2 theta_ddot - mp g l sin theta      = -mu_p theta_dot

The friction is written with the smooth sign ``s = tanh(x_dot / V_SMOOTH)``, ``V_SMOOTH = 1`` cm/s.
It assumes ``N_c > 0``, which holds everywhere in the state box (``N_c > 10.4`` N there). The two
equations are linear in ``(x_ddot, theta_ddot)`` and are solved by Cramer's rule. Their
determinant ``(4/3)(mc + mp) mp l^2 - mp^2 l^2 cos theta (cos theta - mu_c s sin theta)`` is
positive, so the solution is CasADi-safe.

Two values are this benchmark's choices:

* **The friction level.** Barto's ``mu_c = 0.0005`` gives a cart friction of about 5 mN, too
  small to matter against the control forces (the true cost moves by 0.01%). This module uses
  ``MU_C = 0.05``, a dry-friction coefficient at the low end of plain bearings, which gives
  about 0.54 N. Barto's value is kept as :data:`BARTO_MU_C`, and ``plant(mu_c=BARTO_MU_C)``
  builds the original.
* **The dead zone.** The force actually applied is ``F = DZ(a)``: the symmetric dead zone
  (:func:`models.friction_drive.dead_zone`) of band ``DEAD_BAND = 0.5`` N, 5% of the force
  range, applied to the commanded force ``a`` in N, with ``|a| <= 10`` N.

The state is ``x = (cart position in m, cart velocity in m/s, pole angle in rad, pole rate in
rad/s)``. The sampling is a zero-order hold over ``DT = 0.02`` s (Barto's step) with RK4 in 4
substeps. Away from a reversal of the cart's velocity one step agrees with a tight ODE solution to
about 1e-8. Across a reversal, where the friction's tanh band is crossed within a substep, the
agreement is about 3e-4. The friction-free linearisation has the eigenvalues ``0, 0`` and
``+-sqrt(g / (l (4/3 - mp / (mc + mp)))) = +-3.972`` 1/s. Its discrete LQR with
``Q = diag(1, 0.1, 10, 0.1)`` and ``R = 0.01`` is ``K0 ~ (8.57, 10.49, 69.50, 16.71)``, with
``a = K0 x``. Its slowest closed-loop time constant is about 0.75 s, and
``HORIZON = 100`` steps (2 s) together with the Riccati terminal weight cover it.

The default family is ``a = K x`` in ``K0 +- (30% |K0| + 5% max|K0|)``, about 86% of which
stabilises the friction-free linearisation. Near upright the dead zone and the friction leave a
small residual oscillation. The true cost of ``K0`` from 50 initial states in
:data:`X0_BOUNDS` is about 5.7, against 3.3 without friction and dead zone. Barto's track and
angle limits (2.4 m, 12 degrees) bound the state box: ``|x| <= 1`` m, ``|x_dot| <= 1.5`` m/s,
``|theta| <= 0.2`` rad and ``|theta_dot| <= 1.5`` rad/s.
"""
import casadi as ca
import numpy as np

from kncontrol import Plant, PolicyFamily, QuadraticCost

from ._lqr_box import discrete_lqr, lqr_box
from .friction_drive import dead_zone, sign_smooth

# Barto, Sutton & Anderson (1983)
M_CART = 1.0          # kg
M_POLE = 0.1          # kg
HALF_LENGTH = 0.5     # m, pivot to the pole's centre of mass
G = 9.8               # m/s^2
MU_P = 2e-6           # pivot friction, N m s
F_MAX = 10.0          # force limit, N
BARTO_MU_C = 5e-4     # Barto's cart friction coefficient (negligible; see the module docstring)
# this benchmark's choices
MU_C = 0.05           # cart dry-friction coefficient (Florian's mu_c)
DEAD_BAND = 0.5       # N
V_SMOOTH = 0.01       # m/s, slope of the smooth sign tanh(x_dot / V_SMOOTH)

DT = 0.02
SUBSTEPS = 4
X_BOUNDS = [(-1.0, 1.0), (-1.5, 1.5), (-0.2, 0.2), (-1.5, 1.5)]
A_BOUNDS = [(-F_MAX, F_MAX)]
X0_BOUNDS = [(-0.25, 0.25), (-0.25, 0.25), (-0.1, 0.1), (-0.25, 0.25)]
HORIZON = 100
Q_DIAG = (1.0, 0.1, 10.0, 0.1)
R_WEIGHT = 0.01


def accelerations(x, force, mu_c: float = MU_C, mu_p: float = MU_P):
    """``(x_ddot, theta_ddot)`` under the applied force ``force`` (N), from Florian's equations solved by Cramer's rule.

    Examples
    --------
    Frictionless and at rest, tilted by 0.1 rad, the pole falls with
    ``g sin(theta) / (l (4/3 - mp cos^2(theta) / (mc + mp)))``:

    >>> xdd, tdd = accelerations([0.0, 0.0, 0.1, 0.0], 0.0, mu_c=0.0)
    >>> hand = G * np.sin(0.1) / (HALF_LENGTH * (4 / 3 - M_POLE * np.cos(0.1) ** 2 / (M_CART + M_POLE)))
    >>> bool(np.isclose(float(tdd), hand)), float(xdd) < 0          # the cart recoils
    (True, True)
    """
    mt = M_CART + M_POLE
    ml = M_POLE * HALF_LENGTH
    c, sn, w = ca.cos(x[2]), ca.sin(x[2]), x[3]
    s = sign_smooth(x[1], V_SMOOTH)
    a11, a12 = mt, ml * (c - mu_c * s * sn)
    a21, a22 = ml * c, 4.0 / 3.0 * ml * HALF_LENGTH
    b1 = force + ml * w ** 2 * sn - mu_c * s * (mt * G - ml * w ** 2 * c)
    b2 = ml * G * sn - mu_p * w
    det = a11 * a22 - a12 * a21
    return (b1 * a22 - a12 * b2) / det, (a11 * b2 - a21 * b1) / det


def normal_force(x, theta_ddot):
    """Florian's normal force on the cart, ``N_c = (mc + mp) g - mp l (theta_ddot sin theta + theta_dot^2 cos theta)``, in N.

    Examples
    --------
    >>> round(float(normal_force([0.0, 0.0, 0.0, 0.0], 0.0)), 6)        # the whole weight, at rest
    10.78
    """
    return (M_CART + M_POLE) * G - M_POLE * HALF_LENGTH * (theta_ddot * ca.sin(x[2]) + x[3] ** 2 * ca.cos(x[2]))


def cart_friction(x, theta_ddot, mu_c: float = MU_C):
    """The friction force on the cart in N, ``-mu_c N_c tanh(x_dot / V_SMOOTH)``.

    Examples
    --------
    Rolling forward at 0.5 m/s with the pole upright and at rest:

    >>> round(float(cart_friction([0.0, 0.5, 0.0, 0.0], 0.0)), 4)   # -0.05 * 10.78
    -0.539
    >>> float(cart_friction([0.0, 0.0, 0.0, 0.0], 0.0)) == 0.0       # smooth through rest
    True
    """
    return -mu_c * normal_force(x, theta_ddot) * sign_smooth(x[1], V_SMOOTH)


def rhs(x, a, mu_c: float = MU_C, mu_p: float = MU_P, dead_band: float = DEAD_BAND):
    """The vector field ``(x_dot, x_ddot, theta_dot, theta_ddot)`` under the commanded force ``a``."""
    xdd, tdd = accelerations(x, dead_zone(a[0], dead_band), mu_c, mu_p)
    return ca.vertcat(x[1], xdd, x[3], tdd)


def plant(integrator: str = "rk4", substeps: int = SUBSTEPS, mu_c: float = MU_C, mu_p: float = MU_P,
          dead_band: float = DEAD_BAND, name: str = "cart_pole_friction") -> Plant:
    """The sampled cart-pole (``DT = 0.02`` s): 4 states and 1 action, at rest upright at the origin.

    Examples
    --------
    >>> p = plant()
    >>> p.n_states, p.n_actions, p.dt
    (4, 1, 0.02)

    Inside the dead band a command does nothing. Outside it the cart moves:

    >>> p.step([0.0] * 4, [0.4]).tolist()
    [0.0, 0.0, 0.0, 0.0]
    >>> bool(p.step([0.0] * 4, [5.0])[1] > 0)
    True

    The open loop is unstable: a small tilt grows.

    >>> bool(p.step([0.0, 0.0, 0.05, 0.0], [0.0])[2] > 0.05)
    True
    """
    x, a = ca.SX.sym("x", 4), ca.SX.sym("a", 1)
    return Plant.continuous(x, a, rhs(x, a, mu_c, mu_p, dead_band), DT, X_BOUNDS, A_BOUNDS, name=name,
                            integrator=integrator, substeps=substeps, tol=1e-12,
                            source="Barto, Sutton & Anderson (1983), IEEE SMC 13(5); friction as Florian (2007)")


def nominal_plant() -> Plant:
    """The friction-free cart-pole without the dead zone (``mu_c = mu_p = 0``, band 0): the model of :func:`lqr_gain`.

    Examples
    --------
    >>> ev = np.sort(np.linalg.eigvals(nominal_plant().linearize().Ac).real)
    >>> np.round(ev, 3).tolist()
    [-3.972, 0.0, 0.0, 3.972]
    """
    return plant(mu_c=0.0, mu_p=0.0, dead_band=0.0, name="cart_pole_nominal")


def lqr_gain(p: Plant | None = None):
    """The discrete LQR of the friction-free linearisation (default :func:`nominal_plant`), ``Q = diag(Q_DIAG)``, ``R = R_WEIGHT``.

    Returns ``(K0, S)``: the gain in the convention ``a = K0 x``, shape ``(1, 4)``, and the
    Riccati solution.

    Examples
    --------
    >>> K0, S = lqr_gain()
    >>> np.round(K0, 2).tolist()
    [[8.57, 10.49, 69.5, 16.71]]
    """
    return discrete_lqr(p or nominal_plant(), np.diag(Q_DIAG), R_WEIGHT * np.eye(1))


def policy_family(rel_width: float = 0.3, floor: float = 0.05) -> PolicyFamily:
    """Linear feedback ``a = K x`` in the box ``K0 +- (rel_width |K0| + floor max|K0|)``, taken elementwise.

    ``K0`` is :func:`lqr_gain`. The family has 4 parameters. At the default, about 86% of the box
    stabilises the friction-free linearisation. At +-50% only about 67% does.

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
    """``Q = diag(1, 0.1, 10, 0.1)``, ``R = 0.01``, terminal weight the Riccati solution, horizon 100.

    Examples
    --------
    >>> c = default_cost()
    >>> c.horizon, np.diag(c.Q).tolist(), float(c.R[0, 0]), bool(np.allclose(c.Qf, lqr_gain()[1]))
    (100, [1.0, 0.1, 10.0, 0.1], 0.01, True)
    """
    _, S = lqr_gain()
    return QuadraticCost.create(4, 1, Q=np.diag(Q_DIAG), R=R_WEIGHT, Qf=(S + S.T) / 2, horizon=HORIZON)


# ------------------------------------------------------------------ perturbed plants (robustness)
def nominal_params() -> np.ndarray:
    """``(MU_C, MU_P, DEAD_BAND)``: cart friction coefficient, pivot friction (N m s), dead band (N)."""
    return np.array([MU_C, MU_P, DEAD_BAND])


def plant_factory(theta) -> Plant:
    """The cart-pole for ``theta = (mu_c, mu_p, dead_band)`` (:func:`nominal_params`): :func:`plant` with them.

    Examples
    --------
    >>> x0 = [0.1, 0.2, 0.05, -0.1]
    >>> bool(np.allclose(plant().step(x0, [2.0]), plant_factory(nominal_params()).step(x0, [2.0])))
    True
    """
    from models._perturbed import check_theta

    mu_c, mu_p, band = check_theta(theta, 3, ("mu_c", "mu_p", "dead_band"), "cart_pole_friction")
    return plant(mu_c=float(mu_c), mu_p=float(mu_p), dead_band=float(band))
