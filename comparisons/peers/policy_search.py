"""Direct policy search on the simulator as a peer: the family's parameters tuned by rollouts of the true plant.

What a user with a simulator and no model would do: treat the closed-loop cost

    J(v) = (1/n) sum_i [ sum_{t<T} d^t (x_t'Q x_t + a_t'R a_t) + x_T'Qf x_T ],
    x_0 = x0_i,  a_t = clip(u(x_t | v)),  x_{t+1} = F(x_t, a_t),  T = cost.horizon,

as a black box over the family's box and hand it to a well-kept
derivative-free optimiser: optuna's TPE sampler (``method="tpe"``,
multivariate, seeded), CMA-ES from ``cma`` (``method="cma"``, on the box
scaled to the unit cube, seeded) or Bayesian optimisation from
``bayesian-optimization`` (``method="bo"``: a Gaussian process with a
Matérn-5/2 kernel and expected improvement, seeded; it models
``-log J``, which has the same maximiser and a range a GP can fit, with a
diverging law's cost capped at ``DIVERGED``). Each evaluation of ``J`` is one batched
:meth:`kncontrol.Plant.simulate` of all ``n`` initial states: ``n``
rollouts of ``T`` steps, and the budget is counted in those rollouts. It is
the same ``J`` that :func:`kncontrol.best_in_family` minimises with exact
gradients, so its regret against that optimum measures what the black-box
search leaves on the table for the rollouts it spent.

optuna's GP sampler is not offered: it needs PyTorch, which is not in the
``peers`` extra (several GB with its CUDA wheels).
"""
from __future__ import annotations

import time
import warnings

import numpy as np

from ._common import (PeerController, PeerInputError, check_family, check_int, check_plant_cost, check_real,
                      check_seed, import_peer, peer_states)

__all__ = ["build_direct_search", "closed_loop_cost", "cma_search", "METHODS", "DIVERGED"]

METHODS = ("tpe", "cma", "bo")
DIVERGED = 1e30     # the objective's value for a non-finite cost (a diverging law), finite for the optimisers


def closed_loop_cost(plant, family, cost, v, X0) -> float:
    """``J(v)``: the mean accumulated cost of ``u(. | v)`` over the rows of ``X0`` on ``plant``.

    One batched :meth:`~kncontrol.Plant.simulate` over ``cost.horizon`` steps,
    actions clipped to ``plant.a_bounds``; :meth:`~kncontrol.QuadraticCost.of_trajectory`
    per orbit. A non-finite result is returned as ``inf``.
    """
    res = plant.simulate(X0, family.fixed(v), cost.horizon)
    with np.errstate(all="ignore"):
        J = float(np.mean(cost.of_trajectory(res.states, res.actions)))
    return J if np.isfinite(J) else np.inf


def _tpe(objective, lo, hi, n_trials, seed):
    optuna = import_peer("optuna")
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)   # multivariate=True
        sampler = optuna.samplers.TPESampler(seed=seed, multivariate=True,
                                             n_startup_trials=min(10, max(1, n_trials // 4)))
    study = optuna.create_study(direction="minimize", sampler=sampler)
    names = [f"v{i}" for i in range(lo.size)]
    for _ in range(n_trials):
        trial = study.ask()
        v = np.array([trial.suggest_float(nm, float(a), float(b)) for nm, a, b in zip(names, lo, hi)])
        study.tell(trial, objective(v))
    best = study.best_trial
    return np.array([best.params[nm] for nm in names]), float(best.value), len(study.trials)


def cma_search(objective, lo, hi, n_trials, seed, sigma0):
    """CMA-ES (pycma) on the box ``[lo, hi]`` scaled to the unit cube: ``(best v, best J, evaluations)``;
    whole populations within ``n_trials`` evaluations, ``cma`` seeded from ``seed``."""
    cma = import_peer("cma")
    width = hi - lo
    # cma reads seed 0 (and None) as "seed from the clock": derive a non-zero seed from ours
    cma_seed = int(np.random.SeedSequence(seed).generate_state(1)[0]) or 1
    es = cma.CMAEvolutionStrategy(np.full(lo.size, 0.5), sigma0,
                                  {"bounds": [[0.0] * lo.size, [1.0] * lo.size], "seed": cma_seed,
                                   "verbose": -9, "maxfevals": n_trials})
    used, best_v, best_J = 0, None, np.inf
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")          # cma warns about 1-D problems and bound handling
        while not es.stop() and used + es.popsize <= n_trials:
            Z = es.ask()
            vals = []
            for z in Z:
                v = lo + width * np.clip(z, 0.0, 1.0)
                J = objective(v)
                vals.append(J)
                if J < best_J:
                    best_v, best_J = v, J
            used += len(Z)
            es.tell(Z, vals)
    if best_v is None:
        raise PeerInputError(f"CMA-ES: the budget allows {n_trials} evaluations, fewer than one "
                             f"CMA-ES population ({es.popsize}); raise budget")
    return best_v, float(best_J), used


def _bo(objective, lo, hi, n_trials, seed, n_initial=None, xi=0.01):
    bayes_opt = import_peer("bayes_opt")
    names = [f"v{i}" for i in range(lo.size)]
    acq = bayes_opt.acquisition.ExpectedImprovement(xi=xi)    # seeded through the optimiser
    opt = bayes_opt.BayesianOptimization(f=None, pbounds={nm: (float(a), float(b)) for nm, a, b in zip(names, lo, hi)},
                                         acquisition_function=acq, random_state=seed, verbose=0,
                                         allow_duplicate_points=True)
    # space-filling start: as many random points as parameters plus one (at least 2, at most a quarter)
    n_initial = min(n_trials, max(2, lo.size + 1)) if n_initial is None else min(n_trials, n_initial)
    best_v, best_J = None, np.inf
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")          # sklearn's GP warns about length scales at their bounds
        for i in range(n_trials):
            params = opt.random_sample(1)[0] if i < n_initial else opt.suggest()
            v = np.array([params[nm] for nm in names], float)
            J = objective(v)
            if J < best_J:
                best_v, best_J = v, J
            opt.register(params, -np.log(min(max(J, 1e-300), DIVERGED)))
    return best_v, float(best_J), n_trials


def build_direct_search(plant, cost, family=None, snapshots=None, *, seed: int = 0, budget: int = 2400,
                        x0=None, n_x0: int = 12, method: str = "tpe", sigma0: float = 0.3, xi: float = 0.01):
    """Tune the family's parameters by black-box search on rollouts of the true plant.

    Parameters
    ----------
    plant : Plant
        The true plant: the simulator the search rolls out.
    cost : QuadraticCost
        The objective's weights and horizon ``T``.
    family : PolicyFamily
        Required: the policies ``u(x | v)``, ``v`` in ``family.bounds``.
    snapshots : None
        This peer uses rollouts, not snapshots; anything else is refused.
    seed : int
        Seed of the sampler (and of the default ``x0``).
    budget : int, default 2400
        Largest number of rollouts (one initial state, ``T`` steps each); the
        search makes ``budget // n`` evaluations of ``J`` (fewer for CMA-ES,
        which evaluates whole populations).
    x0 : array_like (n, n_states), optional
        Initial states of the objective; by default ``n_x0`` states drawn
        uniformly from the plant's box with ``seed``.
    method : {"tpe", "cma", "bo"}
        optuna's multivariate TPE sampler, CMA-ES (pycma), or Bayesian
        optimisation (bayesian-optimization: GP, expected improvement).
    sigma0 : float, default 0.3
        CMA-ES's initial step on the box scaled to the unit cube.
    xi : float, default 0.01
        Expected improvement's exploration margin (``method="bo"``), on ``-log J``.

    Returns
    -------
    controller : PeerController
        The law ``u(x | v*)`` (batch-capable), name ``"direct-tpe"``, ``"direct-cma"`` or ``"direct-bo"``.
    info : dict
        ``data`` (``"<r> rollouts of <T> steps"``), ``rollouts``, ``evaluations``,
        ``learn_s``, ``params`` (``v*``), ``search_cost`` (``J(v*)``), ``method``, ``x0``,
        ``history`` (``J`` of every evaluation, in order: the sample-efficiency curve).
    """
    where = "build_direct_search"
    t0 = time.perf_counter()
    check_plant_cost(plant, cost, where)
    family = check_family(plant, family, where)
    if snapshots is not None:
        raise PeerInputError(f"{where}: direct search learns from rollouts of the plant, not from snapshots; "
                             f"snapshots must be None, got {type(snapshots).__name__}")
    seed = check_seed(seed, where)
    budget = check_int(budget, "budget", where)
    if method not in METHODS:
        raise PeerInputError(f"{where}: method must be one of {METHODS}; got {method!r}")
    sigma0 = check_real(sigma0, "sigma0", where)
    xi = check_real(xi, "xi", where, strict=False)
    X0 = peer_states(plant, x0, where, n_x0=n_x0, seed=seed)
    n_trials = budget // X0.shape[0]
    if n_trials < 1:
        raise PeerInputError(f"{where}: budget ({budget} rollouts) must cover at least one evaluation of "
                             f"{X0.shape[0]} initial states")
    lo, hi = family.bounds[:, 0].copy(), family.bounds[:, 1].copy()
    history = []

    def objective(v):
        J = closed_loop_cost(plant, family, cost, np.clip(v, lo, hi), X0)
        history.append(J)
        return J if np.isfinite(J) else DIVERGED

    if method == "tpe":
        v, J, used = _tpe(objective, lo, hi, n_trials, seed)
    elif method == "cma":
        v, J, used = cma_search(objective, lo, hi, n_trials, seed, sigma0)
    else:
        v, J, used = _bo(objective, lo, hi, n_trials, seed, xi=xi)
    v = np.clip(v, lo, hi)
    name = f"direct-{method}"
    ctrl = family.fixed(v, name=name)
    rollouts = used * X0.shape[0]
    info = {"data": f"{rollouts} rollouts of {cost.horizon} steps", "rollouts": rollouts, "evaluations": used,
            "learn_s": time.perf_counter() - t0, "params": v.copy(), "search_cost": J, "method": method,
            "x0": X0, "history": np.asarray(history)}
    return PeerController(ctrl, name, plant.n_states, plant.n_actions, supports_batch=True, inner=ctrl), info
