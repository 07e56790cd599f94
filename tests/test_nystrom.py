"""The Nyström estimate (kncontrol/learning/nystrom.py) against dense references computed here with numpy.

Tolerances. With every sample a centre the Nyström algebra is the dense estimate in exact
arithmetic (``K_mC A = (G (G + m beta I))^{-1} G = Theta``). In floating point it goes through
the Cholesky factor ``L`` of ``K_CC = G`` twice (``Phi = K_mC L^{-T}``, then ``L^{-T}`` at the
end), the dense reference through ``H = G + m beta I`` once. Cholesky and triangular solves are
backward stable with relative backward error ``gamma_m`` (Higham, Thms. 10.3, 8.5); to first
order the forward error of each is that times the condition number, so the two results differ
by at most about ``gamma_m (kappa(G) + kappa(H))`` relative to their size.
"""
from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
from tolerances import gamma

from kncontrol import sample_snapshots
from kncontrol.kernels import LinearRadialKernel, RadialKernel
from kncontrol.learning.nystrom import (NystromFit, nystrom_coefficients, nystrom_fit, nystrom_readout,
                                        select_centers)
from models import cstr


@pytest.fixture(scope="module")
def cstr_data():
    p, f = cstr.plant(), cstr.policy_family(2)
    return p, f, sample_snapshots(p, f, 3000, seed=0), sample_snapshots(p, f, 1000, seed=1)


def _kernels(sx, sw):
    return LinearRadialKernel(dim=2, k=2, scale=sx), RadialKernel(dim=2, k=2, scale=sw)


def _cond_spd(A):
    ev = np.linalg.eigvalsh(A)
    return float(ev[-1] / ev[0])


@pytest.mark.parametrize("sx, sw, beta", [(0.3, 1.5, 1e-6), (2.0, 8.0, 1e-12)])
def test_all_centres_is_the_dense_estimate(cstr_data, sx, sw, beta):
    """M = m: C, P, A K_mC and the one-step coefficients equal the dense Theta-based ones."""
    _, _, data, test = cstr_data
    X, W, Y = data.x[:150], data.v[:150], data.y[:150]
    m = X.shape[0]
    kx, kw = _kernels(sx, sw)
    G = kx.gram(X) * kw.gram(W)
    H = G + m * beta * np.eye(m)
    Theta = np.linalg.solve(H, np.eye(m))
    C_ref, P_ref = Y.T @ Theta, kx.gram(X, Y) @ Theta
    fit = nystrom_fit(X, W, Y, kx, kw, beta, n_centers=m, seed=0)
    i = fit.center_indices
    assert fit.n_centers == m and np.array_equal(np.sort(i), np.arange(m))
    tol = gamma(m) * (_cond_spd(G) + _cond_spd(H))
    assert np.abs(fit.C - C_ref[:, i]).max() <= tol * np.abs(C_ref).max()
    assert np.abs(fit.P - P_ref[np.ix_(i, i)]).max() <= tol * np.abs(P_ref).max()
    # A is over the centres: K_mC A = Theta (columns in centre order)
    KmC = G[:, i]
    assert np.abs(KmC @ fit.A - Theta[:, i]).max() <= tol * np.abs(Theta).max()
    alpha = nystrom_coefficients(fit, X, W, test.x[:7], test.v[:7], kx, kw)
    alpha_ref = (Theta @ (kx.gram(X, test.x[:7]) * kw.gram(W, test.v[:7]))).T
    assert np.abs(alpha - alpha_ref).max() <= tol * np.abs(alpha_ref).max()


def test_matches_the_normal_equations_without_an_m_by_m_array(cstr_data):
    """m = 20000, M = 200: values equal the direct solve of (K_mC^T K_mC + m beta K_CC) a = K_mC^T Y,
    and the traced peak stays below one m x M array (a dense m x m Gram would be 3.2 GB)."""
    p, f, _, _ = cstr_data
    data = sample_snapshots(p, f, 20000, seed=3)
    X, W, Y = data.x, data.v, data.y
    m, M, beta = X.shape[0], 200, 1e-6
    kx, kw = _kernels(0.5, 2.0)
    tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        fit = nystrom_fit(X, W, Y, kx, kw, beta, n_centers=M, seed=0)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < m * M * 8, f"peak {peak / 1e6:.1f} MB >= one m x M array ({m * M * 8 / 1e6:.1f} MB)"
    i = fit.center_indices
    K = kx.gram(X, X[i]) * kw.gram(W, W[i])
    KCC = K[i]
    N = K.T @ K + m * beta * KCC
    A_ref = np.linalg.solve(N, np.eye(M))
    C_ref = np.linalg.solve(N, K.T @ Y).T
    P_ref = np.linalg.solve(N, (kx.gram(X[i], Y) @ K).T).T
    tol = gamma(m) * _cond_spd(N)
    assert tol < 1e-4
    for got, ref in ((fit.C, C_ref), (fit.P, P_ref), (fit.A, A_ref)):
        assert np.abs(got - ref).max() <= tol * np.abs(ref).max()
    assert fit.trace_residual == pytest.approx(1 - np.sum(
        np.linalg.solve(np.linalg.cholesky(KCC), K.T) ** 2) / np.sum(kx.diag(X) * kw.diag(W)), abs=1e-10)


def test_error_decreases_with_the_number_of_centres(cstr_data):
    """Held-out one-step RMSE against the true plant falls with M, as does the kernel's trace residual."""
    _, _, data, test = cstr_data
    kx, kw = _kernels(0.5, 2.0)
    rmse, resid = [], []
    for M in (25, 50, 100, 200, 400):
        fit = nystrom_fit(data.x, data.v, data.y, kx, kw, 1e-10, n_centers=M, seed=0)
        K = kx.gram(test.x, fit.centers_x) * kw.gram(test.v, fit.centers_w)
        rmse.append(float(np.sqrt(np.mean(np.sum((K @ fit.C.T - test.y) ** 2, axis=1)))))
        resid.append(fit.trace_residual)
    assert np.all(np.diff(rmse) < 0) and np.all(np.diff(resid) < 0)
    assert rmse[-1] < rmse[0] / 10


def test_greedy_centres_are_the_largest_schur_residuals(cstr_data):
    """The greedy pivots, against the Schur complements of the full product Gram matrix."""
    _, _, data, _ = cstr_data
    X, W = data.x[:300], data.v[:300]
    kx, kw = _kernels(0.3, 1.0)
    idx, res = select_centers(X, W, kx, kw, 12, "greedy")
    K = kx.gram(X) * kw.gram(W)
    chosen: list[int] = []
    for _ in range(12):
        if chosen:
            Kc = K[np.ix_(chosen, chosen)]
            S = np.diag(K) - np.einsum("ij,ji->i", K[:, chosen], np.linalg.solve(Kc, K[chosen]))
        else:
            S = np.diag(K).copy()
        S[chosen] = -np.inf
        chosen.append(int(np.argmax(S)))
    assert idx.tolist() == chosen
    Kc = K[np.ix_(chosen, chosen)]
    ref = np.trace(K - K[:, chosen] @ np.linalg.solve(Kc, K[chosen])) / np.trace(K)
    assert res == pytest.approx(ref, rel=1e-8)


def test_random_centre_rules_are_seeded(cstr_data):
    _, _, data, _ = cstr_data
    kx, kw = _kernels(0.5, 2.0)
    for method in ("rpcholesky", "uniform"):
        a, _ = select_centers(data.x, data.v, kx, kw, 40, method, seed=4)
        b, _ = select_centers(data.x, data.v, kx, kw, 40, method, seed=4)
        c, _ = select_centers(data.x, data.v, kx, kw, 40, method, seed=5)
        assert np.array_equal(a, b) and not np.array_equal(a, c) and np.unique(a).size == 40


def test_readouts_of_observables(cstr_data):
    """Readout of the identity is C^T; extra observables in the fit equal a later streaming pass."""
    _, _, data, _ = cstr_data
    X, W, Y = data.x, data.v, data.y
    kx, kw = _kernels(0.5, 2.0)
    g = np.column_stack([Y[:, 0] ** 2, np.sin(Y[:, 1])])
    fit = nystrom_fit(X, W, Y, kx, kw, 1e-8, n_centers=150, seed=0, observables=g, block_elements=1 << 12)
    assert isinstance(fit, NystromFit) and fit.readouts.shape == (150, 2)
    later = nystrom_readout(fit, X, W, g, kx, kw)
    ident = nystrom_readout(fit, X, W, Y, kx, kw)
    # same sums in other blocks (2^12 vs 2^18 entries): summation order only
    tol = gamma(X.shape[0]) * fit.condition_system
    assert np.abs(later - fit.readouts).max() <= tol * np.abs(fit.readouts).max()
    assert np.abs(ident - fit.C.T).max() <= tol * np.abs(fit.C).max()
    d = fit.to_dict()
    assert d["n_centers"] == 150 and d["n_samples"] == X.shape[0] and "M = 150" in fit.summary()


@pytest.mark.parametrize("kwargs, exc, match", [
    ({"n_centers": 10, "method": "kmeans"}, ValueError, "method must be one of"),
    ({"n_centers": 101}, ValueError, "n_centers must be at most the number of samples"),
    ({"n_centers": 0}, ValueError, "n_centers must be > 0"),
    ({"n_centers": 2.5}, TypeError, "n_centers must be an integer"),
    ({"centers": np.array([1, 1, 2])}, ValueError, "1 repeated"),
    ({"centers": np.array([0.5])}, TypeError, "centers must be a non-empty 1-D array of row indices"),
    ({}, TypeError, "needs n_centers"),
])
def test_bad_arguments(cstr_data, kwargs, exc, match):
    _, _, data, _ = cstr_data
    kx, kw = _kernels(0.5, 2.0)
    with pytest.raises(exc, match=match):
        nystrom_fit(data.x[:100], data.v[:100], data.y[:100], kx, kw, 1e-6, **kwargs)


def test_bad_data_shapes(cstr_data):
    _, _, data, _ = cstr_data
    kx, kw = _kernels(0.5, 2.0)
    with pytest.raises(ValueError, match="Y must be 2-D with 100 rows"):
        nystrom_fit(data.x[:100], data.v[:100], data.y[:99], kx, kw, 1e-6, n_centers=5)
    with pytest.raises(ValueError, match="beta must be >= 0"):
        nystrom_fit(data.x[:100], data.v[:100], data.y[:100], kx, kw, -1.0, n_centers=5)


# ------------------------------------------------ the estimators with solver="nystrom"
from kncontrol import InputStateKoopman, KoopmanNemytskii, QuadraticCost, sample_open_loop  # noqa: E402
from kncontrol.learning import nystrom  # noqa: E402

COST5 = QuadraticCost.create(2, 1, Q=1.0, R=1.0, Qf=3.0, horizon=5)
V2 = np.array([[-0.5, 0.1], [-0.2, -0.3], [0.3, 0.4]])
X02 = np.array([[0.1, -0.1], [-0.2, 0.15], [0.2, 0.2]])


def _fixed(cls, kernel_name, **kw):
    kx, kw_ = _kernels(0.3, 1.5)
    return cls(scales="fixed", state_kernel=kx, regularization=1e-6, **{kernel_name: kw_}, **kw)


def _op_tol(model) -> float:
    """gamma_m (kappa(G) + kappa(H)) of the dense model's matrices (module docstring)."""
    G = model.state_kernel_.gram(model.X_) * model.input_kernel_.gram(model.W_)
    m = G.shape[0]
    return gamma(m) * (_cond_spd(G) + _cond_spd(G + m * model.regularization_ * np.eye(m)))


@pytest.fixture(scope="module")
def kn_pair():
    p, f = cstr.plant(), cstr.policy_family(2)
    data = sample_snapshots(p, f, 150, method="sobol", seed=0)
    dense = _fixed(KoopmanNemytskii, "policy_kernel").fit(data)
    nys = _fixed(KoopmanNemytskii, "policy_kernel", solver="nystrom", n_centers=150).fit(data)
    return f, data, dense, nys


def test_kn_nystrom_with_all_centres_predicts_as_dense(kn_pair):
    """Every prediction path, relative to the dense model's, within the conditioning bound per step
    (T steps of a recursion: T times the one-step bound; a quadratic cost doubles it)."""
    f, data, dense, nys = kn_pair
    assert nys.solver_ == "nystrom" and nys.n_centers_ == 150 and not hasattr(nys, "Theta_")
    tol = _op_tol(dense)
    close = lambda a, b, k: np.abs(a - b).max() <= k * tol * np.abs(b).max()  # noqa: E731
    assert close(nys.predict(X02, V2), dense.predict(X02, V2), 1)
    assert close(nys.coefficients(X02, V2), dense.coefficients(X02, V2), 1)
    assert close(nys.rollout(X02, V2[0], 5), dense.rollout(X02, V2[0], 5), 5)
    assert close(nys.rollout_relift(X02, V2[0], 5), dense.rollout_relift(X02, V2[0], 5), 5)
    g = lambda Y: np.column_stack([Y[:, 0] ** 2, Y[:, 1]])  # noqa: E731
    assert close(nys.predict_observable(g, X02, V2[1], steps=4), dense.predict_observable(g, X02, V2[1], steps=4), 4)
    assert close(nys.predict_observable(g, X02, V2[1]), dense.predict_observable(g, X02, V2[1]), 1)
    for kw in ({"formulation": "lifted"}, {"formulation": "relift"},
               {"formulation": "lifted", "action_cost": "plugin"}):
        assert close(nys.evaluate(COST5, V2, X02, **kw), dense.evaluate(COST5, V2, X02, **kw), 2 * 5)
    assert nys.spectral_radius(V2[0]) == pytest.approx(dense.spectral_radius(V2[0]), rel=150 * tol)


def test_kn_nystrom_rank_factors_compress_the_propagator(kn_pair):
    """rank=r on the Nyström path: P ~= Phi_C (A K_mC^T Phi_Y)^T with Phi Phi^T the rank-r pivoted Cholesky of
    the state kernel on the n = M + m points [X_C; Y]. The residual E = K - Phi Phi^T is PSD with trace
    tau = rank_residual_ tr K, so |E_ij| <= tau, plus the factorisation's rounding gamma_n max K_ii (Higham
    Thm. 10.3); hence |P - A_f B_f^T|_ij <= (tau + gamma_n max K_ii) ||K_mC A||_1 (max column sum). At full
    rank (r = n) only the rounding is left."""
    _, data, _, _ = kn_pair
    Xd, Wd, Yd = data.x, data.v, data.y
    for r in (30, 210):
        model = _fixed(KoopmanNemytskii, "policy_kernel", solver="nystrom", n_centers=60, rank=r).fit(data)
        A_f, B_f, _ = model.propagator_factors_
        kx, kw = model.state_kernel_, model.input_kernel_
        dZ = kx.diag(np.vstack([model.X_, Yd]))
        tau = model.rank_residual_ * float(np.sum(dZ))
        K = kx.gram(Xd, model.X_) * kw.gram(Wd, model.W_)
        bound = (tau + gamma(dZ.size) * float(dZ.max())) * np.abs(K @ model.A_).sum(axis=0).max()
        err = np.abs(A_f @ B_f.T - model.P_).max()
        assert A_f.shape == (60, r) and err <= bound, (r, err, bound)
    assert model.rank_residual_ == 0.0 and bound < 1e-10 * np.abs(model.P_).max()


def test_kn_nystrom_synthesizes_the_dense_law(kn_pair):
    """At M = m the synthesis sees the same predicted costs, so it finds the same law."""
    from kncontrol import synthesize

    f, _, dense, nys = kn_pair
    X0 = np.array([[0.1, 0.1], [-0.15, 0.2], [0.2, -0.1], [-0.1, -0.2]])
    kw = dict(n_candidates=64, evaluate_options={"formulation": "lifted"}, polish="none")
    a, b = synthesize(dense, f, COST5, X0, **kw), synthesize(nys, f, COST5, X0, **kw)
    assert np.allclose(a.params, b.params) and b.predicted_cost == pytest.approx(a.predicted_cost, rel=1e-6)


def test_solver_auto_switches_above_the_threshold(kn_pair, monkeypatch):
    _, data, _, _ = kn_pair
    assert _fixed(KoopmanNemytskii, "policy_kernel", solver="auto").fit(data).solver_ == "dense"
    monkeypatch.setattr(nystrom, "AUTO_NYSTROM_ABOVE", 100)
    model = _fixed(KoopmanNemytskii, "policy_kernel", solver="auto").fit(data)
    assert model.solver_ == "nystrom" and model.n_centers_ == 150
    monkeypatch.setattr(nystrom, "DEFAULT_N_CENTERS", 40)
    assert _fixed(KoopmanNemytskii, "policy_kernel", solver="auto").fit(data).n_centers_ == 40


def test_nystrom_model_refuses_the_dense_reference(kn_pair):
    f, _, _, nys = kn_pair
    with pytest.raises(ValueError, match="fitted with solver='nystrom', which forms no m x m matrix"):
        nys.evaluate(COST5, V2, X02, method="reference")


@pytest.mark.parametrize("params, exc, match", [
    ({"solver": "cholesky"}, ValueError, "solver must be one of 'dense', 'nystrom', 'sparse', 'auto'; got 'cholesky'"),
    ({"solver": "nystrom", "n_centers": 0}, ValueError, "n_centers must be None or a positive integer; got 0"),
    ({"solver": "nystrom", "n_centers": 2.0}, ValueError, "n_centers must be None or a positive integer"),
])
def test_bad_solver_parameters(kn_pair, params, exc, match):
    _, data, _, _ = kn_pair
    with pytest.raises(exc, match=match):
        KoopmanNemytskii(**params).fit(data)


def test_input_state_nystrom_with_all_centres_is_dense():
    p, f = cstr.plant(), cstr.policy_family(2)
    data = sample_open_loop(p, 150, method="sobol", seed=0)
    dense = _fixed(InputStateKoopman, "action_kernel").fit(data)
    nys = _fixed(InputStateKoopman, "action_kernel", solver="nystrom", n_centers=150).fit(data)
    tol = _op_tol(dense)
    A = np.array([[0.3], [-0.2], [0.5]])
    assert np.abs(nys.predict(X02, A) - dense.predict(X02, A)).max() <= tol * np.abs(dense.predict(X02, A)).max()
    for kw in ({"action_cost": "observable"}, {"action_cost": "plugin"},
               {"formulation": "relift", "action_cost": "plugin"}):
        Jd, Jn = dense.evaluate(COST5, V2, X02, family=f, **kw), nys.evaluate(COST5, V2, X02, family=f, **kw)
        assert np.abs(Jn - Jd).max() <= 2 * 5 * tol * np.abs(Jd).max()
    # the lifted CasADi export runs on the centres
    lift, step = nys.to_casadi_lifted()
    b, x = step(lift(X02[0]), A[0])
    assert np.allclose(np.asarray(x).ravel(), nys.rollout(X02[0], A[:1])[0, 1], rtol=1e-9, atol=1e-14)


def test_hold_out_ridge_is_the_best_on_the_held_out_rows(cstr_data):
    """betas: every score against a dense refit on the documented hold-out rows, and the argmin chosen."""
    _, _, data, _ = cstr_data
    X, W, Y = data.x[:2000], data.v[:2000], data.y[:2000]
    m, betas = X.shape[0], (1e-12, 1e-8, 1e-4, 1e-1)
    kx, kw = _kernels(0.5, 2.0)
    fit = nystrom_fit(X, W, Y, kx, kw, 0.5, n_centers=100, seed=3, betas=betas)
    held = np.zeros(m, dtype=bool)
    held[np.random.default_rng([3, 1]).choice(m, 200, replace=False)] = True
    i = fit.center_indices
    Kt = kx.gram(X[~held], X[i]) * kw.gram(W[~held], W[i])
    Kh = kx.gram(X[held], X[i]) * kw.gram(W[held], W[i])
    ref = {}
    for b in betas:
        N = Kt.T @ Kt + (m - 200) * b * (kx.gram(X[i]) * kw.gram(W[i]))
        pred = Kh @ np.linalg.solve(N, Kt.T @ Y[~held])
        ref[b] = float(np.sqrt(np.mean(np.sum((pred - Y[held]) ** 2, axis=1))))
        tol = gamma(m) * _cond_spd(N)
        assert abs(fit.validation[b] - ref[b]) <= tol * float(np.sqrt(np.mean(np.sum(Y[held] ** 2, axis=1))))
    assert fit.regularization == min(ref, key=ref.get)
    # then refitted on all the data with that ridge
    again = nystrom_fit(X, W, Y, kx, kw, fit.regularization, centers=i)
    assert np.allclose(again.C, fit.C, rtol=0, atol=gamma(m) * fit.condition_system * np.abs(fit.C).max())


def test_estimator_rechooses_the_ridge_among_the_searched_ones(kn_pair):
    _, data, _, _ = kn_pair
    model = KoopmanNemytskii(solver="nystrom", n_centers=60, scale_factors=(1.0, 4.0)).fit(data)
    sx, sw = float(np.max(model.state_kernel_.scale)), float(np.max(model.input_kernel_.scale))
    tried = {r["regularization"] for r in model.fit_info_.selection if r["state_scale"] == sx and r["input_scale"] == sw}
    assert set(model.nystrom_.validation) == tried and len(tried) == 3
    assert model.regularization_ == model.nystrom_.regularization == min(model.nystrom_.validation,
                                                                          key=model.nystrom_.validation.get)
    # and fit_info_ reports that ridge, not the subsample search's (it differed: 1.98e-12 against 1.98e-6)
    assert model.fit_info_.regularization == model.nystrom_.regularization


def test_fit_info_reports_the_ridge_the_nystrom_fit_used(kn_pair, monkeypatch):
    """The full-data hold-out may pick another ridge than the subsample search (quadruple tank,
    m = 10^5: 1.85e-9 against 1.85e-6); fit_info_ must report the one used. Forced here."""
    _, data, _, _ = kn_pair
    real = nystrom._hold_out_beta

    def largest(*args, **kwargs):
        _, scores = real(*args, **kwargs)
        return max(scores), scores

    monkeypatch.setattr(nystrom, "_hold_out_beta", largest)
    model = KoopmanNemytskii(solver="nystrom", n_centers=60, scale_factors=(1.0, 4.0)).fit(data)
    subsample = min(model.fit_info_.selection, key=lambda r: r["loo_rmse"])["regularization"]
    assert model.nystrom_.regularization == max(model.nystrom_.validation) != subsample
    assert model.fit_info_.regularization == model.nystrom_.regularization
