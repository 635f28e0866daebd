"""PED falls as drawpoint spacing grows and rises with column height (FlowSim Fig. 6 and text)."""

from __future__ import annotations

from caveflow.core.engine.simulate import simulate
from caveflow.core.inputs.case import load_case
from caveflow.core.inputs.layouts import layout_case, ped


def _mean_ped(tmp_path, name, **kw):
    p = ped(simulate(load_case(layout_case(tmp_path / name, **kw))))
    assert p.notna().all()
    return float(p.mean())


def test_ped_falls_as_spacing_grows(tmp_path, record):
    """Seed (Castro et al. 2009), Fig. 6 and text: 'dilution entry decreases as the drawpoint
    or production level drift spacing increases'."""
    peds = {s: _mean_ped(tmp_path, f"s{s}", spacing_x=s, spacing_y=s) for s in (4, 6, 8)}
    record("mean PED vs spacing (4, 6, 8 m; 2 m openings)", " > ".join(f"{v:.1f} %" for v in peds.values()),
           "falls as spacing grows", "FlowSim Fig. 6")
    assert peds[4] > peds[6] > peds[8]


def test_ped_rises_with_column_height(tmp_path, record):
    """Seed text under Fig. 6: 'dilution entry decreases as column height decreases'. (Issue 3
    worded it the other way round; FlowSim and Laubscher's practice agree on this one.)"""
    peds = {c: _mean_ped(tmp_path, f"c{c}", contact_m=c, column_m=c + 10) for c in (12, 20, 28)}
    record("mean PED vs ore column height (12, 20, 28 m)", " < ".join(f"{v:.1f} %" for v in peds.values()),
           "rises with column height", "FlowSim, text under Fig. 6")
    assert peds[12] < peds[20] < peds[28]
