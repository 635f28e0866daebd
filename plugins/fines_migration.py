"""Fines migration: fine material percolates down through moving coarse rock faster than the bulk.

In a moving flow zone the coarse fragments shear past each other and open gaps that fine
fragments fall through, so fines travel down faster than the modal size; in a static mass
they do not. The seed measured it in a large physical model: markers of 1/10 the mean
particle size moved on average 11 % faster than the modal size, and "the percolation rate
decreases to zero with the height of draw" (Castro, Gonzalez & Arancibia 2009, after Castro
2006). Laubscher (2000) and REBOP/MassFlow model the same effect for a fine dilution (e.g.
El Salvador's leached cap, which is fine and reports early).

Here, after each shift, a rock of a fine material that moved during the shift (its cell
holds a different rock than before the shift: it is in the moving part of the flow zone)
drops one cell, swapping with the coarse rock directly below it, with probability

    p = percolation x max(0, 1 - h / fade_height_m)

where h is the height of draw of the drawpoint owning the column (its cumulative tonnes over
its area of influence and the mean density of its column, m). A fine rock percolates at most
one cell per shift, so the effect per tonne is strongest where draw is slow (many shifts per
metre drawn) and fades as draw proceeds. The default `percolation` (0.18) makes fines move
11-12 % faster than the coarse rock around them early in the draw, in the validation case
(tests/validation/test_fingerprints.py): FlowSim's figure.
Random numbers come from the run's seed and the shift (common random numbers).

Its other form is `fines_entry` (fines reporting at the drawpoint from outside the modelled
column, PCBC-style mixing): the diagnosis tries both and names either as fines migration.
"""

from __future__ import annotations

import numba
import numpy as np

from caveflow.core.errors import CaseError
from caveflow.core.model.columns import tonnes_per_metre
from caveflow.core.model.grid import GRANULAR
from caveflow.core.model.streams import next_uniform, stream_state
from caveflow.core.plugin.hookspecs import hookimpl
from caveflow.core.plugin.rules import DiagnosisHints, Option, Parameter, RuleSet
from caveflow.core.plugin.scope import scope_option

STREAM_FINES = 0xF1


@numba.njit(cache=True)
def percolate(state, origin, before, fine, p_column, floor, seed, shift):
    """One shift of percolation; `before` is the origin grid at the start of the shift (updated
    to the end state on return). Returns the number of fine rocks that dropped a cell."""
    nx, ny, nz = state.shape
    s = stream_state(seed, STREAM_FINES, shift)
    dropped = 0
    for i in range(nx):
        for j in range(ny):
            p = p_column[i, j]
            if p > 0.0:
                k = floor + 1
                while k < nz:
                    o = origin[i, j, k]
                    b = origin[i, j, k - 1]
                    if state[i, j, k] == GRANULAR and state[i, j, k - 1] == GRANULAR and fine[o] \
                            and not fine[b] and o != before[i, j, k]:
                        s, u = next_uniform(s)
                        if u < p:
                            origin[i, j, k - 1] = o
                            origin[i, j, k] = b
                            dropped += 1
                            k += 1  # the coarse rock now at k is not fine: skip it
                    k += 1
            for k in range(nz):
                before[i, j, k] = origin[i, j, k]
    return dropped


def _materials(value):
    if value is None:
        return None
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, list | tuple) or not value or not all(isinstance(v, str) for v in value):
        raise ValueError("materials must be a material name or a list of them")
    return tuple(value)


class FinesMigration(RuleSet):
    """Fine material percolates down through moving coarse rock, fading with height of draw."""

    name = "fines_migration"
    summary = "moving fine rock drops through the coarse rock below it, fading with height of draw"
    source = ("Castro, Gonzalez & Arancibia (2009), J. SAIMM 109(7): fines of 1/10 the mean size "
              "moved 11 % faster, percolation fading to zero with height of draw")
    parameters = (
        Parameter("percolation", "probability per shift", default=0.18, lower=0.0, upper=1.0,
                  doc="chance that a moving fine rock drops one cell through the coarse rock below in a shift",
                  fittable=True),
        Parameter("fade_height_m", "m", default=100.0, lower=1.0, upper=5000.0,
                  doc="height of draw at which percolation has faded to zero", fittable=True),
    )
    options = (
        Option("materials", None, "fine materials (default: the case's dilution materials)", _materials),
        scope_option(),
    )
    # fines migrate wherever dilution lies above broken ore: across the footprint by nature
    diagnosis = DiagnosisHints(parameters={"percolation": (0.05, 1.0)}, scoped=False)

    @classmethod
    def conceal_at_random(cls, case, rng):
        """Percolation 0.5-0.9, fading over 60-200 m of draw, everywhere."""
        return {"percolation": round(float(rng.uniform(0.5, 0.9)), 2),
                "fade_height_m": round(float(rng.uniform(60.0, 200.0)), 0)}
    reads = ("state", "origin", "insitu_material", "insitu_mass")
    writes = ("origin",)

    def setup(self, run) -> None:
        grid = run.grid
        names = self.settings["materials"] or tuple(run.config["dilution_materials"])
        unknown = sorted(set(names) - set(grid.materials))
        if unknown:
            raise CaseError(run.case.path, f"rule '{self.name}': unknown material(s) {unknown}; the block "
                            f"model has {grid.materials}", column=f"rules.{self.name}.materials")
        fine_code = np.zeros(len(grid.materials), bool)
        for m in names:
            fine_code[grid.material_code(m)] = True
        self.fine = fine_code[grid.insitu_material]
        self.columns = self.settings["scope"].columns(run, self.name)
        fp = run.footprint
        self.t_per_m = tonnes_per_metre(grid, fp.influence, fp.level)
        self.floor = int(fp.level.min())
        self.before = grid.origin.copy()
        self.dropped = 0

    def height_of_draw_m(self, run) -> np.ndarray:
        """Height of draw per drawpoint (m): cumulative tonnes / (area x density)."""
        return np.divide(run.cum_tonnes, self.t_per_m, out=np.zeros_like(run.cum_tonnes),
                         where=self.t_per_m > 0)

    def after_shift(self, run, shift: int) -> None:
        fade = np.maximum(0.0, 1.0 - self.height_of_draw_m(run) / self["fade_height_m"])
        owner = run.footprint.influence
        p = np.where((owner >= 0) & self.columns, self["percolation"] * fade[np.maximum(owner, 0)], 0.0)
        self.dropped += percolate(run.grid.state, run.grid.origin, self.before, self.fine, p,
                                  self.floor, np.uint64(run.seed), shift)


@hookimpl
def caveflow_rule_sets():
    return [FinesMigration]
