"""The occupancy grid the adaptive strategy plans and localizes on, in ROS's cell conventions.

Cells are -1 (unknown), 0 (free) to 100 (occupied), as in a ROS OccupancyGrid; the grid's row 0 is at the
origin's y and column 0 at its x, so a map_server map (:mod:`pfd.formats.map_server`) loads into it as it is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.ndimage import distance_transform_edt

OCCUPIED = 100
FREE = 0
UNKNOWN = -1
"""Cell values, as in a ROS OccupancyGrid; 1..99 are the intermediate costs of a ``scale`` map."""

YAW_TOLERANCE = 1e-9
"""An origin yaw this close to 0 (rad) is rounding noise of a map that is not rotated."""


@dataclass(frozen=True, eq=False)
class OccupancyMap:
    """An occupancy grid: ``grid[row, col]``, row 0 the map's bottom (y = origin y), rows growing with y.

    ``origin`` is the (x, y, yaw) of the outer corner of cell (0, 0) as in map_server; a rotated map
    (yaw != 0) is refused. The grid is stored read-only, so a map can be shared between its users.
    """

    grid: NDArray[np.int8]
    resolution: float
    origin: tuple[float, float, float]

    def __post_init__(self) -> None:
        grid = np.asarray(self.grid)
        if grid.ndim != 2 or grid.size == 0:
            raise ValueError(f"the grid must be a non-empty 2-D array, got shape {grid.shape}")
        if grid.dtype.kind not in "iu" or grid.min() < UNKNOWN or grid.max() > OCCUPIED:
            raise ValueError("grid cells must be integers from -1 (unknown) to 100 (occupied)")
        if not (math.isfinite(self.resolution) and self.resolution > 0):
            raise ValueError(f"resolution must be positive, got {self.resolution}")
        origin = tuple(float(v) for v in self.origin)
        if len(origin) != 3 or not all(map(math.isfinite, origin)):
            raise ValueError(f"origin must be three finite numbers (x, y, yaw), got {self.origin}")
        if origin[2] != 0.0:
            raise ValueError(f"rotated maps are not supported: origin yaw must be 0, got {origin[2]}")
        frozen = grid.astype(np.int8)  # a copy, so the caller's array stays theirs
        frozen.setflags(write=False)
        object.__setattr__(self, "grid", frozen)
        object.__setattr__(self, "resolution", float(self.resolution))
        object.__setattr__(self, "origin", origin)

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols)."""
        return self.grid.shape

    def world_to_cell(self, xy: ArrayLike) -> NDArray[np.intp]:
        """(..., 2) points (x, y) in metres -> (..., 2) cells (row, col) holding them; may lie outside the grid."""
        p = np.asarray(xy, dtype=float)
        col = np.floor((p[..., 0] - self.origin[0]) / self.resolution)
        row = np.floor((p[..., 1] - self.origin[1]) / self.resolution)
        return np.stack([row, col], axis=-1).astype(np.intp)

    def cell_to_world(self, rc: ArrayLike) -> NDArray[np.float64]:
        """(..., 2) cells (row, col) -> (..., 2) points (x, y) in metres at the cells' centres."""
        c = np.asarray(rc, dtype=float)
        x = self.origin[0] + (c[..., 1] + 0.5) * self.resolution
        y = self.origin[1] + (c[..., 0] + 0.5) * self.resolution
        return np.stack([x, y], axis=-1)

    def inside(self, rc: ArrayLike) -> NDArray[np.bool_]:
        """Whether each (..., 2) cell (row, col) lies in the grid."""
        c = np.asarray(rc)
        rows, cols = self.shape
        return (c[..., 0] >= 0) & (c[..., 0] < rows) & (c[..., 1] >= 0) & (c[..., 1] < cols)

    def occupied(self) -> NDArray[np.bool_]:
        """The cells known to be occupied (100)."""
        return self.grid == OCCUPIED

    def free(self) -> NDArray[np.bool_]:
        """The cells known to be free (0); unknown cells and intermediate costs are not free."""
        return self.grid == FREE

    def inflated(self, radius: float) -> NDArray[np.bool_]:
        """Cells whose centre is within ``radius`` (m) of a cell that is not free, or of the grid's edge.

        Unknown space may hold an obstacle, and the world beyond the map is unknown, so both are grown
        like obstacles: a robot of that radius standing on a cell that is not inflated keeps clear of every
        cell centre that is not known to be free.
        """
        if not radius >= 0:
            raise ValueError(f"radius must not be negative, got {radius}")
        blocked = np.pad(~self.free(), 1, constant_values=True)
        cells = distance_transform_edt(~blocked)[1:-1, 1:-1]
        return cells <= radius / self.resolution * (1 + 1e-12)

    def distance_field(self, max_distance: float) -> NDArray[np.float32]:
        """Metres from each cell's centre to the nearest occupied cell's centre, saturated at ``max_distance``.

        This is the likelihood field of the laser's sensor model: only occupied cells return beams.
        """
        if not max_distance > 0:
            raise ValueError(f"max_distance must be positive, got {max_distance}")
        occupied = self.occupied()
        if not occupied.any():
            return np.full(self.shape, max_distance, dtype=np.float32)
        d = distance_transform_edt(~occupied, sampling=self.resolution)
        return np.minimum(d, max_distance).astype(np.float32)
