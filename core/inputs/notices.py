"""What a case reads right but a planner should hear about: warnings, not errors.

* A drawpoint whose opening is laid (`model.openings.opening_cells`: the nearest whole number
  of cells to its width) with its centre more than a third of a cell from the drawpoint's
  own position: the grid is too coarse, or offset, for where the drawpoint is.
"""

from __future__ import annotations

from ..model.openings import opening_offset

OFFSET_SHARE = 1 / 3  # of a cell: an opening laid further than this from its drawpoint is reported


def drawpoint_notices(case) -> list[str]:
    """One line per drawpoint whose opening is laid more than a third of a cell away."""
    geom = case.geometry
    dx, dy, _ = geom.cell_size
    dps = case.drawpoints
    default = case.config["flow"]["drawpoint_width"] or min(dx, dy)
    widths = dps["width"].fillna(default).to_numpy(float) if "width" in dps else [default] * len(dps)
    out = []
    for (_, d), w in zip(dps.iterrows(), widths, strict=True):
        ox, oy = opening_offset(geom, float(d["x"]), float(d["y"]), float(w))
        if abs(ox) > OFFSET_SHARE * dx + 1e-9 or abs(oy) > OFFSET_SHARE * dy + 1e-9:
            out.append(f"drawpoint '{d['id']}' at ({d['x']:g}, {d['y']:g}) m: its {w:g} m opening is laid "
                       f"{ox:+.2f} m along x and {oy:+.2f} m along y from it (cells of {dx:g} x {dy:g} m); "
                       "the grid cannot place it closer")
    return out
