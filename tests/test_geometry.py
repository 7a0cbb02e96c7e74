"""Frames and equations 2-5 against hand-computed cases; polyline helpers."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from pfd import geometry as g

finite = st.floats(-50, 50, allow_nan=False)
angles = st.floats(-10, 10, allow_nan=False)


def test_bearing_is_atan2_not_tan():
    # Equations 2 and 4: a point behind-left is at +135 deg, which tan(y/x) cannot express.
    assert g.bearing([-1.0, 1.0]) == pytest.approx(math.radians(135))
    assert g.bearing([1.0, 0.0]) == 0.0
    assert g.bearing([0.0, -2.0]) == pytest.approx(-math.pi / 2)


def test_equation_3_kinect_to_robot_hand_computed():
    # Person 2 m straight ahead of a Kinect panned 90 deg left, Kinect at (-0.08, 0) in Fm.
    p = g.kinect_to_robot([2.0, 0.0], math.pi / 2, (-0.08, 0.0))
    np.testing.assert_allclose(p, [-0.08, 2.0], atol=1e-12)


def test_equation_5_robot_to_world_hand_computed():
    # Robot at (1, 2) heading 30 deg; a point 1 m ahead of it.
    p = g.robot_to_world([1.0, 0.0], g.Pose2D(1.0, 2.0, math.radians(30)))
    np.testing.assert_allclose(p, [1 + math.cos(math.radians(30)), 2 + 0.5], atol=1e-12)


def test_paper_row_vector_matrix_equals_rotation():
    # The paper multiplies a row vector by [[c, s], [-s, c]]; that is our rotation applied to a column.
    th = 0.7
    m = np.array([[math.cos(th), math.sin(th)], [-math.sin(th), math.cos(th)]])
    v = np.array([0.3, -1.2])
    np.testing.assert_allclose(v @ m, g.rotation(th) @ v)


@given(finite, finite, angles, finite, finite, angles, finite, finite)
def test_kinect_world_round_trip(x, y, th, px, py, pan, qx, qy):
    pose = g.Pose2D(x, y, th)
    w = g.kinect_to_world([qx, qy], pan, (px, py), pose)
    back = g.world_to_kinect(w, pan, (px, py), pose)
    np.testing.assert_allclose(back, [qx, qy], atol=1e-7)


@given(finite, finite, angles, finite, finite, angles)
def test_pose_compose_inverse(x, y, th, x2, y2, th2):
    a, b = g.Pose2D(x, y, th), g.Pose2D(x2, y2, th2)
    ident = a.compose(a.inverse())
    assert abs(ident.x) < 1e-6 and abs(ident.y) < 1e-6 and abs(ident.theta) < 1e-9
    np.testing.assert_allclose(a.compose(b).position, a.apply(b.position), atol=1e-9)


@given(angles)
def test_wrap_angle_range(a):
    w = g.wrap_angle(a)
    assert -math.pi <= w < math.pi
    assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-9)


def test_polyline_length_and_resample():
    pts = [[0, 0], [3, 0], [3, 4]]
    assert g.polyline_length(pts) == 7.0
    r = g.resample_polyline(pts, 0.02)
    steps = np.hypot(*np.diff(r, axis=0).T)
    assert len(r) == 351
    np.testing.assert_allclose(steps[steps > 0.015], 0.02, atol=1e-9)  # the corner step is a chord
    np.testing.assert_allclose(r[-1], [3, 4])


def test_closest_point_signed_distance_and_window():
    path = [[0, 0], [10, 0]]
    cp = g.closest_point(path, [4.0, 0.5])
    assert cp.s == pytest.approx(4.0) and cp.signed_distance == pytest.approx(0.5)
    assert g.closest_point(path, [4.0, -0.5]).signed_distance == pytest.approx(-0.5)
    loop = [[0, 0], [4, 0], [4, 1], [0, 1]]
    # Searching from segment 2 on finds the return leg even though the first leg is as close.
    assert g.closest_point(loop, [2.0, 0.5], first_segment=1).segment == 2
    assert g.closest_point(loop, [2.0, 0.5]).segment == 0


def test_distances_to_polyline_matches_closest_point():
    rng = np.random.default_rng(1)
    path = np.cumsum(rng.normal(size=(30, 2)), axis=0)
    q = rng.normal(size=(200, 2)) * 3
    d = g.distances_to_polyline(q, path, chunk=17)
    np.testing.assert_allclose(d, [g.closest_point(path, p).distance for p in q], atol=1e-12)


def test_polygon_helpers():
    sq = [[0, 0], [1, 0], [1, 1], [0, 1]]
    assert g.point_in_polygon([[0.5, 0.5], [2, 2]], sq).tolist() == [True, False]
    assert g.segments_intersect([-1, 0.5], [2, 0.5], [0.5, -1], [0.5, 2])
    assert not g.segments_intersect([0, 0], [1, 0], [0, 1], [1, 1])
