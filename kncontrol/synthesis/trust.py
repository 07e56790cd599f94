"""Why (or why not) to believe a synthesised law: :class:`TrustDiagnostics` and its measurements.

At ``v*`` the model's two predictors are compared, the held-out orbits are scored, the lifted
propagator's growth and the policy kernel's support are checked, and the calibrated std of the
predicted cost is read. Each failed check is a :class:`~kncontrol.TrustWarning` reason, with a
remedy: more data where, longer validation orbits, or a smaller box.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from kncontrol._results import Result
from kncontrol._validation import TrustWarning, find_stack_level
from kncontrol.exceptions import NonFiniteCostWarning
from kncontrol.synthesis.pessimism import Bound

__all__ = ["TrustDiagnostics", "TRUST_LIMITS", "trust_diagnostics"]

#: Thresholds above which :func:`synthesize` raises a :class:`~kncontrol.TrustWarning`:
#: relative gap between the lifted and relift predicted costs at v*, relative held-out
#: cost-prediction error, share of candidates excluded as non-finite or absurd, and the
#: spectral radius of the lifted propagator at v* (lifted formulation only), the calibrated
#: std of the predicted cost at v* relative to it (objective "upper"), and how much more the upper
#: bound's law is predicted to cost than the cheapest law it screened (objective "upper": what the
#: pessimism gave up, which the model cannot vouch for either way; 5%, the regret above which a law
#: must not come without a warning).
TRUST_LIMITS = {"relift_gap": 0.2, "holdout_cost_error": 0.2, "excluded_share": 0.1, "spectral_radius": 1.0,
                "relative_std": 0.2, "pessimism_gap": 0.05}

@dataclass(frozen=True)
class TrustDiagnostics(Result):
    """Why (or why not) to believe a synthesised law; printed by :meth:`SynthesisResult.summary`.

    Attributes
    ----------
    formulation : str
        The policy-evaluation formulation used (``"lifted"``, ``"relift"``).
    relift_gap : float or None
        ``|J_lifted(v*) - J_relift(v*)| / J_relift(v*)``: how much the
        two predictors of the same model disagree at the answer.
    spectral_radius : float or None
        Of the lifted closed-loop propagator at ``v*``
        (:meth:`~kncontrol.KoopmanNemytskii.spectral_radius`), where the lifted formulation was used
        (``None`` with relift, which does not run the lifted recursion, and for models without one).
    in_support : bool
        ``v*`` lies in the box the snapshots' policies were sampled in and
        the policy kernel at ``v*`` sees at least ``n_params + 1`` samples.
    holdout_cost_error : float or None
        Median ``|J_hat - J| / J`` of the horizon cost over
        held-out orbits (``validation`` of :func:`synthesize` or of ``fit``); ``None`` without them.
    n_excluded : int
        Candidates whose predicted cost was non-finite or absurd.
    search_box : ndarray, shape (n_params, 2)
        The box searched.
    box_shrunk : bool
        The family's box was cut to the data's policy box.
    warnings : tuple of str, default=()
        The reasons a :class:`~kncontrol.TrustWarning` was raised (empty: none).
    sos_failed_checks : tuple of str — the kernel-SoS checks that failed, default=()
        (:attr:`~kncontrol.KernelSOSResult.failed_checks`); the parabola centre is then not a stage.
    n_sos_outliers : int, default=0
        Candidate values kernel SoS left out above its outlier fence.
    remedies : tuple of str, default=()
        What would fix each reason: more data where, longer validation
        orbits, a smaller box (one per distinct remedy).
    std_calibrated : bool or None, default=None
        The predicted std was calibrated on held-out orbits
        (``None``: no std, objective ``"mean"``).
    unstable_share : float or None, default=None
        Share of the candidates whose predicted cost was non-finite or
        absurd: the part of the box the model sees as diverging.
    plant_cost : float or None, default=None
        With ``synthesize(..., plant=...)``: the law's mean accumulated cost
        from ``x0`` measured on the plant (``inf``: an orbit diverged); ``None`` without a plant.
    plant_cost_error : float or None, default=None
        ``|J_hat(v*) - plant_cost| / plant_cost``.
    """

    formulation: str
    relift_gap: float | None
    spectral_radius: float | None
    in_support: bool
    holdout_cost_error: float | None
    n_excluded: int
    search_box: np.ndarray
    box_shrunk: bool
    warnings: tuple = ()
    sos_failed_checks: tuple = ()
    n_sos_outliers: int = 0
    remedies: tuple = ()
    std_calibrated: bool | None = None
    unstable_share: float | None = None
    plant_cost: float | None = None
    plant_cost_error: float | None = None

    @property
    def trusted(self) -> bool:
        return not self.warnings

    def summary(self) -> str:
        f = lambda v: "n/a" if v is None else f"{v:.3g}"  # noqa: E731
        lines = [f"formulation {self.formulation}; lifted-relift gap {f(self.relift_gap)}; "
                 f"spectral radius {f(self.spectral_radius)}; in support {self.in_support}; "
                 f"held-out cost error {f(self.holdout_cost_error)}; excluded candidates {self.n_excluded}"
                 + (f"; on the plant {f(self.plant_cost)} (off by {f(self.plant_cost_error)})"
                    if self.plant_cost is not None else "")
                 + ("; search box cut to the data" if self.box_shrunk else "")
                 + (f"; kernel-SoS checks failed: {list(self.sos_failed_checks)}" if self.sos_failed_checks else "")]
        lines += [f"TrustWarning: {w}" for w in self.warnings] or ["no trust warning"]
        lines += [f"remedy: {r}" for r in self.remedies]
        return "\n".join(lines)


def _remedies(reasons_kind, model, family, cost, v_star, search_box, bound, validation, unstable_share):
    """One sentence per distinct remedy for the reasons a law was not vouched for."""
    out = []
    m = int(getattr(model, "n_samples_", 0))
    w = 0.1 * (search_box[:, 1] - search_box[:, 0])
    local = np.stack([np.maximum(v_star - w, search_box[:, 0]), np.minimum(v_star + w, search_box[:, 1])], 1)
    if "shrunk" in reasons_kind:
        out.append("sample snapshots over the family's whole box: the data's policies cover only part of it")
    if unstable_share is not None and unstable_share > 0.5:
        out.append(f"the family's box is mostly unstable ({unstable_share:.0%} of the candidates are predicted to "
                   "diverge): shrink it about a stabilising law (e.g. PolicyFamily.linear_around the LQR gain)")
    if "plant" in reasons_kind:
        out.append("refine_synthesis(plant, family, cost, x0, budget=...): the laws it proposes are checked on the "
                   "plant, and the one returned is the best the plant ran")
    if "pessimism" in reasons_kind and bound.cheapest_params is not None:
        c = np.asarray(bound.cheapest_params, float)
        near = np.stack([np.maximum(c - w, search_box[:, 0]), np.minimum(c + w, search_box[:, 1])], 1)
        out.append(f"spend {max(m, 500)} more snapshots in the policy box {np.round(near, 6).tolist()} about the "
                   "cheaper law, whose std kept it out (refine_synthesis(plant, family, cost, x0, budget=...) runs "
                   "the laws it proposes on the plant)")
    if reasons_kind & {"gap", "holdout", "support", "std", "spectral"}:
        out.append(f"spend {max(m, 500)} more snapshots in the policy box {np.round(local, 6).tolist()} about v* "
                   "(refine_synthesis(plant, family, cost, x0, budget=...) does this adaptively)")
    batch = getattr(model, "validation_orbits_", None)
    if validation is None and batch is None:
        out.append(f"fit with validation=sample_trajectories(plant, family, n_orbits=10, steps={cost.horizon}) so that "
                   "model selection sees the policy's effect over the horizon and the std is calibrated")
    elif batch is not None and batch.states.shape[1] - 1 < cost.horizon:
        out.append(f"lengthen the validation orbits to the cost's horizon ({cost.horizon} steps; they have "
                   f"{batch.states.shape[1] - 1})")
    return tuple(out)


def _bound_reasons(bound, J_star, limits):
    """``(kind, reason)`` pairs from the upper bound at v*: a std too large, and what the bound gave up."""
    out = []
    if bound.std is not None and np.isfinite(J_star) and bound.std > limits["relative_std"] * abs(J_star):
        out.append(("std", f"the calibrated std of the predicted cost at v* is {bound.std / abs(J_star):.1%} of it "
                           f"(limit {limits['relative_std']:.0%})"))
    if (bound.objective == "upper" and bound.cheapest is not None and np.isfinite(J_star)
            and J_star - bound.cheapest > limits["pessimism_gap"] * abs(bound.cheapest)):
        out.append(("pessimism", f"the upper bound chose a law predicted to cost {J_star / bound.cheapest - 1:.1%} "
                                 f"more than the cheapest it screened ({J_star:.4g} against {bound.cheapest:.4g}; "
                                 f"limit {limits['pessimism_gap']:.0%}), whose std the data could not bring down: "
                                 "the law returned is supported, but it may be that far from the family's best"))
    return out


def trust_diagnostics(model, family, cost, X0, v_star, J_star, formulation, eval_kw, n_excluded, n_candidates,
                       search_box, shrunk, validation, opt_result=None, bound=None,
                       plant_cost=None) -> TrustDiagnostics:
    """Measure, at ``v*``, what the model can vouch for; raise a :class:`TrustWarning` where it cannot.

    ``plant_cost``: the law's mean cost from ``X0`` measured on the plant, when one was given.
    """
    reasons = []
    closed_loop = bool(model.policy_indexed)
    v1 = v_star[None, :]
    # the other formulation of the same model at v* (for an action-indexed model, when one was asked for)
    gap = None
    other = "relift" if formulation == "lifted" else "lifted"
    if (closed_loop or "formulation" in eval_kw) and other in model.formulations:
        kw = {k: v for k, v in eval_kw.items() if k not in ("formulation", "action_cost", "method")}
        if not closed_loop:
            kw["action_cost"] = "plugin"
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", NonFiniteCostWarning)     # an overflow is the gap's inf below
            J_other = float(model.evaluate(cost, v1, X0, family=family, formulation=other, **kw).mean())
        J_rel = J_star if formulation == "relift" else J_other
        gap = float(abs(J_star - J_other) / max(abs(J_rel), 1e-300)) if np.isfinite(J_other) else float("inf")
    # the lifted propagator's growth matters where the lifted recursion ran (it is an eigenvalue problem on the
    # policy kernel's support, up to m x m: tens of seconds at m = 2000, for a number relift never uses)
    rho = model.spectral_radius(v_star) if formulation == "lifted" else None
    in_support = True
    if closed_loop:
        data_box = getattr(model, "input_box_", None)
        if data_box is not None:
            in_support = bool(np.all(v_star >= data_box[:, 0] - 1e-12) and np.all(v_star <= data_box[:, 1] + 1e-12))
    n_support = model.support_count(v_star)
    in_support = in_support and (n_support is None or n_support >= family.n_params + 1)
    holdout = _holdout_cost_error(model, family, cost, validation, eval_kw)
    limits = TRUST_LIMITS
    kinds = set()
    if shrunk:
        kinds.add("shrunk")
        reasons.append(f"the family's box was cut to the data's policy box {np.round(search_box, 6).tolist()}: "
                       "policies outside it have no data")
    if gap is not None and gap > limits["relift_gap"]:
        kinds.add("gap")
        reasons.append(f"the lifted and relift predictions of the cost at v* differ by {gap:.1%} "
                       f"(limit {limits['relift_gap']:.0%})")
    if holdout is not None and holdout > limits["holdout_cost_error"]:
        kinds.add("holdout")
        L = holdout_steps(model, cost, validation)
        over = "" if L == cost.horizon else f" over the first {L} of the horizon's {cost.horizon} steps"
        reasons.append(f"the held-out cost-prediction error is {holdout:.1%}{over} "
                       f"(limit {limits['holdout_cost_error']:.0%})")
    if n_excluded > limits["excluded_share"] * n_candidates:
        kinds.add("excluded")
        reasons.append(f"{n_excluded} of {n_candidates} candidates had non-finite or absurd predicted costs")
    if formulation == "lifted" and rho is not None and rho > limits["spectral_radius"]:
        kinds.add("spectral")
        reasons.append(f"the lifted propagator's spectral radius at v* is {rho:.3g} > 1: the lifted recursion grows")
    if not in_support:
        kinds.add("support")
        reasons.append("v* lies outside the support of the snapshots' policies")
    bound = bound or Bound("mean")
    for kind, reason in _bound_reasons(bound, J_star, limits):
        kinds.add(kind)
        reasons.append(reason)
    plant_error = None
    if plant_cost is not None:
        plant_cost = float(plant_cost) if np.isfinite(plant_cost) else float("inf")
        plant_error = (float(abs(J_star - plant_cost) / max(abs(plant_cost), 1e-300)) if np.isfinite(plant_cost)
                       else float("inf"))
        if plant_error > limits["holdout_cost_error"]:
            kinds.add("plant")
            reasons.append(f"on the plant, the law's mean cost from x0 is {plant_cost:.4g} against {J_star:.4g} "
                           f"predicted: off by {plant_error:.0%} (limit {limits['holdout_cost_error']:.0%}), so "
                           "its regret to the family's optimum is not vouched for")
    unstable = float(n_excluded / n_candidates) if n_candidates else None
    remedies = _remedies(kinds, model, family, cost, np.asarray(v_star, float), search_box, bound, validation,
                         unstable) if reasons else ()
    if reasons and remedies:
        reasons[-1] = reasons[-1] + "; remedy: " + " / ".join(remedies)
    for r in reasons:
        warnings.warn(f"synthesize: {r}; see result.diagnostics", TrustWarning, stacklevel=find_stack_level())
    sos_failed = tuple(opt_result.failed_checks or ()) if opt_result is not None else ()
    n_out = int(opt_result.n_outliers or 0) if opt_result is not None else 0
    return TrustDiagnostics(formulation=formulation, relift_gap=gap, spectral_radius=rho, in_support=in_support,
                            holdout_cost_error=holdout, n_excluded=n_excluded, search_box=search_box,
                            box_shrunk=shrunk, warnings=tuple(reasons), sos_failed_checks=sos_failed,
                            n_sos_outliers=n_out, remedies=remedies, std_calibrated=bound.calibrated,
                            unstable_share=unstable, plant_cost=plant_cost, plant_cost_error=plant_error)


def holdout_steps(model, cost, validation):
    """Steps the held-out cost error is measured over: the horizon, or the model's own shorter orbits."""
    batch = getattr(model, "validation_orbits_", None)
    if validation is None and batch is not None:
        return int(min(cost.horizon, batch.states.shape[1] - 1))
    return int(cost.horizon)


def _holdout_cost_error(model, family, cost, validation, eval_kw):
    """Median relative error of the predicted cost over held-out orbits, or ``None``.

    Over the horizon; a model's own validation orbits shorter than it are scored over their length.
    """
    batch = None
    if validation is not None:
        from kncontrol.data.snapshots import Snapshots

        if not isinstance(validation, Snapshots) or validation.orbit is None:
            raise TypeError("validation must be trajectory Snapshots from sample_trajectories; "
                            f"got {type(validation).__name__}")
        lengths = np.bincount(validation.orbit)
        if lengths.max() < cost.horizon:
            raise ValueError(f"validation orbits have at most {int(lengths.max())} steps; the cost's horizon "
                             f"is {cost.horizon}")
        batch = validation.orbit_batch(cost.horizon)
    else:
        batch = getattr(model, "validation_orbits_", None)
        if batch is None:
            return None
        # the model's own orbits, shorter than the horizon: the error of the cost over their length
        cost = cost.first_steps(batch.states.shape[1] - 1)
    T = cost.horizon
    states, actions = batch.states[:, : T + 1], batch.actions[:, :T]
    true = cost.of_trajectory(states, actions)
    # the held-out policies may lie outside a search box cut from the family's (a trust region):
    # the same laws over a box that holds them
    fb = np.asarray(family.bounds, float)
    held = family.with_bounds(np.stack([np.minimum(fb[:, 0], batch.v.min(axis=0)),
                                        np.maximum(fb[:, 1], batch.v.max(axis=0))], axis=1))
    with np.errstate(all="ignore"):
        pred = np.array([model.evaluate(cost, v[None], x0[None], family=held, **eval_kw)[0, 0]
                         for v, x0 in zip(batch.v, batch.x0)])
    rel = np.abs(pred - true) / np.maximum(np.abs(true), 1e-300)
    rel = np.where(np.isfinite(rel), rel, np.inf)
    return float(np.median(rel))
