"""A tiny analytic ray caster for depth images, independent of pfd's simulator: exact ground truth for
the detector and the floor fit. People are built of parts (legs, elliptic torso, arms, neck, round head)
in standard adult proportions; furniture of boxes and cylinders.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pfd.core.readings import KINECT_V2_DEPTH, CameraIntrinsics, DepthFrame

CAMERA_HEIGHT = 1.3

# World frame: X forward, Y left, Z up; the camera sits at (0, 0, h) looking along +X, pitched down by tilt.


@dataclass(frozen=True)
class Cylinder:
    """A vertical cylinder (with its top cap) standing at (x, y)."""

    x: float
    y: float
    radius: float
    z0: float
    z1: float


@dataclass(frozen=True)
class Ellipse:
    """A vertical elliptic cylinder (with its top cap): half-axes a along ``heading``, b across it."""

    x: float
    y: float
    a: float
    b: float
    heading: float
    z0: float
    z1: float


@dataclass(frozen=True)
class Sphere:
    x: float
    y: float
    z: float
    radius: float


@dataclass(frozen=True)
class Box:
    """An axis-aligned box [x0, x1] x [y0, y1] x [z0, z1]."""

    x0: float
    x1: float
    y0: float
    y1: float
    z0: float
    z1: float


def person(x: float, y: float, height: float = 1.75, facing: float = math.pi, arms_out: bool = False) -> list:
    """An adult of standard proportions standing at (x, y), facing ``facing`` (default: the camera): two
    legs to the hips, a torso 0.34 m wide and 0.22 m deep to the shoulders, arms at its sides (or held out
    sideways at shoulder height), a neck and a round head."""
    h = height
    c, s = math.cos(facing), math.sin(facing)
    across = (-s, c)  # the person's left

    def side(d: float) -> tuple[float, float]:
        return x + d * across[0], y + d * across[1]

    parts: list = [Cylinder(*side(d), 0.07, 0.0, 0.5 * h) for d in (-0.1, 0.1)]
    parts.append(Ellipse(x, y, 0.11, 0.17, facing, 0.5 * h, 0.81 * h))
    if arms_out:  # along the world Y axis: the person faces the camera along X
        parts += [Box(x - 0.04, x + 0.04, y + 0.17, y + 0.77, 0.77 * h, 0.81 * h), Box(x - 0.04, x + 0.04, y - 0.77, y - 0.17, 0.77 * h, 0.81 * h)]
    else:
        parts += [Cylinder(*side(d), 0.045, 0.45 * h, 0.8 * h) for d in (-0.22, 0.22)]
    parts.append(Cylinder(x, y, 0.055, 0.81 * h, 0.88 * h))
    parts.append(Sphere(x, y, h - 0.1, 0.1))
    return parts


def _rays(intr: CameraIntrinsics, tilt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World-frame direction of each pixel's ray, scaled so that the optical z component is 1 (t = depth)."""
    u = np.arange(intr.width) + intr.pixel_offset
    v = np.arange(intr.height) + intr.pixel_offset
    xo = ((u - intr.cx) / intr.fx)[None, :] * np.ones((intr.height, 1))
    yo = ((v - intr.cy) / intr.fy)[:, None] * np.ones((1, intr.width))
    c, s = math.cos(tilt), math.sin(tilt)
    # optical x -> world (0, -1, 0); optical y -> (-sin, 0, -cos); optical z -> (cos, 0, -sin)
    return c - s * yo, -xo, -s - c * yo


def render(
    shapes: list, intr: CameraIntrinsics = KINECT_V2_DEPTH, h: float = CAMERA_HEIGHT, tilt: float = 0.0, floor: bool = True
) -> DepthFrame:
    dx, dy, dz = _rays(intr, tilt)
    best = np.full(dx.shape, np.inf)

    def take(t: np.ndarray, ok: np.ndarray) -> None:
        np.minimum(best, np.where(ok & (t > 1e-6), t, np.inf), out=best)

    with np.errstate(divide="ignore", invalid="ignore"):
        if floor:
            take(-h / dz, dz < 0)
        for sh in shapes:
            if isinstance(sh, Ellipse):
                # In the ellipse's own frame, scaled to a unit circle: the ray parameter is unchanged.
                ce, se = math.cos(sh.heading), math.sin(sh.heading)
                ox, oy = -sh.x, -sh.y
                lx, ly = (ce * ox + se * oy) / sh.a, (-se * ox + ce * oy) / sh.b
                ldx, ldy = (ce * dx + se * dy) / sh.a, (-se * dx + ce * dy) / sh.b
                a = ldx**2 + ldy**2
                b = 2 * (lx * ldx + ly * ldy)
                cc = lx**2 + ly**2 - 1.0
                disc = b**2 - 4 * a * cc
                t = (-b - np.sqrt(disc)) / (2 * a)
                zt = h + t * dz
                take(t, (disc >= 0) & (zt >= sh.z0) & (zt <= sh.z1))
                tc = (sh.z1 - h) / dz
                take(tc, (lx + ldx * tc) ** 2 + (ly + ldy * tc) ** 2 <= 1.0)
            elif isinstance(sh, Cylinder):
                ox, oy = -sh.x, -sh.y
                a = dx**2 + dy**2
                b = 2 * (ox * dx + oy * dy)
                cc = ox**2 + oy**2 - sh.radius**2
                disc = b**2 - 4 * a * cc
                t = (-b - np.sqrt(disc)) / (2 * a)
                zt = h + t * dz
                take(t, (disc >= 0) & (zt >= sh.z0) & (zt <= sh.z1))
                tc = (sh.z1 - h) / dz
                take(tc, (dx * tc + ox) ** 2 + (dy * tc + oy) ** 2 <= sh.radius**2)
            elif isinstance(sh, Sphere):
                ox, oy, oz = -sh.x, -sh.y, h - sh.z
                a = dx**2 + dy**2 + dz**2
                b = 2 * (ox * dx + oy * dy + oz * dz)
                cc = ox**2 + oy**2 + oz**2 - sh.radius**2
                disc = b**2 - 4 * a * cc
                take((-b - np.sqrt(disc)) / (2 * a), disc >= 0)
            else:
                lo = np.full(dx.shape, -np.inf)
                hi = np.full(dx.shape, np.inf)
                for o, d, p0, p1 in ((0.0, dx, sh.x0, sh.x1), (0.0, dy, sh.y0, sh.y1), (h, dz, sh.z0, sh.z1)):
                    t0, t1 = (p0 - o) / d, (p1 - o) / d
                    lo = np.maximum(lo, np.where(d == 0, np.where((o >= p0) & (o <= p1), -np.inf, np.inf), np.minimum(t0, t1)))
                    hi = np.minimum(hi, np.where(d == 0, np.where((o >= p0) & (o <= p1), np.inf, -np.inf), np.maximum(t0, t1)))
                take(lo, lo <= hi)
    depth = np.where(np.isfinite(best), best, np.nan).astype(np.float32)
    return DepthFrame(t=0.0, depth_m=depth, intrinsics=intr)


def noisy(frame: DepthFrame, seed: int = 0, sigma_1m: float = 0.0015, dropout: float = 0.02) -> DepthFrame:
    """Kinect-like range noise growing with range squared, and missing pixels."""
    rng = np.random.default_rng(seed)
    d = frame.depth_m.astype(np.float64)
    d = d + rng.normal(0.0, 1.0, d.shape) * sigma_1m * d**2
    d[rng.random(d.shape) < dropout] = np.nan
    return DepthFrame(t=frame.t, depth_m=d.astype(np.float32), intrinsics=frame.intrinsics)


