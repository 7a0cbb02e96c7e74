"""Shortest paths on the inflated occupancy grid, from the localized robot to a point short of the person.

Section III-E of the paper: the robot drives the shortest way to the person through the mapped free
space. The grid's free cells, less the obstacles grown by the robot's circumscribed radius plus a margin,
form an 8-connected graph (steps of 1 and sqrt(2) cells) built once per map. A plan is a bidirectional
Dijkstra run by scipy.sparse.csgraph from both ends at once, with a distance limit that starts a little
above the octile distance and grows until the two searches meet: two small discs are explored instead
of the whole map. On a 400 x 400 grid that search is about 3 times faster than a heapq A* in Python
and 2 to 3 times faster than a full Dijkstra (benchmarks/bench_planner.py). The cell path is then
shortcut by line of sight, lightly averaged where that stays clear, and resampled at the follower's
spacing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage, sparse
from scipy.sparse.csgraph import dijkstra

from pfd.config import PfdConfig
from pfd.geometry import (
    FloatArray,
    Pose2D,
    cumulative_length,
    polyline_length,
    resample_polyline,
)
from pfd.navigation.occupancy_map import OccupancyMap

SQRT2 = math.sqrt(2.0)
_EIGHT = np.ones((3, 3), dtype=bool)  # 8-connectivity, as the graph's steps
_STEPS = ((0, 1, 1.0), (1, 0, 1.0), (1, 1, SQRT2), (1, -1, SQRT2))  # (drow, dcol, cost): each edge once
_FIRST_LIMIT = 1.1  # the first search limit, times the octile distance (cluttered rooms rarely need more) ...
_LIMIT_SLACK = 4.0  # ... plus this many cells
_LIMIT_GROWTH = 1.5  # the limit grows by this factor until the searches meet
_SHORTCUT_TRIES = 16  # path points tried at once for a line-of-sight shortcut
_SMOOTHING = 0.2  # window of the moving average over the shortcut path (m)
_GOAL_REACH = 2.0  # goals are sought up to this much farther from the person than goal_distance (m)
_PERSON_TOLERANCE = 0.3  # a person estimate inside a mapped obstacle is moved out by up to this (m)
_GOAL_BATCH = 64  # candidate goals checked for sight of the person at once (doubling)
_FINE = 4  # the clearance grid has this many cells per map cell along each axis


@dataclass(frozen=True)
class PlanResult:
    """A plan, or why there is none (then ``path`` is None and the robot waits)."""

    path: FloatArray | None  # (N, 2) metres at the path spacing, from the robot to the goal
    goal: FloatArray | None  # (2,) the goal cell's centre
    reason: str  # "ok", or what prevented a plan
    length_m: float  # length of ``path`` (0 without one)
    expanded: int  # cells settled by the search


class _Raster:
    """A boolean raster over the map (cells of ``cell`` metres from ``corner``), read at points; off the map reads True."""

    def __init__(self, blocked: NDArray[np.bool_], cell: float, corner: FloatArray) -> None:
        self._flat = np.pad(blocked, 1, constant_values=True).ravel()
        self._width = blocked.shape[1] + 2
        self._top = np.array([blocked.shape[1], blocked.shape[0]], dtype=float)  # the border's (x, y) index
        self._cell = cell
        self._corner = corner

    def at(self, points: FloatArray) -> NDArray[np.bool_]:
        xy = np.clip(np.floor((points - self._corner) / self._cell), -1.0, self._top) + 1.0
        return self._flat[(xy[:, 1] * self._width + xy[:, 0]).astype(np.intp)]


def _fail(reason: str) -> PlanResult:
    return PlanResult(None, None, reason, 0.0, 0)


def _fmt(xy: ArrayLike) -> str:
    x, y = np.asarray(xy, dtype=float)
    return f"({x:.2f}, {y:.2f})"


def robot_radius(cfg: PfdConfig) -> float:
    """Circumscribed radius of the footprint about Pm: the corner farthest from the wheel axis centre."""
    r = cfg.robot
    return math.hypot(max(r.front, r.rear), r.width / 2.0)


class GridPlanner:
    """Plans on one map; everything that depends only on the map is computed once, here.

    Public for callers and benchmarks: ``map``, ``radius`` (the inflation radius, m), ``free`` (the cells
    the robot's centre may occupy) and ``graph`` (their 8-connected graph).
    """

    def __init__(self, occupancy: OccupancyMap, cfg: PfdConfig) -> None:
        self.map = occupancy
        self.radius = robot_radius(cfg) + cfg.navigation.inflation_margin
        self._goal_distance = cfg.navigation.goal_distance
        self._spacing = cfg.path.spacing
        self._raw_free = occupancy.free()
        self.free = self._raw_free & ~occupancy.inflated(self.radius)
        """Cells the robot's centre may occupy; node k of :attr:`graph` is the k-th of them in row-major order."""
        corner, res = np.array(occupancy.origin[:2]), occupancy.resolution
        self._inflation = _Raster(~self.free, res, corner)
        self._obstacles = _Raster(~self._raw_free, res, corner)
        fine = ndimage.binary_dilation(np.kron(~self.free, np.ones((_FINE, _FINE), dtype=bool)), _EIGHT)
        self._clearance = _Raster(fine, res / _FINE, corner)
        """The inflation grown by a quarter cell, on quarter cells: a point off it keeps its quarter cell clear."""
        self._component, _ = ndimage.label(self.free, structure=_EIGHT)
        self._raw_component, _ = ndimage.label(self._raw_free, structure=_EIGHT)
        self._flat = np.flatnonzero(self.free)  # node -> flat cell index
        self._node = np.full(self.free.size, -1, dtype=np.intp)  # flat cell index -> node
        self._node[self._flat] = np.arange(len(self._flat))
        self.graph = self._build_graph()
        """The 8-connected graph of :attr:`free` (CSR, symmetric, costs 1 and sqrt(2) in cells)."""
        self._nearest_raw_free = ndimage.distance_transform_edt(
            ~self._raw_free, return_distances=False, return_indices=True
        )

    def _build_graph(self) -> sparse.csr_array:
        rows, cols = self.free.shape
        r, c = np.divmod(self._flat, cols)
        heads, tails, costs = [], [], []
        for dr, dc, step_cost in _STEPS:
            r2, c2 = r + dr, c + dc
            ok = (r2 < rows) & (c2 >= 0) & (c2 < cols)
            ok[ok] = self.free[r2[ok], c2[ok]]
            heads.append(self._node[r[ok] * cols + c[ok]])
            tails.append(self._node[r2[ok] * cols + c2[ok]])
            costs.append(np.full(int(ok.sum()), step_cost))
        head, tail, cost = (np.concatenate(a) for a in (heads, tails, costs))
        n = len(self._flat)
        both = (np.concatenate([head, tail]).astype(np.int32), np.concatenate([tail, head]).astype(np.int32))
        return sparse.coo_array((np.concatenate([cost, cost]), both), shape=(n, n)).tocsr()

    # --- Grid queries ---------------------------------------------------------------------------

    def _cell(self, xy: ArrayLike) -> tuple[int, int] | None:
        rc = self.map.world_to_cell(np.asarray(xy, dtype=float))
        return (int(rc[0]), int(rc[1])) if self.map.inside(rc) else None

    def _clear(self, raster: _Raster, a: ArrayLike, b: ArrayLike) -> NDArray[np.bool_]:
        """Whether each segment a_k-b_k (or a-b_k) keeps off the True cells of ``raster``, sampled every half map cell.

        On the clearance grid (the inflation grown by a quarter cell) a clear segment is exact: every
        point of it lies within a quarter cell of a sample, hence off the inflation.
        """
        b = np.atleast_2d(np.asarray(b, dtype=float))
        a = np.broadcast_to(np.asarray(a, dtype=float), b.shape)
        steps = np.ceil(np.hypot(*(b - a).T) / (0.5 * self.map.resolution)).astype(np.intp) + 1
        seg = np.repeat(np.arange(len(b)), steps)
        k = np.arange(len(seg)) - np.repeat(np.cumsum(steps) - steps, steps)
        t = k / np.maximum(steps - 1, 1)[seg]
        hit = raster.at(a[seg] + t[:, None] * (b - a)[seg])
        return np.bincount(seg, weights=hit, minlength=len(b)) == 0

    def _nearest_in_sight(
        self, origin: FloatArray, cells: NDArray[np.intp], toward: FloatArray, blocked: _Raster
    ) -> NDArray[np.intp] | None:
        """Of ``cells``, the one nearest ``toward`` whose centre ``origin`` sees past ``blocked`` cells."""
        centres = self.map.cell_to_world(cells)
        order = np.argsort(np.hypot(*(centres - toward).T), kind="stable")
        start, batch = 0, _GOAL_BATCH
        while start < len(order):
            idx = order[start : start + batch]
            seen = self._clear(blocked, origin, centres[idx])
            if seen.any():
                return cells[idx[int(np.argmax(seen))]]
            start, batch = start + batch, 2 * batch
        return None

    def _cells_near(self, xy: FloatArray, radius: float) -> NDArray[np.intp]:
        """The (row, col) of the grid cells whose centres lie within ``radius`` of ``xy``."""
        rows, cols = self.map.shape
        k = math.ceil(radius / self.map.resolution) + 1
        r0, c0 = self.map.world_to_cell(xy)
        rr, cc = np.mgrid[max(r0 - k, 0) : min(r0 + k + 1, rows), max(c0 - k, 0) : min(c0 + k + 1, cols)]
        cells = np.column_stack([rr.ravel(), cc.ravel()])
        return cells[np.hypot(*(self.map.cell_to_world(cells) - xy).T) <= radius]

    # --- The ends of a plan -----------------------------------------------------------------------

    def _step_out(self, robot: FloatArray) -> NDArray[np.intp] | None:
        """The free cell nearest a robot grazing an inflation, reached without crossing a mapped obstacle."""
        near = self._cells_near(robot, self.radius)
        near = near[self.free[near[:, 0], near[:, 1]]]
        return self._nearest_in_sight(robot, near, robot, self._obstacles) if len(near) else None

    def _goal(self, robot: FloatArray, person: FloatArray, component: int) -> tuple[NDArray[np.intp] | None, str]:
        """The reachable free cell nearest the point ``goal_distance`` short of the person, in their sight."""
        person_rc = self._cell(person)
        if person_rc is None:
            return None, f"the person at {_fmt(person)} is outside the map"
        seen_from = person
        if not self._raw_free[person_rc]:
            moved = self._nearest_raw_free[:, person_rc[0], person_rc[1]]
            seen_from = self.map.cell_to_world(moved)
            if np.hypot(*(seen_from - person)) > _PERSON_TOLERANCE + self.map.resolution:
                return None, f"the person at {_fmt(person)} is inside an obstacle or unknown space of the map"
            person_rc = (int(moved[0]), int(moved[1]))
        gap = float(np.hypot(*(person - robot)))
        toward = (person - robot) / gap if gap > 0 else np.zeros(2)
        ideal = person - min(self._goal_distance, gap) * toward
        person_component = self._raw_component[person_rc]

        def pick(cells: NDArray[np.intp]) -> NDArray[np.intp] | None:
            """Eligible: reachable, not the person's cell, and in the person's free space (a cheap prune before sight)."""
            r, c = cells.T
            ok = (self._component[r, c] == component) & (self._raw_component[r, c] == person_component)
            ok &= (r != person_rc[0]) | (c != person_rc[1])
            return self._nearest_in_sight(seen_from, cells[ok], ideal, self._obstacles) if ok.any() else None

        reach = self._goal_distance + _GOAL_REACH
        goal = pick(self.map.world_to_cell(ideal)[None, :])  # the point itself usually does
        if goal is None:
            goal = pick(self._cells_near(person, reach))
        if goal is None:
            return None, f"no free cell the robot can reach is in sight of the person within {reach:.1f} m of them"
        return goal, "ok"

    # --- Search and smoothing -------------------------------------------------------------------

    def search(self, start: tuple[int, int], goal: tuple[int, int]) -> tuple[NDArray[np.intp] | None, int]:
        """The shortest 8-connected cell path (K, 2) of free cells from ``start`` to ``goal``, and the cells settled.

        None when either end is not free or they are not connected. Exact: with both searches limited to
        half the limit plus one diagonal step, every shortest path no longer than the limit has a cell
        that both searches reach, so the least sum of the two distances is the shortest distance once
        it is within the limit.
        """
        if not self.map.inside(np.array([start, goal])).all():
            return None, 0
        cols = self.map.shape[1]
        s, g = (int(self._node[r * cols + c]) for r, c in (start, goal))
        if s < 0 or g < 0 or self._component[start] != self._component[goal]:
            return None, 0
        dr, dc = abs(start[0] - goal[0]), abs(start[1] - goal[1])
        limit = _FIRST_LIMIT * (max(dr, dc) + (SQRT2 - 1.0) * min(dr, dc)) + _LIMIT_SLACK
        expanded = 0
        while True:
            dist, pred = dijkstra(self.graph, indices=[s, g], limit=limit / 2 + SQRT2, return_predecessors=True)
            expanded += int(np.isfinite(dist).sum())
            total = dist[0] + dist[1]
            meet = int(np.argmin(total))
            if total[meet] <= limit:
                break
            limit *= _LIMIT_GROWTH
        halves = []
        for tree in pred:
            chain = [meet]
            while tree[chain[-1]] >= 0:
                chain.append(int(tree[chain[-1]]))
            halves.append(chain)
        nodes = np.array(halves[0][::-1] + halves[1][1:])
        return np.column_stack(np.divmod(self._flat[nodes], cols)), expanded

    def _shortcut(self, points: FloatArray) -> FloatArray:
        """Greedy line-of-sight shortcutting: from each kept point, on to the farthest point in clear sight."""
        keep, i, n = [0], 0, len(points)
        while i < n - 1:
            j, lo, width = i + 1, i + 1, _SHORTCUT_TRIES
            while lo < n:
                tries = np.unique(np.linspace(lo, min(lo + width, n) - 1, _SHORTCUT_TRIES).astype(np.intp))
                clear = self._clear(self._clearance, points[i], points[tries])
                if clear.any():
                    j = int(tries[clear][-1])
                if not clear[-1]:
                    break
                lo, width = int(tries[-1]) + 1, 2 * width
            keep.append(j)
            i = j
        return points[keep]

    def _smooth(self, points: FloatArray, keep_length: float) -> FloatArray:
        """Resampled at the spacing, averaged where the average keeps a quarter cell clear of the inflation.

        The first ``keep_length`` metres (a step out of an inflation) are not checked. Should the average
        still put a point on a blocked cell, the unaveraged path is returned.
        """
        plain = resample_polyline(points, self._spacing)
        span = round(_SMOOTHING / self._spacing) | 1
        if len(plain) <= 2 or span < 3:
            return plain
        avg = ndimage.uniform_filter1d(plain, size=span, axis=0, mode="nearest")
        avg[[0, -1]] = plain[[0, -1]]
        ok = ~self._clearance.at(avg)
        smooth = resample_polyline(np.where(ok[:, None], avg, plain), self._spacing)
        checked = smooth[cumulative_length(smooth) > keep_length + self._spacing] if keep_length > 0 else smooth
        if self._inflation.at(checked).any():
            return plain
        return smooth

    # --- Planning -------------------------------------------------------------------------------

    def plan(self, start: Pose2D, person_xy: ArrayLike) -> PlanResult:
        """The path from the robot at ``start`` to a free point about ``goal_distance`` short of the person."""
        robot = start.position
        person = np.asarray(person_xy, dtype=float).reshape(2)
        if not (np.all(np.isfinite(robot)) and np.all(np.isfinite(person))):
            return _fail("the robot's or the person's position is not finite")
        start_rc = self._cell(robot)
        if start_rc is None:
            return _fail(f"the robot at {_fmt(robot)} is outside the map")
        if not self._raw_free[start_rc]:
            return _fail(f"the robot at {_fmt(robot)} is inside an obstacle or unknown space of the map")
        entry = start_rc
        if not self.free[start_rc]:
            stepped = self._step_out(robot)
            if stepped is None:
                return _fail(f"the robot at {_fmt(robot)} is within {self.radius:.2f} m of obstacles and no free cell is in reach")
            entry = (int(stepped[0]), int(stepped[1]))
        goal, reason = self._goal(robot, person, int(self._component[entry]))
        if goal is None:
            return _fail(reason)
        cells, expanded = self.search(entry, (int(goal[0]), int(goal[1])))
        assert cells is not None, "the goal is taken from the entry's component"
        centres = self.map.cell_to_world(cells)
        if entry == start_rc:
            route = self._shortcut(np.vstack([robot, centres]))
            stepped_out = 0.0
        else:
            route = np.vstack([robot, self._shortcut(centres)])
            stepped_out = float(np.hypot(*(centres[0] - robot)))
        path = self._smooth(route, stepped_out)
        return PlanResult(path, centres[-1], "ok", polyline_length(path), expanded)
