"""FlowSim's worked example: 30 x 15 m, 150 m column, contact at 90 m, 1 % ore, 0.6 % cut-off."""

from __future__ import annotations

import pytest

from caveflow.core.analysis.recovery import (
    achieved_recovery,
    mixing_and_recovery,
    recovery_at_cutoff,
)
from caveflow.core.engine.simulate import simulate
from caveflow.core.inputs.case import load_case
from conftest import SHIPPED


@pytest.mark.parametrize("how", ["curves", "shut-off"])
def test_recovery_at_the_seeds_cutoff(how, record):
    """Seed: 'the extraction of the drawpoint would be uneconomical when 40 % of the total
    material ... is dilution ... achieved when extracting ... a column height of 70 metres ...
    the total recovery reaches 74 %'. caveflow reads it two ways: off its own curves drawn past
    the cut-off (FlowSim's method), and from the shipped case's drawpoint-by-drawpoint
    shut-off at 0.6 % Cu over a 3-day window."""
    if how == "curves":
        case = load_case(SHIPPED, ["shut_off.cutoff_grade=0"])  # draw on past the cut-off
        curve = mixing_and_recovery(simulate(case))["recovery_curve"]
        r = recovery_at_cutoff(curve, 0.6)
        measured = (f"grade < 0.6 % at {r.height_m:.0f} m (band dilution {r.dilution_pct:.0f} %), "
                    f"recovery {r.metal_recovery_pct:.1f} %")
        height, recovery = r.height_m, r.metal_recovery_pct
    else:
        a = achieved_recovery(simulate(load_case(SHIPPED)))
        measured = (f"shut at {a['height_at_shutoff_m']:.0f} m, dilution over the rule's window "
                    f"{a['dilution_at_shutoff_pct']:.0f} %, recovery {a['metal_recovery_pct']:.1f} %")
        height, recovery = a["height_at_shutoff_m"], a["metal_recovery_pct"]
    record(f"FlowSim's worked example ({how})", measured, "40 % dilution at about 70 m, 74 % recovery",
           "FlowSim, Figs. 7-8")
    assert 60 <= height <= 85 and 68 <= recovery <= 85
