"""Tracker tests on scripted walks with known ground truth (whom to track is the engagement's choice:
here each track is started by hand on the person's first position)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pfd.config import TrackingConfig
from pfd.perception.tracker import LOST_MAX_GATE, MAX_GATE, PersonTracker, TrackState

CFG = TrackingConfig()
DT = 1.0 / 30.0


def frames(duration: float, t0: float = 0.0) -> np.ndarray:
    return t0 + np.arange(int(round(duration / DT))) * DT


def started(t: float, position: tuple[float, float] | np.ndarray) -> PersonTracker:
    """A tracker with a track begun at ``t`` on ``position``, as the engagement begins one."""
    tracker = PersonTracker(CFG)
    tracker.start(t, position)
    return tracker


def walk(t: np.ndarray | float, start: tuple[float, float], velocity: tuple[float, float]) -> np.ndarray:
    t = np.asarray(t, dtype=float)
    return np.asarray(start) + t[..., None] * np.asarray(velocity)


def test_straight_walk_is_tracked_closely() -> None:
    rng = np.random.default_rng(1)
    ts = frames(5.0)
    truth = walk(ts, (1.5, 0.2), (1.0, 0.3))
    tracker = started(-DT, truth[0])
    errors = []
    for t, p in zip(ts, truth):
        state = tracker.update(t, p + rng.normal(0.0, 0.05, 2))
        assert state.measured and not state.lost and state.track_id == 1
        errors.append(np.hypot(*(state.position - p)))
    settled = np.array(errors[30:])
    assert np.sqrt(np.mean(settled**2)) < 0.04
    assert settled.max() < 0.12
    assert np.allclose(state.velocity, (1.0, 0.3), atol=0.15)
    # Between frames the prediction runs ahead with the walk.
    t_next = ts[-1] + 0.5 * DT
    assert np.hypot(*(tracker.predict(t_next) - walk(t_next, (1.5, 0.2), (1.0, 0.3)))) < 0.08
    assert state.loss_events == 0


def test_no_target_before_acquisition() -> None:
    tracker = PersonTracker(CFG)
    assert tracker.predict(0.0) is None
    state = tracker.update(0.0, np.zeros((0, 2)))
    assert state.position is None and state.track_id == 0 and not state.measured and not state.lost
    assert math.isinf(state.time_since_update)
    assert tracker.update(DT, np.empty(0)).position is None


def test_a_track_starts_where_it_is_told_and_ends_on_release() -> None:
    tracker = PersonTracker(CFG)
    assert not tracker.tracking and tracker.update(0.0, [[2.0, 0.0]]).position is None  # nobody is taken by itself
    state = tracker.start(DT, (2.0, 0.1))
    assert tracker.tracking and state.measured and state.track_id == 1 and np.allclose(state.position, (2.0, 0.1))
    state = tracker.update(2 * DT, [[5.0, 0.0], [2.02, 0.1]])
    assert state.detection == 1 and state.measured
    tracker.release()
    assert not tracker.tracking and tracker.predict(3 * DT) is None
    assert tracker.update(4 * DT, [[2.0, 0.1]]).position is None
    assert tracker.start(5 * DT, (1.0, 0.0)).track_id == 2


@pytest.mark.parametrize("miss", [0.25, 0.35, 0.5])
def test_bystander_crossing_close_by_keeps_the_identity(miss: float) -> None:
    """A bystander crosses the target's path in front of it, passing ``miss`` metres from the target."""
    rng = np.random.default_rng(2)
    ts = frames(4.0)
    target = walk(ts, (1.5, 0.0), (1.0, 0.0))
    tracker = started(-DT, target[0])
    # At t = 1.5 s the target is at (3.0, 0); the bystander is then at (3.0 + miss, 0), walking across at 1.2 m/s.
    bystander = walk(ts - 1.5, (3.0 + miss, 0.0), (0.0, 1.2))
    for t, p, b in zip(ts, target, bystander):
        order = [p, b] if rng.random() < 0.5 else [b, p]
        state = tracker.update(t, np.array(order) + rng.normal(0.0, 0.03, (2, 2)))
        assert state.track_id == 1
        assert np.hypot(*(state.position - p)) < 0.12, f"identity lost at t={t:.2f}"
    assert state.loss_events == 0


def test_bystander_outside_the_gate_is_never_taken() -> None:
    """The target is hidden for 0.4 s while a bystander stands 1.5 m away: the track coasts instead."""
    tracker = started(-DT, (2.0, 0.0))
    for t in frames(1.0):
        tracker.update(t, [walk(t, (2.0, 0.0), (0.5, 0.0))])
    hidden = frames(0.4, 1.0)
    for t in hidden:
        state = tracker.update(t, [[2.5 + 0.5 * t, 1.5]])
        assert not state.measured
        assert tracker.gate(t) < 1.5
    assert np.hypot(*(state.position - walk(hidden[-1], (2.0, 0.0), (0.5, 0.0)))) < 0.1
    state = tracker.update(1.4, [walk(1.4, (2.0, 0.0), (0.5, 0.0)), [3.2, 1.5]])
    assert state.measured and state.track_id == 1 and state.loss_events == 0
    assert np.hypot(*(state.position - walk(1.4, (2.0, 0.0), (0.5, 0.0)))) < 0.05


def test_gaps_shorter_than_the_timeout_raise_no_event() -> None:
    tracker = started(-DT, (2.0, 0.0))
    t = 0.0
    for _ in range(5):
        for t in frames(0.5, t):
            state = tracker.update(t, [walk(t, (2.0, 0.0), (0.8, 0.0))])
        for t in frames(0.4, t + DT)[:-1]:  # detections missing for just under 0.4 s
            state = tracker.update(t, np.zeros((0, 2)))
            assert not state.measured and not state.lost
        t += DT
    state = tracker.update(t, [walk(t, (2.0, 0.0), (0.8, 0.0))])
    assert state.measured and state.loss_events == 0 and state.track_id == 1


def test_loss_after_half_a_second_is_one_event_then_reacquired() -> None:
    tracker = started(-DT, (2.0, 0.0))
    for t in frames(1.0):
        tracker.update(t, [walk(t, (2.0, 0.0), (0.6, 0.0))])
    last_seen = frames(1.0)[-1]
    states: list[TrackState] = []
    for t in frames(1.2, last_seen + DT):
        states.append(tracker.update(t, np.zeros((0, 2))))
    lost_at = [s.t for s in states if s.lost]
    assert lost_at and lost_at[0] - last_seen == pytest.approx(CFG.loss_timeout_s, abs=DT)
    assert all(s.lost for s in states if s.t >= lost_at[0])
    assert {s.loss_events for s in states} == {0, 1}
    # The person reappears where they stopped, within the grown gate around the coasted prediction.
    t = states[-1].t + DT
    assert tracker.gate(t) == pytest.approx(min(CFG.gate_m + 1.5 * (t - last_seen), LOST_MAX_GATE))
    reappear = walk(last_seen, (2.0, 0.0), (0.6, 0.0)) + (0.3, 0.1)
    state = tracker.update(t, [reappear])
    assert state.measured and not state.lost and state.track_id == 1 and state.loss_events == 1
    # A second loss is a second event.
    for t in frames(0.6, t + DT):
        state = tracker.update(t, np.zeros((0, 2)))
    assert state.lost and state.loss_events == 2


def test_velocity_decays_while_lost() -> None:
    tracker = started(-DT, (2.0, 0.0))
    for t in frames(1.0):
        tracker.update(t, [walk(t, (2.0, 0.0), (1.0, 0.0))])
    for t in frames(3.0, 1.0):
        state = tracker.update(t, np.zeros((0, 2)))
    assert state.lost
    assert np.hypot(*state.velocity) < 0.2
    # It coasted about loss_timeout at full speed and then ~1 s of decaying speed: not 3 m further.
    assert 3.0 < state.position[0] < 4.8


def test_the_gate_grows_at_walking_speed_while_lost_and_no_further() -> None:
    """Tracked, the gate stops at MAX_GATE; lost, it goes on growing at walking speed up to LOST_MAX_GATE: a
    person found 5.5 m from where the track was lost is taken up once they could have walked there."""
    tracker = started(-DT, (1.5, 0.0))
    for t in frames(0.5):
        tracker.update(t, [[1.5, 0.0]])
    last_seen = frames(0.5)[-1]
    assert tracker.gate(last_seen + 2.0) == MAX_GATE  # still tracked: the cap while tracked
    someone = np.array([[7.0, 0.0]])
    t = last_seen
    for t in frames(2.0, last_seen + DT):
        state = tracker.update(t, [])
    assert state.lost and tracker.gate(t + 60.0) == LOST_MAX_GATE
    for t in frames(2.0, t + DT):
        state = tracker.update(t, someone)
        if state.measured:
            break
    assert state.measured and state.track_id == 1 and state.loss_events == 1
    assert CFG.gate_m + 1.5 * (t - last_seen) == pytest.approx(5.5, abs=0.1)  # as soon as they could be there


def test_deterministic_and_predict_is_side_effect_free() -> None:
    rng = np.random.default_rng(3)
    ts = frames(2.0)
    dets = [walk(t, (2.0, 0.0), (0.5, 0.5)) + rng.normal(0.0, 0.05, 2) for t in ts]
    a, b = started(-DT, dets[0]), started(-DT, dets[0])
    for t, d in zip(ts, dets):
        a.predict(t + 0.3)
        sa, sb = a.update(t, [d]), b.update(t, [d])
        assert np.array_equal(sa.position, sb.position) and np.array_equal(sa.velocity, sb.velocity)
    assert np.array_equal(a.predict(5.0), a.predict(5.0))


def test_non_finite_detections_are_ignored() -> None:
    tracker = started(-DT, (2.0, 0.0))
    state = tracker.update(0.0, [[np.nan, 1.0], [2.0, 0.0], [np.inf, 0.0]])
    assert state.detection == 1 and np.allclose(state.position, (2.0, 0.0), atol=0.01)
