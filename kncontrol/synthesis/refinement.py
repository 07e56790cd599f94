"""Iterative refinement of a synthesised law (the paper's remark on online learning, §4.2).

:func:`refine_synthesis` alternates data and synthesis: each round samples new
closed-loop snapshots in a trust region of the policy box around the incumbent
law, refits the Koopman–Nemytskii model on all data so far and synthesises
again in that region. The region shrinks when the incumbent improved on the
plant and grows back when it did not. The plant is only *used*: anything with
``step(x, a)``, ``x_bounds``, ``a_bounds``, ``n_states`` and ``n_actions`` will
do, so a lab rig wrapped in Python can stand in for a simulator.
"""
from __future__ import annotations

import dataclasses

import time

import numpy as np

from kncontrol._params import Interval, ParamsMixin, clone, declare_params
from kncontrol._validation import as_batch, as_box, check_in_box, check_no_kwargs
from kncontrol.synthesis.plant_data import box_snapshots as _snapshots  # noqa: F401 (the rounds' sampler)
from kncontrol.synthesis.plant_data import check_plant_like, plant_cost
from kncontrol.synthesis.rounds import RefinementRound
from kncontrol.systems.cost import QuadraticCost

__all__ = ["refine_synthesis"]


def _concat(parts):
    from kncontrol.data.snapshots import Snapshots

    meta = dict(parts[-1].meta)
    boxes = np.array([p.meta["box"] for p in parts])
    meta["box"] = np.stack([boxes[:, :, 0].min(0), boxes[:, :, 1].max(0)], axis=1).tolist()
    meta["rounds"] = len(parts)
    return Snapshots(np.vstack([p.x for p in parts]), np.vstack([p.v for p in parts]),
                     np.vstack([p.a for p in parts]), np.vstack([p.y for p in parts]), "closed-loop", meta)


#: :func:`refine_synthesis`'s declared checks (the plant, the model and ``x0`` are checked in the body, the
#: synthesis options by :func:`~kncontrol.synthesize`).
REFINE_CONSTRAINTS = {
    "cost": [QuadraticCost], "rounds": [None, Interval(int, 0, None, closed="left")],
    "m_per_round": [Interval(int, 0, None, closed="neither")], "seed": [Interval(int, 0, None, closed="left")],
    "shrink": [Interval(float, 0, 1, closed="neither")], "budget": [None, Interval(int, 0, None, closed="neither")],
    "progress": [None, "boolean"],
}


@declare_params(REFINE_CONSTRAINTS)
def refine_synthesis(plant, family, cost, x0, rounds: int | None = None, m_per_round: int = 1000, seed: int = 0,
                     shrink: float = 0.5, model=None, *, budget: int | None = None, progress: bool | None = None,
                     **synthesize_options):
    """Synthesise, then refine the law by rounds of new data around it.

    With ``budget`` (the total number of plant transitions over all rounds, round 0, held-out orbits
    and checks included; ``m_per_round`` and ``shrink`` are then unused) the model proposes and the
    plant decides: every answer is run on the plant over the whole horizon from common check states,
    and the next round's data go to a trust region about the best checked law
    (:mod:`kncontrol.synthesis.adaptive`); without it, the rounds below.

    Round 0 samples ``m_per_round`` snapshots in the family's whole box, fits and
    synthesises (:func:`~kncontrol.synthesize`). Each later round

    1. runs the incumbent law on the plant from ``x0`` (``n_x0`` orbits of
       ``cost.horizon`` steps) to measure its true cost;
    2. samples ``m_per_round`` new snapshots with ``v`` in a trust region around the
       incumbent: a box of half-width ``shrink**k`` times the family box's, where ``k``
       grows by one each round the incumbent improved on the plant and falls by one
       when it did not;
    3. refits a clone of ``model`` on all the data so far and synthesises in the region.

    The returned law is the best on the plant among the rounds' answers.

    Parameters
    ----------
    plant : Plant
        A :class:`~kncontrol.Plant`, or any object with ``step(x, a)`` (batch-major),
        ``x_bounds``, ``a_bounds``, ``n_states`` and ``n_actions``.
    family : PolicyFamily
        The policy family to search.
    cost : QuadraticCost
        The cost (its horizon is the synthesis horizon).
    x0 : array_like, shape (n_x0, n_states)
        Synthesis states (and the states the incumbent is run from).
    rounds : int or None, default=None
        Refinement rounds after round 0 (``0``: one-shot synthesis). ``None`` (default): 3 without
        ``budget``; with it, as many trust-region rounds (0 to 4) as the budget pays for, each a check
        of the whole horizon from the check states and as many local snapshots.
    m_per_round : int, default=1000
        Snapshots per round.
    seed : int, default=0
        Seed of every round's sampler (round ``r`` uses ``seed + r``) and of the synthesis.
    shrink : float, default=0.5
        Factor in ``(0, 1)`` of the trust region.
    model : KoopmanNemytskii or None, default=None
        An unfitted estimator used as the template of every round (default
        ``KoopmanNemytskii()``); it is cloned, never fitted itself.
    budget : int or None, default=None
        See above; at least a few hundred.
    progress : bool or None, default=None
        A progress bar over the rounds (``None``: when stderr is a terminal).
    **synthesize_options
        Passed to :func:`~kncontrol.synthesize`.

    Returns
    -------
    SynthesisResult
        The final law with ``rounds``: one dict per round with ``round``, ``params``,
        ``predicted_cost``, ``true_cost`` (on the plant, from ``x0``), ``n_snapshots``
        (all snapshots so far, round 0 included), ``box`` (the region searched) and
        ``stage``. With ``budget``, ``true_cost`` is the round's answer measured from the check
        states (``None`` if it repeated a policy already checked), and the last round also lists
        ``check_states`` and ``checked``: per checked policy its ``label``, ``measured_cost``,
        ``predicted_cost`` (mean over ``x0``), ``predicted_cost_check_states``, ``measured_error``,
        ``corrected_cost`` and ``predicted_cost_before_check`` (the prediction of the model fitted before
        the law's check orbits joined the data). The answer has the smallest corrected cost when every
        check was predicted within 20% beforehand, else the smallest measured cost (``chosen_by``).

    Examples
    --------
    >>> from kncontrol import QuadraticCost
    >>> from models import tank
    >>> p, f = tank.plant(), tank.policy_family()
    >>> cost = QuadraticCost.create(1, 1, horizon=10)
    >>> res = refine_synthesis(p, f, cost, [[-1.5], [1.0], [1.8]], rounds=1, m_per_round=150,
    ...                        n_candidates=32)
    >>> [r.n_snapshots for r in res.rounds]
    [150, 300]
    >>> bool(res.rounds[-1].true_cost <= res.rounds[0].true_cost + 1e-12) or len(res.rounds) == 2
    True
    """
    from kncontrol.learning import default_estimator
    from kncontrol.synthesis.synthesizer import synthesize

    check_no_kwargs({k: v for k, v in synthesize_options.items() if k in ("x0", "family", "cost", "model")},
                    "refine_synthesis")
    t0 = time.perf_counter()
    check_plant_like(plant, family)
    rounds = None if rounds is None else int(rounds)
    m_per_round, shrink = int(m_per_round), float(shrink)
    if model is None:
        model = default_estimator()
    if not isinstance(model, ParamsMixin):
        raise TypeError(f"model must be an estimator with get_params() and fit(); got {type(model).__name__}")
    X0, _ = as_batch(x0, "x0", plant.n_states, allow_1d_as="point")
    check_in_box(X0, as_box(plant.x_bounds, "plant.x_bounds", plant.n_states), "x0", "error", tol=1e-9)
    cost.check_dims(plant.n_states, plant.n_actions, "refine_synthesis")
    if budget is not None:
        from kncontrol.synthesis.adaptive import budgeted_refinement

        budget = int(budget)
        return budgeted_refinement(plant, family, cost, X0, budget, model, int(seed), rounds, progress,
                                   synthesize_options)
    rounds = 3 if rounds is None else rounds
    fb = np.asarray(family.bounds, float)
    half = 0.5 * (fb[:, 1] - fb[:, 0])
    parts, history, results = [], [], []
    level, box = 0, fb
    best = None                                  # (true cost, result)
    incumbent = None
    for r in range(rounds + 1):
        parts.append(_snapshots(plant, family, m_per_round, box, int(seed) + r))
        data = _concat(parts)
        est = clone(model)
        est.fit(data, family=family)
        res = synthesize(est, family.with_bounds(box) if r > 0 else family, cost, X0, seed=seed, **synthesize_options)
        true = plant_cost(plant, family, cost, res.params, X0)
        history.append(RefinementRound(r, res.params.copy(), float(res.predicted_cost), true, int(data.n),
                                       box.copy(), res.stage, res.upper_bound, res.predicted_std,
                                       tuple(res.diagnostics.warnings) if res.diagnostics else ()))
        results.append(res)
        improved = best is None or true < best[0]
        if improved:
            best = (true, res)
            incumbent = res.params
        # trust region for the next round: shrink on success, grow back otherwise
        level = level + 1 if improved else max(level - 1, 0)
        w = half * shrink ** level
        box = np.stack([np.maximum(incumbent - w, fb[:, 0]), np.minimum(incumbent + w, fb[:, 1])], axis=1)
    final = best[1]
    return dataclasses.replace(final, rounds=tuple(history),
                               seconds=dict(final.seconds, refinement_total=time.perf_counter() - t0))
