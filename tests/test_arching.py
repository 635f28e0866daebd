"""Arching (FlowSim eq. 5): the gate's void count, and its effect on an isolated draw zone."""

from __future__ import annotations

import numpy as np
import pytest

from caveflow.core.engine.simulate import simulate
from caveflow.core.inputs.case import load_case
from caveflow.core.model.grid import VOID
from caveflow.plugins.arching import void_may_climb
from conftest import write_case


def test_gate_counts_voids_in_3x3x2_including_itself():
    state = np.zeros((5, 5, 5), np.int8)
    state[2, 2, 1] = VOID               # the void itself
    state[1, 1, 1] = VOID               # same level, corner
    state[3, 2, 2] = VOID               # level above, side
    state[2, 2, 3] = VOID               # two levels up: outside the block
    state[0, 0, 1] = VOID               # two cells away: outside
    origin = np.zeros((5, 5, 5), np.int32)
    assert void_may_climb(state, origin, 2, 2, 1, np.array([3.0]))
    assert not void_may_climb(state, origin, 2, 2, 1, np.array([4.0]))
    assert void_may_climb(state, origin, 2, 2, 1, np.array([1.0]))
    # at the grid edge only the cells inside count
    state[:] = 0
    state[0, 0, 0] = VOID
    state[1, 1, 1] = VOID
    assert void_may_climb(state, origin, 0, 0, 0, np.array([2.0]))
    assert not void_may_climb(state, origin, 0, 0, 0, np.array([3.0]))


def movement_zone(threshold: int | None, tmp_path, shifts: int = 40):
    """Draw one drawpoint in a wide grid; return (height, width) in cells of its isolated
    movement zone: the in-situ cells that moved down at least one level, or were drawn."""
    rules = "[rules.surface_flow]\nenabled = false\n" + (
        "[rules.arching]\nenabled = false\n" if threshold is None
        else f"[rules.arching]\nenabled = true\nthreshold = {threshold}\n")
    folder = write_case(tmp_path / f"iso{threshold}_{shifts}", nx=31, ny=31, nz=80, cell=(1.0, 1.0, 1.0),
                        contact_k=70, drawpoints=((15.5, 15.5),), width=2.0, shifts=shifts, tonnes=12.0,
                        rules=rules)
    r = simulate(load_case(folder))
    g = r.context.grid
    nx, ny, nz = g.geometry.shape
    flat = np.arange(g.geometry.n_cells).reshape(g.geometry.shape)
    moved = np.concatenate([g.origin[(g.origin >= 0) & (g.origin != flat)], r.extraction["origin"].to_numpy()])
    i, rem = np.divmod(moved, ny * nz)
    j, k = np.divmod(rem, nz)
    height = k.max() + 1
    lateral = np.maximum(np.abs(i - 15), np.abs(j - 15))
    width = np.percentile(lateral[k < height // 2], 95) * 2 + 1  # in the lower half of the zone
    return height, width


def test_arching_makes_the_isolated_zone_narrower_and_bounded(tmp_path):
    """Without arching every void runs to the surface at once, so the whole column above the
    drawpoint moves from the first shift (a pure void-diffusion model). With the seed's
    micro-arch rule the voids stay in a low-density zone that is narrower and whose top rises
    as more is drawn, as the isolated movement zone of the large physical model does (Castro,
    Trueman & Halim 2007: IMZ height grows with mass drawn)."""
    h_off, w_off = movement_zone(None, tmp_path)
    h_on, w_on = movement_zone(4, tmp_path)
    h_on_later, _ = movement_zone(4, tmp_path, shifts=120)
    assert h_off == 80                   # the whole column, at once
    assert w_on < 0.6 * w_off, (w_on, w_off)
    assert h_on < h_on_later < h_off, (h_on, h_on_later)


def test_high_threshold_stalls_voids_and_breaks_arches_at_the_opening(tmp_path):
    folder = write_case(tmp_path / "hang", shifts=10, rules="[rules.arching]\nthreshold = 18\n")
    r = simulate(load_case(folder))
    kinds = set(r.events["kind"])
    assert "arch_broken" in kinds
    stalled = (r.context.grid.state == VOID).sum()
    assert stalled > 0  # voids held in the mass: the low-density zone
    # every scheduled tonne is still drawn (arches are broken at the opening, as by blasting)
    assert r.draw["tonnes"].sum() == pytest.approx(r.draw["scheduled_tonnes"].sum(), abs=2 * 1.0)


def test_released_arch_collapse_is_bounded_under_a_tall_void_zone(tmp_path):
    """Regression: a forced release under a tall zone of stalled voids once branched 9-fold
    per level. With the highest threshold the zone of stalled voids is as tall as it gets."""
    import time

    folder = write_case(tmp_path / "tall", shifts=300, tonnes=[6.0, 6.0],
                        rules="[rules.arching]\nthreshold = 18\n")
    t = time.perf_counter()
    r = simulate(load_case(folder))
    assert time.perf_counter() - t < 60
    assert (r.events["kind"] == "arch_broken").sum() > 10
