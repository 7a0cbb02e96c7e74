"""A tracked target the full-body detector cannot see is carried by the points where it stands: a tall
person at the follow distance (head above the image) and a person crouching (lower than a person's
height). The frames are analytic renders (tests/depth_scene.py), the robot stands still, the pan at 0."""

from __future__ import annotations

import math

import numpy as np
import pytest
from depth_scene import CAMERA_HEIGHT, Box, noisy, person, render

from pfd.config import PfdConfig, with_overrides
from pfd.core.readings import KINECT_V2_DEPTH, DepthFrame, LaserScan, Odometry, PanState
from pfd.geometry import Pose2D
from pfd.perception.detector import detect
from pfd.perception.floor import Floor
from pfd.pipeline import FollowPipeline, TickInputs

INTRINSICS = KINECT_V2_DEPTH.scaled(2)
RATE = 30.0


def _frame(t: float, seq: int, shapes: list) -> DepthFrame:
    depth = noisy(render(shapes, intr=INTRINSICS), seed=seq).depth_m
    return DepthFrame(t, depth, INTRINSICS, seq, "test", decimation=2)


def _follow(cfg: PfdConfig, where, duration: float) -> tuple[FollowPipeline, list[tuple[float, np.ndarray, np.ndarray | None]], set[int]]:
    """Run the pipeline on frames of ``where(t) -> (x, y, shapes)``: (t, truth, tracked estimate) per frame,
    and the track identities it went through. An operator sends `follow` with the first frame."""
    pipeline = FollowPipeline(cfg)
    scan = LaserScan(0.0, np.linspace(-2.35, 2.35, 541), np.full(541, 5.0), 29.96)
    seen = []
    ids: set[int] = set()
    for k in range(int(duration * RATE)):
        t = k / RATE
        x, y, shapes = where(t)
        inp = TickInputs(t, Odometry(t, Pose2D(), 0.0, 0.0), PanState(t, 0.0, 0.0), LaserScan(t, scan.angles, scan.ranges, 29.96, k), _frame(t, k + 1, shapes), request="follow" if k == 0 else "")
        out = pipeline.step(inp)
        track = out.track
        seen.append((t, np.array([x, y]), None if track is None or track.lost or track.position is None else track.position))
        ids.add(0 if track is None else track.track_id)
    return pipeline, seen, ids


@pytest.fixture
def still() -> PfdConfig:
    """The robot's follower is not under test: the pipeline runs its perception on a robot standing still."""
    return with_overrides(PfdConfig(), robot={"camera_height": CAMERA_HEIGHT, "kinect_x": 0.0})


def test_a_tall_person_is_tracked_from_3_m_in_to_0_9_m(still: PfdConfig) -> None:
    """1.95 m tall, walking in at 0.5 m/s: below about 1.5 m the head leaves the top of the image."""

    def where(t: float):
        x = max(0.9, 3.0 - 0.5 * t)
        return x, 0.05, person(x, 0.05, 1.95)

    pipeline, seen, ids = _follow(still, where, 5.0)
    assert pipeline.tracker.loss_events == 0
    assert seen[-1][2] is not None and ids == {1}  # one identity from the first frame to the last
    errors = [float(np.hypot(*(est - truth))) for _, truth, est in seen if est is not None]
    assert len(errors) == len(seen)
    assert max(errors) < 0.2
    # The head is out of view at the end: the full-body detector alone would have lost them.
    last = _frame(5.0, 999, person(0.9, 0.05, 1.95))
    assert detect(last, Floor.from_mount(CAMERA_HEIGHT, 0.0), still.detector).people == []


def test_a_person_crouching_for_two_seconds_is_carried(still: PfdConfig) -> None:
    """A 1.75 m person at 2.5 m crouches to 1.0 m (below min_person_height) from 1 s to 3 s."""

    def where(t: float):
        h = 1.0 if 1.0 <= t < 3.0 else 1.75
        return 2.5, -0.2, person(2.5, -0.2, h)

    pipeline, seen, ids = _follow(still, where, 4.0)
    assert pipeline.tracker.loss_events == 0
    assert all(est is not None and np.hypot(*(est - truth)) < 0.15 for _, truth, est in seen[5:])


def test_carrying_ends_after_carry_s(still: PfdConfig) -> None:
    """Something that never stands up again is not followed for ever: the track is lost after carry_s."""
    cfg = with_overrides(still, tracking={"carry_s": 1.0})

    def where(t: float):
        h = 1.0 if t >= 1.0 else 1.75
        return 2.5, -0.2, person(2.5, -0.2, h)

    pipeline, seen, ids = _follow(cfg, where, 3.5)
    assert pipeline.tracker.loss_events == 1
    lost_at = next(t for t, _, est in seen if t > 1.0 and est is None)
    assert lost_at == pytest.approx(1.0 + cfg.tracking.carry_s + cfg.tracking.loss_timeout_s, abs=0.1)


def test_the_body_near_a_target_is_only_reported_when_no_person_is_there() -> None:
    frame = noisy(render(person(2.4, 0.3, 1.0)), seed=3)
    prior = Floor.from_mount(CAMERA_HEIGHT, 0.0)
    found = detect(frame, prior, PfdConfig().detector, near=(2.4, 0.3))
    assert found.people == [] and found.near is not None
    assert math.dist(found.near, (2.4, 0.3)) < 0.1
    standing = detect(noisy(render(person(2.4, 0.3)), seed=4), prior, PfdConfig().detector, near=(2.4, 0.3))
    assert len(standing.people) == 1 and standing.near is None
    nothing = detect(frame, prior, PfdConfig().detector, near=(1.5, -1.0))
    assert nothing.near is None


@pytest.mark.parametrize("slant", [False, True])
def test_a_wall_where_the_target_is_expected_is_not_a_body(slant: bool) -> None:
    """A wall reaches the top of the image as a tall person close by does. Taken for the target, it would
    carry a track along itself while the person walks off round a corner: it is not a body, whether seen
    face on or at a slant, and also where the person, nearer, hides part of it; a person standing
    before it is."""
    prior = Floor.from_mount(CAMERA_HEIGHT, 0.0)
    cfg = PfdConfig().detector
    wall = Box(1.0, 6.0, 0.9, 1.0, 0.0, 2.6) if slant else Box(3.0, 3.1, -3.0, 3.0, 0.0, 2.6)
    near = (2.6, 0.75) if slant else (3.0, 0.2)
    bare = detect(noisy(render([wall]), seed=5), prior, cfg, near=near)
    assert bare.people == [] and bare.near is None
    # The person nearer, bent (too low for a full detection): their body beside the expected place hides the wall on one side.
    hidden = detect(noisy(render([wall, *person(near[0] - 0.7, near[1] - 0.45, 1.0)]), seed=6), prior, cfg, near=near)
    assert hidden.near is None
    there = (near[0] - 0.6, near[1] - 0.45 if slant else near[1])
    before = detect(noisy(render([wall, *person(*there, 1.0)]), seed=7), prior, cfg, near=there)
    assert before.near is not None and math.dist(before.near, there) < 0.15
