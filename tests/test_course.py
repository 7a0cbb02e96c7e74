"""Course files: the built-ins load and are well designed, and every kind of bad input is rejected clearly."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from pfd.config import PfdConfig
from pfd.errors import CourseError
from pfd.geometry import closest_point, distances_to_polyline, polyline_length
from pfd.sim_drivers.course import (
    GAIT_SPACING,
    STRIDE_LENGTH,
    Gait,
    Obstacle,
    Walker,
    Wall,
    builtin_courses,
    load_course,
    polyline_polygon_distance,
    walker_reach,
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
    assert {"slalom", "slalom-slow", "corridor", "short", "stop-and-go", "lamp", "corner-escape"} <= set(builtin_courses())


@pytest.mark.parametrize("name", builtin_courses())
def test_builtin_loads(name: str) -> None:
    course = load_course(name)
    assert course.name == name
    assert course.source == f"builtin:{name}"
    assert course.person.start_after >= PfdConfig().tracking.engage_s  # stands to engage
    # At a walking pace, the paper's slow slalom apart (its Table I, at the follower's nominal u1).
    if name == "slalom-slow":
        assert course.person.speed == PfdConfig().follower.u1 == 0.5
    else:
        assert 1.0 <= course.person.speed <= 1.3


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
    # Walked slowly, as people round floor markings; the follower at u1 turns on radii down to u1 / max_omega.
    assert turn_radii(course.person.path).min() >= 0.45
    start = course.person.path[0]
    assert math.hypot(*(start - course.robot_pose.position)) == pytest.approx(1.2, abs=0.1)


def test_builtin_people_walk_like_people() -> None:
    for name in ("slalom", "corridor"):
        person = load_course(name).person
        assert (person.wander, person.sway) == (0.06, 0.025)
    short = load_course("short")
    assert all((w.wander, w.sway) == (0.0, 0.0) for w in short.walkers)  # the quick test course stays exact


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
    ("empty person path", ("path = [[0.0, 0.0], [3.0, 0.0], [4.0, 1.5]]", "path = []"), "person.path", "at least 2"),  # once a ValueError deep in a trial
    # A course fits in a 200 m square: 1e6 m asked a trial for 381 MiB and a map for a 1.1 GB image.
    ("a path 1000 km long", ("[3.0, 0.0], [4.0, 1.5]]", "[3.0, 0.0], [1e6, 1.5]]"), "person.path[2][0]", "less than or equal to 100"),
    ("a path to 1e300", ("[3.0, 0.0], [4.0, 1.5]]", "[3.0, 0.0], [4.0, 1e300]]"), "person.path[2][1]", "less than or equal to 100"),
    ("an obstacle 100 km away", ("[[1.0, 0.5], [1.4, 0.5],", "[[1e5, 0.5], [1.4, 0.5],"), "obstacle[0].polygon[0][0]", "less than or equal to 100"),
    ("a robot far away", ("pose = [-1.2, 0.0, 0.0]", "pose = [-1.2, -500.0, 0.0]"), "robot.pose", "within 100 m"),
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
    ("empty name", ('name = "test"', 'name = ""'), "name", "not a path"),
    # A course's name names files (`pfd trial --plot-dir`, `pfd map render --out`): never one outside the folder named.
    ("name climbing out of the folder", ('name = "test"', 'name = "../../x"'), "name", "not a path"),
    ("name with a folder", ('name = "test"', 'name = "a/b"'), "name", "not a path"),
    ("name with a newline", ('name = "test"', 'name = "a\\nb"'), "name", "not a path"),
    ("hidden name", ('name = "test"', 'name = ".pfd"'), "name", "not a path"),
    ("name too long", ('name = "test"', f'name = "{"a" * 65}"'), "name", "up to 64"),
    ("negative wander", ("start_after = 1.0\n", "start_after = 1.0\nwander = -0.01\n"), "person.wander", "greater than or equal to 0"),
    ("too much wander", ("start_after = 1.0\n", "start_after = 1.0\nwander = 0.6\n"), "person.wander", "less than or equal to 0.5"),
    ("wander of the wrong type", ("start_after = 1.0\n", 'start_after = 1.0\nwander = "some"\n'), "person.wander", "valid number"),
    ("negative sway", ("start_after = 1.0\n", "start_after = 1.0\nsway = -0.02\n"), "person.sway", "greater than or equal to 0"),
    ("too much bystander sway", ("speed = 0.8", "speed = 0.8\nsway = 0.51"), "bystander[0].sway", "less than or equal to 0.5"),
    ("too much bystander wander", ("speed = 0.8", "speed = 0.8\nwander = 1.0"), "bystander[0].wander", "less than or equal to 0.5"),
    # The obstacle is 0.50 m from the person's path: enough for a robot 0.4 m wide (0.25 m), not with 0.15 m of wander.
    ("wander too close to obstacle", ("start_after = 1.0\n", "start_after = 1.0\nwander = 0.15\n"), "person.path", "wander and sway"),
    ("sway too close to obstacle", ("start_after = 1.0\n", "start_after = 1.0\nwander = 0.1\nsway = 0.06\n"), "person.path", "0.51 m clearance"),
    # The bystander passes 0.95 m from the wall's face: a body (0.18 m) fits, 2 x 0.4 m of wander does not.
    ("bystander wander into a wall", ("speed = 0.8", "speed = 0.8\nwander = 0.4"), "bystander[0].path", "wall[0]"),
    ("pause of no time", (PERSON, PERSON + "[[person.pause]]\nat = 1.0\nseconds = 0.0\n"), "person.pause[0].seconds", "greater than 0"),
    ("pause before the path", (PERSON, PERSON + "[[person.pause]]\nat = -1.0\nseconds = 2.0\n"), "person.pause[0].at", "greater than or equal to 0"),
    ("pace of zero", (PERSON, PERSON + "[[person.pace]]\nat = 1.0\nspeed = 0.0\n"), "person.pace[0].speed", "greater than 0"),
    ("pause without a duration", (PERSON, PERSON + "[[person.pause]]\nat = 1.0\n"), "person.pause[0].seconds", "missing"),
]


def assert_rejected(tmp_path: Path, text: str, case: str, edit: tuple[str, str], key: str, reason: str) -> None:
    """``text`` with one edit fails to load, naming the file, the key and the reason in one line."""
    old, new = edit
    assert old in text, case
    path = write(tmp_path, text.replace(old, new, 1))
    with pytest.raises(CourseError) as err:
        load_course(str(path))
    assert err.value.key == key, str(err.value)
    assert reason in err.value.reason, str(err.value)
    message = str(err.value)
    assert str(path) in message and key in message and "\n" not in message


@pytest.mark.parametrize(("case", "edit", "key", "reason"), BAD_CASES, ids=[c[0] for c in BAD_CASES])
def test_bad_course_is_rejected(tmp_path: Path, case: str, edit: tuple[str, str], key: str, reason: str) -> None:
    assert_rejected(tmp_path, GOOD, case, edit, key, reason)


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


def test_walker_rejects_bad_wander_and_sway() -> None:
    path = np.array([[0.0, 0.0], [3.0, 0.0]])
    for kwargs in ({"wander": -0.1}, {"wander": 0.6}, {"sway": -1e-3}, {"sway": 0.51}, {"wander": math.nan}):
        with pytest.raises(ValueError, match="wander|sway"):
            Walker(path, 0.5, **kwargs)


def test_good_course_with_wander_loads(tmp_path: Path) -> None:
    text = GOOD.replace("start_after = 1.0\n", "start_after = 1.0\nwander = 0.1\nsway = 0.03\n").replace("speed = 0.8", "speed = 0.8\nwander = 0.05")
    course = load_course(str(write(tmp_path, text)))
    assert (course.person.wander, course.person.sway) == (0.1, 0.03)
    assert (course.bystanders[0].wander, course.bystanders[0].sway) == (0.05, 0.0)
    assert walker_reach(course.person) == pytest.approx(0.23)
    assert (load_course(str(write(tmp_path, GOOD))).person.wander, load_course(str(write(tmp_path, GOOD))).person.sway) == (0.0, 0.0)


# --- Gaits: how a walker actually walks their marked path -----------------------------------

CORNERED = np.array([[0.0, 0.0], [3.0, 0.1], [3.3, 4.0], [-1.0, 2.0], [-1.0, 8.0]])


def gait(path: np.ndarray = CORNERED, seed: int = 0, **kwargs: float) -> Gait:
    return Gait(Walker(path, speed=0.5, start_after=1.0, **kwargs), np.random.default_rng(seed))


def walk(g: Gait, dt: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(0.0, g.walker.end_time + 2.0, dt)
    return t, np.array([g.position_xy(float(x)) for x in t])


def lateral(g: Gait, points: np.ndarray) -> np.ndarray:
    """Signed distance of each point from the marked path (positive to its left)."""
    return np.array([closest_point(g.walker.path, p).signed_distance for p in points])


def test_without_wander_and_sway_the_marked_path_is_walked_exactly() -> None:
    w = Walker(CORNERED, speed=0.7, start_after=0.5)
    g = Gait(w, np.random.default_rng(3))
    for t in np.linspace(-1.0, 30.0, 997):
        assert g.position_xy(float(t)) == w.position_xy(float(t))
        np.testing.assert_array_equal(g.position(float(t)), w.position(float(t)))
    np.testing.assert_array_equal(g.wander_offset, 0.0)
    np.testing.assert_array_equal(g.sway_offset, 0.0)
    assert distances_to_polyline(g.path, w.path).max() < 1e-12
    assert g.finished(w.end_time) and not g.finished(w.end_time - 1e-6)


@pytest.mark.parametrize("seed", range(4))
def test_wander_has_about_the_configured_spread(seed: int) -> None:
    # 300 m of gentle curves: about 120 correlation lengths.
    x = np.linspace(0.0, 250.0, 1001)
    g = gait(np.column_stack([x, 6.0 * np.sin(x / 8.0)]), seed, wander=0.06)
    dev = lateral(g, g.path[::5])
    assert 0.06 / 1.5 < dev.std() < 0.06 * 1.5
    assert abs(dev.mean()) < 0.03
    assert np.abs(dev).max() <= walker_reach(g.walker) + 1e-9
    np.testing.assert_allclose(dev, g.wander_offset[::5], atol=2e-3)  # the offset is the lateral deviation


@pytest.mark.parametrize("name", ["sharp corners", "slalom", "corridor"])
def test_wander_is_smooth_and_starts_and_stops_on_the_marks(name: str) -> None:
    path = CORNERED if name == "sharp corners" else load_course(name).person.path
    g = gait(path, wander=0.1)
    w = g.walker
    for t in (0.0, 0.5, w.start_after, w.end_time, w.end_time + 10.0):
        np.testing.assert_array_equal(g.position(t), w.position(t))
    assert g.wander_offset[0] == 0.0 and g.wander_offset[-1] == 0.0
    assert np.abs(g.wander_offset).max() > 0.05
    assert np.diff(g.s).max() <= GAIT_SPACING + 1e-12
    # No jumps between 2 cm samples. (Which side of a sharp corner a point is on is ambiguous: unsigned there.)
    dev = distances_to_polyline(g.path, path) if name == "sharp corners" else lateral(g, g.path)
    assert np.abs(np.diff(dev)).max() < 0.01
    steps = np.hypot(*np.diff(g.path, axis=0).T)
    assert steps.max() < GAIT_SPACING + 0.01
    # Walking it: the body moves continuously, at about the walking speed.
    t, p = walk(g)
    speed = np.hypot(*np.diff(p, axis=0).T) / np.diff(t)
    assert speed.max() < 0.5 * 1.5


def test_sway_oscillates_at_the_step_frequency_while_walking() -> None:
    w = Walker(np.array([[0.0, 0.0], [20.0, 0.0]]), speed=0.5, start_after=1.0, sway=0.025)
    g = Gait(w, np.random.default_rng(1))
    t, p = walk(g, 0.005)
    y = p[:, 1]
    np.testing.assert_allclose(p[:, 0], [w.position_xy(float(x))[0] for x in t], atol=1e-12)  # sideways only
    walking = (t > w.start_after + 2.0) & (t < w.end_time - 2.0)
    assert np.abs(y[walking]).max() == pytest.approx(0.025, abs=5e-4)
    assert np.sqrt(np.mean(y[walking] ** 2)) == pytest.approx(0.025 / math.sqrt(2), rel=0.03)
    crossings = t[walking][1:][np.diff(np.sign(y[walking])) != 0]
    period = 2.0 * np.mean(np.diff(crossings))
    assert period == pytest.approx(STRIDE_LENGTH / w.speed, rel=0.01)  # 2.4 s: a step every 1.2 s at 0.5 m/s
    standing = (t <= w.start_after) | (t >= w.end_time)
    np.testing.assert_array_equal(y[standing], 0.0)
    assert np.abs(np.diff(y)).max() < 1e-3


def test_a_gait_is_the_same_for_a_seed_and_differs_between_seeds() -> None:
    a, b, c = gait(seed=5, wander=0.06, sway=0.025), gait(seed=5, wander=0.06, sway=0.025), gait(seed=6, wander=0.06, sway=0.025)
    _, pa = walk(a, 0.1)
    _, pb = walk(b, 0.1)
    _, pc = walk(c, 0.1)
    np.testing.assert_array_equal(pa, pb)
    assert np.abs(pa - pc).max() > 0.02
    assert not np.array_equal(a.sway_offset, c.sway_offset)


# --- Heights, people standing still, groups, poses ------------------------------------------

CROWD = GOOD + """
[[standing]]
position = [2.0, -2.0]
heading = 1.57
height = 1.62
arms_out = true
[[group]]
position = [8.0, 0.0]
heading = 3.14159
count = 3
dark_clothes = true
"""


def test_heights_are_drawn_from_the_course_seed(tmp_path: Path) -> None:
    course = load_course(str(write(tmp_path, CROWD)))
    heights = [p.height for p in course.people]
    assert len(heights) == 2 + 1 + 3
    assert course.standing[0].height == 1.62 and course.standing[0].arms_out
    drawn = [h for i, h in enumerate(heights) if i != 2]
    assert all(1.50 <= h <= 1.95 for h in drawn) and len(set(drawn)) == len(drawn)
    again = load_course(str(write(tmp_path, CROWD)))
    assert [p.height for p in again.people] == heights  # the same people in every load and trial
    reseeded = load_course(str(write(tmp_path, 'seed = 3\n' + CROWD)))
    assert reseeded.seed == 3 and [p.height for p in reseeded.people] != heights
    assert reseeded.people[2].height == 1.62
    # Adding someone does not change anyone else.
    more = load_course(str(write(tmp_path, CROWD + "[[standing]]\nposition = [1.0, 2.5]\n")))
    assert [p.height for p in more.people if getattr(p, "label", "") != "standing[1]"] == heights


def test_group_members_stand_shoulder_to_shoulder(tmp_path: Path) -> None:
    course = load_course(str(write(tmp_path, CROWD)))
    members = [p for p in course.standing if p.label == "group[0]"]
    assert [p.member for p in members] == [0, 1, 2]
    xy = np.array([p.position for p in members])
    np.testing.assert_allclose(xy[:, 0], 8.0, atol=1e-5)
    np.testing.assert_allclose(np.diff(xy[:, 1]), -0.55, atol=1e-5)  # facing -x: right to left is -y
    assert all(p.dark_clothes and not p.arms_out and p.heading == pytest.approx(math.pi, abs=1e-5) for p in members)


CROWD_BAD = [
    ("height too small", ("height = 1.62", "height = 0.8"), "standing[0].height", "greater than or equal to 1"),
    ("person height too large", ("start_after = 1.0\n", "start_after = 1.0\nheight = 2.5\n"), "person.height", "less than or equal to 2.2"),
    ("arms out in a group", ("count = 3", "count = 3\narms_out = true"), "group[0].arms_out", "unknown key"),
    ("group of one", ("count = 3", "count = 1"), "group[0].count", "greater than or equal to 2"),
    ("count of the wrong type", ("count = 3", "count = 3.0"), "group[0].count", "valid integer"),
    ("heights per member", ("count = 3", "count = 3\nheights = [1.6, 1.7]"), "group[0].heights", "2 heights given for a group of 3"),
    ("spacing too small", ("count = 3", "count = 3\nspacing = 0.3"), "group[0].spacing", "would overlap"),
    ("standing on the path", ("position = [2.0, -2.0]", "position = [2.0, -0.5]"), "standing[0].position", "from person.path"),
    ("standing in a wall", ("position = [2.0, -2.0]", "position = [12.0, -2.8]"), "standing[0].position", "wall[0]"),
    ("standing in the group", ("position = [2.0, -2.0]", "position = [8.5, 0.2]"), "group[0].position", "stands"),
    ("standing on a bystander's path", ("position = [2.0, -2.0]", "position = [5.3, 1.0]"), "standing[0].position", "bystander[0].path"),
    ("standing at the robot", ("position = [2.0, -2.0]", "position = [-1.2, -0.3]"), "standing[0].position", "robot"),
]


@pytest.mark.parametrize(("case", "edit", "key", "reason"), CROWD_BAD, ids=[c[0] for c in CROWD_BAD])
def test_bad_crowd_is_rejected(tmp_path: Path, case: str, edit: tuple[str, str], key: str, reason: str) -> None:
    assert_rejected(tmp_path, CROWD, case, edit, key, reason)


def test_slalom_has_people_standing_still_and_a_group_clear_of_the_way() -> None:
    from pfd.sim_drivers.people import extent_radius

    course = load_course("slalom")
    groups = {p.label for p in course.standing if p.member >= 0}
    alone = [p for p in course.standing if p.member < 0]
    assert groups and sum(p.member >= 0 for p in course.standing) >= 3 and len(alone) >= 2
    assert any(p.arms_out for p in course.standing) and any(p.dark_clothes for p in course.standing)
    for p in course.standing:
        reach = extent_radius(p.height, p.arms_out, walking=False)
        assert distances_to_polyline(p.position[None, :], course.person.path)[0] - reach >= 1.2
        assert math.hypot(*(p.position - course.robot_pose.position)) - reach >= 1.2
    # The person walks past the group: it is in front of the robot's camera near the end of the path.
    members = np.array([p.position for p in course.standing if p.member >= 0])
    assert members[:, 0].min() > course.person.path[-1, 0]


def test_a_walker_stops_and_changes_pace_where_the_course_says() -> None:
    """10 m at 1 m/s from t = 2 s, a 3 s stop at 4 m, 1.5 m/s from 7 m on."""
    w = Walker(np.array([[0.0, 0.0], [10.0, 0.0]]), 1.0, start_after=2.0, pauses=((4.0, 3.0),), paces=((7.0, 1.5),))
    assert w.distance_walked(1.0) == 0.0 and w.speed_at(1.0) == 0.0
    assert w.distance_walked(4.0) == pytest.approx(2.0) and w.speed_at(4.0) == 1.0
    assert w.distance_walked(6.5) == pytest.approx(4.0) and w.speed_at(6.5) == 0.0  # stopped: 6 s to 9 s
    assert w.distance_walked(9.0) == pytest.approx(4.0)
    assert w.distance_walked(11.0) == pytest.approx(6.0)
    assert w.distance_walked(13.0) == pytest.approx(8.5) and w.speed_at(13.0) == 1.5  # 7 m at 12 s, then 1.5 m/s
    assert w.end_time == pytest.approx(12.0 + 3.0 / 1.5)
    assert w.distance_walked(30.0) == pytest.approx(10.0) and w.finished(14.01) and w.speed_at(20.0) == 0.0
    t = np.linspace(0.0, 20.0, 2001)
    s = np.array([w.distance_walked(x) for x in t])
    assert np.all(np.diff(s) >= 0) and np.all(np.diff(s) <= 1.5 * (t[1] - t[0]) + 1e-12)  # continuous, never faster


def test_a_course_file_gives_pauses_and_changes_of_pace(tmp_path: Path) -> None:
    text = GOOD.replace("start_after = 1.0\n", "start_after = 1.0\n[[person.pause]]\nat = 2.0\nseconds = 4.0\n[[person.pace]]\nat = 3.0\nspeed = 1.2\n", 1)
    person = load_course(str(write(tmp_path, text))).person
    assert person.pauses == ((2.0, 4.0),) and person.paces == ((3.0, 1.2),)
    assert person.end_time == pytest.approx(1.0 + 3.0 / 0.5 + 4.0 + (person.length - 3.0) / 1.2)


def test_a_polygon_of_thousands_of_vertices_is_judged_at_once() -> None:
    """The check for crossing edges was quadratic: an obstacle of 4,000 vertices took over two minutes.
    A convex outline needs none (it turns one way, once round); other large outlines are refused as
    not convex, or as winding round more than once, without the search. Counted in work, not timed: the
    crossing search is not run at all for them."""
    import math

    from pfd.sim_drivers import course as course_module
    from pfd.sim_drivers.course import polygon_problem

    calls: list[int] = []
    search = course_module._first_crossing
    course_module._first_crossing = lambda p: calls.append(len(p)) or search(p)  # type: ignore[assignment]
    try:
        a = np.linspace(0.0, 2.0 * math.pi, 4000, endpoint=False)
        assert polygon_problem(np.c_[np.cos(a), np.sin(a)]) is None
        r = np.where(np.arange(4000) % 2, 0.5, 1.0)
        assert "not convex" in polygon_problem(np.c_[r * np.cos(a), r * np.sin(a)])
        twice = np.linspace(0.0, 4.0 * math.pi, 4000, endpoint=False)
        assert "winds round 2 times" in polygon_problem(np.c_[np.cos(twice), np.sin(twice)])
        assert calls == []  # large outlines: no quadratic search
        k = np.arange(5)
        pentagram = np.c_[np.cos(4 * np.pi * k / 5), np.sin(4 * np.pi * k / 5)]  # turns one way, but twice round
        assert "edges 0 and 2 cross" in polygon_problem(pentagram) and calls == [5]
    finally:
        course_module._first_crossing = search
