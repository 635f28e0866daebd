"""fines_migration: moving fine rock drops through the coarse rock below, fading with draw."""

from __future__ import annotations

import numpy as np

from caveflow.core.engine.simulate import simulate
from caveflow.core.inputs.case import load_case
from caveflow.plugins.fines_migration import percolate
from conftest import write_case


def _column():
    state = np.zeros((1, 1, 4), np.int8)
    origin = np.array([0, 1, 2, 3], np.int32).reshape(1, 1, 4)
    fine = np.array([False, False, True, False])   # in-situ rock 2 is fine
    return state, origin, fine


def test_a_moving_fine_rock_drops_one_cell_and_a_resting_one_does_not():
    state, origin, fine = _column()
    before = origin.copy()
    before[0, 0, 2] = 3                    # the fine rock arrived at level 2 this shift
    n = percolate(state, origin, before, fine, np.ones((1, 1)), 0, np.uint64(1), 0)
    assert n == 1 and list(origin[0, 0]) == [0, 2, 1, 3]
    np.testing.assert_array_equal(before, origin)      # the snapshot moves on to the new state
    # the next shift it has not moved: no percolation
    assert percolate(state, origin, before, fine, np.ones((1, 1)), 0, np.uint64(1), 1) == 0
    # probability zero, or the floor level, stop it too
    state, origin, fine = _column()
    before = origin.copy()
    before[0, 0, 2] = 3
    assert percolate(state, origin, before, fine, np.zeros((1, 1)), 0, np.uint64(1), 0) == 0
    assert percolate(state, origin, before.copy(), fine, np.ones((1, 1)), 2, np.uint64(1), 0) == 0


def _tiny(tmp_path, name, rules, seed=None):
    folder = write_case(tmp_path / name, nx=12, ny=8, nz=24, contact_k=12, drawpoints=((6.0, 4.0),),
                        width=2.0, shifts=150, tonnes=2.0, rules=rules)
    return simulate(load_case(folder), seed=seed)


def test_fine_dilution_arrives_earlier_and_percolation_fades_with_height_of_draw(tmp_path):
    on = _tiny(tmp_path, "on", "[rules.fines_migration]\nenabled = true\npercolation = 0.5\n")
    faded = _tiny(tmp_path, "faded", "[rules.fines_migration]\nenabled = true\npercolation = 0.5\n"
                  "fade_height_m = 1\n")

    def first_dilution(r):
        d = r.draw
        return d.loc[d["dilution_pct"] > 0, "cum_tonnes"].min()

    # on one tiny draw the first trace of waste is a matter of chance: compare over seeds
    rules_on = "[rules.fines_migration]\nenabled = true\npercolation = 0.5\n"
    with_fines = [first_dilution(_tiny(tmp_path, f"on{s}", rules_on, seed=s)) for s in range(1, 7)]
    without = [first_dilution(_tiny(tmp_path, f"off{s}", "", seed=s)) for s in range(1, 7)]
    assert np.mean(with_fines) < np.mean(without)
    rule = on.context.rule("fines_migration")
    assert rule.dropped > 0
    assert faded.context.rule("fines_migration").dropped < rule.dropped
    # mass is conserved: percolation only swaps rocks
    g = on.context.grid
    rocks = np.concatenate([g.origin[g.origin >= 0], on.extraction["origin"].to_numpy()])
    assert len(rocks) == len(np.unique(rocks)) == g.geometry.n_cells
