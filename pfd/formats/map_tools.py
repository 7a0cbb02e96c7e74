"""What ``pfd map show`` reports about an occupancy map: its size and make-up, and a picture of it."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from pfd.navigation.occupancy_map import OCCUPIED, UNKNOWN, OccupancyMap

_UNKNOWN_RGB = (0.78, 0.82, 0.88)
"""Unknown cells are drawn a light blue-gray, apart from the grays of intermediate costs."""


def map_summary(m: OccupancyMap) -> dict[str, Any]:
    """Size in cells and metres, resolution, origin and the fractions of free, occupied and unknown cells.

    Cells that are neither free nor occupied (unknown, or a ``scale`` map's intermediate costs) count as
    unknown, so the three fractions add up to 1.
    """
    rows, cols = m.shape
    n = m.grid.size
    free = int(np.count_nonzero(m.free()))
    occupied = int(np.count_nonzero(m.occupied()))
    return {
        "rows": rows,
        "cols": cols,
        "width_m": round(cols * m.resolution, 6),
        "height_m": round(rows * m.resolution, 6),
        "resolution_m": m.resolution,
        "origin": list(m.origin),
        "free_fraction": free / n,
        "occupied_fraction": occupied / n,
        "unknown_fraction": (n - free - occupied) / n,
    }


def map_png(m: OccupancyMap, path: str | Path, title: str = "") -> Path:
    """Save a picture of the map in world coordinates (free white, occupied black, unknown blue-gray)."""
    from matplotlib.figure import Figure  # the plot extra: ``pfd map show`` without --png needs no matplotlib

    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    shade = 1.0 - np.clip(m.grid, 0, OCCUPIED) / OCCUPIED
    rgb = np.repeat(shade[..., None], 3, axis=-1)
    rgb[m.grid == UNKNOWN] = _UNKNOWN_RGB
    rows, cols = m.shape
    x0, y0, _ = m.origin
    extent = (x0, x0 + cols * m.resolution, y0, y0 + rows * m.resolution)
    width = 10.0
    fig = Figure(figsize=(width, float(np.clip(width * rows / cols, 2.5, 10.0)) + 0.8), dpi=110)
    ax = fig.add_subplot()
    ax.imshow(rgb, origin="lower", extent=extent, interpolation="nearest")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    s = map_summary(m)
    ax.set_title(
        (title + "\n" if title else "")
        + f"{cols} x {rows} cells at {m.resolution:g} m, free {s['free_fraction'] * 100:.1f} %, "
        f"occupied {s['occupied_fraction'] * 100:.1f} %, unknown {s['unknown_fraction'] * 100:.1f} %",
        fontsize=8,
    )
    fig.tight_layout()
    fig.savefig(out)
    return out
