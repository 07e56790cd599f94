"""A positioning drive with Coulomb and viscous friction and a dead zone on the force command.

The mechanics and the friction come from C. Canudas de Wit, H. Olsson, K. J. Åström and
P. Lischinsky, "A new model for control of systems with friction", IEEE Transactions on
Automatic Control 40(3):419-425, 1995 (the LuGre paper). Its simulation example is a unit mass,
``m = 1`` kg, driven by a force ``u``. The steady-state (sliding) friction there is
``F(v) = (Fc + (Fs - Fc) exp(-(v/vs)^2)) sgn(v) + sigma2 v``, with Coulomb level ``Fc = 1`` N,
static level ``Fs = 1.5`` N, Stribeck velocity ``vs = 1`` mm/s and viscous coefficient
``sigma2 = 0.4`` N s/m. The bristle stiffness ``sigma0 = 1e5`` N/m is not used here.

This model keeps the Coulomb and viscous parts and drops two things. The bristle state (the
presliding micro-displacements of the LuGre model) sits on a micrometre scale, far below the
centimetre scale of the task. The Stribeck dip at ``vs = 1`` mm/s would need a smoothed sign
much steeper than 1 mm/s to resolve, a stiffness of about 1e4 1/s and some 100 RK4 substeps per
10 ms step. The sign is replaced by the smooth ``tanh(v / V_SMOOTH)`` with
``V_SMOOTH = 2`` mm/s, which reaches 0.96 at 4 mm/s. Under a net force ``F`` below the Coulomb
level the drive then creeps at ``V_SMOOTH artanh(F / Fc)``, for example 1.1 mm/s at
``F = Fc / 2``, instead of sticking exactly. Near ``v = 0`` the friction acts as a viscous
stiffness of ``Fc / (m V_SMOOTH) = 500`` 1/s.

The force command passes through a symmetric dead zone with unit slopes, the structure of
G. Tao and P. V. Kokotović, "Adaptive control of plants with unknown dead-zones", IEEE
Transactions on Automatic Control 39(1):59-68, 1994::

    DZ(u) = u - d  (u > d),   0  (|u| <= d),   u + d  (u < -d)

Its band ``d = DEAD_BAND = 0.5`` N is this benchmark's choice, not a published value: half the
Coulomb level, so that the dead band and the friction are of comparable size. It is written
``fmax(u - d, 0) + fmin(u + d, 0)``, which is exactly 0 inside the band. The state is
``x = (position in m, velocity in m/s)``, the action ``a`` is the force command in N, and the
goal is to regulate to the origin::

    dx1/dt = x2
    dx2/dt = (DZ(a) - Fc tanh(x2 / V_SMOOTH) - sigma2 x2) / m

The sampling is a zero-order hold over ``DT = 10`` ms with RK4 in 8 substeps (``h lambda`` at
most 0.63 in the friction's stiff region). Away from a velocity reversal one step agrees with a
tight ODE solution to about 1e-9. Across a reversal, where the tanh band is crossed within a
substep, the agreement is about 2e-4 m/s (a tenth of ``V_SMOOTH``); the sampled map is the
benchmark's plant. The action box is ``|a| <= 10`` N. The state box is
``|x1| <= 0.1`` m and ``|x2| <= 0.5`` m/s.

The weights follow Bryson's rule: ``Q = diag(400, 4)`` (5 cm and 0.5 m/s) and ``R = 0.04``
(5 N). The terminal weight is the Riccati solution of the friction-free model (a double
integrator, exactly sampled). Its LQR gain ``K0 = (-91.7 N/m, -16.36 N s/m)`` places the
closed-loop poles at a natural frequency of 10 rad/s with damping 0.87, so
``HORIZON = 100`` steps (1 s) cover the transient from :data:`X0_BOUNDS`.

Without compensation the drive stops wherever ``|k1 x1| <= d + Fc = 1.5`` N, within about
1.6 cm of the origin at ``K0``. The default family therefore adds a friction-compensation term,
``a = k1 x1 + k2 x2 + k3 tanh(x2 / V_SMOOTH)``. Here ``k1`` and ``k2`` range over
``K0 +- 50% |K0|`` and ``k3`` over ``[0, 2 Fc]`` N. At ``K0`` the true cost from 50 initial
states in :data:`X0_BOUNDS` is lowest near ``k3 = 1.5`` N (about 11.0, against 19.4 at
``k3 = 0``), inside the box.
"""
import casadi as ca
import numpy as np

from kncontrol import Plant, PolicyFamily, QuadraticCost

from ._lqr_box import discrete_lqr

# Canudas de Wit, Olsson, Åström & Lischinsky (1995), simulation parameters
MASS = 1.0            # kg
F_COULOMB = 1.0       # N
F_STATIC = 1.5        # N (not modelled; see the module docstring)
V_STRIBECK = 1e-3     # m/s (not modelled)
VISCOUS = 0.4         # sigma2, N s/m
# this benchmark's choices
DEAD_BAND = 0.5       # N, the dead zone's half-width (Tao & Kokotovic 1994 structure)
V_SMOOTH = 2e-3       # m/s, the slope parameter of the smooth sign tanh(v / V_SMOOTH)

DT = 0.01
SUBSTEPS = 8
X_BOUNDS = [(-0.1, 0.1), (-0.5, 0.5)]
A_BOUNDS = [(-10.0, 10.0)]
X0_BOUNDS = [(-0.05, 0.05), (-0.2, 0.2)]
HORIZON = 100
Q_DIAG = (400.0, 4.0)
R_WEIGHT = 0.04


def sign_smooth(v, v_smooth: float = V_SMOOTH):
    """``tanh(v / v_smooth)``: a smooth sign, CasADi-safe and finite at 0. It also works on floats.

    Examples
    --------
    >>> float(sign_smooth(0.0)), round(float(sign_smooth(4e-3)), 3), round(float(sign_smooth(-0.05)), 6)
    (0.0, 0.964, -1.0)
    """
    return ca.tanh(v / v_smooth)


def dead_zone(u, band: float = DEAD_BAND):
    """A symmetric dead zone with unit slopes, ``fmax(u - band, 0) + fmin(u + band, 0)``.

    It is exactly 0 for ``|u| <= band`` and shifted linear outside the band.

    Examples
    --------
    >>> [float(dead_zone(u)) for u in (-2.0, -0.5, -0.2, 0.0, 0.3, 0.5, 1.25)]
    [-1.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.75]
    >>> float(dead_zone(0.3, band=0.0))                     # band 0: the identity
    0.3
    """
    return ca.fmax(u - band, 0) + ca.fmin(u + band, 0)


def friction_force(v, coulomb: float = F_COULOMB, viscous: float = VISCOUS):
    """The friction opposing the velocity ``v`` (m/s), in N: ``coulomb tanh(v / V_SMOOTH) + viscous v``.

    Examples
    --------
    Moving forward at 0.1 m/s: about the full Coulomb level plus ``0.4 * 0.1``. The force is odd
    in ``v``:

    >>> round(float(friction_force(0.1)), 6), round(float(friction_force(-0.1)), 6)
    (1.04, -1.04)
    >>> float(friction_force(0.0)), round(float(friction_force(1e-3)), 4)   # smooth through 0
    (0.0, 0.4625)
    """
    return coulomb * sign_smooth(v) + viscous * v


def rhs(x, a, coulomb: float = F_COULOMB, viscous: float = VISCOUS, dead_band: float = DEAD_BAND):
    """``(x2, (DZ(a) - F(x2)) / m)`` as a CasADi expression."""
    return ca.vertcat(x[1], (dead_zone(a[0], dead_band) - friction_force(x[1], coulomb, viscous)) / MASS)


def plant(integrator: str = "rk4", substeps: int = SUBSTEPS, coulomb: float = F_COULOMB,
          viscous: float = VISCOUS, dead_band: float = DEAD_BAND, name: str = "friction_drive") -> Plant:
    """The sampled drive (``DT = 10`` ms): 2 states and 1 action. ``coulomb = viscous = dead_band = 0`` gives the double integrator.

    Examples
    --------
    >>> p = plant()
    >>> p.n_states, p.n_actions, p.dt
    (2, 1, 0.01)

    Inside the dead band nothing moves the drive at rest. A command above ``d + Fc``
    accelerates it:

    >>> p.step([0.0, 0.0], [0.45]).tolist()
    [0.0, 0.0]
    >>> x = p.step([0.0, 0.0], [3.0])
    >>> bool(0 < x[1] < (3.0 - DEAD_BAND) * DT)                   # friction takes its share
    True

    Coasting at 0.2 m/s, the drive is slowed by at least the Coulomb level:

    >>> bool(p.step([0.0, 0.2], [0.0])[1] < 0.2 - F_COULOMB * DT)
    True
    """
    x, a = ca.SX.sym("x", 2), ca.SX.sym("a", 1)
    return Plant.continuous(x, a, rhs(x, a, coulomb, viscous, dead_band), DT, X_BOUNDS, A_BOUNDS,
                            name=name, integrator=integrator, substeps=substeps, tol=1e-12,
                            source="Canudas de Wit, Olsson, Astrom & Lischinsky (1995), IEEE TAC 40(3); "
                                   "dead zone as Tao & Kokotovic (1994), IEEE TAC 39(1)")


def nominal_plant() -> Plant:
    """The friction-free model without the dead zone: ``m d^2x/dt^2 = a``, sampled exactly (RK4 on a double integrator)."""
    return plant(substeps=1, coulomb=0.0, viscous=0.0, dead_band=0.0, name="friction_drive_nominal")


def lqr_gain(p: Plant | None = None):
    """The discrete LQR of the friction-free model (default :func:`nominal_plant`) for ``Q = diag(Q_DIAG)`` and ``R = R_WEIGHT``.

    The drive itself has no useful linearisation: the dead zone's slope at 0 is 0. Returns
    ``(K0, S)``. ``K0`` is the gain in the convention ``a = K0 x``, shape ``(1, 2)``. ``S`` is the
    Riccati solution.

    Examples
    --------
    >>> K0, S = lqr_gain()
    >>> np.round(K0, 2).tolist()
    [[-91.71, -16.36]]
    >>> plant().linearize().B.ravel().tolist()                       # the dead zone: no input at 0
    [0.0, 0.0]
    """
    return discrete_lqr(p or nominal_plant(), np.diag(Q_DIAG), R_WEIGHT * np.eye(1))


def policy_family(rel_width: float = 0.5, k3_max: float = 2 * F_COULOMB) -> PolicyFamily:
    """``a = k1 x1 + k2 x2 + k3 tanh(x2 / V_SMOOTH)``, with ``(k1, k2)`` in ``K0 +- rel_width |K0|`` and ``k3`` in ``[0, k3_max]``.

    The third term compensates Coulomb friction with the plant's own smooth sign. The law is
    linear in its 3 parameters (:meth:`~kncontrol.PolicyFamily.dictionary`).

    Examples
    --------
    >>> fam = policy_family()
    >>> np.round(fam.bounds, 2).tolist()
    [[-137.56, -45.85], [-24.53, -8.18], [0.0, 2.0]]
    >>> float(fam([[0.01, 0.1]], [-90.0, -16.0, 1.0])[0, 0])     # -0.9 - 1.6 + tanh(50)
    -1.5
    >>> fam.linear_in_params
    True
    """
    K0 = lqr_gain()[0].ravel()
    x = ca.SX.sym("x", 2)
    w = rel_width * np.abs(K0)
    bounds = [(K0[0] - w[0], K0[0] + w[0]), (K0[1] - w[1], K0[1] + w[1]), (0.0, float(k3_max))]
    return PolicyFamily.dictionary(x, [x[0], x[1], sign_smooth(x[1])], bounds, name="lqr-box+coulomb")


def default_family() -> PolicyFamily:
    return policy_family()


def default_cost() -> QuadraticCost:
    """``Q = diag(400, 4)``, ``R = 0.04``, terminal weight the friction-free Riccati solution, horizon 100.

    Examples
    --------
    >>> c = default_cost()
    >>> c.horizon, np.diag(c.Q).tolist(), float(c.R[0, 0]), bool(np.allclose(c.Qf, lqr_gain()[1]))
    (100, [400.0, 4.0], 0.04, True)
    """
    _, S = lqr_gain()
    return QuadraticCost.create(2, 1, Q=np.diag(Q_DIAG), R=R_WEIGHT, Qf=(S + S.T) / 2, horizon=HORIZON)


# ------------------------------------------------------------------ perturbed plants (robustness)
def nominal_params() -> np.ndarray:
    """``(F_COULOMB, VISCOUS, DEAD_BAND)``: Coulomb friction (N), viscous friction (N s/m), dead band (N)."""
    return np.array([F_COULOMB, VISCOUS, DEAD_BAND])


def plant_factory(theta) -> Plant:
    """The drive for ``theta = (coulomb, viscous, dead_band)`` (:func:`nominal_params`): :func:`plant` with them.

    Examples
    --------
    >>> bool(np.allclose(plant().step([0.01, 0.1], [2.0]), plant_factory(nominal_params()).step([0.01, 0.1], [2.0])))
    True
    """
    from models._perturbed import check_theta

    coulomb, viscous, band = check_theta(theta, 3, ("coulomb", "viscous", "dead_band"), "friction_drive")
    return plant(coulomb=float(coulomb), viscous=float(viscous), dead_band=float(band))
