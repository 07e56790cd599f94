"""What a receding-horizon controller remembers between calls: the last plan, its age, an override.

:class:`WarmStart` is the explicit warm-start state of an
:class:`~kncontrol.control.mpc_base.MPCController`: the states and actions
of the last successful solve, how many calls ago it was computed, and an
optional guess that replaces it for one solve (how
:meth:`NonlinearMPC.plan <kncontrol.control.nmpc.NonlinearMPC.plan>` starts
from a given guess without touching the closed loop). Solver back ends
receive it as an argument instead of reading the controller's internals.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["WarmStart"]


@dataclass
class WarmStart:
    """The last successful plan, its age and an optional override.

    Attributes
    ----------
    states : ndarray, shape (N + 1, n_states), or None, default=None
        Predicted states of the last successful plan (``None`` if the solver
        gave none, or before the first success).
    actions : ndarray, shape (N, n_actions), or None, default=None
        Its actions.
    age : int, default=0
        Calls since it was computed: 0 right after a successful solve, one
        more after each failed one.
    override : tuple or None, default=None
        ``(states, actions)``: a guess that replaces the plan for the next solve.

    Examples
    --------
    >>> ws = WarmStart()
    >>> ws.has_plan(5)
    False
    >>> ws.store(np.zeros((6, 2)), np.arange(5.0)[:, None])
    >>> ws.has_plan(5), ws.shift, float(ws.next_action()[0])
    (True, 1, 1.0)
    >>> ws.miss(); ws.miss()
    >>> ws.age, ws.shift, float(ws.next_action()[0])
    (2, 3, 3.0)
    >>> ws.miss(); ws.miss()
    >>> ws.has_plan(5), ws.next_action() is None     # used up
    (False, True)
    """

    states: np.ndarray | None = None
    actions: np.ndarray | None = None
    age: int = 0
    override: tuple | None = None

    @property
    def shift(self) -> int:
        """How many steps the plan must move to start at the current call (``age + 1``)."""
        return self.age + 1

    def has_plan(self, horizon: int) -> bool:
        """Whether a plan exists and still has actions after shifting it by :attr:`shift`.

        Parameters
        ----------
        horizon : int
            The horizon ``N``.
        """
        return self.actions is not None and self.shift < int(horizon)

    def next_action(self) -> np.ndarray | None:
        """The plan's action for the current call (a copy), or ``None`` once the plan is used up."""
        if self.actions is None or self.shift >= self.actions.shape[0]:
            return None
        return self.actions[self.shift].copy()

    def store(self, states, actions) -> None:
        """Remember a successful solve (age 0).

        Parameters
        ----------
        states : ndarray
            The plan's states ``(N + 1, n_states)``.
        actions : ndarray
            The plan's actions ``(N, n_actions)``.
        """
        self.actions = np.asarray(actions, float)
        self.states = None if states is None else np.asarray(states, float)
        self.age = 0

    def miss(self) -> None:
        """One more call without a successful solve: the plan ages by one step."""
        self.age += 1

    def clear(self) -> None:
        """Forget the plan and any override."""
        self.states = self.actions = self.override = None
        self.age = 0
