"""Damped pendulum stabilised at the upright position.

``dtheta/dt = omega``, ``domega/dt = (g/l) sin(theta) - b omega + a / (m l^2)``
with ``g = 9.81``, ``l = 1``, ``m = 1``, ``b = 0.5``: the standard inverted
pendulum (e.g. Åström & Murray, *Feedback Systems*, 2nd ed., Example 2.1 / §3.1,
without the cart). ``theta`` is measured from upright. ``dt = 0.05``,
``X = [-0.5, 0.5] x [-1, 1]``, torque ``A = [-15, 15]``.
"""
import casadi as ca

from kncontrol import Plant, PolicyFamily

G, L, M, B = 9.81, 1.0, 1.0, 0.5
DT = 0.05
X_BOUNDS = [(-0.5, 0.5), (-1.0, 1.0)]
A_BOUNDS = [(-15.0, 15.0)]


def plant() -> Plant:
    x, a = ca.SX.sym("x", 2), ca.SX.sym("a")
    rhs = ca.vertcat(x[1], G / L * ca.sin(x[0]) - B * x[1] + a / (M * L ** 2))
    return Plant.continuous(x, a, rhs, DT, X_BOUNDS, A_BOUNDS, name="pendulum",
                            source="Astrom & Murray, Feedback Systems (2nd ed.), inverted pendulum")


def policy_family() -> PolicyFamily:
    """Linear state feedback ``v . x``, ``v`` in ``[-40, -10] x [-15, 0]``."""
    return PolicyFamily.linear(2, [(-40.0, -10.0), (-15.0, 0.0)], name="linear", saturation=A_BOUNDS)


def default_family() -> PolicyFamily:
    return policy_family()


# ------------------------------------------------------------------ perturbed plants (robustness)
def nominal_params():
    """``(M, L, B) = (1, 1, 0.5)``: mass (kg), length (m) and damping (1/s); gravity stays ``G``."""
    import numpy as np

    return np.array([M, L, B])


def plant_factory(theta) -> Plant:
    """The pendulum for ``theta = (M, L, B)`` (:func:`nominal_params`); upright stays an equilibrium.

    Examples
    --------
    >>> import numpy as np
    >>> p, q = plant(), plant_factory(nominal_params())
    >>> bool(np.allclose(p.step([0.1, -0.2], [0.3]), q.step([0.1, -0.2], [0.3]), rtol=1e-14, atol=1e-15))
    True
    """
    from models._perturbed import check_theta, continuous

    m, length, b = check_theta(theta, 3, ("mass M", "length L", "damping B"), "pendulum")
    x, a = ca.SX.sym("x", 2), ca.SX.sym("a")
    rhs = ca.vertcat(x[1], G / length * ca.sin(x[0]) - b * x[1] + a / (m * length ** 2))
    return continuous(x, a, rhs, DT, X_BOUNDS, A_BOUNDS, "pendulum")
