"""Quadratic accumulated costs for policy evaluation and comparison."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kncontrol._validation import as_array, check_positive

__all__ = ["QuadraticCost"]


def _psd(M, n: int, name: str) -> np.ndarray:
    if M is None:
        raise TypeError(f"{name} must be a number or an ({n}, {n}) array; got None")
    M = as_array(M, name, "a number or a square array")
    if M.ndim > 2:
        raise ValueError(f"{name} must have shape ({n}, {n}) (or be a scalar); got {M.ndim}-D shape {M.shape}")
    M = np.atleast_2d(M)
    if M.shape == (1, 1) and n > 1:
        M = M[0, 0] * np.eye(n)
    if M.shape != (n, n):
        raise ValueError(f"{name} must have shape ({n}, {n}); got {M.shape}")
    if not np.all(np.isfinite(M)):
        raise ValueError(f"{name} must be finite; got {M.tolist()}")
    if not np.allclose(M, M.T, atol=1e-12):
        raise ValueError(f"{name} must be symmetric; got {M.tolist()}")
    ev = np.linalg.eigvalsh(M)
    if ev.min() < -1e-12 * max(1.0, abs(ev).max()):
        raise ValueError(f"{name} must be positive semidefinite; its smallest eigenvalue is {ev.min():.3g}")
    return M


def _side(M) -> int:
    """The size of a square weight given to the direct constructor (a scalar counts as 1 x 1)."""
    try:
        shape = np.shape(M)
    except (TypeError, ValueError):     # ragged: _psd names the argument
        return 1
    return int(shape[0]) if len(shape) >= 1 and shape[0] > 0 else 1


@dataclass(frozen=True)
class QuadraticCost:
    """``sum_{t<horizon} discount^t (x_t'Q x_t + a_t'R a_t) + x_T'Qf x_T`` with ``T = horizon``.

    The terminal term is *not* discounted, as in the paper's eq. (cost-to-go).

    Parameters
    ----------
    Q : ndarray
        State weight, ``(n_states, n_states)``.
    R : ndarray
        Action weight, ``(n_actions, n_actions)``.
    Qf : ndarray
        Terminal state weight, ``(n_states, n_states)``.
    horizon : int
        Number of steps ``T``.
    discount : float, default=1.0
        Stage discount ``gamma``.

    Examples
    --------
    >>> c = QuadraticCost.create(n_states=2, n_actions=1, horizon=25, Qf=3.0)
    >>> c.Qf.tolist()
    [[3.0, 0.0], [0.0, 3.0]]
    """

    Q: np.ndarray
    R: np.ndarray
    Qf: np.ndarray
    horizon: int
    discount: float = 1.0

    @classmethod
    def create(cls, n_states: int, n_actions: int, Q=1.0, R=1.0, Qf=0.0, horizon: int = 25,
               discount: float = 1.0) -> "QuadraticCost":
        """Build with scalars standing for multiples of the identity; shapes and PSD are checked.

        Parameters
        ----------
        n_states : int
            Number of states.
        n_actions : int
            Number of actions.
        Q : float or array_like, default=1.0
            State weight (a scalar is that multiple of the identity).
        R : float or array_like, default=1.0
            Action weight (a scalar is that multiple of the identity).
        Qf : float or array_like, default=0.0
            Terminal weight (a scalar is that multiple of the identity).
        horizon : int, default=25
            Number of steps.
        discount : float, default=1.0
            Stage discount.

        Examples
        --------
        >>> c = QuadraticCost.create(n_states=2, n_actions=1, Q=[[2.0, 0.5], [0.5, 1.0]], R=0.1,
        ...                          horizon=5, discount=0.9)
        >>> c.R.tolist(), c.Qf.tolist(), c.horizon, c.discount
        ([[0.1]], [[0.0, 0.0], [0.0, 0.0]], 5, 0.9)
        >>> QuadraticCost.create(2, 1, Q=[[1.0, 2.0], [2.0, 1.0]])     # eigenvalues 3 and -1
        Traceback (most recent call last):
            ...
        ValueError: Q must be positive semidefinite; its smallest eigenvalue is -1
        """
        n_states = int(check_positive(n_states, "n_states", integer=True))
        n_actions = int(check_positive(n_actions, "n_actions", integer=True))
        return cls(_psd(Q, n_states, "Q"), _psd(R, n_actions, "R"), _psd(Qf, n_states, "Qf"),
                   horizon, discount)

    def __post_init__(self):
        # the direct constructor takes arrays: their sizes fix n_states and n_actions
        Q = _psd(self.Q, _side(self.Q), "Q")
        R = _psd(self.R, _side(self.R), "R")
        object.__setattr__(self, "Q", Q)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "Qf", _psd(self.Qf, Q.shape[0], "Qf"))
        object.__setattr__(self, "horizon", int(check_positive(self.horizon, "horizon", integer=True)))
        discount = check_positive(self.discount, "discount")
        if discount > 1:
            raise ValueError(f"discount must be in (0, 1]; got {discount}")
        object.__setattr__(self, "discount", float(discount))

    def first_steps(self, steps: int) -> "QuadraticCost":
        """The cost of the first ``steps`` steps: the same stage weights and discount, no terminal weight
        (the cost itself when ``steps`` reaches the horizon). What an orbit shorter than the horizon can be
        scored on.

        Parameters
        ----------
        steps : int
            Number of steps to keep.

        Examples
        --------
        >>> c = QuadraticCost.create(1, 1, Q=2.0, R=0.5, Qf=3.0, horizon=10)
        >>> s = c.first_steps(4)
        >>> s.horizon, s.Qf.tolist(), s.Q.tolist(), c.first_steps(12) is c
        (4, [[0.0]], [[2.0]], True)
        """
        steps = int(check_positive(steps, "steps", integer=True))
        if steps >= self.horizon:
            return self
        return type(self)(self.Q, self.R, np.zeros_like(self.Qf), steps, self.discount)

    @property
    def n_states(self) -> int:
        return self.Q.shape[0]

    @property
    def n_actions(self) -> int:
        return self.R.shape[0]

    def check_dims(self, n_states: int, n_actions: int, where: str = "cost") -> None:
        """Raise ``ValueError`` unless the cost is for ``n_states`` states and ``n_actions`` actions.

        Parameters
        ----------
        n_states : int
            Number of states of the model the cost is used with.
        n_actions : int
            Number of actions of that model.
        where : str, default="cost"
            Name of the cost in the message.
        """
        if (self.n_states, self.n_actions) != (n_states, n_actions):
            raise ValueError(
                f"{where}: the cost is for {self.n_states} states and {self.n_actions} actions; "
                f"the model has {n_states} states and {n_actions} actions")

    def weights(self) -> np.ndarray:
        """Stage weights ``discount^t`` for ``t = 0..horizon-1``.

        Examples
        --------
        >>> QuadraticCost.create(1, 1, horizon=4, discount=0.5).weights().tolist()
        [1.0, 0.5, 0.25, 0.125]
        >>> QuadraticCost.create(1, 1, horizon=3).weights().tolist()
        [1.0, 1.0, 1.0]
        """
        return self.discount ** np.arange(self.horizon)

    def of_trajectory(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Cost of trajectories ``states (..., horizon+1, n_states)``, ``actions (..., horizon, n_actions)``.

        Parameters
        ----------
        states : ndarray
            States ``(..., horizon + 1, n_states)``.
        actions : ndarray
            Actions ``(..., horizon, n_actions)``.

        Examples
        --------
        Against the sum written out, for a batch of three random trajectories:

        >>> c = QuadraticCost.create(2, 1, Q=[[2.0, 0.5], [0.5, 1.0]], R=0.1, Qf=3.0,
        ...                          horizon=4, discount=0.9)
        >>> rng = np.random.default_rng(0)
        >>> xs, us = rng.normal(size=(3, 5, 2)), rng.normal(size=(3, 4, 1))
        >>> hand = [sum(0.9 ** t * (x[t] @ c.Q @ x[t] + 0.1 * u[t, 0] ** 2) for t in range(4))
        ...         + 3.0 * x[4] @ x[4] for x, u in zip(xs, us)]
        >>> bool(np.allclose(c.of_trajectory(xs, us), hand))
        True

        A longer trajectory is cut at ``horizon`` (terminal cost at ``x_T``, ``T = horizon``):

        >>> c1 = QuadraticCost.create(1, 1, Qf=10.0, horizon=2)
        >>> float(c1.of_trajectory(np.array([[1.0], [2.0], [3.0], [4.0]]), np.ones((3, 1))))
        97.0
        """
        w = self.weights()
        xs = states[..., : self.horizon, :]
        stage = np.einsum("...ti,ij,...tj->...t", xs, self.Q, xs) + \
            np.einsum("...ti,ij,...tj->...t", actions[..., : self.horizon, :], self.R, actions[..., : self.horizon, :])
        xT = states[..., self.horizon, :]
        return stage @ w + np.einsum("...i,ij,...j->...", xT, self.Qf, xT)
