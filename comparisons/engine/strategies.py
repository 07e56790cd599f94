"""Strategies as data: each row of a table is one :class:`Strategy` object.

A strategy has a ``key``, a ``name``, the learned artefacts it ``needs`` (keys of
:mod:`~comparisons.engine.tasks` learning tasks), ``build(artefacts, benchmark,
settings) -> Controller`` and ``applicable(benchmark)``, which returns ``None``
when it applies and otherwise the reason it does not (the row is then listed as
skipped). :func:`default_strategies` builds the default set from a benchmark's
plant, cost and families; :func:`strategy_set` is what a benchmark offers (its
own hand-made set, e.g. the CSTR's paper rows, or the defaults), with the
``--extended`` and peers' rows flagged.
"""
from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from functools import partial
from typing import Callable

from comparisons.engine.tasks import (Artefacts, LearnTask, StrategyNotApplicable, input_state_task, kn_task,
                                      ol_synthesis_task)

__all__ = ["Strategy", "Artefacts", "StrategyNotApplicable", "default_strategies", "strategy_set",
           "select", "all_tasks", "row_warnings", "TRUE_MODEL", "PEERS"]

TRUE_MODEL = "true model"


@dataclass(frozen=True)
class Strategy:
    """One row of a comparison table.

    Parameters
    ----------
    key, name : str
        The row's key (``--strategies``) and its label in the table.
    build : callable
        ``build(artefacts, benchmark, settings)`` returning a
        :class:`kncontrol.Controller`, or ``(controller, info)`` where ``info`` may
        hold ``params``, ``data``, ``learn_s`` (seconds of learning done inside the
        row, e.g. a peer's fit) and ``name``. Raise :class:`StrategyNotApplicable` to
        skip the row with a reason.
    needs : tuple of LearnTask
        The learning tasks whose results it uses (``artefacts[task.key]``).
    applicable : callable, optional
        ``applicable(benchmark) -> None`` (it applies) or the reason it does not.
    family : str, optional
        The family whose optimum gives the row's regret (default: the benchmark's first family).
    data : str or callable, optional
        The data it uses (``data(benchmark, settings) -> str``); a build's ``info["data"]`` wins.
    extended, peer : bool
        Rows only with ``--extended``, and the peers' rows (``--peers`` on the CSTR).
    weight : float
        Estimated seconds (its scheduling priority: longest chains start first).
    """

    key: str
    name: str
    build: Callable
    needs: tuple = ()
    applicable: Callable | None = None
    family: str | None = None
    data: object = None
    extended: bool = False
    peer: bool = False
    weight: float = 1.0

    def why_not(self, benchmark) -> str | None:
        """``None`` if the strategy applies to ``benchmark``, else the reason."""
        if self.applicable is None:
            return None
        return self.applicable(benchmark)

    def data_text(self, benchmark, settings) -> str | None:
        return self.data(benchmark, settings) if callable(self.data) else self.data


# ------------------------------------------------------------------ builders
def build_lqr(art, bench, settings, *, kind):
    from kncontrol.control import lqr

    c = bench.cost
    try:
        return lqr(bench.plant, c.Q, c.R, kind=kind)
    except ValueError as exc:
        if "no stabilising solution" in str(exc):
            raise StrategyNotApplicable(str(exc)) from None
        raise


def build_nmpc(art, bench, settings, *, backend):
    from kncontrol.control import NonlinearMPC

    return NonlinearMPC(bench.plant, bench.cost, settings.horizon, backend=backend)


def build_linear_mpc(art, bench, settings):
    from kncontrol.control import LinearMPC

    return LinearMPC(bench.plant, bench.cost, settings.horizon)


def build_explicit(art, bench, settings, *, task, family):
    r = art[task]
    return bench.families[family].fixed(r["params"], name=task, metadata={"data_hash": r["data_hash"]})


def build_koopman_mpc(art, bench, settings, *, model, formulation):
    """Koopman MPC on the learned input–state model ``art[model]``.

    A lifted row runs on the balanced truncation of the lifted recursion (``propagator="reduced"``,
    :mod:`kncontrol.control.koopman_reduced`) when that recursion is stable (lifted spectral radius
    below 1: balanced truncation is defined for stable systems), else, and with
    ``settings.full_propagator`` (``--full-propagator``), on the full ``m x m`` propagator.

    ``formulation="auto"``: lifted when the lifted recursion is stable (spectral radius below 1),
    relift otherwise, both as a real-time iteration (one Gauss–Newton QP per step from the
    shifted plan, three on a cold start: the lifted default). Iterating relift to convergence,
    KoopmanMPC's relift default, costs about 9 times as much for closed-loop costs within 1%
    (pendulum and tank, 4 orbits). ``"lifted"``/``"relift"``: KoopmanMPC's own defaults.
    """
    from kncontrol.control import KoopmanMPC

    info, options = {}, {}
    if formulation == "auto":
        rho = art.info.get(model, {}).get("lifted_spectral_radius")
        formulation = "lifted" if rho is not None and rho < 1.0 else "relift"
        txt = "not computed" if rho is None else f"{rho:.3f}"
        info["note"] = f"{formulation}, real-time iteration (lifted spectral radius {txt})"
        options = {"max_iter": 1, "cold_max_iter": 3}
    rho = art.info.get(model, {}).get("lifted_spectral_radius")
    if formulation == "lifted" and not getattr(settings, "full_propagator", False) and rho is not None and rho < 1.0:
        options.update(propagator="reduced", reduction_seed=settings.seed)
    ctrl = KoopmanMPC(art[model], bench.cost, settings.horizon, formulation=formulation, **options)
    if ctrl.reduction is not None:
        red = ctrl.reduction
        txt = f"reduced propagator: balanced truncation, order {red.order} of {red.V.shape[0]}"
        info["note"] = f"{info['note']}; {txt}" if "note" in info else txt
    return (ctrl, info) if info else ctrl


# -------------------------------------------------------------- applicability
def needs_continuous(bench):
    if bench.plant.rhs is None:
        return "the plant is discrete-time: it has no continuous-time linearisation (see lqr_discrete)"
    return None


def needs_do_mpc(bench):
    if importlib.util.find_spec("do_mpc") is None:
        return "do-mpc is not installed"
    if bench.cost.discount != 1.0:
        return f"the do-mpc backend needs an undiscounted cost; the cost's discount is {bench.cost.discount}"
    return None


def needs_family(bench, family=None):
    if family is None and not bench.families:
        return "the benchmark has no policy family"
    if family is not None and family not in bench.families:
        return f"the benchmark has no family {family!r}"
    return None


# ------------------------------------------------------------------ data text
def snapshots_text(kind):
    return lambda bench, settings: f"{settings.m} {kind} snapshots"


CLOSED_LOOP = snapshots_text("closed-loop")
OPEN_LOOP = snapshots_text("open-loop")


# ------------------------------------------------------------------ default set
def true_model_rows() -> list:
    """LQR (continuous and discrete), both NMPCs and linear MPC: the rows that use the true model."""
    return [
        Strategy("lqr", "LQR (continuous-time gain)", partial(build_lqr, kind="continuous"),
                 applicable=needs_continuous, data=TRUE_MODEL, weight=0.1),
        Strategy("lqr_discrete", "LQR (discrete-time gain)", partial(build_lqr, kind="discrete"),
                 data=TRUE_MODEL, weight=0.1),
        Strategy("nmpc_casadi", "NMPC, true model (native CasADi)", partial(build_nmpc, backend="casadi"),
                 data=TRUE_MODEL, weight=2.0),
        Strategy("nmpc_do_mpc", "NMPC, true model (do-mpc)", partial(build_nmpc, backend="do-mpc"),
                 applicable=needs_do_mpc, data=TRUE_MODEL, weight=10.0),
        Strategy("linear_mpc_osqp", "Linear MPC (OSQP)", build_linear_mpc, data=TRUE_MODEL, weight=0.5),
    ]


def default_strategies(bench) -> list:
    """The default rows for a plant without a hand-made set.

    LQR (continuous, discrete), NMPC (native CasADi, do-mpc), linear MPC; per
    family, KN synthesis and open-loop synthesis (on the linear–radial input–state
    model, relift where its lifted recursion is not stable); Koopman MPC on the
    same model (relift where the lifted recursion is not stable); the peers'
    pipelines (flagged ``peer``).
    """
    rows = true_model_rows()
    for f in bench.families:
        rows.append(Strategy(f"kn_synthesis_{f}", f"Koopman-Nemytskii synthesis ({f})",
                             partial(build_explicit, task=f"kn_synthesis_{f}", family=f),
                             needs=(kn_task(f),), family=f, data=CLOSED_LOOP, weight=0.2))
    for f in bench.families:
        rows.append(Strategy(f"ol_synthesis_{f}", f"Open-loop Koopman synthesis ({f})",
                             partial(build_explicit, task=f"ol_synthesis_{f}", family=f),
                             needs=(ol_synthesis_task(f, "auto"),), family=f, data=OPEN_LOOP, weight=0.2))
    rows.append(Strategy("koopman_mpc", "Koopman MPC (lin.-rad.; relift if the lifted recursion is unstable)",
                         partial(build_koopman_mpc, model="ol_linear_radial", formulation="auto"),
                         needs=(input_state_task("linear_radial"),), data=OPEN_LOOP, weight=40.0))
    if not bench.families:               # listed as skipped, with the reason
        for key, name in (("kn_synthesis", "Koopman-Nemytskii synthesis"),
                          ("ol_synthesis", "Open-loop Koopman synthesis")):
            rows.append(Strategy(key, name, _never, applicable=needs_family))
    rows += peer_strategies(bench)
    return rows


def _never(art, bench, settings):      # pragma: no cover - applicable() skips it first
    raise StrategyNotApplicable("the benchmark has no policy family")


# ------------------------------------------------------------------ peers
# strategy key, name in comparisons.peers.PEERS, label, the model it shares (a learning task), the library
PEER_ROWS = (
    ("sindy_lqr", "sindy-lqr", "SINDy model (pysindy), LQR", "sindy", "pysindy"),
    ("sindy_nmpc", "sindy-nmpc", "SINDy model (pysindy), NMPC (native CasADi)", "sindy", "pysindy"),
    ("sindy_tuned", "sindy-tuned", "SINDy model (pysindy), tuned gains", "sindy", "pysindy"),
    ("edmdc_lqr", "edmdc-lqr", "EDMD with control (pykoop), LQR", "edmdc", "pykoop"),
    ("edmdc_mpc", "edmdc-mpc", "EDMD with control (pykoop), linear MPC (OSQP)", "edmdc", "pykoop"),
    ("direct_tpe", "direct-tpe", "Direct policy search on the simulator (optuna TPE)", None, "optuna"),
    ("direct_cma", "direct-cma", "Direct policy search on the simulator (CMA-ES)", None, "cma"),
    # the same-job peers (issue 24): rows with --peers --extended (the CSTR) or --extended (benchmarks whose
    # default set holds the peers), so that no default set changes
    ("deepc", "deepc", "DeePC (deepctools), regularised: lambda_g=1, lambda_y=1e4", None, "deepctools"),
    ("gp_tuned", "gp-tuned", "GP dynamics (scikit-learn), gains tuned by CMA-ES on the GP mean", "gp", "sklearn"),
    ("direct_bo", "direct-bo", "Direct policy search on the simulator (Bayesian optimisation, GP-EI)", None,
     "bayes_opt"),
)
PEERS = tuple(r[0] for r in PEER_ROWS)
_TUNED = ("sindy-tuned", "direct-tpe", "direct-cma", "gp-tuned", "direct-bo")      # they tune a family's parameters
_OPT_IN = ("deepc", "gp-tuned", "direct-bo")      # flagged extended as well as peer


def peer_applicable(bench, *, peer, library):
    if importlib.util.find_spec("comparisons.peers") is None:
        return "the peers' pipelines (comparisons.peers) are not installed"
    if importlib.util.find_spec(library) is None:
        return f"{library} is not installed (pip install 'kncontrol[peers]')"
    if peer in _TUNED:
        return needs_family(bench)
    return None


def build_peer(art, bench, settings, *, peer, model):
    """A peer's row: ``comparisons.peers.PEERS[peer]`` on the model learned once for its siblings
    (``art["peer_<model>"]``), or on the true plant's rollouts (direct search)."""
    from comparisons.peers import PEERS as builders

    fam = next(iter(bench.families.values()), None)
    kw = {"seed": settings.seed}
    if model is not None:
        kw["model"] = art[f"peer_{model}"]
    if peer in _TUNED and settings.peer_budget is not None:
        kw["budget"] = settings.peer_budget
    if peer == "deepc":             # KN's data budget: m transitions, in open-loop trajectories from the x0 box
        kw.update(budget=settings.m, horizon=settings.horizon, x0_box=bench.x0_box, excitation=0.3)
    elif peer == "gp-tuned":        # rollouts of the GP mean from the states KN's synthesis starts from
        kw["x0"] = bench.synthesis_states(settings.seed)
    ctrl, info = builders[peer](bench.plant, bench.cost, fam, None, **kw)
    return ctrl, {k: info[k] for k in ("data", "learn_s", "params") if k in info}


def peer_strategies(bench) -> list:
    """The peers' rows (flagged ``peer``): SINDy (LQR, NMPC, tuned gains), EDMDc (LQR, linear MPC) and
    direct policy search; the SINDy, EDMDc and GP models are learned once (:func:`peer_model_task`). DeePC,
    GP policy search and Bayesian optimisation are flagged ``extended`` too (``--peers --extended``)."""
    out = []
    for key, peer, name, model, library in PEER_ROWS:
        needs = () if model is None else (peer_model_task(model),)
        out.append(Strategy(key, name, partial(build_peer, peer=peer, model=model), needs=needs,
                            applicable=partial(peer_applicable, peer=peer, library=library),
                            data="rollouts" if model is None else CLOSED_LOOP, peer=True,
                            extended=peer in _OPT_IN, weight=20.0 if peer in _TUNED else 3.0))
    return out


def peer_model_task(model: str) -> LearnTask:
    from comparisons.engine.tasks import learn_peer_model

    return LearnTask(f"peer_{model}", partial(learn_peer_model, fit=f"fit_{model}"), weight=8.0)


# ------------------------------------------------------------------ selection
def strategy_set(bench) -> list:
    """Every strategy the benchmark offers, in table order (its own set, or the defaults)."""
    rows = list(bench.strategies) if bench.strategies is not None else default_strategies(bench)
    keys = [s.key for s in rows]
    dup = sorted({k for k in keys if keys.count(k) > 1})
    if dup:
        raise ValueError(f"benchmark {bench.name!r}: strategy keys must be unique; {dup} appear twice")
    return rows


def select(bench, keys=None, *, peers: bool = False, extended: bool = False, name: str = "strategies") -> list:
    """The strategies of a run: ``keys`` (any offered key, in table order), or the default set
    (no ``extended`` rows; peers' rows if ``bench.default_peers`` or ``peers``) plus the
    ``extended`` and ``peers`` rows asked for."""
    offered = strategy_set(bench)
    if keys is not None:
        known = {s.key for s in offered}
        bad = [k for k in keys if k not in known]
        if bad:
            raise ValueError(f"{name}: unknown strategy key(s) {sorted(bad)} for benchmark {bench.name!r}; "
                             f"expected keys from {[s.key for s in offered]}")
        want = set(keys)
        return [s for s in offered if s.key in want]
    return [s for s in offered
            if (extended or not s.extended) and (not s.peer or peers or bench.default_peers)]


def reference_family(bench, strategy: Strategy) -> str | None:
    """The family whose optimum gives the row's regret: its own, else the benchmark's first."""
    if strategy.family is not None:
        return strategy.family
    return next(iter(bench.families), None)


def all_tasks(strategies) -> dict:
    """``key -> LearnTask`` of every task the strategies need, dependencies included."""
    out: dict = {}

    def add(t: LearnTask):
        if t.key not in out:
            out[t.key] = t
            for d in t.deps:
                add(d)

    for s in strategies:
        for t in s.needs:
            add(t)
    return out


def row_warnings(strategy: Strategy | None, task_warnings: dict, result: dict | None) -> list:
    """The TrustWarnings behind a row, without repeats: those of the learning tasks it needs (their
    dependencies included: a law synthesised on a model whose fit warned is not vouched for either), then
    those its own build and simulation raised (``result["warnings"]``)."""
    out: list = []
    if strategy is not None:
        for key in all_tasks([strategy]):
            out += list(task_warnings.get(key) or ())
    out += list((result or {}).get("warnings") or ())
    return list(dict.fromkeys(out))
