"""Where each drawpoint draws from, and the in-situ ore column it is measured against.

* Opening: the cells of the drawpoint's extraction level (the cell whose bottom is at the
  drawpoint's z) whose centres lie within a square of side `width` centred on the drawpoint
  in plan, or the one cell under its centre when the opening is narrower than a cell.
  Width comes from the drawpoints table, else `flow.drawpoint_width`, else one cell.
* Area of influence: every grid column belongs to its nearest drawpoint in plan (its
  Voronoi cell on the footprint), optionally only within `flow.influence_radius` metres.
* Ore column: the mass (t) of the cells at or above a drawpoint's extraction level, in its
  area of influence, whose material is neither dilution nor air. `pct_column` in the outputs
  is cumulative tonnes drawn as a percentage of it (the seed's PED basis).
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass, fields

import numpy as np

from .case import Case
from .grid import AIR_MATERIAL, GridState


@dataclass
class Footprint:
    """Openings, levels and areas of influence of the drawpoints, index-aligned with `ids`."""

    ids: list[str]
    clusters: list[str]
    level: np.ndarray          # (n_dp,) k of the extraction level
    openings: np.ndarray       # (n_dp, max_cells) flat cell indices, -1 padded
    influence: np.ndarray      # (nx, ny) drawpoint index owning each column, -1 for none
    ore_column_t: np.ndarray   # (n_dp,) in-situ ore tonnes above each drawpoint's area
    nominal_cell_t: np.ndarray  # (n_dp,) mean mass of an opening cell (t), to plan a shift
    width: np.ndarray          # (n_dp,) opening width (m); brow wear widens it

    @property
    def n(self) -> int:
        return len(self.ids)


def build_footprint(case: Case, grid: GridState, dilution_codes: np.ndarray) -> Footprint:
    geom = grid.geometry
    nx, ny, nz = geom.shape
    dx, dy, dz = geom.cell_size
    dps = case.drawpoints
    n_dp = len(dps)
    default_width = case.config["flow"]["drawpoint_width"] or min(dx, dy)
    widths = dps["width"].to_numpy(float) if "width" in dps else np.full(n_dp, default_width)
    xs, ys, zs = (dps[c].to_numpy(float) for c in ("x", "y", "z"))
    cx, cy = geom.centres(0), geom.centres(1)
    level = np.clip(np.round((zs - geom.lower_edge(2)) / dz).astype(np.int64), 0, nz - 1)

    cells_per_dp = [opening_cells(geom, xs[d], ys[d], widths[d], level[d]) for d in range(n_dp)]
    width = max(len(c) for c in cells_per_dp)
    openings = np.full((n_dp, width), -1, np.int64)
    for d, c in enumerate(cells_per_dp):
        openings[d, : len(c)] = c

    influence = np.full((nx, ny), -1, np.int64)
    radius = case.config["flow"]["influence_radius"]
    for i in range(nx):  # one x-slice at a time keeps memory at ny * n_dp
        d2 = (cx[i] - xs[None, :]) ** 2 + (cy[:, None] - ys[None, :]) ** 2
        nearest = np.argmin(d2, axis=1)
        if radius is not None:
            nearest = np.where(d2[np.arange(ny), nearest] <= radius * radius, nearest, -1)
        influence[i] = nearest

    ore_column = ore_columns(grid, dilution_codes, influence, level)
    # at set-up every cell holds its own in-situ rock, so a flat index is also an origin
    nominal = np.array([grid.insitu_mass[c[c >= 0]].mean() for c in openings])
    clusters = dps["cluster"].tolist() if "cluster" in dps else [""] * n_dp
    return Footprint(dps["id"].tolist(), clusters, level, openings, influence, ore_column,
                     nominal.astype(np.float64), widths.astype(np.float64))


# the last few cases' footprints: ((weak reference to the block model, drawpoints as read,
# settings), footprint); a mine's block model is gigabytes, and this never keeps one alive
_KEPT: list[tuple[tuple, Footprint]] = []
FOOTPRINTS_KEPT = 2


def footprint_of(case: Case, grid: GridState, dilution_codes: np.ndarray) -> Footprint:
    """`build_footprint` for a run's fresh grid of `case` (its in-situ rock, nothing drawn),
    kept for the last `FOOTPRINTS_KEPT` cases: a diagnosis replays one case's tables hundreds
    of times, and building a 3 x 3 sector's footprint took 4.6 ms of a 22 ms replay of one
    shift. The block model is matched by identity (a worker's `executor._tables` hands every
    configuration of a case the same one; change a block model by making a new one, as
    `load_case` does), the drawpoints and settings by value. Each call returns its own copy:
    rules change a run's footprint in place (brow wear widens openings)."""
    flow = case.config["flow"]
    settings = (flow["drawpoint_width"], flow["influence_radius"], tuple(int(c) for c in dilution_codes))
    fp = next((kept for (block_model, drawpoints, kept_settings), kept in _KEPT
               if block_model() is case.block_model and kept_settings == settings
               and drawpoints.equals(case.drawpoints)), None)
    if fp is None:
        fp = build_footprint(case, grid, dilution_codes)
        _KEPT.insert(0, ((weakref.ref(case.block_model), case.drawpoints.copy(), settings), fp))
        del _KEPT[FOOTPRINTS_KEPT:]
    return Footprint(**{f.name: _copy(getattr(fp, f.name)) for f in fields(Footprint)})


def _copy(value):
    return value.copy() if isinstance(value, np.ndarray) else list(value)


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


def _tonnes_at_or_above_level(grid: GridState, influence: np.ndarray, level: np.ndarray,
                              slice_tonnes) -> np.ndarray:
    """Per drawpoint: the sum over its area of influence of a cell tonnage at or above its
    level (t). `slice_tonnes(i)` gives the (ny, nz) tonnages of x-slice i; one slice at a
    time, so no whole-grid temporary is made."""
    nx, _, nz = grid.geometry.shape
    k = np.arange(nz)
    total = np.zeros(len(level))
    for i in range(nx):
        owner = influence[i]
        valid = owner >= 0
        above = k[None, :] >= level[np.where(valid, owner, 0)][:, None]
        col_t = np.where(above, slice_tonnes(i), 0.0).sum(axis=1, dtype=np.float64)
        np.add.at(total, owner[valid], col_t[valid])
    return total


def ore_columns(grid: GridState, dilution_codes: np.ndarray, influence: np.ndarray,
                level: np.ndarray) -> np.ndarray:
    """In-situ ore tonnes at or above each drawpoint's level in its area of influence (t).

    Ore is every material that is neither dilution nor air (solid rock counts: it is ore that
    has not caved yet). Rules that change the in-situ rock at set-up (e.g. an exhausted
    sector of broken waste) are followed by a recount."""
    geom = grid.geometry
    not_ore = np.zeros(len(grid.materials), bool)
    not_ore[dilution_codes] = True
    if AIR_MATERIAL in grid.materials:
        not_ore[grid.material_code(AIR_MATERIAL)] = True
    material = grid.insitu_material.reshape(geom.shape)
    mass = grid.insitu_mass.reshape(geom.shape)
    return _tonnes_at_or_above_level(grid, influence, level,
                                     lambda i: np.where(not_ore[material[i]], 0.0, mass[i].astype(np.float64)))


def tonnes_per_metre(grid: GridState, influence: np.ndarray, level: np.ndarray) -> np.ndarray:
    """Broken tonnes per metre of extracted height of each drawpoint's column (t/m).

    The in-situ mass at or above the drawpoint's level in its area of influence, over the
    height of that column: area x mean broken density. Extracted height (m) is cumulative
    tonnes over this (seed, "FlowSim: a tool for determining drawpoint spacing")."""
    geom = grid.geometry
    nz = geom.shape[2]
    cells = grid.insitu_mass.reshape(geom.shape)
    mass = _tonnes_at_or_above_level(grid, influence, level, lambda i: cells[i])
    owner = influence[influence >= 0]
    height = (nz - level) * geom.cell_size[2]
    return np.where(np.bincount(owner, minlength=len(level)) > 0, mass / height, 0.0)
