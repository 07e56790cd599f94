"""Tests of kncontrol.kernels.scales against brute-force references."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from kncontrol.kernels import LinearRadialKernel, RadialKernel
from kncontrol.kernels.scales import (
    kernel_ridge_loo_residuals,
    loo_scale_search,
    pairwise_distance_quantile,
    scale_for_sparsity,
    sparsity,
)


def all_pair_distances(X):
    X = np.asarray(X, dtype=float).reshape(len(X), -1)
    i, j = np.triu_indices(len(X), k=1)
    return np.linalg.norm(X[i] - X[j], axis=1)


# --------------------------------------------------------------------------- quantiles
def test_pairwise_distance_quantile_exact():
    X = np.random.default_rng(0).normal(size=(60, 3))
    d = all_pair_distances(X)
    for q in (0.0, 0.1, 0.5, 0.93, 1.0):
        assert pairwise_distance_quantile(X, q) == pytest.approx(np.quantile(d, q), rel=1e-14)
    w = np.array([0.5, 2.0, 1.0])
    assert pairwise_distance_quantile(X, 0.3, scale_weights=w) == pytest.approx(
        np.quantile(all_pair_distances(X / w), 0.3), rel=1e-14)
    assert pairwise_distance_quantile(X, 0.3, scale_weights=2.0) == pytest.approx(
        np.quantile(d, 0.3) / 2, rel=1e-14)


def test_pairwise_distance_quantile_subsampled_is_deterministic_and_close():
    X = np.random.default_rng(1).uniform(size=(1200, 2))      # 719 400 pairs > max_pairs
    exact = np.quantile(all_pair_distances(X), 0.4)
    a = pairwise_distance_quantile(X, 0.4, max_pairs=50_000, seed=3)
    assert a == pairwise_distance_quantile(X, 0.4, max_pairs=50_000, seed=3)
    assert a != pairwise_distance_quantile(X, 0.4, max_pairs=50_000, seed=4)
    assert a == pytest.approx(exact, rel=0.01)


# --------------------------------------------------------------------------- sparsity rule
@pytest.mark.parametrize("target", [0.2, 0.5, 0.8])
@pytest.mark.parametrize("max_pairs", [200_000, 20_000])
def test_scale_for_sparsity_hits_target(target, max_pairs):
    X = np.random.default_rng(2).uniform(-1, 1, size=(500, 2))
    s = scale_for_sparsity(X, target=target, max_pairs=max_pairs)
    G = RadialKernel(dim=2, k=2, scale=s).gram(X, sparse=True)
    assert abs(sparsity(G, off_diagonal=True) - target) < 0.01
    assert abs(sparsity(G) - target) < 0.01
    # The rule is a property of the radius alone: the linear–radial kernel has the same
    # zeros (plus any from x . x' = 0, which uniform points do not produce).
    assert sparsity(LinearRadialKernel(dim=2, k=1, scale=s).gram(X)) == pytest.approx(sparsity(G), abs=1e-12)


def test_scale_for_sparsity_per_dimension():
    rng = np.random.default_rng(3)
    X = np.column_stack([rng.uniform(0, 1, 500), rng.uniform(-100, 100, 500), np.full(500, 7.0)])
    s = scale_for_sparsity(X, target=0.4, per_dimension=True)
    assert s.shape == (3,)
    ranges = np.ptp(X, axis=0)
    np.testing.assert_allclose(s[:2] / s[0], ranges[:2] / ranges[0], rtol=1e-12)
    assert s[2] == pytest.approx(s[0] / ranges[0])            # a constant coordinate gets range 1
    G = RadialKernel(dim=3, k=1, scale=s).gram(X)
    assert abs(sparsity(G, off_diagonal=True) - 0.4) < 0.01


@pytest.mark.parametrize("target", [0.0, 1.0, -0.2, 1.5])
def test_scale_for_sparsity_rejects_bad_target(target):
    with pytest.raises(ValueError, match=r"target \(share of zero entries\) must be in \(0, 1\)"):
        scale_for_sparsity(np.zeros((4, 2)), target=target)


def test_quantile_bad_inputs():
    with pytest.raises(ValueError, match="at least 2 points"):
        pairwise_distance_quantile([[1.0, 2.0]], 0.5)
    with pytest.raises(ValueError, match=r"q must be in \[0, 1\]; got 1.5"):
        pairwise_distance_quantile(np.zeros((3, 1)), 1.5)
    with pytest.raises(ValueError, match=r"scale_weights must be a scalar or have shape \(2,\)"):
        pairwise_distance_quantile(np.zeros((3, 2)), 0.5, scale_weights=[1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="scale_weights must be finite and > 0"):
        pairwise_distance_quantile(np.zeros((3, 2)), 0.5, scale_weights=[1.0, 0.0])
    with pytest.raises(ValueError, match="X must be finite"):
        pairwise_distance_quantile([0.0, np.nan, 1.0], 0.5)
    with pytest.raises(ValueError, match="coincide"):
        scale_for_sparsity(np.zeros((5, 2)), target=0.5)


def test_sparsity_counts_exact_zeros():
    G = np.array([[1.0, 0.0, 2.0], [0.0, 3.0, 0.0], [2.0, 0.0, 0.0]])
    assert sparsity(G) == 5 / 9
    assert sparsity(G, off_diagonal=True) == 4 / 6
    S = sp.csr_matrix(G)
    S.data[0] = 0.0                                  # an explicitly stored zero still counts as zero
    assert sparsity(S) == 6 / 9 and sparsity(S, off_diagonal=True) == 4 / 6
    assert sparsity(sp.csr_matrix(G)) == 5 / 9
    with pytest.raises(ValueError, match="G must be a 2-D matrix"):
        sparsity(np.zeros(3))


# --------------------------------------------------------------------------- leave-one-out
def brute_force_loo(G, Y, ridge):
    n = len(G)
    out = np.empty_like(Y)
    for i in range(n):
        keep = np.arange(n) != i
        alpha = np.linalg.solve(G[np.ix_(keep, keep)] + ridge * np.eye(n - 1), Y[keep])
        out[i] = Y[i] - G[i, keep] @ alpha
    return out


@pytest.mark.parametrize("ridge", [1e-3, 0.5])
def test_loo_residuals_match_refits(ridge):
    rng = np.random.default_rng(4)
    X = rng.uniform(-1, 1, (25, 2))
    Y = np.column_stack([np.sin(3 * X[:, 0]), X[:, 0] * X[:, 1]]) + 0.01 * rng.normal(size=(25, 2))
    G = RadialKernel(dim=2, k=2, scale=1.2).gram(X)
    got = kernel_ridge_loo_residuals(G, Y, ridge)
    ref = brute_force_loo(G, Y, ridge)
    np.testing.assert_allclose(got, ref, rtol=1e-8, atol=1e-8 * np.abs(ref).max())
    one = kernel_ridge_loo_residuals(sp.csr_matrix(G), Y[:, 0], ridge)
    assert one.shape == (25,)
    np.testing.assert_allclose(one, ref[:, 0], rtol=1e-8, atol=1e-8 * np.abs(ref).max())


def test_loo_residuals_without_ridge_and_jitter_fallback():
    X = np.linspace(0, 1, 8)
    G = RadialKernel(dim=1, k=1, scale=0.6).gram(X)
    Y = np.cos(4 * X)
    np.testing.assert_allclose(kernel_ridge_loo_residuals(G, Y, 0.0), brute_force_loo(G, Y, 0.0), rtol=1e-8)
    Xdup = np.concatenate([X, X[:1]])                      # duplicate point: singular G
    Gdup = RadialKernel(dim=1, k=1, scale=0.6).gram(Xdup)
    with pytest.warns(RuntimeWarning, match="added jitter"):
        res = kernel_ridge_loo_residuals(Gdup, np.cos(4 * Xdup), 0.0)
    assert np.all(np.isfinite(res))


def test_loo_bad_inputs():
    G = np.eye(3)
    with pytest.raises(ValueError, match=r"G must be a square matrix; got shape \(3, 2\)"):
        kernel_ridge_loo_residuals(np.zeros((3, 2)), np.zeros(3), 1.0)
    with pytest.raises(ValueError, match=r"Y must have one row per row of G; G has shape \(3, 3\), Y has shape \(4,\)"):
        kernel_ridge_loo_residuals(G, np.zeros(4), 1.0)
    with pytest.raises(ValueError, match="ridge must be >= 0; got -1.0"):
        kernel_ridge_loo_residuals(G, np.zeros(3), -1.0)
    with pytest.raises(ValueError, match="G must be symmetric"):
        kernel_ridge_loo_residuals(np.triu(np.ones((3, 3))), np.zeros(3), 1.0)
    with pytest.raises(ValueError, match="Y must be finite"):
        kernel_ridge_loo_residuals(G, [0.0, np.nan, 1.0], 1.0)


def test_loo_scale_search_scores_and_choice():
    rng = np.random.default_rng(5)
    X = rng.uniform(-1, 1, (60, 1))
    Y = np.sin(4 * X) + 0.05 * rng.normal(size=(60, 1))
    candidates = [0.01, 0.3, 1.0, 3.0, 30.0]
    ridge = 1e-3

    def make_gram(s):
        return RadialKernel(dim=1, k=2, scale=s).gram(X)

    best, scores = loo_scale_search(make_gram, Y, ridge, candidates)
    expected = [np.sqrt(np.mean(brute_force_loo(make_gram(s), Y, ridge) ** 2)) for s in candidates]
    np.testing.assert_allclose(scores, expected, rtol=1e-8)
    assert best == candidates[int(np.argmin(expected))]
    assert scores[0] > 0.5 and scores.min() < 0.1            # no neighbour within the support: predicts 0


def test_loo_scale_search_bad_inputs():
    with pytest.raises(ValueError, match="at least one scale"):
        loo_scale_search(lambda s: np.eye(2), np.zeros(2), 1.0, [])
    with pytest.raises(ValueError, match=r"candidates must be finite and > 0; got \[1.0, -2.0\]"):
        loo_scale_search(lambda s: np.eye(2), np.zeros(2), 1.0, [1.0, -2.0])
    with pytest.raises(TypeError, match="make_gram must be callable"):
        loo_scale_search(np.eye(2), np.zeros(2), 1.0, [1.0])
