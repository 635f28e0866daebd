"""Which grid cells an opening covers: a drawpoint's opening as laid (`opening_cells`: the
nearest whole number of cells to its width, wherever it sits), an opening worn evenly
(`square_cells`: a ring of cells at a time), or one lengthened along its drift
(`rectangle_cells`). Geometry only, in metres."""

from __future__ import annotations

import numpy as np


def _span(lower_edge: float, d: float, n_cells: int, position: float, width: float) -> np.ndarray:
    """Along one axis: the n = round(width / d) cells (at least one, at most the grid's) in a
    row whose span is centred nearest `position` (m); `lower_edge` is the grid's edge (m)."""
    n = int(min(max(1, np.floor(width / d + 0.5)), n_cells))
    start = int(np.floor((position - lower_edge) / d - n / 2 + 0.5))
    start = min(max(start, 0), n_cells - n)
    return np.arange(start, start + n)


def opening_widths(drawpoints, drawpoint_width: float | None, cell_size) -> np.ndarray:
    """Each drawpoint's opening width as laid (m): the drawpoints table's `width`, else
    `flow.drawpoint_width`, else one cell (the smaller of its sides in plan)."""
    if "width" in drawpoints:
        return drawpoints["width"].to_numpy(float)
    return np.full(len(drawpoints), float(drawpoint_width or min(cell_size[0], cell_size[1])))


def opening_cells(geom, x: float, y: float, width: float, level: int) -> np.ndarray:
    """Flat indices of the opening of a drawpoint at (x, y) m, `width` m wide, at level k:
    along each axis the round(width / cell) cells (at least one) whose span is centred nearest
    the drawpoint, so the opening's area is within half a cell of width x width whatever the
    drawpoint's offset from the cell centres (`opening_offset` says how far the span's centre
    lies from it)."""
    ii = _span(geom.lower_edge(0), geom.cell_size[0], geom.shape[0], x, width)
    jj = _span(geom.lower_edge(1), geom.cell_size[1], geom.shape[1], y, width)
    gi, gj = np.meshgrid(ii, jj, indexing="ij")
    return geom.flat_index(gi.ravel(), gj.ravel(), np.full(gi.size, level))


def opening_offset(geom, x: float, y: float, width: float) -> tuple[float, float]:
    """How far (m, along x and y) the centre of the cells `opening_cells` lays for a
    drawpoint at (x, y) lies from the drawpoint itself."""
    out = []
    for axis, pos in ((0, x), (1, y)):
        d = geom.cell_size[axis]
        cells = _span(geom.lower_edge(axis), d, geom.shape[axis], pos, width)
        centre = geom.lower_edge(axis) + d * (cells[0] + cells[-1] + 1) / 2
        out.append(float(centre - pos))
    return out[0], out[1]


def square_cells(geom, x: float, y: float, width: float, level: int) -> np.ndarray:
    """Flat indices of the cells of level k whose centres lie within the square of side
    `width` centred on (x, y) m (the one cell under it when narrower than a cell): an opening
    worn evenly on every side, gaining a ring of cells at a time."""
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


def widens(geom, x: float, y: float, laid_width: float, width: float) -> bool:
    """Whether the opening of a drawpoint at (x, y) m, laid `laid_width` m wide
    (`opening_cells`), gains a cell when worn evenly to `width` m (`square_cells`, the union
    with the opening as laid). The square's cells are counted over the grid continued past
    its sides, so the answer holds on the grid extended there too (a rule's padding); True
    where the opening as laid touches a side of the grid (then it cannot tell)."""
    tolerance = 1e-6 * min(geom.cell_size[0], geom.cell_size[1])
    for axis, pos in ((0, x), (1, y)):
        d, lower, n_cells = geom.cell_size[axis], geom.lower_edge(axis), geom.shape[axis]
        laid = _span(lower, d, n_cells, pos, laid_width)
        if laid[0] == 0 or laid[-1] == n_cells - 1:
            return True
        c = (pos - lower) / d
        near = np.arange(int(np.floor(c - width / d)) - 1, int(np.ceil(c + width / d)) + 2)
        taken = near[np.abs(lower + (near + 0.5) * d - pos) <= 0.5 * width + tolerance]
        if len(taken) == 0:  # narrower than a cell: the cell under the drawpoint
            taken = np.array([int(np.floor(c))])
        if taken.min() < laid[0] or taken.max() > laid[-1]:
            return True
    return False
