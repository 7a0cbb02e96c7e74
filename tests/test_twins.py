"""Device twins over the simulated world and the bench that clocks them."""

from __future__ import annotations

import asyncio
import math
import time

import numpy as np
import pytest

from pfd.config import PfdConfig
from pfd.drivers.interfaces import DepthCamera, LaserScanner, MobileBase, PanUnit
from pfd.sim_drivers.course import load_course
from pfd.sim_drivers.twins import SimBench
from pfd.sim_drivers.world import World

CFG = PfdConfig()


@pytest.fixture
def bench() -> SimBench:
    return SimBench(World(load_course("short"), CFG, 0), CFG)


def test_twins_implement_the_interfaces(bench: SimBench) -> None:
    assert isinstance(bench.pan, PanUnit)
    assert isinstance(bench.laser, LaserScanner)
    assert isinstance(bench.camera, DepthCamera)
    assert isinstance(bench.base, MobileBase)
    assert bench.camera.stride == CFG.sim.render_stride


def test_no_readings_before_the_first_advance(bench: SimBench) -> None:
    assert bench.laser.latest() is None and bench.camera.latest() is None


def test_readings_arrive_at_their_rates_with_sim_times(bench: SimBench) -> None:
    scan_times, frame_times = set(), set()
    for _ in range(100):
        bench.advance(0.01)
        scan_times.add(bench.laser.latest().t)
        frame_times.add(bench.camera.latest().t)
    assert bench.t == pytest.approx(1.0)
    np.testing.assert_allclose(sorted(scan_times), np.arange(26) / CFG.sim.laser_rate_hz, atol=1e-9)
    np.testing.assert_allclose(sorted(frame_times), np.arange(31) / CFG.sim.camera_rate_hz, atol=1e-9)
    assert bench.laser.latest().sequence == 26 and bench.camera.latest().sequence == 31


def test_a_long_advance_takes_every_reading_on_the_way(bench: SimBench) -> None:
    bench.advance(0.999)
    assert bench.laser.latest().sequence == 25 and bench.laser.latest().t == pytest.approx(0.96)
    assert bench.camera.latest().sequence == 30 and bench.camera.latest().t == pytest.approx(29 / 30)
    assert bench.t == pytest.approx(0.999)


def test_frames_render_at_the_bench_stride() -> None:
    bench = SimBench(World(load_course("short"), CFG, 0), CFG, render_stride=4)
    bench.advance(0.0)
    frame = bench.camera.latest()
    assert frame.depth_m.shape == (106, 128) and frame.intrinsics.width == 128 and frame.t == 0.0


def test_base_twin(bench: SimBench) -> None:
    base = bench.base
    base.command(0.5, 0.1)
    bench.advance(1.0)
    assert bench.world.robot_twist == pytest.approx((0.5, 0.1))
    odom = base.odometry()
    assert odom.t == pytest.approx(1.0) and odom.v == pytest.approx(0.5, rel=0.1)
    status = base.status()
    assert status.enabled and not status.estop and status.battery_v == 25.0
    limits = base.limits()
    assert (limits.max_v, limits.max_omega, limits.max_accel, limits.max_alpha) == (
        CFG.robot.max_v,
        CFG.robot.max_omega,
        CFG.robot.max_accel,
        CFG.robot.max_alpha,
    )
    assert limits.track_width == CFG.robot.width
    asyncio.run(base.stop())
    bench.advance(1.0)
    assert bench.world.robot_twist == (0.0, 0.0)


def test_pan_twin(bench: SimBench) -> None:
    pan = bench.pan
    pan.command_rate(1.0)
    bench.advance(0.5)
    state = pan.state()
    assert state.t == pytest.approx(0.5) and state.rate == pytest.approx(1.0) and state.homed
    assert state.angle == pytest.approx(0.5 - 1.0**2 / (2 * CFG.pan.max_accel), abs=1e-6)
    pan.park()
    bench.advance(1.0)
    assert pan.state().angle == pytest.approx(0.0) and pan.state().rate == 0.0
    pan.command_rate(-1.0)
    bench.advance(0.3)
    pan.home()
    assert (pan.state().angle, pan.state().rate) == (0.0, 0.0)
    pan.command_rate(1.0)
    asyncio.run(pan.stop())
    bench.advance(0.1)
    assert pan.state().rate == 0.0


@pytest.mark.slow
def test_a_trial_runs_much_faster_than_real_time() -> None:
    """60 s on the slalom at 30 Hz frames (stride 2) and 25 Hz scans."""
    world = World(load_course("slalom"), CFG, 0)
    bench = SimBench(world, CFG, render_stride=2)
    bench.base.command(0.3, 0.0)
    start = time.perf_counter()
    for _ in range(1800):
        bench.advance(1 / 30)
    assert bench.t == pytest.approx(60.0)
    assert time.perf_counter() - start < 60.0 / 5
    assert math.isfinite(world.robot_pose.x)


def test_a_world_started_late_on_its_clock_runs_the_same_course(cfg, short_course):
    """A world whose clock starts at t0 (devices came up first) stamps readings on that clock, while the
    course runs from its own start: the same walk, the same scans, no burst of catch-up readings."""
    early, late = SimBench(World(short_course, cfg, 3), cfg), SimBench(World(short_course, cfg, 3, t0=12.34), cfg)
    for bench in (early, late):
        bench.advance(2.0)
    assert late.t == pytest.approx(14.34) and late.world.elapsed == pytest.approx(2.0)
    np.testing.assert_allclose(late.world.person_position, early.world.person_position)
    assert late.laser.latest().t == pytest.approx(14.32)  # 25 Hz slots of the clock, not of the course
    assert late.laser.latest().sequence == 50  # the slots 12.36 ... 14.32 s, none before the start
