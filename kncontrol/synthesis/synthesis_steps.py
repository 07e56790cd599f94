"""The named steps of :func:`~kncontrol.synthesize` before and around its optimiser.

:func:`check_options` checks the arguments, :func:`evaluation_plan` resolves the formulation and the
evaluation budgets, :func:`candidate_policies` draws (or checks) the candidates, and
:func:`optimiser_stages` runs kernel SoS on their predicted costs and scores every stage's point.
"""
from __future__ import annotations

import warnings

import numpy as np

from kncontrol._params import Interval, Keywords, Options
from kncontrol._validation import as_batch, check_in_box
from kncontrol.synthesis.plant_data import check_plant_like
from kncontrol.systems.cost import QuadraticCost

__all__ = ["OPTIMIZERS", "OBJECTIVES", "SYNTHESIZE_CONSTRAINTS", "check_options", "evaluation_plan", "candidate_policies",
           "optimiser_stages"]

OPTIMIZERS = ("kernel-sos", "best-sample")
OBJECTIVES = ("upper", "mean")

_COUNT = Interval(int, 0, None, closed="neither")
#: :func:`~kncontrol.synthesize`'s declared checks; the model, the family, ``x0``, the plant and the
#: candidates depend on each other and are checked in its body (:func:`check_options`, :func:`candidate_policies`).
SYNTHESIZE_CONSTRAINTS = {
    "cost": [QuadraticCost], "n_candidates": [Options(("auto",)), _COUNT], "optimizer": [Options(OPTIMIZERS)],
    "seed": [None, Interval(int, 0, None, closed="left")], "polish": [Options(("model", "none"))],
    "sos_options": [Keywords("kernel_sos_minimize")], "progress": ["boolean"],
    "polish_evaluations": [Options(("auto",)), _COUNT], "polish_iterations": [_COUNT],
    "evaluate_options": [Keywords("model.evaluate")], "restrict_to_data": ["boolean"],
    "objective": [Options(OBJECTIVES)], "confidence": [Interval(float, 0.5, 1, closed="neither"), None],
    "n_screen": [_COUNT],
}


def check_options(model, family, cost, x0, plant, polish_iterations, confidence, n_screen, evaluate_options,
                  objective="upper"):
    """Check :func:`~kncontrol.synthesize`'s array and plant arguments: the plant against the family, the
    cost's dimensions, ``x0``'s shape and box (the model and family are checked before, the scalars by the
    declared table ``SYNTHESIZE_CONSTRAINTS`` on the decorator).

    Returns ``(X0, polish_iterations, confidence, n_screen, eval_kw)``, the last a copy of
    ``evaluate_options``.
    """
    if confidence is None and objective != "mean":
        raise ValueError("confidence=None states no uncertainty, so there is no upper bound to minimise: it takes "
                         f"objective='mean'; got objective={objective!r}")
    if plant is not None:
        check_plant_like(plant, family)
    cost.check_dims(model.n_states_, family.n_actions, "synthesize")
    X0, _ = as_batch(x0, "x0", model.n_states_, allow_1d_as="point")
    box = getattr(model, "state_box_", None)
    if box is not None:
        check_in_box(X0, box, "x0", "error", tol=1e-9)
    # the scalars passed the declared checks (SYNTHESIZE_CONSTRAINTS)
    return (X0, int(polish_iterations), None if confidence is None else float(confidence), int(n_screen),
            dict(evaluate_options or {}))


def evaluation_plan(model, cost, eval_kw, n_candidates, polish_evaluations):
    """The formulation (set in ``eval_kw`` for a policy-indexed model, or when one was asked for) and the
    ``"auto"`` budgets: 512 candidates and polish evaluations with the lifted recursion, 256 with relift.

    Returns ``(formulation, n_candidates, polish_evaluations)``; ``n_candidates`` is checked by
    :func:`candidate_policies`.
    """
    formulation = eval_kw.get("formulation", "auto")
    if formulation == "auto":
        formulation = model.resolve_formulation(cost.horizon)
    if model.policy_indexed or "formulation" in eval_kw:
        eval_kw["formulation"] = formulation
    budget = 256 if formulation == "relift" else 512
    n_candidates = budget if isinstance(n_candidates, str) and n_candidates == "auto" else n_candidates
    polish_evaluations = (budget if isinstance(polish_evaluations, str) and polish_evaluations == "auto"
                          else polish_evaluations)
    return formulation, n_candidates, polish_evaluations


def candidate_policies(family, search_box, candidates, n_candidates, seed) -> np.ndarray:
    """``n_candidates`` scrambled Sobol points of ``search_box``, or the given ``candidates`` checked
    (at least ``n_params + 2`` distinct policies of the family)."""
    from kncontrol.data.snapshots import sample_box

    if candidates is None:
        if n_candidates < family.n_params + 2:
            raise ValueError(f"n_candidates must be at least n_params + 2 = {family.n_params + 2}; got {n_candidates}")
        return sample_box(search_box, n_candidates, "sobol", seed)
    V = family.check_params(candidates, "candidates")
    if V.shape[0] < family.n_params + 2:
        raise ValueError(f"candidates must hold at least n_params + 2 = {family.n_params + 2} policies; "
                         f"got {V.shape[0]}")
    if np.unique(V, axis=0).shape[0] < V.shape[0]:
        raise ValueError(f"candidates has {V.shape[0] - np.unique(V, axis=0).shape[0]} duplicate row(s); "
                         "give distinct policies")
    return V


def optimiser_stages(V_ok, J, search_box, optimizer, sos_options, predicted_safe):
    """Kernel SoS (or the best sample) on the candidates' predicted costs, and every stage's point scored.

    Returns ``(opt_result, stage_points, stage_costs)``: the optimiser's result (``None`` for
    ``"best-sample"``), the points ``{"best-sample", "kernel-sos" (when its checks passed),
    "sos-interpolant"}`` clipped to the box, and their predicted costs under ``predicted_safe``.
    """
    opt_result = None
    lo, hi = search_box[:, 0], search_box[:, 1]
    stage_points = {"best-sample": V_ok[int(np.argmin(J))]}
    if optimizer == "kernel-sos":
        from kncontrol.optimize import kernel_sos_minimize

        opts = {"bounds": search_box, "polish": True}
        opts.update(sos_options or {})
        with warnings.catch_warnings():
            # a failed check is recorded in the result (failed_checks) and in the diagnostics;
            # every stage's point is judged on the model below anyway
            warnings.simplefilter("ignore", RuntimeWarning)
            opt_result = kernel_sos_minimize(V_ok, J, **opts)
        if opt_result.success and opt_result.sos_centre is not None:
            stage_points["kernel-sos"] = opt_result.sos_centre
        polished = opt_result.polished_minimizer
        if polished is not None:   # the optimiser's local polish on its interpolant: a second start
            stage_points["sos-interpolant"] = polished
    stage_points = {k: np.clip(np.asarray(v, float), lo, hi) for k, v in stage_points.items()}
    names = list(stage_points)
    Js = predicted_safe(np.stack([stage_points[k] for k in names]))
    return opt_result, stage_points, {k: float(j) for k, j in zip(names, Js)}
