"""The pre-built map of a simulated site: what a laser at its height would map of the site's footprints."""

from __future__ import annotations

import numpy as np

from pfd.navigation.occupancy_map import OCCUPIED, OccupancyMap
from pfd.geometry import FloatArray, point_in_polygon
from pfd.navigation.site import Site


MAX_MAP_CELLS = 16_000_000
"""The most cells a rendered map may have: a 200 m course at 5 cm (16 MB)."""


def _course_grid(course: Site, resolution: float, margin: float) -> tuple[FloatArray, tuple[int, int]]:
    """The lower corner (a multiple of the resolution) and the (rows, cols) of a map covering ``course``."""
    if not resolution > 0 or not margin >= 0:
        raise ValueError(f"resolution must be positive and margin not negative, got {resolution}, {margin}")
    extent = np.vstack([*(p for _, p, _ in course.footprints()), *(w.path for w in course.walkers), course.robot_pose.position[None, :]])
    lo = np.round(np.floor((extent.min(axis=0) - margin) / resolution) * resolution, 9)
    cols, rows = np.ceil((extent.max(axis=0) + margin - lo) / resolution - 1e-9).astype(int)
    return lo, (int(rows), int(cols))


def course_map_shape(course: Site, resolution: float, margin: float = 1.0) -> tuple[int, int]:
    """(rows, cols) of :func:`render_course`'s map, without making it."""
    return _course_grid(course, resolution, margin)[1]


def render_course(course: Site, resolution: float = 0.05, height: float = 0.24, margin: float = 1.0) -> OccupancyMap:
    """The map a laser scanning at ``height`` would build of ``course``: occupied where an obstacle or wall reaching
    that height covers a cell's centre, free elsewhere, over the course's bounding box grown by ``margin``.

    Obstacles lower than ``height`` are invisible to the laser, as on a map built with it, and are left out.
    The origin is a multiple of the resolution, so maps of one course at one resolution share their cells.
    """
    lo, (rows, cols) = _course_grid(course, resolution, margin)
    if rows * cols > MAX_MAP_CELLS:
        raise ValueError(f"{resolution} m cells make a {cols} x {rows} map of {course.name}: more than {MAX_MAP_CELLS} cells")
    parts = course.footprints()
    grid = np.zeros((rows, cols), dtype=np.int8)
    frame = OccupancyMap(grid, resolution, (float(lo[0]), float(lo[1]), 0.0))
    for _, polygon, top in parts:
        if top < height:
            continue
        (r0, c0), (r1, c1) = np.clip(frame.world_to_cell([polygon.min(axis=0), polygon.max(axis=0)]), 0, [rows - 1, cols - 1])
        cells = np.stack(list(np.mgrid[r0 : r1 + 1, c0 : c1 + 1]), axis=-1).reshape(-1, 2)
        hit = cells[point_in_polygon(frame.cell_to_world(cells), polygon)]
        grid[hit[:, 0], hit[:, 1]] = OCCUPIED
    return OccupancyMap(grid, resolution, frame.origin)
