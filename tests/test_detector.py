"""Detector tests on analytically rendered depth frames (exact ground truth, tests/depth_scene.py) and on
the real person.pcd; the real development set is in tests/test_real_captures.py."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from depth_scene import CAMERA_HEIGHT, Box, Cylinder, Ellipse, Sphere, noisy, person, render

from pfd.config import DetectorConfig
from pfd.core.readings import KINECT_V1_REGISTERED, KINECT_V2_DEPTH, CameraIntrinsics, DepthFrame
from pfd.perception.close_range import BlobBox, nearest_blob
from pfd.perception.detector import PersonDetection, detect, detect_people
from pfd.perception.floor import Floor
from pfd.formats.pcd import depth_frame_from_pcd, read_pcd

PERSON_PCD = Path(__file__).parent / "data" / "person.pcd"

CFG = DetectorConfig()


def off(p: PersonDetection, x: float, y: float) -> float:
    """How far a detection's centre (the body's axis) is from where the person stands (m)."""
    cx, cy = p.centre
    return math.hypot(cx - x, cy - y)


# --- Single person at several ranges and bearings -------------------------------------------------


@pytest.mark.parametrize("rng", [1.2, 2.0, 3.0, 4.0])
@pytest.mark.parametrize("bearing_deg", [-20.0, 0.0, 15.0])
def test_single_person_position(rng: float, bearing_deg: float) -> None:
    b = math.radians(bearing_deg)
    px, py = rng * math.cos(b), rng * math.sin(b)
    frame = noisy(render(person(px, py)), seed=int(rng * 10 + bearing_deg + 100))
    people = detect_people(frame, CAMERA_HEIGHT, CFG)
    assert len(people) == 1
    p = people[0]
    assert off(p, px, py) < 0.05
    assert p.height == pytest.approx(1.75, abs=0.05)
    assert 0 < p.score <= 1 and p.n_points >= CFG.min_points / CFG.stride**2
    # The head centroid is in the optical frame: x right = -Y, z forward.
    assert p.head[2] == pytest.approx(px - 0.07, abs=0.06)
    assert p.head[0] == pytest.approx(-py, abs=0.06)
    r0, c0, r1, c1 = p.bbox
    assert 0 <= r0 < r1 <= frame.depth_m.shape[0] and 0 <= c0 < c1 <= frame.depth_m.shape[1]


@pytest.mark.parametrize("stride", [1, 2, 3, 4])
def test_other_resolution_and_strides(stride: int) -> None:
    frame = render(person(2.5, -0.4, 1.65), intr=KINECT_V1_REGISTERED)
    people = detect_people(frame, CAMERA_HEIGHT, DetectorConfig(stride=stride))
    assert len(people) == 1
    assert off(people[0], 2.5, -0.4) < 0.05
    assert people[0].height == pytest.approx(1.65, abs=0.05)


def test_a_flat_topped_cylinder_is_not_a_person() -> None:
    """A person-sized cylinder, as a simple simulator might draw a person: no head above shoulders."""
    frame = render([Cylinder(2.2, 0.3, 0.22, 0.0, 1.7)])
    found = detect(frame, Floor.from_mount(CAMERA_HEIGHT, 0.0), CFG)
    assert found.people == []
    assert any("no wider than the head" in r.reason for r in found.rejected)


@pytest.mark.parametrize("tilt_deg", [-10.0, 8.0, 15.0])
def test_tilted_camera(tilt_deg: float) -> None:
    tilt = math.radians(tilt_deg)
    frame = render(person(2.6, 0.3), tilt=tilt)
    (p,) = detect_people(frame, CAMERA_HEIGHT, CFG, tilt=tilt)
    assert off(p, 2.6, 0.3) < 0.05
    assert p.height == pytest.approx(1.75, abs=0.05)


def test_pixel_offset_convention_is_honoured() -> None:
    intr = CameraIntrinsics(320, 240, 200.0, 200.0, 160.0, 120.0, pixel_offset=0.5)
    frame = render(person(2.0, 0.5), intr=intr)
    (p,) = detect_people(frame, CAMERA_HEIGHT, DetectorConfig(stride=1))
    assert off(p, 2.0, 0.5) < 0.05


# --- Several people, occlusion, non-people ----------------------------------------------------------


def test_two_people_apart() -> None:
    frame = noisy(render(person(2.0, 0.6) + person(3.0, -0.5, 1.6)), seed=3)
    people = detect_people(frame, CAMERA_HEIGHT, CFG)
    assert len(people) == 2
    near, far = people  # nearest first
    assert off(near, 2.0, 0.6) < 0.05
    assert off(far, 3.0, -0.5) < 0.05


def test_two_people_shoulder_to_shoulder_are_split() -> None:
    """Their footprints touch, so the grid merges them; the two heads split the cluster again."""
    frame = noisy(render(person(2.5, 0.23) + person(2.5, -0.23, 1.65)), seed=4)
    people = sorted(detect_people(frame, CAMERA_HEIGHT, CFG), key=lambda p: -p.y)
    assert len(people) == 2
    assert off(people[0], 2.5, 0.23) < 0.08
    assert off(people[1], 2.5, -0.23) < 0.08


def test_low_obstacle_hiding_the_legs() -> None:
    """A 0.8 m box just in front of the person hides the legs; the head still gives the position."""
    px, py = 2.4, 0.2
    box = Box(px - 0.75, px - 0.45, py - 0.45, py + 0.45, 0.0, 0.8)
    frame = noisy(render([box] + person(px, py)), seed=5)
    people = detect_people(frame, CAMERA_HEIGHT, CFG)
    assert len(people) == 1
    assert off(people[0], px, py) < 0.05


@pytest.mark.parametrize("distance", [1.5, 2.5, 4.0])
def test_wide_wall_is_not_a_person(distance: float) -> None:
    """From 1.5 m a wall fills the view up to 2.17 m "high": person-like height, but far too wide and cut."""
    frame = noisy(render([Box(distance, distance + 0.2, -5.0, 5.0, 0.0, 3.0)]), seed=6)
    assert detect_people(frame, CAMERA_HEIGHT, CFG) == []


def test_wall_lower_than_the_field_of_view_is_not_a_person() -> None:
    """A 1.8 m partition: its whole top is visible and person-high, but it is 3 m wide and flat on top."""
    frame = noisy(render([Box(3.0, 3.1, -1.5, 1.5, 0.0, 1.8)]), seed=7)
    assert detect_people(frame, CAMERA_HEIGHT, CFG) == []


def test_pillar_cut_by_the_top_edge_is_not_a_person() -> None:
    """A narrow pillar taller than the view: person-wide, but its top is cut, so its height is unknown."""
    frame = render([Cylinder(1.6, 0.0, 0.2, 0.0, 3.0)])
    assert detect_people(frame, CAMERA_HEIGHT, CFG) == []


@pytest.mark.parametrize("bearing_deg", [-33.0, 33.0])
def test_a_person_cut_by_the_side_of_the_view_is_partial_and_a_wall_end_is_nobody(bearing_deg: float) -> None:
    """The Kinect v2 sees +/- 35 deg: a person at 33 deg has an arm and a shoulder out of view but is kept,
    flagged partial, so the whole field of view serves; a wall's end in view for 0.5 m is not a person."""
    b = math.radians(bearing_deg)
    px, py = 2.0 * math.cos(b), 2.0 * math.sin(b)
    edge = math.radians(35.0)
    wall_end = Box(3.0, 3.2, -3.0 * math.tan(edge) + 0.5, 5.0, 0.0, 2.0) if bearing_deg > 0 else Box(3.0, 3.2, -5.0, 3.0 * math.tan(edge) - 0.5, 0.0, 2.0)
    frame = noisy(render(person(px, py) + [wall_end]), seed=12)
    (p,) = detect_people(frame, CAMERA_HEIGHT, CFG)
    assert p.partial and off(p, px, py) < 0.15


def test_invalid_side_bands_count_as_the_edge_of_the_view() -> None:
    """Registered Kinect v1 images have ragged invalid bands at their sides, as person.pcd has."""
    intr = KINECT_V1_REGISTERED
    walker = person(2.0, -0.3)

    def seen(shapes: list) -> list:
        depth = render(shapes, intr=intr).depth_m.copy()
        depth[:, :20] = np.nan
        depth[::3, 20:24] = np.nan
        return detect_people(DepthFrame(0.0, depth, intr), CAMERA_HEIGHT, DetectorConfig(stride=1))

    # A person whose side runs into the invalid band is kept, as partial ...
    (edge,) = seen(person(2.0, 0.95))
    assert edge.partial and abs(edge.y - 0.95) < 0.2
    # ... and a wall whose visible 0.6 m end runs into it is not reported.
    people = seen(walker + [Box(2.5, 2.6, 0.8, 5.0, 0.0, 2.0)])
    assert len(people) == 1 and off(people[0], 2.0, -0.3) < 0.05 and not people[0].partial


def test_person_next_to_a_wall() -> None:
    frame = noisy(render([Box(1.0, 4.0, 1.2, 1.4, 0.0, 2.6)] + person(2.5, 0.4)), seed=8)
    people = detect_people(frame, CAMERA_HEIGHT, CFG)
    assert len(people) == 1
    assert off(people[0], 2.5, 0.4) < 0.05


@pytest.mark.parametrize("intr", [KINECT_V2_DEPTH, KINECT_V2_DEPTH.scaled(2)], ids=["512x424", "256x212"])
def test_corridor_with_walls_and_low_boxes(intr: CameraIntrinsics) -> None:
    """Two people in a corridor: side walls running out of the view, a back wall taller than the ceiling
    band (its noisy footprint spreads into cells of all heights), and low boxes. Only the people count."""
    walls = [Box(4.2, 4.4, -5.0, 5.0, 0.0, 2.5), Box(0.0, 6.0, 1.5, 1.7, 0.0, 2.5), Box(0.0, 6.0, -1.7, -1.5, 0.0, 2.5)]
    boxes = [Box(1.5, 1.9, -1.0, -0.6, 0.0, 0.5), Box(2.6, 3.0, 0.6, 1.0, 0.0, 0.7)]
    frame = noisy(render(walls + boxes + person(2.0, 0.4) + person(3.2, -0.6, 1.65), intr=intr), seed=10)
    people = detect_people(frame, CAMERA_HEIGHT, CFG)
    assert len(people) == 2
    near, far = people
    assert off(near, 2.0, 0.4) < 0.05 and near.height == pytest.approx(1.75, abs=0.05)
    assert off(far, 3.2, -0.6) < 0.05 and far.height == pytest.approx(1.65, abs=0.05)


def test_result_does_not_depend_on_the_depth_array_layout_or_on_earlier_frames() -> None:
    """The detector is a pure function of the frame: float64 or strided depth, or other cameras and strides
    seen in between, change nothing."""

    def summary(frame: DepthFrame, cfg: DetectorConfig = CFG) -> list[tuple]:
        return [(p.x, p.y, p.height, tuple(p.head), p.n_points, p.score, p.bbox) for p in detect_people(frame, CAMERA_HEIGHT, cfg)]

    frame = noisy(render(person(2.2, -0.3) + person(3.0, 0.6, 1.6) + [Box(1.4, 1.8, 0.1, 0.5, 0.0, 0.6)]), seed=11)
    first = summary(frame)
    assert len(first) == 2
    as_float64 = DepthFrame(0.0, frame.depth_m.astype(np.float64), frame.intrinsics)
    fortran = DepthFrame(0.0, np.asfortranarray(frame.depth_m), frame.intrinsics)
    padded = np.full((frame.depth_m.shape[0], 2 * frame.depth_m.shape[1]), np.nan, dtype=np.float32)
    padded[:, ::2] = frame.depth_m
    strided = DepthFrame(0.0, padded[:, ::2], frame.intrinsics)
    for other in (as_float64, fortran, strided):
        assert summary(other) == first
    summary(render(person(2.0, 0.0), intr=KINECT_V1_REGISTERED))
    summary(frame, DetectorConfig(stride=3))
    assert summary(frame) == first

def test_a_group_of_three_shoulder_to_shoulder_is_three_people() -> None:
    """One cluster on the floor grid; the heads, with the shoulders' dip between them, split it."""
    ys = (-0.5, 0.0, 0.5)
    heights = (1.62, 1.85, 1.7)
    shapes = [part for y, h in zip(ys, heights) for part in person(2.6, y, h)]
    people = sorted(detect_people(noisy(render(shapes), seed=13), CAMERA_HEIGHT, CFG), key=lambda p: p.y)
    assert len(people) == 3
    for p, y, h in zip(people, ys, heights):
        assert off(p, 2.6, y) < 0.08 and p.height == pytest.approx(h, abs=0.05)


def test_a_person_with_arms_out_is_a_person() -> None:
    """1.54 m from hand to hand: far beyond any footprint limit, but the head and shoulders are a person's."""
    (p,) = detect_people(noisy(render(person(2.4, 0.2, arms_out=True)), seed=14), CAMERA_HEIGHT, CFG)
    assert off(p, 2.4, 0.2) < 0.05 and p.height == pytest.approx(1.75, abs=0.05)


def office_chair(x: float, y: float) -> list:
    """An office chair 1.0 m tall facing the camera: star base, gas column, seat, armrests, backrest."""
    return [
        Box(x - 0.3, x + 0.3, y - 0.3, y + 0.3, 0.03, 0.09),
        Cylinder(x, y, 0.03, 0.09, 0.42),
        Box(x - 0.23, x + 0.23, y - 0.23, y + 0.23, 0.42, 0.48),
        Box(x - 0.15, x + 0.15, y - 0.3, y - 0.25, 0.62, 0.66),
        Box(x - 0.15, x + 0.15, y + 0.25, y + 0.3, 0.62, 0.66),
        Box(x + 0.2, x + 0.25, y - 0.23, y + 0.23, 0.5, 1.0),
    ]


def robot(x: float, y: float, headed: bool) -> list:
    """A person-sized service robot: a 0.45 m column, 1.35 m tall, or 1.05 m with a 0.25 m "head" on top."""
    if not headed:
        return [Box(x - 0.22, x + 0.22, y - 0.22, y + 0.22, 0.0, 1.35)]
    return [Box(x - 0.22, x + 0.22, y - 0.22, y + 0.22, 0.0, 1.05), Box(x - 0.12, x + 0.12, y - 0.12, y + 0.12, 1.05, 1.35)]


@pytest.mark.parametrize(
    "what, shapes",
    [
        ("office chair", office_chair(2.0, 0.3)),
        ("robot column", robot(2.5, -0.2, headed=False)),
        ("robot with a head", robot(2.5, -0.2, headed=True)),
        ("floor lamp", [Cylinder(2.2, 0.0, 0.025, 0.0, 1.7), Cylinder(2.2, 0.0, 0.15, 0.03, 0.05)]),
        ("lamp with a shade", [Cylinder(2.2, 0.0, 0.025, 0.0, 1.5), Cylinder(2.2, 0.0, 0.18, 1.5, 1.75)]),
        ("cabinet", [Box(3.0, 3.45, -0.4, 0.4, 0.0, 1.2)]),
        ("coat stand", [Cylinder(2.3, 0.2, 0.02, 0.0, 1.75), Cylinder(2.3, 0.2, 0.2, 0.0, 0.03), Cylinder(2.3, 0.2, 0.22, 1.0, 1.6)]),
        ("tall box", [Box(2.8, 3.1, 0.3, 0.8, 0.0, 1.6)]),
    ],
    ids=lambda v: v if isinstance(v, str) else "",
)
def test_furniture_poles_and_robots_are_not_people(what: str, shapes: list) -> None:
    for distance_shift in (0.0, 1.2):
        moved = [_shifted(s, distance_shift) for s in shapes]
        found = detect(noisy(render(moved), seed=15), Floor.from_mount(CAMERA_HEIGHT, 0.0), CFG)
        assert found.people == [], f"{what} at +{distance_shift} m taken for a person"


def _shifted(shape: Cylinder | Box | Sphere | Ellipse, dx: float) -> Cylinder | Box | Sphere | Ellipse:
    if isinstance(shape, Box):
        return Box(shape.x0 + dx, shape.x1 + dx, shape.y0, shape.y1, shape.z0, shape.z1)
    return replace(shape, x=shape.x + dx)


def test_a_person_touching_a_desk_is_told_from_it() -> None:
    """A 0.75 m desk with a monitor, the person's hip against its side: one cluster, but the desk is not
    the person's, and the person is placed where they stand."""
    desk = [Box(2.0, 2.8, -1.3, -0.3, 0.72, 0.75), Box(2.0, 2.05, -1.3, -0.3, 0.0, 0.72), Box(2.6, 2.65, -1.0, -0.5, 0.75, 1.15)]
    people = detect_people(noisy(render(desk + person(2.4, -0.12)), seed=16), CAMERA_HEIGHT, CFG)
    assert len(people) == 1 and off(people[0], 2.4, -0.12) < 0.06


def test_mixed_pixels_between_a_person_and_the_wall_behind_do_not_join_them() -> None:
    """Time-of-flight cameras mix near and far at depth edges: 20 % of the edge pixels get a depth
    anywhere between the person and the wall 1 m behind. The person stays a person."""
    frame = render([Box(3.3, 3.4, -3.0, 3.0, 0.0, 2.0)] + person(2.2, 0.1))
    depth = frame.depth_m.astype(np.float64)
    rng = np.random.default_rng(17)
    right = np.zeros(depth.shape, dtype=bool)
    right[:, :-1] = np.abs(np.diff(depth, axis=1)) > 0.3
    rows, cols = np.nonzero(right & (rng.random(depth.shape) < 0.2))
    blend = rng.random(len(rows))
    depth[rows, cols] = (1 - blend) * depth[rows, cols] + blend * depth[rows, cols + 1]
    mixed = noisy(DepthFrame(0.0, depth.astype(np.float32), frame.intrinsics), seed=18)
    (p,) = detect_people(mixed, CAMERA_HEIGHT, CFG)
    assert off(p, 2.2, 0.1) < 0.06


def test_a_tall_person_at_the_follow_distance_is_left_to_the_close_range_blob() -> None:
    """1.95 m tall, 0.9 m from the camera: the head is above the view, so the full-body detector cannot
    measure them; the close-range blob finds them (the pipeline uses it near a tracked target)."""
    frame = noisy(render(person(0.9, 0.05, 1.95)), seed=19)
    found = detect(frame, Floor.from_mount(CAMERA_HEIGHT, 0.0), CFG)
    assert found.people == [] and any("top of the image" in r.reason for r in found.rejected)
    blob = nearest_blob(frame, CFG)
    assert blob is not None and abs(blob.y - 0.05) < 0.1


def test_short_and_floating_objects_are_not_people() -> None:
    shapes = [Box(2.0, 2.4, -0.2, 0.2, 0.0, 0.7), Box(3.0, 3.2, 0.5, 0.7, 1.2, 1.4)]  # a crate, a shelf item
    assert detect_people(render(shapes), CAMERA_HEIGHT, CFG) == []


def test_person_too_close_falls_back_to_the_nearest_blob() -> None:
    """At 0.7 m the head is above the field of view: no full-body detection, but the blob is found."""
    frame = noisy(render(person(0.7, 0.1)), seed=9)
    assert detect_people(frame, CAMERA_HEIGHT, CFG) == []
    blob = nearest_blob(frame, CFG)
    assert blob is not None
    assert blob.bearing == pytest.approx(math.atan2(0.1, 0.7), abs=math.radians(2))
    assert 0.45 < blob.x < 0.7 and blob.depth < 0.7


def test_nearest_blob_prefers_the_nearer_of_two() -> None:
    frame = render(person(1.0, -0.3) + person(1.6, 0.4))
    blob = nearest_blob(frame, CFG, BlobBox(half_width=1.0))
    assert blob is not None and blob.y < 0


def test_beyond_max_range_is_ignored() -> None:
    frame = render(person(4.8, 0.0))
    assert detect_people(frame, CAMERA_HEIGHT, CFG) == []


# --- Degenerate input -------------------------------------------------------------------------------


@pytest.mark.parametrize("value", [np.nan, 0.0, np.inf, -np.inf, -1.0])
def test_uniformly_invalid_frames_give_nothing(value: float) -> None:
    frame = DepthFrame(0.0, np.full((424, 512), value, dtype=np.float32), KINECT_V2_DEPTH)
    assert detect_people(frame, CAMERA_HEIGHT, CFG) == []
    assert nearest_blob(frame, CFG) is None


_SMALL = CameraIntrinsics(24, 18, 20.0, 20.0, 11.5, 8.5)


@settings(max_examples=150, deadline=None)
@given(
    depth=hnp.arrays(
        np.float32,
        st.tuples(st.integers(1, 18), st.integers(1, 24)),
        elements=st.floats(width=32, allow_nan=True, allow_infinity=True),
    ),
    stride=st.integers(1, 4),
    camera_height=st.floats(0.2, 3.0),
    tilt=st.floats(-1.5, 1.5),
)
def test_garbage_never_raises(depth: np.ndarray, stride: int, camera_height: float, tilt: float) -> None:
    frame = DepthFrame(0.0, depth, _SMALL)
    cfg = DetectorConfig(stride=stride, min_points=1)
    for p in detect_people(frame, camera_height, cfg, tilt=tilt):
        assert math.isfinite(p.x) and math.isfinite(p.y) and np.all(np.isfinite(p.head))
        assert cfg.min_person_height <= p.height <= cfg.max_person_height
    blob = nearest_blob(frame, cfg, BlobBox(min_points=1), tilt=tilt)
    assert blob is None or (math.isfinite(blob.x) and math.isfinite(blob.bearing))
    # With a tracked target expected somewhere, and the last frame's floor as the start of the fit.
    prior = Floor.from_mount(camera_height, tilt)
    found = detect(frame, prior, cfg, near=(1.0, 0.2), floor_hint=Floor(prior.up, camera_height, True, 100))
    assert found.near is None or all(math.isfinite(v) for v in found.near)
    assert math.isfinite(found.floor.height) and abs(found.floor.height - camera_height) <= cfg.floor_max_height_error + 1e-9


# --- The real capture ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def person_frame() -> DepthFrame:
    return depth_frame_from_pcd(read_pcd(PERSON_PCD))


@pytest.mark.parametrize("stride", [1, 2, 4])
def test_nearest_blob_finds_the_person_in_person_pcd(person_frame: DepthFrame, stride: int) -> None:
    blob = nearest_blob(person_frame, DetectorConfig(stride=stride))
    assert blob is not None
    assert blob.centroid[2] == pytest.approx(0.754, abs=0.02)
    assert blob.centroid[0] == pytest.approx(-0.091, abs=0.01)
    # -6.9 deg in the optical convention atan2(x, z); in Fk (REP-103) the person is to the left: y > 0.
    assert math.degrees(math.atan2(blob.centroid[0], blob.centroid[2])) == pytest.approx(-6.9, abs=0.5)
    assert blob.y > 0
    assert math.degrees(blob.bearing) == pytest.approx(6.9, abs=0.5)
    assert blob.n_points == pytest.approx(46700 / stride**2, rel=0.05)
    r0, c0, r1, c1 = blob.bbox
    assert (r0, c0) == pytest.approx((163, 116), abs=stride + 1)
    assert blob.as_json()["points"] == blob.n_points and "(left)" in blob.describe()


@pytest.mark.parametrize("camera_height", [1.0, 1.3, 1.6])
def test_detect_people_on_person_pcd_is_sane(person_frame: DepthFrame, camera_height: float) -> None:
    people = detect_people(person_frame, camera_height, CFG)
    for p in people:
        assert CFG.min_person_height <= p.height <= CFG.max_person_height
        assert 0 < p.range <= CFG.max_range and abs(p.bearing) < math.radians(40)
        assert np.all(np.isfinite(p.head)) and 0.5 < p.head[2] < 4.0
        assert 0 < p.score <= 1
    # The close person is in view from head to chest (the head's top is not cut) and is found.
    near = [p for p in people if p.range < 1.1]
    assert len(near) == 1
    assert near[0].y > 0 and near[0].x == pytest.approx(0.8, abs=0.1)
    assert near[0].height == pytest.approx(camera_height + 0.117, abs=0.03)


def test_a_decimated_frame_is_read_as_the_sensor_pixels_it_holds() -> None:
    """A frame rendered at every 2nd pixel (decimation 2) gives what the full frame gives at stride 2."""
    from pfd.core.readings import KINECT_V2_DEPTH
    from pfd.geometry import Pose2D
    from pfd.sim_drivers.people import standing_people
    from pfd.sim_drivers.raycast import Prisms, Scene, render_depth

    box = Prisms.from_polygons([np.array([[1.4, -0.9], [1.8, -0.9], [1.8, -0.5], [1.4, -0.5]])], [0.0], [0.7])
    scene = Scene(box, standing_people(np.array([[2.5, 0.3], [3.2, -0.6]])))
    full = DepthFrame(0.0, render_depth(Pose2D(), 1.3, KINECT_V2_DEPTH, scene, 1), KINECT_V2_DEPTH)
    half = DepthFrame(0.0, render_depth(Pose2D(), 1.3, KINECT_V2_DEPTH, scene, 2), KINECT_V2_DEPTH.scaled(2), decimation=2)
    cfg = DetectorConfig(stride=2)
    a, b = detect_people(full, 1.3, cfg), detect_people(half, 1.3, cfg)
    assert len(a) == len(b) == 2
    for p, q in zip(a, b):
        assert (p.x, p.y, p.height, p.n_points) == pytest.approx((q.x, q.y, q.height, q.n_points))
