"""Peers' pipelines: what a user would pick instead of the Koopman–Nemytskii method, on the same data budget.

Each peer is one function with the same signature::

    controller, info = build_<peer>(plant, cost, family=None, snapshots=None, *,
                                    seed=0, budget=..., **options)

- ``plant`` (:class:`kncontrol.Plant`): the true plant. Model-based peers use
  only its sizes, boxes and ``dt``; :func:`build_direct_search` rolls it out.
- ``cost`` (:class:`kncontrol.QuadraticCost`): the weights (and the horizon of
  an MPC or of a tuning objective).
- ``family`` (:class:`kncontrol.PolicyFamily`): required by the peers that tune
  its parameters (``sindy-tuned``, ``direct-*``), checked and ignored by the others.
- ``snapshots`` (:class:`kncontrol.Snapshots`): the ``m`` pairs
  ``(x, a) -> y`` the model-based peers identify from (``Snapshots.a`` are the
  applied actions ``clip(u(x | v))``); must be ``None`` for direct search.
- ``seed``: every random choice (held-out splits, RBF centres, samplers).
- ``budget``: plant rollouts for direct search, model evaluations for
  ``sindy-tuned``; ``None`` for the peers that spend none.

``controller(x) -> a`` takes one state ``(n_states,)`` (and a batch
``(n, n_states)`` where ``controller.supports_batch``), and has ``name``,
``n_states``, ``n_actions`` and ``reset()``. ``info`` is a dict with at least
``data`` (``"1000 snapshots"`` or ``"2400 rollouts of 25 steps"``), ``learn_s``
(wall seconds to build the controller) and, for family-based peers,
``params`` (the tuned ``v``). Model-based rows also return the fitted
``model``; pass it back as ``model=`` to build the sibling rows without
refitting.

Peers (:data:`PEERS`, name -> function):

========================  ===========================================================
``sindy-lqr``             pysindy SINDy with control, LQR on its linearisation
``sindy-nmpc``            pysindy SINDy model in the native CasADi NMPC
``sindy-tuned``           family's parameters tuned on the SINDy model
``edmdc-lqr``             pykoop EDMD with control (RBF lifting), LQR in lifted coordinates
``edmdc-mpc``             pykoop EDMDc, Korda–Mezić condensed linear MPC (OSQP)
``direct-tpe``            family's parameters by optuna TPE on plant rollouts
``direct-cma``            family's parameters by CMA-ES (pycma) on plant rollouts
``direct-bo``             family's parameters by Bayesian optimisation (bayesian-optimization, GP-EI)
``deepc``                 regularised DeePC (deepctools) on open-loop trajectories
``gp-tuned``              scikit-learn GP dynamics, family's parameters tuned by CMA-ES on its mean
========================  ===========================================================

The peer libraries come with the ``peers`` extra (``pip install
'kncontrol[peers]'``): pysindy, pykoop, optuna, cma, deepctools,
bayesian-optimization (scikit-learn comes with it).
"""
from __future__ import annotations

from functools import partial

from ._common import PeerController, PeerInputError
from .deepc import DeePCController, build_deepc, sample_trajectories_open_loop
from .edmdc import LiftedModel, build_edmdc_lqr, build_edmdc_mpc, fit_edmdc
from .gp_policy import GPModel, build_gp_tuned, fit_gp
from .lifted_mpc import CondensedLiftedMPC
from .policy_search import build_direct_search, closed_loop_cost
from .sindy import SindyModel, build_sindy_lqr, build_sindy_nmpc, build_sindy_tuned, fit_sindy

__all__ = ["PEERS", "PeerController", "PeerInputError", "SindyModel", "LiftedModel", "CondensedLiftedMPC",
           "fit_sindy", "fit_edmdc", "build_sindy_lqr", "build_sindy_nmpc", "build_sindy_tuned",
           "build_edmdc_lqr", "build_edmdc_mpc", "build_direct_search", "closed_loop_cost", "DeePCController",
           "build_deepc", "sample_trajectories_open_loop", "GPModel", "fit_gp", "build_gp_tuned"]

PEERS = {
    "sindy-lqr": build_sindy_lqr,
    "sindy-nmpc": build_sindy_nmpc,
    "sindy-tuned": build_sindy_tuned,
    "edmdc-lqr": build_edmdc_lqr,
    "edmdc-mpc": build_edmdc_mpc,
    "direct-tpe": partial(build_direct_search, method="tpe"),
    "direct-cma": partial(build_direct_search, method="cma"),
    "direct-bo": partial(build_direct_search, method="bo"),
    "deepc": build_deepc,
    "gp-tuned": build_gp_tuned,
}
