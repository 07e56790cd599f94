"""Magnetic levitation: a steel ball held under an electromagnet at a 6 mm air gap (open-loop unstable).

The plant is Quanser's MAGLEV. Every parameter comes from Quanser's own scripts for it:
``config_maglev.m`` (Quanser Consulting Inc., 2003), which gives the plant and amplifier data,
and ``setup_lab_maglev_piv.m`` / ``d_maglev_pi_piv.m`` (Quanser, 2012), which give the
operating point and the linear model. These scripts come with the Quanser "Magnetic Levitation
Experiment" laboratory guide. In the guide's model, ``xb`` is the air gap from the magnet face
to the ball (positive downwards) and ``Ic`` is the coil current::

    Mb d^2 xb/dt^2 = Mb g - Km Ic^2 / (2 xb^2)
    Lc dIc/dt      = -(Rc + Rs) Ic + Vc

The parameters are: coil inductance ``Lc = 0.4125`` H, coil resistance ``Rc = 10`` ohm,
current-sense resistor ``Rs = 1`` ohm in series, force constant ``Km = 6.5308e-5`` N m^2/A^2,
ball mass ``Mb = 0.068`` kg (radius 12.7 mm), ``g = 9.81`` m/s^2, ball travel ``Tb = 14`` mm
(from the magnet face down to the post), amplifier limit ``VMAX_AMP = 24`` V (VoltPAQ) and
operating gap ``xb0 = 6`` mm. The 2012 script re-identifies ``Lc = 0.374`` H; this model keeps the
configured 0.4125 H. At rest, ``Km Ic0^2 / (2 xb0^2) = Mb g``, which gives
``Ic0 = xb0 sqrt(2 Mb g / Km) = 0.8576`` A (Quanser's ``ic0``) and ``Vc0 = (Rc + Rs) Ic0 = 9.433`` V.

In deviation variables the state is ``x = (xb - xb0, dxb/dt, Ic - Ic0)``: metres (millimetre
scale), m/s and A. The action is ``a = Vc - Vc0`` in V. Linearised, the ball has the poles
``+-sqrt(2 g / xb0) = +-57.18`` rad/s; Quanser's script notes ``wb = 57.2 rad/s``, and the plus
sign is the unstable one. The coil has the pole ``-(Rc + Rs) / Lc = -26.67`` rad/s. The sampling
is a zero-order hold over ``DT = 2`` ms with RK4 in 4 substeps. Over the state box one step agrees
with a tight ODE solution to about 1e-8 m and 1e-6 m/s (``tests/test_hard_plants.py``).

The boxes keep the model physical:

* the gap stays in ``[2, 10]`` mm, inside the 14 mm travel, with ``|dxb/dt| <= 0.2`` m/s;
* the coil current stays in ``[0.06, 1.66]`` A, below ``IC_MAX = 3`` A;
* the bipolar 24 V amplifier gives ``Vc`` in ``[-24, 24]`` V, which is
  ``a in [-33.43, 14.57]`` V. This box is asymmetric: the magnet pulls with at most ``+14.6`` V
  above the operating voltage.

The steady current that 24 V can drive, 2.18 A, is below ``IC_MAX``, so no current limit is
modelled. Outside the state box the gap in the force law is guarded by
``fmax(xb, GAP_MIN = 1 mm)``, so that diverging rollouts stay finite. The ball radius does not
enter the equations.

The weights follow Bryson's rule in SI units: ``Q = diag(1e6, 1e2, 1)`` (1 mm of gap weighs as
much as 0.1 m/s or 1 A) and ``R = 0.01`` (10 V). The terminal weight is the discrete Riccati
solution. The discrete LQR gain ``K0 ~ (19684 V/m, 322.5 V s/m, -66.8 V/A)`` places the
closed-loop time constants at 12 to 17 ms, so ``HORIZON = 50`` steps (0.1 s) cover about six
of them.

The default family is ``a = K x`` with ``K in K0 +- 50% |K0|``. Both shares below were checked
numerically (``tests/test_hard_plants.py``):

* 74.1% of the 2000 snapshots of ``sample_snapshots(plant(), default_family(), 2000, seed=0)``
  have their action clipped to the amplifier box. ``Snapshots.a`` holds the applied (clipped)
  actions, and ``meta["clipped"]`` counts the rows that were changed.
* About 12% of the gain box (uniform samples) gives an unstable linearised closed loop, and so
  do 3 of its 8 vertices.

From :data:`X0_BOUNDS` the LQR law saturates the amplifier at the start of about a quarter of
the orbits (12 of 50 seeded states), and every orbit recovers.
"""
import casadi as ca
import numpy as np

from kncontrol import Plant, PolicyFamily, QuadraticCost

from ._lqr_box import discrete_lqr, lqr_box

# Quanser config_maglev.m (2003) and setup_lab_maglev_piv.m (2012)
LC = 0.4125          # coil inductance, H
RC = 10.0            # coil resistance, ohm
RS = 1.0             # current-sense resistance, ohm
KM = 6.5308e-5       # electromagnet force constant, N m^2 / A^2
MB = 0.068           # ball mass, kg
G = 9.81             # m/s^2
XB0 = 6e-3           # operating air gap, m
TRAVEL = 0.014       # ball travel (magnet face to post), m
VMAX_AMP = 24.0      # amplifier output limit, V
IC_MAX = 3.0         # maximum coil current, A
GAP_MIN = 1e-3       # numerical guard of the 1/xb^2 law (outside the state box), m

IC0 = XB0 * float(np.sqrt(2 * MB * G / KM))      # 0.8576 A
VC0 = (RC + RS) * IC0                             # 9.433 V

DT = 0.002
SUBSTEPS = 4
X_BOUNDS = [(-4e-3, 4e-3), (-0.2, 0.2), (-0.8, 0.8)]
A_BOUNDS = [(-VMAX_AMP - VC0, VMAX_AMP - VC0)]
X0_BOUNDS = [(-1e-3, 1e-3), (-0.05, 0.05), (-0.2, 0.2)]
HORIZON = 50
Q_DIAG = (1e6, 1e2, 1.0)
R_WEIGHT = 0.01


def magnet_force(gap, current):
    """The upward pull ``Km I^2 / (2 xb^2)`` (N) at the air gap ``gap`` (m) and the coil current ``current`` (A).

    The gap is guarded by ``fmax(gap, GAP_MIN)``. This works on CasADi expressions and on floats.

    Examples
    --------
    At the operating point the pull carries the ball's weight:

    >>> round(float(magnet_force(XB0, IC0)), 6), round(MB * G, 6)
    (0.66708, 0.66708)
    >>> bool(magnet_force(2 * XB0, IC0) < MB * G < magnet_force(XB0 / 2, IC0))   # closer pulls harder
    True
    """
    return KM * current ** 2 / (2 * ca.fmax(gap, GAP_MIN) ** 2)


def rhs(x, a):
    """The vector field in the deviation variables ``x = (xb - xb0, dxb/dt, Ic - Ic0)``, ``a = Vc - Vc0``."""
    current = IC0 + x[2]
    return ca.vertcat(x[1],
                      G - magnet_force(XB0 + x[0], current) / MB,
                      (-(RC + RS) * current + VC0 + a[0]) / LC)


def plant(integrator: str = "rk4", substeps: int = SUBSTEPS) -> Plant:
    """The sampled MAGLEV (``DT = 2`` ms): 3 states and 1 action, at rest at the origin, open-loop unstable.

    Examples
    --------
    >>> p = plant()
    >>> p.n_states, p.n_actions, p.dt
    (3, 1, 0.002)
    >>> ev = np.sort(np.linalg.eigvals(p.linearize().Ac).real)
    >>> np.round(ev, 2).tolist()                     # -(Rc + Rs)/Lc, and +-sqrt(2 g / xb0)
    [-57.18, -26.67, 57.18]
    >>> bool(ev[-1] > 0), bool(np.isclose(ev[-1], np.sqrt(2 * G / XB0)))
    (True, True)
    >>> float(p.step([1e-3, 0.0, 0.0], [0.0])[1]) > 0   # below the set gap the ball falls away
    True
    """
    x, a = ca.SX.sym("x", 3), ca.SX.sym("a", 1)
    return Plant.continuous(x, a, rhs(x, a), DT, X_BOUNDS, A_BOUNDS, name="maglev",
                            integrator=integrator, substeps=substeps, tol=1e-12,
                            source="Quanser MAGLEV: config_maglev.m (2003), setup_lab_maglev_piv.m (2012)")


def lqr_gain(p: Plant | None = None):
    """The discrete LQR of the sampled linearisation for ``Q = diag(Q_DIAG)`` and ``R = R_WEIGHT``.

    Returns ``(K0, S)``. ``K0`` is the gain in the convention ``a = K0 x`` (python-control's
    ``dlqr`` gain negated), shape ``(1, 3)``, in V/m, V s/m and V/A. ``S`` is the Riccati solution.

    Examples
    --------
    >>> K0, S = lqr_gain()
    >>> np.round(K0, 1).tolist()
    [[19684.4, 322.5, -66.8]]
    >>> lin = plant().linearize()
    >>> float(np.max(np.abs(np.linalg.eigvals(lin.A + lin.B @ K0)))) < 1    # stabilises the sampled linearisation
    True
    """
    return discrete_lqr(p or plant(), np.diag(Q_DIAG), R_WEIGHT * np.eye(1))


def policy_family(rel_width: float = 0.5, floor: float = 0.0) -> PolicyFamily:
    """Linear feedback ``a = K x`` in the box ``K0 +- (rel_width |K0| + floor max|K0|)``, taken elementwise.

    ``K0`` is :func:`lqr_gain`. The family has 3 parameters. At the default +-50%, about 12% of
    the box gives an unstable linearised closed loop. Most snapshots of the state box saturate
    the amplifier.

    Examples
    --------
    >>> fam = policy_family()
    >>> K0, _ = lqr_gain()
    >>> fam.n_params, bool(np.allclose(fam.bounds.mean(axis=1), K0.ravel()))
    (3, True)
    >>> np.round(fam.bounds[:, 1] / fam.bounds[:, 0], 3).tolist()       # 1.5 K0 over 0.5 K0 (or the reverse)
    [3.0, 3.0, 0.333]
    """
    return lqr_box(lqr_gain()[0], rel_width, floor)


def default_family() -> PolicyFamily:
    return policy_family()


def default_cost() -> QuadraticCost:
    """``Q = diag(1e6, 1e2, 1)``, ``R = 0.01``, terminal weight the Riccati solution, horizon 50.

    Examples
    --------
    >>> c = default_cost()
    >>> c.horizon, np.diag(c.Q).tolist(), float(c.R[0, 0]), bool(np.allclose(c.Qf, lqr_gain()[1]))
    (50, [1000000.0, 100.0, 1.0], 0.01, True)
    """
    _, S = lqr_gain()
    return QuadraticCost.create(3, 1, Q=np.diag(Q_DIAG), R=R_WEIGHT, Qf=(S + S.T) / 2, horizon=HORIZON)


# ------------------------------------------------------------------ perturbed plants (robustness)
def nominal_params() -> np.ndarray:
    """``(MB, KM, LC, RC)``: ball mass (kg), force constant (N m^2/A^2), coil inductance (H) and resistance (ohm)."""
    return np.array([MB, KM, LC, RC])


def plant_factory(theta) -> Plant:
    """The MAGLEV for ``theta = (MB, KM, LC, RC)`` (:func:`nominal_params`), in the nominal deviation
    variables about ``(XB0, IC0, VC0)``: with other values the ball is not at rest there.

    Examples
    --------
    >>> p, q = plant(), plant_factory(nominal_params())
    >>> x0 = [1e-3, 0.01, 0.1]
    >>> bool(np.allclose(p.step(x0, [0.3]), q.step(x0, [0.3]), rtol=1e-13, atol=1e-15))
    True
    """
    from models._perturbed import check_theta, continuous

    mb, km, lc, rc = check_theta(theta, 4, ("ball mass MB", "force constant KM", "inductance LC",
                                            "resistance RC"), "maglev")
    x, a = ca.SX.sym("x", 3), ca.SX.sym("a", 1)
    current = IC0 + x[2]
    pull = km * current ** 2 / (2 * ca.fmax(XB0 + x[0], GAP_MIN) ** 2)
    rhs_theta = ca.vertcat(x[1], G - pull / mb, (-(rc + RS) * current + VC0 + a[0]) / lc)
    return continuous(x, a, rhs_theta, DT, X_BOUNDS, A_BOUNDS, "maglev", substeps=SUBSTEPS)
