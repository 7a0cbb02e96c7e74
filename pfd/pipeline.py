"""One control tick: latest device readings in, base and pan commands out.

This is the heart of pfd. ``FollowPipeline.step`` is deterministic: the same sequence of inputs gives
the same outputs, whether the inputs come from the robot, from the simulated bench at 50x real time or
from a recording. It never reads a clock; every reading carries its own time.

Path-following strategy (the paper's section III-D): depth frame -> people in Fk -> F0 with the pose
and pan angle at the frame's time (equations 3 and 5) -> tracked target -> filtered, smoothed 2 cm path
-> Morin-Samson follower (equation 1) -> laser speed scaling. The pan axis is driven by equations 6-9.

Adaptive strategy (section III-E), with a :class:`~pfd.navigation.navigator.Navigator`: F0 is the
pre-built map's frame; odometry poses are corrected by Monte Carlo localization on the scans, and the
follower's path is the shortest path to the person on the map, planned again whenever the person has
moved more than 50 cm from where the current path was planned to.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from pfd.config import PfdConfig
from pfd.control.detour import Detour, choose_detour
from pfd.control.pan import PanController
from pfd.control.path_follower import FollowerCommand, PathFollower
from pfd.control.path_generation import PathGenerator
from pfd.control.safety import SafetyResult, apply, blind_reason, scale_for_points, scan_points_fm, speed_scale
from pfd.core.readings import BaseLimits, BaseStatus, DepthFrame, LaserScan, Odometry, PanState
from pfd.geometry import FloatArray, Pose2D, bearing, kinect_to_world, world_to_kinect
from pfd.perception.depth_points import valid_share
from pfd.perception.detector import detect
from pfd.perception.engagement import Engagement
from pfd.perception.floor import Floor
from pfd.perception.tracker import PersonTracker, TrackState
from pfd.timeline import PoseTimeline, Timeline

if TYPE_CHECKING:
    from pfd.navigation.localization import LocalizationEstimate
    from pfd.navigation.navigator import Navigator


@dataclass(frozen=True)
class TickInputs:
    """The newest reading of every device at tick time ``t`` (None: never received)."""

    t: float
    odometry: Odometry | None
    pan: PanState | None
    scan: LaserScan | None
    frame: DepthFrame | None
    base: BaseStatus | None = None
    request: str = ""  # an operator's "follow" or "release", delivered with this tick


@dataclass(frozen=True)
class TickOutputs:
    """What one tick decided, and why."""

    t: float
    v: float
    omega: float
    pan_rate: float
    mode: str  # follower mode, "stopped" when a safety input forbids motion, "lost" when the search is over
    stop_reason: str  # empty unless the base was held at zero for safety
    track: TrackState | None
    n_detections: int  # people seen in the frame processed this tick (-1: no new frame)
    new_path: FloatArray  # points appended to the follower's buffer this tick
    safety_scale: float
    gap: float | None  # path distance from the robot to the person
    frame_processed: bool = False
    follower: FollowerCommand | None = None
    person_f0: FloatArray | None = field(default=None)  # the target's estimate at tick time (searching: where they are looked for)
    pose: Pose2D | None = None  # the robot's pose at tick time (odometry; the map's frame in adaptive mode)
    localization: LocalizationEstimate | None = None  # adaptive mode: the filter's estimate this tick
    replanned: bool = False  # adaptive mode: new_path is a new plan that replaced the follower's buffer
    detections_fk: FloatArray | None = None  # (N, 2) people seen in the frame processed this tick, in its Fk
    frame_untrusted: bool = False  # this tick's new frame held too little depth to be used (covered, blinded)
    engagement: str = "idle"  # idle (nobody asked to be followed), following, searching (the target is lost) or lost (searched in vain)
    bodies: FloatArray | None = None  # (N, 2) height and shoulder width of each of detections_fk (NaN: unmeasured)


FLOOR_SEARCH_EVERY_S = 1.0

WALKED_WINDOW_S = 0.5
SIGHTINGS = 64
"""The target's speed is capped by how far they were seen to walk over the last WALKED_WINDOW_S (s) of
the (at most SIGHTINGS) sightings kept."""

SEARCH_MIN_SPEED = 0.1
"""A target last seen slower than this (m/s) was standing: they are looked for where they stood."""

SEARCH_CLEARANCE = 0.35
SEARCH_STEP = 0.05
WALL_EXTENT = 0.6
"""The search goes on along the target's heading only while no wall (returns spread over WALL_EXTENT m or
more) is within SEARCH_CLEARANCE (m) of the way, checked every SEARCH_STEP (m)."""

DETOUR_PATH_M = 3.0
"""A detour is scored against this much of the path ahead (m)."""

TARGET_CLEARANCE = 0.6
"""Laser points this close to the target's estimate (m) are the target (legs, a bag) when deciding on a detour."""

DETOUR_HOLD_S = 1.0
"""Once under way, a detour is taken up again at once for this long (s), not after detour_after_s."""

STALL_SPEED = 0.05
STALL_S = 2.0
"""Following at under STALL_SPEED (m/s) for more than STALL_S (s) is a stall, reported as such."""
"""Between frames the floor is refined from the last one; a full search runs at least this often (s of
frame time), and whenever the refined floor is lost."""


def _laser_pose(cfg: PfdConfig) -> Pose2D:
    return Pose2D(float(cfg.robot.laser_x), float(cfg.robot.laser_y), 0.0)


Detector = Callable[[DepthFrame, "tuple[float, float] | None"], "FloatArray | None"]
"""People seen in a frame, given where the tracked target is expected in it (None: no target, or carried
for too long): an (N, 2) array of ground positions in the frame's Fk, or (N, 4) with each one's height and
shoulder width (NaN where unmeasured) for the target's signature; None when the frame cannot be trusted
(too little depth)."""


class FollowPipeline:
    """Either strategy over perception and control, one deterministic tick at a time."""

    def __init__(self, cfg: PfdConfig, navigator: Navigator | None = None, detector: Detector | None = None) -> None:
        """``navigator`` (the map, localization and planner) is required for ``algorithm = "adaptive"``;
        ``detector`` replaces the depth detector (a replay feeds back the detections it recorded)."""
        if (cfg.algorithm == "adaptive") != (navigator is not None):
            raise ValueError(f"the {cfg.algorithm} algorithm {'needs' if navigator is None else 'takes no'} navigator")
        self.cfg = cfg
        self.navigator = navigator
        self.detector: Detector = detector if detector is not None else self._detect
        self._detections: FloatArray | None = None
        self._bodies: FloatArray | None = None
        self._last_scan_seq: int | None = None
        self.tracker = PersonTracker(cfg.tracking)
        self.engagement = Engagement(cfg.tracking)
        self.engagement_status = self.engagement.as_json()
        """The engagement as `pfd status` shows it, renewed once a step (read from other threads while a step runs)."""
        self.pan = PanController(cfg.pan)
        self.path = PathGenerator(cfg.path)
        self.follower = PathFollower(cfg.follower, cfg.robot, cfg.loop.rate_hz)
        self._poses = PoseTimeline()
        self._pans = Timeline((True,))
        self._last_frame_seq: int | None = None
        self._last_tracker_update = float("-inf")
        self._track: TrackState | None = None
        self._last_seen: tuple[float, FloatArray, FloatArray] | None = None  # (t, position, velocity) last measured
        self._sightings: deque[tuple[float, FloatArray]] = deque(maxlen=SIGHTINGS)  # measured target positions since the last loss
        self._search_free = math.inf  # how far the search may go on past the last sighting (no wall in the way)
        self._guessed_from: float | None = None  # the follower's path length where a search's guessed points begin
        self._slowed_since: float | None = None  # since when the laser slows the follower's command (detour)
        self._detour_until = -math.inf
        self._creeping_since: float | None = None  # since when the robot creeps while following (stall)
        self.stall_events = 0
        """Times the robot, meant to follow, crept for over STALL_S (each stall counted once)."""
        self._stall_counted = False  # the last tick was a stall already counted
        self._replanned = False
        self._laser_pose = _laser_pose(cfg)
        self._floor_prior = Floor.from_mount(float(cfg.robot.camera_height), cfg.robot.camera_tilt)
        self._carried = False  # the frame's target came from the points where it stood, not a full detection
        self._floor: Floor | None = None  # the floor fitted to the last frame
        self._floor_searched = float("-inf")  # frame time of the last full search for the floor
        self._last_full_t = float("-inf")
        self.untrusted_frames = 0
        """New frames not used because they held too little depth (detector.min_valid_fraction)."""
        self._untrusted = False  # the frame of this tick was not used: too little depth

    def stop_reason(self, inp: TickInputs) -> str:
        """Why the base must not move this tick (empty when it may)."""
        loop = self.cfg.loop
        if inp.odometry is None:
            return "no odometry"
        if inp.t - inp.odometry.t > loop.odom_stale_s:
            return f"odometry stale (older than {loop.odom_stale_s:g} s)"  # the same text all episode: logged once
        if inp.scan is None:
            return "no laser scan"
        if inp.t - inp.scan.t > loop.scan_stale_s:
            return f"laser scan stale (older than {loop.scan_stale_s:g} s)"
        if inp.scan.fault:
            return f"laser {inp.scan.fault}"
        blind = blind_reason(inp.scan, self.cfg.safety)
        if blind:
            return blind
        if inp.base is not None and (inp.base.estop or not inp.base.enabled or inp.base.error):
            return "base " + ("e-stop" if inp.base.estop else inp.base.error or "disabled")
        return self.navigator.stop_reason() if self.navigator is not None else ""

    def _process_frame(self, frame: DepthFrame) -> tuple[int, FloatArray]:
        """Detect, place in F0 at the frame's time, track, extend the path.

        Returns the number of people seen (-1 when the frame could not be placed) and the new path points.
        """
        # Placing people needs the pose and pan angle of the frame's instant: a frame outside what the
        # odometry and pan readings cover (a stalled pan unit, a late base) would put them in the wrong place.
        loop = self.cfg.loop
        if not (self._poses.covers(frame.t, loop.odom_stale_s) and self._pans.covers(frame.t, loop.pan_stale_s)):
            return -1, np.zeros((0, 2))
        pose = self._poses.pose_at(frame.t)
        pan = self._pans.at(frame.t)
        assert pose is not None and pan is not None  # covered timelines are not empty
        pan_angle = float(pan[0])
        kinect_fm = self.cfg.robot.kinect_fm
        expected = self._expected_fk(frame.t, pan_angle, pose)
        self._carried = False
        seen = self.detector(frame, expected)
        if seen is None:  # a frame that cannot be trusted: as if the camera had sent none
            self._untrusted = True
            self.untrusted_frames += 1
            return -1, np.zeros((0, 2))
        people = np.asarray(seen, dtype=float)
        people = people.reshape(len(people), -1) if people.size else np.zeros((0, 2))
        fk = people[:, :2]
        body = people[:, 2:4] if people.shape[1] >= 4 else np.full((len(people), 2), np.nan)
        self._detections, self._bodies = fk, body
        f0 = kinect_to_world(fk, pan_angle, kinect_fm, pose) if len(fk) else np.zeros((0, 2))
        self._update_tracker(frame.t, f0, pose, pan_angle, body)
        assert self._track is not None  # the tracker always leaves a state
        if self._track.measured and not self._carried:
            self._last_full_t = frame.t
        new = np.zeros((0, 2))
        # Searching, the path goes on past where the target was last seen, along their heading.
        target = self._track.position if self._track.measured else self._search_point(frame.t)
        if target is not None and (self._track.measured or self.engagement.state == "searching"):
            if self.navigator is not None:
                used_up = self.follower.used_up(pose)
                plan = self.navigator.maybe_replan(pose, target, self.follower.path, used_up)
                if plan is not None:
                    self.follower.replace(plan.path)
                    self._replanned = True
                    new = plan.path
            else:
                self._forget_guesses()
                if not self._track.measured and self._guessed_from is None:
                    self._guessed_from = self.follower.length
                new = self.path.add(frame.t, target)
                if len(new):
                    self.follower.extend(new)
        return len(fk), new

    def _forget_guesses(self) -> None:
        """Found again after a search, the target was not where the search guessed: the path the search
        laid past the last sighting, where the robot has not yet driven, goes, and a new path starts from
        where they are (a bridge from the robot's place on the path), not round the guess. A guess along
        the heading of someone rounding a corner runs into the corner's outer wall."""
        if self._guessed_from is None or self._track is None or not self._track.measured:
            return
        self.follower.truncate(self._guessed_from)
        self.path.reset()
        self._guessed_from = None

    def _expected_fk(self, t: float, pan_angle: float, pose: Pose2D) -> tuple[float, float] | None:
        """Where the tracked target should be in the frame taken at t (Fk), while it may still be carried."""
        if self._track is None or self._track.lost or t - self._last_full_t > self.cfg.tracking.carry_s:
            return None
        predicted = self.tracker.predict(t)
        if predicted is None:
            return None
        fk = world_to_kinect(predicted, pan_angle, self.cfg.robot.kinect_fm, pose)
        return float(fk[0]), float(fk[1])

    def _detect(self, frame: DepthFrame, expected: tuple[float, float] | None) -> FloatArray | None:
        """The full-body detector, and the body at the target's expected place when it finds nobody there;
        None for a frame too empty to be used."""
        # A frame that is mostly holes is a covered or blinded camera, not a view of an empty room: nobody
        # is placed from it, nothing is carried on its few points, and the track times out as without frames.
        if valid_share(frame, self.cfg.detector.stride) < self.cfg.detector.min_valid_fraction:
            return None
        hint = self._floor if frame.t - self._floor_searched < FLOOR_SEARCH_EVERY_S else None
        found = detect(frame, self._floor_prior, self.cfg.detector, near=expected, floor_hint=hint)
        self._floor = found.floor if found.floor.fitted else None
        if hint is None or self._floor is None:
            self._floor_searched = frame.t
        # The signature is measured only where the whole upper body is in view.
        people = [(*p.centre, *((math.nan, math.nan) if p.partial else (p.height, p.shoulder_width))) for p in found.people]
        if found.near is not None:
            people.append((*found.near, math.nan, math.nan))
            # A body running off the top of the image is someone too close for their head: as good as a
            # full detection, carried as long as they stand there; anything lower only for carry_s.
            self._carried = not found.near_reaches_top
        return np.array(people, dtype=float).reshape(-1, 4)

    def _update_tracker(self, t: float, people_f0: FloatArray, pose: Pose2D, pan_angle: float, body: FloatArray | None = None) -> None:
        """Track the engaged target; with none, ask the engagement whether someone engages now.

        ``body`` holds each person's height and shoulder width (NaN: unmeasured). A lost target is taken
        up again only by a person who matches its signature: the others are hidden from the tracker.
        """
        body = np.full((len(people_f0), 2), np.nan) if body is None else body
        if not self.tracker.tracking:
            kinect_fm = self.cfg.robot.kinect_fm
            viewpoint = pose.compose(Pose2D(kinect_fm[0], kinect_fm[1], pan_angle))
            chosen = self.engagement.choose(t, people_f0, viewpoint)
            if chosen is None:
                self._track = self.tracker.update(t, people_f0)
            else:
                self._track = replace(self.tracker.start(t, people_f0[chosen]), detection=chosen)
        else:
            candidates = people_f0
            if self._track is not None and self._track.lost:
                signature = self.engagement.learner.signature()
                strangers = [not signature.matches(h, w, self.cfg.tracking) for h, w in body]
                candidates = np.where(np.array(strangers, dtype=bool).reshape(-1, 1), np.nan, people_f0)
            self._track = self.tracker.update(t, candidates)
        if self._track.detection is not None:
            self.engagement.learner.add(*body[self._track.detection])
        self.engagement.track(t, self._track.lost)
        if self._track.measured and self._track.position is not None:
            self._last_seen = (t, self._track.position.copy(), self._track.velocity.copy())
            self._sightings.append((t, self._track.position.copy()))
        elif self._track.lost:
            self._sightings.clear()
        self._last_tracker_update = t

    def adopt_base_limits(self, limits: BaseLimits) -> str:
        """Plan within the base's own limits where they are stricter than the configuration's (read from the
        base at start-up, before anyone is followed), and no faster than the base can stop from within the
        laser's slowing band at its own braking (the configuration is checked for that, the base's figures
        only here). Returns why the top speed was lowered below robot.max_v, or an empty string."""
        r, safety = self.cfg.robot, self.cfg.safety
        accel = min(r.max_accel, limits.max_accel)
        stoppable = math.sqrt(2.0 * accel * (safety.slow_distance - safety.stop_distance))
        max_v = min(r.max_v, limits.max_v, stoppable)
        robot = r.model_copy(update={"max_v": max_v, "max_omega": min(r.max_omega, limits.max_omega), "max_accel": accel})
        self.follower = PathFollower(self.cfg.follower, robot, self.cfg.loop.rate_hz)
        if max_v >= r.max_v:
            return ""
        why = f"the base goes at most {limits.max_v:g} m/s" if limits.max_v <= stoppable else (
            f"the base brakes at {accel:g} m/s^2, so from faster than {stoppable:.2f} m/s it could not stop within the laser's "
            f"slowing band ({safety.slow_distance:g} - {safety.stop_distance:g} m)"
        )
        return f"top speed {max_v:.2f} m/s, below robot.max_v {r.max_v:g}: {why}"

    def release(self) -> None:
        """Stop following: the target, its path and its signature are dropped; the robot stops where it is."""
        self.engagement.release(self.tracker.predict(self._track.t) if self._track is not None else None)
        self.tracker.release()
        self._track = None
        self._last_seen = None
        self._sightings.clear()
        self.path.reset()
        self.follower.replace(np.zeros((0, 2)))

    def _serve(self, request: str, t: float) -> None:
        """An operator's request: ``follow`` (the nearest person in front, a new target) or ``release``."""
        if request == "release":
            self.release()
        elif request == "follow":
            if self.engagement.state != "idle":
                self.release()
            self.engagement.follow(t)

    def _notice_silent_camera(self, inp: TickInputs) -> None:
        """With no usable frame for a loss timeout, tell the tracker it saw nobody, so loss is declared."""
        if self._track is None or inp.odometry is None or inp.pan is None:
            return
        if inp.t - self._last_tracker_update >= self.cfg.tracking.loss_timeout_s:
            self._update_tracker(inp.t, np.zeros((0, 2)), inp.odometry.pose, inp.pan.angle)

    def _person_speed(self, t: float) -> float | None:
        """The target's speed from the tracker (m/s): while searching, the speed at which the search point
        moves on (0 once it has gone ``search_distance_m``); None without a target."""
        track = self._track
        if track is None or track.position is None:
            return None
        if not track.lost:
            # Not faster than they were seen to walk over the last WALKED_WINDOW_S: the filter's velocity
            # lags a person who stops, and after a loss it is a guess (unknown until seen walking: 0).
            walked = self._walked_speed()
            return 0.0 if walked is None else min(float(np.hypot(*track.velocity)), walked)
        if self._last_seen is None or self.engagement.state != "searching":
            return 0.0
        t0, _, v = self._last_seen
        speed = float(np.hypot(*v))
        return speed if speed * (t - t0) < self.cfg.tracking.search_distance_m else 0.0

    def _walked_speed(self) -> float | None:
        """How fast the target moved between its sightings over the last WALKED_WINDOW_S (m/s), None until
        such a stretch has been seen since the track was last lost."""
        if len(self._sightings) < 2:
            return None
        t1, p1 = self._sightings[-1]
        for t0, p0 in self._sightings:  # noqa: B007 - p0 is read after the loop, where it stopped
            if t1 - t0 <= WALKED_WINDOW_S:
                break
        if t1 - t0 < 0.5 * WALKED_WINDOW_S:
            return None
        return float(np.hypot(*(p1 - p0))) / (t1 - t0)

    def _search_point(self, t: float) -> FloatArray | None:
        """Where a lost target is looked for at ``t``: from where they were last seen, on along their
        heading at their speed, at most ``search_distance_m`` (F0); None before they were ever seen."""
        if self._last_seen is None:
            return None
        t0, p, v = self._last_seen
        speed = float(np.hypot(*v))
        if speed < SEARCH_MIN_SPEED:  # they were standing: look where they stood
            return p.copy()
        ahead = min(speed * max(0.0, t - t0), self.cfg.tracking.search_distance_m, self._search_free)
        return p + v / speed * ahead

    def _clear_ahead(self, inp: TickInputs) -> float:
        """How far on from the last sighting, along the target's heading, no wall is within SEARCH_CLEARANCE
        (m, at most search_distance_m): nobody walks on into a wall. A wall is what the laser sees spread
        over WALL_EXTENT or more; legs (the target's own, walking on along that line) are not."""
        reach = self.cfg.tracking.search_distance_m
        if self._last_seen is None or inp.scan is None or inp.odometry is None:
            return reach
        _, p, v = self._last_seen
        speed = float(np.hypot(*v))
        points = inp.odometry.pose.apply(scan_points_fm(inp.scan, self._laser_pose)) if speed >= SEARCH_MIN_SPEED else np.zeros((0, 2))
        if not len(points):
            return reach
        steps = np.arange(0.0, reach + 1e-9, SEARCH_STEP)
        ray = p + np.outer(steps, v / speed)
        dist = np.hypot(ray[:, None, 0] - points[None, :, 0], ray[:, None, 1] - points[None, :, 1])  # (steps, points)
        for k in np.flatnonzero(dist.min(axis=1) < SEARCH_CLEARANCE).tolist():
            hit = points[int(np.argmin(dist[k]))]
            around = points[np.hypot(*(points - hit).T) <= WALL_EXTENT]
            if float(np.hypot(*(around.max(axis=0) - around.min(axis=0)))) >= WALL_EXTENT:
                return float(max(steps[k] - SEARCH_STEP, 0.0))
        return reach

    def _beyond_end(self, person: FloatArray | None) -> float | None:
        """Straight distance from the end of the follower's buffer to the person (None if either is unknown)."""
        end = self.follower.end_point
        return None if person is None or end is None else float(np.hypot(*(person - end)))

    def _on_map(self, inp: TickInputs) -> tuple[TickInputs, LocalizationEstimate | None]:
        """Adaptive mode: localize on the scan, and carry on with the odometry pose on the map."""
        if self.navigator is None or inp.odometry is None:
            return inp, None
        scan = inp.scan
        fresh = scan is not None and scan.sequence != self._last_scan_seq and not scan.fault
        if fresh and scan is not None:
            self._last_scan_seq = scan.sequence
        estimate = self.navigator.localize(inp.odometry, scan if fresh else None)
        odometry = replace(inp.odometry, pose=self.navigator.on_map(inp.odometry.pose))
        return replace(inp, odometry=odometry), estimate

    def step(self, inp: TickInputs) -> TickOutputs:
        """Run one tick."""
        if inp.pan is not None and not inp.pan.homed:
            inp = replace(inp, pan=None)  # an unhomed angle would place people wrongly
        # Equation 8 differentiates the odometry's own heading: on the map (adaptive mode) every
        # localization correction would be a jump of the heading, and so a spike of the pan rate.
        wheel_theta = inp.odometry.pose.theta if inp.odometry is not None else 0.0
        inp, estimate = self._on_map(inp)
        if inp.request:
            self._serve(inp.request, inp.t)
        self._replanned = False
        self._detections = self._bodies = None
        if inp.odometry is not None:
            self._poses.add_pose(inp.odometry.t, inp.odometry.pose)
        if inp.pan is not None:
            self._pans.add(inp.pan.t, (inp.pan.angle,))

        n_det, new = -1, np.zeros((0, 2))
        frame = inp.frame
        processed = False
        self._untrusted = False
        if frame is not None and frame.sequence != self._last_frame_seq:
            self._last_frame_seq = frame.sequence
            if inp.t - frame.t <= self.cfg.loop.depth_stale_s:
                n_det, new = self._process_frame(frame)
                processed = n_det >= 0
        untrusted = self._untrusted
        if not processed:
            self._notice_silent_camera(inp)
        self.engagement_status = self.engagement.as_json()

        # Lost, the camera looks where the target is searched for (on along their heading), as the robot drives.
        person = self.tracker.predict(inp.t) if self._track is not None else None
        if self._track is not None and self._track.lost and self.engagement.state != "idle":
            if self.engagement.state == "searching":
                self._search_free = min(self._search_free, self._clear_ahead(inp))
            person = self._search_point(inp.t)
        else:
            self._search_free = math.inf

        pan_rate = 0.0
        if inp.pan is not None and inp.odometry is not None:
            b: float | None = None
            if person is not None:
                fk = world_to_kinect(person, inp.pan.angle, self.cfg.robot.kinect_fm, inp.odometry.pose)
                b = float(bearing(fk))
            # Equation 8 differentiates the odometry's heading over the odometry's own timestamps.
            pan_rate = self.pan.step(inp.odometry.t, b, wheel_theta, inp.pan.angle)

        reason = self.stop_reason(inp)
        pose = inp.odometry.pose if inp.odometry is not None else None
        if reason:
            v, omega, mode, scale, cmd = 0.0, 0.0, "stopped", 0.0, None
        elif self.engagement.state == "lost":  # searched for search_s in vain: wait for them where we are
            v, omega, mode, scale, cmd = 0.0, 0.0, "lost", 1.0, None
        else:
            v, omega, mode, scale, cmd = self._drive(inp, person)
        return TickOutputs(
            inp.t, v, omega, pan_rate, mode, reason, self._track, n_det, new, scale, None if cmd is None else cmd.gap, processed, cmd,
            person, pose, estimate, self._replanned, self._detections, untrusted, self.engagement.state, self._bodies,
        )  # fmt: skip

    def _drive(self, inp: TickInputs, person: FloatArray | None) -> tuple[float, float, str, float, FollowerCommand]:
        """The follower's twist scaled by the laser, or a detour past what would leave it creeping:
        (v, omega, mode, safety scale, the follower's command)."""
        assert inp.odometry is not None and inp.scan is not None  # guaranteed by stop_reason
        cmd = self.follower.step(inp.t, inp.odometry.pose, self._beyond_end(person), self._person_speed(inp.t), person)
        safety: SafetyResult = speed_scale(inp.scan, self._laser_pose, self.cfg.robot, self.cfg.safety, cmd.v, cmd.omega)
        v, omega = apply(cmd.v, cmd.omega, safety.scale)
        mode: str  # the follower's, or detour or stalled
        mode, scale = cmd.mode, safety.scale
        detour = self._detour(inp, inp.odometry.pose, cmd, safety, person)
        if detour is not None:
            v, omega = apply(detour.v, detour.omega, detour.scale)
            mode, scale = "detour", detour.scale
        if self._stalled(inp.t, mode, v):
            mode = "stalled"
        return v, omega, mode, scale, cmd

    def _detour(self, inp: TickInputs, pose: Pose2D, cmd: FollowerCommand, safety: SafetyResult, person: FloatArray | None) -> Detour | None:
        """An arc past what slows the follower's command below ``safety.detour_below`` for
        ``detour_after_s`` (at once while a detour is under way), or None (see :mod:`pfd.control.detour`).
        The target is never detoured round: what slows the robot near them is them, or beside them."""
        cfg = self.cfg.safety
        slowed = cmd.mode == "follow" and cmd.v > 0.0 and safety.scale < cfg.detour_below
        assert inp.scan is not None
        points = scan_points_fm(inp.scan, self._laser_pose) if slowed else np.zeros((0, 2))
        if slowed and person is not None:
            target = pose.inverse_apply(person)
            others = points[np.hypot(*(points - target).T) > TARGET_CLEARANCE]
            slowed = scale_for_points(others, self.cfg.robot, cfg, cmd.v, cmd.omega) < cfg.detour_below
        if not slowed:
            self._slowed_since = None
            return None
        if self._slowed_since is None:
            self._slowed_since = inp.t
        if inp.t - self._slowed_since < cfg.detour_after_s and inp.t >= self._detour_until:
            return None
        ahead = pose.inverse_apply(self.follower.path_ahead(DETOUR_PATH_M))
        found = choose_detour(points, ahead, cmd.v, self.cfg.robot, cfg)
        if found is not None:
            self._detour_until = inp.t + DETOUR_HOLD_S
        return found

    def _stalled(self, t: float, mode: str, v: float) -> bool:
        """Whether the robot, meant to follow, has crept slower than STALL_SPEED for over STALL_S."""
        if mode not in ("follow", "detour") or abs(v) >= STALL_SPEED:
            self._creeping_since = None
            self._stall_counted = False
            return False
        if self._creeping_since is None:
            self._creeping_since = t
        stalled = t - self._creeping_since > STALL_S
        if stalled and not self._stall_counted:
            self.stall_events += 1
        self._stall_counted = stalled
        return stalled
