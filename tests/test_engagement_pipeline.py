"""Follow only who asks, through the whole pipeline: idle at start, engaged by standing still or by
`follow`, released by `release`, and after a loss taken up again only by the same person."""

from __future__ import annotations

import math

import numpy as np

from pfd.config import with_overrides
from pfd.daemon.loop import ControlLoop
from pfd.core.readings import KINECT_V2_DEPTH, DepthFrame, LaserScan, Odometry, PanState
from pfd.evaluation.trials import build_bench
from pfd.geometry import Pose2D
from pfd.pipeline import FollowPipeline, TickInputs
from pfd.sim_drivers.course import course_from_dict

RATE = 30.0
BEAMS = np.linspace(-2.35, 2.35, 541)
TARGET = (1.80, 0.45)  # height, shoulder width
STRANGER = (1.60, 0.40)


class Script:
    """A detector that sees what the test says at each frame's time: rows of (x, y, height, width) in Fk."""

    def __init__(self, people_at) -> None:
        self.people_at = people_at

    def __call__(self, frame: DepthFrame, expected: tuple[float, float] | None) -> np.ndarray:
        return np.array(self.people_at(frame.t), dtype=float).reshape(-1, 4)


def run(pipeline: FollowPipeline, seconds: float, requests: dict[int, str] | None = None) -> list:
    """Tick a still robot in a room 5 m across, one new frame a tick; ``requests`` by tick number."""
    frame_depth = np.full((4, 4), 2.0, dtype=np.float32)
    outs = []
    for k in range(int(seconds * RATE)):
        t = k / RATE
        frame = DepthFrame(t, frame_depth, KINECT_V2_DEPTH.scaled(128), sequence=k + 1)
        inp = TickInputs(
            t, Odometry(t, Pose2D(), 0.0, 0.0), PanState(t, 0.0, 0.0), LaserScan(t, BEAMS, np.full(541, 5.0), 29.96), frame,
            request=(requests or {}).get(k, ""),
        )  # fmt: skip
        outs.append(pipeline.step(inp))
    return outs


def test_a_stranger_is_not_taken_for_the_lost_target(cfg) -> None:
    def people(t: float) -> list:
        if t < 3.0:
            return [(2.0, 0.0, *TARGET)]  # stands still: engages at 2 s
        if t < 4.5:
            return []  # gone: lost at 3.5 s
        if t < 6.0:
            return [(2.1, 0.1, *STRANGER)]  # someone else where the target was
        return [(2.3, 0.2, *TARGET)]  # the target is back

    pipeline = FollowPipeline(cfg, detector=Script(people))
    outs = run(pipeline, 7.0)
    at = {round(o.t, 2): o for o in outs}
    assert at[1.9].engagement == "idle" and at[2.2].engagement == "following"
    assert at[4.0].engagement == "searching" and at[4.0].track.lost
    stranger = [o for o in outs if 4.6 <= o.t < 6.0]
    assert all(o.engagement == "searching" and o.track.lost and not o.track.measured for o in stranger)
    back = at[6.2]
    assert back.engagement == "following" and not back.track.lost and back.track.track_id == 1
    signature = pipeline.engagement.learner.signature()
    assert signature.height == TARGET[0] and signature.shoulder_width == TARGET[1]


def test_follow_takes_the_nearest_in_front_and_release_stops_the_robot(cfg) -> None:
    people = Script(lambda t: [(3.0, 0.3, *TARGET), (3.2, -0.4, *STRANGER)])  # beyond the engagement zone
    pipeline = FollowPipeline(cfg, detector=people)
    outs = run(pipeline, 1.0)
    assert all(o.engagement == "idle" and o.v == 0.0 for o in outs)  # standing 3 m away asks for nothing
    outs = run(pipeline, 0.2, requests={0: "follow"})
    assert outs[0].engagement == "following" and pipeline.engagement.how == "follow command"
    assert np.allclose(outs[-1].track.position, (3.0 + cfg.robot.kinect_x, 0.3), atol=0.05)  # the nearer one
    assert len(pipeline.follower.path) > 0
    outs = run(pipeline, 0.2, requests={0: "release"})
    assert all(o.engagement == "idle" and o.v == 0.0 and o.omega == 0.0 for o in outs)
    assert len(pipeline.follower.path) == 0 and pipeline.engagement.learner.signature().frames == 0


def test_an_unknown_request_is_ignored(cfg) -> None:
    pipeline = FollowPipeline(cfg, detector=Script(lambda t: [(3.0, 0.0, *TARGET)]))
    assert all(o.engagement == "idle" for o in run(pipeline, 0.5, requests={0: "dance"}))


def test_lost_the_camera_keeps_turning_where_the_target_was_heading(cfg) -> None:
    """The target walks off to the left and vanishes: the pan goes on turning left, not back to the centre."""

    def people(t: float) -> list:
        if t < 2.5:
            return [(2.0, 0.0, *TARGET)]
        if t < 3.5:
            return [(2.0, 1.0 * (t - 2.5), *TARGET)]  # 1 m/s to the left
        return []

    outs = run(FollowPipeline(cfg, detector=Script(people)), 5.0)
    searching = [o for o in outs if o.t > 4.1]
    assert searching and all(o.engagement == "searching" for o in searching)
    assert sum(o.pan_rate > 0 for o in searching[:15]) == 15  # still turning toward the left


def test_a_passer_by_is_never_followed(cfg) -> None:
    """The daemon's first minutes at boot: someone walks across in front of the robot at a normal pace and
    is seen, but nobody asked, so the robot never moves."""
    course = course_from_dict(
        {
            "name": "passer-by",
            "wall": [{"points": [[-3.0, -4.0], [6.0, -4.0], [6.0, 4.0], [-3.0, 4.0], [-3.0, -4.0]]}],
            "person": {"path": [[1.6, -3.0], [1.6, 3.0]], "speed": 1.2, "start_after": 0.0},
            "robot": {"pose": [0.0, 0.0, 0.0]},
        },
        "passer-by.toml",
    )
    cfg = with_overrides(cfg, sim={"max_time_s": 8.0})
    bench, devices = build_bench(course, cfg, 0)
    pipeline = FollowPipeline(cfg)
    loop = ControlLoop(devices, pipeline, cfg.loop.rate_hz, before_tick=lambda t: bench.advance(t - bench.t))
    outs = [loop.tick(k / cfg.loop.rate_hz) for k in range(int(6.0 * cfg.loop.rate_hz))]
    assert sum(o.n_detections > 0 for o in outs) > 30  # seen in front for more than a second
    assert all(o.engagement == "idle" and o.v == 0.0 for o in outs)
    assert math.hypot(bench.world.robot_pose.x, bench.world.robot_pose.y) < 1e-6
