"""Shared plumbing of the study commands: output folders, JSON, run logs."""
from __future__ import annotations

import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from kncontrol._io import atomic_write, jsonable


def prepare_out(out) -> Path:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    return out



def write_json(path, data) -> Path:
    """Write JSON atomically (:func:`comparisons.cache.atomic_write`): no half-written results, no temporary left."""
    text = json.dumps(jsonable(data), indent=2) + "\n"      # serialised first: a bad value writes nothing
    return atomic_write(path, lambda fh: fh.write(text))


def environment() -> dict:
    """Versions and machine, for run logs."""
    import casadi
    import scipy

    from kncontrol import __version__

    info = {"kncontrol": __version__, "python": sys.version.split()[0], "numpy": np.__version__,
            "scipy": scipy.__version__, "casadi": casadi.__version__, "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
            "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    from importlib.metadata import PackageNotFoundError, version

    for dist in ("control", "do-mpc", "osqp", "matplotlib", "tqdm"):
        try:  # metadata only: importing do-mpc would print warnings
            info[dist] = version(dist)
        except PackageNotFoundError:
            info[dist] = None
    return info


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
