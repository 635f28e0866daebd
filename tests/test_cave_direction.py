"""cave_direction: a solid cave back that caves into the air gap, faster towards an azimuth."""

from __future__ import annotations

import numpy as np

from caveflow.core.engine.simulate import simulate
from caveflow.core.inputs.case import load_case
from caveflow.core.model.grid import AIR, GRANULAR, SOLID
from caveflow.plugins.cave_direction import along_azimuth, cave_step
from conftest import write_case


def test_cave_step_needs_an_air_gap_and_drops_caved_rock_onto_the_pile():
    state = np.zeros((1, 1, 8), np.int8)
    origin = np.arange(8, dtype=np.int32).reshape(1, 1, 8)
    state[0, 0, 5:] = SOLID
    back = np.array([[5]])
    credit = np.zeros((1, 1))
    rate = np.array([[0.6]])
    assert cave_step(state, origin, back, credit, rate) == 0   # resting on the pile: held up
    assert credit[0, 0] == 0.0
    state[0, 0, 3:5] = AIR                                     # draw opened a two-cell gap
    origin[0, 0, 3:5] = -1
    assert cave_step(state, origin, back, credit, rate) == 0   # 0.6 cell of credit
    assert cave_step(state, origin, back, credit, rate) == 1   # 1.2: one cell caves
    assert state[0, 0, 3] == GRANULAR and origin[0, 0, 3] == 5  # ... and fell onto the pile
    assert list(state[0, 0, 4:6]) == [AIR, AIR] and back[0, 0] == 6
    assert np.isclose(credit[0, 0], 0.2)


def test_along_azimuth_spans_minus_one_to_one():
    x = np.array([0.0, 5.0, 10.0])
    y = np.zeros(3)
    np.testing.assert_allclose(along_azimuth(x, y, 90.0, np.ones(3, bool)), [-1, 0, 1])
    np.testing.assert_allclose(along_azimuth(x, y, 270.0, np.ones(3, bool)), [1, 0, -1])


def _run(tmp_path, name, drawpoints, rules, shifts=120):
    folder = write_case(tmp_path / name, nx=24, ny=8, nz=30, contact_k=20, drawpoints=drawpoints,
                        shifts=shifts, tonnes=2.0, rules=rules)
    return simulate(load_case(folder))


RULE = ("[rules.cave_direction]\nenabled = true\nback_height_m = 5\nrate_m_per_shift = {rate}\n"
        "azimuth_deg = 90\nanisotropy = {a}\n")


def test_back_starts_solid_and_rises_only_where_undercut(tmp_path):
    r = _run(tmp_path, "one", ((3.0, 4.0),), RULE.format(rate=0.2, a=0.0))
    rule = r.context.rule("cave_direction")
    h = rule.back_height_m(r.context)
    # above the drawpoint (within a cell of its opening) the back has caved upward; which
    # columns cave first is a matter of chance (arching holds voids low in some of them)
    assert h[1:5, 2:6].max() > 5.0 and h[1:5, 2:6].mean() > 6.0
    assert np.allclose(h[18:, :], 5.0)       # far from it, nothing undercut it
    g = r.context.grid
    # every in-situ rock is exactly once in the grid or in the drawn log
    rocks = np.concatenate([g.origin[g.origin >= 0], r.extraction["origin"].to_numpy()])
    assert len(rocks) == len(np.unique(rocks)) == (g.insitu_material >= 0).sum()


def test_anisotropy_inclines_the_back_towards_the_azimuth(tmp_path):
    dps = tuple((x, 4.0) for x in (3.0, 9.0, 15.0, 21.0))
    r = _run(tmp_path, "four", dps, RULE.format(rate=0.05, a=0.9), shifts=200)
    h = r.context.rule("cave_direction").back_height_m(r.context)
    west, east = h[:12].mean(), h[12:].mean()
    assert east > west + 1.0, (west, east)
    ped = r.events[r.events["kind"] == "dilution_entry"].set_index("drawpoint")["value"]
    # dilution from above reaches the leading (east) side first
    assert ped.get("DP4", np.inf) < ped.get("DP1", np.inf)
