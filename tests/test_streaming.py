"""The streamed Nyström fit (issue 25): a reduction over the chunks of lazy snapshots, in process or on dask,
equal to the in-memory fit up to the rounding of another summation order (bound derived in tolerances.py)."""
from __future__ import annotations

import warnings

import numpy as np
import pytest
import scipy.linalg as sla

pytest.importorskip("zarr")
distributed = pytest.importorskip("distributed")

from kncontrol import KoopmanNemytskii, sample_snapshots  # noqa: E402
from kncontrol.learning import nystrom as ny  # noqa: E402
from kncontrol.learning import streaming  # noqa: E402
from models import cstr  # noqa: E402
from tolerances import nystrom_summation_bounds  # noqa: E402

M, N = 60, 3000
BETAS = (1e-9, 1e-7, 1e-5)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    p, f = cstr.plant(), cstr.policy_family(2)
    folder = tmp_path_factory.mktemp("stream")
    s = sample_snapshots(p, f, N, seed=3)
    lazy = sample_snapshots(p, f, N, seed=3, out=folder / "odd", chunk=700)          # not a multiple of a block
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = KoopmanNemytskii(solver="nystrom", n_centers=M, scales="sparsity").fit(s)
    return s, lazy, f, model.state_kernel_, model.input_kernel_, folder


def _readouts(fit):
    """``[C; readouts^T]``: every column the solve gives from ``B = Phi^T [Y, g(Y)]``."""
    return fit.C if fit.readouts is None else np.vstack([fit.C, fit.readouts.T])


def _bounds(fit, X, W, V, Y, kx, kw):
    Phi = sla.solve_triangular(fit.kcc_factor, kx.gram(fit.centers_x, X) * kw.gram(fit.centers_w, W), lower=True)
    return nystrom_summation_bounds(Phi, V, kx.gram(fit.centers_x, Y), fit.kcc_factor, fit.system_factor,
                                    fit.regularization, _readouts(fit), fit.P)


def test_the_streamed_pass_equals_the_in_memory_one_within_the_derived_bound(data):
    s, lazy, f, kx, kw, folder = data
    basis = streaming.FamilyBasis(f)
    V = np.hstack([s.y, basis(s.y)])
    # a fixed ridge where S is well conditioned (cond(S) ~ 30), so that the worst-case bound is sharp enough
    # to catch a lost or doubled chunk (a relative change of about 1 / 5)
    mem = ny.nystrom_fit(s.x, s.v, s.y, kx, kw, 1e-3, n_centers=M, seed=0, observables=basis(s.y))
    st = streaming.nystrom_fit_chunks(lazy.x, lazy.v, lazy.y, kx, kw, 1e-3, n_centers=M, seed=0, observables=basis)
    np.testing.assert_array_equal(st.center_indices, mem.center_indices)
    assert st.timings["chunks"] == 5 and st.timings["workers"] == 1
    b = _bounds(mem, s.x, s.v, V, s.y, kx, kw)
    assert b["margin"] < 1e-6                        # S is far from singular within that rounding
    assert b["C"] < 1e-5 * np.linalg.norm(_readouts(mem)) and b["P"] < 1e-4 * np.linalg.norm(mem.P)
    dC, dP = np.linalg.norm(_readouts(st) - _readouts(mem)), np.linalg.norm(st.P - mem.P)
    assert 0 < dC <= b["C"] and dP <= b["P"], (dC, b["C"], dP, b["P"])


def test_the_streamed_hold_out_chooses_the_in_memory_ridge(data):
    s, lazy, f, kx, kw, folder = data
    basis = streaming.FamilyBasis(f)
    mem = ny.nystrom_fit(s.x, s.v, s.y, kx, kw, 1e-7, n_centers=M, seed=0, observables=basis(s.y), betas=BETAS)
    st = streaming.nystrom_fit_chunks(lazy.x, lazy.v, lazy.y, kx, kw, 1e-7, n_centers=M, seed=0,
                                      observables=basis, betas=BETAS)
    # the seeded hold-out rows are the in-memory fit's, and so is the ridge they choose
    assert st.regularization == mem.regularization and set(st.validation) == set(mem.validation)
    # chunks a multiple of the pass's block: the same blocks in the same order, bit for bit
    rows = ny.rows_per_block(M, ny.BLOCK_ELEMENTS)
    aligned = sample_snapshots(cstr.plant(), f, N, seed=3, out=folder / "aligned", chunk=rows)
    same = streaming.nystrom_fit_chunks(aligned.x, aligned.v, aligned.y, kx, kw, 1e-7, n_centers=M, seed=0,
                                        observables=basis, betas=BETAS)
    assert same.regularization == mem.regularization
    np.testing.assert_array_equal(_readouts(same), _readouts(mem))
    np.testing.assert_array_equal(same.P, mem.P)


def test_a_lazy_fit_on_a_local_cluster_equals_the_in_memory_fit(data):
    s, lazy, f, _, _, _ = data
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        # the sparsity rule's scales (on the seeded distance pairs) and a fixed ridge where the bound is sharp
        est = KoopmanNemytskii(solver="nystrom", n_centers=M, regularization=1e-3, scales="sparsity")
        mem = est.fit(s)
        with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                                      dashboard_address=None) as cluster:
            on = KoopmanNemytskii(**est.get_params()).fit(lazy, dask=cluster.scheduler_address)
            with distributed.Client(cluster):              # the active client, without dask=
                active = KoopmanNemytskii(**est.get_params()).fit(lazy)
    assert on.nystrom_.timings["workers"] == 2 == active.nystrom_.timings["workers"]
    fi, fo = mem.fit_info_, on.fit_info_
    assert (fo.state_scale, fo.input_scale, fo.regularization) == (fi.state_scale, fi.input_scale, fi.regularization)
    np.testing.assert_array_equal(on.center_indices_, mem.center_indices_)
    assert on.data_hash_ == mem.data_hash_ and on.n_samples_ == mem.n_samples_
    b = _bounds(mem.nystrom_, s.x, s.v, np.hstack([s.y, streaming.FamilyBasis(f)(s.y)]), s.y,
                mem.state_kernel_, mem.input_kernel_)
    for model in (on, active):
        assert np.linalg.norm(_readouts(model.nystrom_) - _readouts(mem.nystrom_)) <= b["C"]
        assert np.linalg.norm(model.P_ - mem.P_) <= b["P"]
    # the one-step prediction reads C over the centres: within the bound times |k_C(x, v)|
    x, v = s.x[:5], s.v[:5]
    kc = np.linalg.norm(mem.estimate_.features(x, v), axis=1)
    assert np.all(np.linalg.norm(on.predict(x, v) - mem.predict(x, v), axis=1) <= b["C"] * kc)


def test_lazy_fits_refuse_what_they_cannot_do(data):
    s, lazy, _, _, _, _ = data
    with pytest.raises(ValueError, match="dask= runs the pass over lazy snapshots"):
        KoopmanNemytskii(solver="nystrom", n_centers=M).fit(s, dask="tcp://127.0.0.1:1")
    with pytest.raises(ValueError, match=r"lazy snapshots \(a zarr store\) and dask= need solver in \['nystrom'\]"):
        KoopmanNemytskii(solver="dense", scales="sparsity").fit(lazy)
    with pytest.raises(TypeError, match="dask must be a scheduler address"):
        KoopmanNemytskii(solver="nystrom", n_centers=M, scales="sparsity").fit(lazy, dask=42)
    with pytest.raises(ValueError, match="use reduced_rank=True"):
        KoopmanNemytskii(solver="nystrom", n_centers=M, rank=10, scales="sparsity").fit(lazy)
