"""A third-party caveflow plugin: a flat cave back above which rock is still unbroken.

Voids cannot climb above `level` (cells above the extraction level's bottom); they stall under
it, as under a cave back that has not yet propagated. This is the README's worked example of
a rule that acts inside the compiled void walk.
"""

import numba

from caveflow.core.hookspecs import hookimpl
from caveflow.core.rules import Parameter, RuleSet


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


@hookimpl
def caveflow_rule_sets():
    return [CaveBack]
