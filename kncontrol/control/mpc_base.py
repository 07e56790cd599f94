"""What every receding-horizon controller shares: :class:`MPCController` and :class:`SolveOutcome`.

:class:`MPCController` is the base class of every MPC. It predicts with any
:class:`~kncontrol.protocols.PredictionModel` (the true
:class:`~kncontrol.Plant` or a learned surrogate), validates the cost and
the horizon, times every call, records it in a
:class:`~kncontrol.protocols.ControllerStats`, and replaces the action of a
failed solve by a fallback (the shifted previous plan, then the LQR action)
instead of raising. Subclasses fill one hook, :meth:`MPCController._solve`,
which returns a :class:`SolveOutcome`. It implements
:class:`~kncontrol.protocols.Controller`.

Conventions: the horizon is ``N``; the plan holds states ``x_0..x_N``
(shape ``(N + 1, n_states)``) and actions ``a_0..a_{N-1}`` (shape
``(N, n_actions)``); the objective is
``sum_{k<N} d^k (x_k'Q x_k + a_k'R a_k) + x_N'Qf x_N`` with ``d`` the cost's
discount (the terminal term is not discounted, as in :class:`QuadraticCost`).
"""
from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from kncontrol._validation import as_batch, as_box
from kncontrol.control.checks import check_prediction_model, describe_model, resolve_cost
from kncontrol.control.lqr import lqr_gain
from kncontrol.control.warm_start import WarmStart
from kncontrol.policies.stats import SolveStats

__all__ = ["FALLBACKS", "MPCController", "SolveOutcome"]

FALLBACKS = ("shift", "lqr", "zero")


@dataclass
class SolveOutcome:
    """What one solve returns to :class:`MPCController`.

    ``states`` ``(N + 1, n_states)`` and ``actions`` ``(N, n_actions)`` are the
    optimal plan (``None`` if unavailable); ``success`` is the solver's own
    verdict; ``status`` its message; ``objective`` the optimal value.

    Parameters
    ----------
    actions : ndarray or None
        The optimal actions ``(N, n_actions)``, or ``None``.
    states : ndarray or None, default=None
        The optimal states ``(N + 1, n_states)``, or ``None``.
    success : bool, default=True
        The solver's verdict.
    status : str, default="ok"
        The solver's message.
    iterations : int, default=0
        Solver iterations.
    objective : float, default=nan
        The optimal value.
    solver_time_s : float, default=nan
        Solver seconds.
    extra : dict, default=dict()
        Back-end specific items.
    """

    actions: np.ndarray | None
    states: np.ndarray | None = None
    success: bool = True
    status: str = "ok"
    iterations: int = 0
    objective: float = float("nan")
    solver_time_s: float = float("nan")
    extra: dict = field(default_factory=dict)


class MPCController:
    """Base class of the receding-horizon controllers: ``mpc(x) -> a`` with statistics.

    Parameters
    ----------
    model : PredictionModel
        What the controller predicts with: a :class:`~kncontrol.Plant` or a
        learned surrogate (``n_states``, ``n_actions``, ``x_bounds``,
        ``a_bounds``, ``step``, ``linearize``).
    cost : QuadraticCost
        Stage weights ``Q``, ``R`` (``R`` positive definite), terminal ``Qf``
        and discount.
    horizon : int or None, default=None
        Overrides ``cost.horizon``.
    fallback : {"shift", "lqr", "zero"}, default="shift"
        Action used when a solve fails. ``"shift"`` takes the next action of
        the last successful plan and, once that plan is used up (or if there
        is none), the discrete LQR action ``-K x`` (``Q``, ``R`` of the cost,
        on ``model.linearize()``), clipped to the action box. ``"lqr"`` always
        takes the LQR action; ``"zero"`` the zero action.
    name : str, default="mpc"
        Name of the controller.
    a_bounds : array_like, shape (n_actions, 2), or None, default=None
        The action box; default ``model.a_bounds``.

    Attributes
    ----------
    stats : ControllerStats
        One record per call: ``time_s`` (wall time of the call),
        ``solver_time_s``, ``iterations``, ``status``, ``success``,
        ``objective``, ``fallback`` (``None`` or which fallback was used)
        and ``message`` (the exception text, if one was caught).
    last_plan : WarmStart
        The last successful plan and its age (the warm start).
    supports_batch : False
        MPC controllers are called one state at a time.

    Notes
    -----
    A failed solve is recorded, never raised: a comparison over many orbits
    must not die on one bad step. Bad *input* (a state of the wrong shape,
    NaN) still raises ``ValueError``.
    Subclasses implement ``_solve(x) -> SolveOutcome`` and may override
    ``_reset_solver()``; :meth:`shifted_guess` / :meth:`cold_guess` give
    warm and cold starts, rolled out with :meth:`model_step`
    (``model.step``; subclasses may use a faster form of the same map).
    """

    supports_batch = False

    def __init__(self, model, cost, horizon=None, *, fallback: str = "shift", name: str = "mpc",
                 a_bounds=None):
        self.model = check_prediction_model(model)
        self.cost = resolve_cost(cost, model, horizon)
        self.horizon = self.cost.horizon
        if fallback not in FALLBACKS:
            raise ValueError(f"fallback must be one of {FALLBACKS}; got {fallback!r}")
        self.fallback = fallback
        self.name = str(name)
        self.n_states, self.n_actions = int(model.n_states), int(model.n_actions)
        box = model.a_bounds if a_bounds is None else a_bounds
        self.a_bounds = as_box(box, "a_bounds", self.n_actions)
        self.stats = SolveStats()
        self.last_plan = WarmStart()
        self._K = None
        self.lqr_note = None          # why the LQR gain was replaced, if it was

    # ---------------------------------------------------------- interface
    def __call__(self, x) -> np.ndarray:
        """The action for one state ``(n_states,)``, shape ``(n_actions,)``.

        Parameters
        ----------
        x : array_like, shape (n_states,)
            The current state.
        """
        X, single = as_batch(x, "x", self.n_states, allow_1d_as="point")
        if not single:
            raise ValueError(f"x must be one state of shape ({self.n_states},): {type(self).__name__} "
                             f"solves one state at a time (supports_batch = False); got shape {np.shape(x)}")
        x = X[0]
        t0 = time.perf_counter()
        rec = {"success": False, "status": "", "iterations": 0, "objective": float("nan"),
               "solver_time_s": float("nan"), "message": ""}
        try:
            out = self._solve(x)
            rec.update(success=bool(out.success), status=str(out.status), iterations=int(out.iterations),
                       objective=float(out.objective), solver_time_s=float(out.solver_time_s))
            rec.update(out.extra)
            a = None if out.actions is None else np.asarray(out.actions, float).reshape(-1, self.n_actions)
            if out.success and (a is None or not np.all(np.isfinite(a))):
                rec.update(success=False, status=f"{out.status} (non-finite plan)")
        except Exception as exc:  # noqa: BLE001 - recorded, see Notes
            out, a = None, None
            rec.update(success=False, status="exception", message=f"{type(exc).__name__}: {exc}")
        fallback = None
        if rec["success"]:
            self.last_plan.store(out.states, a)
            action = a[0].copy()
        else:
            action, fallback = self._fallback_action(x)
            self.last_plan.miss()
        self.stats.record(time_s=time.perf_counter() - t0, fallback=fallback, **rec)
        return action

    def reset(self) -> None:
        """Forget the warm start and the statistics (call before each new orbit)."""
        self.stats.clear()
        self.last_plan.clear()
        self._reset_solver()

    @property
    def failures(self) -> int:
        """Number of calls whose solve failed (and used the fallback): ``stats.failures``."""
        return self.stats.failures

    def summary(self) -> str:
        """A readable account of the calls since the last reset: steps, failures, times, statuses.

        The numbers are in :attr:`stats` (``stats.to_dict()``).
        """
        statuses = Counter(r["status"] for r in self.stats)
        text = f"{self.name} ({type(self).__name__}, horizon {self.horizon}): {self.stats}"
        if statuses:
            text += "; statuses: " + ", ".join(f"{k or '?'} {v}" for k, v in statuses.most_common())
        return text

    # ------------------------------------------------------------ helpers
    @property
    def lqr_gain(self) -> np.ndarray:
        """Discrete LQR gain ``K`` (``a = -K x``) for the cost's ``Q``, ``R`` on the model's linearisation."""
        if self._K is None:
            self._K = lqr_gain(self.model, self.cost.Q, self.cost.R, kind="discrete")[0]
        return self._K

    def clip_actions(self, a) -> np.ndarray:
        """Saturate actions to the controller's action box (componentwise).

        Parameters
        ----------
        a : array_like
            Actions.
        """
        return np.clip(np.asarray(a, float), self.a_bounds[:, 0], self.a_bounds[:, 1])

    def lqr_action(self, x: np.ndarray) -> np.ndarray:
        """``clip(-K x)`` to the action box; zero if the linearisation has no LQR solution.

        Parameters
        ----------
        x : ndarray
            The state.
        """
        try:
            K = self.lqr_gain
        except Exception:  # noqa: BLE001 - e.g. an unstabilisable linearisation
            return np.zeros(self.n_actions)
        return self.clip_actions(-(K @ x))

    def _fallback_action(self, x: np.ndarray):
        if self.fallback == "zero":
            return np.zeros(self.n_actions), "zero"
        if self.fallback == "shift":
            a = self.last_plan.next_action()
            if a is not None:
                return a, "shift"
        return self.lqr_action(x), "lqr"

    def lqr_rollout(self, x: np.ndarray, steps: int):
        """States ``(steps + 1, n_states)`` and actions ``(steps, n_actions)`` of the clipped LQR loop.

        Parameters
        ----------
        x : ndarray
            The initial state.
        steps : int
            Number of steps.
        """
        xs = np.empty((steps + 1, self.n_states))
        us = np.empty((steps, self.n_actions))
        xs[0] = x
        for k in range(steps):
            us[k] = self.lqr_action(xs[k])
            xs[k + 1] = self.model_step(xs[k], us[k])
            if not np.all(np.isfinite(xs[k + 1])):
                xs[k + 1:] = xs[k]
                us[k:] = 0.0
                break
        return xs, us

    def model_step(self, x: np.ndarray, a: np.ndarray) -> np.ndarray:
        """One step of the prediction model ``model.step(x, a)`` (NaN if the evaluation fails).

        Parameters
        ----------
        x : ndarray
            State.
        a : ndarray
            Action.
        """
        try:
            with np.errstate(all="ignore"):
                return np.asarray(self.model.step(x, a), float).reshape(self.n_states)
        except Exception:  # noqa: BLE001 - e.g. an integrator failure: let the caller see NaN
            return np.full(self.n_states, np.nan)

    def has_plan(self) -> bool:
        """Whether the last successful plan still has actions for the current call."""
        return self.last_plan.has_plan(self.horizon)

    def shifted_guess(self, x: np.ndarray, warm: WarmStart | None = None):
        """Warm start: the last successful plan shifted to now, padded with the LQR loop.

        Returns ``(states (N + 1, n_states), actions (N, n_actions), shift)``
        with ``states[0] = x`` (the measurement), or ``None`` without a usable
        plan. ``shift`` is how many steps the plan was moved. ``warm``
        defaults to :attr:`last_plan`.

        Parameters
        ----------
        x : ndarray
            The current state.
        warm : WarmStart or None, default=None
            The warm start to shift (default :attr:`last_plan`).
        """
        warm = self.last_plan if warm is None else warm
        if not warm.has_plan(self.horizon):
            return None
        s = warm.shift
        N = self.horizon
        acts = warm.actions[s:]
        if warm.states is not None:
            sts = warm.states[s:]
        else:  # roll the remaining actions out from x
            sts = np.empty((acts.shape[0] + 1, self.n_states))
            sts[0] = x
            for k in range(acts.shape[0]):
                sts[k + 1] = self.model_step(sts[k], acts[k])
        pad_x, pad_a = self.lqr_rollout(sts[-1], N - acts.shape[0])
        states = np.vstack([sts, pad_x[1:]])
        actions = np.vstack([acts, pad_a])
        states[0] = x
        return states, actions, s

    def cold_guess(self, x: np.ndarray, kind: str):
        """Initial guess without a plan: ``"lqr"`` (the LQR loop) or ``"zero"`` (``x_k = x``, ``a = 0``).

        Parameters
        ----------
        x : ndarray
            The current state.
        kind : str
            ``"lqr"`` or ``"zero"``.
        """
        if kind == "lqr":
            return self.lqr_rollout(x, self.horizon)
        return np.tile(x, (self.horizon + 1, 1)), np.zeros((self.horizon, self.n_actions))

    # -------------------------------------------------------------- hooks
    def _solve(self, x: np.ndarray) -> SolveOutcome:  # pragma: no cover - abstract
        raise NotImplementedError

    def _reset_solver(self) -> None:
        """Subclass hook: drop solver-side warm-start data."""

    def __repr__(self) -> str:
        return (f"{type(self).__name__}({self.name!r}, model={describe_model(self.model)!r}, "
                f"horizon={self.horizon}, steps so far={len(self.stats)})")
