"""Frames and planar geometry of the paper (F0 global, Fm robot, Fk Kinect) and polyline helpers.

REP-103 throughout: x forward, y left, angles counter-clockwise, metres and radians. The paper's
equations 2 and 4 write ``tan`` where the angle is meant; here they are ``atan2``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


def wrap_angle(angle: ArrayLike) -> FloatArray | float:
    """Wrap an angle (or array of angles) to [-pi, pi)."""
    wrapped = (np.asarray(angle, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi
    return float(wrapped) if np.ndim(wrapped) == 0 else wrapped


def rotation(theta: float) -> FloatArray:
    """2x2 matrix rotating column vectors by theta (the transpose of the paper's row-vector matrix)."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


@dataclass(frozen=True)
class Pose2D:
    """A planar pose: position (x, y) and heading theta of a child frame in a parent frame."""

    x: float = 0.0
    y: float = 0.0
    theta: float = 0.0

    @property
    def position(self) -> FloatArray:
        return np.array([self.x, self.y])

    def apply(self, points: ArrayLike) -> FloatArray:
        """Map points given in this pose's frame to the parent frame (rotate, then translate)."""
        p = np.asarray(points, dtype=float)
        return p @ rotation(self.theta).T + self.position

    def inverse_apply(self, points: ArrayLike) -> FloatArray:
        """Map points given in the parent frame into this pose's frame."""
        p = np.asarray(points, dtype=float) - self.position
        return p @ rotation(self.theta)

    def compose(self, other: Pose2D) -> Pose2D:
        """The pose ``other`` (expressed in this frame) expressed in the parent frame."""
        x, y = self.apply([other.x, other.y])
        return Pose2D(float(x), float(y), float(wrap_angle(self.theta + other.theta)))

    def inverse(self) -> Pose2D:
        x, y = -rotation(self.theta).T @ self.position
        return Pose2D(float(x), float(y), float(wrap_angle(-self.theta)))

    def as_tuple(self) -> tuple[float, float, float]:
        return (self.x, self.y, self.theta)


# --- The paper's equations 2-5 --------------------------------------------------------------


def bearing(point: ArrayLike) -> FloatArray | float:
    """Equations 2 and 4: the angle of a point (x, y) seen from its frame's origin, atan2(y, x)."""
    p = np.asarray(point, dtype=float)
    b = np.arctan2(p[..., 1], p[..., 0])
    return float(b) if np.ndim(b) == 0 else b


def kinect_to_robot(person_fk: ArrayLike, pan: float, kinect_fm: Sequence[float] | FloatArray) -> FloatArray:
    """Equation 3: Person(Fm) = Person(Fk) rotated by the pan angle theta_k(Fm), plus Pk(Fm)."""
    return Pose2D(float(kinect_fm[0]), float(kinect_fm[1]), pan).apply(person_fk)


def robot_to_world(person_fm: ArrayLike, robot_f0: Pose2D) -> FloatArray:
    """Equation 5: Person(F0) = Person(Fm) rotated by theta_m(F0), plus Pm(F0)."""
    return robot_f0.apply(person_fm)


def kinect_to_world(person_fk: ArrayLike, pan: float, kinect_fm: Sequence[float] | FloatArray, robot_f0: Pose2D) -> FloatArray:
    """Equations 3 then 5: a point in Fk expressed in F0."""
    return robot_to_world(kinect_to_robot(person_fk, pan, kinect_fm), robot_f0)


def world_to_kinect(point_f0: ArrayLike, pan: float, kinect_fm: Sequence[float] | FloatArray, robot_f0: Pose2D) -> FloatArray:
    """The inverse of :func:`kinect_to_world`: a point in F0 expressed in Fk."""
    p_m = robot_f0.inverse_apply(point_f0)
    return Pose2D(float(kinect_fm[0]), float(kinect_fm[1]), pan).inverse_apply(p_m)


# --- Polylines ----------------------------------------------------------------------------


def as_points(points: ArrayLike) -> FloatArray:
    """Validate and return an (N, 2) float array."""
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"expected an (N, 2) array of points, got shape {p.shape}")
    return p


def cumulative_length(points: ArrayLike) -> FloatArray:
    """Arc length at each vertex of a polyline, starting at 0."""
    p = as_points(points)
    if len(p) == 0:
        return np.zeros(0)
    seg = np.hypot(*np.diff(p, axis=0).T) if len(p) > 1 else np.zeros(0)
    return np.concatenate([[0.0], np.cumsum(seg)])


def polyline_length(points: ArrayLike) -> float:
    """Total length of a polyline (0 for fewer than two points)."""
    c = cumulative_length(points)
    return float(c[-1]) if len(c) else 0.0


def point_at_length(points: ArrayLike, s: ArrayLike) -> FloatArray:
    """Points at arc lengths ``s`` along a polyline (clamped to its ends)."""
    p = as_points(points)
    c = cumulative_length(p)
    at: FloatArray = np.clip(np.asarray(s, dtype=float), 0.0, c[-1])
    return np.column_stack([np.interp(at, c, p[:, 0]), np.interp(at, c, p[:, 1])])


def resample_polyline(points: ArrayLike, spacing: float) -> FloatArray:
    """Points every ``spacing`` metres along a polyline, both ends included."""
    if spacing <= 0:
        raise ValueError("spacing must be positive")
    p = as_points(points)
    if len(p) < 2:
        return p.copy()
    total = polyline_length(p)
    n = int(np.floor(total / spacing))
    s = np.arange(n + 1) * spacing
    if total - s[-1] > 1e-9:
        s = np.append(s, total)
    return point_at_length(p, s)


class ClosestPoint(NamedTuple):
    """Closest point of a polyline to a query point."""

    point: FloatArray  # the closest point
    distance: float  # unsigned distance to it
    segment: int  # index i of the segment [i, i+1] holding it
    s: float  # arc length of the closest point along the polyline
    signed_distance: float  # positive when the query lies to the left of the path direction


def _segment_projection(p: FloatArray, q: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Per segment of polyline p: parameter t in [0, 1] of q's projection, projected points, squared distances."""
    a, b = p[:-1], p[1:]
    ab = b - a
    denom = np.einsum("ij,ij->i", ab, ab)
    t = np.einsum("ij,ij->i", q - a, ab) / np.where(denom > 0, denom, 1.0)
    t = np.clip(np.where(denom > 0, t, 0.0), 0.0, 1.0)
    proj = a + t[:, None] * ab
    d2 = np.einsum("ij,ij->i", q - proj, q - proj)
    return t, proj, d2


def closest_point(points: ArrayLike, query: ArrayLike, first_segment: int = 0, last_segment: int | None = None) -> ClosestPoint:
    """Closest point on a polyline (optionally only over segments first..last) to ``query``."""
    p = as_points(points)
    q = np.asarray(query, dtype=float)
    if len(p) == 0:
        raise ValueError("empty polyline")
    if len(p) == 1:
        d = float(np.hypot(*(q - p[0])))
        return ClosestPoint(p[0].copy(), d, 0, 0.0, d)
    n_seg = len(p) - 1
    lo = max(0, min(first_segment, n_seg - 1))
    hi = n_seg if last_segment is None else max(lo + 1, min(last_segment + 1, n_seg))
    sub = p[lo : hi + 1]
    t, proj, d2 = _segment_projection(sub, q)
    i = int(np.argmin(d2))
    seg = lo + i
    c = cumulative_length(p[: seg + 2])
    s = float(c[seg] + t[i] * (c[seg + 1] - c[seg]))
    direction = p[seg + 1] - p[seg]
    rel = q - proj[i]
    cross = direction[0] * rel[1] - direction[1] * rel[0]
    dist = float(np.sqrt(d2[i]))
    return ClosestPoint(proj[i].copy(), dist, seg, s, dist if cross >= 0 else -dist)


def distances_to_polyline(queries: ArrayLike, points: ArrayLike, chunk: int = 2048) -> FloatArray:
    """Unsigned distance of each query point to a polyline (vectorised, chunked to bound memory)."""
    p = as_points(points)
    q = as_points(queries)
    if len(p) == 1:
        return np.hypot(*(q - p[0]).T)
    a, ab = p[:-1], p[1:] - p[:-1]
    denom = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-18)
    out = np.empty(len(q))
    for start in range(0, len(q), chunk):
        qq = q[start : start + chunk][:, None, :]
        t = np.clip(np.einsum("qij,ij->qi", qq - a, ab) / denom, 0.0, 1.0)
        diff = qq - (a + t[..., None] * ab)
        out[start : start + chunk] = np.sqrt(np.min(np.einsum("qij,qij->qi", diff, diff), axis=1))
    return out


def point_in_polygon(points: ArrayLike, polygon: ArrayLike) -> NDArray[np.bool_]:
    """Even-odd rule inside test of points against a simple polygon."""
    q = np.atleast_2d(np.asarray(points, dtype=float))
    poly = as_points(polygon)
    x, y = q[:, 0][:, None], q[:, 1][:, None]
    x1, y1 = poly[:, 0], poly[:, 1]
    x2, y2 = np.roll(x1, -1), np.roll(y1, -1)
    crosses = (y1 > y) != (y2 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xint = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
    return np.count_nonzero(crosses & (x < xint), axis=1) % 2 == 1


def segments_intersect(p1: ArrayLike, p2: ArrayLike, q1: ArrayLike, q2: ArrayLike) -> Any:
    """Whether the closed segments p1-p2 and q1-q2 intersect: a bool, or a bool array when q1 and q2 are
    (N, 2) arrays of segments (one p against many, as a polygon's edges are checked)."""
    p1, p2, q1, q2 = (np.asarray(v, dtype=float) for v in (p1, p2, q1, q2))

    def orient(a: FloatArray, b: FloatArray, c: FloatArray) -> FloatArray:
        return (b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (c[..., 0] - a[..., 0])

    def on_segment(a: FloatArray, b: FloatArray, c: FloatArray) -> NDArray[np.bool_]:
        return np.all((np.minimum(a, b) - 1e-12 <= c) & (c <= np.maximum(a, b) + 1e-12), axis=-1)

    d1, d2 = orient(q1, q2, p1), orient(q1, q2, p2)
    d3, d4 = orient(p1, p2, q1), orient(p1, p2, q2)
    proper = ((d1 > 0) != (d2 > 0)) & ((d3 > 0) != (d4 > 0)) & (d1 != 0) & (d2 != 0) & (d3 != 0) & (d4 != 0)
    touch = ((d1 == 0) & on_segment(q1, q2, p1)) | ((d2 == 0) & on_segment(q1, q2, p2)) | ((d3 == 0) & on_segment(p1, p2, q1)) | ((d4 == 0) & on_segment(p1, p2, q2))
    hit = proper | touch
    return bool(hit) if np.ndim(hit) == 0 else hit