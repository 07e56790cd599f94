"""Snapshots, closed-loop orbits and samplers: what the learning layer consumes."""
from __future__ import annotations

from kncontrol.data.snapshots import Snapshots, Orbit, sample_snapshots, sample_open_loop, sample_trajectories, sample_box  # noqa: F401
from kncontrol.data.snapshots import LazySnapshots  # noqa: F401

__all__ = ["LazySnapshots", "Orbit", "Snapshots", "sample_box", "sample_open_loop", "sample_snapshots", "sample_trajectories"]
