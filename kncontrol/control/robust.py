"""How a controller fares on plants that differ from its model, and the disk margins of its linearised loop.

:func:`robustness` draws ``n`` plants ``plant_factory(nominal * f)``, each parameter scaled by its own
factor ``f_i`` uniform in ``[1 - perturb, 1 + perturb]``, runs the controller (designed on the nominal
plant and left unchanged) on each from the initial states ``x0``, and reports the quantiles of the
closed-loop cost, the share of plants on which an orbit diverges or ends outside the state box (and the
share on which one leaves the box at some step), and, for a
controller that solves an optimisation at each step (an MPC), the share with a failed solve.

:func:`disk_margin` linearises the plant and an explicit law at the equilibrium (the origin) with
CasADi Jacobians, and gives the disk margin of the sampled loop broken at the plant input,
``L(z) = -K (zI - A)^{-1} B`` (python-control's :func:`control.disk_margins`): the largest ``alpha``
such that the loop stays stable for every input multiplier in the disk

.. math::

    D(\\alpha, \\sigma) = \\left\\{ \\frac{1 + \\tfrac{1-\\sigma}{2}\\delta}{1 - \\tfrac{1+\\sigma}{2}\\delta}
    : |\\delta| < \\alpha \\right\\},

with the gain interval ``[gamma_min, gamma_max]`` where the disk meets the real axis and the phase
margin where it meets the unit circle. ``sigma = 0`` (the default) is the balanced disk margin.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from kncontrol._results import Result
from kncontrol._validation import as_batch, check_positive
from kncontrol.protocols import Controller, ControllerStats

__all__ = ["robustness", "RobustnessResult", "disk_margin", "DiskMargin", "MarginsNotApplicable"]


class MarginsNotApplicable(ValueError):
    """Disk margins do not apply to this controller or loop (the reason is the message)."""


# ------------------------------------------------------------------ disk margins
@dataclass(frozen=True)
class DiskMargin(Result):
    """The disk margin ``alpha`` (skew ``sigma``) of a loop, its gain interval and phase margin.

    ``channels`` is the number of inputs; with more than one the margin is the smallest of the
    loop-at-a-time margins (each input's loop broken, the others closed).

    Parameters
    ----------
    alpha : float
        The disk margin.
    skew : float
        The skew ``sigma`` of the disk.
    gain_min : float
        Lower end of the gain interval the loop tolerates.
    gain_max : float
        Upper end of the gain interval the loop tolerates.
    phase_margin_deg : float
        Phase margin of the disk, in degrees.
    gain_margin_db : float
        Gain margin of the disk, in dB.
    frequency : float
        Frequency at which the margin is attained (rad/s).
    channels : int, default=1
        Number of inputs (loops) of the plant.
    method : {"siso", "loop-at-a-time"}, default="siso"
        How the margin was found: ``"siso"`` for one loop, ``"loop-at-a-time"`` for several.
    """

    alpha: float
    skew: float
    gain_min: float
    gain_max: float
    phase_margin_deg: float
    gain_margin_db: float
    frequency: float
    channels: int = 1
    method: str = "siso"

    _none_if_nonfinite = ("gain_max",)          # to_dict(): an infinite upper gain margin as None

    def summary(self) -> str:
        hi = "inf" if math.isinf(self.gain_max) else f"{self.gain_max:.3g}"
        return (f"disk margin {self.alpha:.3g} (skew {self.skew:g}): gain [{self.gain_min:.3g}, {hi}], "
                f"phase {self.phase_margin_deg:.3g} deg")

def disk_interval(alpha: float, skew: float) -> tuple[float, float, float]:
    """``(gamma_min, gamma_max, phase margin in degrees)`` of the disk ``D(alpha, skew)``.

    ``gamma_max`` is infinite when ``alpha (1 + skew) / 2 >= 1``; the phase margin is then the limit
    ``arccos(gamma_min)`` of ``arccos((1 + gamma_min gamma_max) / (gamma_min + gamma_max))`` (python-control
    0.10.2 returns 90 degrees there).

    Examples
    --------
    The continuous-time LQR's guarantee, ``|1 + L| >= 1`` (``alpha = 1`` at skew 1): gain in
    ``[1/2, inf)`` and 60 degrees of phase.

    >>> g0, g1, pm = disk_interval(1.0, 1.0)
    >>> g0, g1, round(pm, 9)
    (0.5, inf, 60.0)
    """
    lo = (1 - 0.5 * alpha * (1 - skew)) / (1 + 0.5 * alpha * (1 + skew))
    den = 1 - 0.5 * alpha * (1 + skew)
    hi = math.inf if den <= 0 else (1 + 0.5 * alpha * (1 - skew)) / den
    c = lo if math.isinf(hi) else (1 + lo * hi) / (lo + hi)
    return lo, hi, math.degrees(math.acos(min(1.0, max(-1.0, c))))


def _law_gain(controller, n_states: int, n_actions: int) -> np.ndarray:
    """``d a / d x`` at the origin of an explicit law, by a CasADi Jacobian."""
    import casadi as ca

    from kncontrol.policies.explicit import ExplicitController

    if isinstance(controller, ExplicitController):
        fun = controller.to_casadi()
    elif isinstance(controller, ca.Function):
        fun = controller
    else:
        raise MarginsNotApplicable(
            f"disk margins apply to explicit laws (an ExplicitController, e.g. LQR, or a casadi.Function "
            f"a = f(x)); a {type(controller).__name__} solves an optimisation or runs code at each step and "
            "has no static linearisation here")
    if fun.n_in() != 1 or fun.size1_in(0) != n_states or fun.size1_out(0) != n_actions:
        raise ValueError(f"controller: expected a law of {n_states} states to {n_actions} actions; got a "
                         f"function of {fun.size1_in(0)} inputs to {fun.size1_out(0)} outputs")
    x = ca.SX.sym("x", n_states)
    jac = ca.Function("law_jac", [x], [fun(x), ca.jacobian(fun(x), x)])
    a0, K = (np.asarray(v, float) for v in jac(np.zeros(n_states)))
    if np.max(np.abs(a0)) > 1e-9:
        raise MarginsNotApplicable(f"the law is not zero at the equilibrium (a(0) = {a0.ravel().tolist()}): "
                                   "the loop is not linearised about the origin")
    return K.reshape(n_actions, n_states)


def _siso_margin(A, B, K, dt, skew, omega):
    """``(alpha, gain margin dB, worst frequency)`` of ``L = -K (zI - A)^{-1} B`` (one input)."""
    import control

    L = control.ss(A, B, -K, np.zeros((1, 1)), dt)
    alpha, dgm, _ = control.disk_margins(L, omega, skew=skew)
    dm_all, _, _ = control.disk_margins(L, omega, skew=skew, returnall=True)
    return float(alpha), float(dgm), float(omega[int(np.argmin(dm_all))])


def disk_margin(controller, plant, *, skew: float = 0.0, n_frequencies: int = 2000) -> DiskMargin:
    """The disk margin of ``controller`` on ``plant``, both linearised at the origin (CasADi Jacobians).

    The loop is the sampled one the simulation runs, ``x+ = A x + B a``, ``a = K x``, broken at the plant
    input: ``L(z) = -K (zI - A)^{-1} B``, evaluated on ``n_frequencies`` frequencies up to ``pi / dt`` by
    :func:`control.disk_margins`. With several inputs the margin is the smallest loop-at-a-time one
    (python-control's multiloop bound needs slycot).

    Raises :class:`MarginsNotApplicable` (a ValueError) for a controller that is not an explicit law,
    a law that is not zero at the origin, or a linearised closed loop that is unstable.

    Parameters
    ----------
    controller : ExplicitController
        The law, linearised at the origin.
    plant : Plant
        The plant, linearised at the origin.
    skew : float, default=0.0
        Skew ``sigma`` of the disk (0: the balanced disk).
    n_frequencies : int, default=2000
        Number of frequencies the loop is evaluated on.

    Examples
    --------
    A scalar loop ``x+ = 0.9 x + a`` with ``a = -0.5 x``: ``L(z) = 0.5 / (z - 0.9)`` and ``|1 + L|`` is
    smallest at ``z = -1`` (``0.5 / 1.9`` away from ``-1``, so ``alpha = 1 - 0.5/1.9`` at skew 1):

    >>> import casadi as ca
    >>> from kncontrol import Plant
    >>> x, a = ca.SX.sym("x"), ca.SX.sym("a")
    >>> p = Plant.discrete(x, a, 0.9 * x + a, x_bounds=(-1, 1), a_bounds=(-1, 1))
    >>> law = ca.Function("law", [x], [-0.5 * x])
    >>> dm = disk_margin(law, p, skew=1.0)
    >>> round(dm.alpha, 6), round(1 - 0.5 / 1.9, 6)
    (0.736842, 0.736842)
    """
    from kncontrol.systems.plant import Plant

    if not isinstance(plant, Plant):
        raise TypeError(f"plant: expected a kncontrol.Plant; got {type(plant).__name__}")
    skew = float(skew)
    if not -1.0 <= skew <= 1.0:
        raise ValueError(f"skew: expected a number in [-1, 1]; got {skew!r}")
    check_positive(n_frequencies, "n_frequencies", integer=True)
    K = _law_gain(controller, plant.n_states, plant.n_actions)
    lin = plant.linearize()
    A, B, dt = lin.A, lin.B, lin.dt
    rho = float(np.max(np.abs(np.linalg.eigvals(A + B @ K))))
    if not rho < 1.0:
        raise MarginsNotApplicable(f"the linearised closed loop is unstable (spectral radius {rho:.4g} >= 1): "
                                   "its disk margin is 0")
    nyq = math.pi / dt
    omega = np.unique(np.concatenate([np.geomspace(1e-6 * nyq, nyq, n_frequencies // 2),
                                      np.linspace(0.0, nyq, n_frequencies - n_frequencies // 2)]))
    best = None
    for i in range(plant.n_actions):
        others = [j for j in range(plant.n_actions) if j != i]
        Ai = A + B[:, others] @ K[others] if others else A           # the other loops closed
        alpha, dgm, w = _siso_margin(Ai, B[:, [i]], K[[i]], dt, skew, omega)
        if best is None or alpha < best[0]:
            best = (alpha, dgm, w)
    alpha, dgm, w = best
    lo, hi, pm = disk_interval(alpha, skew)
    return DiskMargin(alpha=alpha, skew=skew, gain_min=lo, gain_max=hi, phase_margin_deg=pm,
                      gain_margin_db=dgm, frequency=w, channels=plant.n_actions,
                      method="siso" if plant.n_actions == 1 else "loop-at-a-time")


# ------------------------------------------------------------------ Monte Carlo
@dataclass(frozen=True, eq=False)
class RobustnessResult(Result):
    """What :func:`robustness` found.

    ``factors[k]`` scales the nominal parameters of plant ``k``; ``costs[k]`` is the geometric mean over the
    initial states of the orbit cost ``sum_{t=0}^{steps} x_t'Q x_t + a_t'R a_t`` on that plant (``inf`` if an
    orbit's cost is not finite); ``unstable[k]``: an orbit diverged (not finite) or ended outside the plant's
    state box; ``left_box[k]``: an orbit was outside the box at some step (it may have come back);
    ``failed_solves[k]``: failed solves the controller recorded on that plant (``None`` for a controller
    without solve statistics). Quantiles are ``numpy.quantile`` (linear) over the ``n`` plants.

    Parameters
    ----------
    perturb : float
        Half-width of the factors' range ``[1 - perturb, 1 + perturb]``.
    n : int
        Number of perturbed plants.
    seed : int
        Seed of the factors.
    steps : int
        Steps of each closed-loop orbit.
    nominal : tuple
        The nominal parameters.
    factors : ndarray
        Factors ``(n, n_parameters)`` of the perturbed plants.
    costs : ndarray
        Cost on each plant, ``(n,)`` (see above).
    unstable : ndarray
        ``(n,)`` booleans: an orbit diverged or ended outside the state box (see above).
    left_box : ndarray
        ``(n,)`` booleans: an orbit was outside the box at some step.
    failed_solves : ndarray or None
        Failed solves the controller recorded on each plant, ``(n,)``, or ``None``.
    nominal_cost : float
        Cost on the nominal plant.
    cost_median : float
        Median of ``costs``.
    cost_p90 : float
        90th percentile of ``costs``.
    cost_worst : float
        Largest of ``costs``.
    unstable_share : float
        Share of unstable plants.
    left_box_share : float
        Share of plants on which an orbit left the box.
    failed_solve_share : float or None
        Share of plants with a failed solve, or ``None``.
    disk_margin : DiskMargin or None, default=None
        The disk margin on the nominal plant, if computed.
    margin_note : str or None, default=None
        Why no disk margin was computed, if so.
    """

    perturb: float
    n: int
    seed: int
    steps: int
    nominal: tuple
    factors: np.ndarray = field(repr=False)
    costs: np.ndarray = field(repr=False)
    unstable: np.ndarray = field(repr=False)
    left_box: np.ndarray = field(repr=False)
    failed_solves: np.ndarray | None = field(repr=False)
    nominal_cost: float
    cost_median: float
    cost_p90: float
    cost_worst: float
    unstable_share: float
    left_box_share: float
    failed_solve_share: float | None
    disk_margin: DiskMargin | None = None
    margin_note: str | None = None

    # to_dict(): the summary numbers first, then the per-plant arrays (the factors are left out)
    _dict_fields = ("perturb", "n", "seed", "steps", "nominal", "nominal_cost", "cost_median", "cost_p90",
                    "cost_worst", "unstable_share", "left_box_share", "failed_solve_share", "disk_margin",
                    "margin_note", "costs", "unstable", "left_box", "failed_solves")
    _none_if_nonfinite = True

    def summary(self) -> str:
        fs = "" if self.failed_solve_share is None else f", failed solves on {self.failed_solve_share:.0%}"
        dm = self.disk_margin.summary() if self.disk_margin is not None else f"no disk margin ({self.margin_note})"
        return (f"{self.n} plants, parameters x U[{1 - self.perturb:g}, {1 + self.perturb:g}] (seed {self.seed}): "
                f"cost median {self.cost_median:.4g}, p90 {self.cost_p90:.4g}, worst {self.cost_worst:.4g} "
                f"(nominal {self.nominal_cost:.4g}); unstable on {self.unstable_share:.0%} (left the box on "
                f"{self.left_box_share:.0%}){fs}; {dm}")

def _solve_failures(ctrl) -> int:
    stats = ctrl.stats
    if isinstance(stats, ControllerStats):
        return int(stats.failures)
    return sum(1 for r in stats if not r.get("success", True))


def _solves(ctrl) -> bool:
    """Whether the controller solves an optimisation per call: a Controller (it keeps solve statistics)
    that is not an explicit law (an MPC)."""
    from kncontrol.policies.explicit import ExplicitController

    return isinstance(ctrl, Controller) and not isinstance(ctrl, ExplicitController)


def closed_loop(controller, plant, X0: np.ndarray, steps: int, Q: np.ndarray, R: np.ndarray):
    """``(orbit costs, unstable, left the box, failed solves)`` of ``controller`` on ``plant`` from ``X0``.

    An orbit is *unstable* if a state or its cost is not finite or its final state is outside the plant's
    state box; it *left the box* if a state was outside it at some step (an orbit started near the box's
    edge can overshoot it and come back on the nominal plant too).

    ``steps + 1`` controller calls per orbit (the orbit cost has its final action), as the comparison
    table runs them; a Controller is reset before each orbit."""
    protocol = isinstance(controller, Controller)
    failures = 0
    if protocol and not controller.supports_batch:
        S, U = [], []
        for x0 in X0:
            controller.reset()
            sim = plant.simulate(x0, controller, steps + 1, on_error="record", batch=False)
            S.append(sim.states[0, : steps + 1])
            U.append(sim.actions[0])
            failures += sim.failures + _solve_failures(controller)
        S, U = np.array(S), np.array(U)
    else:
        if protocol:
            controller.reset()
        sim = plant.simulate(X0, controller, steps + 1, on_error="record")
        S, U = sim.states[:, : steps + 1], sim.actions
        failures += sim.failures + (_solve_failures(controller) if protocol else 0)
    with np.errstate(all="ignore"):
        cost = np.einsum("oti,ij,otj->o", S, Q, S) + np.einsum("oti,ij,otj->o", U, R, U)
        box = plant.x_bounds
        inside = (S >= box[:, 0]) & (S <= box[:, 1])
    finite = np.isfinite(cost) & np.all(np.isfinite(S), axis=(1, 2))
    unstable = ~finite | ~np.all(inside[:, -1], axis=1)           # diverged, or ended outside the box
    left = ~finite | ~np.all(inside, axis=(1, 2))                # was outside the box at some step
    return cost, unstable, left, failures


def _geomean(c: np.ndarray) -> float:
    if not np.all(np.isfinite(c)) or np.any(c <= 0):
        return math.inf if np.any(~np.isfinite(c)) else float(np.mean(c))
    return float(np.exp(np.mean(np.log(c))))


def _quantile(c: np.ndarray, q: float) -> float:
    v = float(np.quantile(c, q))
    return math.inf if math.isnan(v) else v          # between two infinite costs


def robustness(controller, plant_factory, nominal, cost, x0, *, perturb: float = 0.1, n: int = 64, seed: int = 0,
               steps: int | None = None, skew: float = 0.0, margins: bool = True) -> RobustnessResult:
    """The controller on ``n`` plants whose parameters differ from the nominal ones.

    Parameters
    ----------
    controller : callable
        ``controller(x) -> a`` (a :class:`~kncontrol.Controller`, an explicit law, an MPC),
        designed on the nominal plant; it is not changed.
    plant_factory : callable
        ``plant_factory(theta) -> kncontrol.Plant``: the plant for a parameter vector (in the nominal plant's coordinates: its origin need not be an
        equilibrium of a perturbed plant).
    nominal : array_like, shape (n_params,)
        The nominal parameters (finite).
    cost : QuadraticCost
        Its ``Q`` and ``R`` weigh the orbits: ``sum_{t=0}^{steps} x_t'Q x_t + a_t'R a_t``.
    x0 : array_like, shape (n_orbits, n_states)
        The initial states (each plant runs every one).
    perturb : float in [0, 1), default=0.1
        Every parameter is scaled by its own factor uniform in ``[1 - perturb, 1 + perturb]``
        (``numpy.random.default_rng(seed).uniform(1 - perturb, 1 + perturb, (n, n_params))``).
    n : int >= 1, default=64
        Plants drawn.
    seed : int >= 0, default=0
        Seed of the parameter factors.
    steps : int or None, default=None
        Closed-loop steps per orbit (default: the cost's horizon).
    skew : float in [-1, 1], default=0.0
        The disk margin's skew (0: balanced).
    margins : bool, default=True
        Compute the disk margin of the nominal loop (explicit laws; others get a ``margin_note``).

    Returns
    -------
    RobustnessResult

    Examples
    --------
    A scalar plant ``x+ = theta x + a`` under ``a = -0.5 x``:

    >>> import casadi as ca
    >>> from kncontrol import Plant, QuadraticCost
    >>> def plant(theta):
    ...     x, a = ca.SX.sym("x"), ca.SX.sym("a")
    ...     return Plant.discrete(x, a, theta[0] * x + a, x_bounds=(-2, 2), a_bounds=(-1, 1))
    >>> x = ca.SX.sym("x")
    >>> law = ca.Function("law", [x], [-0.5 * x])
    >>> res = robustness(law, plant, [0.9], QuadraticCost.create(1, 1, horizon=20), [[1.0]], n=8)
    >>> res.unstable_share, res.failed_solve_share
    (0.0, None)

    The balanced disk margin of the nominal loop ``L = 0.5 / (z - 0.9)``: ``1 / max |S - 1/2|``, at
    ``z = -1``, is ``1.4 / 1.2``:

    >>> round(res.disk_margin.alpha, 6), round(1.4 / 1.2, 6)
    (1.166667, 1.166667)
    """
    from kncontrol.systems.cost import QuadraticCost
    from kncontrol.systems.plant import Plant

    if not callable(controller):
        raise TypeError(f"controller: expected a callable controller(x) -> a; got {type(controller).__name__}")
    if not callable(plant_factory):
        raise TypeError(f"plant_factory: expected a callable plant_factory(theta) -> Plant; "
                        f"got {type(plant_factory).__name__}")
    try:
        theta0 = np.asarray(nominal, dtype=float)
    except (TypeError, ValueError):
        raise TypeError(f"nominal: expected a 1-D array of finite parameters; got {nominal!r}") from None
    if theta0.ndim != 1 or theta0.size == 0 or not np.all(np.isfinite(theta0)):
        raise ValueError(f"nominal: expected a non-empty 1-D array of finite parameters; got {theta0.tolist()!r} "
                         f"(shape {theta0.shape})")
    if not isinstance(cost, QuadraticCost):
        raise TypeError(f"cost: expected a kncontrol.QuadraticCost; got {type(cost).__name__}")
    if isinstance(perturb, (bool, np.bool_)) or not isinstance(perturb, (int, float, np.floating, np.integer)):
        raise TypeError(f"perturb: expected a number in [0, 1); got {perturb!r}")
    perturb = float(perturb)
    if not 0.0 <= perturb < 1.0:
        raise ValueError(f"perturb: expected a number in [0, 1) (the relative spread of each parameter); "
                         f"got {perturb!r}")
    check_positive(n, "n", integer=True)
    check_positive(seed, "seed", strict=False, integer=True)
    steps = cost.horizon if steps is None else check_positive(steps, "steps", integer=True)
    if not isinstance(margins, (bool, np.bool_)):
        raise TypeError(f"margins: expected True or False; got {margins!r}")

    def build(theta):
        p = plant_factory(theta)
        if not isinstance(p, Plant):
            raise TypeError(f"plant_factory: expected it to return a kncontrol.Plant; got {type(p).__name__}")
        return p

    plant0 = build(theta0)
    cost.check_dims(plant0.n_states, plant0.n_actions, "cost")
    X0, _ = as_batch(x0, "x0", plant0.n_states, allow_1d_as="point")
    Q, R = np.asarray(cost.Q, float), np.asarray(cost.R, float)

    c0, _, _, _ = closed_loop(controller, plant0, X0, steps, Q, R)
    factors = np.random.default_rng(seed).uniform(1.0 - perturb, 1.0 + perturb, (n, theta0.size))
    costs, unstable, left, failed = np.empty(n), np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, int)
    for k in range(n):
        p = build(theta0 * factors[k])
        if (p.n_states, p.n_actions) != (plant0.n_states, plant0.n_actions):
            raise ValueError(f"plant_factory: plant {k} has {p.n_states} states and {p.n_actions} actions; the "
                             f"nominal one {plant0.n_states} and {plant0.n_actions}")
        c, bad, out, f = closed_loop(controller, p, X0, steps, Q, R)
        costs[k], unstable[k], left[k], failed[k] = _geomean(c), bool(np.any(bad)), bool(np.any(out)), f
    solves = _solves(controller)
    dm, note = None, None
    if margins:
        try:
            dm = disk_margin(controller, plant0, skew=skew)
        except MarginsNotApplicable as exc:
            note = str(exc)
    return RobustnessResult(
        perturb=perturb, n=int(n), seed=int(seed), steps=int(steps), nominal=tuple(float(t) for t in theta0),
        factors=factors, costs=costs, unstable=unstable, left_box=left, failed_solves=failed if solves else None,
        nominal_cost=_geomean(c0), cost_median=_quantile(costs, 0.5), cost_p90=_quantile(costs, 0.9),
        cost_worst=float(np.max(costs)), unstable_share=float(np.mean(unstable)), left_box_share=float(np.mean(left)),
        failed_solve_share=float(np.mean(failed > 0)) if solves else None, disk_margin=dm, margin_note=note)
