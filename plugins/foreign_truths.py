"""Synthetic truths of forms no fitted plugin has: the physics of the foreign-form trials.

The diagnosis is proven on recordings made with a concealed mechanism. When that mechanism
has exactly the form of the plugin then fitted, the proof is easy; a mine's worn brows or
lagging cave back do not follow our plugins' laws. The rule sets here are other laws of the
same mechanisms, taken from how the literature and mines describe them
(`docs/foreign-forms.md`, where they were fixed before any was run against the diagnosis):

* `brow_steps`: a brow holds, then fails: the opening widens by `step_m` each time another
  `kt_per_step` kt have been drawn through it, at most `steps` times (brow failures as mines
  report them; Laubscher 2000, *Block caving manual*), where `brow_wear` widens smoothly;
* `brow_drift`: the brow erodes into the production drift, so the opening lengthens along
  the drift (x) only, by `rate_m_per_kt`, to `max_extra_m` more, where `brow_wear` widens a
  square;
* `cave_rising`: an inclined cave back (a plane dipping `dip_deg` down towards the trailing
  side of `azimuth_deg`) that rises at `rate_m_per_shift` whatever is drawn (Laubscher
  2000's rate of caving, set by the rock mass, not by the draw), where `cave_direction`'s
  back caves only when undercut;
* `cave_slabs`: a back that fails in slabs once the air gap under it exceeds `gap_m` (Castro
  & Paredes 2014's caving dilution mode: an air gap, then a collapse), `slab_m` at once, the
  failing front moving across the footprint along `azimuth_deg` at `front_per_kshift` of its
  length a thousand shifts.

None declares a fittable parameter, so the diagnosis never proposes them: they are truths
to be found, not candidates. Cells above a cave back are `solid`, as in `cave_direction`; a
caved cell drops through the air gap below it onto the pile.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from caveflow.core.model.grid import AIR, GRANULAR, SOLID
from caveflow.core.model.openings import rectangle_cells, square_cells
from caveflow.core.plugin.hookspecs import hookimpl
from caveflow.core.plugin.rules import Parameter, RuleSet
from caveflow.core.plugin.scope import scope_option
from caveflow.plugins.cave_direction import along_azimuth

TRUTH = " (a synthetic truth of the foreign-form trials: never fitted by diagnose)"
SOURCE_BROW = "Laubscher (2000) Block caving manual (brow wear, brow failure); docs/foreign-forms.md"
SOURCE_CAVE = ("Laubscher (2000) Block caving manual (rate of caving); Castro & Paredes (2014), "
               "J. SAIMM 114(6) (caving dilution: air gap and collapse); docs/foreign-forms.md")


class _Opening(RuleSet):
    """What the two brow laws share: openings of drawpoints in scope re-laid as they wear."""

    options = (scope_option(),)
    reads = ("state",)
    writes = ("state",)

    def setup(self, run) -> None:
        fp = run.footprint
        self.in_scope = self.settings["scope"].drawpoints(run, self.name)
        self.initial = fp.width.copy()
        dps = run.case.drawpoints
        self.x, self.y = dps["x"].to_numpy(float), dps["y"].to_numpy(float)
        self.size = (fp.openings >= 0).sum(axis=1)

    def cells(self, run, d: int) -> np.ndarray:  # pragma: no cover - each law has its own
        raise NotImplementedError

    def before_shift(self, run, shift: int) -> None:
        fp = run.footprint
        for d in np.flatnonzero(self.in_scope):
            cells = self.cells(run, d)
            if len(cells) <= self.size[d]:
                continue
            if len(cells) > fp.openings.shape[1]:
                grown = np.full((fp.n, len(cells)), -1, np.int64)
                grown[:, : fp.openings.shape[1]] = fp.openings
                fp.openings = grown
            flat_state = run.grid.state.reshape(-1)
            flat_state[cells[flat_state[cells] == SOLID]] = GRANULAR
            fp.openings[d, :] = -1
            fp.openings[d, : len(cells)] = cells
            self.size[d] = len(cells)
            run.add_event(d, "brow_worn", float(len(cells)),
                          f"opening grown to {len(cells)} cells after {run.cum_tonnes[d]:.0f} t ({self.name})")


class BrowSteps(_Opening):
    """The opening widens in steps, one each `kt_per_step` kt drawn."""

    name = "brow_steps"
    summary = "a drawpoint's opening widens by `step_m` each `kt_per_step` kt drawn, `steps` times" + TRUTH
    source = SOURCE_BROW
    parameters = (
        Parameter("step_m", "m", default=2.0, lower=0.5, upper=20.0, doc="widening at each brow failure"),
        Parameter("kt_per_step", "kt", default=3.0, lower=0.1, upper=1000.0, doc="tonnes drawn between failures"),
        Parameter("steps", "-", default=2, lower=1, upper=10, doc="failures before the brow is stable", integer=True),
    )

    def cells(self, run, d: int) -> np.ndarray:
        n = min(int(self["steps"]), int(run.cum_tonnes[d] / 1000.0 / self["kt_per_step"]))
        width = self.initial[d] + n * self["step_m"]
        run.footprint.width[d] = width
        return square_cells(run.grid.geometry, float(self.x[d]), float(self.y[d]), width,
                             int(run.footprint.level[d]))


class BrowDrift(_Opening):
    """The opening lengthens along the drift (x), not around itself."""

    name = "brow_drift"
    summary = "a drawpoint's opening lengthens along x by `rate_m_per_kt`, up to `max_extra_m`" + TRUTH
    source = SOURCE_BROW
    parameters = (
        Parameter("rate_m_per_kt", "m/kt", default=1.0, lower=0.0, upper=100.0, doc="lengthening per kt drawn"),
        Parameter("max_extra_m", "m", default=4.0, lower=0.0, upper=60.0, doc="the most it lengthens"),
    )

    def cells(self, run, d: int) -> np.ndarray:
        extra = min(self["max_extra_m"], self["rate_m_per_kt"] * run.cum_tonnes[d] / 1000.0)
        return rectangle_cells(run.grid.geometry, float(self.x[d]), float(self.y[d]), self.initial[d] + extra,
                               self.initial[d], int(run.footprint.level[d]))


@numba.njit(cache=True)
def cave_to(state, origin, back, target):
    """Cave every column up to `target[i, j]` (k): each solid cell below it fails and drops
    through the air below it onto the pile; `back` (k of the lowest solid cell) in place.
    Returns the cells caved."""
    nx, ny, nz = state.shape
    caved = 0
    for i in range(nx):
        for j in range(ny):
            k = back[i, j]
            while k < nz and k < target[i, j]:
                if state[i, j, k] == SOLID:
                    state[i, j, k] = GRANULAR
                    kk = k
                    while kk > 0 and state[i, j, kk - 1] == AIR:
                        state[i, j, kk - 1] = GRANULAR
                        origin[i, j, kk - 1] = origin[i, j, kk]
                        state[i, j, kk] = AIR
                        origin[i, j, kk] = -1
                        kk -= 1
                    caved += 1
                k += 1
            back[i, j] = k
    return caved


@numba.njit(cache=True)
def air_gap(state, back):
    """Per column, the air cells directly under its back."""
    nx, ny, nz = state.shape
    gap = np.zeros((nx, ny), np.int64)
    for i in range(nx):
        for j in range(ny):
            k = back[i, j] - 1
            while 0 <= k < nz and state[i, j, k] == AIR:
                gap[i, j] += 1
                k -= 1
    return gap


class _CaveBack(RuleSet):
    """What the two cave laws share: rock above a back is solid at set-up."""

    options = (scope_option(),)
    reads = ("state", "origin")
    writes = ("state", "origin")

    def frame(self, run) -> None:
        """The columns in scope, each column's position along the azimuth (-1 trailing, +1
        leading), the footprint's half-length along it (m), the extraction level and dz."""
        geom = run.grid.geometry
        self.dz = geom.cell_size[2]
        self.floor = int(run.footprint.level.min())
        self.cols = self.settings["scope"].columns(run, self.name)
        X, Y = np.meshgrid(geom.centres(0), geom.centres(1), indexing="ij")
        a = math.radians(self["azimuth_deg"])
        self.s = along_azimuth(X, Y, self["azimuth_deg"], self.cols)
        self.half_length_m = 0.5 * float(np.ptp((X * math.sin(a) + Y * math.cos(a))[self.cols]))

    def level_of(self, height_m: np.ndarray) -> np.ndarray:
        """k of a back `height_m` (nx, ny) over the extraction level; beyond the grid outside
        the scope."""
        k = self.floor + np.maximum(1, np.round(height_m / self.dz)).astype(np.int64)
        return np.where(self.cols, k, 1 << 30).astype(np.int64)

    def lay_back(self, run, back: np.ndarray) -> None:
        """Make solid the granular cells of columns in scope at or above k = `back` (nx, ny)."""
        nz = run.grid.geometry.shape[2]
        self.back = np.minimum(back, nz).astype(np.int64)
        k = np.arange(nz)[None, None, :]
        state = run.grid.state
        state[(k >= self.back[:, :, None]) & self.cols[:, :, None] & (state == GRANULAR)] = SOLID


class CaveRising(_CaveBack):
    """An inclined cave back that rises at a set rate, undercut or not."""

    name = "cave_rising"
    summary = "an inclined cave back rises at `rate_m_per_shift` whatever is drawn" + TRUTH
    source = SOURCE_CAVE
    parameters = (
        Parameter("back_height_m", "m", default=6.0, lower=1.0, upper=2000.0,
                  doc="height of the back above the extraction level at the footprint's middle, at the start"),
        Parameter("dip_deg", "degrees", default=10.0, lower=0.0, upper=60.0,
                  doc="dip of the back, down towards the trailing side"),
        Parameter("azimuth_deg", "degrees from north, clockwise", default=90.0, lower=0.0, upper=360.0,
                  doc="the leading side, where the back is highest"),
        Parameter("rate_m_per_shift", "m/shift", default=0.05, lower=0.0, upper=50.0, doc="rise of the back a shift"),
    )

    def height_m(self, shift: int) -> np.ndarray:
        """The back's height over the extraction level per column (m) after `shift` shifts."""
        tilt = math.tan(math.radians(self["dip_deg"])) * self.s * self.half_length_m
        return np.maximum(self.dz, self["back_height_m"] + tilt + self["rate_m_per_shift"] * shift)

    def setup(self, run) -> None:
        self.frame(run)
        self.lay_back(run, self.level_of(self.height_m(0)))

    def after_shift(self, run, shift: int) -> None:
        cave_to(run.grid.state, run.grid.origin, self.back, self.level_of(self.height_m(shift + 1)))


class CaveSlabs(_CaveBack):
    """A back that fails in slabs once the air gap under it is wide enough."""

    name = "cave_slabs"
    summary = "the cave back fails `slab_m` at once where the air gap under it exceeds `gap_m`" + TRUTH
    source = SOURCE_CAVE
    parameters = (
        Parameter("back_height_m", "m", default=6.0, lower=1.0, upper=2000.0,
                  doc="height of the back above the extraction level at the start"),
        Parameter("gap_m", "m", default=4.0, lower=0.1, upper=100.0, doc="air gap at which the back fails"),
        Parameter("slab_m", "m", default=4.0, lower=0.1, upper=100.0, doc="thickness that fails at once"),
        Parameter("azimuth_deg", "degrees from north, clockwise", default=90.0, lower=0.0, upper=360.0,
                  doc="direction in which the failing front moves"),
        Parameter("front_per_kshift", "1/kshift", default=1.0, lower=0.0, upper=100.0,
                  doc="the front's advance, in footprint lengths per thousand shifts (from the trailing side)"),
    )

    def setup(self, run) -> None:
        self.frame(run)
        self.lay_back(run, self.level_of(np.full(self.cols.shape, float(self["back_height_m"]))))

    def after_shift(self, run, shift: int) -> None:
        reached = self.s < -1.0 + 2.0 * self["front_per_kshift"] * (shift + 1) / 1000.0
        gap = air_gap(run.grid.state, self.back)
        fails = self.cols & reached & (gap * self.dz >= self["gap_m"])
        if fails.any():
            slab = max(1, int(round(self["slab_m"] / self.dz)))
            cave_to(run.grid.state, run.grid.origin, self.back, np.where(fails, self.back + slab, 0).astype(np.int64))


@hookimpl
def caveflow_rule_sets():
    return [BrowSteps, BrowDrift, CaveRising, CaveSlabs]
