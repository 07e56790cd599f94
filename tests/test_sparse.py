"""The sparse estimate (kncontrol/learning/sparse.py, sparse_gram.py) against dense references.

Tolerances. At full support (every pair inside both kernels' supports) the sparse Gram holds every
entry of the dense one and both estimates solve the same system ``H a = b``. A backward-stable
solve (Cholesky, dense or sparse; Higham Thm. 10.3) has relative forward error about
``kappa(H) * eps`` times a small factor, so two of them differ by at most ``2 kappa(H) eps`` (a few
more for the ``m``-term sums around them): ``tol = 10 kappa(H) eps``, with ``kappa(H)`` from
``numpy.linalg.eigvalsh`` here. A CG solve stopped at relative residual ``r`` has relative error at
most ``kappa(H) r``. The lifted recursion multiplies the error by at most its steps' count.
"""
from __future__ import annotations

import tracemalloc
import warnings

import numpy as np
import pytest

from kncontrol import InputStateKoopman, KoopmanNemytskii, QuadraticCost, sample_open_loop, sample_snapshots
from kncontrol.kernels import LinearRadialKernel, RadialKernel
from kncontrol.learning import sparse_gram as sg
from kncontrol.learning.sparse_gram import SparseFit, Support
from models import cstr

EPS = np.finfo(float).eps


def _cond(model):
    kx, kw, m = model.state_kernel_, model.input_kernel_, model.n_samples_
    H = kx.gram(model.X_) * kw.gram(model.W_) + m * model.regularization_ * np.eye(m)
    ev = np.linalg.eigvalsh(H)
    return float(ev[-1] / ev[0])


WIDE = dict(scales="fixed", state_kernel=LinearRadialKernel(k=2, scale=5.0), regularization=1e-5)


@pytest.fixture(scope="module")
def closed_loop():
    p, f = cstr.plant(), cstr.policy_family(2)
    data = sample_snapshots(p, f, 300, seed=0)
    kw = dict(WIDE, policy_kernel=RadialKernel(k=2, scale=50.0))
    dense = KoopmanNemytskii(**kw).fit(data, family=f)
    sparse = KoopmanNemytskii(solver="sparse", **kw).fit(data, family=f)
    return p, f, data, dense, sparse


def test_full_support_kn_equals_dense(closed_loop):
    pytest.importorskip("sksparse")
    p, f, data, dense, sparse = closed_loop
    assert sparse.sparse_.backend == "cholmod" and sparse.sparse_.gram_nnz == 300 * 300
    tol = 10 * _cond(dense) * EPS
    scale = np.abs(dense.C_).max()
    np.testing.assert_allclose(sparse.C_, dense.C_, rtol=0, atol=tol * scale)
    test = sample_snapshots(p, f, 50, seed=3)
    yd = dense.predict(test.x, test.v)
    np.testing.assert_allclose(sparse.predict(test.x, test.v), yd, rtol=0, atol=tol * scale * 300)
    coef = dense.coefficients(test.x[:4], test.v[:4])
    np.testing.assert_allclose(sparse.coefficients(test.x[:4], test.v[:4]), coef, rtol=0,
                               atol=tol * np.abs(coef).max())
    cost = QuadraticCost.create(2, 1, Q=1.0, R=1.0, Qf=3.0, horizon=5)
    V, X0 = test.v[:6], test.x[:4]
    for form in ("relift", "lifted"):
        Jd = dense.evaluate(cost, V, X0, formulation=form)
        Js = sparse.evaluate(cost, V, X0, formulation=form)
        np.testing.assert_allclose(Js, Jd, rtol=5 * tol * cost.horizon)
    assert sparse.formulation_for(5) == "relift"
    np.testing.assert_allclose(sparse.rollout(X0, V[0], 5), dense.rollout(X0, V[0], 5), rtol=0,
                               atol=5 * tol * scale * 300)
    assert sparse.spectral_radius(V[0]) == pytest.approx(dense.spectral_radius(V[0]), rel=10 * tol)


def test_full_support_input_state_equals_dense():
    pytest.importorskip("sksparse")
    p, f = cstr.plant(), cstr.policy_family(2)
    data = sample_open_loop(p, 300, method="sobol", seed=0)
    kw = dict(WIDE, action_kernel=RadialKernel(k=2, scale=50.0))
    dense = InputStateKoopman(**kw).fit(data)
    sparse = InputStateKoopman(solver="sparse", **kw).fit(data)
    tol = 10 * _cond(dense) * EPS
    scale = np.abs(dense.C_).max()
    np.testing.assert_allclose(sparse.C_, dense.C_, rtol=0, atol=tol * scale)
    X, A = data.x[:20] * 0.9, data.a[:20] * 0.9
    np.testing.assert_allclose(sparse.predict(X, A), dense.predict(X, A), rtol=0, atol=tol * scale * 300)
    np.testing.assert_allclose(sparse.step(X[0], A[0]), dense.step(X[0], A[0]), rtol=0, atol=tol * scale * 300)
    acts = np.array([[0.3], [-0.1], [0.5]])
    np.testing.assert_allclose(sparse.rollout(X[:3], acts), dense.rollout(X[:3], acts), rtol=0,
                               atol=5 * tol * scale * 300)
    cost = QuadraticCost.create(2, 1, Q=1.0, R=1.0, Qf=3.0, horizon=4)
    V, X0 = np.array([[-0.5, 0.1], [-0.2, 0.0]]), X[:3]
    for form in ("relift", "lifted"):
        np.testing.assert_allclose(sparse.evaluate(cost, V, X0, family=f, formulation=form),
                                   dense.evaluate(cost, V, X0, family=f, formulation=form), rtol=5 * tol * 4)
    with pytest.raises(ValueError, match="to_casadi_lifted needs the m x m propagator"):
        sparse.to_casadi_lifted()


def test_cg_matches_cholmod_within_its_residual(closed_loop, monkeypatch):
    pytest.importorskip("sksparse")
    p, f, data, dense, chol = closed_loop
    monkeypatch.setattr(sg, "FACTOR_BUDGET_BYTES", 0)       # any predicted factor is over budget: CG
    kw = dict(WIDE, policy_kernel=RadialKernel(k=2, scale=50.0))
    cg = KoopmanNemytskii(solver="sparse", **kw).fit(data, family=f)
    assert cg.sparse_.backend == "cg" and "over the budget" in cg.sparse_.reason
    assert 0 < cg.sparse_.cg_iterations <= sg.CG_MAXITER and cg.sparse_.cg_residual <= sg.CG_RTOL
    kappa = _cond(dense)
    err = np.linalg.norm(cg.C_ - chol.C_) / np.linalg.norm(chol.C_)
    assert err <= 2 * kappa * sg.CG_RTOL
    assert cg.sparse_.condition_method == "bound" and cg.sparse_.condition_number >= kappa * (1 - 1e-9)


def test_cg_when_scikit_sparse_is_missing(monkeypatch):
    monkeypatch.setattr(sg, "analyze", None)
    G = sp_random_spd(60)
    system = sg.SparseSystem(G).factor(0.5)
    assert system.backend == "cg" and "not installed" in system.reason
    B = np.random.default_rng(0).standard_normal((60, 2))
    H = G.toarray() + 0.5 * np.eye(60)
    ev = np.linalg.eigvalsh(H)
    ref = np.linalg.solve(H, B)
    assert np.linalg.norm(system.solve(B) - ref) / np.linalg.norm(ref) <= 2 * ev[-1] / ev[0] * sg.CG_RTOL


def sp_random_spd(n):
    import scipy.sparse as sp

    X = np.random.default_rng(1).random((n, 2))
    return sp.csr_matrix(RadialKernel(dim=2, k=1, scale=0.3).gram(X, sparse=True))


def test_cholmod_symbolic_predicts_the_factor():
    pytest.importorskip("sksparse")
    from sksparse.cholmod import analyze

    G = sp_random_spd(400)
    nnz, flops = sg.cholmod_symbolic(G)
    f = analyze(G.tocsc(), mode="simplicial")
    f.cholesky_inplace(G.tocsc(), beta=1.0)
    assert nnz == f.L().nnz and flops >= nnz


@pytest.mark.parametrize("state", [RadialKernel(dim=2, k=2, scale=0.15), LinearRadialKernel(dim=2, k=2, scale=0.15)])
def test_sparse_gram_equals_dense_entries(state):
    rng = np.random.default_rng(0)
    X, W = rng.uniform(-0.25, 0.25, (400, 2)), rng.uniform(-1, 1, (400, 2))
    kw = RadialKernel(dim=2, k=2, scale=[0.6, 0.4])
    G = Support((state, kw), (X, W)).matrix()
    Gd = state.gram(X) * kw.gram(W)
    assert 0.02 < G.nnz / Gd.size < 0.5
    assert np.array_equal(G.toarray() != 0, Gd != 0)
    if isinstance(state, RadialKernel):
        assert np.array_equal(G.toarray(), Gd)                    # the same operations, bit for bit
    else:
        # x . y by a matrix product (dense) or coordinate by coordinate: |error| <= 2 d eps sum |x_k y_k|
        bound = 4 * EPS * (np.abs(X) @ np.abs(X).T) * state.radial.gram(X) * kw.gram(W)
        assert np.all(np.abs(G.toarray() - Gd) <= bound)
    Xq, Wq = X[:7] + 0.01, W[:7]
    np.testing.assert_array_equal(Support((kw,), (W,)).matrix((Wq,)).toarray(), kw.gram(Wq, W))


def test_neighbour_count_rule():
    p, f = cstr.plant(), cstr.policy_family(2)
    data = sample_snapshots(p, f, 4000, seed=2)
    model = KoopmanNemytskii(solver="sparse", n_neighbors=40, regularization=1e-8).fit(data, family=f)
    kx, kw = model.state_kernel_, model.input_kernel_
    # brute force on 500 data points: both scaled distances below 1, against all 4000
    rx, rw = sg.radii(kx, 2), sg.radii(kw, 2)
    idx = np.random.default_rng(5).choice(4000, 500, replace=False)
    dx = np.sqrt((((data.x[idx, None] - data.x[None]) / rx) ** 2).sum(-1))
    dw = np.sqrt((((data.v[idx, None] - data.v[None]) / rw) ** 2).sum(-1))
    counts = np.count_nonzero((dx < 1) & (dw < 1), axis=1)
    # the rule sets the mean over a 2000-point subsample exactly; a 500-point mean deviates from the
    # population mean by about sd / sqrt(500): 4 of those
    assert abs(counts.mean() - 40) <= 4 * counts.std() / np.sqrt(500) + 1.0 / 500
    assert model.sparse_.n_neighbors == 40 and model.sparse_.gram_nnz <= counts.mean() * 4000 * 1.2
    assert model.fit_info_.criterion == "none" and model.fit_info_.gram_sparsity > 0.98


def test_holdout_ridge_and_fit_info():
    pytest.importorskip("sksparse")
    p, f = cstr.plant(), cstr.policy_family(2)
    data = sample_snapshots(p, f, 1500, seed=0)
    model = KoopmanNemytskii(solver="sparse", n_neighbors=48).fit(data, family=f)
    fi, sf = model.fit_info_, model.sparse_
    assert isinstance(sf, SparseFit) and fi.criterion == "holdout" and len(fi.selection) == 3
    assert fi.holdout_rmse == min(r["holdout_rmse"] for r in fi.selection)
    assert fi.regularization == min(sf.selection, key=sf.selection.get)
    # the reported fill and nnz are the factor's; the Gram's nnz is G's
    G = model._support.matrix()
    assert sf.gram_nnz == G.nnz and sf.factor_nnz == model._sparse_system._symbolic.L().nnz
    assert sf.predicted_factor_nnz <= sf.factor_nnz                  # supernodal padding adds entries
    assert fi.condition_number == sf.condition_number and "lanczos" in sf.summary()
    assert sf.backend == "cholmod" and "held-out RMSE" in fi.summary()


def test_no_dense_array_at_mid_size():
    p, f = cstr.plant(), cstr.policy_family(2)
    m = 20000
    data = sample_snapshots(p, f, m, seed=0)
    tracemalloc.start()
    model = KoopmanNemytskii(solver="sparse", n_neighbors=24, regularization=1e-7).fit(data, family=f)
    model.predict(data.x[:100], data.v[:100])
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert model.n_samples_ == m and not hasattr(model, "Theta_")
    # one m x m array is 3.2 GB; the fit's own blocks (k-d tree pairs, the sparse Gram) stay near 100 MB
    assert peak < 8 * m * m / 16, f"peak {peak / 2 ** 20:.0f} MB"


def test_synthesis_end_to_end():
    from kncontrol import synthesize
    from kncontrol.learning.diagnostics import true_costs

    p, f = cstr.plant(), cstr.policy_family(2)
    data = sample_snapshots(p, f, 2500, seed=0)
    model = KoopmanNemytskii(solver="sparse", n_neighbors=256, regularization=1e-8).fit(data, family=f)
    cost = QuadraticCost.create(2, 1, Q=1.0, R=1.0, Qf=3.0, horizon=10)
    X0 = np.random.default_rng(1).uniform(-0.2, 0.2, (20, 2))
    res = synthesize(model, f, cost, X0)
    assert res.predicted_cost == pytest.approx(float(model.evaluate(cost, res.params[None], X0).mean()), rel=1e-12)
    J_star = float(true_costs(p, f, cost, res.params[None], X0).mean())
    J_zero = float(true_costs(p, f, cost, np.zeros((1, 2)), X0).mean())
    assert J_star < J_zero                                        # better than the open loop u = 0


def test_bad_input():
    p, f = cstr.plant(), cstr.policy_family(2)
    data = sample_snapshots(p, f, 50, seed=0)
    with pytest.raises(ValueError, match="n_neighbors"):
        KoopmanNemytskii(solver="sparse", n_neighbors=0).fit(data, family=f)
    with pytest.raises(ValueError, match=r"n_neighbors must be at most the number of usable samples \(50\); got 51"):
        KoopmanNemytskii(solver="sparse", n_neighbors=51).fit(data, family=f)
    with pytest.raises(ValueError, match="rank=3 compresses"):
        KoopmanNemytskii(solver="sparse", rank=3).fit(data, family=f)
    model = KoopmanNemytskii(solver="sparse", n_neighbors=20, regularization=1e-6).fit(data, family=f)
    cost = QuadraticCost.create(2, 1, Q=1.0, R=1.0, horizon=3)
    with pytest.raises(ValueError, match="solver='sparse', which forms no m x m matrix"):
        model.evaluate(cost, data.v[:2], data.x[:2], method="reference")


def test_a_sparse_model_worse_than_a_bilinear_fit_warns():
    """At 32 neighbours the CSTR model predicts ~100x worse than least squares on [1, x, v, x v^T]
    (measured: 0.106 against 0.0012 at m = 3000); the fit must say so. With the full support the
    kernel model beats it and stays silent. The baseline is checked against scikit-learn's
    LinearRegression on the documented hold-out rows."""
    from sklearn.linear_model import LinearRegression

    from kncontrol.exceptions import TrustWarning

    pytest.importorskip("sksparse")
    p, f = cstr.plant(), cstr.policy_family(2)
    data = sample_snapshots(p, f, 800, seed=0)
    with pytest.warns(TrustWarning, match=r"held-out one-step RMSE .* is worse than a linear least-squares"):
        small = KoopmanNemytskii(solver="sparse", n_neighbors=32).fit(data, family=f)
    assert small.fit_info_.holdout_rmse > 10 * small.sparse_.linear_baseline_rmse
    m = data.x.shape[0]
    held = np.zeros(m, dtype=bool)
    held[np.random.default_rng([0, 1]).choice(m, int(round(0.1 * m)), replace=False)] = True
    F = np.hstack([data.x, data.v, (data.x[:, :, None] * data.v[:, None, :]).reshape(m, -1)])
    lr = LinearRegression().fit(F[~held], data.y[~held])
    ref = float(np.sqrt(np.mean(np.sum((lr.predict(F[held]) - data.y[held]) ** 2, axis=1))))
    assert small.sparse_.linear_baseline_rmse == pytest.approx(ref, rel=1e-8)
    with warnings.catch_warnings():
        warnings.simplefilter("error", TrustWarning)
        wide = KoopmanNemytskii(solver="sparse", scales="fixed", state_kernel=LinearRadialKernel(k=2, scale=5.0),
                                policy_kernel=RadialKernel(k=2, scale=50.0)).fit(data, family=f)
    assert wide.fit_info_.holdout_rmse < wide.sparse_.linear_baseline_rmse


def test_koopman_mpc_refuses_the_lifted_formulation_on_a_sparse_model_and_runs_relift():
    from kncontrol.control import KoopmanMPC

    p = cstr.plant()
    model = InputStateKoopman(solver="sparse", n_neighbors=32, regularization=1e-8).fit(
        sample_open_loop(p, 400, seed=0))
    cost = QuadraticCost.create(2, 1, Q=1.0, R=1.0, Qf=3.0, horizon=5)
    with pytest.raises(ValueError, match="formulation='lifted' needs the model's propagator P_"):
        KoopmanMPC(model, cost, formulation="lifted")
    from kncontrol.learning.diagnostics import lifted_spectral_radius

    with pytest.raises(ValueError, match="needs the model's propagator P_, which an InputStateKoopman fitted with "
                                         "solver='sparse' does not form"):
        lifted_spectral_radius(model, [0.0])
    mpc = KoopmanMPC(model, cost, formulation="relift", plant=p)
    x = np.array([0.1, -0.1])
    a = mpc(x)
    plan = mpc.last_plan.actions
    assert np.allclose(a, plan[0]) and mpc.stats[0]["success"]

    def relift_cost(actions):           # the controller's objective, recomputed from the model's public rollout
        return float(cost.of_trajectory(model.rollout_relift(x, actions)[0], actions))

    J = relift_cost(plan)
    assert mpc.stats[0]["objective"] == pytest.approx(J, rel=1e-8)
    rng = np.random.default_rng(0)
    lo, hi = p.a_bounds[:, 0], p.a_bounds[:, 1]
    others = [np.zeros_like(plan)] + [np.clip(plan + 0.05 * rng.standard_normal(plan.shape), lo, hi) for _ in range(20)]
    assert J <= min(relift_cost(u) for u in others) + 1e-10
