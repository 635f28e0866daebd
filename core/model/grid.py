"""The grid of cells and the state of the caved rock on it.

`GridGeometry` is the regular grid inferred from the block model's centroids (origin, cell
size dx, dy, dz in metres, counts nx, ny, nz; z up, index k = 0 at the bottom).
`GridState` is the one object holding the automaton's named fields, declared in `FIELDS`
with dtype, units and meaning (after Landlab's grid fields), so rules can say what they read
and write:

* cell fields, shape (nx, ny, nz): `state` (FlowSim eq. 1: 0 granular, 1 void, -1 solid; caveflow
  adds 2 for air, a void open to the air gap above the pile, which nothing but surface flow
  can fill) and
  `origin` (flat index of the in-situ cell whose rock now sits here, -1 in a void);
* in-situ fields, one value per in-situ cell (indexed by `origin`): `insitu_material`,
  `insitu_grade`, `insitu_mass`. Rock carries its in-situ identity as it moves, so its
  material, grade and mass are looked up, never copied; mixing and recovery come from it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GRANULAR = np.int8(0)
VOID = np.int8(1)   # a void inside the broken mass (e.g. held by an arch)
AIR = np.int8(2)    # a void open to the air gap above the pile
SOLID = np.int8(-1)

AIR_MATERIAL = "air"
SOLID_MATERIAL = "solid"


@dataclass(frozen=True)
class FieldSpec:
    """Declaration of a grid field: dtype, units, where it lives (`cell` or `insitu`), meaning."""

    dtype: type
    units: str
    at: str
    doc: str


FIELDS: dict[str, FieldSpec] = {
    "state": FieldSpec(np.int8, "-", "cell",
                       "cell state, FlowSim eq. 1: 0 granular, 1 void in the mass, 2 air, -1 solid"),
    "origin": FieldSpec(np.int32, "-", "cell",
                        "flat in-situ index of the rock in this cell; -1 where the cell is void"),
    "insitu_material": FieldSpec(np.uint8, "-", "insitu",
                                 "material code of each in-situ cell (index into `materials`)"),
    "insitu_grade": FieldSpec(np.float32, "grade units (e.g. % Cu)", "insitu",
                              "in-situ grade of each cell"),
    "insitu_mass": FieldSpec(np.float32, "t", "insitu",
                             "broken mass of each in-situ cell: density x dx dy dz"),
}


@dataclass(frozen=True)
class GridGeometry:
    """A regular grid: `origin` is the centroid of cell (0, 0, 0); sizes in metres."""

    origin: tuple[float, float, float]
    cell_size: tuple[float, float, float]
    shape: tuple[int, int, int]

    @property
    def n_cells(self) -> int:
        nx, ny, nz = self.shape
        return nx * ny * nz

    @property
    def cell_volume(self) -> float:
        dx, dy, dz = self.cell_size
        return dx * dy * dz

    def centres(self, axis: int) -> np.ndarray:
        """Cell-centre coordinates (m) along `axis` (0 = x, 1 = y, 2 = z)."""
        return self.origin[axis] + self.cell_size[axis] * np.arange(self.shape[axis])

    def lower_edge(self, axis: int) -> float:
        return self.origin[axis] - 0.5 * self.cell_size[axis]

    def upper_edge(self, axis: int) -> float:
        return self.lower_edge(axis) + self.cell_size[axis] * self.shape[axis]

    def flat_index(self, i: np.ndarray, j: np.ndarray, k: np.ndarray) -> np.ndarray:
        _, ny, nz = self.shape
        return (np.asarray(i, np.int64) * ny + j) * nz + k

    def centre(self, flat: int) -> tuple[float, float, float]:
        """Centroid (x, y, z) in m of the cell at flat index `flat`."""
        _, ny, nz = self.shape
        i, rem = divmod(int(flat), ny * nz)
        j, k = divmod(rem, nz)
        return tuple(self.origin[a] + self.cell_size[a] * v for a, v in enumerate((i, j, k)))


class GridState:
    """The automaton's state: the fields declared in `FIELDS`, plus the material names.

    Examples
    --------
    >>> import numpy as np
    >>> g = GridState.empty(GridGeometry((0, 0, 0), (1, 1, 1), (2, 2, 3)), ["ore"])
    >>> g.state.shape, int(g.state.sum())
    ((2, 2, 3), 0)
    """

    def __init__(self, geometry: GridGeometry, materials: list[str], state: np.ndarray,
                 origin: np.ndarray, insitu_material: np.ndarray, insitu_grade: np.ndarray,
                 insitu_mass: np.ndarray) -> None:
        self.geometry = geometry
        self.materials = list(materials)
        self.state = state
        self.origin = origin
        self.insitu_material = insitu_material
        self.insitu_grade = insitu_grade
        self.insitu_mass = insitu_mass
        self.check_fields()

    def check_fields(self) -> None:
        """Every declared field exists with its declared dtype and shape."""
        for name, spec in FIELDS.items():
            arr = getattr(self, name)
            want = self.geometry.shape if spec.at == "cell" else (self.geometry.n_cells,)
            if arr.dtype != spec.dtype or arr.shape != want:
                raise TypeError(f"field {name}: {arr.dtype}{arr.shape}, declared {spec.dtype.__name__}{want}")

    @classmethod
    def empty(cls, geometry: GridGeometry, materials: list[str], mass: float = 1.0) -> GridState:
        """A grid of granular cells of material 0, each in its in-situ place (for tests)."""
        n = geometry.n_cells
        return cls(geometry, materials,
                   np.zeros(geometry.shape, np.int8),
                   np.arange(n, dtype=np.int32).reshape(geometry.shape),
                   np.zeros(n, np.uint8), np.zeros(n, np.float32), np.full(n, mass, np.float32))

    @classmethod
    def from_block_model(cls, bm, *, copy_insitu: bool = False) -> GridState:
        """Lay a `block_model.BlockModel` on its grid: `air` cells are air, `solid` cells solid.

        The in-situ arrays are the block model's own, shared by every run of the case, unless
        `copy_insitu` (for a run whose rules rewrite the in-situ rock)."""
        geometry = bm.geometry
        n = geometry.n_cells
        state = np.zeros(n, np.int8)
        origin = np.arange(n, dtype=np.int32)
        if AIR_MATERIAL in bm.materials:
            air = bm.material == bm.materials.index(AIR_MATERIAL)
            state[air] = AIR
            origin[air] = -1
            del air
        if SOLID_MATERIAL in bm.materials:
            state[bm.material == bm.materials.index(SOLID_MATERIAL)] = SOLID
        insitu = [bm.material, bm.grade, bm.mass]
        if copy_insitu:
            insitu = [a.copy() for a in insitu]
        return cls(geometry, bm.materials, state.reshape(geometry.shape), origin.reshape(geometry.shape), *insitu)

    @property
    def insitu_density(self) -> np.ndarray:
        """Broken density of each in-situ cell, t/m3 (mass / cell volume)."""
        return self.insitu_mass / np.float32(self.geometry.cell_volume)

    def material_code(self, name: str) -> int:
        return self.materials.index(name)


def pile_tops(state: np.ndarray) -> np.ndarray:
    """Pile height of every column in cells: 1 + index of its highest granular cell, 0 if none."""
    nz = state.shape[2]
    granular = state == GRANULAR
    top = np.where(granular.any(axis=2), nz - np.argmax(granular[:, :, ::-1], axis=2), 0)
    return top.astype(np.int64)
