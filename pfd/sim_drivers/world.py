"""The simulated world: a course, the walking people, the robot base, its pan axis and its sensors.

Ground truth (robot pose, pan angle, people) lives here next to what the robot's own devices would report
(drifting odometry, noisy scans and depth frames), so an evaluation can compare the two. Everything is
deterministic for a seed; each noise source draws from its own stream so that, for example, rendering at a
different stride does not change the odometry. The people walk their seeded gaits (wandering off their
marked paths and swaying as the course says), drawn from a stream of their own, one per walker; the people
standing still stand where the course puts them. Everyone is built of parts (:mod:`pfd.sim_drivers.people`)
that face the way they walk and swing their legs and arms with their gait; the robot touches a person when
its footprint meets their legs, torso or hanging arms.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from pfd.config import PfdConfig
from pfd.core.readings import KINECT_V2_DEPTH, DepthFrame, LaserScan, Odometry
from pfd.geometry import FloatArray, Pose2D
from pfd.sim_drivers.course import Course, Gait, Walker
from pfd.sim_drivers.people import PARTS, Crowd, footprint_radius
from pfd.sim_drivers.raycast import (
    DARK_CLOTHING_DROPOUT,
    FLYING_PIXELS,
    HAIR_DROPOUT,
    Ellipses,
    Prisms,
    Scene,
    cast_scan,
    render_depth,
)

S300_ANGLES = np.deg2rad(np.arange(541) * 0.5 - 135.0)
"""Beam angles of the SICK S300 in its own frame: -135 deg to +135 deg every 0.5 deg."""
S300_ANGLES.setflags(write=False)
S300_RANGE_MAX = 29.96
"""Largest range the S300 reports (m); beams with no return are ``inf``."""

_ODOM_NOISE_BATCH = 256
"""Odometry noise is drawn this many physics steps at a time (the same stream as one draw per step)."""
_CLEARANCE_LOOKAHEAD = 0.1
"""Obstacles within this distance (m) of the robot's bounding circle are tested exactly every physics step;
the others only once the robot has moved far enough to possibly reach them."""
_SEPARATION_EPS = 1e-9
"""A shape separation (m) this clear is beyond any rounding error of the exact overlap test."""


class Twist(NamedTuple):
    """Body twist of the base."""

    v: float
    omega: float


def _clamp(x: float, limit: float) -> float:
    return min(max(x, -limit), limit)


def _ramp(current: float, target: float, max_change_rate: float, dt: float) -> tuple[float, float]:
    """Move ``current`` toward ``target`` at a bounded rate for dt: the new value and its exact mean over dt."""
    change = target - current
    limit = max_change_rate * dt
    if abs(change) > limit:
        new = current + math.copysign(limit, change)
        return new, (current + new) / 2
    ramping = abs(change) / limit if limit > 0 else 0.0  # fraction of dt spent changing
    return target, target - ramping * change / 2


def _wrap(angle: float) -> float:
    """Scalar angle wrap to [-pi, pi), without numpy's per-call overhead (it runs every physics step)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def _arc(x: float, y: float, theta: float, v: float, omega: float, dt: float) -> tuple[float, float, float]:
    """Exact unicycle motion for a constant twist over dt."""
    dth = omega * dt
    if abs(dth) < 1e-9:
        mid = theta + dth / 2
        return x + v * dt * math.cos(mid), y + v * dt * math.sin(mid), theta + dth
    r = v / omega
    return x + r * (math.sin(theta + dth) - math.sin(theta)), y - r * (math.cos(theta + dth) - math.cos(theta)), theta + dth


def rectangle_meets_ellipses(corners: FloatArray, e: Ellipses) -> NDArray[np.bool_]:
    """Whether a convex quadrilateral (4, 2), corners in order, overlaps the interior of each ellipse footprint.

    In an ellipse's frame scaled to the unit circle the quadrilateral is a parallelogram: they overlap iff it
    holds the origin or one of its edges passes closer than 1 to it.
    """
    px = corners[:, 0] - e.cx[:, None]  # (E, 4)
    py = corners[:, 1] - e.cy[:, None]
    ux, uy = e.ux[:, None], e.uy[:, None]
    qx = (px * ux + py * uy) / e.a[:, None]
    qy = (py * ux - px * uy) / e.b[:, None]
    ex, ey = np.roll(qx, -1, axis=1) - qx, np.roll(qy, -1, axis=1) - qy
    cross = qx * ey - qy * ex
    inside = np.all(cross > 0, axis=1) | np.all(cross < 0, axis=1)
    t = np.clip(-(qx * ex + qy * ey) / (ex * ex + ey * ey), 0.0, 1.0)
    gap = (qx + t * ex) ** 2 + (qy + t * ey) ** 2
    return inside | (gap.min(axis=1) < 1.0)


def static_prisms(course: Course) -> Prisms:
    """The course's obstacles and wall segments as prisms standing on the floor."""
    parts = course.footprints()
    return Prisms.from_polygons([p for _, p, _ in parts], 0.0, [h for _, _, h in parts])


class World:
    """A course with its people moving, a commanded differential-drive robot and its sensors."""

    def __init__(
        self,
        course: Course,
        cfg: PfdConfig,
        seed: int,
        t0: float = 0.0,
        *,
        flying_pixels: float = FLYING_PIXELS,
        hair_dropout: float = HAIR_DROPOUT,
        clothing_dropout: float = DARK_CLOTHING_DROPOUT,
    ) -> None:
        """``t0`` is the world's start time on the clock its readings are stamped with (the course starts there).
        The depth frames have the Kinect v2's artefacts (see :func:`~pfd.sim_drivers.raycast.render_depth`) in
        these amounts, besides the configured noise and dropout."""
        self.course = course
        self._artefacts: dict[str, Any] = {"flying_pixels": flying_pixels, "hair_dropout": hair_dropout, "clothing_dropout": clothing_dropout}
        self.cfg = cfg
        odom_seed, laser_seed, depth_seed, walk_seed = np.random.SeedSequence(seed).spawn(4)
        self._odom_rng = np.random.default_rng(odom_seed)
        self._laser_rng = np.random.default_rng(laser_seed)
        self._depth_rng = np.random.default_rng(depth_seed)
        walkers = course.walkers
        self._gaits = tuple(Gait(w, np.random.default_rng(s)) for w, s in zip(walkers, walk_seed.spawn(len(walkers))))
        self._max_dt = 1.0 / cfg.sim.physics_hz
        self._t = self._t0 = float(t0)

        self._x, self._y, self._theta = course.robot_pose.as_tuple()
        self._v = self._omega = 0.0
        self._cmd_v = self._cmd_omega = 0.0

        self._pan = self._pan_rate = self._pan_cmd = 0.0
        self._pan_target: float | None = None
        self._pan_external = False

        self._odom = (self._x, self._y, self._theta)
        self._odom_bias = (self._odom_rng.normal(0.0, cfg.sim.odom_noise_v), self._odom_rng.normal(0.0, cfg.sim.odom_noise_omega))
        self._odom_v = self._odom_omega = 0.0
        self._odom_noise: list[float] = []  # drawn ahead in batches, consumed from the end
        self._odom_noise_v, self._odom_noise_omega = float(cfg.sim.odom_noise_v), float(cfg.sim.odom_noise_omega)

        self._scene = Scene(static_prisms(course))
        prisms = self._scene.prisms
        r = cfg.robot
        self._robot_radius = math.hypot(max(r.front, r.rear), r.width / 2)
        self._corners = np.array([[r.front, r.width / 2], [-r.rear, r.width / 2], [-r.rear, -r.width / 2], [r.front, -r.width / 2]])
        # Static geometry for the collision pre-checks, as plain floats per prism: edges (nx, ny, offset) and vertices.
        self._prism_edges = [[e for e in zip(n[:, 0].tolist(), n[:, 1].tolist(), o.tolist()) if math.isfinite(e[2])] for n, o in zip(prisms.normals, prisms.offsets)]
        self._prism_vertices = [v.tolist() for v in prisms.vertices]
        self._clear_x = self._clear_y = 0.0
        self._clear_budget2 = -1.0  # squared distance the robot may move before the clearances are recomputed
        self._near: list[int] = []  # prisms close enough to be tested every step
        self._step_count = 0
        people = course.people
        self._crowd = Crowd.of(
            [p.height for p in people], [p.arms_out for p in people], [p.dark_hair for p in people], [p.dark_clothes for p in people]
        )
        self._standing_xy = [(float(p.position[0]), float(p.position[1])) for p in course.standing]
        self._standing_pose = [(x, y, float(p.heading), 0.0, 0.0) for (x, y), p in zip(self._standing_xy, course.standing)]
        # Squared distance from the robot's centre within which a person's parts may touch its footprint.
        self._reach2 = [
            (self._robot_radius + footprint_radius(p.height, walking=isinstance(p, Walker)) + _SEPARATION_EPS) ** 2 for p in people
        ]
        self._people_xy = self._walker_positions()
        self._people_at = -1  # step count at which self._people_array and self._scene_now were made
        self._people_array = np.zeros((0, 2))
        self._scene_now = self._scene
        self._touching_static: frozenset[int] = frozenset()
        self._touching_people: tuple[bool, ...] = (False,) * len(people)
        self._collisions = 0
        self._scan_seq = self._frame_seq = 0

    # --- Commands ---------------------------------------------------------------------------

    def command_base(self, v: float, omega: float) -> None:
        """Command a body twist; it is clamped to the base's speed limits and reached at its acceleration limits."""
        self._cmd_v = _clamp(float(v), self.cfg.robot.max_v)
        self._cmd_omega = _clamp(float(omega), self.cfg.robot.max_omega)

    def command_pan_rate(self, rate: float) -> None:
        """Command a pan rate (clamped to the unit's maximum rate)."""
        self._pan_target = None
        self._pan_cmd = _clamp(float(rate), self.cfg.pan.max_rate)

    def command_pan_angle(self, angle: float) -> None:
        """Move the pan axis to ``angle`` as fast as its rate and acceleration limits allow, then hold."""
        self._pan_target = _clamp(float(angle), self.cfg.pan.limit)

    def reset_pan(self) -> None:
        """Put the pan axis at 0, at rest (as after homing)."""
        self._pan = self._pan_rate = self._pan_cmd = 0.0
        self._pan_target = None

    def set_pan_state(self, angle: float, rate: float) -> None:
        """Take the pan axis from outside (an emulated pan unit): from now on the world only extrapolates
        the last angle given at its rate, and the pan commands above no longer apply."""
        self._pan_external = True
        self._pan, self._pan_rate = float(angle), float(rate)

    # --- Simulation ---------------------------------------------------------------------------

    def step(self, dt: float) -> None:
        """Advance the world by ``dt`` seconds, in sub-steps no longer than one physics period."""
        if dt < 0:
            raise ValueError(f"cannot step back in time (dt={dt})")
        if dt == 0:
            return
        n = max(1, math.ceil(dt / self._max_dt - 1e-9))
        h = dt / n
        for _ in range(n):
            self._substep(h)

    def _substep(self, h: float) -> None:
        self._t += h
        self._step_count += 1
        self._people_xy = self._walker_positions()
        self._move_robot(h)
        self._move_pan(h)
        self._detect_collisions()

    def _move_robot(self, h: float) -> None:
        r = self.cfg.robot
        self._v, v = _ramp(self._v, self._cmd_v, r.max_accel, h)
        self._omega, w = _ramp(self._omega, self._cmd_omega, r.max_alpha, h)
        x, y, th = _arc(self._x, self._y, self._theta, v, w, h)
        self._x, self._y, self._theta = x, y, _wrap(th)

        if not self._odom_noise:
            self._odom_noise = self._odom_rng.standard_normal(2 * _ODOM_NOISE_BATCH).tolist()[::-1]
        noise_v, noise_w = self._odom_noise.pop(), self._odom_noise.pop()
        self._odom_v = v * (1.0 + self._odom_bias[0] + self._odom_noise_v * noise_v)
        self._odom_omega = w * (1.0 + self._odom_bias[1] + self._odom_noise_omega * noise_w)
        ox, oy, oth = _arc(*self._odom, self._odom_v, self._odom_omega, h)
        self._odom = (ox, oy, _wrap(oth))

    def _move_pan(self, h: float) -> None:
        p = self.cfg.pan
        if self._pan_external:
            self._pan = _clamp(self._pan + self._pan_rate * h, p.limit)
            return
        target = self._pan_target
        if target is None:
            wanted = self._pan_cmd
        else:
            err = target - self._pan
            if abs(err) < 1e-6 and abs(self._pan_rate) <= p.max_accel * h:
                self._pan, self._pan_rate = target, 0.0
                return
            # The fastest rate after this step from which the axis can still brake to a stop at the target.
            toward = self._pan_rate * math.copysign(1.0, err)
            budget = abs(err) - toward * h / 2
            half = p.max_accel * h / 2
            fastest = -half + math.sqrt(half * half + 2.0 * p.max_accel * budget) if budget > 0 else 0.0
            wanted = math.copysign(min(p.max_rate, fastest), err)
        self._pan_rate, mean_rate = _ramp(self._pan_rate, wanted, p.max_accel, h)
        angle = self._pan + mean_rate * h
        if target is not None and (angle - target) * (self._pan - target) < 0:
            angle, self._pan_rate = target, 0.0  # arrived within the step
        if abs(angle) >= p.limit:
            angle, self._pan_rate = math.copysign(p.limit, angle), 0.0
        self._pan = angle

    def _walker_positions(self) -> list[tuple[float, float]]:
        """Everyone's position now: the walkers' (the target person first), then the people standing still."""
        return [g.position_xy(self._t - self._t0) for g in self._gaits] + self._standing_xy

    def _people_now(self) -> FloatArray:
        """Everyone's position now, (N, 2), the target person first (shared: do not modify)."""
        if self._people_at != self._step_count:
            t = self._t - self._t0
            poses = np.array([g.pose(t) for g in self._gaits] + self._standing_pose).reshape(-1, 5)
            self._people_array = np.array(self._people_xy).reshape(-1, 2)
            self._scene_now = Scene(self._scene.prisms, self._crowd.parts(*poses.T))
            self._people_at = self._step_count
        return self._people_array

    def _refresh_clearance(self, x: float, y: float) -> None:
        """Split the prisms into those the robot at (x, y) may touch soon and the rest, with a movement budget.

        max over edges of n.p - offset is at most the distance from p to a convex polygon and changes by at
        most |dp| when p moves; the robot's footprint lies within its bounding circle. So a prism whose bound
        exceeds the circle's radius by m cannot be touched before the robot has moved m.
        """
        r = self._robot_radius
        near, budget = [], math.inf
        for i, edges in enumerate(self._prism_edges):
            gap = max((nx * x + ny * y - off for nx, ny, off in edges), default=-math.inf) - r
            if gap <= _CLEARANCE_LOOKAHEAD:
                near.append(i)
            else:
                budget = min(budget, gap)
        budget -= _SEPARATION_EPS
        self._near = near
        self._clear_x, self._clear_y = x, y
        self._clear_budget2 = budget * budget

    def _clearly_separated(self, i: int, x: float, y: float, c: float, s: float) -> bool:
        """Whether the robot's footprint is clear of prism i by a margin: then the exact test agrees."""
        r = self.cfg.robot
        half, length = r.width / 2, (r.front + r.rear) / 2
        cx, cy = x + c * (r.front - r.rear) / 2, y + s * (r.front - r.rear) / 2  # centre of the footprint rectangle
        for nx, ny, off in self._prism_edges[i]:
            # Smallest n.p over the rectangle's corners, in closed form.
            if nx * cx + ny * cy - abs(nx * c + ny * s) * length - abs(ny * c - nx * s) * half - off > _SEPARATION_EPS:
                return True
        lx = [(vx - x) * c + (vy - y) * s for vx, vy in self._prism_vertices[i]]
        ly = [(vy - y) * c - (vx - x) * s for vx, vy in self._prism_vertices[i]]
        eps = _SEPARATION_EPS
        return min(lx) > r.front + eps or max(lx) < -r.rear - eps or min(ly) > half + eps or max(ly) < -half - eps

    def _detect_collisions(self) -> None:
        x, y, th = self._x, self._y, self._theta
        dx, dy = x - self._clear_x, y - self._clear_y
        if dx * dx + dy * dy >= self._clear_budget2:
            self._refresh_clearance(x, y)
        pose: Pose2D | None = None
        touching: frozenset[int] = frozenset()
        if self._near:
            c, s = math.cos(th), math.sin(th)
            unclear = [i for i in self._near if not self._clearly_separated(i, x, y, c, s)]
            if unclear:
                pose = self.robot_pose
                idx = np.array(unclear)
                touching = frozenset(idx[self._footprint_overlaps(pose, idx)].tolist())

        near = [i for i, ((px, py), reach2) in enumerate(zip(self._people_xy, self._reach2)) if (px - x) ** 2 + (py - y) ** 2 <= reach2]
        people = (False,) * len(self._people_xy)
        if near:
            pose = self.robot_pose if pose is None else pose
            self._people_now()
            idx = (np.array(near)[:, None] * PARTS + np.arange(PARTS)).reshape(-1)
            idx = idx[self._crowd.footprint[idx]]
            hits = rectangle_meets_ellipses(pose.apply(self._corners), self._scene_now.parts.take(idx))
            touched = set((idx[hits] // PARTS).tolist())
            people = tuple(i in touched for i in range(len(people)))
        if touching or people != self._touching_people or self._touching_static:
            new_people = sum(1 for now, before in zip(people, self._touching_people) if now and not before)
            self._collisions += len(touching - self._touching_static) + new_people
            self._touching_static, self._touching_people = touching, people

    def _footprint_overlaps(self, pose: Pose2D, idx: np.ndarray) -> np.ndarray:
        """Separating-axis test of the robot's footprint rectangle against some prisms' footprints."""
        r = self.cfg.robot
        prisms = self._scene.prisms
        # Along each prism edge normal: the rectangle is clear if all its corners are beyond the edge.
        proj = (prisms.normals[idx] @ pose.apply(self._corners).T).min(axis=2)
        separated = np.any(proj >= prisms.offsets[idx], axis=1)
        # Along the robot's own axes: clear if all polygon vertices are beyond one side of the rectangle.
        local = pose.inverse_apply(prisms.vertices[idx])
        x, y = local[..., 0], local[..., 1]
        half = r.width / 2
        separated |= (x.min(axis=1) >= r.front) | (x.max(axis=1) <= -r.rear) | (y.min(axis=1) >= half) | (y.max(axis=1) <= -half)
        return ~separated

    # --- Ground truth -------------------------------------------------------------------------

    @property
    def t(self) -> float:
        """The world's clock (s): ``t0`` at the start."""
        return self._t

    @property
    def elapsed(self) -> float:
        """Time since the course started (s)."""
        return self._t - self._t0

    @property
    def robot_pose(self) -> Pose2D:
        """True pose of Fm in F0."""
        return Pose2D(self._x, self._y, self._theta)

    @property
    def robot_twist(self) -> Twist:
        """True body twist."""
        return Twist(self._v, self._omega)

    @property
    def pan_angle(self) -> float:
        """True pan angle theta_k(Fm) (rad)."""
        return self._pan

    @property
    def pan_rate(self) -> float:
        """True pan rate (rad/s)."""
        return self._pan_rate

    def _mounted(self, x: float, y: float, theta: float) -> Pose2D:
        """A pose given in Fm expressed in F0 (``robot_pose.compose``, in plain floats)."""
        c, s = math.cos(self._theta), math.sin(self._theta)
        return Pose2D(self._x + (x * c + y * -s), self._y + (x * s + y * c), _wrap(self._theta + theta))

    @property
    def camera_pose(self) -> Pose2D:
        """Pose of Fk in F0: the robot pose, then Pk(Fm), then the pan angle."""
        kx, ky = self.cfg.robot.kinect_fm
        return self._mounted(float(kx), float(ky), self._pan)

    @property
    def laser_pose(self) -> Pose2D:
        """Pose of the laser scanner in F0."""
        return self._mounted(self.cfg.robot.laser_x, self.cfg.robot.laser_y, 0.0)

    @property
    def gaits(self) -> tuple[Gait, ...]:
        """How everyone walks in this world, the target person first."""
        return self._gaits

    def person_ground_path(self) -> FloatArray:
        """The path the target person walks in this world (their marked path with its wander, without the sway)."""
        return self._gaits[0].path

    @property
    def person_position(self) -> FloatArray:
        """Where the target person stands now (on their gait, not necessarily on the marked path)."""
        return np.array(self._people_xy[0])

    def people_positions(self) -> FloatArray:
        """Where everyone stands now, (N, 2): the walkers (the target person first), then the people standing still."""
        return self._people_now().copy()

    @property
    def person_finished(self) -> bool:
        """Whether the target person has reached the end of their path."""
        return self.course.person.finished(self._t - self._t0)

    @property
    def collisions(self) -> int:
        """Collision events so far: each time the robot's footprint comes into contact with something."""
        return self._collisions

    @property
    def in_collision(self) -> bool:
        """Whether the robot's footprint touches an obstacle, a wall or a person now."""
        return bool(self._touching_static) or any(self._touching_people)

    # --- Sensors ----------------------------------------------------------------------------

    def odometry(self) -> Odometry:
        """Dead-reckoned pose (drifting with a per-run bias and white noise) and the measured twist."""
        return Odometry(self._t, Pose2D(*self._odom), self._odom_v, self._odom_omega)

    @property
    def crowd(self) -> Crowd:
        """Everyone's statures, poses and materials, in the order of :meth:`people_positions`."""
        return self._crowd

    def scene(self) -> Scene:
        """What the sensors can see now: the static prisms and everyone's parts where they are."""
        self._people_now()
        return self._scene_now

    def scan(self) -> LaserScan:
        """A scan of the S300 now: only objects covering the scan plane's height are seen."""
        pose = self.laser_pose
        ranges = cast_scan(pose.position, pose.theta, S300_ANGLES, self.cfg.robot.laser_height, self.scene(), S300_RANGE_MAX)
        finite = np.isfinite(ranges)
        noise = self.cfg.sim.laser_noise_m
        if noise > 0:
            ranges[finite] = np.maximum(ranges[finite] + self._laser_rng.normal(0.0, noise, np.count_nonzero(finite)), 0.0)
        ranges[finite] = np.round(ranges[finite] * 100.0) / 100.0  # the S300 reports whole centimetres, as the driver reads them
        ranges[ranges > S300_RANGE_MAX] = np.inf
        ranges.setflags(write=False)
        self._scan_seq += 1
        return LaserScan(self._t, S300_ANGLES, ranges, S300_RANGE_MAX, self._scan_seq)

    def depth_frame(self, stride: int = 1) -> DepthFrame:
        """A Kinect v2 depth frame now, every ``stride``-th pixel, from the camera pitched as configured."""
        s = self.cfg.sim
        depth = render_depth(
            self.camera_pose,
            self.cfg.robot.camera_height,
            KINECT_V2_DEPTH,
            self.scene(),
            stride,
            self._depth_rng,
            depth_noise_m=s.depth_noise_m,
            dropout=s.depth_dropout,
            tilt=self.cfg.robot.camera_tilt,
            **self._artefacts,
        )
        depth.setflags(write=False)
        self._frame_seq += 1
        return DepthFrame(self._t, depth, KINECT_V2_DEPTH.scaled(stride), self._frame_seq, source="sim", decimation=stride)
