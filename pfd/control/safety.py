"""Obstacle speed scaling from the laser scan (section III-A).

Between ``slow_distance`` (1 m) and ``stop_distance`` (0.3 m) from an obstacle the speed is reduced in
proportion to the distance, and at ``stop_distance`` the robot stops. Distances are measured in Fm (origin
Pm, the midpoint of the wheels) from the robot's rectangular footprint, and only to obstacles the robot is
about to sweep over: those in the region covered by the footprint as it moves along the arc of the
commanded curvature, so that an obstacle beside the path does not slow the robot down.

A scanner that sees too little cannot vouch for the path: a covered, dazzled or misaimed S300 keeps
streaming, with "no return" on most beams, and "no return" is not free space. :func:`blind_reason` says so
when the share of valid returns among the beams ahead falls below ``min_returns_ahead``; the pipeline then
holds the base as it does for a stale scan.

The swept region of a motion with turning centre C = (0, v / omega) is an annulus around C, from the
footprint's nearest distance to C to its farthest corner (both widened by ``corridor_margin``), cut to
the part ahead of the robot along the arc (from its rear to ``front + slow_distance`` of travel). Driving
straight it becomes the corridor of half-width ``width / 2 + corridor_margin``; turning in place (C = Pm)
the disc swept by the footprint's corners. Travel backwards is handled by mirroring the scan.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from pfd.config import RobotConfig, SafetyConfig
from pfd.core.readings import LaserScan
from pfd.geometry import FloatArray, Pose2D

_STILL = 1e-3  # |v| below this (m/s) is a turn in place
_STRAIGHT = 1e-3  # |curvature| below this (1/m) is straight travel


@dataclass(frozen=True)
class SafetyResult:
    """Speed scale in [0, 1], the distance it was computed from, and how many valid beams there were."""

    scale: float
    nearest: float  # footprint-to-obstacle distance in the swept region (m); inf when none is in it
    n_points: int  # valid beams in the scan (0: the scan saw nothing, which the caller may judge stale)


def valid_returns(scan: LaserScan) -> NDArray[np.bool_]:
    """Which beams hold a measurement: finite, positive, within range_max."""
    angles = np.asarray(scan.angles, dtype=float)
    ranges = np.asarray(scan.ranges, dtype=float)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(ranges) & np.isfinite(angles) & (ranges > 0.0)
        if math.isfinite(scan.range_max) and scan.range_max > 0.0:
            valid &= ranges <= scan.range_max
    return valid


def scan_points_fm(scan: LaserScan, laser_pose_fm: Pose2D) -> FloatArray:
    """The scan's valid returns as (N, 2) points in Fm."""
    valid = valid_returns(scan)
    r, a = np.asarray(scan.ranges, dtype=float)[valid], np.asarray(scan.angles, dtype=float)[valid]
    return laser_pose_fm.apply(np.column_stack([r * np.cos(a), r * np.sin(a)]))


def blind_reason(scan: LaserScan, cfg: SafetyConfig) -> str:
    """Why the scan cannot be trusted to clear the path ahead (empty when it can).

    The text is the same through an episode, so it is logged once, like every stop reason.
    """
    with np.errstate(invalid="ignore"):
        ahead = np.abs(np.asarray(scan.angles, dtype=float)) <= math.radians(cfg.ahead_deg)
    beams = int(ahead.sum())
    share = float(valid_returns(scan)[ahead].sum()) / beams if beams else 0.0
    if share >= cfg.min_returns_ahead and beams:
        return ""
    return (
        f"laser blind (fewer than {cfg.min_returns_ahead:.0%} valid returns within {cfg.ahead_deg:g} deg ahead: "
        "covered, dazzled or nothing in range)"
    )


def footprint_distance(points: FloatArray, front: float, rear: float, half_width: float) -> FloatArray:
    """Distance of each point to the rectangle [-rear, front] x [-half_width, half_width] (0 inside)."""
    dx = np.maximum(np.maximum(-rear - points[:, 0], points[:, 0] - front), 0.0)
    dy = np.maximum(np.abs(points[:, 1]) - half_width, 0.0)
    return np.hypot(dx, dy)


def _in_swept_region(
    points: FloatArray, front: float, rear: float, half_width: float, margin: float, reach: float, radius: float | None
) -> NDArray[np.bool_]:
    """Mask of the points the footprint sweeps over when moving forward ``reach`` metres along an arc.

    ``radius`` is the signed turning radius (positive: centre to the left), None for straight travel,
    0 for a turn in place (then every direction around Pm is swept).
    """
    x, y = points[:, 0], points[:, 1]
    if radius is None:
        return (np.abs(y) <= half_width + margin) & (x >= -rear) & (x <= front + reach)
    r = abs(radius)
    rel = points - np.array([0.0, radius])
    rho = np.hypot(rel[:, 0], rel[:, 1])
    inner = max(0.0, r - half_width) - margin
    outer = math.hypot(max(front, rear), r + half_width) + margin
    ring = (rho >= inner) & (rho <= outer)
    if r == 0.0 or front + reach + rear >= 2.0 * math.pi * r:
        return ring
    # Angle travelled around the centre in the direction of motion, from Pm's radial line.
    start = math.atan2(-radius, 0.0)
    psi = (np.arctan2(rel[:, 1], rel[:, 0]) - start) * math.copysign(1.0, radius)
    back = rear / r
    psi = np.mod(psi + back, 2.0 * math.pi) - back
    return ring & (psi <= (front + reach) / r)


def speed_scale(
    scan: LaserScan, laser_pose_fm: Pose2D, robot: RobotConfig, cfg: SafetyConfig, v: float, omega: float
) -> SafetyResult:
    """Scale for the commanded (v, omega) from the nearest obstacle in the robot's path.

    A scan without a valid return in the swept region gives scale 1: whether the scan could see at all is
    :func:`blind_reason`'s question, asked first.
    """
    points = scan_points_fm(scan, laser_pose_fm)
    if not len(points):
        return SafetyResult(1.0, math.inf, 0)
    nearest = _nearest_swept(points, robot, cfg, v, omega)
    return SafetyResult(_ramp(nearest, cfg), nearest, len(points))


def scale_for_points(points: FloatArray, robot: RobotConfig, cfg: SafetyConfig, v: float, omega: float) -> float:
    """:func:`speed_scale` for obstacle points already in Fm (N, 2)."""
    return _ramp(_nearest_swept(points, robot, cfg, v, omega), cfg) if len(points) else 1.0


def _nearest_swept(points: FloatArray, robot: RobotConfig, cfg: SafetyConfig, v: float, omega: float) -> float:
    """Distance from the footprint to the nearest of ``points`` (Fm) in the region the motion (v, omega)
    sweeps; inf when none is in it."""
    front, rear = robot.front, robot.rear
    if v < 0.0:  # backwards: mirror so the motion is forward; the curvature omega / v is unchanged
        points = points * np.array([-1.0, 1.0])
        front, rear = rear, front
    half = robot.width / 2.0
    if abs(v) < _STILL:
        radius: float | None = 0.0
    elif abs(omega / v) < _STRAIGHT:
        radius = None
    else:
        radius = v / omega
    swept = _in_swept_region(points, front, rear, half, cfg.corridor_margin, cfg.slow_distance, radius)
    if not swept.any():
        return math.inf
    return float(footprint_distance(points[swept], front, rear, half).min())


def _ramp(distance: float, cfg: SafetyConfig) -> float:
    if distance <= cfg.stop_distance:
        return 0.0
    if distance >= cfg.slow_distance:
        return 1.0
    return (distance - cfg.stop_distance) / (cfg.slow_distance - cfg.stop_distance)


def apply(v: float, omega: float, scale: float) -> tuple[float, float]:
    """Both speeds scaled alike, so the robot keeps its curvature while it slows down."""
    return v * scale, omega * scale
