"""Deprecated alias of :mod:`kncontrol.control`, kept for scripts written before the layered layout.

``from kncontrol.baselines import lqr, NonlinearMPC`` gives the same objects as
``from kncontrol.control import ...``, and each name read warns (a ``FutureWarning`` naming
``kncontrol.control``, through :func:`kncontrol._deprecation.deprecated_alias`).
"""
from __future__ import annotations

from kncontrol import control as _control
from kncontrol._deprecation import deprecated_alias

__all__ = list(_control.__all__)


def __getattr__(name):
    value = getattr(_control, name)
    deprecated_alias(f"kncontrol.baselines.{name}", f"kncontrol.control.{name}")
    return value


def __dir__():
    return __all__
