"""Pan-axis control law (equations 6-9)."""

from __future__ import annotations

import math

import pytest

from pfd.config import PanConfig
from pfd.control.pan import PanController
from pfd.geometry import wrap_angle

# A huge acceleration limit so that single steps show the bare control law.
FREE = PanConfig(max_accel_deg=20000.0)


def test_p_term_turns_toward_the_person() -> None:
    pan = PanController(FREE)
    assert pan.step(0.0, 0.1, 0.0, 0.0) == pytest.approx(FREE.kp * 0.1)
    pan.reset()
    assert pan.step(0.0, -0.1, 0.0, 0.0) == pytest.approx(-FREE.kp * 0.1)
    assert pan.phase == "track"


def test_first_call_has_no_counter_rotation() -> None:
    pan = PanController(FREE)
    assert pan.step(5.0, 0.0, 1.0, 0.0) == 0.0


def test_counter_rotation_cancels_robot_turn() -> None:
    pan = PanController(FREE)
    pan.step(0.0, 0.0, 0.0, 0.0)
    # Robot turned +0.05 rad in 0.1 s: 0.5 rad/s, the camera must turn at -0.5 rad/s (equation 9).
    assert pan.step(0.1, 0.02, 0.05, 0.0) == pytest.approx(FREE.kp * 0.02 - 0.5)


def test_counter_rotation_wraps_across_pi() -> None:
    pan = PanController(FREE)
    pan.step(0.0, 0.0, math.pi - 0.01, 0.0)
    assert pan.step(0.1, 0.0, -math.pi + 0.01, 0.0) == pytest.approx(-0.2)


def test_non_advancing_time_does_not_divide_by_zero() -> None:
    pan = PanController(FREE)
    pan.step(1.0, 0.0, 0.0, 0.0)
    assert pan.step(1.0, 0.0, 0.3, 0.0) == 0.0
    pan.reset()
    pan.step(1.0, 0.0, 0.0, 0.0)
    assert pan.step(0.5, 0.0, 0.3, 0.0) == 0.0  # time went back: re-seeded, not differentiated


def test_loss_holds_then_returns_to_neutral() -> None:
    pan = PanController(FREE)
    tracked = pan.step(0.0, 0.2, 0.0, 0.5)
    for t in (0.1, 0.3, 0.5):
        assert pan.step(t, None, 0.0, 0.5) == tracked
        assert pan.phase == "hold"
    rate = pan.step(0.6, None, 0.0, 0.5)
    assert pan.phase == "neutral"
    assert rate == pytest.approx(FREE.return_gain * -0.5)
    # Neutral is relative to the robot: a turning robot adds no counter-rotation.
    assert pan.step(0.7, None, 0.3, 0.5) == pytest.approx(FREE.return_gain * -0.5)


def test_never_seen_goes_neutral() -> None:
    pan = PanController(FREE)
    assert pan.step(0.0, None, 0.0, -0.4) == pytest.approx(FREE.return_gain * 0.4)
    assert pan.phase == "neutral"


def test_rate_is_clamped() -> None:
    pan = PanController(FREE)
    assert pan.step(0.0, 3.0, 0.0, 0.0) == pytest.approx(FREE.max_rate)
    pan.reset()
    assert pan.step(0.0, -3.0, 0.0, 0.0) == pytest.approx(-FREE.max_rate)


def test_acceleration_is_limited() -> None:
    cfg = PanConfig(max_accel_deg=600.0)
    pan = PanController(cfg)
    pan.step(0.0, 0.0, 0.0, 0.0)
    rate = pan.step(0.01, 1.0, 0.0, 0.0)
    assert rate == pytest.approx(cfg.max_accel * 0.01)
    assert pan.step(0.01, 1.0, 0.0, 0.0) == pytest.approx(rate)  # no time, no change


def test_never_commands_past_the_soft_limit() -> None:
    cfg = PanConfig(limit_deg=90.0, max_accel_deg=20000.0)
    pan = PanController(cfg)
    assert pan.step(0.0, 0.5, 0.0, cfg.limit) == 0.0
    assert pan.step(0.1, 0.5, 0.0, cfg.limit + 0.05) == 0.0
    assert pan.step(0.2, -0.5, 0.0, cfg.limit) < 0.0  # moving back out is allowed
    pan.reset()
    assert pan.step(0.0, -0.5, 0.0, -cfg.limit) == 0.0
    # Near the limit the axis brakes so that it can stop there.
    pan.reset()
    near = pan.step(0.0, 2.0, 0.0, cfg.limit - 1e-4)
    assert 0.0 < near <= math.sqrt(2.0 * cfg.max_accel * 1e-4) + 1e-12


def test_closed_loop_keeps_a_walking_person_centred_while_robot_turns() -> None:
    """Simulate the axis: the robot spins at 1 rad/s while the person walks around it."""
    cfg = PanConfig()
    pan = PanController(cfg)
    dt, pan_angle, robot_theta = 1.0 / 30.0, 0.0, 0.0
    errors = []
    for k in range(90):  # 3 s: the pan angle stays inside its range
        t = k * dt
        person_heading = 0.3 * t  # direction of the person in F0, seen from the (fixed) robot position
        bearing = float(wrap_angle(person_heading - robot_theta - pan_angle))
        rate = pan.step(t, bearing, robot_theta, pan_angle)
        pan_angle += rate * dt
        robot_theta += 1.0 * dt
        errors.append(abs(bearing))
    # The lag is that of the person's own motion, 0.3/Kp = 0.075 rad; without counter-rotation the loop
    # would lag the motion relative to the turning robot, |0.3 - 1.0|/Kp = 0.175 rad.
    assert max(errors[30:]) < 0.08
