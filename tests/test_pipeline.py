"""The control pipeline: deterministic ticks, safety stops, silent camera, never-seen person, bad pixels."""

import dataclasses
import math

import numpy as np
import pytest

from pfd.config import with_overrides
from pfd.daemon.loop import ControlLoop, read_inputs
from pfd.core.readings import KINECT_V2_DEPTH, BaseStatus, DepthFrame, LaserScan, Odometry, PanState
from pfd.evaluation.trials import build_bench, run_trial
from pfd.geometry import Pose2D
from pfd.pipeline import FollowPipeline, TickInputs


def _run(course, cfg, seconds, seed=0, drop_frames=None):
    """Tick a bench; ``drop_frames(t)`` True hides the camera at time t. Returns outputs, pipeline, bench."""
    bench, devices = build_bench(course, cfg, seed)
    pipeline = FollowPipeline(cfg)
    loop = ControlLoop(devices, pipeline, cfg.loop.rate_hz, before_tick=lambda t: bench.advance(t - bench.t))
    outs = []
    for k in range(int(seconds * cfg.loop.rate_hz)):
        t = k / cfg.loop.rate_hz
        if drop_frames is not None and drop_frames(t):
            bench.advance(t - bench.t)
            inp = dataclasses.replace(read_inputs(devices, t), frame=None)
            out = pipeline.step(inp)
            devices.base.command(out.v, out.omega)
            devices.pan.command_rate(out.pan_rate)
        else:
            out = loop.tick(t)
        outs.append(out)
    return outs, pipeline, bench


def test_same_inputs_same_outputs(cfg, short_course):
    a, _, _ = _run(short_course, cfg, 6.0)
    b, _, _ = _run(short_course, cfg, 6.0)
    np.testing.assert_array_equal([o.v for o in a], [o.v for o in b])
    np.testing.assert_array_equal([o.omega for o in a], [o.omega for o in b])
    np.testing.assert_array_equal([o.pan_rate for o in a], [o.pan_rate for o in b])
    assert max(o.v for o in a) > 0.3  # and it actually followed


BEAMS = np.linspace(-2.35, 2.35, 541)


def _inputs(t=10.0, odom_t=10.0, scan_t=10.0, base=None, ranges=None):
    """Fresh readings at t; the laser sees the walls of a room 5 m across unless ``ranges`` says otherwise."""
    ranges = np.full(541, 5.0) if ranges is None else ranges
    scan = LaserScan(scan_t, BEAMS, ranges, 29.96)
    return TickInputs(t, Odometry(odom_t, Pose2D(), 0.0, 0.0), PanState(t, 0.0, 0.0), scan, None, base)


def _beyond_range_ahead():
    ranges = np.full(541, 5.0)
    ranges[np.abs(BEAMS) <= np.radians(60)] = np.inf
    return ranges


@pytest.mark.parametrize(
    ("inp", "reason"),
    [
        (_inputs(scan_t=9.7), "laser scan stale"),
        (_inputs(odom_t=9.5), "odometry stale"),
        (dataclasses.replace(_inputs(), scan=None), "no laser scan"),
        (dataclasses.replace(_inputs(), odometry=None), "no odometry"),
        (_inputs(base=BaseStatus(10.0, True, True)), "e-stop"),
        (_inputs(base=BaseStatus(10.0, False, False)), "disabled"),
        (dataclasses.replace(_inputs(), scan=dataclasses.replace(_inputs().scan, fault="standby")), "laser standby"),
        (dataclasses.replace(_inputs(), scan=dataclasses.replace(_inputs().scan, fault="lockout")), "laser lockout"),
        (_inputs(ranges=np.full(541, np.inf)), "laser blind"),  # covered: no return at all
        (_inputs(ranges=np.full(541, 0.0)), "laser blind"),  # measurement errors only
        (_inputs(ranges=np.full(541, 0.05)), "stopped"),  # covered: every return 5 cm away, an obstacle
        (_inputs(ranges=_beyond_range_ahead()), "laser blind"),  # nothing in range ahead: no return is not free
    ],
)
def test_unsafe_inputs_hold_the_base_at_zero(cfg, inp, reason):
    pipeline = FollowPipeline(cfg)
    pipeline.follower.extend(np.column_stack([np.linspace(0, 5, 251), np.zeros(251)]))
    out = pipeline.step(inp)
    assert (out.v, out.omega) == (0.0, 0.0)
    if reason == "stopped":  # not a fault: the laser's speed scaling stops the base
        assert out.safety_scale == 0.0 and out.mode != "stopped"
    else:
        assert out.mode == "stopped" and reason in out.stop_reason


def test_a_covered_laser_stops_the_base_within_one_tick(cfg, short_course):
    """Following at speed, the scanner covered: the very tick that sees the covered scan holds the base."""
    bench, devices = build_bench(short_course, cfg, 0)
    pipeline = FollowPipeline(cfg)
    loop = ControlLoop(devices, pipeline, cfg.loop.rate_hz, before_tick=lambda t: bench.advance(t - bench.t))
    t = 0.0
    for k in range(int(6.0 * cfg.loop.rate_hz)):
        t = k / cfg.loop.rate_hz
        out = loop.tick(t)
    assert out.v > 0.2 and out.stop_reason == ""
    for covered in (np.full(541, np.inf), np.full(541, 0.05)):
        inp = read_inputs(devices, t)
        inp = dataclasses.replace(inp, scan=dataclasses.replace(inp.scan, ranges=covered))
        held = pipeline.step(inp)
        assert (held.v, held.omega) == (0.0, 0.0)


def test_fresh_inputs_allow_motion(cfg):
    pipeline = FollowPipeline(cfg)
    out = pipeline.step(_inputs())
    assert out.stop_reason == "" and out.mode != "stopped"


def test_silent_camera_is_one_loss_of_track_then_reacquired(cfg, short_course):
    outs, pipeline, _ = _run(short_course, cfg, 9.0, drop_frames=lambda t: 4.0 <= t < 5.5)
    assert pipeline.tracker.loss_events == 1
    lost = [o.t for o in outs if o.track is not None and o.track.lost]
    assert lost and 4.45 <= lost[0] <= 4.6  # declared 500 ms after the last frame
    assert outs[-1].track is not None and not outs[-1].track.lost  # re-acquired


def test_person_never_visible_robot_stays_put(cfg, hidden_person_course):
    result = run_trial(hidden_person_course, with_overrides(cfg, sim={"max_time_s": 12.0}), 0)
    assert result.completion_ratio == 0.0
    moved = np.hypot(*(result.robot_path[-1] - result.robot_path[0]))
    assert moved < 0.01
    assert result.collisions == 0


@pytest.mark.parametrize("bad", [np.nan, 0.0, np.inf, -np.inf, -1.0])
def test_bad_depth_pixels_never_crash(cfg, bad):
    pipeline = FollowPipeline(cfg)
    depth = np.full((424, 512), bad, dtype=np.float32)
    depth[::7, ::5] = 2.0  # a sprinkle of valid pixels
    inp = dataclasses.replace(_inputs(), frame=DepthFrame(10.0, depth, KINECT_V2_DEPTH, sequence=1))
    out = pipeline.step(inp)
    assert not out.frame_processed and out.frame_untrusted and out.n_detections == -1  # 3 % valid: too little
    depth[::2, ::2] = 2.0
    out = pipeline.step(dataclasses.replace(inp, frame=DepthFrame(10.0, depth, KINECT_V2_DEPTH, sequence=2)))
    assert out.frame_processed and not out.frame_untrusted and out.n_detections == 0


def test_a_blinded_camera_is_not_followed_blindly(cfg, short_course):
    """Frames with 5 % of their pixels left (the person's among them) place nobody: the track times out as
    with no frames, and no path is laid toward where the person might be."""
    bench, devices = build_bench(short_course, cfg, 0)
    pipeline = FollowPipeline(cfg)
    rng = np.random.default_rng(0)
    outs = []
    for k in range(int(9.0 * cfg.loop.rate_hz)):
        t = k / cfg.loop.rate_hz
        bench.advance(t - bench.t)
        inp = read_inputs(devices, t)
        if t >= 5.0 and inp.frame is not None:
            depth = np.where(rng.random(inp.frame.depth_m.shape) < 0.05, inp.frame.depth_m, np.nan).astype(np.float32)
            inp = dataclasses.replace(inp, frame=dataclasses.replace(inp.frame, depth_m=depth))
        out = pipeline.step(inp)
        devices.base.command(out.v, out.omega)
        devices.pan.command_rate(out.pan_rate)
        outs.append(out)
    before = [o for o in outs if o.t < 5.0]
    after = [o for o in outs if o.t >= 5.0]
    assert before[-1].track is not None and not before[-1].track.lost
    assert not any(o.frame_processed or len(o.new_path) for o in after)
    assert pipeline.untrusted_frames >= 0.9 * len(after) * cfg.sim.camera_rate_hz / cfg.loop.rate_hz
    lost = [o.t for o in after if o.track is not None and o.track.lost]
    assert lost and lost[0] <= 5.0 + cfg.tracking.loss_timeout_s + 2 / cfg.loop.rate_hz


def test_frames_are_not_placed_with_a_stalled_pan_reading(cfg, short_course):
    """A pan unit that stops reporting: frames are no longer placed in F0 (they would land in the wrong place)."""
    bench, devices = build_bench(short_course, cfg, 0)
    pipeline = FollowPipeline(cfg)
    frozen = None
    processed_after = []
    for k in range(int(7.0 * cfg.loop.rate_hz)):
        t = k / cfg.loop.rate_hz
        bench.advance(t - bench.t)
        inp = read_inputs(devices, t)
        if t >= 4.0:
            frozen = frozen or inp.pan
            inp = dataclasses.replace(inp, pan=frozen)
        out = pipeline.step(inp)
        devices.base.command(out.v, out.omega)
        devices.pan.command_rate(out.pan_rate)
        if t >= 4.0 + cfg.loop.pan_stale_s + 0.05:
            processed_after.append(out.frame_processed)
    assert processed_after and not any(processed_after)
    assert pipeline.tracker.loss_events == 1  # no placed frames: the target is declared lost once


def test_unhomed_pan_readings_are_not_used(cfg, short_course):
    """Before homing the pan angle means nothing: frames must not be placed with it."""

    def frames_with_people(homed: bool) -> int:
        bench, devices = build_bench(short_course, cfg, seed=0)
        pipe = FollowPipeline(cfg)
        seen = 0
        for _ in range(45):
            bench.advance(1 / 30)
            inp = read_inputs(devices, bench.t)
            out = pipe.step(dataclasses.replace(inp, pan=dataclasses.replace(inp.pan, homed=homed)))
            seen += out.n_detections > 0
        return seen

    assert frames_with_people(True) > 10
    assert frames_with_people(False) == 0


class _JumpyMap:
    """A navigator whose localization corrects the heading by 0.2 rad at t = 1 s (and never plans)."""

    def localize(self, odometry, scan):
        return None

    def on_map(self, pose):
        return Pose2D(pose.x, pose.y, pose.theta + (0.2 if self.t >= 1.0 else 0.0))

    def stop_reason(self):
        return ""

    def maybe_replan(self, robot, person, current, path_used_up=False):
        return None


def test_a_localization_correction_is_no_pan_rate_spike(cfg):
    """Equation 8 counter-rotates the odometry's turn, not the map's: a corrected heading (adaptive mode)
    is a jump of 0.2 rad in one tick, which differentiated would be a 6 rad/s pan command."""
    navigator = _JumpyMap()
    pipeline = FollowPipeline(with_overrides(cfg, algorithm="adaptive"), navigator)
    rates = []
    for k in range(60):
        t = navigator.t = k / 30
        rates.append(pipeline.step(dataclasses.replace(_inputs(t=t, odom_t=t, scan_t=t), odometry=Odometry(t, Pose2D(), 0.0, 0.0))).pan_rate)
    assert max(abs(r) for r in rates) < 1e-9


def test_recovery_mode_slows_by_the_laser_like_every_mode(cfg):
    """Recovery (turning to the last buffered point after the heading error grew too large) is scaled by
    the laser too: turning in place, the robot's corners sweep a disc, and an obstacle in it stops the turn."""
    behind = np.column_stack([np.zeros(51), np.linspace(-0.5, -3.0, 51)])  # the path runs off behind, to the right

    def run(ranges):
        pipeline = FollowPipeline(cfg)
        pipeline.follower.extend(behind)
        return [pipeline.step(_inputs(t=10.0 + k / 30, odom_t=10.0 + k / 30, scan_t=10.0 + k / 30, ranges=ranges)) for k in range(5)]

    free = run(None)
    assert all(o.mode == "recovery" and o.omega < 0 and o.safety_scale == 1.0 for o in free)
    ranges = np.full(541, 5.0)
    ranges[np.abs(BEAMS - math.atan2(0.3, -0.2)) < np.radians(3)] = math.hypot(0.3, -0.2)  # a post at (0, 0.3) in Fm
    blocked = run(ranges)
    assert all(o.mode == "recovery" and o.safety_scale == 0.0 and o.omega == 0.0 for o in blocked)


def test_the_bases_own_limits_cap_the_followers_top_speed() -> None:
    """A base that reports stricter limits than the configuration's is planned for within them, and no
    faster than it can stop from within the laser's slowing band at its own braking."""
    from pfd.config import PfdConfig
    from pfd.core.readings import BaseLimits
    from pfd.pipeline import FollowPipeline

    pipeline = FollowPipeline(PfdConfig())
    assert pipeline.adopt_base_limits(BaseLimits(max_v=1.0, max_omega=2.0, max_accel=1.0, max_alpha=4.0)) == ""
    assert pipeline.follower._robot.max_v == 1.0
    why = pipeline.adopt_base_limits(BaseLimits(max_v=1.0, max_omega=1.5, max_accel=0.5, max_alpha=4.0))
    assert pipeline.follower._robot.max_v == pytest.approx((2 * 0.5 * 0.7) ** 0.5)  # 0.84 m/s stops within 0.7 m
    assert "brakes at 0.5 m/s^2" in why and pipeline.follower._robot.max_omega == 1.5
    why = pipeline.adopt_base_limits(BaseLimits(max_v=0.6, max_omega=2.0, max_accel=1.0, max_alpha=4.0))
    assert pipeline.follower._robot.max_v == 0.6 and "at most 0.6 m/s" in why
