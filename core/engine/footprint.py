"""Where each drawpoint draws from, and the in-situ ore column it is measured against.

* Opening: the cells of the drawpoint's extraction level (the cell whose bottom is at the
  drawpoint's z) whose centres lie within a square of side `width` centred on the drawpoint
  in plan, or the one cell under its centre when the opening is narrower than a cell.
  Width comes from the drawpoints table, else `flow.drawpoint_width`, else one cell.
* Area of influence: every grid column belongs to its nearest drawpoint in plan (its
  Voronoi cell on the footprint), optionally only within `flow.influence_radius` metres.
* Ore column: the mass (t) of the cells at or above a drawpoint's extraction level, in its
  area of influence, whose material is neither dilution nor air. `pct_column` in the outputs
  is cumulative tonnes drawn as a percentage of it (FlowSim's PED basis).
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass, fields

import numpy as np

from ..inputs.case import Case
from ..model.columns import ore_columns
from ..model.grid import GridState
from ..model.openings import opening_cells, opening_widths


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
    dz = geom.cell_size[2]
    dps = case.drawpoints
    n_dp = len(dps)
    widths = opening_widths(dps, case.config["flow"]["drawpoint_width"], geom.cell_size)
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
    of times, and building a small sector's footprint costs a fifth of a short replay. The block model is matched by identity (a worker's `executor._tables` hands every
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
