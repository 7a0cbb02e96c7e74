"""What a pre-built map needs to know of a simulated site, as a protocol the simulator's courses satisfy.

Navigation runs on the robot, where there is no simulator: it renders and checks maps of whatever has
these few parts (static footprints with heights, people's marked paths, a start pose), so it never
imports the simulated world.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

from pfd.geometry import FloatArray, Pose2D


class MarkedPath(Protocol):
    """Someone's marked path through the site, (n, 2) in the world frame."""

    @property
    def path(self) -> FloatArray: ...


class Site(Protocol):
    """A simulated site: its static footprints, the people's paths and the robot's start."""

    @property
    def name(self) -> str: ...

    @property
    def source(self) -> str: ...

    @property
    def person(self) -> MarkedPath: ...

    @property
    def bystanders(self) -> Sequence[MarkedPath]: ...

    @property
    def walkers(self) -> Sequence[MarkedPath]: ...

    @property
    def robot_pose(self) -> Pose2D: ...

    def footprints(self) -> list[tuple[str, FloatArray, float]]:
        """Every static footprint as (label, polygon (n, 2), height above the floor)."""
        ...
