"""Fines entry at the drawpoint, the second form of fines migration: a share of each shift's
draw reports as the dilution's fines, rising with the % of the ore column drawn.

Mixing models of the kind PCBC uses (Diering 2000) and Laubscher's dilution entry (1994)
describe fine waste reporting at a drawpoint ahead of the coarse rock around it. Here the
share of a shift's tonnes that is fine dilution is

    x = share_max x clip((c - onset_pct) / ramp_pct, 0, 1)

with c the drawpoint's % of ore column drawn; the shift's reported grade becomes
(1 - x) g + x g_fines and its dilution d + x (100 - d) %, with g_fines the mean in-situ grade
of the case's dilution materials. The fines come from outside the modelled column (the
grid's cells and tonnes are unchanged): this is what a drawpoint reports, not a movement of
rock in the grid, so the recovery tables (which follow the cells drawn) do not see the fines,
and the ore they stand for is not drawn later. `fines_migration` is the other form: fine rock
percolating down through the grid, which conserves mass and so gives the ore it displaced
back later. The diagnosis names either as `fines_migration`; diagnosis.json's `verdict_rule`
says which form was fitted.
"""

from __future__ import annotations

import numpy as np

from caveflow.core.plugin.hookspecs import hookimpl
from caveflow.core.plugin.rules import DiagnosisHints, Parameter, RuleSet


class FinesEntry(RuleSet):
    """A share of each shift's draw reports as fine dilution, rising with % of column drawn."""

    name = "fines_entry"
    mechanism = "fines_migration"
    summary = "a share of each shift's draw reports as the dilution's fines, rising with % of column drawn"
    source = "Diering (2000) PCBC mixing; Laubscher (1994) dilution entry"
    parameters = (
        Parameter("share_max", "fraction of tonnes", default=0.2, lower=0.0, upper=0.8,
                  doc="largest share of a shift's tonnes that is fine dilution", fittable=True),
        Parameter("onset_pct", "% of ore column", default=40.0, lower=0.0, upper=150.0,
                  doc="% of ore column drawn where fines start to report", fittable=True),
        Parameter("ramp_pct", "% of ore column", default=40.0, lower=5.0, upper=150.0,
                  doc="% of ore column over which the share rises to share_max", fittable=True),
    )
    diagnosis = DiagnosisHints(parameters={"share_max": (0.02, 0.6), "onset_pct": (0.0, 120.0),
                                           "ramp_pct": (5.0, 120.0)}, scoped=False)
    reads = ("insitu_material", "insitu_grade")
    writes = ()

    @classmethod
    def conceal_at_random(cls, case, rng):
        return {"share_max": round(float(rng.uniform(0.15, 0.4)), 2),
                "onset_pct": round(float(rng.uniform(20, 70)), 0), "ramp_pct": round(float(rng.uniform(10, 60)), 0)}

    def setup(self, run) -> None:
        grid = run.grid
        codes = [grid.material_code(m) for m in run.config["dilution_materials"]]
        fine = np.isin(grid.insitu_material, codes)
        self.fines_grade = float(np.mean(grid.insitu_grade[fine])) if fine.any() else 0.0

    def report_draw(self, run, shift, tonnes, metal, dilution_t, pct_column) -> None:
        x = self["share_max"] * np.clip((pct_column - self["onset_pct"]) / self["ramp_pct"], 0.0, 1.0)
        x = np.where(tonnes > 0, x, 0.0)
        metal[:] = (1.0 - x) * metal + x * tonnes * self.fines_grade
        dilution_t[:] = dilution_t + x * (tonnes - dilution_t)


@hookimpl
def caveflow_rule_sets():
    return [FinesEntry]
