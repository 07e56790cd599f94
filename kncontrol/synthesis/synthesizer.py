"""Controller synthesis from a learned operator (paper §5).

:func:`synthesize` samples candidate policies quasi-randomly from the family's
box, predicts their accumulated cost with the learned model (any model with
``evaluate(cost, V, X0, family=...)``: the Koopman–Nemytskii operator, or the
input–state operator composed with the policy), and minimises the sampled
cost by kernel sum-of-squares (the parabola variant recovers ``v*``). An
optional local polish minimises the model's own predicted cost from ``v*``.
"""
from __future__ import annotations

import dataclasses
import time
import warnings
from dataclasses import dataclass, field

import numpy as np

from kncontrol._params import check_is_fitted, declare_params
from kncontrol._results import Result
from kncontrol.exceptions import NonFiniteCostWarning
from kncontrol._validation import SolverError
from kncontrol.learning.uncertainty import upper_bound
from kncontrol.policies.explicit import ExplicitController
from kncontrol.protocols import is_cost_model
from kncontrol.synthesis.pessimism import pessimistic_choice
from kncontrol.synthesis.plant_data import plant_cost
from kncontrol.synthesis.synthesis_steps import (OBJECTIVES, OPTIMIZERS, SYNTHESIZE_CONSTRAINTS,  # noqa: F401
                                                 candidate_policies, check_options, evaluation_plan, optimiser_stages)
from kncontrol.synthesis.trust import TRUST_LIMITS, TrustDiagnostics, trust_diagnostics  # noqa: F401 (re-exported)

__all__ = ["synthesize", "SynthesisResult", "TrustDiagnostics", "OPTIMIZERS", "TRUST_LIMITS"]


#: A predicted cost above this multiple of the largest cost of an orbit that stays in the
#: data's state box (and action range) is absurd: the prediction left the model's domain.
ABSURD_FACTOR = 100.0

#: With the relift formulation and more initial states than this, candidates are screened on this
#: many of them (seeded) and the pool of the best is judged on all.
SCREEN_STATES = 16


@dataclass(frozen=True, eq=False)
class SynthesisResult(Result):
    """What :func:`synthesize` found.

    Attributes
    ----------
    params : ndarray, shape (n_params,)
        The synthesised ``v*`` (after the polish, if any).
    predicted_cost : float
        The model's predicted cost at ``params``.
    controller : ExplicitController
        ``x -> u(x | v*)``.
    candidates : ndarray, shape (n_candidates, n_params)
        The sampled policies.
    candidate_costs : ndarray, shape (n_candidates,)
        Their predicted costs.
    optimizer_result : object
        The :class:`~kncontrol.optimize.KernelSOSResult` (or ``None``).
    sos_params : ndarray
        The optimiser's own answer (the parabola centre, or the best sample).
    sos_predicted_cost : float
        The model's predicted cost at ``sos_params``.
    polish : str
        The polish that ran (``"model"`` or ``"none"``).
    seconds : dict, default=dict()
        Wall-clock seconds of the steps of the synthesis, by name (``"total"`` included).
    rounds : tuple, default=()
        The :class:`~kncontrol.synthesis.rounds.RefinementRound`, one per round of
        :func:`~kncontrol.refine_synthesis` (empty for one shot).
    stage : str, default="best-sample"
        Which stage produced ``params``: ``"kernel-sos"`` (the parabola centre),
        ``"sos-interpolant"`` (the optimiser's polish of its interpolant), ``"best-sample"``
        or ``"polish"`` (the local search on the model).
    stage_costs : dict, default=dict()
        The model's predicted cost at each stage's point.
    diagnostics : TrustDiagnostics or None, default=None
        :class:`TrustDiagnostics`.
    objective : {"upper", "mean"}, default="mean"
        What chose ``params`` (``"mean"`` also where the model
        has no cost ensemble).
    confidence : float or None, default=None
        The upper bound's confidence level (``None`` for ``"mean"``).
    predicted_std : float or None, default=None
        The calibrated std of the predicted cost (mean over ``x0``) at ``params``
        (``None`` for ``"mean"``).
    upper_bound : float or None, default=None
        ``predicted_cost + Phi^{-1}(confidence) predicted_std`` (``None`` for ``"mean"``).
    """

    params: np.ndarray
    predicted_cost: float
    controller: ExplicitController
    candidates: np.ndarray
    candidate_costs: np.ndarray
    optimizer_result: object
    sos_params: np.ndarray
    sos_predicted_cost: float
    polish: str
    seconds: dict = field(default_factory=dict)
    rounds: tuple = ()
    stage: str = "best-sample"
    stage_costs: dict = field(default_factory=dict)
    diagnostics: TrustDiagnostics | None = None
    objective: str = "mean"
    confidence: float | None = None
    predicted_std: float | None = None
    upper_bound: float | None = None

    # to_dict(): plain numbers, lists and the law's own dict; the candidate arrays are left out
    _dict_fields = ("params", "predicted_cost", "controller", "n_candidates", "sos_params", "sos_predicted_cost",
                    "polish", "stage", "objective", "confidence", "predicted_std", "upper_bound", "stage_costs",
                    "seconds", "optimizer_result", "diagnostics", "rounds")

    def summary(self) -> str:
        p = ", ".join(f"{x:.4f}" for x in self.params)
        z = ", ".join(f"{x:.4f}" for x in self.sos_params)
        stages = ", ".join(f"{k} {v:.6g}" for k, v in self.stage_costs.items())
        text = (f"v* = ({p}), predicted cost {self.predicted_cost:.6g}, from the {self.stage} stage; "
                f"optimiser answer ({z}) with predicted cost {self.sos_predicted_cost:.6g}; "
                f"{len(self.candidates)} candidates" + (f"\nstage costs: {stages}" if stages else ""))
        if self.upper_bound is not None:
            text += (f"\nupper bound ({self.confidence:.0%}) {self.upper_bound:.6g} = mean {self.predicted_cost:.6g}"
                     f" + z std {self.predicted_std:.3g}")
        if self.rounds:
            text += "\n" + "\n".join(r.summary() for r in self.rounds)
        if self.diagnostics is not None:
            text += "\n" + self.diagnostics.summary()
        return text

    @property
    def n_candidates(self) -> int:
        """How many candidate policies were scored."""
        return int(len(self.candidates))

    def __repr__(self) -> str:
        return f"SynthesisResult({self.summary()})"


def _check_model(model, family):
    if not is_cost_model(model):
        raise TypeError(f"model must be a fitted KoopmanNemytskii or InputStateKoopman (a kncontrol.protocols."
                        f"CostModel); got {type(model).__name__}")
    check_is_fitted(model)
    from kncontrol.policies.family import PolicyFamily

    if not isinstance(family, PolicyFamily):
        raise TypeError(f"family must be a PolicyFamily; got {type(family).__name__}")
    if family.n_states != model.n_states_:
        raise ValueError(f"family {family.name!r} acts on {family.n_states} states; the model has {model.n_states_}")
    closed_loop = bool(model.policy_indexed)
    expected = family.n_params if closed_loop else family.n_actions
    if model.n_inputs_ != expected:
        what = "policy parameters" if closed_loop else "actions"
        raise ValueError(f"family {family.name!r} has {expected} {what}, but the model was fitted on "
                         f"{model.n_inputs_}: learn the model on this family's snapshots")


@declare_params(SYNTHESIZE_CONSTRAINTS)
def synthesize(model, family, cost, x0, n_candidates: int | str = "auto", optimizer: str = "kernel-sos",
               seed: int | None = 0, polish: str = "model", sos_options: dict | None = None,
               candidates=None, progress: bool = False, polish_evaluations: int | str = "auto",
               polish_iterations: int = 8, evaluate_options: dict | None = None,
               restrict_to_data: bool = True, validation=None, objective: str = "upper",
               confidence: float = 0.9, n_screen: int = 32, plant=None) -> SynthesisResult:
    """Synthesise an explicit feedback law ``u(. | v*)`` from a learned operator.

    Parameters
    ----------
    model : KoopmanNemytskii or InputStateKoopman
        A fitted :class:`~kncontrol.KoopmanNemytskii` (or any fitted model with
        ``evaluate(cost, V, X0, family=...)``, e.g. an input–state operator).
    family : PolicyFamily
        The policy family to search.
    cost : QuadraticCost
        The cost (horizon, discount, Q, R, Qf).
    x0 : array_like, shape (n_x0, n_states)
        Initial states the cost is averaged over (the
        paper: 50 random states in ``X``).
    n_candidates : int or str, default="auto"
        Number of candidate policies (scrambled Sobol in the search box; with relift and
        more than ``SCREEN_STATES`` initial states their costs are screened on a seeded subsample of
        the states, and the pool of stage points and best candidates is judged on all of them);
        ``"auto"``: 512 with the lifted recursion, 256 with relift (whose cost per policy
        is ``O(m)`` per state and step instead of the reduced recursion's shared ``O(|S|^2)``).
    optimizer : {"kernel-sos", "best-sample"}, default="kernel-sos"
        ``"kernel-sos"`` (Rudi et al., parabola variant) or ``"best-sample"``.
    seed : int or None, default=0
        Seed of the candidate sampler.
    polish : {"model", "none"}, default="model"
        ``"model"`` (a batched local trust-region search on the model's
        predicted cost, started at the optimiser's answer) or ``"none"``.
    sos_options : dict or None, default=None
        Keyword arguments for :func:`~kncontrol.kernel_sos_minimize`.
    candidates : array_like or None, default=None
        Explicit candidates ``(n, n_params)``, which replace the sampler's.
    progress : bool, default=False
        Show progress bars.
    polish_evaluations : int or str, default="auto"
        Budget of model evaluations for the polish (``"auto"``: as ``n_candidates``).
    polish_iterations : int, default=8
        Trust-region iterations of the polish (the radius halves
        each one); each evaluates ``polish_evaluations / polish_iterations``
        points, capped at ``4 n_terms + 8`` for the ``n_terms`` coefficients of a
        quadratic in the parameters and at least ``n_terms + 2``, rounded up to a
        power of two (Sobol balance).
    evaluate_options : dict or None, default=None
        Extra keyword arguments for ``model.evaluate`` (e.g.
        ``{"formulation": "relift"}``).
    restrict_to_data : bool, default=True
        Search only the part of the family's box where the snapshots'
        policies were sampled (a Koopman–Nemytskii model's ``input_box_``): outside it
        the policy kernel vanishes, the predicted successor falls to 0 and every policy
        looks cheap. When the box is cut, the result says so and a
        :class:`~kncontrol.TrustWarning` is raised.
    validation : Snapshots or None, default=None
        Held-out trajectory snapshots
        (:func:`~kncontrol.sample_trajectories`) of this family: the median relative
        error of the predicted horizon cost on their orbits is reported as
        ``diagnostics.holdout_cost_error``. Default: the validation orbits given to
        ``fit``, if any.
    objective : {"upper", "mean"}, default="upper"
        ``"mean"`` returns the minimiser of the predicted
        cost (the paper's). ``"upper"`` then screens the stage points and the ``n_screen`` best
        candidates by the upper confidence bound ``J_hat + Phi^{-1}(confidence) std`` of their
        predicted cost (:meth:`~kncontrol.KoopmanNemytskii.evaluate` with ``return_std=True``, on the
        mean over ``x0``) and returns the smallest bound: a corner that looks cheap only because
        the data do not cover it loses to a supported policy. Models without a cost ensemble (the
        input–state operator, the sparse solver) use ``"mean"``, and the diagnostics say so.
    confidence : float or None, default=0.9
        Confidence level of the upper bound, in ``(0.5, 1)``. ``None`` (with ``objective="mean"`` only)
        states no uncertainty: the cross-fitted cost ensemble is not fitted (it costs ``N_MEMBERS``
        refits and their calibration), so ``predicted_std`` is ``None`` and the diagnostics judge no
        std. :func:`~kncontrol.refine_synthesis` does this in its trust-region rounds, whose answers
        the plant checks.
    n_screen : int, default=32
        Candidates (best by the mean) screened by the upper bound.
    plant : Plant or None, default=None
        The plant (a :class:`~kncontrol.Plant`, or anything with ``step(x, a)``,
        ``x_bounds``, ``a_bounds``, ``n_states`` and ``n_actions``, such as a rig). The answer is then
        checked on it before it is returned: the law runs from every row of ``x0`` over the horizon
        (``n_x0 * horizon`` transitions), ``diagnostics.plant_cost`` and ``plant_cost_error`` record the
        measured cost and the prediction's error, and a :class:`~kncontrol.TrustWarning` fires when the
        error is above ``TRUST_LIMITS["holdout_cost_error"]``. The law itself is not changed
        (:func:`~kncontrol.refine_synthesis` chooses among laws the plant has run).

    Notes
    -----
    Candidates whose predicted cost is not finite, or above ``ABSURD_FACTOR`` times the
    cost of the worst orbit that stays in the data's boxes, are left out of the optimiser
    and counted (``diagnostics.n_excluded``). The kernel-SoS parabola centre is a stage
    only when its checks passed (``KernelSOSResult.success``); every stage's point is then
    scored on the model and the cheapest one starts the polish.

    Examples
    --------
    >>> from kncontrol import KoopmanNemytskii, QuadraticCost, sample_snapshots
    >>> from models import tank
    >>> p, f = tank.plant(), tank.policy_family()
    >>> model = KoopmanNemytskii().fit(sample_snapshots(p, f, 300, seed=0), family=f)
    >>> cost = QuadraticCost.create(1, 1, horizon=10)
    >>> res = synthesize(model, f, cost, x0=[[-1.5], [1.0], [1.8]], n_candidates=64)
    >>> bool(-1.0 <= res.params[0] <= 1.0), res.stage in ("kernel-sos", "sos-interpolant", "best-sample", "polish")
    (True, True)
    >>> res.diagnostics.formulation, res.diagnostics.in_support
    ('lifted', True)
    """
    t0 = time.perf_counter()
    _check_model(model, family)
    X0, polish_iterations, confidence, n_screen, eval_kw = check_options(
        model, family, cost, x0, plant, polish_iterations, confidence, n_screen, evaluate_options, objective)
    closed_loop = bool(model.policy_indexed)
    formulation, n_candidates, polish_evaluations = evaluation_plan(model, cost, eval_kw, n_candidates,
                                                                    polish_evaluations)
    search_box, shrunk = _search_box(model, family, restrict_to_data and closed_loop)
    V = candidate_policies(family, search_box, candidates, n_candidates, seed)

    # relift costs O(m) per policy, state and step: screen on a seeded subsample of the states, then
    # judge the pool of stage points and best candidates on all of them (pessimistic_choice)
    screened = formulation == "relift" and X0.shape[0] > SCREEN_STATES and closed_loop
    X0s = (X0[np.sort(np.random.default_rng(0 if seed is None else seed).choice(X0.shape[0], SCREEN_STATES,
                                                                                 replace=False))]
           if screened else X0)

    def predicted(Vq):
        with warnings.catch_warnings():   # overflowed candidates are counted below, not warned one batch at a time
            warnings.simplefilter("ignore", NonFiniteCostWarning)
            return model.evaluate(cost, Vq, X0s, family=family, **eval_kw).mean(axis=1)

    t1 = time.perf_counter()
    J_all = predicted(V)
    t_eval = time.perf_counter() - t1
    limit = ABSURD_FACTOR * _box_cost(model, family, cost, search_box)
    ok = np.isfinite(J_all) & (J_all <= limit)
    n_excluded = int(np.count_nonzero(~ok))
    if np.count_nonzero(ok) < family.n_params + 2:
        raise SolverError(f"the model predicted a non-finite or absurd cost (above {limit:.3g}) for {n_excluded} "
                          f"of {len(J_all)} candidate policies; too few remain to optimise over. Check the model's "
                          "multi-step stability (model.formulation_for, model.spectral_radius) or refit it")
    V_ok, J = V[ok], J_all[ok]

    def predicted_safe(Vq):
        Jq = predicted(Vq)
        return np.where(np.isfinite(Jq) & (Jq <= limit), Jq, np.inf)

    t2 = time.perf_counter()
    opt_result, stage_points, stage_costs = optimiser_stages(V_ok, J, search_box, optimizer, sos_options,
                                                             predicted_safe)
    names = list(stage_points)
    z_name = "kernel-sos" if "kernel-sos" in stage_points else "best-sample"
    z, Jz = stage_points[z_name], stage_costs[z_name]
    start_name = min(names, key=lambda k: (stage_costs[k], names.index(k)))
    start, J_start = stage_points[start_name], stage_costs[start_name]
    t_opt = time.perf_counter() - t2

    t3 = time.perf_counter()
    v_star, J_star, stage = start, J_start, start_name
    if polish == "model":
        v_pol, J_pol = _polish(predicted_safe, start, J_start, search_box, V_ok, J, iterations=polish_iterations,
                               budget=polish_evaluations)
        stage_costs["polish"] = float(J_pol)
        if J_pol < J_start:
            v_star, J_star, stage = v_pol, J_pol, "polish"
    t_pol = time.perf_counter() - t3

    t5 = time.perf_counter()
    bound = pessimistic_choice(model, family, cost, X0, objective, confidence, n_screen, eval_kw, V_ok, J,
                                dict(stage_points, **({"polish": v_star} if stage == "polish" else {})),
                                v_star, stage, exact=screened)
    v_star, J_star, stage, bound = _apply_bound(bound, v_star, J_star, stage, confidence)
    t_ucb = time.perf_counter() - t5

    t4 = time.perf_counter()
    with np.errstate(all="ignore"):         # a diverging orbit is an inf cost, reported as such
        measured = None if plant is None else plant_cost(plant, family, cost, v_star, X0)
    diagnostics = trust_diagnostics(model, family, cost, X0, v_star, J_star, formulation, eval_kw, n_excluded,
                                     len(J_all), search_box, shrunk, validation, opt_result, bound, measured)
    t_diag = time.perf_counter() - t4
    return _result(model, family, cost, X0, optimizer, evaluate_options, V, J_all, opt_result, z, Jz, polish,
                   v_star, J_star, stage, stage_costs, diagnostics, bound, confidence,
                   {"evaluate": t_eval, "optimize": t_opt, "polish": t_pol, "upper_bound": t_ucb,
                    "diagnostics": t_diag}, t0)


def _apply_bound(bound, v_star, J_star, stage, confidence):
    """The pessimistic screen's answer where it chose one; else the mean's, with its bound filled in."""
    if bound.chosen is not None:
        return bound.chosen, bound.mean, bound.stage, bound
    if bound.std is not None and bound.objective == "upper":
        bound = dataclasses.replace(bound, mean=J_star, upper=float(upper_bound(J_star, bound.std, confidence)))
    elif bound.std is not None:
        bound = dataclasses.replace(bound, mean=J_star)
    return v_star, J_star, stage, bound


def _result(model, family, cost, X0, optimizer, evaluate_options, V, J_all, opt_result, z, Jz, polish, v_star,
            J_star, stage, stage_costs, diagnostics, bound, confidence, seconds, t0) -> "SynthesisResult":
    """The law (with its provenance in the controller's metadata) and the :class:`SynthesisResult`."""
    meta = {"source": f"kncontrol.synthesize ({type(model).__name__}, {optimizer})",
            "data_hash": getattr(model, "data_hash_", None), "predicted_cost": J_star,
            "cost": {"horizon": cost.horizon, "discount": cost.discount, "Q": cost.Q.tolist(),
                     "R": cost.R.tolist(), "Qf": cost.Qf.tolist()},
            "n_candidates": int(len(V)), "n_x0": int(X0.shape[0]), "stage": stage,
            "trust": diagnostics.to_dict()}
    if evaluate_options:
        meta["evaluate_options"] = dict(evaluate_options)
    controller = family.fixed(v_star, name=f"{family.name}-synthesised", metadata=meta)
    return SynthesisResult(params=v_star, predicted_cost=J_star, controller=controller, candidates=V,
                           candidate_costs=J_all, optimizer_result=opt_result, sos_params=z,
                           sos_predicted_cost=Jz, polish=polish, stage=stage, stage_costs=stage_costs,
                           diagnostics=diagnostics, objective=bound.objective,
                           confidence=confidence if bound.objective == "upper" else None,
                           predicted_std=bound.std, upper_bound=bound.upper,
                           seconds=dict(seconds, total=time.perf_counter() - t0))


def _search_box(model, family, restrict: bool):
    """The family's box, cut to the box the model's policy data were sampled in."""
    fb = np.asarray(family.bounds, float)
    data_box = getattr(model, "input_box_", None)
    if not restrict or data_box is None or np.shape(data_box) != fb.shape:
        return fb, False
    lo = np.maximum(fb[:, 0], data_box[:, 0])
    hi = np.minimum(fb[:, 1], data_box[:, 1])
    if np.any(lo >= hi):
        raise ValueError(f"the family's box {fb.tolist()} does not overlap the box the snapshots' policies were "
                         f"sampled in, {np.asarray(data_box).tolist()}: the model knows nothing about these policies")
    tol = 1e-9 * (fb[:, 1] - fb[:, 0])
    shrunk = bool(np.any(lo > fb[:, 0] + tol) or np.any(hi < fb[:, 1] - tol))
    return np.stack([lo, hi], axis=1), shrunk


def _box_cost(model, family, cost, search_box) -> float:
    """Cost of the worst orbit that stays in the data's state box with actions the family takes there.

    Quadratic forms on a box peak at a vertex; actions are taken at the state box's
    vertices under the search box's vertices (and 64 seeded interior points of each).
    """
    from itertools import product

    from kncontrol.data.snapshots import sample_box

    xb = np.asarray(getattr(model, "state_box_"), float)
    def vertices(b, cap=256):
        if b.shape[0] <= 8:
            return np.array(list(product(*b)), float)
        return sample_box(b, cap, "sobol", 0)
    Xv = np.vstack([vertices(xb), sample_box(xb, 64, "sobol", 1)])
    Vv = np.vstack([vertices(search_box), sample_box(search_box, 64, "sobol", 2)])
    q = float(np.max(np.einsum("ni,ij,nj->n", Xv, cost.Q, Xv)))
    qf = float(np.max(np.einsum("ni,ij,nj->n", Xv, cost.Qf, Xv)))
    A = family.outer_unchecked(Xv, Vv).reshape(-1, family.n_actions)
    r = float(np.max(np.einsum("ni,ij,nj->n", A, cost.R, A)))
    w = cost.weights()
    return float(np.sum(w) * (q + r) + qf) if np.isfinite(q + r + qf) else float("inf")


def _polish(predicted, z, Jz, bounds, V, J, iterations: int = 8, seed: int = 0, budget: int = 512):
    """Local trust-region polish on the model's predicted cost, in batches.

    Starts at the better of the optimiser's answer and the best candidate;
    each iteration evaluates a batch of Sobol points in a box of half-width
    ``w`` around the incumbent (one batched ``evaluate``), fits a quadratic
    by least squares and tries its minimiser (clipped to the box and to
    ``2 w``). The radius halves each iteration, so the polish stays in the
    basin the global optimiser chose.
    """
    from scipy.stats import qmc

    lo, hi = bounds[:, 0], bounds[:, 1]
    width = hi - lo
    d = len(z)
    i_best = int(np.argmin(J))
    c, Jc = (z, Jz) if Jz <= J[i_best] else (V[i_best].copy(), float(J[i_best]))
    w = 0.05 * width
    n_terms = (d + 1) * (d + 2) // 2
    want = min(4 * n_terms + 8, max(n_terms + 2, budget // iterations))
    n_batch = 1 << int(np.ceil(np.log2(want)))   # Sobol balance wants a power of 2
    sob = qmc.Sobol(d, scramble=True, seed=seed)
    for _ in range(iterations):
        U = 2.0 * sob.random(n_batch) - 1.0
        S = np.clip(c + U * w, lo, hi)
        JS = predicted(S)
        k = int(np.argmin(JS))
        if JS[k] < Jc:
            c_new, J_new = S[k], float(JS[k])
        else:
            c_new, J_new = c, Jc
        # quadratic model in scaled coordinates around c, on the points with a finite predicted cost
        fin = np.isfinite(JS)
        if np.count_nonzero(fin) < n_terms:
            c, Jc = c_new, J_new
            w = 0.5 * w
            continue
        Zs = (S[fin] - c) / w
        cols = [np.ones(len(Zs))] + [Zs[:, i] for i in range(d)] + \
               [Zs[:, i] * Zs[:, j] for i in range(d) for j in range(i, d)]
        coef, *_ = np.linalg.lstsq(np.stack(cols, 1), JS[fin], rcond=None)
        g, H = coef[1:d + 1], np.zeros((d, d))
        idx = d + 1
        for i in range(d):
            for j in range(i, d):
                H[i, j] = H[j, i] = coef[idx] * (2.0 if i == j else 1.0)
                idx += 1
        if np.all(np.isfinite(H)) and np.all(np.isfinite(g)) and np.all(np.linalg.eigvalsh(H) > 0):
            step = np.clip(-np.linalg.solve(H, g), -2.0, 2.0)
            cand = np.clip(c + step * w, lo, hi)
            Jq = float(predicted(cand[None, :])[0])
            if Jq < J_new:
                c_new, J_new = cand, Jq
        c, Jc = c_new, J_new
        w = 0.5 * w
    return c, Jc
