"""Detector tests on analytically rendered depth frames (exact ground truth) and on the real person.pcd."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from pfd.config import DetectorConfig
from pfd.drivers.interfaces import (
    KINECT_V1_REGISTERED,
    KINECT_V2_DEPTH,
    CameraIntrinsics,
    DepthFrame,
)
from pfd.perception.detector import BlobBox, detect_people, nearest_blob
from pfd.perception.pcd import depth_frame_from_pcd, read_pcd

PERSON_PCD = Path(__file__).parent / "data" / "person.pcd"
CAMERA_HEIGHT = 1.3

# --- A tiny analytic ray caster -----------------------------------------------------------------
# World frame: X forward, Y left, Z up; the camera sits at (0, 0, h) looking along +X, pitched down by tilt.


@dataclass(frozen=True)
class Cylinder:
    """A vertical cylinder (with its top cap) standing at (x, y)."""

    x: float
    y: float
    radius: float
    z0: float
    z1: float


@dataclass(frozen=True)
class Sphere:
    x: float
    y: float
    z: float
    radius: float


@dataclass(frozen=True)
class Box:
    """An axis-aligned box [x0, x1] x [y0, y1] x [z0, z1]."""

    x0: float
    x1: float
    y0: float
    y1: float
    z0: float
    z1: float


def person(x: float, y: float, height: float = 1.75) -> list[Cylinder | Sphere]:
    """Torso-and-legs cylinder up to the shoulders, and a round head on top."""
    head_r = 0.11
    return [Cylinder(x, y, 0.2, 0.0, height - 2.2 * head_r - 0.03), Sphere(x, y, height - head_r, head_r)]


def _rays(intr: CameraIntrinsics, tilt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World-frame direction of each pixel's ray, scaled so that the optical z component is 1 (t = depth)."""
    u = np.arange(intr.width) + intr.pixel_offset
    v = np.arange(intr.height) + intr.pixel_offset
    xo = ((u - intr.cx) / intr.fx)[None, :] * np.ones((intr.height, 1))
    yo = ((v - intr.cy) / intr.fy)[:, None] * np.ones((1, intr.width))
    c, s = math.cos(tilt), math.sin(tilt)
    # optical x -> world (0, -1, 0); optical y -> (-sin, 0, -cos); optical z -> (cos, 0, -sin)
    return c - s * yo, -xo, -s - c * yo


def render(
    shapes: list, intr: CameraIntrinsics = KINECT_V2_DEPTH, h: float = CAMERA_HEIGHT, tilt: float = 0.0, floor: bool = True
) -> DepthFrame:
    dx, dy, dz = _rays(intr, tilt)
    best = np.full(dx.shape, np.inf)

    def take(t: np.ndarray, ok: np.ndarray) -> None:
        np.minimum(best, np.where(ok & (t > 1e-6), t, np.inf), out=best)

    with np.errstate(divide="ignore", invalid="ignore"):
        if floor:
            take(-h / dz, dz < 0)
        for sh in shapes:
            if isinstance(sh, Cylinder):
                ox, oy = -sh.x, -sh.y
                a = dx**2 + dy**2
                b = 2 * (ox * dx + oy * dy)
                cc = ox**2 + oy**2 - sh.radius**2
                disc = b**2 - 4 * a * cc
                t = (-b - np.sqrt(disc)) / (2 * a)
                zt = h + t * dz
                take(t, (disc >= 0) & (zt >= sh.z0) & (zt <= sh.z1))
                tc = (sh.z1 - h) / dz
                take(tc, (dx * tc + ox) ** 2 + (dy * tc + oy) ** 2 <= sh.radius**2)
            elif isinstance(sh, Sphere):
                ox, oy, oz = -sh.x, -sh.y, h - sh.z
                a = dx**2 + dy**2 + dz**2
                b = 2 * (ox * dx + oy * dy + oz * dz)
                cc = ox**2 + oy**2 + oz**2 - sh.radius**2
                disc = b**2 - 4 * a * cc
                take((-b - np.sqrt(disc)) / (2 * a), disc >= 0)
            else:
                lo = np.full(dx.shape, -np.inf)
                hi = np.full(dx.shape, np.inf)
                for o, d, p0, p1 in ((0.0, dx, sh.x0, sh.x1), (0.0, dy, sh.y0, sh.y1), (h, dz, sh.z0, sh.z1)):
                    t0, t1 = (p0 - o) / d, (p1 - o) / d
                    lo = np.maximum(lo, np.where(d == 0, np.where((o >= p0) & (o <= p1), -np.inf, np.inf), np.minimum(t0, t1)))
                    hi = np.minimum(hi, np.where(d == 0, np.where((o >= p0) & (o <= p1), np.inf, -np.inf), np.maximum(t0, t1)))
                take(lo, lo <= hi)
    depth = np.where(np.isfinite(best), best, np.nan).astype(np.float32)
    return DepthFrame(t=0.0, depth_m=depth, intrinsics=intr)


def noisy(frame: DepthFrame, seed: int = 0, sigma_1m: float = 0.0015, dropout: float = 0.02) -> DepthFrame:
    """Kinect-like range noise growing with range squared, and missing pixels."""
    rng = np.random.default_rng(seed)
    d = frame.depth_m.astype(np.float64)
    d = d + rng.normal(0.0, 1.0, d.shape) * sigma_1m * d**2
    d[rng.random(d.shape) < dropout] = np.nan
    return DepthFrame(t=frame.t, depth_m=d.astype(np.float32), intrinsics=frame.intrinsics)


CFG = DetectorConfig()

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
    assert math.hypot(p.x - px, p.y - py) < 0.05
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
    assert math.hypot(people[0].x - 2.5, people[0].y + 0.4) < 0.05
    assert people[0].height == pytest.approx(1.65, abs=0.05)


def test_plain_cylinder_is_located_at_its_axis() -> None:
    """A flat-topped cylinder, as a simple simulator might draw a person: the axis, not the near surface."""
    frame = render([Cylinder(2.2, 0.3, 0.22, 0.0, 1.7)])
    (p,) = detect_people(frame, CAMERA_HEIGHT, CFG)
    assert math.hypot(p.x - 2.2, p.y - 0.3) < 0.05


@pytest.mark.parametrize("tilt_deg", [-10.0, 8.0, 15.0])
def test_tilted_camera(tilt_deg: float) -> None:
    tilt = math.radians(tilt_deg)
    frame = render(person(2.6, 0.3), tilt=tilt)
    (p,) = detect_people(frame, CAMERA_HEIGHT, CFG, tilt=tilt)
    assert math.hypot(p.x - 2.6, p.y - 0.3) < 0.05
    assert p.height == pytest.approx(1.75, abs=0.05)


def test_pixel_offset_convention_is_honoured() -> None:
    intr = CameraIntrinsics(320, 240, 200.0, 200.0, 160.0, 120.0, pixel_offset=0.5)
    frame = render(person(2.0, 0.5), intr=intr)
    (p,) = detect_people(frame, CAMERA_HEIGHT, DetectorConfig(stride=1))
    assert math.hypot(p.x - 2.0, p.y - 0.5) < 0.05


# --- Several people, occlusion, non-people ----------------------------------------------------------


def test_two_people_apart() -> None:
    frame = noisy(render(person(2.0, 0.6) + person(3.0, -0.5, 1.6)), seed=3)
    people = detect_people(frame, CAMERA_HEIGHT, CFG)
    assert len(people) == 2
    near, far = people  # nearest first
    assert math.hypot(near.x - 2.0, near.y - 0.6) < 0.05
    assert math.hypot(far.x - 3.0, far.y + 0.5) < 0.05


def test_two_people_shoulder_to_shoulder_are_split() -> None:
    """Their footprints touch, so the grid merges them; the two heads split the cluster again."""
    frame = noisy(render(person(2.5, 0.23) + person(2.5, -0.23, 1.65)), seed=4)
    people = sorted(detect_people(frame, CAMERA_HEIGHT, CFG), key=lambda p: -p.y)
    assert len(people) == 2
    assert math.hypot(people[0].x - 2.5, people[0].y - 0.23) < 0.08
    assert math.hypot(people[1].x - 2.5, people[1].y + 0.23) < 0.08


def test_low_obstacle_hiding_the_legs() -> None:
    """A 0.8 m box just in front of the person hides the legs; the head still gives the position."""
    px, py = 2.4, 0.2
    box = Box(px - 0.75, px - 0.45, py - 0.45, py + 0.45, 0.0, 0.8)
    frame = noisy(render([box] + person(px, py)), seed=5)
    people = detect_people(frame, CAMERA_HEIGHT, CFG)
    assert len(people) == 1
    assert math.hypot(people[0].x - px, people[0].y - py) < 0.05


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


def test_clusters_running_off_the_side_of_the_view_are_not_people() -> None:
    """Half a person at the image's edge, and a wall's end in view for 0.5 m: both widths are unknown."""
    edge = math.radians(35.0)  # the Kinect v2 depth camera sees +/- 35 deg
    px, py = 2.0 * math.cos(edge), 2.0 * math.sin(edge)
    wall_end = Box(3.0, 3.2, -3.0 * math.tan(edge) + 0.5, 5.0, 0.0, 2.0)  # 0.5 m of it inside the view on the right
    frame = render(person(px, py) + [wall_end])
    assert detect_people(frame, CAMERA_HEIGHT, CFG) == []


def test_invalid_side_bands_count_as_the_edge_of_the_view() -> None:
    """Registered Kinect v1 images have ragged invalid bands at their sides, as person.pcd has."""
    intr = KINECT_V1_REGISTERED
    walker = person(2.0, -0.3)

    def seen(shapes: list) -> list:
        depth = render(shapes, intr=intr).depth_m.copy()
        depth[:, :20] = np.nan
        depth[::3, 20:24] = np.nan
        return detect_people(DepthFrame(0.0, depth, intr), CAMERA_HEIGHT, DetectorConfig(stride=1))

    # A free-standing 0.45 m wide, 2 m tall panel is person-like for depth alone ...
    assert len(seen(walker + [Box(2.5, 2.6, 0.8, 1.25, 0.0, 2.0)])) == 2
    # ... but a wall whose visible 0.6 m end runs into the invalid band is not reported.
    people = seen(walker + [Box(2.5, 2.6, 0.8, 5.0, 0.0, 2.0)])
    assert len(people) == 1 and math.hypot(people[0].x - 2.0, people[0].y + 0.3) < 0.05


def test_person_next_to_a_wall() -> None:
    frame = noisy(render([Box(1.0, 4.0, 1.2, 1.4, 0.0, 2.6)] + person(2.5, 0.4)), seed=8)
    people = detect_people(frame, CAMERA_HEIGHT, CFG)
    assert len(people) == 1
    assert math.hypot(people[0].x - 2.5, people[0].y - 0.4) < 0.05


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
    assert math.hypot(near.x - 2.0, near.y - 0.4) < 0.05 and near.height == pytest.approx(1.75, abs=0.05)
    assert math.hypot(far.x - 3.2, far.y + 0.6) < 0.05 and far.height == pytest.approx(1.65, abs=0.05)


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
    from pfd.drivers.interfaces import KINECT_V2_DEPTH
    from pfd.geometry import Pose2D
    from pfd.sim_drivers.raycast import Prisms, Scene, render_depth

    box = Prisms.from_polygons([np.array([[1.4, -0.9], [1.8, -0.9], [1.8, -0.5], [1.4, -0.5]])], [0.0], [0.7])
    scene = Scene(box).with_people(np.array([[2.5, 0.3], [3.2, -0.6]]))
    full = DepthFrame(0.0, render_depth(Pose2D(), 1.3, KINECT_V2_DEPTH, scene, 1), KINECT_V2_DEPTH)
    half = DepthFrame(0.0, render_depth(Pose2D(), 1.3, KINECT_V2_DEPTH, scene, 2), KINECT_V2_DEPTH.scaled(2), decimation=2)
    cfg = DetectorConfig(stride=2)
    a, b = detect_people(full, 1.3, cfg), detect_people(half, 1.3, cfg)
    assert len(a) == len(b) == 2
    for p, q in zip(a, b):
        assert (p.x, p.y, p.height, p.n_points) == pytest.approx((q.x, q.y, q.height, q.n_points))
