"""A third-party caveflow plugin: a flat cave back above which rock is still unbroken.

Voids cannot climb above `level` (cells above the extraction level's bottom); they stall under
it, as under a cave back that has not yet propagated. This is the worked example of
docs/plugins.md: a rule that acts inside the compiled void walk, says how `diagnose` fits it
and how `synth` conceals it, as the built-in rules do.
"""

import numba
import numpy as np

from caveflow.core.plugin import DiagnosisHints, Parameter, RuleSet, hookimpl


@numba.njit(cache=True)
def below_cave_back(state, origin, i, j, k, params):
    """Kernel gate: the void at (i, j, k) may climb only while below level params[0]."""
    return k < params[0]


class CaveBack(RuleSet):
    """A flat cave back: rock above `level` is not yet broken, so voids stop under it."""

    name = "cave_back"
    summary = "voids do not climb above a fixed level (an unpropagated cave back)"
    source = "example plugin; cave-back monitoring of the site"
    parameters = (Parameter("level", "cells", default=60, lower=1, upper=10_000,
                            doc="highest level (cell index) a void can reach", fittable=True,
                            integer=True),)
    reads = ("state",)
    kernel_gate = "caveflow_cave_back:below_cave_back"
    gate_releasable = False  # blasting a hang-up at the drawpoint does not break the cave back
    # what `caveflow diagnose` searches when a case leaves the rule off
    diagnosis = DiagnosisHints(parameters={"level": (4, 80)})

    @classmethod
    def fit_range(cls, case, parameter):
        """Levels within the grid: a back above its top acts as none."""
        return (1, case.geometry.shape[2])

    @classmethod
    def conceal_at_random(cls, case, rng):
        """How `caveflow synth` hides the rule: a back 0-2 cells above the top of the ore (the
        median level of the lowest dilution cell over the columns), so that the draw runs on
        into a back that lets little of the waste above come down."""
        bm = case.block_model
        nx, ny, nz = bm.geometry.shape
        dilution = np.isin(np.asarray(bm.materials)[bm.material], case.config["dilution_materials"])
        dilution = dilution.reshape(nx, ny, nz)
        lowest = np.where(dilution.any(axis=2), dilution.argmax(axis=2), nz)
        return {"level": int(min(nz, np.median(lowest) + rng.integers(0, 3)))}


@hookimpl
def caveflow_rule_sets():
    return [CaveBack]
