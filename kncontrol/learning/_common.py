"""Helpers shared by the two operators' prediction and evaluation code (public names, private module)."""
from __future__ import annotations

import warnings

import numpy as np

from kncontrol._deprecation import resolve_alias
from kncontrol._validation import check_positive, find_stack_level

__all__ = ["ACTION_COST_READINGS", "EVALUATE_METHODS", "FORMULATIONS", "METHOD_ALIASES", "RELIFT_BLOCK",
           "accumulate_cost", "check_steps", "report_non_finite", "resolve_batch_size", "resolve_method", "values_of"]

ACTION_COST_READINGS = ("observable", "plugin")
# rows (policy x state pairs x data points) per block of the batched relift
RELIFT_BLOCK = 1 << 18
FORMULATIONS = ("auto", "lifted", "relift")
# evaluate(method=...) of both operators: "batched" (the batched exact recursion), "reference" (the plain
# per-policy recursion, slow) or "auto"; older names kept as deprecated aliases (they warn)
EVALUATE_METHODS = ("auto", "batched", "reference")
METHOD_ALIASES = {"reduced": "batched", "dense": "reference", "exact": "batched", "loop": "reference"}


def resolve_method(method) -> str:
    """``method`` of ``evaluate`` in its canonical name, or a ``ValueError`` naming the choices.

    An old name (``METHOD_ALIASES``) gives the new one with a ``FutureWarning`` naming both.
    """
    name = resolve_alias(method, METHOD_ALIASES, "method", stacklevel=find_stack_level())   # the user's call
    if name not in EVALUATE_METHODS:
        raise ValueError(f"method must be one of {EVALUATE_METHODS} (aliases {sorted(METHOD_ALIASES)}); "
                         f"got {method!r}")
    return name


def resolve_batch_size(batch_size, default: int) -> int:
    """``batch_size`` of ``evaluate``: ``None`` means the estimator's own block size."""
    if batch_size is None:
        return default
    return int(check_positive(batch_size, "batch_size", integer=True))



def values_of(g, Y: np.ndarray) -> np.ndarray:
    """Values of an observable (numpy callable or CasADi Function) on the rows of ``Y``: ``(m, p)``."""
    import casadi as ca

    if isinstance(g, ca.Function):
        out = np.asarray(g.map(Y.shape[0])(Y.T))
        return out.reshape(-1, Y.shape[0]).T
    if not callable(g):
        raise TypeError(f"g must be a callable g(states) -> values or a CasADi Function; got {type(g).__name__}")
    vals = np.asarray(g(Y), dtype=float)
    if vals.ndim == 1:
        vals = vals[:, None]
    if vals.shape[0] != Y.shape[0]:
        raise ValueError(f"g must return one row per state: expected {Y.shape[0]} rows, got shape {vals.shape}")
    return vals



def report_non_finite(J: np.ndarray, formulation: str, owner: str = "KoopmanNemytskii") -> np.ndarray:
    """Warn (:class:`~kncontrol.NonFiniteCostWarning`) when predicted costs overflowed; the values stay as they are."""
    from kncontrol.exceptions import NonFiniteCostWarning

    bad = int(np.count_nonzero(~np.isfinite(J)))
    if bad:
        warnings.warn(f"{owner}.evaluate: {bad} of {J.size} predicted costs are not finite (the {formulation} "
                      "prediction overflowed); synthesize leaves such candidates out and counts them",
                      NonFiniteCostWarning, stacklevel=find_stack_level())
    return J


def check_steps(steps) -> int:
    return int(check_positive(steps, "steps", integer=True))


def accumulate_cost(cost, family, Vc, X0, Xhat, Ahat, action_cost):
    """Cost from predicted states ``Xhat (n_p, T, n_x0, n_x)`` for ``t = 1..T`` and
    observable actions ``Ahat (n_p, T-1, n_x0, n_a)`` for ``t = 1..T-1``.

    Shared by the closed-loop and input–state ``evaluate`` implementations.
    """
    n_p, T = Xhat.shape[0], cost.horizon
    w = cost.weights()
    A0 = family.outer_unchecked(X0, Vc)                                  # (n_p, n_x0, n_a)
    if action_cost == "plugin" and T > 1:
        Xs = Xhat[:, : T - 1].reshape(-1, Xhat.shape[-1])
        Vs = np.repeat(Vc, (T - 1) * X0.shape[0], axis=0)
        Ahat = family.eval_unchecked(Xs, Vs).reshape(n_p, T - 1, X0.shape[0], -1)
    q0 = np.einsum("ni,ij,nj->n", X0, cost.Q, X0)[None, :]
    r0 = np.einsum("pni,ij,pnj->pn", A0, cost.R, A0)
    total = w[0] * (q0 + r0)
    if T > 1:
        xs = Xhat[:, : T - 1]
        stage = np.einsum("ptni,ij,ptnj->ptn", xs, cost.Q, xs) + \
            np.einsum("ptni,ij,ptnj->ptn", Ahat, cost.R, Ahat)
        total = total + np.einsum("t,ptn->pn", w[1:], stage)
    xT = Xhat[:, T - 1]
    return total + np.einsum("pni,ij,pnj->pn", xT, cost.Qf, xT)
