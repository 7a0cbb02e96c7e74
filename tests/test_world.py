"""The simulated world: kinematics and limits, determinism, collisions, odometry drift and sensors."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest

from pfd.config import PfdConfig, with_overrides
from pfd.sim_drivers.course import (
    Course,
    Gait,
    course_from_dict,
    load_course,
    walker_reach,
)
from pfd.sim_drivers.people import (
    ARM_RADIUS,
    ARM_SWING,
    CHEST_DEPTH,
    HIP_WIDTH,
    LEG_RADIUS,
    PARTS,
    SHOULDER_WIDTH,
)
from pfd.sim_drivers.world import S300_RANGE_MAX, World

CFG = PfdConfig()
HEIGHT = 1.75


def open_floor(
    robot: tuple[float, float, float] = (0.0, 0.0, 0.0),
    obstacles: tuple[dict[str, Any], ...] = (),
    person_at: float = 8.0,
    start_after: float = 0.0,
) -> Course:
    """A course without walls: the person walks from (person_at, 0) along +x."""
    return course_from_dict(
        {
            "name": "open",
            "obstacle": list(obstacles),
            "person": {"path": [[person_at, 0.0], [person_at + 10.0, 0.0]], "speed": 0.5, "start_after": start_after, "height": HEIGHT},
            "robot": {"pose": list(robot)},
        }
    )


def box(x0: float, y0: float, x1: float, y1: float, height: float) -> dict[str, Any]:
    return {"polygon": [[x0, y0], [x1, y0], [x1, y1], [x0, y1]], "height": height}


def test_acceleration_limits_are_respected() -> None:
    world = World(open_floor(), CFG, 0)
    world.command_base(5.0, 5.0)
    world.step(0.1)
    assert world.robot_twist.v == pytest.approx(CFG.robot.max_accel * 0.1)
    assert world.robot_twist.omega == pytest.approx(CFG.robot.max_alpha * 0.1)
    world.step(2.0)
    assert world.robot_twist == pytest.approx((CFG.robot.max_v, CFG.robot.max_omega))


def test_straight_command_gives_expected_pose() -> None:
    theta = 0.3
    world = World(open_floor(robot=(1.0, 2.0, theta), person_at=20.0), CFG, 0)
    world.command_base(0.5, 0.0)
    world.step(3.0)
    # 0.5 s ramp at 1 m/s^2 (0.125 m), then 2.5 s at 0.5 m/s.
    distance = 0.125 + 2.5 * 0.5
    pose = world.robot_pose
    assert pose.x == pytest.approx(1.0 + distance * math.cos(theta), abs=1e-9)
    assert pose.y == pytest.approx(2.0 + distance * math.sin(theta), abs=1e-9)
    assert pose.theta == pytest.approx(theta, abs=1e-12)


def test_constant_turn_follows_a_circle() -> None:
    world = World(open_floor(person_at=20.0), CFG, 0)
    world.command_base(0.4, 0.8)
    world.step(1.0)  # reach the twist (0.4 s for v, 0.2 s for omega)
    start, r = world.robot_pose, 0.4 / 0.8
    centre = start.apply([0.0, r])
    world.step(2.0)
    end = world.robot_pose
    assert math.hypot(*(end.position - centre)) == pytest.approx(r, abs=1e-9)
    assert end.theta == pytest.approx(start.theta + 1.6, abs=1e-9)


def test_pan_rate_is_limited() -> None:
    world = World(open_floor(), CFG, 0)
    world.command_pan_rate(100.0)
    world.step(0.01)
    assert world.pan_rate == pytest.approx(CFG.pan.max_accel * 0.01)
    world.step(0.5)
    assert world.pan_rate == pytest.approx(CFG.pan.max_rate)


def test_an_external_pan_unit_overrides_the_pan_dynamics() -> None:
    """An emulated pan unit drives the axis: the world extrapolates its angle and ignores pan commands."""
    world = World(open_floor(), CFG, 0)
    world.set_pan_state(0.5, 0.2)
    world.command_pan_rate(-1.0)
    world.step(0.25)
    assert world.pan_angle == pytest.approx(0.55)
    assert world.pan_rate == pytest.approx(0.2)
    assert world.camera_pose.theta == pytest.approx(0.55)


def test_pan_stops_at_its_limit() -> None:
    cfg = with_overrides(CFG, pan={"limit_deg": 90.0})
    world = World(open_floor(), cfg, 0)
    world.command_pan_rate(-10.0)
    world.step(2.0)
    assert world.pan_angle == pytest.approx(-math.pi / 2)
    assert world.pan_rate == 0.0
    world.command_pan_rate(1.0)
    world.step(0.5)
    assert -math.pi / 2 < world.pan_angle < 0


@pytest.mark.parametrize("target", [1.0, -0.3, 0.01, 3.0])
def test_pan_moves_to_an_angle_without_overshoot(target: float) -> None:
    world = World(open_floor(), CFG, 0)
    world.command_pan_angle(target)
    angles = []
    for _ in range(300):
        world.step(0.01)
        angles.append(world.pan_angle)
    assert np.max(np.array(angles) * np.sign(target)) <= abs(target) + 1e-9
    assert world.pan_angle == target and world.pan_rate == 0.0
    world.reset_pan()
    assert (world.pan_angle, world.pan_rate) == (0.0, 0.0)


def run(world: World, seconds: float, v: float, omega: float) -> None:
    world.command_base(v, omega)
    world.step(seconds)


def test_same_seed_is_deterministic() -> None:
    course = load_course("short")
    worlds = [World(course, CFG, 7) for _ in range(2)]
    for w in worlds:
        run(w, 2.0, 0.5, 0.2)
    a, b = worlds
    assert a.odometry() == b.odometry()
    np.testing.assert_array_equal(a.scan().ranges, b.scan().ranges)
    np.testing.assert_array_equal(a.depth_frame(2).depth_m, b.depth_frame(2).depth_m)


def test_different_seeds_give_different_noise() -> None:
    course = load_course("short")
    a, b = World(course, CFG, 1), World(course, CFG, 2)
    for w in (a, b):
        run(w, 2.0, 0.5, 0.2)
    assert a.robot_pose == b.robot_pose
    assert a.odometry().pose != b.odometry().pose
    assert not np.array_equal(a.scan().ranges, b.scan().ranges)
    assert not np.array_equal(a.depth_frame(2).depth_m, b.depth_frame(2).depth_m, equal_nan=True)


def test_odometry_drifts_but_stays_close() -> None:
    world = World(open_floor(person_at=30.0), CFG, 3)
    odom0 = world.odometry()
    assert odom0.pose == world.robot_pose and odom0.t == 0.0
    run(world, 4.0, 0.8, 0.0)
    run(world, 3.0, 0.5, 0.5)
    odom = world.odometry()
    truth = world.robot_pose
    error = math.hypot(odom.pose.x - truth.x, odom.pose.y - truth.y)
    assert 0.0 < error < 0.15
    assert odom.v == pytest.approx(0.5, rel=0.1) and odom.t == world.t


def test_odometry_noise_is_one_draw_per_physics_step() -> None:
    """The measured twist: the true one times (1 + per-run bias + white noise), from the odometry stream."""
    world = World(open_floor(person_at=30.0), CFG, 11)
    rng = np.random.default_rng(np.random.SeedSequence(11).spawn(3)[0])
    bias_v, bias_w = rng.normal(0.0, CFG.sim.odom_noise_v), rng.normal(0.0, CFG.sim.odom_noise_omega)
    world.command_base(0.7, -0.6)
    for i in range(900):  # several batches of pre-drawn noise
        world.step(1 / 120)
        noise_v, noise_w = rng.standard_normal(2)
        if i < 120:
            continue  # still accelerating: the measured twist is the step's mean
        v, w = world.robot_twist
        odom = world.odometry()
        assert odom.v == v * (1.0 + bias_v + CFG.sim.odom_noise_v * noise_v)
        assert odom.omega == w * (1.0 + bias_w + CFG.sim.odom_noise_omega * noise_w)


def test_collision_with_a_box_counts_events_not_steps() -> None:
    world = World(open_floor(obstacles=[box(1.5, -0.5, 2.0, 0.5, 0.5)]), CFG, 0)
    run(world, 3.0, 0.5, 0.0)  # front of the footprint reaches 1.625 m
    assert world.in_collision and world.collisions == 1
    run(world, 1.0, 0.0, 0.0)
    assert world.in_collision and world.collisions == 1
    run(world, 3.0, -0.5, 0.0)
    assert not world.in_collision
    run(world, 4.0, 0.5, 0.0)
    assert world.collisions == 2


def test_collision_with_a_person() -> None:
    world = World(open_floor(person_at=2.0, start_after=100.0), CFG, 0)
    run(world, 1.0, 0.5, 0.0)
    assert world.collisions == 0
    run(world, 3.0, 0.5, 0.0)
    assert world.collisions == 1


def reference_contacts(world: World) -> tuple[set[int], set[int]]:
    """Brute force: the footprints and people the robot's footprint rectangle overlaps now (separating axes)."""
    r = world.cfg.robot
    pose = world.robot_pose
    corners = pose.apply([[r.front, r.width / 2], [-r.rear, r.width / 2], [-r.rear, -r.width / 2], [r.front, -r.width / 2]])
    here = np.array([pose.x, pose.y])
    reach = float(np.max(np.hypot(*(corners - here).T)))  # no shape farther than this from Pm can touch the robot
    statics = set()
    for i, (_, poly, _) in enumerate(world.course.footprints()):
        if np.min(np.hypot(*(poly - here).T)) > reach + np.max(np.hypot(*(poly - poly.mean(axis=0)).T)) * 2:
            continue  # every vertex, and so the whole polygon, is out of reach
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.column_stack([edges[:, 1], -edges[:, 0]])  # outward for counter-clockwise polygons
        apart = any((corners @ n).min() >= n @ p for n, p in zip(normals, poly))
        x, y = pose.inverse_apply(poly).T
        apart |= x.min() >= r.front or x.max() <= -r.rear or y.min() >= r.width / 2 or y.max() <= -r.width / 2
        if not apart:
            statics.add(i)
    # People: the footprint parts (legs, torso, hanging arms), each ellipse's outline sampled finely, inside the
    # rectangle; or a rectangle corner inside the ellipse, or the ellipse's centre inside the rectangle.
    people = set()
    parts = world.scene().parts
    angle = np.linspace(0.0, 2 * np.pi, 4096, endpoint=False)
    for i in np.flatnonzero(world.crowd.footprint):
        if math.hypot(parts.cx[i] - pose.x, parts.cy[i] - pose.y) > reach + max(parts.a[i], parts.b[i]):
            continue  # the whole ellipse is out of reach
        u, v = np.array([parts.ux[i], parts.uy[i]]), np.array([-parts.uy[i], parts.ux[i]])
        centre = np.array([parts.cx[i], parts.cy[i]])
        outline = centre + parts.a[i] * np.cos(angle)[:, None] * u + parts.b[i] * np.sin(angle)[:, None] * v
        x, y = pose.inverse_apply(np.vstack([outline, centre])).T
        inside = (-r.rear < x) & (x < r.front) & (np.abs(y) < r.width / 2)
        q = corners - centre
        corner_in = ((q @ u) / parts.a[i]) ** 2 + ((q @ v) / parts.b[i]) ** 2 < 1.0
        if inside.any() or corner_in.any():
            people.add(int(i) // PARTS)
    return statics, people


def test_collisions_match_brute_force_every_step() -> None:
    """A random drive through clutter: contact state and event count agree with an exhaustive test each step."""
    obstacles = [box(x, y, x + 0.4, y + 0.3, 0.5) for x in (1.0, 2.2, 3.4) for y in (-1.6, -0.4, 0.8)]
    course = course_from_dict(
        {
            "name": "clutter",
            "obstacle": obstacles
            + [{"polygon": [[5.0, -0.2], [5.3, 0.0], [5.2, 0.4], [4.8, 0.4], [4.7, 0.0]], "height": 0.7}],
            "wall": [{"points": [[-1.5, -2.5], [6.5, -2.5], [6.5, 2.5], [-1.5, 2.5], [-1.5, -2.5]]}],
            "person": {"path": [[-1.0, 2.0], [2.0, 2.0], [6.0, 2.0]], "speed": 0.4},
            "bystander": [{"path": [[-1.0, 0.35], [4.2, 0.35], [-1.0, 0.36]], "speed": 0.5}],
            "robot": {"pose": [-0.5, 0.0, 0.0]},
        }
    )
    world = World(course, CFG, 0)
    rng = np.random.default_rng(5)
    events, before, contacts, people = 0, (set(), set()), 0, 0
    for i in range(3000):
        if i % 30 == 0:  # wander, drawn back toward the middle of the clutter
            pose = world.robot_pose
            towards = math.atan2(-pose.y, 2.5 - pose.x) - pose.theta
            world.command_base(rng.uniform(0.2, 1.0), 3.0 * math.sin(towards) + rng.uniform(-2.0, 2.0))
        world.step(1 / 120)
        now = reference_contacts(world)
        events += len(now[0] - before[0]) + len(now[1] - before[1])
        contacts += bool(now[0] or now[1])
        people += bool(now[1])
        assert world.in_collision == bool(now[0] or now[1]), f"step {i}"
        assert world.collisions == events, f"step {i}"
        before = now
    assert events >= 5 and 300 < contacts < 2700 and people > 0  # the drive bumps into things and people, and gets free again


def on_the_marks(course: Course) -> Course:
    """The course with everyone walking exactly their marked paths (no wander, no sway)."""
    calm = [dataclasses.replace(w, wander=0.0, sway=0.0) for w in course.walkers]
    return dataclasses.replace(course, person=calm[0], bystanders=tuple(calm[1:]))


def test_people_walk_their_paths() -> None:
    course = on_the_marks(load_course("corridor"))
    world = World(course, CFG, 0)
    np.testing.assert_allclose(world.person_position, course.person.path[0])
    world.step(4.5)  # standing still for start_after, then 2 s at 1.1 m/s
    np.testing.assert_allclose(world.person_position, [1.1 * (4.5 - course.person.start_after), 0.0], atol=1e-9)
    people = world.people_positions()
    assert people.shape == (2, 2)
    np.testing.assert_allclose(people[1], course.bystanders[0].position(4.5))
    assert not world.person_finished
    world.step(course.person.end_time - 4.5 + 0.1)
    assert world.person_finished


def test_people_walk_their_gaits() -> None:
    course = load_course("corridor")
    world = World(course, CFG, 0)
    assert [g.walker for g in world.gaits] == list(course.walkers)
    np.testing.assert_array_equal(world.person_position, course.person.path[0])  # starting on the marks
    off = []
    for _ in range(30):
        world.step(0.5)
        np.testing.assert_array_equal(world.person_position, world.gaits[0].position(world.t))
        np.testing.assert_array_equal(world.people_positions(), [g.position(world.t) for g in world.gaits])
        for p, w in zip(world.people_positions(), course.walkers):
            off.append(math.hypot(*(p - w.position(world.t))))
            assert off[-1] <= walker_reach(w) + 1e-9
    assert max(off) > 0.02  # not on the marks
    assert world.person_finished == course.person.finished(world.t)
    world.step(course.person.end_time - world.t + 0.1)
    np.testing.assert_array_equal(world.person_position, course.person.path[-1])  # stopping on the marks
    ground = world.person_ground_path()
    np.testing.assert_array_equal(ground, world.gaits[0].path)
    assert ground.shape[1] == 2 and len(ground) > course.person.length / 0.03


def test_walks_are_seeded_from_their_own_stream() -> None:
    course = load_course("corridor")
    a, b, c = World(course, CFG, 4), World(course, CFG, 4), World(course, CFG, 5)
    walk_seed = np.random.SeedSequence(4).spawn(4)[3]
    for gait, walker, seed in zip(a.gaits, course.walkers, walk_seed.spawn(len(course.walkers))):
        np.testing.assert_array_equal(gait.path, Gait(walker, np.random.default_rng(seed)).path)
    for g, h, k in zip(a.gaits, b.gaits, c.gaits):
        np.testing.assert_array_equal(g.path, h.path)
        np.testing.assert_array_equal(g.sway_offset, h.sway_offset)
        assert np.abs(g.path - k.path).max() > 0.02
    np.testing.assert_array_equal(a.gaits[0].wander_offset, b.gaits[0].wander_offset)
    assert not np.array_equal(a.gaits[0].wander_offset, a.gaits[1].wander_offset[: len(a.gaits[0].wander_offset)])
    # The walks do not take from the robot's noise streams: odometry is the same as with people on the marks.
    calm = World(on_the_marks(course), CFG, 4)
    for w in (a, calm):
        run(w, 3.0, 0.5, 0.2)
    assert a.odometry() == calm.odometry()
    assert a.person_position.tolist() != calm.person_position.tolist()


def test_collisions_use_where_people_really_walk() -> None:
    """A robot standing 0.55 m beside a marked path: only a wandering person can bump into it."""
    course = course_from_dict(
        {
            "name": "beside",
            "person": {"path": [[10.0, 0.0], [20.0, 0.0]], "speed": 0.5, "wander": 0.3, "height": HEIGHT},
            "robot": {"pose": [15.0, -0.55, 0.0]},
        }
    )
    reach = CFG.robot.width / 2 + SHOULDER_WIDTH / 2 * HEIGHT  # the hanging arm's outer side
    alongside = min(CFG.robot.front, CFG.robot.rear) - (ARM_SWING + ARM_RADIUS) * HEIGHT  # the whole arm beside the robot
    hit = 0
    for seed in range(6):
        world = World(course, CFG, seed)
        world.step(8.0)
        touching = []
        for _ in range(6 * 60):
            world.step(1 / 60)
            x, y = world.person_position
            touching.append(world.in_collision)
            assert world.in_collision == bool(reference_contacts(world)[1])
            if abs(x - 15.0) < alongside:
                assert world.in_collision == (y + 0.55 < reach)
        hit += any(touching)
        assert world.collisions == sum(1 for now, before in zip(touching, [False, *touching]) if now and not before)
    assert 0 < hit < 6
    calm = World(on_the_marks(course), CFG, 0)
    calm.step(14.0)
    assert calm.collisions == 0


def test_scan_sees_what_covers_its_plane() -> None:
    obstacles = [box(3.0, -0.5, 3.5, 0.5, 1.0), box(1.0, 1.0, 1.5, 2.0, 0.2)]
    cfg = with_overrides(CFG, sim={"laser_noise_m": 0.0})
    world = World(open_floor(obstacles=obstacles, person_at=8.0), cfg, 0)
    scan = world.scan()
    assert len(scan.angles) == 541 and scan.range_max == S300_RANGE_MAX
    assert scan.angles[0] == pytest.approx(-3 * math.pi / 4) and scan.angles[-1] == pytest.approx(3 * math.pi / 4)
    ahead = int(np.argmin(np.abs(scan.angles)))
    assert scan.ranges[ahead] == pytest.approx(3.0 - CFG.robot.laser_x)
    low = np.abs(scan.angles - math.atan2(1.5, 1.25 - CFG.robot.laser_x)) < 0.05
    assert np.isinf(scan.ranges[low]).all()  # the 0.2 m box is under the scan plane
    assert np.isinf(scan.ranges[0])  # nothing behind the robot


def test_scan_sees_people_and_has_noise() -> None:
    world = World(open_floor(person_at=2.0), CFG, 0)
    scan = world.scan()
    # Standing, facing along +x: the legs side by side, the beams between them see past.
    lateral, radius = (HIP_WIDTH / 2 - LEG_RADIUS) * HEIGHT, LEG_RADIUS * HEIGHT
    ahead = int(np.argmin(np.abs(scan.angles)))
    assert np.isinf(scan.ranges[ahead])
    for side in (1.0, -1.0):
        at_leg = int(np.argmin(np.abs(scan.angles - side * math.atan2(lateral, 2.0 - CFG.robot.laser_x))))
        expected = math.hypot(2.0 - CFG.robot.laser_x, lateral) - radius  # within 1 mm for a beam off the leg's centre
        assert scan.ranges[at_leg] == pytest.approx(expected, abs=5 * CFG.sim.laser_noise_m + 1e-3)
        assert scan.ranges[at_leg] != pytest.approx(expected, abs=1e-9)


def test_depth_frame_from_the_camera_on_the_pan_axis() -> None:
    cfg = with_overrides(CFG, sim={"depth_noise_m": 0.0, "depth_dropout": 0.0})
    world = World(open_floor(person_at=2.0, start_after=100.0), cfg, 0, flying_pixels=0.0)
    world.step(0.5)
    frame = world.depth_frame(2)
    assert frame.depth_m.shape == (212, 256) and frame.intrinsics.width == 256
    assert frame.t == world.t and frame.sequence == 1
    centre = frame.depth_m[112, 128]  # the back of the torso, about 1.2 m up
    assert centre == pytest.approx(2.0 - CFG.robot.kinect_x - CHEST_DEPTH / 2 * HEIGHT, abs=0.01)

    world.command_pan_angle(math.pi / 2)
    world.step(2.0)
    assert world.camera_pose.theta == pytest.approx(math.pi / 2)
    assert np.isnan(world.depth_frame(2).depth_m[90, 128])  # looking left, at nothing
