"""The two :class:`~kncontrol.protocols.ControllerStats` implementations: :class:`SolveStats` and :class:`LawStats`.

:class:`SolveStats` keeps a record dict per call (the MPCs, LQR, the peers); :class:`LawStats` keeps
counters (explicit laws, whose calls all succeed). Neither inherits from the other: both give
``to_dict()`` from their declared members through the result base.
"""
from __future__ import annotations

import math
import operator
from array import array
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from kncontrol._results import Result
from kncontrol._validation import check_bool

__all__ = ["LawStats", "SolveStats"]

#: the keys of both implementations' ``to_dict()`` before their own ones
_AGGREGATES = ("steps", "failures", "fallbacks", ("fallback_counts", "fallback_counts()"), "iterations")


def _new_record(step: int, time_s: float, iterations: int, success: bool, fallback, status: str, extra) -> dict:
    return {"step": step, "success": bool(success), "status": str(status), "iterations": int(iterations),
            "time_s": float(time_s), "fallback": fallback, **extra}


def _fallback_counts(records) -> dict:
    out: dict = {}
    for r in records:
        if r.get("fallback"):
            out[r["fallback"]] = out.get(r["fallback"], 0) + 1
    return out


@dataclass
class SolveStats(Result):
    """The :class:`~kncontrol.protocols.ControllerStats` of a controller that solves: a record dict per call.

    Parameters
    ----------
    records : list[dict], default=list()
        The per-call records, oldest first (one dict per call of :meth:`record`).

    Examples
    --------
    >>> s = SolveStats()
    >>> _ = s.record(time_s=2e-3, iterations=4)
    >>> _ = s.record(time_s=4e-3, iterations=9, success=False, fallback="shift", status="max_iter")
    >>> s.steps, s.failures, s.fallbacks, s.iterations, round(s.median_time_s, 6)
    (2, 1, 1, 13, 0.003)
    >>> print(s)
    2 steps, 1 failed solve, 1 fallback (shift: 1); time per step median 3 ms, max 4 ms; 13 iterations
    """

    records: list[dict] = field(default_factory=list)

    # to_dict(): the aggregates as plain numbers (times None before the first call)
    _dict_fields = (*_AGGREGATES, "median_time_s", "max_time_s")
    _none_if_nonfinite = ("median_time_s", "max_time_s")

    def record(self, *, time_s: float, iterations: int = 0, success: bool = True,
               fallback: str | None = None, status: str = "", **extra: Any) -> dict:
        """Append the record of one call and return it.

        Parameters
        ----------
        time_s : float
            Wall-clock seconds the call took.
        iterations : int, default=0
            Solver iterations of the call.
        success : bool, default=True
            Whether the call's solve succeeded.
        fallback : str or None, default=None
            The fallback used after a failed solve (``"shift"``, ``"lqr"``, ``"zero"``), or ``None``.
        status : str, default=""
            The solver's status message.
        **extra
            Further items stored in the record as given.
        """
        rec = _new_record(len(self.records), time_s, iterations, success, fallback, status, extra)
        self.records.append(rec)
        return rec

    def clear(self) -> None:
        """Forget every record (what ``controller.reset()`` calls)."""
        self.records.clear()

    def __len__(self) -> int:
        return len(self.records)

    def __iter__(self):
        return iter(self.records)

    def __getitem__(self, i):
        return self.records[i]

    def __bool__(self) -> bool:      # an empty record list is still a stats object
        return True

    @property
    def steps(self) -> int:
        """Number of calls recorded."""
        return len(self.records)

    @property
    def failures(self) -> int:
        """Calls whose solve failed (the action came from a fallback)."""
        return sum(1 for r in self.records if not r["success"])

    @property
    def fallbacks(self) -> int:
        """Calls answered by a fallback (shifted plan, LQR or zero action)."""
        return sum(1 for r in self.records if r.get("fallback"))

    @property
    def iterations(self) -> int:
        """Total solver iterations over all calls."""
        return int(sum(r["iterations"] for r in self.records))

    @property
    def times_s(self) -> np.ndarray:
        """Wall-clock seconds of each call."""
        return np.array([r["time_s"] for r in self.records], dtype=float)

    @property
    def median_time_s(self) -> float:
        """Median seconds per call (``nan`` before the first call)."""
        return float(np.median(self.times_s)) if self.records else math.nan

    @property
    def max_time_s(self) -> float:
        """Longest call in seconds (``nan`` before the first call)."""
        return float(np.max(self.times_s)) if self.records else math.nan

    def fallback_counts(self) -> dict:
        """How often each fallback answered: ``{"shift": 3, "lqr": 1}``."""
        return _fallback_counts(self.records)

    def __str__(self) -> str:
        if not self.records:
            return "0 steps"

        def ms(t):
            return f"{t * 1e3:.3g} ms"

        def plural(n, word):
            return f"{n} {word}" + ("" if n == 1 else "s")

        fb = self.fallback_counts()
        fb_text = f" ({', '.join(f'{k}: {v}' for k, v in sorted(fb.items()))})" if fb else ""
        return (f"{plural(self.steps, 'step')}, {plural(self.failures, 'failed solve')}, "
                f"{plural(self.fallbacks, 'fallback')}{fb_text}; time per step median "
                f"{ms(self.median_time_s)}, max {ms(self.max_time_s)}; {plural(self.iterations, 'iteration')}")


class LawStats(Result):
    """The :class:`~kncontrol.protocols.ControllerStats` of an explicit law, stored as counters.

    An explicit law has no solver: every call succeeds, with no iteration and no
    fallback. So its per-call record is known in advance except for the time it
    took, and this object keeps only the number of calls, the number of states of
    each batch call and — with ``record_times=True`` — each call's wall-clock
    seconds in a compact ``array('d')`` (8 bytes a call). The record dicts of the
    protocol are built when they are read.

    Why counters: a record dict per call (:meth:`ControllerStats.record`) costs
    more than the law itself on one state, a counter a small fraction of it, and
    timing adds two ``perf_counter`` calls and an append (timings:
    ``docs/performance.md``, "Controller evaluation"). Callers that need times measure them around
    the call anyway (:meth:`kncontrol.Plant.simulate` does), hence the default
    ``record_times=False``: then ``time_s`` is ``nan`` and :attr:`median_time_s` is ``nan``.

    Each record has the protocol's keys ``step``, ``success`` (True), ``status``
    (``""``), ``iterations`` (0), ``time_s``, ``fallback`` (None), and ``rows``:
    the number of states of the call (1 for one state). A record added through
    :meth:`record` is kept whole.

    Parameters
    ----------
    record_times : bool, default=False
        Keep each call's wall-clock seconds.

    Examples
    --------
    >>> s = LawStats()
    >>> s.count(); s.count(rows=100)
    >>> s.steps, s.failures, [r["rows"] for r in s], math.isnan(s[0]["time_s"])
    (2, 0, [1, 100], True)
    >>> print(s)
    2 calls (1 batch, 101 states), no failure; times not recorded
    >>> t = LawStats(record_times=True)
    >>> t.count(2e-6); t.count(4e-6)
    >>> round(t.median_time_s, 9), t.steps
    (3e-06, 2)
    """

    # to_dict(): the aggregates as plain numbers (times None when not recorded)
    _dict_fields = (*_AGGREGATES, "batch_calls", "states", "median_time_s", "max_time_s")
    _none_if_nonfinite = ("median_time_s", "max_time_s")

    def __init__(self, record_times: bool = False):
        # no dataclass __init__: ``records`` is built on demand (a property) here
        self._record_times = check_bool(record_times, "record_times")
        #: calls since the last :meth:`clear` (incremented by the law's fast path)
        self.calls = 0
        self._times = array("d")
        self._rows: dict[int, int] = {}
        self._custom: dict[int, dict] = {}

    @property
    def record_times(self) -> bool:
        """Whether each call's time is kept (fixed at construction)."""
        return self._record_times

    # ----------------------------------------------------------- recording
    def add_time(self, time_s: float) -> None:
        """Append the time of the call just counted (``record_times=True`` only).

        Parameters
        ----------
        time_s : float
            Wall-clock seconds of the call.
        """
        self._times.append(time_s)

    def count(self, time_s: float = math.nan, rows: int | None = None) -> None:
        """Count one call; ``rows`` is the batch size of a batch call; ``time_s`` is kept if timing.

        Parameters
        ----------
        time_s : float, default=nan
            Wall-clock seconds of the call (kept with ``record_times=True``).
        rows : int or None, default=None
            Batch size of a batch call; ``None`` for a call on one state.
        """
        if rows is not None:
            self._rows[self.calls] = int(rows)
        self.calls += 1
        if self._record_times:
            self._times.append(time_s)

    def record(self, *, time_s: float, iterations: int = 0, success: bool = True,
               fallback: str | None = None, status: str = "", **extra) -> dict:
        """Append a whole record (the protocol's method); kept as given.

        Parameters
        ----------
        time_s : float
            Wall-clock seconds the call took.
        iterations : int, default=0
            Solver iterations of the call.
        success : bool, default=True
            Whether the call succeeded.
        fallback : str or None, default=None
            The fallback used, or ``None``.
        status : str, default=""
            Status message.
        **extra
            Further items of the record.
        """
        rec = _new_record(self.calls, time_s, iterations, success, fallback, status, {"rows": 1, **extra})
        self._custom[self.calls] = rec
        self.count(float(time_s))
        return dict(rec)

    def clear(self) -> None:
        """Forget every call."""
        self.calls = 0
        del self._times[:]
        self._rows.clear()
        self._custom.clear()

    # ----------------------------------------------------- the record sequence
    def _record_at(self, j: int) -> dict:
        rec = self._custom.get(j)
        if rec is not None:
            return dict(rec)
        return {"step": j, "success": True, "status": "", "iterations": 0,
                "time_s": self._times[j] if self._record_times else math.nan, "fallback": None,
                "rows": self._rows.get(j, 1)}

    @property
    def records(self) -> list[dict]:
        """The per-call records (built now; changing them changes nothing here)."""
        return [self._record_at(j) for j in range(self.calls)]

    def __len__(self) -> int:
        return self.calls

    def __bool__(self) -> bool:      # no call yet is still a stats object
        return True

    def __iter__(self):
        return (self._record_at(j) for j in range(self.calls))

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self._record_at(j) for j in range(self.calls)[i]]
        j = operator.index(i)
        if j < 0:
            j += self.calls
        if not 0 <= j < self.calls:
            raise IndexError(f"stats index {i} out of range for {self.calls} calls")
        return self._record_at(j)

    # ------------------------------------------------------------ aggregates
    @property
    def steps(self) -> int:
        """Number of calls."""
        return self.calls

    @property
    def failures(self) -> int:
        return sum(1 for r in self._custom.values() if not r["success"])

    @property
    def fallbacks(self) -> int:
        return sum(1 for r in self._custom.values() if r.get("fallback"))

    @property
    def iterations(self) -> int:
        return int(sum(r["iterations"] for r in self._custom.values()))

    def fallback_counts(self) -> dict:
        """How often each fallback answered (only records added through :meth:`record` can have one)."""
        return _fallback_counts(self._custom.values())

    @property
    def batch_calls(self) -> int:
        """Calls on a batch of states."""
        return len(self._rows)

    @property
    def states(self) -> int:
        """States the law acted on, over every call."""
        return self.calls - len(self._rows) + sum(self._rows.values())

    @property
    def times_s(self) -> np.ndarray:
        """Seconds of each call (``nan`` for each if times are not recorded)."""
        if not self._record_times:
            return np.full(self.calls, math.nan)
        return np.frombuffer(self._times, dtype=float).copy()

    @property
    def median_time_s(self) -> float:
        """Median seconds per call (``nan`` before the first call or without ``record_times``)."""
        return float(np.median(self.times_s)) if self.calls and self._record_times else math.nan

    @property
    def max_time_s(self) -> float:
        """Longest call in seconds (``nan`` before the first call or without ``record_times``)."""
        return float(np.max(self.times_s)) if self.calls and self._record_times else math.nan

    def __str__(self) -> str:
        if not self.calls:
            return "0 calls"
        head = f"{self.calls} call{'s' if self.calls != 1 else ''}"
        if self.batch_calls:
            head += f" ({self.batch_calls} batch, {self.states} states)"
        fail = "no failure" if not self.failures else f"{self.failures} failed"
        if not self._record_times:
            return f"{head}, {fail}; times not recorded"
        return f"{head}, {fail}; time per call median {self.median_time_s * 1e6:.3g} µs, max {self.max_time_s * 1e6:.3g} µs"

    def __repr__(self) -> str:
        return f"LawStats(calls={self.calls}, record_times={self._record_times})"
