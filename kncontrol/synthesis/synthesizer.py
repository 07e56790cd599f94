"""Controller synthesis from a learned operator (paper §5).

:func:`synthesize` samples candidate policies quasi-randomly from the family's
box, predicts their accumulated cost with the learned model (any model with
``evaluate(cost, V, X0, family=...)``: the Koopman–Nemytskii operator, or the
input–state operator composed with the policy), and minimises the sampled
cost by kernel sum-of-squares (the parabola variant recovers ``v*``). An
optional local polish minimises the model's own predicted cost from ``v*``.
"""
from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import numpy as np

from kncontrol._params import check_is_fitted
from kncontrol.learning.policy_evaluation import PolicyEvaluation
from kncontrol._validation import (SolverError, TrustWarning, as_batch, check_in_box, check_no_kwargs,
                                  check_positive, check_seed)
from kncontrol.policies.explicit import ExplicitController

__all__ = ["synthesize", "SynthesisResult", "TrustDiagnostics", "OPTIMIZERS", "TRUST_LIMITS"]

OPTIMIZERS = ("kernel-sos", "best-sample")

#: Thresholds above which :func:`synthesize` raises a :class:`~kncontrol.TrustWarning`:
#: relative gap between the lifted and relift predicted costs at v*, relative held-out
#: cost-prediction error, share of candidates excluded as non-finite or absurd, and the
#: spectral radius of the lifted propagator at v* (lifted formulation only).
TRUST_LIMITS = {"relift_gap": 0.2, "holdout_cost_error": 0.2, "excluded_share": 0.1, "spectral_radius": 1.0}

#: A predicted cost above this multiple of the largest cost of an orbit that stays in the
#: data's state box (and action range) is absurd: the prediction left the model's domain.
ABSURD_FACTOR = 100.0


@dataclass(frozen=True)
class TrustDiagnostics:
    """Why (or why not) to believe a synthesised law; printed by :meth:`SynthesisResult.summary`.

    Attributes
    ----------
    formulation : str — the policy-evaluation formulation used (``"lifted"``, ``"relift"``).
    relift_gap : float or None — ``|J_lifted(v*) - J_relift(v*)| / J_relift(v*)``: how much the
        two predictors of the same model disagree at the answer.
    spectral_radius : float or None — of the lifted closed-loop propagator at ``v*``
        (:meth:`~kncontrol.KoopmanNemytskii.spectral_radius`).
    in_support : bool — ``v*`` lies in the box the snapshots' policies were sampled in and
        the policy kernel at ``v*`` sees at least ``n_params + 1`` samples.
    holdout_cost_error : float or None — median ``|J_hat - J| / J`` of the horizon cost over
        held-out orbits (``validation`` of :func:`synthesize` or of ``fit``); ``None`` without them.
    n_excluded : int — candidates whose predicted cost was non-finite or absurd.
    search_box : ndarray (n_params, 2) — the box searched.
    box_shrunk : bool — the family's box was cut to the data's policy box.
    sos_failed_checks : tuple of str — the kernel-SoS checks that failed
        (:attr:`~kncontrol.KernelSOSResult.failed_checks`); the parabola centre is then not a stage.
    n_sos_outliers : int — candidate values kernel SoS left out above its outlier fence.
    warnings : tuple of str — the reasons a :class:`~kncontrol.TrustWarning` was raised (empty: none).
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

    @property
    def trusted(self) -> bool:
        return not self.warnings

    def summary(self) -> str:
        f = lambda v: "n/a" if v is None else f"{v:.3g}"  # noqa: E731
        lines = [f"formulation {self.formulation}; lifted-relift gap {f(self.relift_gap)}; "
                 f"spectral radius {f(self.spectral_radius)}; in support {self.in_support}; "
                 f"held-out cost error {f(self.holdout_cost_error)}; excluded candidates {self.n_excluded}"
                 + ("; search box cut to the data" if self.box_shrunk else "")
                 + (f"; kernel-SoS checks failed: {list(self.sos_failed_checks)}" if self.sos_failed_checks else "")]
        lines += [f"TrustWarning: {w}" for w in self.warnings] or ["no trust warning"]
        return "\n".join(lines)

    def to_dict(self) -> dict:
        return {"formulation": self.formulation, "relift_gap": self.relift_gap,
                "spectral_radius": self.spectral_radius, "in_support": bool(self.in_support),
                "holdout_cost_error": self.holdout_cost_error, "n_excluded": int(self.n_excluded),
                "search_box": np.asarray(self.search_box).tolist(), "box_shrunk": bool(self.box_shrunk),
                "warnings": list(self.warnings), "sos_failed_checks": list(self.sos_failed_checks),
                "n_sos_outliers": int(self.n_sos_outliers)}


@dataclass(frozen=True, eq=False)
class SynthesisResult:
    """What :func:`synthesize` found.

    Attributes
    ----------
    params : ndarray (n_params,) — the synthesised ``v*`` (after the polish, if any).
    predicted_cost : float — the model's predicted cost at ``params``.
    controller : ExplicitController — ``x -> u(x | v*)``.
    candidates, candidate_costs : the sampled policies and their predicted costs.
    optimizer_result : the :class:`~kncontrol.optimize.KernelSOSResult` (or ``None``).
    sos_params : the optimiser's own answer (the parabola centre, or the best sample).
    stage : which stage produced ``params``: ``"kernel-sos"`` (the parabola centre),
        ``"sos-interpolant"`` (the optimiser's polish of its interpolant), ``"best-sample"``
        or ``"polish"`` (the local search on the model).
    stage_costs : the model's predicted cost at each stage's point.
    diagnostics : :class:`TrustDiagnostics`.
    rounds : one dict per round of :func:`~kncontrol.refine_synthesis` (empty for one shot).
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
    rounds: list = field(default_factory=list)
    stage: str = "best-sample"
    stage_costs: dict = field(default_factory=dict)
    diagnostics: TrustDiagnostics | None = None

    def summary(self) -> str:
        p = ", ".join(f"{x:.4f}" for x in self.params)
        z = ", ".join(f"{x:.4f}" for x in self.sos_params)
        stages = ", ".join(f"{k} {v:.6g}" for k, v in self.stage_costs.items())
        text = (f"v* = ({p}), predicted cost {self.predicted_cost:.6g}, from the {self.stage} stage; "
                f"optimiser answer ({z}) with predicted cost {self.sos_predicted_cost:.6g}; "
                f"{len(self.candidates)} candidates" + (f"\nstage costs: {stages}" if stages else ""))
        if self.rounds:
            text += "\n" + "\n".join(
                f"round {r['round']}: v* = ({', '.join(f'{x:.4f}' for x in r['params'])}), predicted "
                f"{r['predicted_cost']:.6g}, true {r['true_cost']:.6g}, {r['n_snapshots']} snapshots"
                for r in self.rounds)
        if self.diagnostics is not None:
            text += "\n" + self.diagnostics.summary()
        return text

    def to_dict(self) -> dict:
        """Plain numbers, lists and the law's own dict (JSON-ready); the candidate arrays are left out."""
        def num(x):
            return None if x is None else float(x)

        opt = self.optimizer_result
        return {"params": np.asarray(self.params).tolist(), "predicted_cost": num(self.predicted_cost),
                "controller": self.controller.to_dict(), "n_candidates": int(len(self.candidates)),
                "sos_params": np.asarray(self.sos_params).tolist(), "sos_predicted_cost": num(self.sos_predicted_cost),
                "polish": self.polish, "stage": self.stage,
                "stage_costs": {k: num(v) for k, v in self.stage_costs.items()},
                "seconds": {k: num(v) for k, v in self.seconds.items()},
                "optimizer_result": None if opt is None else opt.to_dict(),
                "diagnostics": None if self.diagnostics is None else self.diagnostics.to_dict(),
                "rounds": [{k: (np.asarray(v).tolist() if isinstance(v, np.ndarray) else v) for k, v in r.items()}
                           for r in self.rounds]}

    def __repr__(self) -> str:
        return f"SynthesisResult({self.summary()})"


def _check_model(model, family):
    from kncontrol.learning.edmd import KernelEDMD

    if not isinstance(model, KernelEDMD):
        raise TypeError(f"model must be a fitted KoopmanNemytskii or InputStateKoopman; got {type(model).__name__}")
    check_is_fitted(model)
    from kncontrol.policies.family import PolicyFamily

    if not isinstance(family, PolicyFamily):
        raise TypeError(f"family must be a PolicyFamily; got {type(family).__name__}")
    if family.n_states != model.n_states_:
        raise ValueError(f"family {family.name!r} acts on {family.n_states} states; the model has {model.n_states_}")
    closed_loop = isinstance(model, PolicyEvaluation)
    expected = family.n_params if closed_loop else family.n_actions
    if model.n_inputs_ != expected:
        what = "policy parameters" if closed_loop else "actions"
        raise ValueError(f"family {family.name!r} has {expected} {what}, but the model was fitted on "
                         f"{model.n_inputs_}: learn the model on this family's snapshots")


def synthesize(model, family, cost, x0, n_candidates: int | str = "auto", optimizer: str = "kernel-sos",
               seed: int | None = 0, polish: str = "model", sos_options: dict | None = None,
               candidates=None, progress: bool = False, polish_evaluations: int | str = "auto",
               polish_iterations: int = 8, evaluate_options: dict | None = None,
               restrict_to_data: bool = True, validation=None, **kwargs) -> SynthesisResult:
    """Synthesise an explicit feedback law ``u(. | v*)`` from a learned operator.

    Parameters
    ----------
    model : fitted :class:`~kncontrol.KoopmanNemytskii` (or any fitted model with
        ``evaluate(cost, V, X0, family=...)``, e.g. an input–state operator).
    family : the :class:`~kncontrol.PolicyFamily` to search.
    cost : :class:`~kncontrol.QuadraticCost` (horizon, discount, Q, R, Qf).
    x0 : (n_x0, n_states) initial states the cost is averaged over (the
        paper: 50 random states in ``X``).
    n_candidates : number of candidate policies (scrambled Sobol in the search box);
        ``"auto"``: 512 with the lifted recursion, 256 with relift (whose cost per policy
        is ``O(m)`` per state and step instead of the reduced recursion's shared ``O(|S|^2)``).
    optimizer : ``"kernel-sos"`` (Rudi et al., parabola variant) or ``"best-sample"``.
    seed : seed of the candidate sampler.
    polish : ``"model"`` (a batched local trust-region search on the model's
        predicted cost, started at the optimiser's answer) or ``"none"``.
    sos_options : keyword arguments for :func:`~kncontrol.kernel_sos_minimize`.
    polish_evaluations : budget of model evaluations for the polish (``"auto"``: as ``n_candidates``).
    polish_iterations : trust-region iterations of the polish (the radius halves
        each one); each evaluates ``polish_evaluations / polish_iterations``
        points, capped at ``4 n_terms + 8`` for the ``n_terms`` coefficients of a
        quadratic in the parameters and at least ``n_terms + 2``, rounded up to a
        power of two (Sobol balance).
    candidates : optional explicit candidate array (overrides the sampler).
    evaluate_options : extra keyword arguments for ``model.evaluate`` (e.g.
        ``{"formulation": "relift"}``).
    restrict_to_data : search only the part of the family's box where the snapshots'
        policies were sampled (a Koopman–Nemytskii model's ``input_box_``): outside it
        the policy kernel vanishes, the predicted successor falls to 0 and every policy
        looks cheap. When the box is cut, the result says so and a
        :class:`~kncontrol.TrustWarning` is raised.
    validation : optional held-out trajectory snapshots
        (:func:`~kncontrol.sample_trajectories`) of this family: the median relative
        error of the predicted horizon cost on their orbits is reported as
        ``diagnostics.holdout_cost_error``. Default: the validation orbits given to
        ``fit``, if any.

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
    check_no_kwargs(kwargs, "synthesize")
    from kncontrol.systems.cost import QuadraticCost
    from kncontrol.data.snapshots import sample_box

    t0 = time.perf_counter()
    _check_model(model, family)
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
    if evaluate_options is not None and not isinstance(evaluate_options, dict):
        raise TypeError(f"evaluate_options must be a dict of model.evaluate keywords; "
                        f"got {type(evaluate_options).__name__}")
    eval_kw = dict(evaluate_options or {})
    closed_loop = isinstance(model, PolicyEvaluation)
    formulation = eval_kw.get("formulation", "auto")
    if formulation == "auto":
        formulation = model.formulation_for(cost.horizon) if isinstance(model, PolicyEvaluation) else "lifted"
    if isinstance(model, PolicyEvaluation) or "formulation" in eval_kw:
        eval_kw["formulation"] = formulation
    budget = 256 if formulation == "relift" else 512
    n_candidates = budget if isinstance(n_candidates, str) and n_candidates == "auto" else n_candidates
    polish_evaluations = (budget if isinstance(polish_evaluations, str) and polish_evaluations == "auto"
                          else polish_evaluations)
    polish_evaluations = check_positive(polish_evaluations, "polish_evaluations", integer=True)

    search_box, shrunk = _search_box(model, family, restrict_to_data and closed_loop)
    if candidates is None:
        n_candidates = check_positive(n_candidates, "n_candidates", integer=True)
        if n_candidates < family.n_params + 2:
            raise ValueError(f"n_candidates must be at least n_params + 2 = {family.n_params + 2}; got {n_candidates}")
        V = sample_box(search_box, n_candidates, "sobol", seed)
    else:
        V = family.check_params(candidates, "candidates")
        if V.shape[0] < family.n_params + 2:
            raise ValueError(f"candidates must hold at least n_params + 2 = {family.n_params + 2} policies; "
                             f"got {V.shape[0]}")
        if np.unique(V, axis=0).shape[0] < V.shape[0]:
            raise ValueError(f"candidates has {V.shape[0] - np.unique(V, axis=0).shape[0]} duplicate row(s); "
                             "give distinct policies")

    def predicted(Vq):
        with warnings.catch_warnings():   # overflowed candidates are counted below, not warned one batch at a time
            warnings.filterwarnings("ignore", message="KoopmanNemytskii.evaluate", category=RuntimeWarning)
            return model.evaluate(cost, Vq, X0, family=family, **eval_kw).mean(axis=1)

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
    opt_result = None
    lo, hi = search_box[:, 0], search_box[:, 1]
    i_best = int(np.argmin(J))
    stage_points = {"best-sample": V_ok[i_best]}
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
    stage_costs = {k: float(j) for k, j in zip(names, Js)}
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

    t4 = time.perf_counter()
    diagnostics = _trust_diagnostics(model, family, cost, X0, v_star, J_star, formulation, eval_kw, n_excluded,
                                     len(J_all), search_box, shrunk, validation, opt_result)
    t_diag = time.perf_counter() - t4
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
                           diagnostics=diagnostics,
                           seconds={"evaluate": t_eval, "optimize": t_opt, "polish": t_pol,
                                    "diagnostics": t_diag, "total": time.perf_counter() - t0})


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


def _trust_diagnostics(model, family, cost, X0, v_star, J_star, formulation, eval_kw, n_excluded, n_candidates,
                       search_box, shrunk, validation, opt_result=None) -> TrustDiagnostics:
    """Measure, at ``v*``, what the model can vouch for; raise a :class:`TrustWarning` where it cannot."""
    reasons = []
    closed_loop = isinstance(model, PolicyEvaluation)
    v1 = v_star[None, :]
    # the other formulation of the same model at v*
    gap = None
    if isinstance(model, PolicyEvaluation) or "formulation" in eval_kw:
        other = "relift" if formulation == "lifted" else "lifted"
        kw = {k: v for k, v in eval_kw.items() if k not in ("formulation", "action_cost", "method")}
        if not isinstance(model, PolicyEvaluation):
            kw["action_cost"] = "plugin"
        try:
            with np.errstate(all="ignore"):
                J_other = float(model.evaluate(cost, v1, X0, family=family, formulation=other, **kw).mean())
        except (ValueError, TypeError):   # a model without that formulation
            J_other = None
        if J_other is not None:
            J_rel = J_star if formulation == "relift" else J_other
            gap = float(abs(J_star - J_other) / max(abs(J_rel), 1e-300)) if np.isfinite(J_other) else float("inf")
    rho = model.spectral_radius(v_star) if isinstance(model, PolicyEvaluation) else None
    in_support = True
    if closed_loop:
        data_box = getattr(model, "input_box_", None)
        if data_box is not None:
            in_support = bool(np.all(v_star >= data_box[:, 0] - 1e-12) and np.all(v_star <= data_box[:, 1] + 1e-12))
        kv = model.input_kernel_.gram(v1, model.W_)[0]
        in_support = in_support and int(np.count_nonzero(kv)) >= family.n_params + 1
    holdout = _holdout_cost_error(model, family, cost, validation, eval_kw)
    limits = TRUST_LIMITS
    if shrunk:
        reasons.append(f"the family's box was cut to the data's policy box {np.round(search_box, 6).tolist()}: "
                       "policies outside it have no data")
    if gap is not None and gap > limits["relift_gap"]:
        reasons.append(f"the lifted and relift predictions of the cost at v* differ by {gap:.1%} "
                       f"(limit {limits['relift_gap']:.0%})")
    if holdout is not None and holdout > limits["holdout_cost_error"]:
        reasons.append(f"the held-out cost-prediction error is {holdout:.1%} (limit {limits['holdout_cost_error']:.0%})")
    if n_excluded > limits["excluded_share"] * n_candidates:
        reasons.append(f"{n_excluded} of {n_candidates} candidates had non-finite or absurd predicted costs")
    if formulation == "lifted" and rho is not None and rho > limits["spectral_radius"]:
        reasons.append(f"the lifted propagator's spectral radius at v* is {rho:.3g} > 1: the lifted recursion grows")
    if not in_support:
        reasons.append("v* lies outside the support of the snapshots' policies")
    for r in reasons:
        warnings.warn(f"synthesize: {r}; see result.diagnostics", TrustWarning, stacklevel=3)
    sos_failed = tuple(opt_result.failed_checks or ()) if opt_result is not None else ()
    n_out = int(opt_result.n_outliers or 0) if opt_result is not None else 0
    return TrustDiagnostics(formulation=formulation, relift_gap=gap, spectral_radius=rho, in_support=in_support,
                            holdout_cost_error=holdout, n_excluded=n_excluded, search_box=search_box,
                            box_shrunk=shrunk, warnings=tuple(reasons), sos_failed_checks=sos_failed,
                            n_sos_outliers=n_out)


def _holdout_cost_error(model, family, cost, validation, eval_kw):
    """Median relative error of the predicted horizon cost over held-out orbits, or ``None``."""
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
        if batch is None or batch.states.shape[1] - 1 < cost.horizon:
            return None
    T = cost.horizon
    states, actions = batch.states[:, : T + 1], batch.actions[:, :T]
    true = cost.of_trajectory(states, actions)
    with np.errstate(all="ignore"):
        pred = np.array([model.evaluate(cost, v[None], x0[None], family=family, **eval_kw)[0, 0]
                         for v, x0 in zip(batch.v, batch.x0)])
    rel = np.abs(pred - true) / np.maximum(np.abs(true), 1e-300)
    rel = np.where(np.isfinite(rel), rel, np.inf)
    return float(np.median(rel))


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
