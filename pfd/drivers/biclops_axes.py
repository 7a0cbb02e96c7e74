"""The Biclops's two axes as pfd sees them: units and set-up from the configuration, the readings of a
unit, and the home state file that lets a restarted daemon skip homing.

Every conversion between radians and the PMD chip's counts, 16.16 speeds and accelerations sits in
:class:`AxisUnits`; the device (:mod:`pfd.drivers.biclops`) speaks radians at its API.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

from pfd.config import BiclopsConfig, PanConfig
from pfd.drivers.pmd.tables import BAUD_CODES, Event
from pfd.errors import ConfigError

TAU = 2.0 * math.pi
PAN, TILT = 0, 1
AXIS_NAMES = ("pan", "tilt")
HALT_SPEED_WORD = 1
"""Rate 0 in pseudo-velocity is a move to where the axis is at the smallest speed the Navigator accepts."""
MIN_ACCEL_WORD = 2
"""The Navigator refuses accelerations below 2 (16.16 counts/cycle^2)."""


# --- units and axis set-up -------------------------------------------------------------------------------


@dataclass(frozen=True)
class AxisUnits:
    """The one place where pfd units (rad, rad/s, rad/s^2, pfd sign) meet an axis' chip units.

    Positions are encoder counts; speeds and accelerations are 16.16 fixed point per chip cycle T (read
    from the unit with GetSampleTime), as the PMD profile registers hold them.
    """

    counts_per_rev: int
    sample_time_s: float
    sign: int = 1

    def _counts_f(self, angle: float) -> float:
        return abs(angle) / TAU * self.counts_per_rev

    def counts(self, angle: float) -> int:
        """Encoder counts of an angle in the pfd frame, truncated toward zero (as the vendor library does)."""
        return self.direction(angle) * int(round(self._counts_f(angle), 6))

    def direction(self, value: float) -> int:
        """+1 or -1: the way encoder counts go for a positive or negative pfd-frame angle or rate."""
        return self.sign if value > 0 else -self.sign

    def angle(self, counts: int) -> float:
        """The pfd-frame angle (rad) of an encoder reading."""
        return self.sign * counts * TAU / self.counts_per_rev

    def velocity_word(self, speed: float) -> int:
        """A trapezoidal speed |speed| (rad/s); never below 1, which the Navigator requires."""
        return max(HALT_SPEED_WORD, int(self._counts_f(speed) * self.sample_time_s * 65536))

    def acceleration_word(self, accel: float) -> int:
        """An acceleration |accel| (rad/s^2); never below 2, which the Navigator requires."""
        return max(MIN_ACCEL_WORD, int(self._counts_f(accel) * self.sample_time_s**2 * 65536))


@dataclass(frozen=True)
class Axis:
    """One axis' settings in chip units, derived from the config once T is known."""

    name: str
    index: int
    units: AxisUnits
    soft_limit: int
    travel: int
    home_active_low: bool
    home_width: int
    home_offset: int
    home_speed: float
    home_accel: float
    run_speed: float
    run_accel: float
    home_filter: tuple[int, ...]
    run_filter: tuple[int, ...]
    home_error_limit: int
    run_error_limit: int


def _counts_per_rev(cfg: BiclopsConfig) -> tuple[int, int]:
    if cfg.pan_counts_per_rev == 0:
        raise ConfigError(
            "biclops",
            "pan_counts_per_rev",
            "not set: give this unit's encoder resolution (12000 or 20000 counts/rev on known units; "
            "see the unit's BiclopsDefault.cfg, counts/encodercycle x encodercycles/axiscycle)",
        )
    return cfg.pan_counts_per_rev, cfg.tilt_counts_per_rev or cfg.pan_counts_per_rev


def check_config(cfg: BiclopsConfig) -> None:
    """Refuse, with the key to fix, what the unit could not take."""
    _counts_per_rev(cfg)
    for key in ("power_on_baud", "target_baud"):
        if getattr(cfg, key) not in BAUD_CODES:
            raise ConfigError("biclops", key, f"{getattr(cfg, key)} is not a Navigator rate ({sorted(BAUD_CODES)})")
    for rate in cfg.baud_search:
        if rate not in BAUD_CODES:
            raise ConfigError("biclops", "baud_search", f"{rate} is not a Navigator rate ({sorted(BAUD_CODES)})")
    for key in ("pan_home_filter", "pan_run_filter", "tilt_home_filter", "tilt_run_filter"):
        kp, kd, ki, il, ol = getattr(cfg, key)
        if not all(0 <= g <= 0xFFFF for g in (kp, kd, ki, ol)) or not 0 <= il <= 0xFFFF_FFFF:
            raise ConfigError("biclops", key, "gains and motor limit are 0..65535, the integration limit 0..2^32-1")


def _soft_limit_deg(hard_deg: float, pad_deg: float) -> float:
    """Soft limits sit ``pad`` inside the hard stops; a zero pad means 2 % of the half range."""
    return hard_deg - (pad_deg if pad_deg > 0 else 0.02 * hard_deg)


def _axis(
    cfg: BiclopsConfig, index: int, units: AxisUnits, soft_deg: float, run_speed: float, run_accel: float
) -> Axis:
    name = AXIS_NAMES[index]

    def key(suffix: str) -> Any:
        return getattr(cfg, f"{name}_{suffix}")

    def counts(deg: float) -> int:
        return abs(units.counts(math.radians(deg)))

    return Axis(
        name=name,
        index=index,
        units=units,
        soft_limit=counts(soft_deg),
        travel=counts(2 * key("hard_limit_deg")),
        home_active_low=key("home_active_low"),
        home_width=key("home_width_counts"),
        home_offset=key("home_offset_counts"),
        home_speed=math.radians(key("home_speed_deg")),
        home_accel=math.radians(key("home_accel_deg")),
        run_speed=run_speed,
        run_accel=run_accel,
        home_filter=tuple(key("home_filter")),
        run_filter=tuple(key("run_filter")),
        home_error_limit=counts(cfg.home_error_limit_deg),
        run_error_limit=counts(cfg.run_error_limit_deg),
    )


def configured_axes(cfg: BiclopsConfig, pan: PanConfig, sample_time_s: float) -> tuple[Axis, Axis]:
    """Both axes' settings; pan runs at the pan section's rate and acceleration limits and range."""
    pan_cpr, tilt_cpr = _counts_per_rev(cfg)
    pan_soft = min(_soft_limit_deg(cfg.pan_hard_limit_deg, cfg.soft_limit_pad_deg), pan.limit_deg)
    tilt_soft = _soft_limit_deg(cfg.tilt_hard_limit_deg, cfg.soft_limit_pad_deg)
    return (
        _axis(cfg, PAN, AxisUnits(pan_cpr, sample_time_s, cfg.pan_sign), pan_soft, pan.max_rate, pan.max_accel),
        _axis(
            cfg,
            TILT,
            AxisUnits(tilt_cpr, sample_time_s),
            tilt_soft,
            math.radians(cfg.tilt_run_speed_deg),
            math.radians(cfg.tilt_run_accel_deg),
        ),
    )


def clamp(value: float, limit: float) -> float:
    return max(-limit, min(limit, value))


# --- readings ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PanTiltSample:
    """Both axes' measured positions; ``t`` is the midpoint of the read-back on the driver's clock."""

    pan: float
    tilt: float
    pan_counts: int
    tilt_counts: int
    t: float


@dataclass(frozen=True)
class AxisStatus:
    """What one axis reports about itself."""

    events: Event
    motion_error: bool
    at_limit: bool
    motion_complete: bool
    motor_on: bool
    amp_enabled: bool
    homed: bool


class UserIO(NamedTuple):
    """The TRACLabs user-I/O register; the E-stop bit reads 0 while the E-stop is engaged."""

    raw: int
    estop: bool


# --- home state file ---------------------------------------------------------------------------------------


def write_home_file(path: Path, positions: dict[str, tuple[int, int]]) -> None:
    """Store each axis' position (counts) and counts/rev, atomically."""
    lines = ["# pfd Biclops home state: axis, position (counts), counts per revolution"]
    lines += [f"{name} {counts} {cpr}" for name, (counts, cpr) in positions.items()]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, path)


def read_home_file(path: Path) -> dict[str, tuple[int, int]]:
    """The positions stored by :func:`write_home_file`; ConfigError if missing or malformed."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(
            "biclops", "home_file", f"cannot read {path} ({exc.strerror}); home on the sensors once"
        ) from None
    out: dict[str, tuple[int, int]] = {}
    for line in text.splitlines():
        fields = line.split("#", 1)[0].split()
        if not fields:
            continue
        if len(fields) != 3 or fields[0] not in AXIS_NAMES:
            raise ConfigError("biclops", "home_file", f"{path}: malformed line {line!r}")
        try:
            out[fields[0]] = (int(fields[1]), int(fields[2]))
        except ValueError:
            raise ConfigError("biclops", "home_file", f"{path}: malformed line {line!r}") from None
    if set(out) != set(AXIS_NAMES):
        raise ConfigError("biclops", "home_file", f"{path} does not hold both axes")
    return out
