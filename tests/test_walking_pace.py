"""A person walking at a normal pace, followed by the whole pipeline on the simulated clock."""

from __future__ import annotations

import numpy as np
import pytest

from pfd.config import PfdConfig
from pfd.daemon.loop import ControlLoop
from pfd.evaluation.trials import TrialRecorder, build_bench
from pfd.pipeline_setup import build_pipeline
from pfd.sim_drivers.course import Course, course_from_dict


def hall(speed: float, length: float = 18.0) -> Course:
    """A 30 m x 6 m hall; the person asks to be followed (standing 2.5 s), then walks ``length`` straight on."""
    return course_from_dict(
        {
            "name": "hall",
            "wall": [{"points": [[-3.0, -3.0], [27.0, -3.0], [27.0, 3.0], [-3.0, 3.0], [-3.0, -3.0]]}],
            "person": {"path": [[1.2, 0.0], [1.2 + length, 0.0]], "speed": speed, "start_after": 2.5, "height": 1.75},
            "robot": {"pose": [0.0, 0.0, 0.0]},
        }
    )


def follow(speed: float, length: float = 18.0) -> tuple[object, np.ndarray, np.ndarray, np.ndarray]:
    """Run the hall at ``speed``: the trial's result, and per tick the gap, the robot's speed and how far
    the person has walked."""
    cfg = PfdConfig()
    course = hall(speed, length)
    bench, devices = build_bench(course, cfg, seed=0)
    pipeline = build_pipeline(course, cfg)
    recorder = TrialRecorder.for_pipeline(course, cfg, bench.world, 0, pipeline)
    loop = ControlLoop(devices, pipeline, cfg.loop.rate_hz, before_tick=lambda t: bench.advance(t - bench.t))
    devices.pan.home()
    gaps, speeds, walked = [], [], []
    k = 0
    while True:
        out = loop.tick(k / cfg.loop.rate_hz)
        world = bench.world
        walked.append(world.person_position[0] - 1.2)
        gaps.append(np.nan if out.gap is None else out.gap)
        speeds.append(world.robot_twist.v)
        if not recorder.record_tick(out):
            break
        k += 1
    return recorder.result(), np.array(gaps), np.array(speeds), np.array(walked)


FOLLOW_DISTANCE = PfdConfig().follower.follow_distance


def test_a_person_walking_faster_than_u1_is_kept_within_half_a_metre_of_the_follow_distance() -> None:
    """0.8 m/s, above the paper's u1 = 0.5 m/s and within the base's 1 m/s: the robot walks with them."""
    result, gaps, speeds, walked = follow(0.8)
    assert result.completion_ratio > 0.995 and result.loss_of_track_events == 0 and result.collisions == 0
    straight = (walked > 6.0) & (walked < 17.0)  # settled, and before the person stops at the end
    assert straight.sum() > 200
    assert np.nanmax(np.abs(gaps[straight] - FOLLOW_DISTANCE)) <= 0.5
    assert np.nanmin(gaps) >= FOLLOW_DISTANCE - 0.1
    assert np.median(speeds[straight]) == pytest.approx(0.8, abs=0.03)  # with the person, not at u1


def test_a_person_walking_at_the_bases_top_speed_is_kept_up_with() -> None:
    """1 m/s is robot.max_v: the gap the start left cannot be closed, but it does not grow either."""
    result, gaps, speeds, walked = follow(1.0)
    assert result.completion_ratio > 0.995 and result.loss_of_track_events == 0 and result.collisions == 0
    straight = np.flatnonzero((walked > 6.0) & (walked < 17.0))
    assert np.median(speeds[straight]) == pytest.approx(1.0, abs=0.02)
    assert abs(gaps[straight[-1]] - gaps[straight[0]]) < 0.1
    assert np.nanmax(gaps) < 3.0  # well within the detector's range


def test_a_person_who_gets_away_and_stops_6_m_off_is_found_again_and_reached() -> None:
    """1.5 m/s, half again the base's top speed, for 10 m: beyond the detector's 4.5 m the target is lost;
    the robot drives on along their path, finds them standing 6-7 m away and closes to the follow distance."""
    result, gaps, speeds, walked = follow(1.5, length=10.0)
    assert result.loss_of_track_events == 1  # lost once, found again (not a new target: nobody else is there)
    assert result.completion_ratio > 0.995 and result.collisions == 0
    assert np.nanmax(gaps) > 4.5  # they did get out of the detector's range
    assert gaps[-1] == pytest.approx(FOLLOW_DISTANCE, abs=0.05) and speeds[-1] == 0.0


def test_a_target_who_stays_out_of_reach_is_searched_for_then_waited_for() -> None:
    """1.5 m/s for 20 m: lost; the robot drives on along their path and past where they were last seen
    (at most search_distance_m), the camera on where they are searched for; after search_s it stops."""
    cfg = PfdConfig()
    course = hall(1.5, length=20.0)
    bench, devices = build_bench(course, cfg, seed=0)
    pipeline = build_pipeline(course, cfg)
    loop = ControlLoop(devices, pipeline, cfg.loop.rate_hz, before_tick=lambda t: bench.advance(t - bench.t))
    devices.pan.home()
    outs, robot_x = [], []
    for k in range(int(30.0 * cfg.loop.rate_hz)):
        outs.append(loop.tick(k / cfg.loop.rate_hz))
        robot_x.append(bench.world.robot_pose.x)
    states = [o.engagement for o in outs]
    lost_at = states.index("searching")
    assert "lost" in states[lost_at:]
    gave_up = lost_at + states[lost_at:].index("lost")
    assert (outs[gave_up].t - outs[lost_at].t) == pytest.approx(cfg.tracking.search_s, abs=0.1)
    assert all(s == "searching" for s in states[lost_at:gave_up]) and all(s == "lost" for s in states[gave_up:])
    assert all(o.v == 0.0 and o.omega == 0.0 and o.mode == "lost" for o in outs[gave_up:])
    last_seen = pipeline._last_seen
    assert last_seen is not None
    seen_x = last_seen[1][0]
    # The robot went on past where the person was last seen, but no further than the search distance allows.
    assert robot_x[gave_up] > seen_x - FOLLOW_DISTANCE - 0.5
    assert max(robot_x) <= seen_x + cfg.tracking.search_distance_m - FOLLOW_DISTANCE + 0.2
    assert np.hypot(*(outs[gave_up].person_f0 - last_seen[1])) == pytest.approx(cfg.tracking.search_distance_m, abs=0.01)


def test_a_person_found_again_round_a_corner_is_followed_where_they_walked_not_where_the_search_guessed() -> None:
    """corner-escape: the person walks off at 1.3 m/s and rounds a corner out of sight. The search guesses
    them on along the heading they had mid-turn, toward the corner's outer wall; found again, the guess
    goes from the path, and the wall where they were expected is not taken for them meanwhile. The robot
    reaches them with one loss and never drives within the laser's slowing band of the outer wall."""
    from pfd.sim_drivers.course import load_course

    cfg = PfdConfig()
    course = load_course("corner-escape")
    bench, devices = build_bench(course, cfg, seed=4)
    pipeline = build_pipeline(course, cfg, seed=4)
    recorder = TrialRecorder.for_pipeline(course, cfg, bench.world, 4, pipeline)
    loop = ControlLoop(devices, pipeline, cfg.loop.rate_hz, before_tick=lambda t: bench.advance(t - bench.t))
    devices.pan.home()
    k, tracked_off = 0, 0
    while True:
        out = loop.tick(k / cfg.loop.rate_hz)
        track = out.track
        if track is not None and track.measured and track.position is not None:
            tracked_off = max(tracked_off, int(np.hypot(*(track.position - bench.world.person_position)) > 0.5))
        if not recorder.record_tick(out):
            break
        k += 1
    result = recorder.result()
    assert result.completion_ratio > 0.995 and result.loss_of_track_events == 1 and result.collisions == 0
    assert tracked_off == 0  # never measured half a metre from where the person was
    outer_wall_x = 9.0
    assert np.max(result.robot_path[:, 0]) < outer_wall_x - cfg.robot.width / 2 - 0.5
