"""Lateral dilution: an exhausted sector beside the footprint, full of broken waste free to flow in.

Castro & Paredes (2014, J. SAIMM 114(6)) name three dilution modes at El Salvador and
Andina: gravitational (from above), caving, and lateral, where waste that filled an adjacent,
already-exhausted sector flows in sideways. Lateral dilution enters early and travels far
horizontally: the drawpoints next to the old sector dilute first, and the effect decays with
distance from it. A block model usually still shows the ore that sector held, so a model
run from it misses the mechanism.

This rule is a boundary condition: at set-up, the in-situ rock of the sector becomes broken
dilution (material `material`, grade `grade`), granular, from `floor_m` above the extraction
level to the top of the grid (solid rock there too: the sector has caved), so it flows into the draw zones of the drawpoints beside it as
freely as the broken ore. The sector is either a strip `reach_m` wide along one `side` of the
grid ("west" = low x, "east" = high x, "south" = low y, "north" = high y), or along the two
sides that meet at a corner (`side = "south-west"` and so on: a footprint with old workings on
two sides, as a panel's corner between two exhausted ones), or a `polygon` in plan (x, y in m).
The drawpoints' ore columns are recounted without it.

A block model seldom holds the old sector beside the footprint: it is mined out, and the
current model stops at its edge. With `sector = "outside"` the sector lies beyond the grid's
`side`: the grid is extended there by `reach_m` (whole cells) of broken dilution, over the
grid's whole height (`block_model.Padding`; at a corner, on both sides, the corner's square
included), and the user's cells are left as they are.

The diagnosis tries each side, in the grid and beyond it, at its probes; a corner is tried,
and fitted after the best side, only where the two sides that are best there meet at one
(`diagnosis_alternatives`): a sector round a corner improves both of its sides' fits, and
trying every corner, in the grid and beyond it, at every diagnosis would double the
alternatives it replays.
"""

from __future__ import annotations

import numpy as np

from caveflow.core.errors import CaseError
from caveflow.core.inputs.block_model import Padding
from caveflow.core.model.grid import GRANULAR
from caveflow.core.plugin.hookspecs import hookimpl
from caveflow.core.plugin.rules import DiagnosisHints, Option, Parameter, RuleSet
from caveflow.core.plugin.scope import Scope, drawpoint_spacing, points_in_polygon

SIDES = ("west", "east", "south", "north")
CORNERS = ("south-west", "south-east", "north-west", "north-east")


def _side(value):
    if value not in SIDES + CORNERS:
        raise ValueError(f"side must be one of {list(SIDES + CORNERS)}, got {value!r}")
    return value


def sides_of(side: str) -> tuple[str, ...]:
    """The grid sides a `side` setting names: one side, or a corner's two (north-south first)."""
    return tuple(side.split("-"))


def corner_of(a: str, b: str) -> str | None:
    """The corner where sides `a` and `b` meet, or None (the same side, or opposite sides)."""
    ns = {a, b} & {"south", "north"}
    ew = {a, b} & {"west", "east"}
    if len(ns) == 1 and len(ew) == 1:
        return f"{ns.pop()}-{ew.pop()}"
    return None


def _polygon(value):
    if value is None:
        return None
    return Scope.parse({"polygon": value}).polygon


SECTORS = ("inside", "outside")
REACH_FITTED_MIN_M = 12.0  # the reach's search goes at least this far (m), whatever the spacing


def _sector(value):
    if value not in SECTORS:
        raise ValueError(f"sector must be one of {list(SECTORS)}, got {value!r}")
    return value


def _material(value):
    if value is not None and not isinstance(value, str):
        raise ValueError("material must be a material name")
    return value


def sector_columns(geometry, side: str, reach_m: float, polygon: np.ndarray | None) -> np.ndarray:
    """Mask (nx, ny) of the columns of the exhausted sector: within `reach_m` (m) of the side
    (of either side of a corner), or inside `polygon`."""
    X, Y = np.meshgrid(geometry.centres(0), geometry.centres(1), indexing="ij")
    if polygon is not None:
        return points_in_polygon(X, Y, polygon)
    distance = {"west": X - geometry.lower_edge(0), "east": geometry.upper_edge(0) - X,
                "south": Y - geometry.lower_edge(1), "north": geometry.upper_edge(1) - Y}
    mask = np.zeros(X.shape, bool)
    for one in sides_of(side):
        mask |= distance[one] < reach_m
    return mask


class LateralDilution(RuleSet):
    """Broken waste of an exhausted neighbouring sector, on one side, round a corner or in a polygon."""

    name = "lateral_dilution"
    summary = "a strip `reach_m` wide along one side (or two, at a corner; or a polygon) holds broken waste free to flow in"
    source = "Castro & Paredes (2014), J. SAIMM 114(6): lateral dilution from an exhausted adjacent sector"
    parameters = (
        Parameter("reach_m", "m", default=5.0, lower=0.0, upper=1000.0,
                  doc="how far the exhausted sector reaches into the grid from its side", fittable=True),
        Parameter("floor_m", "m", default=0.0, lower=0.0, upper=2000.0,
                  doc="height above the extraction level where the sector's broken waste starts",
                  fittable=True),
        Parameter("grade", "grade units", default=0.0, lower=0.0, upper=1e6,
                  doc="grade of the sector's broken waste"),
    )
    options = (
        Option("side", "west", "side of the grid the sector lies on: west, east, south or north, or the two "
               "sides of a corner: south-west, south-east, north-west or north-east", _side),
        Option("polygon", None, "the sector in plan, [[x, y], ...] (m); overrides side and reach_m", _polygon),
        Option("material", None, "material of the broken waste (default: the first dilution material)",
               _material),
        Option("sector", "inside", "inside: the sector is a strip of the grid; outside: it lies beyond the "
               "grid's side, which is extended by reach_m to hold it", _sector),
    )
    reads = ("state", "insitu_material")
    writes = ("state", "insitu_material", "insitu_grade")
    # the diagnosis tries each side, the sector in the grid or beyond it (and a corner, see
    # `diagnosis_alternatives`), then fits how far the sector reaches: from 1 m to the case's
    # `fit_range` (two drawpoint spacings, at least 12 m)
    diagnosis = DiagnosisHints(parameters={"reach_m": (1.0, 1000.0)}, options={"side": SIDES, "sector": SECTORS})

    @classmethod
    def fit_range(cls, case, parameter):
        """reach_m: at most two drawpoint spacings (the median distance to the nearest
        drawpoint), and at least 12 m: a sector reaching further into the footprint would lie
        over drawpoints that draw its waste from their first shift, which a mine knows."""
        lo, hi = super().fit_range(case, parameter)
        if parameter.name != "reach_m":
            return (lo, hi)
        return (lo, min(hi, max(REACH_FITTED_MIN_M, 2.0 * drawpoint_spacing(case.drawpoints))))

    @classmethod
    def diagnosis_alternatives(cls, tried):
        """The corner where the two best sides at the probes meet, with the best one's sector:
        waste round a corner lowers the deviance of a strip along either of its sides. None
        when they are the same side or opposite ones."""
        sides = []
        for settings, _ in tried:
            side = settings.get("side")
            if side in SIDES and side not in sides:
                sides.append(side)
        corner = corner_of(*sides[:2]) if len(sides) >= 2 else None
        if corner is None:
            return []
        best = next(s for s, _ in tried if s.get("side") in SIDES)
        return [{**best, "side": corner}]

    @classmethod
    def conceal_at_random(cls, case, rng):
        """An old sector on a side drawn at random, reaching 3-6 m into the footprint."""
        return {"side": str(rng.choice(["west", "east", "south", "north"])),
                "reach_m": round(float(rng.uniform(3.0, 6.0)), 1)}

    @classmethod
    def acts_on(cls, case, settings):
        """The row of drawpoints along the sector's side (both rows at a corner)."""
        drawpoints = case.drawpoints
        x, y = drawpoints["x"].to_numpy(float), drawpoints["y"].to_numpy(float)
        ids = [str(i) for i in drawpoints["id"]]
        near = np.zeros(len(ids), bool)
        for side in sides_of(settings.get("side", "west")):
            coord = {"west": x, "east": -x, "south": y, "north": -y}[side]
            near |= coord <= coord.min() + 1e-6
        return [ids[i] for i in np.flatnonzero(near)]

    def _material_of(self, case, materials: list[str]) -> str:
        material = self.settings["material"] or (case.config["dilution_materials"] or [None])[0]
        if material is None or material not in materials:
            raise CaseError(case.path, f"rule '{self.name}': material {material!r} is not in the block "
                            f"model ({materials}); name it with `material` or list a dilution material",
                            column=f"rules.{self.name}.material")
        return material

    def grid_padding(self, case):
        if self.settings["sector"] != "outside" or self.settings["polygon"] is not None:
            return None
        pads = []
        for side in sides_of(self.settings["side"]):
            axis = 0 if side in ("west", "east") else 1
            cells = int(np.ceil(self["reach_m"] / case.block_model.geometry.cell_size[axis] - 1e-9))
            if cells >= 1:
                pads.append(Padding(side, cells, self._material_of(case, case.block_model.materials),
                                    float(self["grade"])))
        return tuple(pads) or None

    def replay_key(self, case, n_shifts):
        """The cells the sector takes, not the reach that names them: beyond the grid, the
        padding (whole cells); in it, the columns within the reach, from which level, of what
        material and grade. Reaches that take the same cells replay alike."""
        if self.settings["sector"] == "outside" and self.settings["polygon"] is None:
            return (self.name, "outside", self.grid_padding(case))  # the padding names its material
        material = self._material_of(case, case.block_model.materials)
        geom = case.block_model.geometry
        cols = sector_columns(geom, self.settings["side"], self["reach_m"], self.settings["polygon"])
        return (self.name, "inside", cols.tobytes(), cols.shape, int(round(self["floor_m"] / geom.cell_size[2])),
                material, float(np.float32(self["grade"])))

    def setup(self, run) -> None:
        grid = run.grid
        material = self._material_of(run.case, grid.materials)
        if self.settings["sector"] == "outside" and self.settings["polygon"] is None:
            self.sector = np.zeros(grid.geometry.shape[:2], bool)
            self.n_cells = 0
            return
        geom = grid.geometry
        nz = geom.shape[2]
        cols = sector_columns(geom, self.settings["side"], self["reach_m"], self.settings["polygon"])
        floor = int(run.footprint.level.min()) + int(round(self["floor_m"] / geom.cell_size[2]))
        levels = np.arange(nz) >= floor
        cells = cols[:, :, None] & levels[None, None, :] & (grid.origin >= 0)
        flat_origin = grid.origin[cells]
        grid.insitu_material[flat_origin] = grid.material_code(material)
        grid.insitu_grade[flat_origin] = np.float32(self["grade"])
        grid.state[cells] = GRANULAR  # the sector is broken: no cave back over it
        self.sector = cols
        self.n_cells = int(cells.sum())


@hookimpl
def caveflow_rule_sets():
    return [LateralDilution]
