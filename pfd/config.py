"""pfd configuration: one TOML file, every parameter with the paper's value as its default.

Loading validates strictly: an unknown key, a wrong type or an out-of-range value raises a
:class:`~pfd.errors.ConfigError` naming the file, the dotted key and the reason. Angles are given in
degrees in the file (as people write them) and exposed in radians by properties.
"""

from __future__ import annotations

import ipaddress
import math
import os
import stat
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Literal, cast

import tomli_w
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from pfd.errors import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

G = 9.80665  # standard gravity, m/s^2


class Section(BaseModel):
    """A strict, immutable configuration section."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, validate_default=True, allow_inf_nan=False)


BAUD_RANGE = (300, 4_000_000)
"""Serial rates pfd accepts (baud): what USB-serial adapters can be set to."""
Baud = Annotated[int, Field(ge=BAUD_RANGE[0], le=BAUD_RANGE[1])]
Coordinate = Annotated[float, Field(ge=-1000.0, le=1000.0)]  # of a pose on a map: m, or rad for its yaw


def _in_order(section: Section, low: str, high: str, strict: bool = True) -> None:
    """Refuse a section whose key ``low`` is not below (``strict``) or at most ``high``: two keys that
    contradict each other."""
    a, b = getattr(section, low), getattr(section, high)
    if (a >= b) if strict else (a > b):
        raise ValueError(f"{low} {a:g} must {'be below' if strict else 'not exceed'} {high} {b:g}")


def _float(default: float, description: str, **bounds: float) -> Any:
    return Field(default, description=description, **cast("dict[str, Any]", bounds))  # ge, gt, le or lt


class FollowerConfig(Section):
    """Morin-Samson path follower (equation 1) and distance keeping."""

    u1: float = _float(0.5, "nominal longitudinal speed u1 (m/s)", ge=0.05, le=2.0)
    k0: float = _float(20.0, "lateral gain k0 of equation 1 (1/m^2)", ge=0.1, le=200)
    l1: float = _float(0.15, "control point P ahead of Pm, l1 (m)", ge=0.02, le=1.0)
    l2: float = _float(0.0, "control point P left of Pm, l2 (m)", ge=-0.5, le=0.5)
    theta_e_max_deg: float = _float(60.0, "heading error that starts the recovery procedure (deg)", ge=5, lt=90)
    follow_distance: float = _float(1.0, "distance kept behind the person along the path (m)", ge=0.3, le=5.0)
    decel: float = _float(0.4, "deceleration used to close in on the follow distance (m/s^2)", ge=0.05, le=3.0)
    time_gap_s: float = _float(0.5, "the gap kept grows by the person's speed times this (s): the cruise gap", ge=0, le=3.0)
    gap_gain: float = _float(1.0, "speed added per metre of gap beyond the cruise gap, up to robot.max_v (1/s)", ge=0.05, le=10.0)
    max_lateral_accel: float = _float(0.8, "lateral acceleration bound that limits the speed where the path turns (m/s^2)", ge=0.05, le=5.0)
    lookback_m: float = _float(0.5, "how far behind its last closest point the follower may search (m)", ge=0, le=5)
    lookahead_m: float = _float(1.5, "how far ahead of its last closest point the follower may search (m)", ge=0.1, le=20)
    recovery_tolerance: float = _float(0.10, "recovery ends within this distance of the target point (m)", ge=0.01, le=1)

    @property
    def theta_e_max(self) -> float:
        return math.radians(self.theta_e_max_deg)


class PanConfig(Section):
    """Pan-axis control (equations 6-9) and the unit's limits."""

    kp: float = _float(4.0, "P gain on the person's bearing in Fk, Kp,pan (1/s)", ge=0.1, le=50)
    max_rate_deg: float = _float(170.0, "maximum pan rate (deg/s)", ge=1, le=1000)
    max_accel_deg: float = _float(3000.0, "maximum pan acceleration (deg/s^2)", ge=10, le=20000)
    limit_deg: float = _float(180.0, "pan range is +/- this angle (deg)", ge=5, le=180)
    loss_hold_s: float = _float(0.5, "after losing the person, keep the last rate for this long (s)", ge=0, le=5)
    return_gain: float = _float(2.0, "P gain used to return to 0 deg after a loss (1/s)", ge=0.1, le=50)

    @property
    def max_rate(self) -> float:
        return math.radians(self.max_rate_deg)

    @property
    def max_accel(self) -> float:
        return math.radians(self.max_accel_deg)

    @property
    def limit(self) -> float:
        return math.radians(self.limit_deg)


class PathConfig(Section):
    """Path generation from person positions (section III-D)."""

    max_accel_g: float = _float(1.0, "points implying a larger acceleration are ignored (g)", ge=0.05, le=10)
    max_speed: float = _float(1.5, "points implying a larger speed are ignored (m/s)", ge=0.1, le=10)
    jitter_radius: float = _float(0.15, "points closer than this to the previous one are ignored (m)", ge=0, le=2)
    smoothing_span: int = Field(5, description="moving-average span (odd number of points)", ge=1, le=51)
    spacing: float = _float(0.02, "interval of the points sent to the follower (m)", gt=0.001, le=0.5)
    reseed_after: int = Field(
        5, description="this many successive rejected points that agree with each other restart the filters", ge=2, le=100
    )

    @property
    def max_accel(self) -> float:
        return self.max_accel_g * G

    @model_validator(mode="after")
    def _centred_average(self) -> PathConfig:
        if self.smoothing_span % 2 == 0:
            raise ValueError(f"smoothing_span {self.smoothing_span} must be odd: a centred moving average")
        return self


class SafetyConfig(Section):
    """Obstacle speed scaling from the laser (section III-A)."""

    stop_distance: float = _float(0.3, "stop at this distance from an obstacle (m)", ge=0.05, le=3)
    slow_distance: float = _float(1.0, "start slowing at this distance (m)", ge=0.1, le=10)
    corridor_margin: float = _float(0.05, "lateral margin added to the footprint when looking ahead (m)", ge=0, le=1)
    min_returns_ahead: float = _float(
        0.3, "a scan with a smaller share of valid returns among its beams ahead is blind (covered, dazzled, nothing in range): the base stops",
        ge=0, le=1,
    )
    ahead_deg: float = _float(60.0, "beams within this angle of the scanner's forward axis are the ones ahead (deg)", ge=5, le=135)
    detour_below: float = _float(0.5, "a command the laser would slow below this share of its speed for detour_after_s is taken past the obstacle on an arc (0: never)", ge=0, le=1)
    detour_after_s: float = _float(0.5, "... after this long (s)", ge=0, le=10)

    @model_validator(mode="after")
    def _slows_before_it_stops(self) -> SafetyConfig:
        _in_order(self, "stop_distance", "slow_distance")
        return self


class TrackingConfig(Section):
    """Person detection and tracking."""

    loss_timeout_s: float = _float(0.5, "no estimate for this long is a loss-of-track event (s)", ge=0.05, le=10)
    gate_m: float = _float(0.6, "association gate around the predicted position (m)", ge=0.05, le=5)
    engage_s: float = _float(2.0, "a person engages (becomes the target) by standing still this long in front of the robot (s)", ge=0.1, le=30)
    engage_min_range: float = _float(0.8, "... at least this far from the camera (m)", ge=0.3, le=10)
    engage_max_range: float = _float(2.5, "... at most this far (m)", ge=0.5, le=10)
    engage_max_bearing_deg: float = _float(20.0, "... and at most this far off the camera axis (deg)", ge=1, le=90)
    engage_still_m: float = _float(0.25, "standing still: staying within this distance of where they first stood (m)", ge=0.02, le=2)
    acquire_max_range: float = _float(3.5, "`pfd follow` takes the nearest person at most this far ahead (m)", ge=0.5, le=10)
    acquire_max_bearing_deg: float = _float(35.0, "... and at most this far off the camera axis (deg)", ge=1, le=180)
    follow_window_s: float = _float(5.0, "`pfd follow` waits this long for a person in front (s)", ge=0.5, le=60)
    signature_height_tolerance: float = _float(0.1, "a lost target is taken up again only by a person this close to its height (m)", ge=0.01, le=1)
    signature_width_tolerance: float = _float(0.12, "... and at most this much wider across the shoulders (m)", ge=0.01, le=1)
    process_noise: float = _float(2.0, "white-acceleration noise of the motion model (m/s^2)", ge=0.01, le=50)
    measurement_noise: float = _float(0.08, "standard deviation of a detection (m)", ge=0.005, le=2)
    search_s: float = _float(10.0, "after losing the target, the robot drives on along their path and looks for them this long, then stops and waits (s)", ge=0.5, le=600)
    search_distance_m: float = _float(2.0, "... and on past where they were last seen, along their heading, at most this far (m)", ge=0, le=20)
    carry_s: float = _float(3.0, "a tracked target no full-body detection finds (bending, sitting, too close for the head to be in view) is followed by the points where it stands for at most this long (s)", ge=0, le=30)

    @model_validator(mode="after")
    def _engagement_zone(self) -> TrackingConfig:
        _in_order(self, "engage_min_range", "engage_max_range")
        return self


class DetectorConfig(Section):
    """Depth-only person detector."""

    stride: int = Field(2, description="use every stride-th sensor pixel in each direction", ge=1, le=16)
    min_valid_fraction: float = _float(
        0.1, "a frame with a smaller share of pixels holding depth (covered, blinded) is not used: the camera counts as silent", ge=0, le=1
    )
    cell: float = _float(0.06, "ground-plane grid cell (m)", gt=0.01, le=0.5)
    min_point_height: float = _float(0.15, "ignore points lower than this (floor) (m)", ge=0, le=1)
    max_point_height: float = _float(2.4, "ignore points higher than this (m)", gt=0.5, le=4)
    min_person_height: float = _float(1.1, "a person is at least this tall (m)", ge=0.5, le=2.5)
    max_person_height: float = _float(2.3, "a person is at most this tall (m)", gt=0.5, le=3)
    max_person_width: float = _float(0.9, "a person's body is at most this wide: points farther than half of it from the head's axis are not theirs, arms at shoulder height and above excepted (m)", gt=0.1, le=3)
    min_points: int = Field(40, description="a person has at least this many points (at stride 1)", ge=1)
    max_range: float = _float(4.5, "ignore points farther than this (m)", gt=0.5, le=10)
    floor_fit: bool = Field(True, description="fit the floor plane in every frame (false: trust the mount's height and tilt)")
    floor_max_tilt_error_deg: float = _float(15.0, "a fitted floor's normal is at most this far from the mount's (deg)", ge=0.5, le=45)
    floor_max_height_error: float = _float(0.5, "a fitted floor is at most this far from the mount's camera height (m)", ge=0.01, le=2)

    @model_validator(mode="after")
    def _heights_in_order(self) -> DetectorConfig:
        order = (self.min_point_height, self.min_person_height, self.max_person_height, self.max_point_height)
        if not (order[0] < order[1] < order[2] <= order[3]):
            raise ValueError(
                "heights must be in order, min_point_height < min_person_height < max_person_height <= max_point_height: got "
                + " < ".join(f"{h:g}" for h in order)
            )
        return self


class RobotConfig(Section):
    """Geometry and limits of the robot (robuLAB10 with the Biclops and Kinect on its mast)."""

    width: float = _float(0.4, "footprint width (m)", ge=0.02, le=3)
    front: float = _float(0.25, "footprint extends this far ahead of Pm (m)", ge=0.01, le=3)
    rear: float = _float(0.25, "footprint extends this far behind Pm (m)", ge=0.01, le=3)
    max_v: float = _float(1.0, "base linear speed limit (m/s)", ge=0.05, le=5)
    max_omega: float = _float(2.0, "base angular speed limit (rad/s)", ge=0.05, le=10)
    max_accel: float = _float(1.0, "base linear acceleration limit (m/s^2)", ge=0.05, le=10)
    max_alpha: float = _float(4.0, "base angular acceleration limit (rad/s^2)", ge=0.05, le=50)
    kinect_x: float = _float(-0.08, "Pk(Fm) x: pan axis / Kinect position (m)", ge=-2, le=2)
    kinect_y: float = _float(0.0, "Pk(Fm) y (m)", ge=-2, le=2)
    camera_height: float = _float(1.3, "Kinect optical centre above the floor (m)", gt=0.2, le=3)
    camera_tilt_deg: float = _float(0.0, "Kinect pitch on its mount, positive looking down (deg); the floor fit starts from it", ge=-45, le=45)
    laser_x: float = _float(0.2, "S300 position in Fm, x (m)", ge=-2, le=2)
    laser_y: float = _float(0.0, "S300 position in Fm, y (m)", ge=-2, le=2)
    laser_height: float = _float(0.24, "S300 scan plane above the floor (m)", ge=0.02, le=2)

    @property
    def camera_tilt(self) -> float:
        return math.radians(self.camera_tilt_deg)

    @property
    def kinect_fm(self) -> tuple[float, float]:
        return (float(self.kinect_x), float(self.kinect_y))


class LoopConfig(Section):
    """The daemon's control loop."""

    rate_hz: float = _float(30.0, "fixed loop rate (Hz)", gt=1, le=200)
    scan_stale_s: float = _float(0.2, "a scan older than this stops the base (s)", ge=0.05, le=5)
    odom_stale_s: float = _float(0.2, "odometry older than this stops the base (s)", ge=0.02, le=5)
    depth_stale_s: float = _float(0.5, "a depth frame older than this is not used (s)", ge=0.04, le=5)
    pan_stale_s: float = _float(0.2, "a frame is not used unless a pan reading this close to its time exists (s)", ge=0.01, le=5)
    overrun_stop_s: float = _float(0.1, "a tick that starts this much after its deadline commands zero motion (s)", ge=0.01, le=5)


class SimConfig(Section):
    """The world simulation used by `pfd sim` and `pfd trial`."""

    seed: int = Field(0, description="seed of the first run", ge=0)
    odom_noise_v: float = _float(0.02, "odometry speed noise, fraction of v", ge=0, le=1)
    odom_noise_omega: float = _float(0.02, "odometry turn-rate noise, fraction of omega", ge=0, le=1)
    laser_noise_m: float = _float(0.01, "laser range noise, standard deviation (m); ranges are then reported in whole centimetres, as the S300 does", ge=0, le=1)
    depth_noise_m: float = _float(0.0015, "depth noise at 1 m; grows with range squared (m)", ge=0, le=0.5)
    depth_dropout: float = _float(0.02, "fraction of depth pixels missing", ge=0, le=0.9)
    render_stride: int = Field(2, description="render every stride-th pixel of the 512x424 image (equal to detector.stride: the pixels the detector reads)", ge=1, le=8)
    camera_rate_hz: float = _float(30.0, "depth frame rate (Hz)", ge=1, le=120)
    laser_rate_hz: float = _float(25.0, "scan rate (Hz)", ge=1, le=100)
    physics_hz: float = _float(120.0, "world integration rate (Hz)", ge=30, le=2000)
    max_time_s: float = _float(180.0, "a trial gives up after this much simulated time (s)", gt=1, le=3600)
    settle_s: float = _float(3.0, "a trial ends this long after the robot stops past the person's end (s)", ge=0, le=60)


class BiclopsConfig(Section):
    """TRACLabs Biclops pan-tilt unit (PMD protocol over USB-serial); defaults from the vendor's BiclopsDefault.cfg."""

    port: str = Field("/dev/pfd-biclops", description="serial port: the stable name systemd/60-pfd.rules gives the adapter (a pyserial URL is accepted)")
    power_on_baud: Baud = Field(9600, description="baud rate the unit starts at after power-on")
    target_baud: Baud = Field(416667, description="baud rate to switch to after connecting (equal to power_on_baud: stay)")
    baud_search: list[Baud] = Field(
        [9600, 19200, 57600, 115200, 250000, 416667], description="rates tried in turn when the unit does not answer", min_length=1, max_length=16
    )
    reply_timeout_s: float = _float(0.1, "time allowed for one reply (s)", ge=0.005, le=5)
    attempts: int = Field(4, description="tries per command, with a resync between tries", ge=1, le=10)
    pan_counts_per_rev: int = Field(
        0, description="pan encoder counts per revolution: 12000 or 20000 on known units; 0 = not set (required)", ge=0, le=1_000_000
    )
    tilt_counts_per_rev: int = Field(0, description="tilt encoder counts per revolution; 0 = same as pan", ge=0, le=1_000_000)
    pan_sign: Literal[-1, 1] = Field(1, description="+1 if positive pan counts turn the camera counter-clockwise seen from above, else -1")
    pan_hard_limit_deg: float = _float(180.0, "pan hard stops at +/- this angle (deg)", ge=5, le=360)
    tilt_hard_limit_deg: float = _float(60.0, "tilt hard stops at +/- this angle (deg)", ge=1, le=180)
    soft_limit_pad_deg: float = _float(2.0, "soft limits sit this far inside the hard stops (deg)", ge=0, le=30)
    homing: Literal["sensor", "stored"] = Field(
        "sensor", description="find home on the home sensors, or load offsets stored by the last homing"
    )
    home_file: str = Field("/var/lib/pfd/biclops.home", description="where homing stores its offsets")
    pan_home_active_low: bool = Field(True, description="pan home sensor polarity")
    tilt_home_active_low: bool = Field(False, description="tilt home sensor polarity")
    pan_home_width_counts: int = Field(50, description="pan home sensor width (counts)", ge=1)
    tilt_home_width_counts: int = Field(860, description="tilt home sensor width (counts)", ge=1)
    pan_home_offset_counts: int = Field(0, description="pan zero relative to the home sensor centre (counts)")
    tilt_home_offset_counts: int = Field(0, description="tilt zero relative to the home sensor centre (counts)")
    pan_home_speed_deg: float = _float(50.0, "pan homing speed (deg/s)", ge=1, le=500)
    pan_home_accel_deg: float = _float(10.0, "pan homing acceleration (deg/s^2)", ge=1, le=5000)
    tilt_home_speed_deg: float = _float(15.0, "tilt homing speed (deg/s)", ge=1, le=500)
    tilt_home_accel_deg: float = _float(20.0, "tilt homing acceleration (deg/s^2)", ge=1, le=5000)
    tilt_run_speed_deg: float = _float(200.0, "tilt speed for moves (deg/s); pan uses pan.max_rate_deg", ge=1, le=500)
    tilt_run_accel_deg: float = _float(80.0, "tilt acceleration for moves (deg/s^2)", ge=1, le=5000)
    pan_home_filter: list[int] = Field([100, 50, 150, 1000, 20000], min_length=5, max_length=5, description="pan homing servo filter: kp, kd, ki, integration limit, motor limit")
    pan_run_filter: list[int] = Field([100, 60, 150, 2000, 32767], min_length=5, max_length=5, description="pan running servo filter: kp, kd, ki, integration limit, motor limit")
    tilt_home_filter: list[int] = Field([200, 50, 100, 1000, 20000], min_length=5, max_length=5, description="tilt homing servo filter")
    tilt_run_filter: list[int] = Field([200, 50, 250, 2000, 32767], min_length=5, max_length=5, description="tilt running servo filter")
    home_error_limit_deg: float = _float(10.0, "position error that stops an axis while homing (deg)", ge=0.1, le=90)
    run_error_limit_deg: float = _float(10.0, "position error that stops an axis while running (deg)", ge=0.1, le=90)
    home_timeout_s: float = _float(30.0, "homing of one axis gives up after this long (s)", ge=1, le=300)
    command_horizon_s: float = _float(
        0.5, "pan-rate moves aim this far ahead (s), renewed every cycle: a frozen or dead host leaves the axis stopped this "
        "long after its last command; 0 = aim at the soft limit, where a dead host leaves the axis", ge=0, le=10,
    )
    park_timeout_s: float = _float(5.0, "stopping waits at most this long for the pan to reach its park angle (s)", ge=0.1, le=60)
    poll_hz: float = _float(50.0, "rate of the command and position-read cycle (Hz)", gt=1, le=500)


class S300Config(Section):
    """SICK S300 laser scanner in continuous data output over RS-422."""

    port: str = Field("/dev/pfd-s300", description="serial port: the stable name systemd/60-pfd.rules gives the adapter (a pyserial URL is accepted)")
    baud: Baud = Field(500000, description="baud rate configured in the scanner (CDS)")
    allowed_bauds: list[Baud] = Field([38400, 115200, 230400, 500000], description="rates the adapter and scanner support", min_length=1, max_length=16)
    inverted: bool = Field(False, description="scanner mounted upside down (beams mirrored)")
    angle_min_deg: float = _float(-135.0, "angle of the first beam, REP-103 (deg)", ge=-180, le=0)
    angle_increment_deg: float = _float(0.5, "angle between beams (deg)", ge=0.05, le=5)
    range_max: float = _float(29.5, "longest range reported as valid (m)", ge=1, le=100)
    latency_s: float = _float(0.045, "scan start to last byte received (s)", ge=0, le=1)
    sweep_time_s: float = _float(0.025, "time the mirror takes over the 270 deg (s)", ge=0.005, le=0.1)
    timeout_s: float = _float(0.2, "no valid telegram for this long is a timeout (s)", ge=0.04, le=10)
    strict: bool = Field(False, description="refuse telegrams with other block or field IDs instead of skipping them")

    @model_validator(mode="after")
    def _baud_supported(self) -> S300Config:
        if self.baud not in self.allowed_bauds:
            raise ValueError(f"baud {self.baud} is not one of allowed_bauds {self.allowed_bauds}")
        return self


class RobulabConfig(Section):
    """Robosoft robuLAB10 base over the PURE protocol (UDP)."""

    host: str = Field("192.168.1.2", description="the base's low-level controller")
    port: int = Field(60000, description="its PURE UDP port", ge=1, le=65535)
    local_host: str = Field("0.0.0.0", description="address to bind on this computer")
    local_port: int = Field(60000, description="UDP port to bind (0 = any free port)", ge=0, le=65535)
    variant: Literal["robulab10", "roburoc4"] = Field("robulab10", description="drive-command and status layout")
    request_timeout_s: float = _float(0.1, "time allowed for one reply (s)", ge=0.005, le=5)
    attempts: int = Field(3, description="tries per request", ge=1, le=10)
    keepalive_hz: float = _float(20.0, "rate the velocity command is sent at, changed or not (Hz)", ge=2, le=100)
    command_timeout_s: float = _float(0.5, "without a new command for this long the driver sends zero itself (s)", ge=0.05, le=5)
    link_loss_s: float = _float(0.5, "no drive status for this long means the link is lost (s)", ge=0.05, le=10)
    drive_period: int = Field(5, description="drive status notification period (10 ms cycles)", ge=0, le=255)
    pose_period: int = Field(5, description="pose notification period (10 ms cycles)", ge=0, le=255)
    battery_period: int = Field(200, description="battery notification period (10 ms cycles)", ge=0, le=255)
    omega_sign: Literal[-1, 1] = Field(1, description="+1 if a positive turn rate turns the base counter-clockwise")


class KinectConfig(Section):
    """The depth camera: a Kinect v2 through libfreenect2, or frames replayed from files."""

    backend: Literal["kinect2", "replay"] = Field("kinect2", description="kinect2 (pylibfreenect2) or replay (files)")
    serial: str = Field("", description="device serial number (empty = the first Kinect found)")
    pipeline: Literal["auto", "cl", "cuda", "gl", "cpu"] = Field(
        "auto", description="libfreenect2 depth pipeline (auto skips OpenGL without a display)"
    )
    timeout_s: float = _float(0.5, "no frame for this long is a timeout (s)", ge=0.04, le=10)
    mirrored: bool = Field(
        True, description="the library delivers images mirrored left to right, as libfreenect2 does (its issue #172): flip them back"
    )
    latency_s: float = _float(
        0.02, "least time from a frame's exposure to its arrival (s): USB transfer and depth processing; frames are stamped with the device's clock less this", ge=0, le=1
    )
    replay_path: str = Field("", description="replay: a folder of frames, PCD captures or a pfd recording")
    replay_rate_hz: float = _float(30.0, "replay: frames per second", ge=1, le=120)
    replay_loop: bool = Field(True, description="replay: start again after the last frame")


class NavigationConfig(Section):
    """The adaptive algorithm: the pre-built map, Monte Carlo localization, shortest-path re-planning."""

    map: str = Field("", description="ROS map_server YAML of the pre-built map (empty: render the simulated course)")
    map_resolution: float = _float(0.0, "the map must have this resolution (m per cell; 0: any)", ge=0, le=1)
    map_origin: list[Coordinate] = Field(
        [], description="the map must have this origin, x y yaw as in its YAML (m, m, rad; empty: any)", max_length=3
    )
    initial_pose: list[Coordinate] = Field(
        [], description="where the robot starts on the map, x y theta (m, m, rad; empty: the simulated course's start)", max_length=3
    )
    inflation_margin: float = _float(
        0.35, "obstacles are grown by the robot's radius plus this (m); under safety.stop_distance the laser check stops the robot on its own path", ge=0, le=1
    )
    particles: int = Field(2000, description="particles of the localization filter", ge=50, le=100000)
    beams: int = Field(60, description="laser beams used per localization update", ge=4, le=541)
    sigma_hit: float = _float(0.05, "likelihood-field standard deviation (m)", ge=0.005, le=1)
    z_hit: float = _float(0.9, "weight of the hit model", ge=0, le=1)
    z_rand: float = _float(0.1, "weight of the random-measurement model", ge=0, le=1)
    max_field_distance: float = _float(1.0, "distances in the likelihood field saturate here (m)", ge=0.1, le=10)
    alpha: list[Annotated[float, Field(ge=0, le=10)]] = Field(
        [0.05, 0.05, 0.05, 0.05], min_length=4, max_length=4,
        description="odometry motion noise alpha1..alpha4 (rot from rot, rot from trans, trans from trans, trans from rot)",
    )
    resample_ess: float = _float(0.5, "resample when the effective sample size falls below this fraction", ge=0.001, le=1)
    recovery_fraction: float = _float(0.05, "fraction of random particles injected when the weights collapse", ge=0, le=0.5)
    update_distance: float = _float(0.02, "update the filter after this much travel (m)", ge=0, le=1)
    update_angle_deg: float = _float(2.0, "... or this much turning (deg)", ge=0, le=90)
    replan_distance: float = _float(0.5, "re-plan when the person moved this far from the last plan's goal (m)", ge=0.05, le=5)
    goal_distance: float = _float(0.5, "plans end at a free point this far short of the person; the follower still stops follow_distance behind them (m)", ge=0, le=5)

    @model_validator(mode="after")
    def _some_measurement_model(self) -> NavigationConfig:
        if self.z_hit + self.z_rand <= 0:
            raise ValueError("z_hit and z_rand are both 0: the filter would weigh every particle alike")
        return self

    @model_validator(mode="after")
    def _poses_complete(self) -> NavigationConfig:
        for name in ("map_origin", "initial_pose"):
            value = getattr(self, name)
            if len(value) not in (0, 3):
                raise ValueError(f"{name} takes three numbers (x, y and an angle) or none, got {len(value)}")
            if not all(math.isfinite(v) for v in value):
                raise ValueError(f"{name} must be finite numbers")
        return self


class TelemetryConfig(Section):
    """MCAP recordings of what the daemon saw and did (Foxglove's schemas, for Foxglove and `pfd replay`)."""

    record: bool = Field(False, description="record every tick (`pfd run --record` turns it on too)")
    directory: str = Field("/var/lib/pfd/recordings", description="where recordings are written, one file per start and size limit")
    depth_rate_hz: float = _float(2.0, "depth images recorded at most this often (Hz; 0: none); detections are recorded for every frame", ge=0, le=60)
    depth_stride: int = Field(2, description="depth images are recorded at every n-th pixel of each row and column", ge=1, le=16)
    flush_interval_s: float = _float(1.0, "the file is complete on disk up to at most this long ago (s)", ge=0.05, le=60)
    rotate_mb: float = _float(512.0, "a new file is started beyond this size (MiB)", ge=0.1, le=100000)
    compression: Literal["zstd", "lz4", "none"] = Field("zstd", description="chunk compression")
    live: bool = Field(False, description='serve the live view to Foxglove over a WebSocket')
    live_host: str = Field("127.0.0.1", description="address the live view binds to (127.0.0.1: this computer only; use an SSH tunnel)")
    live_port: int = Field(8765, description="its port (0: any free port)", ge=0, le=65535)
    live_allow_remote: bool = Field(
        False, description="let the live view bind to an address other computers reach: it has no authentication and shows depth images of people"
    )

    @model_validator(mode="after")
    def _live_view_stays_local(self) -> TelemetryConfig:
        if not self.live_allow_remote and not _loopback(self.live_host):
            raise ValueError(
                f"live_host: {self.live_host} is reachable from other computers, and the live view has no authentication and shows "
                "depth images of people: keep 127.0.0.1 and use an SSH tunnel, or set live_allow_remote = true"
            )
        return self


def _loopback(host: str) -> bool:
    """Whether ``host`` is this computer only: a loopback address or "localhost"."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a name other than localhost may resolve anywhere


class ServiceConfig(Section):
    """The robot service (`pfd run`): start-up, status and supervision."""

    status_socket: str = Field("/run/pfd/status.sock", description="UNIX socket `pfd status` reads the daemon's state from")
    start_retry_min_s: float = _float(0.5, "a device that fails to start is tried again after this long, then twice as long ... (s)", ge=0.01, le=60)
    start_retry_max_s: float = _float(10.0, "... up to this long between tries (s)", ge=0.05, le=600)
    status_log_s: float = _float(10.0, "a status line is logged this often while running (s)", ge=0.5, le=3600)

    @model_validator(mode="after")
    def _retries_grow(self) -> ServiceConfig:
        _in_order(self, "start_retry_min_s", "start_retry_max_s", strict=False)
        return self


class PfdConfig(Section):
    """The whole configuration."""

    algorithm: Literal["path-following", "adaptive"] = Field("path-following", description="person-following strategy: path-following, or adaptive on a pre-built map")
    follower: FollowerConfig = FollowerConfig()
    pan: PanConfig = PanConfig()
    path: PathConfig = PathConfig()
    safety: SafetyConfig = SafetyConfig()
    tracking: TrackingConfig = TrackingConfig()
    detector: DetectorConfig = DetectorConfig()
    robot: RobotConfig = RobotConfig()
    loop: LoopConfig = LoopConfig()
    sim: SimConfig = SimConfig()
    biclops: BiclopsConfig = BiclopsConfig()
    s300: S300Config = S300Config()
    robulab: RobulabConfig = RobulabConfig()
    kinect: KinectConfig = KinectConfig()
    navigation: NavigationConfig = NavigationConfig()
    telemetry: TelemetryConfig = TelemetryConfig()
    service: ServiceConfig = ServiceConfig()

    @model_validator(mode="after")
    def _limits_agree(self) -> PfdConfig:
        if self.follower.u1 > self.robot.max_v:
            raise ValueError(f"follower.u1: {self.follower.u1:g} m/s is above robot.max_v {self.robot.max_v:g} m/s, the base's limit")
        seen = self.detector.max_range
        for key, value in (("tracking.engage_max_range", self.tracking.engage_max_range), ("tracking.acquire_max_range", self.tracking.acquire_max_range), ("follower.follow_distance", self.follower.follow_distance)):
            if value >= seen:
                raise ValueError(f"{key}: {value:g} m is not within the detector's range (detector.max_range {seen:g} m): nobody would be seen there")
        if self.pan.limit_deg > self.biclops.pan_hard_limit_deg:
            raise ValueError(f"pan.limit_deg: {self.pan.limit_deg:g} deg is beyond the pan unit's hard stops (biclops.pan_hard_limit_deg {self.biclops.pan_hard_limit_deg:g})")
        return self

    @model_validator(mode="after")
    def _stops_within_the_lasers_band(self) -> PfdConfig:
        """The laser slows the robot from slow_distance to stop at stop_distance; at robot.max_v the base,
        braking at robot.max_accel, must be able to stop within that band, or it reaches what it slows
        for (a person who stops, a box round a corner) before it has stopped."""
        robot, safety = self.robot, self.safety
        band = safety.slow_distance - safety.stop_distance
        need = robot.max_v**2 / (2.0 * robot.max_accel)
        if need > band:
            raise ValueError(
                f"robot.max_v: at {robot.max_v:g} m/s the base needs {need:.2f} m to stop at robot.max_accel {robot.max_accel:g} m/s^2, "
                f"more than the laser's slowing band ({safety.slow_distance:g} - {safety.stop_distance:g} = {band:.2f} m): "
                "lower robot.max_v or widen safety.slow_distance"
            )
        return self


def _dotted_key(loc: tuple[Any, ...]) -> str:
    """pydantic's error location as the file's key: ``obstacle[2].polygon``, ``follower.k0``."""
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def validation_error(source: str, exc: ValidationError, error: type[ConfigError] = ConfigError) -> ConfigError:
    """The first problem pydantic found, as one line naming the file, the key and the reason."""
    err = exc.errors()[0]
    kind = err["type"]
    if kind == "extra_forbidden":
        reason = "unknown key"
    elif kind == "missing":
        reason = "required key is missing"
    else:
        reason = err["msg"].removeprefix("Value error, ") if kind == "value_error" else err["msg"]
        if not isinstance(err.get("input"), (dict, list)):
            reason += f" (got {err['input']!r})"
    key = _dotted_key(err["loc"])
    if not key and kind == "value_error":  # a check across sections names its key first: "robot.max_v: ..."
        key, _, reason = reason.partition(": ")
    return error(source, key, reason)


MAX_TOML_BYTES = 1 << 20
"""The largest configuration or course file read (bytes): a real one is a few KiB."""


def read_text_file(path: Path, error: Callable[[str, str, str], Exception] = ConfigError, limit: int = MAX_TOML_BYTES) -> str:
    """A UTF-8 text file of at most ``limit`` bytes; anything else (missing, a device, a pipe, too large,
    not UTF-8) is ``error(source, key, reason)`` in one line naming the file."""
    try:
        # Looked at before it is opened: a device reads for ever, and opening a pipe waits for a writer.
        if not stat.S_ISREG(os.stat(path).st_mode):
            raise error(str(path), "", "not a regular file")
        with open(path, "rb") as f:
            data = f.read(limit + 1)
    except FileNotFoundError:
        raise error(str(path), "", "file not found") from None
    except OSError as exc:
        raise error(str(path), "", f"cannot read: {exc.strerror or exc}") from None
    if len(data) > limit:
        raise error(str(path), "", f"larger than {limit >> 10} KiB: not a pfd file")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise error(str(path), "", f"not UTF-8 text (byte {exc.start})") from None


def parse_toml_text(text: str, source: str, error: type[ConfigError] = ConfigError) -> dict[str, Any]:
    """TOML text into a dict; a syntax error, or nesting deeper than Python's parser can follow, is ``error``."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(source, "", f"invalid TOML: {exc}") from None
    except RecursionError:
        raise error(source, "", "invalid TOML: nested too deeply") from None


def parse_toml(path: Path) -> dict[str, Any]:
    """Read a TOML file into a dict, turning read and syntax errors into ConfigError."""
    return parse_toml_text(read_text_file(path), str(path))


def _refuse_nul(data: Any, source: str, key: str = "") -> None:
    """No string of a configuration holds a NUL byte: it would cut a path short, or fail deep in the OS."""
    if isinstance(data, str):
        if "\0" in data:
            raise ConfigError(source, key, "a NUL byte in a string")
    elif isinstance(data, dict):
        for k, v in data.items():
            _refuse_nul(v, source, f"{key}.{k}" if key else str(k))
    elif isinstance(data, list):
        for i, v in enumerate(data):
            _refuse_nul(v, source, f"{key}[{i}]")


def config_from_dict(data: dict[str, Any], source: str = "<config>") -> PfdConfig:
    """Validate a dict (as read from TOML) into a PfdConfig."""
    _refuse_nul(data, source)
    try:
        return PfdConfig.model_validate(data)
    except ValidationError as exc:
        raise validation_error(source, exc) from None


def load_config(path: str | Path | None) -> PfdConfig:
    """Load and validate a configuration file; ``None`` gives the defaults."""
    if path is None:
        return PfdConfig()
    p = Path(path)
    return config_from_dict(parse_toml(p), str(p))


def config_to_dict(cfg: PfdConfig) -> dict[str, Any]:
    """The effective configuration as plain data, ready for TOML."""
    return cfg.model_dump(mode="json")


def with_overrides(cfg: PfdConfig, **sections: dict[str, Any]) -> PfdConfig:
    """A copy of ``cfg`` with some section keys replaced, validated again."""
    data = config_to_dict(cfg)
    for name, values in sections.items():
        if isinstance(data.get(name), dict):
            data[name].update(values)
        else:
            data[name] = values
    return config_from_dict(data, "<overrides>")


def render_toml(cfg: PfdConfig, annotate: bool = True) -> str:
    """The configuration as TOML, each key preceded by its description when ``annotate`` is set."""
    lines: list[str] = []
    for name, field in type(cfg).model_fields.items():
        value = getattr(cfg, name)
        if isinstance(value, Section):
            continue
        if annotate and field.description:
            lines.append(f"# {field.description}")
        lines.append(tomli_w.dumps({name: value}).strip())
    for name in type(cfg).model_fields:
        section = getattr(cfg, name)
        if not isinstance(section, Section):
            continue
        lines.append("")
        doc = type(section).__doc__
        if annotate and doc:
            lines.append(f"# {doc.strip().splitlines()[0]}")
        lines.append(f"[{name}]")
        for key, field in type(section).model_fields.items():
            entry = tomli_w.dumps({key: getattr(section, key)}).strip()
            comment = f"  # {field.description}" if annotate and field.description else ""
            lines.append(f"{entry}{comment}")
    return "\n".join(lines) + "\n"
