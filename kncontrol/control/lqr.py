"""LQR on the linearisation at the origin, as an explicit linear controller.

``kind="continuous"`` solves the continuous-time Riccati equation for
``(Ac, Bc)`` and the cost ``int (x'Qx + a'Ra) dt`` — the paper's LQR, whose
gain is then applied to the sampled plant (zero-order hold). For the CSTR
with ``Q = I``, ``R = 1`` it is ``a = -0.546 x1 + 0.050 x2``.
``kind="discrete"`` solves the discrete Riccati equation for ``(A, B)`` and
the cost ``sum_t (x_t'Q x_t + a_t'R a_t)``: the infinite-horizon optimum of
the sampled linearisation.
"""
from __future__ import annotations

import numpy as np

from kncontrol.control.checks import check_prediction_model, check_weights, describe_model

__all__ = ["lqr", "lqr_gain"]

_KINDS = ("continuous", "discrete")


def lqr_gain(plant, Q=1.0, R=1.0, kind: str = "continuous"):
    """LQR gain of the plant's linearisation.

    Parameters
    ----------
    plant : Plant or PredictionModel
        Anything with ``linearize()`` (a learned surrogate too, for
        ``kind="discrete"``).
    Q : array_like or float, default=1.0
        State weight, ``(n_states, n_states)`` symmetric PSD (a scalar means ``Q * I``).
    R : array_like or float, default=1.0
        Action weight, ``(n_actions, n_actions)`` symmetric positive definite.
    kind : {"continuous", "discrete"}, default="continuous"
        Continuous-time Riccati on ``(Ac, Bc)`` or the discrete-time one on ``(A, B)``.

    Returns
    -------
    K : ndarray, shape (n_actions, n_states)
        The law is ``a = -K x``.
    S : ndarray, shape (n_states, n_states)
        Riccati solution (cost-to-go ``x'Sx``).
    E : ndarray
        Closed-loop eigenvalues of the linearisation (continuous-time
        eigenvalues for ``kind="continuous"``).

    Examples
    --------
    >>> from models import cstr
    >>> K, S, E = lqr_gain(cstr.plant(), Q=1.0, R=1.0)
    >>> np.round(-K, 3)
    array([[-0.546,  0.05 ]])
    """
    import control

    plant = check_prediction_model(plant)
    if kind not in _KINDS:
        raise ValueError(f"kind must be one of {_KINDS}; got {kind!r}")
    Q, R = check_weights(Q, R, plant.n_states, plant.n_actions)
    lin = plant.linearize()
    if kind == "continuous":
        if lin.Ac is None:
            raise ValueError(f"kind='continuous' needs a continuous-time plant; {describe_model(plant)!r} is "
                             "discrete (use kind='discrete')")
        A, B, solve = lin.Ac, lin.Bc, control.lqr
    else:
        A, B, solve = lin.A, lin.B, control.dlqr
    try:
        K, S, E = solve(A, B, Q, R)
    except Exception as exc:  # noqa: BLE001 - python-control raises several types
        raise ValueError(f"the {kind} LQR problem of {describe_model(plant)!r} has no stabilising solution "
                         f"(is (A, B) stabilisable and (A, Q) detectable?): {exc}") from exc
    return np.asarray(K, float), np.asarray(S, float), np.asarray(E)


def lqr(plant, Q=1.0, R=1.0, kind: str = "continuous", *, name: str | None = None):
    """The LQR law ``a = -K x`` as an :class:`~kncontrol.ExplicitController`.

    Parameters
    ----------
    plant : Plant
        The plant, linearised at the origin.
    Q : array_like or float, default=1.0
        State weight, see :func:`lqr_gain`.
    R : array_like or float, default=1.0
        Action weight, see :func:`lqr_gain`.
    kind : {"continuous", "discrete"}, default="continuous"
        Continuous-time Riccati on ``(Ac, Bc)`` (the paper's LQR) or the
        discrete-time one on ``(A, B)``.
    name : str or None, default=None
        Defaults to ``"lqr"`` (continuous) or ``"lqr-discrete"``.

    Returns
    -------
    ExplicitController
        A linear policy (``PolicyFamily.linear`` for one action) with
        parameters ``-K`` (row-major ``-K`` flattened column by column for
        several actions) in the box ``-K +- (|K| + 1)``. ``metadata`` holds
        ``K``, the Riccati solution ``S``, the closed-loop eigenvalues, ``Q``,
        ``R`` and ``kind``.

    Examples
    --------
    >>> from models import cstr
    >>> c = lqr(cstr.plant())
    >>> c.name, np.round(c.params, 3).tolist()
    ('lqr', [-0.546, 0.05])
    >>> bool(np.allclose(c([0.1, -0.2]), -np.array(c.metadata["K"]) @ [0.1, -0.2]))
    True
    """
    import casadi as ca

    from kncontrol.policies.family import PolicyFamily

    K, S, E = lqr_gain(plant, Q, R, kind)
    nx, na = plant.n_states, plant.n_actions
    Q, R = check_weights(Q, R, nx, na)
    name = name or ("lqr" if kind == "continuous" else "lqr-discrete")
    v = (-K).ravel(order="F")  # CasADi reshape is column-major
    half = np.abs(v) + 1.0
    bounds = np.column_stack([v - half, v + half])
    if na == 1:
        family = PolicyFamily.linear(nx, bounds, name=name)
    else:
        x, p = ca.SX.sym("x", nx), ca.SX.sym("v", nx * na)
        family = PolicyFamily(x, p, ca.mtimes(ca.reshape(p, na, nx), x), bounds, name=name)
    meta = {"K": K.tolist(), "S": S.tolist(), "closed_loop_eigenvalues": [complex(e).real if
            abs(complex(e).imag) < 1e-15 else str(complex(e)) for e in np.ravel(E)],
            "Q": Q.tolist(), "R": R.tolist(), "kind": kind, "plant": describe_model(plant), "law": "a = -K x"}
    return family.fixed(v, name=name, metadata=meta)
