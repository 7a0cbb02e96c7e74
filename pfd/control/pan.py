"""Pan-axis control (equations 6-9): keep the depth camera pointed at the person.

Sign convention. The paper writes the P term as ``Kp * (target - bearing)`` with target 0. Here angles are
REP-103 (counter-clockwise positive) for the bearing in Fk (equation 2, ``atan2(y, x)``) and for the pan
angle theta_k(Fm) alike: a person at a positive bearing is to the camera's left, and the camera turns
toward them with a positive pan rate. The P term is therefore ``+Kp * bearing``; the paper's minus sign
belongs to its own angle convention, and its gain and behaviour are unchanged.

Counter-rotation (equations 8-9): the camera's heading in F0 is theta_m + theta_k, so to hold it while the
robot turns at theta_m' the pan axis must turn at -theta_m'. That rate is estimated from two successive
headings, exactly as equation 8 does.
"""

from __future__ import annotations

import math
from typing import Literal

from pfd.config import PanConfig
from pfd.geometry import wrap_angle

PanPhase = Literal["track", "hold", "neutral"]


class PanController:
    """Rate command of the pan axis from the person's bearing in Fk and the robot's heading in F0.

    Phases: ``track`` (person seen: equation 9), ``hold`` (person lost for at most ``loss_hold_s``: the
    last tracking command is repeated, as the paper does) and ``neutral`` (lost longer, or never seen:
    return to theta_k(Fm) = 0 with ``return_gain``; neutral is relative to the robot, so no
    counter-rotation). Every command is clamped to ``max_rate``, changed by at most ``max_accel * dt`` per
    call, and braked so that the axis can stop at the soft limit ``+/- limit`` (never driven further in).
    """

    def __init__(self, cfg: PanConfig) -> None:
        self._cfg = cfg
        self.reset()

    def reset(self) -> None:
        """Forget all history (a fresh start: no counter-rotation, nothing to hold)."""
        self._heading_t: float | None = None
        self._heading: float = 0.0
        self._seen_t: float | None = None
        self._held: float = 0.0
        self._last_t: float | None = None
        self._last_rate: float = 0.0
        self._phase: PanPhase = "neutral"

    @property
    def phase(self) -> PanPhase:
        """The phase of the last :meth:`step`."""
        return self._phase

    def step(self, t: float, bearing_fk: float | None, robot_theta: float, pan_angle: float) -> float:
        """The pan rate command (rad/s) at time ``t``.

        ``t`` is the time of the ``robot_theta`` reading (equation 8 differentiates headings over their own
        times); ``bearing_fk`` is the person's bearing in Fk, or None when there is no estimate;
        ``pan_angle`` is the measured theta_k(Fm).
        """
        cfg = self._cfg
        counter_rotation = -self._robot_rate(t, robot_theta)
        if bearing_fk is not None:
            self._phase = "track"
            self._seen_t = t
            raw = cfg.kp * bearing_fk + counter_rotation
        elif self._seen_t is not None and t - self._seen_t <= cfg.loss_hold_s:
            self._phase = "hold"
            raw = self._held
        else:
            self._phase = "neutral"
            raw = cfg.return_gain * (0.0 - pan_angle)
        rate = self._limit(t, raw, pan_angle)
        if bearing_fk is not None:
            self._held = rate
        return rate

    def _robot_rate(self, t: float, theta: float) -> float:
        """Equation 8, with the heading difference wrapped; 0 on the first call or a non-advancing time."""
        if self._heading_t is None or t < self._heading_t:
            self._heading_t, self._heading = t, theta
            return 0.0
        dt = t - self._heading_t
        if dt <= 0.0:
            return 0.0
        rate = float(wrap_angle(theta - self._heading)) / dt
        self._heading_t, self._heading = t, theta
        return rate

    def _limit(self, t: float, raw: float, pan_angle: float) -> float:
        cfg = self._cfg
        rate = min(max(raw, -cfg.max_rate), cfg.max_rate)
        if self._last_t is not None and t >= self._last_t:
            step = cfg.max_accel * (t - self._last_t)
            rate = min(max(rate, self._last_rate - step), self._last_rate + step)
        # Braking toward the soft limit at max_accel: zero at (or past) the limit, never further in.
        rate = min(rate, math.sqrt(2.0 * cfg.max_accel * max(0.0, cfg.limit - pan_angle)))
        rate = max(rate, -math.sqrt(2.0 * cfg.max_accel * max(0.0, cfg.limit + pan_angle)))
        self._last_t, self._last_rate = t, rate
        return rate
