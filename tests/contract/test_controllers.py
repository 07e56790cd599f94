"""Contract: every runtime controller implements :class:`kncontrol.protocols.Controller`.

Parametrised over the LQR law, an explicit law of a policy family, the
linear MPC, the nonlinear MPC (SQP and IPOPT on CasADi, do-mpc) and the
Koopman MPC (lifted and relift), all on the CSTR with a horizon of 5:

- ``isinstance(c, Controller)`` and the sizes, name, ``supports_batch`` and ``stats``;
- the action for one state (and a batch where ``supports_batch``) against an
  independent reference: the Riccati gains from scipy, the policy written out,
  or the condensed problem of the controller's own prediction model solved by
  L-BFGS-B;
- ``reset()`` twice, then one call, gives the action of a fresh controller, with
  empty statistics after the reset;
- one injected solver failure is counted (``failures == 1``, ``fallbacks == 1``)
  and answered by the documented fallback: the clipped discrete LQR action of the
  prediction model's linearisation when there is no plan, else the next action of
  the last plan.
"""
import casadi as ca
import numpy as np
import pytest
from scipy.linalg import solve_continuous_are, solve_discrete_are
from scipy.optimize import minimize

from kncontrol import InputStateKoopman, PolicyFamily, QuadraticCost, sample_open_loop
from kncontrol.control import KoopmanMPC, LinearMPC, NonlinearMPC, lqr
from kncontrol.kernels import RadialKernel
from kncontrol.protocols import Controller, ControllerStats
from models import cstr

PLANT = cstr.plant()
N = 5
COST = QuadraticCost.create(2, 1, Q=1, R=1, Qf=3, horizon=N)
X0 = np.array([0.2, -0.2])

# ExplicitController (what lqr() and PolicyFamily.fixed return) is being made to conform by
# another change; until it has stats and reset() its cases are expected failures.
_EXPLICIT_CONFORMS = isinstance(PolicyFamily.linear(1, [(-1.0, 1.0)]).fixed([0.0]), Controller)
_NOT_YET = pytest.mark.xfail(not _EXPLICIT_CONFORMS, strict=False,
                             reason="ExplicitController does not implement Controller (stats, reset) yet")
EXPLICIT = [pytest.param("lqr", marks=_NOT_YET), pytest.param("explicit", marks=_NOT_YET)]
MPCS = ["linear-mpc", "nmpc-casadi", "nmpc-casadi-ipopt", "nmpc-do-mpc", "koopman-lifted", "koopman-relift"]
ALL = EXPLICIT + MPCS


@pytest.fixture(scope="module")
def surrogate():
    """A radial input-state model (its LQR gain is not zero, unlike a linear-radial one's)."""
    data = sample_open_loop(PLANT, 200, method="sobol", seed=0)
    return InputStateKoopman(state_kernel=RadialKernel(k=2), scales="sparsity", regularization=1e-8).fit(data)


@pytest.fixture
def make(surrogate):
    """``make(name)`` builds a fresh controller. The Koopman MPCs iterate their cold start to
    convergence (``tol=1e-10``, lifted ``cold_max_iter=50``) so that one call is the optimum."""
    def build(name):
        if name == "lqr":
            return lqr(PLANT)
        if name == "explicit":
            return cstr.policy_family(3).fixed([-0.5, 0.2, 0.8])
        if name == "linear-mpc":
            return LinearMPC(PLANT, COST)
        if name == "nmpc-casadi":
            return NonlinearMPC(PLANT, COST)
        if name == "nmpc-casadi-ipopt":
            return NonlinearMPC(PLANT, COST, solver="ipopt")
        if name == "nmpc-do-mpc":
            return NonlinearMPC(PLANT, COST, backend="do-mpc")
        if name == "koopman-lifted":
            return KoopmanMPC(surrogate, COST, plant=PLANT, tol=1e-10, cold_max_iter=50)
        return KoopmanMPC(surrogate, COST, formulation="relift", plant=PLANT, tol=1e-10)
    return build


# ------------------------------------------------------------ references
def finite_horizon_gain(A, B, Q, R, Qf, horizon):
    """``K_0`` of the finite-horizon LQR by the Riccati recursion."""
    S = Qf
    for _ in range(horizon):
        K = np.linalg.solve(R + B.T @ S @ B, B.T @ S @ A)
        S = Q + A.T @ S @ (A - B @ K)
    return K


def condensed_optimum(rollout, x0):
    """First action minimising the horizon's cost over the action box, by L-BFGS-B (central differences)."""
    def J(u):
        U = u.reshape(N, 1)
        return float(COST.of_trajectory(rollout(x0, U), U))

    res = minimize(J, np.zeros(N), method="L-BFGS-B", jac="3-point", bounds=[tuple(PLANT.a_bounds[0])] * N,
                   options={"ftol": 1e-15, "gtol": 1e-11, "maxiter": 10000})
    assert res.success, res.message
    return res.x[:1]


def plant_rollout(x0, U):
    xs = [x0]
    for a in U:
        xs.append(PLANT.step(xs[-1], a))
    return np.array(xs)


def surrogate_jacobians(model):
    """``A``, ``B`` of the learned one-step map at the origin by CasADi's AD (not the kernel formulas)."""
    F = model.to_casadi()
    x, a = ca.MX.sym("x", 2), ca.MX.sym("a")
    jac = ca.Function("surrogate_jacobians", [x, a], [ca.jacobian(F(x, a), x), ca.jacobian(F(x, a), a)])
    return (np.asarray(M) for M in jac(np.zeros(2), 0.0))


def discrete_lqr_action(A, B, x):
    """``clip(-K x)`` with ``K`` the discrete LQR gain of ``(A, B)`` for the cost's ``Q = I``, ``R = 1``."""
    S = solve_discrete_are(A, B, COST.Q, COST.R)
    K = np.linalg.solve(COST.R + B.T @ S @ B, B.T @ S @ A)
    return np.clip(-K @ x, -1.0, 1.0)


def reference_action(name, model, x):
    """The action of controller ``name`` at ``x`` computed without it, and the tolerance of the comparison."""
    if name == "lqr":                    # continuous-time Riccati on (Ac, Bc): the paper's LQR
        lin = PLANT.linearize()
        S = solve_continuous_are(lin.Ac, lin.Bc, np.eye(2), np.eye(1))
        return -(lin.Bc.T @ S) @ x, 1e-12
    if name == "explicit":
        return np.array([-0.5 * x[0] + 0.2 * x[1] + 0.8 * 3 * x[0] / (3 + 2 * x[0])]), 1e-14
    if name == "linear-mpc":             # the action box is not active at X0: the Riccati recursion
        lin = PLANT.linearize()
        return -finite_horizon_gain(lin.A, lin.B, COST.Q, COST.R, COST.Qf, N) @ x, 1e-9
    if name.startswith("koopman"):
        rollout = model.rollout if name == "koopman-lifted" else model.rollout_relift
        return condensed_optimum(lambda x0, U: rollout(x0, U)[0], x), 1e-6
    # do-mpc collocates the continuous model (Radau IIA), not the RK4 map of the reference: its
    # action differs by at most 10x the per-step discretisation gap (< 1e-6 on this plant, see
    # tests/test_baselines.py::test_nmpc_backends_agree_on_cstr)
    return condensed_optimum(plant_rollout, x), 1e-5 if name == "nmpc-do-mpc" else 1e-6


def fail_once(monkeypatch, c):
    """Make the next solve of ``c`` raise (the solver object's ``solve``), then work again."""
    target = c.qp if isinstance(c, LinearMPC) else c.engine
    good = target.solve

    def boom(*args, **kwargs):
        monkeypatch.setattr(target, "solve", good)
        raise RuntimeError("injected solver failure")

    monkeypatch.setattr(target, "solve", boom)


# ----------------------------------------------------------------- tests
@pytest.mark.parametrize("name", ALL)
def test_is_a_controller(make, name):
    c = make(name)
    assert isinstance(c, Controller)
    assert (c.n_states, c.n_actions) == (2, 1)
    assert isinstance(c.name, str) and c.name
    assert isinstance(c.supports_batch, bool)
    assert isinstance(c.stats, ControllerStats) and len(c.stats) == 0


@pytest.mark.parametrize("name", ALL)
def test_one_state_and_batch_actions_match_the_reference(make, surrogate, name):
    c = make(name)
    a = c(X0)
    ref, tol = reference_action(name, surrogate, X0)
    assert a.shape == (1,)
    np.testing.assert_allclose(a, ref, rtol=0, atol=tol)
    X = np.array([X0, [-0.1, 0.15], [0.05, 0.0]])
    if c.supports_batch:
        A = c(X)
        assert A.shape == (3, 1)
        np.testing.assert_allclose(A, [reference_action(name, surrogate, x)[0] for x in X], rtol=0, atol=tol)
    else:
        with pytest.raises(ValueError, match="one state"):
            c(X)


@pytest.mark.parametrize("name", ALL)
def test_reset_twice_then_call_is_a_fresh_controller(make, name):
    c = make(name)
    PLANT.simulate(X0, c, 3)
    c.reset()
    c.reset()
    assert len(c.stats) == 0 and c.stats.steps == 0 and c.stats.failures == 0
    np.testing.assert_array_equal(c(X0), make(name)(X0))


@pytest.mark.parametrize("name", MPCS)
def test_failed_first_solve_falls_back_to_the_models_lqr_action(make, surrogate, monkeypatch, name):
    c = make(name)
    fail_once(monkeypatch, c)
    a = c(X0)
    assert (c.stats.steps, c.stats.failures, c.stats.fallbacks) == (1, 1, 1)
    rec = c.stats[-1]
    assert (rec["success"], rec["status"], rec["fallback"]) == (False, "exception", "lqr")
    assert "injected solver failure" in rec["message"]
    # no plan yet: the discrete LQR action of the prediction model's linearisation, clipped
    if name.startswith("koopman"):
        A, B = surrogate_jacobians(surrogate)
    else:
        lin = PLANT.linearize()
        A, B = lin.A, lin.B
    np.testing.assert_allclose(a, discrete_lqr_action(A, B, X0), rtol=1e-8, atol=1e-12)
    c(X0)                                          # the solver works again
    assert (c.stats.steps, c.stats.failures, c.stats.fallbacks) == (2, 1, 1)


@pytest.mark.parametrize("name", MPCS)
def test_failed_solve_with_a_plan_takes_its_next_action(make, monkeypatch, name):
    c = make(name)
    a0 = c(X0)
    plan = c.last_plan.actions.copy()
    fail_once(monkeypatch, c)
    a1 = c(PLANT.step(X0, a0))
    assert (c.stats.steps, c.stats.failures, c.stats.fallbacks) == (2, 1, 1)
    assert c.stats[-1]["fallback"] == "shift" and c.stats.fallback_counts() == {"shift": 1}
    np.testing.assert_array_equal(a1, plan[1])
