"""Alias of :mod:`kncontrol.control`, kept for scripts written before the layered layout.

``from kncontrol.baselines import lqr, NonlinearMPC`` gives the same objects as
``from kncontrol.control import ...``.
"""
from __future__ import annotations

from kncontrol import control as _control
from kncontrol.control import lqr, lqr_gain  # noqa: F401

__all__ = list(_control.__all__)


def __getattr__(name):
    return getattr(_control, name)


def __dir__():
    return __all__
