"""Ray casting against hand-computed cases and brute-force references, property tests of the ray intervals, the
tilted camera and the Kinect v2's artefacts."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pfd.core.readings import KINECT_V2_DEPTH, CameraIntrinsics
from pfd.geometry import Pose2D, point_in_polygon
from pfd.sim_drivers.course import load_course
from pfd.config import PfdConfig
from pfd.sim_drivers.people import DEFAULT_HEIGHT, HIP_WIDTH, LEG_RADIUS, PART_NAMES, PARTS, Crowd, standing_people
from pfd.sim_drivers.raycast import (
    DARK_CLOTHING_DROPOUT,
    EDGE_JUMP,
    FLYING_PIXELS,
    HAIR_DROPOUT,
    KINECT_V2_MAX_RANGE,
    KINECT_V2_MIN_RANGE,
    Ellipses,
    Prisms,
    Scene,
    cast_scan,
    ray_ellipse_intervals,
    ray_prism_intervals,
    render_depth,
    scene_intervals,
)
from pfd.sim_drivers.world import S300_ANGLES, World

CAMERA_HEIGHT = 1.3
ARTEFACTS = {"flying_pixels": FLYING_PIXELS, "hair_dropout": HAIR_DROPOUT, "clothing_dropout": DARK_CLOTHING_DROPOUT}


def box(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])


def scene_of(boxes: list[tuple[np.ndarray, float]], people: list[tuple[float, float]] = ()) -> Scene:
    prisms = Prisms.from_polygons([b for b, _ in boxes], 0.0, [h for _, h in boxes])
    return Scene(prisms, standing_people(np.array(people, dtype=float).reshape(-1, 2)))


def test_box_at_known_distance_gives_exact_range() -> None:
    scene = scene_of([(box(2.0, -0.5, 2.4, 0.5), 1.0)])
    ranges = cast_scan([0.0, 0.0], 0.0, [0.0, math.atan2(0.4, 2.0), 0.2, math.pi], 0.24, scene, 29.96)
    assert ranges[0] == pytest.approx(2.0, abs=1e-12)
    assert ranges[1] == pytest.approx(math.hypot(2.0, 0.4), abs=1e-12)
    assert ranges[2] == pytest.approx(2.0 / math.cos(0.2), abs=1e-12)
    assert ranges[3] == math.inf


def test_scan_respects_heading_and_origin() -> None:
    scene = scene_of([(box(-0.2, 3.0, 0.2, 3.5), 1.0)])
    ranges = cast_scan([0.0, 1.0], math.pi / 2, [0.0], 0.24, scene, 29.96)
    assert ranges[0] == pytest.approx(2.0)


def test_obstacle_lower_than_scan_plane_is_invisible_to_laser() -> None:
    low = scene_of([(box(1.0, -0.5, 1.4, 0.5), 0.2)])
    assert cast_scan([0.0, 0.0], 0.0, [0.0], 0.24, low, 29.96)[0] == math.inf
    assert cast_scan([0.0, 0.0], 0.0, [0.0], 0.1, low, 29.96)[0] == pytest.approx(1.0)


def test_person_legs_are_seen_by_laser_and_range_max_caps() -> None:
    scene = scene_of([], people=[(3.0, 0.0)])  # standing, facing +x: the legs side by side across the beams
    lateral, radius = (HIP_WIDTH / 2 - LEG_RADIUS) * DEFAULT_HEIGHT, LEG_RADIUS * DEFAULT_HEIGHT
    at_leg = [math.atan2(lateral, 3.0), -math.atan2(lateral, 3.0)]
    ranges = cast_scan([0.0, 0.0], 0.0, [*at_leg, 0.0], 0.24, scene, 29.96)
    assert ranges[:2] == pytest.approx([math.hypot(3.0, lateral) - radius] * 2, abs=1e-12)
    assert ranges[2] == math.inf  # straight between the legs
    assert cast_scan([0.0, 0.0], 0.0, at_leg, 0.24, scene, 2.0)[0] == math.inf


def test_ray_ellipse_interval() -> None:
    circle = Ellipses.circles([[5.0, 0.0]], 1.0, 0.0, 1.0)
    s_in, s_out = ray_ellipse_intervals([0.0, 0.0], [[1.0, 0.0], [0.0, 1.0]], circle)
    assert (s_in[0, 0], s_out[0, 0]) == pytest.approx((4.0, 6.0))
    assert s_in[0, 1] > s_out[0, 1]
    # An ellipse 2 m along its axis at 90 degrees (y) and 0.5 m across it (x): the ray along x crosses its width.
    tall = Ellipses(*(np.array([v]) for v in (5.0, 0.0, 0.0, 1.0, 2.0, 0.5, 0.0, 1.0)), np.zeros(1, dtype=np.int8))
    s_in, s_out = ray_ellipse_intervals([0.0, 0.0], [[1.0, 0.0], [0.0, 1.0], [1.0, 0.5]], tall)
    assert (s_in[0, 0], s_out[0, 0]) == pytest.approx((4.5, 5.5))
    assert s_in[0, 1] > s_out[0, 1]
    assert s_in[0, 2] > s_out[0, 2]  # y = 0.5 x reaches 2.5 m off the axis at x = 5: outside


ellipses = st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(-np.pi, np.pi), st.floats(0.02, 3.0), st.floats(0.02, 3.0))


@settings(max_examples=200, deadline=None)
@given(e=ellipses, ox=st.floats(-10, 10), oy=st.floats(-10, 10), angle=st.floats(-np.pi, np.pi))
def test_ray_ellipse_interval_property(e: tuple[float, ...], ox: float, oy: float, angle: float) -> None:
    cx, cy, phi, a, b = e
    shape = Ellipses(*(np.array([v]) for v in (cx, cy, math.cos(phi), math.sin(phi), a, b, 0.0, 1.0)), np.zeros(1, dtype=np.int8))

    def inside(p: np.ndarray) -> np.ndarray:
        q = p - [cx, cy]
        u = q @ [math.cos(phi), math.sin(phi)]
        v = q @ [-math.sin(phi), math.cos(phi)]
        return (u / a) ** 2 + (v / b) ** 2 < 1.0

    origin = np.array([ox, oy])
    d = np.array([math.cos(angle), math.sin(angle)])
    s_in, s_out = (float(x[0, 0]) for x in ray_ellipse_intervals(origin, d[None, :], shape))
    if s_in > s_out:
        assert not inside(origin + np.linspace(-30, 30, 20001)[:, None] * d).any()
        return
    if s_out - s_in > 1e-6:
        assert inside(origin + (s_in + s_out) / 2 * d)
    assert not inside(origin + (s_in - 1e-6) * d)
    assert not inside(origin + (s_out + 1e-6) * d)


def test_parallel_ray_outside_polygon_misses() -> None:
    prisms = Prisms.from_polygons([box(1.0, 1.0, 2.0, 2.0)], 0.0, 1.0)
    s_in, s_out = ray_prism_intervals([0.0, 0.0], [[1.0, 0.0]], prisms)
    assert s_in[0, 0] > s_out[0, 0]


def test_polygons_with_different_vertex_counts_share_one_layout() -> None:
    tri = np.array([[3.0, -1.0], [4.0, 0.0], [3.0, 1.0]])
    prisms = Prisms.from_polygons([box(1.0, 2.0, 2.0, 3.0), tri], 0.0, [1.0, 2.0])
    s_in, s_out = ray_prism_intervals([0.0, 0.0], [[1.0, 0.0]], prisms)
    assert s_in[0, 0] > s_out[0, 0]
    assert (s_in[1, 0], s_out[1, 0]) == pytest.approx((3.0, 4.0))


def test_intervals_come_in_the_prisms_order() -> None:
    pentagon = np.column_stack([5 + np.cos(np.arange(5) * 1.2566), 1 + np.sin(np.arange(5) * 1.2566)])
    tri = np.array([[3.0, -1.0], [4.0, 0.0], [3.0, 1.0]])
    polygons = [pentagon, tri, box(1.0, -2.0, 2.0, 2.0), tri + [0.0, 2.5], box(6.0, -1.0, 6.5, 3.0)]
    prisms = Prisms.from_polygons(polygons, 0.0, 1.0)
    origin = [-1.0, 0.3]
    dirs = np.column_stack([np.cos(np.linspace(-0.8, 0.8, 41)), np.sin(np.linspace(-0.8, 0.8, 41))])
    s_in, s_out = ray_prism_intervals(origin, dirs, prisms)
    for i, poly in enumerate(polygons):
        one_in, one_out = ray_prism_intervals(origin, dirs, Prisms.from_polygons([poly], 0.0, 1.0))
        np.testing.assert_array_equal(s_in[i], one_in[0])
        np.testing.assert_array_equal(s_out[i], one_out[0])


convex_polygons = st.builds(
    lambda cx, cy, r, n, phase, stretch: np.column_stack(
        [cx + r * stretch * np.cos(phase + 2 * np.pi * np.arange(n) / n), cy + r * np.sin(phase + 2 * np.pi * np.arange(n) / n)]
    ),
    st.floats(-5, 5),
    st.floats(-5, 5),
    st.floats(0.2, 3.0),
    st.integers(3, 9),
    st.floats(0, 2 * np.pi),
    st.floats(0.3, 3.0),
)


@settings(max_examples=200, deadline=None)
@given(polygon=convex_polygons, ox=st.floats(-10, 10), oy=st.floats(-10, 10), angle=st.floats(-np.pi, np.pi), reverse=st.booleans())
def test_ray_polygon_interval_property(polygon: np.ndarray, ox: float, oy: float, angle: float, reverse: bool) -> None:
    poly = polygon[::-1] if reverse else polygon
    origin = np.array([ox, oy])
    d = np.array([math.cos(angle), math.sin(angle)])
    s_in, s_out = ray_prism_intervals(origin, d[None, :], Prisms.from_polygons([poly], 0.0, 1.0))
    s_in, s_out = float(s_in[0, 0]), float(s_out[0, 0])
    if s_in > s_out:
        samples = origin + np.linspace(-30, 30, 2001)[:, None] * d
        assert not point_in_polygon(samples, poly).any()
        return
    if s_out - s_in > 1e-6:
        assert point_in_polygon(origin + (s_in + s_out) / 2 * d, poly)[0]
    eps = 1e-6
    assert not point_in_polygon(origin + (s_in - eps) * d, poly)[0]
    assert not point_in_polygon(origin + (s_out + eps) * d, poly)[0]


def row_of_slope(k: float) -> int:
    intr = KINECT_V2_DEPTH
    return round(k * intr.fy + intr.cy - intr.pixel_offset)


def test_floor_depth_matches_height_over_slope() -> None:
    intr = KINECT_V2_DEPTH
    depth = render_depth(Pose2D(), CAMERA_HEIGHT, intr, scene_of([]))
    assert depth.shape == (intr.height, intr.width) and depth.dtype == np.float32
    for v in (330, 380, 423):
        k = (v + intr.pixel_offset - intr.cy) / intr.fy
        assert np.allclose(depth[v], CAMERA_HEIGHT / k, rtol=1e-6)


def test_depth_is_nan_outside_kinect_range() -> None:
    intr = KINECT_V2_DEPTH
    depth = render_depth(Pose2D(), CAMERA_HEIGHT, intr, scene_of([]))
    assert np.isnan(depth[: int(intr.cy)]).all()  # above the horizon: no return
    far_floor = row_of_slope(CAMERA_HEIGHT / 5.0)  # floor at 5 m
    assert np.isnan(depth[far_floor]).all()
    near = render_depth(Pose2D(), CAMERA_HEIGHT, intr, scene_of([(box(0.3, -1.0, 0.4, 1.0), 2.0)]))
    assert np.isnan(near[:, 200:300]).all()  # a wall 0.3 m away is too close


def test_box_face_depth_is_optical_z() -> None:
    intr = KINECT_V2_DEPTH
    depth = render_depth(Pose2D(), CAMERA_HEIGHT, intr, scene_of([(box(2.0, -3.0, 2.5, 3.0), 2.0)]))
    assert np.allclose(depth[100:250, 50:460], 2.0, atol=1e-5)  # a plane facing the camera has constant z


def test_camera_pose_rotates_view() -> None:
    intr = KINECT_V2_DEPTH
    scene = scene_of([(box(-3.0, 2.0, 3.0, 2.5), 2.0)])
    depth = render_depth(Pose2D(0.0, 0.0, math.pi / 2), CAMERA_HEIGHT, intr, scene)
    assert np.allclose(depth[100:250, 50:460], 2.0, atol=1e-5)


def person_heights(boxes: list[tuple[np.ndarray, float]], person: tuple[float, float]) -> np.ndarray:
    """Heights of the points where pixels see the person: those that change when the person is added."""
    intr = KINECT_V2_DEPTH
    without = render_depth(Pose2D(), CAMERA_HEIGHT, intr, scene_of(boxes))
    depth = render_depth(Pose2D(), CAMERA_HEIGHT, intr, scene_of(boxes, [person]))
    rows, _ = np.nonzero(~np.isclose(depth, without, equal_nan=True))
    k = (rows + intr.pixel_offset - intr.cy) / intr.fy
    return CAMERA_HEIGHT - k * depth[~np.isclose(depth, without, equal_nan=True)]


def test_low_obstacle_hides_legs_but_not_head() -> None:
    h_clear = person_heights([], (3.0, 0.0))
    assert h_clear.min() < 0.01 and h_clear.max() == pytest.approx(DEFAULT_HEIGHT, abs=0.01)

    h = person_heights([(box(1.5, -0.3, 1.9, 0.3), 0.8)], (3.0, 0.0))
    assert h.max() == pytest.approx(DEFAULT_HEIGHT, abs=0.01)  # the head is still visible
    # The legs are hidden below the sight line over the box's back top edge (z = 1.9 m, h = 0.8 m); it meets
    # the legs (side by side, their centres at z = 3.0 m) between their fronts and their silhouettes.
    def grazing(z: float) -> float:
        return CAMERA_HEIGHT - (CAMERA_HEIGHT - 0.8) * z / 1.9

    assert grazing(3.0) - 0.01 < h.min() < grazing(3.0 - LEG_RADIUS * DEFAULT_HEIGHT) + 0.01


def test_tall_obstacle_hides_person_entirely() -> None:
    assert len(person_heights([(box(1.5, -0.5, 1.9, 0.5), 2.0)], (3.0, 0.0))) == 0


def test_box_top_face_is_seen_from_above() -> None:
    intr = KINECT_V2_DEPTH
    depth = render_depth(Pose2D(), CAMERA_HEIGHT, intr, scene_of([(box(1.0, -0.5, 2.0, 0.5), 0.5)]))
    # The top face (h = 0.5) is seen at depths between the front (1.0 m) and the back (2.0 m) edges.
    v = row_of_slope((CAMERA_HEIGHT - 0.5) / 1.5)
    kv = (v + intr.pixel_offset - intr.cy) / intr.fy
    assert depth[v, 256] == pytest.approx((CAMERA_HEIGHT - 0.5) / kv, rel=1e-5)


def test_stride_subsamples_the_full_render() -> None:
    scene = scene_of([(box(1.5, -0.3, 1.9, 0.3), 0.8)], [(3.0, 0.2)])
    full = render_depth(Pose2D(), CAMERA_HEIGHT, KINECT_V2_DEPTH, scene)
    half = render_depth(Pose2D(), CAMERA_HEIGHT, KINECT_V2_DEPTH, scene, stride=2)
    assert half.shape == (212, 256)
    np.testing.assert_allclose(half, full[::2, ::2], rtol=1e-6)


def test_depth_noise_and_dropout() -> None:
    scene = scene_of([(box(2.0, -3.0, 2.5, 3.0), 2.0)])
    rng = np.random.default_rng(1)
    depth = render_depth(Pose2D(), CAMERA_HEIGHT, KINECT_V2_DEPTH, scene, 1, rng, depth_noise_m=0.01, dropout=0.1)
    face = depth[100:250, 50:460]
    assert np.isnan(face).mean() == pytest.approx(0.1, abs=0.01)
    assert np.nanstd(face) == pytest.approx(0.01 * 2.0**2, rel=0.05)
    with pytest.raises(ValueError):
        render_depth(Pose2D(), CAMERA_HEIGHT, KINECT_V2_DEPTH, scene, 1, None, depth_noise_m=0.01)


def test_noise_is_gaussian_and_seeded() -> None:
    scene = scene_of([(box(2.0, -3.0, 2.5, 3.0), 2.0)])

    def frame(seed: int) -> np.ndarray:
        return render_depth(Pose2D(), CAMERA_HEIGHT, KINECT_V2_DEPTH, scene, 1, np.random.default_rng(seed), depth_noise_m=0.01, dropout=0.05)

    first = frame(3)
    np.testing.assert_array_equal(first, frame(3))
    assert not np.array_equal(first, frame(4), equal_nan=True)
    residual = (first[100:250, 50:460] - 2.0) / (0.01 * 2.0**2)
    residual = residual[np.isfinite(residual)]
    assert abs(residual.mean()) < 0.02 and residual.std() == pytest.approx(1.0, abs=0.02)
    assert np.mean(np.abs(residual) > 2.0) == pytest.approx(0.0455, abs=0.005)
    assert np.mean(residual**4) == pytest.approx(3.0, abs=0.15)


# --- The optimised sensors against straightforward references -----------------------------------


def reference_depth(
    pose: Pose2D, camera_height: float, intrinsics: CameraIntrinsics, scene: Scene, stride: int = 1, tilt: float = 0.0
) -> np.ndarray:
    """Brute force: every object against every pixel's own ray, with no culling, blocks or caches.

    Pixel (v, u) of a camera pitched down by ``tilt`` looks along m = cos t - k sin t forward, -a leftward and
    g = sin t + k cos t downward per metre of optical depth z."""
    intr = intrinsics.scaled(stride)
    a = (np.arange(intr.width) + intr.pixel_offset - intr.cx) / intr.fx
    k = (np.arange(intr.height) + intr.pixel_offset - intr.cy) / intr.fy
    m, g = math.cos(tilt) - math.sin(tilt) * k, math.sin(tilt) + math.cos(tilt) * k
    c, s = math.cos(pose.theta), math.sin(pose.theta)
    aa, mm = np.broadcast_arrays(a[None, :], m[:, None])
    dirs = np.column_stack([(aa * s + mm * c).ravel(), (aa * -c + mm * s).ravel()])  # (H*W, 2)
    p_in, p_out = ray_prism_intervals(pose.position, dirs, scene.prisms)
    e_in, e_out = ray_ellipse_intervals(pose.position, dirs, scene.parts)
    s_in = np.maximum(np.concatenate([p_in, e_in]), 0.0)
    s_out = np.minimum(np.concatenate([p_out, e_out]), KINECT_V2_MAX_RANGE)
    hit = s_in <= s_out
    bottom = np.concatenate([scene.prisms.bottom, scene.parts.bottom])[:, None]
    top = np.concatenate([scene.prisms.top, scene.parts.top])[:, None]
    # A row's ray is at height camera_height - g*z: the depths where it is inside an object's extent.
    with np.errstate(divide="ignore", invalid="ignore"):
        z_top, z_bottom = (camera_height - top) / g, (camera_height - bottom) / g
    level = (bottom <= camera_height) & (camera_height <= top)
    lo = np.select([g > 0, g < 0], [z_top, z_bottom], np.where(level, -np.inf, np.inf)).astype(np.float32)
    hi = np.select([g > 0, g < 0], [z_bottom, z_top], np.where(level, np.inf, -np.inf)).astype(np.float32)
    shape = (len(bottom), intr.height, intr.width)
    near = np.maximum(np.where(hit, s_in, np.inf).astype(np.float32).reshape(shape), lo[:, :, None])
    far = np.minimum(np.where(hit, s_out, -np.inf).astype(np.float32).reshape(shape), hi[:, :, None])
    objects = np.where(near <= far, near, np.float32(np.inf)).min(axis=0, initial=np.inf)
    with np.errstate(divide="ignore"):
        floor = np.where(g > 0, camera_height / g, np.inf)
    floor = np.where(floor <= KINECT_V2_MAX_RANGE, floor, np.inf).astype(np.float32)
    depth = np.minimum(floor[:, None], objects)
    depth[~((depth >= KINECT_V2_MIN_RANGE) & (depth <= KINECT_V2_MAX_RANGE))] = np.nan
    return depth


def reference_scan(origin: np.ndarray, heading: float, height: float, scene: Scene) -> np.ndarray:
    """Every beam against every object, keeping those covering the scan height."""
    beam = heading + S300_ANGLES
    s_in, s_out, bottom, top = scene_intervals(origin, np.column_stack([np.cos(beam), np.sin(beam)]), scene)
    hit = ((bottom <= height) & (height <= top))[:, None] & (s_in <= s_out) & (s_out >= 0)
    ranges = np.min(np.where(hit, np.maximum(s_in, 0.0), np.inf), axis=0, initial=np.inf)
    ranges[ranges > 29.96] = np.inf
    return ranges


prism_specs = st.lists(
    st.tuples(convex_polygons, st.sampled_from([0.0, 0.0, 0.4, 1.2, 1.6]), st.floats(0.05, 2.5)),  # polygon, bottom, height
    max_size=6,
)
camera_angles = st.sampled_from([0.0, math.pi / 2, -math.pi / 2, math.pi]) | st.floats(-math.pi, math.pi)


people_specs = st.lists(
    st.tuples(
        st.floats(-5, 5),  # x
        st.floats(-5, 5),  # y
        st.floats(-math.pi, math.pi),  # heading
        st.floats(1.0, 2.2),  # height
        st.floats(0, 2 * math.pi),  # gait phase
        st.sampled_from([0.0, 1.0]) | st.floats(0, 1),  # swing
        st.booleans(),  # arms out
    ),
    max_size=3,
)


SCENES = {"specs": prism_specs, "people": people_specs, "x": st.floats(-6, 6), "y": st.floats(-6, 6), "theta": camera_angles}
"""Random scenes seen from a random camera pose: the arguments of :func:`random_scene` and ``Pose2D(x, y, theta)``."""


def random_scene(specs: list[tuple[np.ndarray, float, float]], people: list[tuple[float, ...]]) -> Scene:
    prisms = Prisms.from_polygons([p for p, _, _ in specs], [b for _, b, _ in specs], [b + h for _, b, h in specs])
    x, y, heading, height, phase, swing, arms_out = (np.array(v) for v in zip(*people)) if people else [np.zeros(0)] * 7
    return Scene(prisms, Crowd.of(height, arms_out.astype(bool)).parts(x, y, heading, phase, swing))


@settings(max_examples=150, deadline=None)
@given(
    **SCENES,
    height=st.sampled_from([CAMERA_HEIGHT, 0.4, 1.2, 1.6, 2.0]),
    stride=st.integers(2, 5),
)
def test_render_matches_brute_force(
    specs: list[tuple[np.ndarray, float, float]], people: list[tuple[float, ...]], x: float, y: float, theta: float, height: float, stride: int
) -> None:
    scene = random_scene(specs, people)
    pose = Pose2D(x, y, theta)
    fast = render_depth(pose, height, KINECT_V2_DEPTH, scene, stride)
    np.testing.assert_array_equal(fast, reference_depth(pose, height, KINECT_V2_DEPTH, scene, stride))
    # The exact general renderer (one ray per pixel) gives the same image, bit for bit, when the camera is level.
    np.testing.assert_array_equal(render_depth(pose, height, KINECT_V2_DEPTH, scene, stride, per_pixel=True), fast)


@settings(max_examples=100, deadline=None)
@given(
    **SCENES,
    height=st.sampled_from([CAMERA_HEIGHT, 0.4, 1.6]),
    tilt_deg=st.sampled_from([0.0, 4.4, -10.0, 30.0]) | st.floats(-25, 40),
    stride=st.integers(3, 6),
)
def test_tilted_render_matches_brute_force(
    specs: list[tuple[np.ndarray, float, float]],
    people: list[tuple[float, ...]],
    x: float,
    y: float,
    theta: float,
    height: float,
    tilt_deg: float,
    stride: int,
) -> None:
    scene = random_scene(specs, people)
    pose, tilt = Pose2D(x, y, theta), math.radians(tilt_deg)
    fast = render_depth(pose, height, KINECT_V2_DEPTH, scene, stride, tilt=tilt, per_pixel=True)
    np.testing.assert_array_equal(fast, reference_depth(pose, height, KINECT_V2_DEPTH, scene, stride, tilt))


@pytest.mark.parametrize("tilt_deg", [4.4, 15.0, 30.0, -5.0])
@pytest.mark.parametrize("stride", [1, 2])
def test_tilted_render_of_a_bare_floor_gives_back_the_plane(tilt_deg: float, stride: int) -> None:
    """Back-projected with the detector's convention (height = h - cos(t) y - sin(t) z), every pixel is on the floor."""
    intr = KINECT_V2_DEPTH.scaled(stride)
    tilt = math.radians(tilt_deg)
    depth = render_depth(Pose2D(0.3, -0.2, 0.4), CAMERA_HEIGHT, KINECT_V2_DEPTH, scene_of([]), stride, tilt=tilt).astype(float)
    rows = (np.arange(intr.height) + intr.pixel_offset - intr.cy) / intr.fy
    valid = np.isfinite(depth)
    assert valid.mean() > (0.3 if tilt_deg > 0 else 0.1)
    y = rows[:, None] * depth
    heights = CAMERA_HEIGHT - math.cos(tilt) * y - math.sin(tilt) * depth
    assert np.abs(heights[valid]).max() < 1e-3
    # And the floor reaches as far as the range allows: the farthest valid pixel is near 4.5 m of depth.
    assert np.nanmax(depth) > KINECT_V2_MAX_RANGE - 0.1


@pytest.mark.parametrize("where", ["left edge", "right edge", "max range", "camera plane"])
def test_objects_at_the_edges_of_the_view_are_drawn(where: str) -> None:
    """Small objects just inside each boundary of the view (where culling would go wrong first)."""
    intr = KINECT_V2_DEPTH.scaled(2)
    a = (np.arange(intr.width) + intr.pixel_offset - intr.cx) / intr.fx
    # Footprints in camera coordinates (forward f, left l), each reaching 1-2 mm into the view: 1 cm squares
    # across the first and the last column rays at 2 m, a box starting just before max range on the axis, and
    # one reaching 2 mm in front of the camera.
    square = np.array([[-0.005, -0.005], [0.005, -0.005], [0.005, 0.005], [-0.005, 0.005]])
    footprint = {
        "left edge": square + [2.0, -a[0] * 2.0 + 0.004],
        "right edge": square + [2.0, -a[-1] * 2.0 - 0.004],
        "max range": np.array([[4.499, -0.01], [4.51, -0.01], [4.51, 0.01], [4.499, 0.01]]),
        "camera plane": np.array([[-0.3, 0.001], [0.002, 0.001], [0.002, 0.3], [-0.3, 0.3]]),
    }[where]
    pose = Pose2D(1.0, -2.0, 0.7)
    scene = Scene(Prisms.from_polygons([pose.apply(footprint)], 0.0, 2.5))
    fast = render_depth(pose, CAMERA_HEIGHT, KINECT_V2_DEPTH, scene, 2)
    reference = reference_depth(pose, CAMERA_HEIGHT, KINECT_V2_DEPTH, scene, 2)
    empty = render_depth(pose, CAMERA_HEIGHT, KINECT_V2_DEPTH, scene_of([]), 2)
    assert not np.array_equal(reference, empty, equal_nan=True)  # the object is in view
    np.testing.assert_array_equal(fast, reference)


@pytest.mark.parametrize("name", ["slalom", "corridor", "short"])
def test_builtin_courses_render_and_scan_like_brute_force(name: str) -> None:
    course = load_course(name)
    rng = np.random.default_rng(0)
    world = World(course, PfdConfig(), 0)
    lo, hi = np.min([p.min(axis=0) for _, p, _ in course.footprints()], axis=0), np.max([p.max(axis=0) for _, p, _ in course.footprints()], axis=0)
    for i in range(12):
        world.step(3.0 if i else 0.0)
        scene_now = world.scene()
        x, y = rng.uniform(lo, hi)
        pose = Pose2D(x, y, rng.uniform(-math.pi, math.pi))
        stride = 1 if i == 0 else 2
        fast = render_depth(pose, CAMERA_HEIGHT, KINECT_V2_DEPTH, scene_now, stride)
        np.testing.assert_array_equal(fast, reference_depth(pose, CAMERA_HEIGHT, KINECT_V2_DEPTH, scene_now, stride))
        np.testing.assert_array_equal(cast_scan(pose.position, pose.theta, S300_ANGLES, 0.24, scene_now, 29.96), reference_scan(pose.position, pose.theta, 0.24, scene_now))


# --- The Kinect v2's artefacts ---------------------------------------------------------------------


def person_before_wall(**crowd: bool) -> Scene:
    """A person 2 m ahead facing the camera, a wall 1 m behind them."""
    wall = Prisms.from_polygons([box(3.0, -3.0, 3.2, 3.0)], 0.0, 2.5)
    return Scene(wall, Crowd.of([DEFAULT_HEIGHT], **crowd).parts([2.0], [0.0], [math.pi]))


def test_flying_pixels_mix_the_two_sides_of_depth_edges() -> None:
    scene = person_before_wall()
    clean = render_depth(Pose2D(), CAMERA_HEIGHT, KINECT_V2_DEPTH, scene, 2)
    mixed = render_depth(Pose2D(), CAMERA_HEIGHT, KINECT_V2_DEPTH, scene, 2, np.random.default_rng(1), flying_pixels=0.5)
    changed = ~np.isclose(mixed, clean, rtol=0, atol=1e-6, equal_nan=True)
    # The edge pixels: a 4-neighbour more than EDGE_JUMP of the nearer depth away (both with a return).
    z = np.where(np.isfinite(clean), clean, np.nan)
    edge = np.zeros(z.shape, dtype=bool)
    for axis in (0, 1):
        a, b = np.moveaxis(z, axis, 0)[:-1], np.moveaxis(z, axis, 0)[1:]
        with np.errstate(invalid="ignore"):
            jump = np.maximum(a, b) > (1 + EDGE_JUMP) * np.minimum(a, b)
        np.moveaxis(edge, axis, 0)[:-1] |= jump
        np.moveaxis(edge, axis, 0)[1:] |= jump
    assert edge.sum() > 300  # the person's outline against the wall and the floor
    assert not (changed & ~edge).any()  # only edge pixels move ...
    assert changed.sum() == pytest.approx(0.5 * edge.sum(), rel=0.15)  # ... about the fraction asked for ...
    # ... to between the person (about 2 m) and the wall (3 m) behind them.
    between = mixed[changed & (clean > 2.5)]
    assert len(between) > 50 and (between >= 1.8).all() and (between <= 3.0 + 1e-6).all()
    assert 0.3 < np.mean(between < 2.5) < 0.7  # blended uniformly: about half nearer than the middle


def seen(scene: Scene, keep: int) -> np.ndarray:
    """The pixels (stride 2) that see the person's parts beyond the first ``keep``: where removing them changes the image."""
    parts = scene.parts
    less = Scene(scene.prisms, parts.take(np.arange(keep)))
    image = render_depth(Pose2D(), CAMERA_HEIGHT, KINECT_V2_DEPTH, scene, 2)
    return ~np.isclose(image, render_depth(Pose2D(), CAMERA_HEIGHT, KINECT_V2_DEPTH, less, 2), equal_nan=True)


def test_dark_hair_loses_a_fraction_of_the_head() -> None:
    scene = person_before_wall()
    head = seen(scene, PARTS - 1)
    clean = render_depth(Pose2D(), CAMERA_HEIGHT, KINECT_V2_DEPTH, scene, 2)
    depth = render_depth(Pose2D(), CAMERA_HEIGHT, KINECT_V2_DEPTH, scene, 2, np.random.default_rng(2), hair_dropout=0.3)
    lost = np.isnan(depth) & ~np.isnan(clean)
    assert head.sum() > 200
    assert not (lost & ~head).any()
    assert lost[head].mean() == pytest.approx(0.3, abs=0.06)
    fair = person_before_wall(dark_hair=False)
    assert not np.isnan(render_depth(Pose2D(), CAMERA_HEIGHT, KINECT_V2_DEPTH, fair, 2, np.random.default_rng(2), hair_dropout=0.3)[head]).any()


@settings(max_examples=40, deadline=None)
@given(**SCENES)
def test_the_level_and_the_per_pixel_renderers_lose_the_same_dark_pixels(
    specs: list[tuple[np.ndarray, float, float]], people: list[tuple[float, ...]], x: float, y: float, theta: float
) -> None:
    """The compiled level renderer finds the pixels that show dark hair and clothes as the general one does."""
    base = random_scene(specs, people)
    parts = base.parts
    dark = Ellipses(parts.cx, parts.cy, parts.ux, parts.uy, parts.a, parts.b, parts.bottom, parts.top, (np.arange(len(parts)) % 3).astype(np.int8))
    scene = Scene(base.prisms, dark)
    kwargs = {"hair_dropout": 1.0, "clothing_dropout": 0.5}
    level = render_depth(Pose2D(x, y, theta), CAMERA_HEIGHT, KINECT_V2_DEPTH, scene, 3, np.random.default_rng(4), **kwargs)
    general = render_depth(Pose2D(x, y, theta), CAMERA_HEIGHT, KINECT_V2_DEPTH, scene, 3, np.random.default_rng(4), per_pixel=True, **kwargs)
    np.testing.assert_array_equal(level, general)


def test_dark_clothes_lose_returns_only_where_they_are_seen() -> None:
    dark = person_before_wall(dark_clothes=True, dark_hair=False)
    clothes = seen(dark, 0) & ~seen(dark, PART_NAMES.index("neck"))  # legs, torso and arms: not the neck and head
    clean = render_depth(Pose2D(), CAMERA_HEIGHT, KINECT_V2_DEPTH, dark, 2)
    depth = render_depth(Pose2D(), CAMERA_HEIGHT, KINECT_V2_DEPTH, dark, 2, np.random.default_rng(3), clothing_dropout=0.5)
    lost = np.isnan(depth) & ~np.isnan(clean)
    assert clothes.sum() > 1000 and not (lost & ~clothes).any()
    assert lost[clothes].mean() == pytest.approx(0.5, abs=0.05)
    plain = render_depth(Pose2D(), CAMERA_HEIGHT, KINECT_V2_DEPTH, person_before_wall(), 2, np.random.default_rng(3), clothing_dropout=0.5)
    np.testing.assert_array_equal(plain, clean)


def test_artefacts_are_deterministic_for_a_seed() -> None:
    scene = person_before_wall(dark_clothes=True)
    for stride, tilt in ((2, 0.0), (3, math.radians(6.0))):

        def frame(seed: int) -> np.ndarray:
            return render_depth(Pose2D(), CAMERA_HEIGHT, KINECT_V2_DEPTH, scene, stride, np.random.default_rng(seed), 0.0015, 0.02, tilt=tilt, **ARTEFACTS)

        first = frame(5)
        np.testing.assert_array_equal(first, frame(5))
        assert not np.array_equal(first, frame(6), equal_nan=True)
    with pytest.raises(ValueError, match="random generator"):
        render_depth(Pose2D(), CAMERA_HEIGHT, KINECT_V2_DEPTH, scene, 2, None, flying_pixels=0.2)


def test_noise_grows_with_range_squared() -> None:
    rng = np.random.default_rng(7)
    for distance in (1.0, 2.0, 4.0):
        scene = scene_of([(box(distance, -3.0, distance + 0.2, 3.0), 2.5)])
        depth = render_depth(Pose2D(), CAMERA_HEIGHT, KINECT_V2_DEPTH, scene, 1, rng, depth_noise_m=0.002)
        face = depth[60:200, 100:400]
        assert np.nanstd(face) == pytest.approx(0.002 * distance**2, rel=0.05)


@pytest.mark.slow
def test_render_timing() -> None:
    """Full 512x424 render within ~30 ms, stride 2 within a few ms, on a cluttered scene with the artefacts."""
    boxes = [(box(x, y, x + 0.5, y + 0.5), 0.8) for x in (1.0, 2.0, 3.0) for y in (-1.5, 0.0, 1.5)]
    walls = [(box(-3.0, -2.5, 10.0, -2.4), 2.5), (box(-3.0, 2.4, 10.0, 2.5), 2.5)]
    scene = scene_of(boxes + walls, [(2.5, 0.8), (3.5, -0.9)])
    rng = np.random.default_rng(0)
    for stride, budget in ((1, 0.03), (2, 0.006)):
        render_depth(Pose2D(), CAMERA_HEIGHT, KINECT_V2_DEPTH, scene, stride, rng, 0.0015, 0.02, **ARTEFACTS)
        t0 = time.perf_counter()
        for _ in range(20):
            render_depth(Pose2D(), CAMERA_HEIGHT, KINECT_V2_DEPTH, scene, stride, rng, 0.0015, 0.02, **ARTEFACTS)
        assert (time.perf_counter() - t0) / 20 < budget
