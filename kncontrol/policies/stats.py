"""Call statistics of an explicit law, kept as counters (:class:`LawStats`)."""
from __future__ import annotations

import math
import operator
from array import array

import numpy as np

from kncontrol._validation import check_bool
from kncontrol.protocols import ControllerStats

__all__ = ["LawStats"]


class LawStats(ControllerStats):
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
    >>> round(t.median_time_s, 9), t.to_dict()["steps"]
    (3e-06, 2)
    """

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
        rec = {"step": self.calls, "success": bool(success), "status": str(status),
               "iterations": int(iterations), "time_s": float(time_s), "fallback": fallback,
               "rows": 1, **extra}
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
        out: dict = {}
        for r in self._custom.values():
            if r.get("fallback"):
                out[r["fallback"]] = out.get(r["fallback"], 0) + 1
        return out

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

    def to_dict(self) -> dict:
        """The aggregates as plain numbers (JSON-ready: times are ``None`` when not recorded)."""
        timed = bool(self.calls) and self._record_times
        return {"steps": self.steps, "failures": self.failures, "fallbacks": self.fallbacks,
                "fallback_counts": self.fallback_counts(), "iterations": self.iterations,
                "batch_calls": len(self._rows), "states": self.calls - len(self._rows) + sum(self._rows.values()),
                "median_time_s": self.median_time_s if timed else None,
                "max_time_s": self.max_time_s if timed else None}

    def __str__(self) -> str:
        if not self.calls:
            return "0 calls"
        d = self.to_dict()
        head = f"{self.calls} call{'s' if self.calls != 1 else ''}"
        if d["batch_calls"]:
            head += f" ({d['batch_calls']} batch, {d['states']} states)"
        fail = "no failure" if not d["failures"] else f"{d['failures']} failed"
        if not self._record_times:
            return f"{head}, {fail}; times not recorded"
        return f"{head}, {fail}; time per call median {self.median_time_s * 1e6:.3g} µs, max {self.max_time_s * 1e6:.3g} µs"

    def __repr__(self) -> str:
        return f"LawStats(calls={self.calls}, record_times={self._record_times})"
