"""Past an obstacle beside the path (pfd.control.detour), and a stall reported when there is no way past."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pfd.config import PfdConfig, RobotConfig, SafetyConfig, with_overrides
from pfd.control.detour import DETOUR_MIN_SCALE, arc_point, blocked_ahead, choose_detour
from pfd.control.safety import scale_for_points
from pfd.daemon.loop import ControlLoop
from pfd.daemon.states import DaemonState, StateMachine
from pfd.evaluation.trials import TrialRecorder, build_bench
from pfd.pipeline_setup import build_pipeline
from pfd.sim_drivers.course import course_from_dict

ROBOT, SAFETY = RobotConfig(), SafetyConfig()


def pole(x: float, y: float, r: float = 0.03) -> np.ndarray:
    a = np.linspace(0, 2 * math.pi, 24, endpoint=False)
    return np.column_stack([x + r * np.cos(a), y + r * np.sin(a)])


STRAIGHT_PATH = np.column_stack([np.linspace(0.0, 4.0, 201), np.zeros(201)])


def test_arc_points() -> None:
    assert np.allclose(arc_point(0.0, 1.0), [1.0, 0.0])
    assert np.allclose(arc_point(1.0, math.pi / 2), [1.0, 1.0])  # a quarter of the unit circle, to the left
    assert np.allclose(arc_point(-1.0, math.pi / 2), [1.0, -1.0])


def test_a_pole_on_the_path_is_passed_on_an_arc_that_keeps_clear() -> None:
    points = pole(0.9, 0.05)  # 0.65 m ahead of the footprint, in its way
    assert scale_for_points(points, ROBOT, SAFETY, 0.5, 0.0) < 0.5  # straight on, the laser slows it
    d = choose_detour(points, STRAIGHT_PATH, 0.5, ROBOT, SAFETY)
    assert d is not None and d.curvature != 0.0 and d.scale >= DETOUR_MIN_SCALE
    assert d.curvature < 0.0  # the pole is left of the path: around it on the right
    assert d.omega == pytest.approx(d.curvature * d.v)
    # Of the arcs that keep clear, the one whose point 1 m on is nearest to the path.
    for k in np.linspace(-2.5, 2.5, 21):
        if scale_for_points(points, ROBOT, SAFETY, 0.5, k * 0.5) >= DETOUR_MIN_SCALE:
            assert np.hypot(*(STRAIGHT_PATH - arc_point(k, 1.0)).T).min() >= d.offset - 1e-9


def test_the_stop_distance_stays_absolute() -> None:
    near = pole(0.5, 0.0)  # 0.25 m in front of the footprint's front edge
    assert blocked_ahead(near, ROBOT, SAFETY)
    assert choose_detour(near, STRAIGHT_PATH, 0.5, ROBOT, SAFETY) is None
    beside = pole(0.0, 0.55)  # 0.35 m to the left of the footprint: not ahead, not within the stop distance
    assert not blocked_ahead(beside, ROBOT, SAFETY)


def test_no_arc_through_a_wall() -> None:
    wall = np.column_stack([np.full(60, 0.8), np.linspace(-3.0, 3.0, 60)])
    assert choose_detour(wall, STRAIGHT_PATH, 0.5, ROBOT, SAFETY) is None


def _hall_with(obstacles: list[dict], length: float = 8.0) -> dict:
    return {
        "name": "hall",
        "wall": [{"points": [[-3.0, -3.0], [15.0, -3.0], [15.0, 3.0], [-3.0, 3.0], [-3.0, -3.0]]}],
        "obstacle": obstacles,
        "person": {"path": [[1.2, 0.0], [1.2 + length, 0.0]], "speed": 0.5, "start_after": 2.5, "height": 1.75},
        "robot": {"pose": [0.0, 0.0, 0.0]},
    }


def _run(course_dict: dict, seconds: float | None = None, overrides: dict | None = None) -> tuple[object, list, list]:
    cfg = with_overrides(PfdConfig(), safety=overrides or {})
    course = course_from_dict(course_dict)
    bench, devices = build_bench(course, cfg, seed=0)
    pipeline = build_pipeline(course, cfg)
    recorder = TrialRecorder.for_pipeline(course, cfg, bench.world, 0, pipeline)
    loop = ControlLoop(devices, pipeline, cfg.loop.rate_hz, before_tick=lambda t: bench.advance(t - bench.t))
    devices.pan.home()
    outs, xs = [], []
    k = 0
    while seconds is None or k < seconds * cfg.loop.rate_hz:
        out = loop.tick(k / cfg.loop.rate_hz)
        outs.append(out)
        xs.append(bench.world.robot_pose.x)
        if not recorder.record_tick(out) and seconds is None:
            break
        k += 1
    return recorder.result(), outs, xs


def test_the_robot_passes_a_post_the_smoothed_path_cuts_close_to() -> None:
    """A 5 cm post at the inside of a right-angle turn, 0.41 m from the marked path (as close as the course
    rules allow): the person walks round the corner, the robot's smoothed path cuts it and the laser slows
    the robot to a stop beside the post. It takes an arc round the post instead and rejoins the path."""
    post = {"polygon": [[4.54, 0.41], [4.59, 0.41], [4.59, 0.46], [4.54, 0.46]], "height": 1.0}
    course = {
        "name": "corner",
        "wall": [{"points": [[-3.0, -3.0], [9.0, -3.0], [9.0, 9.0], [-3.0, 9.0], [-3.0, -3.0]]}],
        "obstacle": [post],
        "person": {"path": [[1.2, 0.0], [5.0, 0.0], [5.0, 5.0]], "speed": 0.5, "start_after": 2.5, "height": 1.75, "wander": 0.06, "sway": 0.025},
        "robot": {"pose": [0.0, 0.0, 0.0]},
    }
    result, outs, _ = _run(course)
    modes = [o.mode for o in outs]
    assert "detour" in modes and "stalled" not in modes
    assert result.completion_ratio > 0.99 and result.collisions == 0 and result.stalls == 0
    # Without the detour the same walk leaves the robot stalled beside the post: one stall, however long.
    result, outs, _ = _run(course, overrides={"detour_below": 0.0})
    assert "stalled" in [o.mode for o in outs] and result.completion_ratio < 0.9
    assert result.stalls == 1


def test_a_gap_too_narrow_for_the_robot_is_a_stall() -> None:
    """The person walks through a 0.5 m gap between two boxes; the 0.4 m robot with its 5 cm margins may
    not, and no arc leads past: it stops short (the 0.3 m stop) and says it is stalled."""
    left = {"polygon": [[4.0, 0.25], [4.4, 0.25], [4.4, 1.5], [4.0, 1.5]], "height": 1.0}
    right = {"polygon": [[4.0, -1.5], [4.4, -1.5], [4.4, -0.25], [4.0, -0.25]], "height": 1.0}
    result, outs, xs = _run(_hall_with([left, right]), seconds=25.0)
    assert max(xs) < 4.0 - 0.25  # never into the gap
    spells = sum(1 for a, b in zip(outs, outs[1:]) if a.mode != "stalled" and b.mode == "stalled")
    assert result.stalls == spells >= 1
    stalled = [o for o in outs if o.mode == "stalled"]
    assert stalled and all(abs(o.v) < 0.05 for o in stalled)
    machine = StateMachine()
    states = {machine.tick(o.t, o, pan_homed=True) and machine.state for o in outs}
    assert DaemonState.STALLED in states
