"""Cave direction: rock above the cave back is still solid and caves as the draw undercuts it.

Caving propagates upward only as the broken rock below is drawn: an air gap must open under
the cave back for it to fail (Laubscher 2000, *Block caving manual*: the rate of caving and
the air gap; Castro & Paredes 2014: the caving dilution mode at El Salvador). It propagates
faster in a preferred direction (the major horizontal stress, the undercut advance), so the
back inclines and dilution from above arrives first on the leading side. The seed names this
use of its third state: "changes from solid to granular may be used to simulate particular
situations such as preferential cave direction".

Here:
* At set-up, every granular cell of a column in scope at or above `back_height_m` over the
  extraction level (the lowest drawpoint level) turns `solid`, keeping its in-situ identity.
* The back of a column is its lowest solid cell. A void that reaches it finds nothing that
  can fall and becomes air (the kernel's rule), so an air gap opens under the back.
* After each shift, a column whose back has air below it advances a caving credit by
  r = (rate_m_per_shift / dz) x max(0, 1 + anisotropy x s) cells, where s in [-1, 1] is the
  column's position along the azimuth (clockwise from north, +y) across the scope: -1 on the
  trailing edge, +1 on the leading one. Each whole cell of credit caves the lowest solid cell,
  which drops through the air gap onto the pile. A back resting on the pile (no air below)
  does not cave and banks no credit.
So the back rises where draw has undercut it, faster towards the azimuth; it is inclined at
about atan(2 x anisotropy x rate x t / L) after t shifts of undercut over a scope L m long.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from caveflow.core.model.grid import AIR, GRANULAR, SOLID
from caveflow.core.plugin.hookspecs import hookimpl
from caveflow.core.plugin.rules import DiagnosisHints, Parameter, RuleSet
from caveflow.core.plugin.scope import scope_option


@numba.njit(cache=True)
def cave_step(state, origin, back, credit, rate_cells):
    """Advance the cave back of every column by its credit; return the cells caved.

    back[i, j]: k of the column's lowest solid cell (nz once it has fully caved);
    credit[i, j]: caving owed to the column (cells); rate_cells[i, j]: credit per shift of
    undercut (cells, 0 outside the scope)."""
    nx, ny, nz = state.shape
    caved = 0
    for i in range(nx):
        for j in range(ny):
            k = back[i, j]
            while k < nz and state[i, j, k] != SOLID:
                k += 1
            back[i, j] = k
            if k >= nz or rate_cells[i, j] <= 0.0:
                continue
            if k == 0 or state[i, j, k - 1] != AIR:
                credit[i, j] = 0.0  # the back rests on the pile: it is held up, nothing banks
                continue
            credit[i, j] += rate_cells[i, j]
            while credit[i, j] >= 1.0 and k < nz and state[i, j, k] == SOLID and k > 0 \
                    and state[i, j, k - 1] == AIR:
                state[i, j, k] = GRANULAR  # the lowest solid cell fails ...
                kk = k
                while kk > 0 and state[i, j, kk - 1] == AIR:  # ... and drops onto the pile
                    state[i, j, kk - 1] = GRANULAR
                    origin[i, j, kk - 1] = origin[i, j, kk]
                    state[i, j, kk] = AIR
                    origin[i, j, kk] = -1
                    kk -= 1
                credit[i, j] -= 1.0
                caved += 1
                k += 1
                while k < nz and state[i, j, k] != SOLID:
                    k += 1
            back[i, j] = k
    return caved


def along_azimuth(x: np.ndarray, y: np.ndarray, azimuth_deg: float, mask: np.ndarray) -> np.ndarray:
    """Position of points along the azimuth, scaled to [-1, 1] over the points in `mask`."""
    a = math.radians(azimuth_deg)
    proj = x * math.sin(a) + y * math.cos(a)
    lo, hi = proj[mask].min(), proj[mask].max()
    if hi - lo < 1e-9:
        return np.zeros_like(proj)
    return 2.0 * (proj - lo) / (hi - lo) - 1.0


class CaveDirection(RuleSet):
    """An unbroken cave back that caves as it is undercut, faster towards an azimuth."""

    name = "cave_direction"
    summary = "rock above the cave back is solid; it caves into the air gap, faster towards `azimuth_deg`"
    source = ("Castro, Gonzalez & Arancibia (2009), J. SAIMM 109(7) (solid state, cave direction); "
              "Laubscher (2000) Block caving manual; Castro & Paredes (2014), J. SAIMM 114(6)")
    parameters = (
        Parameter("back_height_m", "m", default=40.0, lower=1.0, upper=2000.0,
                  doc="height of the cave back above the extraction level at the start", fittable=True),
        Parameter("rate_m_per_shift", "m/shift", default=0.2, lower=0.001, upper=50.0,
                  doc="mean rate at which an undercut back caves upward", fittable=True),
        Parameter("azimuth_deg", "degrees from north, clockwise", default=90.0, lower=0.0, upper=360.0,
                  doc="direction in which the cave propagates fastest", fittable=True),
        Parameter("anisotropy", "-", default=0.5, lower=0.0, upper=1.0,
                  doc="caving rate is (1 + anisotropy x s) x rate, s from -1 (trailing) to +1 (leading)",
                  fittable=True),
    )
    options = (scope_option(),)
    # The diagnosis tries the four main directions, then fits how fast the back caves, how
    # high it starts and how strongly directional (the default back may lie above a column).
    # It acts across the footprint by nature. The deviance falls in a narrow valley of rate
    # and back height (together they set when dilution arrives), so the fit steps locally
    # from the best probe.
    diagnosis = DiagnosisHints(parameters={"rate_m_per_shift": (0.02, 0.3), "back_height_m": (2.0, 12.0),
                            "anisotropy": (0.3, 1.0)},
                               options={"azimuth_deg": (0.0, 90.0, 180.0, 270.0)}, scoped=False, step=0.15)

    @classmethod
    def conceal_at_random(cls, case, rng):
        """A back 4-8 m up caving 0.05-0.15 m a shift, faster towards a main direction +/- 20
        degrees, anisotropy 0.7-1."""
        az = float(rng.choice([0.0, 90.0, 180.0, 270.0]) + rng.uniform(-20, 20)) % 360
        return {"azimuth_deg": round(az, 1), "anisotropy": round(float(rng.uniform(0.7, 1.0)), 2),
                "back_height_m": round(float(rng.uniform(4.0, 8.0)), 1),
                "rate_m_per_shift": round(float(rng.uniform(0.05, 0.15)), 3)}
    reads = ("state", "origin")
    writes = ("state", "origin")

    def setup(self, run) -> None:
        geom = run.grid.geometry
        nx, ny, nz = geom.shape
        dz = geom.cell_size[2]
        cols = self.settings["scope"].columns(run, self.name)
        floor = int(run.footprint.level.min())
        k0 = min(nz, floor + max(1, int(round(self["back_height_m"] / dz))))
        state = run.grid.state
        above = np.zeros(nz, bool)
        above[k0:] = True
        solid = cols[:, :, None] & above[None, None, :] & (state == GRANULAR)
        state[solid] = SOLID
        self.back = np.where(cols, k0, nz).astype(np.int64)
        self.credit = np.zeros((nx, ny))
        X, Y = np.meshgrid(geom.centres(0), geom.centres(1), indexing="ij")
        s = along_azimuth(X, Y, self["azimuth_deg"], cols)
        factor = np.maximum(0.0, 1.0 + self["anisotropy"] * s)
        self.rate_cells = np.where(cols, self["rate_m_per_shift"] / dz * factor, 0.0)
        self.caved = 0

    def after_shift(self, run, shift: int) -> None:
        self.caved += cave_step(run.grid.state, run.grid.origin, self.back, self.credit, self.rate_cells)

    def back_height_m(self, run) -> np.ndarray:
        """Height of the cave back over the extraction level per column (m); nz x dz when caved."""
        dz = run.grid.geometry.cell_size[2]
        return (self.back - int(run.footprint.level.min())) * dz


@hookimpl
def caveflow_rule_sets():
    return [CaveDirection]
