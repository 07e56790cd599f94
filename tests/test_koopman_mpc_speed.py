"""The Koopman MPC's fast paths return exactly what the plain code they replaced returns.

``LiftedOCP.linearize`` reuses its scratch buffers between calls and reads the kernel columns
as contiguous rows; ``CondensedSQP`` computes its eigenvalue floor once. The forward pass is
checked bit for bit (``np.array_equal``) against the code it replaced, kept here verbatim as the
reference, and its states also against the model's own rollout (an independent computation,
to rounding).
"""
import numpy as np
import pytest

from kncontrol import InputStateKoopman, QuadraticCost, sample_open_loop
from kncontrol.control.koopman_mpc import KoopmanMPC
from kncontrol.control.koopman_ocp import LiftedOCP, action_derivatives
from kncontrol.kernels import LinearRadialKernel, RadialKernel
from models import cstr


@pytest.fixture(scope="module", params=["linear-radial", "radial"])
def model(request):
    data = sample_open_loop(cstr.plant(), 200, method="sobol", seed=0)
    sk = LinearRadialKernel(k=2, scale=0.6) if request.param == "linear-radial" else RadialKernel(k=2, scale=0.6)
    return InputStateKoopman(state_kernel=sk, action_kernel=RadialKernel(k=2, scale=2.0), scales="fixed",
                             regularization=1e-6).fit(data)


def cost(horizon):
    return QuadraticCost.create(2, 1, Q=1.0, R=1.0, Qf=3.0, horizon=horizon, discount=0.9)


# ------------------------------------------------------------- reference (the replaced code)
def linearize_reference(pb, x0, U):
    """``LiftedOCP.linearize`` (Gauss-Newton) before the fast path: fresh buffers, strided columns."""
    mdl, N, na, m, nx = pb.model, pb.N, pb.na, pb.m, pb.nx
    K, dK = action_derivatives(mdl, U)
    X = np.empty((N + 1, nx))
    X[0] = x0
    Bm = np.empty((m, N))
    Gx = np.zeros((N, nx, pb.n_var))
    M = np.empty((m, 1 + pb.n_var), order="F")
    R = np.empty((m, 1 + pb.n_var), order="F")
    R[:, 0] = mdl.state_kernel_.gram(mdl.X_, x0[None])[:, 0]
    for t in range(N):
        k = t * na
        cols = 1 + k + na
        Bm[:, t] = R[:, 0]
        np.multiply(R[:, :1 + k], K[:, t, None], out=M[:, :1 + k])
        np.multiply(dK[:, t, :], R[:, :1], out=M[:, 1 + k:cols])
        out = pb.C @ M[:, :cols]
        X[t + 1] = out[:, 0]
        Gx[t, :, :k + na] = out[:, 1:]
        if t < N - 1:
            np.matmul(pb.P, M[:, :cols], out=R[:, :cols])
    J = pb._objective(x0, X, U)
    g = np.concatenate([2.0 * pb.Wa[t] @ U[t] for t in range(N)])
    for t in range(N):
        g += Gx[t].T @ (2.0 * pb.Wx[t + 1] @ X[t + 1])
    return J, X, Bm, Gx, g, pb._condensed_gn(Gx)


# ------------------------------------------------------------------------------------ tests
def test_linearize_with_reused_buffers_equals_the_plain_forward_pass_bit_for_bit(model):
    N = 8
    pb = LiftedOCP(model, cost(N), N)
    rng = np.random.default_rng(3)
    cases = [(rng.uniform(-0.25, 0.25, 2), rng.uniform(-1.0, 1.0, (N, 1))) for _ in range(4)]
    first = [pb.linearize(x0, U) for x0, U in cases]
    again = [pb.linearize(x0, U) for x0, U in reversed(cases)][::-1]   # buffers now hold other data
    for (x0, U), a, b in zip(cases, first, again):
        J, X, Bm, Gx, g, H = linearize_reference(pb, x0, U)
        for tr, g_, H_ in (a, b):
            assert tr.J == J
            for got, want in ((tr.X, X), (tr.B, Bm), (tr.jac, Gx), (g_, g), (H_, H)):
                assert got.shape == want.shape and np.array_equal(got, want)
        # and the states are the model's own lifted rollout (to rounding: a different product order)
        np.testing.assert_allclose(a[0].X, model.rollout(x0, U)[0], rtol=1e-9, atol=1e-12)
    # the returned arrays are the caller's: a later call does not overwrite them
    assert not np.shares_memory(first[0][0].B, first[1][0].B)
    assert not np.shares_memory(first[0][0].jac, first[1][0].jac)


def test_linearize_exact_hessian_is_unchanged_by_the_layout_of_b(model):
    """The exact Hessian reads ``tr.B`` column by column: the row-major store must give the same numbers."""
    N = 6
    pb = LiftedOCP(model, cost(N), N)
    x0, U = np.array([0.15, -0.2]), np.random.default_rng(4).uniform(-0.8, 0.8, (N, 1))
    tr, g, H = pb.linearize(x0, U, "exact")
    _, _, Bm, _, g_ref, H_gn = linearize_reference(pb, x0, U)
    assert np.array_equal(g, g_ref) and np.array_equal(tr.B, Bm)
    # exact = Gauss-Newton + the second-order terms, which FD of the gradient confirms
    h = 1e-5
    fd = np.stack([(pb.linearize(x0, U + h * e[:, None])[1] - pb.linearize(x0, U - h * e[:, None])[1]) / (2 * h)
                   for e in np.eye(N)], 1)
    np.testing.assert_allclose(H, fd, atol=1e-6 * max(1.0, np.abs(H).max()))
    assert not np.allclose(H, H_gn)


def test_sqp_floor_is_the_smallest_eigenvalue_of_the_action_weights(model):
    R = np.array([[2.0]])
    c = QuadraticCost.create(2, 1, Q=1.0, R=R, Qf=3.0, horizon=5, discount=0.8)
    mpc = KoopmanMPC(model, c)
    # Wa[t] = 0.8^t R: the smallest is the last stage's, 2 * 0.8^4
    assert mpc.engine.floor == pytest.approx(2.0 * 0.8 ** 4, rel=1e-14)
    assert mpc.engine.floor == min(float(np.linalg.eigvalsh(w)[0]) for w in mpc.engine.problem.Wa)
