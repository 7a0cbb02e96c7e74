"""The adaptive strategy's map and start pose, from the configuration (or, on the simulated bench, the course).

Both are checked before the robot may move on them: a map file whose resolution or origin is not the one
the configuration names (a map from another session of the mapping tool, a file copied over the right
one) and a start pose that is not in the map's free space are refused with one clear line, rather than
localizing on a map that does not fit the building.
"""

from __future__ import annotations

import math

import numpy as np

from pfd.config import PfdConfig
from pfd.errors import ConfigError
from pfd.geometry import Pose2D
from pfd.navigation.occupancy_map import OccupancyMap
from pfd.navigation.site import Site

_ORIGIN_TOLERANCE = 1e-6  # m (and rad): origins are written with a few decimals
_RESOLUTION_TOLERANCE = 1e-9  # relative


def check_map(occupancy: OccupancyMap, cfg: PfdConfig, source: str) -> None:
    """Raise ConfigError when the map's resolution or origin disagrees with navigation.map_resolution / map_origin."""
    nav = cfg.navigation
    if nav.map_resolution and not math.isclose(occupancy.resolution, nav.map_resolution, rel_tol=_RESOLUTION_TOLERANCE):
        raise ConfigError(
            source, "resolution", f"the map has {occupancy.resolution:g} m per cell, navigation.map_resolution says {nav.map_resolution:g}"
        )
    if nav.map_origin and not np.allclose(occupancy.origin, nav.map_origin, rtol=0.0, atol=_ORIGIN_TOLERANCE):
        have = ", ".join(f"{v:g}" for v in occupancy.origin)
        want = ", ".join(f"{v:g}" for v in nav.map_origin)
        raise ConfigError(source, "origin", f"the map's origin is [{have}], navigation.map_origin says [{want}]")


def course_on_map(course: Site, occupancy: OccupancyMap, source: str) -> None:
    """A simulated course run on a given map must lie on it: a person walking off the map would be planned
    for nowhere (and warned about at every re-plan)."""
    for key, walker in (("person.path", course.person), *((f"bystander[{i}].path", b) for i, b in enumerate(course.bystanders))):
        outside = ~occupancy.inside(occupancy.world_to_cell(walker.path))
        if outside.any():
            x, y = walker.path[int(np.argmax(outside))]
            raise ConfigError(source, "", f"{course.source}: {key} leaves the map at ({x:.2f}, {y:.2f}): the map does not cover the course")


def start_pose(cfg: PfdConfig, occupancy: OccupancyMap, course: Site | None = None) -> Pose2D:
    """Where localization starts: navigation.initial_pose, else the course's start; it must be in the map's free space."""
    nav = cfg.navigation
    if nav.initial_pose:
        pose, source, key = Pose2D(*nav.initial_pose), "configuration", "navigation.initial_pose"
    elif course is not None:
        pose, source, key = course.robot_pose, course.source, "robot.pose"
    else:
        raise ConfigError("configuration", "navigation.initial_pose", "the adaptive algorithm needs the robot's start pose on the map")
    rc = occupancy.world_to_cell(np.array([[pose.x, pose.y]]))
    where = f"({pose.x:.2f}, {pose.y:.2f})"
    if not occupancy.inside(rc)[0]:
        raise ConfigError(source, key, f"the start {where} is outside the map")
    if not occupancy.free()[rc[0, 0], rc[0, 1]]:
        raise ConfigError(source, key, f"the start {where} is inside an obstacle or unknown space of the map")
    return pose
