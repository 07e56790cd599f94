r"""Open-loop Koopman synthesis: the cost of a policy composed with the input–state operator.

The twin of :mod:`~kncontrol.learning.policy_evaluation` for :class:`~kncontrol.InputStateKoopman`
(paper strategies 5–6): each policy is composed with the lifted model, :math:`a_t = u(\hat x_t \mid v)`,
:math:`\hat x_0 = x_0`, :math:`c^t = k_A(a_t) \circ b^t`, :math:`\hat x_{t+1} = C c^t`,
:math:`b^{t+1} = P c^t`, and the accumulated cost is that of
:meth:`~kncontrol.KoopmanNemytskii.evaluate`. :func:`evaluate` checks the arguments and runs the
formulation asked for: :func:`lifted_costs` (the batched composed recursion), :func:`relift_costs`
(the policy composed with the one-step surrogate) or :func:`reference_costs` (the literal recursion
on ``alpha``, one state at a time). A fit without a propagator (``solver="sparse"``) runs its own
lifted recursion by sparse solves.
"""
from __future__ import annotations

import numpy as np

from kncontrol.learning._common import accumulate_cost, report_non_finite
from kncontrol.learning.evaluation_args import EVALUATE_DEFAULTS, check_evaluate_args

__all__ = ["EVALUATE_FORMULATIONS", "evaluate", "lifted_costs", "relift_costs", "reference_costs"]

EVALUATE_FORMULATIONS = ("auto", "lifted", "relift")


def evaluate(model, cost, V, X0, family=None, action_cost=None, batch_size=None, progress=False, method="auto",
             formulation="auto", return_std=False) -> np.ndarray:
    """Predicted accumulated cost of each policy from each initial state: ``(n_policies, n_x0)``.

    The body of :meth:`~kncontrol.InputStateKoopman.evaluate` (arguments and defaults documented there).
    """
    if return_std is not False:
        raise ValueError("InputStateKoopman.evaluate: return_std must be False; the input-state operator "
                         f"has no cost ensemble to state an uncertainty with (got return_std={return_std!r}). "
                         "Use KoopmanNemytskii for predicted costs with a std")
    a = check_evaluate_args(model, cost, V, X0, family, action_cost, batch_size, method, formulation)
    family, Vb, X0b, method, batch_size = a.family, a.V, a.X0, a.method, a.batch_size
    action_cost = a.action_cost or EVALUATE_DEFAULTS[False]["lifted_action_cost"]
    formulation = model.resolve_formulation(cost.horizon) if a.formulation == "auto" else a.formulation
    if formulation == "relift" and (action_cost != "plugin" or method != "auto"):
        raise ValueError("formulation='relift' has no lifted coefficients to read: it takes "
                         f"action_cost='plugin' and method='auto'; got action_cost={action_cost!r}, "
                         f"method={method!r}")
    out = np.empty((Vb.shape[0], X0b.shape[0]))
    if method == "reference":
        for p in range(Vb.shape[0]):
            out[p] = reference_costs(model, cost, Vb[p], X0b, family, action_cost)
        return report_non_finite(out, "lifted", "InputStateKoopman")
    chunks = range(0, Vb.shape[0], int(batch_size))
    if progress:
        from kncontrol._progress import progress_bar

        chunks = progress_bar(chunks, desc="policy evaluation (input-state)", unit="batch")
    est = model.estimate_
    KX0 = model.state_kernel_.gram(model.X_, X0b) if est.forms_propagator else None     # (m, n_x0)
    for s in chunks:
        Vc = Vb[s:s + int(batch_size)]
        if formulation == "relift":
            out[s:s + Vc.shape[0]] = relift_costs(model, cost, Vc, X0b, family, rows=est.relift_block)
        elif not est.forms_propagator:
            out[s:s + Vc.shape[0]] = est.lifted_costs(cost, Vc, X0b, family, action_cost, False)
        else:
            out[s:s + Vc.shape[0]] = lifted_costs(model, cost, Vc, X0b, KX0, family, action_cost)
    return report_non_finite(out, formulation, "InputStateKoopman")


def relift_costs(model, cost, Vc, X0, family, rows: int = 256):
    """The policy composed with the one-step surrogate, for all ``(policy, x0)`` pairs of a chunk.

    The pairs run in blocks of ``rows``: the ``rows x m`` kernel blocks then stay in cache
    (about twice as fast as one block for the whole chunk).
    """
    T, nx = cost.horizon, model.n_states_
    n_p, n0 = Vc.shape[0], X0.shape[0]
    Vr = np.repeat(Vc, n0, axis=0)
    X = np.tile(X0, (n_p, 1))
    Xhat = np.empty((n_p * n0, T, nx))
    for s in range(0, X.shape[0], rows):
        Xh, Vs = X[s:s + rows], Vr[s:s + rows]
        for t in range(T):
            Xh = model.estimate_.features(Xh, family.eval_unchecked(Xh, Vs)) @ model.C_.T
            Xhat[s:s + rows, t] = Xh
    Xhat = Xhat.reshape(n_p, n0, T, nx).transpose(0, 2, 1, 3)
    return accumulate_cost(cost, family, Vc, X0, Xhat, None, "plugin")


def lifted_costs(model, cost, Vc, X0, KX0, family, action_cost):
    """Composed recursion for all ``(policy, x0)`` pairs of a chunk as one batch of columns.

    Column ``p * n_x0 + i`` is policy ``p`` from ``x0_i``. Per step: the
    policy's actions at the predicted states, the action kernel columns,
    ``c = k_A ∘ b``, then ``x_hat = C c`` and ``b = P c`` (one matrix
    product for the whole batch).
    """
    T, nx = cost.horizon, model.n_states_
    n_p, n0 = Vc.shape[0], X0.shape[0]
    Vr = np.repeat(Vc, n0, axis=0)
    Xh = np.tile(X0, (n_p, 1))
    b = np.tile(KX0, (1, n_p))
    Xhat = np.empty((n_p, T, n0, nx))
    Ahat = np.zeros((n_p, max(T - 1, 0), n0, model.n_inputs_))
    ThU = None
    if action_cost == "observable" and T > 1:
        ThU = model.estimate_.action_readout(family.outer_unchecked(model.estimate_.successors, Vc))
    for t in range(T):
        A = family.eval_unchecked(Xh, Vr)
        c = model.input_kernel_.gram(model.W_, A) * b
        Xh = (model.C_ @ c).T
        Xhat[:, t] = Xh.reshape(n_p, n0, nx)
        if ThU is not None and t < T - 1:
            cc = c.reshape(-1, n_p, n0)
            Ahat[:, t] = np.einsum("pja,jpn->pna", ThU, cc)
        if t < T - 1:
            b = model.estimate_.propagate(c)
    return accumulate_cost(cost, family, Vc, X0, Xhat, Ahat, action_cost)


def reference_costs(model, cost, v, X0, family, action_cost):
    """The literal composed recursion on ``alpha``, one initial state at a time (a reference)."""
    model.estimate_.require_dense("evaluate(method='reference')", type(model).__name__)
    T = cost.horizon
    w = cost.weights()
    out = np.empty(X0.shape[0])
    uy = family.eval_unchecked(model.Y_, np.repeat(v[None], model.n_samples_, axis=0))
    for i, x0 in enumerate(X0):
        x = x0.copy()
        a = family.eval_unchecked(x[None], v[None])[0]
        ka = model.input_kernel_.gram(model.W_, a[None])[:, 0]
        alpha = model.Theta_ @ (ka * model.state_kernel_.gram(model.X_, x[None])[:, 0])
        total = w[0] * (x @ cost.Q @ x + a @ cost.R @ a)
        for t in range(1, T + 1):
            x = model.Y_.T @ alpha
            if t == T:
                total += x @ cost.Qf @ x
                break
            a = family.eval_unchecked(x[None], v[None])[0]
            r_a = uy.T @ alpha if action_cost == "observable" else a
            total += w[t] * (x @ cost.Q @ x + r_a @ cost.R @ r_a)
            ka = model.input_kernel_.gram(model.W_, a[None])[:, 0]
            alpha = model.Theta_ @ (ka * (model.GXY_ @ alpha))
        out[i] = total
    return out
