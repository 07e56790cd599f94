"""Pessimistic synthesis: screen candidate policies by an upper confidence bound of their cost.

The stage points of :func:`~kncontrol.synthesize` (and the best candidates by the predicted mean)
are scored by ``J_hat + Phi^{-1}(confidence) std``, with the calibrated std of
:mod:`kncontrol.learning.uncertainty` on the cost's mean over the initial states.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kncontrol.learning.uncertainty import calibrated_std, upper_bound

__all__ = ["Bound", "pessimistic_choice"]


@dataclass(frozen=True)
class Bound:
    """What the upper-bound screen chose (``chosen`` is ``None`` when it kept the mean's answer)."""

    objective: str
    chosen: np.ndarray | None = None
    stage: str | None = None
    mean: float | None = None
    std: float | None = None
    upper: float | None = None
    calibrated: bool | None = None
    cheapest: float | None = None              # the smallest predicted mean over the screened pool ...
    cheapest_params: np.ndarray | None = None  # ... and its law: what the bound gave up, if it chose another


def _pool(V_ok, J, stage_points, v_mean, stage_mean, n_screen):
    """The answer so far, the other stage points and the ``n_screen`` best candidates, without repeats."""
    order = np.argsort(J, kind="stable")[:n_screen]
    names = [stage_mean] + [k for k in stage_points if k != stage_mean] + [f"candidate {int(i)}" for i in order]
    pts = np.vstack([v_mean[None]] + [np.asarray(stage_points[k])[None] for k in names[1:len(stage_points)]]
                    + [V_ok[order]])
    _, first = np.unique(pts, axis=0, return_index=True)
    keep = np.sort(first)
    return pts[keep], [names[i] for i in keep]


def _mean_on_all_states(model, family, cost, X0, eval_kw, V_ok, J, stage_points, v_mean, stage_mean, n_screen):
    """A model without a std, screened on a subsample of ``X0``: the pool's best mean on all of ``X0``."""
    pts, names = _pool(V_ok, J, stage_points, v_mean, stage_mean, n_screen)
    with np.errstate(all="ignore"):
        Jm = model.evaluate(cost, pts, X0, family=family, **eval_kw).mean(axis=1)
    Jm = np.where(np.isfinite(Jm), Jm, np.inf)
    k = int(np.argmin(Jm))
    return Bound("mean", pts[k], names[k], float(Jm[k]))


def pessimistic_choice(model, family, cost, X0, objective, confidence, n_screen, eval_kw, V_ok, J, stage_points,
                        v_mean, stage_mean, exact: bool = False) -> Bound:
    """Screen the stage points and the best candidates by the upper confidence bound of their cost.

    The support term counts only a deficit beyond the pool's median (``deadband="pool"`` of
    :func:`~kncontrol.learning.uncertainty.calibrated_std`): where every candidate is thinly
    supported, thinness does not decide between them.
    With ``confidence=None`` (objective ``"mean"``) no std is stated and no cost ensemble is fitted.
    With ``exact`` (the candidates' costs ``J`` were screened on a subsample of ``X0``) the pool is
    judged on all of ``X0`` for either objective, and the answer always comes from that judgement.
    """
    no_std = not model.predicts_cost_std
    form = eval_kw.get("formulation", model.resolve_formulation(cost.horizon))
    if no_std or confidence is None or model.cost_ensemble(cost, formulation=form) is None:   # no uncertainty
        return _mean_on_all_states(model, family, cost, X0, eval_kw, V_ok, J, stage_points, v_mean, stage_mean,
                                   n_screen) if exact else Bound("mean")
    if objective == "mean" and not exact:           # the std at the mean's answer, for the diagnostics
        with np.errstate(all="ignore"):
            ens = model.cost_ensemble(cost, formulation=form)
            J1 = model.evaluate(cost, v_mean[None], X0, family=family, formulation=form)
            sd = calibrated_std(ens, J1, cost, v_mean[None], X0, family, form, mean_over_x0=True)
        return Bound("mean", None, stage_mean, None, float(sd[0]), None, bool(ens.calibrated))
    pts, names = _pool(V_ok, J, stage_points, v_mean, stage_mean, n_screen)
    with np.errstate(all="ignore"):
        Jp = model.evaluate(cost, pts, X0, family=family, formulation=form)
        ens = model.cost_ensemble(cost, formulation=form)
        sd = calibrated_std(ens, Jp, cost, pts, X0, family, form, mean_over_x0=True, deadband="pool")
    Jm = Jp.mean(axis=1)
    ub = upper_bound(Jm, sd, confidence) if objective == "upper" else Jm.copy()
    ub = np.where(np.isfinite(ub), ub, np.inf)
    k = int(np.argmin(ub))
    finite = np.where(np.isfinite(Jm), Jm, np.inf)
    j = int(np.argmin(finite))
    low = dict(cheapest=float(finite[j]), cheapest_params=pts[j].copy()) if np.isfinite(finite[j]) else {}
    if exact:
        return Bound(objective, pts[k], names[k], float(Jm[k]), float(sd[k]),
                     float(ub[k]) if objective == "upper" else None, bool(ens.calibrated), **low)
    if k == 0:       # the mean's answer stands: keep its point and predicted cost exactly as computed
        return Bound("upper", None, stage_mean, None, float(sd[0]), None, bool(ens.calibrated), **low)
    return Bound("upper", pts[k], names[k], float(Jm[k]), float(sd[k]), float(ub[k]), bool(ens.calibrated), **low)
