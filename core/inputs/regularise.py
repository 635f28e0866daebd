"""Sub-blocked models and irregular benches laid on a regular parent grid.

With `grid.regularise = true` and `grid.cell_size` the parent cells (in the case's length
unit), every block of the table goes to the parent cell its centroid lies in, counted from
`grid.lower_corner` (default: the lowest block edge, from the size columns `dx`, `dy`, `dz`
when the table has them, else the lowest centroid less half a parent cell). Each parent
cell then holds:

* the **mass-weighted grade** of its blocks (mass = density x volume; a block's volume from
  its sizes, or equal for all when the table gives none);
* the **majority material by mass** (ties to the name first in sorted order);
* the **mean density** of its blocks (their mass over their volume).

The choice is stated in run.json (`config.grid`). Parent cells no block falls in are missing
(`grid.fill_missing`, or an error). The result is an ordinary regular table of centroids.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import CaseError
from .tables import BLOCK_MODEL_COLUMNS, ColumnSpec, coerce_column, read_raw, resolve_columns

SIZE_COLUMNS = tuple(ColumnSpec(a, "float", required=False) for a in ("dx", "dy", "dz"))


def regularised(path: Path, mapping, cell_size: tuple[float, float, float], lower_corner, length: float,
                density_factor: float, default_density: float) -> pd.DataFrame:
    """The block model at `path` on the parent grid of `cell_size` (m): a table of x, y, z (m),
    grade, material and density (t/m3), one row a parent cell that holds blocks."""
    raw = read_raw(path)
    raw.columns = [str(c).strip() for c in raw.columns]
    specs = (*BLOCK_MODEL_COLUMNS, *SIZE_COLUMNS)
    source = resolve_columns(path, list(raw.columns), specs, mapping, what="block model")
    decimal = raw.attrs.get("decimal", ".")

    def col(name: str) -> np.ndarray:
        spec = next(s for s in specs if s.name == name)
        return coerce_column(path, raw[source[name]], spec, source[name], decimal=decimal).to_numpy()

    xyz = [col(a).astype(float) * length for a in "xyz"]
    sizes = [col(s).astype(float) * length if s in source else None for s in ("dx", "dy", "dz")]
    grade = col("grade").astype(float)
    material = col("material").astype(str)
    rho = col("density").astype(float) * density_factor if "density" in source else np.full(len(raw), default_density)
    bad = (grade < 0) | ~np.isfinite(grade)
    if bad.any():
        r = int(np.flatnonzero(bad)[0])
        raise CaseError(path, f"grade {grade[r]}: expected a number >= 0", row=r + 1, column=source["grade"])
    if (rho <= 0).any():
        r = int(np.flatnonzero(rho <= 0)[0])
        raise CaseError(path, f"density {rho[r]:g} t/m3: expected > 0", row=r + 1, column=source.get("density"))
    volume = np.ones(len(raw))
    for s in sizes:
        if s is not None:
            volume = volume * s
    if (volume <= 0).any():
        r = int(np.flatnonzero(volume <= 0)[0])
        raise CaseError(path, "a block size (dx, dy, dz) is not > 0", row=r + 1)
    mass = rho * volume
    corner = []
    for axis in range(3):
        if lower_corner is not None:
            corner.append(float(lower_corner[axis]) * length)
        elif sizes[axis] is not None:
            corner.append(float(np.min(xyz[axis] - sizes[axis] / 2)))
        else:
            corner.append(float(np.min(xyz[axis]) - cell_size[axis] / 2))
    idx = [np.floor((xyz[a] - corner[a]) / cell_size[a] + 1e-9).astype(np.int64) for a in range(3)]
    for a, name in enumerate("xyz"):
        if (idx[a] < 0).any():
            r = int(np.flatnonzero(idx[a] < 0)[0])
            raise CaseError(path, f"centroid {name} = {xyz[a][r]:g} m lies below grid.lower_corner",
                            row=r + 1, column=source[name])
    keys = pd.DataFrame({"i": idx[0], "j": idx[1], "k": idx[2]})
    frame = keys.assign(m=mass, mg=mass * grade, v=volume, material=material)
    cells = frame.groupby(["i", "j", "k"], sort=True).agg(m=("m", "sum"), mg=("mg", "sum"), v=("v", "sum"))
    by_material = frame.groupby(["i", "j", "k", "material"], sort=True)["m"].sum().reset_index()
    # the majority material by mass; stable sort keeps the alphabetically first on a tie
    major = (by_material.sort_values(["i", "j", "k", "m"], ascending=[True, True, True, False], kind="stable")
             .drop_duplicates(["i", "j", "k"]).set_index(["i", "j", "k"])["material"])
    out = cells.join(major).reset_index()
    return pd.DataFrame({
        "x": corner[0] + (out["i"] + 0.5) * cell_size[0],
        "y": corner[1] + (out["j"] + 0.5) * cell_size[1],
        "z": corner[2] + (out["k"] + 0.5) * cell_size[2],
        "grade": np.where(out["m"] > 0, out["mg"] / out["m"], 0.0),
        "material": out["material"].to_numpy(),
        "density": out["m"] / out["v"],
    })
