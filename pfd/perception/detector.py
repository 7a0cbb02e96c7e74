"""Depth-only person detection: level the depth image with the known mount, grid it on the floor, keep
person-sized clusters, and locate each person by the head.

The camera's height and tilt are known from the mount, so the floor needs no fitting: a point's height is
``up . p + h`` with ``up = (0, -cos(tilt), -sin(tilt))`` in the optical frame (x right, y down, z forward).
Points between the floor band and the ceiling band are binned on a ground-plane grid, connected cells
form clusters, and a cluster counts as a person by its height, footprint and point count. A cluster cut by
the top or a side edge of the view is not judged at all: its true height or width is unknown, and walls
taller or wider than the view would otherwise pass. The position is taken from the head, because
obstacles lower than the camera hide the legs while the head stays in view.
Everything is vectorised over pixels and grid cells: clusters that cannot hold a person (low, too tall, cut
by the edge of the view, without a head) are rejected from statistics of all cells at once, and Python
loops only run over the few candidate clusters that remain.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from pfd.config import DetectorConfig
from pfd.drivers.interfaces import CameraIntrinsics, DepthFrame
from pfd.geometry import FloatArray

HEAD_SEPARATION = 0.3
"""Two heads of one merged cluster are at least this far apart on the floor (m), as in PCL's sub-clustering."""

HEAD_DIP = 0.15
"""Two height-map maxima are separate heads only if every path between them dips this much below the lower (m).

Without the dip a flat-topped wall or a cylinder-like torso would be cut into several "people"."""

MIN_VISIBLE_SPAN = 0.4
"""A person's points span at least this much height (m): a person stands on the floor, and even behind a
counter or with the legs out of view more than this shows. Small things on shelves and tables do not."""

SIDE_MARGIN = 0.01
"""A cluster this close to a side edge of the view (fraction of the width) runs off it: registration leaves
the edge ragged by a few pixels."""

MAX_BODY_RADIUS = 0.3
"""Largest radius (m) credited when moving from the seen surface of the head to its axis."""

SCORE_AREA = 0.25
"""Visible body area (m^2) whose worth of points gives a full point-count score."""

_CLUSTER_STRUCTURE = np.ones((3, 3), dtype=bool)  # 8-connectivity on the ground grid
_BLOB_STRUCTURE = np.ones((3, 3, 3), dtype=bool)  # 26-connectivity in the voxel grid


@dataclass(frozen=True, eq=False)
class PersonDetection:
    """A detected person.

    ``(x, y)`` is the ground position in the Kinect frame Fk (REP-103: x forward, y left), ``height`` the
    top of the person above the floor, ``head`` the head centroid in the camera optical frame, ``bbox``
    the half-open image box (row0, col0, row1, col1) in full-resolution pixels.
    """

    x: float
    y: float
    height: float
    head: FloatArray
    n_points: int
    score: float
    bbox: tuple[int, int, int, int]

    @property
    def range(self) -> float:
        return math.hypot(self.x, self.y)

    @property
    def bearing(self) -> float:
        """Bearing in Fk (positive to the left)."""
        return math.atan2(self.y, self.x)


@dataclass(frozen=True)
class BlobBox:
    """The region :func:`nearest_blob` searches, in the camera optical frame (x right, y down, z forward).

    ``min_points`` is counted at full resolution and scaled down with the detector's stride.
    """

    half_width: float = 0.6
    y_min: float = -1.0
    y_max: float = 1.0
    z_min: float = 0.3
    z_max: float = 2.0
    min_points: int = 1000


@dataclass(frozen=True, eq=False)
class Blob:
    """The nearest blob: centroid ground position ``(x, y)`` and ``bearing`` in Fk, centroid in the optical frame."""

    x: float
    y: float
    bearing: float
    centroid: FloatArray
    depth: float
    n_points: int
    bbox: tuple[int, int, int, int]

    def as_json(self) -> dict[str, object]:
        """Plain data for reports (metres, degrees)."""
        return {
            "x": round(self.x, 3),
            "y": round(self.y, 3),
            "bearing_deg": round(math.degrees(self.bearing), 2),
            "depth": round(self.depth, 3),
            "centroid": [round(float(v), 3) for v in self.centroid],
            "points": self.n_points,
            "bbox": list(self.bbox),
        }

    def describe(self) -> str:
        """One line for people: where the blob is and how big."""
        side = "left" if self.bearing > 0 else "right"
        return (
            f"x={self.x:.2f} m, y={self.y:.2f} m in Fk, bearing {math.degrees(self.bearing):+.1f} deg ({side}), "
            f"median depth {self.depth:.2f} m, {self.n_points} points"
        )


@dataclass(frozen=True)
class _Rays:
    """Back-projection factors of a subsampled image: optical x / z per column and y / z per row."""

    x: NDArray[np.float32]
    y: NDArray[np.float32]
    column: NDArray[np.int32]  # column index of every pixel (flattened)
    focal_area: float  # fx * fy of the subsampled image: pixels per m^2 at 1 m
    x_bound: float  # the largest |x / z|


_RAY_CACHE: dict[tuple[CameraIntrinsics, int, int, int], _Rays] = {}
_RAY_CACHE_SIZE = 16


def _strides(frame: DepthFrame, sensor_stride: int) -> tuple[int, int]:
    """(step over the frame's pixels, total step over sensor pixels) for a stride given in sensor pixels."""
    step = max(1, round(sensor_stride / frame.decimation))
    return step, step * frame.decimation


def _rays(intrinsics: CameraIntrinsics, stride: int, rows: int, cols: int) -> _Rays:
    """The (cached, read-only) back-projection factors of the image subsampled by ``stride`` to rows x cols."""
    key = (intrinsics, stride, rows, cols)
    rays = _RAY_CACHE.get(key)
    if rays is None:
        intr = intrinsics.scaled(stride)
        xf = ((np.arange(cols) + intr.pixel_offset - intr.cx) / intr.fx).astype(np.float32)
        yf = ((np.arange(rows) + intr.pixel_offset - intr.cy) / intr.fy).astype(np.float32)
        column = np.tile(np.arange(cols, dtype=np.int32), rows)
        for a in (xf, yf, column):
            a.flags.writeable = False
        rays = _Rays(xf, yf, column, intr.fx * intr.fy, float(np.abs(xf).max()) if cols else 0.0)
        if len(_RAY_CACHE) >= _RAY_CACHE_SIZE:
            _RAY_CACHE.clear()
        _RAY_CACHE[key] = rays
    return rays


def _subsample(frame: DepthFrame, stride: int) -> NDArray[np.float32]:
    """Every stride-th pixel of the depth image as a contiguous float32 array (not to be written to)."""
    return np.ascontiguousarray(np.asarray(frame.depth_m)[::stride, ::stride], dtype=np.float32)


@dataclass(frozen=True)
class _Levelled:
    """Per-pixel geometry of the subsampled image (float32, shape of the subsampled image)."""

    valid: NDArray[np.bool_]
    x: NDArray[np.float32]  # optical x
    y: NDArray[np.float32]  # optical y
    z: NDArray[np.float32]  # optical z (depth)
    height: NDArray[np.float32]  # above the floor
    forward: NDArray[np.float32]  # Fk x
    left: NDArray[np.float32]  # Fk y
    focal_area: float  # fx * fy of the subsampled image: pixels per m^2 at 1 m


def _level(frame: DepthFrame, stride: int, camera_height: float, tilt: float, max_range: float) -> _Levelled:
    """Back-project every stride-th pixel and express it in floor coordinates; invalid pixels get depth 0."""
    depth = _subsample(frame, stride)
    rays = _rays(frame.intrinsics, stride, *depth.shape)
    valid = (depth > 0) & (depth <= max_range)
    z = np.where(valid, depth, np.float32(0))
    x = rays.x[None, :] * z
    y = rays.y[:, None] * z
    c, s = math.cos(tilt), math.sin(tilt)
    height = camera_height - c * y - s * z
    forward = c * z - s * y
    return _Levelled(valid, x, y, z, height, forward, -x, rays.focal_area)


def _bbox(flat: NDArray[np.intp], cols: int, stride: int, shape: tuple[int, ...]) -> tuple[int, int, int, int]:
    """Half-open full-resolution box around flat indices of the subsampled image."""
    r, c = np.divmod(flat, cols)
    return (
        int(r.min()) * stride,
        int(c.min()) * stride,
        min(int(r.max()) * stride + stride, shape[0]),
        min(int(c.max()) * stride + stride, shape[1]),
    )


def _major_extent(forward: NDArray[np.float32], left: NDArray[np.float32]) -> float:
    """Extent of a footprint along its principal axis (m): orientation-free, unlike a bounding box."""
    n = len(forward)
    if n < 2:
        return 0.0
    # pts = column_stack([forward, left]) - its mean, with the column means summed in order as
    # pts.mean(axis=0) does, but without the cost of reducing and updating strided columns.
    f = forward.astype(np.float64)
    l = left.astype(np.float64)
    pts = np.empty((n, 2), dtype=np.float64)
    np.subtract(f, np.cumsum(f)[-1] / n, out=pts[:, 0])
    np.subtract(l, np.cumsum(l)[-1] / n, out=pts[:, 1])
    _, vecs = np.linalg.eigh(pts.T @ pts)
    proj = pts @ vecs[:, -1]
    return float(proj.max() - proj.min())


def _peaks(hmap: NDArray[np.float32], radius: int, min_height: float) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Grid cells of the local maxima (within ``radius`` cells) of one cluster's height map (-inf outside the
    cluster) that are at least ``min_height`` high, in raster order."""
    local_max = ndimage.maximum_filter(hmap, size=2 * radius + 1, mode="constant", cval=-np.inf)
    return np.nonzero((hmap == local_max) & (hmap >= min_height))


def _heads(hmap: NDArray[np.float32], ci: NDArray[np.intp], cj: NDArray[np.intp], radius: int) -> list[tuple[int, int]]:
    """Grid cells of the separate heads in one cluster's height map, from its :func:`_peaks` ``ci, cj``.

    Candidates are local maxima at least HEAD_SEPARATION (``radius`` cells) apart, highest first; a lower
    candidate joins a higher one when both stay connected above (its height - HEAD_DIP), i.e. there is no
    neck-and-shoulders dip between them.
    """
    if len(ci) < 2:
        return [(int(i), int(j)) for i, j in zip(ci, cj)]
    order = np.argsort(-hmap[ci, cj], kind="stable")
    r2 = radius * radius
    peaks: list[tuple[int, int]] = []
    for i, j in zip(ci[order].tolist(), cj[order].tolist()):
        if all((i - pi) ** 2 + (j - pj) ** 2 >= r2 for pi, pj in peaks):
            peaks.append((i, j))
    heads = peaks[:1]
    quantum = 0.02  # connectivity labellings are shared between candidates of nearly equal height
    labellings: dict[int, NDArray[np.int32]] = {}
    for p in peaks[1:]:
        key = int(math.floor((float(hmap[p]) - HEAD_DIP) / quantum))
        if key not in labellings:
            labellings[key] = ndimage.label(hmap >= key * quantum, structure=_CLUSTER_STRUCTURE)[0]
        lab = labellings[key]
        if all(lab[p] != lab[h] for h in heads):
            heads.append(p)
    return heads


@dataclass(frozen=True)
class _Kept:
    """The points kept for clustering, in pixel order: flat pixel indices into the subsampled image, their
    columns and floor coordinates, and what :func:`_person` needs to know about the image."""

    pixels: NDArray[np.intp]
    column: NDArray[np.int32]
    height: NDArray[np.float32]
    forward: NDArray[np.float32]
    left: NDArray[np.float32]
    depth: NDArray[np.float32]  # the whole subsampled depth image, flattened
    rays: _Rays
    cols: int  # width of the subsampled image
    sides: tuple[int, int]  # first and last column of the subsampled image that hold any depth
    margin: int  # SIDE_MARGIN in columns


def _keep(frame: DepthFrame, stride: int, camera_height: float, tilt: float, cfg: DetectorConfig, half: float) -> _Kept | None:
    """The points of :func:`_level` between the floor and ceiling bands and inside the ground grid."""
    depth = _subsample(frame, stride)
    rows, cols = depth.shape
    rays = _rays(frame.intrinsics, stride, rows, cols)
    valid = (depth > 0) & (depth <= cfg.max_range)
    c, s = math.cos(tilt), math.sin(tilt)
    # Invalid pixels are left as they are (NaN, inf, ...) rather than zeroed: no point of theirs is kept.
    with np.errstate(invalid="ignore", over="ignore"):
        x = rays.x[None, :] * depth
        y = rays.y[:, None] * depth
        if c == 1.0 and s == 0.0:  # level: the same values as below, without the products
            height = camera_height - y
            forward = depth
            keep = valid & (height >= cfg.min_point_height)  # forward = depth > 0
        else:
            height = camera_height - c * y - s * depth
            forward = c * depth - s * y
            keep = valid & (height >= cfg.min_point_height)
            keep &= forward >= 0
    keep &= height <= cfg.max_point_height
    keep &= forward < half
    # |x| < half holds for every valid pixel when the field of view is narrow enough (with a margin for
    # the single-precision rounding of x and of the comparison).
    if not rays.x_bound * cfg.max_range * (1.0 + 1e-6) < half * (1.0 - 1e-6):
        keep &= np.abs(x) < half
    flat = np.flatnonzero(keep)
    if len(flat) == 0:
        return None
    # The side edges of the view are the outermost columns holding any depth: registered Kinect v1 images
    # have invalid bands at their sides. (The floor spans every column, so this stays at the true edge
    # otherwise. The top edge stays row 0: above people there is often nothing in range.)
    with_depth = np.flatnonzero(valid.any(axis=0))  # not empty: some pixel is kept
    sides = (int(with_depth[0]), int(with_depth[-1]))
    return _Kept(
        pixels=flat,
        column=rays.column[flat],
        height=height.ravel()[flat],
        forward=forward.ravel()[flat],
        left=-x.ravel()[flat],
        depth=depth.ravel(),
        rays=rays,
        cols=cols,
        sides=sides,
        margin=int(round(SIDE_MARGIN * cols)),
    )


def detect_people(frame: DepthFrame, camera_height: float, cfg: DetectorConfig, tilt: float = 0.0) -> list[PersonDetection]:
    """People in a depth frame, nearest first.

    ``camera_height`` is the optical centre above the floor (m) and ``tilt`` the camera's pitch, positive
    looking down (rad). Invalid depth (NaN, 0, negative, inf) is ignored; the result may be empty.
    """
    stride, sensor_stride = _strides(frame, cfg.stride)
    cell = cfg.cell
    n_fwd = int(math.ceil(cfg.max_range / cell))
    n_left = 2 * n_fwd
    half = n_fwd * cell
    kept = _keep(frame, stride, camera_height, tilt, cfg, half)
    if kept is None:
        return []
    # Both are >= 0 already: forward >= 0, and left > -half in the arithmetic used for left + half.
    ix = np.minimum((kept.forward / cell).astype(np.intp), n_fwd - 1)
    iy = np.minimum(((kept.left + half) / cell).astype(np.intp), n_left - 1)
    # Only the part of the ground grid holding points is built; the crop keeps the clusters' raster order.
    ix -= int(ix.min())
    iy -= int(iy.min())
    grid_shape = (int(ix.max()) + 1, int(iy.max()) + 1)
    width = grid_shape[1]
    cells = ix * width + iy

    counts = np.bincount(cells, minlength=grid_shape[0] * width)
    hmax = np.full(len(counts), -np.inf, dtype=np.float32)
    np.maximum.at(hmax, cells, kept.height)
    occupied = np.flatnonzero(counts)
    open_cell, head_cell = _cell_hopes(kept, cells, hmax, grid_shape, occupied, cfg)
    if not (open_cell.any() and head_cell.any()):
        return []
    labels, n_labels = ndimage.label(counts.reshape(grid_shape) > 0, structure=_CLUSTER_STRUCTURE)
    lab_flat = labels.ravel()
    occupied_label = lab_flat[occupied]
    hopeful = np.zeros(n_labels + 1, dtype=bool)
    hopeful[occupied_label[open_cell]] = True
    headed = np.zeros(n_labels + 1, dtype=bool)
    headed[occupied_label[head_cell]] = True
    points = np.bincount(occupied_label, weights=counts[occupied], minlength=n_labels + 1)
    min_points = max(1, int(math.ceil(cfg.min_points / sensor_stride**2)))
    candidates = np.flatnonzero(hopeful & headed & (points >= min_points))
    if len(candidates) == 0:
        return []

    # The points of the candidate clusters (indices into the kept points), and their labels.
    is_candidate = np.zeros(n_labels + 1, dtype=bool)
    is_candidate[candidates] = True
    candidate_cell = np.zeros(len(counts), dtype=bool)
    candidate_cell[occupied[is_candidate[occupied_label]]] = True
    chosen = np.flatnonzero(candidate_cell[cells])
    chosen_label = lab_flat[cells[chosen]] if len(candidates) > 1 else None
    radius = max(1, int(round(HEAD_SEPARATION / cell)))
    groups: list[NDArray[np.intp]] = []
    for k in candidates:
        members = chosen if chosen_label is None else chosen[chosen_label == k]
        cluster_cells = occupied[occupied_label == k]
        ci, cj = np.divmod(cluster_cells, width)
        # The first head is the highest cell (the first of equals, in raster order). When every other
        # cell of head height is nearer to it than ``radius``, all other peaks are suppressed by it.
        tops = hmax[cluster_cells]
        t = int(np.argmax(tops))
        tall = tops >= cfg.min_person_height
        if not np.any((ci[tall] - ci[t]) ** 2 + (cj[tall] - cj[t]) ** 2 >= radius * radius):
            groups.append(members)
            continue
        sl = (slice(int(ci.min()), int(ci.max()) + 1), slice(int(cj.min()), int(cj.max()) + 1))
        inside = labels[sl] == k
        hmap = np.where(inside, hmax.reshape(grid_shape)[sl], np.float32(-np.inf))
        pi, pj = _peaks(hmap, radius, cfg.min_person_height)
        # Every part of the cluster holds its head, a peak: when all peaks are too tall, so are all parts.
        if float(hmap[pi, pj].min()) > cfg.max_person_height:
            continue
        heads = _heads(hmap, pi, pj, radius)
        if len(heads) < 2:
            groups.append(members)
            continue
        # Split between heads: each occupied cell goes to the nearest head on the floor.
        hi = np.array([h[0] for h in heads])
        hj = np.array([h[1] for h in heads])
        ii, jj = np.nonzero(inside)
        owner_grid = np.full(inside.shape, -1, dtype=np.intp)
        owner_grid[ii, jj] = np.argmin((ii[:, None] - hi) ** 2 + (jj[:, None] - hj) ** 2, axis=1)
        owner = owner_grid[ix[members] - sl[0].start, iy[members] - sl[1].start]
        groups.extend(members[owner == m] for m in range(len(heads)))

    people = [
        p
        for g in groups
        if len(g) >= min_points and (p := _person(kept, g, cfg, stride, np.shape(frame.depth_m))) is not None
    ]
    people.sort(key=lambda p: p.range)
    return people


def _cell_hopes(
    kept: _Kept,
    cells: NDArray[np.intp],
    hmax: NDArray[np.float32],
    grid_shape: tuple[int, int],
    occupied: NDArray[np.intp],
    cfg: DetectorConfig,
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Which occupied cells may be the top of a person, and which may be a person's head.

    :func:`_person` judges a part of a cluster (the whole cluster, or its share around one head) by the
    tallest point of the part, and a part is made of whole grid cells. So a part is rejected whenever the
    cell holding its top is closed: that top is outside the person heights, or the head band below it
    reaches the first image row within the cell itself, or the cell holds a point at a side edge of the
    view. Each part also holds its head, a peak of the cluster's height map at least min_person_height
    high, and its top is no lower than that. A cluster without an open cell or without a possible head
    yields nobody and needs no head analysis. The tests are exact or err towards keeping a cluster, so
    the result is that of judging every cluster in full.
    """
    h = hmax[occupied]
    top = h.astype(np.float64)  # _person compares in double precision
    open_cell = (top >= cfg.min_person_height) & (top <= cfg.max_person_height)
    # The kept points are in pixel order, so those in the first image row come first.
    n_first = int(np.searchsorted(kept.pixels, kept.cols))
    if n_first > 0:
        row_top = np.full(len(hmax), -np.inf, dtype=np.float32)
        np.maximum.at(row_top, cells[:n_first], kept.height[:n_first])
        open_cell &= row_top[occupied].astype(np.float64) < top * (1.0 - cfg.head_fraction)
    col = kept.column
    at_side = (col <= kept.sides[0] + kept.margin) | (col >= kept.sides[1] - kept.margin)
    side_cells = cells[at_side]
    if len(side_cells) > 0:
        side_cell = np.zeros(len(hmax), dtype=bool)
        side_cell[side_cells] = True
        open_cell &= ~side_cell[occupied]
    # A peak is no lower than its 8 neighbours, and occupied neighbours belong to the same cluster. (The
    # peaks' own threshold is applied as _peaks does, in single precision.)
    head_cell = (h == ndimage.maximum_filter(hmax.reshape(grid_shape), size=3, mode="constant", cval=-np.inf).ravel()[occupied]) & (h >= cfg.min_person_height)
    head_cell &= top <= cfg.max_person_height
    return open_cell, head_cell


def _mean(a: NDArray[np.floating]) -> np.floating:
    """``a.mean()`` of a non-empty 1-D array, the same value without numpy's per-call overhead."""
    return a.dtype.type(float(np.add.reduce(a)) / len(a))


def _std(a: NDArray[np.floating]) -> np.floating:
    """``np.std(a)`` of a non-empty 1-D array, the same value without numpy's per-call overhead."""
    d = a - _mean(a)
    d *= d
    return np.sqrt(_mean(d))


def _person(kept: _Kept, g: NDArray[np.intp], cfg: DetectorConfig, stride: int, shape: tuple[int, ...]) -> PersonDetection | None:
    """Judge one cluster (indices ``g`` into the kept points) and locate it, or None if it is not a person."""
    h = kept.height[g]
    top = float(h.max())
    if not cfg.min_person_height <= top <= cfg.max_person_height or top - float(h.min()) < MIN_VISIBLE_SPAN:
        return None
    head_band = h >= top * (1.0 - cfg.head_fraction)  # never empty: it holds the top
    pix = kept.pixels[g]
    cols = kept.cols
    head_pix = pix[head_band]
    # A top in the first image row is cut off: the true height is unknown, and anything from a person to a
    # wall taller than the field of view looks like this.
    if head_pix[0] < cols:  # pixel order: the first is the highest in the image
        return None
    # Likewise a cluster running off the side of the view: its width is unknown, and a wall's end or a
    # door frame at the edge of the view would look person-sized.
    c = kept.column[g]
    c_min, c_max = int(c.min()), int(c.max())
    if c_min <= kept.sides[0] + kept.margin or c_max >= kept.sides[1] - kept.margin:
        return None
    fwd, lft = kept.forward[g], kept.left[g]
    extent = _major_extent(fwd, lft)
    if extent > cfg.max_person_width:
        return None

    # The head's points in the optical frame (x = -left), as _level computes them.
    head_fwd, head_lft = fwd[head_band], lft[head_band]
    z = kept.depth[head_pix]
    y = kept.rays.y[head_pix // cols] * z
    head = np.array([_mean(-head_lft), _mean(y), _mean(z)], dtype=np.float64)
    # The camera sees the near surface of the head; move from that surface's centroid to the head's axis.
    # A round cross-section of radius r sampled evenly across has a lateral std of r / sqrt(3) and its
    # surface centroid pi/4 * r in front of the axis (for a sphere the same estimate gives 0.68 r, true 2/3 r).
    gx, gy = float(_mean(head_fwd)), float(_mean(head_lft))
    dist = math.hypot(gx, gy)
    ux, uy = (gx / dist, gy / dist) if dist > 0 else (1.0, 0.0)
    lateral = head_fwd * -uy + head_lft * ux
    radius = min(math.sqrt(3.0) * float(_std(lateral)), MAX_BODY_RADIUS)
    gx += math.pi / 4 * radius * ux
    gy += math.pi / 4 * radius * uy

    rng = max(math.sqrt(float(head.dot(head))), 1e-3)  # np.linalg.norm(head)
    expected = SCORE_AREA * kept.rays.focal_area / rng**2
    fill = min(1.0, len(g) / max(expected, 1.0))
    score = fill * (1.0 - 0.5 * extent / cfg.max_person_width)
    return PersonDetection(
        x=gx,
        y=gy,
        height=top,
        head=head,
        n_points=int(len(g)),
        score=float(score),
        bbox=(
            int(pix[0]) // cols * stride,  # pixel order: the first and last are in the top and bottom rows
            c_min * stride,
            min(int(pix[-1]) // cols * stride + stride, shape[0]),
            min(c_max * stride + stride, shape[1]),
        ),
    )


def nearest_blob(frame: DepthFrame, cfg: DetectorConfig, box: BlobBox = BlobBox(), tilt: float = 0.0) -> Blob | None:
    """The nearest connected blob inside ``box``: the fallback for a person too close for :func:`detect_people`.

    At close range the head is cut by the image's top edge and the floor is out of view, so the full-body
    tests cannot apply; what remains is "the big thing right in front". Points are voxelised at
    ``cfg.cell``, voxels are joined by 26-connectivity, and among blobs of at least ``box.min_points``
    (scaled by 1/stride^2) the one with the smallest median depth wins. Its ground position needs only
    the tilt, not the camera height. Returns None when no blob is big enough.
    """
    stride, sensor_stride = _strides(frame, cfg.stride)
    lev = _level(frame, stride, 0.0, tilt, box.z_max)
    keep = (
        lev.valid
        & (lev.z >= box.z_min)
        & (np.abs(lev.x) <= box.half_width)
        & (lev.y >= box.y_min)
        & (lev.y <= box.y_max)
    )
    flat = np.flatnonzero(keep)
    min_points = max(1, int(math.ceil(box.min_points / sensor_stride**2)))
    if len(flat) < min_points:
        return None
    x, y, z = lev.x.ravel()[flat], lev.y.ravel()[flat], lev.z.ravel()[flat]
    cell = cfg.cell
    dims = (
        int(math.ceil(2 * box.half_width / cell)) + 1,
        int(math.ceil((box.y_max - box.y_min) / cell)) + 1,
        int(math.ceil(box.z_max / cell)) + 1,
    )
    vi = np.clip(((x + box.half_width) / cell).astype(np.intp), 0, dims[0] - 1)
    vj = np.clip(((y - box.y_min) / cell).astype(np.intp), 0, dims[1] - 1)
    vk = np.clip((z / cell).astype(np.intp), 0, dims[2] - 1)
    voxels = np.ravel_multi_index((vi, vj, vk), dims)
    occupied = np.zeros(math.prod(dims), dtype=bool)
    occupied[voxels] = True
    labels, _ = ndimage.label(occupied.reshape(dims), structure=_BLOB_STRUCTURE)
    point_label = labels.ravel()[voxels]
    sizes = np.bincount(point_label)
    best: tuple[float, NDArray[np.intp]] | None = None
    for k in np.flatnonzero(sizes >= min_points):
        members = np.flatnonzero(point_label == k)
        depth = float(np.median(z[members]))
        if best is None or depth < best[0]:
            best = (depth, members)
    if best is None:
        return None
    depth, members = best
    centroid = np.array([x[members].mean(), y[members].mean(), z[members].mean()], dtype=np.float64)
    c, s = math.cos(tilt), math.sin(tilt)
    gx = c * centroid[2] - s * centroid[1]
    gy = -centroid[0]
    return Blob(
        x=float(gx),
        y=float(gy),
        bearing=math.atan2(gy, gx),
        centroid=centroid,
        depth=depth,
        n_points=int(len(members)),
        bbox=_bbox(flat[members], lev.z.shape[1], stride, np.shape(frame.depth_m)),
    )
