"""Adaptive data at a fixed budget: :func:`~kncontrol.refine_synthesis` with ``budget=``.

Every transition taken from the plant counts against the budget ``B``: the space-filling snapshots,
the held-out orbits and the checks. The refinement is a trust-region search in which the model
proposes and the plant decides:

1. **round 0** (about 45%): a scrambled Sobol design over the state box and the family's box;
2. **held-out orbits** (about 15%): closed-loop orbits from the synthesis states under Sobol
   policies. The model is fitted with them as ``validation``, so that the scales and ridge are
   chosen by the multi-step error over held-out policies (a one-step criterion cannot see a
   policy's effect when one step barely moves the state) and the std of the predicted cost is
   calibrated on them;
3. **checks and trust-region rounds** (the rest). A *check* runs a policy on the plant over the
   whole horizon from the same few *check states* (representative rows of ``x0``, the medoids of a
   k-means partition, each weighted by the share of ``x0`` it stands for: :func:`check_states`;
   common to every check, so two checks differ by the policy only). The family's box
   centre (its nominal design) and the model's upper-bound optimum are checked first. Each later
   round samples Sobol snapshots in a box about the incumbent (the checked policy with the smallest
   corrected cost, below), refits on all data (the check orbits included), synthesises inside that
   box and checks the answer. The box keeps its size when the answer beat the incumbent and halves
   when it did not. Round 0 minimises the upper confidence bound over the whole box (where unsupported
   corners are the danger); the trust-region rounds minimise the model's mean and state no std
   (``objective="mean", confidence=None``): the plant's check of each answer is what rejects an
   unsupported one, and leaving out the cross-fitted ensemble saves its refits in every round
   (``docs/trust.md`` has the measurements).

The *corrected cost* of a checked policy is the model's predicted cost averaged over all of ``x0``
plus its measured error on the check states (a control variate: it is the measured cost when the
model is wrong by a constant, and the model's when the model is right). Checked policies are ranked
by their corrected costs under the current model when the model predicted every check within
``TRUST_LIMITS["holdout_cost_error"]`` *before* that check's orbits joined its data, and by their
measured costs otherwise (a model far off makes the correction noise). The test is out of sample: the
final model is fitted on every check's orbits, so its own prediction on the check states matches the
measurement even where it is far off over the rest of ``x0``. The answer is the first of that ranking under the final model,
so a law is never returned that the plant has not run. When the checked laws are ranked by their measured costs (the model, before the plant ran them, was
off by more than ``TRUST_LIMITS["holdout_cost_error"]`` on the check orbits of at least one), a
:class:`~kncontrol.TrustWarning` says so: the law is the plant's choice, not one the model vouches for.
The rounds' own synthesis warnings are not raised again: each round records them
(``RefinementRound.trust_warnings``), and the checks judge the law returned.
"""
from __future__ import annotations

import dataclasses
import time
import warnings

import numpy as np

__all__ = ["budgeted_refinement", "BUDGET_SHARES", "check_states"]

#: Shares of the budget: held-out orbits, and the checks with the trust-region rounds (round 0 takes the rest).
BUDGET_SHARES = {"validation": 0.15, "adaptive": 0.4}
#: Most check states (rows of ``x0``) a check runs from; fewer when the budget cannot pay for them.
CHECK_STATES_MAX = 4
#: Checks the adaptive share must pay for at ``n`` check states before ``2 n`` are used.
CHECKS_PER_RUN = 6
#: Most trust-region rounds after round 0 (each is a fit and a synthesis).
MAX_ROUNDS = 4
#: Half-width of the first trust region, relative to the family box's, and its factor on a failure.
FIRST_RADIUS, SHRINK = 0.5, 0.5
#: Two policies closer than this (relative to the family box, max-norm) are the same check.
SAME_POLICY = 0.02


def check_states(X0, n):
    """``n`` representative rows of ``X0``: the medoids of a k-means partition of the standardised states,
    largest cluster first, with the share of ``X0`` each stands for.

    A check's cost is the shares' weighted sum of its costs from these states: a stratified estimate
    of the mean over ``x0``, so that two checks are ranked as their mean costs would rank them (the
    trust page measures this against the most extreme states and those nearest the mean). The
    partition is k-means++ with a fixed seed.

    Returns
    -------
    rows : ndarray of int (n,)
    weights : ndarray, shape (n,) — the share of ``X0``'s rows nearest each (sums to 1).

    Examples
    --------
    >>> X0 = np.array([[0.0, 0.0], [0.3, 0.0], [0.1, 0.1], [0.1, 0.05], [5.0, 5.0], [5.2, 5.0], [5.1, 5.1]])
    >>> rows, w = check_states(X0, 2)
    >>> rows.tolist(), np.round(w, 4).tolist()
    ([3, 6], [0.5714, 0.4286])
    """
    from scipy.cluster.vq import kmeans2

    X0 = np.asarray(X0, float)
    n = int(min(n, X0.shape[0]))
    sd = X0.std(axis=0)
    Z = (X0 - X0.mean(axis=0)) / np.where(sd > 0, sd, 1.0)
    centres, _ = kmeans2(Z, n, seed=np.random.default_rng(0), minit="++")
    rows = []
    for c in centres:                      # the medoid: the row nearest each centre (distinct rows)
        d = np.sum((Z - c) ** 2, axis=1)
        d[rows] = np.inf
        rows.append(int(np.argmin(d)))
    near = np.argmin(np.sum((Z[:, None, :] - Z[rows][None]) ** 2, axis=2), axis=1)
    weights = np.bincount(near, minlength=n) / X0.shape[0]
    order = np.argsort(-weights, kind="stable")
    return np.array(rows)[order], weights[order]


def _orbits(plant, family, V, X0, steps, cut_at_box=True):
    """Closed-loop orbits of each ``(v_i, x0_i)``: the snapshots, the states and actions, the transitions taken.

    Every orbit runs ``steps`` steps unless its state turns non-finite (a diverged orbit costs ``inf``).
    With ``cut_at_box``, the snapshots keep only the part of an orbit inside the plant's box.
    """
    from kncontrol._validation import as_box
    from kncontrol.data.snapshots import Snapshots
    from kncontrol.synthesis.plant_data import clip_actions as _clip, step_plant as _step

    xb = as_box(plant.x_bounds, "plant.x_bounds", plant.n_states)
    k = V.shape[0]
    states = np.full((k, steps + 1, plant.n_states), np.nan)
    actions = np.full((k, steps, plant.n_actions), np.nan)
    states[:, 0] = X0
    inbox = np.ones(k, dtype=bool)
    finite = np.all(np.isfinite(X0), axis=1)
    xs, ys, as_, vs, orb = [], [], [], [], []
    spent = 0
    for t in range(steps):
        idx = np.flatnonzero(finite)
        if idx.size == 0:
            break
        x = states[idx, t]
        a = _clip(plant, family.eval_unchecked(x, V[idx]))
        with np.errstate(all="ignore"):
            y = _step(plant, x, a)
        spent += idx.size
        actions[idx, t], states[idx, t + 1] = a, y
        inbox[idx] &= np.all((x >= xb[:, 0]) & (x <= xb[:, 1]), axis=1)
        keep = inbox[idx] & np.all(np.isfinite(y), axis=1) if cut_at_box else np.all(np.isfinite(y), axis=1)
        if keep.any():
            xs.append(x[keep]), ys.append(y[keep]), as_.append(a[keep]), vs.append(V[idx][keep])
            orb.append(idx[keep])
        finite[idx] &= np.all(np.isfinite(y), axis=1)
    snaps = None
    if xs:
        orbit = np.concatenate(orb)
        order = np.argsort(orbit, kind="stable")           # orbit-major, time order within an orbit
        cat = lambda parts: np.concatenate(parts)[order]  # noqa: E731
        meta = {"plant": getattr(plant, "name", type(plant).__name__), "family": family.name, "steps": int(steps),
                "orbits": int(k), "sampling": "checks", "box": np.vstack([xb, family.bounds]).tolist()}
        snaps = Snapshots(cat(xs), cat(vs), cat(as_), cat(ys), "closed-loop", meta, orbit=orbit[order],
                          family=family)
    return snaps, states, actions, spent


def _plain(s):
    from kncontrol.data.snapshots import Snapshots

    return Snapshots(s.x, s.v, s.a, s.y, "closed-loop", dict(s.meta))


def _concat(parts, family, box):
    from kncontrol.data.snapshots import Snapshots

    meta = {"box": np.asarray(box).tolist(), "rounds": len(parts), "family": family.name}
    return Snapshots(np.vstack([p.x for p in parts]), np.vstack([p.v for p in parts]),
                     np.vstack([p.a for p in parts]), np.vstack([p.y for p in parts]), "closed-loop", meta,
                     family=family)


@dataclasses.dataclass(frozen=True)
class _Check:
    """One policy run on the plant from the check states over ``steps`` steps."""

    params: np.ndarray
    costs: np.ndarray            # (n_check_states,) measured accumulated costs (inf: diverged)
    steps: int
    label: str                   # "centre", "round r"
    weights: np.ndarray          # (n_check_states,) the share of x0 each check state stands for
    before: float                # predicted on the check states by the model fitted before this check (out of sample)

    @property
    def measured(self) -> float:
        """The stratified estimate of the mean cost over ``x0``: the weighted sum of the costs."""
        return float(self.costs @ self.weights) if np.all(np.isfinite(self.costs)) else float("inf")


def _on_check_states(model, family, cost, v, Xc, wc, steps):
    """``model``'s predicted cost of ``v`` over the first ``steps`` steps from the check states, weighted by ``wc``."""
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        J = model.evaluate(cost.first_steps(steps), np.asarray(v, float)[None], Xc, family=family,
                           formulation=model.resolve_formulation(steps))[0]
    j = float(J @ wc)
    return j if np.isfinite(j) else np.inf


def _measure(plant, family, cost, v, Xc, wc, steps, label, before):
    """A check of ``v``: its measured costs from the check states, its in-box snapshots, the transitions.

    ``before`` is the prediction on the check states of the model fitted before the check's orbits join the
    data: an out-of-sample test of the model (the final model has been fitted on every check's orbits).
    """
    snaps, S, A, spent = _orbits(plant, family, np.repeat(v[None], Xc.shape[0], axis=0), Xc, steps)
    c = cost.first_steps(steps)
    with np.errstate(all="ignore"):
        J = c.of_trajectory(np.nan_to_num(S, nan=np.inf), np.nan_to_num(A, nan=0.0))
    J = np.where(np.all(np.isfinite(S[:, -1]), axis=1) & np.isfinite(J), J, np.inf)
    return _Check(np.asarray(v, float).copy(), J, int(steps), label, wc, float(before)), snaps, spent


def _corrected(model, family, cost, X0, Xc, checks):
    """Per check: ``(corrected cost, predicted cost on x0, predicted cost on the check states)``."""
    form = model.resolve_formulation(cost.horizon)
    V = np.array([c.params for c in checks])
    rows = []
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        J_all = model.evaluate(cost, V, X0, family=family, formulation=form).mean(axis=1)
        for c, j in zip(checks, J_all):
            j_rows = _on_check_states(model, family, cost, c.params, Xc, c.weights, c.steps)
            measured = c.measured
            corr = float(j + (measured - j_rows)) if np.isfinite(measured) else np.inf
            rows.append((corr if np.isfinite(corr) else np.inf, float(j), j_rows))
    return rows


#: Fewest candidates and polish evaluations of a trust-region round's synthesis.
REGION_CANDIDATES_MIN = 32


def _region_candidates(formulation, volume_share):
    """Candidates for a region holding ``volume_share`` of the family's box: the whole box's ``"auto"``
    count (256 with relift, 512 lifted) times the share, rounded up to a power of two (a balanced Sobol
    design), at least :data:`REGION_CANDIDATES_MIN`.

    Examples
    --------
    >>> _region_candidates("lifted", 0.125), _region_candidates("relift", 0.001), _region_candidates("lifted", 1.0)
    (64, 32, 512)
    """
    whole = 256 if formulation == "relift" else 512
    n = max(REGION_CANDIDATES_MIN, int(np.ceil(whole * float(volume_share))))
    return int(min(whole, 2 ** int(np.ceil(np.log2(n)))))


def _errors_before(checks):
    """Per check: the relative error ``|before - measured| / |measured|`` of the model's prediction made before
    the plant ran it (``inf`` for a diverged check or a non-finite prediction; 0 when both are 0)."""
    measured = np.array([c.measured for c in checks])
    before = np.array([c.before for c in checks])
    with np.errstate(all="ignore"):
        gap = np.abs(before - measured)
        err = np.where(measured == 0, np.where(gap == 0, 0.0, np.inf), gap / np.abs(measured))
    return np.where(np.isfinite(measured) & np.isfinite(err), err, np.inf)


def _ranking(rows, checks, limit):
    """What ranks the checked policies: their corrected costs where the model predicted every check's
    measured cost within ``limit`` *before* that check's orbits joined its data, else the measured costs
    themselves (a model far off makes the correction noise).

    The test is out of sample: the final model has been fitted on every check's orbits, so its own
    prediction on the check states agrees with the measurement whatever it predicts elsewhere.

    Returns the key per check and ``"corrected"`` or ``"measured"``.
    """
    measured = np.array([c.measured for c in checks])
    if not np.any(_errors_before(checks) > limit):
        return np.array([r[0] for r in rows]), "corrected"
    return np.where(np.isfinite(measured), measured, np.inf), "measured"


def _plan(B, T, n_x0, n_params, rounds):
    """The budget's split: held-out orbits, check states and steps, round-0 snapshots, rounds, the adaptive share.

    Each round's local snapshots are what is left after the checks still to come (set as the rounds run).
    """
    n_val = 8
    L_val = int(min(T, max(5, BUDGET_SHARES["validation"] * B // n_val)))
    adaptive = int(BUDGET_SHARES["adaptive"] * B)
    # two check states at least (one is no sample of x0: it can rank policies at random), more when the
    # adaptive share pays for CHECKS_PER_RUN checks from them
    n_c = min(2, n_x0)
    while 2 * n_c <= min(CHECK_STATES_MAX, n_x0) and CHECKS_PER_RUN * 2 * n_c * T <= adaptive:
        n_c *= 2
    steps = int(min(T, adaptive // (2 * n_c)))       # room for the centre and the first answer at least
    check = n_c * steps
    if rounds is None:           # as many rounds as each pay for a check; what is left goes to local snapshots
        rounds = int(max(0, min(MAX_ROUNDS, (adaptive - 2 * check) // check)))
    m0 = B - n_val * L_val - adaptive
    return n_val, L_val, n_c, steps, m0, int(rounds), adaptive


def _checked_plan(B, T, n_x0, n_params, rounds):
    """:func:`_plan`, refused with a ``ValueError`` naming the least budget when round 0 would get too few snapshots."""
    n_val, L_val, n_c, steps, m0, rounds, adaptive = plan = _plan(B, T, n_x0, n_params, rounds)
    floor = max(50, 10 * n_params)
    if m0 < floor or steps < 1:
        raise ValueError(f"budget={B} is too small: round 0 would get {m0} snapshots after {n_val} held-out orbits "
                         f"of {L_val} steps and {adaptive} transitions of checks and rounds; give at least "
                         f"{int(np.ceil((n_val * L_val + floor) / (1 - BUDGET_SHARES['adaptive'])))}")
    return plan


def _round_record(r, res, true_cost, used, searched):
    """The :class:`~kncontrol.synthesis.rounds.RefinementRound` of round ``r``, whose synthesis gave ``res``."""
    from kncontrol.synthesis.rounds import RefinementRound

    return RefinementRound(r, res.params.copy(), float(res.predicted_cost), true_cost, int(used),
                           np.array(searched, float), res.stage, res.upper_bound, res.predicted_std,
                           tuple(res.diagnostics.warnings) if res.diagnostics else ())


def _last_round(last, checks, rows, Xc, used, limit):
    """The last round's record with every checked law, the check states and weights, what ranked them and the
    total spent."""
    from kncontrol.synthesis.rounds import CheckedLaw

    checked = tuple(CheckedLaw(c.params.copy(), c.label, c.measured, a, b, d, c.measured - d, c.before)
                    for c, (a, b, d) in zip(checks, rows))
    return dataclasses.replace(last, n_snapshots=int(used), checked=checked, check_states=Xc.copy(),
                               check_weights=checks[0].weights.copy() if checks else None,
                               chosen_by=_ranking(rows, checks, limit)[1])


def _fit_and_synthesize(model, data, val, family, box, cost, X0, seed, synthesize_options):
    """A clone of ``model`` fitted on ``data`` (``val`` held out), and its synthesis over the family's box or, in a
    trust region ``box``, with as many candidates per volume as over the whole box."""
    from kncontrol._params import clone
    from kncontrol.synthesis.synthesizer import synthesize

    est = clone(model).fit(data, family=family, validation=val)
    fam, opts = family, dict(synthesize_options)
    if box is not None:
        fb = np.asarray(family.bounds, float)
        fam = family.with_bounds(box)
        share = np.prod((box[:, 1] - box[:, 0]) / (fb[:, 1] - fb[:, 0]))
        n = _region_candidates(est.resolve_formulation(cost.horizon), share)
        opts.setdefault("n_candidates", max(n, family.n_params + 2))
        opts.setdefault("polish_evaluations", n)
        opts.setdefault("objective", "mean")        # the plant checks the answer: see the module docstring
        if opts["objective"] == "mean":
            opts.setdefault("confidence", None)
    return est, synthesize(est, fam, cost, X0, seed=seed, **opts)


def _returned_law(res, chk, predicted, family):
    """The last round's result, carrying the chosen checked law ``chk`` when it is not that round's answer."""
    if np.array_equal(chk.params, res.params):
        return res
    meta = dict(res.controller.metadata, stage="refinement-check", predicted_cost=predicted)
    return dataclasses.replace(res, params=chk.params.copy(), predicted_cost=predicted,
                               controller=family.fixed(chk.params, name=f"{family.name}-synthesised", metadata=meta),
                               stage="refinement-check", predicted_std=None, upper_bound=None)


def _warn_if_off(checks, chk, n_check_states, B, limit):
    """A :class:`~kncontrol.TrustWarning` when the checked laws were ranked by their measured costs: the model,
    before the plant ran them, was off by more than ``limit`` on the check orbits of at least one."""
    from kncontrol._validation import TrustWarning, find_stack_level

    errors = _errors_before(checks)
    n_off = int(np.count_nonzero(errors > limit))
    if n_off == 0:
        return
    err = float(errors[next(i for i, c in enumerate(checks) if c is chk)])
    warnings.warn(f"refine_synthesis: the model was off by more than {limit:.0%} on the plant's check orbits for "
                  f"{n_off} of the {len(checks)} laws the plant ran, each predicted before it ran (the returned "
                  f"law: off by {err:.0%}, {chk.before:.4g} predicted, {chk.measured:.4g} measured from "
                  f"{n_check_states} check states); the law is the best of the {len(checks)} ({chk.label}), chosen "
                  f"by their measured costs, and its regret to the family's optimum is not vouched for. remedy: a "
                  f"larger budget (budget={2 * B}), or a family box about a better nominal design", TrustWarning,
                  stacklevel=find_stack_level())


def budgeted_refinement(plant, family, cost, X0, budget, model, seed, rounds, progress, synthesize_options):
    """The budgeted refinement of :func:`~kncontrol.refine_synthesis` (see the module docstring)."""
    from kncontrol._progress import progress_bar
    from kncontrol._validation import TrustWarning
    from kncontrol.data.snapshots import sample_box
    from kncontrol.synthesis.plant_data import box_snapshots as _snapshots
    from kncontrol.synthesis.trust import TRUST_LIMITS

    t0 = time.perf_counter()
    B, T, n_x0 = int(budget), int(cost.horizon), X0.shape[0]
    rng = np.random.default_rng(seed)
    n_val, L_val, n_c, steps, m0, rounds, _ = _checked_plan(B, T, n_x0, family.n_params, rounds)
    fb = np.asarray(family.bounds, float)
    width = fb[:, 1] - fb[:, 0]
    rows_c, wc = check_states(X0, n_c)
    Xc = X0[rows_c]
    val, _, _, spent_val = _orbits(plant, family, sample_box(fb, n_val, "sobol", seed + 100),
                                   X0[rng.choice(n_x0, n_val, replace=n_val > n_x0)], L_val)
    parts = [_snapshots(plant, family, m0, fb, seed, method="sobol")]
    used = parts[0].n + spent_val
    checks, history = [], []
    est = res = None

    def run_check(v, label, est):
        nonlocal used
        if any(np.max(np.abs(v - c.params) / width) <= SAME_POLICY for c in checks):
            return
        if used + Xc.shape[0] * steps > B:
            return
        before = _on_check_states(est, family, cost, v, Xc, wc, steps)
        chk, snaps, spent = _measure(plant, family, cost, np.asarray(v, float), Xc, wc, steps, label, before)
        checks.append(chk)
        used += spent
        if snaps is not None:
            parts.append(_plain(snaps))

    def incumbent(est):
        rows = _corrected(est, family, cost, X0, Xc, checks)
        i = int(np.argmin(_ranking(rows, checks, TRUST_LIMITS["holdout_cost_error"])[0]))
        return i, rows

    bar = progress_bar(range(rounds + 1), desc="refine_synthesis", unit="round",
                       **({} if progress is None else {"disable": not progress}))
    radius, box = FIRST_RADIUS, None
    check_cost = Xc.shape[0] * steps
    for r in bar:
        if r > 0:                   # Sobol snapshots in the trust region about the incumbent
            left = rounds - r + 1   # this round and those after it each still pay for a check
            n_loc = int((B - used - left * check_cost) // left)
            if n_loc >= 1:
                parts.append(_snapshots(plant, family, n_loc, box, seed + 1000 * r, method="sobol"))
                used += n_loc
        searched = fb if box is None else box
        with warnings.catch_warnings():     # a round's warnings are its record's; the plant's checks judge the law
            warnings.simplefilter("ignore", TrustWarning)
            est, res = _fit_and_synthesize(model, _concat(parts, family, np.vstack([plant.x_bounds, fb])), val,
                                           family, box, cost, X0, seed, synthesize_options)
        if r == 0:                  # the family's nominal design (its box centre) is checked once
            run_check(fb.mean(axis=1), "centre", est)
        n_before = len(checks)
        run_check(res.params, f"round {r}", est)
        i, rows = incumbent(est)
        new = len(checks) > n_before
        if r > 0 and not (new and i == len(checks) - 1):
            radius *= SHRINK        # the answer did not beat the incumbent: a smaller region about it
        half = radius * 0.5 * width
        box = np.stack([np.maximum(checks[i].params - half, fb[:, 0]),
                        np.minimum(checks[i].params + half, fb[:, 1])], axis=1)
        history.append(_round_record(r, res, checks[-1].measured if new else None, used, searched))
    i, rows = incumbent(est)
    chk = checks[i]
    final = _returned_law(res, chk, rows[i][1], family)
    _warn_if_off(checks, chk, Xc.shape[0], B, TRUST_LIMITS["holdout_cost_error"])
    if used > B:                                           # the accounting above forbids it
        raise RuntimeError(f"refine_synthesis spent {used} plant transitions of a budget of {B}")
    history[-1] = _last_round(history[-1], checks, rows, Xc, used, TRUST_LIMITS["holdout_cost_error"])
    return dataclasses.replace(final, rounds=tuple(history), seconds=dict(final.seconds,
                                                                          refinement_total=time.perf_counter() - t0))
