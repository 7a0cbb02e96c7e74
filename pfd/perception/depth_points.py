"""A depth image as points: back-projection of every stride-th pixel, without the pixels at depth edges.

At a depth edge a time-of-flight camera reports "flying" pixels, mixtures of the near and the far surface
(libfreenect2 filters only part of them), and a structured-light camera smears its edges: either way a
trail of points fills the gap between a person and the wall behind them and joins the two on the floor
grid. Every pixel whose depth jumps from its neighbours' by more than ``EDGE_JUMP`` of its own depth is
dropped when it is so from both its neighbours along a row or a column: a point floating in the gap,
not on the silhouette of either surface.
Pure and cached per camera model: the back-projection factors are computed once per intrinsics.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from pfd.core.readings import CameraIntrinsics, DepthFrame
from pfd.perception.floor import Floor
from pfd.perception.kernels import cloud_points

RANGE_CUT_JUMP = 0.15
"""A pixel beyond the range limit within this depth (m) of its neighbour in range is the same surface."""

EDGE_JUMP = 0.04
"""A neighbour this much farther or nearer, relative to the pixel's depth per sensor pixel of stride,
marks a depth edge (0.04: 8 cm at 1 m at stride 2; a floor 4 m away steps 7 cm a row at stride 2)."""


@dataclass(frozen=True)
class Rays:
    """Back-projection factors of a subsampled image: optical x / z per column and y / z per row."""

    x: NDArray[np.float32]
    y: NDArray[np.float32]
    focal_area: float  # fx * fy of the subsampled image: pixels per m^2 at 1 m


_RAY_CACHE: dict[tuple[CameraIntrinsics, int, int, int], Rays] = {}
_RAY_CACHE_SIZE = 16


def strides(frame: DepthFrame, sensor_stride: int) -> tuple[int, int]:
    """(step over the frame's pixels, total step over sensor pixels) for a stride given in sensor pixels."""
    step = max(1, round(sensor_stride / frame.decimation))
    return step, step * frame.decimation


def rays(intrinsics: CameraIntrinsics, stride: int, rows: int, cols: int) -> Rays:
    """The (cached, read-only) back-projection factors of the image subsampled by ``stride`` to rows x cols."""
    key = (intrinsics, stride, rows, cols)
    found = _RAY_CACHE.get(key)
    if found is None:
        intr = intrinsics.scaled(stride)
        xf = ((np.arange(cols) + intr.pixel_offset - intr.cx) / intr.fx).astype(np.float32)
        yf = ((np.arange(rows) + intr.pixel_offset - intr.cy) / intr.fy).astype(np.float32)
        for a in (xf, yf):
            a.flags.writeable = False
        found = Rays(xf, yf, intr.fx * intr.fy)
        if len(_RAY_CACHE) >= _RAY_CACHE_SIZE:
            _RAY_CACHE.clear()
        _RAY_CACHE[key] = found
    return found


def valid_share(frame: DepthFrame, sensor_stride: int) -> float:
    """Share of every ``sensor_stride``-th sensor pixel that holds a depth (finite, positive)."""
    step = strides(frame, sensor_stride)[0]
    depth = np.asarray(frame.depth_m)[::step, ::step]
    if not depth.size:
        return 0.0
    with np.errstate(invalid="ignore"):
        return float(np.count_nonzero((depth > 0) & (depth < np.inf))) / depth.size


@dataclass(frozen=True)
class Cloud:
    """The usable points of a subsampled depth image, in pixel (raster) order."""

    pixels: NDArray[np.intp]  # flat indices into the subsampled image
    x: NDArray[np.float32]  # optical frame (x right, y down, z forward)
    y: NDArray[np.float32]
    z: NDArray[np.float32]
    shape: tuple[int, int]  # of the subsampled image
    stride: int  # over the frame's pixels
    sensor_stride: int  # over the sensor's pixels
    rays: Rays
    sides: tuple[int, int]  # first and last column holding any depth: the view's true side edges
    bottom: int  # last row holding any depth: the view's true bottom edge
    range_cut: NDArray[np.bool_] | None = None  # per point: next to the same surface beyond max_range (None: nowhere)

    @property
    def row(self) -> NDArray[np.intp]:
        return self.pixels // self.shape[1]

    @property
    def column(self) -> NDArray[np.intp]:
        return self.pixels % self.shape[1]

    def xyz(self, index: NDArray[np.intp] | slice = slice(None)) -> NDArray[np.float32]:
        """(N, 3) points (those at ``index``)."""
        return np.column_stack([self.x[index], self.y[index], self.z[index]])

    def height(self, floor: Floor) -> NDArray[np.float32]:
        """Each point's height above ``floor``."""
        ux, uy, uz = (np.float32(v) for v in floor.up)
        return np.float32(floor.height) + ux * self.x + uy * self.y + uz * self.z

    def on_floor(self, floor: Floor, index: NDArray[np.intp] | slice = slice(None)) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """The forward and left coordinates on ``floor`` (REP-103) of the points (those at ``index``)."""
        forward, left, _ = (a.astype(np.float32) for a in floor.axes())
        x, y, z = self.x[index], self.y[index], self.z[index]
        return forward[0] * x + forward[1] * y + forward[2] * z, left[0] * x + left[1] * y + left[2] * z


def cloud(frame: DepthFrame, sensor_stride: int, max_range: float, min_range: float = 0.0) -> Cloud:
    """The valid, non-edge pixels of every ``sensor_stride``-th sensor pixel within (min_range, max_range].

    A pixel whose depth differs by more than EDGE_JUMP (per sensor pixel of stride) of its own from both
    neighbours along its row or its column is a flying pixel and is dropped; one next to the same surface
    running on just beyond ``max_range`` is marked in :attr:`Cloud.range_cut` (a wall or a curtain running
    out of range there, whose shape in range is a cut, not its own; None when no pixel of the image is
    within RANGE_CUT_JUMP beyond the limit, as in a camera that reports nothing beyond it)."""
    stride, total = strides(frame, sensor_stride)
    depth = np.asarray(frame.depth_m)[::stride, ::stride]
    if depth.dtype != np.float32:
        depth = depth.astype(np.float32)
    rows, cols = depth.shape
    r = rays(frame.intrinsics, stride, rows, cols)
    flat, x, y, z, cut, sides, bottom = cloud_points(depth, r.x, r.y, min_range, max_range, EDGE_JUMP * total, RANGE_CUT_JUMP)
    return Cloud(flat, x, y, z, (rows, cols), stride, total, r, sides, bottom, cut)


def image_box(pixels: np.ndarray, shape: tuple[int, int], stride: int, full: tuple[int, ...]) -> tuple[int, int, int, int]:
    """Half-open full-resolution box (row0, col0, row1, col1) around flat pixel indices of a subsampled image."""
    r, c = np.divmod(pixels, shape[1])
    return full_box((int(r.min()), int(c.min()), int(r.max()), int(c.max())), stride, full)


def full_box(box: tuple[int, int, int, int], stride: int, full: tuple[int, ...]) -> tuple[int, int, int, int]:
    """The half-open full-resolution box (row0, col0, row1, col1) of the pixels from (row, column) to
    (row, column) included of an image subsampled by ``stride``."""
    r0, c0, r1, c1 = box
    return r0 * stride, c0 * stride, min(r1 * stride + stride, full[0]), min(c1 * stride + stride, full[1])
