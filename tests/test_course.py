"""Course files: the built-ins load and are well designed, and every kind of bad input is rejected clearly."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from pfd.errors import CourseError
from pfd.geometry import polyline_length
from pfd.sim_drivers.course import (
    Obstacle,
    Walker,
    Wall,
    builtin_courses,
    load_course,
    polyline_polygon_distance,
)

GOOD = """
name = "test"
[[obstacle]]
polygon = [[1.0, 0.5], [1.4, 0.5], [1.4, 0.9], [1.0, 0.9]]
height = 0.8
[[wall]]
points = [[-2.0, -3.0], [20.0, -3.0]]
[person]
path = [[0.0, 0.0], [3.0, 0.0], [4.0, 1.5]]
speed = 0.5
start_after = 1.0
[robot]
pose = [-1.2, 0.0, 0.0]
[[bystander]]
path = [[5.0, 3.0], [5.0, -2.0]]
speed = 0.8
"""


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "course.toml"
    path.write_text(text)
    return path


def test_builtins_are_listed() -> None:
    assert {"slalom", "corridor", "short"} <= set(builtin_courses())


@pytest.mark.parametrize("name", ["slalom", "corridor", "short"])
def test_builtin_loads(name: str) -> None:
    course = load_course(name)
    assert course.name == name
    assert course.source == f"builtin:{name}"
    assert course.person.speed == 0.5 and course.person.start_after == 1.0


def turn_radii(path: np.ndarray) -> np.ndarray:
    """Radius of the circle through each three consecutive points."""
    a, b, c = path[:-2], path[1:-1], path[2:]
    ab, bc, ca = (np.hypot(*(q - p).T) for p, q in ((a, b), (b, c), (c, a)))
    twice_area = np.abs((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])
    with np.errstate(divide="ignore"):
        return ab * bc * ca / (2 * twice_area)


@pytest.mark.parametrize("name", ["slalom", "corridor"])
def test_builtin_paths_suit_the_robot(name: str) -> None:
    course = load_course(name)
    assert 15.0 <= course.person.length <= 25.0
    assert turn_radii(course.person.path).min() >= 0.8
    start = course.person.path[0]
    assert math.hypot(*(start - course.robot_pose.position)) == pytest.approx(1.2, abs=0.1)


def test_slalom_weaves_around_low_obstacles() -> None:
    course = load_course("slalom")
    assert len(course.obstacles) >= 3
    for o in course.obstacles:
        assert 0.5 <= o.height <= 0.9
        assert polyline_polygon_distance(course.person.path, o.polygon) >= 0.35
    sides = [np.sign(np.interp(o.polygon[:, 0].mean(), *course.person.path.T)) for o in course.obstacles]
    assert all(s1 != s2 for s1, s2 in zip(sides, sides[1:]))  # passed alternately left and right
    assert course.walls


def test_short_course_is_short() -> None:
    course = load_course("short")
    assert 5.0 <= course.person.length <= 7.0
    assert len(course.obstacles) == 1 and course.obstacles[0].height < 1.3


def test_corridor_has_a_bystander_and_a_corner() -> None:
    course = load_course("corridor")
    assert len(course.bystanders) == 1
    p = course.person.path
    heading = np.arctan2(*np.diff(p, axis=0)[:, ::-1].T)
    assert heading[0] == pytest.approx(0.0) and heading[-1] == pytest.approx(math.pi / 2)


def test_load_from_path(tmp_path: Path) -> None:
    course = load_course(str(write(tmp_path, GOOD)))
    assert course.name == "test"
    assert course.obstacles[0].height == 0.8
    assert course.walls[0].height == 2.5 and course.walls[0].thickness == 0.1
    assert course.bystanders[0].start_after == 0.0
    assert course.robot_pose.x == -1.2


SQUARE = "[[1.0, 0.5], [1.4, 0.5], [1.4, 0.9], [1.0, 0.9]]"
WALL = "points = [[-2.0, -3.0], [20.0, -3.0]]"
PERSON = "[person]\npath = [[0.0, 0.0], [3.0, 0.0], [4.0, 1.5]]\nspeed = 0.5\nstart_after = 1.0\n"

BAD_CASES = [
    ("unknown top-level key", ('name = "test"', 'name = "test"\ncolour = "red"'), "colour", "unknown key"),
    ("unknown nested key", ("height = 0.8", "height = 0.8\ncolour = 1"), "obstacle[0].colour", "unknown key"),
    ("wrong type", ("speed = 0.5", 'speed = "fast"'), "person.speed", "valid number"),
    ("missing person", (PERSON, ""), "person", "missing"),
    ("missing speed", ("speed = 0.5\n", ""), "person.speed", "missing"),
    ("zero height", ("height = 0.8", "height = 0.0"), "obstacle[0].height", "greater than 0"),
    ("negative speed", ("speed = 0.5", "speed = -0.5"), "person.speed", "greater than 0"),
    ("zero wall height", (WALL, WALL + "\nheight = 0.0"), "wall[0].height", "greater than 0"),
    ("two-vertex polygon", (SQUARE, "[[1.0, 0.5], [1.4, 0.5]]"), "obstacle[0].polygon", "at least 3"),
    (
        "non-convex polygon",
        (SQUARE, "[[1.0, 0.5], [1.4, 0.5], [1.2, 0.6], [1.4, 0.9], [1.0, 0.9]]"),
        "obstacle[0].polygon",
        "split it into convex parts",
    ),
    (
        "self-intersecting polygon",
        (SQUARE, "[[1.0, 0.5], [1.4, 0.9], [1.4, 0.5], [1.0, 0.9]]"),
        "obstacle[0].polygon",
        "self-intersecting",
    ),
    ("point with 3 coordinates", ("[[1.0, 0.5], [1.4, 0.5],", "[[1.0, 0.5, 0.0], [1.4, 0.5],"), "obstacle[0].polygon[0]", "at most 2"),
    ("one-point person path", ("path = [[0.0, 0.0], [3.0, 0.0], [4.0, 1.5]]", "path = [[0.0, 0.0]]"), "person.path", "at least 2"),
    ("one-point wall", (WALL, "points = [[-2.0, -3.0]]"), "wall[0].points", "at least 2"),
    ("one-point bystander path", ("path = [[5.0, 3.0], [5.0, -2.0]]", "path = [[5.0, 3.0]]"), "bystander[0].path", "at least 2"),
    ("repeated path point", ("[3.0, 0.0], [4.0, 1.5]]", "[3.0, 0.0], [3.0, 0.0], [4.0, 1.5]]"), "person.path", "coincide"),
    ("path through obstacle", ("[4.0, 1.5]]", "[1.2, 0.7]]"), "person.path", "crosses obstacle[0]"),
    ("path too close to obstacle", ("[4.0, 1.5]]", "[1.5, 0.35]]"), "person.path", "obstacle[0]"),
    ("path too close to wall", ("[4.0, 1.5]]", "[4.0, -2.8]]"), "person.path", "wall[0]"),
    ("bystander through obstacle", ("[[5.0, 3.0], [5.0, -2.0]]", "[[1.2, 3.0], [1.2, -2.0]]"), "bystander[0].path", "obstacle[0]"),
    ("robot inside obstacle", ("pose = [-1.2, 0.0, 0.0]", "pose = [1.2, 0.7, 0.0]"), "robot.pose", "obstacle[0]"),
    ("short pose", ("pose = [-1.2, 0.0, 0.0]", "pose = [-1.2, 0.0]"), "robot.pose", "at least 3"),
    ("nan coordinate", ("pose = [-1.2, 0.0, 0.0]", "pose = [-1.2, nan, 0.0]"), "robot.pose[1]", "finite"),
    ("empty name", ('name = "test"', 'name = ""'), "name", "at least 1"),
]


@pytest.mark.parametrize(("case", "edit", "key", "reason"), BAD_CASES, ids=[c[0] for c in BAD_CASES])
def test_bad_course_is_rejected(tmp_path: Path, case: str, edit: tuple[str, str], key: str, reason: str) -> None:
    old, new = edit
    assert old in GOOD, case
    path = write(tmp_path, GOOD.replace(old, new, 1))
    with pytest.raises(CourseError) as err:
        load_course(str(path))
    assert err.value.key == key
    assert reason in err.value.reason
    message = str(err.value)
    assert str(path) in message and key in message and "\n" not in message


def test_invalid_toml(tmp_path: Path) -> None:
    with pytest.raises(CourseError, match="invalid TOML"):
        load_course(str(write(tmp_path, "name = ")))


def test_unknown_course_lists_builtins() -> None:
    with pytest.raises(CourseError, match="slalom"):
        load_course("no-such-course")


def test_walker_timing() -> None:
    w = Walker(np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 4.0]]), speed=0.5, start_after=1.0)
    assert w.length == pytest.approx(7.0)
    np.testing.assert_allclose(w.position(0.0), [0.0, 0.0])
    np.testing.assert_allclose(w.position(1.0), [0.0, 0.0])
    np.testing.assert_allclose(w.position(3.0), [1.0, 0.0])
    np.testing.assert_allclose(w.position(9.0), [3.0, 1.0])
    assert w.heading(3.0) == pytest.approx(0.0) and w.heading(9.0) == pytest.approx(math.pi / 2)
    assert not w.finished(14.9) and w.finished(15.0)
    np.testing.assert_allclose(w.position(100.0), [3.0, 4.0])
    assert w.heading(100.0) == pytest.approx(math.pi / 2)


def test_walker_position_as_floats_is_the_same() -> None:
    w = Walker(np.array([[0.0, 0.0], [3.0, 0.1], [3.3, 4.0], [-1.0, 2.0]]), speed=0.7, start_after=0.5)
    for t in np.linspace(-1.0, 20.0, 997):
        x, y = w.position_xy(float(t))
        assert isinstance(x, float) and isinstance(y, float)
        s = w.distance_walked(float(t))
        i = min(int(np.searchsorted(w._cum, s, side="right")) - 1, len(w.path) - 2)
        f = (s - w._cum[i]) / (w._cum[i + 1] - w._cum[i])
        np.testing.assert_array_equal(w.position(float(t)), w.path[i] + f * (w.path[i + 1] - w.path[i]))
        assert (x, y) == tuple(w.position(float(t)))


def test_obstacle_is_stored_counter_clockwise_and_frozen() -> None:
    o = Obstacle(np.array([[0.0, 0.0], [0.0, 1.0], [1.0, 1.0], [1.0, 0.0]]), 0.5)
    x, y = o.polygon.T
    assert np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y) > 0
    with pytest.raises(ValueError):
        o.polygon[0, 0] = 5.0
    with pytest.raises(ValueError, match="convex"):
        Obstacle(np.array([[0.0, 0.0], [2.0, 0.0], [1.0, 0.5], [2.0, 2.0], [0.0, 2.0]]), 0.5)


def test_wall_footprints_close_corners() -> None:
    wall = Wall(np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 3.0]]), thickness=0.2)
    a, b = wall.footprints()
    np.testing.assert_allclose(a.min(axis=0), [-0.1, -0.1])
    np.testing.assert_allclose(a.max(axis=0), [4.1, 0.1])
    np.testing.assert_allclose(b.min(axis=0), [3.9, -0.1])
    assert polyline_length(np.vstack([a, a[:1]])) == pytest.approx(2 * (4.2 + 0.2))
