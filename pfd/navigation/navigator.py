"""The adaptive strategy's map side: where the robot is on the pre-built map, and the path to the person.

The pipeline keeps its own frame F0 equal to the map frame in adaptive mode: every odometry pose is
corrected by the latest localization estimate (map <- odometry) before it is used, so people seen in a
frame, the planned paths and the follower all live on the map. A new path is planned whenever the
tracked person has moved more than the re-planning distance from the position the current path was
planned for (the paper's 50 cm rule), and it replaces the follower's buffer from where the robot is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pfd.config import PfdConfig
from pfd.core.readings import LaserScan, Odometry
from pfd.geometry import FloatArray, Pose2D
from pfd.log import get_logger
from pfd.navigation.adaptive import Replanner, splice
from pfd.navigation.localization import LocalizationEstimate, MonteCarloLocalizer
from pfd.navigation.occupancy_map import OccupancyMap
from pfd.navigation.planner import GridPlanner, PlanResult

log = get_logger("navigation")


@dataclass(frozen=True)
class Replan:
    """A new path for the follower (from where the robot is), and the plan it came from."""

    path: FloatArray
    result: PlanResult


class Navigator:
    """Localization, planning and the re-planning rule over one pre-built map."""

    def __init__(self, occupancy: OccupancyMap, cfg: PfdConfig, initial: Pose2D, seed: int = 0) -> None:
        self.occupancy = occupancy
        self.localizer = MonteCarloLocalizer(occupancy, cfg, initial, seed=seed)
        self.planner = GridPlanner(occupancy, cfg)
        self.replanner = Replanner(cfg)
        self.estimate: LocalizationEstimate | None = None
        self._map_from_odom: Pose2D | None = None
        self._last_failure = ""

    def localize(self, odometry: Odometry, scan: LaserScan | None) -> LocalizationEstimate:
        """Update the filter with the newest odometry (and scan); the odometry-to-map correction follows."""
        self.estimate = self.localizer.update(odometry, scan)
        self._map_from_odom = self.estimate.pose.compose(odometry.pose.inverse())
        return self.estimate

    def on_map(self, odometry_pose: Pose2D) -> Pose2D:
        """An odometry pose in the map frame (the identity before the first estimate)."""
        return odometry_pose if self._map_from_odom is None else self._map_from_odom.compose(odometry_pose)

    def stop_reason(self) -> str:
        """Why the robot must not move on this map now (empty when it may)."""
        if self.estimate is None:
            return "not localized yet"
        return "" if self.estimate.healthy else f"localization: {self.estimate.reason}"

    def maybe_replan(self, robot: Pose2D, person: FloatArray, current: FloatArray | None, path_used_up: bool = False) -> Replan | None:
        """A new path when the person moved far enough from the last plan's target (None otherwise, or on failure);
        ``path_used_up``: the robot has come to the end of ``current`` (see :meth:`Replanner.needs_plan`)."""
        if not self.replanner.needs_plan(person, path_used_up):
            return None
        result = self.planner.plan(robot, person)
        if result.path is None:
            if result.reason != self._last_failure:
                log.warning("no path to the person; the robot waits", reason=result.reason)
            self._last_failure = result.reason
            return None
        self._last_failure = ""
        self.replanner.planned(person, result)
        return Replan(splice(current, result.path, np.asarray(robot.position)), result)
