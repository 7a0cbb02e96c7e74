"""The simulated world (courses, ray casting, physics) and in-process twins of the robot's devices."""

from pfd.sim_drivers.course import (
    Course,
    Obstacle,
    Walker,
    Wall,
    builtin_courses,
    load_course,
)
from pfd.sim_drivers.twins import (
    SimBench,
    SimDepthCamera,
    SimLaserScanner,
    SimMobileBase,
    SimPanUnit,
)
from pfd.sim_drivers.world import World

__all__ = [
    "Course",
    "Obstacle",
    "SimBench",
    "SimDepthCamera",
    "SimLaserScanner",
    "SimMobileBase",
    "SimPanUnit",
    "Walker",
    "Wall",
    "World",
    "builtin_courses",
    "load_course",
]
