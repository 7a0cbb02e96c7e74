"""Laser obstacle speed scaling (section III-A)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pfd.config import RobotConfig, SafetyConfig
from pfd.control.safety import apply, blind_reason, footprint_distance, speed_scale
from pfd.core.readings import LaserScan
from pfd.geometry import Pose2D

ROBOT = RobotConfig()
CFG = SafetyConfig()
LASER = Pose2D(ROBOT.laser_x, ROBOT.laser_y, 0.0)
ANGLES = np.radians(np.arange(-135.0, 135.0 + 1e-9, 0.5))  # an S300-like fan


def scan_of_boxes(*boxes: tuple[float, float, float, float], range_max: float = 30.0) -> LaserScan:
    """Ray-cast axis-aligned boxes (xmin, xmax, ymin, ymax in Fm) from the laser; misses are inf."""
    origin = LASER.position
    ranges = np.full(len(ANGLES), np.inf)
    for i, a in enumerate(ANGLES):
        direction = np.array([math.cos(a), math.sin(a)])
        for x0, x1, y0, y1 in boxes:
            with np.errstate(divide="ignore", invalid="ignore"):
                t0 = (np.array([x0, y0]) - origin) / direction
                t1 = (np.array([x1, y1]) - origin) / direction
            near = np.nanmax(np.minimum(t0, t1))
            far = np.nanmin(np.maximum(t0, t1))
            if near <= far and far > 0:
                ranges[i] = min(ranges[i], max(near, 0.0))
    return LaserScan(0.0, ANGLES, ranges, range_max)


def scan_of_points(points: list[tuple[float, float]]) -> LaserScan:
    """A scan whose returns are exactly these points (Fm)."""
    rel = np.asarray(points, dtype=float) - LASER.position
    return LaserScan(0.0, np.arctan2(rel[:, 1], rel[:, 0]), np.hypot(rel[:, 0], rel[:, 1]), 30.0)


def scale(scan: LaserScan, v: float, omega: float) -> float:
    return speed_scale(scan, LASER, ROBOT, CFG, v, omega).scale


@pytest.mark.parametrize(("gap", "expected"), [(2.0, 1.0), (0.65, 0.5), (0.2, 0.0), (0.3, 0.0), (1.0, 1.0)])
def test_box_straight_ahead(gap: float, expected: float) -> None:
    x = ROBOT.front + gap
    result = speed_scale(scan_of_boxes((x, x + 0.4, -0.3, 0.3)), LASER, ROBOT, CFG, 0.5, 0.0)
    assert result.scale == pytest.approx(expected, abs=1e-9)
    if gap < CFG.slow_distance:
        assert result.nearest == pytest.approx(gap, abs=1e-9)
    else:
        assert result.nearest >= CFG.slow_distance  # the swept region ends where obstacles stop mattering
    assert result.n_points > 0


def test_box_beside_the_corridor_does_not_slow() -> None:
    # Driving past a box whose near face is 0.3 m from the centreline (0.1 m from the robot's side).
    box = (-0.5, 1.5, 0.3, 0.6)
    for omega in (0.0, -0.1):
        result = speed_scale(scan_of_boxes(box), LASER, ROBOT, CFG, 0.5, omega)
        assert result.scale == 1.0
        assert math.isinf(result.nearest)
    assert scale(scan_of_boxes((-0.5, 1.5, -0.6, -0.3)), 0.5, 0.0) == 1.0


def test_obstacle_on_the_arc_slows_only_when_turning_toward_it() -> None:
    # A pole on the arc of radius 1 m to the left, 60 degrees around it.
    pole = (math.sin(math.radians(60)), 1.0 - math.cos(math.radians(60)))
    scan = scan_of_boxes((pole[0] - 0.03, pole[0] + 0.03, pole[1] - 0.03, pole[1] + 0.03))
    turning = scale(scan, 0.5, 0.5)
    assert 0.0 < turning < 1.0
    assert scale(scan, 0.5, 0.0) == 1.0
    assert scale(scan, 0.5, -0.5) == 1.0


def test_obstacle_behind_matters_only_when_reversing() -> None:
    scan = scan_of_points([(-ROBOT.rear - 0.65, 0.0)])
    assert scale(scan, -0.3, 0.0) == pytest.approx(0.5)
    assert scale(scan, 0.3, 0.0) == 1.0
    # Reversing while turning: the arc behind curves the same way the robot's heading turns.
    arc = scan_of_points([(-math.sin(math.radians(50)), -(1.0 - math.cos(math.radians(50))))])
    assert scale(arc, -0.5, 0.5) < 1.0  # centre at (0, v/omega) = (0, -1)
    assert scale(arc, -0.5, -0.5) == 1.0


def test_turn_in_place_checks_the_swept_disc() -> None:
    beside = scan_of_points([(0.0, 0.3)])  # 0.1 m from the side, inside the disc swept by the corners
    assert scale(beside, 0.0, 1.0) == 0.0
    assert scale(beside, 0.5, 0.0) == 1.0  # but not in the way when driving straight
    assert scale(scan_of_points([(0.0, 0.5)]), 0.0, 1.0) == 1.0


def test_invalid_and_empty_scans_see_nothing() -> None:
    empty = LaserScan(0.0, np.zeros(0), np.zeros(0), 30.0)
    blind = LaserScan(0.0, ANGLES, np.full(len(ANGLES), np.inf), 30.0)
    junk = LaserScan(0.0, ANGLES[:4], np.array([np.nan, -1.0, 0.0, 50.0]), 30.0)
    for scan in (empty, blind, junk):
        result = speed_scale(scan, LASER, ROBOT, CFG, 0.5, 0.0)
        assert result.scale == 1.0 and result.n_points == 0 and math.isinf(result.nearest)


def test_a_scan_that_sees_too_little_ahead_is_blind() -> None:
    """No return is not free space: a covered or dazzled scanner, or one with nothing in range, cannot clear the path."""
    room = scan_of_boxes((-5, 5, 4, 5), (-5, 5, -5, -4), (4, 5, -5, 5), (-5, -4, -5, 5))
    assert blind_reason(room, CFG) == ""
    empty = LaserScan(0.0, np.zeros(0), np.zeros(0), 30.0)
    covered = LaserScan(0.0, ANGLES, np.full(len(ANGLES), np.inf), 30.0)
    errors = LaserScan(0.0, ANGLES, np.zeros(len(ANGLES)), 30.0)
    beyond = LaserScan(0.0, ANGLES, np.full(len(ANGLES), 29.96), 29.5)  # the S300's cap: out of range
    reasons = {blind_reason(scan, CFG) for scan in (empty, covered, errors, beyond)}
    assert len(reasons) == 1 and next(iter(reasons)).startswith("laser blind")  # one stable text: logged once
    dazzled = room.ranges.copy()
    dazzled[np.abs(ANGLES) <= math.radians(CFG.ahead_deg)] = np.nan  # blinded ahead, walls still seen behind
    assert blind_reason(LaserScan(0.0, ANGLES, dazzled, 30.0), CFG) != ""


@settings(max_examples=60, deadline=None)
@given(st.lists(st.booleans(), min_size=len(ANGLES), max_size=len(ANGLES)))
def test_blind_exactly_when_the_share_of_returns_ahead_is_below_the_bound(seen: list[bool]) -> None:
    ranges = np.where(seen, 3.0, np.inf)
    ahead = np.abs(ANGLES) <= math.radians(CFG.ahead_deg)
    share = np.count_nonzero(np.asarray(seen)[ahead]) / np.count_nonzero(ahead)
    assert (blind_reason(LaserScan(0.0, ANGLES, ranges, 30.0), CFG) != "") == (share < CFG.min_returns_ahead)


@pytest.mark.parametrize(("v", "omega"), [(0.5, 0.0), (0.5, 1.0), (0.0, 1.5), (-0.2, 0.0)])
def test_a_scanner_covered_at_5_cm_stops_every_motion(v: float, omega: float) -> None:
    covered = LaserScan(0.0, ANGLES, np.full(len(ANGLES), 0.05), 30.0)
    assert blind_reason(covered, CFG) == ""  # it sees something: an obstacle at the scanner itself
    assert speed_scale(covered, LASER, ROBOT, CFG, v, omega).scale == 0.0


def test_valid_returns_among_invalid_ones_are_used() -> None:
    scan = scan_of_boxes((ROBOT.front + 0.65, 2.0, -0.3, 0.3))
    ranges = scan.ranges.copy()
    ranges[::3] = np.nan
    ranges[1::3] = np.inf
    mixed = LaserScan(0.0, scan.angles, ranges, scan.range_max)
    result = speed_scale(mixed, LASER, ROBOT, CFG, 0.5, 0.0)
    assert result.n_points == np.count_nonzero(np.isfinite(ranges))
    assert result.scale == pytest.approx(0.5, abs=0.02)


def test_footprint_distance() -> None:
    pts = np.array([[0.0, 0.0], [0.5, 0.0], [0.0, -0.5], [0.55, 0.6], [-0.35, 0.1]])
    np.testing.assert_allclose(footprint_distance(pts, 0.25, 0.25, 0.2), [0.0, 0.25, 0.3, 0.5, 0.1])


def test_apply_preserves_curvature() -> None:
    assert apply(0.4, -0.8, 0.5) == pytest.approx((0.2, -0.4))
    assert apply(0.4, -0.8, 0.0) == (0.0, -0.0)


finite_or_not = st.one_of(
    st.floats(min_value=-5.0, max_value=40.0), st.just(math.nan), st.just(math.inf), st.just(-math.inf)
)


@settings(max_examples=200, deadline=None)
@given(
    ranges=st.lists(finite_or_not, max_size=60),
    v=st.floats(min_value=-2.0, max_value=2.0),
    omega=st.floats(min_value=-4.0, max_value=4.0),
    seed=st.integers(min_value=0, max_value=2**32 - 1),
)
def test_scale_is_always_in_unit_interval(ranges: list[float], v: float, omega: float, seed: int) -> None:
    angles = np.random.default_rng(seed).uniform(-math.pi, math.pi, size=len(ranges))
    scan = LaserScan(0.0, angles, np.array(ranges, dtype=float), 30.0)
    result = speed_scale(scan, LASER, ROBOT, CFG, v, omega)
    assert 0.0 <= result.scale <= 1.0
    assert result.nearest >= 0.0
    assert 0 <= result.n_points <= len(ranges)
