"""Who becomes the target: a person standing still in front, or the nearest on `follow`; nobody else."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pfd.config import TrackingConfig
from pfd.geometry import Pose2D
from pfd.perception.engagement import MIN_SIGNATURE_FRAMES, Engagement, Signature, SignatureLearner

CFG = TrackingConfig()
DT = 1.0 / 30.0
CAMERA = Pose2D()  # the camera at the origin looking along +x


def ticks(seconds: float, t0: float = 0.0) -> np.ndarray:
    return t0 + np.arange(int(round(seconds / DT))) * DT


def first_engaged(engagement: Engagement, people_at) -> tuple[float, int] | None:
    """Feed ``people_at(t)`` for 5 s of frames; when and whom the engagement takes."""
    for t in ticks(5.0):
        chosen = engagement.choose(t, np.asarray(people_at(t), dtype=float).reshape(-1, 2), CAMERA)
        if chosen is not None:
            return t, chosen
    return None


def test_standing_still_in_front_for_two_seconds_engages() -> None:
    rng = np.random.default_rng(0)
    e = Engagement(CFG)
    got = first_engaged(e, lambda t: [(1.5 + rng.normal(0, 0.03), 0.2 + rng.normal(0, 0.03))])  # sways a little
    assert got is not None and got[1] == 0
    assert got[0] == pytest.approx(CFG.engage_s, abs=1.5 * DT)
    assert e.state == "following" and e.how == "standing still"
    assert e.choose(got[0] + DT, np.array([[1.5, 0.2]]), CAMERA) is None  # once engaged, nobody else


@pytest.mark.parametrize(
    "where",
    [
        lambda t: [(0.6, 0.0)],  # too close
        lambda t: [(3.0, 0.0)],  # too far
        lambda t: [(1.5 * math.cos(math.radians(25)), 1.5 * math.sin(math.radians(25)))],  # too far to the side
        lambda t: [(-1.5, 0.0)],  # behind
        lambda t: [(2.0, -1.5 + 0.5 * t)],  # walking across in front at 0.5 m/s
        lambda t: [(1.0 + 0.3 * t, 0.0)],  # walking away slowly
    ],
)
def test_nobody_else_engages(where) -> None:
    assert first_engaged(Engagement(CFG), where) is None


def test_the_nearest_of_two_standing_people_engages() -> None:
    got = first_engaged(Engagement(CFG), lambda t: [(2.2, 0.3), (1.2, -0.1)])
    assert got is not None and got[1] == 1


def test_a_person_who_steps_away_starts_over() -> None:
    """Still for 1.5 s, a step of 0.5 m, still again: engaged 2 s after the step, not before."""
    got = first_engaged(Engagement(CFG), lambda t: [(1.5, 0.0) if t < 1.5 else (1.5, 0.5)])
    assert got is not None and got[0] == pytest.approx(1.5 + CFG.engage_s, abs=1.5 * DT)


def test_follow_takes_the_nearest_person_in_front_at_once_and_lapses() -> None:
    e = Engagement(CFG)
    e.follow(0.0)
    assert e.follow_pending
    people = np.array([[3.0, 0.5], [2.0, -0.3], [1.0, 2.0]])  # the third is 63 deg off the axis
    assert e.choose(0.1, people, CAMERA) == 1 and e.how == "follow command" and not e.follow_pending
    e.release()
    assert e.state == "idle"
    e.follow(10.0)
    assert e.choose(10.0 + CFG.follow_window_s + DT, np.array([[2.0, 0.0]]), CAMERA) is None  # too late
    assert not e.follow_pending


def test_the_zone_is_the_cameras_not_the_worlds() -> None:
    """The camera panned to look along +y from (1, 1): a person 1.5 m along its axis engages."""
    e = Engagement(CFG)
    viewpoint = Pose2D(1.0, 1.0, math.pi / 2)
    for t in ticks(2.5):
        chosen = e.choose(t, np.array([[1.0, 2.5], [2.5, 1.0]]), viewpoint)
        if chosen is not None:
            break
    assert chosen == 0


def test_the_signature_is_the_median_and_matches_within_its_tolerances() -> None:
    learner = SignatureLearner()
    assert learner.signature().frames == 0
    for h, w in [(1.78, 0.44), (1.80, 0.46), (1.79, 0.45), (np.nan, 0.4), (1.81, 0.30), (1.79, 0.45)]:
        learner.add(h, w)
    sig = learner.signature()
    assert sig.frames == 5 and sig.height == pytest.approx(1.79) and sig.shoulder_width == pytest.approx(0.45)
    assert sig.matches(1.85, 0.30, CFG)  # seen from the side: narrower is still them
    assert not sig.matches(1.62, 0.40, CFG)  # 17 cm shorter
    assert not sig.matches(1.80, 0.62, CFG)  # much broader
    assert sig.matches(math.nan, math.nan, CFG)  # unmeasured (cut by the image): not ruled out
    assert Signature(1.79, 0.45, MIN_SIGNATURE_FRAMES - 1).matches(1.2, 0.9, CFG)  # too few frames to judge


def test_a_released_target_standing_on_does_not_engage_again_until_they_step_away() -> None:
    e = Engagement(CFG)
    assert first_engaged(e, lambda t: [(1.5, 0.0)]) is not None
    e.release(np.array([1.5, 0.0]))
    assert first_engaged(e, lambda t: [(1.52, 0.01)]) is None  # 5 s standing where they were released
    got = first_engaged(e, lambda t: [(1.5, 0.0) if t < 0.5 else (1.8, 0.5)])  # a step aside, then still
    assert got is not None and got[0] == pytest.approx(0.5 + CFG.engage_s, abs=1.5 * DT)
