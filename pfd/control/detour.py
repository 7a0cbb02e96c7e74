"""A way past an obstacle beside the path: the arc that keeps clear and rejoins the path soonest.

The laser's speed scaling (section III-A) slows the robot for whatever lies in the region its footprint
is about to sweep, and scales the turn rate with the speed, so the robot keeps its heading: a floor lamp
or the corner of a box a few centimetres inside that region makes it creep beside the obstacle for as
long as the path leads there. A person walking the same path passed it; the robot, wider and cutting the
smoothed corners, does not.

When the follower's command would be slowed below ``safety.detour_below`` of its speed, the robot tries
the arcs of a few curvatures at the follower's speed instead: each is judged by the same swept-region
rule, kept only if it slows the robot no more than to ``DETOUR_MIN_SCALE`` and stays within
DETOUR_CORRIDOR_M of the path while making progress along it, and scored by how far the point
DETOUR_LOOK_M along it lies from the path ahead (the arc that rejoins soonest wins; a straighter one
breaks a tie). Nothing within ``safety.stop_distance`` of the footprint ahead is ever passed: the
paper's stop stays absolute. Pure: the scan's points and the path are in Fm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pfd.config import RobotConfig, SafetyConfig
from pfd.control.safety import footprint_distance, scale_for_points
from pfd.geometry import FloatArray

CURVATURES = np.linspace(-2.5, 2.5, 21)
"""Curvatures (1/m) of the arcs tried, straight included: radii of 0.4 m and more, either side."""

DETOUR_MIN_SCALE = 0.7
"""An arc is a way past only if the laser slows it no more than to this share of the speed."""

DETOUR_LOOK_M = 1.0
"""An arc is scored at the point this far along it (m): how far that is from the path."""

DETOUR_CORRIDOR_M = 0.6
"""An arc stays within this distance of the path all along DETOUR_LOOK_M (m) ..."""

DETOUR_PROGRESS = 0.5
"""... and ends nearest to a point of the path at least this share of DETOUR_LOOK_M ahead: a way past, not a
turn away."""

AHEAD_HALF_ANGLE = math.radians(60.0)
"""Obstacles within this angle of the robot's heading, seen from Pm, count as straight ahead for the absolute stop."""


@dataclass(frozen=True)
class Detour:
    """The arc chosen: the twist to send (scaled by the laser as any command) and its clearance."""

    v: float
    omega: float
    scale: float
    curvature: float
    offset: float  # distance from the arc's point DETOUR_LOOK_M on to the path (m)


def arc_point(curvature: float, length: float) -> FloatArray:
    """Where Pm is (Fm) after ``length`` metres forward along an arc of ``curvature`` (positive: left)."""
    if abs(curvature) < 1e-9:
        return np.array([length, 0.0])
    a = curvature * length
    return np.array([math.sin(a) / curvature, (1.0 - math.cos(a)) / curvature])


def blocked_ahead(points: FloatArray, robot: RobotConfig, cfg: SafetyConfig) -> bool:
    """Whether an obstacle ahead is within the stop distance of the footprint: then nothing is passed."""
    if not len(points):
        return False
    ahead = (points[:, 0] > 0.0) & (np.abs(np.arctan2(points[:, 1], points[:, 0])) <= AHEAD_HALF_ANGLE)
    if not ahead.any():
        return False
    return bool(footprint_distance(points[ahead], robot.front, robot.rear, robot.width / 2.0).min() <= cfg.stop_distance)


def choose_detour(points: FloatArray, path_ahead: FloatArray, v: float, robot: RobotConfig, cfg: SafetyConfig) -> Detour | None:
    """The best arc past the obstacles ``points`` (Fm) at speed ``v`` back toward ``path_ahead`` (Fm, the
    follower's path from the robot on), or None when no arc keeps clear (or the stop is absolute)."""
    if v <= 0.0 or len(path_ahead) < 2 or blocked_ahead(points, robot, cfg):
        return None
    along = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path_ahead, axis=0).T))])
    best: Detour | None = None
    for k in CURVATURES.tolist():
        scale = scale_for_points(points, robot, cfg, v, k * v)
        if scale < DETOUR_MIN_SCALE:
            continue
        arc = np.array([arc_point(k, s) for s in np.linspace(0.0, DETOUR_LOOK_M, 6)[1:]])
        dist = np.hypot(arc[:, None, 0] - path_ahead[None, :, 0], arc[:, None, 1] - path_ahead[None, :, 1])  # (5, N)
        if dist.min(axis=1).max() > DETOUR_CORRIDOR_M or along[int(np.argmin(dist[-1]))] < DETOUR_PROGRESS * DETOUR_LOOK_M:
            continue
        offset = float(dist[-1].min())
        if best is None or offset < best.offset - 1e-9 or (abs(offset - best.offset) <= 1e-9 and abs(k) < abs(best.curvature)):
            best = Detour(v, k * v, scale, k, offset)
    return best
