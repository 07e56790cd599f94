"""Tests of kncontrol.kernels (wendland, radial, product, serialisation) against independent references."""
from __future__ import annotations

import json

import casadi as ca
import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st

from kncontrol.kernels import (
    KernelBase,
    LinearRadialKernel,
    ProductKernel,
    RadialKernel,
    Wendland,
    kernel_from_dict,
    wendland_by_recursion,
)

R = np.linspace(0.0, 1.2, 241)


def reference_gram(X, Y, dim, k, scale):
    """Double loop over pairs with the recursion-based profile."""
    X, Y = np.atleast_2d(X), np.atleast_2d(Y)
    out = np.empty((len(X), len(Y)))
    for i, x in enumerate(X):
        for j, y in enumerate(Y):
            r = np.sqrt(np.sum(((x - y) / scale) ** 2))
            out[i, j] = wendland_by_recursion(dim, k, r)
    return out


# --------------------------------------------------------------------------- Wendland
@pytest.mark.parametrize("dim", range(1, 6))
@pytest.mark.parametrize("k", range(4))
def test_closed_form_matches_recursion(dim, k):
    np.testing.assert_allclose(Wendland(dim, k)(R), wendland_by_recursion(dim, k, R), rtol=0, atol=1e-13)


TABLE = {  # algorithms.md §1, for r < 1
    (1, 1): lambda r: (1 - r) ** 3 * (3 * r + 1),
    (2, 1): lambda r: (1 - r) ** 4 * (4 * r + 1),
    (2, 2): lambda r: (1 - r) ** 6 * (35 * r**2 + 18 * r + 3) / 3,
    (3, 2): lambda r: (1 - r) ** 6 * (35 * r**2 + 18 * r + 3) / 3,
    (4, 2): lambda r: (1 - r) ** 7 * (16 * r**2 + 7 * r + 1),
    (5, 2): lambda r: (1 - r) ** 7 * (16 * r**2 + 7 * r + 1),
    (1, 2): lambda r: (1 - r) ** 5 * (8 * r**2 + 5 * r + 1),
    (3, 0): lambda r: (1 - r) ** 2,
}


@pytest.mark.parametrize("dk", sorted(TABLE))
def test_table_values(dk):
    expected = np.where(R < 1, TABLE[dk](np.minimum(R, 1)), 0.0)
    np.testing.assert_allclose(Wendland(*dk)(R), expected, rtol=0, atol=1e-14)
    np.testing.assert_allclose(wendland_by_recursion(*dk, R), expected, rtol=0, atol=1e-14)


@pytest.mark.parametrize("dim,k,l,s", [(1, 0, 1, 1.0), (1, 1, 2, 2.0), (2, 2, 4, 3.5), (3, 2, 4, 4.0),
                                       (5, 3, 6, 6.0)])
def test_wendland_attributes(dim, k, l, s):
    phi = Wendland(dim, k)
    assert (phi.dim, phi.k, phi.l, phi.smoothness) == (dim, k, l, s)


@pytest.mark.parametrize("dim,k", [(1, 0), (2, 1), (3, 2), (4, 3)])
def test_support_and_normalisation(dim, k):
    phi = Wendland(dim, k)
    assert phi(0.0) == 1.0
    beyond = np.array([1.0, 1.0 + 1e-15, 1.5, 1e6])
    assert np.all(phi(beyond) == 0.0)
    assert np.all(phi(np.linspace(0, 1, 50, endpoint=False)) > 0)


@pytest.mark.parametrize("dim,k", [(1, 0), (1, 1), (2, 2), (3, 3), (5, 2)])
def test_derivative_matches_finite_differences_of_recursion(dim, k):
    r = np.linspace(0.01, 1.1, 60)
    r = r[np.abs(r - 1) > 1e-3]
    h = 1e-6
    fd = (wendland_by_recursion(dim, k, r + h) - wendland_by_recursion(dim, k, r - h)) / (2 * h)
    np.testing.assert_allclose(Wendland(dim, k).derivative(r), fd, rtol=0, atol=1e-7)
    expected_at_0 = -float(Wendland(dim, k).l) if k == 0 else 0.0
    assert Wendland(dim, k).derivative(0.0) == expected_at_0


def test_wendland_bad_arguments():
    with pytest.raises(ValueError, match="k must be in 0..3"):
        Wendland(2, 4)
    with pytest.raises(TypeError, match="k must be an integer"):
        Wendland(2, 1.5)
    with pytest.raises(ValueError, match="dim must be > 0"):
        Wendland(0, 1)
    with pytest.raises(ValueError, match="r must be >= 0"):
        Wendland(2, 1)([0.5, -0.1])
    with pytest.raises(ValueError, match="r must be finite"):
        Wendland(2, 1)([np.nan])


# --------------------------------------------------------------------------- radial Gram
def test_radial_gram_matches_reference():
    rng = np.random.default_rng(1)
    X, Y = rng.uniform(-1, 1, (7, 2)), rng.uniform(-1, 1, (5, 2))
    kern = RadialKernel(dim=2, k=2, scale=1.3)
    np.testing.assert_allclose(kern.gram(X, Y), reference_gram(X, Y, 2, 2, 1.3), rtol=0, atol=1e-14)
    np.testing.assert_allclose(kern(X, Y), kern.gram(X, Y), rtol=0, atol=0)
    np.testing.assert_array_equal(kern.diag(X), np.ones(7))


def test_anisotropic_scale_divides_each_coordinate():
    rng = np.random.default_rng(2)
    X = rng.uniform(-1, 1, (9, 3))
    scale = np.array([0.5, 2.0, 1.0])
    kern = RadialKernel(dim=3, k=1, scale=scale)
    np.testing.assert_allclose(kern.gram(X), reference_gram(X, X, 3, 1, scale), rtol=0, atol=1e-14)
    np.testing.assert_allclose(kern.gram(X), RadialKernel(dim=3, k=1).gram(X / scale), rtol=0, atol=1e-15)
    assert RadialKernel(k=1, scale=scale).dim == 3


def test_one_dimensional_input_and_inferred_dim():
    x = np.array([0.0, 0.4, 1.7])
    np.testing.assert_array_equal(RadialKernel(dim=1, k=1).gram(x), RadialKernel(dim=1, k=1).gram(x[:, None]))
    X = np.random.default_rng(3).uniform(size=(6, 3))
    unset = RadialKernel(k=2, scale=0.8)
    np.testing.assert_array_equal(unset.gram(X), RadialKernel(dim=3, k=2, scale=0.8).gram(X))
    assert unset.dim is None and unset.smoothness is None     # inference does not mutate
    assert unset.with_dim(3).smoothness == 4.0


def test_compact_support_exact_zeros():
    rng = np.random.default_rng(4)
    X = rng.uniform(-2, 2, (60, 2))
    scale = 1.1
    G = RadialKernel(dim=2, k=2, scale=scale).gram(X)
    dist = np.sqrt(((X[:, None, :] - X[None, :, :]) ** 2).sum(-1))
    assert np.all(G[dist >= scale] == 0.0)
    assert np.all(G[dist < scale] > 0.0)
    assert 0 < np.mean(G == 0) < 1


def test_dense_gram_is_exactly_symmetric():
    X = np.random.default_rng(5).normal(size=(40, 3))
    for kern in (RadialKernel(dim=3, k=3, scale=2.0), LinearRadialKernel(dim=3, k=1, scale=2.0)):
        G = kern.gram(X)
        np.testing.assert_array_equal(G, G.T)


@pytest.mark.parametrize("kern", [
    RadialKernel(dim=2, k=2, scale=0.7),
    RadialKernel(dim=2, k=0, scale=[0.5, 1.2]),
    LinearRadialKernel(dim=2, k=1, scale=0.9),
])
def test_sparse_gram_equals_dense(kern):
    rng = np.random.default_rng(6)
    X, Y = rng.uniform(-1, 1, (80, 2)), rng.uniform(-1, 1, (30, 2))
    X[0] = 0.0                                      # zero row of the linear–radial kernel
    for args in ((X,), (X, Y)):
        dense = kern.gram(*args)
        S = kern.gram(*args, sparse=True)
        assert isinstance(S, sp.csr_matrix)
        assert S.nnz == np.count_nonzero(dense)     # only true nonzeros are stored
        np.testing.assert_allclose(S.toarray(), dense, rtol=0, atol=1e-15)
    auto = kern.gram(X, sparse="auto")
    assert sp.issparse(auto) == (np.count_nonzero(kern.gram(X)) <= 0.25 * X.shape[0] ** 2)


def test_sparse_auto_returns_dense_when_dense():
    X = np.linspace(0, 1, 20)
    kern = RadialKernel(dim=1, k=1, scale=10.0)
    G = kern.gram(X, sparse="auto")
    assert isinstance(G, np.ndarray)
    np.testing.assert_allclose(G, kern.gram(X), rtol=0, atol=1e-15)


def test_blocked_dense_path_matches_sparse_path():
    rng = np.random.default_rng(7)
    X, Y = rng.uniform(-3, 3, (3000, 2)), rng.uniform(-3, 3, (1500, 2))   # several row blocks
    kern = RadialKernel(dim=2, k=2, scale=0.5)
    np.testing.assert_allclose(kern.gram(X, Y), kern.gram(X, Y, sparse=True).toarray(), rtol=0, atol=1e-15)
    np.testing.assert_allclose(kern.gram(X[:4], Y[:3]), reference_gram(X[:4], Y[:3], 2, 2, 0.5),
                               rtol=0, atol=1e-14)


@st.composite
def point_sets(draw):
    n = draw(st.integers(1, 25))
    dim = draw(st.integers(1, 4))
    seed = draw(st.integers(0, 2**32 - 1))
    spread = draw(st.floats(0.01, 10.0))
    rng = np.random.default_rng(seed)
    X = rng.normal(scale=spread, size=(n, dim))
    if n > 2 and draw(st.booleans()):
        X[1] = X[0]                                 # duplicate points
    return X, draw(st.integers(0, 3)), draw(st.floats(0.05, 20.0))


def assert_psd(G):
    np.testing.assert_array_equal(G, G.T)
    eig = np.linalg.eigvalsh(G)
    assert eig.min() >= -1e-10 * max(1.0, np.abs(eig).max())


@settings(max_examples=60, deadline=None)
@given(point_sets())
def test_gram_matrices_are_symmetric_psd(data):
    X, k, scale = data
    dim = X.shape[1]
    assert_psd(RadialKernel(dim=dim, k=k, scale=scale).gram(X))
    assert_psd(LinearRadialKernel(dim=dim, k=k, scale=scale).gram(X))
    if dim >= 2:
        prod = ProductKernel(LinearRadialKernel(dim=1, k=k, scale=scale),
                             RadialKernel(dim=dim - 1, k=max(k, 1), scale=scale), split=1)
        assert_psd(prod.gram(X))


# --------------------------------------------------------------------------- linear–radial
def test_linear_radial_gram():
    rng = np.random.default_rng(8)
    X, Y = rng.uniform(-1, 1, (10, 2)), rng.uniform(-1, 1, (6, 2))
    X[3] = 0.0
    radial = RadialKernel(dim=2, k=1, scale=0.9)
    kern = LinearRadialKernel(radial)
    expected = (X @ Y.T) * reference_gram(X, Y, 2, 1, 0.9)
    np.testing.assert_allclose(kern.gram(X, Y), expected, rtol=0, atol=1e-14)
    assert np.all(kern.gram(X, Y)[3] == 0.0) and np.all(kern.gram(X)[:, 3] == 0.0)
    np.testing.assert_allclose(kern.diag(X), np.sum(X**2, axis=1), rtol=1e-15)
    assert kern == LinearRadialKernel(dim=2, k=1, scale=0.9)
    assert (kern.dim, kern.k, kern.scale, kern.support_radius, kern.smoothness) == (2, 1, 0.9, 0.9, 2.5)


def test_with_scale_and_with_dim_return_copies():
    kern = LinearRadialKernel(k=2, scale=1.0)
    other = kern.with_scale([0.5, 2.0])
    assert other.dim == 2 and kern.dim is None and np.all(other.scale == [0.5, 2.0])
    assert kern.with_dim(4).dim == 4 and kern.dim is None
    assert RadialKernel(dim=2).with_scale(3.0).scale == 3.0


# --------------------------------------------------------------------------- product
def test_product_kernel_gram_and_sparse():
    rng = np.random.default_rng(9)
    Z, Z2 = rng.uniform(-1, 1, (50, 3)), rng.uniform(-1, 1, (20, 3))
    kx, kv = LinearRadialKernel(dim=2, k=1, scale=1.0), RadialKernel(dim=1, k=2, scale=0.4)
    kern = ProductKernel(kx, kv, split=2)
    expected = kx.gram(Z[:, :2], Z2[:, :2]) * kv.gram(Z[:, 2:], Z2[:, 2:])
    np.testing.assert_allclose(kern.gram(Z, Z2), expected, rtol=0, atol=0)
    S = kern.gram(Z, Z2, sparse=True)
    assert sp.isspmatrix_csr(S) and S.nnz == np.count_nonzero(expected)
    np.testing.assert_allclose(S.toarray(), expected, rtol=0, atol=1e-15)
    np.testing.assert_allclose(kern.diag(Z), np.sum(Z[:, :2] ** 2, axis=1), rtol=1e-15)
    assert kern.dim == 3


# --------------------------------------------------------------------------- CasADi
def _casadi_values(kern, points, centres, sym=ca.SX, symbolic_centres=False):
    dim = centres.shape[1]
    x = sym.sym("x", dim)
    if symbolic_centres:
        C = sym.sym("C", *centres.shape)
        f = ca.Function("f", [x, C], [kern.casadi(x, C)])
        return np.hstack([f(p, centres).full() for p in points]).T
    f = ca.Function("f", [x], [kern.casadi(x, centres)])
    return np.hstack([f(p).full() for p in points]).T


@pytest.mark.parametrize("dim", [1, 2, 3])
@pytest.mark.parametrize("k", range(4))
def test_casadi_matches_numpy(dim, k):
    rng = np.random.default_rng(10 + dim + 10 * k)
    scale = rng.uniform(0.5, 1.5, dim)
    centres = rng.uniform(-1, 1, (12, dim))
    points = np.vstack([centres[:3], rng.uniform(-1.5, 1.5, (15, dim))])   # includes x == c_j
    for kern in (RadialKernel(dim=dim, k=k, scale=scale), LinearRadialKernel(dim=dim, k=k, scale=0.9)):
        expected = kern.gram(points, centres)
        for sym in (ca.SX, ca.MX):
            got = _casadi_values(kern, points, centres, sym)
            np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)
        got = _casadi_values(kern, points, centres, ca.SX, symbolic_centres=True)
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)


def test_casadi_profile_across_the_branch_switch():
    r = np.concatenate([np.linspace(0, 1.3, 1301), [0.5 - 1e-12, 0.5, 0.5 + 1e-12, 1e-30]])
    r2 = ca.MX.sym("r2", r.size)
    for dim, k in [(1, 0), (2, 1), (3, 2), (5, 3), (8, 3)]:
        f = ca.Function("phi", [r2], [Wendland(dim, k).casadi(r2)])
        np.testing.assert_allclose(f(r**2).full().ravel(), Wendland(dim, k)(r), rtol=0, atol=1e-13)


def _numpy_kernel_row(kern, centres):
    return lambda x: kern.gram(np.asarray(x)[None, :], centres).ravel()


def _fd_gradient(f, x, h=1e-6):
    return np.array([(f(x + h * e) - f(x - h * e)) / (2 * h) for e in np.eye(len(x))]).T


def _fd_hessian(f, x, h=1e-5):
    n = len(x)
    H = np.empty((len(f(x)), n, n))
    for i, ei in enumerate(np.eye(n)):
        for j, ej in enumerate(np.eye(n)):
            H[:, i, j] = (f(x + h * ei + h * ej) - f(x + h * ei - h * ej)
                          - f(x - h * ei + h * ej) + f(x - h * ei - h * ej)) / (4 * h * h)
    return H


def _casadi_derivatives(kern, centres):
    dim = centres.shape[1]
    x = ca.SX.sym("x", dim)
    out = kern.casadi(x, centres)
    jac = ca.jacobian(out, x)
    hess = [ca.hessian(out[j], x)[0] for j in range(centres.shape[0])]
    return ca.Function("d", [x], [jac] + hess)


@pytest.mark.parametrize("kern", [
    RadialKernel(dim=2, k=1, scale=[0.8, 1.3]),
    RadialKernel(dim=2, k=2, scale=1.2),
    RadialKernel(dim=3, k=3, scale=1.5),
    LinearRadialKernel(dim=2, k=2, scale=1.1),
])
def test_casadi_gradient_and_hessian(kern):
    rng = np.random.default_rng(11)
    dim = kern.dim
    centres = rng.uniform(-0.5, 0.5, (3, dim))
    D = _casadi_derivatives(kern, centres)
    f = _numpy_kernel_row(kern, centres)
    # At a centre: finite, and equal to finite differences (the kernel is C^2 for k >= 1;
    # there the |x|^3 term makes the difference quotient accurate to O(h) only).
    for x in [centres[0], rng.uniform(-0.5, 0.5, dim), centres[1] + 0.3]:
        res = D(x)
        jac, hess = res[0].full(), np.stack([h.full() for h in res[1:]])
        assert np.all(np.isfinite(jac)) and np.all(np.isfinite(hess))
        np.testing.assert_allclose(jac, _fd_gradient(f, x), rtol=0, atol=1e-7)
        np.testing.assert_allclose(hess, _fd_hessian(f, x), rtol=0, atol=2e-4 * np.abs(hess).max())


def test_casadi_hessian_at_centre_is_exact():
    # phi(r) = 1 + a2 r^2 + O(r^3), so the Hessian at the centre is 2 a2 diag(1/s^2),
    # with a2 = -28/3 for (d, k) = (2, 2) from (1-r)^6 (35 r^2 + 18 r + 3) / 3.
    scale = np.array([0.7, 1.9])
    kern = RadialKernel(dim=2, k=2, scale=scale)
    c = np.array([[0.2, -0.3]])
    D = _casadi_derivatives(kern, c)
    jac, hess = D(c[0])
    np.testing.assert_array_equal(jac.full(), 0.0)
    np.testing.assert_allclose(hess.full(), np.diag(2 * (-28 / 3) / scale**2), rtol=1e-12)


@pytest.mark.parametrize("dim,k", [(1, 0), (2, 0), (1, 1), (2, 3)])
def test_casadi_derivatives_finite_at_centre_mx(dim, k):
    x = ca.MX.sym("x", dim)
    c = np.zeros((2, dim))
    c[1] = 0.3
    e = ca.sum1(LinearRadialKernel(dim=dim, k=k, scale=0.8).casadi(x, c) + RadialKernel(dim=dim, k=k).casadi(x, c))
    H, g = ca.hessian(e, x)
    vals = ca.Function("d", [x], [e, g, H])(np.zeros(dim))
    assert all(np.all(np.isfinite(v.full())) for v in vals)


def test_casadi_is_vectorised():
    # The graph must not grow with one scalar subgraph per centre: the MX graph
    # for 2000 centres is a handful of matrix operations.
    x = ca.MX.sym("x", 2)
    centres = np.random.default_rng(12).uniform(size=(2000, 2))
    f = ca.Function("f", [x], [RadialKernel(dim=2, k=2).casadi(x, centres)])
    assert f.n_nodes() < 200
    np.testing.assert_allclose(f([0.5, 0.5]).full().ravel(),
                               RadialKernel(dim=2, k=2).gram(centres, [[0.5, 0.5]]).ravel(), atol=1e-12)


def test_product_kernel_casadi():
    rng = np.random.default_rng(13)
    kern = ProductKernel(LinearRadialKernel(dim=2, k=1, scale=1.5), RadialKernel(dim=1, k=2, scale=0.8), split=2)
    C = rng.uniform(-1, 1, (9, 3))
    pts = np.vstack([C[:2], rng.uniform(-1, 1, (5, 3))])
    np.testing.assert_allclose(_casadi_values(kern, pts, C), kern.gram(pts, C), rtol=0, atol=1e-12)
    np.testing.assert_allclose(_casadi_values(kern, pts, C, ca.MX, True), kern.gram(pts, C), rtol=0, atol=1e-12)


# --------------------------------------------------------------------------- parameters
@pytest.mark.parametrize("kern", [
    RadialKernel(),
    RadialKernel(dim=3, k=0, scale=[0.1, 0.2, 0.3]),
    LinearRadialKernel(dim=2, k=1, scale=0.5),
    ProductKernel(LinearRadialKernel(dim=2), RadialKernel(dim=1, k=3, scale=2.0), split=2),
])
def test_params_round_trip_through_json(kern):
    params = json.loads(json.dumps(kern.to_dict()))
    rebuilt = kernel_from_dict(params)
    assert rebuilt == kern and repr(rebuilt) == repr(kern)
    assert type(kern).from_dict(params) == kern and KernelBase.from_dict(params) == kern
    assert not hasattr(kern, "get_params")     # serialisation is to_dict; get_params is the estimators' contract
    X = np.random.default_rng(14).uniform(size=(5, 3))
    X = X if kern.dim in (None, 3) else X[:, :kern.dim]
    np.testing.assert_array_equal(rebuilt.gram(X), kern.gram(X))


def test_repr():
    assert repr(RadialKernel(dim=2, k=1, scale=0.5)) == "RadialKernel(dim=2, k=1, scale=0.5)"
    assert repr(Wendland(3, 2)) == "Wendland(dim=3, k=2)"


# --------------------------------------------------------------------------- bad input
def test_bad_inputs():
    kern = RadialKernel(dim=2, k=1)
    with pytest.raises(ValueError, match=r"X has the wrong number of columns; expected 2 .* instead of 3 "
                                         r"\(shape \(4, 3\)\)"):
        kern.gram(np.zeros((4, 3)))
    with pytest.raises(ValueError, match=r"Y has the wrong number of columns; expected 2 as X \(shape \(4, 2\)\)"
                                         r" instead of 3 \(shape \(5, 3\)\)"):
        RadialKernel(k=1).gram(np.zeros((4, 2)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="X must be finite"):
        kern.gram([[0.0, np.nan]])
    with pytest.raises(ValueError, match="Y must be finite"):
        kern.gram(np.zeros((2, 2)), [[np.inf, 0.0]])
    with pytest.raises(ValueError, match=r"scale \(support radius\) must be finite and > 0; got -1.0"):
        RadialKernel(scale=-1)
    with pytest.raises(ValueError, match=r"got \[1.0, 0.0\]"):
        RadialKernel(dim=2, scale=[1.0, 0.0])
    with pytest.raises(ValueError, match="scale must have length dim=2; got length 3"):
        RadialKernel(dim=2, scale=[1.0, 1.0, 1.0])
    with pytest.raises(TypeError, match="scale must be a positive number"):
        RadialKernel(scale="wide")
    with pytest.raises(TypeError, match="sparse must be True, False or 'auto'"):
        kern.gram(np.zeros((2, 2)), sparse="yes")
    with pytest.raises(TypeError, match=r"unexpected keyword argument\(s\) \['sigma'\]"):
        LinearRadialKernel(sigma=1.0)
    with pytest.raises(TypeError, match="either radial or keyword"):
        LinearRadialKernel(RadialKernel(), k=1)
    with pytest.raises(ValueError, match=r"x must be a column of shape \(2, 1\); got shape \(3, 1\)"):
        kern.casadi(ca.SX.sym("x", 3), np.zeros((1, 2)))
    with pytest.raises(ValueError, match="centres has the wrong number of columns"):
        kern.casadi(ca.SX.sym("x", 2), np.zeros((4, 3)))
    with pytest.raises(ValueError, match=r"centres must have 2 columns .* got shape \(4, 3\)"):
        kern.casadi(ca.SX.sym("x", 2), ca.SX.sym("C", 4, 3))
    with pytest.raises(ValueError, match="first kernel has dim=2 but split=1"):
        ProductKernel(RadialKernel(dim=2), RadialKernel(dim=1), split=1)
    with pytest.raises(ValueError, match=r"Z must have more than split=2 columns; got shape \(3, 2\)"):
        ProductKernel(RadialKernel(), RadialKernel(), split=2).gram(np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"Z2 has the wrong number of columns; expected 3 as Z"):
        ProductKernel(RadialKernel(), RadialKernel(), split=2).gram(np.zeros((3, 3)), np.zeros((3, 4)))
    with pytest.raises(TypeError, match="second must be a kernel"):
        ProductKernel(RadialKernel(), "gauss", split=1)
    with pytest.raises(ValueError, match="unknown kernel type 'Gaussian'"):
        kernel_from_dict({"type": "Gaussian"})
    with pytest.raises(ValueError, match="missing the key 'radial'"):
        kernel_from_dict({"type": "LinearRadialKernel"})


def test_to_dict_holds_the_constructor_arguments():
    """The dicts written out by hand: what a JSON file of a kernel holds."""
    assert RadialKernel(dim=3, k=0, scale=[0.1, 0.2, 0.3]).to_dict() == {
        "type": "RadialKernel", "dim": 3, "k": 0, "scale": [0.1, 0.2, 0.3]}
    assert ProductKernel(LinearRadialKernel(dim=1, k=1, scale=2.0), RadialKernel(dim=2), split=1).to_dict() == {
        "type": "ProductKernel", "split": 1,
        "first": {"type": "LinearRadialKernel", "radial": {"type": "RadialKernel", "dim": 1, "k": 1, "scale": 2.0}},
        "second": {"type": "RadialKernel", "dim": 2, "k": 2, "scale": 1.0}}


def test_from_dict_errors_name_the_place():
    with pytest.raises(ValueError, match="kernel parameters describe a ProductKernel, not a RadialKernel"):
        RadialKernel.from_dict(ProductKernel(RadialKernel(dim=1), RadialKernel(dim=1), split=1).to_dict())
    with pytest.raises(ValueError, match="describe a RadialKernel, not a LinearRadialKernel"):
        LinearRadialKernel.from_dict(RadialKernel().to_dict())
    with pytest.raises(TypeError, match=r"kernel parameters\['first'\] must be a dict; got list"):
        kernel_from_dict({"type": "ProductKernel", "first": [1], "second": {}, "split": 1})
    with pytest.raises(ValueError, match=r"kernel parameters\['second'\]: unknown kernel type None"):
        ProductKernel.from_dict({"type": "ProductKernel", "first": RadialKernel().to_dict(), "second": {},
                                 "split": 1})
    with pytest.raises(TypeError, match=r"state kernel \(RadialKernel\) got unexpected keyword "
                                        r"argument\(s\) \['sigma'\]"):
        kernel_from_dict({"type": "RadialKernel", "sigma": 1.0}, name="state kernel")
    with pytest.raises(ValueError, match=r"k must be in 0..3 .*got 5"):
        RadialKernel.from_dict({"type": "RadialKernel", "k": 5})
