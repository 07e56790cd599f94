"""Data from a plant or a rig: clipped actions, batched steps, closed-loop snapshots in a box.

Anything with ``step(x, a)`` (batch-major), ``x_bounds``, ``a_bounds``, ``n_states`` and
``n_actions`` will do, so a lab rig wrapped in Python can stand in for a simulator.
"""
from __future__ import annotations

import numpy as np

from kncontrol._validation import as_box

__all__ = ["clip_actions", "step_plant", "box_snapshots", "check_plant_like", "plant_cost", "PlantRig"]


def clip_actions(plant, A):
    ab = as_box(plant.a_bounds, "plant.a_bounds", plant.n_actions)
    return np.clip(A, ab[:, 0], ab[:, 1])


def step_plant(plant, X, A):
    Y = np.asarray(plant.step(X, A), dtype=float).reshape(X.shape)
    return Y


def box_snapshots(plant, family, n, v_box, seed, method="uniform"):
    """``n`` closed-loop snapshots, x in the plant's box, v in ``v_box``, actions clipped as simulate does."""
    from kncontrol.data.snapshots import Snapshots, sample_box

    xb = as_box(plant.x_bounds, "plant.x_bounds", plant.n_states)
    Z = sample_box(np.vstack([xb, v_box]), n, method, seed)
    X, V = Z[:, : plant.n_states], Z[:, plant.n_states:]
    A = clip_actions(plant, family.eval_unchecked(X, V))
    Y = step_plant(plant, X, A)
    meta = {"plant": getattr(plant, "name", type(plant).__name__), "family": family.name, "method": method,
            "seed": seed, "box": np.vstack([xb, v_box]).tolist(), "clip": True}
    return Snapshots(X, V, A, Y, "closed-loop", meta).check_finite()


def check_plant_like(plant, family):
    """A ``TypeError``/``ValueError`` unless ``plant`` steps like a :class:`~kncontrol.Plant` for ``family``."""
    missing = [a for a in ("step", "x_bounds", "a_bounds", "n_states", "n_actions") if not hasattr(plant, a)]
    if missing:
        raise TypeError(f"plant must have step(x, a), x_bounds, a_bounds, n_states and n_actions like "
                        f"kncontrol.Plant; {type(plant).__name__} lacks {missing}")
    from kncontrol.policies.family import PolicyFamily

    if not isinstance(family, PolicyFamily):
        raise TypeError(f"family must be a PolicyFamily; got {type(family).__name__}")
    if family.n_states != plant.n_states or family.n_actions != plant.n_actions:
        raise ValueError(f"family {family.name!r} maps {family.n_states} states to {family.n_actions} actions; "
                         f"the plant has {plant.n_states} states and {plant.n_actions} actions")


class PlantRig:
    """What :func:`~kncontrol.learning.diagnostics.true_costs` needs of a plant, for any ``step(x, a)`` object."""

    def __init__(self, plant):
        self.plant, self.n_states, self.n_actions = plant, plant.n_states, plant.n_actions

    def clip_actions(self, A):
        return clip_actions(self.plant, A)

    def step_unchecked(self, X, A):
        return step_plant(self.plant, X, A)


def plant_cost(plant, family, cost, v, X0) -> float:
    """Mean accumulated cost of the law ``u(. | v)`` from ``X0`` on the plant (one batched run)."""
    from kncontrol.learning.diagnostics import true_costs

    return float(true_costs(PlantRig(plant), family, cost, np.asarray(v, float)[None, :], X0).mean())
