"""The nearest blob in front of the camera: a person too close for the full-body detector.

At close range the head leaves the top of the image and the floor may be out of view, so a head, its
shoulders and its height cannot be judged; what remains is "the big thing right in front". The pipeline
uses it only near a target it already tracks (see :mod:`pfd.pipeline`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from pfd.config import DetectorConfig
from pfd.core.readings import DepthFrame
from pfd.geometry import FloatArray
from pfd.perception.depth_points import cloud, image_box
from pfd.perception.floor import Floor

_BLOB_STRUCTURE = np.ones((3, 3, 3), dtype=bool)  # 26-connectivity in the voxel grid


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


def nearest_blob(frame: DepthFrame, cfg: DetectorConfig, box: BlobBox = BlobBox(), tilt: float = 0.0) -> Blob | None:
    """The nearest connected blob inside ``box``, or None when no blob is big enough.

    Points are voxelised at ``cfg.cell``, voxels are joined by 26-connectivity, and among blobs of at least
    ``box.min_points`` (scaled by 1/stride^2) the one with the smallest median depth wins. Its ground
    position needs only the tilt (rad, positive looking down), not the camera height.
    """
    pts = cloud(frame, cfg.stride, box.z_max, box.z_min)
    keep = (np.abs(pts.x) <= box.half_width) & (pts.y >= box.y_min) & (pts.y <= box.y_max)
    flat = np.flatnonzero(keep)
    min_points = max(1, int(math.ceil(box.min_points / pts.sensor_stride**2)))
    if len(flat) < min_points:
        return None
    x, y, z = pts.x[flat], pts.y[flat], pts.z[flat]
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
    best: tuple[float, np.ndarray] | None = None
    for k in np.flatnonzero(sizes >= min_points):
        members = np.flatnonzero(point_label == k)
        depth = float(np.median(z[members]))
        if best is None or depth < best[0]:
            best = (depth, members)
    if best is None:
        return None
    depth, members = best
    centroid = np.array([x[members].mean(), y[members].mean(), z[members].mean()], dtype=np.float64)
    forward, left, _ = Floor.from_mount(1.0, tilt).axes()
    gx, gy = float(forward @ centroid), float(left @ centroid)
    return Blob(
        x=gx,
        y=gy,
        bearing=math.atan2(gy, gx),
        centroid=centroid,
        depth=depth,
        n_points=int(len(members)),
        bbox=image_box(pts.pixels[flat[members]], pts.shape, pts.stride, np.shape(frame.depth_m)),
    )

