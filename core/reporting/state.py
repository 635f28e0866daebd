"""The cave's state at chosen shifts: the residual block model, and VTK for ParaView or PyVista.

`StateSaver` is an observer plugin (`caveflow_shift_finished`): at the end of each shift the
user asked for (`run --save-state 500,1000`) it copies the grid's cell states and origins.
`residual_block_model` turns a copy into a table in the block model's own columns (x, y, z at
cell centres, m; grade; material; density, t/m3), one row a cell, with what the cell holds
then: the rock that has come to it (its material, grade and density), `air` (grade 0) where
it is void or open, and in `state` what the cell is (granular, void, air, solid) and in `origin_x/y/z`
where its rock started. Read back as a block model, it is the rock left to draw (cells still
solid read as broken rock: `state` says which they are).

`write_vtk` writes such a table as a VTK legacy file of structured points (cell data: grade,
material code, state, and metres moved from its origin), which ParaView and PyVista open.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from ..plugin.hookspecs import hookimpl

STATE_NAMES = {0: "granular", 1: "void", 2: "air", -1: "solid"}


class StateSaver:
    """Copies the grid at the end of the shifts in `shifts` (observer plugin)."""

    def __init__(self, shifts: list[int]) -> None:
        self.wanted = set(int(s) for s in shifts)
        self.saved: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.grid = None

    @hookimpl
    def caveflow_shift_finished(self, run, tally) -> None:
        if tally.shift in self.wanted:
            self.grid = run.grid
            self.saved[int(tally.shift)] = (run.grid.state.copy(), run.grid.origin.copy())


def residual_block_model(grid, state: np.ndarray, origin: np.ndarray) -> pd.DataFrame:
    """The table of the module docstring for one saved copy of `grid`'s state and origins."""
    geom = grid.geometry
    n = geom.n_cells
    flat = np.arange(n)
    s = state.reshape(-1).astype(np.int64)
    o = origin.reshape(-1).astype(np.int64)
    holds = o >= 0
    src = np.where(holds, o, flat)
    materials = np.asarray(grid.materials, dtype=object)
    material = np.where(holds & ((s == 0) | (s == -1)), materials[grid.insitu_material[src]], "air")
    grade = np.where(material != "air", grid.insitu_grade[src].astype(float), 0.0)
    # an empty cell keeps its own in-situ rock's density, so the table reads back as a block model
    density = grid.insitu_mass[src].astype(float) / geom.cell_volume
    x, y, z = _centres(geom, flat)
    ox, oy, oz = _centres(geom, src)
    return pd.DataFrame({"x": x, "y": y, "z": z, "grade": grade, "material": material, "density": density,
                         "state": pd.Series(s).map(STATE_NAMES).to_numpy(),
                         "origin_x": np.where(holds, ox, np.nan), "origin_y": np.where(holds, oy, np.nan),
                         "origin_z": np.where(holds, oz, np.nan)})


def _centres(geom, flat: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    _, ny, nz = geom.shape
    idx = (flat // (ny * nz), (flat // nz) % ny, flat % nz)
    return tuple(geom.origin[a] + geom.cell_size[a] * idx[a] for a in range(3))


def write_vtk(table: pd.DataFrame, geometry, path: Path) -> Path:
    """The residual block model `table` (cells in flat index order of `geometry`) as a VTK
    legacy binary file of structured points."""
    nx, ny, nz = geometry.shape
    dx, dy, dz = geometry.cell_size
    corner = [geometry.lower_edge(a) for a in range(3)]

    def xfirst(values: np.ndarray) -> np.ndarray:  # flat order is z fastest; VTK's is x fastest
        return np.ascontiguousarray(values.reshape(nx, ny, nz).transpose(2, 1, 0).ravel())

    codes = {m: i for i, m in enumerate(sorted(table["material"].unique()))}
    state_code = {v: k for k, v in STATE_NAMES.items()}
    moved = np.sqrt((table["x"] - table["origin_x"]) ** 2 + (table["y"] - table["origin_y"]) ** 2
                    + (table["z"] - table["origin_z"]) ** 2).fillna(0.0).to_numpy()
    fields = {"grade": table["grade"].to_numpy(float), "material": table["material"].map(codes).to_numpy(float),
              "state": table["state"].map(state_code).to_numpy(float), "moved_m": moved}
    header = (f"# vtk DataFile Version 3.0\ncaveflow residual block model; material codes: "
              f"{', '.join(f'{i}={m}' for m, i in codes.items())}\nBINARY\nDATASET STRUCTURED_POINTS\n"
              f"DIMENSIONS {nx + 1} {ny + 1} {nz + 1}\nORIGIN {corner[0]} {corner[1]} {corner[2]}\n"
              f"SPACING {dx} {dy} {dz}\nCELL_DATA {nx * ny * nz}\n")
    with open(path, "wb") as fh:
        fh.write(header.encode())
        for name, values in fields.items():
            fh.write(f"SCALARS {name} float 1\nLOOKUP_TABLE default\n".encode())
            fh.write(xfirst(values).astype(">f4").tobytes())
            fh.write(b"\n")
    return path
