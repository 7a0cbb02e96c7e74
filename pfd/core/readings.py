"""The typed readings of pfd's devices, which drivers produce and the algorithms, the simulator and the
recordings consume.

Readings are immutable and carry the monotonic time ``t`` (seconds) at which they were taken, so the
pipeline can pair a depth frame with the robot pose and pan angle *at the frame's time*. They live below
the drivers so that algorithms never import a driver.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from pfd.geometry import Pose2D


@dataclass(frozen=True)
class PanState:
    """Pan axis reading: angle theta_k(Fm) and rate, radians and rad/s."""

    t: float
    angle: float
    rate: float
    homed: bool = True


@dataclass(frozen=True)
class LaserScan:
    """One planar scan in the scanner's own frame (REP-103 angles). Invalid beams are ``inf``.

    ``fault`` is non-empty when the scanner says it is not measuring (standby, lockout): the ranges then
    mean nothing, and the robot must not move on them.
    """

    t: float
    angles: NDArray[np.float64]
    ranges: NDArray[np.float64]
    range_max: float
    sequence: int = 0
    fault: str = ""


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics; pixel (row v, column u) maps to x = (u + pixel_offset - cx) * z / fx.

    ``pixel_offset`` is 0.5 for libfreenect2 and 0 for the OpenNI/PCL convention.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    pixel_offset: float = 0.0

    def scaled(self, stride: int) -> CameraIntrinsics:
        """Intrinsics of the image subsampled by taking every ``stride``-th pixel, starting at 0."""
        if stride == 1:
            return self
        o = self.pixel_offset
        return CameraIntrinsics(
            width=(self.width + stride - 1) // stride,
            height=(self.height + stride - 1) // stride,
            fx=self.fx / stride,
            fy=self.fy / stride,
            cx=(self.cx - o) / stride,
            cy=(self.cy - o) / stride,
            pixel_offset=0.0,
        )

    def mirrored(self) -> CameraIntrinsics:
        """Intrinsics of the image with its columns flipped (u' = width - 1 - u), seen the right way round.

        A point at x = (u + o - cx) z / fx in the mirrored image is at -x in the camera's view: the
        principal point moves to ``width - 1 + 2 o - cx`` (``width - cx`` with libfreenect2's o = 0.5).
        """
        return replace(self, cx=self.width - 1 + 2 * self.pixel_offset - self.cx)


KINECT_V2_DEPTH = CameraIntrinsics(512, 424, 365.456, 365.456, 254.878, 205.395, pixel_offset=0.5)
"""Offline default intrinsics of the Kinect v2 depth camera, as pfd sees it (the right way round; a device
reports its own after start, for libfreenect2's mirrored image)."""

KINECT_V1_REGISTERED = CameraIntrinsics(640, 480, 525.0, 525.0, 319.5, 239.5, pixel_offset=0.0)
"""OpenNI defaults for Kinect v1 depth registered to RGB (also PCL's and the person.pcd capture's)."""


@dataclass(frozen=True)
class DepthFrame:
    """A depth image in metres (float32, H x W, NaN where invalid) with its intrinsics and time.

    ``decimation`` > 1 says the image already holds only every decimation-th sensor pixel in each
    direction (a simulated camera renders just the pixels the detector reads); strides that are
    configured in sensor pixels take it into account.
    """

    t: float
    depth_m: NDArray[np.float32]
    intrinsics: CameraIntrinsics
    sequence: int = 0
    source: str = ""
    decimation: int = 1


@dataclass(frozen=True)
class Odometry:
    """Odometry of the base: pose of Fm in the odometry frame (F0) and body twist."""

    t: float
    pose: Pose2D
    v: float
    omega: float


@dataclass(frozen=True)
class BaseStatus:
    """Health of the mobile base."""

    t: float
    enabled: bool
    estop: bool
    battery_v: float = float("nan")
    error: str = ""


@dataclass(frozen=True)
class BaseLimits:
    """Kinematic limits of the base (from the device where it can tell them)."""

    max_v: float
    max_omega: float
    max_accel: float
    max_alpha: float
    track_width: float = field(default=0.4)
