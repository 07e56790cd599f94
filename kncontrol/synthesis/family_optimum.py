"""The true optimum of a policy family, by direct simulation of the true plant.

:func:`best_in_family` minimises the closed-loop cost

    J(v) = (1/n) sum_i [ sum_{t<T} gamma^t (x_t' Q x_t + a_t' R a_t) + x_T' Qf x_T ],
    x_0 = x0_i,  a_t = clip(u(x_t | v)),  x_{t+1} = F(x_t, a_t),

over the family's box ``V``: the mean over the initial states of the accumulated
cost on the *true* plant, with the actions clipped to the plant's ``a_bounds`` as
:meth:`kncontrol.Plant.simulate` does: ``true_costs(...).mean(axis=1)`` of
:func:`kncontrol.learning.diagnostics.true_costs`, which clips the same way (``clip=False``
gives the unsaturated law's cost). Every synthesis
result can then report its regret ``J(v*) / min_V J - 1`` (:func:`regret`).

The horizon-``T`` rollout is one CasADi Function of ``(x0, v)``, mapped over the
initial states and built once, so the gradient is exact (reverse mode). The
search is a library optimiser with restarts: a seeded, scrambled Sobol batch of
the box is screened in one batched evaluation, then L-BFGS-B (scipy, bounded,
with the CasADi gradient) runs from the box centre and from the best few
distinct screened points, and the best local answer is kept. Powell's method
(scipy, bounded, derivative-free) replaces L-BFGS-B on request or when CasADi
cannot differentiate the plant.
"""
from __future__ import annotations

import time
import warnings
from dataclasses import dataclass

import casadi as ca
import numpy as np

from kncontrol._params import Interval, Options, declare_params
from kncontrol._results import Result
from kncontrol._validation import as_batch, check_in_box, check_no_kwargs
from kncontrol.systems.cost import QuadraticCost
from kncontrol.systems.plant import Plant
from kncontrol.policies.family import PolicyFamily

__all__ = ["best_in_family", "FamilyOptimum", "regret", "METHODS"]

METHODS = ("auto", "l-bfgs-b", "powell")
FTOL = 1e-15   # L-BFGS-B's relative-reduction test on log J: a few ulps, it fires only at the rounding floor


@dataclass(frozen=True, eq=False)
class FamilyOptimum(Result):
    """What :func:`best_in_family` found.

    Attributes
    ----------
    params : ndarray, shape (n_params,)
        The best parameters found, inside the family's box.
    cost : float
        ``J(params)``: the mean true closed-loop cost over the initial states.
    n_evaluations : int
        Closed-loop cost evaluations spent (each a rollout of the whole batch of
        initial states); a value with its gradient counts as two.
    n_rollouts : int
        ``n_evaluations * n_x0``: single-orbit rollouts of the horizon.
    starts : ndarray, shape (n_starts, n_params)
        The starting points of the local runs, in the order they ran.
    start_costs : ndarray, shape (n_starts,)
        The best cost each local run reached (``inf`` if it never ran).
    success : bool
        The local run that gave ``params`` stopped on its convergence test.
    message : str
        Why the search stopped.
    seconds : float
        Wall time, building the CasADi Functions included.
    method : str
        The local optimiser: ``"L-BFGS-B"`` or ``"Powell"``.
    n_screened : int
        Sobol points screened (besides the box centre and any ``extra_starts``).
    budget : int
        The ``budget`` the search ran with.
    seed : int
        The ``seed`` the search ran with.
    n_x0 : int
        Number of initial states the cost was averaged over.
    """

    params: np.ndarray
    cost: float
    n_evaluations: int
    n_rollouts: int
    starts: np.ndarray
    start_costs: np.ndarray
    success: bool
    message: str
    seconds: float
    method: str
    n_screened: int
    budget: int
    seed: int
    n_x0: int

    _none_if_nonfinite = True          # to_dict(): every field, an infinite cost as None

    def summary(self) -> str:
        """One line: the optimum, its cost and what it took.

        Examples
        --------
        >>> r = FamilyOptimum(np.array([-0.5, 0.1]), 0.0625, 120, 6000, np.zeros((2, 2)), np.ones(2),
        ...                   True, "converged", 0.5, "L-BFGS-B", 64, 200, 0, 50)
        >>> r.summary()
        'best in family v = (-0.5, 0.1), cost 0.0625; L-BFGS-B from 2 starts, 120 of 200 evaluations (6000 rollouts), 0.50 s: converged'
        """
        p = ", ".join(f"{x:.6g}" for x in self.params)
        return (f"best in family v = ({p}), cost {self.cost:.6g}; {self.method} from {len(self.starts)} starts, "
                f"{self.n_evaluations} of {self.budget} evaluations ({self.n_rollouts} rollouts), "
                f"{self.seconds:.2f} s: {self.message}")

    def __repr__(self) -> str:
        return f"FamilyOptimum({self.summary()})"


def regret(true_cost, best_cost):
    """Relative regret ``true_cost / best_cost - 1`` against the family's optimum.

    Parameters
    ----------
    true_cost : float or array_like
        The true cost of the policy being scored (``> 0``; ``inf`` for a diverging
        law gives an infinite regret).
    best_cost : float
        The family's optimal cost, e.g. ``best_in_family(...).cost`` (finite, ``> 0``).

    Returns
    -------
    float or ndarray
        A fraction (``0.01`` is 1 %). A negative value means ``best_cost`` was not
        the family's optimum.

    Examples
    --------
    >>> regret(0.0663, 0.065)
    0.02000...
    >>> regret([0.065, 0.13], 0.065).tolist()
    [0.0, 1.0]
    >>> regret(0.07, 0.0)
    Traceback (most recent call last):
        ...
    ValueError: best_cost must be finite and > 0; got 0.0
    """
    try:
        t = np.asarray(true_cost, dtype=float)
        b = float(best_cost)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"true_cost and best_cost must be numbers; got {true_cost!r} and {best_cost!r}") from exc
    if not (np.isfinite(b) and b > 0):
        raise ValueError(f"best_cost must be finite and > 0; got {best_cost!r}")
    if np.any(np.isnan(t)) or np.any(t <= 0):
        raise ValueError(f"true_cost must be > 0 (not NaN); got {true_cost!r}")
    out = t / b - 1.0
    return float(out) if out.ndim == 0 else out


# --------------------------------------------------------------------------- objective
class _BudgetExhausted(Exception):
    pass


class _ClosedLoopCost:
    """``J(v)`` and its gradient as CasADi Functions of ``(v, X0)``, built once.

    ``value(v)``, ``value_and_grad(v)`` and ``values(V)`` count evaluations
    (a gradient counts as one more) and refuse to exceed ``budget``.
    """

    def __init__(self, plant, family, cost, X0: np.ndarray, clip: bool, budget: int, gradient: bool,
                 fallback: bool = False):
        self.n0 = X0.shape[0]
        self.X0T = np.ascontiguousarray(X0.T)
        self.budget, self.used = budget, 0
        nx, npar = plant.n_states, family.n_params
        sym = ca.SX if plant.F.is_a("SXFunction") else ca.MX
        x0, v = sym.sym("x0", nx), sym.sym("v", npar)
        a_lo, a_hi = ca.DM(plant.a_bounds[:, 0]), ca.DM(plant.a_bounds[:, 1])
        Q, R, Qf = ca.DM(cost.Q), ca.DM(cost.R), ca.DM(cost.Qf)
        w = cost.weights()
        x, J = x0, 0
        for t in range(cost.horizon):
            a = family.function(x, v)
            if clip:
                a = ca.fmin(ca.fmax(a, a_lo), a_hi)
            J = J + float(w[t]) * (ca.bilin(Q, x, x) + ca.bilin(R, a, a))
            x = plant.F(x, a)
        J = J + ca.bilin(Qf, x, x)
        rollout = ca.Function("closed_loop_cost", [x0, v], [J], ["x0", "v"], ["J"])
        X0m, vm = ca.MX.sym("X0", nx, self.n0), ca.MX.sym("v", npar)
        Jm = rollout.map("closed_loop_costs", "serial", self.n0, [1], [0])(X0m, vm) / self.n0
        self._f = ca.Function("mean_cost", [vm, X0m], [Jm], ["v", "X0"], ["J"])
        self._fg = None
        if gradient:
            try:
                self._fg = ca.Function("mean_cost_grad", [vm, X0m], [Jm, ca.gradient(Jm, vm)],
                                       ["v", "X0"], ["J", "dJdv"])
            except RuntimeError:
                if not fallback:
                    raise
        self._batches: dict[int, ca.Function] = {}

    @property
    def has_gradient(self) -> bool:
        return self._fg is not None

    def _spend(self, n: int) -> None:
        if self.used + n > self.budget:
            raise _BudgetExhausted
        self.used += n

    def values(self, V: np.ndarray) -> np.ndarray:
        """``J`` at every row of ``V`` in one batched call; NaN becomes ``inf``."""
        self._spend(V.shape[0])
        f = self._batches.get(V.shape[0])
        if f is None:
            f = self._batches[V.shape[0]] = self._f.map("mean_costs", "serial", V.shape[0], [1], [])
        with np.errstate(all="ignore"):
            J = np.asarray(f(V.T, self.X0T), float).ravel()
        return np.where(np.isnan(J), np.inf, J)

    def value(self, v: np.ndarray) -> float:
        self._spend(1)
        J = float(self._f(v, self.X0T))
        return np.inf if np.isnan(J) else J

    def value_and_grad(self, v: np.ndarray) -> tuple[float, np.ndarray]:
        self._spend(2)
        J, g = self._fg(v, self.X0T)
        J, g = float(J), np.asarray(g, float).ravel()
        if not (np.isfinite(J) and np.all(np.isfinite(g))):
            return np.inf, np.zeros_like(g)
        return J, g


# --------------------------------------------------------------------------- search
_KEYWORDS = ("budget", "seed", "n_screen", "n_starts", "method", "gtol", "clip", "extra_starts")


_COUNT = Interval(int, 0, None, closed="left")
#: :func:`best_in_family`'s declared checks (the plant, family, cost, states and extra starts: :func:`_check_inputs`).
FAMILY_OPTIMUM_CONSTRAINTS = {
    "budget": [Interval(int, 0, None, closed="neither")], "seed": [_COUNT], "n_screen": [_COUNT],
    "n_starts": [_COUNT], "gtol": [Interval(float, 0, None, closed="neither")], "clip": ["boolean"],
    "method": [Options(METHODS, ignore_case=True)],
}


@declare_params(FAMILY_OPTIMUM_CONSTRAINTS)
def best_in_family(plant, family, cost, x0, *, budget: int = 2000, seed: int = 0, n_screen: int = 256,
                   n_starts: int = 4, method: str = "auto", gtol: float = 1e-10, clip: bool = True,
                   extra_starts=None, **kwargs) -> FamilyOptimum:
    """The family's optimum ``argmin_{v in V} J(v)`` by direct simulation of the true plant.

    ``J(v)`` is the mean over the initial states ``x0`` of the accumulated
    ``cost`` of the closed loop ``a = u(x | v)`` on ``plant``, actions clipped to
    ``plant.a_bounds`` (``clip=True``, as :meth:`~kncontrol.Plant.simulate`): the
    function ``true_costs(plant, family, cost, V, x0).mean(axis=1)`` of
    :func:`kncontrol.learning.diagnostics.true_costs`.

    The search: the box centre, any ``extra_starts`` and ``n_screen`` points of a
    scrambled Sobol sequence (seeded) are evaluated in one batched call; a
    bounded local optimiser then runs from the centre, the ``extra_starts`` and
    the ``n_starts`` best screened points that are at least 0.1 apart (in the
    box scaled to the unit cube), each given an equal share of what is left of
    ``budget``; the best point found is returned. The local optimiser works on
    ``log J`` over the box scaled to the unit cube, which makes it invariant to
    the scales of the cost and of the parameters and tames the huge costs of
    unstable policies (``J`` itself if some screened cost is 0).

    Parameters
    ----------
    plant : Plant
        The true plant (its CasADi map ``plant.F`` is unrolled over the horizon).
    family : PolicyFamily
        The policies ``u(x | v)``, ``v`` in ``family.bounds``.
    cost : QuadraticCost
        The accumulated cost; its horizon is the rollout length.
    x0 : array_like, shape (n_x0, n_states)
        Initial states, inside ``plant.x_bounds``.
    budget : int, default=2000
        Maximum number of closed-loop cost evaluations, each a rollout of the
        whole batch ``x0``; a value with its gradient counts as two. At most half
        of it goes to screening.
    seed : int, default=0
        Seed of the Sobol scrambling: the same seed gives the same answer.
    n_screen : int, default=256
        Sobol points screened (a power of two keeps the sequence balanced); 0
        screens only the centre and ``extra_starts``.
    n_starts : int, default=4
        Local runs from screened points, besides the centre and ``extra_starts``.
    method : {"auto", "l-bfgs-b", "powell"}, default="auto"
        ``"l-bfgs-b"``: scipy L-BFGS-B with the exact CasADi gradient;
        ``"powell"``: scipy's bounded Powell, derivative-free; ``"auto"``:
        L-BFGS-B, or Powell if CasADi cannot differentiate the rollout.
    gtol : float, default=1e-10
        L-BFGS-B's projected-gradient tolerance on ``log J`` over the unit cube:
        it stops where ``|dJ/dv_i| (high_i - low_i) <= gtol J`` in the interior
        (Powell uses it as its relative ``ftol``).
    clip : bool, default=True
        Saturate actions to ``plant.a_bounds`` before applying them.
    extra_starts : array_like, shape (k, n_params) or None, default=None
        More starting points (e.g. a synthesised ``v*``), inside the box.
    **kwargs
        No keyword is accepted: an unknown one raises ``TypeError``.

    Returns
    -------
    FamilyOptimum

    Examples
    --------
    ``x+ = x + a``, ``a = v x``, one step, ``Q = R = Qf = 1``: ``J(v) = 1 + v^2 + (1 + v)^2``
    is smallest at ``v = -1/2``, where it is ``3/2``.

    >>> import casadi as ca
    >>> from kncontrol import Plant, PolicyFamily, QuadraticCost
    >>> x, a = ca.SX.sym("x"), ca.SX.sym("a")
    >>> plant = Plant.discrete(x, a, x + a, x_bounds=(-1, 1), a_bounds=(-2, 2))
    >>> family = PolicyFamily.linear(1, bounds=[(-2.0, 1.0)])
    >>> cost = QuadraticCost.create(1, 1, Q=1, R=1, Qf=1, horizon=1)
    >>> best = best_in_family(plant, family, cost, [[1.0]], budget=50)
    >>> bool(abs(best.params[0] + 0.5) < 1e-8), bool(abs(best.cost - 1.5) < 1e-14), best.n_evaluations <= 50
    (True, True, True)
    """
    t_start = time.perf_counter()
    check_no_kwargs(kwargs, "best_in_family", allowed=_KEYWORDS)
    X0, V0 = _check_inputs(plant, family, cost, x0, extra_starts)
    gtol, key = float(gtol), method.lower()

    # With method="auto", a rollout CasADi cannot differentiate falls back to Powell.
    objective = _ClosedLoopCost(plant, family, cost, X0, bool(clip), int(budget), gradient=key != "powell",
                                fallback=key == "auto")
    gradient = objective.has_gradient
    method_name = "L-BFGS-B" if gradient else "Powell"

    lo, hi = family.bounds[:, 0], family.bounds[:, 1]
    width = hi - lo
    centre = 0.5 * (lo + hi)
    # Screening: the centre, the extra starts, Sobol points; at most half the budget.
    fixed = np.vstack([centre[None, :], V0])
    n_sobol = int(min(n_screen, max(0, budget // 2 - fixed.shape[0])))
    if fixed.shape[0] > budget:
        fixed = fixed[:budget]
    if n_sobol:
        from scipy.stats import qmc

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # balance warning when n_sobol is not a power of 2
            S = lo + width * qmc.Sobol(family.n_params, scramble=True, seed=int(seed)).random(n_sobol)
        screen = np.vstack([fixed, S])
    else:
        screen = fixed
    J_screen = objective.values(screen)
    best_i = int(np.argmin(J_screen))
    best_v, best_J = screen[best_i].copy(), float(J_screen[best_i])
    log_scale = bool(np.min(J_screen) > 0)

    # Starting points: the centre and extra starts, then the best distinct Sobol points.
    starts = list(range(fixed.shape[0]))
    Z = (screen - lo) / width
    for i in (fixed.shape[0] + np.argsort(J_screen[fixed.shape[0]:], kind="stable")):
        if len(starts) >= fixed.shape[0] + n_starts or not np.isfinite(J_screen[i]):
            break
        if min(np.linalg.norm(Z[i] - Z[j]) for j in starts) >= 0.1:
            starts.append(int(i))

    start_costs = np.full(len(starts), np.inf)
    best_success, best_msg = False, "no local run improved on the screened points"
    for k, i in enumerate(starts):
        share = (objective.budget - objective.used) // (len(starts) - k)
        run = _LocalRun(objective, lo, width, log_scale, share)
        try:
            res = _minimize(run, Z[i], gtol, share, gradient)
            success, msg = bool(res.success), f"{method_name}: {res.message}"
        except _BudgetExhausted:
            success, msg = False, f"{method_name}: stopped by its share of the budget ({share} evaluations)"
        start_costs[k] = min(run.best_J, J_screen[i])
        if run.best_v is not None and run.best_J <= best_J:
            best_v, best_J, best_success, best_msg = run.best_v, run.best_J, success, msg
    message = f"{best_msg}; {objective.used} of {budget} evaluations used"
    return FamilyOptimum(
        params=np.clip(best_v, lo, hi), cost=float(best_J), n_evaluations=objective.used,
        n_rollouts=objective.used * X0.shape[0], starts=screen[starts].copy(), start_costs=start_costs,
        success=best_success, message=message, seconds=time.perf_counter() - t_start, method=method_name,
        n_screened=n_sobol, budget=int(budget), seed=int(seed), n_x0=X0.shape[0])


class _LocalRun:
    """The scaled objective of one local run, remembering the best point it saw."""

    def __init__(self, objective: _ClosedLoopCost, lo, width, log_scale: bool, share: int):
        self.objective, self.lo, self.width, self.log_scale = objective, lo, width, log_scale
        self.limit = objective.used + share
        self.best_v, self.best_J = None, np.inf

    def _v(self, z):
        return self.lo + self.width * np.clip(z, 0.0, 1.0)

    def _check(self, need):
        if self.objective.used + need > self.limit:
            raise _BudgetExhausted

    def _record(self, v, J):
        if J < self.best_J:
            self.best_v, self.best_J = v.copy(), J

    def fg(self, z):
        self._check(2)
        v = self._v(z)
        J, g = self.objective.value_and_grad(v)
        self._record(v, J)
        if not self.log_scale:
            return J, g * self.width
        if not np.isfinite(J) or J <= 0:
            return (np.inf if J > 0 else -np.inf), np.zeros_like(g)
        return np.log(J), g * self.width / J

    def f(self, z):
        self._check(1)
        v = self._v(z)
        J = self.objective.value(v)
        self._record(v, J)
        if not self.log_scale:
            return J
        return np.log(J) if J > 0 else -np.inf


def _minimize(run: _LocalRun, z0, gtol, share, gradient):
    from scipy.optimize import minimize

    bounds = [(0.0, 1.0)] * len(z0)
    if gradient:
        return minimize(run.fg, z0, jac=True, method="L-BFGS-B", bounds=bounds,
                        options={"gtol": gtol, "ftol": FTOL, "maxfun": max(1, share // 2), "maxiter": 10 * share})
    return minimize(run.f, z0, method="Powell", bounds=bounds,
                    options={"xtol": 1e-10, "ftol": gtol, "maxfev": max(1, share)})


def _check_inputs(plant, family, cost, x0, extra_starts):
    if not isinstance(plant, Plant):
        raise TypeError(f"plant must be a kncontrol Plant; got {type(plant).__name__}")
    if not isinstance(family, PolicyFamily):
        raise TypeError(f"family must be a kncontrol PolicyFamily; got {type(family).__name__}")
    if not isinstance(cost, QuadraticCost):
        raise TypeError(f"cost must be a kncontrol QuadraticCost; got {type(cost).__name__}")
    if (family.n_states, family.n_actions) != (plant.n_states, plant.n_actions):
        raise ValueError(
            f"family {family.name!r} maps {family.n_states} states to {family.n_actions} actions; "
            f"plant {plant.name!r} has {plant.n_states} states and {plant.n_actions} actions")
    cost.check_dims(plant.n_states, plant.n_actions, where="cost")
    X0, _ = as_batch(x0, "x0", plant.n_states, allow_1d_as="point")
    check_in_box(X0, plant.x_bounds, "x0", "error")
    if extra_starts is None:
        V0 = np.empty((0, family.n_params))
    else:
        V0 = family.check_params(extra_starts, name="extra_starts")
    return X0, V0
