"""CasADi plant models: the true dynamics every method learns from or is tested on.

A :class:`Plant` holds one discrete-time map ``x+ = F(x, a)`` as a CasADi
Function. Continuous-time models are discretised with a zero-order hold over
``dt`` (fixed-step RK4 or CVODES). All numerical entry points are vectorised
over a batch of states, batch-major: ``(n, n_states)``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import casadi as ca
import numpy as np

from kncontrol._results import Result
from kncontrol.protocols import Controller
from kncontrol._validation import (
    SolverError,
    as_array,
    as_batch,
    as_box,
    check_finite,
    check_in_box,
    check_positive,
)

__all__ = ["Plant", "Linearization", "SimulationResult"]

_INTEGRATORS = ("rk4", "cvodes")


_ON_OUT_OF_BOUNDS = ("warn", "error", "ignore")


def _sym_vector(sym, name: str) -> ca.SX:
    """``sym`` if it is a column of distinct CasADi symbols (a valid Function input), else a named error."""
    if not isinstance(sym, (ca.SX, ca.MX)):
        raise TypeError(f"{name} must be a CasADi SX or MX column vector; got {type(sym).__name__}")
    if sym.shape[1] != 1:
        raise ValueError(f"{name} must be a column vector (n x 1); got shape {sym.shape}")
    if not sym.is_valid_input() or sum(s.numel() for s in ca.symvar(sym)) != sym.numel():
        raise ValueError(f"{name} must be a column of distinct CasADi symbols (such as ca.SX.sym({name!r}, n)); "
                         f"got the expression {sym}")
    return sym


def _check_symbols(expr, name: str, x, a) -> None:
    """Refuse an expression of another CasADi type than ``x`` and ``a``, or in symbols other than theirs."""
    if type(expr) is not type(x) or type(a) is not type(x):
        raise TypeError(f"{name}, x and a must all be CasADi SX, or all MX; got {name} "
                        f"{type(expr).__name__}, x {type(x).__name__}, a {type(a).__name__}")
    inputs = ca.symvar(ca.vertcat(x, a))
    if sum(s.numel() for s in inputs) != x.numel() + a.numel():
        raise ValueError(f"x and a must not share symbols; got x = {x}, a = {a}")
    free = [s for s in ca.symvar(expr) if not any(ca.is_equal(s, t) for t in inputs)]
    if free:
        raise ValueError(f"{name} must be an expression in x and a only; it also depends on the free symbol(s) "
                         f"{[str(s) for s in free]} (x = {x}, a = {a})")


def _check_on_out_of_bounds(value) -> str:
    if not isinstance(value, str) or value not in _ON_OUT_OF_BOUNDS:
        raise ValueError(f"on_out_of_bounds must be one of {_ON_OUT_OF_BOUNDS}; got {value!r}")
    return value


def _rk4_map(x, a, rhs_fun: ca.Function, dt: float, substeps: int):
    h = dt / substeps
    xk = x
    for _ in range(substeps):
        k1 = rhs_fun(xk, a)
        k2 = rhs_fun(xk + h / 2 * k1, a)
        k3 = rhs_fun(xk + h / 2 * k2, a)
        k4 = rhs_fun(xk + h * k3, a)
        xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return xk


@dataclass(frozen=True)
class Linearization(Result):
    """Jacobians of a plant at its equilibrium (the origin).

    ``A``, ``B`` are the discrete-time Jacobians of ``F``; ``Ac``, ``Bc`` the
    continuous-time ones (``None`` for a discrete plant).

    Parameters
    ----------
    A : ndarray
        Discrete-time Jacobian ``dF/dx``, shape ``(n_states, n_states)``.
    B : ndarray
        Discrete-time Jacobian ``dF/da``, shape ``(n_states, n_actions)``.
    dt : float
        Sampling time.
    Ac : ndarray or None, default=None
        Continuous-time Jacobian ``d rhs/dx`` (``None`` for a discrete plant).
    Bc : ndarray or None, default=None
        Continuous-time Jacobian ``d rhs/da`` (``None`` for a discrete plant).
    """

    A: np.ndarray
    B: np.ndarray
    dt: float
    Ac: np.ndarray | None = None
    Bc: np.ndarray | None = None

    def summary(self) -> str:
        """The discrete Jacobians' spectral radius and, where known, the continuous eigenvalues' real parts."""
        rho = float(np.max(np.abs(np.linalg.eigvals(self.A))))
        text = f"discrete (dt = {self.dt:g}): A {self.A.shape}, B {self.B.shape}, spectral radius of A {rho:.4g}"
        if self.Ac is not None:
            text += f"; continuous: max Re(eig(Ac)) {float(np.max(np.linalg.eigvals(self.Ac).real)):.4g}"
        return text

    def to_statespace(self, kind: str = "discrete"):
        """Return a python-control ``StateSpace`` with full state output.

        ``kind="discrete"`` (sampling time ``dt``) or ``"continuous"``.

        Parameters
        ----------
        kind : str, default="discrete"
            ``"discrete"`` or ``"continuous"``.

        Examples
        --------
        A harmonic oscillator: the continuous system is ``(Ac, Bc)`` itself,
        the discrete one the RK4 map, which agrees with ``expm(Ac dt)``:

        >>> import casadi as ca
        >>> import scipy.linalg as sla
        >>> x, a = ca.SX.sym("x", 2), ca.SX.sym("a")
        >>> p = Plant.continuous(x, a, ca.vertcat(x[1], -x[0] + a), dt=0.1,
        ...                      x_bounds=[(-1, 1), (-1, 1)], a_bounds=(-1, 1))
        >>> lin = p.linearize()
        >>> sc, sd = lin.to_statespace("continuous"), lin.to_statespace()
        >>> np.asarray(sc.A).tolist(), np.asarray(sc.B).ravel().tolist(), sd.dt
        ([[0.0, 1.0], [-1.0, 0.0]], [0.0, 1.0], 0.1)
        >>> bool(np.allclose(sd.A, sla.expm(0.1 * np.asarray(sc.A)), atol=1e-6))
        True
        """
        import control

        n = self.A.shape[0]
        C, D = np.eye(n), np.zeros((n, self.B.shape[1]))
        if kind == "discrete":
            return control.ss(self.A, self.B, C, D, self.dt)
        if kind == "continuous":
            if self.Ac is None:
                raise ValueError("kind='continuous' needs a continuous-time plant; this one is discrete")
            return control.ss(self.Ac, self.Bc, C, D)
        raise ValueError(f"kind must be 'discrete' or 'continuous'; got {kind!r}")


@dataclass(frozen=True, eq=False)
class SimulationResult(Result):
    """Closed-loop trajectories of a plant under one controller.

    Attributes
    ----------
    states : ndarray, shape (n_orbits, steps + 1, n_states)
        The states of each orbit.
    actions : ndarray, shape (n_orbits, steps, n_actions)
        The actions of each orbit.
    compute_times : ndarray, shape (n_orbits, steps)
        Wall time of each controller call, in seconds.
    dt : float
        Sampling time.
    failures : int, default=0
        Controller calls that raised (only with ``on_error="record"``).
    messages : list, default=list()
        The messages of failed controller calls.
    """

    states: np.ndarray
    actions: np.ndarray
    compute_times: np.ndarray
    dt: float
    failures: int = 0
    messages: list = field(default_factory=list)

    @property
    def n_orbits(self) -> int:
        return self.states.shape[0]

    def summary(self) -> str:
        """Orbits, steps, the identity-weight cost per orbit, time per controller call and failures."""
        J = self.total_cost()
        t = self.compute_times
        return (f"{self.n_orbits} orbits x {self.steps} steps (dt = {self.dt:g}); cost (identity weights) "
                f"median {float(np.median(J)):.4g}, max {float(np.max(J)):.4g}; controller call median "
                f"{1e6 * float(np.median(t)) if t.size else float('nan'):.3g} us; {self.failures} failures")

    @property
    def steps(self) -> int:
        return self.actions.shape[1]

    def stage_costs(self, Q=None, R=None) -> np.ndarray:
        """Stage costs ``x_t'Q x_t + a_t'R a_t`` for ``t = 0..steps-1``; shape (n_orbits, steps).

        Parameters
        ----------
        Q : float, array_like or None, default=None
            State weight (``None``: the identity).
        R : float, array_like or None, default=None
            Action weight (``None``: the identity).

        Examples
        --------
        >>> rng = np.random.default_rng(0)
        >>> res = SimulationResult(rng.normal(size=(2, 4, 2)), rng.normal(size=(2, 3, 1)),
        ...                        np.zeros((2, 3)), dt=0.1)
        >>> Q, R = np.diag([1.0, 2.0]), 0.5
        >>> hand = [[res.states[o, t] @ Q @ res.states[o, t] + R * res.actions[o, t, 0] ** 2
        ...          for t in range(3)] for o in range(2)]
        >>> bool(np.allclose(res.stage_costs(Q, R), hand))
        True
        >>> res.stage_costs().shape     # identity weights by default
        (2, 3)
        """
        nx, na = self.states.shape[2], self.actions.shape[2]
        Q = np.eye(nx) if Q is None else np.atleast_2d(np.asarray(Q, float))
        R = np.eye(na) if R is None else np.atleast_2d(np.asarray(R, float))
        xs = self.states[:, :-1]
        return np.einsum("oti,ij,otj->ot", xs, Q, xs) + np.einsum("oti,ij,otj->ot", self.actions, R, self.actions)

    def total_cost(self, Q=None, R=None, Qf=None, include_final_stage: bool = False) -> np.ndarray:
        """Accumulated cost per orbit.

        ``Qf`` adds ``x_T' Qf x_T``. ``include_final_stage=True`` adds the
        state part of the stage cost at ``t = steps`` (the paper's table sums
        ``t = 0..50`` with 50 steps; the final action is the controller's
        answer at ``x_T``, added by :func:`comparisons.compare` itself).

        Parameters
        ----------
        Q : float, array_like or None, default=None
            State weight (``None``: the identity).
        R : float, array_like or None, default=None
            Action weight (``None``: the identity).
        Qf : float, array_like or None, default=None
            Terminal state weight (``None``: no terminal term).
        include_final_stage : bool, default=False
            Add the state part of the stage cost at ``t = steps``.

        Examples
        --------
        One orbit of two steps, by hand: stages ``1 + 1`` and ``4 + 0``, final
        state ``x_T = 3``.

        >>> res = SimulationResult(np.array([[[1.0], [2.0], [3.0]]]), np.array([[[1.0], [0.0]]]),
        ...                        np.zeros((1, 2)), dt=1.0)
        >>> res.total_cost().tolist()
        [6.0]
        >>> res.total_cost(Qf=10.0).tolist(), res.total_cost(include_final_stage=True).tolist()
        ([96.0], [15.0])
        """
        c = self.stage_costs(Q, R).sum(axis=1)
        xT = self.states[:, -1]
        nx = xT.shape[1]
        if include_final_stage:
            Qm = np.eye(nx) if Q is None else np.atleast_2d(np.asarray(Q, float))
            c = c + np.einsum("oi,ij,oj->o", xT, Qm, xT)
        if Qf is not None:
            Qf = np.atleast_2d(np.asarray(Qf, float))
            c = c + np.einsum("oi,ij,oj->o", xT, Qf, xT)
        return c


class Plant:
    """A discrete-time plant ``x+ = F(x, a)`` with its state and action boxes.

    Build one with :meth:`continuous` or :meth:`discrete`. The equilibrium
    is at the origin: a plant with ``F(0, 0) != 0`` is rejected unless another
    equilibrium is declared, which is then shifted to the origin.

    Parameters
    ----------
    F : casadi.Function
        The discrete-time map ``x+ = F(x, a)``.
    dt : float
        Sampling time.
    x_bounds : array_like, shape (n_states, 2)
        State box, one ``(low, high)`` row per state.
    a_bounds : array_like, shape (n_actions, 2)
        Action box, one ``(low, high)`` row per action.
    name : str
        Name of the plant.
    rhs : casadi.Function or None, default=None
        The continuous-time vector field, if ``F`` discretises one.
    integrator : str or None, default=None
        The integrator of ``F`` (``"rk4"``, ...), if ``F`` discretises ``rhs``.
    substeps : int, default=1
        Integrator substeps per sampling interval.
    equilibrium : tuple or None, default=None
        ``(x_eq, a_eq)``: the equilibrium that was shifted to the origin, if any.
    on_out_of_bounds : str, default="warn"
        What :meth:`step` does with states outside ``x_bounds``: ``"warn"``, ``"error"`` or ``"ignore"``.
    source : str, default=""
        Where the model comes from (a reference), for the record.

    Examples
    --------
    >>> import casadi as ca
    >>> x, a = ca.SX.sym("x"), ca.SX.sym("a")
    >>> p = Plant.continuous(x, a, -x + a, dt=0.1, x_bounds=(-1, 1), a_bounds=(-1, 1))
    >>> p.n_states, p.n_actions
    (1, 1)
    >>> float(p.step([0.5], [0.0])[0])  # exp(-0.1) * 0.5 to RK4 accuracy
    0.452418...
    """

    def __init__(self, F: ca.Function, *, dt: float, x_bounds, a_bounds, name: str,
                 rhs: ca.Function | None = None, integrator: str | None = None,
                 substeps: int = 1, equilibrium=None, on_out_of_bounds: str = "warn",
                 source: str = ""):
        self.F = F
        self.n_states = int(F.size1_in(0))
        self.n_actions = int(F.size1_in(1))
        self.dt = float(dt)
        self.x_bounds = as_box(x_bounds, "x_bounds", self.n_states)
        self.a_bounds = as_box(a_bounds, "a_bounds", self.n_actions)
        self.name = str(name)
        self.rhs = rhs
        self.integrator = integrator
        self.substeps = substeps
        self.equilibrium = equilibrium
        self.on_out_of_bounds = _check_on_out_of_bounds(on_out_of_bounds)
        self.source = source
        self._maps: dict[int, ca.Function] = {}

    # ------------------------------------------------------------------ build
    @classmethod
    def continuous(cls, x, a, rhs, dt, x_bounds, a_bounds, *, name: str = "plant",
                   integrator: str = "rk4", substeps: int = 1, equilibrium=None,
                   tol: float = 1e-9, on_out_of_bounds: str = "warn", source: str = "") -> "Plant":
        """Zero-order-hold discretisation of ``dx/dt = rhs(x, a)`` over ``dt``.

        Parameters
        ----------
        x : casadi.SX
            Column vector of the state symbols.
        a : casadi.SX
            Column vector of the action symbols.
        rhs : casadi.SX
            Expression of the vector field, same size as ``x``.
        dt : float
            Sampling time (> 0).
        x_bounds : array_like
            State box: a sequence of ``(low, high)`` pairs (a single pair for 1-D).
        a_bounds : array_like
            Action box, as ``x_bounds``.
        name : str, default="plant"
            Name of the plant.
        integrator : str, default="rk4"
            ``"rk4"`` (fixed step, ``substeps`` per ``dt``) or ``"cvodes"``.
        substeps : int, default=1
            Integrator substeps per sampling interval.
        equilibrium : tuple or None, default=None
            ``(x_eq, a_eq)`` to shift to the origin; the boxes
            are given in the original coordinates and shifted with it.
        tol : float, default=1e-09
            Largest accepted ``|rhs(x_eq, a_eq)|`` at the equilibrium (a number >= 0).
        on_out_of_bounds : str, default="warn"
            ``"warn"``, ``"error"`` or ``"ignore"``: what :meth:`step`
            does with a state outside ``x_bounds``.
        source : str, default=""
            Where the model comes from (a reference), for the record.

        Examples
        --------
        A pendulum with RK4 substeps, against ``scipy.integrate.solve_ivp``:

        >>> import casadi as ca
        >>> from scipy.integrate import solve_ivp
        >>> x, a = ca.SX.sym("x", 2), ca.SX.sym("a")
        >>> p = Plant.continuous(x, a, ca.vertcat(x[1], -ca.sin(x[0]) + a), dt=0.2,
        ...                      x_bounds=[(-1, 1), (-1, 1)], a_bounds=(-1, 1), substeps=4)
        >>> ref = solve_ivp(lambda t, z: [z[1], -np.sin(z[0]) + 0.5], (0.0, 0.2), [0.3, -0.2],
        ...                 rtol=1e-12, atol=1e-12).y[:, -1]
        >>> bool(np.allclose(p.step([0.3, -0.2], [0.5]), ref, atol=1e-8))
        True

        An equilibrium elsewhere is shifted to the origin, boxes with it:

        >>> q = Plant.continuous(x[:1], a, 1 - x[0] + a, dt=0.1, x_bounds=(0, 2), a_bounds=(-1, 1),
        ...                      equilibrium=([1.0], [0.0]))
        >>> q.x_bounds.tolist(), float(q.step([0.0], [0.0])[0])
        ([[-1.0, 1.0]], 0.0)
        """
        x, a = _sym_vector(x, "x"), _sym_vector(a, "a")
        rhs = ca.vec(rhs) if isinstance(rhs, (ca.SX, ca.MX)) else None
        if rhs is None:
            raise TypeError("rhs must be a CasADi expression in x and a")
        if rhs.shape[0] != x.shape[0]:
            raise ValueError(f"rhs must have {x.shape[0]} rows like x; got {rhs.shape[0]}")
        _check_symbols(rhs, "rhs", x, a)
        dt = check_positive(dt, "dt")
        tol = check_positive(tol, "tol", strict=False)
        _check_on_out_of_bounds(on_out_of_bounds)
        check_positive(substeps, "substeps", integer=True)
        if integrator not in _INTEGRATORS:
            raise ValueError(f"integrator must be one of {_INTEGRATORS}; got {integrator!r}")
        x_bounds = as_box(x_bounds, "x_bounds", x.shape[0])
        a_bounds = as_box(a_bounds, "a_bounds", a.shape[0])
        rhs_fun = ca.Function("rhs_raw", [x, a], [rhs])
        x_eq, a_eq = cls._resolve_equilibrium(
            lambda xe, ae: np.asarray(rhs_fun(xe, ae)).ravel(), x.shape[0], a.shape[0],
            equilibrium, tol, "rhs(0, 0)")
        xs, as_ = ca.SX.sym("x", x.shape[0]), ca.SX.sym("a", a.shape[0])
        shifted_rhs = rhs_fun(xs + x_eq, as_ + a_eq)
        rhs_shift = ca.Function("rhs", [xs, as_], [shifted_rhs], ["x", "a"], ["dxdt"])
        if integrator == "rk4":
            x_next = _rk4_map(xs, as_, rhs_shift, dt, substeps)
            F = ca.Function("F", [xs, as_], [x_next], ["x", "a"], ["x_next"])
        else:
            dae = {"x": xs, "p": as_, "ode": shifted_rhs}
            opts = {"abstol": 1e-12, "reltol": 1e-12}
            integ = ca.integrator("F_cvodes", "cvodes", dae, 0.0, dt, opts)
            xm, am = ca.MX.sym("x", x.shape[0]), ca.MX.sym("a", a.shape[0])
            F = ca.Function("F", [xm, am], [integ(x0=xm, p=am)["xf"]], ["x", "a"], ["x_next"])
        return cls(F, dt=dt, x_bounds=x_bounds - x_eq[:, None], a_bounds=a_bounds - a_eq[:, None],
                   name=name, rhs=rhs_shift, integrator=integrator, substeps=substeps,
                   equilibrium=(x_eq, a_eq), on_out_of_bounds=on_out_of_bounds, source=source)

    @classmethod
    def discrete(cls, x, a, x_next, x_bounds, a_bounds, *, name: str = "plant", dt: float = 1.0,
                 equilibrium=None, tol: float = 1e-9, on_out_of_bounds: str = "warn",
                 source: str = "") -> "Plant":
        """A discrete-time plant ``x+ = x_next(x, a)`` from CasADi symbols.

        Parameters
        ----------
        x : casadi.SX
            Column vector of the state symbols.
        a : casadi.SX
            Column vector of the action symbols.
        x_next : casadi.SX
            Expression of the successor state, same size as ``x``.
        x_bounds : array_like
            Sequence of ``(low, high)`` pairs (a single pair for 1-D).
        a_bounds : array_like
            Action box, as ``x_bounds``.
        name : str, default="plant"
            Name of the plant.
        dt : float, default=1.0
            Sampling time.
        equilibrium : tuple or None, default=None
            ``(x_eq, a_eq)`` to shift to the origin, as in :meth:`continuous`.
        tol : float, default=1e-09
            Largest accepted ``|x_next(x_eq, a_eq) - x_eq|`` at the equilibrium.
        on_out_of_bounds : str, default="warn"
            ``"warn"``, ``"error"`` or ``"ignore"``, for states outside ``x_bounds``.
        source : str, default=""
            Where the model comes from (a reference), for the record.

        Examples
        --------
        The tank of ``models.tank`` against its formula in numpy:

        >>> import casadi as ca
        >>> x, a = ca.SX.sym("x"), ca.SX.sym("a")
        >>> p = Plant.discrete(x, a, x + 0.2 - (11 + 7 * (1 + 0.05 ** a)) ** -0.5,
        ...                    x_bounds=(-2, 2), a_bounds=(-1, 1), dt=2.0)
        >>> X, A = np.array([[-1.5], [0.5], [1.8]]), np.array([[0.3], [-1.0], [1.0]])
        >>> bool(np.allclose(p.step(X, A), X + 0.2 - (11 + 7 * (1 + 0.05 ** A)) ** -0.5))
        True

        ``x+ = x/2 + a + 1`` has its equilibrium at ``x = 2``; shifted, it is ``x+ = x/2 + a``:

        >>> q = Plant.discrete(x, a, 0.5 * x + a + 1, x_bounds=(0, 4), a_bounds=(-1, 1),
        ...                    equilibrium=(2.0, 0.0))
        >>> q.x_bounds.tolist(), q.step([0.5], [0.25]).tolist()
        ([[-2.0, 2.0]], [0.5])
        """
        x, a = _sym_vector(x, "x"), _sym_vector(a, "a")
        if not isinstance(x_next, (ca.SX, ca.MX)):
            raise TypeError("x_next must be a CasADi expression in x and a")
        x_next = ca.vec(x_next)
        if x_next.shape[0] != x.shape[0]:
            raise ValueError(f"x_next must have {x.shape[0]} rows like x; got {x_next.shape[0]}")
        _check_symbols(x_next, "x_next", x, a)
        dt = check_positive(dt, "dt")
        tol = check_positive(tol, "tol", strict=False)
        _check_on_out_of_bounds(on_out_of_bounds)
        x_bounds = as_box(x_bounds, "x_bounds", x.shape[0])
        a_bounds = as_box(a_bounds, "a_bounds", a.shape[0])
        raw = ca.Function("F_raw", [x, a], [x_next])
        x_eq, a_eq = cls._resolve_equilibrium(
            lambda xe, ae: np.asarray(raw(xe, ae)).ravel() - xe, x.shape[0], a.shape[0],
            equilibrium, tol, "F(0, 0) - 0")
        xs, as_ = ca.SX.sym("x", x.shape[0]), ca.SX.sym("a", a.shape[0])
        F = ca.Function("F", [xs, as_], [raw(xs + x_eq, as_ + a_eq) - x_eq], ["x", "a"], ["x_next"])
        return cls(F, dt=dt, x_bounds=x_bounds - x_eq[:, None], a_bounds=a_bounds - a_eq[:, None],
                   name=name, equilibrium=(x_eq, a_eq), on_out_of_bounds=on_out_of_bounds,
                   source=source)

    @staticmethod
    def _resolve_equilibrium(residual, nx, na, equilibrium, tol, what):
        if equilibrium is None:
            x_eq, a_eq = np.zeros(nx), np.zeros(na)
        else:
            try:
                x_eq, a_eq = equilibrium
            except (TypeError, ValueError) as exc:
                raise TypeError("equilibrium must be a pair (x_eq, a_eq)") from exc
            x_eq = np.atleast_1d(as_array(x_eq, "equilibrium x_eq")).ravel()
            a_eq = np.atleast_1d(as_array(a_eq, "equilibrium a_eq")).ravel()
            if x_eq.shape != (nx,) or a_eq.shape != (na,):
                raise ValueError(
                    f"equilibrium must be (x_eq of length {nx}, a_eq of length {na}); "
                    f"got lengths ({x_eq.size}, {a_eq.size})")
            check_finite(np.concatenate([x_eq, a_eq]), "equilibrium")
        res = residual(x_eq, a_eq)
        if not np.all(np.isfinite(res)) or np.max(np.abs(res)) > tol:
            where = "the origin" if equilibrium is None else f"the declared equilibrium {x_eq.tolist()}, {a_eq.tolist()}"
            raise ValueError(
                f"the plant has no equilibrium at {where}: {what} = {res.tolist()} (tolerance {tol}). "
                "Declare equilibrium=(x_eq, a_eq) to shift another equilibrium to the origin.")
        return x_eq, a_eq

    # ------------------------------------------------------------ evaluation
    def _mapped(self, n: int) -> ca.Function:
        f = self._maps.get(n)
        if f is None:
            if len(self._maps) > 32:
                self._maps.clear()
            f = self.F.map(n, "serial") if n > 1 else self.F
            self._maps[n] = f
        return f

    def check_states(self, x: np.ndarray, name: str = "x", on_violation: str | None = None) -> None:
        """Check states against ``x_bounds``, per ``on_out_of_bounds`` (warn/error/ignore).

        Parameters
        ----------
        x : ndarray
            States, one per row.
        name : str, default="x"
            Name of the argument in messages.
        on_violation : str or None, default=None
            ``"warn"``, ``"error"`` or ``"ignore"``; ``None`` uses ``on_out_of_bounds``.

        Examples
        --------
        >>> from models import tank
        >>> p = tank.plant()                       # X = [-2, 2]
        >>> p.check_states(np.array([[-2.0], [1.5]]), on_violation="error") is None
        True
        >>> p.check_states(np.array([[0.0], [2.5]]), on_violation="error")
        Traceback (most recent call last):
            ...
        ValueError: x has 1 of 2 rows outside the box [[-2.0, 2.0]]; first offending row 1: [2.5]
        """
        check_in_box(x, self.x_bounds, name, on_violation or self.on_out_of_bounds)

    def step(self, x, a) -> np.ndarray:
        """Successor states ``F(x, a)`` for a batch.

        ``x`` has shape ``(n, n_states)`` or ``(n_states,)``; ``a`` has shape
        ``(n, n_actions)``, ``(n,)`` (one action each) or ``(n_actions,)``.
        Returns an array of the same rank as ``x``.

        Parameters
        ----------
        x : array_like, shape (n, n_states) or (n_states,)
            States.
        a : array_like, shape (n, n_actions), (n,) or (n_actions,)
            Actions.

        Examples
        --------
        The CSTR (RK4, 4 substeps) against a hand-written RK4 with the same
        substeps, and a batch against single calls:

        >>> from models import cstr
        >>> p = cstr.plant()
        >>> def rhs(z, u):
        ...     r = 9 * (1 + z[0]) / (4 * (3 + 2 * z[0]))
        ...     return np.array([(3 - z[0]) / 4 - r + (3 - z[0]) / 4 * u,
        ...                      -3 * (1 + z[1]) / 4 + r - (1 + z[1]) / 4 * u])
        >>> z, u, h = np.array([0.2, -0.1]), 0.5, 0.2 / 4
        >>> for _ in range(4):
        ...     k1 = rhs(z, u)
        ...     k2 = rhs(z + h / 2 * k1, u)
        ...     k3 = rhs(z + h / 2 * k2, u)
        ...     k4 = rhs(z + h * k3, u)
        ...     z = z + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        >>> bool(np.allclose(p.step([0.2, -0.1], [0.5]), z, rtol=1e-12, atol=1e-14))
        True
        >>> X, A = np.array([[0.2, -0.1], [-0.1, 0.05]]), np.array([0.5, -1.0])
        >>> bool(np.allclose(p.step(X, A), [p.step(X[0], A[:1]), p.step(X[1], A[1:])]))
        True
        """
        X, single = as_batch(x, "x", self.n_states, allow_1d_as="point")
        A, _ = as_batch(a, "a", self.n_actions)
        if A.shape[0] == 1 and X.shape[0] > 1:
            A = np.repeat(A, X.shape[0], axis=0)
        if A.shape[0] != X.shape[0]:
            raise ValueError(f"x and a must have the same number of rows; got {X.shape[0]} and {A.shape[0]}")
        self.check_states(X)
        try:
            Y = np.asarray(self._mapped(X.shape[0])(X.T, A.T)).reshape(self.n_states, -1).T
        except RuntimeError as exc:  # CasADi integrator failure
            raise SolverError(f"{self.name}: integration of F(x, a) failed: {exc}") from exc
        return Y[0] if single else Y

    def linearize(self) -> Linearization:
        """Jacobians at the origin, discrete (``A``, ``B``) and, if available, continuous.

        Examples
        --------
        Against central finite differences of :meth:`step`:

        >>> from models import cstr
        >>> p = cstr.plant()
        >>> lin, h = p.linearize(), 1e-6
        >>> A_fd = np.column_stack([(p.step(h * e, [0.0]) - p.step(-h * e, [0.0])) / (2 * h)
        ...                         for e in np.eye(2)])
        >>> B_fd = (p.step([0.0, 0.0], [h]) - p.step([0.0, 0.0], [-h])) / (2 * h)
        >>> bool(np.allclose(lin.A, A_fd, atol=1e-8)), bool(np.allclose(lin.B[:, 0], B_fd, atol=1e-8))
        (True, True)
        >>> lin.Bc.ravel().tolist()               # f1(0) = [3/4, -1/4]
        [0.75, -0.25]
        """
        xs, as_ = ca.SX.sym("x", self.n_states), ca.SX.sym("a", self.n_actions)
        z = [np.zeros(self.n_states), np.zeros(self.n_actions)]
        if self.integrator == "cvodes":
            xm, am = ca.MX.sym("x", self.n_states), ca.MX.sym("a", self.n_actions)
            out = self.F(xm, am)
            jac = ca.Function("lin_jac", [xm, am], [ca.jacobian(out, xm), ca.jacobian(out, am)])
        else:
            out = self.F(xs, as_)
            jac = ca.Function("lin_jac", [xs, as_], [ca.jacobian(out, xs), ca.jacobian(out, as_)])
        A, B = (np.asarray(m, float) for m in jac(*z))
        Ac = Bc = None
        if self.rhs is not None:
            out = self.rhs(xs, as_)
            jc = ca.Function("lin_jac_c", [xs, as_], [ca.jacobian(out, xs), ca.jacobian(out, as_)])
            Ac, Bc = (np.asarray(m, float) for m in jc(*z))
        return Linearization(A=A, B=B, dt=self.dt, Ac=Ac, Bc=Bc)

    def clip_actions(self, a) -> np.ndarray:
        """Saturate actions to ``a_bounds`` (componentwise): the one clipping rule of the toolbox.

        :meth:`simulate`, :func:`~kncontrol.sample_snapshots` and
        :func:`~kncontrol.data.snapshots.sample_trajectories` all apply it (``clip=True``).
        ``a`` has shape ``(..., n_actions)`` (or ``(n,)`` or a scalar for one action); a new
        float array of the same shape comes back.

        Parameters
        ----------
        a : array_like
            Actions.

        Examples
        --------
        >>> from models import cstr
        >>> cstr.plant().clip_actions(np.array([[1.5], [-0.25], [-3.0]])).tolist()
        [[1.0], [-0.25], [-1.0]]
        >>> cstr.plant().clip_actions(np.zeros((2, 3)))
        Traceback (most recent call last):
            ...
        ValueError: a must have 1 action(s) in its last axis; got shape (2, 3)
        """
        A = np.asarray(a, dtype=float)
        if A.shape[-1:] != (self.n_actions,) and not (self.n_actions == 1 and A.ndim <= 1):
            raise ValueError(f"a must have {self.n_actions} action(s) in its last axis; got shape {A.shape}")
        if A.ndim == 0:
            return np.clip(A, self.a_bounds[0, 0], self.a_bounds[0, 1])
        return np.clip(A, self.a_bounds[:, 0], self.a_bounds[:, 1])

    def simulate(self, x0, controller: Callable, steps: int, *, clip: bool = True,
                 on_error: str = "raise", batch: bool | None = None) -> SimulationResult:
        """Run one or many initial states in closed loop with ``controller(x) -> a``.

        Parameters
        ----------
        x0 : array_like, shape (n_states,) or (n_orbits, n_states)
            Initial state(s).
        controller : callable
            A :class:`~kncontrol.Controller`, or any callable mapping a state
            ``(n_states,)`` to an action. A Controller whose ``supports_batch`` is True is
            called once per step on the whole batch of orbits; a plain callable once per orbit.
        steps : int
            Number of steps.
        clip : bool, default=True
            Saturate actions to ``a_bounds`` before applying them.
        on_error : str, default="raise"
            ``"raise"`` or ``"record"`` (hold the previous action,
            count a failure and go on).
        batch : bool or None, default=None
            Call ``controller`` once per step on all orbits (``True``), or once per orbit and step (``False``); ``None`` decides from the controller.

        Examples
        --------
        A saturated linear feedback on the CSTR against a hand-written loop
        of :meth:`step` and :meth:`clip_actions`:

        >>> from models import cstr
        >>> p = cstr.plant()
        >>> K = np.array([-4.0, 4.0])
        >>> res = p.simulate([[0.2, -0.1], [-0.2, 0.2]], lambda x: K @ x, steps=5)
        >>> res.states.shape, res.actions.shape, res.failures
        ((2, 6, 2), (2, 5, 1), 0)
        >>> x = np.array([-0.2, 0.2])
        >>> for t in range(5):
        ...     x = p.step(x, p.clip_actions(np.array([K @ x])))
        >>> bool(np.allclose(res.states[1, -1], x)), float(res.actions[1, 0, 0])   # 1.6 saturated
        (True, 1.0)
        """
        X0, _ = as_batch(x0, "x0", self.n_states, allow_1d_as="point")
        check_positive(steps, "steps", integer=True)
        if on_error not in ("raise", "record"):
            raise ValueError(f"on_error must be 'raise' or 'record'; got {on_error!r}")
        if not callable(controller):
            raise TypeError(f"controller must be callable as controller(x) -> a; got {type(controller).__name__}")
        self.check_states(X0, "x0")
        if batch is None:
            batch = isinstance(controller, Controller) and bool(controller.supports_batch)
        n = X0.shape[0]
        states = np.empty((n, steps + 1, self.n_states))
        actions = np.zeros((n, steps, self.n_actions))
        times = np.zeros((n, steps))
        states[:, 0] = X0
        failures, messages = 0, []
        prev = np.zeros((n, self.n_actions))
        for t in range(steps):
            xt = states[:, t]
            if batch:
                t0 = time.perf_counter()
                raw = controller(xt)
                times[:, t] = (time.perf_counter() - t0) / n
                at = np.asarray(raw, float).reshape(n, self.n_actions)
            else:
                at = np.empty((n, self.n_actions))
                for i in range(n):
                    xi = xt[i]
                    t1 = None
                    t0 = time.perf_counter()
                    try:
                        raw = controller(xi)
                        t1 = time.perf_counter()          # the controller's own time, not this loop's
                        at[i] = np.asarray(raw, float).reshape(self.n_actions)
                        if not np.all(np.isfinite(at[i])):
                            raise SolverError(f"controller returned a non-finite action {at[i].tolist()}")
                    except Exception as exc:  # noqa: BLE001 - recorded on request
                        if on_error == "raise":
                            raise
                        failures += 1
                        messages.append(f"orbit {i}, step {t}: {type(exc).__name__}: {exc}")
                        at[i] = prev[i]
                    times[i, t] = (time.perf_counter() if t1 is None else t1) - t0
            if clip:
                at = self.clip_actions(at)
            actions[:, t] = at
            prev = at
            with np.errstate(all="ignore"):
                states[:, t + 1] = self.step_unchecked(xt, at)
        return SimulationResult(states, actions, times, self.dt, failures, messages)

    def step_unchecked(self, X: np.ndarray, A: np.ndarray) -> np.ndarray:
        """:meth:`step` without input checks, for inner loops on validated arrays.

        Parameters
        ----------
        X : ndarray
            Validated states, ``(n, n_states)``.
        A : ndarray
            Validated actions, ``(n, n_actions)``.
        """
        return np.asarray(self._mapped(X.shape[0])(X.T, A.T)).reshape(self.n_states, -1).T

    def to_do_mpc(self):
        """A set-up ``do_mpc.model.Model`` of this plant (continuous if possible).

        States are named ``x`` and inputs ``a``, both vectors.
        """
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import do_mpc
        kind = "continuous" if self.rhs is not None else "discrete"
        model = do_mpc.model.Model(kind, "SX")
        x = model.set_variable("_x", "x", shape=(self.n_states, 1))
        a = model.set_variable("_u", "a", shape=(self.n_actions, 1))
        expr = self.rhs(x, a) if kind == "continuous" else self.F(x, a)
        model.set_rhs("x", expr)
        model.setup()
        return model

    def __repr__(self) -> str:
        kind = f"continuous, {self.integrator} x{self.substeps}" if self.rhs is not None else "discrete"
        return (f"Plant({self.name!r}, n_states={self.n_states}, n_actions={self.n_actions}, "
                f"dt={self.dt}, {kind})")
