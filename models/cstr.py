"""Continuous stirred tank reactor, series reaction (paper §5.3).

From Kravaris & Kookos, *Understanding Process Dynamics and Control* (2021),
Problem 7.7, in relative deviation variables: ``dx/dt = f0(x) + f1(x) a`` with

    f0 = [ (3 - x1)/4 - 9 (1 + x1) / (4 (3 + 2 x1)),
          -3 (1 + x2)/4 + 9 (1 + x1) / (4 (3 + 2 x1)) ]
    f1 = [ (3 - x1)/4, -(1 + x2)/4 ]

``a`` is the throughput flow rate, ``x1`` an intermediate and ``x2`` the
product concentration. Zero-order hold over ``dt = 0.2`` (RK4, 4 substeps by
default), ``X = [-1/4, 1/4]^2``, ``A = [-1, 1]``.
"""
import casadi as ca

from kncontrol import Plant, PolicyFamily

DT = 0.2
X_BOUNDS = [(-0.25, 0.25), (-0.25, 0.25)]
A_BOUNDS = [(-1.0, 1.0)]
V_BOUNDS_2 = [(-1.0, 1.0), (-1.0, 1.0)]
V_BOUNDS_3 = [(-1.0, 1.0), (-1.0, 1.0), (-1.0, 1.0)]


def rhs(x, a):
    """The vector field as a CasADi expression (also used by the tests)."""
    x1, x2 = x[0], x[1]
    r = 9 * (1 + x1) / (4 * (3 + 2 * x1))
    f0 = ca.vertcat((3 - x1) / 4 - r, -3 * (1 + x2) / 4 + r)
    f1 = ca.vertcat((3 - x1) / 4, -(1 + x2) / 4)
    return f0 + f1 * a


def plant(integrator: str = "rk4", substeps: int = 4) -> Plant:
    x, a = ca.SX.sym("x", 2), ca.SX.sym("a")
    return Plant.continuous(x, a, rhs(x, a), DT, X_BOUNDS, A_BOUNDS, name="cstr",
                            integrator=integrator, substeps=substeps,
                            source="Kravaris & Kookos (2021), Prob. 7.7; paper §5.3")


def policy_family(n_params: int = 2) -> PolicyFamily:
    """The paper's families: ``v1 x1 + v2 x2`` (2) or ``+ v3 * 3 x1 / (3 + 2 x1)`` (3)."""
    x = ca.SX.sym("x", 2)
    if n_params == 2:
        return PolicyFamily.dictionary(x, [x[0], x[1]], V_BOUNDS_2, name="linear-2")
    if n_params == 3:
        return PolicyFamily.dictionary(x, [x[0], x[1], 3 * x[0] / (3 + 2 * x[0])], V_BOUNDS_3,
                                       name="rational-3")
    raise ValueError(f"n_params must be 2 or 3 for the CSTR families; got {n_params!r}")


def default_family() -> PolicyFamily:
    return policy_family(2)


# ------------------------------------------------------------------ perturbed plants (robustness)
CSTR_PARAMS = ("dilution rate D", "feed concentration CA0", "rate constant k1", "adsorption constant K",
               "rate constant k2")


def nominal_params():
    """``(D, CA0, k1, K, k2) = (1/4, 4, 9/4, 2, 1/2)``: the model in absolute concentrations ``CA = 1 + x1``,
    ``CB = 1 + x2`` is ``dCA/dt = D (1 + a)(CA0 - CA) - r``, ``dCB/dt = -D (1 + a) CB + r - k2 CB`` with
    ``r = k1 CA / (1 + K CA)`` (the flow, relative to nominal, is the action)."""
    import numpy as np

    return np.array([0.25, 4.0, 2.25, 2.0, 0.5])


def plant_factory(theta) -> Plant:
    """The CSTR for the parameters ``theta`` (:func:`nominal_params`), in the nominal deviation variables.

    Examples
    --------
    >>> import numpy as np
    >>> p, q = plant(), plant_factory(nominal_params())
    >>> bool(np.allclose(p.step([0.1, -0.2], [0.3]), q.step([0.1, -0.2], [0.3]), rtol=1e-13, atol=1e-15))
    True
    """
    from models._perturbed import check_theta, continuous

    D, CA0, k1, K, k2 = check_theta(theta, 5, CSTR_PARAMS, "cstr")
    x, a = ca.SX.sym("x", 2), ca.SX.sym("a")
    CA, CB = 1 + x[0], 1 + x[1]
    r = k1 * CA / (1 + K * CA)
    rhs_theta = ca.vertcat(D * (1 + a) * (CA0 - CA) - r, -D * (1 + a) * CB + r - k2 * CB)
    return continuous(x, a, rhs_theta, DT, X_BOUNDS, A_BOUNDS, "cstr", substeps=4)
