"""A learned one-step model as a :class:`~kncontrol.protocols.PredictionModel`.

:class:`SurrogateModel` is a mixin for :class:`~kncontrol.InputStateKoopman`
(any fitted input–state kernel EDMD model with ``C_``, ``X_``, ``W_`` and
its kernels): it adds the members an MPC predicts with, so that
:class:`~kncontrol.control.mpc_base.MPCController` takes the learned model
exactly as it takes a :class:`~kncontrol.Plant`:

- ``n_states``, ``n_actions`` (``NotFittedError`` before ``fit``);
- ``x_bounds``, ``a_bounds``: the sampling box of the training data
  (``x_bounds_``, ``a_bounds_``);
- ``dt``: the sampling time, ``1.0`` unless ``dt_`` is set;
- ``step(x, a)``: the one-step surrogate
  ``x_hat+ = C (k_X(x) ∘ k_A(a))``, the same operations as
  :meth:`~kncontrol.InputStateKoopman.to_casadi`;
- ``linearize()``: the :class:`~kncontrol.Linearization` of that surrogate
  at the origin (the equilibrium), from the analytic kernel derivatives.
"""
from __future__ import annotations

import numpy as np

from kncontrol.kernels.derivatives import kernel_derivatives
from kncontrol.systems.plant import Linearization

__all__ = ["SurrogateModel"]


class SurrogateModel:
    """Mixin: the :class:`~kncontrol.protocols.PredictionModel` members of a fitted input–state model.

    The host class provides the fitted attributes of
    :class:`~kncontrol.InputStateKoopman` (``n_states_``, ``n_inputs_``,
    ``x_bounds_``, ``a_bounds_``, ``C_``, ``X_``, ``W_``,
    ``state_kernel_``, ``input_kernel_``) and its checks.

    Examples
    --------
    >>> from kncontrol import InputStateKoopman, sample_open_loop
    >>> from kncontrol.protocols import PredictionModel
    >>> from kncontrol.kernels import RadialKernel
    >>> from models import cstr
    >>> model = InputStateKoopman(state_kernel=RadialKernel(k=2), scales="sparsity", regularization=1e-8).fit(
    ...     sample_open_loop(cstr.plant(), 200, method="sobol", seed=0))
    >>> isinstance(model, PredictionModel), model.n_states, model.n_actions, model.dt
    (True, 2, 1, 1.0)
    >>> x, a = np.array([0.1, -0.2]), np.array([0.3])
    >>> bool(np.allclose(model.step(x, a), np.asarray(model.to_casadi()(x, a)).ravel(), rtol=1e-12, atol=1e-15))
    True
    >>> model.a_bounds.tolist(), model.linearize().A.shape
    ([[-1.0, 1.0]], (2, 2))
    """

    #: sampling time of the learned map; the snapshots carry none, so 1.0 unless set
    dt_: float = 1.0

    @property
    def n_states(self) -> int:
        """State dimension (``NotFittedError`` before ``fit``)."""
        self._check_fitted()
        return int(self.n_states_)

    @property
    def n_actions(self) -> int:
        """Action dimension (``NotFittedError`` before ``fit``)."""
        self._check_fitted()
        return int(self.n_inputs_)

    @property
    def x_bounds(self) -> np.ndarray:
        """State box of the training data, ``(n_states, 2)``."""
        self._check_fitted()
        return self.x_bounds_

    @property
    def a_bounds(self) -> np.ndarray:
        """Action box of the training data, ``(n_actions, 2)``."""
        self._check_fitted()
        return self.a_bounds_

    @property
    def dt(self) -> float:
        """Sampling time (``dt_``; 1.0 unless set)."""
        return float(self.dt_)

    def step(self, x, a) -> np.ndarray:
        """One-step prediction ``C (k_X(x) ∘ k_A(a))`` for paired rows (a single ``a`` is broadcast).

        ``x`` is ``(n, n_states)`` or ``(n_states,)``; the result has the rank of ``x``.

        Parameters
        ----------
        x : array_like, shape (n, n_states) or (n_states,)
            States.
        a : array_like, shape (n, n_actions) or (n_actions,)
            Actions, one per state or one for all.
        """
        self._check_fitted()
        X, single = self._state_batch(x)
        A = self._input_batch(a, X.shape[0], "a")
        features = self._features(X, A)
        if hasattr(features, "tocsr"):                    # solver="sparse": a CSR feature matrix
            out = features @ self.C_.T
            return out[0] if single else out
        if single:
            return features[0] @ self.C_.T                # (the dense products as before, bit for bit)
        return features @ self.C_.T

    def linearize(self) -> Linearization:
        """Jacobians ``A = dF/dx``, ``B = dF/da`` of the surrogate at the origin.

        ``A = C (k_A(0) ∘ dk_X(0))`` and ``B = C (k_X(0) ∘ dk_A(0))`` with
        the analytic kernel gradients. For a linear–radial state kernel
        ``k_X(0) = 0``, so ``B`` is exactly zero.

        Examples
        --------
        Against central differences of :meth:`step`:

        >>> from kncontrol import InputStateKoopman, sample_open_loop
        >>> from models import cstr
        >>> model = InputStateKoopman(scales="sparsity", regularization=1e-8).fit(
        ...     sample_open_loop(cstr.plant(), 200, method="sobol", seed=0))
        >>> lin, h = model.linearize(), 1e-6
        >>> A_fd = np.column_stack([(model.step(h * e, [0.0]) - model.step(-h * e, [0.0])) / (2 * h)
        ...                         for e in np.eye(2)])
        >>> bool(np.allclose(lin.A, A_fd, atol=1e-7)), lin.B.tolist()     # linear-radial: B = 0
        (True, [[0.0], [0.0]])
        """
        nx, na = self.n_states, self.n_actions
        kx, dkx = kernel_derivatives(self.state_kernel_, self.X_, np.zeros((1, nx)))
        ka, dka = kernel_derivatives(self.input_kernel_, self.W_, np.zeros((1, na)))
        A = self.C_ @ (ka[:, 0, None] * dkx[:, 0, :])
        B = self.C_ @ (kx[:, 0, None] * dka[:, 0, :])
        return Linearization(A=A, B=B, dt=self.dt)
