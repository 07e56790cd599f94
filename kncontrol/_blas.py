"""Limiting BLAS threads for a block of work (threadpoolctl), shared by the pools and the MPC solvers."""
from __future__ import annotations

import contextlib

_CONTROLLER = None


def blas_threads(n):
    """Context limiting BLAS to ``n`` threads and restoring them afterwards.

    ``None``: unchanged (also when threadpoolctl is missing). threadpoolctl only
    sees the BLAS libraries loaded when its controller is made, so scipy's own
    OpenBLAS (used by the Cholesky factorisations) is loaded first: otherwise
    a fresh worker's first task would run its fits on every core.
    """
    global _CONTROLLER
    if n is None:
        return contextlib.nullcontext()
    if _CONTROLLER is None:
        try:
            from threadpoolctl import ThreadpoolController
        except ImportError:  # pragma: no cover - threadpoolctl is a dependency
            _CONTROLLER = False
        else:
            import scipy.linalg  # noqa: F401

            _CONTROLLER = ThreadpoolController()
    if _CONTROLLER is False:  # pragma: no cover
        return contextlib.nullcontext()
    return _CONTROLLER.limit(limits=int(n), user_api="blas")
