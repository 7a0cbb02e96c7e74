"""Courses for the simulated world: obstacles, walls, the person's marked path, bystanders, robot start.

A :class:`Walker` is the description of someone walking a marked path; a :class:`Gait` is one seeded
realisation of how they actually walk it (wandering a little off the marks, swaying with their steps, their
legs and arms swinging). A :class:`Standing` person stands still; a group of people standing shoulder to
shoulder is read as one such person per member. Everyone has a stature, given by the course or drawn from
the course's own seed (the same people in every trial on it), and a pose (arms down or out).

A course is read from a TOML file (see docs/courses.md) and validated strictly, because a course that is
physically impossible (a path through a box, a robot starting inside a wall, a concave obstacle the
renderer cannot draw) would make every trial on it meaningless. Every problem raises a
:class:`~pfd.errors.CourseError` naming the file, the key and the reason.
"""

from __future__ import annotations

import math
import re
import zlib
from bisect import bisect_right
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from numpy.typing import ArrayLike
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from pfd.config import RobotConfig, parse_toml_text, read_text_file, validation_error
from pfd.errors import CourseError
from pfd.geometry import (
    FloatArray,
    Pose2D,
    as_points,
    cumulative_length,
    distances_to_polyline,
    point_at_length,
    point_in_polygon,
    segments_intersect,
)
from pfd.sim_drivers.people import (
    DEFAULT_HEIGHT,
    HEIGHT_LIMITS,
    extent_radius,
    footprint_radius,
    group_positions,
    random_height,
    shoulder_width,
)

PERSON_PATH_MARGIN = 0.05
"""The person's path must keep half the robot's width plus this margin from every obstacle and wall (m),
on top of the room the person's wander and sway take (see :func:`walker_reach`)."""

MAX_WANDER = 0.5
"""Largest ``wander`` and ``sway`` a course may give a walker (m)."""
WANDER_LIMIT = 2.0
"""A walker's wander offset is soft-limited to this many times ``wander`` (so never reaches it)."""
WANDER_CORRELATION = 2.5
"""Correlation length of the wander (m): offsets this far apart along the path are correlated by 1/e."""
WANDER_TAPER = 1.0
"""The wander grows from 0 over this much of the path's start and dies down over as much of its end (m)."""
STRIDE_LENGTH = 1.2
"""Distance walked in one full left-right sway cycle, two steps (m)."""
SWAY_TAPER = 0.6
"""The sway builds up over the first step and dies down over the last (m)."""
GROUP_SPACING = 0.55
"""Default distance (m) between the centres of neighbours in a group standing shoulder to shoulder."""
MAX_GROUP = 12
"""Most people a ``[[group]]`` may hold."""
GAIT_SPACING = 0.02
"""A gait is tabulated about this often along the marked path (m), and interpolated in between."""
_HEADING_SMOOTHING = 0.25
"""Standard deviation (m) of the Gaussian that smooths the marked path's direction for the lateral offsets,
so that they turn smoothly at the path's corners."""
_WANDER_GAIN = 1.3132
"""The underlying Gaussian process has this many times ``wander`` as standard deviation, so that after the
soft limit at WANDER_LIMIT * ``wander`` (for a WANDER_LIMIT of 2) the offset has standard deviation ``wander``."""


def _frozen(points: ArrayLike) -> FloatArray:
    p = as_points(points).copy()
    p.setflags(write=False)
    return p


def _frozen_1d(values: ArrayLike) -> FloatArray:
    v = np.array(values, dtype=float)
    v.setflags(write=False)
    return v


def _signed_area(poly: FloatArray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def polygon_problem(polygon: ArrayLike) -> str | None:
    """Why ``polygon`` cannot be an obstacle footprint (not a simple convex polygon), or None if it can."""
    p = as_points(polygon)
    n = len(p)
    if n < 3:
        return f"a polygon needs at least 3 vertices, got {n}"
    edges = np.roll(p, -1, axis=0) - p
    for i in np.flatnonzero(np.hypot(edges[:, 0], edges[:, 1]) == 0):
        return f"vertices {i} and {(i + 1) % n} coincide"
    cross = edges[:, 0] * np.roll(edges[:, 1], -1) - edges[:, 1] * np.roll(edges[:, 0], -1)
    dot = np.einsum("ij,ij->i", edges, np.roll(edges, -1, axis=0))
    # Turning the same way at every vertex and once round in all is a convex, simple outline: no pair of
    # edges needs checking (that search is quadratic: 4,000 vertices once took two minutes).
    turning = float(np.sum(np.arctan2(cross, dot)))
    one_way = not (np.any(cross > 0) and np.any(cross < 0))
    simple_convex = one_way and abs(abs(turning) - 2 * math.pi) < 1e-6
    if not simple_convex and n <= CROSSING_SEARCH_MAX:
        crossing = _first_crossing(p)
        if crossing is not None:
            return f"edges {crossing[0]} and {crossing[1]} cross (self-intersecting polygon); split it into convex parts"
    if np.any((cross == 0) & (dot < 0)):
        return "the outline folds back on itself (self-intersecting polygon)"
    if not one_way:
        return "the polygon is not convex (the renderer needs convex obstacles); split it into convex parts"
    if not simple_convex:
        return f"the outline winds round {abs(turning) / (2 * math.pi):.0f} times (self-intersecting polygon); split it into convex parts"
    if abs(_signed_area(p)) < 1e-9:
        return "the polygon has no area"
    return None


CROSSING_SEARCH_MAX = 256
"""An outline that is not convex is refused; up to this many vertices the message names two edges that
cross, if any (the search is quadratic)."""


def _first_crossing(p: FloatArray) -> tuple[int, int] | None:
    """The first pair (i, j), i < j, of non-adjacent edges of the closed outline ``p`` that touch or cross,
    each edge tested against all later ones at once."""
    n = len(p)
    a, b = p, np.roll(p, -1, axis=0)
    for i in range(n - 2):
        j = np.arange(i + 2, n if i > 0 else n - 1)  # edge 0 and edge n-1 meet at vertex 0
        hits = np.flatnonzero(segments_intersect(a[i], b[i], a[j], b[j])) if len(j) else np.zeros(0, dtype=np.intp)
        if len(hits):
            return i, int(j[hits[0]])
    return None


def path_problem(path: ArrayLike) -> str | None:
    """Why ``path`` cannot be walked (too few points, repeated points), or None if it can."""
    p = as_points(path)
    if len(p) < 2:
        return f"a path needs at least 2 points, got {len(p)}"
    seg = np.hypot(*np.diff(p, axis=0).T)
    for i in np.flatnonzero(seg == 0):
        return f"points {i} and {i + 1} coincide"
    return None


@dataclass(frozen=True, eq=False)
class Obstacle:
    """A convex vertical prism standing on the floor; the footprint is stored counter-clockwise."""

    polygon: FloatArray
    height: float

    def __post_init__(self) -> None:
        problem = polygon_problem(self.polygon)
        if problem:
            raise ValueError(problem)
        if not self.height > 0:
            raise ValueError(f"obstacle height must be positive, got {self.height}")
        poly = as_points(self.polygon)
        object.__setattr__(self, "polygon", _frozen(poly if _signed_area(poly) > 0 else poly[::-1]))


@dataclass(frozen=True, eq=False)
class Wall:
    """A wall along a polyline: one thin rectangle per segment, squared off past the ends so corners close."""

    points: FloatArray
    height: float = 2.5
    thickness: float = 0.1

    def __post_init__(self) -> None:
        problem = path_problem(self.points)
        if problem:
            raise ValueError(problem)
        if not (self.height > 0 and self.thickness > 0):
            raise ValueError("wall height and thickness must be positive")
        object.__setattr__(self, "points", _frozen(self.points))

    def footprints(self) -> tuple[FloatArray, ...]:
        """The rectangle (4, 2), counter-clockwise, of each segment."""
        half = self.thickness / 2
        out = []
        for a, b in zip(self.points[:-1], self.points[1:]):
            u = (b - a) / np.hypot(*(b - a))
            n = np.array([-u[1], u[0]])
            a0, b0 = a - half * u, b + half * u
            out.append(_frozen([a0 - half * n, b0 - half * n, b0 + half * n, a0 + half * n]))
        return tuple(out)


@dataclass(frozen=True, eq=False)
class Walker:
    """Someone walking a polyline, starting after ``start_after`` and then standing at its end.

    They walk at ``speed``, changing pace where ``paces`` say ((metres walked, new speed), ...) and stopping
    where ``pauses`` say ((metres walked, seconds), ...), as people do: for a word with someone, a door, a
    look at their phone.

    ``wander`` and ``sway`` (m) describe how far off the marks they actually walk (see :class:`Gait`); the
    methods here give the marked path itself. ``height`` is their stature (m), ``arms_out`` holds their arms
    out sideways, ``dark_hair`` and ``dark_clothes`` lose depth returns (see :mod:`pfd.sim_drivers.people`).
    """

    path: FloatArray
    speed: float
    start_after: float = 0.0
    wander: float = 0.0
    sway: float = 0.0
    height: float = DEFAULT_HEIGHT
    arms_out: bool = False
    dark_hair: bool = True
    dark_clothes: bool = False
    paces: tuple[tuple[float, float], ...] = ()
    pauses: tuple[tuple[float, float], ...] = ()
    _cum: FloatArray = field(init=False, repr=False)
    # The walk as pieces of constant speed: each starts at time _ts[i], distance _ss[i], at speed _vs[i].
    _ts: list[float] = field(init=False, repr=False)
    _ss: list[float] = field(init=False, repr=False)
    _vs: list[float] = field(init=False, repr=False)
    _end_time: float = field(init=False, repr=False)
    # The same as Python floats, for the scalar lookups the simulation makes every physics step.
    _cum_list: list[float] = field(init=False, repr=False)
    _xs: list[float] = field(init=False, repr=False)
    _ys: list[float] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        problem = path_problem(self.path)
        if problem:
            raise ValueError(problem)
        if not self.speed > 0:
            raise ValueError(f"speed must be positive, got {self.speed}")
        if self.start_after < 0:
            raise ValueError(f"start_after must not be negative, got {self.start_after}")
        for key in ("wander", "sway"):
            value = getattr(self, key)
            if not 0.0 <= value <= MAX_WANDER:
                raise ValueError(f"{key} must be between 0 and {MAX_WANDER} m, got {value}")
        _check_height(self.height)
        object.__setattr__(self, "path", _frozen(self.path))
        object.__setattr__(self, "_cum", cumulative_length(self.path))
        object.__setattr__(self, "_cum_list", self._cum.tolist())
        object.__setattr__(self, "_xs", self.path[:, 0].tolist())
        object.__setattr__(self, "_ys", self.path[:, 1].tolist())
        self._schedule()

    def _schedule(self) -> None:
        """The time-distance pieces of the walk, from the paces and pauses along the path."""
        for at, speed in self.paces:
            if not (0.0 <= at and speed > 0):
                raise ValueError(f"a change of pace needs a distance >= 0 and a speed > 0, got ({at}, {speed})")
        for at, seconds in self.pauses:
            if not (0.0 <= at and seconds > 0):
                raise ValueError(f"a pause needs a distance >= 0 and a duration > 0, got ({at}, {seconds})")
        length = self.length
        events = sorted([(min(at, length), 1, v) for at, v in self.paces] + [(min(at, length), 0, d) for at, d in self.pauses])
        t, s, v = self.start_after, 0.0, self.speed
        pieces = [(t, s, v)]
        for at, kind, value in events:  # pauses before changes of pace at the same spot
            t += (at - s) / v
            s = at
            if kind == 0:
                pieces.append((t, s, 0.0))
                t += value
            else:
                v = value
            pieces.append((t, s, v))
        ts, ss, vs = (list(column) for column in zip(*pieces))
        object.__setattr__(self, "_ts", ts)
        object.__setattr__(self, "_ss", ss)
        object.__setattr__(self, "_vs", vs)
        object.__setattr__(self, "_end_time", t + (length - s) / v)

    @property
    def length(self) -> float:
        """Length of the path (m)."""
        return float(self._cum[-1])

    @property
    def end_time(self) -> float:
        """Time at which the walker reaches the end of the path (s)."""
        return self._end_time

    def distance_walked(self, t: float) -> float:
        """Arc length along the path reached at time ``t``."""
        if t <= self.start_after:
            return 0.0
        i = bisect_right(self._ts, t) - 1
        return min(self._ss[i] + self._vs[i] * (t - self._ts[i]), self._cum_list[-1])

    def speed_at(self, t: float) -> float:
        """How fast the walker walks at time ``t`` (0 before the start, while paused and once finished)."""
        if t < self.start_after or t >= self._end_time:
            return 0.0
        return self._vs[bisect_right(self._ts, t) - 1]

    def _segment(self, s: float) -> int:
        return min(bisect_right(self._cum_list, s) - 1, len(self._cum_list) - 2)

    def position_xy(self, t: float) -> tuple[float, float]:
        """Where the walker stands at time ``t`` on the marked path, as plain floats (the same values as :meth:`position`)."""
        s = self.distance_walked(t)
        i = self._segment(s)
        cum, xs, ys = self._cum_list, self._xs, self._ys
        f = (s - cum[i]) / (cum[i + 1] - cum[i])
        return xs[i] + f * (xs[i + 1] - xs[i]), ys[i] + f * (ys[i + 1] - ys[i])

    def position(self, t: float) -> FloatArray:
        """Where the walker stands at time ``t`` on the marked path."""
        return np.array(self.position_xy(t))

    def heading(self, t: float) -> float:
        """Direction of the path segment the walker is on at time ``t`` (last segment once finished)."""
        i = self._segment(self.distance_walked(t))
        d = self.path[i + 1] - self.path[i]
        return float(np.arctan2(d[1], d[0]))

    def finished(self, t: float) -> bool:
        """Whether the walker has reached the end of the path."""
        return t >= self.end_time


def _check_height(height: float) -> None:
    if not HEIGHT_LIMITS[0] <= height <= HEIGHT_LIMITS[1]:
        raise ValueError(f"height must be between {HEIGHT_LIMITS[0]} and {HEIGHT_LIMITS[1]} m, got {height}")


@dataclass(frozen=True, eq=False)
class Standing:
    """Someone standing still at ``position`` facing ``heading`` (rad), with a stature and pose as a :class:`Walker`'s.

    ``label`` names where the course gives them (``standing[0]``, or ``group[1]`` with ``member`` 0, 1, ...).
    """

    position: FloatArray
    heading: float = 0.0
    height: float = DEFAULT_HEIGHT
    arms_out: bool = False
    dark_hair: bool = True
    dark_clothes: bool = False
    label: str = "standing"
    member: int = -1

    def __post_init__(self) -> None:
        if not math.isfinite(self.heading):
            raise ValueError(f"heading must be finite, got {self.heading}")
        _check_height(self.height)
        object.__setattr__(self, "position", _frozen(np.asarray(self.position, dtype=float).reshape(1, 2)).reshape(2))

    @property
    def who(self) -> str:
        """How messages name them: "the person at standing[0]" or "member 2 of group[1]"."""
        return f"the person at {self.label}" if self.member < 0 else f"member {self.member + 1} of {self.label}"

    @property
    def key(self) -> str:
        """The course key that places them."""
        return f"{self.label}.position"


def walker_reach(walker: Walker) -> float:
    """How far (m) a walker's body centre can get from their marked path: the wander's limit plus the sway."""
    return WANDER_LIMIT * walker.wander + walker.sway


def _taper(s: FloatArray, length: float, ramp: float) -> FloatArray:
    """0 at both ends of [0, length], rising as sin^2 to 1 over ``ramp`` (at most half the length) from each."""
    ramp = min(ramp, length / 2)
    d = np.minimum(s, length - s)
    return np.sin(0.5 * np.pi * np.clip(d / ramp, 0.0, 1.0)) ** 2


def _gaussian_kernel(sigma: float, spacing: float) -> FloatArray:
    half = max(1, math.ceil(4.0 * sigma / spacing))
    j = np.arange(-half, half + 1) * spacing
    return np.exp(-0.5 * (j / sigma) ** 2)


class Gait:
    """How one walker actually walks their marked path, for one random draw: position by time.

    The walker progresses along the marked path at its speed (so they start, finish and stand when the
    :class:`Walker` says), but their body centre is offset sideways from the marks by

    - the *wander*: a smooth random offset (white noise smoothed along the path, correlation length
      WANDER_CORRELATION), standard deviation ``walker.wander``, soft-limited to WANDER_LIMIT times that,
      and tapered to 0 over the first and last WANDER_TAPER of the path so that they start and stop on
      the marks;
    - the *sway* of the gait: ``walker.sway * sin(2 pi s / STRIDE_LENGTH + phase)`` at distance walked s,
      one left-right cycle every two steps while walking, building up over the first step, dying down
      over the last and absent while standing.

    "Sideways" is the marked path's direction smoothed over a few decimetres, turned left, so the offsets
    turn smoothly at corners (and fade out at a hairpin). A walker with no wander and no sway walks
    exactly the marked path (:meth:`Walker.position_xy`). Everything is tabulated every GAIT_SPACING
    (about) of marked arc length and interpolated.
    """

    def __init__(self, walker: Walker, rng: np.random.Generator) -> None:
        self.walker = walker
        length = walker.length
        n = max(1, math.ceil(length / GAIT_SPACING - 1e-9))
        ds = length / n
        s = np.linspace(0.0, length, n + 1)
        marked = point_at_length(walker.path, s)
        marked[0], marked[-1] = walker.path[0], walker.path[-1]

        # Direction of the marked path, smoothed (edge-padded) so that it turns gradually at the vertices.
        tangent = np.gradient(marked, ds, axis=0)
        kernel = _gaussian_kernel(_HEADING_SMOOTHING, ds)
        kernel /= kernel.sum()
        pad = len(kernel) // 2
        padded = np.pad(tangent, ((pad, pad), (0, 0)), mode="edge")
        tangent = np.column_stack([np.convolve(padded[:, k], kernel, mode="valid") for k in range(2)])
        normals = np.column_stack([-tangent[:, 1], tangent[:, 0]])  # |normal| <= 1: shorter where the path turns sharply

        wander = np.zeros(n + 1)
        if walker.wander > 0:
            kernel = _gaussian_kernel(WANDER_CORRELATION / 2, ds)  # white noise * this: correlation exp(-(d / 2 sigma)^2)
            kernel /= np.sqrt(np.sum(kernel**2))  # unit variance
            white = rng.standard_normal(n + len(kernel))
            process = np.convolve(white, kernel, mode="valid")
            limit = WANDER_LIMIT * walker.wander
            wander = limit * np.tanh(_WANDER_GAIN * walker.wander * process / limit) * _taper(s, length, WANDER_TAPER)
        sway = np.zeros(n + 1)
        phase = 0.0
        if walker.sway > 0:
            phase = rng.uniform(0.0, 2.0 * np.pi)
            sway = walker.sway * np.sin(2.0 * np.pi * s / STRIDE_LENGTH + phase) * _taper(s, length, SWAY_TAPER)

        self.s = _frozen_1d(s)
        """Marked arc length of each table row (m), uniformly spaced from 0 to the path's length."""
        self.normals = _frozen(normals)
        """The offsets' direction at each row (left of the smoothed path direction; length <= 1)."""
        self.wander_offset = _frozen_1d(wander)
        """Signed wander offset at each row (m, positive to the left)."""
        self.sway_offset = _frozen_1d(sway)
        """Signed sway offset at each row (m, positive to the left)."""
        self.path = _frozen(marked + wander[:, None] * normals)
        """The path walked, without the sway, at each row."""
        self.heading = _frozen_1d(np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0])))
        """The way the walker faces at each row (rad, unwrapped): the marked path's smoothed direction."""
        walked = marked + (wander + sway)[:, None] * normals
        self._exact = walker.wander == 0 and walker.sway == 0
        self._n = n
        self._inv_ds = n / length
        self._xs, self._ys = walked[:, 0].tolist(), walked[:, 1].tolist()
        self._headings = self.heading.tolist()
        self._phase = phase
        self._taper_length = min(SWAY_TAPER, length / 2)

    def position_xy(self, t: float) -> tuple[float, float]:
        """Where the walker's body centre is at time ``t``, as plain floats."""
        if self._exact:
            return self.walker.position_xy(t)
        u = self.walker.distance_walked(t) * self._inv_ds
        i = min(int(u), self._n - 1)
        f = min(u - i, 1.0)
        xs, ys = self._xs, self._ys
        return xs[i] + f * (xs[i + 1] - xs[i]), ys[i] + f * (ys[i + 1] - ys[i])

    def position(self, t: float) -> FloatArray:
        """Where the walker's body centre is at time ``t``."""
        return np.array(self.position_xy(t))

    def pose(self, t: float) -> tuple[float, float, float, float, float]:
        """At time ``t``, as plain floats: the body centre (x, y), the heading (rad), the gait phase (rad, 0 when
        the left leg is furthest forward; it is a quarter cycle ahead of the sway, which is furthest left while
        the left leg is under the body) and the swing (0 standing, 1 walking; building up over the first step
        and dying down over the last, like the sway)."""
        x, y = self.position_xy(t)
        s = self.walker.distance_walked(t)
        u = s * self._inv_ds
        i = min(int(u), self._n - 1)
        f = min(u - i, 1.0)
        h = self._headings
        heading = h[i] + f * (h[i + 1] - h[i])
        phase = 2.0 * math.pi * s / STRIDE_LENGTH + self._phase
        ramp = min(s, self.walker.length - s) / self._taper_length
        swing = math.sin(0.5 * math.pi * min(max(ramp, 0.0), 1.0)) ** 2
        return x, y, heading, phase, swing

    def finished(self, t: float) -> bool:
        """Whether the walker has reached the end of the path (the same as :meth:`Walker.finished`)."""
        return self.walker.finished(t)


@dataclass(frozen=True, eq=False)
class Course:
    """A complete simulated course."""

    name: str
    obstacles: tuple[Obstacle, ...]
    walls: tuple[Wall, ...]
    person: Walker
    robot_pose: Pose2D
    bystanders: tuple[Walker, ...] = ()
    source: str = ""
    standing: tuple[Standing, ...] = ()
    seed: int = 0

    @property
    def walkers(self) -> tuple[Walker, ...]:
        """The target person first, then the bystanders."""
        return (self.person, *self.bystanders)

    @property
    def people(self) -> tuple[Walker | Standing, ...]:
        """Everyone: the walkers (the target person first), then the people standing still."""
        return (*self.walkers, *self.standing)

    def footprints(self) -> list[tuple[str, FloatArray, float]]:
        """Every static footprint as (label like ``obstacle[1]`` or ``wall[0]``, polygon, height)."""
        out = [(f"obstacle[{i}]", o.polygon, o.height) for i, o in enumerate(self.obstacles)]
        for i, w in enumerate(self.walls):
            out += [(f"wall[{i}]", rect, w.height) for rect in w.footprints()]
        return out


# --- File schema ----------------------------------------------------------------------------


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)


COURSE_REACH = 100.0
"""Every coordinate of a course lies within this distance (m) of its origin along each axis: a course fits
in a 200 m square, whose map and simulated sensors stay a few MiB (1e6 m once asked for gigabytes)."""

_Coordinate = Annotated[float, Field(ge=-COURSE_REACH, le=COURSE_REACH)]
_Point = Annotated[list[_Coordinate], Field(min_length=2, max_length=2)]


class _ObstacleModel(_Strict):
    polygon: list[_Point]
    height: float = Field(gt=0, le=20)


class _WallModel(_Strict):
    points: list[_Point]
    height: float = Field(2.5, gt=0, le=20)
    thickness: float = Field(0.1, gt=0, le=2)


_Height = Annotated[float, Field(ge=HEIGHT_LIMITS[0], le=HEIGHT_LIMITS[1])]


class _PersonModel(_Strict):
    height: _Height | None = None
    dark_hair: bool = True
    dark_clothes: bool = False


class _PaceModel(_Strict):
    at: float = Field(ge=0, le=10_000)  # metres walked along the path
    speed: float = Field(gt=0, le=5)


class _PauseModel(_Strict):
    at: float = Field(ge=0, le=10_000)  # metres walked along the path
    seconds: float = Field(gt=0, le=600)


class _WalkerModel(_PersonModel):
    path: Annotated[list[_Point], Field(min_length=2)]
    speed: float = Field(gt=0, le=5)
    start_after: float = Field(0.0, ge=0, le=3600)
    wander: float = Field(0.0, ge=0, le=MAX_WANDER)
    sway: float = Field(0.0, ge=0, le=MAX_WANDER)
    arms_out: bool = False
    pace: list[_PaceModel] = []
    pause: list[_PauseModel] = []


class _StandingModel(_PersonModel):
    position: _Point
    heading: float = 0.0
    arms_out: bool = False


class _GroupModel(_Strict):
    position: _Point
    heading: float = 0.0
    count: int = Field(ge=2, le=MAX_GROUP)
    spacing: float = Field(GROUP_SPACING, gt=0, le=3)
    heights: list[_Height] | None = None
    dark_hair: bool = True
    dark_clothes: bool = False


class _RobotModel(_Strict):
    pose: Annotated[list[float], Field(min_length=3, max_length=3)]

    @field_validator("pose")
    @classmethod
    def _on_the_course(cls, pose: list[float]) -> list[float]:
        if not all(abs(c) <= COURSE_REACH for c in pose[:2]):
            raise ValueError(f"the robot must start within {COURSE_REACH:g} m of the course's origin along each axis")
        return pose


COURSE_NAME = r"[A-Za-z0-9][A-Za-z0-9 ._-]{0,63}"
"""A course's name names its plots and maps (`pfd trial --plot-dir`, `pfd map render --out`): a name,
not a path (letters, digits, spaces, '.', '_' and '-', up to 64, starting with a letter or digit)."""


class _CourseModel(_Strict):
    name: str
    seed: int | None = Field(None, ge=0)
    obstacle: list[_ObstacleModel] = []
    wall: list[_WallModel] = []
    person: _WalkerModel
    robot: _RobotModel
    bystander: list[_WalkerModel] = []
    standing: list[_StandingModel] = []
    group: list[_GroupModel] = []

    @field_validator("name")
    @classmethod
    def _a_name(cls, name: str) -> str:
        if not re.fullmatch(COURSE_NAME, name):
            raise ValueError("a course's name names its plot and map files: letters, digits, spaces, '.', '_' and '-' (up to 64, the first a letter or digit), not a path")
        return name


# --- Geometric checks ---------------------------------------------------------------------


def _crossings(a0: FloatArray, a1: FloatArray, b0: FloatArray, b1: FloatArray) -> bool:
    """Whether any segment a0[i]-a1[i] properly crosses any segment b0[j]-b1[j]."""

    def orient(p: FloatArray, q: FloatArray, r: FloatArray) -> FloatArray:
        return (q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1]) - (q[..., 1] - p[..., 1]) * (r[..., 0] - p[..., 0])

    A0, A1 = a0[:, None, :], a1[:, None, :]
    B0, B1 = b0[None, :, :], b1[None, :, :]
    d1, d2 = np.sign(orient(B0, B1, A0)), np.sign(orient(B0, B1, A1))
    d3, d4 = np.sign(orient(A0, A1, B0)), np.sign(orient(A0, A1, B1))
    return bool(np.any((d1 * d2 < 0) & (d3 * d4 < 0)))


def polyline_polygon_distance(path: ArrayLike, polygon: ArrayLike) -> float:
    """Smallest distance between a polyline and a polygon's area (0 when they touch or overlap)."""
    p, poly = as_points(path), as_points(polygon)
    ring = np.vstack([poly, poly[:1]])
    if np.any(point_in_polygon(p, poly)) or _crossings(p[:-1], p[1:], ring[:-1], ring[1:]):
        return 0.0
    return float(min(distances_to_polyline(p, ring).min(), distances_to_polyline(poly, p).min()))


def _closest_footprint(path: FloatArray, course_parts: list[tuple[str, FloatArray, float]]) -> tuple[str, float]:
    distances = ((label, polyline_polygon_distance(path, poly)) for label, poly, _ in course_parts)
    return min(distances, key=lambda x: x[1], default=("", np.inf))


def _check_clearances(source: str, course: Course, robot_width: float) -> None:
    parts = course.footprints()
    reach = walker_reach(course.person)
    need = robot_width / 2 + PERSON_PATH_MARGIN + reach
    label, d = _closest_footprint(course.person.path, parts)
    if d < need:
        what = "crosses" if d == 0 else f"passes {d:.2f} m from"
        why = f" (with {reach:.2f} m for the person's wander and sway)" if reach > 0 else ""
        raise CourseError(source, "person.path", f"{what} {label}; the robot following it needs {need:.2f} m clearance{why}")
    for i, walker in enumerate(course.bystanders):
        label, d = _closest_footprint(walker.path, parts)
        reach = walker_reach(walker)
        body = footprint_radius(walker.height)
        if d < body + reach:
            why = f", and {reach:.2f} m more for their wander and sway" if reach > 0 else ""
            raise CourseError(
                source, f"bystander[{i}].path", f"walks through {label} (passes {d:.2f} m from it; a body needs {body:.2f} m{why})"
            )
    label, d = _closest_footprint(course.robot_pose.position[None, :], parts)
    if d < robot_width / 2:
        raise CourseError(source, "robot.pose", f"the robot starts inside (or within half its width of) {label}")
    _check_standing(source, course, robot_width, parts)


def _check_standing(source: str, course: Course, robot_width: float, parts: list[tuple[str, FloatArray, float]]) -> None:
    """People standing still must have room, keep clear of each other and of everyone's way."""
    standing = course.standing
    extents = [extent_radius(p.height, p.arms_out, walking=False) for p in standing]
    for p, extent in zip(standing, extents):
        label, d = _closest_footprint(p.position[None, :], parts)
        if d < extent:
            raise CourseError(source, p.key, f"{p.who} stands {d:.2f} m from {label}; they need {extent:.2f} m")
    for j, q in enumerate(standing):
        for i, p in enumerate(standing[:j]):
            need = extents[i] + extents[j]
            d = float(np.hypot(*(p.position - q.position)))
            if d < need:
                key = f"{q.label}.spacing" if p.label == q.label else q.key
                raise CourseError(source, key, f"{q.who} stands {d:.2f} m from {p.who}; side by side they need {need:.2f} m")
    person = course.person
    for p, extent in zip(standing, extents):
        d = float(distances_to_polyline(p.position[None, :], person.path)[0])
        reach = walker_reach(person)
        need = max(robot_width / 2 + PERSON_PATH_MARGIN + footprint_radius(p.height, walking=False), footprint_radius(person.height) + extent) + reach
        if d < need:
            raise CourseError(source, p.key, f"{p.who} stands {d:.2f} m from person.path; the person and the robot following them need {need:.2f} m")
        for i, walker in enumerate(course.bystanders):
            d = float(distances_to_polyline(p.position[None, :], walker.path)[0])
            need = footprint_radius(walker.height) + walker_reach(walker) + extent
            if d < need:
                raise CourseError(source, p.key, f"{p.who} stands {d:.2f} m from bystander[{i}].path; they need {need:.2f} m to pass")
        d = float(np.hypot(*(p.position - course.robot_pose.position)))
        need = robot_width / 2 + footprint_radius(p.height, walking=False)
        if d < need:
            raise CourseError(source, p.key, f"{p.who} stands {d:.2f} m from the robot's start; it needs {need:.2f} m")


def _walker(m: _WalkerModel, height: float) -> Walker:
    return Walker(
        np.array(m.path), m.speed, m.start_after, m.wander, m.sway, height, m.arms_out, m.dark_hair, m.dark_clothes,
        tuple((p.at, p.speed) for p in m.pace), tuple((p.at, p.seconds) for p in m.pause),
    )


def _standing(source: str, m: _CourseModel, seed: int) -> tuple[Standing, ...]:
    """The people standing alone and the members of each group, in file order."""
    out = []
    for i, p in enumerate(m.standing):
        height = p.height if p.height is not None else random_height(seed, (2, i))
        out.append(Standing(np.array(p.position), p.heading, height, p.arms_out, p.dark_hair, p.dark_clothes, f"standing[{i}]"))
    for g, group in enumerate(m.group):
        if group.heights is not None and len(group.heights) != group.count:
            raise CourseError(source, f"group[{g}].heights", f"{len(group.heights)} heights given for a group of {group.count}")
        heights = group.heights or [random_height(seed, (3, g, k)) for k in range(group.count)]
        widest = max(shoulder_width(h) for h in heights)
        if group.spacing < widest:
            raise CourseError(
                source, f"group[{g}].spacing", f"{group.spacing:.2f} m is less than the widest member's shoulders ({widest:.2f} m): they would overlap"
            )
        for k, xy in enumerate(group_positions(group.position, group.heading, group.count, group.spacing)):
            out.append(Standing(xy, group.heading, heights[k], False, group.dark_hair, group.dark_clothes, f"group[{g}]", k))
    return tuple(out)


def course_from_dict(data: dict[str, Any], source: str = "<course>", robot_width: float = RobotConfig().width) -> Course:
    """Validate a dict (as read from TOML) into a Course; ``robot_width`` sets the clearance the person's path needs.

    People whose ``height`` is not given get one drawn from the course's ``seed`` (by default one made from its
    name), each from a stream of their own."""
    try:
        m = _CourseModel.model_validate(data)
    except ValidationError as exc:
        raise validation_error(source, exc, CourseError) from None
    for i, o in enumerate(m.obstacle):
        if problem := polygon_problem(o.polygon):
            raise CourseError(source, f"obstacle[{i}].polygon", problem)
    for i, w in enumerate(m.wall):
        if problem := path_problem(w.points):
            raise CourseError(source, f"wall[{i}].points", problem)
    for key, walker in [("person", m.person), *((f"bystander[{i}]", b) for i, b in enumerate(m.bystander))]:
        if problem := path_problem(walker.path):
            raise CourseError(source, f"{key}.path", problem)
    seed = m.seed if m.seed is not None else zlib.crc32(m.name.encode("utf-8"))

    def height(walker: _WalkerModel, key: tuple[int, ...]) -> float:
        return walker.height if walker.height is not None else random_height(seed, key)

    course = Course(
        name=m.name,
        obstacles=tuple(Obstacle(np.array(o.polygon), o.height) for o in m.obstacle),
        walls=tuple(Wall(np.array(w.points), w.height, w.thickness) for w in m.wall),
        person=_walker(m.person, height(m.person, (0,))),
        robot_pose=Pose2D(*m.robot.pose),
        bystanders=tuple(_walker(b, height(b, (1, i))) for i, b in enumerate(m.bystander)),
        source=source,
        standing=_standing(source, m, seed),
        seed=seed,
    )
    _check_clearances(source, course, robot_width)
    return course


def _builtin_dir() -> Any:
    return resources.files("pfd.sim_drivers").joinpath("courses")


def builtin_courses() -> list[str]:
    """Names of the courses shipped with pfd."""
    return sorted(e.name.removesuffix(".toml") for e in _builtin_dir().iterdir() if e.name.endswith(".toml"))


def load_course(name_or_path: str | Path, *, robot_width: float = RobotConfig().width) -> Course:
    """Load a built-in course by name (see :func:`builtin_courses`) or a course file by path."""
    path = Path(name_or_path)
    if path.is_file():
        return course_from_dict(parse_toml_text(read_text_file(path, CourseError), str(path), CourseError), str(path), robot_width)
    name = str(name_or_path)
    if name in builtin_courses():
        source = f"builtin:{name}"
        text = _builtin_dir().joinpath(f"{name}.toml").read_text(encoding="utf-8")
        return course_from_dict(parse_toml_text(text, source, CourseError), source, robot_width)
    raise CourseError(name, "", f"no such file or built-in course (built-in: {', '.join(builtin_courses())})")
