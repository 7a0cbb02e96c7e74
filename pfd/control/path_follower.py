"""Path follower: Morin-Samson path following without orientation control (equation 1).

Kinematics and signs. The control point is P = Pm + R(theta_m) (l1, l2). With d the signed distance from P
to the path, positive to the LEFT of the path direction, and theta_e = wrap(theta_m - theta_s) where
theta_s is the path's tangent heading at the closest point (REP-103 angles), a unicycle (u1, u2) gives

    d' = u1 sin(theta_e) + u2 (l1 cos(theta_e) - l2 sin(theta_e)).

Choosing u2 so that d' = -k0 l1 u1 cos(theta_e) d gives

    u2 = -u1 (sin(theta_e) + k0 l1 cos(theta_e) d) / (l1 cos(theta_e) - l2 sin(theta_e)),

which for l2 = 0 is u2 = -u1 (tan(theta_e) / l1 + k0 d): d converges exponentially to 0 while u1 > 0
and theta_e stays in (-pi/2, pi/2). The paper prints equation 1 as u2 = u1 (tan(theta_e) / l1 - k0 d); that
is the same law with theta_e measured the other way (theta_s - theta_m) and d positive to the left
(equivalently: d positive to the right and u2 positive clockwise). With l2 != 0 the law is singular where
l1 cos(theta_e) = l2 sin(theta_e), i.e. at |theta_e + atan2(l2, l1)| = pi/2; the follower refuses control
points for which that can happen before the recovery threshold theta_e,max.

The law is proportional to u1, so changing speed (to keep the gap to the person, to stop at the end of
the buffer, for a turn of the path, or because of a saturated turn rate) scales u2 with it and leaves
the path geometry unchanged.

Speed. u1 comes from the gap to the person along the path: the person's speed v_p as feed-forward plus
``gap_gain`` per metre beyond the cruise gap ``follow_distance + time_gap_s * v_p``, up to robot.max_v (a
constant time-gap policy, as in adaptive cruise control), never below the plain approach of the paper's
follower (u1, slowing at ``decel`` to stop at the follow distance), and limited where the path turns so that u1^2 * curvature stays within ``max_lateral_accel``
(reached at ``decel`` before the turn); the end of the buffer, which grows as the person walks, needs the
robot to be able to slow to the person's speed there, not to stop. Stability at speed: in closed loop the heading error decays at
the rate u1 / l1 and the lateral error at k0 l1 u1; sampled every dt, both stay monotone while
u1 dt / l1 < 1 and k0 l1 u1 dt < 1, i.e. u1 < 4.5 m/s at 30 Hz with l1 = 0.15 m and k0 = 20: the base's
1 m/s is well inside (checked at start-up against robot.max_v and loop.rate_hz).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from pfd.config import FollowerConfig, RobotConfig
from pfd.errors import ConfigError
from pfd.geometry import FloatArray, Pose2D, as_points, closest_point, wrap_angle

Mode = Literal["idle", "follow", "hold", "recovery", "done"]

_KEEP_BEHIND = 1.0  # buffer kept behind the search window (m)
_TRIM_BATCH = 500  # consumed points are dropped in batches of at least this many
_DONE_EPS = 0.01  # the buffer counts as used up when less than this remains ahead of P (m)
_HOLD_WITHIN = 0.001  # closer than this to the follow distance, the robot holds still (m)
_RESUME_BEYOND = 0.05  # ... until the person is this much farther than the follow distance (m)
_ALIGNED = math.radians(5.0)  # recovery drives at its target once the heading error to it is below this
_DUPLICATE = 1e-9  # consecutive buffer points closer than this are dropped (no heading) (m)
CURVE_CHORD = 0.2
"""The path's curvature is its turn over chords of this length (m): the 2 cm buffer's own ripples are not turns."""


@dataclass(frozen=True)
class FollowerCommand:
    """One control step: the body twist and the state it was computed from."""

    v: float  # m/s
    omega: float  # rad/s
    mode: Mode
    d: float  # signed distance of P to the path, positive to the left (m)
    theta_e: float  # theta_m - theta_s (rad)
    remaining: float  # buffer length ahead of P's closest point (m)
    gap: float | None = None  # path distance from Pm to the person, when the person's position is known (m)


def morin_samson(u1: float, d: float, theta_e: float, k0: float, l1: float, l2: float = 0.0) -> float:
    """Angular speed u2 of the path-following law (equation 1 in this module's sign convention)."""
    c, s = math.cos(theta_e), math.sin(theta_e)
    return -u1 * (s + k0 * l1 * c * d) / (l1 * c - l2 * s)


def clamp_twist(v: float, omega: float, max_v: float, max_omega: float) -> tuple[float, float]:
    """Scale (v, omega) together into the limits, so the commanded curvature omega / v is preserved."""
    scale = 1.0
    if abs(v) > max_v:
        scale = max_v / abs(v)
    if abs(omega) * scale > max_omega:
        scale = max_omega / abs(omega)
    return v * scale, omega * scale


class _Projection(NamedTuple):
    s: float  # arc length of P's projection (below 0 before the start, above the length past the end)
    d: float
    theta_s: float


class PathFollower:
    """Follows the buffered path with the control point P, keeping the follow distance to the person.

    Modes: ``idle`` (fewer than two buffered points), ``follow`` (equation 1), ``recovery`` (|theta_e| went
    over theta_e,max: stop, turn in place toward the last buffered point, then drive straight at it; normal
    following resumes once |theta_e| is back under theta_e,max with P within ``recovery_tolerance`` of the
    path) and ``done`` (the buffer is used up; following resumes when new points arrive).

    Progress along the buffer is tracked: the closest point is searched only from ``lookback_m`` behind to
    ``lookahead_m`` ahead of the previous one, so a path that crosses itself is followed in order. The path
    is extended along its end tangents, so a robot behind the start (or past the end) gets a lateral
    error to the extended line and a negative (or beyond-the-end) arc length rather than a jump.
    """

    _points: FloatArray  # (N, 2) buffered path
    _cum: FloatArray  # (N,) arc length at each point
    _s: float  # progress along the buffer

    def __init__(self, cfg: FollowerConfig, robot: RobotConfig, rate_hz: float = 30.0) -> None:
        if abs(math.atan2(cfg.l2, cfg.l1)) >= math.pi / 2.0 - cfg.theta_e_max:
            reason = "atan2(l2, l1) must stay below 90 deg - theta_e_max_deg, where equation 1 is singular"
            raise ConfigError("<config>", "follower.l2", reason)
        fastest = min(cfg.l1, 1.0 / (cfg.k0 * cfg.l1)) * rate_hz  # see the module's docstring
        if robot.max_v >= fastest:
            reason = f"at {robot.max_v:g} m/s equation 1 is unstable at {rate_hz:g} Hz with l1 = {cfg.l1:g} m, k0 = {cfg.k0:g} (keep max_v below {fastest:.2f} m/s)"
            raise ConfigError("<config>", "robot.max_v", reason)
        self._cfg = cfg
        self._robot = robot
        self.replace(np.zeros((0, 2)))

    # --- The buffer ------------------------------------------------------------------------

    @property
    def path(self) -> FloatArray:
        """The buffered path, (N, 2)."""
        return self._points.copy()

    @property
    def length(self) -> float:
        """Arc length at the end of the buffer (m), counted from the first point ever buffered."""
        return float(self._cum[-1]) if len(self._cum) else 0.0

    @property
    def end_point(self) -> FloatArray | None:
        """The last buffered point, None when the buffer is empty."""
        return self._points[-1].copy() if len(self._points) else None

    def _drop_consumed(self) -> None:
        """Forget points far behind the robot, so a long run neither grows memory nor slows the search."""
        keep_from = self._s - self._cfg.lookback_m - _KEEP_BEHIND
        i = int(np.searchsorted(self._cum, keep_from, side="right")) - 1
        if i >= _TRIM_BATCH:
            self._points = self._points[i:]
            self._cum = self._cum[i:]

    def extend(self, points: ArrayLike) -> None:
        """Append points (F0) to the end of the buffer."""
        new = as_points(points)
        if not np.all(np.isfinite(new)):
            raise ValueError("path points must be finite")
        joined = np.vstack([self._points[-1:], new])
        steps = np.hypot(*np.diff(joined, axis=0).T)
        keep = steps > _DUPLICATE  # a repeated point has no heading
        if not len(self._points) and len(new):
            keep = np.concatenate([[True], keep])
            steps = np.concatenate([[0.0], steps])
        if not keep.any():
            return
        base = self._cum[-1] if len(self._cum) else 0.0
        self._points = np.vstack([self._points, new[keep]])
        self._cum = np.concatenate([self._cum, base + np.cumsum(steps[keep])])
        self._drop_consumed()

    @property
    def progress(self) -> float:
        """Arc length of the last closest point of P (m, on the scale of :attr:`length`)."""
        return self._s

    def truncate(self, s: float) -> None:
        """Drop the buffer beyond arc length ``s`` (never behind :attr:`progress`): points that turned out
        not to be the person's way (a search's guess), so what is appended next joins where P is."""
        s = max(s, self._s)
        if len(self._points) < 2 or s >= self.length:
            return
        i = int(np.searchsorted(self._cum, s, side="right"))  # points [0, i) are at or before s
        if i == 0:
            self.replace(np.zeros((0, 2)))
            return
        points, cum = self._points[:i], self._cum[:i]
        if s - cum[-1] > _DUPLICATE:  # end exactly at s, on the segment that crosses it
            a = (s - cum[-1]) / (self._cum[i] - cum[-1])
            points = np.vstack([points, points[-1] + a * (self._points[i] - points[-1])])
            cum = np.append(cum, s)
        self._points, self._cum = points.copy(), cum.copy()

    def replace(self, points: ArrayLike) -> None:
        """Replace the buffer (a new plan); progress restarts at its beginning."""
        self._points = np.zeros((0, 2))
        self._cum = np.zeros(0)
        self._s = 0.0
        self._recovering = False
        self._driving = False
        self._holding = False
        self._last_t: float | None = None
        self.extend(points)

    # --- Geometry ---------------------------------------------------------------------------

    def path_ahead(self, length: float) -> FloatArray:
        """The buffered path from the last closest point of P on, at most ``length`` of it (F0, (N, 2))."""
        if len(self._points) < 2:
            return self._points.copy()
        i0 = max(int(np.searchsorted(self._cum, self._s, side="right")) - 1, 0)
        i1 = int(np.searchsorted(self._cum, self._s + length, side="right")) + 1
        return self._points[i0:i1].copy()

    def control_point(self, pose: Pose2D) -> FloatArray:
        """P = Pm + R(theta_m) (l1, l2) in F0."""
        return pose.apply([self._cfg.l1, self._cfg.l2])

    def remaining_length(self, pose: Pose2D) -> float:
        """Buffer length ahead of the closest point of P (what :meth:`step` reports as ``remaining``)."""
        if len(self._points) < 2:
            return 0.0
        return max(0.0, self.length - self._project(self.control_point(pose), to_end=self._recovering).s)

    def used_up(self, pose: Pose2D) -> bool:
        """Whether P has come to the end of the buffer (as :meth:`step`'s "done" mode reckons it)."""
        return self.remaining_length(pose) <= _DONE_EPS

    def _project(self, p: FloatArray, to_end: bool) -> _Projection:
        cfg = self._cfg
        cum, pts = self._cum, self._points
        n_seg = len(pts) - 1
        here = min(max(self._s, 0.0), self.length)
        hi = self.length if to_end else here + cfg.lookahead_m
        first = int(np.clip(np.searchsorted(cum, here - cfg.lookback_m, side="right") - 1, 0, n_seg - 1))
        last = int(np.clip(np.searchsorted(cum, hi, side="right"), first, n_seg - 1))
        cp = closest_point(pts[first : last + 2], p)
        seg = first + cp.segment
        a, b = pts[seg], pts[seg + 1]
        seg_len = float(cum[seg + 1] - cum[seg])
        tangent = (b - a) / seg_len
        rel = p - a
        along = float(rel @ tangent)
        lateral = float(tangent[0] * rel[1] - tangent[1] * rel[0])
        theta_s = math.atan2(tangent[1], tangent[0])
        if seg == 0 and along < 0.0:
            return _Projection(float(cum[0]) + along, lateral, theta_s)
        if seg == n_seg - 1 and along > seg_len:
            return _Projection(self.length + along - seg_len, lateral, theta_s)
        return _Projection(float(cum[seg]) + min(max(along, 0.0), seg_len), cp.signed_distance, theta_s)

    # --- Control ----------------------------------------------------------------------------

    def step(
        self, t: float, pose: Pose2D, beyond_end: float | None, person_speed: float | None = None, person_at: ArrayLike | None = None
    ) -> FollowerCommand:
        """The twist for the robot at ``pose`` (F0) at time ``t``.

        ``beyond_end`` is the distance from the buffer's end to the person's estimate (the path is built a
        little behind the person), or None when the person's position is unknown, in which case the robot
        cruises at u1 and only the end of the buffer and its turns limit the speed. The gap is the path
        distance from Pm to the person: the buffer left ahead of P, plus l1 (P is l1 ahead of Pm), plus
        ``beyond_end``; ``person_speed`` (m/s, None: unknown, taken as u1) sets the speed and the cruise gap
        (see the module's docstring). With the person's position ``person_at`` (F0) the gap is never taken
        as more than the straight distance from Pm to them: a buffer that winds (a bridge after a loss, a
        detour) is longer than the way to the person, and the robot must still stop short of them.
        """
        dt = t - self._last_t if self._last_t is not None and t > self._last_t else None
        self._last_t = t
        if len(self._points) < 2:
            return FollowerCommand(0.0, 0.0, "idle", 0.0, 0.0, 0.0)
        cfg = self._cfg
        p = self.control_point(pose)
        proj = self._project(p, to_end=self._recovering)
        self._s = proj.s
        theta_e = float(wrap_angle(pose.theta - proj.theta_s))
        remaining = max(0.0, self.length - proj.s)
        v_max = cfg.u1
        gap = None if beyond_end is None else remaining + cfg.l1 + beyond_end
        if gap is not None and person_at is not None:
            gap = min(gap, float(np.hypot(*(np.asarray(person_at, dtype=float) - pose.position))))
        walking = max(0.0, person_speed) if gap is not None and person_speed is not None and math.isfinite(person_speed) else None
        if gap is not None:
            # Hysteresis: once at the follow distance, wait for the person to walk on rather than creep
            # after every centimetre of estimate noise.
            excess = gap - cfg.follow_distance
            self._holding = excess < _RESUME_BEYOND if self._holding else excess <= _HOLD_WITHIN
            v_max = 0.0 if self._holding else self._pursuit(gap, walking, dt)

        if self._recovering and abs(theta_e) < cfg.theta_e_max and abs(proj.d) <= cfg.recovery_tolerance:
            self._recovering = False
        if self._recovering:
            return replace(self._recover(pose, p, v_max, dt, proj.d, theta_e, remaining), gap=gap)
        if remaining <= _DONE_EPS:
            return FollowerCommand(0.0, 0.0, "done", proj.d, theta_e, remaining, gap)
        if abs(theta_e) > cfg.theta_e_max:
            self._recovering, self._driving = True, False
            return replace(self._recover(pose, p, v_max, dt, proj.d, theta_e, remaining), gap=gap)

        if self._holding:
            return FollowerCommand(0.0, 0.0, "hold", proj.d, theta_e, remaining, gap)
        u1 = min(v_max, self._approach(remaining, dt, walking or 0.0))  # the buffer grows as the person walks
        u1 = min(u1, self._turn_limit(proj.s, u1))
        u2 = morin_samson(u1, proj.d, theta_e, self._lateral_gain(u1), cfg.l1, cfg.l2)
        v, omega = clamp_twist(u1, u2, self._robot.max_v, self._robot.max_omega)
        return FollowerCommand(v, omega, "follow", proj.d, theta_e, remaining, gap)

    def _recover(
        self, pose: Pose2D, p: FloatArray, v_max: float, dt: float | None, d: float, theta_e: float, remaining: float
    ) -> FollowerCommand:
        """Turn in place toward the last buffered point, then drive straight at it."""
        cfg = self._cfg
        target = self._points[-1]
        heading = np.array([math.cos(pose.theta), math.sin(pose.theta)])
        to_target = target - pose.position
        alpha = float(wrap_angle(math.atan2(to_target[1], to_target[0]) - pose.theta))
        if not self._driving and abs(alpha) <= _ALIGNED:
            self._driving = True
        elif self._driving and abs(alpha) > cfg.theta_e_max:
            self._driving = False
        to_go = float((target - p) @ heading) if self._driving else float(np.hypot(*(target - p)))
        if to_go <= cfg.recovery_tolerance:
            self._recovering = False
            self._s = self.length
            return FollowerCommand(0.0, 0.0, "done", d, theta_e, 0.0)
        # The linearised heading gain of equation 1 (u1 / l1) turns the robot toward the target.
        omega = cfg.u1 / cfg.l1 * alpha
        v = min(v_max, self._approach(to_go, dt)) if self._driving else 0.0
        v, omega = clamp_twist(v, omega, self._robot.max_v, self._robot.max_omega)
        return FollowerCommand(v, omega, "recovery", d, theta_e, remaining)

    def _lateral_gain(self, u1: float) -> float:
        """k0, lowered above the nominal speed u1 so that the lateral error still decays at k0 l1 u1 (its
        rate at u1) per second, not faster: at walking pace the full gain asks for turn rates and turn
        accelerations beyond the base's, and the robot weaves."""
        cfg = self._cfg
        return cfg.k0 * min(1.0, cfg.u1 / u1) if u1 > 0 else cfg.k0

    def _pursuit(self, gap: float, walking: float | None, dt: float | None) -> float:
        """The gap controller: the person's speed (``walking``, None: unknown) plus gap_gain per metre
        beyond the cruise gap, within [0, robot.max_v], but never slower than the plain approach (u1,
        slowing at ``decel`` to a stop at the follow distance: a person standing is reached in finite time,
        not crept up on) and never so fast that the robot could not slow to the person's speed by the
        follow distance."""
        cfg = self._cfg
        excess = gap - cfg.follow_distance
        v_p = cfg.u1 if walking is None else walking
        cruise_gap = cfg.follow_distance + cfg.time_gap_s * v_p
        v_gap = min(max(v_p + cfg.gap_gain * (gap - cruise_gap), 0.0), self._robot.max_v)
        v_plain = min(cfg.u1, self._approach(excess, dt))
        return min(max(v_gap, v_plain), self._approach(excess, dt, walking or 0.0))

    def _turn_limit(self, s: float, v: float) -> float:
        """The highest speed (at most ``v``) from which the robot, slowing at ``decel``, takes every turn of
        the buffer ahead of arc length ``s`` (P's) within ``max_lateral_accel``, and the turn Pm is still on."""
        cfg = self._cfg
        cum, pts = self._cum, self._points
        i0 = max(int(np.searchsorted(cum, s - cfg.l1 - CURVE_CHORD, side="right")) - 1, 0)  # from Pm, l1 behind P
        i1 = min(int(np.searchsorted(cum, s + v * v / (2.0 * cfg.decel) + CURVE_CHORD, side="right")) + 1, len(cum))
        seg = np.diff(pts[i0:i1], axis=0)
        if len(seg) < 2:
            return v
        heading = np.arctan2(seg[:, 1], seg[:, 0])
        mid = 0.5 * (cum[i0 : i1 - 1] + cum[i0 + 1 : i1])  # arc length of each segment's middle
        j = np.searchsorted(mid, mid + CURVE_CHORD)  # the segment a chord further on
        k = np.flatnonzero(j < len(mid))
        if not len(k):
            return v
        j = j[k]
        curvature = np.abs(wrap_angle(heading[j] - heading[k])) / (mid[j] - mid[k])
        ahead = np.maximum(0.5 * (mid[j] + mid[k]) - s, 0.0)
        allowed = np.sqrt(cfg.max_lateral_accel / np.maximum(curvature, 1e-9) + 2.0 * cfg.decel * ahead)
        return min(v, float(allowed.min()))

    def _approach(self, gap: float, dt: float | None, v_end: float = 0.0) -> float:
        """Speed from which the follower can slow to ``v_end`` within ``gap`` at ``decel`` (and within one step)."""
        gap = max(0.0, gap)
        v = math.sqrt(v_end * v_end + 2.0 * self._cfg.decel * gap)
        return min(v, v_end + gap / dt) if dt else v
