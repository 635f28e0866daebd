"""Which grid cells an opening covers: the cells of one level under a drawpoint's square opening,
or under a rectangle (an opening lengthened along its drift). Geometry only, in metres."""

from __future__ import annotations

import numpy as np


def opening_cells(geom, x: float, y: float, width: float, level: int) -> np.ndarray:
    """Flat indices of the opening of a drawpoint at (x, y) m, `width` m wide, at level k.

    The cells of that level whose centres lie within the square of side `width` centred on
    (x, y), or the one cell under (x, y) when the opening is narrower than a cell."""
    return rectangle_cells(geom, x, y, width, width, level)


def rectangle_cells(geom, x: float, y: float, length_x: float, width_y: float, level: int) -> np.ndarray:
    """Flat indices of the cells of level k whose centres lie within the rectangle centred on
    (x, y) m, `length_x` m along x and `width_y` m along y; along an axis where the rectangle
    is narrower than a cell, the cells under (x, y)."""
    nx, ny, _ = geom.shape
    dx, dy, _ = geom.cell_size
    cx, cy = geom.centres(0), geom.centres(1)
    tolerance = 1e-6 * min(dx, dy)
    ii = np.flatnonzero(np.abs(cx - x) <= 0.5 * length_x + tolerance)
    jj = np.flatnonzero(np.abs(cy - y) <= 0.5 * width_y + tolerance)
    if len(ii) == 0:
        ii = np.array([np.clip(int(np.floor((x - geom.lower_edge(0)) / dx)), 0, nx - 1)])
    if len(jj) == 0:
        jj = np.array([np.clip(int(np.floor((y - geom.lower_edge(1)) / dy)), 0, ny - 1)])
    gi, gj = np.meshgrid(ii, jj, indexing="ij")
    return geom.flat_index(gi.ravel(), gj.ravel(), np.full(gi.size, level))
