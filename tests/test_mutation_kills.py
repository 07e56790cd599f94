"""Tests that close the gaps a mutation run found (tools/mutation_run.py, docs/mutation.md).

Each test asserts a value against an independent reference (a closed form, a hand solve, a
documented constant) in a place where a mutant of the code computed a wrong answer that no
other test saw. The mutant each test kills is named in its docstring.
"""
from __future__ import annotations

import contextlib
import time
import warnings

import casadi as ca
import numpy as np
import pytest
import scipy.linalg as sla
import scipy.sparse as sp

from scipy.spatial import cKDTree

from kncontrol import KoopmanNemytskii, PolicyFamily, QuadraticCost, sample_snapshots, sample_trajectories
from kncontrol.kernels import LinearRadialKernel, RadialKernel, Wendland
from kncontrol.optimize import kernel_sos_minimize
from kncontrol._linalg import NotPositiveDefiniteError
from kncontrol.optimize.checks import nu_check
from kncontrol.optimize.dual import factor_hessian
from kncontrol.synthesis.synthesizer import _box_cost, _check_model, _polish, _search_box, synthesize
from kncontrol.synthesis.trust import _holdout_cost_error
from kncontrol.synthesis.trust import trust_diagnostics as _trust_diagnostics
from models import cstr, tank
from tolerances import dot_condition, reassociation_rtol

EPS = np.finfo(float).eps


@contextlib.contextmanager
def _quiet():
    """Silence the trust and conditioning warnings of the calls inside (not what these tests check)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


def phi_12(r):
    """Wendland ``phi_{1,2}(r) = (1 - r)_+^5 (8 r^2 + 5 r + 1)`` (algorithms.md §1)."""
    r = np.asarray(r, float)
    return np.where(r < 1, np.clip(1 - r, 0, None) ** 5 * (8 * r ** 2 + 5 * r + 1), 0.0)


def phi_22(r):
    """Wendland ``phi_{2,2}(r) = (1 - r)_+^6 (35 r^2 + 18 r + 3) / 3``."""
    r = np.asarray(r, float)
    return np.where(r < 1, np.clip(1 - r, 0, None) ** 6 * (35 * r ** 2 + 18 * r + 3) / 3, 0.0)


# ------------------------------------------------------------------------------ kernels
def test_numeric_squared_radii_in_the_casadi_profile():
    """``Wendland.casadi`` on numbers (not symbols) against the closed form ``(1-r)^3 (3r+1)``.

    Kills ``arr < 0`` -> ``arr < 1`` and ``arr == 0`` in its check of the squared radii: valid
    radii in ``[0, 1)`` must evaluate, and a negative one must be refused. The profile is a
    degree-4 polynomial with coefficients of at most 8 in magnitude evaluated in double
    precision: rounding stays below ``64 eps``.
    """
    r = np.array([0.0, 0.3, 0.5, 0.9, 1.2])
    got = Wendland(1, 1).casadi(r ** 2).full().ravel()
    np.testing.assert_allclose(got, np.where(r < 1, (1 - r) ** 3 * (3 * r + 1), 0.0), rtol=0, atol=64 * EPS)
    assert float(Wendland(3, 2).casadi(0.0)) == 1.0
    with pytest.raises(ValueError, match=r"r2 \(a squared radius\) must be >= 0; got minimum -0.01"):
        Wendland(1, 1).casadi([0.25, -0.01])


def test_casadi_accepts_a_row_point():
    """A ``(1, dim)`` CasADi row is read as the point (kernels docstring), against the closed form.

    Kills ``shape[0] == 1`` -> ``shape[0] == 0`` in ``_casadi_point`` (the row is then refused).
    """
    kern = RadialKernel(dim=2, k=2, scale=1.5)
    C = np.array([[0.0, 0.0], [1.0, 0.5], [0.4, -0.9]])
    x = ca.SX.sym("x", 1, 2)
    f = ca.Function("k", [x], [kern.casadi(x, C)])
    p = np.array([0.2, 0.1])
    ref = phi_22(np.linalg.norm(C - p, axis=1) / 1.5)
    np.testing.assert_allclose(f(ca.DM(p[None, :])).full().ravel(), ref, rtol=0, atol=64 * EPS)


def test_scale_that_float_refuses_gets_the_named_type_error():
    """A 0-d scale that ``float()`` refuses with TypeError is reported as ``scale``'s error.

    Kills the replacement of ``TypeError`` in ``except (TypeError, ValueError)`` of
    ``_check_scale`` (the raw ``float()`` message, which does not name the argument, escapes).
    """
    with pytest.raises(TypeError, match=r"scale must be a positive number or array; got <object"):
        RadialKernel(dim=1, scale=object())


# ------------------------------------------------------------------------------- EDMD core
@pytest.fixture(scope="module")
def tank_data():
    return sample_snapshots(tank.plant(), tank.policy_family(), 120, method="sobol", seed=0,
                            x_bounds=[(-1.5, 1.8)], v_bounds=[(-0.5, 0.7)])


def _ridge_prediction(X, V, Y, kx, kv, beta, Xq, Vq):
    """``Y^T (G + m beta I)^{-1} (k_X(x) ∘ k_V(v))`` with Gram matrices from closed forms."""
    m = X.shape[0]
    G = kx(X, X) * kv(V, V)
    rhs = kx(X, Xq) * kv(V, Vq)
    return (Y.T @ np.linalg.solve(G + m * beta * np.eye(m), rhs)).T


def test_default_kernels_and_broadcast_policy_against_a_hand_ridge_solve(tank_data):
    """The defaults are the linear–radial and radial Wendland kernels with ``k = 2`` (1-D: ``phi_{1,2}``).

    Against kernel ridge written out with the closed forms, at the scales the fit chose, for two
    states and one broadcast policy. Kills ``LinearRadialKernel(k=2)`` -> ``k=3`` as the default
    state kernel and ``n > 1`` -> ``n > 2`` in ``_input_batch`` (one ``v`` for two states).
    The comparison is of two solves of the same system: ``cond * eps`` relative, times a small
    factor (the condition number is the fit's own pocon estimate).
    """
    d = tank_data
    beta = 1e-6
    m = KoopmanNemytskii(scales="sparsity", regularization=beta).fit(d)
    sx, sv = m.fit_info_.state_scale, m.fit_info_.input_scale
    kx = lambda A, B: (A @ B.T) * phi_12(np.abs(A - B.T) / sx)       # noqa: E731
    kv = lambda A, B: phi_12(np.abs(A - B.T) / sv)                   # noqa: E731
    Xq, vq = np.array([[0.7], [-1.1]]), np.array([[0.2]])
    ref = _ridge_prediction(d.x, d.v, d.y, kx, kv, beta, Xq, np.repeat(vq, 2, axis=0))
    got = m.predict(Xq, vq)
    tol = 100 * m.fit_info_.condition_number * EPS
    np.testing.assert_allclose(got, ref, rtol=tol, atol=tol * np.abs(ref).max())


def test_two_samples_are_enough(tank_data):
    """``fit`` takes exactly 2 usable samples (its documented minimum), against the hand solve.

    Kills ``m < 2`` -> ``m <= 2``.
    """
    d = tank_data
    two = type(d)(d.x[[3, 7]], d.v[[3, 7]], d.a[[3, 7]], d.y[[3, 7]], "closed-loop", dict(d.meta))
    beta = 1e-3
    m = KoopmanNemytskii(state_kernel=LinearRadialKernel(k=2, scale=4.0), policy_kernel=RadialKernel(k=2, scale=3.0),
                         scales="fixed", regularization=beta).fit(two)
    kx = lambda A, B: (A @ B.T) * phi_12(np.abs(A - B.T) / 4.0)      # noqa: E731
    kv = lambda A, B: phi_12(np.abs(A - B.T) / 3.0)                  # noqa: E731
    Xq, Vq = np.array([[0.5]]), np.array([[0.1]])
    ref = _ridge_prediction(two.x, two.v, two.y, kx, kv, beta, Xq, Vq)
    assert m.n_samples_ == 2
    np.testing.assert_allclose(m.predict(Xq, Vq), ref, rtol=1e-12)


def test_sampling_box_is_the_models_support_box(tank_data):
    """``state_box_``/``input_box_`` are the boxes the snapshots were sampled in (``meta['box']``).

    Kills ``X.shape[1] + W.shape[1]`` -> ``X.shape[1] ** W.shape[1]`` in the box-shape check
    (with one state and one parameter the box is then dropped for the data's own ranges).
    """
    m = KoopmanNemytskii(state_kernel=LinearRadialKernel(k=2, scale=1.0), policy_kernel=RadialKernel(k=2, scale=1.0),
                         scales="fixed", regularization=1e-6).fit(tank_data)
    np.testing.assert_array_equal(m.state_box_, [[-1.5, 1.8]])
    np.testing.assert_array_equal(m.input_box_, [[-0.5, 0.7]])


@pytest.mark.filterwarnings("ignore:KoopmanNemytskii. the regularised Gram matrix is ill-conditioned")
def test_jitter_is_the_first_sufficient_value_of_its_schedule_and_theta_inverts_it(tank_data):
    """Duplicated samples make ``G`` exactly singular; the jitter fallback must factorise ``G + j I``.

    ``j = s 10^(-12 + 2 a)`` (``s`` the mean Gram diagonal) for the first attempt ``a`` at
    which the factorisation succeeds, so ``j / 100`` must fail (unless ``a = 0``). The
    difference ``u = e_0 - e_10`` of a duplicated pair is in the null space of ``G``, so
    ``(G + j I) u = j u`` and ``Theta u = u / j`` exactly; a backward-stable solve gives it to
    ``n eps cond(G + j I)`` relative, which is below 0.1 for these ``n = 20`` samples (``cond <=
    n s / j = 2e13`` at ``a = 0``). Kills ``scale * 10 ** (...)`` -> ``scale - 10 ** (...)`` and
    ``H + jitter * I`` -> ``H // jitter * I`` in ``_factor``.
    """
    d = tank_data
    x, v, a_, y = d.x[:10], d.v[:10], d.a[:10], d.y[:10]
    dup = type(d)(np.vstack([x, x]), np.vstack([v, v]), np.vstack([a_, a_]), np.vstack([y, y]),
                  "closed-loop", dict(d.meta))
    with pytest.warns(RuntimeWarning, match="jitter"):
        m = KoopmanNemytskii(state_kernel=LinearRadialKernel(k=2, scale=1.0), policy_kernel=RadialKernel(k=2, scale=1.0),
                             scales="fixed", regularization=0.0).fit(dup)
    n = m.n_samples_
    assert n == 20
    G = m.state_kernel_.gram(m.X_) * m.policy_kernel_.gram(m.W_)
    s = float(np.mean(np.diag(G)))
    ratio = m.jitter_ / s
    a = (round(np.log10(ratio)) + 12) // 2
    assert 0 <= a < 8 and ratio == pytest.approx(10.0 ** (-12 + 2 * a), rel=1e-13)
    if a > 0:
        with pytest.raises(np.linalg.LinAlgError):
            sla.cho_factor(G + 10.0 ** (-14 + 2 * a) * s * np.eye(n), lower=True, check_finite=False)
    u = np.zeros(n)
    u[0], u[10] = 1.0, -1.0
    assert np.array_equal(G @ u, np.zeros(n))            # the duplicated pair: an exact null vector
    H = G + m.jitter_ * np.eye(n)
    tol = n * EPS * np.linalg.cond(H)
    assert tol < 0.1                                      # else the check below would say nothing
    np.testing.assert_allclose(m.jitter_ * (m.Theta_ @ u), u, rtol=0, atol=tol)


# ------------------------------------------------------------------------------ KN operator
def _fixed_model(data, sx=1.0, sv=1.0, beta=1e-6, **kw):
    return KoopmanNemytskii(state_kernel=LinearRadialKernel(k=2, scale=sx), policy_kernel=RadialKernel(k=2, scale=sv),
                            scales="fixed", regularization=beta, **kw)


def test_validation_with_another_number_of_states_is_refused():
    """Validation orbits of a 1-state system for a 2-state model: the named ValueError.

    Kills ``!=`` -> ``>`` and ``or`` -> ``and`` in the dimension check of ``_validation_orbits``.
    """
    p, f = cstr.plant(), cstr.policy_family(2)
    data = sample_snapshots(p, f, 60, seed=0)
    val = sample_trajectories(p, f, 3, 4, seed=1)
    bad = type(val)(val.x[:, :1], val.v, val.a, val.y[:, :1], "closed-loop", dict(val.meta), val.orbit)
    with pytest.raises(ValueError, match=r"validation has 1 states and 2 policy parameters; the snapshots have 2 and 2"):
        _fixed_model(data, sx=0.6, sv=2.0).fit(data, family=f, validation=bad)


def test_validation_falls_back_to_the_longest_orbits_when_none_has_the_nominal_length():
    """Every orbit cut short of ``meta['steps'] = 10``: the longest ones (6 steps) are used.

    Against the relative multi-step error recomputed with ``rollout`` on ``orbit_batch(6)``.
    Kills ``lengths > 0`` -> ``lengths <= 0`` and ``batch.x0.shape[0]`` -> ``shape[1]`` in the
    fallback of ``_validation_orbits`` (with two states the fallback is then skipped).
    """
    p, f = cstr.plant(), cstr.policy_family(2)
    data = sample_snapshots(p, f, 150, seed=0)
    full = sample_trajectories(p, f, 4, 10, seed=1)
    assert np.bincount(full.orbit).tolist() == [10, 10, 10, 10]
    keep = np.concatenate([np.flatnonzero(full.orbit == o)[:n] for o, n in enumerate([6, 4, 6, 3])])
    cut = type(full)(full.x[keep], full.v[keep], full.a[keep], full.y[keep], "closed-loop", dict(full.meta),
                     full.orbit[keep])
    m = _fixed_model(data, sx=0.6, sv=2.0).fit(data, family=f, validation=cut)
    assert m.validation_errors_["steps"] == 6 and m.validation_errors_["n_orbits"] == 2
    b = cut.orbit_batch(6)
    lifted = np.stack([m.rollout(x0[None], v, 6)[0, 1:] for x0, v in zip(b.x0, b.v)])
    truth = b.states[:, 1:]
    ref = np.sqrt(np.sum((lifted - truth) ** 2) / np.sum(truth ** 2))
    np.testing.assert_allclose(m.validation_errors_["lifted"], ref, rtol=1e-9)


def test_rank_evaluation_at_horizon_one_is_the_exact_first_step(tank_data):
    """With ``rank`` set and ``horizon = 1`` the cost is ``x0'Q x0 + a0'R a0 + x1'Qf x1``, ``x1 = predict``.

    Kills ``T > 1`` -> ``T > 0`` in ``_evaluate_rank`` (it then writes a zero-length action
    array). The two paths sum the same ``m`` products in another order: the reassociation
    tolerance of tests/tolerances.py, for the quadratic terminal cost.
    """
    f = tank.policy_family()
    m = _fixed_model(tank_data, rank=15).fit(tank_data, family=f)
    cost = QuadraticCost.create(1, 1, Q=1.0, R=0.5, Qf=2.0, horizon=1)
    V, X0 = np.array([[0.2], [-0.3]]), np.array([[1.0], [-0.8], [0.4]])
    J = m.evaluate(cost, V, X0, action_cost="observable", formulation="lifted")
    for i, v in enumerate(V):
        F = m.state_kernel_.gram(X0, m.X_) * m.policy_kernel_.gram(v[None], m.W_)
        x1 = m.predict(X0, v)[:, 0]
        a0 = f(X0, v)[:, 0]
        hand = X0[:, 0] ** 2 + 0.5 * a0 ** 2 + 2.0 * x1 ** 2
        rtol = reassociation_rtol(m.n_samples_, condition=dot_condition(F, m.C_.T))
        np.testing.assert_allclose(J[i], hand, rtol=max(rtol, 4 * EPS))


def test_multistep_selection_scores_are_those_of_a_fixed_refit():
    """Each multi-step selection row at the largest ridge equals the validation error of a model refit
    with that row's scales and regularisation (``scales='fixed'``).

    Kills ``G + ridge I`` -> ``G - ridge I`` in ``_multistep_score``. Both paths solve the same
    system (one symmetrises ``Theta``): ``T cond eps`` relative over ``T`` steps, times 10.
    """
    p, f = tank.plant(), tank.policy_family()
    data = sample_snapshots(p, f, 120, method="sobol", seed=0)
    val = sample_trajectories(p, f, 4, 8, seed=1)
    m = KoopmanNemytskii(scale_factors=(1.0, 2.0), regularization_grid=(1e-10, 1e-4)).fit(data, family=f,
                                                                                            validation=val)
    # the grid's own rows (an extension past the grid, fit_info_.grid_edges, tags the rows it adds)
    groups = {}
    for q in m.fit_info_.selection:
        if not q.get("extension"):
            groups.setdefault((q["state_scale"], q["input_scale"]), []).append(q)
    rows = [max(g[:2], key=lambda q: q["regularization"]) for g in groups.values() if len(g) >= 2]
    assert len(rows) >= 2
    for r in rows:
        ref = _fixed_model(data, sx=r["state_scale"], sv=r["input_scale"], beta=r["regularization"]).fit(
            data, family=f, validation=val)
        rtol = 10 * 8 * ref.fit_info_.condition_number * EPS
        assert rtol < 1e-3
        np.testing.assert_allclose(r["lifted_error"], ref.validation_errors_["lifted"], rtol=rtol)
        np.testing.assert_allclose(r["relift_error"], ref.validation_errors_["relift"], rtol=rtol)


# ------------------------------------------------------------------------------- kernel SoS
def test_low_rank_kernel_with_enough_features_is_accepted():
    """``(1 + u u')^2`` has rank 3 (the span of 1, u, u^2): with ``n = 6`` points an ``r x r = 3 x 3``
    matrix ``B`` has ``r (r + 1) / 2 + 1 = 7 >= n`` unknowns, so the feature form is used with 3
    features; with ``n = 8`` it must be refused. Kills ``r (r + 1)`` -> ``r (r - 1)`` in the
    rank-feasibility check of ``_prepare_form`` (which then refuses ``n = 6`` too).
    """
    kern = lambda A, B: (1.0 + A @ B.T) ** 2                          # noqa: E731
    u = np.linspace(-1.0, 1.0, 6)
    with _quiet():                  # the Newton solve on an exactly low-rank kernel need not converge
        res = kernel_sos_minimize(u, (u - 0.3) ** 2 + 0.1, kernel=kern, nu=0, polish=False, linalg="features")
    assert res.rank == 3 and res.linalg == "features"
    u8 = np.linspace(-1.0, 1.0, 8)
    with pytest.raises(ValueError, match=r"numerical rank 3 .*needs r \(r \+ 1\) / 2 \+ 1 >= n"):
        kernel_sos_minimize(u8, (u8 - 0.3) ** 2, kernel=kern, nu=0, polish=False, linalg="features")


def test_basin_check_descends_on_the_eight_nearest_neighbours_in_one_dimension():
    """The basin check's graph links each sample to its ``max(2 d + 2, 8)`` nearest ones (8 in 1-D).

    Samples ``x_i = i + 0.01 i^2`` (no distance ties); ``z = x_5`` is a local minimum of the values
    among its 8 nearest samples (indices 1-4, 6-9), and the best sample, index 0, is its 9th
    nearest. Descent must stop at 5 and the check fail. Kills ``8`` -> ``9``.
    """
    i = np.arange(21.0)
    X = (i + 0.01 * i ** 2)[:, None]
    f = 1.0 + 0.1 * np.abs(i - 5)
    f[0] = 0.0
    order = np.argsort(np.abs(X[:, 0] - X[5, 0]))
    assert order[1:9].tolist() == [4, 6, 3, 7, 2, 8, 1, 9] and order[9] == 0
    box = np.array([[X.min(), X.max()]])
    ok, reason = nu_check(X, f, X[5], 0.0, 0.0, box, cKDTree(X))
    assert not ok and "local minimum at sample 5" in reason


# ------------------------------------------------------------------------------- synthesis
def _quadratic(v_star, A):
    return lambda V: 1.0 + np.einsum("ni,ij,nj->n", V - v_star, A, V - v_star)


def test_polish_reaches_the_minimiser_of_a_quadratic_cost():
    """On an exactly quadratic predicted cost the polish's least-squares model is exact: from a start
    0.3 away (reach of 8 halving radii from ``0.05 x width = 0.1``: steps of up to ``2 w``) it ends at
    the closed-form minimiser. The fit is exact, so only rounding (``1e-15`` times the design's
    condition, below 1e2) separates the answer from ``v*``: 1e-9 leaves six orders to spare.
    Kills ``0.05 * width`` -> ``0.05 / width`` and ``(S - c) / w`` -> ``(S - c) % w`` in ``_polish``.
    """
    v_star = np.array([0.1, -0.2])
    A = np.array([[2.0, 0.3], [0.3, 1.0]])
    J = _quadratic(v_star, A)
    z = v_star + np.array([0.3, -0.25])
    bounds = np.array([[-1.0, 1.0], [-1.0, 1.0]])
    v, Jv = _polish(J, z, float(J(z[None])[0]), bounds, z[None], J(z[None]))
    np.testing.assert_allclose(v, v_star, rtol=0, atol=1e-9)
    assert Jv == pytest.approx(1.0, abs=1e-15)


@pytest.mark.parametrize("d, budget, iterations, batch", [(1, 512, 8, 32), (2, 512, 8, 32), (1, 8, 8, 8)])
def test_polish_batches(d, budget, iterations, batch):
    """Points per polish iteration: ``n_terms = (d + 1)(d + 2) / 2`` quadratic terms, batch the power
    of two at or above ``min(4 n_terms + 8, max(n_terms + 2, budget // iterations))``; by hand
    ``d = 1``: 3 terms, ``min(20, 64)`` -> 32; ``d = 2``: 6 terms, ``min(32, 64)`` -> 32; ``d = 1``
    with a budget of 8 over 8 iterations: ``max(5, 1)`` -> 8. Kills ``(d + 1)(d + 2) // 2`` ->
    ``... - 2`` and ``(d / 1)(d + 2) // 2``, and ``n_terms + 2`` -> ``n_terms // 2``.
    """
    sizes = []
    base = _quadratic(np.zeros(d), np.eye(d))

    def J(V):
        sizes.append(len(V))
        return base(V)

    z = np.full(d, 0.5)
    _polish(J, z, float(base(z[None])[0]), np.tile([-1.0, 1.0], (d, 1)), z[None], base(z[None]),
            iterations=iterations, budget=budget)
    assert [s for s in sizes if s > 1] == [batch] * iterations


@pytest.fixture(scope="module")
def tank_model(tank_data):
    return _fixed_model(tank_data, sv=0.01).fit(tank_data, family=tank.policy_family())


def test_in_support_needs_n_params_plus_one_samples(tank_model):
    """``in_support`` needs the policy kernel at ``v*`` to see ``n_params + 1 = 2`` samples.

    The policy kernel's support radius is ``s = 0.01``; ``v*`` is put ``0.9 s`` to the right of the
    left end of the widest gap between the samples' parameters (wider than ``1.9 s``), where it sees
    exactly one sample (counted by hand: ``|w - v*| < s``); at the sample of the closest pair it sees
    two or more. Kills ``n_params + 1`` -> ``n_params / 1``.
    """
    m, f = tank_model, tank.policy_family()
    s = 0.01
    W = np.sort(m.W_[:, 0])
    j = int(np.argmax(np.diff(W)))
    assert W[j + 1] - W[j] > 1.9 * s and W[j] - W[j - 1] > 0.1 * s
    cost = QuadraticCost.create(1, 1, horizon=5)
    X0 = np.array([[1.0], [-0.5]])
    isolated, paired = np.array([W[j] + 0.9 * s]), np.array([W[int(np.argmin(np.diff(W)))]])
    seen = []
    for v_star in (isolated, paired):
        J = float(m.evaluate(cost, v_star[None], X0, formulation="lifted").mean())
        with _quiet():
            diag = _trust_diagnostics(m, f, cost, X0, v_star, J, "lifted", {"formulation": "lifted"}, 0, 10,
                                      m.input_box_, False, None)
        seen.append((int(np.count_nonzero(np.abs(W - v_star[0]) < s)), diag.in_support))
    assert seen[0] == (1, False)
    assert seen[1][0] >= 2 and seen[1][1] is True


def test_relift_gap_of_a_relift_synthesis_uses_the_lifted_default_reading(tank_model):
    """For a relift answer the gap is ``|J_relift - J_lifted| / J_relift``, ``J_lifted`` with the lifted
    default (observable) action reading, recomputed with ``evaluate``; the tanh law is nonlinear in
    ``x``, so the plugin reading differs. Kills ``!= "v"`` -> ``== "v"`` in ``_trust_diagnostics``.
    """
    m, f = tank_model, tank.policy_family()
    cost = QuadraticCost.create(1, 1, horizon=6)
    X0 = np.array([[1.0], [-0.5], [1.5]])
    v_star = np.array([0.2])
    J_relift = float(m.evaluate(cost, v_star[None], X0, formulation="relift").mean())
    J_lifted = float(m.evaluate(cost, v_star[None], X0, formulation="lifted").mean())
    J_plugin = float(m.evaluate(cost, v_star[None], X0, formulation="lifted", action_cost="plugin").mean())
    assert abs(J_lifted - J_plugin) > 1e-6 * J_relift
    with _quiet():
        diag = _trust_diagnostics(m, f, cost, X0, v_star, J_relift, "relift", {"formulation": "relift"}, 0, 10,
                                  m.input_box_, False, None)
    assert diag.relift_gap == pytest.approx(abs(J_relift - J_lifted) / J_relift, rel=1e-12)


def test_holdout_cost_error_against_hand_sums(tank_model):
    """Median ``|J_hat - J| / J`` over held-out orbits of exactly ``horizon`` steps, by hand: ``J`` the
    stage sums along the orbits, ``J_hat`` the sums along ``rollout_relift`` with plugin actions
    (what ``formulation='relift'`` evaluates, to 1e-12 as in its docstring). Orbits shorter than
    the horizon are refused; a model's own validation orbits shorter than the horizon give ``None``.
    Kills ``[0, 0]`` -> ``[1, 0]``, ``<`` -> ``==`` and ``shape[1] - 1`` -> ``shape[1] / 1``.
    """
    m, f, p = tank_model, tank.policy_family(), tank.plant()
    T = 5
    cost = QuadraticCost.create(1, 1, Q=1.0, R=0.5, Qf=2.0, horizon=T)
    val = sample_trajectories(p, f, 5, T, seed=4, x_bounds=[(-1.2, 1.2)], v_bounds=[(-0.4, 0.6)])
    b = val.orbit_batch(T)
    assert b.x0.shape[0] == 5
    true = (b.states[:, :T, 0] ** 2).sum(1) + 0.5 * (b.actions[:, :, 0] ** 2).sum(1) + 2.0 * b.states[:, T, 0] ** 2
    pred = []
    for x0, v in zip(b.x0, b.v):
        xs = m.rollout_relift(x0[None], v, T)[0, :, 0]
        us = f(xs[:T, None], v)[:, 0]
        pred.append((xs[:T] ** 2).sum() + 0.5 * (us ** 2).sum() + 2.0 * xs[T] ** 2)
    ref = float(np.median(np.abs(np.array(pred) - true) / true))
    got = _holdout_cost_error(m, f, cost, val, {"formulation": "relift"})
    assert got == pytest.approx(ref, rel=1e-10)
    short = sample_trajectories(p, f, 3, T - 1, seed=4, x_bounds=[(-1.2, 1.2)], v_bounds=[(-0.4, 0.6)])
    with pytest.raises(ValueError, match=f"validation orbits have at most {T - 1} steps; the cost's horizon is {T}"):
        _holdout_cost_error(m, f, cost, short, {"formulation": "relift"})


def test_own_validation_orbits_shorter_than_the_horizon_score_their_length(tank_data):
    """``validation_orbits_`` from ``fit`` with ``horizon - 1`` steps: the held-out error of the cost
    over those ``horizon - 1`` steps (no terminal weight), against hand sums along ``rollout_relift``.

    Kills ``states.shape[1] - 1`` -> ``states.shape[1] / 1`` and a dropped length (``None`` as before).
    """
    from kncontrol.synthesis.trust import holdout_steps

    p, f = tank.plant(), tank.policy_family()
    T = 5
    val = sample_trajectories(p, f, 4, T - 1, seed=4, x_bounds=[(-1.2, 1.2)], v_bounds=[(-0.4, 0.6)])
    m = _fixed_model(tank_data).fit(tank_data, family=f, validation=val)
    assert m.validation_orbits_.states.shape[1] == T
    cost = QuadraticCost.create(1, 1, Q=1.0, R=0.5, Qf=2.0, horizon=T)
    b, L = m.validation_orbits_, T - 1
    true = (b.states[:, :L, 0] ** 2).sum(1) + 0.5 * (b.actions[:, :L, 0] ** 2).sum(1)
    pred = []
    for x0, v in zip(b.x0, b.v):
        xs = m.rollout_relift(x0[None], v, L)[0, :, 0]
        us = f(xs[:L, None], v)[:, 0]
        pred.append((xs[:L] ** 2).sum() + 0.5 * (us ** 2).sum())
    ref = float(np.median(np.abs(np.array(pred) - true) / true))
    assert holdout_steps(m, cost, None) == L
    assert _holdout_cost_error(m, f, cost, None, {"formulation": "relift"}) == pytest.approx(ref, rel=1e-10)


class _Boxed:
    """The one attribute ``_box_cost`` reads from a model."""

    def __init__(self, box):
        self.state_box_ = np.asarray(box, float)


def test_box_cost_against_vertex_sums():
    """Worst-orbit cost ``sum(w) (q + r) + qf`` with the quadratic forms' maxima at the box vertices.

    Tank: ``q = 4`` at ``x = +-2``; with ``R = 0``, ``r = 0``: ``5 * 4 + 2 * 4 = 28``; with ``R = 1``,
    ``r = tanh(10 * 2)^2``. Eight states (``2^8`` vertices, still enumerated): ``q = |x|^2 = 8``,
    ``r = (v x_1)^2 = 1``: ``3 * 9 + 8 = 35``. Kills ``q + r`` -> ``q // r`` in the finiteness
    test and ``<= 8`` -> ``< 8`` in ``vertices``.
    """
    f = tank.policy_family()
    box = _Boxed([[-2.0, 2.0]])
    sb = np.array([[-1.0, 1.0]])
    assert _box_cost(box, f, QuadraticCost.create(1, 1, Q=1.0, R=0.0, Qf=2.0, horizon=5), sb) == 28.0
    r = np.tanh(20.0) ** 2
    assert _box_cost(box, f, QuadraticCost.create(1, 1, Q=1.0, R=1.0, Qf=2.0, horizon=5), sb) == pytest.approx(
        5 * (4 + r) + 8, rel=1e-15)
    x, v = ca.SX.sym("x", 8), ca.SX.sym("v", 1)
    f8 = PolicyFamily(x, v, v * x[0], [(-1.0, 1.0)], name="first-coordinate")
    cost8 = QuadraticCost.create(8, 1, Q=1.0, R=1.0, Qf=1.0, horizon=3)
    assert _box_cost(_Boxed([[-1.0, 1.0]] * 8), f8, cost8, sb) == pytest.approx(35.0, rel=1e-15)


def test_stage_times_are_within_the_wall_time(tank_model):
    """Each entry of ``seconds`` is between 0 and the wall time of the call (measured around it).

    Kills ``perf_counter() - t2`` -> ``perf_counter() * t2`` for the optimiser's time.
    """
    m, f = tank_model, tank.policy_family()
    cost = QuadraticCost.create(1, 1, horizon=5)
    t0 = time.perf_counter()
    with _quiet():
        res = synthesize(m, f, cost, [[1.0], [-0.5]], n_candidates=16, polish="none",
                         evaluate_options={"formulation": "lifted"})
    wall = time.perf_counter() - t0
    for key in ("evaluate", "optimize", "polish", "diagnostics", "total"):
        assert 0.0 <= res.seconds[key] <= wall, key


class _Sized(KoopmanNemytskii):
    """A fitted-looking model of ``n`` states and one input, for the dimension checks of ``synthesize``."""

    def __init__(self, n):                   # a shell with the fitted sizes, not an estimator constructor
        self.n_states_, self.n_inputs_, self.n_samples_ = n, 1, 1

    def evaluate(self, *args, **kwargs):  # pragma: no cover - never called
        raise AssertionError


def test_state_counts_are_compared_by_value():
    """A 257-state family matches a 257-state model (ints above CPython's small-int cache, made apart).

    Kills ``family.n_states != model.n_states_`` -> ``is not`` in ``_check_model``.
    """
    x, v = ca.SX.sym("x", 257), ca.SX.sym("v", 1)
    fam = PolicyFamily(x, v, v * x[0], [(-1.0, 1.0)], name="wide")
    _check_model(_Sized(int("257")), fam)
    with pytest.raises(ValueError, match="acts on 257 states; the model has 258"):
        _check_model(_Sized(int("258")), fam)



# ------------------------------------------------------------- second sample (seed 1) gaps
def test_kernel_argument_checks_name_what_they_expected():
    """Bad shapes and values the kernels must refuse with their own messages.

    Kills, in ``kernels``: ``0 <= k`` -> ``-1 <= k`` (``_check_k``); ``arr.size == 0`` ->
    ``== -1`` (an empty scale array); ``arr.shape[1] != width`` -> ``> width`` (too few
    columns); ``xc.shape[1] != 1`` -> ``> 1`` (a ``(dim, 0)`` CasADi point).
    """
    with pytest.raises(ValueError, match=r"k must be in 0..3 \(closed forms are implemented for these\); got -1"):
        Wendland(1, -1)
    with pytest.raises(ValueError, match=r"scale must be a scalar or a 1-D array of length dim; got shape \(0,\)"):
        RadialKernel(scale=[])
    with pytest.raises(ValueError, match=r"X has the wrong number of columns; expected 2 \(the kernel's dim\) "
                                         r"instead of 1 \(shape \(3, 1\)\)"):
        RadialKernel(dim=2).gram(np.zeros((3, 1)))
    with pytest.raises(ValueError, match=r"x must be a column of shape \(2, 1\); got shape \(2, 0\)"):
        RadialKernel(dim=2).casadi(ca.DM.zeros(2, 0), np.zeros((3, 2)))


def test_sparse_auto_keeps_the_sparse_form_at_exactly_a_quarter():
    """``sparse='auto'`` gives the sparse result if at most a quarter of the entries are nonzero.

    Four points further apart than the support: the Gram matrix is the identity, 4 of 16 entries,
    exactly a quarter, so it stays sparse (and equals ``I``). Kills ``>`` -> ``>=`` in
    ``_finish_sparse``.
    """
    G = RadialKernel(dim=1, k=1, scale=1.0).gram([0.0, 10.0, 20.0, 30.0], sparse="auto")
    assert sp.issparse(G) and G.nnz == 4
    np.testing.assert_array_equal(G.toarray(), np.eye(4))


def test_model_argument_checks_name_what_they_expected(tank_data):
    """Bad settings of the EDMD core and of ``evaluate``, refused with their own messages.

    Kills, in ``edmd``: ``< 1`` -> ``< 2`` on ``sparsity_target``, the loop that checks the kernel
    types (made empty), and the loop that refuses a zero sparsity-rule radius (made empty); in
    ``operators``: ``family.n_params != n_inputs_`` -> ``>`` (a family with fewer parameters).
    """
    with pytest.raises(ValueError, match=r"sparsity_target must be in \(0, 1\); got 1.5"):
        KoopmanNemytskii(sparsity_target=1.5).fit(tank_data)
    with pytest.raises(TypeError, match="state_kernel must be None, a RadialKernel or a LinearRadialKernel; got str"):
        KoopmanNemytskii(state_kernel="rbf").fit(tank_data)
    # 8 of 10 states equal: 28 of the 45 pairwise distances are 0, so their median is 0
    x = np.vstack([np.full((8, 1), 0.7), [[0.2], [-0.4]]])
    d = tank_data
    degenerate = type(d)(x, d.v[:10], d.a[:10], d.y[:10], "closed-loop", dict(d.meta))
    with pytest.raises(ValueError, match=r"snapshots.x is degenerate: 3 distinct row\(s\) among 10 samples"):
        KoopmanNemytskii(scales="sparsity", regularization=1e-6).fit(degenerate)
    p, f2 = cstr.plant(), cstr.policy_family(2)
    m2 = _fixed_model(sample_snapshots(p, f2, 60, seed=0), sx=0.6, sv=2.0).fit(sample_snapshots(p, f2, 60, seed=0),
                                                                              family=f2)
    xs, vs = ca.SX.sym("x", 2), ca.SX.sym("v", 1)
    f1 = PolicyFamily(xs, vs, vs * xs[0], [(-1.0, 1.0)], name="one-gain")
    with pytest.raises(ValueError, match="family 'one-gain' has 1 parameters; the model was fitted on 2"):
        m2.evaluate(QuadraticCost.create(2, 1, horizon=3), [[0.1]], [[0.1, 0.1]], family=f1)


def test_plugin_cost_at_horizon_two_includes_the_predicted_action(tank_data):
    """Horizon 2, plugin reading: ``x0'Qx0 + a0'Ra0 + x1'Qx1 + u(x1)'R u(x1) + x2'Qf x2`` along ``rollout``.

    Kills ``T > 1`` -> ``T > 2`` in ``_accumulate`` (the plugin action at ``t = 1`` is then dropped).
    ``evaluate`` and ``rollout`` run the same recursion in another association order: the
    reassociation tolerance of tests/tolerances.py over 2 steps.
    """
    f = tank.policy_family()
    m = _fixed_model(tank_data).fit(tank_data, family=f)
    cost = QuadraticCost.create(1, 1, Q=1.0, R=0.5, Qf=2.0, horizon=2)
    V, X0 = np.array([[0.2], [-0.3]]), np.array([[1.0], [-0.8], [0.4]])
    J = m.evaluate(cost, V, X0, action_cost="plugin", formulation="lifted")
    for i, v in enumerate(V):
        xs = m.rollout(X0, v, 2)[..., 0]
        us = np.stack([f(xs[:, [t]], v)[:, 0] for t in range(2)], axis=1)
        hand = (xs[:, :2] ** 2).sum(1) + 0.5 * (us ** 2).sum(1) + 2.0 * xs[:, 2] ** 2
        F = m.state_kernel_.gram(X0, m.X_) * m.policy_kernel_.gram(v[None], m.W_)
        rtol = reassociation_rtol(m.n_samples_, steps=2, condition=dot_condition(F, m.C_.T))
        np.testing.assert_allclose(J[i], hand, rtol=max(rtol, 8 * EPS))


def test_observable_readout_cache_follows_the_family():
    """Two families linear in their parameters, one after the other: each cost equals the dense
    recursion with that family (which builds ``u(Y | v)`` itself). Kills ``cache[0] is not family``
    -> ``is family`` in ``_action_readouts`` (the first family's readout is then reused).
    Reduced and dense recursions of a model with condition number below 1e7: ``rtol = 1e-10`` as in
    tests/test_koopman_nemytskii.py.
    """
    p, f = cstr.plant(), cstr.policy_family(2)
    data = sample_snapshots(p, f, 300, method="sobol", seed=0)
    m = _fixed_model(data, sx=0.6, sv=2.0, beta=1e-5).fit(data, family=f)
    assert m.fit_info_.condition_number < 1e7
    x, v = ca.SX.sym("x", 2), ca.SX.sym("v", 2)
    g = PolicyFamily(x, v, v[0] * x[0] + v[1] * x[1] ** 2, [(-1.0, 1.0), (-1.0, 1.0)], name="square-basis")
    assert f.linear_in_params and g.linear_in_params
    cost = QuadraticCost.create(2, 1, Q=1.0, R=1.0, Qf=3.0, horizon=6)
    V, X0 = np.array([[-0.5, 0.2], [-0.2, -0.4]]), np.array([[0.2, 0.1], [-0.1, 0.2]])
    for fam in (f, g, f):
        J = m.evaluate(cost, V, X0, family=fam, action_cost="observable", formulation="lifted")
        np.testing.assert_allclose(J, m.evaluate(cost, V, X0, family=fam, method="reference"), rtol=1e-10, atol=0)


def test_relift_evaluation_shows_no_progress_bar_unless_asked(tank_data, monkeypatch, capfd):
    """With bars enabled (``KNCONTROL_PROGRESS=1``), ``progress=False`` prints nothing and
    ``progress=True`` prints the relift bar. Kills ``if progress`` -> ``if not progress`` in
    ``_evaluate_relift``.
    """
    monkeypatch.delenv("KNCONTROL_NO_PROGRESS", raising=False)
    monkeypatch.setenv("KNCONTROL_PROGRESS", "1")
    f = tank.policy_family()
    m = _fixed_model(tank_data).fit(tank_data, family=f)
    cost = QuadraticCost.create(1, 1, horizon=3)
    capfd.readouterr()
    m.evaluate(cost, [[0.1]], [[0.5]], formulation="relift", progress=False)
    assert capfd.readouterr().err == ""
    m.evaluate(cost, [[0.1]], [[0.5]], formulation="relift", progress=True)
    assert "policy evaluation (relift)" in capfd.readouterr().err


def test_z_tolerance_falls_back_to_the_value_range_on_a_plateau():
    """Values equal from their 10% to their 90% quantile (38 of 41 at 1): spread 0, so the
    ``z_not_worse`` tolerance is ``1e-3`` of the value range (0.7), as documented. Kills
    ``spread > 0`` -> ``spread >= 0`` (a zero tolerance).
    """
    u = np.linspace(-1.0, 1.0, 41)
    f = np.ones(41)
    f[[20, 21, 22]] = [0.5, 0.3, 0.6]
    with _quiet():
        res = kernel_sos_minimize(u, f, nu=1.0, bounds=[(-1.0, 1.0)], polish=False)
    assert res.value_spread == 0.0 and res.value_scale == pytest.approx(0.7, rel=1e-15)
    assert res.z_tolerance == pytest.approx(1e-3 * 0.7, rel=1e-15)


def test_basin_check_uses_2d_plus_2_neighbours_in_four_dimensions():
    """In 4-D the descent graph has ``2 d + 2 = 10`` neighbours: the best sample, 10th nearest to
    ``z`` (a local minimum among its 9 nearer samples), is reached. Kills ``2 * d + 2`` ->
    ``2 / d + 2`` (8 neighbours: the descent stops at ``z``).
    """
    rng = np.random.default_rng(0)
    dirs = rng.normal(size=(10, 4))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    X = np.vstack([np.zeros(4), dirs * (1.0 + 0.1 * np.arange(10))[:, None]])
    f = np.concatenate([[0.5], np.ones(9), [0.0]])
    order = np.argsort(np.linalg.norm(X, axis=1))
    assert order.tolist() == list(range(11))
    box = np.array([[-2.0, 2.0]] * 4)
    ok, reason = nu_check(X, f, X[0], 0.0, 0.0, box, cKDTree(X))
    assert ok, reason


def test_newton_hessian_jitter_stops_at_1e_minus_6():
    """The jitter schedule is ``mean(diag H) 10^e`` for ``e = -14, -12, ..., -6``: an eigenvalue of
    ``-1e-10`` is lifted at ``e = -8``; one of ``-1e-3`` is beyond it (no factor). Kills
    ``range(-14, -5, 2)`` -> ``range(-14, 5, 2)``.
    """
    base = (2.0 + 1e-10) / 3.0                     # mean |diagonal|
    (L, _), jitter = factor_hessian(np.diag([1.0, 1.0, -1e-10]))
    assert jitter == pytest.approx(base * 1e-8, rel=1e-15)
    with pytest.raises(NotPositiveDefiniteError):
        factor_hessian(np.diag([1.0, 1.0, -1e-3]))


class _Bounded:
    """The one attribute ``_search_box`` reads from a model."""

    def __init__(self, box):
        self.input_box_ = np.asarray(box, float)


def test_search_box_cut_is_reported_beyond_rounding_only():
    """The data box equal to the family box, or inside it by 1e-12 of the width (rounding), is not a
    cut; 0.5 in is. Kills ``1e-9 * (hi - lo)`` -> ``1e-9 * (hi // lo)`` and -> ``1e-9 * (hi - hi)``
    in ``_search_box``.
    """
    f = tank.policy_family()
    box, shrunk = _search_box(_Bounded([[-1.0, 1.0]]), f, True)
    assert not shrunk and box.tolist() == [[-1.0, 1.0]]
    box, shrunk = _search_box(_Bounded([[-1.0 + 2e-12, 1.0 - 2e-12]]), f, True)
    assert not shrunk
    box, shrunk = _search_box(_Bounded([[-0.5, 1.0]]), f, True)
    assert shrunk and box.tolist() == [[-0.5, 1.0]]


def test_relift_gap_of_a_lifted_answer_is_against_relift(tank_model):
    """For a lifted answer the gap is ``|J_lifted - J_relift| / J_relift`` (recomputed with
    ``evaluate``). Kills ``formulation == "lifted"`` -> ``formulation < "lifted"`` (the other
    formulation is then the lifted one again, and the gap 0).
    """
    m, f = tank_model, tank.policy_family()
    cost = QuadraticCost.create(1, 1, horizon=6)
    X0 = np.array([[1.0], [-0.5], [1.5]])
    v_star = np.array([0.2])
    J_relift = float(m.evaluate(cost, v_star[None], X0, formulation="relift").mean())
    J_lifted = float(m.evaluate(cost, v_star[None], X0, formulation="lifted").mean())
    assert abs(J_lifted - J_relift) > 1e-6 * J_relift
    with _quiet():
        diag = _trust_diagnostics(m, f, cost, X0, v_star, J_lifted, "lifted", {"formulation": "lifted"}, 0, 10,
                                  m.input_box_, False, None)
    assert diag.relift_gap == pytest.approx(abs(J_lifted - J_relift) / J_relift, rel=1e-12)


def test_excluded_share_warns_only_above_its_limit(tank_model):
    """``TRUST_LIMITS['excluded_share'] = 0.1``: 10 of 100 excluded is at the limit (no reason given),
    11 of 100 is above. Kills ``>`` -> ``>=``.
    """
    m, f = tank_model, tank.policy_family()
    cost = QuadraticCost.create(1, 1, horizon=4)
    X0 = np.array([[1.0]])
    v_star = m.W_[0]
    J = float(m.evaluate(cost, v_star[None], X0, formulation="lifted").mean())
    found = []
    for n_excluded in (10, 11):
        with _quiet():
            diag = _trust_diagnostics(m, f, cost, X0, v_star, J, "lifted", {"formulation": "lifted"}, n_excluded,
                                      100, m.input_box_, False, None)
        found.append(any("candidates had non-finite or absurd" in w for w in diag.warnings))
    assert found == [False, True]


def test_polish_fits_no_quadratic_to_fewer_finite_costs_than_terms():
    """The predicted cost is finite only within 0.002 of 0.6 (1-D: 3 quadratic terms). A batch of 32
    with fewer than 3 finite costs gives no quadratic step: the next call is the next batch, not a
    one-point evaluation. Kills ``count_nonzero(fin) < n_terms`` -> ``is n_terms``.
    """
    trace = []

    def J(V):
        V = np.atleast_2d(V)
        ok = np.all(np.abs(V - 0.6) < 0.002, axis=1)
        trace.append((len(V), int(np.count_nonzero(ok))))
        return np.where(ok, 1.0 + np.sum((V - 0.2) ** 2, axis=1), np.inf)

    z = np.array([0.6])
    J0 = J(z[None])
    trace.clear()
    _polish(J, z, float(J0[0]), np.array([[-1.0, 1.0]]), z[None], J0)
    sparse = [i for i, (n, k) in enumerate(trace) if n > 1 and k < 3]
    assert sparse                                              # the case is exercised
    assert all(i + 1 == len(trace) or trace[i + 1][0] > 1 for i in sparse)
