"""The floor fit: known planes recovered from analytic renders and point sets, the prior kept when the
floor is not in view, bounds honoured, and nothing raised by garbage."""

from __future__ import annotations

import math

import numpy as np
import pytest
from depth_scene import Box, noisy, person, render
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from pfd.config import DetectorConfig
from pfd.perception.depth_points import cloud
from pfd.perception.detector import detect
from pfd.perception.floor import Floor, fit_floor

CFG = DetectorConfig()


def _angle_deg(a: Floor, b: Floor) -> float:
    return math.degrees(math.acos(min(1.0, float(np.dot(a.up, b.up)))))


def test_from_mount_gives_the_documented_angles() -> None:
    f = Floor.from_mount(1.2, math.radians(8.0), math.radians(-3.0))
    assert math.degrees(f.tilt) == pytest.approx(8.0) and math.degrees(f.roll) == pytest.approx(-3.0)
    assert np.linalg.norm(f.up) == pytest.approx(1.0)
    forward, left, up = f.axes()
    assert np.cross(forward, left) == pytest.approx(up)  # a right-handed REP-103 frame
    # Level: the optical axis is forward, optical -x is left.
    forward, left, _ = Floor.from_mount(1.0, 0.0).axes()
    assert forward == pytest.approx([0, 0, 1]) and left == pytest.approx([-1, 0, 0])


@pytest.mark.parametrize("height, tilt_deg", [(1.3, 0.0), (1.1, 8.0), (0.55, -8.0), (1.6, 15.0)])
def test_a_rendered_floor_is_recovered_within_1_cm_and_0_3_deg(height: float, tilt_deg: float) -> None:
    """Kinect-like noise, people and furniture in view, and a prior 5 deg and 0.2 m off."""
    tilt = math.radians(tilt_deg)
    scene = person(2.3, 0.4) + person(3.1, -0.6, 1.6) + [Box(1.8, 2.4, -1.2, -0.6, 0.0, 0.45), Box(3.8, 4.0, -3.0, 3.0, 0.0, 2.5)]
    frame = noisy(render(scene, h=height, tilt=tilt), seed=1)
    truth = Floor.from_mount(height, tilt)
    prior = Floor.from_mount(height + 0.2, tilt - math.radians(5.0))
    fitted = detect(frame, prior, CFG).floor
    assert fitted.fitted
    assert fitted.height == pytest.approx(height, abs=0.01)
    assert _angle_deg(fitted, truth) < 0.3


def _plane_points(floor: Floor, n: int, rng: np.random.Generator) -> np.ndarray:
    """n points of ``floor`` spread 1-4 m ahead and +/-1.5 m across, in the optical frame."""
    forward, left, up = floor.axes()
    f = rng.uniform(1.0, 4.0, n)
    l = rng.uniform(-1.5, 1.5, n)
    return f[:, None] * forward + l[:, None] * left - floor.height * up


def test_roll_is_recovered_from_the_points() -> None:
    """A mast leaning sideways: the prior has no roll, the fit finds it."""
    rng = np.random.default_rng(2)
    truth = Floor.from_mount(1.25, math.radians(3.0), math.radians(4.0))
    clutter = rng.uniform([-2, -1.5, 1], [2, 1.0, 4.5], (3000, 3))
    pts = np.concatenate([_plane_points(truth, 3000, rng), clutter])
    fitted = fit_floor(pts, Floor.from_mount(1.25, math.radians(3.0)), CFG)
    assert fitted.fitted and math.degrees(fitted.roll) == pytest.approx(4.0, abs=0.3)
    assert fitted.height == pytest.approx(1.25, abs=0.01)


def test_a_sofa_seat_with_the_floor_below_it_loses() -> None:
    """A large horizontal surface 0.4 m up is nearer the prior than the floor, but points lie below it."""
    rng = np.random.default_rng(3)
    truth = Floor.from_mount(0.9, 0.0)
    seat = _plane_points(Floor.from_mount(0.5, 0.0), 4000, rng)
    floor = _plane_points(truth, 1500, rng)
    fitted = fit_floor(np.concatenate([seat, floor]), Floor.from_mount(0.6, 0.0), CFG)
    assert fitted.height == pytest.approx(0.9, abs=0.01)


def test_no_floor_in_view_keeps_the_prior() -> None:
    """Looking at a wall 1.5 m away, nothing but the wall in view."""
    frame = render([Box(1.5, 1.7, -5.0, 5.0, 0.0, 4.0)], floor=False)
    prior = Floor.from_mount(1.3, 0.0)
    found = detect(frame, prior, CFG)
    assert found.floor == prior and not found.floor.fitted


def test_a_floor_beyond_the_bounds_is_not_taken() -> None:
    """The only plane in view is 25 deg off the mount's: the prior is kept rather than a wall taken."""
    rng = np.random.default_rng(4)
    pts = _plane_points(Floor.from_mount(1.3, math.radians(25.0)), 3000, rng)
    prior = Floor.from_mount(1.3, 0.0)
    assert fit_floor(pts, prior, CFG) == prior


def test_a_small_patch_is_no_floor() -> None:
    rng = np.random.default_rng(5)
    truth = Floor.from_mount(1.3, 0.0)
    forward, left, up = truth.axes()
    f, l = rng.uniform(2.0, 2.3, 500), rng.uniform(-0.1, 0.1, 500)
    pts = f[:, None] * forward + l[:, None] * left - 1.3 * up
    prior = Floor.from_mount(1.2, 0.0)
    assert fit_floor(pts, prior, CFG) == prior


@settings(max_examples=100, deadline=None)
@given(
    pts=hnp.arrays(np.float64, st.tuples(st.integers(0, 300), st.just(3)), elements=st.floats(-10, 10)),
    height=st.floats(0.2, 3.0),
    tilt=st.floats(-1.5, 1.5),
)
def test_garbage_gives_the_prior_or_a_floor_within_the_bounds(pts: np.ndarray, height: float, tilt: float) -> None:
    prior = Floor.from_mount(height, tilt)
    fitted = fit_floor(pts, prior, CFG)
    assert math.isfinite(fitted.height) and np.all(np.isfinite(fitted.up))
    assert abs(fitted.height - height) <= CFG.floor_max_height_error + 1e-9
    assert _angle_deg(fitted, prior) <= CFG.floor_max_tilt_error_deg + 1e-6


def test_the_cloud_drops_flying_pixels_but_keeps_silhouettes() -> None:
    """A single pixel halfway between a person and the wall 1 m behind is dropped; the person's edge stays."""
    frame = render([Box(3.3, 3.4, -3.0, 3.0, 0.0, 2.0)] + person(2.2, 0.0))
    depth = frame.depth_m.copy()
    row = 212
    jumps = np.flatnonzero(np.abs(np.diff(depth[row].astype(np.float64))) > 0.5)
    edge = int(jumps[0])  # wall at edge, person at edge + 1
    depth[row, edge] = 0.5 * (depth[row, edge - 1] + depth[row, edge + 1])
    pts = cloud(type(frame)(0.0, depth, frame.intrinsics), 1, 4.5)
    cols = frame.intrinsics.width
    kept = set(pts.pixels.tolist())
    assert row * cols + edge not in kept
    assert row * cols + edge + 1 in kept and row * cols + edge - 1 in kept


def test_surfaces_running_on_beyond_the_range_limit_are_marked_and_outlines_are_not() -> None:
    """A wall sloping away across 4.5 m runs on beyond the range limit (its shape in range is a cut); a
    person 4.3 m away in front of a wall at 4.8 m has an outline, not a run-on."""
    from pfd.core.readings import CameraIntrinsics, DepthFrame

    intr = CameraIntrinsics(40, 30, 30.0, 30.0, 19.5, 14.5)
    ramp = np.tile(np.linspace(4.2, 4.9, 40, dtype=np.float32), (30, 1))  # 1.8 cm a column
    pts = cloud(DepthFrame(0.0, ramp, intr), 1, 4.5)
    assert pts.range_cut is not None
    marked = set(pts.pixels[pts.range_cut].tolist())
    last_in_range = int(np.flatnonzero(ramp[0] <= 4.5)[-1])
    assert {r * 40 + last_in_range for r in range(30)} <= marked
    assert all(p % 40 >= last_in_range - 8 for p in marked)  # only near the limit
    step = np.full((30, 40), 4.8, dtype=np.float32)
    step[:, 10:20] = 4.3
    outline = cloud(DepthFrame(0.0, step, intr), 1, 4.5)
    assert outline.range_cut is None or not outline.range_cut.any()
