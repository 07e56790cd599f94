r"""The uncertainty of a predicted cost: a cross-fitted ensemble, calibrated on held-out orbits.

A fitted :class:`~kncontrol.KoopmanNemytskii` predicts the accumulated cost
:math:`\hat J(v, x_0)` of a policy. How far to trust it is measured in two steps.

1. **Spread and support.** ``n_members`` models are fitted on the ``K``-fold complements of the
   model's own training data (each sees ``(K-1)/K`` of it), with the *selected* kernels and ridge
   held fixed. Their predictions :math:`\hat J_k` give the delete-a-group jackknife standard
   deviation :math:`s_J = \sqrt{(K-1)/K \sum_k (\hat J_k - \bar J)^2}`. Members that all lack the
   same data agree where none of them has any, so a second term reads the kernel model itself as a
   Gaussian process: the relative posterior variance of the product kernel at the initial states
   under the policy, :math:`\rho(x_0, v) = 1 - \bar k^\top (G + m\beta I)^{-1} \bar k / \bar k(z, z)`
   with :math:`\bar k = k_X(X, x_0) \circ k_V(W, v)` (0 where the data pin the prediction down, 1 where
   the policy kernel sees no datum). The raw std is
   :math:`s = \sqrt{s_J^2 + (\rho_+ |\hat J|)^2 + (\epsilon |\hat J|)^2}`, where
   :math:`\rho_+ = (\rho - \delta)_+ / (1 - \delta)` counts only a deficit beyond the deadband
   :math:`\delta` = :data:`SUPPORT_DEADBAND`, with a relative floor
   :math:`\epsilon` = :data:`RELATIVE_FLOOR` so that the next step never divides by 0.
2. **Calibration (bias).** A spread built from resampling the same data cannot see a model that
   is wrong the same way everywhere. Where the model was fitted with held-out closed-loop orbits
   (``fit(..., validation=...)``), their true costs (at the orbits' length, if shorter than the
   horizon) are compared with the predictions: the split-conformal quantile ``c`` of
   ``|J_hat - J| / (z s)`` at the ``COVERAGE`` level (``z`` the normal quantile of a two-sided
   ``COVERAGE`` interval) scales every standard deviation, ``std = max(c, 1) s``. Without held-out
   orbits ``c = 1`` and :attr:`CostEnsemble.calibrated` is ``False``: the std is then a spread
   only, and says so.

The stated interval ``J_hat +- z std`` then covers the truth on about ``COVERAGE`` of held-out
policies when the calibration orbits are like the policies asked about (exchangeable);
``comparisons/studies/calibration.py`` measures how well that holds on each plant.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import norm

__all__ = ["CostEnsemble", "fit_cost_ensemble", "calibrated_std", "upper_bound", "support_solver",
           "support_variance", "N_MEMBERS", "COVERAGE", "RELATIVE_FLOOR"]

#: Members of the cross-fitted ensemble (folds of the training data).
N_MEMBERS = 5
#: The two-sided coverage the calibration aims at.
COVERAGE = 0.9
#: The spread's floor relative to the predicted cost.
RELATIVE_FLOOR = 1e-3
#: Relative posterior variances up to this count as supported: inside a uniformly sampled box
#: ``rho`` is a few percent (finite data density), which says nothing about bias; the support term
#: is ``(rho - SUPPORT_DEADBAND)_+ / (1 - SUPPORT_DEADBAND) |J_hat|``.
SUPPORT_DEADBAND = 0.1


@dataclass(frozen=True, eq=False)
class CostEnsemble:
    """Cross-fitted members of a Koopman–Nemytskii model and their calibration.

    Attributes
    ----------
    members : tuple of fitted KoopmanNemytskii, each on ``(K-1)/K`` of the data.
    model : the fitted model the members were cross-fitted from (its support term).
    calibration : float — the factor ``c >= 1`` applied to the jackknife spread.
    calibrated : bool — ``c`` was measured on held-out orbits.
    n_calibration : int — held-out orbits used (0 when not calibrated).
    calibration_horizon : int or None — the horizon the orbits were scored at.
    raw_quantile : float or None — the conformal quantile of ``|J_hat - J| / (z s)`` (before ``max(., 1)``).
    support : the model's :func:`support_solver`, factorised once for every std this ensemble states.
    """

    members: tuple
    model: object
    calibration: float
    calibrated: bool
    n_calibration: int
    calibration_horizon: int | None
    raw_quantile: float | None
    support: tuple | None = None

    def summary(self) -> str:
        how = (f"calibrated on {self.n_calibration} held-out orbits at horizon {self.calibration_horizon} "
               f"(factor {self.calibration:.3g})" if self.calibrated
               else "not calibrated (fit with validation orbits to calibrate): spread only")
        return f"{len(self.members)} cross-fitted members; {how}"


def _training_arrays(model):
    """The ``(X, W, Y)`` arrays the model was fitted on (after dropping origin rows)."""
    return model.estimate_.data


def _member_template(model):
    from kncontrol._params import clone

    est = clone(model)
    est.set_params(state_kernel=model.state_kernel_, policy_kernel=model.input_kernel_, scales="fixed",
                   regularization=float(model.regularization_ - model.jitter_ / max(model.n_samples_, 1)),
                   drop_origin=False, solver=model.solver_, rank=None, reduced_rank=False)
    return est


def _fit_members(model, n_members: int, seed: int):
    from kncontrol._params import clone
    from kncontrol.data.snapshots import Snapshots

    X, W, Y = _training_arrays(model)
    m = X.shape[0]
    if m < 2 * n_members:
        raise ValueError(f"the cost ensemble needs at least 2 n_members = {2 * n_members} training samples; "
                         f"the model has {m}")
    folds = np.array_split(np.random.default_rng(seed).permutation(m), n_members)
    template = _member_template(model)
    members = []
    family = model.family_
    for fold in folds:
        keep = np.setdiff1d(np.arange(m), fold)
        A = np.zeros((keep.size, 1))          # the applied actions are not used by the fit
        snaps = Snapshots(X[keep], W[keep], A, Y[keep], "closed-loop", {})
        members.append(clone(template).fit(snaps, family=family))
    return tuple(members)


def _jackknife(J_members: np.ndarray, J: np.ndarray, rho=None, deadband: float = None) -> np.ndarray:
    K = J_members.shape[0]
    d = SUPPORT_DEADBAND if deadband is None else float(deadband)
    with np.errstate(invalid="ignore", over="ignore"):
        spread = np.sqrt((K - 1) / K * np.sum((J_members - J_members.mean(axis=0)) ** 2, axis=0))
        support = 0.0 if rho is None else np.maximum(rho - d, 0.0) / (1.0 - d) * np.abs(J)
        return np.sqrt(spread ** 2 + support ** 2 + (RELATIVE_FLOOR * np.abs(J)) ** 2)


def member_costs(members, cost, V, X0, family, formulation) -> np.ndarray:
    """The members' predicted costs, ``(n_members, n_policies, n_x0)``."""
    return np.stack([mb.evaluate(cost, V, X0, family=family, formulation=formulation) for mb in members])


#: Initial states the support term and the members' spread of a mean over ``X0`` are taken on
#: (a seeded subsample of larger ``X0``).
SUPPORT_STATES = 16


def support_solver(model):
    """``(kw, solve)``: the capped policy kernel and ``B -> (G + m beta I)^{-1} B``, factorised once.

    The policy kernel's radius is capped at the sparsity rule's (the ``1 - sparsity_target``
    quantile of the policies' pairwise distances): support means data at the data's own spacing,
    not within reach of a wide kernel. The form is the dense solver's ``(G + m beta I)^{-1}`` (its
    ``Theta_`` when the kernel is uncapped); for the Nyström solver it is taken on the centres.
    """
    import scipy.linalg as sla

    from kncontrol.kernels.scales import pairwise_distance_quantile

    kx, kw, Xd, Wd = model.state_kernel_, model.input_kernel_, model.X_, model.W_
    # coverage at the data's own spacing: a policy radius wider than the sparsity rule's sees
    # "data" wherever it extrapolates, which is what this term must not take for support
    shape = np.broadcast_to(np.asarray(kw.scale, float), (Wd.shape[1],)) / float(np.max(kw.scale))
    r0 = pairwise_distance_quantile(Wd, 1.0 - float(model.sparsity_target), scale_weights=shape)
    if np.isfinite(r0) and 0 < r0 < float(np.max(kw.scale)):
        kw = kw.with_scale(shape * r0)
    theta = model.estimate_.ridge_inverse() if kw is model.input_kernel_ else None
    if theta is None or theta.shape[0] != Xd.shape[0]:
        G = kx.gram(Xd) * kw.gram(Wd)
        ridge = Xd.shape[0] * float(model.regularization_) + 1e-10 * float(np.mean(np.diag(G)))
        c = sla.cho_factor(G + ridge * np.eye(G.shape[0]), lower=True)
        return kw, (lambda B: sla.cho_solve(c, B))
    return kw, (lambda B: theta @ B)


def support_variance(model, V, X0, solver=None) -> np.ndarray:
    """The relative posterior variance ``rho(x0, v)`` of the product kernel, ``(n_policies, n_x0)``.

    ``solver`` is :func:`support_solver` of ``model`` (computed here when not given). Rows with
    ``x0 = 0`` (where the linear–radial kernel vanishes) get 0.
    """
    V, X0 = np.atleast_2d(np.asarray(V, float)), np.atleast_2d(np.asarray(X0, float))
    kw, solve = support_solver(model) if solver is None else solver
    kx, Xd, Wd = model.state_kernel_, model.X_, model.W_
    KX = kx.gram(Xd, X0)                                       # (m, n_x0)
    prior_x = np.diag(kx.gram(X0))                             # k_X(x0, x0)
    KV = kw.gram(Wd, V)                                        # (m, n_v)
    prior_v = np.diag(kw.gram(V))
    out = np.zeros((V.shape[0], X0.shape[0]))
    for i in range(V.shape[0]):
        Kb = KX * KV[:, [i]]                                   # (m, n_x0)
        prior = prior_x * prior_v[i]
        with np.errstate(invalid="ignore", divide="ignore"):
            rho = 1.0 - np.einsum("ij,ij->j", Kb, solve(Kb)) / prior
        out[i] = np.where(prior > 0, np.clip(rho, 0.0, 1.0), 0.0)
    return out


def _support_states(X0, seed=0):
    X0 = np.atleast_2d(X0)
    if X0.shape[0] <= SUPPORT_STATES:
        return X0
    return X0[np.sort(np.random.default_rng(seed).choice(X0.shape[0], SUPPORT_STATES, replace=False))]


def _spread(model, members, cost, V, X0, family, formulation, solver=None):
    J = model.evaluate(cost, V, X0, family=family, formulation=formulation)
    rho = support_variance(model, V, X0, solver)
    return J, _jackknife(member_costs(members, cost, V, X0, family, formulation), J, rho)


def _calibrate(model, members, cost, family, formulation, solver=None):
    """``(c, raw quantile, n, horizon)`` from the held-out orbits given to ``fit``, or ``None``."""
    from kncontrol.systems.cost import QuadraticCost

    batch = model.validation_orbits_
    if batch is None or batch.v is None or batch.states.shape[0] < 2:
        return None
    T = int(min(cost.horizon, batch.states.shape[1] - 1))
    c_T = cost if T == cost.horizon else QuadraticCost.create(
        cost.n_states, cost.n_actions, Q=cost.Q, R=cost.R, Qf=cost.Qf, horizon=T, discount=cost.discount)
    true = c_T.of_trajectory(batch.states[:, : T + 1], batch.actions[:, :T])
    scores = []
    with np.errstate(all="ignore"):
        for v, x0, jt in zip(batch.v, batch.x0, true):
            J, s = _spread(model, members, c_T, v[None], x0[None], family, formulation, solver)
            scores.append(abs(float(J[0, 0]) - float(jt)) / (_z() * float(s[0, 0])))
    scores = np.asarray(scores)
    scores = np.where(np.isfinite(scores), scores, np.inf)
    n = scores.size
    level = min(1.0, np.ceil((n + 1) * COVERAGE) / n)          # split-conformal finite-sample level
    q = float(np.quantile(scores, level, method="higher"))
    return max(q, 1.0), q, n, T


def _z(coverage: float = COVERAGE) -> float:
    return float(norm.ppf(0.5 + coverage / 2))


def fit_cost_ensemble(model, cost, *, n_members: int = N_MEMBERS, seed: int = 0, formulation: str = "auto"):
    """Cross-fit ``n_members`` members of a fitted KoopmanNemytskii and calibrate them for ``cost``.

    Parameters
    ----------
    model : fitted KoopmanNemytskii (dense or Nyström solver).
    cost : QuadraticCost — the calibration scores held-out orbits with its weights.
    n_members : int, default 5 — folds (at least 2).
    seed : int — the fold assignment.
    formulation : the policy-evaluation formulation the members use (``"auto"``: the model's choice
        for ``cost.horizon``).

    Returns
    -------
    CostEnsemble
    """
    from kncontrol._validation import check_positive

    n_members = int(check_positive(n_members, "n_members", integer=True))
    if n_members < 2:
        raise ValueError(f"n_members must be at least 2; got {n_members}")
    if not model.estimate_.forms_propagator:
        raise ValueError("return_std needs solver='dense' or 'nystrom'; the sparse solver's members "
                         "would each need a sparse factorisation (not supported)")
    form = model.formulation_for(cost.horizon) if formulation == "auto" else formulation
    members = _fit_members(model, n_members, seed)
    solver = support_solver(model)
    cal = _calibrate(model, members, cost, model.family_, form, solver)
    if cal is None:
        return CostEnsemble(members, model, 1.0, False, 0, None, None, solver)
    c, q, n, T = cal
    return CostEnsemble(members, model, c, True, n, T, q, solver)


def calibrated_std(ensemble: CostEnsemble, J, cost, V, X0, family, formulation, mean_over_x0: bool = False,
                   model=None, deadband: float | None = None):
    """The calibrated std of the prediction ``J`` (``(n_policies, n_x0)``), or of its mean over ``X0``.

    With ``mean_over_x0`` the jackknife runs on the members' means over the initial states (the
    quantity synthesis minimises), so errors shared by the states are not averaged away, and the
    support term is the mean of ``rho`` over (at most ``SUPPORT_STATES`` of) the initial states.
    ``model`` gives the support term (default: the ensemble's model); ``deadband`` replaces
    :data:`SUPPORT_DEADBAND` (synthesis raises it to the pool's median ``rho``, so that only policies
    less supported than their competitors pay for it).
    """
    solver = ensemble.support if model is None or model is ensemble.model else None
    model = model if model is not None else ensemble.model
    if mean_over_x0:
        Xs = _support_states(X0)
        Jm = member_costs(ensemble.members, cost, V, Xs, family, formulation)
        rho = support_variance(model, V, Xs, solver).mean(axis=1)
        if deadband == "pool":
            deadband = max(SUPPORT_DEADBAND, float(np.median(rho)))
        return ensemble.calibration * _jackknife(Jm.mean(axis=2), np.asarray(J).mean(axis=1), rho, deadband)
    Jm = member_costs(ensemble.members, cost, V, X0, family, formulation)
    return ensemble.calibration * _jackknife(Jm, J, support_variance(model, V, X0, solver), deadband)


def upper_bound(J, std, confidence: float):
    """The one-sided upper confidence bound ``J + Phi^{-1}(confidence) std`` (elementwise)."""
    return J + float(norm.ppf(confidence)) * std
