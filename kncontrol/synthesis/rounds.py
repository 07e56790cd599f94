"""What :func:`~kncontrol.refine_synthesis` records per round: :class:`RefinementRound` and :class:`CheckedLaw`.

``SynthesisResult.rounds`` is a tuple of :class:`RefinementRound`, read by attribute
(``result.rounds[-1].true_cost``); ``to_dict()`` gives the JSON form with the same names.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kncontrol._results import Result

__all__ = ["CheckedLaw", "RefinementRound"]


@dataclass(frozen=True)
class CheckedLaw(Result):
    """One law the plant ran in a budgeted refinement, from the common check states over the whole horizon.

    Attributes
    ----------
    params : ndarray, shape (n_params,)
    label : str — ``"centre"`` (the family box's centre) or ``"round r"`` (that round's answer).
    measured_cost : float — its accumulated cost on the plant from the check states, weighted by the share of
        ``x0`` each stands for (``inf``: diverged).
    corrected_cost : float — the final model's prediction over all of ``x0`` plus its measured error on the
        check states (a control variate).
    predicted_cost : float — the final model's prediction, mean over ``x0``.
    predicted_cost_check_states : float — the final model's prediction over the check states, weighted alike.
    measured_error : float — ``measured_cost - predicted_cost_check_states``.
    predicted_cost_before_check : float — the prediction over the check states, weighted alike, by the model
        fitted before this law's check orbits joined the data: out of sample, so it is what decides whether
        the model's corrected costs rank the checked laws (the final model has been fitted on every check).
    """

    params: np.ndarray
    label: str
    measured_cost: float
    corrected_cost: float
    predicted_cost: float
    predicted_cost_check_states: float
    measured_error: float
    predicted_cost_before_check: float


@dataclass(frozen=True)
class RefinementRound(Result):
    """One round of :func:`~kncontrol.refine_synthesis`.

    Attributes
    ----------
    round : int — 0 for the space-filling round.
    params : ndarray, shape (n_params,) — the round's synthesised law.
    predicted_cost : float — its predicted cost.
    true_cost : float or None — its cost measured on the plant (``None``: a budgeted round whose answer
        repeated a checked law, or that the budget could not pay to check).
    n_snapshots : int — plant transitions spent so far (with ``budget``: every transition; else the snapshots).
    box : ndarray, shape (n_params, 2) — the policy box the round searched.
    stage : str — the synthesis stage that won (:attr:`~kncontrol.SynthesisResult.stage`).
    upper_bound, predicted_std : float or None — of the round's synthesis.
    trust_warnings : tuple of str — the round's synthesis warnings.
    checked : tuple of :class:`CheckedLaw` — on the last round of a budgeted refinement: every law the plant ran.
    check_states : ndarray, shape (n_check, n_states) or None — the states the checks ran from (last budgeted round).
    check_weights : ndarray, shape (n_check,) or None — the share of ``x0`` each check state stands for: a check's
        measured cost is the weighted sum of its costs from the check states.
    chosen_by : str or None — ``"corrected"`` or ``"measured"``: what ranked the checked laws (last budgeted round).
    """

    round: int
    params: np.ndarray
    predicted_cost: float
    true_cost: float | None
    n_snapshots: int
    box: np.ndarray
    stage: str
    upper_bound: float | None = None
    predicted_std: float | None = None
    trust_warnings: tuple = ()
    checked: tuple = ()
    check_states: np.ndarray | None = None
    check_weights: np.ndarray | None = None
    chosen_by: str | None = None

    def summary(self) -> str:
        true = "not checked" if self.true_cost is None else f"true {self.true_cost:.6g}"
        return (f"round {self.round}: v* = ({', '.join(f'{x:.4f}' for x in self.params)}), predicted "
                f"{self.predicted_cost:.6g}, {true}, {self.n_snapshots} snapshots")
