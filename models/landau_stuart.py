"""Landau–Stuart-type scalar system with three open-loop equilibria (paper §1.1).

``dx/dt = x - 2 x^2 sgn(x) + a``, ``X = [-1, 1]``, ``A = [-1, 1]``. Under
``a = 0`` the origin is unstable and ``+-1/2`` are stable; ``a = -sat(k x)``
stabilises the origin for ``k >= 1``. ``x^2 sgn(x)`` is written ``x |x|``,
which CasADi differentiates everywhere.
"""
import casadi as ca

from kncontrol import Plant, PolicyFamily

DT = 0.05
X_BOUNDS = [(-1.0, 1.0)]
A_BOUNDS = [(-1.0, 1.0)]
K_BOUNDS = [(0.0, 10.0)]


def rhs(x, a):
    return x - 2 * x * ca.fabs(x) + a


def plant(dt: float = DT, substeps: int = 1) -> Plant:
    x, a = ca.SX.sym("x"), ca.SX.sym("a")
    return Plant.continuous(x, a, rhs(x, a), dt, X_BOUNDS, A_BOUNDS, name="landau_stuart",
                            substeps=substeps, source="Tang (2026), paper §1.1")


def policy_family() -> PolicyFamily:
    """``a = -sat(k x)`` with gain ``k`` in ``[0, 10]``."""
    x, k = ca.SX.sym("x"), ca.SX.sym("k")
    return PolicyFamily(x, k, -k * x, K_BOUNDS, name="sat-gain", saturation=A_BOUNDS)


def default_family() -> PolicyFamily:
    return policy_family()


# ------------------------------------------------------------------ perturbed plants (robustness)
def nominal_params():
    """``(lam, beta) = (1, 2)`` in ``dx/dt = lam x - beta x |x| + a``: the growth rate and the saturation."""
    import numpy as np

    return np.array([1.0, 2.0])


def plant_factory(theta) -> Plant:
    """The system for ``theta = (lam, beta)`` (:func:`nominal_params`); the origin stays at rest.

    Examples
    --------
    >>> import numpy as np
    >>> p, q = plant(), plant_factory(nominal_params())
    >>> bool(np.allclose(p.step([0.4], [0.3]), q.step([0.4], [0.3]), rtol=1e-14, atol=1e-15))
    True
    """
    from models._perturbed import check_theta, continuous

    lam, beta = check_theta(theta, 2, ("growth lam", "saturation beta"), "landau_stuart")
    x, a = ca.SX.sym("x"), ca.SX.sym("a")
    return continuous(x, a, lam * x - beta * x * ca.fabs(x) + a, DT, X_BOUNDS, A_BOUNDS, "landau_stuart")
