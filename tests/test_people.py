"""People built of parts: proportions, the gait's swing, poses, and what the laser and the camera see of them."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pfd.core.readings import KINECT_V2_DEPTH
from pfd.geometry import Pose2D
from pfd.sim_drivers.people import (
    ARM_SPAN,
    CHEST_DEPTH,
    HIP_HEIGHT,
    LEG_SWING,
    PART_NAMES,
    PARTS,
    RANDOM_HEIGHTS,
    SHOULDER_HEIGHT,
    SHOULDER_WIDTH,
    Crowd,
    footprint_radius,
    group_positions,
    random_height,
)
from pfd.sim_drivers.raycast import MATERIAL_DARK, MATERIAL_HAIR, Prisms, Scene, cast_scan, render_depth
from pfd.sim_drivers.world import S300_ANGLES

NO_PRISMS = Prisms.from_polygons([], 0.0, 0.0)


def part(e, name: str, person: int = 0) -> int:
    return person * PARTS + PART_NAMES.index(name)


def extent_across(e, heading: float) -> float:
    """Full width of all parts across ``heading`` (their footprints' extremes)."""
    across = np.array([-math.sin(heading), math.cos(heading)])
    centre = e.centres @ across
    # Half-width of each ellipse along ``across``: sqrt((a u.n)^2 + (b v.n)^2).
    un = e.ux * across[0] + e.uy * across[1]
    vn = -e.uy * across[0] + e.ux * across[1]
    half = np.hypot(e.a * un, e.b * vn)
    return float((centre + half).max() - (centre - half).min())


@pytest.mark.parametrize("height", [1.5, 1.75, 1.95])
def test_proportions_scale_with_height(height: float) -> None:
    e = Crowd.of([height]).parts([0.0], [0.0], [0.3])
    assert e.top.max() == pytest.approx(height)  # the head's top
    assert e.top[part(e, "left leg")] == pytest.approx(HIP_HEIGHT * height)
    assert e.top[part(e, "torso")] == pytest.approx(SHOULDER_HEIGHT * height)
    assert extent_across(e, 0.3) == pytest.approx(SHOULDER_WIDTH * height)
    torso = part(e, "torso")
    assert 2 * e.b[torso] == pytest.approx(CHEST_DEPTH * height) and e.a[torso] > 1.5 * e.b[torso]  # wider than deep
    # Oriented across the heading: the torso's long axis is perpendicular to it.
    assert e.ux[torso] * math.cos(0.3) + e.uy[torso] * math.sin(0.3) == pytest.approx(0.0, abs=1e-12)
    assert 0.09 <= e.a[part(e, "head")] <= 0.106 or height != 1.75


def test_legs_and_arms_swing_with_the_gait() -> None:
    crowd = Crowd.of([1.8])
    fore = lambda e, name: e.cx[part(e, name)]  # heading 0: fore-aft is x
    walking = crowd.parts([0.0], [0.0], [0.0], [0.0], [1.0])
    assert fore(walking, "left leg") == pytest.approx(LEG_SWING * 1.8)
    assert fore(walking, "right leg") == pytest.approx(-LEG_SWING * 1.8)
    assert fore(walking, "left arm") < 0 < fore(walking, "right arm")  # opposite to the legs
    half = crowd.parts([0.0], [0.0], [0.0], [math.pi / 2], [1.0])
    assert fore(half, "left leg") == pytest.approx(0.0, abs=1e-12)  # crossing
    standing = crowd.parts([0.0], [0.0], [0.0], [1.0], [0.0])
    assert fore(standing, "left leg") == fore(standing, "right leg") == 0.0  # side by side


def leg_blobs(ranges: np.ndarray) -> int:
    """Groups of consecutive beams with a return."""
    hit = np.isfinite(ranges).astype(int)
    return int(np.sum(np.diff(np.concatenate([[0], hit])) == 1))


@pytest.mark.parametrize("heading", [0.0, math.pi / 2, 2.5])
def test_the_laser_sees_two_legs(heading: float) -> None:
    """At 0.24 m, a person 2 m away standing, or walking at most phases, shows two legs, not one disc."""
    crowd = Crowd.of([1.75])
    seen = []
    for phase in np.linspace(0.0, 2 * math.pi, 24, endpoint=False):
        swing = 0.0 if phase == 0.0 else 1.0
        scene = Scene(NO_PRISMS, crowd.parts([2.0], [0.0], [heading], [phase], [swing]))
        seen.append(leg_blobs(cast_scan([0.0, 0.0], 0.0, S300_ANGLES, 0.24, scene, 29.96)))
    assert max(seen) == 2 and min(seen) >= 1
    if heading == 0.0:
        assert seen[0] == 2  # standing, side by side across the view
    assert np.mean(np.array(seen) == 2) >= 0.5


def test_arms_out_reach_half_the_span() -> None:
    e = Crowd.of([1.8], arms_out=True).parts([0.0], [0.0], [0.0], [1.0], [1.0])
    assert extent_across(e, 0.0) == pytest.approx(ARM_SPAN * 1.8)
    arm = part(e, "left arm")
    assert e.top[arm] == pytest.approx(SHOULDER_HEIGHT * 1.8) and e.bottom[arm] > 0.75 * 1.8
    assert e.cx[arm] == 0.0  # held out: no swing
    # The camera sees a person with the arms out about that wide.
    scene = Scene(NO_PRISMS, Crowd.of([1.8], arms_out=True).parts([2.5], [0.0], [math.pi]))
    depth = render_depth(Pose2D(), 1.3, KINECT_V2_DEPTH, scene, 2)
    intr = KINECT_V2_DEPTH.scaled(2)
    row = int(round(intr.cy + (1.3 - 0.8 * 1.8) / 2.5 * intr.fy))  # shoulder height, nearly
    cols = np.flatnonzero(np.isfinite(depth[row]) & (depth[row] < 3.0))
    width = (cols.max() - cols.min() + 1) / intr.fx * 2.5
    assert width == pytest.approx(ARM_SPAN * 1.8, rel=0.06)


def test_materials_and_footprint() -> None:
    crowd = Crowd.of([1.7, 1.7], arms_out=[False, True], dark_hair=[True, False], dark_clothes=[True, False])
    assert crowd.material[part(None, "head")] == MATERIAL_HAIR and crowd.material[part(None, "head", 1)] == 0
    assert crowd.material[part(None, "torso")] == MATERIAL_DARK and crowd.material[part(None, "torso", 1)] == 0
    assert crowd.footprint[part(None, "left arm")] and not crowd.footprint[part(None, "left arm", 1)]
    assert not crowd.footprint[part(None, "head")]
    assert footprint_radius(1.7, walking=False) == pytest.approx(SHOULDER_WIDTH / 2 * 1.7)
    assert footprint_radius(1.7) > footprint_radius(1.7, walking=False)


def test_random_heights_are_seeded_and_in_range() -> None:
    heights = [random_height(11, (1, i)) for i in range(200)]
    assert all(RANDOM_HEIGHTS[0] <= h <= RANDOM_HEIGHTS[1] for h in heights)
    assert np.std(heights) > 0.1
    assert random_height(11, (1, 3)) == heights[3] and random_height(12, (1, 3)) != heights[3]


def test_group_stands_in_a_row_across_its_heading() -> None:
    p = group_positions([1.0, 2.0], math.pi / 2, 3, 0.55)
    np.testing.assert_allclose(p, [[1.55, 2.0], [1.0, 2.0], [0.45, 2.0]], atol=1e-12)  # facing +y: right to left is -x
