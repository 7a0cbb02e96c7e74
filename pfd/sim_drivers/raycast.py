"""Ray casting in the 2.5-D simulated world: convex vertical prisms, vertical cylinders and a flat floor.

Every object is a 2-D footprint (a convex polygon or a circle) extruded between a bottom and a top height.
Both sensors cast rays from a single point, so everything reduces to 2-D ray intervals [s_in, s_out] per
object followed by a per-height test: the laser keeps the objects whose extent covers its scan plane, and
the depth camera (tilt 0) turns each image column into one horizontal ray whose height falls linearly
with depth along each image row.

All work is vectorised over objects and rays. Dot products are plain sums of products (``np.einsum``, not a
BLAS matrix product, whose fused multiply-adds vary with the array shapes), so every ray's interval is the
same to the last bit however many rays or objects are computed together: culling objects out of view or
rendering only part of them changes nothing. The renderer skips the prisms outside the camera's view and
restricts each remaining object to the image block it can cover; everything that depends only on the camera
model or on the static prisms is computed once and cached.
"""

from __future__ import annotations

import math
import threading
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

    groups: tuple[tuple[FloatArray, FloatArray, FloatArray, FloatArray], ...]  # normals (P_g, E_g, 2), nx, ny, offsets (P_g, E_g)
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
            nxy = normals[rows][keep].reshape(-1, n, 2)
            groups.append((_readonly(nxy), _readonly(nxy[..., 0]), _readonly(nxy[..., 1]), _readonly(offsets[rows][keep].reshape(-1, n))))
            order.append(idx[rows])
        order_ = np.concatenate(order) if order else np.zeros(0, dtype=np.intp)
        return cls(tuple(groups), _readonly(order_, np.intp), _readonly(prisms.bottom[order_]), _readonly(prisms.top[order_]))

    def __len__(self) -> int:
        return len(self.order)

    @cached_property
    def in_order(self) -> bool:
        """Whether the groups list the prisms in increasing index order."""
        return bool(np.all(self.order[1:] > self.order[:-1]))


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
    def _vertex_rows(self) -> FloatArray:
        """All vertices as a (2, P*E) matrix: x in row 0, y in row 1."""
        return _readonly(np.asarray(self.vertices, dtype=float).reshape(-1, 2).T.copy())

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
        if len(self) == 0:
            return np.zeros(0, dtype=bool)
        # Signed distances (scaled) of each vertex beyond each boundary: f - max_range, -f, l + a_first*f, -(l + a_last*f),
        # where f = forward and l = leftward camera coordinates.
        w = np.array([[c, s], [-c, -s], [a_first * c - s, a_first * s + c], [s - a_last * c, -c - a_last * s]])
        b = np.array([max_range, 0.0, 0.0, 0.0]) + w @ [ox, oy]
        beyond = (w @ self._vertex_rows).reshape(4, len(self), -1).min(axis=2) - b[:, None]  # (4, P)
        return ~np.any(beyond > _CULL_MARGIN, axis=0)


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
        centres = np.concatenate([p, p])
        centres.setflags(write=False)
        return cls(centres, *_person_extents(len(p)))

    def __len__(self) -> int:
        return len(self.radii)


@lru_cache(maxsize=16)
def _person_extents(n: int) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Radii, bottoms and tops of n body cylinders followed by n head cylinders (shared, read-only)."""
    return (
        _readonly(np.repeat([PERSON_BODY_RADIUS, PERSON_HEAD_RADIUS], n)),
        _readonly(np.repeat([0.0, PERSON_BODY_TOP], n)),
        _readonly(np.repeat([PERSON_BODY_TOP, PERSON_HEAD_TOP], n)),
    )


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


def _edge_intervals(edges: _EdgeGroups, ox: float, oy: float, d: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Cyrus-Beck clipping of the rays (ox, oy) + s*d, d (2, R), against grouped prisms: (P, R) each, in ``edges.order``."""
    ins, outs = [], []
    # Parallel edges divide by zero and tiny denominators overflow: both give the right +/-inf or are masked.
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for normals, nx, ny, offsets in edges.groups:
            den = np.einsum("pek,kr->per", normals, d)  # (P_g, E_g, R): nx*dx + ny*dy
            num = (offsets - (nx * ox + ny * oy))[:, :, None]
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
        return np.empty((0, d.shape[1])), np.empty((0, d.shape[1]))
    return np.concatenate(ins), np.concatenate(outs)


def _in_order(values: FloatArray, edges: _EdgeGroups) -> FloatArray:
    """Rows computed in group order put back in the order of the prisms the groups were made from."""
    if edges.in_order:
        return values
    out = np.empty_like(values)
    out[edges.order] = values
    return out


def _circle_intervals(ox: float, oy: float, d: FloatArray, centres: FloatArray, radii: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Intervals (C, R) of the rays (ox, oy) + s*d, d (2, R), inside the circles; NaN (which fails every
    comparison) where a ray misses."""
    oc = np.array([ox, oy]) - centres  # (C, 2)
    a = np.einsum("kr,kr->r", d, d)  # dx*dx + dy*dy
    minus_b = -np.einsum("ck,kr->cr", oc, d)
    c = (np.einsum("ck,ck->c", oc, oc) - radii * radii)[:, None]
    with np.errstate(invalid="ignore"):
        root = np.sqrt(minus_b * minus_b - a * c)  # NaN where the discriminant is negative
    return (minus_b - root) / a, (minus_b + root) / a


def _point(origin: ArrayLike) -> tuple[float, float]:
    x, y = np.asarray(origin, dtype=float).reshape(2)
    return float(x), float(y)


def _xy(origin: ArrayLike, directions: ArrayLike) -> tuple[float, float, FloatArray]:
    return (*_point(origin), as_points(directions).T)


def ray_prism_intervals(origin: ArrayLike, directions: ArrayLike, prisms: Prisms) -> tuple[FloatArray, FloatArray]:
    """Cyrus-Beck clipping of rays o + s*d against every prism footprint.

    Returns ``(s_in, s_out)``, each (P, R); ray r misses prism i iff ``s_in > s_out``. The parameter s is in
    units of the direction's length (metres for unit directions). Intervals may start behind the origin.
    """
    ox, oy, d = _xy(origin, directions)
    edges = prisms._edges
    s_in, s_out = _edge_intervals(edges, ox, oy, d)
    return _in_order(s_in, edges), _in_order(s_out, edges)


def ray_circle_intervals(origin: ArrayLike, directions: ArrayLike, centres: ArrayLike, radii: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Intervals of rays o + s*d inside circles; ``(s_in, s_out)`` each (C, R), ``(inf, -inf)`` on a miss."""
    ox, oy, d = _xy(origin, directions)
    centres = np.asarray(centres, dtype=float).reshape(-1, 2)
    return _misses_as_empty(*_circle_intervals(ox, oy, d, centres, np.asarray(radii, dtype=float).reshape(-1)))


def _misses_as_empty(s_in: FloatArray, s_out: FloatArray) -> tuple[FloatArray, FloatArray]:
    miss = np.isnan(s_in)
    s_in[miss], s_out[miss] = np.inf, -np.inf
    return s_in, s_out


def scene_intervals(origin: ArrayLike, directions: ArrayLike, scene: Scene) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Ray intervals against every object of a scene: ``(s_in, s_out)`` (N, R) and the objects' bottom, top (N,)."""
    p_in, p_out = ray_prism_intervals(origin, directions, scene.prisms)
    ox, oy, d = _xy(origin, directions)
    cyl = scene.cylinders
    c_in, c_out = _misses_as_empty(*_circle_intervals(ox, oy, d, cyl.centres, cyl.radii))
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
    d = np.empty((2, len(beam)))
    np.cos(beam, out=d[0])
    np.sin(beam, out=d[1])
    ox, oy = _point(origin)
    ranges = np.full(len(beam), np.inf)
    edges = scene.prisms._covering(height)
    cyl = scene.cylinders
    parts = [_edge_intervals(edges, ox, oy, d)] if len(edges) else []
    if len(cyl):
        covers = (cyl.bottom <= height) & (height <= cyl.top)
        if covers.all():
            parts.append(_circle_intervals(ox, oy, d, cyl.centres, cyl.radii))
        elif covers.any():
            parts.append(_circle_intervals(ox, oy, d, cyl.centres[covers], cyl.radii[covers]))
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
            if len(self._floors) > 16:
                self._floors.clear()
            self._floors[camera_height] = img
        return img

    def windows(self, camera_height: float, bottom: FloatArray, top: FloatArray) -> tuple[NDArray[Any], ...]:
        """Per object and row (N, H): the float32 vertical window (lo, hi) and whether lo <= hi, read-only and cached."""
        key = (camera_height, tuple(bottom.tolist()), tuple(top.tolist()))
        out = self._windows.get(key)
        if out is None:
            lo, hi = _vertical_windows(self.k, camera_height, bottom, top)
            lo32, hi32 = lo.astype(np.float32), hi.astype(np.float32)
            out = tuple(_readonly(x, x.dtype) for x in (lo32, hi32, lo32 <= hi32))
            if len(self._windows) > 64:
                self._windows.clear()
            self._windows[key] = out
        return out


@lru_cache(maxsize=16)
def _camera_model(intrinsics: CameraIntrinsics, stride: int, max_range: float) -> _CameraModel:
    return _CameraModel(intrinsics.scaled(stride), max_range)


class _Scratch(threading.local):
    """Per-thread work buffers for rendering, so large temporaries are not allocated afresh for every frame."""

    def __init__(self) -> None:
        self.size = 0
        self.f32: tuple[NDArray[np.float32], ...] = ()
        self.mask = np.empty(0, dtype=bool)

    def get(self, size: int) -> tuple[tuple[NDArray[np.float32], ...], NDArray[np.bool_]]:
        if size > self.size:
            self.size = size
            self.f32 = tuple(np.empty(size + 2, dtype=np.float32) for _ in range(3))
            self.mask = np.empty(size, dtype=bool)
        return self.f32, self.mask


_SCRATCH = _Scratch()


def _bernoulli_positions(rng: np.random.Generator, n: int, p: float) -> NDArray[np.intp]:
    """Sorted indices of the successes among n independent Bernoulli(p) trials, drawn as geometric gaps
    (about n*p draws instead of n)."""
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
    d = np.empty((2, cam.width))  # column rays with unit forward component: the ray parameter is z
    np.multiply(cam.a, s, out=d[0])
    d[0] += c
    np.multiply(cam.a, -c, out=d[1])
    d[1] += s
    ox, oy = float(camera_pose_f0.x), float(camera_pose_f0.y)
    size = cam.width * cam.height
    (buf_a, buf_b, buf_d), mask = _SCRATCH.get(size)
    depth = buf_d[:size].reshape(cam.height, cam.width)
    np.copyto(depth, cam.floor(camera_height))

    prisms, cyl = scene.prisms, scene.cylinders
    edges = prisms._subset(prisms._in_view(ox, oy, c, s, cam.a_first, cam.a_last, max_range))
    p_in, p_out = _edge_intervals(edges, ox, oy, d)
    c_in, c_out = _circle_intervals(ox, oy, d, cyl.centres, cyl.radii)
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
        visible = rows.any(axis=1)
        c0 = hit.argmax(axis=1)
        c1 = cam.width - hit[:, ::-1].argmax(axis=1)
        r0 = rows.argmax(axis=1)
        r1 = cam.height - rows[:, ::-1].argmax(axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            for j, r0_, r1_, c0_, c1_ in zip(*(x[visible].tolist() for x in (np.arange(len(seen)), r0, r1, c0, c1))):
                block = depth[r0_:r1_, c0_:c1_]
                shape, n = block.shape, block.size
                near, far, ok = buf_a[:n].reshape(shape), buf_b[:n].reshape(shape), mask[:n].reshape(shape)
                np.maximum(near_h[j, None, c0_:c1_], lo[j, r0_:r1_, None], out=near)
                np.minimum(far_h[j, None, c0_:c1_], hi[j, r0_:r1_, None], out=far)
                np.less_equal(near, far, out=ok)  # the ray's window is open: the surface is here
                # near / 1 = near where it is; near / 0 = inf or nan (near >= 0) elsewhere, which fmin ignores.
                np.divide(near, ok, out=far)
                np.fmin(block, far, out=block)

    flat = depth.reshape(-1)
    out = np.full((cam.height, cam.width), np.nan, dtype=np.float32)
    returns = np.less(flat, np.inf, out=mask[:size])  # the rest (inf) have no return: NaN
    z = flat[returns]
    if depth_noise_m > 0 and rng is not None:
        noisy = rng.standard_normal(len(z), dtype=np.float32)
        noisy *= np.float32(depth_noise_m)
        noisy *= z
        noisy *= z
        noisy += z
    else:
        noisy = z
    if dropout > 0 and rng is not None:
        noisy[_bernoulli_positions(rng, len(noisy), dropout)] = np.nan
    with np.errstate(invalid="ignore"):
        noisy[(noisy < min_range) | (noisy > max_range)] = np.nan
    out.reshape(-1)[returns] = noisy
    return out
