"""Arching: a void climbs only when enough voids surround it (FlowSim, "Modelling confined granular flow").

Caved rock must dilate to flow under shear. FlowSim models the arch that holds a flow zone
together with a micro-arch rule: the void in cell (i, j, k) may swap upward only if the
number of voids in its 3 x 3 x 2 neighbourhood (its own level k and the level above, itself
included, FlowSim eq. 5: C_v = sum over k'=k..k+1, i'=i-1..i+1, j'=j-1..j+1 of [c > 0])
reaches the threshold C_v >= C_v_threshold. Otherwise the void stays where it is, part of a
stable low-density zone, until later voids arrive and break the arch. Cells outside the grid
do not count. Air (the gap above the pile) counts as void, so arching acts inside the mass.

The threshold is an integer from 1 (no arching: every void climbs) to 18 (the whole
neighbourhood void). The walk applies the rule itself (`kernel_void_threshold`): it keeps
the count of voids round every cell as voids move, reads C_v in two look-ups, and wakes a
stalled void exactly when a neighbour's move lifts its count to the threshold, so the rule is
applied exactly, event by event. `void_may_climb` below is the same rule written as a plain
gate: the reference the counted rule is tested against, and an example of a gate.
"""

from __future__ import annotations

import numba

from caveflow.core.plugin.hookspecs import hookimpl
from caveflow.core.plugin.rules import DiagnosisHints, Parameter, RuleSet


@numba.njit(cache=True)
def void_may_climb(state, origin, i, j, k, params):
    """FlowSim eq. 5: count voids (state > 0) in the 3x3x2 block at levels k, k+1; compare to params[0]."""
    nx, ny, nz = state.shape
    threshold = params[0]
    count = 0
    for kk in range(k, min(k + 2, nz)):
        for ii in range(max(i - 1, 0), min(i + 2, nx)):
            for jj in range(max(j - 1, 0), min(j + 2, ny)):
                if state[ii, jj, kk] > 0:
                    count += 1
                    if count >= threshold:
                        return True
    return count >= threshold


class Arching(RuleSet):
    """Micro-arch rule of FlowSim: voids move only where enough voids surround them."""

    name = "arching"
    summary = "a void climbs only if its 3x3x2 neighbourhood holds at least `threshold` voids"
    source = "Castro, Gonzalez & Arancibia (2009), J. SAIMM 109(7), eq. 5"
    parameters = (
        Parameter("threshold", "voids", default=4, lower=1, upper=18,
                  doc="voids needed in the 3x3x2 neighbourhood (the void itself included) to climb",
                  fittable=True, integer=True),
    )
    reads = ("state",)
    kernel_void_threshold = "threshold"
    enabled_by_default = True
    # part of FlowSim's base model: the diagnosis refits it, never names it as left out
    diagnosis = DiagnosisHints(baseline=True)

    @classmethod
    def fit_range(cls, case, parameter):
        """Thresholds 2-8: below 2 no void ever stalls, above 8 voids stall almost always."""
        lo, hi = super().fit_range(case, parameter)
        return (max(lo, 2), min(hi, 8)) if parameter.name == "threshold" else (lo, hi)


@hookimpl
def caveflow_rule_sets():
    return [Arching]
