"""The solvers of the kernel-EDMD estimators, chosen once per fit.

Each solver is a pure fit function ``problem -> Estimate`` (:mod:`.dense`, :mod:`.nystrom`,
:mod:`.sparse`), with its own scale and ridge selection; :func:`fit` picks it by name, and nothing
outside this package asks which solver a model was fitted with: the estimate answers for itself
(:mod:`.base`).
"""
from __future__ import annotations

from typing import NamedTuple

from kncontrol.learning import nystrom as _nystrom
from kncontrol.learning.solvers.base import Estimate, Problem, PropagatorEstimate, Selection
from kncontrol.learning.solvers.dense import DenseEstimate, fit_dense
from kncontrol.learning.solvers.nystrom import NystromEstimate, fit_nystrom
from kncontrol.learning.solvers.sparse import SparseEstimate, fit_sparse

__all__ = ["SOLVERS", "Estimate", "PropagatorEstimate", "DenseEstimate", "NystromEstimate", "SparseEstimate",
           "Problem", "Selection", "resolve", "check_options", "fit"]

#: the ``solver`` options of the kernel-EDMD estimators
SOLVERS = _nystrom.SOLVERS


class _Solver(NamedTuple):
    fit: object
    reduced_rank: bool
    streams: bool          # fits lazy data (a reduction over their chunks)


_TABLE = {"dense": _Solver(fit_dense, True, False), "nystrom": _Solver(fit_nystrom, True, True),
          "sparse": _Solver(fit_sparse, False, False)}


def resolve(solver: str, m: int) -> str:
    """The solver for ``m`` samples: ``"auto"`` is Nyström above ``AUTO_NYSTROM_ABOVE`` samples, else dense."""
    if solver != "auto":
        return solver
    return "nystrom" if m > _nystrom.AUTO_NYSTROM_ABOVE else "dense"


def check_options(name: str, options: dict, owner: str) -> None:
    """Refuse an option the solver ``name`` does not offer (``reduced_rank`` needs ``rank`` and a solver
    that forms the propagator)."""
    if not options["reduced_rank"]:
        return
    if options["rank"] is None:
        raise ValueError(f"{owner}: reduced_rank=True needs the rank: pass rank=r (a positive "
                         "integer); got rank=None")
    if not _TABLE[name].reduced_rank:
        raise ValueError(f"{owner}: reduced_rank=True needs solver='dense' or 'nystrom'; got "
                         f"solver={name!r} (its factorisation is of the full sparse Gram)")


def fit(name: str, problem: Problem) -> Estimate:
    """The estimate of solver ``name`` (``"dense"``, ``"nystrom"`` or ``"sparse"``) for ``problem``.

    Lazy data (:meth:`~kncontrol.Snapshots.open`) and ``dask=`` need a solver that streams (``"nystrom"``).
    """
    if (problem.lazy or problem.executor is not None) and not _TABLE[name].streams:
        streaming = [k for k, v in _TABLE.items() if v.streams]
        raise ValueError(f"{problem.owner}: lazy snapshots (a zarr store) and dask= need solver in {streaming}, "
                         f"which streams over the data's chunks; got solver={name!r}"
                         + ("" if problem.lazy else " with in-memory snapshots"))
    if problem.executor is not None and not problem.lazy:
        raise ValueError(f"{problem.owner}: dask= runs the pass over lazy snapshots (Snapshots.open of a zarr "
                         f"store); got in-memory snapshots and dask={problem.executor!r}")
    return _TABLE[name].fit(problem)
