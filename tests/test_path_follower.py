"""Morin-Samson path follower (equation 1), distance keeping and recovery, in closed loop."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from pfd.config import FollowerConfig, RobotConfig
from pfd.control.path_follower import (
    FollowerCommand,
    PathFollower,
    clamp_twist,
    morin_samson,
)
from pfd.errors import ConfigError
from pfd.geometry import Pose2D, resample_polyline

CFG = FollowerConfig()
ROBOT = RobotConfig()


def move(pose: Pose2D, v: float, omega: float, dt: float) -> Pose2D:
    """Exact unicycle motion over dt at constant (v, omega)."""
    th = pose.theta
    if abs(omega) < 1e-12:
        return Pose2D(pose.x + v * math.cos(th) * dt, pose.y + v * math.sin(th) * dt, th)
    th1 = th + omega * dt
    r = v / omega
    return Pose2D(pose.x + r * (math.sin(th1) - math.sin(th)), pose.y - r * (math.cos(th1) - math.cos(th)), th1)


def run(
    follower: PathFollower,
    pose: Pose2D,
    seconds: float,
    dt: float = 0.01,
    beyond_end: Callable[[Pose2D], float | None] = lambda _: None,
) -> tuple[list[FollowerCommand], list[Pose2D]]:
    commands, poses = [], [pose]
    for k in range(int(round(seconds / dt))):
        cmd = follower.step(k * dt, pose, beyond_end(pose))
        pose = move(pose, cmd.v, cmd.omega, dt)
        commands.append(cmd)
        poses.append(pose)
    return commands, poses


def line(x0: float, x1: float) -> np.ndarray:
    return resample_polyline([[x0, 0.0], [x1, 0.0]], 0.02)


def circle(radius: float, turns: float) -> np.ndarray:
    phi = np.arange(0.0, 2.0 * math.pi * turns, 0.02 / radius)
    return np.column_stack([radius * np.sin(phi), radius * (1.0 - np.cos(phi))])  # starts at 0, heading +x


# --- The law ---------------------------------------------------------------------------------


def test_law_reduces_to_equation_1_for_l2_zero() -> None:
    for d, th in [(0.3, 0.2), (-0.1, -0.5), (0.0, 0.9)]:
        assert morin_samson(0.5, d, th, 20.0, 0.15) == pytest.approx(-0.5 * (math.tan(th) / 0.15 + 20.0 * d))


@pytest.mark.parametrize("l2", [0.0, 0.04, -0.06])
def test_law_gives_exponential_lateral_dynamics(l2: float) -> None:
    """On the x axis d is the y of P: one tiny motion step must give d' = -k0 l1 u1 cos(theta_e) d."""
    u1, k0, l1, dt = 0.5, 20.0, 0.15, 1e-7
    for d, th in [(0.2, 0.3), (-0.3, -0.4), (0.05, -0.6)]:
        pose = Pose2D(1.0, d - l1 * math.sin(th) - l2 * math.cos(th), th)  # P at height d
        u2 = morin_samson(u1, d, th, k0, l1, l2)
        after = move(pose, u1, u2, dt)
        p_after = after.apply([l1, l2])
        assert (p_after[1] - d) / dt == pytest.approx(-k0 * l1 * u1 * math.cos(th) * d, rel=1e-5)


def test_clamp_preserves_curvature() -> None:
    v, w = clamp_twist(0.5, 5.0, 1.0, 2.0)
    assert (v, w) == pytest.approx((0.2, 2.0))
    v, w = clamp_twist(1.5, -0.3, 1.0, 2.0)
    assert (v, w) == pytest.approx((1.0, -0.2))
    v, w = clamp_twist(3.0, 3.0, 1.0, 2.0)
    assert (v, w) == pytest.approx((1.0, 1.0))
    assert clamp_twist(0.0, -5.0, 1.0, 2.0) == (0.0, -2.0)


def test_control_point_too_far_sideways_is_refused() -> None:
    with pytest.raises(ConfigError, match="l2"):
        PathFollower(FollowerConfig(l2=0.3), ROBOT)


# --- Closed loop -----------------------------------------------------------------------------


@pytest.mark.parametrize("heading_deg", [30.0, -30.0])
def test_converges_onto_a_straight_line(heading_deg: float) -> None:
    f = PathFollower(CFG, ROBOT)
    f.extend(line(-1.0, 20.0))
    commands, _ = run(f, Pose2D(0.0, 0.5, math.radians(heading_deg)), seconds=12.0)
    d = np.abs([c.d for c in commands])
    assert all(c.mode == "follow" for c in commands)
    assert d[-200:].max() < 0.01
    assert d[-1] < 1e-4
    # Exponential: while 1e-4 < |d| < 0.05 it shrinks at least as fast as exp(-1.2 t)
    # (the law's rate is k0 l1 u1 cos(theta_e) = 1.5 cos(theta_e) per second).
    band = np.flatnonzero((d < 0.05) & (d > 1e-4))
    k0, k1 = band[0], band[-1]
    rate = math.log(d[k0] / d[k1]) / ((k1 - k0) * 0.01)
    assert rate > 1.2
    assert np.all(np.diff(d[k0:k1]) <= 1e-12)


def test_converges_with_a_lateral_control_point() -> None:
    cfg = FollowerConfig(l2=0.05)
    f = PathFollower(cfg, ROBOT)
    f.extend(line(-1.0, 20.0))
    commands, poses = run(f, Pose2D(0.0, 0.3, 0.2), seconds=10.0)
    assert abs(commands[-1].d) < 1e-3
    assert poses[-1].y == pytest.approx(-0.05, abs=2e-3)  # P is on the line, Pm is l2 to its right


def test_follows_a_circle_that_overlaps_itself() -> None:
    f = PathFollower(CFG, ROBOT)
    path = circle(2.0, 1.5)  # the second half lies on top of the first
    f.extend(path)
    commands, _ = run(f, Pose2D(0.0, 0.0, 0.0), seconds=0.9 * f.length / CFG.u1, dt=1.0 / 30.0)
    assert all(c.mode == "follow" for c in commands)
    steady = np.abs([c.d for c in commands[90:]])
    assert steady.max() < 0.02
    remaining = np.array([c.remaining for c in commands])
    assert np.all(np.diff(remaining) <= 1e-9)  # progress is monotonic: no jump to the other lap
    assert remaining[-1] < 0.2 * f.length


def test_recovery_when_facing_backwards() -> None:
    f = PathFollower(CFG, ROBOT)
    f.extend(line(0.0, 6.0))
    commands, poses = run(f, Pose2D(1.0, 0.05, math.pi), seconds=16.0, dt=1.0 / 30.0)
    assert commands[0].mode == "recovery" and commands[0].v == 0.0
    modes = [c.mode for c in commands]
    first_follow = modes.index("follow")
    assert set(modes[:first_follow]) == {"recovery"}
    # It turned in place before driving: no forward speed while the heading error was large.
    assert all(c.v == 0.0 for c in commands[:first_follow] if abs(c.theta_e) > math.radians(90))
    assert "recovery" not in modes[first_follow:]
    assert abs(commands[-1].d) < 0.01
    assert modes[-1] == "done"
    assert poses[-1].x == pytest.approx(6.0 - CFG.l1, abs=0.02)


def test_recovery_drives_to_the_last_point_when_far_off_the_path() -> None:
    f = PathFollower(CFG, ROBOT)
    f.extend(line(0.0, 3.0))
    commands, poses = run(f, Pose2D(1.0, -1.5, -math.pi / 2), seconds=20.0, dt=1.0 / 30.0)
    assert commands[0].mode == "recovery"
    assert commands[-1].mode == "done"
    p = f.control_point(poses[-1])
    assert np.hypot(p[0] - 3.0, p[1]) <= CFG.recovery_tolerance + 0.01


def test_keeps_the_follow_distance_without_overshoot() -> None:
    f = PathFollower(CFG, ROBOT)
    f.extend(line(0.0, 8.0))
    person = np.array([8.0, 0.0])

    def beyond_end(pose: Pose2D) -> float:
        return float(np.hypot(*(person - f.path[-1])))

    commands, poses = run(f, Pose2D(0.0, 0.0, 0.0), seconds=30.0, dt=1.0 / 30.0, beyond_end=beyond_end)
    gaps = np.array([c.gap for c in commands])  # the path distance from Pm to the person at each step
    assert gaps[0] == pytest.approx(8.0)
    v = np.array([c.v for c in commands])
    assert gaps.min() >= CFG.follow_distance - 1e-3
    assert gaps[-1] == pytest.approx(CFG.follow_distance, abs=0.01)
    assert v[-1] == 0.0
    # One smooth deceleration: once the speed starts dropping it never rises again (no stop-and-go).
    first_drop = int(np.flatnonzero(v < CFG.u1 - 1e-9)[0])
    assert np.all(np.diff(v[first_drop:]) <= 1e-12)
    assert commands[-1].mode == "hold"  # stopped for the person, not at the end of the buffer


def test_stops_at_the_end_of_the_buffer_and_resumes_with_new_points() -> None:
    f = PathFollower(CFG, ROBOT)
    f.extend(line(0.0, 3.0))
    commands, poses = run(f, Pose2D(0.0, 0.0, 0.0), seconds=15.0, dt=1.0 / 30.0)
    assert commands[-1].mode == "done" and commands[-1].v == 0.0 and commands[-1].omega == 0.0
    assert f.control_point(poses[-1])[0] <= 3.0 + 1e-6  # never past the end
    assert f.control_point(poses[-1])[0] == pytest.approx(3.0, abs=0.011)
    f.extend(line(3.0, 5.0)[1:])
    cmd = f.step(100.0, poses[-1], None)
    assert cmd.mode == "follow" and cmd.v > 0.0


def test_saturated_turn_rate_keeps_the_laws_curvature() -> None:
    f = PathFollower(CFG, ROBOT)
    f.extend(line(-1.0, 20.0))
    pose = Pose2D(0.0, 0.4, 0.0)
    cmd = f.step(0.0, pose, None)
    u2 = morin_samson(CFG.u1, cmd.d, cmd.theta_e, CFG.k0, CFG.l1)
    assert abs(u2) > ROBOT.max_omega
    assert abs(cmd.omega) == pytest.approx(ROBOT.max_omega)
    assert cmd.omega / cmd.v == pytest.approx(u2 / CFG.u1)


def test_slowing_down_scales_the_turn_rate_with_the_speed() -> None:
    f = PathFollower(CFG, ROBOT)
    f.extend(line(-1.0, 1.0))
    pose = Pose2D(0.0, 0.02, 0.05)
    fast = f.step(0.0, pose, None)
    slow = f.step(1.0, pose, 0.05)  # the person 5 cm past the buffer's end: 1.05 m from Pm
    assert slow.v < fast.v
    assert slow.omega / slow.v == pytest.approx(fast.omega / fast.v)


def test_idle_without_a_path_and_remaining_length_before_the_start() -> None:
    f = PathFollower(CFG, ROBOT)
    assert f.step(0.0, Pose2D(), None) == FollowerCommand(0.0, 0.0, "idle", 0.0, 0.0, 0.0)
    f.extend([[1.0, 0.0]])
    assert f.step(0.1, Pose2D(), None).mode == "idle"
    f.extend([[1.0, 0.0], [3.0, 0.0]])  # the repeated point is dropped
    assert len(f.path) == 2
    # Behind the start, the distance to the start counts: P is at x = l1, 1 - l1 before the start.
    assert f.remaining_length(Pose2D()) == pytest.approx(2.0 + 1.0 - CFG.l1)
    cmd = f.step(0.2, Pose2D(0.0, 0.1, 0.0), None)
    assert cmd.mode == "follow" and cmd.d == pytest.approx(0.1)


def test_replace_restarts_progress() -> None:
    f = PathFollower(CFG, ROBOT)
    f.extend(line(0.0, 3.0))
    run(f, Pose2D(0.0, 0.0, 0.0), seconds=4.0)
    f.replace(resample_polyline([[2.0, 0.0], [2.0, 3.0]], 0.02))
    assert f.length == pytest.approx(3.0)
    assert f.remaining_length(Pose2D(2.0, -0.15, math.pi / 2)) == pytest.approx(3.0)


def test_truncate_drops_the_buffer_beyond_an_arc_length_but_never_behind_progress() -> None:
    f = PathFollower(CFG, ROBOT)
    f.extend(line(0.0, 3.0))
    f.truncate(1.234)
    assert f.length == pytest.approx(1.234)
    assert f.end_point == pytest.approx([1.234, 0.0])
    f.extend([[1.234, 1.0]])  # what comes next joins where the buffer was cut
    assert f.length == pytest.approx(2.234)
    run(f, Pose2D(0.0, 0.0, 0.0), seconds=1.5)
    reached = f.progress
    assert reached > 0.3
    f.truncate(0.1)  # behind P: cut where P is, not behind it
    assert f.length == pytest.approx(reached)
    f.truncate(5.0)  # beyond the end: nothing to drop
    assert f.length == pytest.approx(reached)


def test_long_run_keeps_a_bounded_buffer_and_still_follows() -> None:
    """Points fed 2 cm at a time over 60 m: consumed ones are dropped, tracking is unaffected."""
    follower = PathFollower(FollowerConfig(), RobotConfig())
    pose, dt = Pose2D(0.0, 0.3, 0.0), 1.0 / 30.0
    fed = 0.0
    sizes = []
    for _ in range(int(130 / dt)):
        while fed < min(pose.x + 3.0, 60.0):
            follower.extend([[fed, 0.0], [fed + 0.02, 0.0]])
            fed += 0.04
        cmd = follower.step(_ * dt, pose, None)
        pose = move(pose, cmd.v, cmd.omega, dt)
        sizes.append(len(follower.path))
    assert pose.x > 59.0 and abs(pose.y) < 0.01
    assert max(sizes) < 1000  # 60 m of 2 cm points would be 3000


def test_holds_at_the_follow_distance_until_the_person_walks_on() -> None:
    """No creeping after estimate noise: stopped at the follow distance, it resumes only 5 cm beyond it."""
    f = PathFollower(CFG, ROBOT)
    f.extend(line(0.0, 8.0))
    person = np.array([8.0, 0.0])
    commands, poses = run(f, Pose2D(0.0, 0.0, 0.0), seconds=25.0, dt=1.0 / 30.0, beyond_end=lambda _: float(np.hypot(*(person - f.path[-1]))))
    assert commands[-1].mode == "hold" and commands[-1].gap == pytest.approx(CFG.follow_distance, abs=0.006)
    pose, t = poses[-1], 25.0
    for wobble in (0.01, 0.03, 0.045):  # the person's estimate moves by less than the resume margin
        cmd = f.step(t, pose, wobble)
        t += 1.0 / 30.0
        assert cmd.v == 0.0 and cmd.mode == "hold"
    assert f.step(t, pose, 0.06).v > 0.0  # the person walked on


# --- Speed from the gap, and turns ---------------------------------------------------------------


def test_the_gap_controller_closes_a_3_m_gap_on_a_standing_person_without_overshoot() -> None:
    f = PathFollower(CFG, ROBOT)
    f.extend(line(0.0, 3.0))
    person = np.array([3.0, 0.0])
    commands, poses = run(f, Pose2D(0.0, 0.0, 0.0), seconds=12.0, dt=1.0 / 30.0, beyond_end=lambda _: float(np.hypot(*(person - f.path[-1]))))
    gaps = np.array([c.gap for c in commands])
    v = np.array([c.v for c in commands])
    assert v.max() > CFG.u1 + 0.2  # it hurries up to close the gap, beyond the nominal speed ...
    assert v.max() <= ROBOT.max_v + 1e-9  # ... within the base's limit
    assert gaps.min() >= CFG.follow_distance - 1e-3  # never closer than the follow distance
    assert gaps[-1] == pytest.approx(CFG.follow_distance, abs=0.01) and commands[-1].mode == "hold"
    peak = int(np.argmax(v))
    assert np.all(np.diff(v[peak:]) <= 1e-12)  # then one smooth deceleration, no stop-and-go


def test_a_person_walking_faster_than_u1_is_followed_at_their_speed_and_the_cruise_gap() -> None:
    """At 0.8 m/s (above u1 = 0.5, within max_v) from 2.5 m ahead, the gap settles at follow_distance +
    time_gap * speed and the robot walks at the person's speed."""
    f = PathFollower(CFG, ROBOT)
    f.extend(line(0.0, 40.0))
    speed, dt = 0.8, 1.0 / 30.0
    pose, gaps, v = Pose2D(0.0, 0.0, 0.0), [], []
    for k in range(int(20.0 / dt)):
        person_x = 2.5 + speed * k * dt
        cmd = f.step(k * dt, pose, person_x - 40.0, speed)  # the person before the buffer's end: negative
        gaps.append(cmd.gap)
        v.append(cmd.v)
        pose = move(pose, cmd.v, cmd.omega, dt)
    gaps, v = np.array(gaps), np.array(v)
    cruise = CFG.follow_distance + CFG.time_gap_s * speed
    settled = slice(int(12.0 / dt), None)
    assert np.abs(v[settled] - speed).max() < 0.02
    assert np.abs(gaps[settled] - cruise).max() < 0.03
    assert np.all(gaps >= CFG.follow_distance - 1e-3)


def test_the_speed_is_limited_on_a_turn_of_0_5_m_radius() -> None:
    """Straight, a quarter turn of 0.5 m radius, straight: at most sqrt(a_lat * r) on the turn, full speed
    before it, and the turn reached already slowed (at ``decel``)."""
    r = 0.5
    phi = np.linspace(0.0, math.pi / 2, 40)
    turn = np.column_stack([4.0 + r * np.sin(phi), r * (1.0 - np.cos(phi))])
    path = resample_polyline(np.vstack([[[0.0, 0.0]], turn, [[4.5, 5.0]]]), 0.02)
    f = PathFollower(CFG, ROBOT)
    f.extend(path)
    commands, poses = run(f, Pose2D(0.0, 0.0, 0.0), seconds=12.0, dt=1.0 / 30.0, beyond_end=lambda _: 30.0)
    x = np.array([p.x for p in poses[:-1]])
    y = np.array([p.y for p in poses[:-1]])
    v = np.array([c.v for c in commands])
    on_turn = (x > 4.05) & (y < 0.45)
    limit = math.sqrt(CFG.max_lateral_accel * r)
    assert on_turn.sum() > 10 and v[on_turn].max() <= limit * 1.1
    assert v[(x > 0.5) & (x < 2.0)].min() == pytest.approx(ROBOT.max_v)  # full speed on the straight
    approach = (x > 2.0) & (x < 4.0)
    assert np.all(np.diff(v[approach]) <= 1e-9)  # slowing before the turn, never braking harder than decel
    assert np.all(-np.diff(v[approach]) <= CFG.decel / 30.0 + 0.02)
    assert max(abs(c.d) for c in commands[50:]) < 0.05  # and still on the path


def test_a_speed_limit_at_which_equation_1_would_be_unstable_is_refused() -> None:
    with pytest.raises(ConfigError, match="robot.max_v"):
        PathFollower(CFG, RobotConfig(max_v=5.0), rate_hz=30.0)
    PathFollower(CFG, RobotConfig(max_v=1.5), rate_hz=30.0)


def test_a_winding_buffer_does_not_take_the_robot_closer_than_the_follow_distance() -> None:
    """The buffer runs 3 m ahead, loops back and ends 1.5 m in front of the robot, where the person stands:
    along the buffer the gap is over 5 m, but the robot stops 1 m from the person, not on the buffer's length."""
    out = line(0.0, 3.0)
    back = np.column_stack([np.linspace(3.0, 1.6, 71), np.linspace(0.0, 0.5, 71)])[1:]
    f = PathFollower(CFG, ROBOT)
    f.extend(np.vstack([out, back]))
    person = np.array([1.65, 0.5])
    commands, poses = run(f, Pose2D(0.0, 0.0, 0.0), seconds=10.0, dt=1.0 / 30.0, beyond_end=lambda _: float(np.hypot(*(person - f.path[-1]))))
    # (run() passes no position: here the same walk with it)
    f = PathFollower(CFG, ROBOT)
    f.extend(np.vstack([out, back]))
    pose, dt = Pose2D(0.0, 0.0, 0.0), 1.0 / 30.0
    nearest = np.inf
    for k in range(300):
        cmd = f.step(k * dt, pose, float(np.hypot(*(person - f.path[-1]))), 0.0, person)
        pose = move(pose, cmd.v, cmd.omega, dt)
        nearest = min(nearest, float(np.hypot(*(person - pose.position))))
    assert nearest >= CFG.follow_distance - 0.01
    assert cmd.mode == "hold" and cmd.gap == pytest.approx(CFG.follow_distance, abs=0.02)
    assert min(float(np.hypot(*(person - p.position))) for p in poses) < CFG.follow_distance - 0.2  # without it: too close
