"""Ray casting in the 2.5-D simulated world: convex vertical prisms, vertical cylinders and a flat floor.

Every object is a 2-D footprint (a convex polygon or a circle) extruded between a bottom and a top height.
Both sensors cast rays from a single point, so everything reduces to 2-D ray intervals [s_in, s_out] per
object followed by a per-height test: the laser keeps the objects whose extent covers its scan plane, and
the depth camera (tilt 0) turns each image column into one horizontal ray whose height falls linearly
with depth along each image row.

All work is vectorised over objects and rays. Dot products are written out as ``x*x' + y*y'`` rather than
left to a matrix product, so every ray's interval is the same to the last bit however many rays or objects
are computed together. The renderer restricts each visible object to the image block it can cover, and
everything that depends only on the camera model or on the static prisms is computed once and cached.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property, lru_cache
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pfd.drivers.interfaces import CameraIntrinsics
from pfd.geometry import FloatArray, Pose2D, as_points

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


def _readonly(a: ArrayLike, dtype: Any = float) -> NDArray[Any]:
    out = np.array(a, dtype=dtype)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class _EdgeGroups:
    """Some of a set of prisms, with their real edges grouped by edge count into dense (P_g, E_g) layouts.

    ``order`` lists the prisms (indices into the full set) group after group, and ``bottom``/``top`` follow
    it; interval arrays computed from the groups come in that order. A prism without any edge of non-zero
    length keeps one padding edge (zero normal, infinite offset), which constrains nothing, exactly as in
    the padded layout.
    """

    groups: tuple[tuple[FloatArray, FloatArray, FloatArray], ...]  # (nx, ny, offsets), each (P_g, E_g)
    order: NDArray[np.intp]  # (P_sub,)
    bottom: FloatArray  # (P_sub,)
    top: FloatArray  # (P_sub,)

    @classmethod
    def of(cls, prisms: Prisms, idx: NDArray[np.intp]) -> _EdgeGroups:
        normals, offsets = np.asarray(prisms.normals, dtype=float)[idx], np.asarray(prisms.offsets, dtype=float)[idx]
        real = np.isfinite(offsets)
        if real.shape[1]:
            real[:, 0] |= ~real.any(axis=1)
        counts = real.sum(axis=1)
        groups, order = [], []
        for n in np.unique(counts):
            rows = np.flatnonzero(counts == n)
            keep = real[rows]
            nx, ny = normals[rows, :, 0][keep].reshape(-1, n), normals[rows, :, 1][keep].reshape(-1, n)
            groups.append((_readonly(nx), _readonly(ny), _readonly(offsets[rows][keep].reshape(-1, n))))
            order.append(idx[rows])
        order_ = np.concatenate(order) if order else np.zeros(0, dtype=np.intp)
        return cls(tuple(groups), _readonly(order_, np.intp), _readonly(prisms.bottom[order_]), _readonly(prisms.top[order_]))

    def __len__(self) -> int:
        return len(self.order)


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

    # Derived data, computed on first use (the prisms are immutable).

    @cached_property
    def _cache(self) -> dict[Any, _EdgeGroups]:
        return {}

    @cached_property
    def _edges(self) -> _EdgeGroups:
        return _EdgeGroups.of(self, np.arange(len(self)))

    @cached_property
    def _vertex_xy(self) -> tuple[FloatArray, FloatArray]:
        v = np.asarray(self.vertices, dtype=float)
        return _readonly(v[..., 0]), _readonly(v[..., 1])

    def _subset(self, mask: NDArray[np.bool_]) -> _EdgeGroups:
        """The edge groups of the prisms selected by a boolean mask (cached per mask)."""
        key = mask.tobytes()
        edges = self._cache.get(key)
        if edges is None:
            edges = _EdgeGroups.of(self, np.flatnonzero(mask))
            if len(self._cache) > 256:
                self._cache.clear()
            self._cache[key] = edges
        return edges

    def _covering(self, height: float) -> _EdgeGroups:
        """The edge groups of the prisms whose vertical extent includes ``height``."""
        return self._subset((self.bottom <= height) & (height <= self.top))

    def _in_view(self, ox: float, oy: float, c: float, s: float, a_first: float, a_last: float, max_range: float) -> NDArray[np.bool_]:
        """Prisms that may meet a camera's view: the wedge between its first and last column rays, to depth max_range.

        The camera is at (ox, oy) looking along (c, s); a column with slope a casts the ray (1, -a) in camera
        coordinates (forward, left). A convex prism is culled only if all its vertices are clearly outside one
        of the half-planes bounding that region (too far, behind, left of the first ray, right of the last).
        """
        vx, vy = self._vertex_xy
        if vx.size == 0:
            return np.zeros(len(self), dtype=bool)
        # Signed distances (scaled) of each vertex beyond each boundary: f - max_range, -f, l + a_first*f, -(l + a_last*f).
        wx = np.array([c, -c, a_first * c - s, s - a_last * c])[:, None, None]
        wy = np.array([s, -s, a_first * s + c, -c - a_last * s])[:, None, None]
        b = np.array([-max_range, 0.0, 0.0, 0.0])[:, None, None]
        beyond = wx * (vx - ox) + wy * (vy - oy) + b  # (4, P, E)
        return ~np.any(beyond.min(axis=2) > _CULL_MARGIN, axis=0)


_CULL_MARGIN = 1e-6
"""Objects are culled only when this far (m, roughly) outside a sensor's view, far beyond rounding error."""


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


# --- 2-D ray intervals --------------------------------------------------------------------


def _edge_intervals(edges: _EdgeGroups, ox: float, oy: float, dx: FloatArray, dy: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Cyrus-Beck clipping of the rays (ox, oy) + s*(dx, dy) against grouped prisms: (P, R) each, in ``edges.order``."""
    ins, outs = [], []
    for nx, ny, offsets in edges.groups:
        den = nx[:, :, None] * dx + ny[:, :, None] * dy  # (P_g, E_g, R)
        num = (offsets - (nx * ox + ny * oy))[:, :, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            s = num / den
        s_in = np.max(s, axis=1, where=den < 0, initial=-np.inf)
        s_out = np.min(s, axis=1, where=den > 0, initial=np.inf)
        if not den.all():  # rays parallel to an edge miss if they run outside it
            s_in[np.any((den == 0) & (num < 0), axis=1)] = np.inf
        ins.append(s_in)
        outs.append(s_out)
    if len(ins) == 1:
        return ins[0], outs[0]
    if not ins:
        return np.empty((0, len(dx))), np.empty((0, len(dx)))
    return np.concatenate(ins), np.concatenate(outs)


def _in_order(values: FloatArray, order: NDArray[np.intp]) -> FloatArray:
    """Rows computed in group order put back in prism order."""
    if len(order) < 2 or bool(np.all(order[1:] > order[:-1])):
        return values
    out = np.empty_like(values)
    out[order] = values
    return out


def _circle_intervals(ox: float, oy: float, dx: FloatArray, dy: FloatArray, centres: FloatArray, radii: FloatArray) -> tuple[FloatArray, FloatArray]:
    ocx, ocy = (ox - centres[:, 0])[:, None], (oy - centres[:, 1])[:, None]
    a = dx * dx + dy * dy  # (R,)
    b = ocx * dx + ocy * dy  # (C, R)
    c = ocx * ocx + ocy * ocy - (radii * radii)[:, None]
    disc = b * b - a * c
    hit = disc >= 0
    root = np.sqrt(np.maximum(disc, 0.0))
    return np.where(hit, (-b - root) / a, np.inf), np.where(hit, (-b + root) / a, -np.inf)


def _xy(origin: ArrayLike, directions: ArrayLike) -> tuple[float, float, FloatArray, FloatArray]:
    o = np.asarray(origin, dtype=float)
    d = as_points(directions)
    return float(o[0]), float(o[1]), d[:, 0], d[:, 1]


def ray_prism_intervals(origin: ArrayLike, directions: ArrayLike, prisms: Prisms) -> tuple[FloatArray, FloatArray]:
    """Cyrus-Beck clipping of rays o + s*d against every prism footprint.

    Returns ``(s_in, s_out)``, each (P, R); ray r misses prism i iff ``s_in > s_out``. The parameter s is in
    units of the direction's length (metres for unit directions). Intervals may start behind the origin.
    """
    ox, oy, dx, dy = _xy(origin, directions)
    edges = prisms._edges
    s_in, s_out = _edge_intervals(edges, ox, oy, dx, dy)
    return _in_order(s_in, edges.order), _in_order(s_out, edges.order)


def ray_circle_intervals(origin: ArrayLike, directions: ArrayLike, centres: ArrayLike, radii: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Intervals of rays o + s*d inside circles; ``(s_in, s_out)`` each (C, R), ``(inf, -inf)`` on a miss."""
    ox, oy, dx, dy = _xy(origin, directions)
    centres = np.asarray(centres, dtype=float).reshape(-1, 2)
    return _circle_intervals(ox, oy, dx, dy, centres, np.asarray(radii, dtype=float).reshape(-1))


def scene_intervals(origin: ArrayLike, directions: ArrayLike, scene: Scene) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Ray intervals against every object of a scene: ``(s_in, s_out)`` (N, R) and the objects' bottom, top (N,)."""
    p_in, p_out = ray_prism_intervals(origin, directions, scene.prisms)
    ox, oy, dx, dy = _xy(origin, directions)
    cyl = scene.cylinders
    c_in, c_out = _circle_intervals(ox, oy, dx, dy, cyl.centres, cyl.radii)
    return (
        np.concatenate([p_in, c_in]),
        np.concatenate([p_out, c_out]),
        np.concatenate([scene.prisms.bottom, cyl.bottom]),
        np.concatenate([scene.prisms.top, cyl.top]),
    )


# --- Laser ----------------------------------------------------------------------------------


def cast_scan(origin: ArrayLike, heading: float, angles: ArrayLike, height: float, scene: Scene, range_max: float) -> FloatArray:
    """Planar scan at ``height``: the range along each beam to the first object covering that height.

    Beams are at ``heading + angles`` (world frame). Returns ranges; ``inf`` where nothing is hit within
    ``range_max``. A beam starting inside an object has range 0.
    """
    beam = heading + np.asarray(angles, dtype=float)
    dx, dy = np.cos(beam), np.sin(beam)
    ox, oy, _, _ = _xy(origin, np.zeros((0, 2)))
    ranges = np.full(len(beam), np.inf)
    edges = scene.prisms._covering(height)
    cyl = scene.cylinders
    covers = (cyl.bottom <= height) & (height <= cyl.top)
    parts = [_edge_intervals(edges, ox, oy, dx, dy)] if len(edges) else []
    if covers.any():
        parts.append(_circle_intervals(ox, oy, dx, dy, cyl.centres[covers], cyl.radii[covers]))
    for s_in, s_out in parts:
        hit = (s_in <= s_out) & (s_out >= 0)
        np.minimum(ranges, np.min(np.where(hit, np.maximum(s_in, 0.0), np.inf), axis=0), out=ranges)
    ranges[ranges > range_max] = np.inf
    return ranges


# --- Depth camera -------------------------------------------------------------------------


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


class _CameraModel:
    """What a render needs that depends only on the (subsampled) intrinsics and the range limit."""

    def __init__(self, intr: CameraIntrinsics, max_range: float) -> None:
        self.width, self.height = intr.width, intr.height
        self.a = _readonly((np.arange(intr.width) + intr.pixel_offset - intr.cx) / intr.fx)  # rightward slope of each column
        self.k = _readonly((np.arange(intr.height) + intr.pixel_offset - intr.cy) / intr.fy)  # downward slope of each row
        self.a_first, self.a_last = float(self.a[0]), float(self.a[-1])
        self.max_range = max_range
        self._floors: dict[float, NDArray[np.float32]] = {}
        self._windows: dict[tuple[float, tuple[float, ...], tuple[float, ...]], tuple[NDArray[np.float32], ...]] = {}

    def floor(self, camera_height: float) -> NDArray[np.float32]:
        """The depth image of the bare floor (inf beyond max_range and above the horizon), read-only."""
        img = self._floors.get(camera_height)
        if img is None:
            with np.errstate(divide="ignore"):
                floor = np.where(self.k > 0, camera_height / self.k, np.inf)
            floor = np.where(floor <= self.max_range, floor, np.inf).astype(np.float32)
            img = _readonly(np.repeat(floor[:, None], self.width, axis=1), np.float32)
            self._floors[camera_height] = img
        return img

    def windows(self, camera_height: float, bottom: FloatArray, top: FloatArray) -> tuple[NDArray[np.float32], ...]:
        """Float32 (lo, hi) vertical windows (N, H) of objects with these extents, and lo <= hi."""
        key = (camera_height, tuple(bottom.tolist()), tuple(top.tolist()))
        out = self._windows.get(key)
        if out is None:
            lo, hi = _vertical_windows(self.k, camera_height, bottom, top)
            lo32, hi32 = lo.astype(np.float32), hi.astype(np.float32)
            out = (_readonly(lo32, np.float32), _readonly(hi32, np.float32), _readonly(lo32 <= hi32, bool))
            if len(self._windows) > 64:
                self._windows.clear()
            self._windows[key] = out
        return out


@lru_cache(maxsize=16)
def _camera_model(intrinsics: CameraIntrinsics, stride: int, max_range: float) -> _CameraModel:
    return _CameraModel(intrinsics.scaled(stride), max_range)


def _bernoulli_positions(rng: np.random.Generator, n: int, p: float) -> NDArray[np.intp]:
    """Sorted indices of the successes among n independent Bernoulli(p) trials, drawn as geometric gaps."""
    if p >= 1.0:
        return np.arange(n)
    mean = n * p
    batch = int(mean + 6.0 * math.sqrt(mean) + 16)
    pos = np.cumsum(rng.geometric(p, batch)) - 1
    while pos[-1] < n - 1:
        pos = np.concatenate([pos, pos[-1] + np.cumsum(rng.geometric(p, batch))])
    return pos[: np.searchsorted(pos, n)]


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
    ``intrinsics.scaled(stride)``. Surfaces beyond ``max_range`` give no return. Noise needs ``rng``: a
    ``dropout`` fraction of pixels missing, Gaussian noise with sigma = depth_noise_m * z^2 on the others,
    then NaN outside [min_range, max_range].
    """
    if (depth_noise_m > 0 or dropout > 0) and rng is None:
        raise ValueError("depth noise and dropout need a random generator")
    cam = _camera_model(intrinsics, int(stride), float(max_range))
    camera_height = float(camera_height)
    c, s = math.cos(camera_pose_f0.theta), math.sin(camera_pose_f0.theta)
    dx, dy = c + cam.a * s, s - cam.a * c  # column rays with unit forward component: the ray parameter is z
    ox, oy = float(camera_pose_f0.x), float(camera_pose_f0.y)
    depth = cam.floor(camera_height).copy()

    prisms, cyl = scene.prisms, scene.cylinders
    edges = prisms._subset(prisms._in_view(ox, oy, c, s, cam.a_first, cam.a_last, max_range))
    p_in, p_out = _edge_intervals(edges, ox, oy, dx, dy)
    c_in, c_out = _circle_intervals(ox, oy, dx, dy, cyl.centres, cyl.radii)
    s_in, s_out = np.concatenate([p_in, c_in]), np.concatenate([p_out, c_out])
    np.maximum(s_in, 0.0, out=s_in)
    np.minimum(s_out, max_range, out=s_out)
    hit = s_in <= s_out
    seen = np.flatnonzero(hit.any(axis=1))
    if len(seen):
        lo, hi, valid = cam.windows(camera_height, np.concatenate([edges.bottom, cyl.bottom])[seen], np.concatenate([edges.top, cyl.top])[seen])
        hit = hit[seen]
        near_h = np.where(hit, s_in[seen], np.inf).astype(np.float32)  # (n, W)
        far_h = np.where(hit, s_out[seen], -np.inf).astype(np.float32)
        # Each object only touches the block of rows and columns it can cover.
        rows = (lo <= far_h.max(axis=1)[:, None]) & (hi >= near_h.min(axis=1)[:, None]) & valid
        c0s, c1s = hit.argmax(axis=1).tolist(), (cam.width - hit[:, ::-1].argmax(axis=1)).tolist()
        r0s, r1s = rows.argmax(axis=1).tolist(), (cam.height - rows[:, ::-1].argmax(axis=1)).tolist()
        inf = np.float32(np.inf)
        for j in np.flatnonzero(rows.any(axis=1)).tolist():
            r0, r1, c0, c1 = r0s[j], r1s[j], c0s[j], c1s[j]
            near = np.maximum(near_h[j, None, c0:c1], lo[j, r0:r1, None])
            far = np.minimum(far_h[j, None, c0:c1], hi[j, r0:r1, None])
            block = depth[r0:r1, c0:c1]
            np.minimum(block, np.where(near <= far, near, inf), out=block)

    flat = depth.reshape(-1)
    dropped = _bernoulli_positions(rng, flat.size, dropout) if dropout > 0 and rng is not None else None
    if depth_noise_m > 0 and rng is not None:
        # Only returns within max_range get noise: the rest (inf) are already lost, as are dropped pixels.
        returns = np.isfinite(flat)
        if dropped is not None:
            returns[dropped] = False
        z = flat[returns]
        noisy = rng.standard_normal(z.shape, dtype=np.float32)
        noisy *= np.float32(depth_noise_m)
        noisy *= z
        noisy *= z
        noisy += z
        with np.errstate(invalid="ignore"):
            noisy[(noisy < min_range) | (noisy > max_range)] = np.nan
        out = np.full_like(depth, np.nan)
        out.reshape(-1)[returns] = noisy
        return out
    if dropped is not None:
        flat[dropped] = np.nan
    with np.errstate(invalid="ignore"):
        flat[~((flat >= min_range) & (flat <= max_range))] = np.nan
    return depth
