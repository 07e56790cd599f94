"""The named steps of :func:`~kncontrol.synthesize` before and around its optimiser.

:func:`check_options` checks the arguments, :func:`evaluation_plan` resolves the formulation and the
evaluation budgets, :func:`candidate_policies` draws (or checks) the candidates, and
:func:`optimiser_stages` runs kernel SoS on their predicted costs and scores every stage's point.
"""
from __future__ import annotations

import warnings

import numpy as np

from kncontrol._validation import as_batch, check_in_box, check_positive, check_seed
from kncontrol.synthesis.plant_data import check_plant_like

__all__ = ["OPTIMIZERS", "OBJECTIVES", "check_options", "evaluation_plan", "candidate_policies", "optimiser_stages"]

OPTIMIZERS = ("kernel-sos", "best-sample")
OBJECTIVES = ("upper", "mean")


def check_options(model, family, cost, x0, plant, optimizer, polish, restrict_to_data, polish_iterations, seed,
                  sos_options, objective, confidence, n_screen, evaluate_options):
    """Check :func:`~kncontrol.synthesize`'s arguments (the model and family are checked before).

    Returns ``(X0, polish_iterations, confidence, n_screen, eval_kw)``, the last a copy of
    ``evaluate_options``.
    """
    from kncontrol.systems.cost import QuadraticCost

    if plant is not None:
        check_plant_like(plant, family)
    if not isinstance(cost, QuadraticCost):
        raise TypeError(f"cost must be a QuadraticCost; got {type(cost).__name__}")
    cost.check_dims(model.n_states_, family.n_actions, "synthesize")
    X0, _ = as_batch(x0, "x0", model.n_states_, allow_1d_as="point")
    box = getattr(model, "state_box_", None)
    if box is not None:
        check_in_box(X0, box, "x0", "error", tol=1e-9)
    if optimizer not in OPTIMIZERS:
        raise ValueError(f"optimizer must be one of {OPTIMIZERS}; got {optimizer!r}")
    if polish not in ("model", "none"):
        raise ValueError(f"polish must be 'model' or 'none'; got {polish!r}")
    if not isinstance(restrict_to_data, (bool, np.bool_)):
        raise TypeError(f"restrict_to_data must be True or False; got {restrict_to_data!r}")
    polish_iterations = check_positive(polish_iterations, "polish_iterations", integer=True)
    check_seed(seed)
    if sos_options is not None and not isinstance(sos_options, dict):
        raise TypeError(f"sos_options must be a dict of kernel_sos_minimize keywords; got {type(sos_options).__name__}")
    if objective not in OBJECTIVES:
        raise ValueError(f"objective must be one of {OBJECTIVES}; got {objective!r}")
    confidence = float(check_positive(confidence, "confidence"))
    if not 0.5 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0.5, 1); got {confidence}")
    n_screen = int(check_positive(n_screen, "n_screen", integer=True))
    if evaluate_options is not None and not isinstance(evaluate_options, dict):
        raise TypeError(f"evaluate_options must be a dict of model.evaluate keywords; "
                        f"got {type(evaluate_options).__name__}")
    return X0, polish_iterations, confidence, n_screen, dict(evaluate_options or {})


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
    return formulation, n_candidates, check_positive(polish_evaluations, "polish_evaluations", integer=True)


def candidate_policies(family, search_box, candidates, n_candidates, seed) -> np.ndarray:
    """``n_candidates`` scrambled Sobol points of ``search_box``, or the given ``candidates`` checked
    (at least ``n_params + 2`` distinct policies of the family)."""
    from kncontrol.data.snapshots import sample_box

    if candidates is None:
        n_candidates = check_positive(n_candidates, "n_candidates", integer=True)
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
