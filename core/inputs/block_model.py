"""Reading a block model straight into the grid's arrays, in chunks.

A mine's block model can hold hundreds of millions of cells: as a table in memory (pandas,
five columns of 8-byte values plus text) it would take tens of bytes a cell. So the block
model is read in chunks (Parquet row groups, or CSV blocks of rows) and each chunk is
checked and written into the compact in-situ arrays of `grid.FIELDS` (1 byte of material,
4 of grade, 4 of mass a cell), and nothing else of it is kept. Two passes: the first reads
only x, y, z and infers the grid (spacing along an axis is the median gap between distinct
centroid coordinates unless `grid.cell_size` is given); the second places every row.

Every problem is a `CaseError` naming the file, the 1-based data row and the file's column:
a value that is not a number, a negative grade, a density <= 0, a centroid off the grid, a
cell given twice (naming both rows), or a cell missing from the bounding box.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import CaseError
from ..model.grid import GridGeometry
from .reading import PLAUSIBLE_DENSITY, Reading, density_problem
from .tables import (
    BLOCK_MODEL_COLUMNS,
    ColumnSpec,
    coerce_column,
    csv_dialect,
    read_csv_text,
    resolve_columns,
)

CHUNK_ROWS = 2_000_000


@dataclass
class BlockModel:
    """The in-situ fields of a block model laid on its grid (flat index order of `geometry`).

    `material` holds codes into `materials` (sorted names), `grade` the in-situ grade,
    `mass` the broken mass of each cell in t (density x cell volume); where the block model
    gives no density, one mass for all cells as a read-only broadcast view (stride 0)."""

    path: Path
    geometry: GridGeometry
    materials: list[str]
    material: np.ndarray  # uint8 (n_cells,)
    grade: np.ndarray     # float32 (n_cells,)
    mass: np.ndarray      # float32 (n_cells,)

    @property
    def n_cells(self) -> int:
        return self.geometry.n_cells


def _chunks(path: Path, columns: list[str] | None, table: pd.DataFrame | None = None
            ) -> Iterator[tuple[int, pd.DataFrame]]:
    """(row offset, chunk) pairs; CSV values come as text, Parquet values as stored; a
    `table` already in memory as one chunk."""
    if table is not None:
        yield 0, (table[columns] if columns is not None else table)
        return
    suffix = path.suffix.lower()
    try:
        if suffix == ".csv":
            dialect = csv_dialect(path)
            # `with`: a reader left by an error in the caller is closed when the generator is
            with read_csv_text(path, dialect, chunksize=CHUNK_ROWS, usecols=columns) as reader:
                offset = 0
                for chunk in reader:
                    chunk.columns = [str(c).strip() for c in chunk.columns]
                    chunk = chunk.reset_index(drop=True)
                    chunk.attrs["decimal"] = dialect["decimal"]
                    yield offset, chunk
                    offset += len(chunk)
            return
        if suffix in (".parquet", ".pq"):
            import pyarrow.parquet as pq

            pf = pq.ParquetFile(path)
            offset = 0
            for batch in pf.iter_batches(batch_size=CHUNK_ROWS, columns=columns):
                chunk = batch.to_pandas()
                yield offset, chunk
                offset += len(chunk)
            return
    except (ValueError, OSError, pd.errors.ParserError) as exc:
        raise CaseError(path, f"cannot be read as {suffix[1:].upper()}: {exc}") from exc
    raise CaseError(path, f"unknown table format '{suffix}': expected .csv or .parquet")


def _header(path: Path, table: pd.DataFrame | None = None) -> list[str]:
    if table is not None:
        return list(table.columns)
    if not path.exists():
        raise CaseError(path, "file not found (named in case.toml)")
    suffix = path.suffix.lower()
    try:
        if suffix == ".csv":
            return [str(c).strip() for c in read_csv_text(path, csv_dialect(path), nrows=0).columns]
        if suffix in (".parquet", ".pq"):
            import pyarrow.parquet as pq

            return list(pq.ParquetFile(path).schema_arrow.names)
    except (ValueError, OSError, pd.errors.ParserError) as exc:
        raise CaseError(path, f"cannot be read as {suffix[1:].upper()}: {exc}") from exc
    raise CaseError(path, f"unknown table format '{suffix}': expected .csv or .parquet")


def _number(path: Path, chunk: pd.DataFrame, offset: int, spec: ColumnSpec, source: str) -> np.ndarray:
    return coerce_column(path, chunk[source], spec, source, offset,
                         decimal=chunk.attrs.get("decimal", ".")).to_numpy(np.float64)


def read_block_model(path: Path, mapping: Mapping[str, str] | None,
                     cell_size: tuple[float, float, float] | None, default_density: float, *,
                     reading: Reading | None = None, fill_missing: str | None = None,
                     rotation: Rotation | None = None, table: pd.DataFrame | None = None) -> BlockModel:
    """Read and check the block model at `path` into a `BlockModel` (see the module docstring).
    `cell_size` (m) and `default_density` (t/m3) are already in caveflow's units; the table's
    coordinates and densities are converted by `reading`'s units. With `fill_missing`, cells of
    the grid that the table leaves out (an export without the air above the topography) are
    that material, grade 0, at the default density; without it, a missing cell is an error.
    With `rotation`, centroids are in the mine's coordinates and the model's axes turned from
    them (`Rotation`): they are laid on the grid in the model's own frame. `table`: the rows
    already read (and regularised, `regularise`), in metres and t/m3, instead of the file's."""
    reading = reading or Reading()
    length, density = reading.factor("length"), reading.factor("density")
    header = _header(path, table)
    source = resolve_columns(path, header, BLOCK_MODEL_COLUMNS, mapping, what="block model")
    specs = {s.name: s for s in BLOCK_MODEL_COLUMNS}
    xyz = [source[a] for a in "xyz"]

    # pass 1: the grid
    unique: list[np.ndarray] = [np.zeros(0)] * 3
    n_rows = 0
    for offset, chunk in _chunks(path, xyz, table):
        for axis, values in enumerate(_coords(path, chunk, offset, specs, source, length, rotation)):
            unique[axis] = np.union1d(unique[axis], pd.unique(values))  # hashing: O(rows)
        n_rows = offset + len(chunk)
    if n_rows == 0:
        raise CaseError(path, "the block model has no rows")
    origin, sizes, counts = [], [], []
    for axis, name in enumerate("xyz"):
        u = unique[axis]
        if cell_size is not None:
            d = float(cell_size[axis])
        elif len(u) > 1:
            # the median gap: one stray off-grid value cannot shrink the inferred spacing
            d = float(np.median(np.diff(u)))
        else:
            raise CaseError(path, f"one layer of cells along {name}: the cell size cannot be inferred; "
                            "give grid.cell_size = [dx, dy, dz] in case.toml", column=source[name])
        span = (u[-1] - u[0]) / d
        if not np.isfinite(span) or span >= 2**31 or d <= 0:
            raise CaseError(path, f"centroids along {name} run from {u[0]:g} to {u[-1]:g} m with cells of {d:g} m: "
                            "not a grid caveflow can hold (a stray coordinate?)", column=source[name])
        origin.append(float(u[0]))
        sizes.append(d)
        counts.append(int(np.round(span)) + 1)
    geom = GridGeometry(tuple(origin), tuple(sizes), tuple(counts))
    n = geom.n_cells
    if n >= 2**31 - 1:
        raise CaseError(path, f"{n} cells: at most 2^31 - 2 are supported (in-situ indices are int32)")

    # pass 2: place every row
    material = np.zeros(n, np.uint8)
    grade = np.zeros(n, np.float32)
    per_cell = "density" in source
    # with no density column every cell has the same mass: one number, broadcast (no memory)
    mass = np.zeros(n, np.float32) if per_cell else \
        np.broadcast_to(np.float32(default_density * geom.cell_volume), (n,))
    present = np.zeros(n, bool)
    codes: dict[str, int] = {}
    n_placed = 0
    volume = geom.cell_volume
    wanted = list(dict.fromkeys(source.values()))
    for offset, chunk in _chunks(path, wanted, table):
        idx = []
        for axis, (name, values) in enumerate(zip("xyz", _coords(path, chunk, offset, specs, source, length, rotation),
                                                  strict=True)):
            steps = (values - geom.origin[axis]) / geom.cell_size[axis]
            k = np.round(steps)
            off = np.abs(steps - k) > 1e-3
            if off.any():
                r = int(np.flatnonzero(off)[0])
                turned = " in the model's frame (grid.rotation_deg)" if rotation is not None and axis < 2 else ""
                raise CaseError(path, f"centroid {name} = {values[r]:g}{turned} is off the grid (cells start at "
                                f"{geom.origin[axis]:g} with spacing {geom.cell_size[axis]:g} m): the grid must "
                                "be regular; a model whose axes are turned from the coordinates (a mine grid) "
                                "needs grid.origin and grid.rotation_deg", row=offset + r + 1, column=source[name])
            idx.append(k.astype(np.int64))
        flat = geom.flat_index(*idx)
        g = _number(path, chunk, offset, specs["grade"], source["grade"])
        bad = g < 0
        if bad.any():
            r = int(np.flatnonzero(bad)[0])
            raise CaseError(path, f"grade {g[r]} is negative: expected >= 0", row=offset + r + 1,
                            column=source["grade"])
        if "density" in source:
            given = _number(path, chunk, offset, specs["density"], source["density"])
            rho = given * density
            bad = rho <= 0
            if bad.any():
                r = int(np.flatnonzero(bad)[0])
                raise CaseError(path, f"density {given[r]:g} {reading.units['density']}: expected > 0",
                                row=offset + r + 1, column=source["density"])
            lo, hi = PLAUSIBLE_DENSITY
            odd = (rho < lo) | (rho > hi)
            if odd.any():
                r = int(np.flatnonzero(odd)[0])
                raise CaseError(path, f"density {density_problem(float(given[r]), reading)}",
                                row=offset + r + 1, column=source["density"])
            m = rho * volume
        local, uniques = _material_codes(path, chunk[source["material"]], specs["material"],
                                         source["material"], offset)
        for u in uniques:
            if u not in codes:
                codes[u] = len(codes)
                if len(codes) > 255:
                    raise CaseError(path, f"more than 255 materials (the 256th is '{u}'): at most 255 "
                                    "are supported", column=source["material"])
        lut = np.array([codes[u] for u in uniques], np.uint8)
        # a cell given twice: already placed by an earlier chunk, or twice in this one (then
        # fewer cells are newly marked than the chunk has rows)
        earlier = present[flat]
        if earlier.any():
            _duplicate(path, source, geom, int(flat[earlier][0]))
        present[flat] = True
        n_placed += len(flat)
        if np.count_nonzero(present) != n_placed:
            order = np.argsort(flat, kind="stable")
            sorted_flat = flat[order]
            _duplicate(path, source, geom, int(sorted_flat[np.flatnonzero(sorted_flat[1:] == sorted_flat[:-1])[0]]))
        material[flat] = lut[local]
        grade[flat] = g
        if per_cell:
            mass[flat] = m
        del chunk, local, flat, earlier
    if (n_rows != n or not present.all()) and fill_missing is not None:
        if fill_missing not in codes:
            codes[fill_missing] = len(codes)
        missing = ~present
        material[missing] = codes[fill_missing]
        grade[missing] = 0.0
        if per_cell:
            mass[missing] = default_density * volume
    elif n_rows != n or not present.all():
        x, y, z = geom.centre(int(np.flatnonzero(~present)[0]))
        nx, ny, nz = geom.shape
        raise CaseError(path, f"the grid is incomplete: no row for the cell centred at "
                        f"x={x:g}, y={y:g}, z={z:g}; a {nx} x {ny} x {nz} grid over the "
                        f"bounding box needs {n} rows, found {n_rows} (an export that leaves out the air "
                        "above the topography: set grid.fill_missing = \"air\")")
    del present
    # codes in sorted order of the names, so a case's codes do not depend on row order
    names_sorted = sorted(codes)
    remap = np.zeros(256, np.uint8)
    for name, c in codes.items():
        remap[c] = names_sorted.index(name)
    if not np.array_equal(remap[: len(codes)], np.arange(len(codes))):
        material = remap[material]
    return BlockModel(path, geom, names_sorted, material, grade, mass)


@dataclass(frozen=True)
class Rotation:
    """A block model whose axes are turned from the mine's coordinates: its x axis points
    `degrees` counter-clockwise from the coordinates' x axis (east), about `origin` (x, y, m).
    `to_model` gives (x, y) in the model's own frame, where the cells are a regular grid."""

    origin: tuple[float, float]
    degrees: float

    def to_model(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a = np.radians(self.degrees)
        dx, dy = np.asarray(x, float) - self.origin[0], np.asarray(y, float) - self.origin[1]
        # rounded to a micrometre: the turn's rounding must not split one row of centroids in two
        return (np.round(dx * np.cos(a) + dy * np.sin(a), 6), np.round(-dx * np.sin(a) + dy * np.cos(a), 6))


def _coords(path: Path, chunk: pd.DataFrame, offset: int, specs, source, length: float,
            rotation: Rotation | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A chunk's centroids in metres, in the model's frame (a coordinate that is not a finite
    number is an error naming its row)."""
    x, y, z = (_number(path, chunk, offset, specs[a], source[a]) * length for a in "xyz")
    for name, v in zip("xyz", (x, y, z), strict=True):
        bad = ~np.isfinite(v)
        if bad.any():
            r = int(np.flatnonzero(bad)[0])
            raise CaseError(path, f"centroid {name} = {v[r]}: expected a finite number (m)", row=offset + r + 1,
                            column=source[name])
    if rotation is not None:
        x, y = rotation.to_model(x, y)
    return x, y, z


def _material_codes(path: Path, col: pd.Series, spec: ColumnSpec, shown: str,
                    offset: int) -> tuple[np.ndarray, list[str]]:
    """Codes of a chunk's materials into its own list of names (categorical columns, as
    Parquet files written from pandas hold them, are taken as they are: no text per row)."""
    if isinstance(col.dtype, pd.CategoricalDtype):
        local = col.cat.codes.to_numpy()
        names = [str(c).strip() for c in col.cat.categories]
        used = np.zeros(len(names) + 1, bool)
        used[local] = True  # code -1 (a missing value) lands on the last place
        bad = local < 0
        for c, name in enumerate(names):
            if used[c] and name == "":
                bad |= local == c
        if bad.any():
            raise CaseError(path, f"empty {spec.name}: a text value is expected",
                            row=offset + int(np.flatnonzero(bad)[0]) + 1, column=shown)
        return local, names
    values = coerce_column(path, col, spec, shown, offset)
    local, uniques = pd.factorize(values, sort=False)
    return local, list(uniques)


def _duplicate(path: Path, source: Mapping[str, str], geom: GridGeometry, cell: int) -> None:
    """Name the two rows that give cell `cell` (a slow re-read, only on this error)."""
    rows = []
    for offset, chunk in _chunks(path, [source[a] for a in "xyz"]):
        idx = [np.round((chunk[source[a]].astype(float).to_numpy() - geom.origin[ax]) / geom.cell_size[ax])
               .astype(np.int64) for ax, a in enumerate("xyz")]
        hits = np.flatnonzero(geom.flat_index(*idx) == cell)
        rows.extend(int(offset + h + 1) for h in hits)
        if len(rows) >= 2:
            break
    a, b = rows[:2]
    x, y, z = geom.centre(cell)
    raise CaseError(path, f"duplicate cell: the centroid ({x:g}, {y:g}, {z:g}) is also "
                    f"given in row {a}", row=b)


@dataclass(frozen=True)
class Padding:
    """Cells a rule set adds beyond the block model the user gave: `cells` layers on `side`
    ("west" = low x, "east" = high x, "south" = low y, "north" = high y), of `material` (a
    material of the block model) at `grade`, over the grid's whole height."""

    side: str
    cells: int
    material: str
    grade: float


_PADDED: list[tuple[tuple, BlockModel]] = []  # (weak block model, paddings) -> padded, the last few
PADDED_KEPT = 2


def padded(bm: BlockModel, paddings: tuple[Padding, ...]) -> BlockModel:
    """`bm` extended by `paddings` (each beyond the grid as it stands after the ones before);
    the same object for the same block model and paddings (so `footprint.footprint_of` keeps
    the footprint it built for it). A padded cell's mass is the mean mass of the block model's
    cells of its material (or of all cells, where it has none)."""
    import weakref

    if not paddings:
        return bm
    for (ref, kept_pads), out in _PADDED:
        if ref() is bm and kept_pads == paddings:
            return out
    out = bm
    for p in paddings:
        out = _pad(out, p)
    _PADDED.insert(0, ((weakref.ref(bm), paddings), out))
    del _PADDED[PADDED_KEPT:]
    return out


def _pad(bm: BlockModel, p: Padding) -> BlockModel:
    axis, low = {"west": (0, True), "east": (0, False), "south": (1, True), "north": (1, False)}[p.side]
    if p.material not in bm.materials:
        raise ValueError(f"padding material {p.material!r} is not in the block model ({bm.materials})")
    code = bm.materials.index(p.material)
    g = bm.geometry
    shape = list(g.shape)
    shape[axis] = p.cells
    block_shape = tuple(shape)
    of_material = bm.material == code
    mass_value = float(np.mean(bm.mass[of_material])) if of_material.any() else float(np.mean(bm.mass[:1]))

    def grow(a: np.ndarray, fill: float) -> np.ndarray:
        a3 = a.reshape(g.shape)
        block = np.full(block_shape, fill, a.dtype)
        return np.concatenate([block, a3] if low else [a3, block], axis=axis).reshape(-1)

    counts = list(g.shape)
    counts[axis] += p.cells
    origin = list(g.origin)
    if low:
        origin[axis] -= p.cells * g.cell_size[axis]
    geometry = GridGeometry(tuple(origin), g.cell_size, tuple(counts))
    broadcast = bm.mass.strides == (0,)
    mass = (np.broadcast_to(np.float32(bm.mass[0]), (geometry.n_cells,)) if broadcast
            and np.isclose(mass_value, float(bm.mass[0])) else grow(np.ascontiguousarray(bm.mass), mass_value))
    return BlockModel(bm.path, geometry, bm.materials, grow(bm.material, code), grow(bm.grade, p.grade), mass)
