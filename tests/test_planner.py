"""The grid planner and the re-planning rule: shortest paths against scipy's Dijkstra, the goal short of the
person, smoothing that stays clear of the inflation, the bad cases (enclosed person, robot in an inflation or
an obstacle), the paper's 50 cm re-planning threshold and the hand-over of a new path to the follower."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import sparse
from scipy.sparse.csgraph import dijkstra

from pfd.config import PfdConfig, with_overrides
from pfd.geometry import (
    Pose2D,
    closest_point,
    cumulative_length,
    polyline_length,
    resample_polyline,
)
from pfd.navigation.adaptive import Replanner, splice
from pfd.navigation.occupancy_map import OCCUPIED, OccupancyMap
from pfd.navigation.site_map import render_course
from pfd.navigation.planner import GridPlanner, PlanResult, robot_radius
from pfd.sim_drivers.course import load_course

RES = 0.05
SPACING = PfdConfig().path.spacing
GOAL = PfdConfig().navigation.goal_distance


def _map(occupied: np.ndarray, resolution: float = RES) -> OccupancyMap:
    return OccupancyMap(np.where(occupied, OCCUPIED, 0).astype(np.int8), resolution, (0.0, 0.0, 0.0))


def _room(size: int = 160) -> np.ndarray:
    """An empty square room (8 m at 5 cm) with one-cell walls."""
    occ = np.zeros((size, size), dtype=bool)
    occ[[0, -1], :] = occ[:, [0, -1]] = True
    return occ


def _scattered(seed: int, size: int = 160, boxes: int = 40) -> np.ndarray:
    rng = np.random.default_rng(seed)
    occ = _room(size)
    for _ in range(boxes):
        r, c = rng.integers(0, size, 2)
        h, w = rng.integers(2, 12, 2)
        occ[r : r + h, c : c + w] = True
    return occ


def _reference_distances(free: np.ndarray, start: tuple[int, int]) -> np.ndarray:
    """Dijkstra on the 8-connected graph of ``free`` (costs 1 and sqrt(2)), built cell by cell."""
    rows, cols = free.shape
    index = -np.ones(free.shape, dtype=int)
    index[free] = np.arange(free.sum())
    edges = []
    for r, c in zip(*np.nonzero(free)):
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                rr, cc = r + dr, c + dc
                if (dr or dc) and 0 <= rr < rows and 0 <= cc < cols and free[rr, cc]:
                    edges.append((index[r, c], index[rr, cc], math.hypot(dr, dc)))
    n = int(free.sum())
    i, j, w = zip(*edges) if edges else ((), (), ())
    graph = sparse.csr_matrix((w, (i, j)), shape=(n, n))
    dist = np.full(free.shape, np.inf)
    dist[free] = dijkstra(graph, indices=index[start])
    return dist


def _cell_path_length(cells: np.ndarray) -> float:
    steps = np.diff(cells, axis=0)
    assert np.all(np.abs(steps).max(axis=1) == 1), "consecutive cells must be 8-neighbours"
    return float(np.hypot(*steps.T).sum())


def _in_cells(m: OccupancyMap, mask: np.ndarray, xy: np.ndarray) -> np.ndarray:
    rc = m.world_to_cell(xy)
    return mask[rc[:, 0], rc[:, 1]]


# --- The search --------------------------------------------------------------------------------


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), density=st.floats(0.0, 0.45), rows=st.integers(6, 24), cols=st.integers(6, 24))
def test_cell_path_length_is_the_dijkstra_distance(seed, density, rows, cols):
    rng = np.random.default_rng(seed)
    planner = GridPlanner(_map(rng.random((rows, cols)) < density, resolution=0.2), PfdConfig())
    free = np.argwhere(planner.free)
    if len(free) == 0:
        return
    for _ in range(5):
        a, b = (tuple(int(v) for v in free[k]) for k in rng.integers(len(free), size=2))
        expected = _reference_distances(planner.free, a)[b]
        cells, expanded = planner.search(a, b)
        if not np.isfinite(expected):
            assert cells is None
            continue
        assert tuple(cells[0]) == a and tuple(cells[-1]) == b
        assert planner.free[cells[:, 0], cells[:, 1]].all()
        assert _cell_path_length(cells) == pytest.approx(expected, abs=1e-9)
        assert expanded >= len(cells)


POINT_ROBOT = with_overrides(PfdConfig(), robot={"width": 0.05, "front": 0.02, "rear": 0.02}, navigation={"inflation_margin": 0.0})
"""A robot smaller than a cell: its free cells are the map's."""


MEETING_CASES = [  # grids top row first, found by random search, where a sloppier meeting rule gives a longer path
    (
        [
            "########################",
            "#...###.###.....###.####",
            "#...######......###....#",
            "#...######.###....###..#",
            "#......###.###....######",
            "#...###....###...#######",
            "#...####.###.....###.###",
            "#...####.####....#####.#",
            "########################",
        ],
        (4, 10), (1, 15), 6 + 3 * math.sqrt(2),  # searches limited to half the limit, without the diagonal step
    ),
    (
        [
            "################", "######.....#####", "#.#########..###", "##.#############", "###..########..#",
            "#############..#", "##########..####", "#..#############", "##..###...######", "##..###..#######",
            "##.......#######", "##...########..#", "##...#######...#", "##...#####.....#", "#...........####",
            "#....###....####", "########....####", "########..######", "######...#######", "###.###..#######",
            "############.###", "############...#", "################",
        ],
        (6, 11), (13, 8), 8 + 5 * math.sqrt(2),  # the first meeting taken without checking it against the limit
    ),
]


@pytest.mark.parametrize(("rows", "start", "goal", "length"), MEETING_CASES)
def test_search_is_exact_where_the_two_searches_meet_at_their_limits(rows, start, goal, length):
    occ = np.array([[ch == "#" for ch in row] for row in rows[::-1]])
    planner = GridPlanner(_map(occ, resolution=0.2), POINT_ROBOT)
    assert np.array_equal(planner.free, ~occ)
    cells, _ = planner.search(start, goal)
    assert _reference_distances(planner.free, start)[goal] == pytest.approx(length)
    assert _cell_path_length(cells) == pytest.approx(length, abs=1e-9)


def test_search_is_exact_in_a_maze_far_longer_than_the_straight_line():
    occ = np.zeros((41, 41), dtype=bool)
    for k, col in enumerate(range(4, 40, 4)):  # walls across the grid, open alternately at the top and bottom
        occ[:, col] = True
        occ[(39 if k % 2 else 1), col] = False
    planner = GridPlanner(_map(occ, resolution=0.1), POINT_ROBOT)
    start, goal = (20, 1), (20, 39)
    cells, _ = planner.search(start, goal)
    expected = _reference_distances(planner.free, start)[goal]
    assert expected > 5 * 38  # the limit had to grow several times
    assert _cell_path_length(cells) == pytest.approx(expected, abs=1e-9)


def test_search_refuses_blocked_and_outside_cells():
    planner = GridPlanner(_map(_room(40)), PfdConfig())
    assert planner.search((0, 0), (20, 20)) == (None, 0)
    assert planner.search((20, 20), (20, 400)) == (None, 0)


# --- The smoothed path --------------------------------------------------------------------------


def test_smoothed_path_stays_out_of_the_inflation_and_is_resampled():
    cfg = PfdConfig()
    m = _map(_scattered(3))
    planner = GridPlanner(m, cfg)
    rng = np.random.default_rng(4)
    free = np.argwhere(planner.free)
    planned = 0
    while planned < 15:
        a, b = free[rng.integers(len(free), size=2)]
        robot, person = m.cell_to_world(a) + rng.uniform(-0.02, 0.02, 2), m.cell_to_world(b)
        result = planner.plan(Pose2D(*robot, 0.3), person)
        if result.path is None:
            assert "sight" in result.reason
            continue
        planned += 1
        path = result.path
        assert np.allclose(path[0], robot) and np.allclose(path[-1], result.goal)
        assert _in_cells(m, planner.free, path).all()
        steps = np.hypot(*np.diff(path, axis=0).T)
        assert steps.max() <= SPACING + 1e-9
        if len(steps) > 1:
            assert np.median(steps[:-1]) == pytest.approx(SPACING, rel=1e-6)
        cells, _ = planner.search(tuple(m.world_to_cell(robot)), tuple(m.world_to_cell(result.goal)))
        assert result.length_m == pytest.approx(polyline_length(path))
        assert np.hypot(*(result.goal - robot)) - 1e-9 <= result.length_m <= _cell_path_length(cells) * RES + RES


def test_path_around_the_slalom_keeps_the_robot_clear_of_the_obstacles():
    cfg = PfdConfig()
    course = load_course("slalom")
    m = render_course(course)
    result = GridPlanner(m, cfg).plan(course.robot_pose, [16.0, 0.0])
    assert result.reason == "ok"
    dense = resample_polyline(result.path, 0.005)
    clearance = m.distance_field(2.0)[tuple(m.world_to_cell(dense).T)]
    assert clearance.min() >= robot_radius(cfg)
    assert np.hypot(*(result.goal - [16.0, 0.0])) == pytest.approx(cfg.navigation.goal_distance, abs=0.75 * RES)


# --- The goal -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def room() -> GridPlanner:
    return GridPlanner(_map(_room()), PfdConfig())


def test_goal_is_goal_distance_short_of_the_person_in_the_open(room):
    result = room.plan(Pose2D(1.0, 4.0), [6.0, 4.0])
    assert result.reason == "ok"
    assert result.goal == pytest.approx([6.0 - GOAL, 4.0], abs=0.75 * RES)
    assert room.free[tuple(room.map.world_to_cell(result.goal))]
    assert result.length_m == pytest.approx(5.0 - GOAL, abs=RES)


def test_robot_within_goal_distance_stays_where_it_is(room):
    result = room.plan(Pose2D(6.0 - 0.6 * GOAL, 4.0), [6.0, 4.0])
    assert result.reason == "ok"
    assert result.length_m < RES


@settings(max_examples=40, deadline=None)
@given(robot=st.tuples(st.floats(0.1, 7.9), st.floats(0.1, 7.9)), person=st.tuples(st.floats(0.1, 7.9), st.floats(0.1, 7.9)))
def test_goal_is_the_free_cell_nearest_the_point_short_of_the_person(room, robot, person):
    """In a convex room every free cell is in the person's sight, so the goal is the free cell nearest the ideal point."""
    robot, person = np.array(robot), np.array(person)
    result = room.plan(Pose2D(*robot), person)
    if not room.free[tuple(room.map.world_to_cell(robot))]:
        return  # the start cases have their own tests
    assert result.reason == "ok"
    goal_rc = room.map.world_to_cell(result.goal)
    assert room.free[tuple(goal_rc)]
    assert tuple(goal_rc) != tuple(room.map.world_to_cell(person))
    gap = np.hypot(*(person - robot))
    ideal = person - min(GOAL, gap) * (person - robot) / max(gap, 1e-12)
    cells = np.argwhere(room.free)
    cells = cells[np.any(cells != room.map.world_to_cell(person), axis=1)]
    nearest = np.hypot(*(room.map.cell_to_world(cells) - ideal).T).min()
    assert np.hypot(*(result.goal - ideal)) == pytest.approx(nearest, abs=1e-9)


def test_goal_is_never_the_persons_cell():
    planner = GridPlanner(_map(_room()), with_overrides(PfdConfig(), navigation={"goal_distance": 0.0}))
    person = np.array([6.01, 4.02])
    result = planner.plan(Pose2D(1.0, 4.0), person)
    goal_rc, person_rc = planner.map.world_to_cell(result.goal), planner.map.world_to_cell(person)
    assert tuple(goal_rc) != tuple(person_rc)
    assert np.abs(goal_rc - person_rc).max() == 1


def test_person_inside_an_inflated_obstacle_gets_the_nearest_reachable_free_goal(room):
    person, robot = np.array([4.0, 0.15]), np.array([5.5, 0.5])  # against the south wall; GOAL short is inflated too
    ideal = person - GOAL * (person - robot) / np.hypot(*(person - robot))
    assert not room.free[tuple(room.map.world_to_cell(ideal))]
    result = room.plan(Pose2D(*robot), person)
    assert result.reason == "ok"
    assert room.free[tuple(room.map.world_to_cell(result.goal))]
    nearest = np.hypot(*(room.map.cell_to_world(np.argwhere(room.free)) - ideal).T).min()
    assert np.hypot(*(result.goal - ideal)) == pytest.approx(nearest, abs=1e-9)
    assert result.goal[1] == pytest.approx(room.radius + RES, abs=RES)  # just off the inflation


def test_enclosed_person_gets_no_path_and_a_reason():
    occ = _room()
    occ[60:100, [60, 99]] = True  # a closed 2 m box
    occ[[60, 99], 60:100] = True
    result = GridPlanner(_map(occ), PfdConfig()).plan(Pose2D(1.0, 1.0), [4.0, 4.0])
    assert result == PlanResult(None, None, result.reason, 0.0, 0)
    assert "sight of the person" in result.reason


def test_person_behind_a_wall_is_approached_on_their_side():
    occ = _room()
    occ[:120, 80] = True  # a wall from the south, open in the north
    planner = GridPlanner(_map(occ), PfdConfig())
    result = planner.plan(Pose2D(3.0, 2.0), [4.5, 2.0])  # 1 m short along the line is on the robot's side
    assert result.reason == "ok"
    assert result.goal[0] > 4.0 + planner.radius - RES
    assert result.length_m > 8.0  # round the end of the wall


@pytest.mark.parametrize(
    ("person", "reason"),
    [([20.0, 4.0], "outside the map"), ([4.0, 4.0], "inside an obstacle"), ([np.nan, 4.0], "not finite")],
)
def test_unusable_person_estimates_get_a_reason(person, reason):
    occ = _room()
    occ[60:100, 60:100] = True  # a 2 m block
    result = GridPlanner(_map(occ), PfdConfig()).plan(Pose2D(1.0, 1.0), person)
    assert result.path is None and reason in result.reason


def test_person_just_inside_a_mapped_obstacle_is_moved_out():
    occ = _room()
    occ[60:100, 60:100] = True
    result = GridPlanner(_map(occ), PfdConfig()).plan(Pose2D(1.0, 1.0), [3.1, 4.0])  # 10 cm into the block
    assert result.reason == "ok"


# --- The start ----------------------------------------------------------------------------------


def test_start_inside_an_inflation_steps_out_to_the_nearest_free_cell(room):
    robot = np.array([4.0, 0.2])  # 15 cm from the wall's face, well inside the 0.37 m inflation
    result = room.plan(Pose2D(*robot), [4.0, 5.0])
    assert result.reason == "ok"
    path = result.path
    assert np.allclose(path[0], robot)
    inflated = ~_in_cells(room.map, room.free, path)
    out = int(np.argmin(inflated))  # the first point off the inflation
    assert not inflated[out:].any()
    nearest = np.hypot(*(room.map.cell_to_world(np.argwhere(room.free)) - robot).T).min()
    assert cumulative_length(path)[out] <= nearest + SPACING  # straight to the nearest free cell


@pytest.mark.parametrize(
    ("robot", "reason"),
    [([4.0, 0.02], "inside an obstacle"), ([9.0, 4.0], "outside the map"), ([2.3, 7.0], "no free cell is in reach")],
)
def test_unusable_starts_get_a_reason(robot, reason):
    occ = _room()
    occ[120:, 40] = occ[120:, 52] = True  # a 0.55 m wide alcove in the north, narrower than the inflated robot
    result = GridPlanner(_map(occ), PfdConfig()).plan(Pose2D(*robot), [4.0, 4.0])
    assert result.path is None and reason in result.reason


# --- Re-planning --------------------------------------------------------------------------------


def _ok() -> PlanResult:
    return PlanResult(np.zeros((2, 2)), np.zeros(2), "ok", 0.0, 1)


def test_replans_only_when_the_person_moved_more_than_the_threshold():
    rule = Replanner(PfdConfig())
    assert rule.needs_plan([1.0, 1.0])  # the first estimate
    rule.planned([1.0, 1.0], _ok())
    assert not rule.needs_plan([1.49, 1.0])
    assert not rule.needs_plan([1.0, 1.5])  # exactly 50 cm is not more than 50 cm
    assert rule.needs_plan([1.51, 1.0])
    rule.planned([1.51, 1.0], _ok())
    assert not rule.needs_plan([1.9, 1.0])
    assert (rule.replans, rule.failures) == (2, 0)


def test_a_robot_at_the_end_of_its_path_replans_for_a_smaller_move():
    """The person stopped less than 50 cm on from the last plan: the robot must not stand short of them."""
    rule = Replanner(PfdConfig())
    rule.planned([1.0, 1.0], PlanResult(np.zeros((2, 2)), np.zeros(2), "ok", 0.0, 0))
    assert not rule.needs_plan([1.3, 1.0])
    assert not rule.needs_plan([1.05, 1.0], path_used_up=True)  # estimate noise is no move
    assert rule.needs_plan([1.3, 1.0], path_used_up=True)


def test_a_failed_plan_is_retried_at_the_next_estimate():
    rule = Replanner(PfdConfig())
    rule.planned([1.0, 1.0], _ok())
    rule.planned([2.0, 1.0], PlanResult(None, None, "no path", 0.0, 0))
    assert rule.needs_plan([2.0, 1.0])
    assert (rule.replans, rule.failures) == (1, 1)
    assert not rule.needs_plan([np.nan, 1.0])


# --- Splicing -----------------------------------------------------------------------------------


def _heading(path: np.ndarray, k: int) -> float:
    d = path[k + 1] - path[k]
    return math.atan2(d[1], d[0])


def test_splice_starts_where_the_robot_is_on_the_old_path_and_ends_on_the_new_one():
    old = resample_polyline([[0.0, 0.0], [5.0, 0.0]], SPACING)
    robot = np.array([1.003, 0.04])  # 4 cm to the left of the old path
    new = resample_polyline([robot, [2.0, 1.0], [3.0, 1.0]], SPACING)
    out = splice(old, new, robot)
    assert np.hypot(*(out[0] - closest_point(old, robot).point)) <= SPACING
    assert _heading(out, 0) == pytest.approx(0.0, abs=math.radians(3))  # the old path's heading carries over
    assert np.allclose(out[-1], new[-1])
    assert np.hypot(*np.diff(out, axis=0).T).max() <= 2 * SPACING
    beyond = out[np.hypot(*(out - out[0]).T) > 0.35]
    assert np.allclose(beyond, new[-len(beyond) :])  # past the blend it is the new path


def test_splice_takes_the_new_path_without_a_current_one_or_far_from_it():
    new = resample_polyline([[0.0, 0.0], [1.0, 0.0]], SPACING)
    assert np.array_equal(splice(None, new, [0.0, 0.0]), new)
    old = resample_polyline([[0.0, 2.0], [1.0, 2.0]], SPACING)
    assert np.array_equal(splice(old, new, [0.0, 0.0]), new)
