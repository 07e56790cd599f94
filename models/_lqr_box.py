"""The default law family of a plant regulated about the origin: a box of gains around its LQR gain.

Shared by the four-state plants: the discrete LQR gain of the sampled linearisation
(:func:`kncontrol.control.lqr.lqr_gain`), in the ``a = K0 x`` convention, and the box
``K0 +- (rel_width |K0| + floor max|K0|)`` elementwise, flattened row by row.
"""
from __future__ import annotations

import numpy as np

from kncontrol import PolicyFamily


def discrete_lqr(plant, Q, R):
    """``(K0, S)``: the discrete LQR gain with ``a = K0 x`` (python-control's negated) and the Riccati solution."""
    from kncontrol.control.lqr import lqr_gain

    K, S, _ = lqr_gain(plant, Q, R, kind="discrete")
    return -np.asarray(K, float), np.asarray(S, float)


def lqr_box(K0, rel_width: float, floor: float, name: str = "lqr-box") -> PolicyFamily:
    """``PolicyFamily.linear_around(K0, rel_width |K0| + floor max|K0|)``."""
    K0 = np.asarray(K0, float)
    return PolicyFamily.linear_around(K0, rel_width * np.abs(K0) + floor * np.abs(K0).max(), name=name)
