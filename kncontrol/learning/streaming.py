r"""The Nyström fit over lazy snapshots: its pass over the data as a reduction over row chunks.

:func:`nystrom_fit_chunks` is :func:`~kncontrol.learning.nystrom.nystrom_fit` for dask arrays (from
:meth:`~kncontrol.Snapshots.open` of a zarr store). What needs few rows reads only those: the centres'
candidate pool and the pivoted Cholesky, the scale search's subsample and the sparsity rule's distance
pairs are the seeded rows the in-memory fit uses, gathered from the store. What needs every row, the
accumulators

.. math:: F = \Phi^\top\Phi, \quad B = \Phi^\top [Y, g(Y)], \quad Q = G_{X_C Y}\Phi,
          \quad Q_Y = G_{Y_C Y}\Phi \ (\text{reduced rank}),

(``F`` and ``B`` of the seeded hold-out rows kept apart) and then the hold-out's squared errors, is a sum
over row chunks: each chunk's share is computed by
:func:`~kncontrol.learning.nystrom.accumulate_blocks`, the in-memory pass's own loop, from zero, and the
shares are added. The result is the in-memory fit's up to the rounding of that other summation order.

Where the reduction runs (``fit(..., dask=...)``): ``None`` uses the active ``distributed.Client`` if
there is one, else runs in this process one chunk at a time (then the shares are added into one running
sum, in the in-memory fit's order when the chunk size is a multiple of its block); a scheduler address
connects a ``Client`` for the fit; a ``Client`` is used as given. On a cluster, chunk ``k`` goes to worker
``k mod P``, which adds it into its own running sum, and the ``P`` sums are added at the end: the
communication is ``P`` partial sums of about ``8 (3 + [Q_Y]) M^2`` bytes, whatever ``m``.
"""
from __future__ import annotations

import contextlib
import dataclasses
import time

import numpy as np

from kncontrol.learning import nystrom as ny
from kncontrol.learning.reduced_rank import check_rank

__all__ = ["FamilyBasis", "usable_rows", "distance_quantile", "client_for", "nystrom_fit_chunks", "add_partials"]


class FamilyBasis:
    """``g(Y) = Psi(Y)`` of a family linear in its parameters, flattened to ``(n, n_a n_p)``; picklable.

    A :class:`~kncontrol.PolicyFamily` holds CasADi expressions, which do not pickle; this holds its
    :meth:`~kncontrol.PolicyFamily.to_dict` and rebuilds the family once per process.
    """

    def __init__(self, family):
        self.spec, self.family = family.to_dict(), family

    def __getstate__(self):
        return {"spec": self.spec}

    def __setstate__(self, state):
        self.spec, self.family = state["spec"], None

    def __call__(self, Y: np.ndarray) -> np.ndarray:
        if self.family is None:
            from kncontrol.policies.family import PolicyFamily

            self.family = PolicyFamily.from_dict(self.spec)
        return self.family.basis_values(Y).reshape(Y.shape[0], -1)


def usable_rows(X, W, Y, names, drop_origin: bool):
    """``(X, W, Y, n_dropped)``: the lazy rows checked (finite, spread) in one scan, origin rows dropped."""
    import dask
    import dask.array as da

    keep = da.linalg.norm(X, axis=1) > 1e-14
    arrays = (X, W, Y)
    stats = dask.compute(*[(~da.isfinite(a)).sum() for a in arrays], *[a.min(axis=0) for a in arrays],
                         *[a.max(axis=0) for a in arrays], keep.sum(), scheduler="sync")
    for k, nm in enumerate(names):
        if stats[k]:
            raise ValueError(f"{nm} must be finite; it contains {int(stats[k])} NaN or inf entries")
        with np.errstate(over="ignore", invalid="ignore"):
            span = stats[6 + k] - stats[3 + k]
            if not np.isfinite(np.sqrt(np.sum(span ** 2))):
                raise ValueError(f"{nm} spans {float(np.max(span)):.3g} in one coordinate: its pairwise distances "
                                 "overflow float64; rescale the data")
    n_drop = int(X.shape[0] - stats[9]) if drop_origin else 0
    if n_drop:
        # kappa(0, .) = 0: those rows carry no information (as in the in-memory fit)
        X, W, Y = (a[keep] for a in arrays)
        for a in (X, W, Y):
            a.compute_chunk_sizes()
    return X, W, Y, n_drop


def distance_quantile(X, q: float, weights=None, max_pairs: int = 200_000, seed: int = 0) -> float:
    """:func:`~kncontrol.kernels.scales.pairwise_distance_quantile` of lazy rows: the same pairs, gathered."""
    from kncontrol.kernels.scales import pair_distances, pairwise_distance_quantile, sampled_pairs

    n = X.shape[0]
    if n * (n - 1) // 2 <= max_pairs:
        return pairwise_distance_quantile(ny.take_rows((X,), slice(None))[0], q, weights, max_pairs, seed)
    i, j = sampled_pairs(n, max_pairs, seed)
    rows, inv = np.unique(np.concatenate([i, j]), return_inverse=True)
    Z = ny.take_rows((X,), rows)[0]
    if weights is not None:
        Z = Z / np.asarray(weights, dtype=float)
    return float(np.quantile(pair_distances(Z[inv[:i.size]], Z[inv[i.size:]]), q))


@contextlib.contextmanager
def client_for(spec):
    """The ``distributed.Client`` of ``fit(..., dask=spec)``, or ``None`` (in process)."""
    if spec is None:
        try:
            from distributed import default_client

            client = default_client()
        except (ImportError, ValueError):
            client = None
        yield client
        return
    try:
        from distributed import Client
    except ImportError as exc:
        raise ImportError("dask= needs dask.distributed: pip install 'kncontrol[dask]'") from exc
    if isinstance(spec, str):
        client = Client(spec)
        try:
            yield client
        finally:
            client.close()
        return
    if not isinstance(spec, Client):
        raise TypeError(f"dask must be a scheduler address (str) or a distributed.Client; got {type(spec).__name__}")
    yield spec


def add_partials(a: dict, b: dict) -> dict:
    """The sum of two chunks' shares of the pass (``a`` is updated and returned)."""
    for part in (0, 1):
        a["F"][part] += b["F"][part]
        a["B"][part] += b["B"][part]
    a["Q"] += b["Q"]
    if a["QY"] is not None:
        a["QY"] += b["QY"]
    for k in ("tr_g", "tr_phi", "n_zero"):
        a[k] += b[k]
    for k in ("chunk_s", "chunk_cpu_s"):
        a[k] = a.get(k, []) + b.get(k, [])
    return a


def _chunk_share(X, W, Y, held, consts) -> dict:
    """One chunk's share of the pass, from zero (runs on a worker)."""
    t, c = time.perf_counter(), time.process_time()
    kx, kw, L, XC, WC, YC, basis, q, reduced, rows = consts
    V = Y if basis is None else np.hstack([Y, basis(Y)])
    acc = ny.accumulate_blocks(ny.new_accumulators(XC.shape[0], q, reduced), kx, kw, L, XC, WC, YC, X, W, V, Y,
                               held, rows)
    acc["chunk_s"], acc["chunk_cpu_s"] = [time.perf_counter() - t], [time.process_time() - c]
    return acc


def _chunk_squares(X, W, Y, held, consts, Cs, n_grid) -> np.ndarray:
    kx, kw, L, XC, WC, _, _, _, _, rows = consts
    return ny.held_out_squares(Cs, n_grid, L, kx, kw, XC, WC, X[held], W[held], Y[held], rows)


def _bounds(X):
    return np.cumsum((0,) + tuple(int(c) for c in X.chunks[0]))


def _reduce_local(X, W, Y, held, consts) -> dict:
    """In process: one chunk in memory at a time, added into one running sum."""
    import dask

    kx, kw, L, XC, WC, YC, basis, q, reduced, rows = consts
    acc = ny.new_accumulators(XC.shape[0], q, reduced)
    acc["chunk_s"], acc["chunk_cpu_s"] = [], []
    b = _bounds(X)
    for s, e in zip(b[:-1], b[1:]):
        t, c = time.perf_counter(), time.process_time()
        Xc, Wc, Yc = dask.compute(X[s:e], W[s:e], Y[s:e], scheduler="sync")
        V = Yc if basis is None else np.hstack([Yc, basis(Yc)])
        ny.accumulate_blocks(acc, kx, kw, L, XC, WC, YC, Xc, Wc, V, Yc, held[s:e], rows)
        acc["chunk_s"].append(time.perf_counter() - t)
        acc["chunk_cpu_s"].append(time.process_time() - c)
    return acc


def _reduce_cluster(client, X, W, Y, held, consts) -> dict:
    """On a cluster: chunk k on worker k mod P, added into that worker's running sum; then the P sums."""
    workers = sorted(client.scheduler_info()["workers"])
    c = client.scatter(consts, broadcast=True)
    sums = {}
    b = _bounds(X)
    for k, (s, e) in enumerate(zip(b[:-1], b[1:])):
        w = [workers[k % len(workers)]]
        fx, fw, fy = client.compute([X.blocks[k], W.blocks[k], Y.blocks[k]], workers=w)
        share = client.submit(_chunk_share, fx, fw, fy, held[s:e], c, workers=w, pure=False)
        sums[w[0]] = share if w[0] not in sums else client.submit(add_partials, sums[w[0]], share, workers=w,
                                                                  pure=False)
    parts = list(sums.values())
    while len(parts) > 1:                     # pairwise: log2(P) rounds
        parts = [client.submit(add_partials, parts[i], parts[i + 1], pure=False) if i + 1 < len(parts)
                 else parts[i] for i in range(0, len(parts), 2)]
    return parts[0].result()


def _squares(client, X, W, Y, held, consts, Cs, n_grid) -> np.ndarray:
    import dask

    b = _bounds(X)
    spans = [(s, e) for s, e in zip(b[:-1], b[1:]) if held[s:e].any()]
    if client is None:
        total = np.zeros(n_grid)
        for s, e in spans:
            Xc, Wc, Yc = dask.compute(X[s:e], W[s:e], Y[s:e], scheduler="sync")
            total += _chunk_squares(Xc, Wc, Yc, held[s:e], consts, Cs, n_grid)
        return total
    c, fc = client.scatter([consts, Cs], broadcast=True)
    futures = []
    for s, e in spans:
        k = int(np.searchsorted(b, s, side="right") - 1)
        fx, fw, fy = client.compute([X.blocks[k], W.blocks[k], Y.blocks[k]])
        futures.append(client.submit(_chunk_squares, fx, fw, fy, held[s:e], c, fc, n_grid, pure=False))
    return np.sum(client.gather(futures), axis=0)


def nystrom_fit_chunks(X, W, Y, kx, kw, beta: float, *, n_centers: int, seed: int = 0, method: str = "greedy",
                       n_candidates: int | None = None, observables=None, betas=None, validation_fraction: float = 0.1,
                       reduced_rank: int | None = None, executor=None,
                       block_elements: int = ny.BLOCK_ELEMENTS) -> ny.NystromFit:
    """:func:`~kncontrol.learning.nystrom.nystrom_fit` of lazy rows ``X, W, Y`` (dask arrays chunked alike).

    ``observables`` is a function ``Y_chunk -> g(Y_chunk)`` (e.g. :class:`FamilyBasis`), evaluated chunk
    by chunk; ``executor`` is ``fit``'s ``dask=`` (:func:`client_for`). ``timings`` gains ``chunks``,
    ``chunk_s_median`` and ``chunk_cpu_s_median`` (one chunk's share of the pass: wall and CPU seconds, on
    one core), ``partial_mb`` (one share's size) and ``workers``.
    """
    t0 = time.perf_counter()
    m = X.shape[0]
    rr = None if reduced_rank is None else check_rank(reduced_rank, m, "reduced_rank")
    idx, method, p_res = ny.choose_centers(X, W, kx, kw, n_centers, method, None, n_candidates, seed)
    t1 = time.perf_counter()
    XC, WC, YC = ny.take_rows((X, W, Y), idx)
    L, kcc_jitter, cond_kcc = ny.centre_factor(kx, kw, XC, WC)
    grid, held = ny.held_out_rows(m, betas, validation_fraction, seed)
    n_y = Y.shape[1]
    q = n_y + (0 if observables is None else observables(YC[:1]).shape[1])
    consts = (kx, kw, L, XC, WC, YC, observables, q, rr is not None, ny.rows_per_block(idx.size, block_elements))
    validation = {}
    with client_for(executor) as client:
        acc = _reduce_local(X, W, Y, held, consts) if client is None else _reduce_cluster(client, X, W, Y, held,
                                                                                           consts)
        n_workers = 1 if client is None else len(client.scheduler_info()["workers"])
        if held.any():
            F0 = np.tril(acc["F"][0]) + np.tril(acc["F"][0], -1).T
            Cs = ny.hold_out_coefficients(F0, acc["B"][0][:, :n_y], m - int(held.sum()), grid)
            beta, validation = ny.ridge_scores(grid, _squares(client, X, W, Y, held, consts, Cs, len(grid)),
                                               int(held.sum()))
        elif grid is not None:
            beta = grid[0]
    t2 = time.perf_counter()
    fit = ny.solve_system(acc, beta, L, kx, YC, rr, n_y=n_y, has_observables=observables is not None,
                          centers=(XC, WC, idx), m=m, method=method, p_res=p_res, kcc=(kcc_jitter, cond_kcc),
                          validation=validation, times=(t0, t1, t2))
    share_mb = sum(a.nbytes for a in acc["F"] + acc["B"] + [acc["Q"]] + ([] if acc["QY"] is None else [acc["QY"]]))
    extra = {"chunks": float(len(acc["chunk_s"])), "chunk_s_median": float(np.median(acc["chunk_s"])),
             "chunk_cpu_s_median": float(np.median(acc["chunk_cpu_s"])),
             "partial_mb": share_mb / 2.0 ** 20, "workers": float(n_workers)}
    return dataclasses.replace(fit, timings={**fit.timings, **extra})
