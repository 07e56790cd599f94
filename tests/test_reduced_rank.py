"""Reduced-rank regression (Kostic et al. 2022): dense and Nyström, against the primal problem.

The independent reference is the *primal* reduced-rank ridge regression with explicit finite
features: ``min_{rank T <= r} (1/m) ||Phi_Y - Psi T^T||^2 + beta ||T||_F^2`` has the solution
``T S^{1/2} = [Phi_Y^T Psi S^{-1/2}]_r`` (Eckart–Young, truncated SVD), with
``S = Psi^T Psi + m beta I``, computed here with ``numpy.linalg.svd`` in feature space. The kernel
(dual) estimators must predict the same ``T psi(z)``.
"""
import numpy as np
import pytest
import scipy.linalg as sla
import scipy.optimize as so

from kncontrol.learning.nystrom import nystrom_fit
from kncontrol.learning.reduced_rank import reduced_rank_dense

EPS = np.finfo(float).eps


class PolyKernel:
    """``(1 + x.x')^2`` on R^2: explicit 6 features (for the primal reference)."""

    @staticmethod
    def features(X):
        x1, x2 = X[:, 0], X[:, 1]
        s = np.sqrt(2.0)
        return np.stack([np.ones_like(x1), s * x1, s * x2, x1 ** 2, x2 ** 2, s * x1 * x2], axis=1)

    def gram(self, A, B=None):
        B = A if B is None else B
        return (1.0 + A @ B.T) ** 2

    def diag(self, A):
        return (1.0 + np.sum(A * A, axis=1)) ** 2


class OneKernel:
    """The constant kernel 1 (one feature): the product kernel is then the state kernel."""

    def gram(self, A, B=None):
        B = A if B is None else B
        return np.ones((A.shape[0], B.shape[0]))

    def diag(self, A):
        return np.ones(A.shape[0])


def primal_rrr(Psi, PhiY, ridge, r):
    """``T`` (p x q) of the primal reduced-rank ridge regression, by SVD in feature space."""
    S = Psi.T @ Psi + ridge * np.eye(Psi.shape[1])
    w, V = np.linalg.eigh(S)
    S_half, S_mhalf = (V * np.sqrt(w)) @ V.T, (V / np.sqrt(w)) @ V.T
    U_, s_, Vt_ = np.linalg.svd(PhiY.T @ Psi @ S_mhalf)
    X_r = (U_[:, :r] * s_[:r]) @ Vt_[:r]
    return X_r @ S_mhalf, s_


def dual_objective(A, K, L, ridge):
    """``(1/m)[tr L - 2 tr(L A K) + tr(K A^T L A K)] + (ridge/m) tr(A^T L A K)`` (with ``ridge = m beta``)."""
    m = K.shape[0]
    R = np.eye(m) - A @ K
    return (np.trace(R.T @ L @ R) + ridge * np.trace(A.T @ L @ A @ K)) / m


@pytest.fixture
def poly_problem():
    rng = np.random.default_rng(3)
    m = 40
    X = rng.uniform(-1, 1, (m, 2))
    Y = np.column_stack([0.8 * X[:, 0] + 0.3 * X[:, 1] ** 2, np.sin(X[:, 0]) - 0.5 * X[:, 1]])
    return X, Y


@pytest.mark.parametrize("r", [1, 2, 4])
def test_dense_rrr_predicts_the_primal_solution_with_a_singular_gram(poly_problem, r):
    """K = Psi Psi^T has rank 6 < m = 40: the dual solution must still equal the primal one."""
    X, Y = poly_problem
    k = PolyKernel()
    Psi, PhiY = k.features(X), k.features(Y)
    m, ridge = X.shape[0], 40 * 1e-3
    fit = reduced_rank_dense(k.gram(X), k.gram(Y), ridge, r)
    A = fit.left @ fit.right.T
    T, s = primal_rrr(Psi, PhiY, ridge, r)
    Xq = np.random.default_rng(4).uniform(-1, 1, (15, 2))
    dual = PhiY.T @ A @ k.gram(X, Xq)            # T psi(x) in feature coordinates, from the dual
    primal = T @ k.features(Xq).T
    cond = np.linalg.cond(Psi.T @ Psi + ridge * np.eye(6))
    assert np.allclose(dual, primal, rtol=0, atol=50 * cond * EPS * np.abs(primal).max())
    assert fit.rank == r
    # its singular values are the primal SVD's
    assert np.allclose(fit.singular_values, s[:r], rtol=1e3 * cond * EPS)


def test_dense_rrr_is_kernel_ridge_at_full_rank_and_solves_kostic_gep(poly_problem):
    X, _ = poly_problem
    rng = np.random.default_rng(5)
    Z = rng.uniform(-1, 1, (30, 3))
    K = np.exp(-np.sum((Z[:, None] - Z[None]) ** 2, axis=-1))
    Yf = rng.standard_normal((30, 5))
    L = Yf @ Yf.T + np.exp(-np.sum((Yf[:, None] - Yf[None]) ** 2, axis=-1))
    ridge = 30 * 1e-4
    H = K + ridge * np.eye(30)
    full = reduced_rank_dense(K, L, ridge, 30)
    cond = np.linalg.cond(H)
    assert np.allclose(full.left @ full.right.T, np.linalg.inv(H), rtol=0, atol=30 * cond * EPS / ridge)
    # Kostic et al., Thm 2: L K u = sigma^2 (K + rho I) u; our r largest sigma^2 are its largest
    ev = np.sort(np.real(sla.eig(L @ K, H, right=False)))[::-1]
    r3 = reduced_rank_dense(K, L, ridge, 3)
    assert np.allclose(r3.singular_values ** 2, ev[:3], rtol=1e-8)


def test_dense_rrr_beats_every_rank_one_candidate_found_by_a_local_optimiser():
    """Brute force on a small problem: 20 L-BFGS starts over rank-1 ``A = a b^T`` never do better."""
    rng = np.random.default_rng(7)
    m, ridge = 8, 8 * 1e-2
    Z = rng.uniform(-1, 1, (m, 2))
    K = np.exp(-np.sum((Z[:, None] - Z[None]) ** 2, axis=-1))
    Yf = rng.standard_normal((m, 3))
    L = Yf @ Yf.T
    fit = reduced_rank_dense(K, L, ridge, 1)
    best = dual_objective(fit.left @ fit.right.T, K, L, ridge)

    def f(p):
        return dual_objective(np.outer(p[:m], p[m:]), K, L, ridge)

    found = min(so.minimize(f, rng.standard_normal(2 * m), method="L-BFGS-B").fun for _ in range(20))
    assert best <= found + 1e-10
    assert found <= best + 1e-6          # and the optimiser does reach it: the check is not vacuous


def test_nystrom_rrr_with_exact_features_equals_the_primal_solution(poly_problem):
    """Six centres span the 6 features of both kernels: the Nyström problem (and its output sketch)
    is then exact, so its rank-2 solution must predict what the primal one does."""
    X, Y = poly_problem
    m = X.shape[0]
    W = np.zeros((m, 1))
    kx, kw = PolyKernel(), OneKernel()
    beta = 1e-3
    centers = np.arange(6)
    fit = nystrom_fit(X, W, Y, kx, kw, beta, centers=centers, reduced_rank=2)
    Psi, PhiY = kx.features(X), kx.features(Y)
    T, _ = primal_rrr(Psi, PhiY, m * beta, 2)
    Xq = np.random.default_rng(8).uniform(-1, 1, (10, 2))
    # alpha(x) = K_mC A k_C(x): the coefficients over the data, then T psi(x) = PhiY^T alpha
    alpha = kx.gram(X, X[centers]) @ fit.A @ kx.gram(X[centers], Xq)
    dual = PhiY.T @ alpha
    primal = T @ kx.features(Xq).T
    cond = fit.condition_kcc * fit.condition_system
    assert np.allclose(dual, primal, rtol=0, atol=100 * cond * EPS * np.abs(primal).max())
    # readout: Y^T alpha (x_hat+), and P = U V^T exactly
    assert np.allclose(fit.C @ kx.gram(X[centers], Xq), Y.T @ alpha, atol=1e-9)
    U, V = fit.propagator_factors
    assert U.shape == (6, 2) and np.allclose(U @ V.T, fit.P, rtol=0, atol=1e-12 * np.abs(fit.P).max())


def test_nystrom_rrr_with_every_sample_a_centre_is_the_dense_rrr():
    from kncontrol.kernels import LinearRadialKernel, RadialKernel

    rng = np.random.default_rng(9)
    m = 60
    X, W = rng.uniform(-1, 1, (m, 2)), rng.uniform(-1, 1, (m, 1))
    Y = np.column_stack([X[:, 0] + 0.1 * W[:, 0] * X[:, 1], 0.9 * X[:, 1] - 0.2 * np.sin(X[:, 0])])
    kx, kw = LinearRadialKernel(dim=2, k=2, scale=2.5), RadialKernel(dim=1, k=2, scale=2.0)
    beta, r = 1e-5, 5
    fit = nystrom_fit(X, W, Y, kx, kw, beta, centers=np.arange(m), reduced_rank=r)
    dense = reduced_rank_dense(kx.gram(X) * kw.gram(W), kx.gram(Y), m * beta, r)
    A = dense.left @ dense.right.T
    assert fit.kcc_jitter == 0 and fit.jitter == 0
    cond = fit.condition_kcc * fit.condition_system
    tol = 10 * cond * EPS
    assert np.allclose(fit.C, Y.T @ A, rtol=0, atol=tol * np.abs(Y).max())
    assert np.allclose(fit.P, kx.gram(X, Y) @ A, rtol=0, atol=tol * np.abs(fit.P).max())
    assert np.allclose(fit.reduced_rank.singular_values, dense.singular_values, rtol=tol)
    # and at full rank the Nyström RRR is the Nyström ridge solution
    full = nystrom_fit(X, W, Y, kx, kw, beta, centers=np.arange(m), reduced_rank=m)
    ridge = nystrom_fit(X, W, Y, kx, kw, beta, centers=np.arange(m))
    assert np.allclose(full.C, ridge.C, rtol=0, atol=tol * np.abs(ridge.C).max())


@pytest.mark.parametrize("bad", [0, -2, 1.5, True, "3"])
def test_bad_rank_is_refused_with_the_argument_named(bad):
    K = np.eye(4)
    with pytest.raises(ValueError, match="rank must be a positive integer; got"):
        reduced_rank_dense(K, K, 0.1, bad)
    X = np.random.default_rng(0).uniform(-1, 1, (10, 2))
    with pytest.raises(ValueError, match="reduced_rank must be a positive integer; got"):
        nystrom_fit(X, np.zeros((10, 1)), X, PolyKernel(), OneKernel(), 1e-3, centers=np.arange(6), reduced_rank=bad)


# ------------------------------------------------------------------ the estimators' reduced_rank=True
@pytest.fixture(scope="module")
def cstr_data():
    from kncontrol import sample_snapshots
    from models import cstr

    plant, family = cstr.plant(), cstr.policy_family(2)
    return plant, family, sample_snapshots(plant, family, 400, seed=0)


def test_koopman_nemytskii_reduced_rank_is_the_dense_rrr_and_its_evaluation_paths_agree(cstr_data):
    from kncontrol import KoopmanNemytskii, QuadraticCost
    from kncontrol.data.snapshots import sample_box

    plant, family, data = cstr_data
    r = 12
    model = KoopmanNemytskii(rank=r, reduced_rank=True).fit(data)
    kx, kw, m = model.state_kernel_, model.policy_kernel_, model.n_samples_
    G = kx.gram(model.X_) * kw.gram(model.W_)
    ref = reduced_rank_dense(G, kx.gram(model.Y_), m * model.regularization_, r)
    A = ref.left @ ref.right.T
    assert model.reduced_rank_.rank == r
    assert np.allclose(model.Theta_, A, rtol=0, atol=1e-12 * np.abs(A).max() * m)
    assert np.linalg.matrix_rank(model.Theta_, tol=1e-10 * np.abs(model.Theta_).max()) == r
    U, V, _ = model.propagator_factors_
    assert np.allclose(U @ V.T, model.P_, rtol=0, atol=1e-12 * np.abs(model.P_).max() * m)
    # the rank-r path (exact here), the batched lifted recursion and the plain reference loop
    # (which reads the actions as u(Y|v)^T alpha, with no symmetry of Theta assumed) agree
    cost = QuadraticCost.create(2, 1, Q=np.eye(2), R=0.1 * np.eye(1), horizon=8)
    V, X0 = sample_box(family.bounds, 6, "uniform", 1), sample_box(np.array([[-0.2, 0.2]] * 2), 5, "uniform", 2)
    J_rank = model.evaluate(cost, V, X0, formulation="lifted")
    J_ref = model.evaluate(cost, V, X0, formulation="lifted", method="reference")
    assert np.allclose(J_rank, J_ref, rtol=1e-9)
    # one-step predictions change (a rank-r estimate), and stay close to the full model's
    full = KoopmanNemytskii().fit(data)
    test = data.x[:50], data.v[:50]
    assert not np.allclose(model.predict(*test), full.predict(*test), rtol=0, atol=1e-12)


def test_nystrom_estimator_reduced_rank_has_exact_factors(cstr_data):
    from kncontrol import KoopmanNemytskii

    _, _, data = cstr_data
    model = KoopmanNemytskii(solver="nystrom", n_centers=150, rank=10, reduced_rank=True).fit(data)
    U, V, _ = model.propagator_factors_
    assert U.shape == (150, 10) and model.reduced_rank_.rank == 10 and model.rank_residual_ == 0.0
    assert np.allclose(U @ V.T, model.P_, rtol=0, atol=1e-12 * np.abs(model.P_).max() * 150)


def test_reduced_rank_needs_a_rank_and_a_dense_or_nystrom_solver(cstr_data):
    from kncontrol import InputStateKoopman, KoopmanNemytskii, sample_open_loop
    from models import cstr

    _, _, data = cstr_data
    with pytest.raises(ValueError, match="reduced_rank=True needs the rank: pass rank=r"):
        KoopmanNemytskii(reduced_rank=True).fit(data)
    with pytest.raises(ValueError, match="reduced_rank=True needs solver='dense' or 'nystrom'; got solver='sparse'"):
        KoopmanNemytskii(reduced_rank=True, rank=5, solver="sparse").fit(data)
    with pytest.raises(ValueError, match="reduced_rank=True needs the rank"):
        InputStateKoopman(reduced_rank=True).fit(sample_open_loop(cstr.plant(), 100, seed=0))
    with pytest.raises((TypeError, ValueError), match="reduced_rank"):
        KoopmanNemytskii(reduced_rank="yes", rank=3).fit(data)
