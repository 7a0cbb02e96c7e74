"""The paper's performance metrics (section II-D), computed from a simulation's ground truth.

Definitions (see docs/metrics.md):

- completion ratio: arc length along the person's ground path of the point closest to the robot's end
  position, divided by the path length minus the follow distance (the robot is meant to stop that far
  behind the person), capped at 1;
- length ratio: distance travelled by the robot divided by the distance travelled by the person;
- path error: the robot path resampled every 1 cm, each point's distance to the person's ground path,
  counted from where the robot joins the ground path (its projection leaves the path's start point);
- loss-of-track events and collisions are counted by the tracker and the world.

The pursuit ratio is a reference for the length ratio, not one of the paper's metrics: what a robot that
never lets the person get farther than the follow distance away, and otherwise stands still, travels if
it always heads straight at them through free space. Any follower that keeps the follow distance must
close the same gaps, so on a course without obstacles in the way it is about the least length ratio to
expect; obstacles can only lengthen the robot's way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from pfd.geometry import (
    FloatArray,
    as_points,
    closest_point,
    distances_to_polyline,
    polyline_length,
    resample_polyline,
)

PATH_ERROR_SPACING = 0.01  # the paper resamples the robot path every 1 cm
PURSUIT_STEP = 0.005  # the person's path is walked in steps of this (m)


def completion_ratio(ground_path: ArrayLike, robot_end: ArrayLike, follow_distance: float) -> float:
    """How much of the ground path the robot covered, relative to what it was meant to cover."""
    path = as_points(ground_path)
    reachable = polyline_length(path) - follow_distance
    if reachable <= 0:
        return 1.0
    s_end = closest_point(path, robot_end).s
    return float(min(1.0, max(0.0, s_end / reachable)))


def length_ratio(robot_path: ArrayLike, person_path: ArrayLike) -> float:
    """Robot path length over person path length (0 when the person did not move)."""
    person = polyline_length(as_points(person_path))
    return polyline_length(as_points(robot_path)) / person if person > 0 else 0.0


def pursuit_ratio(person_path: ArrayLike, robot_start: ArrayLike, distance: float) -> float:
    """Length ratio of a robot starting at ``robot_start`` that closes in straight on the person whenever they
    are more than ``distance`` away (see the module's docstring); 0 when the person does not move."""
    walk = resample_polyline(as_points(person_path), PURSUIT_STEP)
    walked = polyline_length(walk)
    if walked <= 0:
        return 0.0
    robot = np.array(robot_start, dtype=float).reshape(2)
    travelled = 0.0
    for person in walk:
        gap = person - robot
        norm = float(np.hypot(*gap))
        if norm > distance:
            robot += gap * ((norm - distance) / norm)
            travelled += norm - distance
    return travelled / walked


def _joined(samples: FloatArray, ground_path: FloatArray) -> FloatArray:
    """The samples from the first one whose projection on the ground path leaves its start point."""
    start, direction = ground_path[0], ground_path[1] - ground_path[0]
    ahead = np.nonzero((samples - start) @ direction > 0)[0]
    if len(ahead) == 0:
        return samples[:0]
    first = int(ahead[0])
    while first < len(samples) and closest_point(ground_path, samples[first]).s <= 1e-9:
        first += 1
    return samples[first:]


def path_errors(robot_path: ArrayLike, ground_path: ArrayLike, spacing: float = PATH_ERROR_SPACING) -> FloatArray:
    """Distance to the ground path of each point of the robot path resampled every ``spacing`` metres."""
    robot = as_points(robot_path)
    ground = as_points(ground_path)
    samples = resample_polyline(robot, spacing) if len(robot) > 1 else robot
    joined = _joined(samples, ground)
    return distances_to_polyline(joined, ground) if len(joined) else np.zeros(0)


def decimate_path(points: ArrayLike, min_step: float = 0.005) -> FloatArray:
    """Drop samples closer than ``min_step`` to the last kept one (standing still adds no length noise)."""
    p = as_points(points)
    if len(p) == 0:
        return p
    keep = [0]
    last = p[0]
    for i in range(1, len(p)):
        if np.hypot(*(p[i] - last)) >= min_step:
            keep.append(i)
            last = p[i]
    if keep[-1] != len(p) - 1:
        keep.append(len(p) - 1)
    return p[keep]


@dataclass(frozen=True)
class Summary:
    """Average, maximum, minimum and standard deviation of one metric over trials (the paper's columns)."""

    mean: float
    max: float
    min: float
    std: float

    @classmethod
    def of(cls, values: ArrayLike) -> Summary:
        """Over the values measured: NaN is a trial where the metric has no sample (a robot that never
        joined the path has no path error), left out rather than counted as 0."""
        v = np.asarray(values, dtype=float)
        v = v[~np.isnan(v)]
        if v.size == 0:
            return cls(float("nan"), float("nan"), float("nan"), float("nan"))
        return cls(float(v.mean()), float(v.max()), float(v.min()), float(v.std(ddof=1)) if v.size > 1 else 0.0)

    def as_dict(self) -> dict[str, float]:
        return {"mean": self.mean, "max": self.max, "min": self.min, "std": self.std}
