"""Forced Van der Pol oscillator.

``dx1/dt = 2 x2``, ``dx2/dt = -0.8 x1 + 2 x2 - 10 x1^2 x2 + a``, the
controlled benchmark of Korda & Mezić, "Linear predictors for nonlinear
dynamical systems: Koopman operator meets model predictive control",
Automatica 93 (2018), §8.2. ``dt = 0.025``, ``X = [-1, 1]^2``, ``A = [-1, 1]``.
"""
import casadi as ca

from kncontrol import Plant, PolicyFamily

DT = 0.025
X_BOUNDS = [(-1.0, 1.0), (-1.0, 1.0)]
A_BOUNDS = [(-1.0, 1.0)]


def plant() -> Plant:
    x, a = ca.SX.sym("x", 2), ca.SX.sym("a")
    rhs = ca.vertcat(2 * x[1], -0.8 * x[0] + 2 * x[1] - 10 * x[0] ** 2 * x[1] + a)
    return Plant.continuous(x, a, rhs, DT, X_BOUNDS, A_BOUNDS, name="van_der_pol",
                            source="Korda & Mezic (2018), Automatica 93, §8.2")


def policy_family() -> PolicyFamily:
    """Saturated linear state feedback ``sat(v . x)``, ``v`` in ``[-5, 1] x [-5, 1]``."""
    return PolicyFamily.linear(2, [(-5.0, 1.0), (-5.0, 1.0)], name="linear-sat", saturation=A_BOUNDS)


def default_family() -> PolicyFamily:
    return policy_family()


# ------------------------------------------------------------------ perturbed plants (robustness)
def nominal_params():
    """``(c, k, mu, nu) = (2, 0.8, 2, 10)`` in ``dx1/dt = c x2``, ``dx2/dt = -k x1 + mu x2 - nu x1^2 x2 + a``:
    the velocity scale, the stiffness, the negative (linear) and the nonlinear damping."""
    import numpy as np

    return np.array([2.0, 0.8, 2.0, 10.0])


def plant_factory(theta) -> Plant:
    """The oscillator for ``theta = (c, k, mu, nu)`` (:func:`nominal_params`); the origin stays at rest.

    Examples
    --------
    >>> import numpy as np
    >>> p, q = plant(), plant_factory(nominal_params())
    >>> bool(np.allclose(p.step([0.1, -0.2], [0.3]), q.step([0.1, -0.2], [0.3]), rtol=1e-14, atol=1e-15))
    True
    """
    from models._perturbed import check_theta, continuous

    c, k, mu, nu = check_theta(theta, 4, ("c", "stiffness k", "damping mu", "nonlinear damping nu"),
                               "van_der_pol")
    x, a = ca.SX.sym("x", 2), ca.SX.sym("a")
    rhs = ca.vertcat(c * x[1], -k * x[0] + mu * x[1] - nu * x[0] ** 2 * x[1] + a)
    return continuous(x, a, rhs, DT, X_BOUNDS, A_BOUNDS, "van_der_pol")
