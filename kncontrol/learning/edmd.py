r"""The kernel-EDMD core shared by the closed-loop (KN) and input–state operators.

Data ``(x_j, w_j, y_j)``, ``j = 1..m``, where ``w`` is a policy parameter
(Koopman–Nemytskii) or an action (input–state operator). With a state kernel
:math:`\kappa` and a second kernel :math:`\varkappa` (algorithms.md §2):

* Gram :math:`G = K_X \circ K_W`, :math:`\Theta = (G + m\beta I)^{-1}`;
* one step: :math:`\alpha = \Theta (k_X(x) \circ k_W(w))`, :math:`\hat x^+ = Y^\top \alpha`;
* operator recursion: :math:`\alpha^{t+1} = \Theta (k_W(w_t) \circ (G_{XY} \alpha^t))`,
  with :math:`G_{XY}[j, i] = \kappa(x_j, y_i)`.

The fitted state keeps :math:`\Theta`, :math:`P = G_{XY}\Theta` and
:math:`C = Y^\top\Theta`, from which every recursion is a product of small
matrices. Subclasses only say which second kernel they use and how they read
their data (:meth:`KernelEDMD._inputs`).
"""
from __future__ import annotations

import dataclasses
import functools
import time
import warnings
from dataclasses import dataclass

import numpy as np

from kncontrol._results import Result
from kncontrol._params import Interval, Options, ParamsMixin, check_is_fitted, store_params
from kncontrol._validation import as_batch, check_finite
from kncontrol.kernels import LinearRadialKernel, RadialKernel
from kncontrol.kernels.scales import pairwise_distance_quantile
from kncontrol.learning import solvers, streaming
from kncontrol.learning.solvers import SOLVERS
from kncontrol.learning.sparse import DEFAULT_N_NEIGHBORS

__all__ = ["KernelEDMD", "FitInfo"]

SCALE_RULES = ("auto", "sparsity", "fixed")
SELECTION_RULES = ("auto", "loo", "multistep")


def _check_spread(arr: np.ndarray, name: str) -> None:
    """Refuse data so spread out that their pairwise distances overflow float64."""
    with np.errstate(over="ignore", invalid="ignore"):
        diameter = float(np.sqrt(np.sum(np.ptp(arr, axis=0) ** 2))) if arr.size else 0.0
    if not np.isfinite(diameter):
        raise ValueError(f"{name} spans {float(np.max(np.ptp(arr, axis=0))):.3g} in one coordinate: its pairwise "
                         "distances overflow float64 (inf), so no kernel scale can be chosen. Rescale the data")


@dataclass(frozen=True)
class FitInfo(Result):
    """What ``fit`` chose and measured (kept as ``fit_info_``).

    Parameters
    ----------
    state_scale : float
        Support radius of the state kernel.
    input_scale : float
        Support radius of the second kernel.
    regularization : float
        The ridge ``beta``.
    loo_rmse : float or None
        Leave-one-out RMSE of the selected fit, if computed.
    condition_number : float
        Condition number of the regularised Gram matrix.
    jitter : float
        Diagonal jitter added for the factorisation.
    n_dropped_origin : int
        Snapshots at the origin left out.
    gram_sparsity : float
        Share of exact zeros in the Gram matrix.
    selection : list
        One row (a dict) per candidate the selection scored.
    seconds : float
        Wall-clock seconds of the fit.
    criterion : str, default="loo"
        The selection criterion that chose: ``"loo"``, ``"multistep"`` or ``"holdout"``.
    multistep_error : float or None, default=None
        The selected fit's multi-step error (``criterion="multistep"``).
    holdout_rmse : float or None, default=None
        The selected fit's hold-out RMSE (``criterion="holdout"``).
    grid_edges : list, default=list()
        One row per end of a selection grid that was reached
        (:mod:`kncontrol.learning.selection_edges`).
    """

    state_scale: float
    input_scale: float
    regularization: float
    loo_rmse: float | None
    condition_number: float
    jitter: float
    n_dropped_origin: int
    gram_sparsity: float
    selection: list
    seconds: float
    criterion: str = "loo"
    multistep_error: float | None = None
    holdout_rmse: float | None = None
    grid_edges: list = dataclasses.field(default_factory=list)

    def summary(self) -> str:
        """One line: the chosen scales and ridge, the selection criterion and its score, the fit time."""
        score = (f"multi-step error {self.multistep_error:.3g}" if self.multistep_error is not None
                 else f"LOO RMSE {self.loo_rmse:.3g}" if self.loo_rmse is not None
                 else f"held-out RMSE {self.holdout_rmse:.3g}" if self.holdout_rmse is not None else "no score")
        return (f"scales: state {self.state_scale:.4g}, input {self.input_scale:.4g}; regularization "
                f"{self.regularization:.3g} (jitter {self.jitter:.3g}); selected by {self.criterion} ({score}) "
                f"over {len(self.selection)} candidates; condition number {self.condition_number:.3g}; Gram "
                f"{100 * self.gram_sparsity:.1f}% zeros; {self.n_dropped_origin} origin samples dropped; "
                f"{self.seconds:.3g} s")

def _scale_shape(kernel, Z: np.ndarray, what: str, owner: str, box=None):
    """Relative per-coordinate radii (geometric mean 1) for the scale search, or ``None`` (isotropic).

    A kernel given with a per-coordinate ``scale`` keeps that shape (its overall size is
    re-selected, with a warning saying so). Otherwise coordinates whose spreads differ get
    radii proportional to their spreads, so that a box of very unequal sides (gains of 0.4
    and of 9 in one family) is not seen through one isotropic radius that must be as large
    as the longest side. The spread is the side of the box the data were sampled in
    (``box``, from the snapshots' metadata), else the data's range; equal sides give
    ``None``: the isotropic search.
    """
    radial = getattr(kernel, "radial", kernel)
    given = getattr(radial, "scale", None)
    if given is not None and np.ndim(given) == 1:
        w = np.asarray(given, dtype=float)
        warnings.warn(f"{owner}: the {what}'s per-coordinate scale {w.tolist()} is kept as the shape of "
                      "its support; its overall size is selected from the data (scales='fixed' keeps it as given)",
                      UserWarning, stacklevel=5)
    else:
        w = np.asarray(np.ptp(Z, axis=0)) if box is None else box[:, 1] - box[:, 0]
        if np.all(w == w[0]) or np.any(w <= 0):
            return None
    return w / np.exp(np.mean(np.log(w)))


def _sampling_box(snapshots, n_states: int, n_inputs: int):
    """The ``(n_states + n_inputs, 2)`` box the snapshots were sampled in (metadata), or ``None``."""
    box = snapshots.meta.get("box")
    if box is None:
        return None
    try:
        box = np.asarray(box, float)
    except (TypeError, ValueError):
        return None
    return box if box.shape == (n_states + n_inputs, 2) and np.all(np.isfinite(box)) else None


class _ShapedScale:
    """A kernel whose ``with_scale(s)`` gives radii ``s * shape`` (``shape=None``: plain ``s``)."""

    def __init__(self, kernel, shape):
        self.kernel, self.shape = kernel, shape

    def with_scale(self, s):
        return self.kernel.with_scale(s if self.shape is None else s * self.shape)


class _Fitted:
    """A fitted attribute read from the estimator's fit object (``estimate_``); read-only.

    ``AttributeError`` before ``fit``, and for what the fitted solver does not form (``Theta_`` of a
    Nyström fit, ``P_`` of a sparse one), so ``hasattr`` answers what the model has. ``settable``
    attributes (``P_``: a perturbation study scales the propagator) replace the fit object by a copy
    holding the new value, never edit it in place.
    """

    def __init__(self, field: str, doc: str, settable: bool = False):
        self.field, self.__doc__, self.settable = field, doc, settable

    def __set_name__(self, owner, name):
        self.name = name

    def __get__(self, obj, objtype=None):
        if obj is None:
            return self
        estimate = obj.__dict__.get("estimate_")
        if estimate is None:
            raise AttributeError(f"this {type(obj).__name__} is not fitted: it has no {self.name}")
        try:
            return getattr(estimate, self.field)
        except AttributeError:
            raise AttributeError(f"this {type(obj).__name__}, fitted with solver={estimate.name!r}, forms no "
                                 f"{self.name}") from None

    def __set__(self, obj, value):
        if not self.settable:
            raise AttributeError(f"{self.name} is a fitted attribute (read-only): refit to change it")
        self.__get__(obj)                       # not fitted, or not formed by this solver: AttributeError
        obj.estimate_ = obj.estimate_.replace(**{self.field: value})


class KernelEDMD(ParamsMixin):
    """Kernel EDMD of ``(x, w) -> y`` with a product kernel; base of both operators.

    Parameters
    ----------
    state_kernel : RadialKernel or LinearRadialKernel or None, default=None
        Kernel on states (default: linear–radial Wendland, ``k = 2``).
    input_kernel : RadialKernel or None, default=None
        Kernel on the second variable (default: radial Wendland, ``k = 2``).
    regularization : float or "auto", default="auto"
        ``beta`` in :math:`\\Theta = (G + m \\beta I)^{-1}`, or ``"auto"``
        (chosen with the scales by leave-one-out error, relative to the mean
        Gram diagonal).
    rank : int or None, default=None
        ``None`` for the full estimate, or ``r``: a rank-``r`` compression of
        the multi-step propagator :math:`P = G_{XY}\\Theta`, from a rank-``r``
        pivoted-Cholesky (Nyström) factorisation of the state kernel on the
        states and successors, :math:`G_{XY} \\approx \\Phi_X \\Phi_Y^\\top`, so
        :math:`P \\approx \\Phi_X (\\Theta\\Phi_Y)^\\top`. One-step predictions are
        unchanged; policy evaluation becomes an ``r x r`` recursion per policy.
    reduced_rank : bool, default=False
        With ``rank=r``: the estimator itself is of rank ``r``, the reduced-rank regression of
        Kostic et al. (:mod:`kncontrol.learning.reduced_rank`) instead of the compression above:
        ``Theta_`` is the rank-``r`` minimiser of the regularised one-step risk (one-step
        predictions change too) and ``P = U V^T`` exactly. ``solver="dense"`` or ``"nystrom"``.
    scales : {"auto", "sparsity", "fixed"}, default="auto"
        ``"auto"`` (leave-one-out one-step error over a grid of support
        radii around the sparsity rule), ``"sparsity"`` (the paper's rule:
        Gram share of zeros = ``sparsity_target``) or ``"fixed"`` (the kernels'
        own ``scale``).
    sparsity_target : float, default=0.5
        Share of zero Gram entries the ``"sparsity"`` scale rule aims at.
    scale_factors : tuple of float, default=(0.5, 1.0, 2.0, 4.0, 8.0)
        Multiples of the base scale tried by the ``"auto"`` selection.
    regularization_grid : tuple of float, default=(1e-10, 1e-07, 0.0001)
        Ridges tried by ``regularization="auto"``.
    drop_origin : bool, default=True
        Leave out snapshots at the origin (their successor is 0 under any policy).
    selection_subsample : int, default=600
        Rows the selection scores on (a seeded subsample).
    seed : int or None, default=0
        Seed of the selection subsample.
    selection : {"auto", "loo", "multistep"}, default="auto"
        How scales and ridge are chosen: ``"loo"`` (leave-one-out one-step error),
        ``"multistep"`` (multi-step error on the validation orbits given to ``fit``, which it
        needs) or ``"auto"`` (multi-step when validation orbits are given, else leave-one-out).
    solver : {"dense", "nystrom", "sparse", "auto"}, default="dense"
        ``"dense"`` (default: the ``m x m`` estimate above), ``"nystrom"``
        (:mod:`kncontrol.learning.nystrom`: ``n_centers`` centres chosen among the data by
        greedy pivoted Cholesky; ``O(m M^2)`` time, ``O(M^2)`` memory) or ``"auto"``
        (``"nystrom"`` above ``AUTO_NYSTROM_ABOVE = 5000`` samples). With ``"nystrom"``, ``X_``,
        ``W_``, ``Y_`` hold the centres' snapshots, ``C_`` and ``P_`` are over the centres,
        ``A_`` and ``nystrom_`` replace ``Theta_`` and ``GXY_`` (which are not formed), and
        the reference (``m x m``) evaluation paths are not available. Scales and
        regularisation are selected as for ``"dense"`` (on ``selection_subsample`` samples),
        over ``scale_factors`` extended by 2x and 4x its largest factor: the leave-one-out
        optimum often lies beyond it (wide, low-rank kernels), where the ``m x m`` Gram is too
        ill-conditioned for a stable lifted recursion but the pivoted-Cholesky centres keep the
        Nyström system well posed (the CSTR's figures: ``docs/performance.md``, "Large m").
        ``"sparse"`` (:mod:`kncontrol.learning.sparse`): compactly supported kernels with radii for
        ``n_neighbors``, a sparse Gram and a sparse Cholesky (CHOLMOD, from the ``sparse`` extra) or
        conjugate gradients; the ridge by a 10% hold-out; relift is its evaluation path.
    n_centers : int or None, default=None
        ``None`` (``min(m, DEFAULT_N_CENTERS)``, 1000) or the number ``M`` of Nyström centres.
    n_neighbors : int, default=64
        ``solver="sparse"`` only (unless ``scales="fixed"``): the state and second kernels' radii are the
        sparsity rule's times one common factor for which a datum has on average ``n_neighbors`` data
        points (itself included) inside the product kernel's support; the Gram then has about
        ``n_neighbors m`` nonzeros. At most the number of samples.
    """

    _input_name = "w"
    # the constructor parameter holding the second kernel (policy or action kernel)
    _input_kernel_param = "input_kernel"
    _kernel_types = (type(None), RadialKernel, LinearRadialKernel)
    _parameter_constraints = {
        "state_kernel": [None, RadialKernel, LinearRadialKernel],
        "input_kernel": [None, RadialKernel, LinearRadialKernel],
        "regularization": [Options(("auto",)), Interval(float, 0, None, closed="left")],
        "rank": [None, Interval(int, 1, None)],
        "reduced_rank": ["boolean"],
        "scales": [Options(SCALE_RULES)],
        "sparsity_target": [Interval(float, 0, 1, closed="neither")],
        "scale_factors": ["positive sequence"],
        "regularization_grid": ["non-negative sequence"],
        "drop_origin": ["boolean"],
        "selection_subsample": [Interval(int, 2, None)],
        "seed": [None, Interval(int, 0, None)],
        "selection": [Options(SELECTION_RULES)],
        "solver": [Options(SOLVERS)],
        "n_centers": [None, Interval(int, 1, None)],
        "n_neighbors": [Interval(int, 1, None)],
    }

    def __init__(self, *, state_kernel=None, input_kernel=None, regularization="auto", rank=None,
                 reduced_rank=False, scales="auto", sparsity_target=0.5, scale_factors=(0.5, 1.0, 2.0, 4.0, 8.0),
                 regularization_grid=(1e-10, 1e-7, 1e-4), drop_origin=True, selection_subsample=600,
                 seed=0, selection="auto", solver="dense", n_centers=None, n_neighbors=DEFAULT_N_NEIGHBORS):
        store_params(self, locals())

    # the fitted state, read from the fit object of the solver (``estimate_``)
    X_ = _Fitted("X", "States the model runs on ``(rows, n_states)`` (the data; ``solver='nystrom'``: the centres).")
    W_ = _Fitted("W", "Second inputs (policy parameters or actions) of those rows.")
    Y_ = _Fitted("Y", "Successors of those rows.")
    C_ = _Fitted("C", "Readout ``C = Y^T Theta`` (``n_states x rows``).")
    P_ = _Fitted("P", "Propagator ``P = G_XY Theta`` (``rows x rows``); not formed by ``solver='sparse'``.",
                 settable=True)
    Theta_ = _Fitted("Theta", "``(G + m beta I)^{-1}`` (``solver='dense'`` only).")
    GXY_ = _Fitted("GXY", "``G_XY[j, i] = kappa(x_j, y_i)`` (dense; sparse: built at the first lifted use).")
    A_ = _Fitted("A", "``(K_mC^T K_mC + m beta K_CC)^{-1}`` (``solver='nystrom'`` only).")
    nystrom_ = _Fitted("nystrom", "The :class:`~kncontrol.learning.nystrom.NystromFit` (``solver='nystrom'``).")
    center_indices_ = _Fitted("center_indices", "Rows of the data chosen as Nyström centres.")
    n_centers_ = _Fitted("n_centers", "Number ``M`` of Nyström centres.")
    sparse_ = _Fitted("sparse", "The :class:`~kncontrol.learning.sparse_gram.SparseFit` (``solver='sparse'``).")
    propagator_factors_ = _Fitted("propagator_factors", "``(U, V, None)`` with ``P ~= U V^T`` (``rank=r``), or None.")
    rank_residual_ = _Fitted("rank_residual", "Relative trace residual of the ``rank=r`` compression, or None.")
    reduced_rank_ = _Fitted("reduced_rank", "The :class:`~kncontrol.learning.reduced_rank.ReducedRankFit`, or None.")
    state_kernel_ = _Fitted("state_kernel", "The state kernel with its selected scale.")
    input_kernel_ = _Fitted("input_kernel", "The second kernel with its selected scale.")
    regularization_ = _Fitted("regularization", "The ridge factorised, ``beta + jitter / m``.")
    jitter_ = _Fitted("jitter", "Diagonal jitter the factorisation needed (0 if none).")
    solver_ = _Fitted("name", "The solver the model was fitted with: ``'dense'``, ``'nystrom'`` or ``'sparse'``.")
    _support = _Fitted("support", "The product kernel's support (``solver='sparse'``).")
    _sparse_system = _Fitted("system", "``G + m beta I`` with its solves (``solver='sparse'``).")

    # ------------------------------------------------------------ helpers
    @property
    def _second_kernel(self):
        """The constructor's policy or action kernel (``None``: the default)."""
        return getattr(self, self._input_kernel_param)

    def _default_input_kernel(self):
        return RadialKernel(k=2)

    def _inputs(self, snapshots) -> np.ndarray:  # pragma: no cover - overridden
        raise NotImplementedError

    def _check_fitted(self):
        check_is_fitted(self, "n_samples_")

    # ---------------------------------------------------------------- fit
    def _fit(self, snapshots, **kwargs):
        """Learn the operator from snapshots; returns ``self`` (``fit`` of the subclasses).

        The data are checked, the solver resolved, and the solver's fit function (selection, then the
        estimate) returns the fit object the model then holds whole.
        """
        t0 = time.perf_counter()
        self._validate_params()
        X, W, Y, skx, skw, n_drop = self._usable_data(snapshots)
        params = self.get_params(deep=False)
        solver = solvers.resolve(self.solver, X.shape[0])
        solvers.check_options(solver, params, type(self).__name__)
        family = self._extra_fit(snapshots, kwargs)
        batch = self._validation_orbits(kwargs.get("validation"), X.shape[1], W.shape[1])
        if self.selection == "multistep" and batch is None:
            raise ValueError("selection='multistep' needs validation orbits: pass "
                             "fit(snapshots, validation=sample_trajectories(...))")
        multistep = (None if batch is None or self.selection == "loo"
                     else functools.partial(self._multistep_score, batch=batch))
        problem = self._problem(snapshots, X, W, Y, skx, skw, params, family, multistep, kwargs.get("dask"))
        self._record(snapshots, solvers.fit(solver, problem), batch, n_drop, t0)
        return self

    def _usable_data(self, snapshots):
        """``(X, W, Y, state kernel, second kernel, origin rows dropped)`` from checked snapshots."""
        from kncontrol.data.snapshots import Snapshots

        if not isinstance(snapshots, Snapshots):
            raise TypeError(f"snapshots must be a kncontrol.Snapshots; got {type(snapshots).__name__}")
        X, W, Y = snapshots.x, self._inputs(snapshots), snapshots.y
        names = ("snapshots.x", f"snapshots.{self._input_name}", "snapshots.y")
        skx = self.state_kernel if self.state_kernel is not None else LinearRadialKernel(k=2)
        skw = self._second_kernel if self._second_kernel is not None else self._default_input_kernel()
        skx, skw = skx.with_dim(X.shape[1]), skw.with_dim(W.shape[1])
        n_drop = 0
        drop = self.drop_origin and isinstance(skx, LinearRadialKernel)
        if snapshots.lazy:
            # one scan over the chunks (finite, spread, origin rows); the rows stay on disk
            X, W, Y, n_drop = streaming.usable_rows(X, W, Y, names, drop)
            drop = False
        for arr, nm in zip((X, W, Y), names) if not snapshots.lazy else ():
            check_finite(arr, nm)
            _check_spread(arr, nm)
        if drop:
            # kappa(0, .) = 0: a datum at the origin is a zero row of G and carries no information.
            keep = np.linalg.norm(X, axis=1) > 1e-14
            n_drop = int((~keep).sum())
            X, W, Y = X[keep], W[keep], Y[keep]
        m = X.shape[0]
        if m < 2:
            raise ValueError(f"snapshots must hold at least 2 usable samples; got {m}")
        if m < 3 and self.scales != "fixed":
            # the (1 - target)-quantile of a single pairwise distance is that distance, where the
            # Wendland kernel is exactly 0: the Gram matrix is diagonal at every searched scale
            raise ValueError(f"snapshots must hold at least 3 usable samples to select the kernel scales "
                             f"(scales={self.scales!r}); got {m}. Give more data, or scales='fixed'")
        return X, W, Y, skx, skw, n_drop

    def _problem(self, snapshots, X, W, Y, skx, skw, params, family, multistep, executor=None) -> solvers.Problem:
        """The solver's problem: the sparsity rule's radii and the candidates ``scales`` asks for."""
        owner, m = type(self).__name__, X.shape[0]
        if self.scales == "fixed":
            return solvers.Problem(X, W, Y, skx, skw, None, [(skx, skw)], params, owner, self._input_name,
                                   family, multistep, executor)
        # The searched radius is one number per kernel; its per-coordinate shape comes from
        # a user's per-coordinate scale if given, else from the data's spread.
        box = _sampling_box(snapshots, X.shape[1], W.shape[1])
        shx = _scale_shape(skx, X, "state_kernel", owner, None if box is None else box[: X.shape[1]])
        shw = _scale_shape(skw, W, f"{self._input_name} kernel", owner, None if box is None else box[X.shape[1]:])
        quantile = streaming.distance_quantile if snapshots.lazy else pairwise_distance_quantile
        sx0 = quantile(X, 1 - self.sparsity_target, shx)
        sw0 = quantile(W, 1 - self.sparsity_target, shw)
        for s0, Z, nm in ((sx0, X, "snapshots.x"), (sw0, W, f"snapshots.{self._input_name}")):
            if not s0 > 0:
                n_distinct = np.unique(Z, axis=0).shape[0]
                raise ValueError(
                    f"{nm} is degenerate: {n_distinct} distinct row(s) among {m} samples, so the "
                    f"{1 - self.sparsity_target:g}-quantile of its pairwise distances (the sparsity rule's "
                    "kernel radius) is 0. Remove duplicate samples, lower sparsity_target, or give the "
                    "kernel scales (scales='fixed')")
        skx, skw = _ShapedScale(skx, shx), _ShapedScale(skw, shw)
        candidates = [(skx.with_scale(sx0), skw.with_scale(sw0))] if self.scales == "sparsity" else None
        return solvers.Problem(X, W, Y, skx, skw, (sx0, sw0), candidates, params, owner, self._input_name,
                               family, multistep, executor)

    def _record(self, snapshots, estimate, batch, n_drop: int, t0: float) -> None:
        """Hold the fit object, and what the fit chose and measured."""
        self.estimate_ = estimate
        X, W, _ = estimate.data
        self.n_states_, self.n_inputs_, self.n_samples_ = X.shape[1], W.shape[1], X.shape[0]
        sel = estimate.selection
        self.fit_info_ = FitInfo(
            state_scale=float(np.max(sel.state_kernel.scale)), input_scale=float(np.max(sel.input_kernel.scale)),
            regularization=sel.regularization, loo_rmse=sel.score if sel.criterion in ("loo", "none") else None,
            multistep_error=sel.score if sel.criterion == "multistep" else None,
            holdout_rmse=sel.score if sel.criterion == "holdout" else None, criterion=sel.criterion,
            condition_number=estimate.condition, jitter=estimate.jitter, n_dropped_origin=n_drop,
            gram_sparsity=estimate.sparsity, selection=sel.rows, grid_edges=list(sel.edges),
            seconds=time.perf_counter() - t0)
        # caches of this fit (formulation_for's measurements, return_std's ensembles): a refit starts them anew
        self.formulation_checks_, self.cost_ensembles_ = {}, {}
        self.validation_errors_ = None if batch is None else self._validation_errors(batch)
        self.validation_orbits_ = batch
        self.data_hash_ = snapshots.data_hash()
        box = _sampling_box(snapshots, X.shape[1], W.shape[1])
        # the boxes the data were sampled in (else the data's own ranges): where the model is supported
        self.state_box_ = box[: X.shape[1]] if box is not None else np.asarray(np.stack([X.min(0), X.max(0)], axis=1))
        self.input_box_ = box[X.shape[1]:] if box is not None else np.asarray(np.stack([W.min(0), W.max(0)], axis=1))

    def fit(self, snapshots):
        """Learn the operator from snapshots; returns ``self``.

        Parameters
        ----------
        snapshots : Snapshots
            The snapshots to learn from.
        """
        return self._fit(snapshots)

    def _extra_fit(self, snapshots, kwargs):
        """Hook for subclasses (e.g. to check and store the policy family); returns the family or None."""
        return None

    def _validation_orbits(self, validation, n_states, n_inputs):
        """Stacked validation orbits (``Snapshots.orbit_batch``) or ``None``; hook, see the KN operator."""
        if validation is not None:
            raise TypeError(f"{type(self).__name__}.fit takes no validation orbits")
        return None

    def _validation_errors(self, batch) -> dict:  # pragma: no cover - only with validation orbits
        raise NotImplementedError

    # -------------------------------------------------------- prediction
    def _state_batch(self, x, name="x"):
        X, single = as_batch(x, name, self.n_states_, allow_1d_as="point")
        return X, single

    def _input_batch(self, w, n, name):
        Wq, _ = as_batch(w, name, self.n_inputs_, allow_1d_as="point")
        if Wq.shape[0] == 1 and n > 1:
            Wq = np.repeat(Wq, n, axis=0)
        if Wq.shape[0] != n:
            raise ValueError(f"{name} must have 1 or {n} rows (one per state); got {Wq.shape[0]}")
        return Wq

    def _features(self, X, Wq) -> np.ndarray:
        """``k_X(x) ∘ k_W(w)`` for paired rows: shape ``(n, m)`` (``solver="sparse"``: a CSR matrix)."""
        return self.estimate_.features(X, Wq)

    def _predict_pairs(self, x, w, name):
        self._check_fitted()
        X, single = self._state_batch(x)
        Wq = self._input_batch(w, X.shape[0], name)
        Yhat = self._features(X, Wq) @ self.C_.T
        return Yhat[0] if single else Yhat

    def coefficients(self, x, w) -> np.ndarray:
        """One-step RKHS coefficients ``alpha = Theta (k_X(x) ∘ k_W(w))``; shape ``(n, m)``.

        With ``solver="nystrom"``: ``alpha = K_mC A k_C(x, w)``, still over all ``m`` data
        (``alpha @ g(y)`` for values on the data's successors).

        Parameters
        ----------
        x : array_like, shape (n, n_states)
            States, one per row.
        w : array_like, shape (n, n_w)
            The second variable (policy parameters or actions), one row per state, or one row for all.

        Examples
        --------
        Against a direct solve with ``(G + m beta I)``, and ``x_hat+ = Y^T alpha``:

        >>> from kncontrol import InputStateKoopman, sample_open_loop
        >>> from models import cstr
        >>> model = InputStateKoopman(scales="sparsity", regularization=1e-8).fit(
        ...     sample_open_loop(cstr.plant(), 200, method="sobol", seed=0))
        >>> x, a = np.array([[0.1, -0.2], [0.2, 0.1]]), np.array([[0.3], [-0.5]])
        >>> alpha = model.coefficients(x, a)
        >>> kx, ka, m = model.state_kernel_, model.action_kernel_, model.n_samples_
        >>> G = kx.gram(model.X_) * ka.gram(model.W_)
        >>> rhs = kx.gram(model.X_, x) * ka.gram(model.W_, a)
        >>> ref = np.linalg.solve(G + m * 1e-8 * np.eye(m), rhs).T
        >>> alpha.shape, bool(np.allclose(alpha, ref, atol=1e-12))
        ((2, 200), True)
        >>> bool(np.allclose(alpha @ model.Y_, model.predict(x, a)))
        True
        """
        self._check_fitted()
        X, _ = self._state_batch(x)
        Wq = self._input_batch(w, X.shape[0], self._input_name)
        return self.estimate_.coefficients(X, Wq)

    def predict_observable_values(self, g_values: np.ndarray, x, w) -> np.ndarray:
        """``sum_i alpha_i g(y_i)`` for given values ``g(y_i)`` (shape ``(m, p)``).

        Parameters
        ----------
        g_values : ndarray, shape (m, p)
            The observable's values ``g(y_i)`` on the data's successors.
        x : array_like, shape (n, n_states)
            States, one per row.
        w : array_like, shape (n, n_w)
            The second variable, one row per state, or one row for all.
        """
        return self.coefficients(x, w) @ g_values
