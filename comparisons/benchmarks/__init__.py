"""Benchmarks: each times kncontrol against a reference in the same run and prints the ratio."""
import time

import numpy as np


def median_time(fn, repeats: int):
    """``(median wall time of repeats calls, last result)``: machines here are noisy."""
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), out
