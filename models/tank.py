"""Liquid storage tank with a valve-throttled outlet (paper §4.3, eq. tank.model).

``x+ = x + 0.2 - [11 + 7 (1 + 0.05^a)]^(-1/2)``, level deviation ``x`` in
``X = [-2, 2]``, valve position ``a`` in ``A = [-1, 1]``. The paper derives it
from a 5 m^3 tank, 0.5 m^3/min inlet, a centrifugal pump curve and a gate-valve
friction ``proportional to 20^-a``, sampled every 2 min, with the equilibrium
shifted to the origin.

Policy family: ``u(x | v) = tanh(10^v x)``, ``v`` in ``[-1, 1]``.
"""
import casadi as ca

from kncontrol import Plant, PolicyFamily

X_BOUNDS = [(-2.0, 2.0)]
A_BOUNDS = [(-1.0, 1.0)]
V_BOUNDS = [(-1.0, 1.0)]


def plant() -> Plant:
    x, a = ca.SX.sym("x"), ca.SX.sym("a")
    x_next = x + 0.2 - (11 + 7 * (1 + 0.05 ** a)) ** -0.5
    return Plant.discrete(x, a, x_next, X_BOUNDS, A_BOUNDS, name="tank", dt=2.0,
                          source="Tang (2026), Koopman-Nemytskii paper, eq. (tank.model)")


def policy_family() -> PolicyFamily:
    """``tanh(10^v x)``, ``v`` in ``[-1, 1]``."""
    x, v = ca.SX.sym("x"), ca.SX.sym("v")
    return PolicyFamily(x, v, ca.tanh(10 ** v * x), V_BOUNDS, name="tanh")


def default_family() -> PolicyFamily:
    return policy_family()


# ------------------------------------------------------------------ perturbed plants (robustness)
def nominal_params():
    """``(q, c1, c2) = (0.2, 11, 7)``: inflow per step and the outlet's valve coefficients in
    ``x+ = x + q - (c1 + c2 (1 + 0.05^a))^(-1/2)``."""
    import numpy as np

    return np.array([0.2, 11.0, 7.0])


def plant_factory(theta) -> Plant:
    """The tank for the parameters ``theta`` (:func:`nominal_params`), in the nominal coordinates.

    Examples
    --------
    >>> import numpy as np
    >>> p, q = plant(), plant_factory(nominal_params())
    >>> bool(np.allclose(p.step([0.5], [0.3]), q.step([0.5], [0.3]), rtol=1e-14, atol=1e-15))
    True
    """
    from models._perturbed import ANY_RESIDUAL, check_theta

    q, c1, c2 = check_theta(theta, 3, ("inflow q", "valve c1", "valve c2"), "tank")
    x, a = ca.SX.sym("x"), ca.SX.sym("a")
    x_next = x + q - (c1 + c2 * (1 + 0.05 ** a)) ** -0.5
    return Plant.discrete(x, a, x_next, X_BOUNDS, A_BOUNDS, name="tank", dt=2.0, tol=ANY_RESIDUAL)
