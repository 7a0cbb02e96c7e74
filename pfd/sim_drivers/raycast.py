"""Ray casting in the 2.5-D simulated world: convex vertical prisms, vertical cylinders and a flat floor.

Every object is a 2-D footprint (a convex polygon or a circle) extruded between a bottom and a top height.
Both sensors cast rays from a single point, so everything reduces to 2-D ray intervals [s_in, s_out] per
object followed by a per-height test: the laser keeps the objects whose extent covers its scan plane, and
the depth camera (tilt 0) turns each image column into one horizontal ray whose height falls linearly
with depth along each image row. All work is vectorised over objects and rays; the renderer visits each
object once to restrict it to the image block it can cover.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pfd.drivers.interfaces import CameraIntrinsics
from pfd.geometry import FloatArray, Pose2D, as_points, rotation

PERSON_BODY_RADIUS = 0.18
"""Radius of a simulated person's body cylinder (m)."""
PERSON_BODY_TOP = 1.50
"""The body cylinder stands from the floor to this height (m)."""
PERSON_HEAD_RADIUS = 0.10
"""Radius of the head cylinder on top of the body (m)."""
PERSON_HEAD_TOP = 1.75
"""The head cylinder spans PERSON_BODY_TOP up to this height (m)."""

KINECT_V2_MIN_RANGE = 0.5
"""Closest depth the Kinect v2 reports (m); nearer pixels are NaN."""
KINECT_V2_MAX_RANGE = 4.5
"""Farthest depth the Kinect v2 reports reliably (m); farther pixels are NaN."""


def _readonly(a: ArrayLike) -> FloatArray:
    out = np.array(a, dtype=float)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class Prisms:
    """Convex vertical prisms as half-plane sets: a point p is inside prism i iff normals[i] @ p <= offsets[i].

    Polygons with fewer edges than the widest one are padded with zero normals and infinite offsets, which
    constrain nothing, so every prism shares one (P, E) array layout.
    """

    normals: FloatArray  # (P, E, 2) outward unit edge normals
    offsets: FloatArray  # (P, E)
    vertices: FloatArray  # (P, E, 2) polygon vertices, padded by repeating the last one
    bottom: FloatArray  # (P,)
    top: FloatArray  # (P,)

    @classmethod
    def from_polygons(cls, polygons: Sequence[ArrayLike], bottoms: ArrayLike, tops: ArrayLike) -> Prisms:
        """Build from convex polygons (either orientation) and their vertical extents."""
        polys = [as_points(p) for p in polygons]
        n_edges = max((len(p) for p in polys), default=1)
        normals = np.zeros((len(polys), n_edges, 2))
        offsets = np.full((len(polys), n_edges), np.inf)
        vertices = np.zeros((len(polys), n_edges, 2))
        for i, poly in enumerate(polys):
            if _signed_area(poly) < 0:
                poly = poly[::-1]
            edges = np.roll(poly, -1, axis=0) - poly
            lengths = np.hypot(edges[:, 0], edges[:, 1])
            keep = lengths > 0
            n = np.column_stack([edges[:, 1], -edges[:, 0]])[keep] / lengths[keep, None]
            normals[i, : len(n)] = n
            offsets[i, : len(n)] = np.einsum("ij,ij->i", n, poly[keep])
            vertices[i, : len(poly)] = poly
            vertices[i, len(poly) :] = poly[-1]
        bottom = np.broadcast_to(np.asarray(bottoms, dtype=float), (len(polys),))
        top = np.broadcast_to(np.asarray(tops, dtype=float), (len(polys),))
        return cls(_readonly(normals), _readonly(offsets), _readonly(vertices), _readonly(bottom), _readonly(top))

    def __len__(self) -> int:
        return len(self.bottom)


@dataclass(frozen=True, eq=False)
class Cylinders:
    """Vertical cylinders standing between a bottom and a top height."""

    centres: FloatArray  # (C, 2)
    radii: FloatArray  # (C,)
    bottom: FloatArray  # (C,)
    top: FloatArray  # (C,)

    @classmethod
    def people(cls, positions: ArrayLike) -> Cylinders:
        """A body and a head cylinder for each person standing at ``positions`` (N, 2)."""
        p = np.asarray(positions, dtype=float).reshape(-1, 2)
        n = len(p)
        return cls(
            centres=_readonly(np.concatenate([p, p])),
            radii=_readonly(np.repeat([PERSON_BODY_RADIUS, PERSON_HEAD_RADIUS], n)),
            bottom=_readonly(np.repeat([0.0, PERSON_BODY_TOP], n)),
            top=_readonly(np.repeat([PERSON_BODY_TOP, PERSON_HEAD_TOP], n)),
        )

    def __len__(self) -> int:
        return len(self.radii)


_NO_CYLINDERS = Cylinders.people(np.zeros((0, 2)))


@dataclass(frozen=True, eq=False)
class Scene:
    """Everything rays can hit besides the floor: static prisms and (moving) cylinders."""

    prisms: Prisms
    cylinders: Cylinders = _NO_CYLINDERS

    def with_people(self, positions: ArrayLike) -> Scene:
        """The same static prisms with people standing at ``positions``."""
        return Scene(self.prisms, Cylinders.people(positions))


def _signed_area(poly: FloatArray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def ray_prism_intervals(origin: ArrayLike, directions: ArrayLike, prisms: Prisms) -> tuple[FloatArray, FloatArray]:
    """Cyrus-Beck clipping of rays o + s*d against every prism footprint.

    Returns ``(s_in, s_out)``, each (P, R); ray r misses prism i iff ``s_in > s_out``. The parameter s is in
    units of the direction's length (metres for unit directions). Intervals may start behind the origin.
    """
    o = np.asarray(origin, dtype=float)
    d = as_points(directions)
    den = prisms.normals @ d.T  # (P, E, R)
    num = (prisms.offsets - prisms.normals @ o)[..., None]  # (P, E, 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = num / den
    s_in = np.max(np.where(den < 0, s, -np.inf), axis=1, initial=-np.inf)
    s_out = np.min(np.where(den > 0, s, np.inf), axis=1, initial=np.inf)
    parallel_outside = np.any((den == 0) & (num < 0), axis=1)
    return np.where(parallel_outside, np.inf, s_in), s_out


def ray_circle_intervals(origin: ArrayLike, directions: ArrayLike, centres: ArrayLike, radii: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Intervals of rays o + s*d inside circles; ``(s_in, s_out)`` each (C, R), ``(inf, -inf)`` on a miss."""
    o = np.asarray(origin, dtype=float)
    d = as_points(directions)
    oc = o - np.asarray(centres, dtype=float).reshape(-1, 2)
    a = np.einsum("ij,ij->i", d, d)  # (R,)
    b = oc @ d.T  # (C, R)
    c = (np.einsum("ij,ij->i", oc, oc) - np.asarray(radii, dtype=float) ** 2)[:, None]
    disc = b * b - a * c
    root = np.sqrt(np.maximum(disc, 0.0))
    hit = disc >= 0
    return np.where(hit, (-b - root) / a, np.inf), np.where(hit, (-b + root) / a, -np.inf)


def scene_intervals(origin: ArrayLike, directions: ArrayLike, scene: Scene) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Ray intervals against every object of a scene: ``(s_in, s_out)`` (N, R) and the objects' bottom, top (N,)."""
    p_in, p_out = ray_prism_intervals(origin, directions, scene.prisms)
    c_in, c_out = ray_circle_intervals(origin, directions, scene.cylinders.centres, scene.cylinders.radii)
    return (
        np.concatenate([p_in, c_in]),
        np.concatenate([p_out, c_out]),
        np.concatenate([scene.prisms.bottom, scene.cylinders.bottom]),
        np.concatenate([scene.prisms.top, scene.cylinders.top]),
    )


def cast_scan(origin: ArrayLike, heading: float, angles: ArrayLike, height: float, scene: Scene, range_max: float) -> FloatArray:
    """Planar scan at ``height``: the range along each beam to the first object covering that height.

    Beams are at ``heading + angles`` (world frame). Returns ranges; ``inf`` where nothing is hit within
    ``range_max``. A beam starting inside an object has range 0.
    """
    beam = heading + np.asarray(angles, dtype=float)
    dirs = np.column_stack([np.cos(beam), np.sin(beam)])
    s_in, s_out, bottom, top = scene_intervals(origin, dirs, scene)
    covers = ((bottom <= height) & (height <= top))[:, None]
    hit = covers & (s_in <= s_out) & (s_out >= 0)
    ranges = np.min(np.where(hit, np.maximum(s_in, 0.0), np.inf), axis=0, initial=np.inf)
    ranges[ranges > range_max] = np.inf
    return ranges


def _vertical_windows(k: FloatArray, camera_height: float, bottom: FloatArray, top: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Per object and row, the depths [lo, hi] where the row's ray height h = camera_height - k*s is in [bottom, top]."""
    with np.errstate(divide="ignore", invalid="ignore"):
        s_top = (camera_height - top)[:, None] / k  # depth where the ray crosses the top
        s_bottom = (camera_height - bottom)[:, None] / k
    level = ((bottom <= camera_height) & (camera_height <= top))[:, None]
    down, up = k > 0, k < 0
    lo = np.where(down, s_top, np.where(up, s_bottom, np.where(level, -np.inf, np.inf)))
    hi = np.where(down, s_bottom, np.where(up, s_top, np.where(level, np.inf, -np.inf)))
    return lo, hi


def render_depth(
    camera_pose_f0: Pose2D,
    camera_height: float,
    intrinsics: CameraIntrinsics,
    scene: Scene,
    stride: int = 1,
    rng: np.random.Generator | None = None,
    depth_noise_m: float = 0.0,
    dropout: float = 0.0,
    min_range: float = KINECT_V2_MIN_RANGE,
    max_range: float = KINECT_V2_MAX_RANGE,
) -> NDArray[np.float32]:
    """A depth image (optical z, metres, NaN where invalid) from a level camera posed in the world.

    ``camera_pose_f0`` is Fk in F0 (x along the optical axis). Every ``stride``-th pixel is rendered, matching
    ``intrinsics.scaled(stride)``. Surfaces beyond ``max_range`` give no return. Noise needs ``rng``: Gaussian
    with sigma = depth_noise_m * z^2, then a ``dropout`` fraction of pixels missing, then NaN outside
    [min_range, max_range].
    """
    if (depth_noise_m > 0 or dropout > 0) and rng is None:
        raise ValueError("depth noise and dropout need a random generator")
    intr = intrinsics.scaled(stride)
    a = (np.arange(intr.width) + intr.pixel_offset - intr.cx) / intr.fx  # rightward slope of each column
    k = (np.arange(intr.height) + intr.pixel_offset - intr.cy) / intr.fy  # downward slope of each row
    # Column rays with unit forward component, so the 2-D ray parameter is the optical depth z.
    dirs = np.column_stack([np.ones_like(a), -a]) @ rotation(camera_pose_f0.theta).T

    with np.errstate(divide="ignore"):
        floor = np.where(k > 0, camera_height / k, np.inf)
    floor = np.where(floor <= max_range, floor, np.inf).astype(np.float32)
    depth = np.repeat(floor[:, None], intr.width, axis=1)

    s_in, s_out, bottom, top = scene_intervals(camera_pose_f0.position, dirs, scene)
    s_in = np.maximum(s_in, 0.0)
    s_out = np.minimum(s_out, max_range)
    hit = s_in <= s_out
    lo, hi = _vertical_windows(k, camera_height, bottom, top)
    for i in np.flatnonzero(hit.any(axis=1)):
        cols = np.flatnonzero(hit[i])
        c0, c1 = cols[0], cols[-1] + 1
        near_h = np.where(hit[i, c0:c1], s_in[i, c0:c1], np.inf).astype(np.float32)
        far_h = np.where(hit[i, c0:c1], s_out[i, c0:c1], -np.inf).astype(np.float32)
        rows = np.flatnonzero((lo[i] <= far_h.max()) & (hi[i] >= near_h.min()) & (lo[i] <= hi[i]))
        if len(rows) == 0:
            continue
        r0, r1 = rows[0], rows[-1] + 1
        near = np.maximum(near_h[None, :], lo[i, r0:r1, None].astype(np.float32))
        far = np.minimum(far_h[None, :], hi[i, r0:r1, None].astype(np.float32))
        block = depth[r0:r1, c0:c1]
        np.minimum(block, np.where(near <= far, near, np.float32(np.inf)), out=block)

    if depth_noise_m > 0 and rng is not None:
        # Only returns within max_range get noise: the rest (inf) are already lost.
        returns = np.isfinite(depth)
        z = depth[returns]
        depth[returns] = z + rng.standard_normal(z.shape, dtype=np.float32) * np.float32(depth_noise_m) * z * z
    if dropout > 0 and rng is not None:
        depth[rng.random(depth.shape, dtype=np.float32) < dropout] = np.nan
    with np.errstate(invalid="ignore"):
        depth[~((depth >= min_range) & (depth <= max_range))] = np.nan
    return depth
