"""The pipeline of the configured strategy, with what it needs from files: the adaptive strategy's map.

Kept apart from :mod:`pfd.pipeline`, which is pure: here the map named in the configuration is read (or,
on the simulated bench, the course is rendered) and checked, with the start pose, before the robot may
move on them.
"""

from __future__ import annotations

from pfd.config import PfdConfig
from pfd.errors import ConfigError
from pfd.formats.map_server import load_map
from pfd.navigation.map_setup import check_map, course_on_map, start_pose
from pfd.navigation.navigator import Navigator
from pfd.navigation.occupancy_map import OccupancyMap
from pfd.navigation.site import Site
from pfd.navigation.site_map import render_course
from pfd.pipeline import FollowPipeline


def navigation_map(cfg: PfdConfig, course: Site | None = None) -> OccupancyMap:
    """The pre-built map: the configured file (checked against the configuration), or the course rendered at the laser's height."""
    if cfg.navigation.map:
        occupancy = load_map(cfg.navigation.map)
        check_map(occupancy, cfg, cfg.navigation.map)
        if course is not None:
            course_on_map(course, occupancy, cfg.navigation.map)
        return occupancy
    if course is None:
        raise ConfigError("configuration", "navigation.map", "the adaptive algorithm needs a pre-built map (a ROS map_server YAML)")
    occupancy = render_course(course, height=float(cfg.robot.laser_height))
    check_map(occupancy, cfg, f"map rendered from {course.source}")
    return occupancy


def build_pipeline(course: Site | None, cfg: PfdConfig, seed: int = 0) -> FollowPipeline:
    """The pipeline of the configured strategy. Adaptive loads (or, on the simulated bench, renders) the
    map and starts localized at navigation.initial_pose or the course's start; both are checked first."""
    if cfg.algorithm != "adaptive":
        return FollowPipeline(cfg)
    occupancy = navigation_map(cfg, course)
    return FollowPipeline(cfg, Navigator(occupancy, cfg, start_pose(cfg, occupancy, course), seed))
