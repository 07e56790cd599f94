"""Policy evaluation through the Koopman–Nemytskii operator: the accumulated cost of many policies at once.

:class:`PolicyEvaluation` holds :meth:`~kncontrol.KoopmanNemytskii.evaluate` and what it needs: the
lifted (operator-recursion) and relift formulations, the measured choice between them
(:meth:`formulation_for`) and the spectral radius of a policy's propagator. It is a base class of
:class:`~kncontrol.KoopmanNemytskii` and works on that estimator's fitted state.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kncontrol._params import declare_params
from kncontrol._results import Result
from kncontrol._validation import as_batch
from kncontrol.learning._common import accumulate_cost, check_steps, report_non_finite
from kncontrol.learning.evaluation_args import EVALUATE_CONSTRAINTS, EVALUATE_DEFAULTS, check_evaluate_args
from kncontrol.learning.solvers.base import ARPACK_RESTARTS  # noqa: F401  (the spectral radius' restarts)

__all__ = ["FormulationCheck", "PolicyEvaluation"]


@dataclass(frozen=True)
class FormulationCheck(Result):
    """What ``formulation_for(horizon)`` measured, kept per horizon in ``formulation_checks_``.

    Attributes
    ----------
    formulation : str
        ``"lifted"`` or ``"relift"``: what ``evaluate(formulation="auto")`` runs at this horizon.
    criterion : str
        ``"lifted-relift gap"`` (the probes' gap), ``"validation orbits"`` (the error against the orbits
        given to ``fit``), or ``"solver='sparse'"``-like (the solver forms no propagator: relift).
    horizon : int or None, default=None
        The horizon measured (``None`` with validation orbits: their own length, ``steps``).
    max_gap, q90_gap, median_gap : float or None, default=None
        The lifted-relift gap over the probes (largest state-norm gap along the orbit, relative):
        largest, 90% quantile, median.
    tolerance : float or None, default=None
        The 90% quantile at or below which the lifted recursion is kept.
    n_probes : int or None, default=None
        Probe orbits (policies x states).
    lifted_error, relift_error : float or None, default=None
        With validation orbits: each recursion's multi-step error against them.
    steps, n_orbits : int or None, default=None
        With validation orbits: their length and number.
    """

    formulation: str
    criterion: str
    horizon: int | None = None
    max_gap: float | None = None
    q90_gap: float | None = None
    median_gap: float | None = None
    tolerance: float | None = None
    n_probes: int | None = None
    lifted_error: float | None = None
    relift_error: float | None = None
    steps: int | None = None
    n_orbits: int | None = None


class PolicyEvaluation:
    """Policy evaluation of a fitted Koopman–Nemytskii operator (a base class; see the module docstring)."""

    # -------------------------------------------------- what the model can do (kncontrol.protocols.CostModel)
    #: The operator is indexed by policy parameters: ``evaluate``'s ``V`` are the rows it was fitted on.
    policy_indexed = True
    #: The formulations ``evaluate`` runs (besides ``"auto"``).
    formulations = ("lifted", "relift")

    def resolve_formulation(self, horizon: int) -> str:
        """The formulation ``evaluate(formulation="auto")`` runs at this horizon (:meth:`formulation_for`).

        Parameters
        ----------
        horizon : int
            The cost horizon.
        """
        return self.formulation_for(horizon)

    def support_count(self, v) -> int:
        """How many snapshots the policy kernel sees at ``v``: the nonzero entries of ``k_V(v, V_data)``.

        The Wendland policy kernel has compact support, so a policy far from the sampled ones has no
        data behind its prediction (the count is 0 outside the data's policy box).

        Parameters
        ----------
        v : array_like, shape (n_params,)
            The policy parameters.
        """
        return int(np.count_nonzero(self.input_kernel_.gram(self._one_policy(v)[None, :], self.W_)[0]))

    @property
    def predicts_cost_std(self) -> bool:
        """Whether ``evaluate(..., return_std=True)`` is offered (a cross-fitted cost ensemble; not with the
        sparse solver)."""
        self._check_fitted()
        return self.estimate_.states_cost_std

    # -------------------------------------------------- policy evaluation
    @declare_params(EVALUATE_CONSTRAINTS)
    def evaluate(self, cost, V, X0, family=None, action_cost: str | None = None,
                 batch_size: int | None = None, progress: bool = False, method: str = "auto",
                 formulation: str = "auto", return_std: bool = False):
        """Predicted accumulated cost of each policy from each initial state: ``(n_policies, n_x0)``.

        ``psi = sum_{t<T} gamma^t (x_t'Q x_t + a_t'R a_t) + x_T'Qf x_T``, ``T = cost.horizon``,
        with ``x_0 = x0``, ``a_0 = u(x0 | v)`` exact and predicted ``x_t``, ``a_t`` after.

        Parameters
        ----------
        cost : QuadraticCost
            The accumulated cost to predict.
        V : array_like, shape (n_policies, n_params)
            Policy parameters (inside the family's box).
        X0 : array_like, shape (n_x0, n_states)
            Initial states.
        family : PolicyFamily or None, default=None
            The policy family (default: the one given to ``fit``).
        action_cost : {"plugin", "observable"} or None, default=None
            How ``r(u(x_t))`` is read for ``t >= 1``:
            ``"observable"`` predicts the observable ``u(.|v)`` by the operator,
            ``a_t = sum_i alpha^t_i u(y_i | v)`` (the paper's kernel quadratic form);
            ``"plugin"`` uses ``u(x_hat_t | v)``. They agree for laws linear in ``x``.
            ``None`` (default): ``"observable"`` for the lifted formulation, ``"plugin"``
            for relift (which has no lifted coefficients to read an observable from).
        batch_size : int or None, default=None
            Policies per block (default ``None``: 256).
        progress : bool, default=False
            Show a progress bar over the batches of policies.
        method : {"auto", "batched", "reference"}, default="auto"
            How the lifted recursion is computed: ``"auto"`` (the rank-``r``
            recursion when ``rank`` is set, else the exact reduced recursion),
            ``"batched"`` (alias ``"reduced"``: the exact reduced recursion, batched) or
            ``"reference"`` (alias ``"dense"``: the plain ``m x m`` recursion, one policy at
            a time). The same names as :meth:`InputStateKoopman.evaluate`.
        formulation : {"auto", "lifted", "relift"}, default="auto"
            ``"lifted"`` (the operator recursion of the paper's §4.3),
            ``"relift"`` (each predicted state is fed back through the one-step
            predictor, :meth:`rollout_relift`, batched over every policy and state) or
            ``"auto"`` (default): the one :meth:`formulation_for` picks for this model
            and horizon by a measured criterion.
        return_std : bool, default=False
            Also return the standard deviation of each predicted cost (the scikit-learn
            ``return_std`` convention): ``(J, std)``, both ``(n_policies, n_x0)``. It comes from
            the cross-fitted ensemble of :meth:`cost_ensemble` (built on first use and kept),
            calibrated on the validation orbits given to ``fit`` where there are any
            (:mod:`kncontrol.learning.uncertainty`).

        Examples
        --------
        With ``action_cost="plugin"`` the cost is the sum along :meth:`rollout`
        with ``a_t = u(x_hat_t | v)``; by hand:

        >>> from kncontrol import KoopmanNemytskii, sample_snapshots
        >>> from models import tank
        >>> p, f = tank.plant(), tank.policy_family()
        >>> model = KoopmanNemytskii(scales="sparsity", regularization=1e-8).fit(
        ...     sample_snapshots(p, f, 200, method="sobol", seed=0), family=f)
        >>> from kncontrol import QuadraticCost
        >>> cost = QuadraticCost.create(1, 1, Q=1.0, R=0.5, Qf=2.0, horizon=8)
        >>> V, X0 = np.array([[0.2], [-0.5]]), np.array([[1.0], [-1.5]])
        >>> J = model.evaluate(cost, V, X0, action_cost="plugin", formulation="lifted")
        >>> hand = np.empty((2, 2))
        >>> for i, v in enumerate(V):
        ...     xs = model.rollout(X0, v, 8)[..., 0]                      # (n_x0, 9)
        ...     us = np.stack([f(xs[:, [t]], v)[:, 0] for t in range(8)], axis=1)
        ...     hand[i] = (xs[:, :8] ** 2).sum(1) + 0.5 * (us ** 2).sum(1) + 2.0 * xs[:, 8] ** 2
        >>> J.shape, bool(np.allclose(J, hand))
        ((2, 2), True)
        >>> bool(np.allclose(model.evaluate(cost, V, X0, formulation="lifted"),
        ...                  model.evaluate(cost, V, X0, method="reference")))
        True

        ``formulation="relift"`` is the same sum along :meth:`rollout_relift`, and
        ``"auto"`` is whichever :meth:`formulation_for` measured to be right for this model:

        >>> Jr = model.evaluate(cost, V, X0, formulation="relift")
        >>> for i, v in enumerate(V):
        ...     xs = model.rollout_relift(X0, v, 8)[..., 0]
        ...     us = np.stack([f(xs[:, [t]], v)[:, 0] for t in range(8)], axis=1)
        ...     hand[i] = (xs[:, :8] ** 2).sum(1) + 0.5 * (us ** 2).sum(1) + 2.0 * xs[:, 8] ** 2
        >>> bool(np.allclose(Jr, hand, rtol=1e-12))
        True
        >>> auto = model.evaluate(cost, V, X0)
        >>> bool(np.array_equal(auto, model.evaluate(cost, V, X0, formulation=model.formulation_for(8))))
        True
        """
        self._check_fitted()
        if return_std:
            from kncontrol.learning.uncertainty import calibrated_std

            if method != "auto" or action_cost is not None:
                raise ValueError("return_std=True takes the default action_cost and method; got "
                                 f"action_cost={action_cost!r}, method={method!r}")
            J = self.evaluate(cost, V, X0, family, batch_size=batch_size, progress=progress,
                              formulation=formulation)
            form = self.formulation_for(cost.horizon) if formulation == "auto" else formulation
            fam = family if family is not None else self.family_
            std = calibrated_std(self.cost_ensemble(cost, formulation=form), J, cost, V, X0, fam, form)
            return J, std
        a = check_evaluate_args(self, cost, V, X0, family, action_cost, batch_size, method, formulation)
        family, Vb, X0b, method, batch_size = a.family, a.V, a.X0, a.method, a.batch_size
        formulation = a.formulation
        if formulation == "auto":
            # a lifted-only reading or method asked for explicitly means the lifted recursion
            lifted_only = action_cost == "observable" or method != "auto"
            formulation = "lifted" if lifted_only else self.formulation_for(cost.horizon)
        if formulation == "relift":
            if action_cost == "observable" or method != "auto":
                raise ValueError("formulation='relift' has no lifted coefficients to read: it takes "
                                 f"action_cost='plugin' (or None) and method='auto'; got action_cost={action_cost!r}, "
                                 f"method={method!r}")
            return report_non_finite(self._evaluate_relift(cost, Vb, X0b, family, progress), "relift")
        action_cost = action_cost or EVALUATE_DEFAULTS[True]["lifted_action_cost"]
        if method != "reference" and not self.estimate_.forms_propagator:   # its own recursion, by solves
            return report_non_finite(self.estimate_.lifted_costs(cost, Vb, X0b, family, action_cost, True), "lifted")
        if method == "reference":
            return report_non_finite(self._evaluate_dense(cost, Vb, X0b, family, action_cost), "lifted")
        use_rank = self.rank is not None and method == "auto"
        out = np.empty((Vb.shape[0], X0b.shape[0]))
        chunks = range(0, Vb.shape[0], batch_size)
        if progress:
            from kncontrol._progress import progress_bar

            chunks = progress_bar(chunks, desc="policy evaluation", unit="batch")
        KX0 = self.state_kernel_.gram(self.X_, X0b)          # (m, n_x0)
        for s in chunks:
            Vc = Vb[s:s + batch_size]
            fn = self._evaluate_rank if use_rank else self._evaluate_reduced
            with np.errstate(over="ignore", invalid="ignore"):
                out[s:s + batch_size] = fn(cost, Vc, X0b, KX0, family, action_cost)
        return report_non_finite(out, "lifted")

    def cost_ensemble(self, cost, formulation: str = "auto"):
        """The cross-fitted, calibrated :class:`~kncontrol.learning.uncertainty.CostEnsemble` for ``cost``.

        A subclass whose predictions carry no uncertainty may return ``None``; :func:`~kncontrol.synthesize`
        then minimises the mean.

        Built on first use (``N_MEMBERS`` refits on ``(K-1)/K`` of the data with the selected kernels
        and ridge) and kept in ``cost_ensembles_``, keyed by the cost's weights, horizon and the
        formulation; a refit of the model forgets it.

        Parameters
        ----------
        cost : QuadraticCost
            The cost whose prediction the ensemble calibrates.
        formulation : str, default="auto"
            ``"auto"``, ``"lifted"`` or ``"relift"``, as in :meth:`evaluate`.
        """
        from kncontrol.learning.uncertainty import fit_cost_ensemble
        from kncontrol.systems.cost import QuadraticCost

        self._check_fitted()
        if not isinstance(cost, QuadraticCost):
            raise TypeError(f"cost must be a QuadraticCost; got {type(cost).__name__}")
        form = self.formulation_for(cost.horizon) if formulation == "auto" else formulation
        key = (int(cost.horizon), float(cost.discount), cost.Q.tobytes(), cost.R.tobytes(), cost.Qf.tobytes(), form,
               self.data_hash_)
        cache = self.__dict__.setdefault("cost_ensembles_", {})
        if key not in cache:
            cache.clear()                       # one at a time: each holds n_members fitted models
            cache[key] = fit_cost_ensemble(self, cost, seed=self.seed or 0, formulation=form)
        return cache[key]

    def _evaluate_relift(self, cost, Vb, X0, family, progress=False, rows: int = 8192):
        """Relift costs for every (policy, initial state) pair, with plugin actions.

        Policies are sorted so that neighbours share their policy-kernel support, and
        run in chunks of about ``rows`` (policy, state) rows: one state-kernel block and
        one matrix product per step for the whole chunk.
        """
        T, n0 = cost.horizon, X0.shape[0]
        n_p = Vb.shape[0]
        Xhat = np.empty((n_p, T, n0, self.n_states_))
        order = np.lexsort(Vb.T[::-1])
        per = max(1, rows // n0)
        chunks = range(0, n_p, per)
        if progress:
            from kncontrol._progress import progress_bar

            chunks = progress_bar(chunks, desc="policy evaluation (relift)", unit="batch")
        for s in chunks:
            idx = order[s:s + per]
            traj = self.estimate_.relift_policies(X0, Vb[idx], T)          # (n_c * n0, T, nx)
            Xhat[idx] = traj.reshape(idx.size, n0, T, -1).transpose(0, 2, 1, 3)
        with np.errstate(over="ignore", invalid="ignore"):
            return accumulate_cost(cost, family, Vb, X0, Xhat, None, "plugin")

    def formulation_for(self, horizon: int, n_policies: int = 8, n_states: int = 16,
                        tolerance: float = 0.05) -> str:
        """The formulation ``evaluate(formulation="auto")`` uses at this horizon: measured, not a rule.

        On probe pairs drawn from the training data (``n_policies`` policy parameters and
        ``n_states`` states of the snapshots, seeded by the model's ``seed``), the lifted
        recursion and relift are run for ``horizon`` steps. The lifted recursion (the
        paper's, and the fast one) is kept where it agrees with relift to ``tolerance``
        (relative, in the largest state norm along the orbit) on 90% of the probes (a few probes
        at the data's edge, under destabilising policies, are poor in both); otherwise
        relift, whose one-step re-projection does not carry the lifted recursion's
        spurious growing modes (algorithms.md §6). The measurement is cached per horizon
        and kept in :attr:`formulation_checks_`.

        Parameters
        ----------
        horizon : int
            The cost horizon.
        n_policies : int, default=8
            Number of probe policies.
        n_states : int, default=16
            Number of probe states.
        tolerance : float, default=0.05
            Relative agreement of the lifted recursion with relift that keeps the lifted recursion.
        """
        self._check_fitted()
        horizon = check_steps(horizon)
        cache = self.__dict__.setdefault("formulation_checks_", {})
        if horizon not in cache:
            val = self.validation_errors_
            if not self.estimate_.forms_propagator:
                # the lifted recursion is a sparse solve per step: relift is the large-m path
                cache[horizon] = FormulationCheck("relift", f"solver={self.solver_!r}", horizon=int(horizon))
            elif val is not None:
                # measured against the truth: the formulation with the smaller multi-step error
                # on the validation orbits given to fit
                form = "lifted" if val["lifted"] <= val["relift"] else "relift"
                cache[horizon] = FormulationCheck(form, "validation orbits", lifted_error=val["lifted"],
                                                  relift_error=val["relift"], steps=val["steps"],
                                                  n_orbits=val["n_orbits"])
            else:
                cache[horizon] = self._formulation_check(horizon, n_policies, n_states, tolerance)
        return cache[horizon].formulation

    def _formulation_check(self, horizon, n_policies, n_states, tolerance) -> FormulationCheck:
        rng = np.random.default_rng(self.seed)
        # probes from the training data (solver="nystrom": all of it, not only the centres)
        Xd, Wd, _ = self.estimate_.data
        m = Xd.shape[0]
        Vp = np.asarray(Wd[rng.choice(m, min(n_policies, m), replace=False)])     # lazy data: read these rows
        Xp = np.asarray(Xd[rng.choice(m, min(n_states, m), replace=False)])
        gaps = []
        with np.errstate(over="ignore", invalid="ignore"):
            for v in Vp:
                lifted = self.rollout(Xp, v, horizon)[:, 1:]
                relift = self.estimate_.relift_policies(Xp, v[None], horizon)
                scale = np.maximum(np.linalg.norm(relift, axis=2).max(1), np.linalg.norm(Xp, axis=1))
                gap = np.linalg.norm(lifted - relift, axis=2).max(1) / np.maximum(scale, 1e-300)
                gaps.append(np.where(np.isfinite(gap), gap, np.inf))
        gaps = np.concatenate(gaps)
        worst = float(np.max(gaps))
        q90 = float(np.quantile(gaps, 0.9))
        return FormulationCheck("lifted" if q90 <= tolerance else "relift", "lifted-relift gap",
                                horizon=int(horizon), max_gap=worst, q90_gap=q90, median_gap=float(np.median(gaps)),
                                tolerance=float(tolerance), n_probes=int(gaps.size))

    def spectral_radius(self, v) -> float:
        r"""Spectral radius of the learned closed-loop propagator for the policy ``v``.

        The lifted recursion for a fixed ``v`` is linear, ``b^{t+1} = P_{SS} \operatorname{diag}(k_S) b^t``
        on the support ``S`` of ``k_V(v)`` (algorithms.md §2, §6); its growth is governed by
        :math:`\rho(P_{SS} \operatorname{diag} k_S)`. A value above 1 for a stabilising law
        means the lifted predictions grow where the plant's do not.

        Parameters
        ----------
        v : array_like, shape (n_params,)
            The policy parameters.
        """
        return self.estimate_.spectral_radius(self._one_policy(v))

    def _one_policy(self, v) -> np.ndarray:
        """``v`` checked as one policy parameter vector of a fitted model: ``(n_params,)``."""
        self._check_fitted()
        Vb, _ = as_batch(v, "v", self.n_inputs_, allow_1d_as="point")
        if Vb.shape[0] != 1:
            raise ValueError(f"v must be one policy parameter vector of length {self.n_inputs_}; got {Vb.shape[0]} rows")
        return Vb[0]

    def _action_readouts(self, family, Vc):
        """``Theta @ u(Y | v)`` for every policy: ``(n_p, rows, n_a)`` (the estimate's readout of the actions)."""
        est = self.estimate_
        if family.linear_in_params:
            # u = Psi(x) v: Theta u(Y | v) = (Theta Psi(Y)) v, with Theta Psi(Y) computed once per family
            # (solver="nystrom": A K_mC^T Psi(Y), one pass over the data, or kept from the fit's pass)
            cache = est.cache.get("action_readout")
            if cache is None or (cache[0] is not family and cache[0].to_dict() != family.to_dict()):
                psi = family.basis_values(est.successors)                # (m, n_a, n_params)
                th = est.readout(psi.reshape(psi.shape[0], -1)).reshape((-1,) + psi.shape[1:])
                cache = est.cache["action_readout"] = (family, None, th)
            return np.einsum("jap,vp->vja", cache[2], Vc)
        UY = family.outer_unchecked(est.successors, Vc)                  # (n_p, m, n_a)
        n_p, m, na = UY.shape
        flat = UY.transpose(1, 0, 2).reshape(m, n_p * na)
        return est.readout(flat).reshape(-1, n_p, na).transpose(1, 0, 2)

    def _evaluate_reduced(self, cost, Vc, X0, KX0, family, action_cost):
        """Exact reduced recursion, run as an adjoint sweep on the readout rows.

        With ``D = diag(k_S)``, ``O`` the readout rows (state, and observable
        actions) restricted to ``S``: output at ``t+1`` is ``O D (P_SS D)^t b^0``.
        Sweeping ``L_{t+1} = L_t P_SS D`` from the left costs
        ``(n_states + n_actions)|S|^2`` per step, independent of the number of
        initial states. Policies of a chunk share the union ``U`` of their
        supports, so the sweep is one matrix–matrix product per step (entries
        outside a policy's own support stay exactly zero through ``D``).
        """
        T, nx, na = cost.horizon, self.n_states_, family.n_actions
        ThU = self._action_readouts(family, Vc) if action_cost == "observable" else None
        n_out = nx + (na if ThU is not None else 0)
        KV = self.input_kernel_.gram(Vc, self.W_)
        n_p, n0 = Vc.shape[0], X0.shape[0]
        Xhat = np.zeros((n_p, T, n0, nx))
        Ahat = np.zeros((n_p, max(T - 1, 0), n0, na))
        order = np.lexsort(Vc.T[::-1])                    # neighbouring policies share supports
        for s in range(0, n_p, self._union_chunk):
            idx = order[s:s + self._union_chunk]
            U = np.flatnonzero(np.any(KV[idx] != 0, axis=0))
            if U.size == 0:
                continue
            K = KV[np.ix_(idx, U)]                          # (n_c, |U|)
            PUU = self.P_[np.ix_(U, U)]
            rows = np.broadcast_to(self.C_[:, U], (idx.size, nx, U.size))
            if ThU is not None:
                rows = np.concatenate([rows, ThU[idx][:, U, :].transpose(0, 2, 1)], axis=1)
            mask = np.repeat(K, n_out, axis=0)               # (n_c * n_out, |U|)
            L = rows.reshape(-1, U.size) * mask
            B0 = KX0[U]
            for t in range(T):
                o = (L @ B0).reshape(idx.size, n_out, n0)
                Xhat[idx, t] = o[:, :nx].transpose(0, 2, 1)
                if t < T - 1:
                    if ThU is not None:
                        Ahat[idx, t] = o[:, nx:].transpose(0, 2, 1)
                    L = L @ PUU
                    L *= mask
        return accumulate_cost(cost, family, Vc, X0, Xhat, Ahat, action_cost)

    def _evaluate_rank(self, cost, Vc, X0, KX0, family, action_cost):
        """Rank-``r`` recursion with ``P ~= A B^T``: ``b^t = A z^t`` for ``t >= 1``.

        ``z^1 = B^T D b^0``, ``z^{t+1} = M_v z^t`` with ``M_v = B^T D A``; the
        output at ``t+1`` is ``O D A z^t`` (``t >= 1``) and ``O D b^0`` at ``t = 1``
        (exact). Every per-policy matrix is a sum over samples weighted by
        ``k_v``, so all policies of a chunk come from one matrix product with
        Khatri–Rao products of the factors.
        """
        T, nx, na = cost.horizon, self.n_states_, family.n_actions
        A, B, _ = self.propagator_factors_
        m, r = A.shape
        n_p, n0 = Vc.shape[0], X0.shape[0]
        KV = self.input_kernel_.gram(Vc, self.W_)                          # (n_p, m)
        KR = np.einsum("jr,js->jrs", B, A).reshape(m, r * r)
        M = (KV @ KR).reshape(n_p, r, r)                                    # B^T D A
        Z = (KV @ np.einsum("jr,jn->jrn", B, KX0).reshape(m, r * n0)).reshape(n_p, r, n0)
        OX1 = (KV @ np.einsum("ij,jn->jin", self.C_, KX0).reshape(m, nx * n0)).reshape(n_p, nx, n0)
        OX = (KV @ np.einsum("ij,jr->jir", self.C_, A).reshape(m, nx * r)).reshape(n_p, nx, r)
        Xhat = np.empty((n_p, T, n0, nx))
        Ahat = np.zeros((n_p, max(T - 1, 0), n0, na))
        Xhat[:, 0] = OX1.transpose(0, 2, 1)
        L = OX
        if action_cost == "observable" and T > 1:
            ThU = self._action_readouts(family, Vc) * KV[:, :, None]       # (n_p, m, n_a)
            Ahat[:, 0] = np.einsum("pja,jn->pna", ThU, KX0)
            L = np.concatenate([OX, np.einsum("pja,jr->par", ThU, A)], axis=1)
        # adjoint sweep: L_t = O M^(t-1) has n_states + n_actions rows, not n_x0 columns
        for t in range(1, T):
            o = np.matmul(L, Z)
            Xhat[:, t] = o[:, :nx].transpose(0, 2, 1)
            if t < T - 1:
                if L.shape[1] > nx:
                    Ahat[:, t] = o[:, nx:].transpose(0, 2, 1)
                L = np.matmul(L, M)
        return accumulate_cost(cost, family, Vc, X0, Xhat, Ahat, action_cost)

    def _evaluate_dense(self, cost, Vb, X0, family, action_cost):
        """Plain ``alpha^{t+1} = Theta (k_V ∘ (G_XY alpha^t))``, one policy at a time (a reference)."""
        self.estimate_.require_dense("evaluate(method='reference')", type(self).__name__)
        T = cost.horizon
        KX0 = self.state_kernel_.gram(self.X_, X0)
        KV = self.input_kernel_.gram(Vb, self.W_)
        UY = family.outer_unchecked(self.Y_, Vb) if action_cost == "observable" else None
        Xhat = np.empty((Vb.shape[0], T, X0.shape[0], self.n_states_))
        Ahat = np.zeros((Vb.shape[0], max(T - 1, 0), X0.shape[0], family.n_actions))
        for p in range(Vb.shape[0]):
            kv = KV[p][:, None]
            alpha = self.Theta_ @ (kv * KX0)
            for t in range(T):
                Xhat[p, t] = (self.Y_.T @ alpha).T
                if UY is not None and t < T - 1:
                    Ahat[p, t] = (UY[p].T @ alpha).T
                if t < T - 1:
                    alpha = self.Theta_ @ (kv * (self.GXY_ @ alpha))
        return accumulate_cost(cost, family, Vb, X0, Xhat, Ahat, action_cost)


