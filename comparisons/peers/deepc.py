"""DeePC (data-enabled predictive control, Coulson, Lygeros & Dörfler 2019) as a peer, built with ``deepctools``.

What a user with input–output data and no model would do: store open-loop
trajectories in Hankel matrices and, at every step, choose a combination
``g`` of the stored trajectories whose past matches the measured one and
whose future is the cheapest (Willems' fundamental lemma: for a linear plant
and persistently exciting data, the columns span every trajectory of the
plant). The pipeline:

1. **Data** (:func:`sample_trajectories_open_loop`): open-loop trajectories
   of the true plant from states drawn uniformly from its box, actions drawn
   i.i.d. uniformly from its action box (persistently exciting), each up to
   ``trajectory_length`` steps and cut where it leaves the state box, until
   they hold ``budget`` transitions in all: the same count as the ``m``
   snapshots KN learns from.
2. **Hankel matrices** (a mosaic: the depth-``L`` Hankel matrix of every
   trajectory side by side, so that no column straddles two trajectories; van
   Waarde et al., IEEE L-CSS 2020). With the full state measured, the output
   is ``y_j = x_j`` and the input is the action that led to it,
   ``u~_j = a_{j-1}``: a linear plant ``x+ = A x + B a`` is then the system
   ``s+ = A s + B u~``, ``y = A s + B u~`` with state ``s_j = x_{j-1}``, whose
   lag is 1 (``A`` invertible), so ``Tini = 1``: the past is the measured state
   ``x_t`` and the action applied before it, and the future is
   ``a_t..a_{t+N-1}`` with ``x_{t+1}..x_{t+N}``. ``L = 1 + N``.
3. **The problem** (``deepctools.deepctools``, CasADi + IPOPT)::

       min_g  sum_k ||x_k||^2_{d^k Q} (Qf at k = N) + sum_k ||a_k||^2_{d^k R}
              + lambda_y ||Yp g - x_t||^2 + lambda_g ||g||^2
       s.t.   Up g = a_{t-1},   lo <= Uf g <= hi,

   the regularised ("robust") DeePC of Coulson et al. (ECC 2019, §IV): the
   slack on the measured past (``lambda_y``) and the ridge on ``g``
   (``lambda_g``), needed on a nonlinear plant, whose data span no linear
   behaviour. ``regularized=False`` is the plain DeePC (``Yp g = x_t`` hard,
   no ridge), which on a linear plant with exact data is the MPC on the true
   model. deepctools' SVD reduction (``svd=True``) replaces the Hankel matrix
   ``H = U S V'`` by ``U S``; it changes nothing: the cost depends on ``g``
   through ``H g = U S (V'g)`` and the ridge's minimiser lies in the row space,
   where ``||g|| = ||V'g||``, so the reduced problem has the same plans, with
   ``rank H`` variables instead of the number of columns.
4. **Control** (:class:`DeePCController`): ``controller(x) -> a`` solves it
   at every step from ``x`` and the action it applied last (zero after
   ``reset()``), applies the first planned action, and records each solve in a
   :class:`kncontrol.ControllerStats`; a failed solve takes the next action of
   the last plan, then zero.

The row's regularisers are in its name, e.g. ``lambda_g=1, lambda_y=1e4``.
"""
from __future__ import annotations

import contextlib
import io
import time
import warnings

import numpy as np

from kncontrol.policies import SolveStats

from ._common import (PeerInputError, check_int, check_plant_cost, check_real, check_seed, import_peer)

__all__ = ["DeePCController", "sample_trajectories_open_loop", "build_deepc", "mosaic_hankel"]

_QUIET_IPOPT = {"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes"}


def sample_trajectories_open_loop(plant, budget: int, *, trajectory_length: int, seed: int = 0,
                                  x0_box=None, excitation: float = 1.0) -> list:
    """Open-loop trajectories of ``plant`` holding ``budget`` transitions in all.

    Each starts from a state drawn uniformly from ``x0_box`` (default
    ``plant.x_bounds``) and applies actions drawn i.i.d. uniformly from
    ``plant.a_bounds`` shrunk about its centre by ``excitation`` (in ``(0, 1]``) for
    ``trajectory_length`` steps, or until the state leaves the box (that last
    transition is kept; the state outside is not stepped from). The last
    trajectory is shortened so that the transitions add up to ``budget``.

    Returns
    -------
    list of (X, A)
        ``X`` of shape ``(l + 1, n_states)``, ``A`` of shape ``(l, n_actions)``.
    """
    where = "sample_trajectories_open_loop"
    budget = check_int(budget, "budget", where)
    trajectory_length = check_int(trajectory_length, "trajectory_length", where)
    rng = np.random.default_rng(check_seed(seed, where))
    excitation = check_real(excitation, "excitation", where)
    if excitation > 1:
        raise PeerInputError(f"{where}: excitation must be in (0, 1] (a fraction of the action box); got {excitation}")
    xlo, xhi = plant.x_bounds[:, 0], plant.x_bounds[:, 1]
    box = plant.x_bounds if x0_box is None else np.asarray(x0_box, float).reshape(plant.n_states, 2)
    if np.any(box[:, 0] < xlo) or np.any(box[:, 1] > xhi) or np.any(box[:, 0] > box[:, 1]):
        raise PeerInputError(f"{where}: x0_box must be a box inside the plant's state box {plant.x_bounds.tolist()}; "
                             f"got {box.tolist()}")
    mid, half = plant.a_bounds.mean(axis=1), excitation * np.diff(plant.a_bounds, axis=1)[:, 0] / 2
    alo, ahi = mid - half, mid + half
    out, used = [], 0
    while used < budget:
        steps = min(trajectory_length, budget - used)
        x = rng.uniform(box[:, 0], box[:, 1])
        A = rng.uniform(alo, ahi, (steps, plant.n_actions))
        X = [x]
        for k in range(steps):
            x = np.asarray(plant.step(x, A[k]), float).reshape(-1)
            X.append(x)
            if not np.all(np.isfinite(x)) or np.any((x < xlo) | (x > xhi)):
                break
        n = len(X) - 1
        if not np.all(np.isfinite(X[-1])):
            n -= 1                   # a non-finite successor is no data
        if n > 0:
            out.append((np.array(X[: n + 1]), A[:n].copy()))
        used += max(n, 1)            # a trajectory that gave nothing still spent a step of the budget
    return out


def _delayed_samples(X, A):
    """``(u~_j, y_j) = (a_{j-1}, x_j)``, ``j = 1..l``: the input–output samples of one trajectory."""
    return A, X[1:]


def mosaic_hankel(trajectories, depth: int) -> np.ndarray:
    """``[H_u; H_y]``: the depth-``L`` Hankel matrices of every trajectory side by side (no column straddles two).

    Rows: ``u~_0..u~_{L-1}`` then ``y_0..y_{L-1}`` (deepctools' order, ``u~_j = a_{j-1}``, ``y_j = x_j``);
    trajectories shorter than ``L`` samples give no column.
    """
    from deepctools import hankel

    Hu, Hy = [], []
    for X, A in trajectories:
        u, y = _delayed_samples(X, A)
        if u.shape[0] >= depth:
            Hu.append(hankel(u, depth))
            Hy.append(hankel(y, depth))
    if not Hu:
        raise PeerInputError(f"mosaic_hankel: no trajectory holds the {depth} samples a Hankel column needs; "
                             "raise trajectory_length or shorten the horizon")
    return np.vstack([np.hstack(Hu), np.hstack(Hy)])


def _mosaic_deepc_class():
    """deepctools' problem builder with a mosaic Hankel matrix (several trajectories) in its SVD hook."""
    deepctools = import_peer("deepctools")

    class MosaicDeePC(deepctools.deepctools):
        def __init__(self, trajectories, *args, **kwargs):
            self._trajectories = trajectories
            super().__init__(*args, **kwargs)

        def _svd_hankel(self, ud, yd):
            # deepctools' own reduction (U[:, :r] S_r) on the mosaic instead of one sequence's Hankel matrix
            Hd = mosaic_hankel(self._trajectories, self.Tini + self.Np)
            rank = int(np.linalg.matrix_rank(Hd))
            U, S, _ = np.linalg.svd(Hd, full_matrices=False)
            Hr = U[:, :rank] * S[:rank]
            nu = self.u_dim * (self.Tini + self.Np)
            return Hr[:nu], Hr[nu:], rank

    return MosaicDeePC


class DeePCController:
    """``controller(x) -> a``: receding-horizon DeePC on stored open-loop trajectories (see the module docstring).

    Parameters
    ----------
    trajectories : list of (X, A)
        Open-loop trajectories (:func:`sample_trajectories_open_loop`).
    cost : QuadraticCost
        ``Q``, ``R``, ``Qf``, discount.
    horizon : int
        ``N``, the prediction horizon.
    a_bounds : (n_actions, 2)
        The action box (constraints on the planned actions).
    regularized : bool, default True
        Regularised DeePC (slack ``lambda_y``, ridge ``lambda_g``); ``False``: plain DeePC.
    lambda_g, lambda_y : float
        The regularisers' weights (``regularized=True`` only).
    tol : float, default 1e-8
        IPOPT's tolerance.
    name : str

    Attributes
    ----------
    stats : ControllerStats
        One record per call (``success``, ``status``, ``iterations``, ``time_s``, ``fallback``).
    g_dim, n_columns : int
        Decision variables (the rank of the Hankel matrix) and Hankel columns.
    """

    supports_batch = False

    def __init__(self, trajectories, cost, horizon: int, a_bounds, *, regularized: bool = True,
                 lambda_g: float = 1.0, lambda_y: float = 1e4, tol: float = 1e-8, max_iter: int = 500,
                 name: str = "deepc"):
        where = "DeePCController"
        N = check_int(horizon, "horizon", where)
        self.n_states, self.n_actions = int(cost.n_states), int(cost.n_actions)
        nx, na = self.n_states, self.n_actions
        self.a_bounds = np.asarray(a_bounds, float).reshape(na, 2)
        self.horizon, self.regularized, self.name = N, bool(regularized), str(name)
        self.lambda_g = check_real(lambda_g, "lambda_g", where, strict=False)
        self.lambda_y = check_real(lambda_y, "lambda_y", where)
        tol = check_real(tol, "tol", where)
        L = 1 + N
        n_cols = sum(max(0, A.shape[0] - L + 1) for _, A in trajectories)
        n_rows = (nx + na) * L
        self.n_columns = n_cols
        w = cost.discount ** np.arange(N)
        Qb = np.zeros((nx * N, nx * N))
        for k in range(1, N):
            Qb[(k - 1) * nx:k * nx, (k - 1) * nx:k * nx] = w[k] * cost.Q
        Qb[(N - 1) * nx:, (N - 1) * nx:] = cost.Qf
        Rb = np.kron(np.diag(w), cost.R)
        # the ridge on the reduced variables, sliced to their number by deepctools (<= the rows)
        lam_g = self.lambda_g * np.eye(n_rows) if self.regularized else np.zeros((n_rows, n_rows))
        lam_y = self.lambda_y * np.eye(nx)
        ud = np.vstack([A for _, A in trajectories])
        yd = np.vstack([X[1:] for X, _ in trajectories])
        cls = _mosaic_deepc_class()
        opts = {**_QUIET_IPOPT, "ipopt.tol": tol, "ipopt.max_iter": int(max_iter)}
        with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            self.problem = cls(trajectories, na, nx, ud.shape[0], 1, N, ud, yd, Qb, Rb, lambda_g=lam_g,
                               lambda_y=lam_y, sp_change=False, us=np.zeros((1, na)), ys=np.zeros((1, nx)),
                               ineqconidx={"u": list(range(na))},
                               ineqconbd={"lbu": self.a_bounds[:, 0], "ubu": self.a_bounds[:, 1]}, svd=True)
            if self.regularized:
                self.problem.init_RDeePCsolver(uloss="u", opts=opts)
            else:
                self.problem.init_DeePCsolver(uloss="u", opts=opts)
        self.pe_warnings = [str(c.message) for c in caught if "Persistently" in str(c.message)]
        self.g_dim = int(self.problem.g_dim)
        self.stats = SolveStats()
        self._last_action = np.zeros(na)
        self._plan = None
        self._plan_age = 0

    def __call__(self, x) -> np.ndarray:
        x = np.asarray(x, float)
        if x.shape != (self.n_states,):
            raise PeerInputError(f"{self.name}: x must have shape ({self.n_states},) (one state per call); "
                                 f"got {x.shape}")
        t0 = time.perf_counter()
        na = self.n_actions
        success, status, iters, fallback = False, "", 0, None
        try:
            u, g, _ = self.problem.solver_step(self._last_action.reshape(-1, 1), x.reshape(-1, 1))
            st = self.problem.solver.stats()
            status, iters = str(st.get("return_status", "")), int(st.get("iter_count", 0))
            success = bool(st.get("success", False)) and np.all(np.isfinite(u))
        except Exception as exc:  # noqa: BLE001 - a failed solve is recorded, never raised
            status = f"exception: {type(exc).__name__}: {exc}"
        if success:
            self._plan, self._plan_age = np.asarray(u, float).reshape(-1, na), 0
            a = self._plan[0]
        elif self._plan is not None and self._plan_age + 1 < self._plan.shape[0]:
            self._plan_age += 1
            a, fallback = self._plan[self._plan_age], "shift"
        else:
            a, fallback = np.zeros(na), "zero"
        a = np.clip(a, self.a_bounds[:, 0], self.a_bounds[:, 1])
        self._last_action = a.copy()
        self.stats.record(time_s=time.perf_counter() - t0, iterations=iters, success=success,
                          fallback=fallback, status=status)
        return a

    def reset(self) -> None:
        """Forget the applied action (the next past is the zero action), the plan and the statistics."""
        self._last_action = np.zeros(self.n_actions)
        self._plan, self._plan_age = None, 0
        self.stats.clear()

    @property
    def failures(self) -> int:
        return self.stats.failures

    def __repr__(self) -> str:
        reg = f"lambda_g={self.lambda_g:g}, lambda_y={self.lambda_y:g}" if self.regularized else "plain"
        return (f"DeePCController({self.name!r}, horizon={self.horizon}, {reg}, g_dim={self.g_dim}, "
                f"columns={self.n_columns})")


def build_deepc(plant, cost, family=None, snapshots=None, *, seed: int = 0, budget: int = 1000,
                horizon: int | None = None, trajectory_length: int | None = None, x0_box=None,
                excitation: float = 1.0, regularized: bool = True,
                lambda_g: float = 1.0, lambda_y: float = 1e4, tol: float = 1e-8):
    """Regularised DeePC (deepctools) on ``budget`` transitions of open-loop trajectories of ``plant``.

    Parameters
    ----------
    plant : Plant
        The true plant: it produces the open-loop data (a user's experiment).
    cost : QuadraticCost
        ``Q``, ``R``, ``Qf``, discount and (unless ``horizon``) the horizon.
    family : ignored
        Checked by nothing: DeePC tunes no family.
    snapshots : None
        DeePC needs trajectories, not pairs; anything else is refused.
    seed : int
        Seed of the initial states and the random actions.
    budget : int, default 1000
        Transitions in all (the engine passes KN's snapshot count ``m``).
    horizon : int, optional
        ``N`` (default ``cost.horizon``).
    trajectory_length : int, optional
        Steps per trajectory (default ``4 (N + 1)``: each gives ``3 N + 4`` Hankel columns).
    x0_box, excitation
        Where the trajectories start and the share of the action box they excite
        (:func:`sample_trajectories_open_loop`).
    regularized, lambda_g, lambda_y, tol
        See :class:`DeePCController`.

    Returns
    -------
    controller : DeePCController
    info : dict
        ``data`` (``"<budget> open-loop transitions (<k> trajectories)"``), ``learn_s``, ``note``
        (the regularisers and the problem's size), ``trajectories``.
    """
    where = "build_deepc"
    t0 = time.perf_counter()
    check_plant_cost(plant, cost, where)
    if snapshots is not None:
        raise PeerInputError(f"{where}: DeePC stores open-loop trajectories, not snapshots; snapshots must be "
                             f"None, got {type(snapshots).__name__}")
    seed = check_seed(seed, where)
    budget = check_int(budget, "budget", where)
    N = cost.horizon if horizon is None else check_int(horizon, "horizon", where)
    length = 4 * (N + 1) if trajectory_length is None else check_int(trajectory_length, "trajectory_length",
                                                                     where, minimum=N + 1)
    trajs = sample_trajectories_open_loop(plant, budget, trajectory_length=length, seed=seed, x0_box=x0_box,
                                          excitation=excitation)
    L, n_rows = N + 1, (plant.n_states + plant.n_actions) * (N + 1)
    n_cols = sum(max(0, A.shape[0] - L + 1) for _, A in trajs)
    if n_cols < n_rows:
        longest = max(A.shape[0] for _, A in trajs)
        raise PeerInputError(f"{where}: the {budget} open-loop transitions give {n_cols} Hankel columns of depth "
                             f"{L}, fewer than its {n_rows} rows (the longest trajectory inside the state box has "
                             f"{longest} steps): the data cannot excite the plant's behaviours over the horizon")
    ctrl = DeePCController(trajs, cost, N, plant.a_bounds, regularized=regularized, lambda_g=lambda_g,
                           lambda_y=lambda_y, tol=tol, name="deepc")
    reg = f"lambda_g={ctrl.lambda_g:g}, lambda_y={ctrl.lambda_y:g}" if regularized else "unregularised"
    note = f"{reg}; Tini=1, N={N}, {ctrl.n_columns} Hankel columns, {ctrl.g_dim} variables"
    if ctrl.pe_warnings:
        note += "; deepctools: persistency of excitation not satisfied"
    n_trans = sum(A.shape[0] for _, A in trajs)
    info = {"data": f"{n_trans} open-loop transitions ({len(trajs)} trajectories)", "learn_s":
            time.perf_counter() - t0, "note": note, "trajectories": trajs}
    return ctrl, info
