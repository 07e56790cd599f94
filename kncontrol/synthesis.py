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
from dataclasses import dataclass, field

import numpy as np

from ._validation import NotFittedError, as_batch, check_in_box, check_no_kwargs, check_positive
from .controller import ExplicitController

__all__ = ["synthesize", "SynthesisResult", "OPTIMIZERS"]

OPTIMIZERS = ("kernel-sos", "best-sample")


@dataclass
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
    rounds : one dict per refinement round, when :func:`synthesize` refined.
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

    def summary(self) -> str:
        p = ", ".join(f"{x:.4f}" for x in self.params)
        z = ", ".join(f"{x:.4f}" for x in self.sos_params)
        return (f"v* = ({p}), predicted cost {self.predicted_cost:.6g}; optimiser answer ({z}) "
                f"with predicted cost {self.sos_predicted_cost:.6g}; {len(self.candidates)} candidates")

    def __repr__(self) -> str:
        return f"SynthesisResult({self.summary()})"


def _check_model(model, family):
    if not hasattr(model, "evaluate"):
        raise TypeError(f"model must be a fitted operator with an evaluate() method; got {type(model).__name__}")
    if not hasattr(model, "Theta_"):
        raise NotFittedError(f"synthesis needs a fitted model: call {type(model).__name__}.fit(snapshots) first")
    from .policy import PolicyFamily

    if not isinstance(family, PolicyFamily):
        raise TypeError(f"family must be a PolicyFamily; got {type(family).__name__}")
    if family.n_states != model.n_states_:
        raise ValueError(f"family {family.name!r} acts on {family.n_states} states; the model has {model.n_states_}")
    closed_loop = getattr(model, "_input_name", "v") == "v"
    expected = family.n_params if closed_loop else family.n_actions
    if model.n_inputs_ != expected:
        what = "policy parameters" if closed_loop else "actions"
        raise ValueError(f"family {family.name!r} has {expected} {what}, but the model was fitted on "
                         f"{model.n_inputs_}: learn the model on this family's snapshots")


def synthesize(model, family, cost, x0, n_candidates: int = 512, optimizer: str = "kernel-sos",
               seed: int | None = 0, polish: str = "model", sos_options: dict | None = None,
               candidates=None, progress: bool = False, polish_evaluations: int = 512,
               polish_iterations: int = 8, evaluate_options: dict | None = None, **kwargs) -> SynthesisResult:
    """Synthesise an explicit feedback law ``u(. | v*)`` from a learned operator.

    Parameters
    ----------
    model : fitted :class:`~kncontrol.KoopmanNemytskii` (or any fitted model with
        ``evaluate(cost, V, X0, family=...)``, e.g. an input–state operator).
    family : the :class:`~kncontrol.PolicyFamily` to search.
    cost : :class:`~kncontrol.QuadraticCost` (horizon, discount, Q, R, Qf).
    x0 : (n_x0, n_states) initial states the cost is averaged over (the
        paper: 50 random states in ``X``).
    n_candidates : number of candidate policies (scrambled Sobol in ``family.bounds``).
    optimizer : ``"kernel-sos"`` (Rudi et al., parabola variant) or ``"best-sample"``.
    seed : seed of the candidate sampler.
    polish : ``"model"`` (a batched local trust-region search on the model's
        predicted cost, started at the optimiser's answer) or ``"none"``.
    sos_options : keyword arguments for :func:`~kncontrol.kernel_sos_minimize`.
    polish_evaluations : budget of model evaluations for the polish.
    polish_iterations : trust-region iterations of the polish (the radius halves
        each one); each evaluates ``polish_evaluations / polish_iterations``
        points (rounded up to a power of two, at least enough for a quadratic fit).
    candidates : optional explicit candidate array (overrides the sampler).
    evaluate_options : extra keyword arguments for ``model.evaluate`` (e.g.
        ``{"formulation": "relift"}`` for an :class:`~kncontrol.InputStateKoopman`).

    Examples
    --------
    >>> from kncontrol import KoopmanNemytskii, QuadraticCost, sample_snapshots
    >>> from models import tank
    >>> p, f = tank.plant(), tank.policy_family()
    >>> model = KoopmanNemytskii().fit(sample_snapshots(p, f, 300, seed=0), family=f)
    >>> cost = QuadraticCost.create(1, 1, horizon=10)
    >>> res = synthesize(model, f, cost, x0=[[-1.5], [1.0], [1.8]], n_candidates=64)
    >>> bool(-1.0 <= res.params[0] <= 1.0)
    True
    """
    check_no_kwargs(kwargs, "synthesize")
    from .cost import QuadraticCost
    from .snapshots import sample_box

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
    polish_evaluations = check_positive(polish_evaluations, "polish_evaluations", integer=True)
    polish_iterations = check_positive(polish_iterations, "polish_iterations", integer=True)
    if candidates is None:
        n_candidates = check_positive(n_candidates, "n_candidates", integer=True)
        if n_candidates < family.n_params + 2:
            raise ValueError(f"n_candidates must be at least n_params + 2 = {family.n_params + 2}; got {n_candidates}")
        V = sample_box(family.bounds, n_candidates, "sobol", seed)
    else:
        V = family.check_params(candidates, "candidates")

    if evaluate_options is not None and not isinstance(evaluate_options, dict):
        raise TypeError(f"evaluate_options must be a dict of model.evaluate keywords; "
                        f"got {type(evaluate_options).__name__}")
    eval_kw = dict(evaluate_options or {})

    def predicted(Vq):
        return model.evaluate(cost, Vq, X0, family=family, **eval_kw).mean(axis=1)

    t1 = time.perf_counter()
    J = predicted(V)
    t_eval = time.perf_counter() - t1
    if not np.all(np.isfinite(J)):
        bad = int(np.count_nonzero(~np.isfinite(J)))
        raise ValueError(f"the model predicted a non-finite cost for {bad} of {len(J)} candidate policies")

    t2 = time.perf_counter()
    opt_result = None
    if optimizer == "kernel-sos":
        from .optimize import kernel_sos_minimize

        opts = {"bounds": family.bounds, "polish": True}
        opts.update(sos_options or {})
        opt_result = kernel_sos_minimize(V, J, **opts)
        z = opt_result.minimizer if opt_result.minimizer is not None else opt_result.polished_minimizer
        if z is None or not opt_result.success:
            z = V[int(np.argmin(J))]
    else:
        z = V[int(np.argmin(J))]
    z = np.clip(np.asarray(z, float), family.bounds[:, 0], family.bounds[:, 1])
    Jz = float(predicted(z[None, :])[0])
    start, J_start = z, Jz
    polished = getattr(opt_result, "polished_minimizer", None)
    if polished is not None:   # the optimiser's local polish on its interpolant: a second start
        p = np.clip(np.asarray(polished, float), family.bounds[:, 0], family.bounds[:, 1])
        Jp = float(predicted(p[None, :])[0])
        if Jp < J_start:
            start, J_start = p, Jp
    t_opt = time.perf_counter() - t2

    t3 = time.perf_counter()
    v_star, J_star = start, J_start
    if polish == "model":
        v_star, J_star = _polish(predicted, start, J_start, family.bounds, V, J, iterations=polish_iterations,
                                 budget=polish_evaluations)
    t_pol = time.perf_counter() - t3

    meta = {"source": f"kncontrol.synthesize ({type(model).__name__}, {optimizer})",
            "data_hash": getattr(model, "data_hash_", None), "predicted_cost": J_star,
            "cost": {"horizon": cost.horizon, "discount": cost.discount, "Q": cost.Q.tolist(),
                     "R": cost.R.tolist(), "Qf": cost.Qf.tolist()},
            "n_candidates": int(len(V)), "n_x0": int(X0.shape[0])}
    if eval_kw:
        meta["evaluate_options"] = eval_kw
    controller = family.fixed(v_star, name=f"{family.name}-synthesised", metadata=meta)
    return SynthesisResult(params=v_star, predicted_cost=J_star, controller=controller, candidates=V,
                           candidate_costs=J, optimizer_result=opt_result, sos_params=z,
                           sos_predicted_cost=Jz, polish=polish,
                           seconds={"evaluate": t_eval, "optimize": t_opt, "polish": t_pol,
                                    "total": time.perf_counter() - t0})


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
        # quadratic model in scaled coordinates around c
        Zs = (S - c) / w
        cols = [np.ones(len(S))] + [Zs[:, i] for i in range(d)] + \
               [Zs[:, i] * Zs[:, j] for i in range(d) for j in range(i, d)]
        coef, *_ = np.linalg.lstsq(np.stack(cols, 1), JS, rcond=None)
        g, H = coef[1:d + 1], np.zeros((d, d))
        idx = d + 1
        for i in range(d):
            for j in range(i, d):
                H[i, j] = H[j, i] = coef[idx] * (2.0 if i == j else 1.0)
                idx += 1
        if np.all(np.linalg.eigvalsh(H) > 0):
            step = np.clip(-np.linalg.solve(H, g), -2.0, 2.0)
            cand = np.clip(c + step * w, lo, hi)
            Jq = float(predicted(cand[None, :])[0])
            if Jq < J_new:
                c_new, J_new = cand, Jq
        c, Jc = c_new, J_new
        w = 0.5 * w
    return c, Jc
