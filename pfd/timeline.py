"""Short histories of timestamped readings, interpolated at a depth frame's time.

A depth frame is processed a tick or two after it was taken while the robot and the pan axis keep
moving; the person's position must be computed with the pose and pan angle of the frame's instant.
"""

from __future__ import annotations

from bisect import bisect_left
from collections import deque
from collections.abc import Sequence

import numpy as np

from pfd.geometry import FloatArray, Pose2D, wrap_angle


class Timeline:
    """Timestamped vectors; components flagged angular are interpolated along the shortest arc."""

    def __init__(self, angular: Sequence[bool], horizon_s: float = 2.0) -> None:
        self.angular = np.asarray(angular, dtype=bool)
        self.horizon_s = horizon_s
        self._times: deque[float] = deque()
        self._values: deque[FloatArray] = deque()

    def add(self, t: float, values: Sequence[float]) -> None:
        """Append a reading; a repeated or out-of-order time is ignored (the same reading seen again)."""
        if self._times and t <= self._times[-1]:
            return
        self._times.append(t)
        self._values.append(np.asarray(values, dtype=float))
        while self._times[0] < t - self.horizon_s:
            self._times.popleft()
            self._values.popleft()

    def covers(self, t: float, tolerance: float) -> bool:
        """Whether ``t`` lies within the samples, or at most ``tolerance`` beyond either end."""
        return bool(self._times) and self._times[0] - tolerance <= t <= self._times[-1] + tolerance

    def at(self, t: float) -> FloatArray | None:
        """The reading at time ``t``, clamped to the oldest and newest samples; None when empty."""
        if not self._times:
            return None
        i = bisect_left(self._times, t)
        if i == 0:
            return self._values[0]
        if i >= len(self._times):
            return self._values[-1]
        t0, t1 = self._times[i - 1], self._times[i]
        v0, v1 = self._values[i - 1], self._values[i]
        delta = np.where(self.angular, wrap_angle(v1 - v0), v1 - v0)
        out = v0 + (t - t0) / (t1 - t0) * delta
        return np.where(self.angular, wrap_angle(out), out)


class PoseTimeline(Timeline):
    """Timestamped robot poses."""

    def __init__(self, horizon_s: float = 2.0) -> None:
        super().__init__((False, False, True), horizon_s)

    def add_pose(self, t: float, pose: Pose2D) -> None:
        self.add(t, pose.as_tuple())

    def pose_at(self, t: float) -> Pose2D | None:
        v = self.at(t)
        return None if v is None else Pose2D(float(v[0]), float(v[1]), float(v[2]))
