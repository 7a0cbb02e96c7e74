"""Ray casting in the 2.5-D simulated world: convex vertical prisms, vertical elliptic cylinders and a flat floor.

Every object is a 2-D footprint (a convex polygon or an ellipse) extruded between a bottom and a top height:
the static obstacles and walls are prisms, the parts of people (legs, torso, arms, neck, head; see
:mod:`pfd.sim_drivers.people`) elliptic cylinders. Both sensors cast rays from a single point, so everything
reduces to 2-D ray intervals [s_in, s_out] per object followed by a per-height test: the laser keeps the
objects whose extent covers its scan plane; a level depth camera turns each image column into one horizontal
ray whose height falls linearly with depth along each image row, and a pitched one (whose pixels in a column
do not share a horizontal ray) casts one ray per pixel of each object's image block.

The level camera, the laser and the depth artefacts run compiled (:mod:`pfd.sim_drivers.raycast_kernels`);
the tilted camera and the interval functions below are vectorised over objects and rays. Dot products are
plain sums of products (``np.einsum`` or elementwise products, not a BLAS matrix product, whose fused
multiply-adds vary with the array shapes; the kernels are built without fused multiply-adds), so every
ray's interval is the same to the last bit however many rays or objects are computed together, and in
either implementation: culling objects out of view or rendering only part of them changes nothing. The
renderers skip the prisms outside the camera's view; everything that depends only on the camera model or
on the static prisms is computed once and cached.

The depth image then gets the Kinect v2's artefacts, each drawn from the caller's generator: mixed ("flying")
pixels at depth edges, missing returns on dark hair and dark clothing, dropout, and noise growing with the
square of the range.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property, lru_cache
from typing import Any, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import ndtri

from pfd.core.readings import CameraIntrinsics
from pfd.geometry import FloatArray, Pose2D, as_points
from pfd.sim_drivers.raycast_kernels import cast_beams, edge_pairs, finish_depth, render_level

KINECT_V2_MIN_RANGE = 0.5
"""Closest depth the Kinect v2 reports (m); nearer pixels are NaN."""
KINECT_V2_MAX_RANGE = 4.5
"""Farthest depth the Kinect v2 reports reliably (m); farther pixels are NaN."""

MATERIAL_PLAIN = 0
"""A surface that returns the camera's infrared light normally."""
MATERIAL_HAIR = 1
"""Dark hair: absorbs the Kinect v2's infrared, so part of it gives no return."""
MATERIAL_DARK = 2
"""Dark clothing: likewise, on a fraction of its pixels."""

FLYING_PIXELS = 0.2
"""Fraction of the pixels at a depth edge that a Kinect v2 reports at a depth between the two surfaces (a time-of-
flight pixel straddling the edge mixes both returns; libfreenect2's edge filter removes most, not all)."""
EDGE_JUMP = 0.1
"""Neighbouring pixels whose depths differ by more than this fraction of the nearer one straddle a depth edge
(far more than the floor's or a wall's step between neighbouring pixels at stride 2 within 4.5 m)."""
HAIR_DROPOUT = 0.3
"""Fraction of the pixels on dark hair with no return."""
DARK_CLOTHING_DROPOUT = 0.4
"""Fraction of the pixels on dark clothing with no return."""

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

    @cached_property
    def _padded_cache(self) -> dict[bytes, tuple[FloatArray, FloatArray, FloatArray, FloatArray]]:
        return {}

    def padded(self, mask: NDArray[np.bool_]) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """The prisms selected by a boolean mask in the padded layout: (normals, offsets, bottom, top), cached per mask."""
        key = mask.tobytes()
        out = self._padded_cache.get(key)
        if out is None:
            idx = np.flatnonzero(mask)
            out = cast("tuple[FloatArray, FloatArray, FloatArray, FloatArray]", tuple(_readonly(np.ascontiguousarray(np.asarray(a, dtype=float)[idx])) for a in (self.normals, self.offsets, self.bottom, self.top)))
            if len(self._padded_cache) > 256:
                self._padded_cache.clear()
            self._padded_cache[key] = out
        return out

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
class Ellipses:
    """Vertical elliptic cylinders: a footprint ellipse with semi-axis ``a`` along the unit vector (ux, uy) and
    ``b`` across it, centred on (cx, cy), standing between a bottom and a top height. A circle is an ellipse
    with a == b (its direction does not matter). ``material`` (MATERIAL_*) says how it returns infrared."""

    cx: FloatArray  # (E,)
    cy: FloatArray
    ux: FloatArray
    uy: FloatArray
    a: FloatArray
    b: FloatArray
    bottom: FloatArray
    top: FloatArray
    material: NDArray[np.int8]

    @classmethod
    def circles(cls, centres: ArrayLike, radii: ArrayLike, bottoms: ArrayLike, tops: ArrayLike, material: ArrayLike = MATERIAL_PLAIN) -> Ellipses:
        """Vertical cylinders on circles of ``radii`` about ``centres`` (N, 2)."""
        c = np.asarray(centres, dtype=float).reshape(-1, 2)
        n = len(c)
        r = np.broadcast_to(np.asarray(radii, dtype=float), (n,))
        return cls(  # type: ignore[call-arg]  # mypy cannot count the fields the generators fill
            *(_readonly(x) for x in (c[:, 0], c[:, 1], np.ones(n), np.zeros(n), r, r)),
            *(_readonly(np.broadcast_to(np.asarray(x, dtype=float), (n,))) for x in (bottoms, tops)),
            _readonly(np.broadcast_to(np.asarray(material), (n,)), np.int8),
        )

    def __len__(self) -> int:
        return len(self.a)

    @property
    def centres(self) -> FloatArray:
        """(E, 2)."""
        return np.column_stack([self.cx, self.cy])

    def take(self, idx: NDArray[np.intp]) -> Ellipses:
        """The ellipses at ``idx``, in that order."""
        return Ellipses(*(getattr(self, f)[idx] for f in _ELLIPSE_FIELDS))

    @cached_property
    def _inverse_axes(self) -> tuple[FloatArray, FloatArray]:
        return 1.0 / self.a, 1.0 / self.b

    @cached_property
    def _covering_cache(self) -> dict[float, Ellipses]:
        return {}

    def covering(self, height: float) -> Ellipses:
        """The ellipses whose vertical extent includes ``height`` (cached per height)."""
        out = self._covering_cache.get(height)
        if out is None:
            covers = (self.bottom <= height) & (height <= self.top)
            out = self if covers.all() else self.take(np.flatnonzero(covers))
            self._covering_cache[height] = out
        return out

    def _in_view(self, ox: float, oy: float, c: float, s: float, a_first: float, a_last: float, max_range: float) -> NDArray[np.bool_]:
        """Ellipses that may meet a camera's view (see :meth:`Prisms._in_view`), by their bounding circles."""
        w = np.array([[c, s], [-c, -s], [a_first * c - s, a_first * s + c], [s - a_last * c, -c - a_last * s]])
        b = np.array([max_range, 0.0, 0.0, 0.0]) + w @ [ox, oy]
        reach = np.maximum(self.a, self.b) * np.hypot(w[:, 0], w[:, 1])[:, None]  # (4, E)
        beyond = w[:, 0, None] * self.cx + w[:, 1, None] * self.cy - b[:, None] - reach
        return ~np.any(beyond > _CULL_MARGIN, axis=0)


_ELLIPSE_FIELDS = ("cx", "cy", "ux", "uy", "a", "b", "bottom", "top", "material")

NO_ELLIPSES = Ellipses.circles(np.zeros((0, 2)), 1.0, 0.0, 0.0)
"""An empty set of ellipses."""


@dataclass(frozen=True, eq=False)
class Scene:
    """Everything rays can hit besides the floor: static prisms and (moving) elliptic cylinders."""

    prisms: Prisms
    parts: Ellipses = NO_ELLIPSES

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

def _ellipse_intervals(ox: float, oy: float, d: FloatArray, e: Ellipses) -> tuple[FloatArray, FloatArray]:
    """Intervals (E, R) of the rays (ox, oy) + s*d, d (2, R), inside the ellipses; NaN (which fails every
    comparison) where a ray misses."""
    inv_a, inv_b = e._inverse_axes
    pu, pv, c = _ellipse_origin(ox, oy, e)
    return _quadratic_intervals(pu[:, None], pv[:, None], c[:, None], e.ux[:, None], e.uy[:, None], inv_a[:, None], inv_b[:, None], d[0], d[1])


def _ellipse_origin(ox: float, oy: float, e: Ellipses) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The rays' origin in each ellipse's frame scaled to a unit circle (pu, pv), and pu^2 + pv^2 - 1."""
    inv_a, inv_b = e._inverse_axes
    px, py = ox - e.cx, oy - e.cy
    pu = (px * e.ux + py * e.uy) * inv_a
    pv = (py * e.ux - px * e.uy) * inv_b
    return pu, pv, pu * pu + pv * pv - 1.0


def _quadratic_intervals(
    pu: FloatArray, pv: FloatArray, c: FloatArray, ux: FloatArray, uy: FloatArray, inv_a: FloatArray, inv_b: FloatArray, dx: FloatArray, dy: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """|p + s*q|^2 = 1 in an ellipse's unit-circle frame, q the ray's direction there: the roots (NaN on a miss).
    Elementwise over broadcast arguments, so every ray-ellipse pair gets the same bits however it is batched."""
    du = ux * dx
    du += uy * dy
    du *= inv_a
    dv = ux * dy
    dv -= uy * dx
    dv *= inv_b
    qq = du * du
    qq += dv * dv
    minus_b = pu * du
    minus_b += pv * dv
    np.negative(minus_b, out=minus_b)
    disc = minus_b * minus_b
    disc -= qq * c
    with np.errstate(invalid="ignore"):
        root = np.sqrt(disc, out=disc)  # NaN where the discriminant is negative
    s_in = minus_b - root
    s_in /= qq
    s_out = np.add(minus_b, root, out=minus_b)
    s_out /= qq
    return s_in, s_out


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


def ray_ellipse_intervals(origin: ArrayLike, directions: ArrayLike, ellipses: Ellipses) -> tuple[FloatArray, FloatArray]:
    """Intervals of rays o + s*d inside elliptic footprints; ``(s_in, s_out)`` each (E, R), ``(inf, -inf)`` on a miss."""
    ox, oy, d = _xy(origin, directions)
    return _misses_as_empty(*_ellipse_intervals(ox, oy, d, ellipses))


def _misses_as_empty(s_in: FloatArray, s_out: FloatArray) -> tuple[FloatArray, FloatArray]:
    miss = np.isnan(s_in)
    s_in[miss], s_out[miss] = np.inf, -np.inf
    return s_in, s_out


def scene_intervals(origin: ArrayLike, directions: ArrayLike, scene: Scene) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Ray intervals against every object of a scene: ``(s_in, s_out)`` (N, R) and the objects' bottom, top (N,)."""
    p_in, p_out = ray_prism_intervals(origin, directions, scene.prisms)
    e_in, e_out = ray_ellipse_intervals(origin, directions, scene.parts)
    return (
        np.concatenate([p_in, e_in]),
        np.concatenate([p_out, e_out]),
        np.concatenate([scene.prisms.bottom, scene.parts.bottom]),
        np.concatenate([scene.prisms.top, scene.parts.top]),
    )


# --- Laser ----------------------------------------------------------------------------------


def cast_scan(origin: ArrayLike, heading: float, angles: ArrayLike, height: float, scene: Scene, range_max: float) -> FloatArray:
    """Planar scan at ``height``: the range along each beam to the first object covering that height.

    Beams are at ``heading + angles`` (world frame). Returns ranges; ``inf`` where nothing is hit within
    ``range_max``. A beam starting inside an object has range 0.
    """
    beam = heading + np.asarray(angles, dtype=float)
    ox, oy = _point(origin)
    normals, offsets, _, _ = scene.prisms.padded((scene.prisms.bottom <= height) & (height <= scene.prisms.top))
    parts = scene.parts.covering(height)
    inv_a, inv_b = parts._inverse_axes
    return cast_beams(np.cos(beam), np.sin(beam), ox, oy, normals, offsets, parts.cx, parts.cy, parts.ux, parts.uy, inv_a, inv_b, range_max)

# --- Depth camera -------------------------------------------------------------------------


def _vertical_windows(k: FloatArray, camera_height: float, bottom: FloatArray, top: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Per object and row, the depths [lo, hi] where the row's ray height h = camera_height - k*z is in [bottom, top]."""
    with np.errstate(divide="ignore", invalid="ignore"):
        s_top = (camera_height - top)[:, None] / k  # depth where the ray crosses the top
        s_bottom = (camera_height - bottom)[:, None] / k
    level = ((bottom <= camera_height) & (camera_height <= top))[:, None]
    down, up = k > 0, k < 0
    lo = np.where(down, s_top, np.where(up, s_bottom, np.where(level, -np.inf, np.inf)))
    hi = np.where(down, s_bottom, np.where(up, s_top, np.where(level, np.inf, -np.inf)))
    return lo, hi


class _CameraModel:
    """What a render needs that depends only on the (subsampled) intrinsics, the range limit and the tilt."""

    def __init__(self, intr: CameraIntrinsics, max_range: float) -> None:
        self.width, self.height = intr.width, intr.height
        self.a = _readonly((np.arange(intr.width) + intr.pixel_offset - intr.cx) / intr.fx)  # rightward slope of each column
        self.k = _readonly((np.arange(intr.height) + intr.pixel_offset - intr.cy) / intr.fy)  # downward slope of each row
        self.a_first, self.a_last = float(self.a[0]), float(self.a[-1])
        self.max_range = max_range
        self._rows: dict[float, tuple[FloatArray, FloatArray]] = {}
        self._floors: dict[tuple[float, float], NDArray[np.float32]] = {}
        self._windows: dict[tuple[float, float, tuple[float, ...], tuple[float, ...]], tuple[NDArray[Any], ...]] = {}

    def rows(self, tilt: float) -> tuple[FloatArray, FloatArray]:
        """Per row, how far a ray goes forward (m) and down (g) per metre of optical depth, for a camera pitched
        down by ``tilt``: m = cos t - k sin t, g = sin t + k cos t (exactly 1 and k when level)."""
        out = self._rows.get(tilt)
        if out is None:
            c, s = math.cos(tilt), math.sin(tilt)
            out = (_readonly(c - s * self.k), _readonly(s + c * self.k))
            self._rows[tilt] = out
        return out

    def floor(self, camera_height: float, tilt: float = 0.0) -> NDArray[np.float32]:
        """The depth image of the bare floor (inf beyond max_range and above the horizon), read-only."""
        key = (camera_height, tilt)
        img = self._floors.get(key)
        if img is None:
            g = self.rows(tilt)[1]
            with np.errstate(divide="ignore"):
                floor = np.where(g > 0, camera_height / g, np.inf)
            floor = np.where(floor <= self.max_range, floor, np.inf).astype(np.float32)
            img = _readonly(np.repeat(floor[:, None], self.width, axis=1), np.float32)
            if len(self._floors) > 16:
                self._floors.clear()
            self._floors[key] = img
        return img

    def windows(self, camera_height: float, tilt: float, bottom: FloatArray, top: FloatArray) -> tuple[NDArray[Any], ...]:
        """Per object and row (N, H): the float32 vertical window (lo, hi) and whether lo <= hi, read-only and cached."""
        key = (camera_height, tilt, tuple(bottom.tolist()), tuple(top.tolist()))
        out = self._windows.get(key)
        if out is None:
            lo, hi = _vertical_windows(self.rows(tilt)[1], camera_height, bottom, top)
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
    """A per-thread depth buffer, so the image being rendered is not allocated afresh for every frame."""

    def __init__(self) -> None:
        self.buffer = np.empty(0, dtype=np.float32)

    def get(self, size: int) -> NDArray[np.float32]:
        if size > len(self.buffer):
            self.buffer = np.empty(size, dtype=np.float32)
        return self.buffer[:size]


_SCRATCH = _Scratch()

_NORMAL_QUANTILES = _readonly(ndtri((np.arange(65536) + 0.5) / 65536), np.float32)
"""Standard normal quantiles of 65536 equiprobable bins: a 16-bit uniform draw indexes one Gaussian sample
(within 4.3 sigma, at a small fraction of the cost of drawing Gaussians one by one)."""


def _uniform_bits(rng: np.random.Generator, n: int) -> NDArray[np.uint16]:
    """n 16-bit uniform draws: each indexes one of _NORMAL_QUANTILES, a standard normal sample."""
    return rng.bit_generator.random_raw((n + 3) // 4).view(np.uint16)[:n]


_NO_BITS = np.zeros(0, dtype=np.uint16)


def _bernoulli_positions(rng: np.random.Generator, n: int, p: float) -> NDArray[np.intp]:
    """Sorted indices of the successes among n independent Bernoulli(p) trials, drawn as geometric gaps
    (about n*p draws instead of n)."""
    if n == 0 or p <= 0.0:
        return np.zeros(0, dtype=np.intp)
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
    *,
    tilt: float = 0.0,
    flying_pixels: float = 0.0,
    hair_dropout: float = 0.0,
    clothing_dropout: float = 0.0,
    edge_jump: float = EDGE_JUMP,
    per_pixel: bool = False,
) -> NDArray[np.float32]:
    """A depth image (optical z, metres, NaN where invalid) from a camera posed in the world.

    ``camera_pose_f0`` is Fk in F0 (x along the optical axis, level); the camera is pitched down by ``tilt``
    (rad) about its x-y axis. A level camera is rendered column by column, a tilted one (or any, with
    ``per_pixel``) with one ray per pixel of each object's image block: the two give the same image at tilt 0.
    Every ``stride``-th pixel is rendered, matching ``intrinsics.scaled(stride)``. Surfaces beyond
    ``max_range`` give no return.

    The Kinect v2's artefacts need ``rng`` and are all off by default (the world turns them on with the
    defaults of this module): ``flying_pixels``, the fraction of the pixels at a depth edge (a neighbour more
    than ``edge_jump`` times the nearer depth away) given a depth mixed between the two sides, uniformly;
    ``hair_dropout`` and ``clothing_dropout``, the fractions of the pixels on MATERIAL_HAIR and MATERIAL_DARK
    parts with no return; ``dropout``, the fraction of all pixels missing; Gaussian noise with sigma =
    depth_noise_m * z^2; then NaN outside [min_range, max_range].
    """
    if (depth_noise_m > 0 or dropout > 0 or flying_pixels > 0 or hair_dropout > 0 or clothing_dropout > 0) and rng is None:
        raise ValueError("depth noise, dropout and the Kinect artefacts need a random generator")
    cam = _camera_model(intrinsics, int(stride), float(max_range))
    camera_height, tilt = float(camera_height), float(tilt)
    marks_wanted = hair_dropout > 0 or clothing_dropout > 0
    if tilt == 0.0 and not per_pixel:
        depth, marked = _render_level(camera_pose_f0, camera_height, cam, scene, marks_wanted)
    else:
        if not cam.rows(tilt)[0].min() > 0:
            raise ValueError(f"a camera tilted by {math.degrees(tilt):.1f} deg sees rows pointing straight up or down")
        depth, marked = _render_per_pixel(camera_pose_f0, camera_height, cam, scene, tilt, marks_wanted)
    flat = depth.reshape(-1)
    if flying_pixels > 0 and rng is not None:
        _mix_edges(depth, rng, flying_pixels, edge_jump)
    bits = _NO_BITS
    if depth_noise_m > 0 and rng is not None:
        bits = _uniform_bits(rng, len(flat))
    out = finish_depth(flat, bits, _NORMAL_QUANTILES, depth_noise_m, min_range, max_range)
    if rng is not None:
        out[_bernoulli_positions(rng, len(out), dropout)] = np.nan
        for material, fraction in ((MATERIAL_HAIR, hair_dropout), (MATERIAL_DARK, clothing_dropout)):
            if fraction > 0:
                idx = marked.get(material, np.zeros(0, dtype=np.intp))
                out[idx[_bernoulli_positions(rng, len(idx), fraction)]] = np.nan
    return out.reshape(cam.height, cam.width)


def _mix_edges(depth: NDArray[np.float32], rng: np.random.Generator, fraction: float, jump: float) -> None:
    """Flying pixels, in place: a ``fraction`` of the pixels with a neighbour (left, right, above, below) more
    than ``jump`` times the nearer depth away get a depth uniformly between their own and that neighbour's."""
    flat = depth.reshape(-1)
    pixel, partner = edge_pairs(depth, np.float32(1.0 + jump))
    chosen = _bernoulli_positions(rng, len(pixel), fraction)
    pixel, partner = pixel[chosen], partner[chosen]
    own = flat[pixel]
    other = flat[partner]
    flat[pixel] = own + rng.random(len(pixel), dtype=np.float32) * (other - own)


def _winners(flat: NDArray[np.float32], marked: list[tuple[NDArray[np.intp], NDArray[np.float32], NDArray[np.int8]]]) -> dict[int, NDArray[np.intp]]:
    """The pixels each marked material won after all objects are drawn, sorted, per material."""
    masks: dict[int, NDArray[np.bool_]] = {}
    for pix, value, material in marked:
        won = flat[pix] == value
        won &= value < np.inf
        for m in np.unique(material).tolist():
            mask = masks.setdefault(m, np.zeros(len(flat), dtype=bool))
            mask[pix[won & (material == m)]] = True
    return {m: np.flatnonzero(mask) for m, mask in masks.items()}


def _render_level(
    pose: Pose2D, camera_height: float, cam: _CameraModel, scene: Scene, marks_wanted: bool
) -> tuple[NDArray[np.float32], dict[int, NDArray[np.intp]]]:
    """The clean depth image (inf: no return) of a level camera, column by column (compiled:
    :func:`pfd.sim_drivers.raycast_kernels.render_level`), in the thread's scratch buffer."""
    c, s = math.cos(pose.theta), math.sin(pose.theta)
    ox, oy = float(pose.x), float(pose.y)
    depth = _SCRATCH.get(cam.height * cam.width).reshape(cam.height, cam.width)
    np.copyto(depth, cam.floor(camera_height))
    prisms, parts = scene.prisms, scene.parts
    normals, offsets, bottom, top = prisms.padded(prisms._in_view(ox, oy, c, s, cam.a_first, cam.a_last, cam.max_range))
    p_lo, p_hi, _ = cam.windows(camera_height, 0.0, bottom, top)
    e_lo, e_hi, _ = cam.windows(camera_height, 0.0, parts.bottom, parts.top)
    inv_a, inv_b = parts._inverse_axes
    marked = render_level(
        depth, cam.a, ox, oy, c, s, cam.max_range, normals, offsets, p_lo, p_hi,
        parts.cx, parts.cy, parts.ux, parts.uy, inv_a, inv_b, e_lo, e_hi, parts.material, marks_wanted,
    )
    return depth, marked or {}


def _slopes(f: FloatArray, l: FloatArray) -> tuple[float, float] | None:
    """The range of leftward slopes l/f of points of a footprint in the camera's yaw frame, or None when it
    reaches behind the camera's vertical plane (then every column may see it)."""
    if not f.min() > 1e-9:
        return None
    slope = l / f
    return float(slope.min()), float(slope.max())


def _render_per_pixel(
    pose: Pose2D, camera_height: float, cam: _CameraModel, scene: Scene, tilt: float, marks_wanted: bool
) -> tuple[NDArray[np.float32], dict[int, NDArray[np.intp]]]:
    """The clean depth image of a camera pitched down by ``tilt``: one ray per pixel of each object's block.

    A pixel (row r, column c) looks along m_r forward and -a_c leftward per metre of depth z (see
    :meth:`_CameraModel.rows`), falling g_r: the 2-D interval of that ray is in units of z, and an object's
    block is bounded by its forward distance (z = forward / m_r) and by the slopes -a_c / m_r its footprint
    subtends."""
    width, max_range = cam.width, cam.max_range
    m, _ = cam.rows(tilt)
    m_lo, m_hi = float(m.min()), float(m.max())
    c, s = math.cos(pose.theta), math.sin(pose.theta)
    ox, oy = float(pose.x), float(pose.y)
    depth = _SCRATCH.get(width * cam.height).reshape(cam.height, width)
    np.copyto(depth, cam.floor(camera_height, tilt))
    a_first = min(cam.a_first / m_lo, cam.a_first / m_hi)  # the slopes of the outermost pixels
    a_last = max(cam.a_last / m_lo, cam.a_last / m_hi)

    reach = max_range * m_hi  # the farthest forward a pixel's ray gets within max_range of depth
    prisms, parts = scene.prisms, scene.parts
    pi = np.flatnonzero(prisms._in_view(ox, oy, c, s, a_first, a_last, reach)) if len(prisms) else np.zeros(0, dtype=np.intp)
    ei = np.flatnonzero(parts._in_view(ox, oy, c, s, a_first, a_last, reach)) if len(parts) else np.zeros(0, dtype=np.intp)
    bottom = np.concatenate([prisms.bottom[pi], parts.bottom[ei]])
    top = np.concatenate([prisms.top[pi], parts.top[ei]])
    if not len(bottom):
        return depth, {}
    lo, hi, valid = cam.windows(camera_height, tilt, bottom, top)
    flat = depth.reshape(-1)
    marked = []
    objects = [(True, int(i)) for i in pi] + [(False, int(i)) for i in ei]
    with np.errstate(divide="ignore", invalid="ignore"):
        for row, (is_prism, i) in enumerate(objects):
            if is_prism:
                v = prisms.vertices[i] - (ox, oy)
                f, l = v[:, 0] * c + v[:, 1] * s, v[:, 1] * c - v[:, 0] * s
                f_min, f_max, slopes = float(f.min()), float(f.max()), _slopes(f, l)
            else:
                vx, vy = parts.cx[i] - ox, parts.cy[i] - oy
                fc, lc, radius = vx * c + vy * s, vy * c - vx * s, max(parts.a[i], parts.b[i])
                f_min, f_max = float(fc - radius), float(fc + radius)
                slopes = None
                if f_min > 1e-9:
                    bearing, half = math.atan2(lc, fc), math.asin(min(radius / math.hypot(fc, lc), 1.0))
                    slopes = (math.tan(bearing - half), math.tan(bearing + half))
            if f_max <= 0:
                continue
            # Rows whose window can meet depths in [f_min, f_max] / m (loosely: the pixels decide exactly).
            near_z = max(f_min, 0.0) / m * (1 - 1e-6) - 1e-6
            far_z = np.minimum(f_max / m * (1 + 1e-6) + 1e-6, max_range)
            rows = np.flatnonzero(valid[row] & (lo[row] <= far_z) & (hi[row] >= near_z))
            if not len(rows):
                continue
            r0, r1 = int(rows[0]), int(rows[-1]) + 1
            c0, c1 = 0, width
            if slopes is not None:
                mb = m[r0:r1]
                a_lo = min(-slopes[1] * float(mb.min()), -slopes[1] * float(mb.max()))
                a_hi = max(-slopes[0] * float(mb.min()), -slopes[0] * float(mb.max()))
                c0 = max(int(np.searchsorted(cam.a, a_lo - 1e-6)) - 1, 0)
                c1 = min(int(np.searchsorted(cam.a, a_hi + 1e-6, side="right")) + 1, width)
                if c0 >= c1:
                    continue
            mr, ab = m[r0:r1, None], cam.a[None, c0:c1]
            d: FloatArray = np.empty((2, r1 - r0, c1 - c0))
            np.multiply(ab, s, out=d[0])
            d[0] += mr * c
            np.multiply(ab, -c, out=d[1])
            d[1] += mr * s
            d = d.reshape(2, -1)
            if is_prism:
                s_in, s_out = _edge_intervals(prisms._subset(np.arange(len(prisms)) == i), ox, oy, d)
            else:
                s_in, s_out = _ellipse_intervals(ox, oy, d, parts.take(np.array([i])))
            np.maximum(s_in, 0.0, out=s_in)
            np.minimum(s_out, max_range, out=s_out)
            hit = s_in <= s_out
            near = np.where(hit, s_in, np.inf).astype(np.float32).reshape(r1 - r0, c1 - c0)
            far = np.where(hit, s_out, -np.inf).astype(np.float32).reshape(r1 - r0, c1 - c0)
            np.maximum(near, lo[row, r0:r1, None], out=near)
            np.minimum(far, hi[row, r0:r1, None], out=far)
            ok = near <= far
            np.divide(near, ok, out=near)
            block = depth[r0:r1, c0:c1]
            np.fmin(block, near, out=block)
            if marks_wanted and not is_prism and parts.material[i]:
                pix = (np.arange(r0, r1)[:, None] * width + np.arange(c0, c1)).reshape(-1)
                marked.append((pix, near.reshape(-1), np.full(len(pix), parts.material[i], dtype=np.int8)))
    return depth, _winners(flat, marked) if marked else {}
